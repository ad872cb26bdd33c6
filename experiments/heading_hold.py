"""Does a policy stand a reference that keeps its heading error? Falls and yaw rate vs the carried bound.

    python experiments/heading_hold.py --policy LABEL=PATH [--policy ...] [--bounds 0 0.05 0.1 0.2 3.1416]
        [--perturb none|gait|random|both] [--dr] [--episodes 64] [--steps 300] [--seed 0] [--out-dir DIR] [--tiny]

At each clip-cycle wrap (0.63 s) the env re-anchors the reference to the robot: x, y and, with
episode.hold_heading_max_rad = 0 (the default, and how every committed policy was trained), the
heading too. A policy that turns a little in every cycle is then never told about it: the
walking random-push H100 policy drifts right at -0.105 rad/s with no force. With a bound b > 0 the
wrap keeps up to b rad of the reference-minus-robot heading error, so a steady drift shows in the
observation's future frames and costs root-pose reward. This script evaluates each policy (the
deterministic actor, the clip at rate 1, straight) with the bound set to each `--bounds` value and
reports: the fraction of episodes that end before `--steps`, the mean episode length, the mean
yaw rate (rad/s about the world z, < 0 = turning right) and the mean per-step return. Why: training
with a bound starts from the policy's behaviour under it; this says how far from its training the
bound puts it.

Each bound is a different env (the bound is static), so each compiles once per policy shape; every
policy and bound sees the same episodes (same key).

Outputs in OUT_DIR: heading_hold.md (command, machine, device, wall time, table), heading_hold.png
(ended early and yaw rate vs bound), heading_hold.json (every point's summary).
--tiny (CI, CPU): the committed walking H100 policy (unless --policy is given), bounds 0 and pi,
4 episodes x 40 steps.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import paper_tables as pt  # noqa: E402

from mjx_guidedog.errors import cli_main  # noqa: E402

FULL = {"bounds": [0.0, 0.05, 0.1, 0.2, math.pi], "episodes": 64, "steps": 300,
        "out_dir": pt.HERE / "results" / "hold_heading"}
WALKING = pt.WALKING
TINY = {"bounds": [0.0, math.pi], "episodes": 4, "steps": 40, "out_dir": pt.HERE / "results" / "hold_heading_tiny"}


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__)
    p.add_argument("--tiny", action="store_true", help="CPU-sized CI version")
    p.add_argument("--policy", dest="policies", action="append", default=[], metavar="LABEL=PATH")
    p.add_argument("--bounds", type=float, nargs="+", default=None,
                   help="episode.hold_heading_max_rad values (rad, in [0, pi])")
    p.add_argument("--perturb", choices=("none", "gait", "random", "both"), default="none")
    p.add_argument("--dr", action="store_true", help="domain randomisation on (off by default)")
    p.add_argument("--episodes", type=int, default=None)
    p.add_argument("--steps", type=int, default=None, help="control steps per episode (30 = 1 s)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out-dir", type=Path, default=None)
    a = p.parse_args(argv)
    pt.fill_unset(a, TINY if a.tiny else FULL)
    if a.episodes < 2 or a.steps < 1:
        p.error("--episodes must be >= 2 and --steps >= 1")
    if not all(0.0 <= b <= math.pi for b in a.bounds):
        p.error("--bounds must be in [0, pi] rad (pi keeps the whole heading error)")
    a.bounds = sorted(set(a.bounds))
    a.policy_paths = pt.parse_policy_args(a.policies, p, default={"walking_h100": WALKING} if a.tiny else None,
                                          required=True)
    return a


def plot(results: dict, bounds, png: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from mjx_guidedog.metrics import save_figure

    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(10, 4))
    x = range(len(bounds))  # evenly spaced: the bounds span 0 to pi, most of them below 0.2
    for label, by_b in results.items():
        pts = [by_b[repr(b)] for b in bounds]
        ax1.plot(x, [s["ended_early"] for s in pts], "o-", label=label)
        ax2.errorbar(x, [s["yaw_rate"]["mean"] for s in pts], yerr=[s["yaw_rate"]["ci95"] for s in pts],
                     fmt="o-", capsize=3, label=label)
    ax2.axhline(0.0, color="k", lw=0.8, ls=":")
    ax1.set(xlabel="heading error kept at the wrap, bound (rad)", ylabel="episodes ending early",
            ylim=(-0.02, 1.02), title="falls")
    ax2.set(xlabel="heading error kept at the wrap, bound (rad)", ylabel="mean yaw rate (rad/s, < 0 = right)",
            title="heading drift (95% CI)")
    for ax in (ax1, ax2):
        ax.set_xticks(list(x), [f"{b:.3g}" for b in bounds])
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.tight_layout()
    save_figure(fig, png)


@cli_main
def main(argv=None) -> int:
    t0 = time.time()
    a = parse_args(argv)
    import jax

    from mjx_guidedog import evaluation, policy as policy_lib
    from mjx_guidedog.env import GuideDogEnv
    from mjx_guidedog.progress import Progress

    machine, device = pt.machine_description(), pt.jax_description()
    results = {}
    pols = {label: policy_lib.load(path) for label, path in a.policy_paths.items()}  # bad files fail first
    bar = Progress(len(pols) * len(a.bounds), unit="points", desc="heading hold")
    for label, pol in pols.items():
        base = evaluation.eval_env_config(pol.env_config, a.steps, a.perturb, gait_split="heldout", dr=a.dr)
        act = jax.vmap(pol.act)
        results[label] = {}
        for b in a.bounds:
            cfg = dataclasses.replace(base, episode=dataclasses.replace(base.episode, hold_heading_max_rad=b))
            env = GuideDogEnv(cfg, num_envs=a.episodes)
            run = evaluation.make_evaluator(env, a.episodes, a.steps, lambda _, obs, key: act(obs))
            per = jax.device_get(run(None, jax.random.PRNGKey(a.seed)))
            s = evaluation.summarize(per)
            s["ended_early"] = s["fell"]["mean"]  # not at the time limit (evaluation.make_evaluator)
            s["return_per_step"] = float((per["episode_return"] / per["episode_length"].clip(1)).mean())
            results[label][repr(b)] = s
            bar.update(1, label=label, bound=f"{b:.3g}")
    bar.close()
    wall = time.time() - t0
    a.out_dir.mkdir(parents=True, exist_ok=True)
    plot(results, a.bounds, a.out_dir / "heading_hold.png")
    lines = ["# Policies under a reference that keeps its heading error", "",
             *pt.run_header(machine, device, wall),
             f"{a.episodes} episodes per point of up to {a.steps} control steps ({a.steps * 0.033:.1f} s), "
             f"perturbation {a.perturb}, DR {'on' if a.dr else 'off'}, the clip at rate 1 and straight, deterministic "
             f"policy, the same episodes (seed {a.seed}) for every policy and bound. Bound: "
             "episode.hold_heading_max_rad, the heading error the reference keeps at each cycle wrap "
             "(0 = re-anchored to the robot, as in training; pi = all of it). "
             "Yaw rate: mean over each episode's steps alive, then over episodes (rad/s, < 0 = right; ± 95% CI).", "",
             "| policy | bound (rad) | ended early | mean length (steps) | yaw rate (rad/s) | return per step |",
             "|---|---|---|---|---|---|"]
    for label, by_b in results.items():
        for b in a.bounds:
            s = by_b[repr(b)]
            lines.append(f"| {label} | {b:.3g} | {s['ended_early']:.2f} | {s['episode_length']['mean']:.0f} | "
                         f"{s['yaw_rate']['mean']:+.3f} ± {s['yaw_rate']['ci95']:.3f} | {s['return_per_step']:.3f} |")
    lines += ["", "![heading hold](heading_hold.png)", ""]
    pt.write_atomic(a.out_dir / "heading_hold.md", "\n".join(lines))
    pt.write_atomic(a.out_dir / "heading_hold.json", json.dumps(
        {"command": pt.command_line(), "machine": machine, "device": device, "wall_s": wall, "episodes": a.episodes,
         "steps": a.steps, "seed": a.seed, "perturb": a.perturb, "dr": a.dr, "bounds": a.bounds,
         "policies": {k: str(v) for k, v in a.policy_paths.items()}, "results": results}, indent=2))
    print(f"wrote {a.out_dir / 'heading_hold.md'} ({wall:.0f} s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
