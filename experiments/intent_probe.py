"""Can the residual tell WHICH feedback the person gives from what it observes?

    python experiments/intent_probe.py [--policy PATH] [--arm-tau S] [--force LO HI] [--episodes 300]
        [--steps 165] [--window 16] [--probe-steps 3000] [--seed 0] [--out-dir DIR] [--tiny]

The residual stage gates its correction and its reference command by the classifier's P(human),
which says THAT a person pushes or pulls, not which way. Which way must come from the residual's
own input: [base action (12), base features (H)] (controllers.residual_observation). This script
measures how much of the intent (none / pull back / push forward / twist left / twist right) each
candidate input carries while the base policy walks through the follow evaluation's feedback
episodes (mjx_guidedog/follow_eval.py: 1 s walking, then 4 s of one reactive intent, DR off):

  residual input   [base action, base features]: what the residual sees now
  observation      the 160-D policy observation (3 steps of joint angles, roll, pitch, their
                   rates, last actions; 4 reference frames)
  obs + gyro       the observation plus the trunk's body-frame angular velocity (3, rad/s):
                   the A1's IMU measures the yaw rate the observation leaves out
  sensor window    the last `--window` control steps of joint torque, joint velocity, roll, pitch
                   and their rates (what the LSTM classifier reads), flattened
  window + gyro    the sensor window with the body angular velocity in each step
  handle force     the force at the harness handle in the trunk's heading frame (forward, left;
                   N) over the last control step: a load cell in the handle, which the A1 and the
                   paper's robot do not have (an extra sensor; what it would buy)
  residual + force the residual input plus that force

For each, an MLP probe (one hidden layer of 128, class-balanced cross-entropy, Adam) is fitted on
75% of the episodes and scored on the other 25%: 5-class accuracy, the confusion matrix, and the
accuracy against the time since the feedback began. A probe that cannot decode the intent from an
input bounds what a residual reading only that input can learn to command. --arm-tau S sets the
person's arm filter (perturb.feedback_arm_tau_s; default the residual preset's; 0 = unfiltered).
--force LO HI sets the person's force range (perturb.feedback_force_n, N; default the residual
preset's 10-30 N): the residual runs that walk with the feedback use 3 3, and what a decoder can
read from the sensors at 3 N is what bounds it there.

Outputs in OUT_DIR: intent_probe.md (command, machine, device, wall time, tables), intent_probe.png
(accuracy vs time since onset per input), intent_probe.json. --tiny (CI, CPU): 8 episodes x 60 steps,
200 probe steps.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import paper_tables as pt  # noqa: E402

WALKING = pt.WALKING
FULL = {"episodes": 300, "steps": 165, "probe_steps": 3000, "out_dir": pt.HERE / "results" / "intent_probe"}
TINY = {"episodes": 8, "steps": 60, "probe_steps": 200, "out_dir": Path("runs") / "intent_probe_tiny"}
CLASSES = ("none", "pull_back", "push_forward", "twist_left", "twist_right")
INPUTS = ("residual input", "observation", "obs + gyro", "sensor window", "window + gyro", "handle force",
          "residual + force")
ONSET_S = 1.0  # follow_eval: the feedback starts after 1 s of walking
BINS_S = (0.0, 0.25, 0.5, 1.0, 2.0, 4.0)  # time since the onset, for the accuracy-vs-time curve
SKIP_STEPS = 10  # "none" samples start after the first 10 steps (the reset transient)


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__)
    p.add_argument("--tiny", action="store_true", help="CPU-sized CI version")
    p.add_argument("--policy", type=Path, default=WALKING, help="policy.msgpack (default: the walking H100 policy)")
    p.add_argument("--episodes", type=int, default=None)
    p.add_argument("--steps", type=int, default=None, help="control steps per episode (165 = 1 s + 4 s feedback)")
    p.add_argument("--window", type=int, default=16, help="control steps in the sensor window")
    p.add_argument("--probe-steps", type=int, default=None, help="Adam steps of each probe")
    p.add_argument("--arm-tau", type=float, default=None,
                   help="perturb.feedback_arm_tau_s (s; default: the residual preset's; 0 = unfiltered)")
    p.add_argument("--force", type=float, nargs=2, default=None, metavar=("LO", "HI"),
                   help="perturb.feedback_force_n (N; default: the residual preset's)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out-dir", type=Path, default=None)
    a = p.parse_args(argv)
    pt.fill_unset(a, TINY if a.tiny else FULL)
    if a.episodes < 4 or a.steps < 40:
        p.error("--episodes must be >= 4 (a quarter is the test split) and --steps >= 40 (the feedback begins at step 30)")
    if not 1 <= a.window <= 64 or a.probe_steps < 1:
        p.error("--window must be in [1, 64] and --probe-steps >= 1")
    if a.arm_tau is not None and a.arm_tau < 0:
        p.error("--arm-tau must be >= 0 s")
    if a.force is not None and not 0 < a.force[0] <= a.force[1]:
        p.error(f"--force: {a.force[0]:g} {a.force[1]:g} is not a range 0 < LO <= HI (N)")
    if not a.policy.is_file():
        p.error(f"--policy: {a.policy} does not exist")
    return a


def collect(env, pol, episodes: int, steps: int, window: int, key):
    """Roll the base policy out; per step (steps, episodes, ...): every candidate input, the label
    (1 + intent while the feedback acts, else 0 none from step SKIP_STEPS on; -1 unusable: the
    first SKIP_STEPS steps, or the episode has ended) and the steps since the onset."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    from mjx_guidedog.agents import classifier as clf
    from mjx_guidedog.agents import normalizer as nz
    from mjx_guidedog.controllers import base_forward, handle_force_heading

    feats = ("torque", "joint_vel", "imu")

    def run(key):
        state = jax.vmap(env.reset)(jax.random.split(key, episodes))
        sens = clf.step_features(env, state, feats)
        ring = jnp.zeros((episodes, window, sens.shape[-1] + 3))
        alive = jnp.ones(episodes, bool)

        def body(c, t):
            state, ring, alive = c
            obs = state.obs[..., : pol.obs_dim]
            a_base, feat = base_forward(pol.params, nz.normalize(pol.normalizer, obs))
            gyro = state.pipeline_state.qvel[:, 3:6]  # free joint: body-frame angular velocity (rad/s)
            fb = state.info["env"].perturb.feedback
            label = jnp.where(fb.interval.active, 1 + fb.intent, jnp.where(t >= SKIP_STEPS, 0, -1))
            label = jnp.where(alive, label, -1)
            out = dict(resid=jnp.concatenate([a_base, feat], -1), obs=obs, gyro=gyro, ring=ring, label=label,
                       force=handle_force_heading(state),
                       since=jnp.where(fb.interval.active, fb.interval.elapsed, -1))
            nxt = jax.vmap(env.step)(state, a_base)
            row = jnp.concatenate([clf.step_features(env, nxt, feats), nxt.pipeline_state.qvel[:, 3:6]], -1)
            ring = jnp.concatenate([ring[:, 1:], row[:, None]], 1)
            return (nxt, ring, alive & (nxt.done == 0)), out

        _, out = jax.lax.scan(body, (state, ring, alive), jnp.arange(steps))
        return out

    out = jax.device_get(jax.jit(run)(key))
    return {k: np.asarray(v) for k, v in out.items()}


def inputs_of(data: dict, sens_dim: int) -> dict:
    """The candidate inputs (INPUTS), (steps, episodes, D) each."""
    import numpy as np

    ring = data["ring"]  # (steps, episodes, window, sens + 3)
    s, e = ring.shape[:2]
    return {"residual input": data["resid"], "observation": data["obs"],
            "obs + gyro": np.concatenate([data["obs"], data["gyro"]], -1),
            "sensor window": ring[..., :sens_dim].reshape(s, e, -1), "window + gyro": ring.reshape(s, e, -1),
            "handle force": data["force"], "residual + force": np.concatenate([data["resid"], data["force"]], -1)}


def fit_probe(x_tr, y_tr, x_te, probe_steps: int, key, classes: int = len(CLASSES)):
    """One-hidden-layer MLP, class-balanced softmax cross-entropy, full-batch Adam; returns the
    test predictions."""
    import jax
    import jax.numpy as jnp
    import numpy as np
    import optax

    mu, sd = x_tr.mean(0), x_tr.std(0) + 1e-6
    xtr, xte = jnp.asarray((x_tr - mu) / sd), jnp.asarray((x_te - mu) / sd)
    counts = np.bincount(y_tr, minlength=classes).astype(np.float32)
    w_cls = jnp.asarray(np.where(counts > 0, counts.sum() / np.maximum(counts, 1) / classes, 0.0))
    y = jnp.asarray(y_tr)
    k1, k2 = jax.random.split(key)
    d, h = xtr.shape[-1], 128
    params = {"w1": jax.random.normal(k1, (d, h)) / jnp.sqrt(d), "b1": jnp.zeros(h),
              "w2": jax.random.normal(k2, (h, classes)) / jnp.sqrt(h), "b2": jnp.zeros(classes)}
    logits = lambda p, x: jax.nn.relu(x @ p["w1"] + p["b1"]) @ p["w2"] + p["b2"]
    opt = optax.adamw(1e-3, weight_decay=1e-4)

    def loss(p):
        ce = optax.softmax_cross_entropy_with_integer_labels(logits(p, xtr), y)
        return jnp.sum(w_cls[y] * ce) / jnp.sum(w_cls[y])

    @jax.jit
    def train(params):
        def step(c, _):
            p, s = c
            g = jax.grad(loss)(p)
            u, s = opt.update(g, s, p)
            return (optax.apply_updates(p, u), s), None

        (p, _), _ = jax.lax.scan(step, (params, opt.init(params)), None, length=probe_steps)
        return p

    p = train(params)
    return np.asarray(jnp.argmax(logits(p, xte), -1))


def score(pred, y, since, ctrl_dt: float) -> dict:
    import numpy as np

    conf = np.zeros((len(CLASSES), len(CLASSES)), int)
    np.add.at(conf, (y, pred), 1)
    per_class = [float(conf[i, i] / conf[i].sum()) if conf[i].sum() else float("nan") for i in range(len(CLASSES))]
    t = since * ctrl_dt
    by_time = []
    for lo, hi in zip(BINS_S[:-1], BINS_S[1:]):
        m = (y > 0) & (t >= lo) & (t < hi)
        by_time.append(float((pred[m] == y[m]).mean()) if m.any() else float("nan"))
    fb = y > 0
    return {"accuracy": float((pred == y).mean()), "balanced_accuracy": float(np.nanmean(per_class)),
            "per_class": per_class, "feedback_accuracy": float((pred[fb] == y[fb]).mean()) if fb.any() else float("nan"),
            "accuracy_by_time": by_time, "confusion": conf.tolist(), "test_samples": int(len(y))}


def plot(results: dict, png: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from mjx_guidedog.metrics import save_figure

    fig, ax = plt.subplots(figsize=(7, 4))
    mid = [(lo + hi) / 2 for lo, hi in zip(BINS_S[:-1], BINS_S[1:])]
    for name, r in results.items():
        ax.plot(mid, r["accuracy_by_time"], "o-", label=f"{name} (balanced {r['balanced_accuracy']:.2f})")
    ax.axhline(0.25, color="k", ls=":", lw=0.8, label="chance among the 4 intents")
    ax.set(xlabel="time since the feedback began (s)", ylabel="intent accuracy (held-out episodes)",
           title="Which feedback is it? MLP probes on candidate residual inputs", ylim=(0, 1.02))
    ax.set_xscale("log")
    ax.set_xticks(mid, [f"{m:g}" for m in mid])
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    save_figure(fig, png)


def main(argv=None) -> int:
    t0 = time.time()
    a = parse_args(argv)
    import jax
    import numpy as np

    from mjx_guidedog import follow_eval, policy as policy_lib
    from mjx_guidedog.agents.classifier import features_width
    from mjx_guidedog.env import GuideDogEnv
    from mjx_guidedog.progress import Progress
    from mjx_guidedog.stages.residual import residual_env

    machine, device = pt.machine_description(), pt.jax_description()
    pol = policy_lib.load(a.policy)
    cfg = residual_env(dr=False)
    if a.arm_tau is not None:
        cfg = dataclasses.replace(cfg, perturb=dataclasses.replace(cfg.perturb, feedback_arm_tau_s=a.arm_tau))
    if a.force is not None:
        cfg = dataclasses.replace(cfg, perturb=dataclasses.replace(cfg.perturb, feedback_force_n=tuple(a.force)))
    env = GuideDogEnv(follow_eval.follow_env_config(cfg, a.steps), num_envs=a.episodes)
    k_roll, k_split, k_probe = jax.random.split(jax.random.PRNGKey(a.seed), 3)
    print(f"rolling out {a.episodes} feedback episodes x {a.steps} steps (one compile)", flush=True)
    data = collect(env, pol, a.episodes, a.steps, a.window, k_roll)
    xs = inputs_of(data, features_width(("torque", "joint_vel", "imu")))
    perm = np.asarray(jax.random.permutation(k_split, a.episodes))
    test_ep = np.zeros(a.episodes, bool)
    test_ep[perm[: a.episodes // 4]] = True
    y, since = data["label"], data["since"]
    ok = y >= 0
    tr, te = ok & ~test_ep[None], ok & test_ep[None]
    results = {}
    bar = Progress(len(INPUTS), unit="probes", desc="intent probes")
    for i, name in enumerate(INPUTS):
        pred = fit_probe(xs[name][tr], y[tr], xs[name][te], a.probe_steps, jax.random.fold_in(k_probe, i))
        results[name] = score(pred, y[te], since[te], env.ctrl_dt)
        results[name]["dim"] = int(xs[name].shape[-1])
        bar.update(1, input=name, balanced=f"{results[name]['balanced_accuracy']:.3f}")
    bar.close()
    wall = time.time() - t0
    counts = np.bincount(y[ok], minlength=len(CLASSES))
    a.out_dir.mkdir(parents=True, exist_ok=True)
    plot(results, a.out_dir / "intent_probe.png")
    bins = [f"{lo:g}-{hi:g} s" for lo, hi in zip(BINS_S[:-1], BINS_S[1:])]
    lines = ["# Which feedback is it? What the residual's candidate inputs say about the intent", "",
             *pt.run_header(machine, device, wall),
             f"Policy `{pt.repo_path(a.policy)}` alone (deterministic) through {a.episodes} follow-evaluation episodes "
             f"of {a.steps} control steps (1 s walking, then up to 4 s of one reactive feedback intent; forces "
             f"{cfg.perturb.feedback_force_n[0]:g}-{cfg.perturb.feedback_force_n[1]:g} N, the person's arm filter {cfg.perturb.feedback_arm_tau_s:g} s (0 = unfiltered), DR off, seed {a.seed}). Samples: every step of a standing episode, labelled by the intent while it "
             f"acts, else none (from step {SKIP_STEPS} on: before the onset and after the feedback ends); "
             + ", ".join(f"{c} {n}" for c, n in zip(CLASSES, counts)) + f". Sensor window: {a.window} steps. "
             f"MLP probe (128 hidden, class-balanced, {a.probe_steps} Adam steps) on 75% of the episodes, scored on "
             "the other 25% (experiments/intent_probe.py).", "",
             "| input | dim | balanced accuracy (5 classes) | intent accuracy during feedback | "
             + " | ".join(CLASSES) + " | " + " | ".join(bins) + " |",
             "|---|---:|---:|---:|" + "---:|" * (len(CLASSES) + len(bins))]
    f2 = lambda v: "n/a" if v != v else f"{v:.2f}"
    for name, r in results.items():
        lines.append(f"| {name} | {r['dim']} | {r['balanced_accuracy']:.3f} | {r['feedback_accuracy']:.3f} | "
                     + " | ".join(f2(v) for v in r["per_class"]) + " | " + " | ".join(f2(v) for v in r["accuracy_by_time"]) + " |")
    lines += ["", "Per-class columns: recall of that class; time columns: accuracy on the feedback steps that far "
              "past the onset. Confusion matrices (rows true, columns predicted, order "
              + ", ".join(CLASSES) + ") are in intent_probe.json.", "", "![intent probe](intent_probe.png)", ""]
    (a.out_dir / "intent_probe.md").write_text("\n".join(lines))
    (a.out_dir / "intent_probe.json").write_text(json.dumps(
        {"command": pt.command_line(), "machine": machine, "device": device, "wall_s": wall,
         "policy": pt.repo_path(a.policy), "episodes": a.episodes, "steps": a.steps, "window": a.window,
         "probe_steps": a.probe_steps, "seed": a.seed, "arm_tau_s": cfg.perturb.feedback_arm_tau_s,
         "force_n": list(cfg.perturb.feedback_force_n), "classes": list(CLASSES), "class_counts": counts.tolist(),
         "results": follow_eval.finite(results)}, indent=2))
    print(f"wrote {a.out_dir / 'intent_probe.md'} ({wall:.0f} s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
