"""Train an intent decoder off-line, on the follow evaluation's kind of episodes, for the command
that follows the person (command_oracle.py --decoder) and for the residual stage.

    python experiments/intent_decoder.py [--policy PATH] [--rates 0.6 1.2] [--yaw-rates -0.4 0.4]
        [--force-cap N] [--dr] [--anchors-per-cycle N] [--hold-heading RAD] [--stride-share S]
        [--oracle-share 0.5] [--window 16] [--hidden 128] [--train-steps 4000] [--batch 2048]
        [--episodes 600] [--steps 165] [--seed 1] [--out-dir DIR] [--tiny]

Why: the residual stage's decoder (agents/intent.py) learns online, in the residual's training
episodes, and names the acting intent in only 35% of the follow evaluation's feedback steps at
the 3 N cap, though an MLP probe of the same 16-step sensor window names it in 77% there
(experiments/results/intent_probe_3n/). This script fits the same decoder (the window of the
classifier's sensor features: joint torque, joint velocity, roll, pitch and their rates; one
hidden ReLU layer; 5 classes) on its own:

  episodes  the follow evaluation's (mjx_guidedog/follow_eval.py: 1 s walking, then 4 s of one
            reactive feedback intent, DR off unless --dr) with the command ranges and force cap given, as
            command_oracle.py builds them, started at phases over the clip's whole cycle. A
            share `--oracle-share` of them is walked with the true intent's command
            (controllers.IntentCommandController), the rest by the policy alone, so the windows
            show both a robot that follows and one that does not yet: the decoder deployed sees
            the first while its command acts and the second before.
  labels    none (no feedback force acting) or the acting intent, at the window's last step
  loss      softmax cross-entropy weighted so that every class counts alike (as the probe's), Adam,
            minibatches of `--batch` windows; the normalisation is the training windows' mean and
            std per feature
  test      the episodes of one in five (by episode, never seen in training)

Use --seed other than the evaluation's (command_oracle.py's 0) so that the decoder is scored on
episodes it was not fitted on. Outputs in OUT_DIR: decoder.msgpack (intent.save_decoder: params and
meta), intent_decoder.md (command, machine, device, wall time, the data, held-out accuracy per class
and per collection mode, the confusion matrix), intent_decoder.json, intent_decoder.png (training
loss and held-out accuracy against steps). --tiny (CI, CPU): 8 episodes x 60 steps, 50 steps.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import command_oracle as co  # noqa: E402
import paper_tables as pt  # noqa: E402

from mjx_guidedog.errors import cli_main  # noqa: E402

FEATURES = ("torque", "joint_vel", "imu")  # the classifier's sensor features, per control step
FULL = {"episodes": 600, "steps": 165, "train_steps": 4000, "out_dir": pt.HERE / "results" / "intent_decoder"}
TINY = {"episodes": 8, "steps": 60, "train_steps": 50, "out_dir": Path("runs") / "intent_decoder_tiny"}
CLASSES = ("none", "pull_back", "push_forward", "twist_left", "twist_right")
EVALS = 20  # held-out scorings along the training (the curve)


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__)
    co.add_command_args(p)
    p.set_defaults(seed=1)
    p.add_argument("--oracle-share", type=float, default=0.5,
                   help="share of the episodes walked with the true intent's command, in [0, 1]")
    p.add_argument("--window", type=int, default=16, help="control steps the decoder reads")
    p.add_argument("--hidden", type=int, default=128, help="hidden units of the decoder's MLP")
    p.add_argument("--train-steps", type=int, default=None, help=f"Adam steps (rounded down to a multiple of {EVALS})")
    p.add_argument("--batch", type=int, default=2048, help="windows per Adam step")
    p.add_argument("--lr", type=float, default=1e-3)
    a = p.parse_args(argv)
    pt.fill_unset(a, TINY if a.tiny else FULL)
    co.check_command_args(p, a)
    if a.episodes < 5:
        p.error("--episodes must be >= 5 (one in five is the test split)")
    if not 0.0 <= a.oracle_share <= 1.0:
        p.error(f"--oracle-share must be in [0, 1], got {a.oracle_share:g}")
    if not 1 <= a.window <= 64 or a.hidden < 1 or a.train_steps < 1 or a.batch < 1 or not a.lr > 0:
        p.error("--window must be in [1, 64]; --hidden, --train-steps and --batch >= 1; --lr > 0")
    return a


def collect(env, pol, gains, window: int, steps: int, key):
    """Roll out `len(gains)` episodes, each walked with its true intent's command x its gain (0 =
    the policy alone); per step (steps, E, ...): the window the controller would act on next
    (the last `window` steps of FEATURES, oldest first, zeros before the episode's start), its
    class (intent.intent_class of the state it ends in) and whether it is usable (the episode
    still running)."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    from mjx_guidedog.agents import classifier as clf
    from mjx_guidedog.agents import intent as intent_lib
    from mjx_guidedog.controllers import IntentCommandController, push_window

    ctrl = IntentCommandController(env, pol, jnp.asarray(gains, jnp.float32))  # per-episode gain
    E = len(gains)

    def run(key):
        k_reset, k_act = jax.random.split(key)
        state = jax.vmap(env.reset)(jax.random.split(k_reset, E))
        ring = jnp.zeros((E, window, clf.features_width(FEATURES)))

        def body(c, k):
            state, ring, alive = c
            nxt = jax.vmap(env.step)(state, ctrl.act(None, state, k))
            ring = push_window(ring, clf.step_features(env, nxt, FEATURES), nxt.done)
            ok = alive & (nxt.done == 0)  # an auto-reset state is another episode's
            out = dict(x=ring, y=intent_lib.intent_class(nxt.info["env"].perturb.feedback), ok=ok)
            return (nxt, ring, ok), out

        _, out = jax.lax.scan(body, (state, ring, jnp.ones(E, bool)), jax.random.split(k_act, steps))
        return out

    out = jax.device_get(jax.jit(run)(key))
    return {k: np.asarray(v) for k, v in out.items()}


def train(x_tr, y_tr, x_te, y_te, a, key):
    """(params, curve) of the decoder fitted with class-balanced cross-entropy; curve: per EVALS
    chunk the mean training loss and the held-out balanced accuracy."""
    import jax
    import jax.numpy as jnp
    import numpy as np
    import optax

    from mjx_guidedog.agents import intent as intent_lib
    from mjx_guidedog.progress import Progress

    flat = x_tr.reshape(-1, x_tr.shape[-1])
    params = intent_lib.init_params(key, a.window, x_tr.shape[-1], a.hidden, flat.mean(0), flat.std(0))
    counts = np.bincount(y_tr, minlength=len(CLASSES)).astype(np.float32)
    w_cls = jnp.asarray(np.where(counts > 0, counts.sum() / np.maximum(counts, 1) / len(CLASSES), 0.0))
    opt = optax.adam(a.lr)
    X, Y = jnp.asarray(x_tr), jnp.asarray(y_tr)
    Xte = jnp.asarray(x_te)
    chunk = max(1, a.train_steps // EVALS)

    def loss(mlp, norm, xb, yb):
        w = w_cls[yb]
        return intent_lib.loss_fn({"norm": norm, "mlp": mlp}, xb, yb, w, jnp.sum(w))[0]

    @jax.jit
    def steps(mlp, s, norm, k):
        def step(c, k):
            mlp, s = c
            i = jax.random.randint(k, (a.batch,), 0, X.shape[0])
            l, g = jax.value_and_grad(loss)(mlp, norm, X[i], Y[i])
            u, s = opt.update(g, s, mlp)
            return (optax.apply_updates(mlp, u), s), l

        (mlp, s), ls = jax.lax.scan(step, (mlp, s), jax.random.split(k, chunk))
        return mlp, s, jnp.mean(ls)

    predict = jax.jit(lambda p, x: jnp.argmax(intent_lib.logits(p, x), -1))
    mlp, s, curve = params["mlp"], opt.init(params["mlp"]), []
    bar = Progress(EVALS * chunk, unit="steps", desc="intent decoder")
    for c in range(EVALS):
        mlp, s, l = steps(mlp, s, params["norm"], jax.random.fold_in(key, c))
        pred = np.asarray(predict({"norm": params["norm"], "mlp": mlp}, Xte))
        bal = balanced_accuracy(pred, y_te)
        curve.append({"step": (c + 1) * chunk, "loss": float(l), "test_balanced_accuracy": bal})
        bar.update(chunk, loss=f"{float(l):.3f}", test=f"{bal:.3f}")
    bar.close()
    return {"norm": params["norm"], "mlp": mlp}, curve


def balanced_accuracy(pred, y) -> float:
    import numpy as np

    rec = [float((pred[y == i] == i).mean()) for i in range(len(CLASSES)) if (y == i).any()]
    return float(np.mean(rec)) if rec else float("nan")


def scores(pred, y) -> dict:
    import numpy as np

    conf = np.zeros((len(CLASSES), len(CLASSES)), int)
    np.add.at(conf, (y, pred), 1)
    fb = y > 0
    return {"balanced_accuracy": balanced_accuracy(pred, y),
            "feedback_accuracy": float((pred[fb] == y[fb]).mean()) if fb.any() else float("nan"),
            "per_class": [float(conf[i, i] / conf[i].sum()) if conf[i].sum() else float("nan") for i in range(len(CLASSES))],
            "confusion": conf.tolist(), "samples": int(len(y))}


def plot(curve, png: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from mjx_guidedog.metrics import save_figure

    fig, ax = plt.subplots(1, 2, figsize=(9, 3.5))
    st = [c["step"] for c in curve]
    ax[0].plot(st, [c["loss"] for c in curve], "o-")
    ax[0].set(xlabel="Adam step", ylabel="class-balanced cross-entropy", title="training loss")
    ax[1].plot(st, [c["test_balanced_accuracy"] for c in curve], "o-")
    ax[1].axhline(0.2, color="k", ls=":", lw=0.8, label="chance (5 classes)")
    ax[1].set(xlabel="Adam step", ylabel="balanced accuracy", title="held-out episodes", ylim=(0, 1.02))
    ax[1].legend(fontsize=8)
    for x in ax:
        x.grid(alpha=0.3)
    fig.tight_layout()
    save_figure(fig, png)


@cli_main
def main(argv=None) -> int:
    t0 = time.time()
    a = parse_args(argv)
    import jax
    import numpy as np

    from mjx_guidedog import follow_eval, policy as policy_lib
    from mjx_guidedog.agents import intent as intent_lib
    from mjx_guidedog.env import GuideDogEnv

    machine, device = pt.machine_description(), pt.jax_description()
    pol = policy_lib.load(a.policy)
    cfg, cap = co.command_env_config(a, pol)
    cfg = pt.whole_cycle_starts(cfg)  # every start phase (command_oracle --mirror's episodes too)
    env = GuideDogEnv(follow_eval.follow_env_config(cfg, a.steps, dr=a.dr), num_envs=a.episodes)
    k_roll, k_split, k_train = jax.random.split(jax.random.PRNGKey(a.seed), 3)
    n_oracle = int(round(a.oracle_share * a.episodes))
    gains = np.r_[np.ones(n_oracle), np.zeros(a.episodes - n_oracle)]
    print(f"rolling out {a.episodes} follow episodes x {a.steps} steps ({n_oracle} with the true intent's command)",
          flush=True)
    d = collect(env, pol, gains, a.window, a.steps, k_roll)
    test_ep = np.zeros(a.episodes, bool)
    test_ep[np.asarray(jax.random.permutation(k_split, a.episodes))[: a.episodes // 5]] = True
    mode = np.broadcast_to(gains > 0, d["ok"].shape)
    tr, te = d["ok"] & ~test_ep[None], d["ok"] & test_ep[None]
    params, curve = train(d["x"][tr], d["y"][tr], d["x"][te], d["y"][te], a, k_train)
    pred = np.asarray(jax.jit(lambda x: intent_lib.logits(params, x).argmax(-1))(d["x"][te]))
    y_te = d["y"][te]
    res = {"all": scores(pred, y_te), "policy alone": scores(pred[~mode[te]], y_te[~mode[te]]),
           "true intent's command": scores(pred[mode[te]], y_te[mode[te]])}
    a.out_dir.mkdir(parents=True, exist_ok=True)
    meta = {"window": a.window, "features": list(FEATURES), "policy": pt.repo_path(a.policy),
            "force_cap_n": cap, "rates": a.rates, "yaw_rates": a.yaw_rates, "seed": a.seed,
            "oracle_share": a.oracle_share, "dr": a.dr, "test_balanced_accuracy": res["all"]["balanced_accuracy"]}
    intent_lib.save_decoder(a.out_dir / "decoder.msgpack", params, meta)
    plot(curve, a.out_dir / "intent_decoder.png")
    wall = time.time() - t0
    counts = np.bincount(d["y"][tr], minlength=len(CLASSES))
    f2 = lambda v: "n/a" if v != v else f"{v:.2f}"
    a.train_steps = curve[-1]["step"]  # rounded down to a multiple of EVALS chunks
    lines = ["# An intent decoder trained off-line on follow episodes", "",
             *pt.run_header(machine, device, wall),
             f"Policy `{pt.repo_path(a.policy)}`; {a.episodes} follow-evaluation episodes of {a.steps} control steps "
             f"(1 s walking, then up to 4 s of one reactive feedback intent, capped at {cap:g} N"
             + "".join(f", {kv}" for kv in a.perturb_set) + f", DR {'on' if a.dr else 'off'}, start phases over "
             f"the whole cycle, seed {a.seed}), "
             f"{n_oracle} of them walked with the true intent's command (clip rate {a.rates[0]:g}-{a.rates[1]:g}, "
             f"yaw rate {a.yaw_rates[0]:+g} to {a.yaw_rates[1]:+g} rad/s), the rest by the policy alone. Decoder: the "
             f"last {a.window} control steps of {', '.join(FEATURES)} ({a.window} x {d['x'].shape[-1]}), one hidden "
             f"layer of {a.hidden}, class-balanced cross-entropy, {a.train_steps} Adam steps of {a.batch} windows "
             f"(lr {a.lr:g}). Training windows: " + ", ".join(f"{c} {n}" for c, n in zip(CLASSES, counts))
             + f"; test: the {int(test_ep.sum())} held-out episodes' {int(te.sum())} windows "
             "(experiments/intent_decoder.py).", "",
             "| test windows | samples | balanced accuracy | intent accuracy during feedback | "
             + " | ".join(CLASSES) + " |", "|---|---:|---:|---:|" + "---:|" * len(CLASSES)]
    for name, r in res.items():
        lines.append(f"| {name} | {r['samples']} | {f2(r['balanced_accuracy'])} | {f2(r['feedback_accuracy'])} | "
                     + " | ".join(f2(v) for v in r["per_class"]) + " |")
    lines += ["", "Per-class columns: recall. Confusion matrix of all test windows (rows true, columns predicted, "
              "order " + ", ".join(CLASSES) + "):", "",
              "| true \\ predicted | " + " | ".join(CLASSES) + " |", "|---|" + "---:|" * len(CLASSES)]
    lines += [f"| {c} | " + " | ".join(str(v) for v in row) + " |" for c, row in zip(CLASSES, res["all"]["confusion"])]
    lines += ["", f"Decoder: `decoder.msgpack` (evaluate it with `python experiments/command_oracle.py --decoder "
              f"{pt.repo_path(a.out_dir / 'decoder.msgpack')} ...`).", "", "![intent decoder](intent_decoder.png)", ""]
    (a.out_dir / "intent_decoder.md").write_text("\n".join(lines))
    (a.out_dir / "intent_decoder.json").write_text(json.dumps(
        {"command": pt.command_line(), "machine": machine, "device": device, "wall_s": wall, **meta,
         "perturb_set": a.perturb_set, "episodes": a.episodes, "steps": a.steps, "hidden": a.hidden, "train_steps": a.train_steps,
         "batch": a.batch, "lr": a.lr, "train_counts": counts.tolist(), "curve": curve, "results": res}, indent=2))
    print(f"wrote {a.out_dir / 'intent_decoder.md'} ({wall:.0f} s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
