"""Summarise a finetune / residual run's follow_eval.json as markdown (every number read from it).

    python experiments/summarize_follow.py RUN_DIR --command "..." --machine "..." [--out FILE]

Writes RUN_DIR/follow_summary.md (or --out): per controller (the pre-trained policy alone and the
fine-tuned / residual one) the force the person feels during feedback (N), the motion along the
command, the fraction of episodes that moved the commanded way, falls under feedback, and the
return and fall rate under random pushes.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

ROWS = (("follow", "force", "mean force magnitude at the handle during feedback (N, lower = follows)"),
        ("follow", "along_command", "motion along the command (m/s or rad, > 0 = the commanded way)"),
        ("follow", "followed_rate", "episodes that moved the commanded way"),
        ("follow", "fell_rate", "falls in the feedback episodes"),
        ("random_push", "episode_return", "return under random pushes (600 steps)"),
        ("random_push", "fell_rate", "falls under random pushes"))
# rows shown only where a controller recorded them (the residual's deterministic correction, in
# follow_eval.json files written since it was measured; "-" for the base policy, which has none)
OPTIONAL_ROWS = (("follow", "correction_feedback", "mean correction abs(a - a_base) during feedback (deterministic, action units)"),
                 ("follow", "correction_free", "mean correction abs(a - a_base) outside the feedback (deterministic)"),
                 ("random_push", "correction", "mean correction abs(a - a_base) under random pushes (deterministic)"),
                 ("follow", "intent_decoded", "feedback steps where the residual's intent decoder names the intent"),
                 ("follow", "net_followed_rate", "episodes that moved the commanded way net of their force-free twin"))
INTENTS = ("pull_back", "push_forward", "twist_left", "twist_right")


def _cell(v) -> str:
    if v is None or (isinstance(v, dict) and v.get("mean") is None):
        return "n/a (no episode reached the feedback)"
    if isinstance(v, dict):
        return f"{v['mean']:.3f} +- {v.get('std', 0.0):.3f}"
    return f"{v:.3f}"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("run_dir", type=Path)
    p.add_argument("--command", required=True)
    p.add_argument("--machine", required=True)
    p.add_argument("--out", type=Path, default=None)
    a = p.parse_args(argv)
    path = a.run_dir / "follow_eval.json"
    if not path.is_file():
        p.error(f"{path}: not found (the run has not finished its follow evaluation)")
    res = json.loads(path.read_text())
    cfg = json.loads((a.run_dir / "config.json").read_text()) if (a.run_dir / "config.json").is_file() else {}
    final = json.loads((a.run_dir / "final_eval.json").read_text()) if (a.run_dir / "final_eval.json").is_file() else {}
    names = [k for k in res if k != "device"]
    lines = [f"# Follow evaluation: {a.run_dir.name}", "", f"Command: `{a.command}`", "",
             f"Machine: {a.machine} (JAX device: {res.get('device', '?')})", ""]
    if final:
        lines += [f"Training: {final.get('env_steps', '?')} env steps, {final.get('updates', '?')} critic updates, "
                  f"{final.get('wall_time_s', float('nan')):.0f} s wall time (compile included).", ""]
    if cfg:
        lines += [f"Base policy: `{cfg.get('init', '?')}`; classifier: `{cfg.get('classifier', '') or 'none'}`.", ""]
    eps = res[names[0]]["follow"].get("episodes", "?")
    reached = ", ".join(f"{n}: {res[n]['follow'].get('episodes_with_feedback', '?')}" for n in names)
    lines += [f"{eps} feedback episodes (1 s walking, then 4 s of one reactive feedback intent, DR off) and "
              f"{res[names[0]]['random_push'].get('episodes', '?')} random-push episodes per controller "
              f"(mjx_guidedog/follow_eval.py). Episodes still up when the feedback began: {reached}.", ""]
    lines += tables(res, names)
    out = a.out or a.run_dir / "follow_summary.md"
    out.write_text("\n".join(lines) + "\n")
    print(f"wrote {out}")
    return 0


def tables(res: dict, names) -> list[str]:
    """Markdown lines: the summary table and the per-intent table, one column per controller."""
    lines = ["| quantity | " + " | ".join(names) + " |", "|---|" + "---|" * len(names)]
    for group, key, label in ROWS:
        lines.append(f"| {label} | " + " | ".join(_cell(res[n][group][key]) for n in names) + " |")
    for group, key, label in OPTIONAL_ROWS:
        if any(key in res[n][group] for n in names):
            lines.append(f"| {label} | " + " | ".join(_cell(res[n][group][key]) if key in res[n][group] else "-"
                                                     for n in names) + " |")
    lines += ["", "Per intent (episodes; force N; motion along the command, net of the force-free twin in "
              "brackets where run; falls by cause, fall_cause in "
              "mjx_guidedog/follow_eval.py):", "",
              "| intent | " + " | ".join(names) + " |", "|---|" + "---|" * len(names)]
    for it in INTENTS:
        cells = []
        for n in names:
            f = res[n]["follow"]
            n_ep, force, along = f.get(it + "_episodes", 0), f.get(it + "_force"), f.get(it + "_along")
            falls = f.get(it + "_falls")  # absent in follow_eval.json files written before it was recorded
            why = "" if falls is None else "; falls " + (", ".join(f"{c} {k}" for c, k in falls.items() if k) or "0")
            dec = f.get(it + "_decoded")  # a residual with an intent decoder
            why += "" if dec is None else f"; decoded {dec:.0%}"
            net = f.get(it + "_net_along")  # written since the force-free twin was run
            won = f.get(it + "_net_followed")  # the commanded way net, per intent; written since 2026-12-24
            net = "" if net is None else f" (net {net:+.3f}" + ("" if won is None else f", {won:.0%} the commanded way") + ")"
            cells.append(f"{n_ep} ep" if force is None else f"{n_ep} ep; {force:.2f} N; {along:+.3f}{net}{why}")
        lines.append(f"| {it} | " + " | ".join(cells) + " |")
    return lines


if __name__ == "__main__":
    raise SystemExit(main())
