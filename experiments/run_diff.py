"""Are runs of one config the same run? Compares the metrics.jsonl of two or more run directories
made with the same command (same seed) step by step, to tell a machine's nondeterminism from a
change in the code or the wheels.

    python experiments/run_diff.py --run DIR --run DIR [--run DIR ...] --out-dir DIR [--title TEXT]

Every later run is compared with the first: at each logged step that both have, the largest
relative difference |a - b| / max(|a|, |b|, 1e-12) over the metrics that the training computes
(timings, such as wall_time_s and the rates per second, are left out: they differ on every
machine), the first step at which any metric differs, and whether the final policy files
(policy.msgpack, when both runs wrote one) are byte for byte the same. A CPU run repeats itself
exactly (XLA's CPU reductions are ordered); a GPU run may not (atomic scatter-adds, autotuned
kernels), which XLA's `--xla_gpu_deterministic_ops=true` is meant to stop.

Outputs in OUT_DIR: run_diff.md (command, the table, the largest differences at the last common
step) and run_diff.json. Every input is checked before anything is written.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import math
import sys
from pathlib import Path

from mjx_guidedog.errors import GuidedogInputError, cli_main
from mjx_guidedog.metrics import read_jsonl

# metrics that measure the machine, not the run
TIMING = ("wall_time_s", "_per_s")


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--run", action="append", default=[], type=Path, metavar="DIR",
                   help="a run directory holding metrics.jsonl (repeat; the first is the reference)")
    p.add_argument("--out-dir", type=Path, required=True, help="where run_diff.{md,json} go")
    p.add_argument("--title", default="Runs of one config compared", help="the page's title")
    a = p.parse_args(argv)
    if len(a.run) < 2:
        p.error("--run: give at least two run directories")
    if len({d.resolve() for d in a.run}) < len(a.run):
        p.error("--run: the same run directory is given twice")
    return a


def is_timing(key: str) -> bool:
    return key == TIMING[0] or key.endswith(TIMING[1])


def read_steps(d: Path) -> dict[int, dict[str, float]]:
    """{step: {metric: value}} of the run's metrics.jsonl, numeric non-timing metrics only."""
    path = d / "metrics.jsonl"
    if not path.is_file():
        raise GuidedogInputError(path, "not found (give a run directory of the train CLI)")
    out: dict[int, dict[str, float]] = {}
    for row in read_jsonl(path):
        if not isinstance(row.get("step"), (int, float)):
            raise GuidedogInputError(path, "a line has no numeric 'step' (not the train CLI's metrics)")
        vals = {k: float(v) for k, v in row.items()
                if k != "step" and isinstance(v, (int, float)) and not isinstance(v, bool) and not is_timing(k)}
        out.setdefault(int(row["step"]), {}).update(vals)
    if not out:
        raise GuidedogInputError(path, "holds no metrics (a run that logged nothing)")
    return out


def rel_diff(a: float, b: float) -> float:
    if math.isnan(a) and math.isnan(b):
        return 0.0
    if math.isnan(a) or math.isnan(b):
        return math.inf
    return abs(a - b) / max(abs(a), abs(b), 1e-12)


def policy_hash(d: Path) -> str | None:
    path = d / "policy.msgpack"
    return hashlib.sha256(path.read_bytes()).hexdigest() if path.is_file() else None


def compare(ref: dict, other: dict) -> dict:
    """Step-by-step comparison of two read_steps() results on the steps and metrics they share."""
    steps = sorted(set(ref) & set(other))
    per_step, first = [], None
    for s in steps:
        keys = sorted(set(ref[s]) & set(other[s]))
        diffs = {k: rel_diff(ref[s][k], other[s][k]) for k in keys}
        worst = max(diffs, key=diffs.get) if diffs else None
        m = diffs[worst] if worst else 0.0
        per_step.append({"step": s, "max_rel_diff": m, "metric": worst, "metrics": len(keys)})
        if first is None and m > 0:
            first = s
    last = steps[-1] if steps else None
    top = []
    if last is not None:
        d = {k: rel_diff(ref[last][k], other[last][k]) for k in set(ref[last]) & set(other[last])}
        top = [{"metric": k, "rel_diff": d[k], "ref": ref[last][k], "run": other[last][k]}
               for k in sorted(d, key=d.get, reverse=True)[:8]]
    return {"common_steps": len(steps), "last_common_step": last, "first_differing_step": first,
            "identical": first is None and bool(steps), "per_step": per_step, "last_step_top": top}


def write(a, results: list[dict], out: Path) -> None:
    argv = " ".join(["python experiments/run_diff.py", *[f"--run {d}" for d in a.run], f"--out-dir {a.out_dir}"])
    lines = [f"# {a.title}", "", f"Command: `{argv}`", "",
             f"Reference run: `{a.run[0]}`. Relative difference |a - b| / max(|a|, |b|) over the metrics the "
             "training logs (timings left out), at the steps both runs logged.", "",
             "| run | common steps | metrics equal at every step | first differing step | largest rel. diff "
             "(step, metric) | last step's largest rel. diff | same policy file |", "|---|---:|---|---:|---|---:|---|"]
    for r in results:
        c = r["compare"]
        worst = max(c["per_step"], key=lambda x: x["max_rel_diff"]) if c["per_step"] else None
        w = f"{worst['max_rel_diff']:.2e} ({worst['step']}, {worst['metric']})" if worst and worst["max_rel_diff"] else "0"
        lastd = f"{c['per_step'][-1]['max_rel_diff']:.2e}" if c["per_step"] else "-"
        same = "-" if r["same_policy"] is None else ("yes" if r["same_policy"] else "no")
        lines.append(f"| `{r['run']}` | {c['common_steps']} | {'yes' if c['identical'] else 'no'} | "
                     f"{c['first_differing_step'] if c['first_differing_step'] is not None else '-'} | {w} | {lastd} | {same} |")
    for r in results:
        if r["compare"]["last_step_top"] and not r["compare"]["identical"]:
            lines += ["", f"Largest differences at step {r['compare']['last_common_step']}, `{r['run']}` against the "
                      "reference:", "", "| metric | reference | run | rel. diff |", "|---|---:|---:|---:|"]
            lines += [f"| {t['metric']} | {t['ref']:.6g} | {t['run']:.6g} | {t['rel_diff']:.2e} |"
                      for t in r["compare"]["last_step_top"]]
    out.mkdir(parents=True, exist_ok=True)
    (out / "run_diff.md").write_text("\n".join(lines) + "\n")
    blob = {"command": argv, "reference": str(a.run[0]), "runs": results}
    (out / "run_diff.json").write_text(json.dumps(blob, indent=1, allow_nan=True) + "\n")


@cli_main
def main(argv=None) -> int:
    a = parse_args(argv)
    series = [read_steps(d) for d in a.run]  # every input read (and checked) before anything is written
    ref_hash = policy_hash(a.run[0])
    results = []
    for d, s in zip(a.run[1:], series[1:]):
        h = policy_hash(d)
        results.append({"run": str(d), "compare": compare(series[0], s),
                        "same_policy": None if ref_hash is None or h is None else h == ref_hash})
    write(a, results, a.out_dir)
    print((a.out_dir / "run_diff.md").read_text())
    return 0


if __name__ == "__main__":
    sys.exit(main())
