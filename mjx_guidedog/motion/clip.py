"""Reference motion clips: the FT motion-file format, its validation, and `frame_at(clip, t)`.

The imitation reward and the observation (REFERENCE §3-§4, PAPER eq. 1) compare the robot with a
reference clip at the current time and at future times. This module reads the clip format of FT / MI
(REFERENCE §6), converts it to the MuJoCo conventions of this project, and turns it into a
`MotionClip` pytree that `frame_at` samples inside `jit` at any t >= 0, many cycles ahead.

File format (JSON): "LoopMode" ("Wrap" | "Clamp"), "FrameDuration" (s), "EnableCycleOffsetPosition",
"EnableCycleOffsetRotation", "Frames": rows of 19 = root x, y, z (m, the trunk COM: pybullet's base
position), root quaternion x, y, z, w, 12 joint angles (rad) FR, FL, RR, RL x (abduction, hip, knee).
Unknown keys are ignored.

Conventions after loading (what `MotionClip` holds):
  * root_pos is the trunk ORIGIN (MuJoCo's freejoint position): origin = com - R(q) TRUNK_COM;
    x, y are shifted so that frame 0 is at the origin (z kept).
  * root_quat is w, x, y, z; frame 0 has w >= 0 and each later frame lies on its predecessor's
    hemisphere (for level walking: all w >= 0).
  * The clip spans duration = (N - 1) dt; the last frame is the next cycle's first.
  * Between frames: linear interpolation of positions and joints, slerp of the orientation.
  * Velocities: per-frame central differences (the mean of the two adjacent segment slopes; at the
    wrap the neighbour comes from the adjacent cycle, in Clamp mode the end frames are one-sided),
    linearly interpolated between frames. So they are continuous in t, exact for constant rates, and
    continuous across cycle boundaries. Linear and angular root velocity are in the world frame.
  * Wrap: cycle k = floor(t / duration). With EnableCycleOffsetRotation the whole cycle is turned
    about the world z axis by k * cycle_delta_yaw (yaw(q_last) - yaw(q_first)); with
    EnableCycleOffsetPosition cycle k is translated in x, y by the sum of the (turned) per-cycle
    displacements p_last - p_first (k * delta without rotation). Clamp: before 0 and after the end the
    first / last frame is held with zero velocity.
"""

from __future__ import annotations

import json
import math
import os
import tempfile
from pathlib import Path

import jax.numpy as jnp
import numpy as np
from flax import struct

from .. import quat
from ..errors import GuidedogInputError
from ..robot import TRUNK_COM

FRAME_WIDTH = 19  # 3 root position + 4 quaternion (x, y, z, w) + 12 joints
REQUIRED_KEYS = ("LoopMode", "FrameDuration", "EnableCycleOffsetPosition",
                 "EnableCycleOffsetRotation", "Frames")
LOOP_MODES = {"Wrap": "wrap", "Clamp": "clamp"}


@struct.dataclass
class RefFrame:
    """One reference state (leading dims follow t): root pose and rates in the world frame."""

    root_pos: jnp.ndarray  # (..., 3) trunk origin, m, relative to the clip's frame-0 x, y
    root_quat: jnp.ndarray  # (..., 4) w, x, y, z
    joints: jnp.ndarray  # (..., 12) rad
    root_lin_vel: jnp.ndarray  # (..., 3) m/s, world frame
    root_ang_vel: jnp.ndarray  # (..., 3) rad/s, world frame
    joint_vel: jnp.ndarray  # (..., 12) rad/s


@struct.dataclass
class MotionClip:
    """A reference clip as jit-friendly arrays (frames in MuJoCo conventions, see module doc)."""

    root_pos: jnp.ndarray  # (N, 3) trunk origin (m); frame 0 at x = y = 0
    root_quat: jnp.ndarray  # (N, 4) w, x, y, z
    joints: jnp.ndarray  # (N, 12) rad
    root_lin_vel: jnp.ndarray  # (N, 3) m/s world, per frame (central differences)
    root_ang_vel: jnp.ndarray  # (N, 3) rad/s world, per frame
    joint_vel: jnp.ndarray  # (N, 12) rad/s, per frame
    cycle_delta_pos: jnp.ndarray  # (3,) p_last - p_first with z = 0 (m)
    cycle_delta_yaw: jnp.ndarray  # () yaw(q_last) - yaw(q_first), wrapped to (-pi, pi] (rad)
    frame_dt: float = struct.field(pytree_node=False)  # s
    num_frames: int = struct.field(pytree_node=False)
    loop: str = struct.field(pytree_node=False)  # "wrap" | "clamp"
    cycle_offset_position: bool = struct.field(pytree_node=False)
    cycle_offset_rotation: bool = struct.field(pytree_node=False)

    @property
    def duration(self) -> float:
        return duration(self)


def duration(clip: MotionClip) -> float:
    """Length of one cycle (s): (N - 1) frame_dt (the last frame is the next cycle's first)."""
    return (clip.num_frames - 1) * clip.frame_dt


def forward_speed(clip: MotionClip) -> float:
    """Mean forward (world x) speed of one cycle (m/s): x displacement of the clip / duration."""
    return float(clip.cycle_delta_pos[0]) / duration(clip)


# ----------------------------------------------------------------------------- building a clip
# Load-time math is float64 numpy (the formulas of `quat`, which is jnp for use inside jit): exact
# enough for finite differences, and no per-shape XLA compiles when a clip is read.
def _wrap_angle(a):
    return (a + np.pi) % (2 * np.pi) - np.pi


def _np_quat_matrix(q: np.ndarray) -> np.ndarray:
    w, x, y, z = (q[..., i] for i in range(4))
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
        np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
        np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
    ], -2)


def _np_yaw(q: np.ndarray) -> np.ndarray:
    w, x, y, z = (q[..., i] for i in range(4))
    return np.arctan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


def _np_world_angular_velocity(q0: np.ndarray, q1: np.ndarray, dt: float) -> np.ndarray:
    """rotvec(q1 q0^-1) / dt for unit quaternions (..., 4) -> (..., 3) rad/s, world frame."""
    w0, v0 = q0[..., :1], -q0[..., 1:]  # conjugate of q0
    w1, v1 = q1[..., :1], q1[..., 1:]
    w = w1 * w0 - np.sum(v1 * v0, -1, keepdims=True)
    v = w1 * v0 + w0 * v1 + np.cross(v1, v0)
    v = np.where(w < 0, -v, v)
    w = np.abs(w)
    s = np.linalg.norm(v, axis=-1, keepdims=True)
    angle = 2.0 * np.arctan2(s, w)
    k = np.where(s > 1e-12, angle / np.where(s > 1e-12, s, 1.0), 2.0)
    return k * v / dt


def _rot_z(angle: float, v: np.ndarray) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    out = np.array(v, dtype=np.float64, copy=True)
    out[..., 0] = c * v[..., 0] - s * v[..., 1]
    out[..., 1] = s * v[..., 0] + c * v[..., 1]
    return out


def _hemisphere_continuous(q: np.ndarray) -> np.ndarray:
    """Frame 0 standardised (w >= 0), every later frame on its predecessor's hemisphere."""
    q = q.copy()
    if q[0, 0] < 0:
        q[0] = -q[0]
    for i in range(1, len(q)):
        if np.dot(q[i], q[i - 1]) < 0:
            q[i] = -q[i]
    return q


def make_clip(root_pos, root_quat, joints, frame_dt: float, loop: str = "wrap",
              cycle_offset_position: bool = True, cycle_offset_rotation: bool = False) -> MotionClip:
    """Clip from frames already in MuJoCo conventions (trunk-origin positions, w, x, y, z quats).

    Normalises the quaternions, makes them hemisphere-continuous, shifts x, y so that frame 0 is at
    the origin and computes the per-frame velocities. Inputs are validated by `load_clip`; here only
    shapes are asserted (this is the library entry for synthetic clips).
    """
    pos = np.array(root_pos, dtype=np.float64)
    q = np.array(root_quat, dtype=np.float64)
    qj = np.array(joints, dtype=np.float64)
    n = len(pos)
    assert pos.shape == (n, 3) and q.shape == (n, 4) and qj.shape == (n, 12) and n >= 2
    assert loop in ("wrap", "clamp") and frame_dt > 0
    q = _hemisphere_continuous(q / np.linalg.norm(q, axis=-1, keepdims=True))
    pos[:, :2] -= pos[0, :2]

    delta_pos = pos[-1] - pos[0]
    delta_pos[2] = 0.0
    yaws = _np_yaw(q)
    delta_yaw = float(_wrap_angle(yaws[-1] - yaws[0]))

    # Segment slopes (the derivative of the interpolation on each of the N - 1 segments).
    seg_v = np.diff(pos, axis=0) / frame_dt
    seg_w = _np_world_angular_velocity(q[:-1], q[1:], frame_dt)
    seg_qd = np.diff(qj, axis=0) / frame_dt
    v, w, qd = np.empty((n, 3)), np.empty((n, 3)), np.empty((n, 12))
    v[1:-1] = 0.5 * (seg_v[:-1] + seg_v[1:])
    w[1:-1] = 0.5 * (seg_w[:-1] + seg_w[1:])
    qd[1:-1] = 0.5 * (seg_qd[:-1] + seg_qd[1:])
    if loop == "wrap":
        # Frame 0 of cycle k+1 is frame N-1 of cycle k: its left neighbour segment is the last one,
        # seen from cycle 0 (turned back by the cycle yaw when the rotation offset is on).
        back = -delta_yaw if cycle_offset_rotation else 0.0
        v[0] = 0.5 * (_rot_z(back, seg_v[-1]) + seg_v[0])
        w[0] = 0.5 * (_rot_z(back, seg_w[-1]) + seg_w[0])
        qd[0] = qd[-1] = 0.5 * (seg_qd[-1] + seg_qd[0])
        v[-1] = _rot_z(-back, v[0])
        w[-1] = _rot_z(-back, w[0])
    else:
        v[0], w[0], qd[0] = seg_v[0], seg_w[0], seg_qd[0]
        v[-1], w[-1], qd[-1] = seg_v[-1], seg_w[-1], seg_qd[-1]

    f32 = lambda a: jnp.asarray(a, dtype=jnp.float32)
    return MotionClip(
        root_pos=f32(pos), root_quat=f32(q), joints=f32(qj), root_lin_vel=f32(v),
        root_ang_vel=f32(w), joint_vel=f32(qd), cycle_delta_pos=f32(delta_pos),
        cycle_delta_yaw=f32(delta_yaw), frame_dt=float(frame_dt), num_frames=int(n), loop=loop,
        cycle_offset_position=bool(cycle_offset_position),
        cycle_offset_rotation=bool(cycle_offset_rotation))


def file_rows_to_mujoco(rows: np.ndarray):
    """(N, 19) file rows -> (trunk-origin positions (N, 3), w, x, y, z quats (N, 4), joints (N, 12)).

    Positions are not shifted here (`make_clip` does that); quaternions are normalised.
    """
    rows = np.asarray(rows, dtype=np.float64)
    q = rows[:, [6, 3, 4, 5]]
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    rot = _np_quat_matrix(q)
    origin = rows[:, :3] - rot @ TRUNK_COM
    return origin, q, rows[:, 7:]


def mujoco_to_file_rows(root_pos, root_quat, joints) -> np.ndarray:
    """Inverse of `file_rows_to_mujoco`: trunk origin + wxyz -> (N, 19) rows (COM, xyzw, joints)."""
    q = np.asarray(root_quat, dtype=np.float64)
    rot = _np_quat_matrix(q)
    com = np.asarray(root_pos, dtype=np.float64) + rot @ TRUNK_COM
    return np.concatenate([com, q[:, [1, 2, 3, 0]], np.asarray(joints, dtype=np.float64)], axis=1)


# ----------------------------------------------------------------------------- reading / writing
def _problem(path, msg: str):
    return GuidedogInputError(path, f"bad motion file: {msg}")


def parse_motion(data, path="<motion>") -> MotionClip:
    """Validate a decoded motion-file JSON object and build its clip (errors name `path`)."""
    if not isinstance(data, dict):
        raise _problem(path, f"expected a JSON object at the top level, got {type(data).__name__}")
    for key in REQUIRED_KEYS:
        if key not in data:
            raise _problem(path, f"missing key {key!r}")
    mode = data["LoopMode"]
    if mode not in LOOP_MODES:
        raise _problem(path, f"LoopMode must be 'Wrap' or 'Clamp', got {mode!r}")
    dt = data["FrameDuration"]
    if isinstance(dt, bool) or not isinstance(dt, (int, float)) or not math.isfinite(dt) or dt <= 0:
        raise _problem(path, f"FrameDuration must be a positive number of seconds, got {dt!r}")
    flags = {}
    for key in ("EnableCycleOffsetPosition", "EnableCycleOffsetRotation"):
        if not isinstance(data[key], bool):
            raise _problem(path, f"{key} must be true or false, got {data[key]!r}")
        flags[key] = data[key]
    frames = data["Frames"]
    if not isinstance(frames, list):
        raise _problem(path, "Frames must be a list of frames")
    if len(frames) < 2:
        raise _problem(path, f"needs at least 2 frames, has {len(frames)}")
    for i, row in enumerate(frames):
        if not isinstance(row, list) or len(row) != FRAME_WIDTH:
            width = len(row) if isinstance(row, list) else type(row).__name__
            raise _problem(path, f"frame {i} has {width} values, expected {FRAME_WIDTH}")
        if not all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in row):
            raise _problem(path, f"frame {i} has a value that is not a number")
    rows = np.array(frames, dtype=np.float64)
    bad = ~np.isfinite(rows)
    if bad.any():
        i, j = np.argwhere(bad)[0]
        raise _problem(path, f"frame {i} value {j} is not finite ({rows[i, j]})")
    qn = np.linalg.norm(rows[:, 3:7], axis=-1)
    if (qn < 1e-6).any():
        raise _problem(path, f"frame {int(np.argmax(qn < 1e-6))} has a zero quaternion")
    origin, q, qj = file_rows_to_mujoco(rows)
    return make_clip(origin, q, qj, float(dt), loop=LOOP_MODES[mode],
                     cycle_offset_position=flags["EnableCycleOffsetPosition"],
                     cycle_offset_rotation=flags["EnableCycleOffsetRotation"])


def load_clip(path: str | os.PathLike) -> MotionClip:
    """Read and validate a motion file; any problem raises GuidedogInputError naming the file."""
    path = Path(path)
    if not path.is_file():
        raise GuidedogInputError(path, "motion file not found")
    try:
        data = json.loads(path.read_text())
    except UnicodeDecodeError as e:
        raise _problem(path, f"not a text file ({e.reason})") from e
    except json.JSONDecodeError as e:
        raise _problem(path, f"not valid JSON ({e.msg} at line {e.lineno} column {e.colno})") from e
    return parse_motion(data, path)


def motion_json(rows: np.ndarray, frame_dt: float, loop: str = "wrap",
                cycle_offset_position: bool = True, cycle_offset_rotation: bool = False,
                comment: str | None = None, decimals: int = 6) -> str:
    """Text of a motion file in FT's layout (one frame a line) for (N, 19) file rows."""
    head = [] if comment is None else [f'"Comment": {json.dumps(comment)},']
    head += [f'"LoopMode": "{loop.capitalize()}",',
             f'"FrameDuration": {float(frame_dt)!r},',
             f'"EnableCycleOffsetPosition": {json.dumps(bool(cycle_offset_position))},',
             f'"EnableCycleOffsetRotation": {json.dumps(bool(cycle_offset_rotation))},']
    fmt = lambda x: f"{x:.{decimals}f}".replace("-0." + "0" * decimals, "0." + "0" * decimals)
    lines = ["  [" + ", ".join(fmt(x) for x in row) + "]" for row in np.asarray(rows)]
    return "{\n" + "\n".join(head) + '\n\n"Frames":\n[\n' + ",\n".join(lines) + "\n]\n}\n"


def write_text_atomic(path: str | os.PathLike, text: str) -> None:
    """Write `text` to `path` via a temporary file in the same folder and a rename."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "w") as f:
            f.write(text)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


# ----------------------------------------------------------------------------- sampling
def _cycle_offset_xy(delta_xy, delta_yaw, k):
    """Sum_{i=0}^{k-1} Rz(i delta_yaw) delta_xy for (real-valued) cycle counts k (...) -> (..., 2).

    Closed form of the geometric series: |sum| = sin(k a / 2) / sin(a / 2), turned by (k - 1) a / 2;
    it tends to k delta as a -> 0.
    """
    half = 0.5 * delta_yaw
    s = jnp.sin(half)
    small = jnp.abs(s) < 1e-6
    mag = jnp.where(small, k, jnp.sin(k * half) / jnp.where(small, 1.0, s))
    phi = (k - 1.0) * half
    c, sn = jnp.cos(phi), jnp.sin(phi)
    x = c * delta_xy[0] - sn * delta_xy[1]
    y = sn * delta_xy[0] + c * delta_xy[1]
    return mag[..., None] * jnp.stack([x, y], -1)


def frame_at(clip: MotionClip, t) -> RefFrame:
    """The reference at time(s) t (s since the clip start, any shape); jittable and vmappable.

    Positions are relative to the clip's frame 0 at x = y = 0 (the caller re-anchors them).
    """
    t = jnp.asarray(t, dtype=jnp.float32)
    n, dt, length = clip.num_frames, clip.frame_dt, duration(clip)
    if clip.loop == "wrap":
        cycle = jnp.floor(t / length)
        tau = t - cycle * length
        moving = jnp.ones_like(t, dtype=bool)
    else:
        cycle = jnp.zeros_like(t)
        tau = jnp.clip(t, 0.0, length)
        moving = (t >= 0.0) & (t <= length)
    f = tau / dt
    f_round = jnp.round(f)
    f = jnp.where(jnp.abs(f - f_round) < 1e-4, f_round, f)  # exact frames despite float32 rounding
    f = jnp.clip(f, 0.0, n - 1.0)
    i0 = jnp.clip(jnp.floor(f).astype(jnp.int32), 0, n - 2)
    i1 = i0 + 1
    a = (f - i0)[..., None]
    lerp = lambda x: x[i0] + a * (x[i1] - x[i0])
    still = moving[..., None]

    pos = lerp(clip.root_pos)
    rot = quat.slerp(clip.root_quat[i0], clip.root_quat[i1], a[..., 0])
    lin_vel = jnp.where(still, lerp(clip.root_lin_vel), 0.0)
    ang_vel = jnp.where(still, lerp(clip.root_ang_vel), 0.0)
    joint_vel = jnp.where(still, lerp(clip.joint_vel), 0.0)

    if clip.loop == "wrap":
        if clip.cycle_offset_rotation:
            turn = quat.from_yaw(cycle * clip.cycle_delta_yaw)
            pos = quat.rotate(turn, pos)
            rot = quat.mul(turn, rot)
            lin_vel = quat.rotate(turn, lin_vel)
            ang_vel = quat.rotate(turn, ang_vel)
            if clip.cycle_offset_position:
                off = _cycle_offset_xy(clip.cycle_delta_pos[:2], clip.cycle_delta_yaw, cycle)
                pos = pos + jnp.concatenate([off, jnp.zeros_like(off[..., :1])], -1)
        elif clip.cycle_offset_position:
            pos = pos + cycle[..., None] * clip.cycle_delta_pos
    return RefFrame(root_pos=pos, root_quat=rot, joints=lerp(clip.joints), root_lin_vel=lin_vel,
                    root_ang_vel=ang_vel, joint_vel=joint_vel)
