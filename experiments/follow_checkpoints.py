"""A residual run's follow evaluation at each of its snapshots: where in training it follows best.

    python experiments/follow_checkpoints.py RUN_DIR [--episodes 100] [--no-push] [--seed S]
        [--out-dir DIR]

RUN_DIR: a `--stage residual` run trained with `--set train.snapshot_every=N` (N iterations), so
that it holds snapshots/<iteration>/ (residual.msgpack + the jointly trained classifier.msgpack,
each with its env steps in the meta) and, once finished, its own final files. Why: on the 2-core
CPU the intent-command residual went the commanded way in 87% of the follow episodes (net of the
force-free twin) at 179 k env steps and in 60% at 300 k (experiments/results/
residual_cpu_mirror_yaw_anchors2_hold015_intent_command/), which only two whole runs could show.

Every snapshot, the final parameters and the frozen base policy alone go through the same
episodes as the stage's own follow report (mjx_guidedog/follow_eval.py, the run's env config): per
feedback episode 1 s of walking, then 4 s of one reactive intent, with its force-free twin; then
as many episodes of 600 steps under random pushes (--no-push: none, which saves the push
rollouts and their compile). The snapshots' parameters are arguments of the compiled rollouts:
two compiles for all of them (the follow rollout, which its force-free twin shares, and the push
rollout). With the default --seed (the run's own seed) the final row repeats the run's
follow_eval.json; choosing a snapshot by these episodes and then quoting its score on them
flatters it: choose with one --seed, report with another.

Outputs in OUT_DIR (default RUN_DIR/follow_checkpoints/): follow_checkpoints.json (every
snapshot's follow_eval-style result), follow_checkpoints.md (command, machine, wall time, one row
per snapshot) and follow_checkpoints.png (commanded way net of the twin, mean force and push
return against env steps, the base as a line).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import paper_tables as pt  # noqa: E402
from summarize_follow import INTENTS  # noqa: E402

from mjx_guidedog.errors import GuidedogInputError, cli_main  # noqa: E402


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("run_dir", type=Path, help="a --stage residual run directory with snapshots/")
    p.add_argument("--episodes", type=int, default=100,
                   help="feedback episodes, and random-push episodes, per snapshot (default 100)")
    p.add_argument("--no-push", action="store_true", help="skip the random-push episodes")
    p.add_argument("--seed", type=int, default=None, help="episode seed (default the run's own)")
    p.add_argument("--out-dir", type=Path, default=None, help="default RUN_DIR/follow_checkpoints")
    a = p.parse_args(argv)
    if a.episodes < 1:
        p.error("--episodes must be >= 1")
    if not (a.run_dir / "config.json").is_file():
        p.error(f"{a.run_dir}: no config.json (not a residual run directory)")
    a.out_dir = a.out_dir or a.run_dir / "follow_checkpoints"
    return a


def entries(run_dir: Path) -> list[tuple[str, Path]]:
    """(label, directory) of every complete snapshot in iteration order, then the final files."""
    snaps = sorted(d for d in (run_dir / "snapshots").glob("[0-9]*") if d.is_dir()) if (run_dir / "snapshots").is_dir() else []
    out = [(f"snapshot {int(d.name)}", d) for d in snaps]
    if (run_dir / "residual.msgpack").is_file():
        out.append(("final", run_dir))
    for _, d in out:
        for f in ("residual.msgpack", "classifier.msgpack"):
            if not (d / f).is_file():
                raise GuidedogInputError(d / f, "missing (an incomplete snapshot or run)")
    if not out:
        raise GuidedogInputError(run_dir / "snapshots", "no snapshot and no residual.msgpack: train with "
                                 "--set train.snapshot_every=N (iterations)")
    return out


def row(label: str, env_steps, res: dict, base: dict) -> dict:
    f, p = res["follow"], res["random_push"]
    bp = base["random_push"]
    ret = None if p is None else p["episode_return"]["mean"]
    return {"label": label, "env_steps": env_steps, "net_followed_rate": f.get("net_followed_rate"),
            "followed_rate": f["followed_rate"], "force": f["force"]["mean"], "fell_rate": f["fell_rate"],
            "intent_decoded": f.get("intent_decoded"),
            **{f"{it}_net_along": f.get(f"{it}_net_along") for it in INTENTS},
            "push_return": ret, "push_return_ratio": None if ret is None or bp is None else ret / bp["episode_return"]["mean"],
            "push_fell_rate": None if p is None else p["fell_rate"]}


def _f(v, fmt="{:.3f}"):
    return "n/a" if v is None else fmt.format(v)


def table(rows: list[dict]) -> list[str]:
    lines = ["| parameters | env steps | commanded way, net of twin | commanded way | mean force (N) | "
             "net along: pull / push / left / right (m/s, rad) | intent decoded | feedback falls | push return "
             "(x base) | push falls |", "|---|---:|---:|---:|---:|---|---:|---:|---:|---:|"]
    for r in rows:
        nets = " / ".join(_f(r[f"{it}_net_along"], "{:+.2f}") for it in INTENTS)
        lines.append(f"| {r['label']} | {_f(r['env_steps'], '{:,}')} | {_f(r['net_followed_rate'], '{:.0%}')} | "
                     f"{_f(r['followed_rate'], '{:.0%}')} | {_f(r['force'], '{:.2f}')} | {nets} | "
                     f"{_f(r['intent_decoded'], '{:.0%}')} | {_f(r['fell_rate'], '{:.0%}')} | "
                     f"{_f(r['push_return'], '{:.1f}')} ({_f(r['push_return_ratio'], '{:.1%}')}) | "
                     f"{_f(r['push_fell_rate'], '{:.0%}')} |")
    return lines


def plot(rows: list[dict], base: dict, png: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from mjx_guidedog.metrics import save_figure

    x = [r["env_steps"] for r in rows]
    nan = float("nan")
    panels = (("net_followed_rate", "commanded way, net of the force-free twin", base["follow"].get("net_followed_rate")),
              ("force", "mean force at the handle during feedback (N)", base["follow"]["force"]["mean"]),
              ("push_return_ratio", "return under random pushes / the base's", 1.0))
    fig, axes = plt.subplots(1, 3, figsize=(15, 4))
    for ax, (key, label, ref) in zip(axes, panels):
        ax.plot(x, [nan if r[key] is None else r[key] for r in rows], "o-", label="base + residual")
        if ref is not None:
            ax.axhline(ref, color="k", ls="--", lw=1, label="base alone")
        ax.set_xlabel("env steps")
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    save_figure(fig, png)


@cli_main
def main(argv=None) -> int:
    a = parse_args(argv)
    t0 = time.time()
    header = f"Machine: {pt.machine_description()}. Device: {pt.jax_description()}."
    import jax

    from mjx_guidedog import follow_eval
    from mjx_guidedog import policy as policy_lib
    from mjx_guidedog.controllers import PolicyController
    from mjx_guidedog.progress import Progress
    from mjx_guidedog.stages import residual

    cfg = residual.run_config(a.run_dir)
    seed = cfg.seed if a.seed is None else a.seed
    todo = entries(a.run_dir)
    trainer, _ = residual.run_trainer(todo[0][1], cfg)
    params, steps = [], []
    for _, d in todo:
        tree, cls_params, meta = residual.load_trained(d, trainer)
        params.append((tree, cls_params))
        steps.append(meta.get("env_steps"))
    print(f"== the base alone ({cfg.init})", flush=True)
    base_policy = policy_lib.load(cfg.init)
    base = follow_eval.finite(follow_eval.evaluate_controller(
        cfg.env, lambda env: PolicyController(env, base_policy), a.episodes, push_steps=0 if a.no_push else 600,
        seed=seed))
    print(f"== {len(todo)} residual parameter sets", flush=True)
    bar = Progress(len(todo), unit="snapshots", desc="follow_checkpoints", log_every_s=0.0)
    done = lambda i, r: bar.update(1, net=r["follow"].get("net_followed_rate", float("nan")))
    results = follow_eval.finite(follow_eval.evaluate_controllers(
        cfg.env, lambda env, p: residual.trained_controller(trainer, env, *p), params, a.episodes,
        push_steps=0 if a.no_push else 600, seed=seed, on_done=done))
    bar.close()
    rows = [row(label, s, r, base) for (label, _), s, r in zip(todo, steps, results)]
    base_row = row("base alone", None, base, base)
    wall = time.time() - t0
    title = f"Follow evaluation by snapshot: {a.run_dir.name}"
    a.out_dir.mkdir(parents=True, exist_ok=True)
    plot(rows, base, a.out_dir / "follow_checkpoints.png", title)
    lines = [f"# {title}", "", f"Command: `{pt.command_line()}`", "", f"{header} Wall time: {wall:.0f} s.", "",
             f"Run `{pt.repo_path(a.run_dir)}` (base `{cfg.init}`), episode seed {seed}: {a.episodes} feedback episodes "
             "(1 s walking, then 4 s of one reactive intent; each with its force-free twin) and "
             f"{0 if a.no_push else a.episodes} random-push episodes of 600 steps per row, DR off, deterministic, the same episodes "
             "for every row (experiments/follow_checkpoints.py).", "", *table([base_row] + rows), "",
             "![by snapshot](follow_checkpoints.png)", ""]
    pt.write_atomic(a.out_dir / "follow_checkpoints.md", "\n".join(lines))
    pt.write_atomic(a.out_dir / "follow_checkpoints.json", json.dumps(
        {"command": pt.command_line(), "wall_s": wall, "device": jax.devices()[0].device_kind, "seed": seed,
         "episodes": a.episodes, "push_episodes": 0 if a.no_push else a.episodes, "base": base, "rows": [base_row] + rows,
         "results": {label: r for (label, _), r in zip(todo, results)}}, indent=2))
    print(f"wrote {a.out_dir / 'follow_checkpoints.md'} ({wall:.0f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
