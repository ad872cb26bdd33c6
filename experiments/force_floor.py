"""What must a follower do to cut the handle force? The hand model with an idealised robot.

    python experiments/force_floor.py [--force-cap 3] [--speed 0.85] [--lag 0.3] [--loop-delay 0.25]
        [--arm-tau 0.5] [--arm-relative] [--stiffness 60] [--damping 30] [--out-dir DIR] [--tiny]

Every follow table measures the mean |F| at the handle over 4 s of one reactive intent, and at the
3 N cap every controller so far, the oracle commands included, sits at the cap. This script asks
what any robot would have to do to bring it down: the follow evaluation's hand (the env's own
reactive model, env.perturbations.Perturber with the fine-tuning stages' settings: a 60 N/m,
30 N s/m spring-damper on the handle's motion low-passed by the 0.5 s arm, the hand setting off at
the robot's velocity plus the intent's -0.4 / +0.3 m/s; 1 s walking, then 4 s of one intent, as in
mjx_guidedog/follow_eval.py) pulled by an idealised robot that moves straight along the intent's
axis, no legs and no falls: its speed, `--speed` m/s at onset, moves toward a target with a
first-order lag (`--lag` s), the target set by one of three followers after a reaction delay d:
  speed       walking speed + g x the hand's change (g: the share of the change it matches),
              what an intent command does (controllers.IntentCommandController; the bases reach
              g = 0 to 0.75 of a pull back, experiments/results/command_oracle/)
  admittance  walking speed + F / b, F the handle force along the axis d s earlier (an ideal
              force sensor), b (N s/m) the admittance's damping
  tracker     walking speed + the hand's change + K x the hand's lead on the arm-filtered handle
              d s earlier (m; the true state, which no robot has), K in 1/s: a follower that knows
              the intent's speed and where the hand is
(the last two clipped to +-dv_max m/s of change, the speed range a base walks on command). The
spring and the damper saturate the 3 N cap at 5 cm of lag or 0.1 m/s of speed difference, and
the arm's filter puts the hand a further dv x 0.5 s ahead of a handle that only matches its
speed, so a follower has to move further than the hand, and fast, to bring the force down.
Outputs in OUT_DIR: force_floor.md (command, machine, the tables), force_floor.json,
force_floor.png (mean force against the delay per share matched, against b and K per range).
--tiny (CI): two values of each.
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

from mjx_guidedog.errors import GuidedogInputError, cli_main  # noqa: E402

INTENTS = {"pull_back": 0, "push_forward": 1}  # env.perturbations' ids; the twists move sideways
FOLLOWERS = ("speed", "admittance", "tracker")
FULL = {"shares": [0.0, 0.5, 1.0, 1.5, 2.0], "delays": [0.0, 0.25, 0.5, 1.0],
        "dampings": [1.0, 2.0, 4.0, 8.0, 16.0], "gains": [0.5, 1.0, 2.0, 4.0, 8.0], "ranges": [0.2, 0.4, 0.6, 0.8, 1.0],
        "loop_delay": 0.25, "out_dir": pt.HERE / "results" / "force_floor"}
TINY = {"shares": [0.0, 1.0], "delays": [0.0, 0.5], "dampings": [1.0, 4.0], "gains": [1.0, 4.0], "ranges": [0.1, 0.8],
        "loop_delay": 0.25, "out_dir": pt.HERE / "results" / "force_floor_tiny"}
WALK_S, FEEDBACK_S = 1.0, 4.0  # follow_eval.follow_env_config's protocol


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__)
    p.add_argument("--tiny", action="store_true", help="CPU-sized CI version")
    p.add_argument("--force-cap", type=float, default=3.0, help="the hand's force cap (N), as the follow runs' 3 N")
    p.add_argument("--speed", type=float, default=0.85, help="the robot's walking speed at onset (m/s)")
    p.add_argument("--lag", type=float, default=0.3, help="time constant of the robot's speed (s)")
    p.add_argument("--arm-tau", type=float, default=None,
                   help="the person's arm filter (s, perturb.feedback_arm_tau_s; default the fine-tuning stages' 0.5, 0 = unfiltered)")
    p.add_argument("--stiffness", type=float, default=None,
                   help="the hand's spring (N/m, perturb.feedback_stiffness; default the fine-tuning stages' 60)")
    p.add_argument("--damping", type=float, default=None,
                   help="the hand's damper (N s/m, perturb.feedback_damping; default the fine-tuning stages' 30)")
    p.add_argument("--arm-relative", action="store_true",
                   help="the arm filters the hand's motion relative to the handle (perturb.feedback_arm_relative)")
    p.add_argument("--loop-delay", type=float, default=None,
                   help="the admittance's and the tracker's reaction delay (s, in [0, 1.5]; default 0.25)")
    p.add_argument("--out-dir", type=Path, default=None)
    a = p.parse_args(argv)
    for flag, v, ok, need in (("--force-cap", a.force_cap, a.force_cap > 0, "> 0"), ("--speed", a.speed, a.speed >= 0, ">= 0"),
                              ("--lag", a.lag, a.lag > 0, "> 0"),
                              ("--loop-delay", a.loop_delay, a.loop_delay is None or 0 <= a.loop_delay <= 1.5, "in [0, 1.5]"),
                              ("--arm-tau", a.arm_tau, a.arm_tau is None or a.arm_tau >= 0, ">= 0"),
                              ("--stiffness", a.stiffness, a.stiffness is None or a.stiffness >= 0, ">= 0"),
                              ("--damping", a.damping, a.damping is None or a.damping >= 0, ">= 0")):
        if not ok:
            raise GuidedogInputError(flag, f"{v:g} must be {need}")
    for k, v in (TINY if a.tiny else FULL).items():
        if getattr(a, k, None) is None:
            setattr(a, k, v)
    return a


def make_run(force_cap: float, speed: float, lag: float, arm_tau: float | None = None, arm_relative: bool = False,
             stiffness: float | None = None, damping: float | None = None):
    """({intent id: jitted run(kind, share, delay, gain, dv_max)}, control step (s), the hand's
    PerturbConfig as used): each run gives (mean |F| (N) over the feedback's steps, the feedback's length (s)),
    vmapped over its five arrays; kind indexes FOLLOWERS, gain is the admittance's b (N s/m) or the tracker's K (1/s).
    One perturber per intent (its feedback_intents, static), so the hand's change is the env's own;
    arm_tau (s) replaces the fine-tuning stages' arm filter (None: theirs); arm_relative sets
    perturb.feedback_arm_relative; stiffness (N/m) / damping (N s/m) replace the hand's (None: theirs)."""
    import functools

    import jax
    import jax.numpy as jnp

    from mjx_guidedog.env import FINETUNE_PERTURB, EnvConfig
    from mjx_guidedog.env.perturbations import Perturber

    dt = EnvConfig().control.ctrl_dt
    steps = int(round((WALK_S + FEEDBACK_S) / dt))
    given = dict(feedback_arm_tau_s=arm_tau, feedback_stiffness=stiffness, feedback_damping=damping)
    cfg = dataclasses.replace(FINETUNE_PERTURB, feedback_arm_relative=arm_relative,
                              **{k: v for k, v in given.items() if v is not None})
    hand_dv = (-cfg.feedback_slow_mps, cfg.feedback_fast_mps)  # per intent, along the walk (m/s)
    max_delay = int(round(1.5 / dt)) + 1  # history the delays read (control steps)

    def one(intent, kind, share, delay, gain, dv_max):
        pc = dataclasses.replace(cfg, mode="feedback", feedback_off_s=(WALK_S, WALK_S),
                                 feedback_on_s=(FEEDBACK_S, FEEDBACK_S), feedback_force_n=(force_cap, force_cap),
                                 feedback_intents=(intent,))
        pert = Perturber(pc, dt, None, 1.0, jnp.zeros(3), jnp.zeros(1, jnp.int32))
        z = jnp.zeros(())
        v0 = jnp.array([speed, 0.0])
        ps = pert.init(jax.random.PRNGKey(0), jnp.zeros(12), z, jnp.zeros(2), z, v0)
        d_steps = jnp.round(delay / dt).astype(jnp.int32)

        def step(carry, _):
            ps, x, v, f_hist, gap_hist = carry
            fb = ps.feedback
            f = pert.handle_force(ps, z, x, v)[:2]
            # what the delayed followers read: the force along the walk (N) and, for the tracker,
            # how far the hand is ahead of the (arm-filtered) handle (m)
            f_hist = jnp.roll(f_hist, 1).at[0].set(f[0])
            filtered, relative = cfg.feedback_arm_tau_s > 0, cfg.feedback_arm_tau_s > 0 and cfg.feedback_arm_relative
            spring_end = fb.arm_pos[0] if filtered else x[0]  # what the spring pulls (static)
            hand_end = fb.arm_hand[0] if relative else fb.hand_pos[0]  # ... and what it pulls toward
            gap_hist = jnp.roll(gap_hist, 1).at[0].set(jnp.where(fb.interval.active, hand_end - spring_end, 0.0))
            reacting = fb.interval.active & (fb.interval.elapsed >= d_steps)
            change = jnp.stack([share * hand_dv[intent],
                                jnp.clip(f_hist[d_steps] / jnp.maximum(gain, 1e-6), -dv_max, dv_max),
                                jnp.clip(hand_dv[intent] + gain * gap_hist[d_steps], -dv_max, dv_max)])[kind]
            target = speed + jnp.where(reacting, change, 0.0)
            v_new = v + (dt / lag) * (jnp.array([target, 0.0]) - v)
            x_new = x + v_new * dt
            ps = pert.step(ps, jax.random.PRNGKey(1), jnp.zeros(12), z, handle_xy=x_new, velocity_xy=v_new, yaw=z)
            return (ps, x_new, v_new, f_hist, gap_hist), (jnp.linalg.norm(f), fb.interval.active)

        hist = jnp.zeros(max_delay)
        _, (fn, act) = jax.lax.scan(step, (ps, jnp.zeros(2), v0, hist, hist), None, length=steps)
        return jnp.sum(fn * act) / jnp.maximum(jnp.sum(act), 1), jnp.sum(act) * dt

    return {i: jax.jit(jax.vmap(functools.partial(one, i))) for i in INTENTS.values()}, dt, cfg


def grid_rows(run, a) -> list[dict]:
    """One row per intent x follower setting, with its mean force."""
    import numpy as np

    rows = []
    for name in INTENTS:
        rows += [dict(follower="speed", intent=name, share=g, delay_s=d, gain=0.0, dv_max=0.0)
                 for g in a.shares for d in a.delays]
        rows += [dict(follower=kind, intent=name, share=0.0, delay_s=a.loop_delay, gain=k, dv_max=rng)
                 for kind, gains in (("admittance", a.dampings), ("tracker", a.gains)) for rng in a.ranges for k in gains]
    for name, intent in INTENTS.items():
        mine = [r for r in rows if r["intent"] == name]
        col = {k: np.array([r[k] for r in mine], np.float32) for k in ("share", "delay_s", "gain", "dv_max")}
        kinds = np.array([FOLLOWERS.index(r["follower"]) for r in mine], np.int32)
        force, active_s = run[intent](kinds, col["share"], col["delay_s"], col["gain"], col["dv_max"])
        for r, f, s in zip(mine, np.asarray(force), np.asarray(active_s)):
            r.update(mean_force_n=float(f), feedback_s=float(s))
    return rows


def pick(rows, **want) -> float:
    return next(r for r in rows if all(r[k] == v for k, v in want.items()))["mean_force_n"]


def tables(rows, a) -> list[str]:
    cap = a.force_cap

    def cell(f):
        return f"{f:.2f} ({f / cap:.0%})"

    out = [f"### Speed follower: the hand's change x share, after the delay; mean |F| (N), x the {cap:g} N cap", "",
           "| intent | share of the hand's change | " + " | ".join(f"delay {d:g} s" for d in a.delays) + " |",
           "|---|---:|" + "---:|" * len(a.delays)]
    out += [f"| {name} | {g:g} | " + " | ".join(cell(pick(rows, follower="speed", intent=name, share=g, delay_s=d))
                                                 for d in a.delays) + " |" for name in INTENTS for g in a.shares]
    for kind, gains, title, unit in (
            ("admittance", a.dampings, "Admittance: F / b from the true force", "b = {:g} N s/m"),
            ("tracker", a.gains, "Tracker: the hand's change + K x the hand's lead on the handle (true state)", "K = {:g} /s")):
        out += ["", f"### {title}, {a.loop_delay:g} s delay, the change clipped to the speed range; mean |F| (N), x the cap", "",
                "| intent | speed range (m/s) | " + " | ".join(unit.format(k) for k in gains) + " |",
                "|---|---:|" + "---:|" * len(gains)]
        out += [f"| {name} | +-{rng:g} | " + " | ".join(cell(pick(rows, follower=kind, intent=name, dv_max=rng, gain=k))
                                                         for k in gains) + " |" for name in INTENTS for rng in a.ranges]
    return out


def plot(rows, a, png: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from mjx_guidedog.metrics import save_figure

    fig, ax = plt.subplots(1, 3, figsize=(15, 4))
    for name, ls in zip(INTENTS, ("-", "--")):
        for g in a.shares:
            ax[0].plot(a.delays, [pick(rows, follower="speed", intent=name, share=g, delay_s=d) for d in a.delays],
                       ls, marker="o", label=f"{name}, share {g:g}")
        for x, kind, gains in ((ax[1], "admittance", a.dampings), (ax[2], "tracker", a.gains)):
            for rng in a.ranges:
                x.plot(gains, [pick(rows, follower=kind, intent=name, dv_max=rng, gain=k) for k in gains],
                       ls, marker="o", label=f"{name}, +-{rng:g} m/s")
    for x, title, xl in ((ax[0], "speed follower", "reaction delay (s)"),
                         (ax[1], f"admittance, {a.loop_delay:g} s delay", "b (N s/m)"),
                         (ax[2], f"tracker, {a.loop_delay:g} s delay", "K (1/s)")):
        x.axhline(0.5 * a.force_cap, color="k", lw=0.8, ls=":", label="50% of the cap")
        x.set_xlabel(xl)
        x.set_ylabel("mean |F| over the 4 s (N)")
        x.set_title(title)
        x.set_ylim(0, a.force_cap * 1.05)
        x.legend(fontsize=6)
    save_figure(fig, png)


@cli_main
def main(argv=None) -> int:
    a = parse_args(argv)
    t0 = time.time()
    run, dt, hand = make_run(a.force_cap, a.speed, a.lag, a.arm_tau, a.arm_relative, a.stiffness, a.damping)
    rows = grid_rows(run, a)
    out = a.out_dir
    out.mkdir(parents=True, exist_ok=True)
    wall = time.time() - t0
    lines = ["# What a follower must do to cut the handle force (the hand model, an idealised robot)", "",
             *pt.run_header(pt.machine_description(), pt.jax_description(), wall),
             f"The follow evaluation's reactive hand (fine-tuning settings, cap {a.force_cap:g} N"
             + ("" if a.arm_tau is None else f", arm filter {a.arm_tau:g} s")
             + (", the arm relative (perturb.feedback_arm_relative)" if a.arm_relative else "")
             + f", {hand.feedback_stiffness:g} N/m, {hand.feedback_damping:g} N s/m) on a robot that moves "
             f"straight at {a.speed:g} m/s, its speed reaching a target with a {a.lag:g} s lag; 1 s walking, then 4 s of "
             f"one intent, control step {dt:g} s (experiments/force_floor.py).", "",
             *tables(rows, a), "", "![force floor](force_floor.png)", ""]
    plot(rows, a, out / "force_floor.png")
    pt.write_atomic(out / "force_floor.json", json.dumps(
        {"force_cap": a.force_cap, "speed": a.speed, "lag_s": a.lag, "loop_delay_s": a.loop_delay,
         "arm_tau_s": hand.feedback_arm_tau_s, "arm_relative": a.arm_relative, "stiffness": hand.feedback_stiffness,
         "damping": hand.feedback_damping, "dt": dt, "rows": rows}, indent=1) + "\n")
    pt.write_atomic(out / "force_floor.md", "\n".join(lines))
    print(f"wrote {out / 'force_floor.md'} ({wall:.0f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
