"""Shared fixtures: compiled objects are built once per session (JAX compilation, not test logic,
is the time cost on a 2-core CPU)."""

from __future__ import annotations

import os

os.environ.setdefault("JAX_PLATFORMS", "cpu")

import pytest  # noqa: E402


@pytest.fixture(scope="session")
def robot_model():
    from mjx_guidedog import robot

    return robot.default_robot()
