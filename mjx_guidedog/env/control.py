"""The control pipeline between a policy action and joint torques (REFERENCE §2, FT).

Per control step:  action a in [-1, 1]^12
  -> target = default_pose + a * ACTION_BOX             (absolute joint targets, rad)
  -> 2nd-order Butterworth low-pass, 3 Hz at the control rate (history starts at the current angles)
Per physics substep i = 0..n-1:
  -> q* = lerp(previous filtered target, new filtered target, (i + 1) / n)
  -> clip q* to the joint limits and to +-0.2 rad of the current angle
  -> tau = Kp (q* - q) - Kd qdot, x motor strength, clip +-35.5 N m.
Pure jnp functions; the filter state is a small pytree kept in the env state.
"""

from __future__ import annotations

import math

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np

from .. import robot


def butterworth2(cutoff_hz: float, fs_hz: float) -> tuple[np.ndarray, np.ndarray]:
    """Digital 2nd-order Butterworth low-pass (bilinear transform with pre-warping).

    Returns (b, a) with a[0] = 1, matching scipy.signal.butter(2, cutoff, fs=fs). At 3 Hz / 30.303
    Hz: b = [0.066325, 0.132651, 0.066325], a = [1, -1.151105, 0.416406] (REFERENCE §2).
    """
    k = math.tan(math.pi * cutoff_hz / fs_hz)
    q = math.sqrt(2.0)
    norm = 1.0 / (1.0 + q * k + k * k)
    b0 = k * k * norm
    b = np.array([b0, 2 * b0, b0])
    a = np.array([1.0, 2 * (k * k - 1) * norm, (1 - q * k + k * k) * norm])
    return b, a


@flax.struct.dataclass
class FilterState:
    x: jax.Array  # (2, 12) last two inputs, newest first
    y: jax.Array  # (2, 12) last two outputs, newest first


def filter_init(q: jax.Array) -> FilterState:
    """History starts at the current joint angles (no jump at the first step)."""
    h = jnp.stack([q, q])
    return FilterState(x=h, y=h)


def filter_step(fs: FilterState, x: jax.Array, b: jax.Array, a: jax.Array) -> tuple[FilterState, jax.Array]:
    y = b[0] * x + b[1] * fs.x[0] + b[2] * fs.x[1] - a[1] * fs.y[0] - a[2] * fs.y[1]
    return FilterState(x=jnp.stack([x, fs.x[0]]), y=jnp.stack([y, fs.y[0]])), y


def action_to_target(action: jax.Array) -> jax.Array:
    """Normalised residual action -> absolute joint targets (rad)."""
    a = jnp.clip(action, -1.0, 1.0)
    return jnp.asarray(robot.DEFAULT_POSE, a.dtype) + a * jnp.asarray(robot.ACTION_BOX, a.dtype)


def target_to_action(target: jax.Array) -> jax.Array:
    """Inverse of action_to_target (before clipping): used for open-loop replay of a clip."""
    return (target - jnp.asarray(robot.DEFAULT_POSE)) / jnp.asarray(robot.ACTION_BOX)


def pd_torque(q_star, q, qdot, kp, kd, lower, upper, max_delta, strength, torque_limit):
    """One substep's torque (N m): clip the target, PD, motor strength, clip."""
    q_star = jnp.clip(q_star, lower, upper)
    q_star = jnp.clip(q_star, q - max_delta, q + max_delta)
    tau = kp * (q_star - q) - kd * qdot
    return jnp.clip(tau * strength, -torque_limit, torque_limit)
