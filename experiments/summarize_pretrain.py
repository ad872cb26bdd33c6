"""Summarise a pretrain run directory (or a folder of its copied files) as markdown + curves PNG.

    python experiments/summarize_pretrain.py RUN_DIR --title "..." --command "..." --machine "..."
reads metrics.jsonl (or metrics_*.jsonl), final_eval.json, random_policy_eval.json and writes
RUN_DIR/summary.md and RUN_DIR/learning_curve.png. Every input is checked before anything is
written: a missing or unreadable file is one line on stderr and exit code 2.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from paper_tables import write_atomic  # noqa: E402

from mjx_guidedog.errors import GuidedogInputError, cli_main  # noqa: E402
from mjx_guidedog.metrics import plot_curves, read_jsonl  # noqa: E402

KEYS = ("eval_return", "train_episode_return", "train_episode_length", "reward", "fall_rate",
        "forward_speed", "q_mean")


def fmt(d, k):
    v = d.get(k)
    if isinstance(v, dict):
        ci = f" (95% CI +-{v['ci95']:.3f})" if 'ci95' in v else ''
        return f"{v['mean']:.3f} +- {v['std']:.3f}{ci}"
    return "n/a" if v is None else f"{v:.3f}"


def need_file(path: Path) -> Path:
    if not path.is_file():
        raise GuidedogInputError(path, "not found (a pretrain run directory, or the files of its results.tgz)")
    return path


def read_eval(path: Path) -> dict:
    """An evaluation summary (final_eval.json, random_policy_eval.json) of the run."""
    try:
        d = json.loads(need_file(path).read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise GuidedogInputError(path, f"not valid JSON ({type(e).__name__})") from None
    if not isinstance(d, dict) or not isinstance(d.get("episode_return"), dict) or "episodes" not in d:
        raise GuidedogInputError(path, "not an evaluation summary (no episode_return / episodes)")
    return d


@cli_main
def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("run_dir", type=Path)
    p.add_argument("--metrics", default="metrics.jsonl")
    p.add_argument("--title", default="pretrain")
    p.add_argument("--command", default="")
    p.add_argument("--machine", default="")
    a = p.parse_args(argv)
    d = a.run_dir
    rows = [r for r in read_jsonl(need_file(d / a.metrics)) if "train_episode_return" in r]
    if not rows:
        raise GuidedogInputError(d / a.metrics, "no training rows (train_episode_return) in it")
    final, rnd = read_eval(d / "final_eval.json"), read_eval(d / "random_policy_eval.json")
    last = rows[-1]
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
    plot_curves(d / a.metrics, d / "learning_curve.png", KEYS, title=a.title)
    write_atomic(d / "summary.md", "\n".join(lines))
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
