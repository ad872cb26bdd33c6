"""How much feedback force does a pre-trained policy stand? Falls and handle force vs the force cap.

    python experiments/feedback_tolerance.py --policy LABEL=PATH [--policy ...] [--caps 5 10 15 20 30]
        [--episodes 100] [--steps 165] [--seed 0] [--out-dir DIR] [--tiny]

The residual stage trains under the reactive feedback model (mjx_guidedog/env/perturbations.py): from
the onset the person's hand moves at the robot's velocity plus the intent's change (slow down 0.4
m/s, speed up 0.3 m/s, step sideways 0.3 m/s) and pulls the handle through a spring-damper whose force
is capped at perturb.feedback_force_n[1] N (30 N in the residual preset; the A1 weighs about 122 N).
A robot that does not follow feels the force grow to the cap. This script runs the follow evaluation
of mjx_guidedog/follow_eval.py (1 s walking, then 4 s of one intent, DR off, deterministic policy)
with the cap set to each `--caps` value and reports, per policy and cap: the fraction of episodes
that end early (and why: the env's fail/* flags), the mean handle force during the feedback and the
fraction that moved the commanded way. Why: a residual policy can only learn to follow in a regime
where the base policy it corrects stays up long enough to be corrected; this says where that is.

The cap is a traced argument (a shallow copy of the env whose perturber's config holds it), so each
policy architecture compiles once for all caps; every cap sees the same episodes (same key).

Outputs in OUT_DIR: feedback_tolerance.md (command, machine, device, wall time, table),
feedback_tolerance.png (falls and force vs cap), feedback_tolerance.json (every point's summary).
--tiny (CI, CPU): the committed walking H100 policy (unless --policy is given), caps 5 30, 4 episodes
x 60 steps.
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import paper_tables as pt  # noqa: E402

FULL = {"caps": [5.0, 10.0, 15.0, 20.0, 30.0], "episodes": 100, "steps": 165,
        "out_dir": pt.HERE / "results" / "feedback_tolerance"}
# the committed walking H100 policy: it reaches the feedback, so the tiny numbers mean something
WALKING = pt.HERE / "results" / "pretrain_gpu_h100_random_rsi" / "policy.msgpack"
TINY = {"caps": [5.0, 30.0], "episodes": 4, "steps": 60, "out_dir": pt.HERE / "results" / "feedback_tolerance_tiny"}


def make_point_fn(episodes: int, steps: int):
    """jitted (policy, key, cap) -> per-episode follow arrays, one compile per network shape."""
    import jax

    from mjx_guidedog import follow_eval
    from mjx_guidedog.controllers import PolicyController
    from mjx_guidedog.env import GuideDogEnv
    from mjx_guidedog.stages.residual import residual_env

    env = GuideDogEnv(follow_eval.follow_env_config(residual_env(dr=False), steps), num_envs=episodes)

    def run(policy, key, cap):
        # the perturber reads feedback_force_n[1] as the reactive force cap (N); nothing shared is mutated
        pert = copy.copy(env.perturber)
        lo = min(env.perturber.cfg.feedback_force_n[0], 1.0)
        pert.cfg = dataclasses.replace(env.perturber.cfg, feedback_force_n=(lo, cap))
        capped = copy.copy(env)
        capped.perturber = pert
        return follow_eval.make_follow_eval(capped, PolicyController(capped, policy), episodes, steps)(key)

    return jax.jit(run)


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__)
    p.add_argument("--tiny", action="store_true", help="CPU-sized CI version")
    p.add_argument("--policy", dest="policies", action="append", default=[], metavar="LABEL=PATH")
    p.add_argument("--caps", type=float, nargs="+", default=None, help="force caps (N)")
    p.add_argument("--episodes", type=int, default=None)
    p.add_argument("--steps", type=int, default=None, help="control steps per episode (165 = 1 s + 4 s feedback)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out-dir", type=Path, default=None)
    a = p.parse_args(argv)
    base = TINY if a.tiny else FULL
    for k in ("caps", "episodes", "steps", "out_dir"):
        if getattr(a, k) is None:
            setattr(a, k, base[k])
    if a.episodes < 1 or a.steps < 40:
        p.error("--episodes must be >= 1 and --steps >= 40 (the feedback begins after 1 s = 30 steps)")
    if min(a.caps) <= 0:
        p.error("--caps must be > 0 N")
    pols = {}
    for item in a.policies:
        label, sep, path = item.partition("=")
        if not sep or not label:
            p.error(f"--policy {item!r}: expected LABEL=PATH")
        if not Path(path).is_file():
            p.error(f"--policy {item!r}: {path} does not exist")
        if label in pols:
            p.error(f"--policy {item!r}: label {label} given twice")
        pols[label] = Path(path)
    if not pols and a.tiny:
        pols = {"walking_h100": WALKING}
    if not pols:
        p.error("give at least one --policy LABEL=PATH")
    a.policy_paths = pols
    return a


def _num(x, fmt: str) -> str:
    """A summary number, or n/a where no episode reached the feedback (follow_eval.finite made it None)."""
    return "n/a" if x is None else format(x, fmt)


def plot(results: dict, caps, png: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from mjx_guidedog.metrics import save_figure

    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(10, 4))
    for label, by_cap in results.items():
        nan = lambda x: float("nan") if x is None else x
        ax1.plot(caps, [nan(by_cap[str(c)]["fell_rate"]) for c in caps], "o-", label=label)
        ax2.plot(caps, [nan(by_cap[str(c)]["force"]["mean"]) for c in caps], "o-", label=label)
    ax2.plot(caps, caps, "k:", lw=1, label="the cap")
    ax1.set(xlabel="feedback force cap (N)", ylabel="episodes ending early", ylim=(-0.02, 1.02),
            title="falls in 4 s of feedback")
    ax2.set(xlabel="feedback force cap (N)", ylabel="mean handle force during feedback (N)",
            title="force the person feels")
    for ax in (ax1, ax2):
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.tight_layout()
    save_figure(fig, png)


def main(argv=None) -> int:
    t0 = time.time()
    a = parse_args(argv)
    import jax
    import jax.numpy as jnp

    from mjx_guidedog import follow_eval, policy as policy_lib
    from mjx_guidedog.progress import Progress

    machine, device = pt.machine_description(), pt.jax_description()
    fns, results = {}, {}
    bar = Progress(len(a.policy_paths) * len(a.caps), unit="points", desc="feedback tolerance")
    for label, path in a.policy_paths.items():
        pol = policy_lib.load(path)
        shape = (pol.hidden, pol.obs_dim)
        if shape not in fns:
            fns[shape] = make_point_fn(a.episodes, a.steps)
        bare = pol.replace(meta_json="", source="", env_config=None)  # static fields out of the cache key
        results[label] = {}
        for cap in a.caps:
            per = jax.device_get(fns[shape](bare, jax.random.PRNGKey(a.seed), jnp.float32(cap)))
            results[label][str(cap)] = follow_eval.finite(follow_eval.follow_summary(per, a.steps))
            bar.update(1, label=label, cap=cap)
    bar.close()
    wall = time.time() - t0
    a.out_dir.mkdir(parents=True, exist_ok=True)
    plot(results, a.caps, a.out_dir / "feedback_tolerance.png")
    lines = ["# Feedback-force tolerance of pre-trained policies", "",
             f"Command: `{pt.command_line()}`", "", f"Machine: {machine}. Device: {device}. Wall time: {wall:.0f} s.", "",
             f"{a.episodes} episodes per point of {a.steps} control steps ({a.steps * 0.033:.1f} s): 1 s walking, "
             "then up to 4 s of one reactive feedback intent (follow_eval.follow_env_config), the handle force "
             "capped at the cap; DR off, "
             f"deterministic policy, the same episodes (seed {a.seed}) for every policy and cap "
             "(experiments/feedback_tolerance.py, mjx_guidedog/follow_eval.py).", "",
             "| policy | cap (N) | ended early | of which ground contact | mean handle force (N) | moved the commanded way |",
             "|---|---|---|---|---|---|"]
    for label, by_cap in results.items():
        for cap in a.caps:
            s = by_cap[str(cap)]
            early = sum(s["fall_causes"].values())
            lines.append(f"| {label} | {cap:g} | {_num(s['fell_rate'], '.2f')} | {s['fall_causes']['contact']}/{early} | "
                         f"{_num(s['force']['mean'], '.1f')} | {_num(s['followed_rate'], '.2f')} |")
    lines += ["", "![feedback tolerance](feedback_tolerance.png)", ""]
    (a.out_dir / "feedback_tolerance.md").write_text("\n".join(lines))
    (a.out_dir / "feedback_tolerance.json").write_text(json.dumps(
        {"command": pt.command_line(), "machine": machine, "device": device, "wall_s": wall, "episodes": a.episodes,
         "steps": a.steps, "seed": a.seed, "caps": a.caps, "policies": {k: str(v) for k, v in a.policy_paths.items()},
         "results": results}, indent=2))
    print(f"wrote {a.out_dir / 'feedback_tolerance.md'} ({wall:.0f} s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
