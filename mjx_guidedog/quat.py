"""Quaternion helpers, (w, x, y, z) order (MuJoCo's), shared by the reference motion and the env.

The imitation reward and the observation (REFERENCE §3-§4) need rotation errors, headings and
heading-free root orientations; the motion clip needs slerp and angular velocities. All functions are
pure `jax.numpy`, jittable, broadcast over leading dimensions (a quaternion is the last axis, size 4)
and are float32-safe: every norm that can vanish (the vector part of the identity, a zero rotation
vector) goes through a guarded square root and a small-angle series, so values and gradients stay
finite at the identity. Rotations act on column vectors: `rotate(q, v) = R(q) v`, and
`mul(a, b)` is "b first, then a" (R(ab) = R(a) R(b)).
"""

from __future__ import annotations

import jax.numpy as jnp

# Below this squared norm a vector counts as zero (float32 has ~7 digits; 1e-24 keeps sqrt and its
# gradient finite while being far below any rotation we care about).
_TINY_SQ = 1e-24
# Below this angle (rad) the rotation-vector maps use their Taylor series (float32-accurate there).
_SMALL_ANGLE = 1e-4


def safe_norm(v, axis: int = -1, keepdims: bool = False):
    """Euclidean norm whose value and gradient are finite (0) at v = 0."""
    sq = jnp.sum(v * v, axis=axis, keepdims=keepdims)
    pos = sq > _TINY_SQ
    return jnp.where(pos, jnp.sqrt(jnp.where(pos, sq, 1.0)), 0.0)


def identity(shape: tuple[int, ...] = (), dtype=jnp.float32):
    """Identity quaternion(s) of leading shape `shape`: (..., 4)."""
    return jnp.broadcast_to(jnp.array([1.0, 0.0, 0.0, 0.0], dtype), tuple(shape) + (4,))


def normalize(q):
    """Unit quaternion along q; a zero quaternion becomes the identity (never NaN)."""
    q = jnp.asarray(q)
    n = safe_norm(q, keepdims=True)
    ok = n > 0
    return jnp.where(ok, q / jnp.where(ok, n, 1.0), identity(q.shape[:-1], q.dtype))


def standardize(q):
    """The same rotation with w >= 0 (q and -q are one rotation)."""
    q = jnp.asarray(q)
    return jnp.where(q[..., :1] < 0, -q, q)


def mul(a, b):
    """Hamilton product a b: the rotation b followed by a."""
    aw, ax, ay, az = (a[..., i] for i in range(4))
    bw, bx, by, bz = (b[..., i] for i in range(4))
    return jnp.stack([
        aw * bw - ax * bx - ay * by - az * bz,
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
    ], axis=-1)


def conj(q):
    """Conjugate; the inverse of a unit quaternion."""
    q = jnp.asarray(q)
    return q * jnp.array([1.0, -1.0, -1.0, -1.0], q.dtype)


def inverse(q):
    """Inverse of any non-zero quaternion (conj / |q|^2); the identity for a zero one."""
    q = jnp.asarray(q)
    sq = jnp.sum(q * q, axis=-1, keepdims=True)
    ok = sq > _TINY_SQ
    return jnp.where(ok, conj(q) / jnp.where(ok, sq, 1.0), identity(q.shape[:-1], q.dtype))


def rotate(q, v):
    """R(q) v for a unit quaternion q (..., 4) and vector(s) v (..., 3)."""
    q, v = jnp.asarray(q), jnp.asarray(v)
    w, u = q[..., :1], q[..., 1:]
    t = 2.0 * jnp.cross(u, v)
    return v + w * t + jnp.cross(u, t)


def rotate_inv(q, v):
    """R(q)^T v: a world vector expressed in the frame of q."""
    return rotate(conj(q), v)


def to_matrix(q):
    """Rotation matrix (..., 3, 3) of a unit quaternion."""
    w, x, y, z = (q[..., i] for i in range(4))
    return jnp.stack([
        jnp.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
        jnp.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
        jnp.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
    ], -2)


def from_rotvec(r):
    """Quaternion of the rotation vector r = axis * angle (rad), (..., 3) -> (..., 4)."""
    r = jnp.asarray(r)
    angle = safe_norm(r, keepdims=True)
    small = angle < _SMALL_ANGLE
    safe_angle = jnp.where(small, 1.0, angle)
    # sin(angle/2)/angle -> 1/2 - angle^2/48 near 0
    k = jnp.where(small, 0.5 - angle * angle / 48.0, jnp.sin(0.5 * safe_angle) / safe_angle)
    return jnp.concatenate([jnp.cos(0.5 * angle), k * r], axis=-1)


def to_rotvec(q):
    """Rotation vector (axis * angle, angle in [0, pi]) of a unit quaternion, (..., 4) -> (..., 3)."""
    q = standardize(q)
    w, u = q[..., :1], q[..., 1:]
    s = safe_norm(u, keepdims=True)  # sin(angle/2)
    angle = 2.0 * jnp.arctan2(s, w)
    small = angle < _SMALL_ANGLE
    safe_s = jnp.where(small, 1.0, s)
    # angle/sin(angle/2) -> 2/w (1 + s^2/(6...)) ~ 2/w near 0; w ~ 1 there
    k = jnp.where(small, 2.0 / jnp.where(small, w, 1.0), angle / safe_s)
    return k * u


def from_axis_angle(axis, angle):
    """Rotation by `angle` (rad, (...)) about `axis` (..., 3, any length); a zero axis gives identity."""
    axis = jnp.asarray(axis)
    angle = jnp.asarray(angle)[..., None]
    n = safe_norm(axis, keepdims=True)
    ok = n > 0
    unit = jnp.where(ok, axis / jnp.where(ok, n, 1.0), 0.0)
    half = 0.5 * jnp.where(ok, angle, 0.0)
    return jnp.concatenate([jnp.cos(half) * jnp.ones_like(n), jnp.sin(half) * unit], axis=-1)


def to_axis_angle(q):
    """(axis (..., 3) unit, angle (...) in [0, pi]) of a unit quaternion; identity -> (x axis, 0)."""
    r = to_rotvec(q)
    angle = safe_norm(r)
    ok = (angle > 0)[..., None]
    axis = jnp.where(ok, r / jnp.where(ok, angle[..., None], 1.0),
                     jnp.array([1.0, 0.0, 0.0], r.dtype))
    return axis, angle


def angle_between(a, b):
    """Angle (rad, [0, pi]) of the rotation taking a to b (sign of either quaternion irrelevant)."""
    rel = mul(conj(a), b)
    return 2.0 * jnp.arctan2(safe_norm(rel[..., 1:]), jnp.abs(rel[..., 0]))


def slerp(a, b, t):
    """Spherical interpolation from a (t = 0) to b (t = 1) along the shorter arc; t broadcasts (...)."""
    rel = standardize(mul(conj(a), b))  # w >= 0: the short way round
    t = jnp.asarray(t)[..., None]
    return normalize(mul(a, from_rotvec(t * to_rotvec(rel))))


def yaw(q):
    """Heading (rad, (-pi, pi]): the yaw of the ZYX (yaw-pitch-roll) decomposition, as robot.quat_to_rpy."""
    w, x, y, z = (q[..., i] for i in range(4))
    return jnp.arctan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


def rotate_xy(angle, v):
    """(..., 2) horizontal vectors v turned by `angle` (rad) about z; angle broadcasts."""
    c, s = jnp.cos(angle), jnp.sin(angle)
    return jnp.stack([c * v[..., 0] - s * v[..., 1], s * v[..., 0] + c * v[..., 1]], -1)


def from_yaw(angle):
    """Rotation by `angle` (rad) about the world z axis."""
    half = 0.5 * jnp.asarray(angle)
    zero = jnp.zeros_like(half)
    return jnp.stack([jnp.cos(half), zero, zero, jnp.sin(half)], axis=-1)


def remove_heading(q):
    """q with its heading removed: from_yaw(-yaw(q)) q (roll and pitch kept, yaw 0)."""
    return mul(from_yaw(-yaw(q)), q)


def world_angular_velocity(q0, q1, dt):
    """World-frame angular velocity (rad/s) that turns q0 into q1 in dt seconds (constant rate)."""
    return to_rotvec(mul(q1, conj(q0))) / dt
