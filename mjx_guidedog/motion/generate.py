"""The project's own forward pace reference clip for the A1 + harness model, made kinematically.

PAPER and FT imitate a retargeted dog pace (REFERENCE §6: about 0.895 m/s, 0.633 s cycle, toes
lifting 6-8 cm). That clip belongs to FT's A1 and is not redistributable, so the project generates
its own with the same gait numbers for its own model:

  * pace: the lateral pairs move together (FR with RR, FL with RL), the pairs half a cycle apart,
    duty factor 0.5;
  * trunk: constant forward speed, constant height, level (no roll, pitch or yaw), a small lateral
    sway toward the stance side (y = -sway sin(2 pi phase), right pair in stance for phase < 0.5);
  * feet (sphere centres, world frame): in stance fixed on the ground (z = foot radius) under the
    hip at mid-stance; in swing the forward motion is a minimum-jerk profile 10u^3 - 15u^4 + 6u^5 over
    one stride (zero velocity and acceleration at lift-off and touch-down) and the lift is
    swing_height * 16 u^2 (1 - u)^2 (zero vertical velocity at both ends, apex at mid-swing);
  * joints: `robot.leg_ik` of the feet in the trunk frame.

Everything is periodic, so the last frame equals the first (joints) shifted by speed x duration (x).
The clip is written in the FT file format (root = trunk COM, quaternion x, y, z, w), Wrap, position
cycle offset on:

    python -m mjx_guidedog.motion.generate --out mjx_guidedog/data/motions/pace_a1h.txt

`pace_metrics` checks a clip with C MuJoCo kinematics (qpos from `frame_at`, mj_kinematics, foot
sites): the truth that the tests use too.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from typing import NamedTuple

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from .. import robot
from ..errors import cli_main
from . import clip as clip_lib


@dataclasses.dataclass(frozen=True)
class PaceParams:
    """Gait numbers of the generated pace (defaults: REFERENCE §6 values, our model's height)."""

    speed: float = 0.9  # m/s forward (FT clip: 0.895)
    num_frames: int = 39  # frames of one cycle including the closing frame (= next cycle's first)
    frame_dt: float = 1.0 / 60.0  # s; cycle = 38 / 60 = 0.6333 s (FT clip: 0.6335 s)
    duty: float = 0.5  # stance fraction of the cycle
    # Trunk origin above the ground (m). Above the default stance (0.2686 m), as FT's clip is above
    # its A1's, so the knee stays >= 8 cm above the ground when a foot lands 14 cm ahead of its hip.
    trunk_height: float = 0.28
    swing_height: float = 0.07  # swing apex of the foot-sphere bottom above the ground (m)
    # Lateral trunk sway toward the stance side (m). A pace stands on one side's two feet at a time
    # (feet at y = +-0.13 m); a lateral inverted pendulum (h = 0.28 m, omega = sqrt(g/h) = 5.9 /s)
    # whose support switches sides every half cycle (T/2 = 0.317 s) has the symmetric periodic orbit
    # y_mid = -w + w / cosh(omega T/4): 4 cm toward the stance feet at mid-stance. With this sway
    # the open-loop replay of the clip falls less early (experiments/sim_dt_stability.md).
    sway: float = 0.04
    foot_x_offset: float = 0.0  # stance foot ahead of the hip at mid-stance (m)
    foot_y_offset: float = 0.0  # stance foot outward of the hip + thigh offset (m)
    right_touchdown: float = 0.0  # cycle phase at which FR and RR touch down
    left_touchdown: float = 0.5  # cycle phase at which FL and RL touch down

    @property
    def cycle(self) -> float:
        return (self.num_frames - 1) * self.frame_dt

    @property
    def touchdown_phase(self) -> np.ndarray:
        """(4,) touch-down phase per leg, FR, FL, RR, RL."""
        r, l = self.right_touchdown, self.left_touchdown
        return np.array([r, l, r, l])


class PaceMotion(NamedTuple):
    """One cycle of the generated pace at the frame times (MuJoCo conventions)."""

    t: np.ndarray  # (N,) s
    root_pos: np.ndarray  # (N, 3) trunk origin (m)
    root_quat: np.ndarray  # (N, 4) w, x, y, z
    joints: np.ndarray  # (N, 12) rad
    feet: np.ndarray  # (N, 4, 3) prescribed foot-sphere centres, world (m)
    stance: np.ndarray  # (N, 4) bool


def gait_phase(params: PaceParams, t) -> tuple[np.ndarray, np.ndarray]:
    """Phase since the last touch-down (..., 4) in [0, 1) and the stance mask (..., 4) at times t (s)."""
    phase = np.asarray(t, dtype=np.float64)[..., None] / params.cycle - params.touchdown_phase
    # round away float noise so that frame times land exactly on phase boundaries
    phase = np.mod(np.round(phase, 12), 1.0)
    return phase, phase < params.duty


def stance_mask(params: PaceParams, t) -> np.ndarray:
    """(..., 4) True where a leg is scheduled in stance at time t (s)."""
    return gait_phase(params, t)[1]


def trunk_trajectory(params: PaceParams, t) -> tuple[np.ndarray, np.ndarray]:
    """Trunk origin (..., 3) and orientation (..., 4, level: identity) at times t (s)."""
    t = np.asarray(t, dtype=np.float64)
    right_phase = t / params.cycle - params.right_touchdown
    y = -params.sway * np.sin(2 * np.pi * right_phase)  # toward the right while the right pair stands
    pos = np.stack([params.speed * t, y, np.full_like(t, params.trunk_height)], -1)
    q = np.zeros(t.shape + (4,))
    q[..., 0] = 1.0
    return pos, q


def _min_jerk(u):
    return u ** 3 * (10.0 - 15.0 * u + 6.0 * u * u)


def foot_trajectory(spec: robot.RobotSpec, params: PaceParams, t) -> np.ndarray:
    """Prescribed foot-sphere centres in the world (..., 4, 3) at times t (s)."""
    t = np.asarray(t, dtype=np.float64)
    phase, stance = gait_phase(params, t)
    T, v, duty = params.cycle, params.speed, params.duty
    touchdown_t = t[..., None] - phase * T  # start of the current stride's stance
    # stance x: under the hip at mid-stance (trunk x = v t, level trunk)
    x_stance = v * (touchdown_t + 0.5 * duty * T) + spec.hip_pos[:, 0] + params.foot_x_offset
    u = np.clip((phase - duty) / (1.0 - duty), 0.0, 1.0)
    x = np.where(stance, x_stance, x_stance + v * T * _min_jerk(u))
    lift = params.swing_height * 16.0 * u * u * (1.0 - u) ** 2
    z = robot.FOOT_RADIUS + np.where(stance, 0.0, lift)
    side = np.sign(spec.thigh_off[:, 1])  # +1 left legs, -1 right legs
    y = spec.hip_pos[:, 1] + spec.thigh_off[:, 1] + side * params.foot_y_offset
    return np.stack([x, np.broadcast_to(y, x.shape), z], -1)


def generate_pace(spec: robot.RobotSpec, params: PaceParams = PaceParams()) -> PaceMotion:
    """One cycle of the pace at the frame times, joints by IK; the closing frame is exact."""
    t = np.arange(params.num_frames) * params.frame_dt
    root_pos, root_quat = trunk_trajectory(params, t)
    feet = foot_trajectory(spec, params, t)
    # world -> trunk frame; the trunk is level, so only a translation (kept general for roll/pitch)
    rmat = np.stack([_quat_matrix(q) for q in root_quat])
    feet_trunk = np.einsum("nji,nkj->nki", rmat, feet - root_pos[:, None, :])
    joints = robot.leg_ik(spec, feet_trunk)
    # periodicity: the closing frame is the first one moved forward by one stride
    assert np.allclose(joints[-1], joints[0], atol=1e-9), "pace not periodic in the joints"
    joints[-1] = joints[0]
    root_pos[-1] = root_pos[0] + np.array([params.speed * params.cycle, 0.0, 0.0])
    return PaceMotion(t, root_pos, root_quat, joints, feet, stance_mask(params, t))


def _quat_matrix(q: np.ndarray) -> np.ndarray:
    m = np.zeros(9)
    mujoco.mju_quat2Mat(m, np.asarray(q, dtype=np.float64))
    return m.reshape(3, 3)


COMMENT = ("Forward pace for the mjx_guidedog A1 + harness model, generated by "
           "`python -m mjx_guidedog.motion.generate` (deterministic). Frames: root = trunk COM "
           "x, y, z (m); root quaternion x, y, z, w; 12 joint angles (rad) FR, FL, RR, RL x "
           "(abduction, hip, knee).")


def pace_json(spec: robot.RobotSpec, params: PaceParams = PaceParams()) -> str:
    """The motion-file text of the generated pace."""
    m = generate_pace(spec, params)
    rows = clip_lib.mujoco_to_file_rows(m.root_pos, m.root_quat, m.joints)
    return clip_lib.motion_json(rows, params.frame_dt, loop="wrap", cycle_offset_position=True,
                                cycle_offset_rotation=False, comment=COMMENT)


# ----------------------------------------------------------------------------- MuJoCo check
def mujoco_feet(model: mujoco.MjModel, spec: robot.RobotSpec, root_pos, root_quat,
                joints) -> np.ndarray:
    """Foot-site positions (T, 4, 3) from C MuJoCo kinematics for trunk-origin poses (T, ...)."""
    data = mujoco.MjData(model)
    root_pos, root_quat, joints = (np.asarray(a, dtype=np.float64).reshape(-1, a.shape[-1])
                                   for a in (root_pos, root_quat, joints))
    out = np.empty((len(root_pos), 4, 3))
    for i in range(len(root_pos)):
        data.qpos[:3] = root_pos[i]
        data.qpos[3:7] = root_quat[i]
        data.qpos[spec.qpos_adr] = joints[i]
        mujoco.mj_kinematics(model, data)
        out[i] = data.site_xpos[spec.foot_sites]
    return out


def _stance_runs(mask: np.ndarray):
    """(start, stop) index pairs of the True runs of a 1-D mask."""
    edges = np.diff(np.concatenate([[0], mask.astype(int), [0]]))
    return list(zip(np.where(edges == 1)[0], np.where(edges == -1)[0]))


def pace_metrics(model: mujoco.MjModel, spec: robot.RobotSpec, clip: clip_lib.MotionClip,
                 params: PaceParams = PaceParams(), cycles: int = 2,
                 samples_per_frame: int = 8) -> dict:
    """Gait numbers of a clip from MuJoCo kinematics on `frame_at` samples over `cycles` cycles."""
    n = cycles * (clip.num_frames - 1) * samples_per_frame + 1
    t = np.linspace(0.0, cycles * clip_lib.duration(clip), n)
    ref = jax.jit(clip_lib.frame_at)(clip, jnp.asarray(t))
    feet = mujoco_feet(model, spec, ref.root_pos, ref.root_quat, ref.joints)
    stance = stance_mask(params, t)
    height = feet[..., 2] - robot.FOOT_RADIUS  # foot-sphere bottom above the ground
    slide, clearance = 0.0, []
    for leg in range(4):
        for a, b in _stance_runs(stance[:, leg]):
            xy = feet[a:b, leg, :2]
            slide = max(slide, float(np.linalg.norm(xy - xy[0], axis=-1).max()))
        for a, b in _stance_runs(~stance[:, leg]):
            if a > 0 and b < n:  # complete swings only
                clearance.append(float(height[a:b, leg].max()))
    q = np.asarray(ref.joints)
    rpy = np.degrees(np.asarray(robot.quat_to_rpy(ref.root_quat)))
    corr = lambda i, j: float(np.corrcoef(height[:, i], height[:, j])[0, 1])
    return {
        "speed": clip_lib.forward_speed(clip),
        "cycle": clip_lib.duration(clip),
        "clearance_min": min(clearance), "clearance_max": max(clearance),
        "max_slide": slide,
        "max_stance_error": float(np.abs(height[stance]).max()),
        "joint_min": q.min(0), "joint_max": q.max(0),
        "limit_margin": float(min((q - spec.lower).min(), (spec.upper - q).min())),
        "max_joint_speed": float(np.abs(np.asarray(ref.joint_vel)).max()),
        "trunk_z": (float(ref.root_pos[:, 2].min()), float(ref.root_pos[:, 2].max())),
        "roll_pitch_deg": (float(np.abs(rpy[:, 0]).max()), float(np.abs(rpy[:, 1]).max())),
        "corr_FR_RR": corr(0, 2), "corr_FL_RL": corr(1, 3), "corr_FR_FL": corr(0, 1),
    }


@cli_main
def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m mjx_guidedog.motion.generate",
                                 description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", required=True, help="motion file to write (FT JSON format)")
    ap.add_argument("--quiet", action="store_true", help="do not print the MuJoCo check")
    args = ap.parse_args(argv)
    model, spec = robot.default_robot()
    text = pace_json(spec)
    clip_lib.write_text_atomic(args.out, text)
    if not args.quiet:
        metrics = pace_metrics(model, spec, clip_lib.load_clip(args.out))
        print(f"wrote {args.out}")
        for k, v in metrics.items():
            print(f"  {k}: {np.round(v, 4) if isinstance(v, np.ndarray) else v}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
