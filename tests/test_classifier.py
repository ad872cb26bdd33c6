"""The LSTM perturbation classifier: model shapes and parameter count, fitting a tiny dataset,
streaming == windowed, the dataset builder's window rule and label balance, dataset file
validation, and a `--stage classifier --preset smoke` CLI run.

Compiled functions are shared through module fixtures (the env rollout is the expensive part)."""

from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys
import types
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mjx_guidedog import classifier_data as cd
from mjx_guidedog.agents import classifier as clf
from mjx_guidedog.errors import GuidedogInputError

F, H, T = 12, 16, 12


# ------------------------------------------------------------------------------ model + fitting
def _toy(n=32, t=T, seed=0):
    """Label 1: a 1.9 Hz oscillation (a walking person) on a few joints; label 0: a constant
    offset of similar size (a push). Noise on every joint."""
    rng = np.random.default_rng(seed)
    labels = np.arange(n) % 2
    time_s = np.arange(t) * 0.033
    x = rng.normal(0, 0.3, (n, t, F))
    for i in range(n):
        amp = rng.uniform(1.0, 3.0)
        if labels[i]:
            x[i, :, :3] += amp * np.sin(2 * np.pi * 1.9 * time_s + rng.uniform(0, 2 * np.pi))[:, None]
        else:
            x[i, :, :3] += amp * rng.choice([-1, 1])
    return jnp.asarray(x, jnp.float32), jnp.asarray(labels, jnp.int32)


@pytest.fixture(scope="module")
def jfn():
    """Jitted pure functions shared by the tests (one compile per input shape)."""

    def evaluate(params, x, y):
        return (clf.classifier_logits(params, x), clf.predict(params, x), clf.classifier_loss(params, x, y),
                clf.classifier_accuracy(params, x, y))

    return types.SimpleNamespace(predict=jax.jit(clf.predict), evaluate=jax.jit(evaluate))


@pytest.fixture(scope="module")
def fitted(jfn):
    x, y = _toy()
    mean, std = x.reshape(-1, F).mean(0), x.reshape(-1, F).std(0)
    ts = clf.init(jax.random.PRNGKey(0), F, H, mean, std, lr=1e-2)
    loss0 = float(jfn.evaluate(ts.params, x, y)[2])
    norm0 = jax.tree_util.tree_map(np.asarray, ts.params["norm"])
    ts, m = clf.train_updates_jit(ts, x, y, jax.random.PRNGKey(1), num_updates=150, batch_size=32)
    return ts, x, y, loss0, norm0


def test_shapes_and_parameter_count(fitted, jfn):
    p = clf.init_params(jax.random.PRNGKey(0), 12, 64)
    # 4 gates x (12 x 64 input kernel + 64 x 64 recurrent kernel + 64 bias) + head 64 + 1
    assert clf.num_parameters(p) == clf.expected_num_parameters(12, 64) == 19777
    assert clf.num_parameters(p, trainable_only=False) == 19777 + 24  # + normaliser mean/std
    assert p["lstm"]["ii"]["kernel"].shape == (12, 64) and p["lstm"]["hi"]["kernel"].shape == (64, 64)
    ts, x, y, _, _ = fitted
    assert clf.num_parameters(ts.params) == clf.expected_num_parameters(F, H) == 1873
    logits, prob, loss, acc = jfn.evaluate(ts.params, x, y)
    assert logits.shape == prob.shape == (x.shape[0],) and loss.shape == acc.shape == ()
    assert bool(jnp.all((prob > 0) & (prob < 1)))
    np.testing.assert_allclose(np.asarray(prob), np.asarray(jax.nn.sigmoid(logits)), rtol=1e-6)


def test_update_is_pure_and_composable(fitted):
    ts, x, y, _, _ = fitted
    before = jax.tree_util.tree_map(np.asarray, ts.params)

    @jax.jit
    def step_and_grad(ts, q):
        new, m = clf.update(ts, clf.Batch(x, y))
        # the loss composes with another loss in one jitted gradient (what fine-tuning does)
        g = jax.grad(lambda p, q: clf.classifier_loss(p, x, y) + jnp.sum(q ** 2), argnums=(0, 1))(ts.params, q)
        return new, m, g

    new, m, g = step_and_grad(ts, jnp.ones(3))
    assert int(new.step) == int(ts.step) + 1 and set(m) == {"loss", "accuracy"}
    # the input state is untouched (pure), the parameters moved, the normaliser did not
    np.testing.assert_array_equal(np.asarray(ts.params["head"]["kernel"]), before["head"]["kernel"])
    assert not np.allclose(np.asarray(new.params["head"]["kernel"]), before["head"]["kernel"])
    np.testing.assert_array_equal(np.asarray(new.params["norm"]["std"]), before["norm"]["std"])
    assert np.all(np.asarray(g[0]["norm"]["mean"]) == 0)  # the normaliser never trains
    np.testing.assert_allclose(np.asarray(g[1]), 2.0)


def test_cosine_schedule_decays_the_learning_rate_to_zero():
    """decay_steps=3: the first updates move the head, the 4th (learning rate 0) leaves every
    parameter as it was; with the constant rate the 4th still moves it. The stage's
    train.lr_schedule takes only the two names."""
    from mjx_guidedog.stages.classifier import TrainConfig

    x, y = _toy()
    batch = clf.Batch(x[:16], y[:16])
    step = jax.jit(clf.update)
    for decay, still_moves in ((3, False), (0, True)):
        ts = clf.init(jax.random.PRNGKey(0), F, H, lr=1e-2, weight_decay=0.05, decay_steps=decay)
        first = np.asarray(ts.params["head"]["kernel"])
        for _ in range(3):
            ts, _ = step(ts, batch)
        third = jax.tree_util.tree_map(np.asarray, ts.params)
        assert not np.allclose(third["head"]["kernel"], first)
        ts, _ = step(ts, batch)
        same = all(np.array_equal(a, b) for a, b in zip(jax.tree_util.tree_leaves(third),
                                                        jax.tree_util.tree_leaves(jax.tree_util.tree_map(np.asarray, ts.params))))
        assert same != still_moves
    assert TrainConfig(lr_schedule="cosine").validate() is None
    assert "lr_schedule" in TrainConfig(lr_schedule="linear").validate()


def test_fits_a_tiny_dataset(fitted, jfn):
    ts, x, y, loss0, norm0 = fitted
    _, _, loss, acc = jfn.evaluate(ts.params, x, y)
    assert float(loss) < 0.25 * loss0, (loss0, float(loss))
    assert float(acc) == 1.0
    np.testing.assert_array_equal(np.asarray(ts.params["norm"]["mean"]), norm0["mean"])


def test_mirror_features():
    w = np.zeros((1, 2, 28), np.float32)
    w[0, :, 0] = 1.0  # FR hip abduction torque
    w[0, :, 1] = 2.0  # FR thigh torque
    w[0, :, 12 + 8] = 3.0  # RR calf velocity
    w[0, :, 24:28] = [0.1, 0.2, 0.3, 0.4]  # roll, pitch, roll rate, pitch rate
    m = clf.mirror_features(w, ("torque", "joint_vel", "imu"))
    expect = np.zeros_like(w)
    expect[0, :, 3], expect[0, :, 4] = -1.0, 2.0  # -> FL abduction (negated), FL thigh
    expect[0, :, 12 + 11] = 3.0  # -> RL calf
    expect[0, :, 24:28] = [-0.1, 0.2, -0.3, 0.4]
    np.testing.assert_allclose(m, expect)
    np.testing.assert_allclose(clf.mirror_features(m, ("torque", "joint_vel", "imu")), w)
    np.testing.assert_allclose(np.asarray(clf.mirror_features(jnp.asarray(w[..., :12]))), expect[..., :12])


# ------------------------------------------------------------------------------------ streaming
@pytest.fixture(scope="module")
def stream_fns():
    def run(params, xs, window):
        carry = clf.stream_init(params, window, batch_shape=xs.shape[1:2])
        return jax.lax.scan(lambda c, x: clf.stream_step(params, c, x), carry, xs)

    return jax.jit(run, static_argnums=2)


def test_streaming_equals_windowed(fitted, stream_fns, jfn):
    ts, x, _, _, _ = fitted
    run, pred = stream_fns, jfn.predict
    params = ts.params
    rng = np.random.default_rng(3)
    n_steps, n_env = 3 * T + 5, 3
    xs = jnp.asarray(rng.normal(0, 2.0, (n_steps, n_env, F)), jnp.float32)  # (time, env, F)
    seq = jnp.swapaxes(xs, 0, 1)  # (env, time, F)
    # recurrent: after n steps from a zero carry == the windowed model over those n steps
    _, p_rec = run(params, xs, None)
    for n in (T, n_steps):
        np.testing.assert_allclose(np.asarray(p_rec[n - 1]), np.asarray(pred(params, seq[:, :n])), atol=1e-5)
    # sliding window T: every step n >= T == the windowed model over the last T steps ...
    _, p_sl = run(params, xs, T)
    ends = np.arange(T, n_steps + 1)
    wins = jnp.stack([seq[:, e - T:e] for e in ends], 0).reshape(-1, T, F)
    expect = np.asarray(pred(params, wins)).reshape(len(ends), n_env)
    np.testing.assert_allclose(np.asarray(p_sl[T - 1:]), expect, atol=1e-5)
    # ... and before T steps, the windowed model over all steps so far
    np.testing.assert_allclose(np.asarray(p_sl[4]), np.asarray(pred(params, seq[:, :5])), atol=1e-5)
    # a real difference: past T steps the recurrent and sliding outputs disagree somewhere
    assert np.max(np.abs(np.asarray(p_rec[T:]) - np.asarray(p_sl[T:]))) > 1e-4


def test_env_stream_step_resets_on_done(fitted):
    params = fitted[0].params
    carry = clf.stream_init(params, T, batch_shape=(2,))
    tq = jnp.asarray(np.random.default_rng(0).normal(0, 3, (2, F)), jnp.float32)
    state = types.SimpleNamespace(info={"env": types.SimpleNamespace(torque=tq)}, done=jnp.asarray([0.0, 1.0]))
    carry, prob = clf.env_stream_step(params, carry, None, state)
    _, expect = clf.stream_step(params, clf.stream_init(params, T, (2,)), tq)
    assert float(prob[0]) == pytest.approx(float(expect[0]), abs=1e-6) and float(prob[1]) == 0.0
    assert int(carry.n[0]) == 1 and int(carry.n[1]) == 0
    assert float(jnp.abs(carry.h[1]).max()) == 0.0 and float(jnp.abs(carry.h[0]).max()) > 0.0


# ------------------------------------------------------------------------------ window rule
def test_window_rule_on_a_hand_made_trajectory():
    S, E = 40, 1
    z = np.zeros((S, E), bool)
    rec = {"done": z.copy(), "gait": z.copy(), "feedback": z.copy(), "push": z.copy()}
    rec["gait"][20:40] = True  # a person from step 20 on
    rec["push"][5:15] = True  # a push over steps 5..14
    rec["done"][30] = True  # an episode reset at step 30
    ends, envs, kinds = cd.candidates(rec, window=6, label_steps=3, stride=1)
    got = dict(zip(ends.tolist(), kinds.tolist()))
    assert 5 not in got and 6 not in got  # the push began inside the last 3 steps: dropped
    assert got[7] == cd.PUSH  # pushed during steps 5, 6, 7
    assert got[9] == cd.PUSH  # pushed during steps 7, 8, 9
    assert got[18] == cd.NONE  # steps 16..18 force-free (the window still holds the push's end)
    assert 21 not in got  # the person started at 20: only 2 of the last 3 steps -> ambiguous
    assert got[22] == cd.GAIT and got[29] == cd.GAIT
    assert not any(30 <= e <= 35 for e in got)  # windows holding the done step span a reset
    assert got[36] == cd.GAIT
    assert 15 not in got and 16 not in got  # the push ended inside the last 3 steps
    _, _, k2 = cd.candidates(rec, window=6, label_steps=3, stride=4)
    assert len(k2) < len(kinds)


def test_augment_people_cadence_and_amplitude():
    a = np.stack([np.arange(11.0), 2 * np.arange(11.0), np.ones(11)], -1)
    v = np.full(11, 1.2)
    acc, spd, mass, ids = cd.augment_people([a], [v], [70.0], ["P01"], amps=(0.5, 1.0), rates=(1.0, 2.0))
    assert ids == ["P01@a0.5r1", "P01", "P01@a0.5r2", "P01@a1r2"]
    np.testing.assert_array_equal(acc[1], a)  # amp = rate = 1: the person as recorded
    assert mass == [35.0, 70.0, 35.0, 70.0]  # the force scales through the mass
    np.testing.assert_allclose(acc[3], a[::2])  # twice the cadence: every other sample, 6 of 11
    np.testing.assert_allclose(spd[3], 2.4)
    acc, *_ = cd.augment_people([a], [v], [70.0], ["P01"], rates=(1.5,))
    np.testing.assert_allclose(acc[0][:, 0], np.arange(7) * 1.5)  # linear interpolation at t x 1.5


def test_gait_banks_augment_training_people_only():
    plain, aug = cd.gait_banks(0.033), cd.gait_banks(0.033, amps=(0.8, 1.25), rates=(0.9, 1.1))
    assert len(set(aug["train"][1])) == 4 * len(set(plain["train"][1]))
    assert set(aug["heldout"][1]) == set(plain["heldout"][1])  # test people as recorded
    held = aug["heldout"][0]
    for j, pid in enumerate(aug["heldout"][1][:2]):  # same samples as the unaugmented bank's slot
        i = plain["heldout"][1].index(pid)
        n = int(plain["heldout"][0].length[i])
        assert int(held.length[j]) == n
        np.testing.assert_array_equal(np.asarray(held.accel[j, :n]), np.asarray(plain["heldout"][0].accel[i, :n]))
    assert aug["train"][0].accel.shape == held.accel.shape  # one compiled rollout serves both


def test_gait_banks_synthetic_people_join_the_training_bank_only():
    from mjx_guidedog.gait import dsp
    from mjx_guidedog.gait import generate as gen

    plain, syn = cd.gait_banks(0.033), cd.gait_banks(0.033, synthetic=3)
    files = list(dict.fromkeys(plain["train"][1]))
    assert list(dict.fromkeys(syn["train"][1])) == files + ["S11", "S12", "S13"]
    assert set(syn["heldout"][1]) == set(plain["heldout"][1])  # the test people as recorded
    bank, ids = syn["train"]
    j = ids.index("S12")  # person index 11 of the generator that wrote gait_data/
    want = dsp.resample(gen.generate_person(gen.DEFAULT_SEED, 11).accel, gen.FS, 1 / 0.033)
    n = int(bank.length[j])
    assert n == len(want)
    np.testing.assert_allclose(np.asarray(bank.accel[j, :n]), want, atol=1e-5)
    for i, pid in enumerate(ids[: len(files)]):  # a new person, not a copy of a file's
        m = min(n, int(bank.length[i]))
        assert not np.allclose(np.asarray(bank.accel[i, :m]), np.asarray(bank.accel[j, :m]), atol=0.05), pid
    assert bank.accel.shape == syn["heldout"][0].accel.shape  # one compiled rollout serves both


# --------------------------------------------------------------------------------- the builder
def _smoke_data():
    from mjx_guidedog.stages.classifier import PRESETS

    return PRESETS["smoke"].data, PRESETS["smoke"].env  # the CLI smoke run reuses this train set


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    """The smoke preset's train and test sets (one compiled rollout serves both splits)."""
    cfg, env_cfg = _smoke_data()
    collectors = {}
    train = cd.build_split(cfg, env_cfg, "train", collectors=collectors, progress=False)
    test = cd.build_split(cfg, env_cfg, "test", collectors=collectors, progress=False)
    d = tmp_path_factory.mktemp("cls_data")
    cd.save_dataset(d / "train.npz", train)
    cd.save_dataset(d / "test.npz", test)
    return cfg, train, d / "train.npz", collectors, test, d / "test.npz"


def test_builder_balance_and_contents(built):
    cfg, data = built[:2]
    n = cfg.train_windows
    assert data["windows"].shape == (n, 16, 12) and data["windows"].dtype == np.float32
    assert int(data["labels"].sum()) == n // 2  # balanced labels
    counts = data["header"]["counts"]
    assert counts["none"] + counts["push"] == n // 2 and counts["gait"] + counts["gait+push"] == n // 2
    # equal shares per balance group whenever the rollouts gave enough candidates
    cand = data["header"]["collection"]["both"]["candidates"]
    for kind in ("none", "push", "gait", "gait+push"):
        if min(cand[k] for k in ("none", "push", "gait", "gait+push")) >= n // 4:
            assert counts[kind] == n // 4, counts
    assert cand["none"] >= n // 4 or counts["none"] == cand["none"]
    np.testing.assert_array_equal(data["condition"], 0)
    np.testing.assert_array_equal(data["labels"], np.isin(data["kind"], cd.HUMAN_KINDS))
    # torques are physical (N m, within the motor limit) and vary
    assert np.abs(data["windows"]).max() <= 35.5 + 1e-3 and data["windows"].std() > 0.1
    # gait windows name training people, pushes and none do not
    from mjx_guidedog import gait

    people = data["header"]["people"]
    assert people == gait.bank_ids("train")
    g = np.isin(data["kind"], (cd.GAIT, cd.GAIT_PUSH))
    assert np.all((data["person"][g] >= 0) & (data["person"][g] < len(people))) and np.all(data["person"][~g] == -1)
    # forces: every labelled-1 and push window had a force, none windows had none
    assert np.all(data["force"][data["kind"] == cd.NONE] == 0)
    assert np.all(data["force"][data["kind"] == cd.PUSH] >= 5.0 - 1e-3)
    ov = data["header"]["force_overlap"]
    assert ov["push_in_human_force_band"] is not None and "gait" in ov["force_n"]
    assert data["header"]["gait_split"] == "train" and data["header"]["rng_fold"] == 0
    # the test set: held-out people only, a fresh seed stream, the same balance
    test = built[4]
    assert test["header"]["gait_split"] == "heldout" and test["header"]["rng_fold"] == 1
    held = set(gait.bank_ids("heldout"))
    g = np.isin(test["kind"], (cd.GAIT, cd.GAIT_PUSH))
    assert g.any() and {test["header"]["people"][i] for i in test["person"][g]} <= held
    assert not held & set(people)
    assert int(test["labels"].sum()) == cfg.test_windows // 2
    assert not np.array_equal(test["windows"][:8], data["windows"][:8])


def test_seen_split_is_training_people_with_a_fresh_stream(built):
    cfg, train, collectors = built[0], built[1], built[3]
    seen = cd.build_split(dataclasses.replace(cfg, seen_windows=64), _smoke_data()[1], "seen",
                          collectors=collectors, progress=False)
    h = seen["header"]
    assert h["gait_split"] == "train" and h["rng_fold"] == 2 and h["split"] == "seen"
    assert h["people"] == train["header"]["people"]
    assert len(seen["labels"]) == 64 and int(seen["labels"].sum()) == 32
    assert not np.array_equal(seen["windows"][:8], train["windows"][:8])
    with pytest.raises(ValueError, match="split must be one of"):
        cd.build_split(cfg, _smoke_data()[1], "val", collectors=collectors, progress=False)
    # asking a finished run for a seen set keeps its train/test sets; the seen set's size matters to it
    from mjx_guidedog.stages import classifier as stage

    run_cfg = dataclasses.replace(stage.PRESETS["smoke"], data=dataclasses.replace(cfg, seen_windows=64))
    assert stage._data_matches(train["header"], run_cfg) and stage._data_matches(h, run_cfg)
    bigger = dataclasses.replace(run_cfg, data=dataclasses.replace(cfg, seen_windows=128))
    assert stage._data_matches(train["header"], bigger) and not stage._data_matches(h, bigger)
    other = dataclasses.replace(run_cfg, data=dataclasses.replace(cfg, synthetic_people=2))
    assert not stage._data_matches(train["header"], other)


def test_dataset_round_trip(built):
    _, data, path = built[:3]
    back = cd.load_dataset(path)
    for k in cd.ARRAYS:
        np.testing.assert_array_equal(back[k], data[k])
    assert back["header"]["format"] == cd.FORMAT and back["header"]["version"] == cd.VERSION
    assert back["header"]["data_config"]["window"] == 16


def _rewrite(src: Path, dst: Path, drop=(), **changes):
    with np.load(src) as z:
        arrays = {k: z[k] for k in z.files if k not in drop}
    for k, v in changes.items():
        arrays[k] = v
    np.savez(dst, **arrays)
    return dst


def test_bad_dataset_files(built, tmp_path):
    _, data, path = built[:3]
    header = json.loads(str(np.load(path)["header"]))
    w, lab = data["windows"], data["labels"]
    nan = w.copy()
    nan[3, 2, 1] = np.nan
    bad_label = lab.copy()
    bad_label[0] = 2
    cases = {
        "missing.npz": (dict(drop=("labels",)), "missing array 'labels'"),
        "shape.npz": (dict(windows=w[:, :, :6]), "expected (N, 16, 12)"),
        "ndim.npz": (dict(windows=w[:, 0]), "expected 3 dimensions"),
        "rows.npz": (dict(kind=data["kind"][:-1]), "rows"),
        "version.npz": (dict(header=np.asarray(json.dumps({**header, "version": 99}))), "version 99"),
        "format.npz": (dict(header=np.asarray(json.dumps({**header, "format": "x"}))), "not a classifier dataset"),
        "label.npz": (dict(labels=bad_label), "labels must be integers 0 or 1"),
        "nan.npz": (dict(windows=nan), "NaN"),
        "noheader.npz": (dict(drop=("header",)), "header"),
    }
    for name, (kw, msg) in cases.items():
        p = _rewrite(path, tmp_path / name, **kw)
        with pytest.raises(GuidedogInputError) as e:
            cd.load_dataset(p)
        assert str(p) in str(e.value) and msg in str(e.value), (name, str(e.value))
    junk = tmp_path / "junk.npz"
    junk.write_bytes(b"not a zip")
    with pytest.raises(GuidedogInputError, match="not a dataset"):
        cd.load_dataset(junk)
    with pytest.raises(GuidedogInputError, match="not found"):
        cd.load_dataset(tmp_path / "absent.npz")


# ---------------------------------------------------------------------- baseline + export helpers
def test_threshold_baseline_is_exhaustive():
    s = np.array([0.1, 0.2, 0.3, 0.8, 0.9, 1.0])
    thr, sign, acc = clf.fit_threshold(s, np.array([0, 0, 0, 1, 1, 1]))
    assert acc == 1.0 and sign == 1 and 0.3 < thr < 0.8
    thr, sign, acc = clf.fit_threshold(s, np.array([1, 1, 1, 0, 0, 1]))
    assert sign == -1 and acc == pytest.approx(5 / 6)
    w = np.zeros((2, 4, 12))
    w[1, ::2, 0] = 2.0  # alternating +-1 about the mean on one joint
    np.testing.assert_allclose(clf.deviation_scores(w), [0.0, 1.0])
    m = clf.binary_metrics(np.array([1, 1, 0, 0]), np.array([1, 0, 0, 1]))
    assert (m["tp"], m["fp"], m["tn"], m["fn"]) == (1, 1, 1, 1) and m["precision"] == 0.5


def test_export_round_trip_and_write_classifier(fitted, tmp_path, built):
    params = fitted[0].params
    clf.save_classifier(tmp_path / "classifier.msgpack", params, {"window": T})
    back, meta = clf.load_classifier(tmp_path)
    assert meta["window"] == T and meta["hidden"] == H and meta["feature_dim"] == F
    x = fitted[1][:4]
    np.testing.assert_allclose(np.asarray(clf.predict(back, x)), np.asarray(clf.predict(params, x)), atol=1e-6)
    (tmp_path / "bad.msgpack").write_bytes(b"\x00\x01")
    with pytest.raises(GuidedogInputError, match="not a classifier file"):
        clf.load_classifier(tmp_path / "bad.msgpack")
    # write_classifier: into EnvExtras.classifier and (when the obs has it) obs[..., 160]
    col = next(iter(built[3].values()))
    s = col.reset(jax.random.PRNGKey(0))
    s = s.replace(obs=jnp.zeros((s.obs.shape[0], 161)))
    env = types.SimpleNamespace(cfg=types.SimpleNamespace(obs=types.SimpleNamespace(classifier_input=True)))
    prob = jnp.linspace(0, 1, s.obs.shape[0])
    s2 = clf.write_classifier(env, s, prob)
    np.testing.assert_allclose(np.asarray(s2.info["env"].classifier), np.asarray(prob))
    np.testing.assert_allclose(np.asarray(s2.obs[:, 160]), np.asarray(prob))
    # the real env's features: torque (N m) of the batched state
    assert clf.step_features(col.env, s2).shape == (s.obs.shape[0], 12)


def test_policy_hook(built, tmp_path):
    """--init: a pre-trained policy bundle drives the collection env through policy.load().act."""
    from mjx_guidedog import checkpoint
    from mjx_guidedog import config as config_lib
    from mjx_guidedog.agents import networks as nets
    from mjx_guidedog.env import EnvConfig, ObsConfig

    col = next(iter(built[3].values()))

    def bundle(name, env_cfg, obs_dim):
        actor = nets.Actor((16,), 12)
        params = actor.init(jax.random.PRNGKey(0), jnp.zeros((1, obs_dim)))
        norm = {"mean": np.zeros(obs_dim, np.float32), "var": np.ones(obs_dim, np.float32), "count": np.float32(1.0)}
        checkpoint.save_policy(tmp_path / name, params, norm, {"obs_dim": obs_dim, "action_dim": 12,
                                                                 "env": config_lib.to_dict(env_cfg)})
        return str(tmp_path / name)

    act = cd.policy_controller(bundle("ok.msgpack", EnvConfig(), 160), col.env)
    s = col.reset(jax.random.PRNGKey(0))
    a = np.asarray(jax.jit(act)(s))
    assert a.shape == (s.obs.shape[0], 12) and np.all(np.abs(a) <= 1.0) and a.std() > 0
    wide = bundle("wide.msgpack", EnvConfig(obs=ObsConfig(classifier_input=True)), 161)
    with pytest.raises(GuidedogInputError, match="161-D observations"):
        cd.policy_controller(wide, col.env)


# ----------------------------------------------------------------------------------------- CLI
def _cli(args, cwd, timeout=240):
    env = {**os.environ, "JAX_PLATFORMS": "cpu"}
    return subprocess.run([sys.executable, "-m", "mjx_guidedog.train", "--stage", "classifier", *args],
                          cwd=cwd, env=env, capture_output=True, text=True, timeout=timeout)


def test_cli_smoke_run(built, tmp_path):
    """The smoke preset end to end on the fixture's datasets (built by the same builder the stage
    calls; reusing them keeps the env compile out of the subprocess)."""
    train_path, test_path = built[2], built[5]
    run_dir = tmp_path / "run"
    r = _cli(["--preset", "smoke", "--workdir", str(run_dir), "--set", f"data.train_file={train_path}",
              "--set", f"data.test_file={test_path}"], tmp_path)
    assert r.returncode == 0, r.stderr[-3000:]
    cfg = json.loads((run_dir / "config.json").read_text())
    assert cfg["preset"] == "smoke" and cfg["data"]["train_file"] == str(train_path)
    rows = [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines()]
    assert any("loss" in r_ for r_ in rows)
    last = rows[-1]
    for k in ("train/accuracy", "test/accuracy", "test/precision", "test/recall", "baseline/test/accuracy"):
        assert 0.0 <= last[k] <= 1.0
    assert sorted(int(p.name) for p in (run_dir / "checkpoints").iterdir() if p.name.isdigit())[-1] == 60
    params, meta = clf.load_classifier(run_dir / "classifier.msgpack")
    assert meta["window"] == 16 and clf.hidden_size(params) == 16
    res = json.loads((run_dir / "results.json").read_text())
    assert res["datasets"]["test"]["header"]["gait_split"] == "heldout"
    from mjx_guidedog import gait

    per_person = res["lstm"]["test"]["per_person_gait_accuracy"]
    assert per_person and set(per_person) <= set(gait.bank_ids("heldout"))
    assert all(0.0 <= v <= 1.0 for v in per_person.values())
    assert set(res["sweep"]) == {"8", "16"}
    assert (run_dir / "confusion.png").stat().st_size > 1000
    assert (run_dir / "accuracy_vs_window.png").stat().st_size > 1000
    # a rerun of the finished run resumes from its last checkpoint and repeats nothing
    r2 = _cli(["--preset", "smoke", "--workdir", str(run_dir), "--set", f"data.train_file={train_path}",
               "--set", f"data.test_file={test_path}"], tmp_path)
    assert r2.returncode == 0, r2.stderr[-3000:]
    rows2 = [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines()]
    assert len(rows2) == len(rows)


def test_cli_bad_dataset_file(tmp_path):
    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"junk")
    r = _cli(["--preset", "smoke", "--workdir", str(tmp_path / "r"), "--set", f"data.train_file={bad}"], tmp_path, 120)
    assert r.returncode == 2
    assert r.stderr.strip().splitlines()[-1].startswith("error: ") and str(bad) in r.stderr


POLICY = Path(__file__).resolve().parents[1] / "experiments" / "results" / "pretrain_gpu_h100_both_rsi" / "policy.msgpack"


@pytest.mark.skipif(not POLICY.is_file(), reason="no committed pre-trained policy")
def test_init_policy_drives_the_collection():
    """--init: the pre-trained policy (deterministic) acts in the collection env instead of the
    scripted controller; a policy of another observation layout is refused by name."""
    from mjx_guidedog import policy
    from mjx_guidedog.env import GuideDogEnv

    _, env_cfg = _smoke_data()
    env = GuideDogEnv(env_cfg, num_envs=3)
    state = jax.vmap(env.reset)(jax.random.split(jax.random.PRNGKey(0), 3))
    a = np.asarray(cd.policy_controller(str(POLICY), env)(state))
    assert a.shape == (3, 12) and np.all(np.isfinite(a)) and np.all(np.abs(a) <= 1.0 + 1e-6)
    np.testing.assert_allclose(a, np.asarray(policy.load(POLICY).act(state.obs)), atol=1e-6)
    narrow = types.SimpleNamespace(observation_size=env.observation_size + 1)
    with pytest.raises(GuidedogInputError, match="observations"):
        cd.policy_controller(str(POLICY), narrow)


def test_max_wall_s_stops_the_main_model_and_a_rerun_resumes(built, tmp_path):
    """train.max_wall_s (seconds since the stage began): a budget already spent when training
    starts stops the main model after its first chunk (log_every updates); the stage still
    evaluates, checkpoints that step and records it; a rerun without the cap resumes to the end."""
    from mjx_guidedog import checkpoint as ckpt
    from mjx_guidedog.stages import classifier as stage

    base = stage.PRESETS["smoke"]
    base = dataclasses.replace(base, data=dataclasses.replace(base.data, train_file=str(built[2]),
                                                              test_file=str(built[5])))
    capped = dataclasses.replace(base, train=dataclasses.replace(base.train, max_wall_s=1e-6))
    assert capped.train.validate() is None
    assert stage.run(capped, tmp_path, progress=False) == 0
    n, total = base.train.log_every, base.train.updates
    res = json.loads((tmp_path / "results.json").read_text())
    assert res["train_info"]["updates"] == n < total and res["train_info"]["stopped_by_max_wall_s"]
    assert ckpt.manager(tmp_path).latest_step() == n
    final = [json.loads(line) for line in (tmp_path / "metrics.jsonl").read_text().splitlines()][-1]
    assert final["step"] == n and 0.0 <= final["test/accuracy"] <= 1.0
    assert stage.run(base, tmp_path, progress=False) == 0
    res = json.loads((tmp_path / "results.json").read_text())
    assert res["train_info"]["resumed_from"] == n and res["train_info"]["updates"] == total
    assert not res["train_info"]["stopped_by_max_wall_s"]
    assert "max_wall_s" in dataclasses.replace(base.train, max_wall_s=-1.0).validate()
    assert "cosine" in dataclasses.replace(capped.train, lr_schedule="cosine").validate()


def test_norm_stats_in_chunks_equal_the_whole_array():
    from mjx_guidedog.stages.classifier import _norm_stats

    rng = np.random.default_rng(3)
    w = (rng.normal(0, 1, (37, 9, 5)) * [1, 10, 100, 0.1, 1] + [0, 5, -50, 1e3, 0]).astype(np.float32)
    flat = w.reshape(-1, 5).astype(np.float64)
    for rows in (1, 7, 333, 1 << 20):  # chunks that split windows, one that holds everything
        mean, std = _norm_stats(w, chunk_rows=rows)
        assert mean.dtype == std.dtype == np.float32
        np.testing.assert_allclose(mean, flat.mean(0), rtol=1e-6)
        np.testing.assert_allclose(std, flat.std(0), rtol=1e-5)
