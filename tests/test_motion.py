"""Reference motion: quaternion helpers, the FT clip loader, frame_at, and the project's pace clip.

The pace clip's gait numbers are checked with C MuJoCo kinematics (qpos from frame_at, mj_kinematics,
foot sites), independently of the generator's own check.
"""

from __future__ import annotations

import json
import math

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from mjx_guidedog import motion, paths, quat, robot
from mjx_guidedog.errors import GuidedogInputError
from mjx_guidedog.motion import generate

_FRAME_AT = jax.jit(motion.frame_at)
_PAD = 64


def frame_at(clip, t):
    """jit(frame_at) with t padded to a multiple of 64 samples: one compile per clip layout."""
    t = np.atleast_1d(np.asarray(t, dtype=np.float64))
    n = len(t)
    padded = np.concatenate([t, np.zeros(-n % _PAD)])
    ref = _FRAME_AT(clip, jnp.asarray(padded))
    return jax.tree_util.tree_map(lambda x: np.asarray(x)[:n], ref)


# numpy truth (float64, independent of the jnp helpers under test)
def qz(angle):  # wxyz quaternion of a yaw rotation
    return np.array([math.cos(angle / 2), 0.0, 0.0, math.sin(angle / 2)])


def qmul(a, b):
    res = np.empty(np.broadcast_shapes(np.shape(a), np.shape(b)))
    aw, av, bw, bv = a[..., :1], a[..., 1:], b[..., :1], b[..., 1:]
    res[..., :1] = aw * bw - np.sum(av * bv, -1, keepdims=True)
    res[..., 1:] = aw * bv + bw * av + np.cross(av, bv)
    return res


def qrotvec(r):
    r = np.asarray(r, dtype=np.float64)
    a = np.linalg.norm(r, axis=-1, keepdims=True)
    return np.concatenate([np.cos(a / 2), np.sinc(a / (2 * np.pi)) / 2 * r], -1)  # sin(a/2)/a * r


def qangle(a, b):  # angle between unit quaternions (rad)
    return 2 * np.arccos(np.clip(np.abs(np.sum(np.asarray(a) * np.asarray(b), -1)), 0, 1))


def close(a, b, atol=1e-5):
    np.testing.assert_allclose(np.asarray(a), np.asarray(b), atol=atol, rtol=0)


# ----------------------------------------------------------------------------- quaternions
# Each test evaluates the helpers inside one jitted function: one compile instead of one per op.
@jax.jit
def _products(a_axis, b_axis, v):
    i, j, k = jnp.eye(4)[1], jnp.eye(4)[2], jnp.eye(4)[3]
    q = jnp.array([math.cos(math.pi / 4), 0.0, 0.0, math.sin(math.pi / 4)])
    a = quat.from_axis_angle(a_axis, 0.7)
    b = quat.from_axis_angle(b_axis, -1.2)
    return dict(ij=quat.mul(i, j), ji=quat.mul(j, i), k=k,
                rot_x=quat.rotate(q, jnp.array([1.0, 0.0, 0.0])),
                rot_inv_y=quat.rotate_inv(q, jnp.array([0.0, 1.0, 0.0])),
                rot_ab=quat.rotate(quat.mul(a, b), v), rot_a_rot_b=quat.rotate(a, quat.rotate(b, v)),
                mat=quat.to_matrix(a) @ v, rot_a=quat.rotate(a, v), a=a, b=b,
                a_conj=quat.mul(a, quat.conj(a)), c_inv=quat.mul(2 * a, quat.inverse(2 * a)))


def test_quat_products_and_rotation_hand_values():
    a_axis, b_axis = np.array([1.0, 2.0, -0.5]), np.array([0.0, 1.0, 0.0])
    r = _products(a_axis, b_axis, np.array([0.3, -0.4, 0.9]))
    close(r["ij"], r["k"])  # ij = k
    close(r["ji"], -r["k"])
    close(r["rot_x"], [0.0, 1.0, 0.0])
    close(r["rot_inv_y"], [1.0, 0.0, 0.0])
    close(r["rot_ab"], r["rot_a_rot_b"])  # b first, then a
    close(r["mat"], r["rot_a"])
    close(r["a"], qrotvec(0.7 * a_axis / np.linalg.norm(a_axis)))  # hand axis-angle formula
    close(r["b"], [math.cos(-0.6), 0.0, math.sin(-0.6), 0.0])
    close(r["a_conj"], [1, 0, 0, 0])
    close(r["c_inv"], [1, 0, 0, 0])


@jax.jit
def _rotvecs(r, tiny):
    axis_z, angle_z = quat.to_axis_angle(quat.from_axis_angle(jnp.array([0.0, 0.0, 3.0]), 0.5))
    axis_i, angle_i = quat.to_axis_angle(quat.identity())
    return dict(
        axis_z=axis_z, angle_z=angle_z, axis_i=axis_i, angle_i=angle_i,
        from_zero=quat.from_rotvec(jnp.zeros(3)), to_zero=quat.to_rotvec(quat.identity()),
        round=quat.to_rotvec(quat.from_rotvec(r)), round_neg=quat.to_rotvec(-quat.from_rotvec(r)),
        round_tiny=quat.to_rotvec(quat.from_rotvec(tiny)), fwd=quat.from_rotvec(r),
        norm_zero=quat.normalize(jnp.zeros(4)), zero_axis=quat.from_axis_angle(jnp.zeros(3), 1.0),
        # gradients stay finite at the identity / zero angle (float32)
        g1=jax.grad(lambda r: jnp.sum(quat.to_rotvec(quat.from_rotvec(r))))(jnp.zeros(3)),
        g2=jax.grad(lambda q: quat.angle_between(q, quat.identity()))(quat.identity()),
        g3=jax.grad(lambda q: jnp.sum(quat.normalize(q)))(jnp.zeros(4)),
        g4=jax.grad(lambda t: jnp.sum(quat.slerp(quat.identity(), quat.identity(), t)))(0.5),
        g5=jax.grad(lambda r: jnp.sum(quat.from_rotvec(r)))(jnp.zeros(3)),
    )


def test_quat_axis_angle_rotvec_and_identity_safety():
    r = np.array([0.3, -1.1, 0.4])
    tiny = np.array([1e-6, 0.0, -2e-6], np.float32)
    o = _rotvecs(r, tiny)
    close(o["axis_z"], [0, 0, 1])
    close(o["angle_z"], 0.5)
    close(o["axis_i"], [1, 0, 0])
    close(o["angle_i"], 0.0)
    close(o["from_zero"], [1, 0, 0, 0], atol=0)
    close(o["to_zero"], [0, 0, 0], atol=0)
    close(o["fwd"], qrotvec(r))
    close(o["round"], r)
    close(o["round_neg"], r)  # sign-invariant
    close(o["round_tiny"], tiny, atol=1e-9)
    close(o["norm_zero"], [1, 0, 0, 0], atol=0)  # zero -> identity, no NaN
    close(o["zero_axis"], [1, 0, 0, 0], atol=0)
    assert all(np.isfinite(o[g]).all() for g in ("g1", "g2", "g3", "g4", "g5"))


@jax.jit
def _angles(tilt_axis):
    q = quat.from_axis_angle(jnp.array([0.0, 1.0, 0.0]), 0.9)
    a, b = quat.from_yaw(0.2), quat.from_yaw(1.4)
    tilt = quat.from_axis_angle(tilt_axis, 0.25)
    yaws = jnp.array([-2.5, 0.0, 0.7, 3.0])
    qq = quat.mul(quat.from_yaw(yaws), tilt)
    w = jnp.array([0.1, -0.2, 0.8])
    return dict(
        same=quat.angle_between(q, q), neg=quat.angle_between(q, -q),
        right=quat.angle_between(quat.identity(), quat.from_yaw(math.pi / 2)),
        s0=quat.slerp(a, b, 0.0), s1=quat.slerp(a, b, 1.0), s_half=quat.slerp(a, b, 0.5),
        s_neg=quat.standardize(quat.slerp(a, -b, 0.25)), a=a, b=b,
        s_vec=quat.slerp(a, b, jnp.array([0.0, 0.5, 1.0])),
        yaw_tilt=quat.yaw(tilt), yaw_qq=quat.yaw(qq), yaw_removed=quat.yaw(quat.remove_heading(qq)),
        removed=quat.remove_heading(qq), removed_tilt=quat.remove_heading(tilt),
        yaw_id=quat.yaw(quat.identity()), yaw_13=quat.yaw(quat.from_yaw(1.3)),
        std=quat.standardize(jnp.array([-0.5, 0.5, -0.5, 0.5])),
        omega=quat.world_angular_velocity(tilt, quat.mul(quat.from_rotvec(w * 0.01), tilt), 0.01),
        w=w)


def test_quat_angle_slerp_yaw_heading():
    o = _angles(np.array([1.0, 0.3, 0.0]))
    close(o["same"], 0.0, atol=1e-6)
    close(o["neg"], 0.0, atol=1e-6)
    close(o["right"], math.pi / 2)
    # slerp: ends exact, midpoint halves the angle, shortest path regardless of sign
    close(o["a"], qz(0.2))
    close(o["s0"], qz(0.2))
    close(o["s1"], qz(1.4))
    close(o["s_half"], qz(0.8))
    close(o["s_neg"], qz(0.5))
    close(o["s_vec"], np.stack([qz(0.2), qz(0.8), qz(1.4)]))
    # yaw of from_yaw(y) tilt = y + yaw(tilt) (tilt about a horizontal axis); heading removal
    yaws = np.array([-2.5, 0.0, 0.7, 3.0])
    close(np.angle(np.exp(1j * (o["yaw_qq"] - yaws - o["yaw_tilt"]))), 0.0, atol=1e-5)
    close(o["yaw_removed"], 0.0, atol=1e-6)
    close(qangle(o["removed"], o["removed_tilt"]), 0.0, atol=1e-3)
    close(o["yaw_id"], 0.0, atol=0)
    close(o["yaw_13"], 1.3)
    close(o["std"], [0.5, -0.5, 0.5, -0.5])
    close(o["omega"], o["w"], atol=1e-4)  # world angular velocity from consecutive orientations


@jax.jit
def _broadcast(q, v):
    q = quat.normalize(q)
    return dict(mul=quat.mul(q, quat.identity()), rot=quat.rotate(q, v),
                rot_b=quat.rotate(q[:, :1], v), slerp=quat.slerp(q, q[::-1], jnp.full((5, 2), 0.3)),
                yaw=quat.yaw(q), angle=quat.angle_between(q, q), unit=quat.mul(q, quat.conj(q)))


def test_quat_broadcasts_over_leading_dims():
    rng = np.random.default_rng(0)
    o = _broadcast(rng.normal(size=(5, 2, 4)), rng.normal(size=(5, 2, 3)))
    assert o["mul"].shape == (5, 2, 4) and o["rot"].shape == (5, 2, 3)
    assert o["rot_b"].shape == (5, 2, 3)  # (5, 1, 4) with (5, 2, 3)
    assert o["slerp"].shape == (5, 2, 4)
    assert o["yaw"].shape == (5, 2) and o["angle"].shape == (5, 2)
    close(o["unit"], np.broadcast_to([1, 0, 0, 0], (5, 2, 4)))


# ----------------------------------------------------------------------------- loader
def _write(path, data):
    path.write_text(json.dumps(data) if not isinstance(data, str) else data)
    return path


def _motion(frames, mode="Wrap", dt=0.05, pos=True, rot=False):
    return {"LoopMode": mode, "FrameDuration": dt, "EnableCycleOffsetPosition": pos,
            "EnableCycleOffsetRotation": rot, "Frames": [list(map(float, f)) for f in frames]}


def test_loader_converts_quaternion_com_and_shift(tmp_path):
    s = math.sqrt(0.5)
    j = list(np.linspace(-1.0, 1.0, 12))
    # frame 0: yaw 90 deg written with w < 0 (x, y, z, w = 0, 0, -s, -s); frame 1: identity
    rows = [[1.0, 2.0, 0.3, 0.0, 0.0, -s, -s] + j, [1.1, 2.0, 0.3, 0.0, 0.0, 0.0, 1.0] + j]
    clip = motion.load_clip(_write(tmp_path / "m.txt", _motion(rows, mode="Clamp")))
    close(clip.root_quat[0], [s, 0, 0, s])  # wxyz, standardised
    close(clip.root_quat[1], [1, 0, 0, 0])
    cx, cy, cz = robot.TRUNK_COM
    # origin = com - R q com_offset; R(yaw 90) (cx, cy, cz) = (-cy, cx, cz)
    o0 = np.array([1.0 + cy, 2.0 - cx, 0.3 - cz])
    o1 = np.array([1.1 - cx, 2.0 - cy, 0.3 - cz])
    close(clip.root_pos[0], [0.0, 0.0, o0[2]])  # x, y shifted so frame 0 is at the origin
    close(clip.root_pos[1], [o1[0] - o0[0], o1[1] - o0[1], o1[2]])
    close(clip.joints, np.array([j, j]))
    assert clip.loop == "clamp" and clip.num_frames == 2 and motion.duration(clip) == 0.05
    # the writer is the exact inverse of the reader's conversion
    back = motion.mujoco_to_file_rows(*motion.file_rows_to_mujoco(np.array(rows)))
    close(back[:, :3], np.array(rows)[:, :3], atol=1e-6)
    close(back[:, 7:], np.array(rows)[:, 7:], atol=1e-6)


def test_loader_keeps_quaternions_on_one_hemisphere(tmp_path):
    # a 210 deg turn in 4 frames: standardising each frame alone would flip the sign mid-way
    yaws = np.radians([0.0, 70.0, 140.0, 210.0])
    rows = [[0, 0, 0.3, *qz(y)[1:], qz(y)[0]] + [0.0] * 12 for y in yaws]
    clip = motion.load_clip(_write(tmp_path / "turn.txt", _motion(rows, mode="Clamp")))
    q = np.asarray(clip.root_quat)
    assert q[0, 0] >= 0 and (np.sum(q[1:] * q[:-1], -1) > 0).all()
    close(clip.root_ang_vel[:, 2], np.radians(70.0) / 0.05, atol=1e-3)


# ----------------------------------------------------------------------------- synthetic clips
V = np.array([0.5, -0.2, 0.1])  # m/s
W = np.array([0.1, -0.2, 0.8])  # rad/s, world frame
QD = np.linspace(-2.0, 3.0, 12)  # rad/s
Q0 = np.array([0.98, 0.1, -0.15, 0.05]) / np.linalg.norm([0.98, 0.1, -0.15, 0.05])


@pytest.fixture(scope="module")
def constant_rate_clips():
    """Constant linear, angular and joint rates, 11 frames at 20 Hz, in Clamp and Wrap."""
    t = np.arange(11) * 0.05
    pos = np.array([0.3, -0.7, 0.28]) + t[:, None] * V
    q = qmul(qrotvec(t[:, None] * W), Q0)
    qj = 0.1 + t[:, None] * QD
    return {loop: motion.make_clip(pos, q, qj, 0.05, loop=loop) for loop in ("clamp", "wrap")}


def test_frame_times_exact_and_midpoints_linear(constant_rate_clips):
    clip = constant_rate_clips["clamp"]
    ts = np.arange(11) * 0.05
    ref = frame_at(clip, ts)
    close(ref.root_pos, clip.root_pos, atol=1e-6)
    close(ref.root_quat, clip.root_quat, atol=1e-6)
    close(ref.joints, clip.joints, atol=1e-6)
    close(clip.root_pos[0, :2], [0.0, 0.0], atol=0)  # x, y shifted to the origin
    mid = frame_at(clip, ts[:-1] + 0.025)
    close(mid.root_pos, 0.5 * (clip.root_pos[1:] + clip.root_pos[:-1]))
    close(mid.joints, 0.5 * (clip.joints[1:] + clip.joints[:-1]))
    # constant world angular velocity: the slerp midpoint is the constant-rate orientation
    q_mid = qmul(qrotvec((ts[:-1, None] + 0.025) * W), Q0)
    close(qangle(mid.root_quat, q_mid), 0.0, atol=1e-3)


def test_finite_difference_velocities_constant_rates(constant_rate_clips):
    t = np.linspace(0.0, 0.5, 37)
    for clip in constant_rate_clips.values():
        ref = frame_at(clip, t)
        close(ref.root_lin_vel, np.broadcast_to(V, (37, 3)))
        close(ref.root_ang_vel, np.broadcast_to(W, (37, 3)), atol=1e-4)
        close(ref.joint_vel, np.broadcast_to(QD, (37, 12)), atol=1e-4)


def test_clamp_holds_first_and_last_frame(constant_rate_clips):
    clip = constant_rate_clips["clamp"]
    ref = frame_at(clip, [-1.0, 0.5, 0.7, 30.0])
    close(ref.root_pos[0], clip.root_pos[0])
    for i in (2, 3):
        close(ref.root_pos[i], clip.root_pos[-1])
        close(ref.joints[i], clip.joints[-1])
        close(ref.root_quat[i], clip.root_quat[-1])
    for v in (ref.root_lin_vel, ref.root_ang_vel, ref.joint_vel):
        close(v[[0, 2, 3]], np.zeros((3, v.shape[-1])), atol=0)
    close(ref.root_lin_vel[1], V)  # at the last frame itself: the clip's rate


def test_wrap_position_offset_many_cycles_ahead(constant_rate_clips):
    clip = constant_rate_clips["wrap"]  # position offset on, rotation offset off
    D = motion.duration(clip)
    delta = np.array(clip.cycle_delta_pos)
    close(delta, [V[0] * D, V[1] * D, 0.0])
    t = np.array([0.0, 0.13, 0.26, 0.49])
    base = frame_at(clip, t)
    for k in (1, 3, 40):
        ref = frame_at(clip, t + k * D)
        close(ref.root_pos, np.asarray(base.root_pos) + k * delta, atol=2e-4)  # z not offset
        close(ref.joints, base.joints, atol=2e-4)
        close(ref.root_lin_vel, base.root_lin_vel, atol=1e-4)


def _arc_clip(n=13, dt=0.05, speed=0.8, turn=0.6):
    """A trunk walking an arc (constant yaw rate), last frame = next cycle's first."""
    t = np.arange(n) * dt
    omega = turn / ((n - 1) * dt)
    radius = speed / omega
    yaw = omega * t
    pos = np.stack([radius * np.sin(yaw), radius * (1 - np.cos(yaw)), np.full(n, 0.27)], -1)
    q = np.stack([qz(y) for y in yaw])
    qj = np.tile(np.sin(2 * np.pi * t / t[-1])[:, None], (1, 12))
    return t, omega, radius, motion.make_clip(pos, q, qj, dt, loop="wrap",
                                              cycle_offset_position=True,
                                              cycle_offset_rotation=True)


def test_wrap_rotation_offset_continues_the_arc():
    t, omega, radius, clip = _arc_clip()
    D = motion.duration(clip)
    close(clip.cycle_delta_yaw, 0.6)
    for k in (0, 1, 4, 15):  # 15 cycles: 9 rad of turning, past a full circle
        tt = t + k * D
        ref = frame_at(clip, tt)
        yaw = omega * tt
        circle = np.stack([radius * np.sin(yaw), radius * (1 - np.cos(yaw))], -1)
        close(ref.root_pos[:, :2], circle, atol=5e-4)
        close(qangle(ref.root_quat, np.stack([qz(y) for y in yaw])), 0, atol=2e-3)
        close(ref.root_ang_vel, np.broadcast_to([0, 0, omega], (len(t), 3)), atol=1e-4)
        # central difference of a circle: along the heading, |v| = R sin(omega dt) / dt
        heading = np.stack([np.cos(yaw), np.sin(yaw)], -1)
        close(ref.root_lin_vel[:, :2], heading * radius * np.sin(omega * 0.05) / 0.05, atol=1e-4)


def test_wrap_continuous_across_boundaries():
    for clip in (_arc_clip()[3], motion.load_default_clip()):
        D, eps = motion.duration(clip), 1e-4
        tt = np.array([[k * D - eps, k * D + eps] for k in (1, 2, 7)]).ravel()
        ref = frame_at(clip, tt)
        for name in ("root_pos", "joints", "root_lin_vel", "root_ang_vel", "joint_vel"):
            x = np.asarray(getattr(ref, name)).reshape(3, 2, -1)
            assert np.abs(x[:, 1] - x[:, 0]).max() < 0.02, name  # rates x 2e-4 s, no jump
        q = ref.root_quat.reshape(3, 2, 4)
        assert qangle(q[:, 0], q[:, 1]).max() < 1e-2


def test_frame_at_jit_vmap_and_batched_agree():
    clip = motion.load_default_clip()
    ts = 0.37 + np.array([1, 2, 10, 30]) * 0.033  # the env's future frames
    batched = frame_at(clip, ts)  # leading dims follow t
    mapped = jax.jit(jax.vmap(motion.frame_at, in_axes=(None, 0)))(clip, jnp.asarray(ts))
    for name in ("root_pos", "root_quat", "joints", "root_lin_vel", "root_ang_vel", "joint_vel"):
        a, b = getattr(batched, name), getattr(mapped, name)
        assert a.shape == b.shape and a.shape[0] == 4 and b.dtype == jnp.float32
        close(a, b, atol=1e-6)
    far = frame_at(clip, [1e3, 1e4])
    assert all(np.isfinite(x).all() for x in jax.tree_util.tree_leaves(far))


# ----------------------------------------------------------------------------- bad files
GOOD_ROW = [0.0, 0.0, 0.3, 0.0, 0.0, 0.0, 1.0] + [0.0, 0.9, -1.8] * 4


def _bad_cases():
    good = _motion([GOOD_ROW, GOOD_ROW])
    cases = {"not_json": "{ this is not json", "top_list": [1, 2, 3]}
    for key in motion.clip.REQUIRED_KEYS:
        d = dict(good)
        del d[key]
        cases[f"missing_{key}"] = d
    cases["width"] = _motion([GOOD_ROW, GOOD_ROW[:-1]])
    cases["not_list_frame"] = _motion([GOOD_ROW]) | {"Frames": [GOOD_ROW, 3.0]}
    cases["string_value"] = _motion([GOOD_ROW]) | {"Frames": [GOOD_ROW, ["a"] * 19]}
    cases["nan"] = _motion([GOOD_ROW, GOOD_ROW[:8] + [float("nan")] + GOOD_ROW[9:]])
    cases["inf"] = _motion([GOOD_ROW, GOOD_ROW[:1] + [float("inf")] + GOOD_ROW[2:]])
    cases["zero_quat"] = _motion([GOOD_ROW, GOOD_ROW[:3] + [0.0] * 4 + GOOD_ROW[7:]])
    cases["one_frame"] = _motion([GOOD_ROW])
    cases["no_frames"] = _motion([])
    cases["frames_not_list"] = good | {"Frames": "none"}
    cases["loop_mode"] = good | {"LoopMode": "Pingpong"}
    cases["dt_zero"] = good | {"FrameDuration": 0.0}
    cases["dt_negative"] = good | {"FrameDuration": -0.01}
    cases["dt_string"] = good | {"FrameDuration": "0.01"}
    cases["flag_not_bool"] = good | {"EnableCycleOffsetPosition": "yes"}
    return cases


@pytest.mark.parametrize("case", sorted(_bad_cases()))
def test_bad_motion_file_raises_naming_the_file(tmp_path, case):
    path = _write(tmp_path / f"{case}.txt", _bad_cases()[case])
    with pytest.raises(GuidedogInputError) as info:
        motion.load_clip(path)
    msg = str(info.value)
    assert str(path) in msg and "\n" not in msg and info.value.source == str(path)


def test_missing_motion_file(tmp_path):
    with pytest.raises(GuidedogInputError, match="not found"):
        motion.load_clip(tmp_path / "nope.txt")


# ----------------------------------------------------------------------------- the project clip
@pytest.fixture(scope="module")
def model_spec():
    return robot.default_robot()


@pytest.fixture(scope="module")
def pace(model_spec):
    """The committed clip sampled over two cycles (16 samples a frame) and its MuJoCo feet."""
    model, spec = model_spec
    clip = motion.load_default_clip()
    t = np.linspace(0.0, 2 * motion.duration(clip), 2 * (clip.num_frames - 1) * 16 + 1)
    ref = frame_at(clip, t)
    data = mujoco.MjData(model)
    feet = np.empty((len(t), 4, 3))
    for i in range(len(t)):
        data.qpos[:3] = ref.root_pos[i]
        data.qpos[3:7] = ref.root_quat[i]
        data.qpos[spec.qpos_adr] = ref.joints[i]
        mujoco.mj_kinematics(model, data)
        feet[i] = data.site_xpos[spec.foot_sites]
    stance = generate.stance_mask(generate.PaceParams(), t)
    return clip, t, ref, feet, stance


def test_generator_reproducible_and_equal_to_committed_file(model_spec, tmp_path):
    _, spec = model_spec
    text = generate.pace_json(spec)
    assert text == generate.pace_json(spec)  # deterministic
    committed = json.loads(motion.default_clip_path().read_text())
    fresh = json.loads(text)
    assert {k: v for k, v in fresh.items() if k != "Frames"} == \
        {k: v for k, v in committed.items() if k != "Frames"}
    close(np.array(fresh["Frames"]), np.array(committed["Frames"]), atol=2e-6)
    # the CLI writes the same file
    assert generate.main(["--out", str(tmp_path / "p.txt"), "--quiet"]) == 0
    assert (tmp_path / "p.txt").read_text() == text


def test_pace_clip_timing_speed_and_periodicity(pace):
    clip = pace[0]
    assert clip.loop == "wrap" and clip.cycle_offset_position and not clip.cycle_offset_rotation
    assert abs(clip.frame_dt - 1 / 60) < 1e-9
    assert abs(motion.duration(clip) - 0.63) <= 0.02
    assert abs(motion.forward_speed(clip) - 0.9) <= 0.045
    close(clip.joints[-1], clip.joints[0], atol=1e-6)
    close(clip.root_pos[-1, 1:], clip.root_pos[0, 1:], atol=1e-6)


def test_pace_feet_through_mujoco_kinematics(pace, model_spec):
    clip, t, ref, feet, stance = pace
    height = feet[..., 2] - robot.FOOT_RADIUS  # sphere bottom above z = 0
    assert np.abs(height[stance]).max() < 0.005  # stance feet on the ground
    for leg in range(4):
        edges = np.diff(np.concatenate([[0], stance[:, leg].astype(int), [0]]))
        runs = list(zip(np.where(edges == 1)[0], np.where(edges == -1)[0]))
        assert len(runs) >= 2
        for a, b in runs:  # stance: no sliding
            xy = feet[a:b, leg, :2]
            assert np.linalg.norm(xy - xy[0], axis=-1).max() < 0.01
        for a, b in zip([r[1] for r in runs[:-1]], [r[0] for r in runs[1:]]):  # full swings
            assert 0.06 <= height[a:b, leg].max() <= 0.08
    # pace: lateral pairs in phase, left and right half a cycle apart
    assert np.abs(height[:, 0] - height[:, 2]).max() < 0.003
    assert np.abs(height[:, 1] - height[:, 3]).max() < 0.003
    up_r, up_l = height[:, 0] > 0.01, height[:, 1] > 0.01
    assert not (up_r & up_l).any() and up_r.mean() > 0.3 and up_l.mean() > 0.3
    shifted = np.interp(t + motion.duration(clip) / 2, t, height[:, 1])
    close(shifted[t < t[-1] / 2], height[t < t[-1] / 2, 0], atol=0.003)


def test_pace_joint_limits_trunk_height_and_attitude(pace, model_spec):
    _, spec = model_spec
    clip, t, ref, feet, stance = pace
    q = np.asarray(ref.joints)
    assert (q - spec.lower).min() > 0.1 and (spec.upper - q).min() > 0.1
    assert np.abs(np.asarray(ref.joint_vel)).max() < 16.0  # motor velocity limit (rad/s)
    z = np.asarray(ref.root_pos[:, 2])
    assert 0.27 <= z.min() and z.max() <= 0.29
    w, x, y, zq = np.asarray(ref.root_quat, dtype=np.float64).T
    roll = np.arctan2(2 * (w * x + y * zq), 1 - 2 * (x * x + y * y))
    pitch = np.arcsin(np.clip(2 * (w * y - zq * x), -1, 1))
    assert max(np.abs(roll).max(), np.abs(pitch).max()) < math.radians(5)
    assert np.abs(np.asarray(ref.root_pos[:, 1])).max() < 0.05  # lateral sway (4 cm, see generate.py)


def test_original_ft_pace_clip_speed():
    shared = paths.shared_data_dir()
    path = shared / "motions" / "pace.txt" if shared else None
    if path is None or not path.is_file():
        pytest.skip("FT's pace.txt not available in ../shared/data/motions")
    clip = motion.load_clip(path)
    assert clip.num_frames == 39 and clip.loop == "wrap"
    assert abs(motion.forward_speed(clip) - 0.895) <= 0.05 * 0.895
    assert abs(motion.duration(clip) - 0.6335) < 1e-3
    ref = frame_at(clip, np.linspace(0.0, 3.0, 50))
    assert all(np.isfinite(x).all() for x in jax.tree_util.tree_leaves(ref))
