"""How well could a base policy follow the person if its reference were commanded perfectly?

    python experiments/command_oracle.py [--policy PATH] [--rates 0.6 1.2] [--yaw-rates -0.4 0.4]
        [--gains 0.5 1] [--force-cap N] [--perturb-set KEY=VALUE ...] [--dr] [--anchors-per-cycle N]
        [--hold-heading RAD] [--hold-progress M] [--stride-share S]
        [--mirror] [--net] [--decoder PATH] [--push STEPS]
        [--episodes 100] [--steps 165] [--seed 0] [--out-dir DIR] [--tiny]

The residual stage can command the base's reference (env.episode.reference_command: the clip's
rate and yaw rate) as well as correct its joint actions. Before training a residual to do that,
this script measures what the command alone is worth: the follow evaluation
(mjx_guidedog/follow_eval.py: 1 s walking, then 4 s of one reactive feedback intent, DR off,
deterministic policy, the residual preset's feedback forces) of
  base      the policy alone (the clip as recorded: rate 1, straight)
  oracle    the policy with the command the intent asks for while the force acts, scaled by
            each `--gains` value (controllers.IntentCommandController: pull back -> the slowest
            rate, push forward -> the fastest, twist -> the largest yaw rate that way)
  decoder   (--decoder PATH) the policy with the command an intent decoder's probabilities of the
            recent sensors ask for, x each gain (controllers.DecoderCommandController; a decoder
            from experiments/intent_decoder.py): the same command, deployable
`--push STEPS` also runs the base and each decoder row through random-push episodes of STEPS
control steps with no person (pushes as in training, DR off; follow_eval's push evaluation): the
imitation return and falls, and the decoder's return against the base's. Why: a decoder that
reads a push as a person's pull commands a turn or a change of speed nobody asked for; the
issue's target keeps >= 90% of the pre-trained policy's return there.
`--dr` turns domain randomisation on in every episode (REFERENCE §7's ranges, drawn per episode,
the same draws for every row and its twin): whether a result holds on robots unlike the nominal
one, as a real one is.
`--force-cap N` caps the hand's force at N newtons (perturb.feedback_force_n = [N, N]; default:
the residual preset's 30 N), as the residual runs with a lower cap do. `--perturb-set KEY=VALUE`
(repeatable) then sets any field of the perturbation config: another person, e.g.
feedback_arm_relative=true feedback_stiffness=6 feedback_damping=3.
`--hold-progress M` keeps up to M metres of the reference's lead along its heading across each
re-anchoring (episode.hold_progress_max_m); unset, the base's own. `--anchors-per-cycle 2`
re-anchors the reference twice per cycle (episode.anchors_per_cycle); unset, the base's own.
`--hold-heading RAD` keeps up to RAD of the reference-minus-robot heading error across each
re-anchoring (episode.hold_heading_max_rad); unset, the base's own. With 0 a yaw command is reset
at every re-anchoring, so with two per cycle it can barely turn the reference. `--stride-share S`
reaches a commanded speed factor k with the clip at k^(1 - S) and its stride x k^S
(episode.reference_stride_share; unset, the base's own): 1 keeps the clip's stepping frequency.
`--mirror` adds the base's mirror image M_a pi(M_o s) (mjx_guidedog/mirror.py), alone and with the
same oracle commands (the command is the env's input, so the mirror image gets it unchanged): in a
left-right symmetric env its twist-left column is the base's twist-right one and back, so where
the oracle's two twists differ, the swapped columns say whether the difference is the base's.
`--net` also runs the base alone in the force-free twin of the episodes (follow_eval.unaided_config:
the same key, intents and first second, the force capped at 0 N) and gives every row its motion net
of that (the base's own speed-up or drift with no hand), per intent and as the share of episodes
that moved the commanded way net of it. The base's twin for every row, not each row's own: the
oracle reads the intent from the simulator, so in its own twin it would turn or change speed
without the force, and the net would hide the command it is there to measure.
The mirror image of a start phase is the phase half a cycle on, so with `--mirror` every row's
episodes start at a phase drawn over the whole cycle (episode.start_phase_max_s = the clip's
cycle; the default 0.3 s covers about half of it, and its mirror image the other half).
The oracle reads the intent from the simulator's perturbation state, which no deployed controller
has: it bounds what a command-giving residual can reach with this base. A base pre-trained on one
rate and a straight clip falls at any other (experiments/reference_speed.py), so the oracle only
helps a base pre-trained over the ranges (env.episode.reference_rate / reference_yaw_rate).

Outputs in OUT_DIR: command_oracle.md (command, machine, device, wall time, table),
command_oracle.png (force, falls and motion along the command per intent), command_oracle.json.
--tiny (CI, CPU): gain 1, 4 episodes x 60 steps.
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

from mjx_guidedog.errors import cli_main  # noqa: E402

WALKING = pt.WALKING
FULL = {"gains": [0.5, 1.0], "episodes": 100, "steps": 165, "out_dir": pt.HERE / "results" / "command_oracle"}
TINY = {"gains": [1.0], "episodes": 4, "steps": 60, "out_dir": Path("runs") / "command_oracle_tiny"}
INTENTS = ("pull_back", "push_forward", "twist_left", "twist_right")


def add_command_args(p) -> None:
    """The flags that set up the commanded follow episodes (also experiments/intent_decoder.py's)."""
    p.add_argument("--tiny", action="store_true", help="CPU-sized CI version")
    p.add_argument("--policy", type=Path, default=WALKING, help="policy.msgpack (default: the walking H100 policy)")
    p.add_argument("--rates", type=float, nargs=2, default=[0.6, 1.2], metavar=("SLOWEST", "FASTEST"),
                   help="the command's clip-rate range (must hold 1)")
    p.add_argument("--yaw-rates", type=float, nargs=2, default=[-0.4, 0.4], metavar=("RIGHT", "LEFT"),
                   help="the command's yaw-rate range (rad/s, must hold 0)")
    p.add_argument("--force-cap", type=float, default=None,
                   help="the hand's force cap (N; default: the residual preset's feedback_force_n)")
    pt.add_anchoring_args(p)
    p.add_argument("--episodes", type=int, default=None)
    p.add_argument("--steps", type=int, default=None, help="control steps per episode (165 = 1 s + 4 s feedback)")
    p.add_argument("--dr", action="store_true",
                   help="domain randomisation on in every episode (mass, friction, motor strength, latency; default off)")
    pt.add_perturb_set_arg(p, "the episodes' (after --force-cap)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out-dir", type=Path, default=None)


def check_command_args(p, a) -> None:
    pt.check_anchoring_args(p, a)
    if a.force_cap is not None and not a.force_cap > 0:
        p.error("--force-cap must be > 0 (N)")
    if a.episodes < 1 or a.steps < 40:
        p.error("--episodes must be >= 1 and --steps >= 40 (the feedback begins after 1 s = 30 steps)")
    if not 0 < a.rates[0] <= 1.0 <= a.rates[1]:
        p.error("--rates must be SLOWEST FASTEST with 0 < SLOWEST <= 1 <= FASTEST")
    if not a.yaw_rates[0] <= 0.0 <= a.yaw_rates[1]:
        p.error("--yaw-rates must be RIGHT LEFT with RIGHT <= 0 <= LEFT")
    if not a.policy.is_file():
        p.error(f"--policy: {a.policy} does not exist")


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__)
    add_command_args(p)
    p.add_argument("--gains", type=float, nargs="+", default=None, help="oracle command scales in (0, 1]")
    p.add_argument("--decoder", type=Path, default=None,
                   help="an intent decoder (experiments/intent_decoder.py): also its commands, x each gain")
    p.add_argument("--mirror", action="store_true", help="also the base's mirror image, alone and with the oracle")
    p.add_argument("--net", action="store_true", help="also every row's motion net of the base's force-free twin")
    p.add_argument("--push", type=int, default=0, metavar="STEPS",
                   help="also random-push episodes of STEPS control steps for the base and the decoder rows (0 = none)")
    a = p.parse_args(argv)
    pt.fill_unset(a, TINY if a.tiny else FULL)
    check_command_args(p, a)
    if not a.gains or min(a.gains) <= 0 or max(a.gains) > 1:
        p.error("--gains must be one or more values in (0, 1]")
    if a.push and a.push < 40:
        p.error("--push must be 0 (none) or >= 40 control steps")
    if a.decoder is not None and not a.decoder.is_file():
        p.error(f"--decoder: {a.decoder} does not exist")
    return a


def command_env_config(a, pol):
    """(the follow evaluation's EnvConfig before follow_env_config, the force cap in N) for the
    flags of add_command_args, the anchoring ones filled from the policy's own where unset."""
    from mjx_guidedog.stages.residual import residual_env

    pt.own_episode_settings(a, pol, pt.ANCHORING_FLAGS)  # as the base was trained
    cfg = residual_env(dr=False)
    if a.force_cap is not None:
        cfg = dataclasses.replace(cfg, perturb=dataclasses.replace(cfg.perturb, feedback_force_n=(a.force_cap,) * 2))
    if a.perturb_set:  # another person (checked as the flag's: an unknown key or a bad value is one line)
        cfg = dataclasses.replace(cfg, perturb=pt.with_perturb_set(cfg.perturb, a.perturb_set))
    cfg = dataclasses.replace(cfg, episode=dataclasses.replace(
        cfg.episode, reference_command=True, reference_rate=tuple(a.rates), reference_yaw_rate=tuple(a.yaw_rates),
        **pt.anchoring_settings(a)))
    return cfg, cfg.perturb.feedback_force_n[1]


def _num(x, fmt: str) -> str:
    return "n/a" if x is None else format(x, fmt)


def plot(results: dict, png: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    from mjx_guidedog.metrics import save_figure

    nan = lambda x: float("nan") if x is None else x
    fig, axes = plt.subplots(1, 3, figsize=(14, 4))
    x = np.arange(len(INTENTS))
    width = 0.8 / len(results)
    for i, (label, s) in enumerate(results.items()):
        off = (i - (len(results) - 1) / 2) * width
        axes[0].bar(x + off, [nan(s[f"{n}_force"]) for n in INTENTS], width, label=label)
        axes[1].bar(x + off, [nan(s[f"{n}_along"]) for n in INTENTS], width, label=label)
        axes[2].bar(x + off, [sum(s[f"{n}_falls"].values()) / max(s[f"{n}_episodes"], 1) for n in INTENTS], width,
                    label=label)
    titles = ("mean handle force during feedback (N)", "motion along the command (m/s; twist: rad)",
              "episodes that ended early")
    for ax, t in zip(axes, titles):
        ax.set_xticks(x, [n.replace("_", " ") for n in INTENTS])
        ax.set(title=t)
        ax.grid(alpha=0.3, axis="y")
    axes[1].axhline(0, color="k", lw=0.8)
    axes[0].legend(fontsize=8)
    fig.tight_layout()
    save_figure(fig, png)


@cli_main
def main(argv=None) -> int:
    t0 = time.time()
    a = parse_args(argv)
    import jax
    import jax.numpy as jnp

    from correction_probe import MirrorImage
    from mjx_guidedog import follow_eval, policy as policy_lib
    from mjx_guidedog.agents import intent as intent_lib
    from mjx_guidedog.controllers import DecoderCommandController, IntentCommandController, PolicyController
    from mjx_guidedog.env import GuideDogEnv
    from mjx_guidedog.mirror import mirrored_act
    from mjx_guidedog.progress import Progress

    class MirrorImageOracle(IntentCommandController):
        """The oracle's commands on top of the base's mirror image instead of the base."""

        def act(self, carry, state, key):
            return jnp.concatenate([mirrored_act(self.policy, state.obs), self.command(state)], -1)

    machine, device = pt.machine_description(), pt.jax_description()
    pol = policy_lib.load(a.policy)
    dec = intent_lib.load_decoder(a.decoder) if a.decoder is not None else None
    cfg, cap = command_env_config(a, pol)
    if a.mirror:  # start phases whose mirror images (half a cycle on) are drawn as often
        cfg = pt.whole_cycle_starts(cfg)
    env = GuideDogEnv(follow_eval.follow_env_config(cfg, a.steps, dr=a.dr), num_envs=a.episodes)
    ctrls = {"base": PolicyController(env, pol)}
    ctrls.update({f"oracle x{g:g}": IntentCommandController(env, pol, g) for g in a.gains})
    if dec is not None:  # deployable: the decoder's command instead of the true intent's
        ctrls.update({f"decoder x{g:g}": DecoderCommandController(env, pol, dec[0], dec[1]["window"], dec[1]["features"], g)
                      for g in a.gains})
    if a.mirror:
        ctrls["mirror image"] = MirrorImage(env, pol)
        ctrls.update({f"mirror image oracle x{g:g}": MirrorImageOracle(env, pol, g) for g in a.gains})
    results, twin = {}, None
    bar = Progress(len(ctrls) + a.net, unit="controllers", desc="command oracle")
    if a.net:  # the base in the force-free twin of the same episodes
        env0 = GuideDogEnv(follow_eval.unaided_config(env.cfg), num_envs=a.episodes)
        twin = jax.device_get(follow_eval.make_follow_eval(env0, PolicyController(env0, pol), a.episodes, a.steps)(
            jax.random.PRNGKey(a.seed)))
        bar.update(1, controller="base, no force")
    for label, ctrl in ctrls.items():  # the same episodes (key) for every controller
        per = jax.device_get(follow_eval.make_follow_eval(env, ctrl, a.episodes, a.steps)(jax.random.PRNGKey(a.seed)))
        results[label] = follow_eval.finite(follow_eval.follow_summary(per, a.steps, unaided=twin))
        bar.update(1, controller=label)
    bar.close()
    pushes = {}
    if a.push:  # the same push episodes (key) for the base and every decoder row
        from mjx_guidedog.evaluation import eval_env_config

        p_env = GuideDogEnv(eval_env_config(cfg, a.push, "random", dr=a.dr), num_envs=a.episodes)
        p_ctrls = {"base": PolicyController(p_env, pol)}
        if dec is not None:
            p_ctrls.update({f"decoder x{g:g}": DecoderCommandController(p_env, pol, dec[0], dec[1]["window"], dec[1]["features"], g)
                            for g in a.gains})
        bar = Progress(len(p_ctrls), unit="controllers", desc="random pushes")
        for label, ctrl in p_ctrls.items():
            per = jax.device_get(follow_eval.make_follow_eval(p_env, ctrl, a.episodes, a.push)(jax.random.PRNGKey(a.seed + 1)))
            pushes[label] = follow_eval.finite({**follow_eval.summarize({"episode_return": per["episode_return"]}),
                                                "fell_rate": float((per["episode_length"] < a.push).mean())})
            bar.update(1, controller=label)
        bar.close()
    wall = time.time() - t0
    a.out_dir.mkdir(parents=True, exist_ok=True)
    plot(results, a.out_dir / "command_oracle.png")
    lines = ["# Following with a perfectly commanded reference (oracle)", "",
             *pt.run_header(machine, device, wall),
             f"Policy `{pt.repo_path(a.policy)}`; {a.episodes} episodes of {a.steps} control steps: 1 s walking, then "
             f"up to 4 s of one reactive feedback intent (the residual preset's forces, capped at {cap:g} N, DR {'on' if a.dr else 'off'}, "
             f"{a.anchors_per_cycle} re-anchoring(s) per cycle keeping up to {a.hold_heading_max_rad:g} rad of heading error"
             f" and {a.hold_progress_max_m:g} m of lead along it, " + "".join(f"{kv}, " for kv in a.perturb_set) +
             f"start phase {'uniform over the whole cycle' if a.mirror else 'the env default'}, deterministic "
             f"policy, seed {a.seed}, the same episodes for every row). Command ranges: clip rate {a.rates[0]:g}-"
             f"{a.rates[1]:g}" + (f" (speed factor: clip rate k^{1 - a.reference_stride_share:g}, stride "
                                 f"k^{a.reference_stride_share:g})" if a.reference_stride_share else "")
             + f", yaw rate {a.yaw_rates[0]:+g} to {a.yaw_rates[1]:+g} rad/s; the oracle gives the "
             "intent's command x gain while the force acts (experiments/command_oracle.py).", "",
             "| controller | mean handle force (N) | moved the commanded way | "
             + ("net of the base's twin | " if a.net else "") + "ended early | "
             + " | ".join(f"{n.replace('_', ' ')}: force N / along" + (" (net)" if a.net else "") for n in INTENTS) + " |",
             "|---|---|---|" + ("---|" if a.net else "") + "---|" + "---|" * len(INTENTS)]
    for label, s in results.items():
        net = lambda n: f" ({_num(s[f'{n}_net_along'], '+.2f')}, {_num(s[f'{n}_net_followed'], '.0%')})" if a.net else ""
        per_intent = " | ".join(f"{_num(s[f'{n}_force'], '.1f')} / {_num(s[f'{n}_along'], '+.2f')}{net(n)}" for n in INTENTS)
        lines.append(f"| {label} | {_num(s['force']['mean'], '.1f')} | {_num(s['followed_rate'], '.2f')} | "
                     + (f"{_num(s['net_followed_rate'], '.2f')} | " if a.net else "")
                     + f"{_num(s['fell_rate'], '.2f')} | {per_intent} |")
    lines += ["", "Along the command: pull / push in m/s of velocity change the way the hand moves, twist in rad "
              "of heading change the way it pulls (> 0 = followed)"
              + ("; in brackets net of the base alone in the force-free twin of the same episodes (--net), and the "
                 "intent's episodes that moved the commanded way net" if a.net else "")
              + ".", ""]
    if pushes:
        ret = lambda s: s["episode_return"]["mean"]
        lines += [f"Random pushes, no person ({a.episodes} episodes of {a.push} steps, DR {'on' if a.dr else 'off'}, the same for every row):", "",
                  "| controller | return (mean +- 95% CI) | x the base's | ended early |", "|---|---:|---:|---:|"]
        lines += [f"| {label} | {ret(s):.1f} +- {s['episode_return']['ci95']:.1f} | {ret(s) / ret(pushes['base']):.1%} | "
                  f"{s['fell_rate']:.2f} |" for label, s in pushes.items()]
        lines += [""]
    named = [f"{label} {s['intent_decoded']:.0%}" for label, s in results.items() if "intent_decoded" in s]
    if named:
        lines += [f"Feedback steps in which the decoder's most probable class is the acting intent: {', '.join(named)} "
                  f"(decoder `{pt.repo_path(a.decoder)}`).", ""]
    lines += ["![command oracle](command_oracle.png)", ""]
    (a.out_dir / "command_oracle.md").write_text("\n".join(lines))
    (a.out_dir / "command_oracle.json").write_text(json.dumps(
        {"command": pt.command_line(), "machine": machine, "device": device, "wall_s": wall,
         "policy": pt.repo_path(a.policy), "episodes": a.episodes, "steps": a.steps, "seed": a.seed, "rates": a.rates,
         "yaw_rates": a.yaw_rates, "gains": a.gains, "force_cap_n": cap, "anchors_per_cycle": a.anchors_per_cycle,
         "hold_heading_max_rad": a.hold_heading_max_rad, "hold_progress_max_m": a.hold_progress_max_m,
         "reference_stride_share": a.reference_stride_share, "perturb_set": a.perturb_set,
         "net_of_base_twin": a.net, "dr": a.dr, "decoder": pt.repo_path(a.decoder) if a.decoder else None, "push_steps": a.push, "results": results,
         "random_push": pushes}, indent=2))
    print(f"wrote {a.out_dir / 'command_oracle.md'} ({wall:.0f} s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
