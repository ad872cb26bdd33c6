"""C MuJoCo deployment loop vs the MJX env: observation, action and return parity, and loop speed.

    JAX_PLATFORMS=cpu python experiments/deploy_parity.py [--out experiments/deploy_parity.md]

Three policy bundles in the training format (actor params + normaliser + meta with the default
EnvConfig), each exported with mjx_guidedog.export and run 600 steps from start phase 0 with no
perturbation, in C (guidedog_deploy) and in MJX (one env, jitted lax.scan of env.step with the
deterministic policy of mjx_guidedog.policy):

  replay  a hand-built actor: its [512, 256] ReLU layers compute tanh^-1 of the normalised action
          that puts the joint targets on the +1-step reference joints of the observation
          (piecewise-linear in 40 knots per joint), i.e. the open-loop replay of the clip as an
          MLP. No trained checkpoint is in the repository yet; this one walks (for a while), so
          the returns compare a real gait rather than a fall.
  stand   a fresh actor with its output layer scaled by 1e-3 (holds the default pose): a full
          600-step episode of contact physics, and the speed measurement (full MLP cost).
  fresh   a freshly initialised Actor (seed 0): falls within a few steps.

Also: C vs JAX actions for 2000 observations (random + visited), the C loop's first observation
vs env.reset's at 8 start phases, and the C loop's real-time factor on one core (taskset -c 0).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("JAX_PLATFORMS", "cpu")

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from mjx_guidedog import checkpoint, config, deploy, export, policy, robot  # noqa: E402
from mjx_guidedog.agents.networks import Actor  # noqa: E402
from mjx_guidedog.env import EnvConfig, GuideDogEnv  # noqa: E402
from mjx_guidedog.motion import load_default_clip  # noqa: E402

STEPS = 600
FUTURE1_JOINTS = 84 + 7  # observation index of the +1-step reference frame's 12 joint angles
BIAS = 10.0  # keeps the layer-2 units in their linear (positive) range


def bundle_meta(cfg=EnvConfig()) -> dict:
    return {"stage": "pretrain", "obs_dim": 160, "action_dim": 12, "actor_hidden": [512, 256],
            "env": config.to_dict(cfg)}


def identity_normalizer():
    return {"mean": np.zeros(160, np.float32), "var": np.ones(160, np.float32), "count": np.float32(0)}


def replay_params(knots: int = 40):
    """Actor params whose deterministic action replays the +1-step reference joints (see doc)."""
    clip = load_default_clip()
    qj = np.asarray(clip.joints, np.float64)
    lo, hi = qj.min(0) - 0.02, qj.max(0) + 0.02
    k0 = np.zeros((160, 512), np.float32)
    b0 = np.zeros(512, np.float32)
    k1 = np.zeros((512, 256), np.float32)
    b1 = np.zeros(256, np.float32)
    k2 = np.zeros((256, 24), np.float32)
    b2 = np.zeros(24, np.float32)
    for j in range(12):
        c = np.linspace(lo[j], hi[j], knots + 1)  # knots c_0 < ... < c_K
        g = np.arctanh((c - robot.DEFAULT_POSE[j]) / robot.ACTION_BOX[j])
        slope = np.diff(g) / np.diff(c)
        w = np.concatenate([[slope[0]], np.diff(slope)])  # relu(r - c_k) weights
        units = j * knots + np.arange(knots)
        k0[FUTURE1_JOINTS + j, units] = 1.0
        b0[units] = -c[:-1]
        k1[units, j] = w
        b1[j] = g[0] + BIAS
        k2[j, j] = 1.0
        b2[j] = -BIAS
    p = {"params": {"mlp": {"dense_0": {"kernel": k0, "bias": b0}, "dense_1": {"kernel": k1, "bias": b1},
                            "dense_2": {"kernel": k2, "bias": b2}}}}
    return jax.tree_util.tree_map(jnp.asarray, p)


def stand_params(seed: int = 1):
    """A freshly initialised actor with its output layer scaled by 1e-3: actions ~1e-3, i.e. it
    holds the default pose while the reference walks on, with the full dense MLP computed."""
    p = fresh_params(seed)
    out = p["params"]["mlp"]["dense_2"]
    return {"params": {"mlp": {**p["params"]["mlp"], "dense_2": {"kernel": out["kernel"] * 1e-3, "bias": out["bias"]}}}}


def fresh_params(seed: int = 0):
    return Actor().init(jax.random.PRNGKey(seed), jnp.zeros((1, 160)))


def make_mjx_rollout(env_cfg, steps: int = STEPS):
    """A jitted one-env rollout (no perturbation, deterministic policy) of any policy with the
    training architecture: compiled once, reused for every bundle."""
    env = GuideDogEnv(env_cfg)

    @jax.jit
    def rollout(pol: policy.Policy, start_phase):
        s = env.reset(jax.random.PRNGKey(0), start_phase=start_phase)

        def body(carry, _):
            s, alive = carry
            n = env.step(s, pol.act(s.obs))
            out = {"reward": n.reward * alive, "alive": alive, "pos": n.pipeline_state.qpos[0:3],
                   "fell": n.metrics["fell"]}
            return (n, alive * (1.0 - n.done)), out

        _, out = jax.lax.scan(body, (s, jnp.asarray(1.0)), None, length=steps)
        return s.obs, out

    def run(pol: policy.Policy, start_phase: float = 0.0):
        t = time.time()
        pol = pol.replace(source="", meta_json="")  # static fields equal for every bundle: one compile
        obs0, out = rollout(pol, jnp.float32(start_phase))
        out = jax.tree_util.tree_map(np.asarray, out)
        n = int((out["alive"] > 0).sum())
        return {"return": float(out["reward"].sum()), "steps": n, "fell": bool(n and out["fell"][n - 1] > 0),
                "pos": out["pos"][:n], "reward": out["reward"][:n], "obs0": np.asarray(obs0),
                "wall_s": time.time() - t}

    return env, run


def c_run(binary, export_dir, tmp: Path, name: str, start_phase=0.0, steps=STEPS, taskset=False):
    csv_path, obs_path = tmp / f"{name}.csv", tmp / f"{name}_obs.csv"
    cmd = [str(binary), *deploy.run_args(export_dir, steps, start_phase, csv_out=csv_path),
           "--obs-out", str(obs_path), "--json"]
    if taskset:
        cmd = ["taskset", "-c", "0", *cmd]
    r = subprocess.run(cmd, capture_output=True, text=True, check=True)
    summary = json.loads(r.stdout.strip().splitlines()[-1])
    data = np.genfromtxt(csv_path, delimiter=",", names=True)
    return summary, np.atleast_1d(data), np.loadtxt(obs_path, delimiter=",", ndmin=2), r.stdout


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", type=Path, default=Path(__file__).with_name("deploy_parity.md"))
    ap.add_argument("--checkpoint", type=Path, action="append", default=[],
                    help="also compare a trained bundle (policy.msgpack / run dir), repeatable; "
                         "it must use the default EnvConfig's dynamics")
    args = ap.parse_args(argv)
    binary = deploy.build()
    tmp = Path(tempfile.mkdtemp(prefix="deploy_parity."))
    results = {}
    env, mjx_rollout = make_mjx_rollout(EnvConfig())
    cases = [("replay", replay_params()), ("stand", stand_params()), ("fresh", fresh_params())]
    cases += [(f"trained{i}", Path(c)) for i, c in enumerate(args.checkpoint)]
    for name, params in cases:
        if isinstance(params, Path):
            ckpt = params
        else:
            ckpt = tmp / f"{name}.msgpack"
            checkpoint.save_policy(ckpt, params, identity_normalizer(), bundle_meta())
        exp_dir = export.export(ckpt, tmp / f"{name}_export")
        pol = policy.load(ckpt)
        c_sum, c_csv, c_obs, stdout = c_run(binary, exp_dir, tmp, name)
        if pol.env_config == EnvConfig():
            m = mjx_rollout(pol, 0.0)
        else:  # a trained bundle: its env, evaluated as the C loop runs it (no perturbation / DR)
            ec = pol.env_config
            eval_cfg = dataclasses.replace(
                ec, perturb=dataclasses.replace(ec.perturb, mode="none"),
                dr=dataclasses.replace(ec.dr, enabled=False),
                # reference state init is a training-time start distribution; the C loop (and
                # evaluation) start from the settled default pose
                episode=dataclasses.replace(ec.episode, curriculum=False, max_steps=STEPS, reference_init_prob=0.0))
            m = make_mjx_rollout(eval_cfg)[1](pol, 0.0)
        # at its done step (a fall or the time limit) the MJX state is already the auto-reset one:
        # compare positions before it
        n = min(len(c_csv), m["steps"] - 1)
        c_pos = np.stack([c_csv["x"], c_csv["y"], c_csv["z"]], 1)
        dpos = np.linalg.norm(c_pos[:n] - m["pos"][:n], axis=1)
        diverge = int(np.argmax(dpos > 0.01)) + 1 if np.any(dpos > 0.01) else None
        # obs -> action: visited observations + random ones around them
        rng = np.random.default_rng(0)
        obs = np.concatenate([c_obs, c_obs[rng.integers(0, len(c_obs), 2000 - len(c_obs))]
                              + rng.normal(0, 0.5, (2000 - len(c_obs), pol.obs_dim))]).astype(np.float32)
        np.savetxt(tmp / f"{name}_in.csv", obs, delimiter=",", fmt="%.9g")
        subprocess.run([str(binary), "--export", str(exp_dir), "--policy-test", str(tmp / f"{name}_in.csv"),
                        "--actions-out", str(tmp / f"{name}_act.csv"), "--quiet"], check=True)
        a_c = np.loadtxt(tmp / f"{name}_act.csv", delimiter=",", ndmin=2)
        a_j = np.asarray(jax.jit(jax.vmap(pol.act))(jnp.asarray(obs)))
        results[name] = {"c": c_sum, "mjx": m, "dpos": dpos, "diverge": diverge, "n": n,
                         "act_diff": float(np.abs(a_c - a_j).max()),
                         "obs0_diff": float(np.abs(c_obs[0] - m["obs0"]).max()),
                         "reward_diff_10": float(np.abs(c_csv["reward"][:min(n, 10)] - m["reward"][:min(n, 10)]).max()) if n else 0.0,
                         "stdout": stdout, "exp_dir": exp_dir}
        print(name, {k: v for k, v in results[name].items() if k in ("act_diff", "obs0_diff", "diverge", "n")},
              "C", c_sum["return"], c_sum["steps"], "MJX", m["return"], m["steps"], flush=True)

    # first observation at 8 start phases (replay export)
    reset = jax.jit(lambda k, p: env.reset(k, start_phase=p))
    phases = [0.0, 0.05, 0.1, 0.15, 0.2, 0.25, 0.3, 0.6]
    obs0 = []
    for p in phases:
        _, _, c_obs, _ = c_run(binary, results["replay"]["exp_dir"], tmp, "phase", start_phase=p, steps=1)
        obs0.append(float(np.abs(c_obs[0] - np.asarray(reset(jax.random.PRNGKey(0), jnp.float32(p)).obs)).max()))

    # the replay policy at 8 start phases: how the open-loop gait's fall time differs
    replay_pol = policy.load(tmp / "replay.msgpack")
    phase_rows = []
    for p in phases:
        c_sum = c_run(binary, results["replay"]["exp_dir"], tmp, "replay_phase", start_phase=p)[0]
        m = mjx_rollout(replay_pol, p)
        phase_rows.append((p, c_sum["return"], c_sum["steps"], m["return"], m["steps"]))

    # speed: one core, 600 steps of the standing policy (a full episode), best of 5
    rtfs = [c_run(binary, results["stand"]["exp_dir"], tmp, f"speed{i}", taskset=True)[0] for i in range(5)]
    best = max(rtfs, key=lambda s: s["real_time_factor"])
    load = os.getloadavg()[0]
    cpu = next((ln.split(":", 1)[1].strip() for ln in open("/proc/cpuinfo") if ln.startswith("model name")), platform.processor())

    import mujoco

    names = list(results)
    r = results["replay"]
    row = lambda label, key, fmt: f"| {label} | " + " | ".join(format(results[n][key], fmt) for n in names) + " |"
    ret_rows = []
    for n in names:
        c, m = results[n]["c"], results[n]["mjx"]
        ret_rows.append(f"| {n} | {c['return']:.3f} | {c['steps']} | {_yn(c['fell'])} {c['fail_causes']} | "
                        f"{m['return']:.3f} | {m['steps']} | {_yn(m['fell'])} | {c['return'] - m['return']:+.3f} |")
    apart = []
    for n in names:
        x = results[n]
        when = f"first 1 cm apart at step {x['diverge']}" if x["diverge"] else f"never 1 cm apart in {x['n']} steps"
        apart.append(f"- {n}: {when}; largest trunk distance "
                     f"{(x['dpos'].max() if x['n'] else 0.0):.3f} m; C distance {x['c']['distance']:.2f} m, "
                     f"mean forward speed {x['c']['mean_forward_speed']:.3f} m/s")
    nl = "\n"
    trained_md = "".join(f"- **trained{i}**: `{c}` (`--checkpoint`), MJX in its own EnvConfig with perturbations, "
                         "DR, curriculum and reference state init off, as the C loop runs it.\n"
                         for i, c in enumerate(args.checkpoint))
    md = f"""# Deployment loop parity: C MuJoCo vs MJX

Produced by `JAX_PLATFORMS=cpu python experiments/deploy_parity.py{"".join(f" --checkpoint {c}" for c in args.checkpoint)}` on {cpu} ({os.cpu_count()} cores
shared with other jobs), Python {platform.python_version()}, MuJoCo {mujoco.mj_versionString()} (C loop and the
env's settle), mujoco-mjx {_version('mujoco-mjx')}, JAX {jax.__version__} (CPU, float32). Start phase 0, no
perturbation, no domain randomisation, {STEPS} control steps (19.8 s), default EnvConfig; MJX = one env,
jitted `lax.scan` of `env.step` with `Policy.act` of the same bundle, return summed up to and including
the first `done`.

Policies (all in the training bundle format, exported with `python -m mjx_guidedog.export`):
{trained_md}- **replay**: a hand-built actor that maps the observation's +1-step reference joints to the action
  that targets them: the clip's open-loop replay written as the [512, 256] ReLU MLP + tanh (40-knot
  piecewise-linear tanh^-1 per joint; targets within 4e-5 rad of the reference). An open-loop pace is
  passively unstable (experiments/sim_dt_stability.md), so it falls after a few seconds.
- **stand**: a freshly initialised Actor (seed 1) with its output layer scaled by 1e-3 (actions of
  order 1e-3: it holds the default pose while the reference walks on) - stays up for the whole
  episode, which compares 600 steps of contact physics, and costs the full MLP (used for the speed).
- **fresh**: a freshly initialised Actor (seed 0): random targets, falls within a few steps.

## Observation and action

| check | {' | '.join(names)} |
|---|{'---|' * len(names)}
{row("C obs -> action vs `Policy.act` (JAX), max abs over 2000 observations", "act_diff", ".2e")}
{row("C first observation vs `env.reset`, max abs", "obs0_diff", ".2e")}
{row("per-step reward, first 10 steps, max abs C - MJX", "reward_diff_10", ".2e")}

First observation vs `env.reset` at start phases {phases} s (replay export): max abs difference
{max(obs0):.2e} (per phase: {', '.join(f'{x:.1e}' for x in obs0)}). The C loop computes in double, the
env in float32; the settled start state is the same (both settle in C MuJoCo; the C loop rounds it to
float32 as `mjx.put_data` does).

## Returns (the sim-to-sim gap)

| policy | C MuJoCo return | steps | fell | MJX return | steps | fell | gap (C - MJX) |
|---|---|---|---|---|---|---|---|
{nl.join(ret_rows)}

Replay at the 8 start phases (return, steps until the fall; C | MJX):

| start phase (s) | C return | C steps | MJX return | MJX steps |
|---|---|---|---|---|
{nl.join(f"| {p:.2f} | {cr:.2f} | {cs} | {mr:.2f} | {ms} |" for p, cr, cs, mr, ms in phase_rows)}
| mean | {np.mean([x[1] for x in phase_rows]):.2f} | {np.mean([x[2] for x in phase_rows]):.1f} | {np.mean([x[3] for x in phase_rows]):.2f} | {np.mean([x[4] for x in phase_rows]):.1f} |

Trunk positions, C vs MJX (start phase 0; up to the step before the first done):
{nl.join(apart)}

The two physics differ in precision (float64 vs float32) and implementation (MuJoCo
{mujoco.mj_versionString()} C vs mujoco-mjx {_version('mujoco-mjx')}); in a passively unstable gait those
differences grow until the two rollouts fall at different times, so the return gap of an open-loop
policy measures the gait's sensitivity as much as the loops. The per-step agreement (observation,
action, reward) is the check of the C code.

## Speed (one core)

`taskset -c 0 guidedog_deploy --export <stand export> --steps {STEPS} --csv ... --obs-out ... --json`,
best of 5: **{best['real_time_factor']:.1f}x real time** ({best['physics_steps_per_s']:.0f} physics steps/s,
{best['steps'] / best['wall_s']:.0f} control steps/s including the MLP, the observation and writing both
CSVs; {best['steps']} steps in {best['wall_s']:.3f} s). All 5: {', '.join(f"{s['real_time_factor']:.1f}x" for s in rtfs)}.
The machine's 1-minute load average was {load:.1f} on its {os.cpu_count()} cores (other jobs running), so an
idle core is faster; the requirement is >= 20x.
MJX single env, same episode, jitted scan on this CPU: {results['stand']['mjx']['wall_s']:.1f} s (first
policy {results[names[0]]['mjx']['wall_s']:.1f} s, with compilation).

## C loop output (replay)

```
{r['stdout'].strip()}
```
"""
    args.out.write_text(md)
    print(md)


def _yn(b) -> str:
    return "yes" if b else "no"


def _version(dist: str) -> str:
    from importlib.metadata import version

    try:
        return version(dist)
    except Exception:
        return "?"


if __name__ == "__main__":
    sys.exit(main())
