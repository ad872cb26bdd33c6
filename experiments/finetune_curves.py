"""Fig. 4 style for the fine-tuning stages: a pre-training run's learning curves beside those of the
fine-tuning runs started from its policy.

    python experiments/finetune_curves.py --pretrain DIR --run LABEL=DIR [--run LABEL=DIR ...]
        [--out-dir DIR] [--title TEXT]

Every DIR is a run directory with a metrics.jsonl (the train CLI's; committed ones under
experiments/results/). Rows of the figure: evaluation return (each run's periodic evaluation, 600
steps at most, its own reward weights and training perturbation: the fine-tuning weights move 0.05
of the pose term and 0.01 of the joint-velocity term to r_f / r_h, so both sum to at most 1 per step;
the residual stage adds its follow term, up to 0.3 more), training episode return and length (control
steps; 600 = the time limit) and, for the fine-tuning runs, which log it, the mean force at the
harness handle (N). Left column: the
pre-training run against its env steps; right column: each fine-tuning run against the env steps
since it began (a fine-tune is a small fraction of a pre-training run: on one axis it would be a
dot; log scale, so 1e5-step CPU runs show beside 1e7-step GPU runs), with the pre-training run's
last logged value as a dashed grey line.

Outputs in OUT_DIR: finetune_curves.png and finetune_curves.md (command, machine, a table of each
run's env steps, wall time and first / last logged values). Nothing is trained here.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import paper_tables as pt  # noqa: E402

from mjx_guidedog.errors import GuidedogInputError, cli_main  # noqa: E402

KEYS = (("eval_return", "evaluation return"), ("train_episode_return", "training episode return"),
        ("train_episode_length", "training episode length (steps)"), ("handle_force", "mean handle force (N)"))
COLORS = ("tab:blue", "tab:orange", "tab:green", "tab:red", "tab:purple", "tab:brown")


def read_run(arg: str, what: str, keys=KEYS) -> dict:
    """{key: [(env_steps, value), ...]} for each of `keys` ((metric, axis title) pairs) and
    wall_time_s, plus the run's config source, from DIR/metrics.jsonl."""
    path = Path(arg) / "metrics.jsonl"
    if not path.is_file():
        raise GuidedogInputError(arg, f"{what}: no metrics.jsonl in this folder (give a run directory)")
    series = {k: {} for k, _ in tuple(keys) + (("wall_time_s", ""),)}
    try:
        for n, line in enumerate(path.read_text().splitlines(), 1):
            if not line.strip():
                continue
            row = json.loads(line)
            if not isinstance(row, dict):
                raise ValueError(f"line {n} is not an object")
            if row.get("env_steps") is None:
                continue
            for k in series:
                if isinstance(row.get(k), (int, float)):
                    series[k][int(row["env_steps"])] = float(row[k])
    except ValueError as e:  # json.JSONDecodeError is a ValueError
        raise GuidedogInputError(path, f"not a metrics.jsonl ({e})") from None
    out = {k: sorted(v.items()) for k, v in series.items()}
    if not out["eval_return"] and not out["train_episode_return"]:
        raise GuidedogInputError(path, "logs neither eval_return nor train_episode_return")
    cfg = Path(arg) / "config.json"
    conf = json.loads(cfg.read_text()) if cfg.is_file() else {}
    loop = conf.get("train", {}) if isinstance(conf.get("train"), dict) else {}
    # the env step from which the actor learns (train.actor_warmup_env_steps: critics alone before it)
    warm = int(loop.get("actor_warmup_env_steps", 0) or 0)
    actor_from = int(loop.get("initial_random_steps", 0) or 0) + warm if warm else 0
    return {"dir": arg, "series": out, "init": conf.get("init", ""), "actor_from": actor_from}


def parse_run(item: str, parser) -> tuple[str, str]:
    label, sep, path = item.partition("=")
    if not sep or not label or not path:
        parser.error(f"--run {item!r}: expected LABEL=DIR")
    return label, path


def plot(pre: dict, runs: dict, png: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from mjx_guidedog.metrics import save_figure

    fig, axes = plt.subplots(len(KEYS), 2, figsize=(12, 2.4 * len(KEYS)), squeeze=False)
    for row, (k, ylabel) in enumerate(KEYS):
        left, right = axes[row]
        pts = pre["series"][k]
        if pts:
            left.plot([p[0] for p in pts], [p[1] for p in pts], color="tab:gray", lw=1.5, label="pre-training")
            right.axhline(pts[-1][1], color="tab:gray", ls="--", lw=1.2, label="pre-training, last value")
        else:
            left.text(0.5, 0.5, "not logged by this stage", ha="center", va="center", transform=left.transAxes,
                      color="0.5")
        for (label, run), color in zip(runs.items(), COLORS):
            q = run["series"][k]
            if q:  # a fine-tuning run counts its env steps from 0
                right.plot([p[0] for p in q], [p[1] for p in q], color=color, lw=1.5, label=label,
                           marker="o" if len(q) < 3 else None)
                if run["actor_from"]:  # critic warm-up ends: the actor starts to learn
                    right.axvline(run["actor_from"], color=color, ls=":", lw=1.2)
        left.set_ylabel(ylabel)
        for ax in (left, right):
            ax.grid(alpha=0.3)
            if ax.get_legend_handles_labels()[0]:
                ax.legend(fontsize=7)
    axes[0][0].set_title("pre-training")
    axes[0][1].set_title("fine-tuning (from the pre-trained policy)")
    axes[-1][0].set_xlabel("env steps")
    axes[-1][1].set_xlabel("env steps since the fine-tune began (log scale)")
    for left, right in axes:
        if right.lines:
            right.set_xscale("log")  # CPU fine-tunes (1e5 env steps) beside GPU ones (1e7)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    save_figure(fig, png)


def fmt(pts, i: int) -> str:
    return f"{pts[i][1]:.3g}" if pts else "-"


def before(pts, step: int) -> str:
    """The last value logged at or before env step `step` ("-" without a warm-up or such a row)."""
    q = [v for s, v in pts if s <= step] if step else []
    return f"{q[-1]:.3g}" if q else "-"


@cli_main
def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--pretrain", required=True, help="the pre-training run directory")
    p.add_argument("--run", action="append", required=True, metavar="LABEL=DIR",
                   help="a fine-tuning run directory and its legend label (repeatable)")
    p.add_argument("--out-dir", type=Path, default=pt.HERE / "results" / "finetune_curves")
    p.add_argument("--title", default="Pre-training vs fine-tuning")
    a = p.parse_args(argv)
    pairs = [parse_run(item, p) for item in a.run]
    if len({label for label, _ in pairs}) != len(pairs):
        p.error("--run labels must differ")
    pre = read_run(a.pretrain, "--pretrain")
    runs = {label: read_run(path, f"--run {label}") for label, path in pairs}
    a.out_dir.mkdir(parents=True, exist_ok=True)
    plot(pre, runs, a.out_dir / "finetune_curves.png", a.title)
    lines = [f"# {a.title}", "", f"Command: `{pt.command_line()}`", "", f"Machine: {pt.machine_description()}. "
             "Nothing trained here: the curves are the runs' own metrics.jsonl (each run's page gives its machine).", "",
             "| run | directory | started from | env steps | wall time (s) | eval return first / last | "
             "training return first / last | actor learns from (env step) | training episode length "
             "then / last | handle force last (N) |",
             "|---|---|---|---:|---:|---|---|---:|---:|---:|"]
    for label, run in {"pre-training": pre, **runs}.items():
        s = run["series"]
        steps = max((q[-1][0] for q in s.values() if q), default=0)
        wall = f"{s['wall_time_s'][-1][1]:.0f}" if s["wall_time_s"] else "-"
        lines.append(f"| {label} | `{pt.repo_path(Path(run['dir']))}` | {run['init'] or '-'} | {steps:,} | {wall} | "
                     f"{fmt(s['eval_return'], 0)} / {fmt(s['eval_return'], -1)} | "
                     f"{fmt(s['train_episode_return'], 0)} / {fmt(s['train_episode_return'], -1)} | "
                     f"{run['actor_from'] or 0:,} | {before(s['train_episode_length'], run['actor_from'])} / "
                     f"{fmt(s['train_episode_length'], -1)} | {fmt(s['handle_force'], -1)} |")
    lines += ["", "Evaluation return: each run's own periodic evaluation (its reward weights, its training "
              "perturbation, DR as trained; the residual's reward has the follow term on top, up to 0.3 per step); "
              "training return and length: the episodes that ended in each logging period. Actor learns from: "
              "the env step where train.actor_warmup_env_steps (critics learning alone) ends, 0 without a "
              "warm-up; a dotted line in the run's colour; episode length then = the last value logged by "
              "that step.", "",
              "![curves](finetune_curves.png)", ""]
    pt.write_atomic(a.out_dir / "finetune_curves.md", "\n".join(lines))
    print(f"wrote {a.out_dir / 'finetune_curves.md'} and finetune_curves.png")
    return 0


if __name__ == "__main__":
    sys.exit(main())
