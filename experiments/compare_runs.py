"""Compare finished pretrain runs that differ in one setting: the final evaluation per run and per
setting (mean over its seeds with a 95% interval), the config keys that tell the runs apart, and
the learning curves of all of them on one figure.

    python experiments/compare_runs.py --run LABEL=DIR [--run LABEL=DIR ...] --out-dir DIR
        [--title TEXT]

Give each setting a LABEL and repeat it for its seeds, e.g. `--run float32=runs/f32_s0 --run
float32=runs/f32_s1 --run bfloat16=runs/bf16_s0 ...`. Every DIR is a `--stage pretrain` run
directory (config.json, metrics.jsonl, final_eval.json: the train CLI's end-of-run evaluation,
deterministic policy, the run's own perturbation and domain randomisation). Nothing is trained or
evaluated here, so the settings are compared on the episodes each run's own final evaluation drew:
compare runs made with the same preset. Every input is checked before anything is written.

Outputs in OUT_DIR: compare_runs.md (command, machine, the runs, the config differences, the
tables), compare_runs.json, compare_runs.png (evaluation return and forward speed, training episode
return and length against env steps; one colour per setting, one line style per run).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import finetune_curves as fc  # noqa: E402
import paper_tables as pt  # noqa: E402
import summarize_pretrain as sp  # noqa: E402

from mjx_guidedog.errors import GuidedogInputError, cli_main  # noqa: E402

# final_eval.json entries tabulated: (key, column title, digits)
FINAL = (("episode_return", "return", 2), ("episode_length", "length (steps)", 1), ("fell", "fell", 2),
         ("forward_speed", "forward speed (m/s)", 2))
STYLES = ("-", "--", ":", "-.")
# the curves: finetune_curves' and the evaluation's forward speed, where the pretrain runs that
# stood but did not walk differ most from those that walked (a shuffle at 0.5-0.65 m/s against
# the clip's 0.90)
KEYS = fc.KEYS + (("eval_forward_speed", "evaluation forward speed (m/s)"),)


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--run", action="append", default=[], metavar="LABEL=DIR",
                   help="a pretrain run directory and the setting it stands for (repeat; a label for each seed)")
    p.add_argument("--out-dir", type=Path, required=True, help="where compare_runs.{md,json,png} go")
    p.add_argument("--title", default="Pretrain runs compared", help="the page's and the figure's title")
    a = p.parse_args(argv)
    a.runs = [fc.parse_run(item, p) for item in a.run]
    if len(a.runs) < 2:
        p.error("--run: give at least two runs to compare")
    dirs = [str(Path(d).resolve()) for _, d in a.runs]
    if len(set(dirs)) < len(dirs):
        p.error("--run: the same run directory is given twice")
    return a


def read_final(d: Path) -> dict:
    """The run's final_eval.json (summarize_pretrain.read_eval), checked for the entries tabulated here."""
    path = d / "final_eval.json"
    f = sp.read_eval(path)
    for k, _, _ in FINAL:
        if not (isinstance(f.get(k), dict) and isinstance(f[k].get("mean"), (int, float))):
            raise GuidedogInputError(path, f"has no {k} mean (not a final evaluation of the train CLI)")
    return f


def read_runs(items: list[tuple[str, str]]) -> dict:
    """{run name: {label, dir, series, final, config}}; the run name is LABEL-sSEED (LABEL-N when
    two runs of a label share a seed)."""
    runs = {}
    for label, arg in items:
        d = Path(arg)
        series = fc.read_run(arg, f"--run {label}={arg}", KEYS)["series"]
        final = read_final(d)
        path = d / "config.json"
        try:
            conf = pt.resolved_config(json.loads(path.read_text()), str(path))
        except OSError:
            raise GuidedogInputError(path, "not found (give a pretrain run directory)") from None
        except ValueError as e:  # not JSON, or a key the pretrain stage does not know
            raise GuidedogInputError(path, f"not a pretrain run's config ({e})") from None
        name = f"{label}-s{conf['seed']}"
        if name in runs:
            name = f"{label}-{sum(r['label'] == label for r in runs.values()) + 1}"
        runs[name] = {"label": label, "dir": d, "series": series, "final": final, "config": conf}
    return runs


def tables(runs: dict, settings: dict) -> list[str]:
    """The per-run and the per-setting table; settings: by_label(runs)."""
    head = "| " + " | ".join(t for _, t, _ in FINAL)
    rule = "|---:" * len(FINAL) + "|"
    lines = ["Per run (final evaluation, mean +- std [95% CI] over its episodes):", "",
             f"| run | directory | env steps | critic updates | wall s | episodes {head} |",
             "|---|---|---:|---:|---:|---:" + rule]
    for name, r in runs.items():
        f = r["final"]
        cells = [f"{f[k]['mean']:.{n}f} +- {f[k]['std']:.{n}f} [+-{f[k].get('ci95', float('nan')):.{n}f}]"
                 for k, _, n in FINAL]
        wall = f.get("wall_time_s")
        lines.append(f"| {name} | `{pt.repo_path(r['dir'])}` | {f.get('env_steps', '-')} | {f.get('updates', '-')} | "
                     f"{'-' if wall is None else f'{wall:.0f}'} | {f.get('episodes', '-')} | " + " | ".join(cells) + " |")
    lines += ["", "Per setting (mean +- std [95% CI, t] over its runs' final means; the interval needs two runs):", "",
              f"| setting | runs {head} |", "|---|---:" + rule]
    for label, agg in settings.items():
        lines.append(f"| {label} | {agg['runs']} | " + " | ".join(pt.fmt_seeds(agg[k], n) for k, _, n in FINAL) + " |")
    return lines


def by_label(runs: dict) -> dict:
    """{label: {runs: n, key: across_seeds of the runs' final means}} in first-given order."""
    out = {}
    for label in dict.fromkeys(r["label"] for r in runs.values()):
        mine = [r for r in runs.values() if r["label"] == label]
        out[label] = {"runs": len(mine), **{k: pt.across_seeds([r["final"][k]["mean"] for r in mine]) for k, _, _ in FINAL}}
    return out


def plotted_keys(runs: dict) -> list:
    """The (metric, axis title) pairs of KEYS that at least one run logged: one panel each."""
    return [(k, t) for k, t in KEYS if any(r["series"].get(k) for r in runs.values())]


def plot(runs: dict, keys: list, png: Path, title: str) -> None:
    """One panel per (metric, axis title) of `keys` (plotted_keys), one line per run."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from mjx_guidedog.metrics import save_figure

    colors = {label: fc.COLORS[i % len(fc.COLORS)] for i, label in enumerate(dict.fromkeys(r["label"] for r in runs.values()))}
    fig, axes = plt.subplots(len(keys), 1, figsize=(8, 2.6 * len(keys)), sharex=True, squeeze=False)
    for ax, (k, ylabel) in zip(axes[:, 0], keys):
        seen = {}
        for name, r in runs.items():
            pts = r["series"].get(k) or []
            i = seen[r["label"]] = seen.get(r["label"], -1) + 1
            if pts:
                ax.plot([p[0] for p in pts], [p[1] for p in pts], color=colors[r["label"]], ls=STYLES[i % len(STYLES)],
                        lw=1.4, label=name, marker="o" if len(pts) < 3 else None)
        ax.set_ylabel(ylabel, fontsize=8)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    axes[-1, 0].set_xlabel("env steps")
    axes[0, 0].set_title(title, fontsize=10)
    fig.tight_layout()
    save_figure(fig, png)


@cli_main
def main(argv=None) -> int:
    a = parse_args(argv)
    t0 = time.time()
    runs = read_runs(a.runs)
    diffs = pt.config_differences({n: r["config"] for n, r in runs.items()})
    settings = by_label(runs)
    a.out_dir.mkdir(parents=True, exist_ok=True)
    keys = plotted_keys(runs)
    plot(runs, keys, a.out_dir / "compare_runs.png", a.title)
    lines = [f"# {a.title}", "", *pt.run_header(pt.machine_description(), "none (reads finished runs)", time.time() - t0),
             "Runs: " + ", ".join(f"{n} `{pt.repo_path(r['dir'])}`" for n, r in runs.items()) + ". "
             + pt.config_note(diffs, []), "", *tables(runs, settings), "", "![learning curves](compare_runs.png)", ""]
    pt.write_atomic(a.out_dir / "compare_runs.md", "\n".join(lines))
    blob = {"command": pt.command_line(), "config_differences": diffs, "curves": [k for k, _ in keys],
            "runs": {n: {"label": r["label"], "dir": pt.repo_path(r["dir"]), "seed": r["config"]["seed"],
                         "env_steps": r["final"].get("env_steps"), "wall_time_s": r["final"].get("wall_time_s"),
                         "final": {k: r["final"][k] for k, _, _ in FINAL}} for n, r in runs.items()},
            "settings": settings}
    pt.write_atomic(a.out_dir / "compare_runs.json", json.dumps(blob, indent=2))
    print(f"wrote {a.out_dir / 'compare_runs.md'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
