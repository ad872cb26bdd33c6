"""The left-right mirror of the base observation and action (mjx_guidedog/mirror.py)."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from mjx_guidedog import mirror, motion, robot
from mjx_guidedog import quat as Q
from mjx_guidedog.env.guidedog import BASE_OBS_DIM, FUTURE_STEPS

S = np.diag([1.0, -1.0, 1.0])  # reflection across the x-z plane


def test_involution_and_blend():
    rng = np.random.default_rng(0)
    obs = jnp.asarray(rng.normal(size=(5, BASE_OBS_DIM + 3)), jnp.float32)
    m = mirror.mirror_obs(obs)
    assert m.shape == (5, BASE_OBS_DIM)
    np.testing.assert_allclose(mirror.mirror_obs(m), obs[:, :BASE_OBS_DIM], atol=0)
    assert not np.allclose(m, obs[:, :BASE_OBS_DIM])
    a = jnp.asarray(rng.uniform(-1, 1, (5, 12)), jnp.float32)
    np.testing.assert_allclose(mirror.mirror_action(mirror.mirror_action(a)), a, atol=0)
    b = jnp.asarray(rng.uniform(-1, 1, (5, 12)), jnp.float32)
    np.testing.assert_allclose(mirror.blend(a, b, jnp.zeros(5)), a, atol=1e-7)
    np.testing.assert_allclose(mirror.blend(a, b, jnp.ones(5)), b, atol=1e-7)
    np.testing.assert_allclose(mirror.blend(a, b, jnp.full(5, 0.5)), (a + b) / 2, atol=1e-6)


def test_joint_mirror_matches_the_a1_kinematics(robot_model):
    """Mirrored joint angles put each foot where the other side's foot was, reflected."""
    _, spec = robot_model
    rng = np.random.default_rng(1)
    q = robot.DEFAULT_POSE + rng.uniform(-0.4, 0.4, (6, 12))
    feet = np.asarray(robot.foot_positions(spec, jnp.asarray(q)))
    feet_m = np.asarray(robot.foot_positions(spec, mirror.mirror_action(jnp.asarray(q))))
    np.testing.assert_allclose(feet_m[:, [1, 0, 3, 2]], feet @ S, atol=1e-5)


def test_pose_mirror_reflects_rotations_and_imu(robot_model):
    """mirror_qpos's quaternion is S R S, and the env's IMU reading (roll, pitch) of the mirrored
    pose is the mirror layout's (-roll, pitch)."""
    _, spec = robot_model
    rng = np.random.default_rng(2)
    qadr = np.asarray(spec.qpos_adr)
    for _ in range(5):
        quat = Q.normalize(jnp.asarray(rng.normal(size=4), jnp.float32) * jnp.asarray([3.0, 1, 1, 1]))
        qpos = jnp.zeros(19).at[0:3].set(jnp.asarray(rng.normal(size=3))).at[3:7].set(quat)
        qpos = qpos.at[qadr].set(jnp.asarray(robot.DEFAULT_POSE + rng.uniform(-0.3, 0.3, 12), jnp.float32))
        qm = mirror.mirror_qpos(qpos, qadr)
        np.testing.assert_allclose(np.asarray(qm[0:3]), np.asarray(qpos[0:3]) @ S, atol=1e-6)
        np.testing.assert_allclose(np.asarray(Q.to_matrix(qm[3:7])), S @ np.asarray(Q.to_matrix(quat)) @ S, atol=1e-5)
        rpy, rpy_m = np.asarray(robot.quat_to_rpy(quat)), np.asarray(robot.quat_to_rpy(qm[3:7]))
        np.testing.assert_allclose(rpy_m[:2], rpy[:2] * mirror.IMU_SIGN[:2], atol=1e-5)
        np.testing.assert_allclose(np.asarray(qm[qadr]), np.asarray(mirror.mirror_action(qpos[qadr])), atol=0)


def test_reference_frames_mirror_to_half_a_stride_later(plain_env):
    """The pace clip is left-right symmetric half a stride apart, so the observation's reference
    frames at clip time t, mirrored, are those at t + T/2: this checks the frame layout (relative
    position, heading-free quaternion, joints) against the env's own reference."""
    env = plain_env[0]
    T, dt = env.clip_duration, env.ctrl_dt

    def frames(t):  # GuideDogEnv._obs' frame block for a robot on the clip's heading (0)
        ts = t + jnp.asarray(FUTURE_STEPS, jnp.float32) * dt
        fut, now = motion.frame_at(env.clip, ts), motion.frame_at(env.clip, jnp.asarray(t))
        rot = Q.standardize(fut.root_quat)
        return jnp.concatenate([fut.root_pos - now.root_pos, rot, fut.joints], -1).reshape(-1)

    for t in (0.05, 0.2, 0.41):
        obs = jnp.zeros(BASE_OBS_DIM).at[BASE_OBS_DIM - 76:].set(frames(t))
        got = mirror.mirror_obs(obs)[BASE_OBS_DIM - 76:]
        np.testing.assert_allclose(np.asarray(got), np.asarray(frames(t + T / 2)), atol=2e-3)
        assert float(jnp.max(jnp.abs(frames(t) - frames(t + T / 2)))) > 0.05  # not trivially equal


def test_extras_layout_and_the_trainers_normalised_mirror():
    """The command one-hot's twists swap, P(human) stays; the trainer's map on normalised
    observations is normalise(mirror(raw)) under a normaliser whose statistics are not symmetric."""
    from mjx_guidedog.agents import normalizer as nz
    from mjx_guidedog.env import EnvConfig, ObsConfig
    from mjx_guidedog.env.perturbations import TWIST_LEFT, TWIST_RIGHT
    from mjx_guidedog.stages.offpolicy import mirror_maps

    perm, sign = mirror.obs_layout(classifier_input=True, command_input=True)
    raw = np.arange(BASE_OBS_DIM + 5, dtype=np.float32)
    m = raw[perm] * sign
    assert m[BASE_OBS_DIM] == raw[BASE_OBS_DIM]
    cmd, cmd_m = raw[BASE_OBS_DIM + 1:], m[BASE_OBS_DIM + 1:]
    assert cmd_m[TWIST_LEFT] == cmd[TWIST_RIGHT] and cmd_m[TWIST_RIGHT] == cmd[TWIST_LEFT] and cmd_m[0] == cmd[0]
    np.testing.assert_array_equal(m[:BASE_OBS_DIM], np.asarray(mirror.mirror_obs(jnp.asarray(raw))))
    rng = np.random.default_rng(3)
    cfg = EnvConfig(obs=ObsConfig(classifier_input=True, command_input=True))
    d = len(perm)
    norm = nz.NormState(mean=jnp.asarray(rng.normal(size=d), jnp.float32),
                        var=jnp.asarray(rng.uniform(0.5, 2.0, d), jnp.float32), count=jnp.ones(()))
    obs = jnp.asarray(rng.normal(size=(4, d)), jnp.float32)
    obs_fn, act_fn = mirror_maps(cfg, norm)
    np.testing.assert_allclose(np.asarray(obs_fn(nz.normalize(norm, obs))),
                               np.asarray(nz.normalize(norm, obs[:, perm] * sign)), atol=1e-5)
    assert act_fn is mirror.mirror_action


def _mirror_qvel(v, dadr):
    """Free-joint velocity (world linear, local angular) and joint rates -> the mirror image's:
    vy negated, the angular velocity (a pseudo-vector) -S w S-wise: roll and yaw rates negated."""
    out = np.array(v, copy=True)
    out[[1, 3, 5]] *= -1.0
    out[dadr] = np.asarray(mirror.mirror_action(jnp.asarray(v[dadr])))
    return out


def test_the_model_is_mirror_symmetric_but_for_the_trunk_com(robot_model):
    """With the trunk's COM offset (2.2 mm to the left, the A1's own) set to 0, the accelerations of
    the mirrored state under mirrored joint torques and a mirrored lateral force at the handle are
    the mirrored accelerations, feet on the ground included (contacts): the model and the harness
    are left-right symmetric, so a twist left and a twist right differ only through the closed
    loop (experiments/results/twist_symmetry/). With the offset they are not, by much more."""
    import mujoco

    model, spec = robot_model
    qadr, dadr = np.asarray(spec.qpos_adr), np.asarray(spec.dof_adr)
    handle = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, "handle")
    clip = motion.load_default_clip()
    rng = np.random.default_rng(3)

    def worst(m):
        d, dm, err = mujoco.MjData(m), mujoco.MjData(m), 0.0
        for t in np.linspace(0.0, motion.duration(clip), 6, endpoint=False):
            f = motion.frame_at(clip, jnp.asarray(t))
            q = np.zeros(m.nq)
            q[2], q[3:7], q[qadr] = float(f.root_pos[2]) - 0.005, np.asarray(f.root_quat), np.asarray(f.joints)
            v = np.zeros(m.nv)
            v[0:3], v[3:6], v[dadr] = np.asarray(f.root_lin_vel), rng.normal(size=3) * 0.3, np.asarray(f.joint_vel)
            tau, fy = rng.normal(size=12) * 5.0, 3.0 * rng.choice([-1.0, 1.0])
            for data, qq, vv, tt, sy in ((d, q, v, tau, 1.0), (dm, np.asarray(mirror.mirror_qpos(jnp.asarray(q), qadr)),
                                                           _mirror_qvel(v, dadr), np.asarray(mirror.mirror_action(jnp.asarray(tau))), -1.0)):
                data.qpos[:], data.qvel[:], data.qfrc_applied[:] = qq, vv, 0.0
                mujoco.mj_kinematics(m, data)
                data.qfrc_applied[dadr] = tt
                mujoco.mj_applyFT(m, data, np.array([0.0, sy * fy, 0.0]), np.zeros(3), data.site_xpos[handle].copy(),
                                  spec.trunk_body, data.qfrc_applied)
                mujoco.mj_forward(m, data)
            assert d.ncon == dm.ncon > 0
            err = max(err, float(np.abs(d.qacc - _mirror_qvel(dm.qacc, dadr)).max()))
        return err

    sym = mujoco.MjModel.from_xml_path(spec.model_path)
    trunk = mujoco.mj_name2id(sym, mujoco.mjtObj.mjOBJ_BODY, "trunk")
    assert abs(sym.body_ipos[trunk][1] - robot.TRUNK_COM[1]) < 1e-4  # the A1's offset, as modelled
    with_offset = worst(sym)
    sym.body_ipos[trunk][1] = 0.0
    without = worst(sym)
    assert without < 0.02 < 0.1 * with_offset, (without, with_offset)  # rad/s^2, m/s^2 (|qacc| ~ 100-1000)


def _symmetric_model_file(tmp_path):
    """A copy of the A1 + harness MJCF with the trunk COM offset zeroed (the model then mirrors)."""
    import shutil

    from mjx_guidedog import paths

    dst = tmp_path / "a1_mjcf"
    shutil.copytree(paths.asset_dir(), dst)
    xml = dst / "a1_harness.xml"
    text = xml.read_text()
    assert text.count('pos="0.012731 0.002186 0.000515"') == 1
    xml.write_text(text.replace('pos="0.012731 0.002186 0.000515"', 'pos="0.012731 0.0 0.000515"'))
    return str(dst / "scene.xml")


def test_the_env_mirrors_with_the_anchor_half_a_cycle_on(tmp_path):
    """The env's whole step (PD, latency, reference and its re-anchoring, the handle force, the
    observation) is mirror symmetric once the anchor moves with the mirror: episode A from start
    phase t0, re-anchored at phase 0, under a constant twist left, and episode B from t0 + T/2,
    re-anchored at phase 0.5, under twist right, B driven by the mirror of A's open-loop actions,
    see mirrored observations through a re-anchoring. With the A1's own 2.2 mm COM offset they
    part within a step (why the twist probe is run on both models, results/twist_symmetry/)."""
    import dataclasses

    import jax

    from mjx_guidedog.env import EnvConfig, GuideDogEnv
    from mjx_guidedog.env import control
    from mjx_guidedog.env.config import EpisodeConfig, PerturbConfig, RandomizationConfig

    def env(model_file, intent, anchor):
        return GuideDogEnv(EnvConfig(
            model_file=model_file, dr=RandomizationConfig(enabled=False),
            episode=dataclasses.replace(EpisodeConfig(), reference_init_prob=1.0, anchor_phase=anchor),
            perturb=PerturbConfig(mode="feedback", feedback_model="constant", feedback_force_n=(3.0, 3.0),
                                  feedback_off_s=(0.1, 0.1), feedback_on_s=(5.0, 5.0), feedback_intents=(intent,))))

    def max_errors(model_file, steps=18):  # re-anchored at 16; open-loop replay gets chaotic after ~20
        ea, eb = env(model_file, 2, 0.0), env(model_file, 3, 0.5)
        t0 = 0.1

        @jax.jit
        def run():
            sa = ea.reset(jax.random.PRNGKey(0), start_phase=t0)
            sb = eb.reset(jax.random.PRNGKey(0), start_phase=t0 + ea.clip_duration / 2)

            def body(c, _):
                sa, sb = c
                t = ea.clip_time(sa.info["env"], sa.info["steps"] + 1)
                act = control.target_to_action(motion.frame_at(ea.clip, t).joints)
                sa, sb = ea.step(sa, act), eb.step(sb, mirror.mirror_action(act))
                err = jnp.abs(mirror.mirror_obs(sa.obs) - sb.obs[:BASE_OBS_DIM]).max()
                return (sa, sb), (err, sa.info["env"].anchor.cycle, sb.info["env"].anchor.cycle,
                                  jnp.linalg.norm(sa.info["env"].handle_force))

            return jax.lax.scan(body, (sa, sb), None, steps)[1]

        return [np.asarray(x) for x in run()]

    err, cycle_a, cycle_b, force = max_errors(_symmetric_model_file(tmp_path))
    assert cycle_a[-1] > cycle_a[0] and (np.diff(cycle_a) == np.diff(cycle_b)).all()  # re-anchored, together
    assert force.max() > 2.9  # the twist acts
    assert err.max() < 2e-3, err
    err_a1, *_ = max_errors("")  # the A1's own model
    assert err_a1[:3].max() > 5.0 * err[:3].max() and err_a1.max() > 1e-2, (err_a1, err)
