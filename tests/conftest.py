"""Shared fixtures: compiled objects are built once per session (JAX compilation, not test logic,
is the time cost on a 2-core CPU)."""

from __future__ import annotations

import os

os.environ.setdefault("JAX_PLATFORMS", "cpu")

import pytest  # noqa: E402
from subprocess_env import FAST_COMPILE_XLA_FLAGS  # noqa: E402

# The in-process tests compile with the subprocess tests' flags (XLA's CPU backend without LLVM's
# optimisation passes) unless XLA_FLAGS is set: XLA reads them once, when the first jax backend
# starts, which no test has done yet at this point. Measured on the 2-core dev CPU, cold cache:
# test_finetune's four in-process residual trainers 538 s with XLA's defaults, 330 s with these.
os.environ.setdefault("XLA_FLAGS", FAST_COMPILE_XLA_FLAGS)


@pytest.fixture(scope="session")
def robot_model():
    from mjx_guidedog import robot

    return robot.default_robot()


@pytest.fixture(scope="session")
def plain_env():
    """Pre-training env (no perturbation, no DR), 8 envs, jitted once for the session."""
    from mjx_guidedog.env import BatchedEnv, EnvConfig, GuideDogEnv

    env = GuideDogEnv(EnvConfig(), num_envs=8)
    return env, BatchedEnv(env, 8)


@pytest.fixture(scope="session")
def full_env():
    """Both perturbations + domain randomisation + the optional extra inputs, 8 envs."""
    from mjx_guidedog.env import (BatchedEnv, EnvConfig, GuideDogEnv, ObsConfig, PerturbConfig,
                                  RandomizationConfig)

    cfg = EnvConfig(perturb=PerturbConfig(mode="both"), dr=RandomizationConfig(enabled=True),
                    obs=ObsConfig(classifier_input=True, command_input=True))
    env = GuideDogEnv(cfg, num_envs=8)
    return env, BatchedEnv(env, 8)
