"""Reward terms against hand-computed values (REFERENCE §4, PAPER eq. 1-4)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from mjx_guidedog.env import FINETUNE_REWARD, RewardConfig, rewards


def test_pose_and_joint_velocity():
    q_ref = np.zeros(12)
    q = np.zeros(12)
    q[0], q[5] = 0.1, -0.2  # error sum = 0.01 + 0.04 = 0.05
    assert float(rewards.pose(q, q_ref)) == pytest.approx(math.exp(-5 * 0.05), rel=1e-6)
    qd = np.full(12, 1.0)  # error sum = 12
    assert float(rewards.joint_vel(qd, np.zeros(12))) == pytest.approx(math.exp(-0.1 * 12), rel=1e-6)


def test_end_effector_weights_height_three_times():
    feet = np.zeros((4, 3))
    ref = np.zeros((4, 3))
    feet[0, 0] = 0.01  # dx -> 1e-4
    feet[1, 1] = 0.02  # dy -> 4e-4
    z, z_ref = np.array([0.03, 0.0, 0.0, 0.0]), np.zeros(4)  # dz -> 3 * 9e-4
    e = 1e-4 + 4e-4 + 3 * 9e-4
    assert float(rewards.end_effector(feet, ref, z, z_ref)) == pytest.approx(math.exp(-40 * e), rel=1e-5)
    # body-frame z of feet_body is not used (only world height)
    feet2 = feet.copy()
    feet2[:, 2] = 5.0
    assert float(rewards.end_effector(feet2, ref, z, z_ref)) == pytest.approx(math.exp(-40 * e), rel=1e-5)


def test_root_pose_uses_rotation_angle():
    theta = 0.3
    quat_ref = np.array([1.0, 0, 0, 0])
    quat = np.array([math.cos(theta / 2), 0, 0, math.sin(theta / 2)])  # 0.3 rad about z
    p, p_ref = np.array([0.1, 0.0, 0.3]), np.array([0.0, 0.0, 0.3])
    e = 0.01 + 0.5 * theta**2
    assert float(rewards.root_pose(p, quat, p_ref, quat_ref)) == pytest.approx(math.exp(-20 * e), rel=1e-5)
    # q and -q are the same rotation
    assert float(rewards.root_pose(p, -quat, p_ref, quat_ref)) == pytest.approx(math.exp(-20 * e), rel=1e-5)


def test_root_velocity():
    v, v_ref = np.array([1.0, 0.0, 0.0]), np.array([0.9, 0.1, 0.0])  # 0.02
    w, w_ref = np.array([0.0, 0.0, 1.0]), np.zeros(3)  # 0.1 * 1
    assert float(rewards.root_vel(v, w, v_ref, w_ref)) == pytest.approx(math.exp(-2 * 0.12), rel=1e-5)


def test_force_and_height_terms():
    tau, tau_ref = np.full(12, 2.0), np.zeros(12)  # ||.||^2 = 48
    assert float(rewards.force(tau, tau_ref, 0.01)) == pytest.approx(math.exp(-0.48), rel=1e-6)
    assert float(rewards.height(0.25, 0.27, 400.0)) == pytest.approx(math.exp(-400 * 0.02**2), rel=1e-5)


def test_weights_pretrain_and_finetune():
    terms = {k: 1.0 for k in rewards.TERMS}
    pre = RewardConfig()
    assert float(rewards.weighted_sum(terms, pre)) == pytest.approx(1.0)  # 0.5+0.05+0.2+0.15+0.1
    assert pre.w_force == 0 and pre.w_height == 0
    ft = FINETUNE_REWARD
    assert (ft.w_pose, ft.w_joint_vel, ft.w_end_effector, ft.w_root_pose, ft.w_root_vel, ft.w_force,
            ft.w_height) == (0.45, 0.04, 0.2, 0.15, 0.1, 0.05, 0.01)
    terms = {k: 0.0 for k in rewards.TERMS} | {"force": 1.0, "height": 1.0}
    assert float(rewards.weighted_sum(terms, ft)) == pytest.approx(0.06)
    assert pre.w_follow == 0 and ft.w_follow == 0  # the follow terms are ours (residual stage) only
    assert pre.w_follow_vel == 0 and ft.w_follow_vel == 0


def test_follow_term():
    assert float(rewards.follow(0.0, 10.0)) == pytest.approx(1.0)
    assert float(rewards.follow(10.0, 10.0)) == pytest.approx(math.exp(-1.0), rel=1e-6)
    assert float(rewards.follow(20.0, 10.0)) == pytest.approx(math.exp(-4.0), rel=1e-5)


def test_follow_velocity_term():
    v, hand = np.array([0.9, 0.0]), np.array([0.5, 0.3])  # |dv|^2 = 0.16 + 0.09 = 0.25
    assert float(rewards.follow_velocity(v, hand, True, 0.3)) == pytest.approx(math.exp(-0.25 / 0.09), rel=1e-5)
    assert float(rewards.follow_velocity(hand, hand, True, 0.3)) == pytest.approx(1.0)
    assert float(rewards.follow_velocity(v, hand, False, 0.3)) == 1.0  # no person acting: nothing to follow
    w = RewardConfig(w_follow_vel=0.2)
    assert float(rewards.weighted_sum({k: 0.0 for k in rewards.TERMS} | {"follow_vel": 1.0}, w)) == pytest.approx(0.2)
    assert w.max_step_reward == pytest.approx(1.2)
    for bad in ({"follow_vel_scale_mps": 0.0}, {"follow_scale_n": 0.0}):
        assert "must be > 0" in RewardConfig(**bad).validate()


def test_every_term_has_one_weight():
    """weighted_sum and max_step_reward read the same map: a new term needs one weight, in one place."""
    assert tuple(RewardConfig().weights) == rewards.TERMS
