"""The Unitree A1 + harness model: ids by name, default pose, limits, PD gains, leg kinematics.

Everything numeric about the robot that the environment, the motion generator and the deployment
loop share lives here (REFERENCE §1-§2). Ids are always looked up by name in the loaded MjModel, never
hard-coded, so an edited MJCF either still works or fails loudly at load time.

Leg kinematics (per leg, trunk frame, x forward / y left / z up):
    foot = hip_pos + Rx(q_abd) [ thigh_off + Ry(q_hip) ( calf_off + Ry(q_knee) foot_off ) ]
with hip_pos = (+-0.183, +-0.047, 0), thigh_off = (0, +-0.08505, 0), calf_off = foot_off = (0, 0, -0.2)
(m). The offsets are read from the model's body positions, so FK follows the MJCF.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import jax.numpy as jnp
import mujoco
import numpy as np

from . import paths
from .errors import GuidedogInputError

LEGS = ("FR", "FL", "RR", "RL")
JOINT_KINDS = ("hip", "thigh", "calf")  # abduction, hip pitch, knee
JOINT_NAMES = tuple(f"{leg}_{k}_joint" for leg in LEGS for k in JOINT_KINDS)
FOOT_SITES = tuple(f"{leg}_foot" for leg in LEGS)
NUM_JOINTS = 12

# Default standing pose [abduction, hip, knee] per leg (rad), REFERENCE §1.
DEFAULT_POSE = np.tile(np.array([0.0, 0.9, -1.8]), 4)
# PD gains (REFERENCE §2): Kp 100 N m/rad everywhere; Kd 1 (abduction), 2 (hip, knee) N m s/rad.
KP = np.full(12, 100.0)
KD = np.tile(np.array([1.0, 2.0, 2.0]), 4)
# PD torque clip (N m): FT clips at 35.5 (the motor's rated effort is 33.5).
TORQUE_LIMIT = 35.5
# Normalised action box: action a in [-1, 1] maps to q_target = default + a * box (rad), box = joint
# upper limit minus default pose (REFERENCE §2).
ACTION_BOX = np.tile(np.array([0.802851, 3.288790, 0.883702]), 4)
FOOT_RADIUS = 0.02  # m
TRUNK_COM = np.array([0.012731, 0.002186, 0.000515])  # trunk COM in the trunk frame (m)


@dataclasses.dataclass(frozen=True)
class RobotSpec:
    """Static (never traced) facts about the loaded model, looked up by name."""

    model_path: str
    qpos_adr: np.ndarray  # (12,) qpos address of each joint, joint order above
    dof_adr: np.ndarray  # (12,) qvel address of each joint
    actuator_ids: np.ndarray  # (12,) actuator driving each joint
    trunk_body: int
    harness_body: int
    handle_site: int
    imu_site: int
    foot_sites: np.ndarray  # (4,)
    foot_geoms: np.ndarray  # (4,) the colliding spheres
    foot_bodies: np.ndarray  # (4,)
    calf_bodies: np.ndarray  # (4,) the knee points (calf body origins)
    thigh_bodies: np.ndarray  # (4,)
    hip_bodies: np.ndarray  # (4,)
    leg_bodies: np.ndarray  # all hip/thigh/calf/foot bodies (domain randomisation "legs")
    floor_geom: int  # -1 if the model has no floor
    lower: np.ndarray  # (12,) joint lower limits (rad)
    upper: np.ndarray  # (12,) joint upper limits (rad)
    trunk_half_size: np.ndarray  # (3,) half extents of the trunk box (m)
    hip_pos: np.ndarray  # (4, 3) abduction joint positions in the trunk frame (m)
    thigh_off: np.ndarray  # (4, 3)
    calf_off: np.ndarray  # (4, 3)
    foot_off: np.ndarray  # (4, 3)
    robot_mass: float  # kg, without the harness
    harness_mass: float  # kg

    @property
    def default_pose(self) -> np.ndarray:
        return DEFAULT_POSE.copy()

    @property
    def standing_height(self) -> float:
        """Trunk-origin height (m) with all feet on flat ground in the default pose (FK)."""
        feet = np.asarray(foot_positions(self, DEFAULT_POSE))
        return float(-feet[:, 2].mean() + FOOT_RADIUS)


def load_model(path: str | Path | None = None) -> mujoco.MjModel:
    """Load an MJCF (default: the project's scene); a bad file raises GuidedogInputError."""
    path = Path(path) if path is not None else paths.scene_xml()
    if not path.is_file():
        raise GuidedogInputError(path, "MJCF file not found")
    try:
        return mujoco.MjModel.from_xml_path(str(path))
    except ValueError as e:  # MuJoCo's compiler error, e.g. an unknown attribute
        raise GuidedogInputError(path, f"MuJoCo could not compile it: {str(e).splitlines()[0]}") from e


def _id(model: mujoco.MjModel, kind: mujoco.mjtObj, name: str, path: str, required=True) -> int:
    i = mujoco.mj_name2id(model, kind, name)
    if i < 0 and required:
        raise GuidedogInputError(path, f"the model has no {kind.name[6:].lower()} named {name!r}")
    return int(i)


def robot_spec(model: mujoco.MjModel, path: str | Path | None = None) -> RobotSpec:
    path = str(path or paths.scene_xml())
    B, J, S, G = (mujoco.mjtObj.mjOBJ_BODY, mujoco.mjtObj.mjOBJ_JOINT, mujoco.mjtObj.mjOBJ_SITE,
                  mujoco.mjtObj.mjOBJ_GEOM)
    jids = [_id(model, J, n, path) for n in JOINT_NAMES]
    act = np.full(12, -1)
    for a in range(model.nu):
        if model.actuator_trntype[a] == mujoco.mjtTrn.mjTRN_JOINT and model.actuator_trnid[a, 0] in jids:
            act[jids.index(model.actuator_trnid[a, 0])] = a
    if (act < 0).any():
        missing = [JOINT_NAMES[i] for i in np.where(act < 0)[0]]
        raise GuidedogInputError(path, f"no actuator drives joint(s) {missing}")
    body = lambda n: _id(model, B, n, path)
    hips = np.array([body(f"{l}_hip") for l in LEGS])
    thighs = np.array([body(f"{l}_thigh") for l in LEGS])
    calves = np.array([body(f"{l}_calf") for l in LEGS])
    feet = np.array([body(f"{l}_foot") for l in LEGS])
    trunk = body("trunk")
    harness = body("harness")
    trunk_geom = _id(model, G, "trunk_box", path)
    return RobotSpec(
        model_path=path,
        qpos_adr=np.array([model.jnt_qposadr[j] for j in jids]),
        dof_adr=np.array([model.jnt_dofadr[j] for j in jids]),
        actuator_ids=act,
        trunk_body=trunk,
        harness_body=harness,
        handle_site=_id(model, S, "handle", path),
        imu_site=_id(model, S, "imu", path),
        foot_sites=np.array([_id(model, S, n, path) for n in FOOT_SITES]),
        foot_geoms=np.array([_id(model, G, n, path) for n in FOOT_SITES]),
        foot_bodies=feet,
        calf_bodies=calves,
        thigh_bodies=thighs,
        hip_bodies=hips,
        leg_bodies=np.concatenate([hips, thighs, calves, feet]),
        floor_geom=_id(model, G, "floor", path, required=False),
        lower=np.array([model.jnt_range[j, 0] for j in jids]),
        upper=np.array([model.jnt_range[j, 1] for j in jids]),
        trunk_half_size=model.geom_size[trunk_geom].copy(),
        hip_pos=model.body_pos[hips].copy(),
        thigh_off=model.body_pos[thighs].copy(),
        calf_off=model.body_pos[calves].copy(),
        foot_off=model.body_pos[feet].copy(),
        robot_mass=float(model.body_subtreemass[trunk] - model.body_mass[harness]),
        harness_mass=float(model.body_mass[harness]),
    )


_DEFAULT: tuple[mujoco.MjModel, RobotSpec] | None = None


def default_robot() -> tuple[mujoco.MjModel, RobotSpec]:
    """The project's scene model and its spec, loaded once per process."""
    global _DEFAULT
    if _DEFAULT is None:
        m = load_model()
        _DEFAULT = (m, robot_spec(m))
    return _DEFAULT


# ---------------------------------------------------------------- kinematics (numpy or jax arrays)
def _rx(a):
    c, s = jnp.cos(a), jnp.sin(a)
    o, z = jnp.ones_like(a), jnp.zeros_like(a)
    return jnp.stack([jnp.stack([o, z, z], -1), jnp.stack([z, c, -s], -1),
                      jnp.stack([z, s, c], -1)], -2)


def _ry(a):
    c, s = jnp.cos(a), jnp.sin(a)
    o, z = jnp.ones_like(a), jnp.zeros_like(a)
    return jnp.stack([jnp.stack([c, z, s], -1), jnp.stack([z, o, z], -1),
                      jnp.stack([-s, z, c], -1)], -2)


def foot_positions(spec: RobotSpec, q) -> jnp.ndarray:
    """Foot-sphere centres in the trunk frame, (..., 4, 3) m, for joint angles q (..., 12)."""
    q = jnp.asarray(q).reshape(q.shape[:-1] + (4, 3))
    abd, hip, knee = q[..., 0], q[..., 1], q[..., 2]
    mv = lambda R, v: jnp.einsum("...ij,...j->...i", R, v)
    lower = jnp.asarray(spec.calf_off) + mv(_ry(knee), jnp.asarray(spec.foot_off))
    leg = jnp.asarray(spec.thigh_off) + mv(_ry(hip), lower)
    return jnp.asarray(spec.hip_pos) + mv(_rx(abd), leg)


def leg_ik(spec: RobotSpec, feet: np.ndarray) -> np.ndarray:
    """Analytic inverse of `foot_positions` (numpy): feet (..., 4, 3) in the trunk frame -> q (..., 12).

    Knee-backward branch (knee angle negative), the A1's. Raises ValueError for unreachable targets.
    """
    feet = np.asarray(feet, dtype=np.float64)
    p = feet - spec.hip_pos  # relative to the abduction joint
    l1 = spec.thigh_off[:, 1]  # signed lateral offset (+ left legs)
    l2 = -spec.calf_off[:, 2]  # thigh length
    l3 = -spec.foot_off[:, 2]  # calf length
    y, z = p[..., 1], p[..., 2]
    r2 = y * y + z * z - l1 * l1
    if np.any(r2 <= 0):
        raise ValueError("foot target inside the abduction offset")
    r = np.sqrt(r2)  # leg length in the leg's sagittal plane (projected)
    # In the abducted frame the foot is at (x, l1, -r); Rx(abd) maps (l1, -r) to (y, z).
    abd = np.arctan2(z, y) - np.arctan2(-r, l1)
    abd = (abd + np.pi) % (2 * np.pi) - np.pi
    x = p[..., 0]
    d2 = x * x + r * r
    cos_k = (d2 - l2 * l2 - l3 * l3) / (2 * l2 * l3)
    if np.any(np.abs(cos_k) > 1):
        raise ValueError("foot target out of reach")
    knee = -np.arccos(cos_k)
    # Sagittal plane: foot (x, -r) = Ry(hip) [(0,-l2) + Ry(knee)(0,-l3)], Ry(a)(0,-L) = (-L sin a, -L cos a)
    a = -l2 - l3 * np.cos(knee)  # z-component before the hip rotation
    b = -l3 * np.sin(knee)  # x-component before the hip rotation
    # x = b cos h + a sin h ... solved: [x, -r] = [[c, s], [-s, c]] [b, a]
    hip = np.arctan2(x, -r) - np.arctan2(b, a)
    hip = (hip + np.pi) % (2 * np.pi) - np.pi
    return np.stack([abd, hip, knee], -1).reshape(feet.shape[:-2] + (12,))


def quat_to_rpy(quat) -> jnp.ndarray:
    """wxyz quaternion(s) -> roll, pitch, yaw (rad), ZYX convention."""
    w, x, y, z = quat[..., 0], quat[..., 1], quat[..., 2], quat[..., 3]
    roll = jnp.arctan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = jnp.arcsin(jnp.clip(2 * (w * y - z * x), -1.0, 1.0))
    yaw = jnp.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return jnp.stack([roll, pitch, yaw], -1)
