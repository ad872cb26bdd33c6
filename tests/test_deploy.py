"""Export, the Policy loader and the MuJoCo C deployment loop: build, C vs JAX parity (actions,
first observation, a few closed-loop steps against the MJX env), the per-step CSV and the gait
force, bad input, and AddressSanitizer/UBSan on corrupt exports."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mjx_guidedog import checkpoint, config, deploy, export, paths, policy
from mjx_guidedog.agents.networks import Actor
from mjx_guidedog.env import EnvConfig

PHASES = np.linspace(0.0, 0.6, 8).astype(np.float32)  # 0.6 s > one 0.633 s cycle minus 12 steps: wraps
CLOSED_LOOP_STEPS = 12


def _meta(cfg=EnvConfig()):
    return {"stage": "pretrain", "obs_dim": 160, "action_dim": 12, "actor_hidden": [512, 256],
            "env": config.to_dict(cfg)}


def _actor(seed: int, out_scale: float):
    p = Actor().init(jax.random.PRNGKey(seed), jnp.zeros((1, 160)))
    mlp = dict(p["params"]["mlp"])
    mlp["dense_2"] = {"kernel": mlp["dense_2"]["kernel"] * out_scale, "bias": mlp["dense_2"]["bias"]}
    return {"params": {"mlp": mlp}}


def _normalizer(seed: int = 0):
    """Not the identity: a mean, spread variances and some below the 1e-2 std floor."""
    rng = np.random.default_rng(seed)
    var = rng.uniform(0.2, 2.0, 160).astype(np.float32)
    var[::17] = 1e-6
    return {"mean": (0.05 * rng.standard_normal(160)).astype(np.float32), "var": var, "count": np.float32(30000)}


def _run(binary, *args, env=None, **kw):
    return subprocess.run([str(binary), *map(str, args)], capture_output=True, text=True, env=env, **kw)


@pytest.fixture(scope="module")
def binary():
    return deploy.build()


@pytest.fixture(scope="module")
def bundles(tmp_path_factory):
    """Two fresh actors in the training bundle format, exported: 'quiet' (output layer x 0.1:
    stays up) and 'wild' (as initialised: falls within a few steps)."""
    root = tmp_path_factory.mktemp("bundles")
    out = {}
    for name, seed, scale in (("quiet", 0, 0.1), ("wild", 1, 1.0)):
        ckpt = root / f"{name}.msgpack"
        checkpoint.save_policy(ckpt, _actor(seed, scale), _normalizer(seed), _meta())
        assert export.main(["--checkpoint", str(ckpt), "--out", str(root / f"{name}_export")]) == 0
        out[name] = (ckpt, root / f"{name}_export", policy.load(ckpt))
    return out


@pytest.fixture()
def broken(bundles, tmp_path):
    """A fresh copy of the quiet export to damage."""
    dst = tmp_path / "export"
    shutil.copytree(bundles["quiet"][1], dst)
    return dst


# ----------------------------------------------------------------------------- export + policy
def test_export_contents(bundles):
    ckpt, exp, pol = bundles["quiet"]
    doc = json.loads((exp / "export.json").read_text())
    import mujoco

    assert doc["format"] == export.FORMAT and doc["format_version"] == export.FORMAT_VERSION
    assert doc["mujoco_version"] == mujoco.mj_versionString()
    layers = doc["policy"]["layers"]
    assert [(l["in"], l["out"], l["activation"]) for l in layers] == [(160, 512, "relu"), (512, 256, "relu"), (256, 24, "none")]
    assert (exp / "weights.bin").stat().st_size == 4 * doc["policy"]["weights_count"] == 4 * (160 * 512 + 512 + 512 * 256 + 256 + 256 * 24 + 24)
    w = np.fromfile(exp / "weights.bin", "<f4")
    k1 = np.asarray(pol.params["params"]["mlp"]["dense_1"]["kernel"])
    np.testing.assert_array_equal(w[layers[1]["kernel_offset"]:layers[1]["kernel_offset"] + k1.size].reshape(512, 256), k1)
    np.testing.assert_array_equal(np.asarray(doc["normalizer"]["var"], np.float32), _normalizer(0)["var"])
    assert doc["observation"]["future_steps"] == [1, 2, 10, 30] and doc["observation"]["history"] == 3
    assert doc["control"]["filter"]["b"] == pytest.approx([0.066325, 0.132651, 0.066325], abs=1e-6)
    assert doc["control"]["filter"]["a"] == pytest.approx([1, -1.151105, 0.416406], abs=1e-6)
    assert doc["robot"]["torque_limit"] == 35.5 and doc["control"]["latency"] == 0.002
    assert {f["path"] for f in doc["model"]["files"]} == {"scene.xml", "a1_harness.xml"}
    assert doc["model"]["files"][0]["sha256"] == export.sha256_file(paths.scene_xml())
    assert (exp / "motion.txt").read_bytes() == (paths.motion_dir() / "pace_a1h.txt").read_bytes()
    assert config.from_dict(EnvConfig, doc["env_config"]) == EnvConfig()
    assert not [p for p in exp.parent.iterdir() if p.name.startswith(".")]  # no temporary dirs left


def test_policy_act_is_the_documented_formula(bundles):
    _, _, pol = bundles["quiet"]
    assert pol.env_config == EnvConfig() and pol.obs_dim == 160
    obs = np.random.default_rng(1).normal(0, 3, (5, 160)).astype(np.float32)
    n = _normalizer(0)
    x = np.clip((obs - n["mean"]) / np.maximum(np.sqrt(n["var"]), 1e-2), -5, 5)
    mlp = pol.params["params"]["mlp"]
    for i in range(3):
        x = x @ np.asarray(mlp[f"dense_{i}"]["kernel"]) + np.asarray(mlp[f"dense_{i}"]["bias"])
        x = np.maximum(x, 0) if i < 2 else np.tanh(x[:, :12])
    np.testing.assert_allclose(np.asarray(jax.jit(pol.act)(jnp.asarray(obs))), x, atol=2e-6)


def test_bad_checkpoint_gives_one_error_and_writes_nothing(tmp_path, capsys):
    bad = tmp_path / "bad.msgpack"
    bad.write_bytes(b"\x00\x01not msgpack")
    out = tmp_path / "out"
    assert export.main(["--checkpoint", str(bad), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "bad.msgpack" in err[0] and "not a policy file" in err[0]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bad.msgpack"]
    # a bundle whose normaliser does not fit the actor
    n = _normalizer()
    n["mean"] = n["mean"][:100]
    checkpoint.save_policy(tmp_path / "mismatch.msgpack", _actor(0, 1.0), n, _meta())
    assert export.main(["--checkpoint", str(tmp_path / "mismatch.msgpack"), "--out", str(out)]) == 2
    assert "normalizer mean (100,)" in capsys.readouterr().err
    assert not out.exists()


def test_existing_export_needs_force(bundles, tmp_path, capsys):
    ckpt = bundles["quiet"][0]
    out = tmp_path / "e"
    out.mkdir()
    (out / "keep").write_text("x")
    assert export.main(["--checkpoint", str(ckpt), "--out", str(out)]) == 2
    assert "--force" in capsys.readouterr().err and (out / "keep").exists()
    assert export.main(["--checkpoint", str(ckpt), "--out", str(out), "--force"]) == 0
    assert sorted(p.name for p in out.iterdir()) == ["export.json", "motion.txt", "weights.bin"]


# ------------------------------------------------------------------------------------- build
def test_build_links_the_wheels_libmujoco(binary):
    mj = deploy.mujoco_paths()
    assert binary.is_file() and os.access(binary, os.X_OK)
    assert deploy.build() == binary  # cached
    if shutil.which("ldd"):
        libs = subprocess.run(["ldd", str(binary)], capture_output=True, text=True).stdout
        line = next(ln for ln in libs.splitlines() if "libmujoco" in ln)
        assert str(mj["dir"]) in line, line
    r = _run(binary, "--help")
    assert r.returncode == 0 and "--export" in r.stdout


# ------------------------------------------------------------------------------------ parity
def test_c_actions_match_jax(binary, bundles, tmp_path):
    """Same observation -> same action, C (double) vs Policy.act (JAX float32): <= 1e-5."""
    for name in ("quiet", "wild"):
        _, exp, pol = bundles[name]
        obs = np.random.default_rng(2).normal(0, 2, (400, 160)).astype(np.float32)
        obs[:50] *= 20  # beyond the +-5 std clip
        np.savetxt(tmp_path / "obs.csv", obs, delimiter=",", fmt="%.9g")
        r = _run(binary, "--export", exp, "--policy-test", tmp_path / "obs.csv", "--actions-out", tmp_path / "act.csv")
        assert r.returncode == 0, r.stderr
        a_c = np.loadtxt(tmp_path / "act.csv", delimiter=",")
        a_j = np.asarray(jax.jit(jax.vmap(pol.act))(jnp.asarray(obs)))
        assert a_c.shape == (400, 12)
        assert np.abs(a_c - a_j).max() <= 1e-5
        assert np.abs(a_j).max() > 0.05  # the actions are not trivially zero


@pytest.fixture(scope="module")
def c_rollouts(binary, bundles, tmp_path_factory):
    """C runs at the 8 start phases: envs 0-3 the quiet policy, 4-7 the wild one."""
    tmp = tmp_path_factory.mktemp("c_runs")
    out = []
    for i, ph in enumerate(PHASES):
        exp = bundles["quiet" if i < 4 else "wild"][1]
        r = _run(binary, "--export", exp, "--steps", CLOSED_LOOP_STEPS, "--start-phase", repr(float(ph)),
                 "--obs-out", tmp / f"o{i}.csv", "--csv", tmp / f"r{i}.csv", "--json")
        assert r.returncode == 0, r.stderr
        out.append({"obs": np.loadtxt(tmp / f"o{i}.csv", delimiter=",", ndmin=2),
                    "csv": np.atleast_1d(np.genfromtxt(tmp / f"r{i}.csv", delimiter=",", names=True)),
                    "summary": json.loads(r.stdout.strip().splitlines()[-1])})
    return out


@pytest.fixture(scope="module")
def mjx_rollouts(plain_env, bundles):
    """The same 8 episodes in the MJX env (the session's 8-env BatchedEnv, default EnvConfig)."""
    env, be = plain_env
    quiet, wild = bundles["quiet"][2], bundles["wild"][2]
    assert quiet.env_config == env.cfg
    s = jax.jit(jax.vmap(lambda k, p: env.reset(k, start_phase=p)))(jax.random.split(jax.random.PRNGKey(0), 8),
                                                                   jnp.asarray(PHASES))
    act = jax.jit(lambda o: jnp.concatenate([jax.vmap(quiet.act)(o[:4]), jax.vmap(wild.act)(o[4:])]))
    obs, steps = [np.asarray(s.obs)], []
    for _ in range(CLOSED_LOOP_STEPS):
        s = be.step(s, act(s.obs))
        obs.append(np.asarray(s.obs))
        steps.append(jax.tree_util.tree_map(np.asarray, (s.reward, s.done, s.metrics)))
    return np.stack(obs, 1), steps


def test_first_observation_equals_env_reset(c_rollouts, mjx_rollouts):
    """The strongest check of the observation code: at 8 start phases (history, IMU, reference
    frames, anchoring) the C loop's first observation is the env's reset observation."""
    obs, _ = mjx_rollouts
    for i in range(8):
        np.testing.assert_allclose(c_rollouts[i]["obs"][0], obs[i, 0], atol=2e-6, rtol=0)


def test_closed_loop_matches_mjx_for_a_few_steps(c_rollouts, mjx_rollouts):
    """12 steps (a cycle wrap for the later phases): observations, rewards, reward terms, the
    termination step and its cause agree (double C MuJoCo vs float32 MJX, measured: 2.7e-5 in the
    observation, 4e-7 in the reward over these steps; the tolerances are 10-25x that)."""
    obs, steps = mjx_rollouts
    fell_somewhere = False
    for i in range(8):
        c = c_rollouts[i]
        n = len(c["csv"])
        for k in range(n):
            reward, done, metrics = (x[i] if not isinstance(x, dict) else {m: v[i] for m, v in x.items()}
                                     for x in steps[k])
            assert c["csv"]["reward"][k] == pytest.approx(float(reward), abs=1e-5), (i, k)
            for term in ("pose", "end_effector", "root_pose", "root_vel"):
                assert c["csv"][f"r_{term}"][k] == pytest.approx(float(metrics[f"reward/{term}"]), abs=5e-5), (i, k, term)
            assert c["csv"]["forward_speed"][k] == pytest.approx(float(metrics["forward_speed"]), abs=1e-3)
            assert bool(c["csv"]["done"][k]) == (bool(done) or k + 1 == CLOSED_LOOP_STEPS), (i, k)
            if not done:  # after a done the env has auto-reset
                np.testing.assert_allclose(c["obs"][k + 1], obs[i, k + 1], atol=3e-4, rtol=0)
        if c["summary"]["fell"]:
            fell_somewhere = True
            _, _, metrics = steps[n - 1]
            assert all(bool(metrics[f"fail/{cause}"][i]) for cause in c["summary"]["fail_causes"].split("+"))
    assert fell_somewhere and not c_rollouts[0]["summary"]["fell"]


def test_hold_heading_export_matches_mjx_across_the_wrap(binary, tmp_path):
    """episode.hold_heading_max_rad reaches the C loop through the export: 24 steps from phase 0 (a
    wrap at step 20) agree with the MJX env run with it (pi: the whole heading error kept), and
    differ after the wrap from the same policy exported with 0 (its heading snaps to the robot's).
    An export from before the field runs as 0."""
    import dataclasses

    from mjx_guidedog.env import GuideDogEnv

    cfg = EnvConfig()
    cfg = dataclasses.replace(cfg, episode=dataclasses.replace(cfg.episode, hold_heading_max_rad=float(np.pi)))
    runs = {}
    for hold, c in ((True, cfg), (False, EnvConfig())):
        ckpt = tmp_path / f"hold_{hold}.msgpack"
        checkpoint.save_policy(ckpt, _actor(0, 0.1), _normalizer(0), _meta(c))  # the quiet actor
        exp = tmp_path / f"hold_{hold}"
        assert export.main(["--checkpoint", str(ckpt), "--out", str(exp)]) == 0
        assert json.loads((exp / "export.json").read_text())["episode"]["hold_heading_max_rad"] == (np.pi if hold else 0)
        r = _run(binary, "--export", exp, "--steps", 24, "--start-phase", "0", "--obs-out", tmp_path / f"o{hold}.csv")
        assert r.returncode == 0, r.stderr
        runs[hold] = np.loadtxt(tmp_path / f"o{hold}.csv", delimiter=",", ndmin=2)
    pol = policy.load(tmp_path / "hold_True.msgpack")
    env = GuideDogEnv(cfg)
    assert pol.env_config == cfg
    s = jax.jit(lambda k: env.reset(k, start_phase=0.0))(jax.random.PRNGKey(0))
    step, act = jax.jit(env.step), jax.jit(pol.act)
    c_hold, c_snap = runs[True], runs[False]
    n = len(c_hold) - 1
    assert n == 24, "the policy fell: pick a quieter one"
    for k in range(n):
        s = step(s, act(s.obs))
        np.testing.assert_allclose(c_hold[k + 1], np.asarray(s.obs), atol=3e-4, rtol=0, err_msg=str(k))
    wrap = 20  # the first observation after the wrap (clip time 20 x 0.033 s > 0.633 s)
    np.testing.assert_allclose(c_hold[:wrap], c_snap[:wrap], atol=1e-9)
    assert np.abs(c_hold[wrap:] - c_snap[wrap:]).max() > 0.03  # measured 0.125
    _edit_json(tmp_path / "hold_False", lambda d: d["episode"].pop("hold_heading_max_rad"))
    r = _run(binary, "--export", tmp_path / "hold_False", "--steps", 24, "--start-phase", "0",
             "--obs-out", tmp_path / "old.csv")
    assert r.returncode == 0, r.stderr
    np.testing.assert_array_equal(np.loadtxt(tmp_path / "old.csv", delimiter=",", ndmin=2), c_snap)


def test_anchoring_export_matches_mjx_across_the_wraps(binary, tmp_path):
    """episode.anchors_per_cycle, anchor_phase and hold_progress_max_m reach the C loop through the
    export: 24 steps from phase 0 with two re-anchorings per cycle from phase 0.25 (at steps 5 and
    15) and the reference's lead kept up to 0.5 m agree with the MJX env run with them, in the
    observation and the root-pose reward. With the lead dropped the root-pose reward is higher
    after the first re-anchoring (the quiet actor stands, so the reference runs ahead of it) and
    the observation is the same (its future frames are relative to the reference's own root). An
    export from before the fields runs as 1 / 0 / 0."""
    import dataclasses

    from mjx_guidedog.env import GuideDogEnv

    ep = dataclasses.replace(EnvConfig().episode, anchors_per_cycle=2, anchor_phase=0.25)
    cfgs = {"kept": dataclasses.replace(EnvConfig(), episode=dataclasses.replace(ep, hold_progress_max_m=0.5)),
            "dropped": dataclasses.replace(EnvConfig(), episode=ep)}
    runs = {}
    for name, c in cfgs.items():
        ckpt = tmp_path / f"{name}.msgpack"
        checkpoint.save_policy(ckpt, _actor(0, 0.1), _normalizer(0), _meta(c))  # the quiet actor
        exp = tmp_path / name
        assert export.main(["--checkpoint", str(ckpt), "--out", str(exp)]) == 0
        got = json.loads((exp / "export.json").read_text())["episode"]
        assert (got["anchors_per_cycle"], got["anchor_phase"], got["hold_progress_max_m"]) == (2, 0.25, 0.5 if name == "kept" else 0)
        r = _run(binary, "--export", exp, "--steps", 24, "--start-phase", "0", "--obs-out", tmp_path / f"o{name}.csv",
                 "--csv", tmp_path / f"r{name}.csv")
        assert r.returncode == 0, r.stderr
        runs[name] = np.loadtxt(tmp_path / f"o{name}.csv", delimiter=",", ndmin=2)
        runs[name + "_pose"] = np.genfromtxt(tmp_path / f"r{name}.csv", delimiter=",", names=True)["r_root_pose"]
    pol = policy.load(tmp_path / "kept.msgpack")
    env = GuideDogEnv(cfgs["kept"])
    assert pol.env_config == cfgs["kept"]
    s = jax.jit(lambda k: env.reset(k, start_phase=0.0))(jax.random.PRNGKey(0))
    step, act = jax.jit(env.step), jax.jit(pol.act)
    n = len(runs["kept"]) - 1
    assert n == 24, "the policy fell: pick a quieter one"
    for k in range(n):
        s = step(s, act(s.obs))
        np.testing.assert_allclose(runs["kept"][k + 1], np.asarray(s.obs), atol=3e-4, rtol=0, err_msg=str(k))
        assert runs["kept_pose"][k] == pytest.approx(float(s.metrics["reward/root_pose"]), abs=5e-5), k
    first = 5  # the step that re-anchors at phase 0.25 (clip time 5 x 0.033 s > 0.158 s)
    np.testing.assert_allclose(runs["kept"], runs["dropped"], atol=1e-9)
    np.testing.assert_allclose(runs["kept_pose"][:first - 1], runs["dropped_pose"][:first - 1], atol=1e-9)
    assert np.all(runs["kept_pose"][first:] < runs["dropped_pose"][first:] - 0.01)
    _edit_json(tmp_path / "dropped", lambda d: [d["episode"].pop(k) for k in ("anchors_per_cycle", "anchor_phase", "hold_progress_max_m")])
    r = _run(binary, "--export", tmp_path / "dropped", "--steps", 24, "--start-phase", "0", "--obs-out", tmp_path / "old.csv",
             "--csv", tmp_path / "rold.csv")
    assert r.returncode == 0, r.stderr
    old = np.genfromtxt(tmp_path / "rold.csv", delimiter=",", names=True)["r_root_pose"]
    assert np.abs(old - runs["dropped_pose"]).max() > 0.01  # one re-anchoring per cycle, at the wrap


# --------------------------------------------------------------------------- run, CSV, gait
def test_run_cli_writes_csv_and_summary(bundles, tmp_path):
    exp = bundles["quiet"][1]
    gait = paths.gait_dir() / "P01.csv"
    out = tmp_path / "run.csv"
    r = subprocess.run([sys.executable, "-m", "mjx_guidedog.deploy", "run", "--export", str(exp), "--steps", "60",
                        "--gait", str(gait), "--csv", str(out), "--", "--json"], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    for key in ("return", "fell", "distance", "real-time factor"):
        assert key in r.stdout
    summary = json.loads(r.stdout.strip().splitlines()[-1])
    d = np.genfromtxt(out, delimiter=",", names=True)
    assert len(d) == summary["steps"] == 60 and not summary["fell"]
    assert {"time", "reward", "x", "y", "z", "forward_speed", "q_FR_hip", "tau_RL_calf", "fx", "fy", "fz"} <= set(d.dtype.names)
    np.testing.assert_allclose(d["time"], np.arange(1, 61) * 0.033, atol=1e-6)
    w = EnvConfig().reward
    terms = (w.w_pose * d["r_pose"] + w.w_joint_vel * d["r_joint_vel"] + w.w_end_effector * d["r_end_effector"]
             + w.w_root_pose * d["r_root_pose"] + w.w_root_vel * d["r_root_vel"])
    np.testing.assert_allclose(d["reward"], terms, atol=1e-7)
    assert summary["return"] == pytest.approx(d["reward"].sum(), abs=1e-5)
    assert np.abs(np.stack([d[f"tau_{j}"] for j in ("FR_hip", "FR_thigh", "RL_calf")])).max() <= 35.5
    # the handle force: gain x mass (subjects.csv) x the recording resampled to the control rate
    from mjx_guidedog import gait as gait_lib
    from mjx_guidedog.gait import dsp
    from mjx_guidedog.gait.io import read_subjects

    mass = next(s.mass_kg for s in read_subjects(paths.gait_dir() / "subjects.csv") if s.id == "P01")
    rec = gait_lib.load_gait_csv(gait)
    ref = gait_lib.harness_force(dsp.resample(rec.accel, rec.fs, 1 / EnvConfig().control.ctrl_dt), mass)[:60]
    f = np.stack([d["fx"], d["fy"], d["fz"]], 1)
    np.testing.assert_allclose(np.linalg.norm(f, axis=1), np.linalg.norm(ref, axis=1), rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(f[:, 2], ref[:, 2], atol=1e-5)  # vertical is not rotated by the heading
    assert np.linalg.norm(f, axis=1).max() > 5.0


# --------------------------------------------------------------------------------- bad input
def _edit_json(exp: Path, fn):
    doc = json.loads((exp / "export.json").read_text())
    fn(doc)
    (exp / "export.json").write_text(json.dumps(doc))


def _bad_cases(exp: Path):
    """(name, damage function, expected message) for the C loop's input checks."""
    def truncate_weights():
        b = (exp / "weights.bin").read_bytes()
        (exp / "weights.bin").write_bytes(b[: len(b) // 2 + 3])

    def flip_weights():
        b = bytearray((exp / "weights.bin").read_bytes())
        b[1000] ^= 0xFF
        (exp / "weights.bin").write_bytes(bytes(b))

    def truncate_json():
        t = (exp / "export.json").read_text()
        (exp / "export.json").write_text(t[: len(t) // 3])

    def garbage_json():
        (exp / "export.json").write_bytes(b'{"format": "mjx_guidedog.export", "format_version": 1, \xff\xfe [[[ 1e99999')

    def missing_field():
        _edit_json(exp, lambda d: d["control"].pop("sim_dt"))

    def wrong_type():
        _edit_json(exp, lambda d: d["normalizer"].__setitem__("mean", d["normalizer"]["mean"][:-1] + ["x"]))

    return [
        ("missing export", lambda: shutil.rmtree(exp), "export directory not found"),
        ("wrong format version", lambda: _edit_json(exp, lambda d: d.__setitem__("format_version", 2)), "format version 2"),
        ("mujoco version mismatch", lambda: _edit_json(exp, lambda d: d.__setitem__("mujoco_version", "3.1.0")),
         "exported with MuJoCo 3.1.0"),
        ("truncated weights", truncate_weights, "truncated"),
        ("corrupt weights", flip_weights, "sha256"),
        ("truncated json", truncate_json, "not valid JSON"),
        ("garbage json", garbage_json, "not valid JSON"),
        ("missing field", missing_field, "'control.sim_dt' is missing"),
        ("wrong type", wrong_type, "normalizer.mean' item 159 is not a finite number"),
        ("missing motion", lambda: (exp / "motion.txt").unlink(), "motion file of the export not found"),
        ("changed scene", lambda: _edit_json(exp, lambda d: d["model"]["files"][1].__setitem__("sha256", "0" * 64)),
         "model file changed since the export"),
        ("negative heading hold", lambda: _edit_json(exp, lambda d: d["episode"].__setitem__("hold_heading_max_rad", -0.1)),
         "'episode.hold_heading_max_rad' must be >= 0"),
    ]


@pytest.mark.parametrize("case", range(12))
def test_bad_export_gives_one_clear_error(binary, broken, case):
    name, damage, message = _bad_cases(broken)[case]
    damage()
    r = _run(binary, "--export", broken, "--steps", 5)
    assert r.returncode == 2, (name, r.returncode, r.stderr)
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and message in lines[0], (name, r.stderr)
    assert r.stdout == ""


def test_bad_gait_and_flags(binary, bundles, tmp_path):
    exp = bundles["quiet"][1]
    bad = tmp_path / "g.csv"
    bad.write_text("time,fore_aft,lateral\n0,0,0\n0.005,0,0\n")
    r = _run(binary, "--export", exp, "--gait", bad)
    assert r.returncode == 2 and "missing column vertical" in r.stderr
    bad.write_text("time,fore_aft,lateral,vertical,treadmill_speed\n0,0,0,0,1\n0,0,0,0,1\n")
    r = _run(binary, "--export", exp, "--gait", bad)
    assert r.returncode == 2 and "non-monotonic time" in r.stderr
    r = _run(binary, "--export", exp, "--steps", "-3")
    assert r.returncode == 2 and "--steps" in r.stderr
    r = _run(binary, "--export", exp, "--bogus", "1")
    assert r.returncode == 2 and "unknown option --bogus" in r.stderr
    r = subprocess.run([sys.executable, "-m", "mjx_guidedog.deploy", "run", "--export", str(tmp_path / "none")],
                       capture_output=True, text=True)
    assert r.returncode == 2 and "export directory not found" in r.stderr
    assert not list(tmp_path.glob("*.tmp*"))


# ---------------------------------------------------------------------------- sanitizers
@pytest.fixture(scope="module")
def asan_binary():
    try:
        return deploy.build(sanitize=True)
    except deploy.BuildError as e:
        if "sanitize" in str(e) or "asan" in str(e).lower() or "ubsan" in str(e).lower():
            pytest.skip(f"the compiler lacks AddressSanitizer/UBSan support: {str(e).splitlines()[-1]}")
        raise


def test_asan_clean_on_corrupt_exports(asan_binary, bundles, tmp_path):
    env = {**os.environ, "ASAN_OPTIONS": "detect_leaks=1:exitcode=99:abort_on_error=0",
           "UBSAN_OPTIONS": "print_stacktrace=1:halt_on_error=1:exitcode=98"}
    exp = bundles["quiet"][1]
    # a good short run and the policy test
    r = _run(asan_binary, "--export", exp, "--steps", 20, "--csv", tmp_path / "r.csv", "--gait",
             paths.gait_dir() / "P01.csv", env=env)
    assert r.returncode == 0 and "Sanitizer" not in r.stderr and "runtime error" not in r.stderr, r.stderr
    # every bad-input case, plus JSON cut at many points
    for case in range(len(_bad_cases(tmp_path))):
        d = tmp_path / f"e{case}"
        shutil.copytree(exp, d)
        name, damage, _ = _bad_cases(d)[case]
        damage()
        r = _run(asan_binary, "--export", d, "--steps", 5, env=env)
        assert r.returncode == 2 and "Sanitizer" not in r.stderr and "runtime error" not in r.stderr, (name, r.stderr)
    text = (exp / "export.json").read_bytes()
    d = tmp_path / "cut"
    shutil.copytree(exp, d)
    for cut in np.linspace(1, len(text) - 2, 25).astype(int):
        (d / "export.json").write_bytes(text[:cut])
        r = _run(asan_binary, "--export", d, env=env)
        assert r.returncode == 2 and "Sanitizer" not in r.stderr and "runtime error" not in r.stderr, (cut, r.stderr)
    # a corrupt motion file (its digest updated, so the parser sees it)
    (d / "export.json").write_bytes(text)
    motion = (exp / "motion.txt").read_bytes()
    for cut in (10, len(motion) // 2, len(motion) - 5):
        (d / "motion.txt").write_bytes(motion[:cut])
        _edit_json(d, lambda doc: doc["motion"].__setitem__("sha256", export.sha256_file(d / "motion.txt")))
        r = _run(asan_binary, "--export", d, env=env)
        assert r.returncode == 2 and "bad motion file" in r.stderr and "Sanitizer" not in r.stderr, r.stderr


def test_moved_scene_is_checked_against_the_export(binary, bundles, tmp_path):
    exp = bundles["quiet"][1]
    moved = tmp_path / "a1_mjcf"
    shutil.copytree(paths.asset_dir(), moved)
    r = _run(binary, "--export", exp, "--model", moved / "scene.xml", "--steps", 3, "--json", "--quiet")
    assert r.returncode == 0, r.stderr
    (moved / "a1_harness.xml").write_text((moved / "a1_harness.xml").read_text().replace('mass="4.713"', 'mass="5.0"'))
    r = _run(binary, "--export", exp, "--model", moved / "scene.xml", "--steps", 3)
    assert r.returncode == 2 and "a1_harness.xml: model file changed since the export" in r.stderr
