"""Reward terms: pure functions returning UNSCALED values in [0, 1] (weights come from config).

Imitation terms (REFERENCE §4 = FT = MI; PAPER eq. 1 weights):
  pose            exp(-k sum_j (q - q_ref)^2)                         k = 5
  joint_vel       exp(-k sum_j (qdot - qdot_ref)^2)                   k = 0.1
  end_effector    exp(-k sum_feet dx^2 + dy^2 + 3 dz^2)               k = 40
                  dx, dy: foot position relative to the root in the trunk (body) frame;
                  dz: world foot height difference
  root_pose       exp(-k (||p - p_ref||^2 + 0.5 theta^2))             k = 20, theta = angle(q_ref q^-1)
  root_vel        exp(-k (||v - v_ref||^2 + 0.1 ||w - w_ref||^2))     k = 2, world frame
Fine-tuning terms (PAPER eq. 2-4; follow is ours, for the residual stage):
  force           exp(-lambda_f ||tau_ref - tau||^2)    tau_ref: joint torques just before the
                                                        feedback force began (N m)
  height          exp(-lambda_h (h_ref - h)^2)          h_ref: torso height just before (m)
  follow          exp(-(|F_handle| / s)^2)              the person's force at the handle (N)
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from .. import quat as Q

TERMS = ("pose", "joint_vel", "end_effector", "root_pose", "root_vel", "force", "height", "follow", "follow_vel")


def pose(q, q_ref, k=5.0):
    return jnp.exp(-k * jnp.sum(jnp.square(q - q_ref)))


def joint_vel(qdot, qdot_ref, k=0.1):
    return jnp.exp(-k * jnp.sum(jnp.square(qdot - qdot_ref)))


def end_effector(feet_body, feet_body_ref, feet_z, feet_z_ref, k=40.0):
    """feet_body*: (4, 3) foot positions relative to the root in the trunk frame; feet_z*: (4,) world."""
    dxy = feet_body[:, :2] - feet_body_ref[:, :2]
    dz = feet_z - feet_z_ref
    return jnp.exp(-k * (jnp.sum(jnp.square(dxy)) + 3.0 * jnp.sum(jnp.square(dz))))


def root_pose(p, quat, p_ref, quat_ref, k=20.0):
    theta = Q.angle_between(quat, quat_ref)  # = angle of q_ref q^-1
    return jnp.exp(-k * (jnp.sum(jnp.square(p - p_ref)) + 0.5 * jnp.square(theta)))


def root_vel(v, w, v_ref, w_ref, k=2.0):
    return jnp.exp(-k * (jnp.sum(jnp.square(v - v_ref)) + 0.1 * jnp.sum(jnp.square(w - w_ref))))


def force(tau, tau_ref, lam):
    return jnp.exp(-lam * jnp.sum(jnp.square(tau_ref - tau)))


def height(h, h_ref, lam):
    return jnp.exp(-lam * jnp.square(h_ref - h))


def follow(handle_force_norm, scale_n):
    """exp(-(|F| / scale)^2): 1 when the person's hand applies no force at the handle."""
    return jnp.exp(-jnp.square(handle_force_norm / scale_n))


def follow_velocity(v_xy, hand_v_xy, active, scale_mps):
    """exp(-(|v - v_hand| / scale)^2) while the person acts (`active`), else 1: how closely the
    trunk's world x-y velocity (m/s) matches the one the person's hand asks for."""
    err = jnp.sum(jnp.square(v_xy - hand_v_xy)) / scale_mps ** 2
    return jnp.where(active, jnp.exp(-err), 1.0)


def weighted_sum(terms: dict[str, jax.Array], cfg) -> jax.Array:
    w = cfg.weights  # RewardConfig
    return sum(w[k] * terms[k] for k in TERMS)
