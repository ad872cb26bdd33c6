"""Can a pre-trained policy walk at another speed when its reference motion is played faster or slower?

    python experiments/reference_speed.py [--policy PATH] [--rates 0.6 0.8 1.0 1.2]
        [--yaw-rates -0.4 0 0.4] [--stride-share S] [--anchors-per-cycle N] [--hold-heading RAD] [--hold-progress M]
        [--episodes 100] [--steps 300] [--seed 0] [--out-dir DIR] [--tiny]

Following the person (issue: fine-tuning) means walking slower when pulled back and faster when
pushed: 0.4 m/s slower and 0.3 m/s faster than the clip's 0.9 m/s in the reactive feedback model.
The cheapest way to get a different speed from an imitation policy would be to play its reference
at another rate: the observation holds the reference frames 1, 2, 10 and 30 control steps ahead,
so a slower clip tells the policy to go slower. This script plays the pre-training clip at each
`--rates` value (FrameDuration / rate: the same poses, rate x the stepping frequency and forward
speed), runs the policy on it (no perturbation, DR off, deterministic, 100 episodes) and reports
how long it stays up and how fast it goes. If it walks at the new speeds, a follow controller
can command speed through the reference; if it falls, the policy knows one speed only and any
following has to come from a policy that changes its gait (the residual stage). Likewise for
turning (the person's twist): `--yaw-rates` turns the reference at each rate (rad/s,
episode.reference_yaw_rate, clip at rate 1) and measures the robot's own yaw rate; a policy
pre-trained on a straight reference is not expected to follow, one pre-trained with a range of
yaw rates should. `--stride-share S` reaches each rate k's speed another way
(episode.reference_stride_share): the clip plays at k^(1 - S) and its stride (joint swing about
the clip's mean pose, root progress) is k^S x the clip's; S = 1 keeps the clip's stepping
frequency at every speed; default: the policy's own (0 for every base so far). It runs in the env
(what training over strides uses); with 0 a clip file is played at the rate, as for every table
here before the option. `--anchors-per-cycle N` re-anchors the reference N times per stride
(episode.anchors_per_cycle; default: the policy's own). `--hold-heading RAD` carries up to RAD of
the reference-minus-robot heading error across each re-anchoring (episode.hold_heading_max_rad;
default: the policy's own): with 0 every re-anchoring resets the turning reference's heading to
the robot's, so the more re-anchorings per cycle, the less the reference ever gets ahead.
`--hold-progress M` does the same for the reference's lead along its heading
(episode.hold_progress_max_m, m; default: the policy's own).

Outputs in OUT_DIR: reference_speed.md (command, machine, device, wall time, table),
reference_speed.png (forward speed and falls vs the reference speed; yaw rate and falls vs the
reference's), reference_speed.json. --tiny (CI, CPU): rates 0.8 1.0, yaw rate 0.4, 2 episodes x 20 steps.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import paper_tables as pt  # noqa: E402

WALKING = pt.WALKING
FULL = {"rates": [0.5, 0.6, 0.7, 0.8, 0.9, 1.0, 1.1, 1.2], "yaw_rates": [], "episodes": 100, "steps": 300,
        "out_dir": pt.HERE / "results" / "reference_speed"}
TINY = {"rates": [0.8, 1.0], "yaw_rates": [0.4], "episodes": 2, "steps": 20,
        "out_dir": Path("runs") / "reference_speed_tiny"}


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__)
    p.add_argument("--tiny", action="store_true", help="CPU-sized CI version")
    p.add_argument("--policy", type=Path, default=WALKING, help="policy.msgpack (default: the walking H100 policy)")
    p.add_argument("--rates", type=float, nargs="+", default=None, help="reference playback rates (1 = the clip)")
    p.add_argument("--yaw-rates", type=float, nargs="*", default=None,
                   help="reference yaw rates (rad/s, > 0 = left) to sweep at clip rate 1; none by default")
    pt.add_anchoring_args(p)
    p.add_argument("--episodes", type=int, default=None)
    p.add_argument("--steps", type=int, default=None, help="control steps per episode")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out-dir", type=Path, default=None)
    a = p.parse_args(argv)
    pt.fill_unset(a, TINY if a.tiny else FULL)
    if a.episodes < 1 or a.steps < 1:
        p.error("--episodes and --steps must be >= 1")
    pt.check_anchoring_args(p, a)
    if not a.rates or min(a.rates) <= 0:
        p.error("--rates must be one or more values > 0")
    if not a.policy.is_file():
        p.error(f"--policy: {a.policy} does not exist")
    return a


def plot(rows: list[dict], yaw_rows: list[dict], png: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from mjx_guidedog.metrics import save_figure

    panels = [("reference_speed", "forward_speed", rows, "forward speed (m/s)", "speed")]
    if yaw_rows:
        panels.append(("yaw_rate_ref", "yaw_rate", yaw_rows, "yaw rate (rad/s)", "turning"))
    fig, axes = plt.subplots(len(panels), 2, figsize=(10, 4 * len(panels)), squeeze=False)
    for (ref_key, key, rs, label, title), (ax1, ax2) in zip(panels, axes):
        ref = [r[ref_key] for r in rs]
        ax1.plot(ref, [r[key] for r in rs], "o-", label="robot (mean over the episode)")
        ax1.plot(ref, ref, "k:", lw=1, label="the reference")
        ax1.set(xlabel=f"reference {label}", ylabel=label, title=title)
        ax2.plot(ref, [r["fell"] for r in rs], "o-")
        ax2.set(xlabel=f"reference {label}", ylabel="episodes that fell", ylim=(-0.02, 1.02), title="falls")
        for ax in (ax1, ax2):
            ax.grid(alpha=0.3)
        ax1.legend(fontsize=8)
    fig.tight_layout()
    save_figure(fig, png)


def main(argv=None) -> int:
    t0 = time.time()
    a = parse_args(argv)
    from mjx_guidedog import policy as policy_lib
    from mjx_guidedog.evaluate import evaluate_policy
    from mjx_guidedog.motion import default_clip_path, forward_speed, load_clip
    from mjx_guidedog.progress import Progress

    machine, device = pt.machine_description(), pt.jax_description()
    pol = policy_lib.load(a.policy)
    # another anchoring, heading hold or stride share than the one the policy was trained with
    given = {k: getattr(a, k) for k in pt.ANCHORING_FLAGS if getattr(a, k) is not None}
    pol = pol.replace(env_config=dataclasses.replace(pol.env_config, episode=dataclasses.replace(
        pol.env_config.episode, **given)))
    pt.own_episode_settings(a, pol, pt.ANCHORING_FLAGS)
    shown = pt.repo_path(a.policy)
    src_path = Path(pol.env_config.motion_file or default_clip_path())
    src = json.loads(src_path.read_text())
    rows = []
    bar = Progress(len(a.rates) + len(a.yaw_rates), unit="settings", desc="reference speed / turn")
    clip_speed = float(forward_speed(load_clip(src_path)))  # m/s, the clip as recorded
    with tempfile.TemporaryDirectory() as tmp:
        for rate in a.rates:
            if a.reference_stride_share > 0:  # the env's speed split
                ref_speed = clip_speed * rate
                s = evaluate_policy(pol, episodes=a.episodes, steps=a.steps, perturb="none", dr=False,
                                    seed=a.seed, reference_rate=rate)
            else:  # the clip file at the rate, as before the stride option
                clip_file = Path(tmp) / f"clip_x{rate:g}.txt"
                clip_file.write_text(json.dumps(dict(src, FrameDuration=src["FrameDuration"] / rate)))
                ref_speed = float(forward_speed(load_clip(clip_file)))
                played = pol.replace(env_config=dataclasses.replace(pol.env_config, motion_file=str(clip_file)))
                s = evaluate_policy(played, episodes=a.episodes, steps=a.steps, perturb="none", dr=False, seed=a.seed)
            rows.append({"rate": rate, "reference_speed": ref_speed, "forward_speed": s["forward_speed"]["mean"],
                         "fell": s["fell"]["mean"], "episode_length": s["episode_length"]["mean"],
                         "walking_rate": s["walking_rate"], "summary": s})
            bar.update(1, rate=rate)
    yaw_rows = []
    for w in a.yaw_rates:
        s = evaluate_policy(pol, episodes=a.episodes, steps=a.steps, perturb="none", dr=False, seed=a.seed,
                            reference_yaw_rate=w)
        yaw_rows.append({"yaw_rate_ref": w, "yaw_rate": s["yaw_rate"]["mean"], "yaw_rate_std": s["yaw_rate"]["std"],
                         "fell": s["fell"]["mean"], "episode_length": s["episode_length"]["mean"], "summary": s})
        bar.update(1, yaw_rate=w)
    bar.close()
    wall = time.time() - t0
    a.out_dir.mkdir(parents=True, exist_ok=True)
    plot(rows, yaw_rows, a.out_dir / "reference_speed.png")
    share = a.reference_stride_share
    how = ("played at each rate (FrameDuration / rate)" if share == 0 else
           f"at each speed factor k: played at k^{1 - share:g} with its stride scaled by k^{share:g} "
           "(episode.reference_stride_share)")
    lines = ["# A pre-trained policy on its reference clip played at other rates", "",
             *pt.run_header(machine, device, wall),
             f"Policy `{shown}`; clip `{src_path.name}` {how}; "
             f"{a.episodes} episodes x {a.steps} control steps per rate, no perturbation, DR off, deterministic "
             f"policy, seed {a.seed}, {a.anchors_per_cycle} re-anchoring(s) per cycle keeping up to {a.hold_heading_max_rad:g} rad of heading error and {a.hold_progress_max_m:g} m of lead along it (experiments/reference_speed.py). Walking: reached the step limit at a mean "
             "forward speed within 20% of the reference's.", "",
             "| rate | reference speed (m/s) | robot forward speed (m/s) | fell | episode length (steps) | walking |",
             "|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['rate']:g} | {r['reference_speed']:.2f} | {r['forward_speed']:.2f} | {r['fell']:.2f} | "
                     f"{r['episode_length']:.0f} | {r['walking_rate']:.2f} |")
    if yaw_rows:
        lines += ["", f"Turning: the clip at rate 1 with its heading turned at each yaw rate (episode.reference_yaw_rate, "
                  f"re-anchored to the robot {a.anchors_per_cycle} time(s) per cycle); the robot's yaw rate is its mean over the steps it was up.", "",
                  "| reference yaw rate (rad/s) | robot yaw rate (rad/s, mean +- std over episodes) | fell | episode length (steps) |",
                  "|---|---|---|---|"]
        for r in yaw_rows:
            lines.append(f"| {r['yaw_rate_ref']:+.2f} | {r['yaw_rate']:+.3f} +- {r['yaw_rate_std']:.3f} | {r['fell']:.2f} | "
                         f"{r['episode_length']:.0f} |")
    lines += ["", "![reference speed](reference_speed.png)", ""]
    (a.out_dir / "reference_speed.md").write_text("\n".join(lines))
    (a.out_dir / "reference_speed.json").write_text(json.dumps(
        {"command": pt.command_line(), "machine": machine, "device": device, "wall_s": wall, "policy": shown,
         "episodes": a.episodes, "steps": a.steps, "seed": a.seed, "anchors_per_cycle": a.anchors_per_cycle,
         "hold_heading_max_rad": a.hold_heading_max_rad, "hold_progress_max_m": a.hold_progress_max_m,
         "stride_share": a.reference_stride_share, "rows": rows,
         "yaw_rows": yaw_rows}, indent=2))
    print(f"wrote {a.out_dir / 'reference_speed.md'} ({wall:.0f} s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
