"""Classifier accuracy vs the amount of rollout data: one point per classifier run.

    python experiments/classifier_scaling.py RUN_OR_RESULTS_JSON ... --out DIR

Each argument is a classifier run directory or its results.json (experiments/results/*/ hold
the committed ones). Writes DIR/scaling.md (a table: training env steps, windows, accuracy on the
train / seen / held-out sets, per-kind held-out accuracy) and DIR/scaling.png (accuracy vs
training env steps, log scale). Runs should differ only in how much they collected, or, at
the same data, in the model: the table prints each run's data and model settings (LSTM units,
batch, updates made) so that is checked by eye, and the plot labels each held-out point with its
LSTM width.
"""

from __future__ import annotations

import argparse
import json
import shlex
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))

from mjx_guidedog.errors import GuidedogInputError, cli_main  # noqa: E402
from mjx_guidedog.metrics import save_figure  # noqa: E402

from classifier_report import _pct, updates_made  # noqa: E402  (experiments/ is this script's folder)

SETS = ("train", "seen", "test")


def load(arg: str) -> dict:
    path = Path(arg)
    if path.is_dir():
        path = path / "results.json"
    if not path.is_file():
        raise GuidedogInputError(arg, "no results.json (give a classifier run directory or its results.json)")
    try:
        res = json.loads(path.read_text())
        h = res["datasets"]["train"]["header"]
        point = {"path": str(path), "env_steps": int(h["env_steps"]), "windows": sum(h["counts"].values()),
                 "acc": {s: res["lstm"][s]["accuracy"] for s in SETS if s in res["lstm"]},
                 "per_kind": res["lstm"]["test"]["per_kind_accuracy"],
                 "data": {k: res["config"]["data"][k] for k in ("num_envs", "train_windows", "max_chunks", "window")},
                 "model": {"hidden": res["config"]["model"]["hidden"], "batch": res["config"]["train"]["batch_size"],
                           "updates": updates_made(res)}}
    except (json.JSONDecodeError, KeyError, TypeError) as e:
        raise GuidedogInputError(path, f"not a classifier results.json ({type(e).__name__}: {e})") from None
    return point


@cli_main
def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("runs", nargs="+", help="classifier run directories or results.json files")
    p.add_argument("--out", type=Path, required=True, help="folder for scaling.md and scaling.png")
    args = p.parse_args(argv)
    points = sorted((load(a) for a in args.runs), key=lambda q: q["env_steps"])
    kinds = list(dict.fromkeys(k for q in points for k in q["per_kind"]))
    lines = ["# Classifier accuracy vs rollout data", "",
             "`" + shlex.join(["python", "experiments/classifier_scaling.py", *args.runs, "--out", str(args.out)]) + "`", "",
             "| train env steps | train windows | train | seen | held-out | " + " | ".join(f"held-out {k}" for k in kinds)
             + " | data settings | model | results |",
             "|---|---|---|---|---|" + "---|" * len(kinds) + "---|---|---|"]
    for q in points:
        lines.append(f"| {q['env_steps']:,} | {q['windows']:,} | " + " | ".join(_pct(q["acc"].get(s)) for s in SETS)
                     + " | " + " | ".join(_pct(q["per_kind"].get(k)) for k in kinds)
                     + " | " + ", ".join(f"{k} {v}" for k, v in q["data"].items())
                     + f" | {q['model']['hidden']} units, batch {q['model']['batch']}, {q['model']['updates']:,} updates"
                     + f" | `{q['path']}` |")
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    for s, style in zip(SETS, ("o:", "s--", "D-")):
        xs = [q["env_steps"] for q in points if s in q["acc"]]
        ax.plot(xs, [100 * q["acc"][s] for q in points if s in q["acc"]], style,
                label={"seen": "seen people, new rollouts", "test": "held-out people"}.get(s, s))
    for q in points:  # runs at the same data differ in the model: say which is which
        if "test" in q["acc"]:
            ax.annotate(f"{q['model']['hidden']}u", (q["env_steps"], 100 * q["acc"]["test"]), fontsize=7,
                        textcoords="offset points", xytext=(4, -10))
    ax.axhline(98.0, color="r", lw=0.8, alpha=0.5, label="paper / issue target 98%")
    ax.set_xscale("log", base=2)
    ax.set_xlabel("training env steps (control steps x envs)")
    ax.set_ylabel("accuracy (%)")
    ax.set_title("LSTM classifier vs rollout data")
    ax.grid(alpha=0.3)
    ax.legend()
    args.out.mkdir(parents=True, exist_ok=True)
    save_figure(fig, args.out / "scaling.png")
    (args.out / "scaling.md").write_text("\n".join(lines + ["", "![scaling](scaling.png)", ""]))
    print(f"wrote {args.out / 'scaling.md'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
