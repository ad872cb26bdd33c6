"""Summarise a pretrain run directory (or a folder of its copied files) as markdown + curves PNG.

    python experiments/summarize_pretrain.py RUN_DIR --title "..." --command "..." --machine "..."
reads metrics.jsonl (or metrics_*.jsonl), final_eval.json, random_policy_eval.json and writes
RUN_DIR/summary.md and RUN_DIR/learning_curve.png.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from mjx_guidedog.metrics import plot_curves, read_jsonl

KEYS = ("eval_return", "train_episode_return", "train_episode_length", "reward", "fall_rate",
        "forward_speed", "q_mean")


def fmt(d, k):
    v = d.get(k)
    if isinstance(v, dict):
        ci = f" (95% CI +-{v['ci95']:.3f})" if 'ci95' in v else ''
        return f"{v['mean']:.3f} +- {v['std']:.3f}{ci}"
    return "n/a" if v is None else f"{v:.3f}"


def main():
    p = argparse.ArgumentParser()
    p.add_argument("run_dir", type=Path)
    p.add_argument("--metrics", default="metrics.jsonl")
    p.add_argument("--title", default="pretrain")
    p.add_argument("--command", default="")
    p.add_argument("--machine", default="")
    a = p.parse_args()
    d = a.run_dir
    rows = read_jsonl(d / a.metrics)
    final = json.loads((d / "final_eval.json").read_text())
    rnd = json.loads((d / "random_policy_eval.json").read_text())
    plot_curves(d / a.metrics, d / "learning_curve.png", KEYS, title=a.title)
    last = [r for r in rows if "train_episode_return" in r][-1]
    lines = [f"# {a.title}", "", f"Command: `{a.command}`", "", f"Machine: {a.machine}", "",
             f"Budget used: {final.get('env_steps', last.get('env_steps'))} env steps, {final.get('updates')} critic updates, "
             f"{final.get('wall_time_s', last.get('wall_time_s')):.0f} s wall time (compile included).", "",
             f"Evaluation: {final['episodes']} episodes x 600 control steps (19.8 s), deterministic policy, "
             "training perturbation and domain randomisation on.", "",
             "| quantity | trained policy | uniform random actions |", "|---|---|---|"]
    for k in ("episode_return", "normalized_return", "episode_length", "fell", "forward_speed", "walking_rate",
              "reward/pose", "reward/joint_vel", "reward/end_effector", "reward/root_pose", "reward/root_vel"):
        lines.append(f"| {k} | {fmt(final, k)} | {fmt(rnd, k)} |")
    lines += ["", "walking_rate: fraction of episodes that reach the 600-step limit with mean forward speed within "
              "20% of the clip's 0.90 m/s.", "",
              f"Last training log: mean reward/step {last.get('reward', float('nan')):.3f}, completed-episode return "
              f"{last.get('train_episode_return', float('nan')):.2f}, length {last.get('train_episode_length', float('nan')):.1f}, "
              f"{last.get('env_steps_per_s', float('nan')):.0f} env steps/s, sample reuse {last.get('sample_reuse', float('nan')):.1f}.",
              "", "![curves](learning_curve.png)", ""]
    (d / "summary.md").write_text("\n".join(lines))
    print("\n".join(lines))


if __name__ == "__main__":
    main()
