"""Evaluate one or more trained policies: K vmapped episodes, deterministic policy, a chosen test
perturbation (default: the human gait force of HELD-OUT people at the harness, as the paper's
Table II). Prints a markdown table and writes JSON + markdown.

    python -m mjx_guidedog.evaluate CKPT [CKPT ...] [--label NAME ...] [--episodes 100] [--steps 600]
        [--perturb gait|none|random|both] [--gait-split heldout|train|all] [--gait-gain-scale 1.0]
        [--push-scale 1.0] [--dr] [--seed 0] [--out DIR]

CKPT is anything `mjx_guidedog.policy.load` accepts (policy.msgpack, a run directory, an orbax
step directory). Per checkpoint: mean, std and 95% CI of the return, episode length, fall rate,
forward speed and every reward term; the return normalised by the largest possible return
(every term = 1 for every step); the walking rate (time limit reached at a mean speed within 20%
of the clip's). The env is the one the policy was trained with, except: no curriculum, `--steps`
long episodes, the chosen perturbation, domain randomisation only with `--dr`.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

import jax

from .errors import GuidedogInputError, cli_main
from .evaluation import eval_env_config, make_evaluator, summarize

PERTURBS = ("none", "gait", "random", "both")


def evaluate_policy(policy, episodes: int = 100, steps: int = 600, perturb: str = "gait",
                    gait_split: str = "heldout", gait_gain_scale: float = 1.0, push_scale: float = 1.0,
                    dr: bool = False, seed: int = 0, reference_yaw_rate: float = 0.0,
                    reference_rate: float = 1.0) -> dict:
    """Summary dict (see evaluation.summarize) of `episodes` episodes of `policy` (policy.Policy).
    reference_yaw_rate (rad/s): the reference turns at this rate (a turning policy's command).
    reference_rate: the reference's speed factor (x the clip's; episode.reference_rate, reached
    as the policy's episode.reference_stride_share says); the walking criterion's speed is the
    clip's x this."""
    from .env import GuideDogEnv
    from .motion import forward_speed

    cfg = eval_env_config(policy.env_config, steps, perturb, gait_split, dr)
    lo, hi = cfg.perturb.push_force_n
    cfg = dataclasses.replace(cfg, perturb=dataclasses.replace(
        cfg.perturb, gait_gain_scale=cfg.perturb.gait_gain_scale * gait_gain_scale,
        push_force_n=(lo * push_scale, hi * push_scale)),
        episode=dataclasses.replace(cfg.episode, reference_yaw_rate=(reference_yaw_rate, reference_yaw_rate)))
    if reference_rate != 1.0:  # else the config's own (a commanded policy keeps its range)
        cfg = dataclasses.replace(cfg, episode=dataclasses.replace(cfg.episode,
                                                                   reference_rate=(reference_rate, reference_rate)))
    env = GuideDogEnv(cfg, num_envs=episodes)
    run = make_evaluator(env, episodes, steps, lambda pol, obs, key: pol.act(obs))
    t0 = time.time()
    per = jax.device_get(run(policy, jax.random.PRNGKey(seed)))
    out = summarize(per, clip_speed=float(forward_speed(env.clip)) * reference_rate, max_step_reward=cfg.reward.max_step_reward,
                    steps=steps)
    out["wall_time_s"] = time.time() - t0
    out["settings"] = {"episodes": episodes, "steps": steps, "perturb": perturb, "gait_split": gait_split,
                       "gait_gain_scale": gait_gain_scale, "push_scale": push_scale, "dr": dr, "seed": seed,
                       "reference_yaw_rate": reference_yaw_rate, "reference_rate": reference_rate,
                       "device": jax.devices()[0].device_kind}
    return out


def _cell(s: dict, k: str, digits: int = 2) -> str:
    v = s[k]
    return f"{v['mean']:.{digits}f} +- {v['std']:.{digits}f} [+-{v['ci95']:.{digits}f}]"


def markdown_table(results: dict[str, dict]) -> str:
    lines = ["| policy | return (mean +- std [95% CI]) | normalised return | episode length | fall rate | "
             "forward speed (m/s) | walking rate | r_pose | r_ee | r_root_pose | r_root_vel |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    for name, s in results.items():
        lines.append(f"| {name} | {_cell(s, 'episode_return', 1)} | {s['normalized_return']['mean']:.3f} | "
                     f"{_cell(s, 'episode_length', 0)} | {s['fell']['mean']:.2f} | {_cell(s, 'forward_speed')} | "
                     f"{s['walking_rate']:.2f} | {s['reward/pose']['mean']:.3f} | {s['reward/end_effector']['mean']:.3f} | "
                     f"{s['reward/root_pose']['mean']:.3f} | {s['reward/root_vel']['mean']:.3f} |")
    return "\n".join(lines)


@cli_main
def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m mjx_guidedog.evaluate", description=__doc__.split("\n")[0])
    p.add_argument("checkpoints", nargs="+", type=Path)
    p.add_argument("--label", action="append", default=None, help="a name per checkpoint (default: path)")
    p.add_argument("--episodes", type=int, default=100)
    p.add_argument("--steps", type=int, default=600)
    p.add_argument("--perturb", choices=PERTURBS, default="gait")
    p.add_argument("--gait-split", choices=("heldout", "train", "all"), default="heldout")
    p.add_argument("--gait-gain-scale", type=float, default=1.0)
    p.add_argument("--push-scale", type=float, default=1.0)
    p.add_argument("--dr", action="store_true", help="domain randomisation on (off by default)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", type=Path, default=None, help="directory for eval.json and eval.md")
    a = p.parse_args(argv)
    if a.episodes < 1 or a.steps < 1:
        raise GuidedogInputError("--episodes/--steps", "must be >= 1")
    if a.gait_gain_scale < 0 or a.push_scale < 0:
        raise GuidedogInputError("--gait-gain-scale/--push-scale", "must be >= 0")
    if a.label is not None and len(a.label) != len(a.checkpoints):
        raise GuidedogInputError("--label", f"{len(a.label)} labels for {len(a.checkpoints)} checkpoints")
    from . import policy as policy_lib

    policies = [policy_lib.load(c) for c in a.checkpoints]  # validate every file before any work
    names = a.label or [str(c) for c in a.checkpoints]
    results = {}
    for name, pol in zip(names, policies):
        results[name] = evaluate_policy(pol, a.episodes, a.steps, a.perturb, a.gait_split, a.gait_gain_scale,
                                        a.push_scale, a.dr, a.seed)
        print(f"{name}: return {results[name]['episode_return']['mean']:.2f}", file=sys.stderr)
    table = markdown_table(results)
    cmd = "python -m mjx_guidedog.evaluate " + " ".join(argv if argv is not None else sys.argv[1:])
    header = (f"Command: `{cmd}`\n\n{a.episodes} episodes x {a.steps} steps, perturbation {a.perturb} "
              f"(gait people: {a.gait_split}, gain x{a.gait_gain_scale}, push x{a.push_scale}), DR "
              f"{'on' if a.dr else 'off'}, seed {a.seed}, device {jax.devices()[0].device_kind}.\n")
    print(header + "\n" + table)
    if a.out:
        a.out.mkdir(parents=True, exist_ok=True)
        for name, text in (("eval.json", json.dumps(results, indent=2)), ("eval.md", header + "\n" + table + "\n")):
            tmp = a.out / (name + ".tmp")
            tmp.write_text(text)
            tmp.replace(a.out / name)
    return 0


if __name__ == "__main__":
    sys.exit(main())
