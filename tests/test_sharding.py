"""Data-parallel training over a device mesh, checked on 4 forced CPU devices (subprocess:
XLA_FLAGS must be set before JAX starts)."""

import json
import subprocess
import sys
from pathlib import Path

import pytest
from subprocess_env import ENV


@pytest.fixture(scope="module")
def report():
    r = subprocess.run([sys.executable, str(Path(__file__).with_name("sharding_check.py"))],
                       capture_output=True, text=True, timeout=1800, env=ENV)
    assert r.returncode == 0, r.stderr[-3000:]
    line = [l for l in r.stdout.splitlines() if l.startswith("RESULT ")][-1]
    return json.loads(line[len("RESULT "):])


def test_envs_are_split_over_the_devices(report):
    assert report["devices"] == 4
    assert "NamedSharding" in report["env_sharding"] and "'d'" in report["env_sharding"]
    assert report["env_steps"] == [16, 16]


def test_sharded_collection_equals_single_device(report):
    # the same envs step with the same per-env exploration noise wherever they live
    assert report["env_qpos"] < 1e-5
    assert report["buffer_obs"] < 1e-5 and report["buffer_reward"] < 1e-6
    assert report["normalizer"] < 1e-4  # statistics merged over the devices
    assert report["metric_reward"] < 1e-6


@pytest.mark.parametrize("sfx", ["", "_sac"], ids=["ft_variant", "redq_sac"])
def test_sharded_update_equals_single_device_on_the_same_batch(report, sfx):
    assert report["update_moved" + sfx] > 1e-4  # the update did something
    assert report["update_actor" + sfx] < 1e-5 and report["update_critic" + sfx] < 1e-5
    assert report["update_alpha" + sfx] < 1e-6 and report["update_loss" + sfx] < 1e-5


def test_residual_stage_collects_the_same_on_four_devices(report):
    assert "NamedSharding" in report["res_env_sharding"]
    assert report["res_env_qpos"] < 1e-5 and report["res_buffer"] < 1e-5
    assert report["res_windows"] < 1e-5  # the labelled torque windows the classifier learns from
    assert report["res_normalizer"] < 1e-4 and report["res_metric_force"] < 1e-4


def test_residual_sharded_update_keeps_replicas_identical_and_matches_the_classifier_loss(report):
    assert report["res_replicas"] == 0.0
    assert report["res_cls_moved"] > 1e-6
    assert report["res_cls_loss"] < 1e-5 and report["res_cls_params"] < 1e-5
