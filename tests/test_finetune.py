"""Fine-tuning stages: widening a pre-trained policy, the residual's shared jitted step (both
parameter sets move, the base does not), the follow evaluation, CLI smoke runs of both stages."""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mjx_guidedog import checkpoint, config as config_lib
from mjx_guidedog.agents import networks as nets
from mjx_guidedog.agents import normalizer as nz
from mjx_guidedog.agents.redq import REDQ, REDQConfig
from mjx_guidedog.env import EnvConfig
from subprocess_env import ENV


@pytest.fixture(scope="module")
def base_policy(tmp_path_factory):
    """A small pre-trained-format policy bundle (fresh actor, hidden 32 x 32, 160-D obs)."""
    actor = nets.Actor((32, 32), 12)
    params = actor.init(jax.random.PRNGKey(0), jnp.zeros((1, 160)))
    norm = {"mean": np.zeros(160, np.float32), "var": np.ones(160, np.float32), "count": np.float32(1e5)}
    meta = {"stage": "pretrain", "obs_dim": 160, "action_dim": 12, "actor_hidden": [32, 32],
            "env": config_lib.to_dict(EnvConfig())}
    path = tmp_path_factory.mktemp("base") / "policy.msgpack"
    checkpoint.save_policy(path, params, norm, meta)
    return path


def test_widened_policy_acts_like_the_pretrained_one(base_policy):
    from mjx_guidedog.stages import pretrained

    pre = pretrained.load(base_policy)
    agent = REDQ(REDQConfig(actor_hidden=(32, 32), critic_hidden=(32, 32), num_critics=3), 161, 12)
    st, norm = pretrained.widen(pre, 161, agent, jax.random.PRNGKey(1))
    obs = jax.random.normal(jax.random.PRNGKey(2), (5, 160))
    a0 = nets.deterministic_action(nets.Actor((32, 32), 12), pre.actor, nz.normalize(pre.norm, obs))
    for extra in (0.0, 0.9):  # whatever the classifier says, the widened net starts unchanged
        a1 = agent.act(st.actor, nz.normalize(norm, jnp.concatenate([obs, jnp.full((5, 1), extra)], 1)))
        np.testing.assert_allclose(a0, a1, atol=1e-6)
        # redq.anchor_weight anchors to the pre-trained (widened) actor, not to a fresh one
        np.testing.assert_allclose(a0, agent.act(st.actor_anchor, nz.normalize(
            norm, jnp.concatenate([obs, jnp.full((5, 1), extra)], 1))), atol=1e-6)
    with pytest.raises(Exception, match="hidden layers"):
        pretrained.widen(pre, 161, REDQ(REDQConfig(actor_hidden=(64, 64)), 161, 12), jax.random.PRNGKey(1))


def test_a_run_directory_loads_with_its_anchor_and_from_before_the_anchor(tmp_path, base_policy):
    """--init RUN_DIR reads agent.msgpack; one saved before REDQState had actor_anchor (its last
    field) still loads, anchored to its saved actor; a file of another structure is refused."""
    import shutil

    from mjx_guidedog.errors import GuidedogInputError
    from mjx_guidedog.stages import pretrain, pretrained

    cfg = pretrain.PRESETS["smoke"]
    agent = REDQ(cfg.redq, 160, 12)
    st = agent.init(jax.random.PRNGKey(3))
    st = st.replace(actor=jax.tree_util.tree_map(lambda x: x + 1.0, st.actor))  # trained: actor != anchor
    norm = nz.init(160)
    run = tmp_path / "run"
    run.mkdir()
    shutil.copy(base_policy, run / "policy.msgpack")
    (run / "config.json").write_text(json.dumps(config_lib.to_dict(cfg)))
    leaves = lambda t: jax.tree_util.tree_leaves(t)
    for saved, anchor in ((st, st.actor_anchor), (st.replace(actor_anchor=None), st.actor)):
        checkpoint.save_tree(run / "agent.msgpack", {"agent": saved, "norm": norm}, {})
        pre = pretrained.load(run)
        assert all(np.array_equal(a, b) for a, b in zip(leaves(pre.agent.actor_anchor), leaves(anchor)))
        assert all(np.array_equal(a, b) for a, b in zip(leaves(pre.agent.critic), leaves(st.critic)))
    checkpoint.save_tree(run / "agent.msgpack", {"agent": st.critic, "norm": norm}, {})
    with pytest.raises(GuidedogInputError, match="arrays, the expected structure"):
        pretrained.load(run)


@pytest.fixture(scope="module")
def residual_step(base_policy):
    from mjx_guidedog.stages import pretrained, residual

    cfg = dataclasses.replace(residual.PRESETS["smoke"], init=str(base_policy))
    trainer = residual.ResidualTrainer(cfg, pretrained.load(base_policy), None)
    ts = trainer.init(jax.random.PRNGKey(0))
    # usable labelled windows in the window ring, so the classifier has a loss to follow
    W = ts.windows.label.shape[0]
    ts = ts.replace(windows=ts.windows.replace(
        x=jax.random.normal(jax.random.PRNGKey(3), ts.windows.x.shape) * 5.0 + trainer.env.init_torque,
        label=(jnp.arange(W) % 2).astype(jnp.float32), weight=jnp.ones(W)))
    before = jax.tree_util.tree_map(np.asarray, (ts.agent.actor, ts.agent.critic, ts.cls.params))
    base_before = jax.tree_util.tree_map(np.asarray, trainer.base_actor)
    ts2, metrics = trainer.iterate(ts)
    return trainer, before, base_before, ts2, metrics


def _changed(a, b):
    return any(not np.allclose(x, y) for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)))


def test_one_jitted_step_updates_the_residual_and_the_classifier(residual_step):
    trainer, (actor0, critic0, cls0), _, ts2, metrics = residual_step
    assert _changed(actor0, ts2.agent.actor), "residual actor did not move"
    assert _changed(critic0, ts2.agent.critic), "residual critics did not move"
    assert _changed(cls0, ts2.cls.params), "classifier did not move"
    assert int(ts2.cls.step) == trainer.cfg.classifier_updates_per_iter
    assert np.isfinite(float(metrics["classifier_loss"])) and np.isfinite(float(metrics["critic_loss"]))
    # the classifier's feature normaliser is frozen inside its optimiser
    np.testing.assert_array_equal(cls0["norm"]["mean"], np.asarray(ts2.cls.params["norm"]["mean"]))


def test_the_base_policy_stays_frozen(residual_step):
    trainer, _, base_before, ts2, _ = residual_step
    assert not _changed(base_before, trainer.base_actor)
    # and it is nowhere in the trained state: no leaf of the state has the base's first kernel
    k0 = base_before["params"]["mlp"]["dense_0"]["kernel"]
    assert not any(np.shape(x) == k0.shape and np.allclose(x, k0) for x in jax.tree_util.tree_leaves(ts2))


def test_gated_composition():
    from mjx_guidedog.controllers import compose

    a_base = jnp.array([[0.5] * 12])
    delta = jnp.ones((1, 12))
    np.testing.assert_allclose(compose(a_base, delta, jnp.array([0.0]), 0.3, True), a_base)  # a push: p = 0
    np.testing.assert_allclose(compose(a_base, delta, jnp.array([1.0]), 0.3, True), a_base + 0.3)
    np.testing.assert_allclose(compose(a_base, delta, jnp.array([0.0]), 0.3, False), a_base + 0.3)
    assert float(jnp.max(compose(a_base, 10 * delta, jnp.array([1.0]), 0.3, True))) == 1.0  # clipped
    # with a reference command (2 more entries): gated the same way, not scaled, clipped to [-1, 1]
    cmd = jnp.concatenate([delta, jnp.array([[0.5, -2.0]])], -1)
    np.testing.assert_allclose(compose(a_base, cmd, jnp.array([0.0]), 0.3, True)[:, 12:], [[0.0, 0.0]])
    np.testing.assert_allclose(compose(a_base, cmd, jnp.array([0.5]), 0.3, True)[:, 12:], [[0.25, -1.0]])
    np.testing.assert_allclose(compose(a_base, cmd, jnp.array([1.0]), 0.3, True)[:, :12], a_base + 0.3)


def test_intent_command_prior():
    """intent_command: the command the decoder's probabilities ask for is the expected
    INTENT_COMMANDS row (none asks for nothing); residual_action adds it to the residual's command
    entries before the gate and the clip, and leaves the joint correction as compose makes it."""
    from mjx_guidedog.controllers import compose, intent_command, residual_action
    from mjx_guidedog.stages import residual

    probs = jnp.array([[1.0, 0, 0, 0, 0], [0, 1.0, 0, 0, 0], [0, 0, 0, 0, 1.0], [0.2, 0.1, 0.3, 0.4, 0.0]])
    np.testing.assert_allclose(intent_command(probs, 1.0), [[0, 0], [-1, 0], [0, -1], [0.2, 0.4]], atol=1e-6)
    np.testing.assert_allclose(intent_command(probs, 0.5)[3], [0.1, 0.2], atol=1e-6)
    a_base = jnp.full((4, 12), 0.5)
    delta = jnp.concatenate([jnp.ones((4, 12)), jnp.tile(jnp.array([[0.5, 0.5]]), (4, 1))], -1)
    p = jnp.array([1.0, 1.0, 0.5, 0.0])
    a = residual_action(a_base, delta, p, probs, 0.3, True, 1.0)
    np.testing.assert_allclose(a[:, :12], compose(a_base, delta, p, 0.3, True)[:, :12])
    np.testing.assert_allclose(a[:, 12:], [[0.5, 0.5], [-0.5, 0.5], [0.25, -0.25], [0.0, 0.0]], atol=1e-6)
    np.testing.assert_allclose(residual_action(a_base, 4 * delta, p, probs, 0.3, False, 1.0)[:, 12:],
                               [[1, 1], [1, 1], [1, 1], [1, 1]])  # clipped to [-1, 1]
    np.testing.assert_allclose(residual_action(a_base, delta, p, probs, 0.3, True, 0.0), compose(a_base, delta, p, 0.3, True))
    smoke = residual.PRESETS["smoke"]
    for bad in (dict(intent_command=1.0), dict(intent_command=1.0, obs_window=4, intent_hidden=8), dict(intent_command=-1.0)):
        assert "intent_command" in dataclasses.replace(smoke, **bad).validate()
    ep = dataclasses.replace(smoke.env.episode, reference_command=True)
    ok = dataclasses.replace(smoke, env=dataclasses.replace(smoke.env, episode=ep), obs_window=4, intent_hidden=8,
                             intent_command=1.0)
    assert ok.validate() is None
    # command_scale: the residual's command entries shrink before the prior is added; residual_scale
    # 0: the joints are the base's, only the command is the residual's
    a = residual_action(a_base, delta, p, probs, 0.0, True, 1.0, command_scale=0.2)
    np.testing.assert_allclose(a[:, :12], a_base)
    np.testing.assert_allclose(a[:, 12:], [[0.1, 0.1], [-0.9, 0.1], [0.05, -0.45], [0.0, 0.0]], atol=1e-6)
    assert ok.validate() is None and dataclasses.replace(ok, residual_scale=0.0, command_scale=0.2).validate() is None
    for bad, what in ((dict(residual_scale=-0.1), "residual_scale"), (dict(command_scale=0.0), "command_scale"),
                      (dict(residual_scale=0.0, correction_weight=0.1), "correction_weight")):
        assert what in dataclasses.replace(ok, **bad).validate()
    assert "reference_command" in dataclasses.replace(smoke, residual_scale=0.0).validate()


def test_handle_force_in_the_heading_frame():
    """A world force along +y on a robot heading +90 deg reads straight ahead; heading 180 deg,
    a world +x force reads as a pull back; the vertical part is dropped."""
    from types import SimpleNamespace

    from mjx_guidedog import quat as Q
    from mjx_guidedog.controllers import handle_force_heading

    def state(yaw, f):
        qpos = jnp.concatenate([jnp.zeros(3), Q.from_yaw(jnp.asarray(yaw)), jnp.zeros(12)])
        return SimpleNamespace(info={"env": SimpleNamespace(handle_force=jnp.asarray(f))},
                               pipeline_state=SimpleNamespace(qpos=qpos))

    np.testing.assert_allclose(handle_force_heading(state(np.pi / 2, [0.0, 10.0, 3.0])), [10.0, 0.0], atol=1e-5)
    np.testing.assert_allclose(handle_force_heading(state(np.pi, [4.0, 0.0, 0.0])), [-4.0, 0.0], atol=1e-5)
    np.testing.assert_allclose(handle_force_heading(state(0.0, [1.0, 2.0, 0.0])), [1.0, 2.0], atol=1e-6)


def test_residual_commands_the_reference(base_policy):
    """env.episode.reference_command: the residual's action has 12 + 2 entries and its
    exploration really moves the envs' clip rate and yaw rate inside the configured ranges (the
    base reads them through its reference)."""
    from mjx_guidedog.stages import pretrained, residual

    smoke = residual.PRESETS["smoke"]
    ep = dataclasses.replace(smoke.env.episode, reference_command=True, reference_rate=(0.6, 1.2),
                             reference_yaw_rate=(-0.4, 0.4))
    cfg = dataclasses.replace(smoke, init=str(base_policy), env=dataclasses.replace(smoke.env, episode=ep),
                              gate_by_classifier=False)
    trainer = residual.ResidualTrainer(cfg, pretrained.load(base_policy), None)
    assert trainer.act_dim == 14
    ts = trainer.init(jax.random.PRNGKey(0))
    ts, _ = trainer.collect_random(ts)
    ts, metrics = trainer.iterate(ts)
    ex = ts.env.info["env"]
    rate, yaw = np.asarray(ex.ref_rate), np.asarray(ex.ref_yaw_rate)
    assert np.all((rate >= 0.6) & (rate <= 1.2)) and np.any(np.abs(rate - 1.0) > 1e-3)
    assert np.all(np.abs(yaw) <= 0.4) and np.any(np.abs(yaw) > 1e-3)
    assert ts.buffer.data.action.shape[-1] == 14 and np.isfinite(float(metrics["critic_loss"]))
    assert 0.6 <= float(metrics["reference_rate"]) <= 1.2


def test_correction_weight_charges_the_applied_correction(base_policy):
    """correction_weight w: each stored transition's reward is the env's minus w * the mean square
    of the applied joint correction over its largest size (the same actions and env steps with
    w = 0 and w = 0.5: exploration does not read the reward); the cost is in (0, w] and logged."""
    from mjx_guidedog.controllers import correction_cost
    from mjx_guidedog.errors import GuidedogInputError
    from mjx_guidedog.stages import pretrained, residual

    smoke = residual.PRESETS["smoke"]
    rewards, costs = [], []
    for w in (0.0, 0.5):
        cfg = dataclasses.replace(smoke, init=str(base_policy), gate_by_classifier=False, correction_weight=w)
        trainer = residual.ResidualTrainer(cfg, pretrained.load(base_policy), None)
        ts, m = trainer.collect_random(trainer.init(jax.random.PRNGKey(0)))
        n = int(ts.buffer.size)
        rewards.append(np.asarray(ts.buffer.data.reward[:n]))
        costs.append(float(m["correction_cost"]))
    cost = rewards[0] - rewards[1]
    assert costs[0] == 0.0 and np.all(cost > 0) and np.all(cost <= 0.5 + 1e-6)
    np.testing.assert_allclose(cost.mean(), costs[1], rtol=1e-4)
    a_base = jnp.zeros((1, 12))
    np.testing.assert_allclose(correction_cost(jnp.full((1, 14), 0.15), a_base, 0.3), [0.25])  # half size
    with pytest.raises(GuidedogInputError, match="correction_weight must be >= 0"):
        config_lib.override(smoke, ["correction_weight=-0.1"])


def test_overrides_are_checked_once_all_are_applied():
    """A cross-field rule (obs_window <= classifier_window) holds whatever the order of --set."""
    from mjx_guidedog.errors import GuidedogInputError
    from mjx_guidedog.stages import residual

    smoke = residual.PRESETS["smoke"]  # classifier_window 8
    for sets in (["obs_window=16", "classifier_window=16"], ["classifier_window=16", "obs_window=16"]):
        cfg = config_lib.override(smoke, sets)
        assert (cfg.obs_window, cfg.classifier_window) == (16, 16)
    with pytest.raises(GuidedogInputError, match="obs_window must be at most classifier_window"):
        config_lib.override(smoke, ["obs_window=16"])
    with pytest.raises(GuidedogInputError, match="unknown config key 'obs_windw'"):  # keys still checked as read
        config_lib.override(smoke, ["obs_windw=1", "classifier_window=16"])


def test_push_window_shifts_and_restarts_at_an_episode_end():
    from mjx_guidedog.controllers import push_window

    ring = jnp.arange(2 * 3 * 2, dtype=jnp.float32).reshape(2, 3, 2)  # 2 envs, 3 steps, 2 features
    out = push_window(ring, jnp.array([[100.0, 101.0], [200.0, 201.0]]), jnp.array([0, 1]))
    np.testing.assert_array_equal(out[0], [[2, 3], [4, 5], [100, 101]])  # oldest dropped, newest last
    np.testing.assert_array_equal(out[1], np.zeros((3, 2)))  # a new episode starts with a blank window


def test_residual_reads_a_sensor_window(base_policy):
    """obs_window K: the residual's observation ends with the last K steps of the classifier's
    features, oldest first: in the stored transitions each step's window is the previous one
    shifted by one with this step's joint torques last, the next observation's window is the
    following step's, and a controller rebuilt for evaluation keeps the same window in its carry."""
    from mjx_guidedog import follow_eval
    from mjx_guidedog.env import GuideDogEnv
    from mjx_guidedog.errors import GuidedogInputError
    from mjx_guidedog.stages import pretrained, residual

    K = 4
    cfg = dataclasses.replace(residual.PRESETS["smoke"], init=str(base_policy), obs_window=K)
    trainer = residual.ResidualTrainer(cfg, pretrained.load(base_policy), None)
    F = trainer.feat_dim
    assert trainer.res_obs_dim == 12 + 32 + 1 + K * F
    ts = trainer.init(jax.random.PRNGKey(0))
    ts, _ = trainer.collect_random(ts)
    S, E = trainer.loop.steps_per_iter, trainer.loop.num_envs
    d = jax.tree_util.tree_map(np.asarray, ts.buffer.data)
    win = d.obs[: E * S, -K * F:].reshape(E, S, K, F)  # env-major rows: each env's steps together
    nxt = d.next_obs[: E * S, -K * F:].reshape(E, S, K, F)
    np.testing.assert_array_equal(win[:, 0], 0.0)  # the first step of an episode: nothing seen yet
    np.testing.assert_allclose(win[:, 1:, :-1], win[:, :-1, 1:])  # shifted by one step
    np.testing.assert_allclose(nxt[:, :-1], win[:, 1:])  # next obs = the next step's obs
    newest = win[:, 1:, -1]  # torques (N m) of the steps just taken: the settled stance, not zero
    assert np.all(np.abs(newest).max(-1) > 1.0)
    assert np.all(np.isfinite(d.obs[: E * S]))
    ts, metrics = trainer.iterate(ts)
    assert np.isfinite(float(metrics["critic_loss"]))
    # the evaluation controller carries the same window
    env = GuideDogEnv(trainer.env_cfg, num_envs=2)
    ctrl = trainer.controller(ts, env)
    carry = ctrl.init(2)
    assert carry[1].shape == (2, K, F)
    out = jax.device_get(follow_eval.make_follow_eval(env, ctrl, 2, 12)(jax.random.PRNGKey(1)))
    assert np.all(np.isfinite(out["episode_return"]))
    assert np.all(np.asarray(out["correction_free"]) >= 0.0)
    # the base alone through the same controller: its action is its base_action, no correction
    off = jax.device_get(follow_eval.make_follow_eval(env, trainer.controller(ts, env, use_residual=False), 2, 12)(
        jax.random.PRNGKey(1)))
    np.testing.assert_array_equal(off["correction_free"], 0.0)
    # a window longer than the classifier's is refused, naming the setting
    assert "obs_window" in dataclasses.replace(cfg, obs_window=cfg.classifier_window + 1).validate()
    with pytest.raises(GuidedogInputError, match="obs_window"):
        residual.check_obs_window(dataclasses.replace(cfg, obs_window=9), 8)


def test_residual_reads_the_intent_decoder(base_policy, tmp_path):
    """intent_hidden: the residual's observation ends with the intent decoder's 5 probabilities of
    its sensor window; the decoder moves in the same jitted step on the rollouts' windows (labels
    in range), is saved with the residual and read back by load_run; intent_oracle puts a one-hot
    in those slots; the follow evaluation scores the decoder."""
    from mjx_guidedog.agents import intent as intent_lib
    from mjx_guidedog.stages import pretrained, residual

    K, H = 4, 16
    cfg = dataclasses.replace(residual.PRESETS["smoke"], init=str(base_policy), obs_window=K, intent_hidden=H)
    assert "intent_hidden" in dataclasses.replace(cfg, obs_window=0).validate()
    trainer = residual.ResidualTrainer(cfg, pretrained.load(base_policy), None)
    F = trainer.feat_dim
    assert trainer.res_obs_dim == 12 + 32 + 1 + K * F + 5
    ts = trainer.init(jax.random.PRNGKey(0))
    ts, _ = trainer.collect_random(ts)
    n = trainer.loop.steps_per_iter * trainer.loop.num_envs
    obs = np.asarray(ts.buffer.data.obs[:n])
    win = obs[:, -5 - K * F:-5].reshape(n, K, F)
    np.testing.assert_allclose(obs[:, -5:], intent_lib.probs(ts.intent.params, win), atol=1e-5)
    np.testing.assert_allclose(obs[:, -5:].sum(-1), 1.0, atol=1e-5)
    labels = np.asarray(ts.windows.intent)
    assert labels.min() >= 0 and labels.max() < 5
    before = jax.tree_util.tree_map(np.asarray, ts.intent.params)
    ts2, metrics = trainer.iterate(ts)
    assert int(ts2.intent.step) == cfg.classifier_updates_per_iter
    assert _changed(before["mlp"], ts2.intent.params["mlp"])
    np.testing.assert_array_equal(before["norm"]["mean"], np.asarray(ts2.intent.params["norm"]["mean"]))
    assert np.isfinite(float(metrics["intent_loss"])) and 0.0 <= float(metrics["intent_accuracy"]) <= 1.0
    # saved with the residual, read back into the evaluation controller
    trainer.save_final(ts2, tmp_path, {})
    (tmp_path / "config.json").write_text(json.dumps(config_lib.to_dict(cfg)))
    from mjx_guidedog.agents import classifier as clf

    clf.save_classifier(tmp_path / "classifier.msgpack", ts2.cls.params, {"window": trainer.window,
                                                                           "features": list(trainer.features)})
    _, make = residual.load_run(tmp_path, trainer)
    ctrl = make(trainer.env)
    for a, b in zip(jax.tree_util.tree_leaves(ctrl.intent_params), jax.tree_util.tree_leaves(ts2.intent.params)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    # intent_oracle: the same slots hold the one-hot of the true class, the decoder still trains
    ocfg = dataclasses.replace(cfg, intent_oracle=True)
    assert "intent_oracle" in dataclasses.replace(ocfg, intent_hidden=0).validate()
    oracle = residual.ResidualTrainer(ocfg, pretrained.load(base_policy), None)
    ots, _ = oracle.collect_random(oracle.init(jax.random.PRNGKey(0)))
    onehot = np.asarray(ots.buffer.data.obs[:n, -5:])
    np.testing.assert_array_equal(onehot.sum(-1), 1.0)
    assert set(np.unique(onehot).tolist()) <= {0.0, 1.0}
    # the follow evaluation scores the decoder on the feedback steps (the feedback starts at step 30)
    from mjx_guidedog import follow_eval
    from mjx_guidedog.env import GuideDogEnv

    cfg40 = follow_eval.follow_env_config(trainer.env_cfg, 40)  # the feedback from 0.1 s: before a fall
    env = GuideDogEnv(dataclasses.replace(cfg40, perturb=dataclasses.replace(cfg40.perturb, feedback_off_s=(0.1, 0.1))),
                      num_envs=3)
    per = jax.device_get(follow_eval.make_follow_eval(env, make(env), 3, 40)(jax.random.PRNGKey(1)))
    has = np.asarray(per["feedback_steps"]) > 0
    assert has.any() and np.all((per["intent_decoded"] >= 0) & (per["intent_decoded"] <= 1))
    summary = follow_eval.follow_summary(per, 40)
    assert 0.0 <= summary["intent_decoded"] <= 1.0


def test_residual_starts_from_an_offline_intent_decoder(base_policy, tmp_path):
    """intent_init: the residual's decoder starts from a save_decoder file (its own normalisation
    too); intent_lr 0 keeps it as it is through the shared step (loss still logged), the default
    trains it; a file of another window, width or feature set is refused naming it, and
    intent_init without intent_hidden by validate."""
    from mjx_guidedog.agents import intent as intent_lib
    from mjx_guidedog.errors import GuidedogInputError
    from mjx_guidedog.stages import pretrained, residual

    K, H = 4, 16
    cfg = dataclasses.replace(residual.PRESETS["smoke"], init=str(base_policy), obs_window=K, intent_hidden=H)
    F = residual.ResidualTrainer(cfg, pretrained.load(base_policy), None).feat_dim
    params = intent_lib.init_params(jax.random.PRNGKey(7), K, F, H, np.full(F, 0.5), np.full(F, 2.0))
    path = tmp_path / "decoder.msgpack"
    intent_lib.save_decoder(path, params, {"window": K, "features": ["torque"]})
    cfg = dataclasses.replace(cfg, intent_init=str(path))
    assert "intent_hidden" in dataclasses.replace(cfg, intent_hidden=0).validate()
    start = residual.load_intent_init(cfg, {})
    residual.check_inputs(cfg)
    # (intent_lr < 0, the default, trains it: test_residual_reads_the_intent_decoder). Here as a
    # command-only residual (residual_scale 0, its command entries x 0.2 on the decoder's prior):
    # no joint correction, so no correction cost and finite rewards
    ep = dataclasses.replace(cfg.env.episode, reference_command=True)
    ccfg = dataclasses.replace(cfg, intent_lr=0.0, residual_scale=0.0, command_scale=0.2, intent_command=1.0,
                               env=dataclasses.replace(cfg.env, episode=ep))
    assert ccfg.validate() is None
    trainer = residual.ResidualTrainer(ccfg, pretrained.load(base_policy), None, start)
    ts = trainer.init(jax.random.PRNGKey(0))
    for a, b in zip(jax.tree_util.tree_leaves(ts.intent.params), jax.tree_util.tree_leaves(params)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    ts, _ = trainer.collect_random(ts)
    ts2, metrics = trainer.iterate(ts)
    assert np.isfinite(float(metrics["intent_loss"])) and int(ts2.intent.step) == cfg.classifier_updates_per_iter
    assert not _changed(params, ts2.intent.params)  # frozen: Adam steps of size 0
    assert np.all(np.isfinite(np.asarray(ts2.buffer.data.reward[:int(ts2.buffer.size)])))
    assert float(metrics["correction_cost"]) == 0.0 and trainer.act_dim == 14
    for bad, what in ((dataclasses.replace(cfg, obs_window=K + 1), "window 4"),
                      (dataclasses.replace(cfg, intent_hidden=H * 2), "16 hidden"),
                      (cfg, "joint_vel")):
        meta = {"features": ["torque", "joint_vel"]} if bad is cfg else {}
        with pytest.raises(GuidedogInputError, match=what) as e:
            residual.load_intent_init(bad, meta)
        assert str(path) in str(e.value)


def test_intent_decoder_learns_which_way_from_a_window():
    """The decoder's updates (the residual stage's intent_updates) fit windows whose class shows in
    one feature over the window, and the labels follow the feedback state: 0 without feedback,
    1 + the intent with it."""
    from mjx_guidedog.agents import intent as intent_lib
    from mjx_guidedog.env import perturbations
    from mjx_guidedog.stages import residual

    C, T, F, K = 512, 6, 7, 4
    y = jax.random.randint(jax.random.PRNGKey(0), (C,), 0, 5)
    x = jax.random.normal(jax.random.PRNGKey(1), (C, T, F)) + 3.0 * jax.nn.one_hot(y, F)[:, None, :]
    x = x.at[:, : T - K].set(0.0)  # only the newest K steps carry the class
    win = residual.Windows(x=x, label=jnp.zeros(C), weight=jnp.zeros(C), intent=y.astype(jnp.int32),
                           intent_weight=jnp.ones(C), ptr=jnp.zeros((), jnp.int32))
    ts = intent_lib.init(jax.random.PRNGKey(2), K, F, 32, np.zeros(F), np.ones(F), lr=3e-3)
    step = jax.jit(lambda t, k: residual.intent_updates(t, win, k, 20, 64, K))
    _, m0 = step(ts, jax.random.PRNGKey(3))
    for i in range(10):
        ts, m = step(ts, jax.random.PRNGKey(4 + i))
    assert float(m["intent_accuracy"]) > 0.9 > float(m0["intent_accuracy"])
    assert float(m["intent_accuracy_feedback"]) > 0.9
    # labels from the feedback state (only its interval's `active` and its `intent` are read)
    fb = SimpleNamespace(interval=SimpleNamespace(active=jnp.array([False, True, True])),
                         intent=jnp.array([perturbations.TWIST_RIGHT, perturbations.PULL_BACK, perturbations.TWIST_RIGHT]))
    np.testing.assert_array_equal(intent_lib.intent_class(fb), [0, 1, 4])
    # the residual's intent input: the decoder's probabilities, or (intent_oracle) the true class
    from mjx_guidedog.controllers import intent_input

    state = SimpleNamespace(info={"env": SimpleNamespace(perturb=SimpleNamespace(feedback=fb))})
    w3 = x[:3, -K:]
    np.testing.assert_allclose(intent_input(ts.params, w3, state), intent_lib.probs(ts.params, w3))
    np.testing.assert_array_equal(intent_input(ts.params, w3, state, oracle=True), np.eye(5)[[0, 1, 4]])
    assert intent_input(None, w3, state) is None
    assert intent_lib.CLASSES[1 + perturbations.TWIST_RIGHT] == "twist_right"


def test_intent_decoder_file_and_command_controller(tmp_path):
    """save_decoder / load_decoder round-trip the decoder; a corrupt file or one whose meta does
    not fit its parameters is refused naming the file; DecoderCommandController adds the command
    its decoder's probabilities ask for (gain x intent_command) to the policy's action."""
    from mjx_guidedog.agents import intent as intent_lib
    from mjx_guidedog.controllers import DecoderCommandController
    from mjx_guidedog.errors import GuidedogInputError

    K, feats = 4, ("torque", "joint_vel", "imu")
    F = 28
    params = intent_lib.init_params(jax.random.PRNGKey(0), K, F, 8, np.zeros(F), np.ones(F))
    head = params["mlp"]["params"]["dense_1"]
    head["kernel"] = jnp.zeros_like(head["kernel"])
    head["bias"] = jnp.array([0.0, 0.0, 0.0, 30.0, 0.0])  # always twist left
    path = tmp_path / "decoder.msgpack"
    intent_lib.save_decoder(path, params, {"window": K, "features": list(feats)})
    loaded, meta = intent_lib.load_decoder(path)
    assert meta["window"] == K and meta["features"] == list(feats) and meta["hidden"] == 8
    for a, b in zip(jax.tree_util.tree_leaves(params), jax.tree_util.tree_leaves(loaded)):
        np.testing.assert_array_equal(a, b)
    bad = tmp_path / "junk.msgpack"
    bad.write_bytes(b"not msgpack")
    with pytest.raises(GuidedogInputError, match="junk.msgpack: not an intent decoder file"):
        intent_lib.load_decoder(bad)
    intent_lib.save_decoder(tmp_path / "wrong.msgpack", params, {"window": K + 1, "features": list(feats)})
    with pytest.raises(GuidedogInputError, match="does not match its meta"):
        intent_lib.load_decoder(tmp_path / "wrong.msgpack")
    with pytest.raises(GuidedogInputError, match="not found"):
        intent_lib.load_decoder(tmp_path / "none.msgpack")

    # the follow episodes with domain randomisation for robustness checks (command_oracle --dr)
    from mjx_guidedog import follow_eval
    from mjx_guidedog.env import EnvConfig

    assert follow_eval.follow_env_config(EnvConfig(), 60, dr=True).dr.enabled
    assert not follow_eval.follow_env_config(EnvConfig(), 60).dr.enabled

    pol = SimpleNamespace(obs_dim=3, act=lambda obs: jnp.full(obs.shape[:-1] + (12,), 0.25))
    ctrl = DecoderCommandController(None, pol, loaded, K, feats, gain=0.5)
    carry = ctrl.init(2)
    assert carry.shape == (2, K, F)
    state = SimpleNamespace(obs=jnp.zeros((2, 5)))
    a = ctrl.act(carry, state, jax.random.PRNGKey(1))
    np.testing.assert_allclose(a[:, :12], 0.25)
    np.testing.assert_allclose(a[:, 12:], [[0.0, 0.5], [0.0, 0.5]], atol=1e-6)  # twist left: +yaw, x0.5
    np.testing.assert_allclose(ctrl.intent_probs(carry, state)[:, 3], 1.0, atol=1e-6)


def test_follow_evaluation_measures_force_and_direction(base_policy):
    from mjx_guidedog import follow_eval, policy
    from mjx_guidedog.controllers import PolicyController
    from mjx_guidedog.env import GuideDogEnv

    env = GuideDogEnv(follow_eval.follow_env_config(EnvConfig(), steps=60), num_envs=4)
    pol = policy.load(base_policy)
    per = jax.device_get(follow_eval.make_follow_eval(env, PolicyController(env, pol), 4, 60)(jax.random.PRNGKey(0)))
    s = follow_eval.follow_summary(per, 60)
    assert s["episodes"] == 4 and set(np.asarray(per["intent"]).tolist()) <= {0, 1, 2, 3}
    have = np.asarray(per["feedback_steps"]) > 0
    # a (random, untrained) policy does not follow: where feedback acted, the person felt a force
    assert np.all(np.asarray(per["force"])[have] > 0)
    assert json.loads(json.dumps(follow_eval.finite(s)))  # valid JSON
    assert s["fell_rate"] == float(np.mean(np.asarray(per["episode_length"]) < 60))
    # every episode that ended early has one recorded cause, the others none
    cause, early = np.asarray(per["fall_cause"]), np.asarray(per["episode_length"]) < 60
    assert np.all(cause[early] >= 0) and np.all(cause[~early] == -1)
    assert sum(s["fall_causes"].values()) == int(early.sum())


def test_follow_summary_nets_each_intent_against_its_twin():
    """Hand-made arrays: the net rows are the motion minus the force-free twin's, per intent and in
    all; an episode whose twin had no feedback counts in neither."""
    from mjx_guidedog import follow_eval

    def per(along, fb):
        n = len(along)
        return {"feedback_steps": np.asarray(fb), "along_command": np.asarray(along, np.float32),
                "force": np.ones(n, np.float32), "followed": (np.asarray(along) > 0).astype(np.float32),
                "intent": np.asarray([0, 0, 0, 1, 1, 2]), "episode_length": np.full(n, 60),
                "fall_cause": np.full(n, -1)}

    # pull back: net +0.1, -0.1, +0.3 -> 2 of 3; push forward: net -0.2 and (twin without feedback)
    # excluded -> 0 of 1; twist left: +0.5 -> 1 of 1
    s = follow_eval.follow_summary(per([0.2, 0.0, 0.4, 0.1, 0.9, 0.5], [5] * 6),
                                   60, unaided=per([0.1, 0.1, 0.1, 0.3, 0.0, 0.0], [5, 5, 5, 5, 0, 5]))
    assert s["pull_back_net_followed"] == pytest.approx(2 / 3) and s["pull_back_net_along"] == pytest.approx(0.1)
    assert s["push_forward_net_followed"] == 0.0 and s["push_forward_net_along"] == pytest.approx(-0.2)
    assert s["twist_left_net_followed"] == 1.0 and np.isnan(s["twist_right_net_followed"])
    assert s["net_followed_rate"] == pytest.approx(3 / 5)
    assert "pull_back_net_followed" not in follow_eval.follow_summary(per([0.2] * 6, [5] * 6), 60)


def test_follow_evaluation_measures_the_deterministic_correction(base_policy):
    """A controller that adds a known offset to its base action: the evaluation's correction is
    that offset, during the feedback and before it; a controller with no base action records none."""
    from mjx_guidedog import follow_eval, policy
    from mjx_guidedog.controllers import PolicyController
    from mjx_guidedog.env import GuideDogEnv

    class Offset(PolicyController):
        def base_action(self, carry, state):
            return super().act(carry, state, None)

        def act(self, carry, state, key):
            return self.base_action(carry, state) + jnp.where(jnp.arange(12) < 6, 0.05, -0.05)

    cfg = follow_eval.follow_env_config(EnvConfig(), steps=60)  # the feedback from 0.1 s: before the random policy falls
    env = GuideDogEnv(dataclasses.replace(cfg, perturb=dataclasses.replace(cfg.perturb, feedback_off_s=(0.1, 0.1))), num_envs=4)
    pol = policy.load(base_policy)
    per = jax.device_get(follow_eval.make_follow_eval(env, Offset(env, pol), 4, 60)(jax.random.PRNGKey(0)))
    have = np.asarray(per["feedback_steps"]) > 0
    assert have.any()
    np.testing.assert_allclose(np.asarray(per["correction_feedback"])[have], 0.05, rtol=1e-5)
    np.testing.assert_allclose(per["correction_free"], 0.05, rtol=1e-5)
    s = follow_eval.follow_summary(per, 60)
    assert abs(s["correction_feedback"] - 0.05) < 1e-6 and abs(s["correction_free"] - 0.05) < 1e-6
    plain = jax.device_get(follow_eval.make_follow_eval(env, PolicyController(env, pol), 4, 60)(jax.random.PRNGKey(0)))
    assert "correction_feedback" not in plain and "correction_feedback" not in follow_eval.follow_summary(plain, 60)

    class Decoder(PolicyController):  # names pull back / push forward right, the twists as "none"
        intent_params = {}

        def intent_probs(self, carry, state):
            fb = state.info["env"].perturb.feedback
            return jax.nn.one_hot(jnp.where(fb.intent < 2, fb.intent + 1, 0), 5)

    env = GuideDogEnv(dataclasses.replace(cfg, perturb=dataclasses.replace(cfg.perturb, feedback_off_s=(0.1, 0.1))), num_envs=8)
    per = jax.device_get(follow_eval.make_follow_eval(env, Decoder(env, pol), 8, 60)(jax.random.PRNGKey(0)))
    have = np.asarray(per["feedback_steps"]) > 0
    straight = np.asarray(per["intent"]) < 2
    assert (have & straight).any() and (have & ~straight).any()
    assert "intent_decoded" not in plain  # a controller without a decoder records none
    np.testing.assert_array_equal(per["intent_decoded"][have], straight[have].astype(np.float32))
    s = follow_eval.follow_summary(per, 60)
    w = np.asarray(per["feedback_steps"])
    assert abs(s["intent_decoded"] - w[straight].sum() / w.sum()) < 1e-6
    for i, name in enumerate(follow_eval.INTENT_NAMES):
        if s[f"{name}_episodes"]:
            assert s[f"{name}_decoded"] == (1.0 if i < 2 else 0.0)


def test_follow_fall_rate_counts_against_the_time_limit():
    from mjx_guidedog import follow_eval

    per = {"feedback_steps": np.array([0, 5, 9]), "force": np.array([0.0, 3.0, 4.0]), "along_command": np.array([0.0, 0.1, -0.2]),
           "followed": np.array([False, True, False]), "intent": np.array([0, 1, 2]), "episode_length": np.array([10, 20, 30]),
           "fall_cause": np.array([0, 0, 2])}
    s = follow_eval.follow_summary(per, 60)
    assert s["fell_rate"] == 1.0  # all three ended before 60 steps (the longest one too)
    assert s["episodes_with_feedback"] == 2 and s["followed_rate"] == 0.5
    assert s["fall_causes"] == {"contact": 2, "root_pos": 0, "root_rot": 1, "joint_limit": 0, "unstable": 0}
    assert s["push_forward_falls"]["contact"] == 1 and s["twist_left_falls"]["root_rot"] == 1
    assert follow_eval.follow_summary({**per, "episode_length": np.array([60, 60, 30])}, 60)["fell_rate"] == 1 / 3


@pytest.fixture(scope="module")
def smoke_runs(tmp_path_factory, base_policy):
    """One CLI smoke run of each fine-tuning stage on the small base policy: {stage: (dir, result)}.
    The two run side by side: each is mostly XLA compilation, one core's work, and CI has two. The
    residual keeps a snapshot every 4 of its 8 iterations."""
    root = tmp_path_factory.mktemp("smoke")
    extra = {"finetune": [], "residual": ["--set", "train.snapshot_every=4"]}
    procs = {stage: subprocess.Popen([sys.executable, "-m", "mjx_guidedog.train", "--stage", stage, "--preset", "smoke",
                                      "--init", str(base_policy), "--workdir", str(root / stage), *extra[stage]], env=ENV,
                                     stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
             for stage in ("finetune", "residual")}
    out = {}
    try:
        for stage, proc in procs.items():
            so, se = proc.communicate(timeout=1500)
            out[stage] = root / stage, subprocess.CompletedProcess(proc.args, proc.returncode, so, se)
    finally:
        for proc in procs.values():
            proc.kill()  # no-op for a finished one; a hung one must not outlive the session
    return out


@pytest.mark.parametrize("stage,outputs", [("finetune", ("policy.msgpack", "agent.msgpack")),
                                           ("residual", ("residual.msgpack", "classifier.msgpack"))])
def test_stage_smoke_run(smoke_runs, stage, outputs):
    wd, r = smoke_runs[stage]
    assert r.returncode == 0, r.stderr[-3000:]
    for f in ("config.json", "metrics.jsonl", "final_eval.json", "learning_curve.png") + outputs:
        assert (wd / f).is_file(), f
    assert any(p.name.isdigit() for p in (wd / "checkpoints").iterdir())
    rows = [json.loads(l) for l in (wd / "metrics.jsonl").read_text().splitlines()]
    assert rows[-1]["env_steps"] == 256
    if stage == "residual":
        assert any("classifier_loss" in row for row in rows)


def test_finetune_refuses_a_policy_of_other_layer_sizes_before_writing(tmp_path, base_policy):
    """The smoke preset's actor is (32, 32); a policy of other widths is refused with the flag to
    set, and no run directory is created."""
    wd = tmp_path / "ft"
    r = subprocess.run([sys.executable, "-m", "mjx_guidedog.train", "--stage", "finetune", "--preset", "smoke",
                        "--init", str(base_policy), "--set", "redq.actor_hidden=[48,48]", "--workdir", str(wd)],
                       env=ENV, capture_output=True, text=True, timeout=600)
    assert r.returncode == 2, r.stderr[-2000:]
    assert "redq.actor_hidden" in r.stderr and len(r.stderr.strip().splitlines()) == 1
    assert not wd.exists()


def test_follow_compare_puts_the_three_policies_in_one_table(smoke_runs, base_policy, tmp_path):
    """experiments/follow_compare.py on the two smoke runs: one column per controller (the base alone,
    the reward-fine-tuned policy, base + residual) with numbers in every summary row, the target
    check, JSON and PNG; runs from different base policies and incomplete run folders are refused
    in one line (exit 2) with nothing written."""
    import shutil

    ft, res = smoke_runs["finetune"][0], smoke_runs["residual"][0]
    script = Path(__file__).resolve().parents[1] / "experiments" / "follow_compare.py"
    out = tmp_path / "cmp"
    run = lambda *args: subprocess.run([sys.executable, str(script), *map(str, args)], env=ENV,  # noqa: E731
                                       capture_output=True, text=True, timeout=1500)
    r = run("--finetune", ft, "--residual", res, "--episodes", 2, "--out-dir", out)
    assert r.returncode == 0, r.stderr[-3000:]
    md = (out / "follow_compare.md").read_text()
    assert "| quantity | pre-trained | reward fine-tuned | residual |" in md
    push = [l for l in md.splitlines() if l.startswith("| return under random pushes (600 steps)")]
    assert len(push) == 1 and push[0].count("+-") == 3  # (the small base falls before any feedback begins)
    assert "| mean feedback force, residual / pre-trained |" in md
    data = json.loads((out / "follow_compare.json").read_text())
    assert list(data["results"]) == ["pre-trained", "reward fine-tuned", "residual"] and data["arm_tau_s"] == 0.5
    assert (out / "follow_compare.png").stat().st_size > 2000
    other = tmp_path / "other"  # the same residual run, but its config names another copy of the base
    shutil.copytree(res, other)
    shutil.copy(base_policy, tmp_path / "copy.msgpack")
    cfg = json.loads((other / "config.json").read_text())
    (other / "config.json").write_text(json.dumps({**cfg, "init": str(tmp_path / "copy.msgpack")}))
    r = run("--finetune", ft, "--residual", other, "--episodes", 2, "--out-dir", tmp_path / "bad")
    assert r.returncode == 2 and "different pre-trained policies" in r.stderr and not (tmp_path / "bad").exists()
    r = run("--residual", tmp_path, "--out-dir", tmp_path / "bad")
    assert r.returncode == 2 and "missing config.json" in r.stderr and not (tmp_path / "bad").exists()


def test_follow_scripts_read_a_moved_run_base_from_the_base_flag(smoke_runs, base_policy, tmp_path):
    """A residual run directory copied from the machine that trained it names its base by that
    machine's path (the GPU chain's /tmp/chain/pretrain): follow_compare.py and follow_report.py
    then stop with a one-line error naming that path, a --base that does not exist is refused, and
    nothing is written; with --base the base is read from there (the residual's frozen base is that
    policy's actor) while the run's own files are used as they are."""
    import importlib.util
    import shutil

    from mjx_guidedog import policy as policy_lib
    from mjx_guidedog.env import GuideDogEnv

    moved = tmp_path / "moved"
    shutil.copytree(smoke_runs["residual"][0], moved, ignore=shutil.ignore_patterns("snapshots", "checkpoints"))
    gone = tmp_path / "that_machine" / "pretrain"
    cfg = json.loads((moved / "config.json").read_text())
    (moved / "config.json").write_text(json.dumps({**cfg, "init": str(gone)}))
    exp = Path(__file__).resolve().parents[1] / "experiments"
    run = lambda script, *args: subprocess.run([sys.executable, str(exp / script), *map(str, args)], env=ENV,  # noqa: E731
                                               capture_output=True, text=True, timeout=600)
    for script, args in (("follow_compare.py", ("--residual", moved, "--out-dir", tmp_path / "out")),
                         ("follow_report.py", (moved,))):
        r = run(script, *args)
        assert r.returncode == 2 and str(gone) in r.stderr and len(r.stderr.strip().splitlines()) == 1, r.stderr[-2000:]
        r = run(script, *args, "--base", tmp_path / "nothing")
        assert r.returncode == 2 and "--base" in r.stderr and "not found" in r.stderr, r.stderr[-2000:]
    assert not (tmp_path / "out").exists() and not (moved / "follow_eval.json").exists()

    spec = importlib.util.spec_from_file_location("follow_compare_under_test", exp / "follow_compare.py")
    fc = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(fc)
    makers, env_cfg, init = fc.controllers(fc.parse_args(["--residual", str(moved), "--base", str(base_policy)]))
    assert init == str(base_policy) and list(makers) == ["pre-trained", "residual"]
    ctrl = makers["residual"](GuideDogEnv(env_cfg, num_envs=1))
    want = jax.tree_util.tree_leaves(policy_lib.load(base_policy).params)
    assert all(np.array_equal(a, b) for a, b in zip(jax.tree_util.tree_leaves(ctrl.base_actor), want, strict=True))
    # --perturb-set: another person for every column, checked as the flag's
    from mjx_guidedog.errors import GuidedogInputError

    args = ["--residual", str(moved), "--base", str(base_policy), "--perturb-set", "feedback_arm_relative=true",
            "--perturb-set", "feedback_stiffness=6"]
    _, other_env, _ = fc.controllers(fc.parse_args(args))
    assert (other_env.perturb.feedback_arm_relative, other_env.perturb.feedback_stiffness) == (True, 6.0)
    assert other_env.perturb.feedback_arm_tau_s == 0.5 and not env_cfg.perturb.feedback_arm_relative
    with pytest.raises(GuidedogInputError, match="--perturb-set.*feedback_stifness"):
        fc.controllers(fc.parse_args(args[:4] + ["--perturb-set", "feedback_stifness=6"]))


def test_follow_compare_decoder_column(smoke_runs, base_policy, tmp_path):
    """follow_compare.py --decoder: a missing file is refused by its flag (exit 2), a run whose env
    takes no reference command is refused in one line before anything is evaluated, and otherwise
    the column is the base plus the file's decoder command (its parameters, window and features, the
    residual's gain)."""
    import importlib.util

    from mjx_guidedog import policy as policy_lib
    from mjx_guidedog.agents import intent as intent_lib
    from mjx_guidedog.controllers import DecoderCommandController
    from mjx_guidedog.errors import GuidedogInputError

    spec = importlib.util.spec_from_file_location("follow_compare_decoder", Path(__file__).resolve().parents[1]
                                                  / "experiments" / "follow_compare.py")
    fc = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(fc)
    res = smoke_runs["residual"][0]
    with pytest.raises(SystemExit) as e:
        fc.parse_args(["--residual", str(res), "--decoder", str(tmp_path / "nothing.msgpack")])
    assert e.value.code == 2
    K, feats, F = 4, ["torque"], 12
    params = intent_lib.init_params(jax.random.PRNGKey(3), K, F, 8, np.zeros(F), np.ones(F))
    path = tmp_path / "decoder.msgpack"
    intent_lib.save_decoder(path, params, {"window": K, "features": feats})
    with pytest.raises(GuidedogInputError, match="reference command"):
        fc.controllers(fc.parse_args(["--residual", str(res), "--decoder", str(path)]))
    env_cfg = EnvConfig()
    env_cfg = dataclasses.replace(env_cfg, episode=dataclasses.replace(env_cfg.episode, reference_command=True))
    base = policy_lib.load(base_policy)
    ctrl = fc.decoder_maker(path, env_cfg, base, 2.0)("env")
    assert isinstance(ctrl, DecoderCommandController) and ctrl.policy is base and ctrl.env == "env"
    assert ctrl.gain == 2.0 and ctrl.window == K and ctrl.features == tuple(feats)
    for a, b in zip(jax.tree_util.tree_leaves(params), jax.tree_util.tree_leaves(ctrl.intent_params), strict=True):
        np.testing.assert_array_equal(a, b)


def test_snapshots_and_their_follow_evaluation(smoke_runs, tmp_path):
    """train.snapshot_every=4 keeps the residual's final files at iterations 4 and 8 (the last one
    holds the final parameters); experiments/follow_checkpoints.py evaluates every snapshot, the
    final files and the base alone on the same episodes with the parameters as arguments of one
    compiled rollout each, so the same parameters give the same numbers as the closure-built
    controller of the stage's own report; a run with nothing to evaluate is refused in one line."""
    import shutil

    from mjx_guidedog import follow_eval
    from mjx_guidedog.stages import offpolicy, residual

    res = smoke_runs["residual"][0]
    snaps = sorted(p.name for p in (res / "snapshots").iterdir())
    assert snaps == ["00000004", "00000008"]
    trainer, _ = residual.run_trainer(res)
    (t4, c4, m4), (t8, c8, m8), (tf, cf, mf) = (residual.load_trained(d, trainer)
                                                for d in (res / "snapshots" / "00000004", res / "snapshots" / "00000008", res))
    assert (m4["env_steps"], m4["iteration"], m8["env_steps"], mf["env_steps"]) == (128, 4, 256, 256)
    same = lambda a, b: all(np.array_equal(x, y) for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)))
    assert same((t8, c8), (tf, cf)) and not same(t4, t8)
    assert "snapshot_every" in offpolicy.LoopConfig(snapshot_every=-1).validate()

    script = Path(__file__).resolve().parents[1] / "experiments" / "follow_checkpoints.py"
    out = tmp_path / "fc"
    run = lambda *args: subprocess.run([sys.executable, str(script), *map(str, args)], env=ENV,  # noqa: E731
                                       capture_output=True, text=True, timeout=1500)
    r = run(res, "--episodes", 2, "--out-dir", out)
    assert r.returncode == 0, r.stderr[-3000:]
    data = json.loads((out / "follow_checkpoints.json").read_text())
    assert [row["label"] for row in data["rows"]] == ["base alone", "snapshot 4", "snapshot 8", "final"]
    assert [row["env_steps"] for row in data["rows"][1:]] == [128, 256, 256]
    assert data["results"]["snapshot 8"] == data["results"]["final"]
    # the closure-built controller of the stage's own report on the script's push episodes (the
    # key evaluate_controllers gives them: seed + 1); one compile, where evaluate_controller would
    # also compile both follow rollouts (the smoke base falls before any feedback begins)
    from mjx_guidedog.env import GuideDogEnv
    from mjx_guidedog.evaluation import eval_env_config, summarize

    cfg, make = residual.load_run(res)
    env = GuideDogEnv(eval_env_config(cfg.env, 600, "random", dr=False), num_envs=2)
    per = jax.device_get(follow_eval.make_follow_eval(env, make(env), 2, 600)(jax.random.PRNGKey(cfg.seed + 1)))
    own = follow_eval.finite(summarize({k: per[k] for k in ("episode_return", "episode_length")}))
    got = data["results"]["final"]["random_push"]
    assert np.isclose(got["episode_return"]["mean"], own["episode_return"]["mean"], rtol=1e-4, atol=1e-4)
    assert got["episode_length"] == own["episode_length"]
    md = (out / "follow_checkpoints.md").read_text()
    assert md.count("| snapshot ") == 2 and "| final | 256 |" in md and "| base alone |" in md
    assert (out / "follow_checkpoints.png").stat().st_size > 2000
    empty = tmp_path / "empty"
    empty.mkdir()
    shutil.copy(res / "config.json", empty)
    r = run(empty, "--episodes", 2)
    assert r.returncode == 2 and "train.snapshot_every" in r.stderr and len(r.stderr.strip().splitlines()) == 1
    assert not (empty / "follow_checkpoints").exists()


def test_mirror_weight_is_refused_where_there_is_no_mirror_image():
    """redq.mirror_weight: negative is refused everywhere, > 0 by the residual stage (its input,
    the base's features and the classifier's, has no mirror image), accepted by pretrain."""
    from mjx_guidedog.agents.redq import REDQConfig
    from mjx_guidedog.stages import pretrain, residual

    smoke = residual.PRESETS["smoke"]
    assert "mirror_weight" in dataclasses.replace(smoke, redq=dataclasses.replace(smoke.redq, mirror_weight=0.1)).validate()
    assert "mirror_weight" in REDQConfig(mirror_weight=-1.0).validate()
    pre = pretrain.PRESETS["smoke"]
    assert dataclasses.replace(pre, redq=dataclasses.replace(pre.redq, mirror_weight=0.1)).validate() is None


def test_follow_net_rows_subtract_the_force_free_twin():
    from mjx_guidedog import follow_eval

    per = {"feedback_steps": np.array([0, 5, 9, 4]), "force": np.array([0.0, 3.0, 4.0, 2.0]),
           "along_command": np.array([0.0, -0.1, 0.3, 0.2]), "followed": np.array([False, False, True, True]),
           "intent": np.array([0, 0, 1, 1]), "episode_length": np.array([60] * 4), "fall_cause": np.array([-1] * 4)}
    # the twin's own motion along the command: -0.3 (a base speeding up after the first second), +0.5, +0.1
    twin = {"feedback_steps": np.array([0, 5, 9, 4]), "along_command": np.array([0.0, -0.3, 0.5, 0.1])}
    s = follow_eval.follow_summary(per, 60, unaided=twin)
    assert s["followed_rate"] == 2 / 3  # raw: the pull back "failed", both pushes "followed"
    assert abs(s["pull_back_net_along"] - 0.2) < 1e-9  # -0.1 against the twin's -0.3
    assert abs(s["push_forward_net_along"] + 0.05) < 1e-9  # (-0.2 + 0.1) / 2
    assert abs(s["net_followed_rate"] - 2 / 3) < 1e-9  # +0.2, -0.2, +0.1
    assert "net_followed_rate" not in follow_eval.follow_summary(per, 60)  # no twin, no net rows
    # a twin that never reached the feedback leaves the pair out
    s = follow_eval.follow_summary(per, 60, unaided={**twin, "feedback_steps": np.array([0, 0, 9, 4])})
    assert s["pull_back_net_along"] != s["pull_back_net_along"] and abs(s["net_followed_rate"] - 0.5) < 1e-9


def test_the_force_free_twin_has_the_same_episodes_without_the_force(base_policy):
    from mjx_guidedog import follow_eval, policy
    from mjx_guidedog.controllers import PolicyController
    from mjx_guidedog.env import GuideDogEnv

    cfg = follow_eval.follow_env_config(EnvConfig(), steps=30)
    cfg = dataclasses.replace(cfg, perturb=dataclasses.replace(cfg.perturb, feedback_off_s=(0.1, 0.1)))
    pol = policy.load(base_policy)
    per = {}
    for name, c in (("force", cfg), ("twin", follow_eval.unaided_config(cfg))):
        env = GuideDogEnv(c, num_envs=4)
        per[name] = jax.device_get(follow_eval.make_follow_eval(env, PolicyController(env, pol), 4, 30)(jax.random.PRNGKey(3)))
    have = np.asarray(per["twin"]["feedback_steps"]) > 0
    assert have.any()
    np.testing.assert_array_equal(per["twin"]["intent"], per["force"]["intent"])
    np.testing.assert_array_equal(per["twin"]["start_clip_t"], per["force"]["start_clip_t"])
    assert np.all(np.asarray(per["twin"]["force"]) == 0) and np.all(np.asarray(per["force"]["force"])[have] > 0)


@pytest.mark.parametrize("stage", ["residual", "finetune"])
def test_the_stages_on_a_base_take_its_reference_anchoring(base_policy, tmp_path, stage):
    """A base trained with two re-anchorings per cycle and heading kept across them walks another
    reference under the defaults, so --init carries its anchoring over, and the way its speed
    factors split into clip rate and stride (a stride-trained base falls on a faster clip);
    a --set still wins."""
    from mjx_guidedog import train

    actor, norm, meta = checkpoint.load_policy(base_policy)
    meta["env"]["episode"].update(anchors_per_cycle=2, hold_heading_max_rad=0.3, anchor_phase=0.25,
                                  reference_stride_share=1.0, hold_progress_max_m=0.15)
    two = tmp_path / "anchors2.msgpack"
    checkpoint.save_policy(two, actor, norm, meta)

    def episode(*extra):
        _, cfg = train.resolve_config(train.build_parser().parse_args(["--stage", stage, "--init", str(two), *extra]))
        return cfg.env.episode

    ep = episode()
    assert (ep.anchors_per_cycle, ep.hold_heading_max_rad, ep.anchor_phase, ep.reference_stride_share) == (2, 0.3, 0.25, 1.0)
    assert ep.hold_progress_max_m == 0.15
    ep = episode("--set", "env.episode.anchors_per_cycle=1", "--set", "env.episode.hold_heading_max_rad=0.0",
                 "--set", "env.episode.reference_stride_share=0.5", "--set", "env.episode.hold_progress_max_m=0")
    assert (ep.anchors_per_cycle, ep.hold_heading_max_rad, ep.anchor_phase, ep.reference_stride_share) == (1, 0.0, 0.25, 0.5)
    assert ep.hold_progress_max_m == 0.0
    _, cfg = train.resolve_config(train.build_parser().parse_args(["--stage", stage, "--init", str(base_policy)]))
    ep = cfg.env.episode  # a default base
    assert ep.anchors_per_cycle == 1 and ep.hold_heading_max_rad == 0.0 and ep.reference_stride_share == 0.0
    assert ep.hold_progress_max_m == 0.0
