"""How much feedback force does a pre-trained policy stand? Falls and handle force vs the force cap.

    python experiments/feedback_tolerance.py --policy LABEL=PATH [--policy ...] [--caps 5 10 15 20 30]
        [--arm-tau S] [--no-intent] [--episodes 100] [--steps 165] [--seed 0] [--out-dir DIR] [--tiny]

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

--arm-tau S sets the person's arm filter (perturb.feedback_arm_tau_s; default: the residual preset's,
0.5 s; 0 = the unfiltered model, where the hand fights the handle's within-stride sway).
--no-intent adds, per policy, the same episodes with the intent's velocity change set to zero (the
person walks on at the pace they had at the onset): the force and falls that come from the robot's
own motion, not from the feedback. A follower can only remove the difference.

The cap is a traced argument (follow_eval.with_feedback_force), so each policy architecture
compiles once for all caps; every cap sees the same episodes (same key).

Outputs in OUT_DIR: feedback_tolerance.md (command, machine, device, wall time, table; a second
table per intent: falls and the motion along it, where the policy's own heading drift shows),
feedback_tolerance.png (falls and force vs cap), feedback_tolerance.json (every point's summary).
--tiny (CI, CPU): the committed walking H100 policy (unless --policy is given), caps 5 30, 4 episodes
x 60 steps.
"""

from __future__ import annotations

import argparse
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
WALKING = pt.WALKING
TINY = {"caps": [5.0, 30.0], "episodes": 4, "steps": 60, "out_dir": pt.HERE / "results" / "feedback_tolerance_tiny"}


def make_point_fn(episodes: int, steps: int, arm_tau: float | None = None, no_intent: bool = False):
    """jitted (policy, key, cap) -> per-episode follow arrays, compiled once per network shape
    (main makes one per shape and intent mode). arm_tau: perturb.feedback_arm_tau_s (None: the
    residual preset's); no_intent: the intents' velocity changes set to 0."""
    import jax

    from mjx_guidedog import follow_eval
    from mjx_guidedog.controllers import PolicyController
    from mjx_guidedog.env import GuideDogEnv
    from mjx_guidedog.stages.residual import residual_env

    cfg = residual_env(dr=False)
    pert_kw = {} if arm_tau is None else {"feedback_arm_tau_s": arm_tau}
    if no_intent:
        pert_kw.update(feedback_slow_mps=0.0, feedback_fast_mps=0.0, feedback_turn_mps=0.0)
    cfg = dataclasses.replace(cfg, perturb=dataclasses.replace(cfg.perturb, **pert_kw))
    env = GuideDogEnv(follow_eval.follow_env_config(cfg, steps), num_envs=episodes)

    def run(policy, key, cap):  # the reactive force capped at cap (N), traced
        capped = follow_eval.with_feedback_force(env, (min(env.perturber.cfg.feedback_force_n[0], 1.0), cap))
        return follow_eval.make_follow_eval(capped, PolicyController(capped, policy), episodes, steps)(key)

    return jax.jit(run)


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__)
    p.add_argument("--tiny", action="store_true", help="CPU-sized CI version")
    p.add_argument("--policy", dest="policies", action="append", default=[], metavar="LABEL=PATH")
    p.add_argument("--caps", type=float, nargs="+", default=None, help="force caps (N)")
    p.add_argument("--arm-tau", type=float, default=None,
                   help="perturb.feedback_arm_tau_s (s; default: the residual preset's; 0 = unfiltered)")
    p.add_argument("--no-intent", action="store_true", help="also each policy with no intended velocity change")
    p.add_argument("--episodes", type=int, default=None)
    p.add_argument("--steps", type=int, default=None, help="control steps per episode (165 = 1 s + 4 s feedback)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out-dir", type=Path, default=None)
    a = p.parse_args(argv)
    pt.fill_unset(a, TINY if a.tiny else FULL)
    if a.episodes < 1 or a.steps < 40:
        p.error("--episodes must be >= 1 and --steps >= 40 (the feedback begins after 1 s = 30 steps)")
    if min(a.caps) <= 0:
        p.error("--caps must be > 0 N")
    if a.arm_tau is not None and a.arm_tau < 0:
        p.error("--arm-tau must be >= 0 s")
    a.policy_paths = pt.parse_policy_args(a.policies, p, default={"walking_h100": WALKING} if a.tiny else None,
                                          required=True)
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
    from mjx_guidedog.stages.residual import residual_env

    machine, device = pt.machine_description(), pt.jax_description()
    fns, results = {}, {}
    modes = (False, True) if a.no_intent else (False,)
    bar = Progress(len(a.policy_paths) * len(a.caps) * len(modes), unit="points", desc="feedback tolerance")
    for label, path in a.policy_paths.items():
        pol = policy_lib.load(path)
        bare = pol.replace(meta_json="", source="", env_config=None)  # static fields out of the cache key
        for no_intent in modes:
            key = (pol.hidden, pol.obs_dim, no_intent)
            if key not in fns:
                fns[key] = make_point_fn(a.episodes, a.steps, a.arm_tau, no_intent)
            row = f"{label} (no intent)" if no_intent else label
            results[row] = {}
            for cap in a.caps:
                per = jax.device_get(fns[key](bare, jax.random.PRNGKey(a.seed), jnp.float32(cap)))
                results[row][str(cap)] = follow_eval.finite(follow_eval.follow_summary(per, a.steps))
                bar.update(1, label=row, cap=cap)
    bar.close()
    arm_tau = residual_env().perturb.feedback_arm_tau_s if a.arm_tau is None else a.arm_tau
    wall = time.time() - t0
    a.out_dir.mkdir(parents=True, exist_ok=True)
    plot(results, a.caps, a.out_dir / "feedback_tolerance.png")
    lines = ["# Feedback-force tolerance of pre-trained policies", "",
             *pt.run_header(machine, device, wall),
             f"{a.episodes} episodes per point of {a.steps} control steps ({a.steps * 0.033:.1f} s): 1 s walking, "
             "then up to 4 s of one reactive feedback intent (follow_eval.follow_env_config), the handle force "
             f"capped at the cap; the person's arm filter {arm_tau:g} s (perturb.feedback_arm_tau_s; 0 = unfiltered); "
             "rows marked (no intent): the same episodes with no intended velocity change; DR off, "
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
    # The aggregate hides which intents end the walk and which way the robot turns by itself: per
    # intent, the episodes that ended early of those that got it, and the mean motion along it.
    lines += ["", "Per intent: episodes that ended early / episodes with that intent, and the mean motion along "
              "the command during the feedback (pull back, push forward: m/s of velocity change along it; "
              "twist left, right: rad of heading change towards it since the onset; > 0 = the commanded way). "
              "The twist rows with no intent show the policy's own heading drift, with the sign flipped "
              "between left and right.", "",
              "| policy | cap (N) | " + " | ".join(n.replace("_", " ") for n in follow_eval.INTENT_NAMES) + " |",
              "|---|---|" + "---|" * len(follow_eval.INTENT_NAMES)]
    for label, by_cap in results.items():
        for cap in a.caps:
            s = by_cap[str(cap)]
            cells = [f"{sum(s[f'{n}_falls'].values())}/{s[f'{n}_episodes']}, {_num(s[f'{n}_along'], '+.2f')}"
                     for n in follow_eval.INTENT_NAMES]
            lines.append(f"| {label} | {cap:g} | " + " | ".join(cells) + " |")
    lines += ["", "![feedback tolerance](feedback_tolerance.png)", ""]
    (a.out_dir / "feedback_tolerance.md").write_text("\n".join(lines))
    (a.out_dir / "feedback_tolerance.json").write_text(json.dumps(
        {"command": pt.command_line(), "machine": machine, "device": device, "wall_s": wall, "episodes": a.episodes,
         "steps": a.steps, "seed": a.seed, "caps": a.caps, "arm_tau_s": arm_tau, "no_intent": a.no_intent,
         "policies": {k: str(v) for k, v in a.policy_paths.items()},
         "results": results}, indent=2))
    print(f"wrote {a.out_dir / 'feedback_tolerance.md'} ({wall:.0f} s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
