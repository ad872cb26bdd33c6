"""The MJX guide-dog environment: API, control pipeline, observation, rewards, termination,
perturbations, domain randomisation, physics safety, C MuJoCo agreement."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from brax.envs.wrappers.training import VmapWrapper
from mujoco import mjx

from mjx_guidedog import quat as Q
from mjx_guidedog import robot
from mjx_guidedog.env import BASE_OBS_DIM, control, perturbations
from mjx_guidedog.motion import frame_at


def _replay_action(env, state):
    """Open-loop replay: the reference joint angles of the next control step as targets."""
    t = env.clip_time(state.info["env"], state.info["steps"] + 1)
    return control.target_to_action(frame_at(env.clip, t).joints)


@pytest.fixture(scope="module")
def replay(plain_env):
    """8 envs replaying the reference open loop for 90 control steps (2.97 s), start phases spread
    evenly over one cycle."""
    env, be = plain_env
    act = jax.jit(jax.vmap(lambda s: _replay_action(env, s)))
    phases = jnp.arange(8) * env.clip_duration / 8
    s = jax.jit(jax.vmap(lambda k, p: env.reset(k, start_phase=p)))(jax.random.split(jax.random.PRNGKey(3), 8), phases)
    out = []
    for _ in range(90):
        s = be.step(s, act(s))
        out.append(jax.tree_util.tree_map(np.asarray, (s.done, s.metrics, s.info["truncation"])))
    return s, out


def test_shapes_and_pretrain_layout(plain_env, full_env):
    env, be = plain_env
    assert BASE_OBS_DIM == 160 and env.observation_size == 160 and env.action_size == 12
    s = be.reset(jax.random.PRNGKey(0))
    assert s.obs.shape == (8, 160) and s.reward.shape == (8,) and s.done.shape == (8,)
    fenv, fbe = full_env
    fs = fbe.reset(jax.random.PRNGKey(0))
    assert fs.obs.shape == (8, 165)  # + classifier output + 4-way command, appended at the end
    # the first 160 values keep the pre-training layout
    np.testing.assert_allclose(fs.obs[:, :84], s.obs[:, :84], atol=1e-5)


def test_observation_contents(plain_env):
    env, be = plain_env
    s = be.reset(jax.random.PRNGKey(1))
    o = np.asarray(s.obs[0])
    q = np.asarray(s.pipeline_state.qpos[0, env.qadr])
    # history filled with copies at reset: joint angles x3, IMU x3, last actions x3
    np.testing.assert_allclose(o[0:12], q, atol=1e-6)
    np.testing.assert_allclose(o[12:24], q, atol=1e-6)
    np.testing.assert_allclose(o[60:72], robot.DEFAULT_POSE, atol=1e-6)
    # future frames: +1 step root position relative to the current reference root is small and
    # points forward (0.9 m/s x 0.033 s); +30 steps is about 0.9 m ahead
    f1, f30 = o[84:103], o[84 + 3 * 19:84 + 4 * 19]
    assert 0.0 < f1[0] < 0.06 and abs(f1[1]) < 0.02
    assert 0.7 < f30[0] < 1.1
    assert abs(np.linalg.norm(f1[3:7]) - 1) < 1e-5 and f1[3] >= 0  # standardised quaternion


def test_perfect_tracking_gives_each_term_one(plain_env):
    env, be = plain_env
    s = jax.tree_util.tree_map(lambda x: x[0], be.reset(jax.random.PRNGKey(2)))
    ex = s.info["env"]
    t = ex.t_ref0 + 0.1
    ref = env.reference(ex, t)
    qpos = np.array(s.pipeline_state.qpos)
    qvel = np.zeros(18, np.float32)
    qpos[0:3], qpos[3:7] = ref.root_pos, ref.root_quat
    qpos[env.qadr] = ref.joints
    qvel[0:3] = ref.root_lin_vel
    qvel[3:6] = Q.rotate_inv(ref.root_quat, ref.root_ang_vel)  # free joint: body-frame omega
    qvel[env.dadr] = ref.joint_vel
    fb = ex.perturb.feedback.replace(ref_torque=jnp.ones(12), ref_height=jnp.asarray(qpos[2]))
    terms = jax.jit(env.reward_terms)(jnp.asarray(qpos), jnp.asarray(qvel), ref, jnp.ones(12), fb)
    for k, v in terms.items():
        assert float(v) == pytest.approx(1.0, abs=1e-5), k


def test_step_traces_once(plain_env):
    env, be = plain_env
    s = be.reset(jax.random.PRNGKey(4))
    a = jnp.zeros((8, 12))
    for _ in range(3):
        s = be.step(s, a)
    n = be.trace_count
    for _ in range(3):
        s = be.step(s, a)
    s = be.step(be.reset(jax.random.PRNGKey(5)), a)  # reset output has the same pytree types
    assert be.trace_count == n == 1


def test_brax_wrappers_apply(plain_env):
    env, _ = plain_env
    w = VmapWrapper(env, batch_size=2)
    s = jax.jit(w.reset)(jax.random.PRNGKey(0))
    assert s.obs.shape == (2, 160) and "steps" in s.info and "truncation" in s.info


def test_open_loop_replay_stays_up(replay, plain_env):
    """The robot replaying the clip's joints through the control pipeline stays up for 2 s at the
    median start phase, and at least half of the phases (an open-loop pace is passively unstable,
    so not at all phases: see experiments/sim_dt_stability.md); the physics never goes unstable."""
    env, _ = plain_env
    _, out = replay
    contact = np.stack([m["fail/contact"] for _, m, _ in out])  # (T, 8)
    unstable = np.stack([m["fail/unstable"] for _, m, _ in out])
    first = np.where(contact.any(0), contact.argmax(0), len(out))
    assert np.median(first) * env.ctrl_dt >= 2.0, first
    assert (first * env.ctrl_dt >= 2.0).sum() >= 4, first
    assert unstable.sum() == 0


def test_autoreset_and_time_limit(plain_env):
    env, be = plain_env
    s = be.reset(jax.random.PRNGKey(6))
    ex = s.info["env"]
    s = s.replace(info={**s.info, "steps": jnp.full(8, env.cfg.episode.max_steps - 1, jnp.int32)})
    s2 = be.step(s, jnp.zeros((8, 12)))
    assert np.all(np.asarray(s2.done) == 1) and np.all(np.asarray(s2.info["truncation"]) == 1)
    assert np.all(np.asarray(s2.info["steps"]) == 0)  # reset inside the step
    # the observation the episode ended in is kept for bootstrapping; obs is the new episode's
    assert not np.allclose(s2.info["last_obs"], s2.obs)
    assert np.all(np.asarray(s2.info["env"].step_count) == np.asarray(ex.step_count) + 1)


def test_failure_is_not_truncation(replay):
    _, out = replay
    done = np.stack([d for d, _, _ in out])
    trunc = np.stack([t for _, _, t in out])
    fell = np.stack([m["fell"] for _, m, _ in out])
    assert fell.sum() > 0 and trunc.sum() == 0
    np.testing.assert_array_equal(done, np.maximum(fell, trunc))


def test_nan_in_one_env_resets_only_that_env(plain_env):
    env, be = plain_env
    s = be.reset(jax.random.PRNGKey(7))
    a = jnp.zeros((8, 12))
    s = be.step(s, a)
    qvel = s.pipeline_state.qvel.at[3, 7].set(jnp.nan)
    s = s.replace(pipeline_state=s.pipeline_state.replace(qvel=qvel))
    s2 = be.step(s, a)
    assert float(s2.metrics["unstable"][3]) == 1 and float(s2.done[3]) == 1
    assert np.all(np.asarray(s2.metrics["unstable"])[np.arange(8) != 3] == 0)
    for leaf in jax.tree_util.tree_leaves(s2):
        if jnp.issubdtype(leaf.dtype, jnp.floating):
            assert np.all(np.isfinite(np.asarray(leaf))), "NaN leaked into the batch"
    assert np.all(np.asarray(s2.done)[np.arange(8) != 3] == 0)


def test_domain_randomisation_differs_per_env_and_episode(full_env):
    env, be = full_env
    s = be.reset(jax.random.PRNGKey(8))
    dr = s.info["env"].dr
    for x in (dr.trunk_mass_ratio, dr.leg_mass_ratio, dr.latency, dr.motor_strength[:, 0], dr.foot_friction[:, 0]):
        assert len(np.unique(np.asarray(x))) == 8
    c = env.cfg.dr
    assert np.all((np.asarray(dr.trunk_mass_ratio) >= c.trunk_mass[0]) & (np.asarray(dr.trunk_mass_ratio) <= c.trunk_mass[1]))
    assert np.all((np.asarray(dr.latency) >= 0) & (np.asarray(dr.latency) <= 0.04))
    # a new episode (auto-reset) draws again
    s = s.replace(info={**s.info, "steps": jnp.full(8, env.cfg.episode.max_steps - 1, jnp.int32)})
    s2 = be.step(s, jnp.zeros((8, 12)))
    assert not np.allclose(s2.info["env"].dr.trunk_mass_ratio, dr.trunk_mass_ratio)
    # masses reach the model: the randomised trunk mass is in body_mass
    tb = env.spec.trunk_body
    np.testing.assert_allclose(s2.info["env"].dr.body_mass[:, tb],
                               env.mj_model.body_mass[tb] * s2.info["env"].dr.trunk_mass_ratio, rtol=1e-5)


def test_perturbations_in_intervals_and_bands(full_env):
    env, be = full_env
    s = be.reset(jax.random.PRNGKey(9))
    hist = []
    for _ in range(240):  # 7.9 s
        ex = s.info["env"]  # the perturbation state a step applies is the one it starts from
        s = be.step(s, jnp.zeros((8, 12)))
        hist.append(jax.tree_util.tree_map(np.asarray, (s.metrics["handle_force"], s.metrics["push_force"],
                                                         ex.perturb.push.interval.active,
                                                         ex.perturb.gait.interval.active)))
    hf, pf, pa, ga = (np.stack(x) for x in zip(*hist))
    assert ga.any() and (~ga).any() and pa.any() and (~pa).any()  # both on and off phases occur
    assert np.all(hf[~ga] == 0) and np.all(pf[~pa] == 0)
    push_mag = pf[pa]
    gait_mag = hf[ga]
    c = env.cfg.perturb
    assert push_mag.max() <= c.push_force_n[1] + 1e-4 and push_mag.min() >= c.push_force_n[0] - 1e-4
    # magnitudes overlap: a good part of the gait force band lies inside the push band
    inside = (gait_mag >= c.push_force_n[0]) & (gait_mag <= c.push_force_n[1])
    assert inside.mean() > 0.3 and np.percentile(gait_mag, 95) < c.push_force_n[1]


def test_interval_sampler_durations():
    iv = perturbations.interval_init(jax.random.PRNGKey(0), (1.0, 1.0), 0.1)
    assert not bool(iv.active) and int(iv.timer) == 10
    step = jax.jit(lambda iv, k: perturbations.interval_step(iv, k, (0.5, 0.5), (1.0, 1.0), 0.1, True))
    actives = []
    for i in range(40):
        iv, _ = step(iv, jax.random.PRNGKey(i))
        actives.append(bool(iv.active))
    # off 10 steps, on 5, off 10, on 5, ...
    assert actives[:9] == [False] * 9 and actives[9:14] == [True] * 5 and actives[14:24] == [False] * 10


def test_feedback_intents_and_reference_torque():
    cfg = __import__("mjx_guidedog.env.config", fromlist=["PerturbConfig"]).PerturbConfig(
        mode="feedback", feedback_off_s=(0.1, 0.1), feedback_on_s=(1.0, 1.0), feedback_ramp_s=0.0)
    p = perturbations.Perturber(cfg, 0.1, None, 0.0, np.zeros(3), [1])
    ps = p.init(jax.random.PRNGKey(0), jnp.zeros(12), jnp.asarray(0.26))
    # before the force: the references follow the present; at onset they freeze
    ps = p.step(ps, jax.random.PRNGKey(1), jnp.full(12, 3.0), jnp.asarray(0.25))
    assert bool(ps.feedback.interval.active)
    frozen = np.asarray(ps.feedback.ref_torque)
    ps = p.step(ps, jax.random.PRNGKey(2), jnp.full(12, 9.0), jnp.asarray(0.20))
    np.testing.assert_allclose(ps.feedback.ref_torque, frozen)
    np.testing.assert_allclose(frozen, 3.0)
    assert float(ps.feedback.ref_height) == pytest.approx(0.25)
    f = np.asarray(p.handle_force(ps, jnp.asarray(np.pi / 2)))  # robot facing +y
    direction = np.asarray(perturbations.INTENT_DIRECTIONS[int(ps.feedback.intent)])
    expect = float(ps.feedback.magnitude) * np.array([-direction[1], direction[0], 0.0])
    np.testing.assert_allclose(f, expect, atol=1e-5)
    assert int(p.label(ps)) == 1 and np.asarray(p.command(ps)).sum() == 1


def test_feedback_intent_subset_pairs_episodes():
    """perturb.feedback_intents: a one-intent subset always draws that intent, with the same
    magnitude and timing as the other one-intent subset under the same keys (paired episodes);
    the default draws as before; a bad subset is refused."""
    from mjx_guidedog.env.config import PerturbConfig

    def run(**kw):
        cfg = PerturbConfig(mode="feedback", feedback_off_s=(0.1, 0.3), feedback_on_s=(0.2, 0.5), **kw)
        p = perturbations.Perturber(cfg, 0.1, None, 0.0, np.zeros(3), [1])
        step = jax.jit(lambda ps, k: p.step(ps, k, jnp.zeros(12), jnp.asarray(0.26)))
        ps, out = p.init(jax.random.PRNGKey(0), jnp.zeros(12), jnp.asarray(0.26)), []
        for i in range(200):
            ps = step(ps, jax.random.PRNGKey(10 + i))
            out.append((int(ps.feedback.intent), bool(ps.feedback.interval.active), float(ps.feedback.magnitude)))
        return out

    default, left, right = run(), run(feedback_intents=(2,)), run(feedback_intents=(3,))
    assert {i for i, on, _ in default if on} == {0, 1, 2, 3}
    assert {i for i, on, _ in left if on} == {2} and {i for i, on, _ in right if on} == {3}
    assert [x[1:] for x in left] == [x[1:] for x in right] == [x[1:] for x in default]
    assert {i for i, on, _ in run(feedback_intents=(0, 3)) if on} == {0, 3}
    for bad in ((), (2, 2), (4,)):
        assert "feedback_intents" in PerturbConfig(feedback_intents=bad).validate()


def test_harness_force_gives_the_expected_trunk_torque(plain_env):
    """A force at the handle site equals, in generalised forces, MuJoCo's own mj_applyFT at that
    point; the torque about the trunk is (p_handle - com) x F."""
    env, _ = plain_env
    m = env.mj_model
    d = mujoco.MjData(m)
    d.qpos[:] = env.init_qpos
    d.qpos[3:7] = [0.95, 0.05, 0.1, 0.2]
    d.qpos[3:7] /= np.linalg.norm(d.qpos[3:7])
    mujoco.mj_forward(m, d)
    root, quat = jnp.asarray(d.qpos[0:3]), jnp.asarray(d.qpos[3:7])
    handle = np.asarray(root + Q.rotate(quat, jnp.asarray(env.handle_local)))
    com = np.asarray(root + Q.rotate(quat, jnp.asarray(env.harness_com_local)))
    np.testing.assert_allclose(handle, d.site_xpos[env.spec.handle_site], atol=1e-5)
    np.testing.assert_allclose(com, d.xipos[env.spec.harness_body], atol=1e-5)
    F = np.array([20.0, -5.0, 8.0])
    w = np.asarray(perturbations.wrench_at_point(jnp.asarray(F), jnp.asarray(handle), jnp.asarray(com)))
    np.testing.assert_allclose(w[3:], np.cross(handle - com, F), rtol=1e-5)
    # MuJoCo's own point-force helper vs our wrench at the COM in xfrc_applied: same accelerations
    qfrc = np.zeros(m.nv)
    mujoco.mj_applyFT(m, d, F, np.zeros(3), d.site_xpos[env.spec.handle_site], env.spec.harness_body, qfrc)
    d.qfrc_applied[:] = qfrc
    mujoco.mj_forward(m, d)
    qacc_expected = d.qacc.copy()
    d.qfrc_applied[:] = 0
    d.xfrc_applied[env.spec.harness_body] = w
    mujoco.mj_forward(m, d)
    np.testing.assert_allclose(d.qacc, qacc_expected, rtol=1e-4, atol=1e-4)
    # the free joint's rotational generalised force is the torque about the trunk origin
    torque_origin = np.cross(handle - d.xpos[env.spec.trunk_body], F)
    R = d.xmat[env.spec.trunk_body].reshape(3, 3)
    np.testing.assert_allclose(qfrc[3:6], R.T @ torque_origin, rtol=1e-4, atol=1e-4)


def test_mjx_matches_c_mujoco_for_the_same_torques(plain_env):
    """One env, the same torque sequence for 1 s (recorded in C from PD to the default pose plus a
    0.05 rad, 1 Hz sinusoid, then replayed open loop in MJX): MJX (float32) and C MuJoCo (float64)
    agree within 2 mm in the trunk position and 0.02 rad in every joint (measured: 0.9 mm and
    0.006 rad). Open-loop torque replay amplifies rounding differences exponentially (about x10
    per 0.3 s here), so the tolerance is for this horizon and excitation."""
    env, _ = plain_env
    m = env.mj_model
    d = mujoco.MjData(m)
    d.qpos[:] = env.init_qpos
    mujoco.mj_forward(m, d)
    n = int(round(1.0 / m.opt.timestep))
    taus, qc = [], []
    for i in range(n):
        q, qd = d.qpos[env.qadr], d.qvel[env.dadr]
        tgt = robot.DEFAULT_POSE + 0.05 * np.sin(2 * np.pi * 1.0 * i * m.opt.timestep + np.arange(12))
        tau = np.clip(robot.KP * (tgt - q) - robot.KD * qd, -35.5, 35.5)
        d.ctrl[env.act] = tau
        mujoco.mj_step(m, d)
        taus.append(tau.copy())
        qc.append(d.qpos.copy())
    taus, qc = np.asarray(taus, np.float32), np.asarray(qc)
    mx = env.mx

    def sub(dx, tau):
        dx = mjx.step(mx, dx.replace(ctrl=dx.ctrl.at[env.act].set(tau)))
        return dx, dx.qpos

    _, qm = jax.jit(lambda dx, t: jax.lax.scan(sub, dx, t))(env.data0, jnp.asarray(taus))
    qm = np.asarray(qm)
    assert np.abs(qm[:, 0:3] - qc[:, 0:3]).max() < 0.002
    assert np.abs(qm[:, env.qadr] - qc[:, env.qadr]).max() < 0.02
    assert qc[:, 2].min() > 0.2  # the robot stayed standing: a meaningful comparison


def test_reference_state_initialisation():
    """episode.reference_init_prob = 1: the episode starts in the reference pose and velocities
    (feet on the ground, the anchored reference equal to the robot), so every term is ~1 at reset."""
    from mjx_guidedog.env import EnvConfig, EpisodeConfig, GuideDogEnv

    env = GuideDogEnv(EnvConfig(episode=EpisodeConfig(reference_init_prob=1.0)))
    s = jax.jit(env.reset)(jax.random.PRNGKey(0))
    ex = s.info["env"]
    ref = env.reference(ex, ex.t_ref0)
    qpos, qvel = s.pipeline_state.qpos, s.pipeline_state.qvel
    np.testing.assert_allclose(qpos[0:3], ref.root_pos, atol=1e-5)
    np.testing.assert_allclose(qpos[env.qadr], ref.joints, atol=1e-6)
    np.testing.assert_allclose(qvel[0:3], ref.root_lin_vel, atol=1e-5)
    terms = env.reward_terms(qpos, qvel, ref, ex.torque, ex.perturb.feedback)
    for k in ("pose", "joint_vel", "end_effector", "root_pose", "root_vel"):
        assert float(terms[k]) > 0.999, k
    feet_z = qpos[2] + Q.rotate(qpos[3:7], robot.foot_positions(env.spec, qpos[env.qadr]))[:, 2]
    assert float(jnp.min(feet_z)) == pytest.approx(robot.FOOT_RADIUS, abs=0.003)


def test_reference_rate_equals_the_clip_played_at_that_rate(tmp_path):
    """episode.reference_rate = (r, r) is the clip with its frames r times as fast (FrameDuration / r):
    the same observations (future frames, histories) and rewards (with the reference velocities x r)
    step by step, from the reference state at matching start phases; a range draws a rate per episode.
    The two envs are two compiled programs: after every step the second gets the first's physics
    (MJX data and the control pipeline's state), so that only the references they add can differ.
    Left to run apart, another summation order moves a foot across a contact threshold within a
    few steps (measured with the suite's XLA flags, -O0: rewards 4.5e-4 apart at the third step)."""
    import dataclasses
    import json

    from mjx_guidedog.env import EnvConfig, EpisodeConfig, GuideDogEnv
    from mjx_guidedog.errors import GuidedogInputError
    from mjx_guidedog.motion import default_clip_path
    from mjx_guidedog import config as config_lib

    r, t0 = 0.7, 0.2
    src = json.loads(open(default_clip_path()).read())
    played = tmp_path / "clip.txt"
    played.write_text(json.dumps(dict(src, FrameDuration=src["FrameDuration"] / r)))
    ep = EpisodeConfig(reference_init_prob=1.0)
    env_a = GuideDogEnv(EnvConfig(episode=dataclasses.replace(ep, reference_rate=(r, r))))
    env_b = GuideDogEnv(EnvConfig(episode=ep, motion_file=str(played)))
    sa = jax.jit(lambda k: env_a.reset(k, start_phase=t0))(jax.random.PRNGKey(0))
    sb = jax.jit(lambda k: env_b.reset(k, start_phase=t0 / r))(jax.random.PRNGKey(0))
    step_a, step_b = jax.jit(env_a.step), jax.jit(env_b.step)
    act = jax.jit(lambda s: _replay_action(env_a, s))
    physics = ("filt", "prev_target", "action_hist", "sensor_ring", "sensor_hist", "torque", "torque_last",
               "handle_force")
    resync = jax.jit(lambda b, a: b.replace(pipeline_state=a.pipeline_state, info={**b.info, "env": b.info["env"].replace(
        **{f: getattr(a.info["env"], f) for f in physics})}))
    compared = 0
    while compared < 20:  # until the open-loop replay falls (then the auto-reset phases differ)
        np.testing.assert_allclose(sa.obs, sb.obs, atol=2e-4)
        a = act(sa)
        sa, sb = step_a(sa, a), step_b(sb, a)
        assert float(sa.done) == float(sb.done)
        np.testing.assert_allclose(sa.reward, sb.reward, atol=2e-4)
        compared += 1
        if float(sa.done):
            break
        sb = resync(sb, sa)
    assert compared >= 5
    # a range: one rate per episode, inside it
    env_c = GuideDogEnv(EnvConfig(episode=EpisodeConfig(reference_rate=(0.6, 1.2))))
    rates = np.asarray(jax.vmap(env_c.reset)(jax.random.split(jax.random.PRNGKey(1), 16)).info["env"].ref_rate)
    assert rates.min() >= 0.6 and rates.max() <= 1.2 and len(np.unique(rates)) == 16
    with pytest.raises(GuidedogInputError, match="reference_rate"):
        config_lib.override(EnvConfig(), ["episode.reference_rate=[0,1]"])


def test_reference_stride_share_keeps_the_stepping_frequency_and_scales_the_stride():
    """episode.reference_stride_share: of a speed factor k, k^(1 - share) goes to the playback
    rate and k^share to the stride. share 1 at k = 0.7: the clip time advances as at rate 1, each
    joint swings 0.7 x as far about the clip's mean pose at 0.7 x the joint velocity, the root
    progresses 0.7 x as far at 0.7 x the horizontal velocity, height and orientation as recorded;
    reference-state init starts in that pose; with a turning reference too. share 0.5 splits k
    evenly; share 0 is the playback rate alone (stride 1); a command's rate is split the same way;
    the flag's range is checked."""
    import dataclasses

    from mjx_guidedog.env import EnvConfig, EpisodeConfig, GuideDogEnv
    from mjx_guidedog.errors import GuidedogInputError
    from mjx_guidedog import config as config_lib

    k, t0 = 0.7, 0.05
    ep = EpisodeConfig(reference_init_prob=1.0)
    env_1 = GuideDogEnv(EnvConfig(episode=ep))
    env_s = GuideDogEnv(EnvConfig(episode=dataclasses.replace(ep, reference_rate=(k, k), reference_stride_share=1.0)))
    s1, ss = env_1.reset(jax.random.PRNGKey(0), start_phase=t0), env_s.reset(jax.random.PRNGKey(0), start_phase=t0)
    ex1, exs = s1.info["env"], ss.info["env"]
    assert float(exs.ref_rate) == pytest.approx(1.0) and float(exs.ref_stride) == pytest.approx(k)
    assert float(ex1.ref_stride) == 1.0
    assert float(env_s.clip_time(exs, 17)) == pytest.approx(float(env_1.clip_time(ex1, 17)))
    mean = env_s.clip_mean_joints
    ts = t0 + jnp.arange(0.0, 0.6, 0.01)  # inside the first cycle (no re-anchoring)
    r1, rs = env_1.reference(ex1, ts), env_s.reference(exs, ts)
    np.testing.assert_allclose(rs.joints - mean, k * (np.asarray(r1.joints) - mean), atol=1e-5)
    np.testing.assert_allclose(rs.joint_vel, k * np.asarray(r1.joint_vel), rtol=1e-5, atol=1e-5)
    d1, ds = np.asarray(r1.root_pos[:, :2] - r1.root_pos[0, :2]), np.asarray(rs.root_pos[:, :2] - rs.root_pos[0, :2])
    np.testing.assert_allclose(ds, k * d1, atol=1e-5)
    np.testing.assert_allclose(rs.root_lin_vel[:, :2], k * np.asarray(r1.root_lin_vel[:, :2]), atol=1e-5)
    np.testing.assert_allclose(rs.root_lin_vel[:, 2], r1.root_lin_vel[:, 2], atol=1e-6)
    np.testing.assert_allclose(rs.root_pos[:, 2], r1.root_pos[:, 2], atol=1e-6)
    np.testing.assert_allclose(rs.root_quat, r1.root_quat, atol=1e-6)
    # reference-state init: the scaled pose and joint velocities
    q = np.asarray(ss.pipeline_state.qpos[env_s.qadr])
    np.testing.assert_allclose(q - mean, k * (np.asarray(s1.pipeline_state.qpos[env_1.qadr]) - mean), atol=1e-5)
    np.testing.assert_allclose(ss.pipeline_state.qvel[env_s.dadr], k * np.asarray(s1.pipeline_state.qvel[env_1.dadr]),
                               rtol=1e-5, atol=1e-5)
    # a turning reference: the scaled path bends as the clip's does (turned by the same heading)
    w = 0.4
    env_1w = GuideDogEnv(EnvConfig(episode=dataclasses.replace(ep, reference_yaw_rate=(w, w))))
    env_sw = GuideDogEnv(EnvConfig(episode=dataclasses.replace(ep, reference_yaw_rate=(w, w), reference_rate=(k, k),
                                                              reference_stride_share=1.0)))
    e1w = env_1w.reset(jax.random.PRNGKey(0), start_phase=t0).info["env"]
    esw = env_sw.reset(jax.random.PRNGKey(0), start_phase=t0).info["env"]
    r1w, rsw = env_1w.reference(e1w, ts), env_sw.reference(esw, ts)
    np.testing.assert_allclose(rsw.root_quat, r1w.root_quat, atol=1e-6)
    np.testing.assert_allclose(np.asarray(rsw.root_pos[:, :2] - rsw.root_pos[0, :2]),
                               k * np.asarray(r1w.root_pos[:, :2] - r1w.root_pos[0, :2]), atol=1e-5)
    # share 0.5: the rate and the stride each take sqrt(k); a command's rate is split likewise
    env_h = GuideDogEnv(EnvConfig(episode=dataclasses.replace(ep, reference_rate=(0.6, 1.2), reference_stride_share=0.5,
                                                             reference_command=True)))
    exh = env_h.reset(jax.random.PRNGKey(0), start_phase=t0).info["env"]
    assert float(exh.ref_rate) == 1.0 and float(exh.ref_stride) == 1.0  # commanded episodes start at 1
    exh = env_h.command_reference(exh, 3, jnp.float32(0.64), jnp.float32(0.0))
    assert float(exh.ref_rate) == pytest.approx(0.8) and float(exh.ref_stride) == pytest.approx(0.8)
    with pytest.raises(GuidedogInputError, match="reference_stride_share"):
        config_lib.override(EnvConfig(), ["episode.reference_stride_share=1.5"])


def test_reference_yaw_rate_turns_the_reference_consistently():
    """episode.reference_yaw_rate = (w, w): within a cycle the reference heading turns w rad/s
    faster than the clip's, its positions move along its (turned) velocities, the reference
    angular velocity includes w, reference-state init starts turning; w = 0 leaves the reference
    exactly as it was; a range draws one rate per episode."""
    import dataclasses

    from mjx_guidedog.env import EnvConfig, EpisodeConfig, GuideDogEnv
    from mjx_guidedog.errors import GuidedogInputError
    from mjx_guidedog import config as config_lib

    w, rate, t0 = 0.5, 0.8, 0.05
    ep = EpisodeConfig(reference_init_prob=1.0, reference_rate=(rate, rate))
    env_0 = GuideDogEnv(EnvConfig(episode=ep))
    env_w = GuideDogEnv(EnvConfig(episode=dataclasses.replace(ep, reference_yaw_rate=(w, w))))
    s0 = env_0.reset(jax.random.PRNGKey(0), start_phase=t0)
    sw = env_w.reset(jax.random.PRNGKey(0), start_phase=t0)
    ex0, exw = s0.info["env"], sw.info["env"]
    # the observation: the same histories, future frames that show the turn (heading-relative)
    hist = 3 * (12 + 4 + 12)
    np.testing.assert_array_equal(s0.obs[:hist], sw.obs[:hist])
    assert float(jnp.max(jnp.abs(s0.obs[hist:] - sw.obs[hist:]))) > 1e-3
    # reset velocities: the clip's yaw rate x rate + w, in the base frame of the reset pose
    omega_z = Q.rotate(sw.pipeline_state.qpos[3:7], sw.pipeline_state.qvel[3:6])[2]
    omega_z0 = Q.rotate(s0.pipeline_state.qpos[3:7], s0.pipeline_state.qvel[3:6])[2]
    assert float(omega_z - omega_z0) == pytest.approx(w, abs=1e-5)
    dt = 1e-3
    ts = t0 + jnp.arange(0.0, 0.5, dt)  # inside the first cycle (0.63 s of clip time)
    r0, rw = env_0.reference(ex0, ts), env_w.reference(exw, ts)
    # heading: w x the real time since the anchor (clip time / rate) on top of the clip's own
    dyaw = np.unwrap(np.asarray(Q.yaw(rw.root_quat) - Q.yaw(r0.root_quat)))
    np.testing.assert_allclose(dyaw, w * (np.asarray(ts) - t0) / rate, atol=1e-5)
    # the turned path: its finite-difference velocity (per real second) matches the reference
    # velocity (the clip's turned with the heading) as closely as the clip's own path matches its
    # velocities, to within w x the sway amplitude (~0.013 m/s)
    def mismatch(ref, path):
        fd = np.diff(np.asarray(path.root_pos)[:, :2], axis=0) / (dt / rate)
        v = np.asarray(ref.root_lin_vel)[:, :2]
        return np.max(np.linalg.norm(fd - 0.5 * (v[1:] + v[:-1]), axis=-1))

    assert mismatch(rw, rw) < mismatch(r0, r0) + 0.015  # m/s, of ~0.75 m/s
    assert mismatch(rw, r0) > 0.1  # the unturned path does not follow the turned velocities
    assert float(rw.root_ang_vel[0, 2] - r0.root_ang_vel[0, 2]) == pytest.approx(w, abs=1e-6)
    np.testing.assert_array_equal(rw.joints, r0.joints)
    # a range: one rate per episode; and the flag's error
    env_r = GuideDogEnv(EnvConfig(episode=EpisodeConfig(reference_yaw_rate=(-0.4, 0.4))))
    rates = np.asarray(jax.vmap(env_r.reset)(jax.random.split(jax.random.PRNGKey(1), 16)).info["env"].ref_yaw_rate)
    assert rates.min() >= -0.4 and rates.max() <= 0.4 and len(np.unique(rates)) == 16
    with pytest.raises(GuidedogInputError, match="reference_yaw_rate"):
        config_lib.override(EnvConfig(), ["episode.reference_yaw_rate=[0.5,-0.5]"])


def test_reference_command_equals_the_fixed_rate_reference():
    """episode.reference_command: a constant command from the first step is the episode played at
    that rate and yaw rate (the same observations and rewards; re-anchoring on the reference every
    step composes to the same path); u = 0 is the clip as recorded; a 12-entry action keeps the
    command; a command without the flag is refused."""
    import dataclasses

    from mjx_guidedog.env import EnvConfig, EpisodeConfig, GuideDogEnv

    rng = dict(reference_rate=(0.6, 1.2), reference_yaw_rate=(-0.4, 0.4))
    ep = EpisodeConfig()  # the settled default pose: the same start whatever the rate
    env_c = GuideDogEnv(EnvConfig(episode=dataclasses.replace(ep, reference_command=True, **rng)))
    rate, w = env_c.command_values(jnp.array([-0.5, 0.75]))
    assert float(rate) == pytest.approx(0.8) and float(w) == pytest.approx(0.3)
    r0, w0 = env_c.command_values(jnp.zeros(2))
    assert float(r0) == 1.0 and float(w0) == 0.0
    env_f = GuideDogEnv(EnvConfig(episode=dataclasses.replace(ep, reference_rate=(0.8, 0.8),
                                                              reference_yaw_rate=(0.3, 0.3))))
    sc = jax.jit(lambda k: env_c.reset(k, start_phase=0.1))(jax.random.PRNGKey(0))
    sf = jax.jit(lambda k: env_f.reset(k, start_phase=0.1))(jax.random.PRNGKey(0))
    assert float(sc.info["env"].ref_rate) == 1.0 and float(sc.info["env"].ref_yaw_rate) == 0.0
    step_c, step_f = jax.jit(env_c.step), jax.jit(env_f.step)
    act = jax.jit(lambda s: _replay_action(env_f, s))
    u = jnp.array([-0.5, 0.75])
    hist = 3 * (12 + 4 + 12)
    compared = 0
    for i in range(25):  # across a cycle wrap (re-anchored to the robot in both)
        a = act(sf)
        # the first command is only applied at the first step: from then on the same reference
        if i:
            np.testing.assert_allclose(sc.obs, sf.obs, atol=2e-3)
        sc = step_c(sc, jnp.concatenate([a, u]) if i < 3 else a)  # later 12-entry actions keep it
        sf = step_f(sf, a)
        assert float(sc.done) == float(sf.done)
        np.testing.assert_allclose(sc.reward, sf.reward, atol=2e-3)
        np.testing.assert_allclose(sc.obs[:hist], sf.obs[:hist], atol=1e-4)
        compared += 1
        if float(sf.done):
            break
    assert compared >= 10
    assert float(sc.info["env"].ref_rate) == pytest.approx(0.8)
    # a change of command mid-episode: the clip time and the reference (position, heading) go on
    # from where they were, then advance at the new rate and turn at the new yaw rate
    ex1 = env_c.command_reference(sc.info["env"], 5, jnp.float32(0.8), jnp.float32(0.3))
    ex2 = env_c.command_reference(ex1, 9, jnp.float32(1.2), jnp.float32(-0.2))
    t9 = env_c.clip_time(ex1, 9)
    assert float(env_c.clip_time(ex2, 9)) == pytest.approx(float(t9), abs=1e-6)
    assert float(env_c.clip_time(ex2, 12)) == pytest.approx(float(t9) + 3 * env_c.ctrl_dt * 1.2, abs=1e-5)
    before, after = env_c.reference(ex1, t9), env_c.reference(ex2, t9)
    np.testing.assert_allclose(after.root_pos, before.root_pos, atol=1e-5)
    assert float(Q.angle_between(after.root_quat, before.root_quat)) < 1e-3
    later = env_c.reference(ex2, env_c.clip_time(ex2, 12))
    turned = float(Q.yaw(later.root_quat) - Q.yaw(after.root_quat)) - float(
        Q.yaw(frame_at(env_c.clip, env_c.clip_time(ex2, 12)).root_quat) - Q.yaw(frame_at(env_c.clip, t9).root_quat))
    assert turned == pytest.approx(-0.2 * 3 * env_c.ctrl_dt, abs=1e-4)
    with pytest.raises(ValueError, match="reference_command"):
        env_f.step(sf, jnp.zeros(14))
    assert EpisodeConfig(reference_command=True, reference_rate=(1.1, 1.2)).validate() is not None


def _reference_across_the_wrap(env, step, s):
    """Step the clip's replayed actions until the next re-anchoring (at most 40 steps): (the state
    after it, the reference at that clip time under the anchor before and after it)."""
    for _ in range(40):
        ex = s.info["env"]
        s = step(s, _replay_action(env, s))
        assert not float(s.done)
        if int(s.info["env"].anchor.cycle) > int(ex.anchor.cycle):
            break
    else:
        pytest.fail("no cycle wrap in 40 steps")
    t = env.clip_time(s.info["env"], s.info["steps"])
    return s, env.reference(ex, t), env.reference(s.info["env"], t)


def test_hold_progress_keeps_the_reference_lead_along_its_heading_up_to_its_bound():
    """episode.hold_progress_max_m: at the re-anchoring the reference keeps up to the bound of its
    lead on the robot along the reference heading, and still snaps onto the robot sideways; 0 (the
    default) snaps it onto the robot. The robot is moved 0.2 m back and 0.1 m sideways before the wrap."""
    import dataclasses

    from mjx_guidedog import config as config_lib
    from mjx_guidedog.env import EnvConfig, EpisodeConfig, GuideDogEnv
    from mjx_guidedog.errors import GuidedogInputError

    for hold in (0.0, 0.05, 0.5):
        env = GuideDogEnv(EnvConfig(episode=dataclasses.replace(EpisodeConfig(), hold_progress_max_m=hold)))
        step = jax.jit(env.step)
        s = jax.jit(lambda k: env.reset(k, start_phase=0.0))(jax.random.PRNGKey(0))
        q = s.pipeline_state.qpos
        s = s.replace(pipeline_state=s.pipeline_state.replace(qpos=q.at[0].add(-0.2).at[1].add(0.1)))
        s, before, after = _reference_across_the_wrap(env, step, s)
        robot = np.asarray(s.pipeline_state.qpos[:2])
        yaw = float(Q.yaw(before.root_quat))
        along, side = np.array([np.cos(yaw), np.sin(yaw)]), np.array([-np.sin(yaw), np.cos(yaw)])
        lead = float(np.dot(np.asarray(before.root_pos[:2]) - robot, along))
        assert lead > 0.15  # the reference is well ahead of the robot that was moved back
        kept = np.asarray(after.root_pos[:2]) - robot
        assert float(np.dot(kept, along)) == pytest.approx(min(lead, hold), abs=1e-4), hold
        assert float(np.dot(kept, side)) == pytest.approx(0.0, abs=1e-4)
    with pytest.raises(GuidedogInputError, match="hold_progress_max_m must be in"):
        config_lib.override(EnvConfig(), ["episode.hold_progress_max_m=0.6"])


@pytest.mark.parametrize("yaw_rate", [0.0, 0.3])
def test_hold_heading_keeps_the_reference_heading_error_up_to_its_bound(yaw_rate):
    """episode.hold_heading_max_rad: at the cycle wrap x, y re-anchor to the robot and the heading
    keeps up to the bound of its reference-minus-robot error (also while the reference turns); 0
    snaps it onto the robot's. The robot is turned 0.2 rad off the reference before the wrap."""
    import dataclasses

    from mjx_guidedog.env import EnvConfig, EpisodeConfig, GuideDogEnv

    ep = dataclasses.replace(EpisodeConfig(), reference_yaw_rate=(yaw_rate, yaw_rate))
    for hold in (0.0, 0.05, np.pi):
        env = GuideDogEnv(EnvConfig(episode=dataclasses.replace(ep, hold_heading_max_rad=hold)))
        step = jax.jit(env.step)
        s = jax.jit(lambda k: env.reset(k, start_phase=0.0))(jax.random.PRNGKey(0))
        q = s.pipeline_state.qpos
        s = s.replace(pipeline_state=s.pipeline_state.replace(
            qpos=q.at[3:7].set(Q.mul(Q.from_yaw(jnp.float32(0.2)), q[3:7]))))
        s, before, after = _reference_across_the_wrap(env, step, s)
        new = s.info["env"]
        np.testing.assert_allclose(new.anchor.robot_xy, s.pipeline_state.qpos[:2], atol=1e-6)
        # heading error (reference minus robot) before the wrap, and what the wrap kept of it
        err = float(Q.yaw(before.root_quat) - Q.yaw(s.pipeline_state.qpos[3:7]))
        kept = float(Q.yaw(after.root_quat) - Q.yaw(s.pipeline_state.qpos[3:7]))
        assert abs(err) > 0.1  # the 0.2 rad turn is still mostly there
        assert kept == pytest.approx(np.clip(err, -hold, hold), abs=1e-4), hold
    from mjx_guidedog import config as config_lib
    from mjx_guidedog.errors import GuidedogInputError

    for bad in ("-0.1", "4"):
        with pytest.raises(GuidedogInputError, match="hold_heading_max_rad must be in"):
            config_lib.override(EnvConfig(), [f"episode.hold_heading_max_rad={bad}"])


def test_reactive_feedback_force_vanishes_when_the_robot_follows():
    from mjx_guidedog.env.config import PerturbConfig

    cfg = PerturbConfig(mode="feedback", feedback_model="reactive", feedback_off_s=(0.033, 0.033),
                        feedback_on_s=(3.0, 3.0))
    dt = 0.033
    p = perturbations.Perturber(cfg, dt, None, 0.0, np.zeros(3), [1])
    v0 = jnp.array([0.9, 0.0])  # walking forward at 0.9 m/s, heading +x
    for follow in (True, False):
        ps = p.init(jax.random.PRNGKey(0), jnp.zeros(12), jnp.asarray(0.26), jnp.zeros(2), jnp.asarray(0.0))
        pos = jnp.zeros(2)
        ps = p.step(ps, jax.random.PRNGKey(1), jnp.zeros(12), jnp.asarray(0.26), pos, v0, jnp.asarray(0.0))
        assert bool(ps.feedback.interval.active)
        intent = int(ps.feedback.intent)
        cmd = np.asarray(ps.feedback.hand_vel)
        dv = {0: [-0.4, 0], 1: [0.3, 0], 2: [0, 0.3], 3: [0, -0.3]}[intent]
        np.testing.assert_allclose(cmd, np.asarray(v0) + dv, atol=1e-6)  # the intended velocity
        vel = jnp.asarray(cmd) if follow else v0
        forces = []
        for i in range(30):
            forces.append(float(jnp.linalg.norm(p.handle_force(ps, jnp.asarray(0.0), pos, vel))))
            pos = pos + vel * dt
            ps = p.step(ps, jax.random.PRNGKey(2 + i), jnp.zeros(12), jnp.asarray(0.26), pos, vel, jnp.asarray(0.0))
        if follow:
            assert max(forces) < 1e-3
        else:  # the robot ignores the person: the spring stretches, the force grows to the cap
            assert forces[0] == pytest.approx(30.0 * np.linalg.norm(dv), rel=1e-3)
            assert forces[-1] == pytest.approx(cfg.feedback_force_n[1], rel=1e-3)
            # a curriculum's cap replaces the configured one
            assert float(jnp.linalg.norm(p.handle_force(ps, jnp.asarray(0.0), pos, vel, cap=7.5))) == pytest.approx(7.5, rel=1e-4)


def test_follow_velocity_reward_is_the_trunk_against_the_hand_while_the_person_acts():
    """reward/follow_vel of each step = exp(-|v_trunk - v_hand|^2 / scale^2) with the hand
    velocity of the feedback that acted in that step (the force's), 1 while no person acts."""
    from mjx_guidedog.env import EnvConfig, GuideDogEnv
    from mjx_guidedog.env.config import PerturbConfig, RewardConfig

    cfg = EnvConfig(perturb=PerturbConfig(mode="feedback", feedback_model="reactive", feedback_off_s=(0.1, 0.1),
                                          feedback_on_s=(0.3, 0.3)),
                    reward=RewardConfig(w_follow_vel=0.2, follow_vel_scale_mps=0.3))
    env = GuideDogEnv(cfg, num_envs=1)
    step = jax.jit(env.step)
    state = env.reset(jax.random.PRNGKey(0))
    seen = {True: 0, False: 0}
    for _ in range(20):
        fb = state.info["env"].perturb.feedback
        nxt = step(state, jnp.zeros(12))
        assert not bool(nxt.done)
        active = bool(fb.interval.active)
        err = np.sum((np.asarray(nxt.pipeline_state.qvel[0:2]) - np.asarray(fb.hand_vel)) ** 2)
        want = np.exp(-err / 0.09) if active else 1.0
        assert float(nxt.metrics["reward/follow_vel"]) == pytest.approx(want, rel=1e-4, abs=1e-6)
        seen[active] += 1
        state = nxt
    assert seen[True] >= 5 and seen[False] >= 2  # both branches ran


def test_the_arm_filter_goes_along_with_the_handle_sway():
    """feedback_arm_tau_s > 0: a handle that swings sideways +-3 cm and wobbles +-0.08 rad in
    heading at the 1.6 Hz stride frequency, on a steady 0.9 m/s walk, with an intent of zero
    velocity change: the unfiltered spring-damper fights the sway (tens of N), the filtered one
    feels a fraction of it; a steady walk that follows the hand feels ~0 with the filter too."""
    from mjx_guidedog.env.config import PerturbConfig

    dt, f_hz, amp, wob = 0.033, 1.6, 0.03, 0.08
    base = dict(mode="feedback", feedback_model="reactive", feedback_off_s=(2.0, 2.0), feedback_on_s=(3.0, 3.0),
                feedback_slow_mps=0.0, feedback_fast_mps=0.0, feedback_turn_mps=0.0)

    def mean_force(tau, sway):
        p = perturbations.Perturber(PerturbConfig(**base, feedback_arm_tau_s=tau), dt, None, 0.0, np.zeros(3), [1])
        w = 2 * np.pi * f_hz
        motion = lambda t: (jnp.array([0.9 * t, sway * amp * np.sin(w * t)]),
                            jnp.array([0.9, sway * amp * w * np.cos(w * t)]), jnp.asarray(sway * wob * np.sin(w * t)))
        pos, vel, yaw = motion(0.0)
        ps = p.init(jax.random.PRNGKey(0), jnp.zeros(12), jnp.asarray(0.26), pos, yaw, vel)
        forces = []
        for i in range(1, 150):  # 2 s off, then 3 s of feedback
            if bool(ps.feedback.interval.active):
                forces.append(float(jnp.linalg.norm(p.handle_force(ps, yaw, pos, vel))))
            pos, vel, yaw = motion(i * dt)
            ps = p.step(ps, jax.random.PRNGKey(i), jnp.zeros(12), jnp.asarray(0.26), pos, vel, yaw)
        assert len(forces) > 60
        return np.mean(forces)

    raw, arm = mean_force(0.0, 1.0), mean_force(0.5, 1.0)
    assert raw > 5.0 and arm < raw / 2
    assert mean_force(0.5, 0.0) < 0.05  # no sway, dv = 0: the hand walks with the handle
    base["feedback_arm_relative"] = True  # the relative arm filters the sway just as well
    assert mean_force(0.5, 1.0) < raw / 2 and mean_force(0.5, 0.0) < 0.05
    assert PerturbConfig(feedback_arm_tau_s=-0.1).validate() is not None


@pytest.mark.parametrize("relative", [False, True])
def test_the_relative_arm_leaves_no_force_on_a_robot_that_moves_with_the_hand(relative):
    """A robot walking at 0.9 m/s that takes the hand's velocity (0.9 m/s + the intent's change
    dv) at the onset: with the relative arm (feedback_arm_relative) it feels no force; with the
    plain arm the handle's filter lags by a further dv x tau, so the spring pulls with
    stiffness x |dv| x tau (60 N/m x 0.3-0.4 m/s x 0.5 s = 9-12 N) for as long as the intent lasts."""
    from mjx_guidedog.env.config import PerturbConfig

    dt, tau = 0.033, 0.5
    cfg = PerturbConfig(mode="feedback", feedback_model="reactive", feedback_off_s=(1.0, 1.0), feedback_on_s=(3.0, 3.0),
                        feedback_arm_tau_s=tau, feedback_arm_relative=relative)
    p = perturbations.Perturber(cfg, dt, None, 0.0, np.zeros(3), [1])
    pos, vel, yaw, h = jnp.zeros(2), jnp.array([0.9, 0.0]), jnp.asarray(0.0), jnp.asarray(0.26)
    ps = p.init(jax.random.PRNGKey(0), jnp.zeros(12), h, pos, yaw, vel)
    forces = []
    for i in range(1, 120):  # 1 s walking, then ~3 s of one intent
        if bool(ps.feedback.interval.active):
            vel = ps.feedback.hand_vel  # from the onset on, the robot moves with the hand
            forces.append(np.asarray(p.handle_force(ps, yaw, pos, vel)[:2]))
        pos = pos + vel * dt
        ps = p.step(ps, jax.random.PRNGKey(i), jnp.zeros(12), h, pos, vel, yaw)
    dv = np.asarray(ps.feedback.hand_vel) - np.array([0.9, 0.0])
    assert len(forces) > 60 and np.linalg.norm(dv) > 0.25
    late = np.linalg.norm(np.mean(forces[-20:], axis=0))
    if relative:
        assert max(np.linalg.norm(f) for f in forces) < 0.02
    else:  # toward the hand, along dv
        assert late == pytest.approx(cfg.feedback_stiffness * np.linalg.norm(dv) * tau, rel=0.05)
        assert np.dot(np.mean(forces[-20:], axis=0), dv) > 0


def test_reference_range_curriculum_grows_from_the_clip_to_the_ranges():
    """episode.reference_range_env_steps: at the start every episode plays the clip at rate 1,
    straight; halfway the deviations of the same draws are halved; at the end they are the full
    draws (the same as with the curriculum off)."""
    from mjx_guidedog.env import EnvConfig, EpisodeConfig, GuideDogEnv

    rng = dict(reference_rate=(0.6, 1.2), reference_yaw_rate=(-0.4, 0.4))
    keys = jax.random.split(jax.random.PRNGKey(3), 8)
    full = GuideDogEnv(EnvConfig(episode=EpisodeConfig(**rng)), num_envs=10)
    cur = GuideDogEnv(EnvConfig(episode=EpisodeConfig(**rng, reference_range_env_steps=1000)), num_envs=10)

    def draws(env, n):
        ex = jax.vmap(lambda k: env.reset(k, jnp.asarray(n, jnp.int32)))(keys).info["env"]
        return np.asarray(ex.ref_rate), np.asarray(ex.ref_yaw_rate)

    r_full, y_full = draws(full, 0)
    assert np.ptp(r_full) > 0.2 and np.ptp(y_full) > 0.3  # the draws do vary
    r0, y0 = draws(cur, 0)
    np.testing.assert_allclose(r0, 1.0)
    np.testing.assert_allclose(y0, 0.0)
    r_half, y_half = draws(cur, 50)  # 50 steps x 10 envs = half of 1000 env steps
    np.testing.assert_allclose(r_half, 1.0 + 0.5 * (r_full - 1.0), rtol=1e-6)
    np.testing.assert_allclose(y_half, 0.5 * y_full, rtol=1e-6, atol=1e-7)
    r_end, y_end = draws(cur, 10**6)
    np.testing.assert_allclose(r_end, r_full, rtol=1e-6)
    np.testing.assert_allclose(y_end, y_full, rtol=1e-6)
    assert EpisodeConfig(reference_range_env_steps=-1).validate() is not None
    # an evaluation of a ramped run (step count 0) asking for a turning reference gets that turn
    import dataclasses

    from mjx_guidedog.evaluation import eval_env_config
    ev = eval_env_config(cur.cfg, 100)
    ev = dataclasses.replace(ev, episode=dataclasses.replace(ev.episode, reference_yaw_rate=(0.3, 0.3)))
    np.testing.assert_allclose(draws(GuideDogEnv(ev, num_envs=10), 0)[1], 0.3, rtol=1e-6)


def test_feedback_cap_curriculum_schedule():
    import dataclasses

    from mjx_guidedog.env import EnvConfig, GuideDogEnv
    from mjx_guidedog.env.config import PerturbConfig
    from mjx_guidedog.evaluation import eval_env_config

    pert = PerturbConfig(mode="feedback", feedback_model="reactive", feedback_cap_start_n=5.0,
                         feedback_cap_env_steps=1000)
    env = GuideDogEnv(EnvConfig(perturb=pert), num_envs=10)
    cap = lambda n: float(env._feedback_cap(jnp.asarray(n, jnp.int32)))
    assert cap(0) == 5.0 and cap(50) == pytest.approx(17.5) and cap(100) == 30.0 and cap(10**6) == 30.0
    assert GuideDogEnv(EnvConfig(perturb=dataclasses.replace(pert, feedback_cap_env_steps=0)))._feedback_cap(
        jnp.asarray(0)) is None  # off: the configured cap
    assert eval_env_config(EnvConfig(perturb=pert), 100).perturb.feedback_cap_env_steps == 0  # full cap in evaluation
    assert PerturbConfig(feedback_cap_start_n=40.0, feedback_cap_env_steps=10).validate() is not None
    assert PerturbConfig(feedback_force_n=(1.0, 4.0)).validate() is None  # the curriculum off: start unchecked


def test_anchor_phase_moves_the_re_anchoring_to_that_phase_of_the_cycle():
    """episode.anchor_phase: the reference is re-anchored to the robot (anchor.cycle steps up, the
    anchor's x, y become the robot's) when the clip's phase passes that fraction of its cycle, not
    at the wrap; 0 is the wrap itself. episode.anchors_per_cycle 2: also half a cycle later."""
    import dataclasses

    from mjx_guidedog.env import EnvConfig, EpisodeConfig, GuideDogEnv
    from mjx_guidedog.errors import GuidedogInputError
    from mjx_guidedog import config as config_lib

    for phase, per_cycle in ((0.0, 1), (0.5, 1), (0.2, 2)):
        env = GuideDogEnv(EnvConfig(episode=dataclasses.replace(EpisodeConfig(), anchor_phase=phase,
                                                                anchors_per_cycle=per_cycle)))
        step = jax.jit(env.step)
        s = jax.jit(lambda k: env.reset(k, start_phase=0.05))(jax.random.PRNGKey(0))
        wraps = []
        for _ in range(30):  # 1 s: more than a cycle (0.633 s)
            ex = s.info["env"]
            s = step(s, _replay_action(env, s))
            assert not float(s.done)
            if int(s.info["env"].anchor.cycle) > int(ex.anchor.cycle):
                t = float(env.clip_time(s.info["env"], s.info["steps"]))
                wraps.append((t / env.clip_duration) % 1.0)
                np.testing.assert_allclose(s.info["env"].anchor.robot_xy, s.pipeline_state.qpos[:2], atol=1e-6)
        assert len(wraps) >= per_cycle, f"too few re-anchorings in 30 steps at anchor_phase {phase}"
        dt_phase = env.ctrl_dt / env.clip_duration  # one control step, as a fraction of the cycle
        assert all(0.0 <= (w - phase) % (1.0 / per_cycle) < dt_phase + 1e-6 for w in wraps), (phase, wraps)
        if per_cycle == 2:  # at both phase and phase + 0.5, not at one of them only
            assert {int(((w - phase) % 1.0) * 2) for w in wraps} == {0, 1}, wraps
    with pytest.raises(GuidedogInputError, match="anchor_phase must be in"):
        config_lib.override(EnvConfig(), ["episode.anchor_phase=1"])
    with pytest.raises(GuidedogInputError, match="anchors_per_cycle must be"):
        config_lib.override(EnvConfig(), ["episode.anchors_per_cycle=0"])
