"""Is the twist left / twist right difference the gait's or the env's?

    python experiments/twist_symmetry.py [--policy PATH] [--run RESIDUAL_RUN] [--episodes 200]
        [--steps 165] [--anchor-phase P] [--anchors-per-cycle N] [--hold-heading RAD] [--models follow arm0 constant3 constant0] [--seed 0]
        [--phase-profile] [--out-dir DIR] [--tiny]

The correction probe (results/correction_probe) finds twist left and twist right unequal on every
base, even on one whose gait is symmetric (results/pretrain_gpu_h200_mirror_yaw). In a left-right
symmetric env, the base's mirror image M_a pi(M_o s) (mjx_guidedog/mirror.py) under a twist left
does what the base does under a twist right, mirrored. So its twist rows are the base's swapped,
up to episode noise. This script runs both policies through the follow evaluation's episodes
(mjx_guidedog/follow_eval.py: 1 s of walking, then 4 s of one feedback intent, DR off,
deterministic). The env is the residual run's (`--run`, as experiments/correction_probe.py reads
it), in four force models:

  reactive, arm 0.5 s   the follow evaluation itself (the person's arm filter of the run)
  reactive, arm 0       the spring-damper hand with no arm filter
  constant 3 N          a fixed 3 N force along the intent's direction, in the robot's heading frame
  constant 0 N          the same episodes with no force: the policy's own drift per episode group

(`--models`: follow, arm0, constant3, constant0; default all.) `--anchor-phase P` re-anchors the
reference at phase P of the clip's cycle instead of at its wrap (episode.anchor_phase). The clip's
mirror image is the clip half a cycle later, so a difference that comes from where the anchor
sits swaps sides at P = 0.5. `--anchors-per-cycle N` re-anchors N times per cycle, from P on (2 is
a mirror-symmetric set). `--hold-heading RAD` keeps up to RAD of the reference's heading error
across each re-anchoring (episode.hold_heading_max_rad). `--stride-share S` sets
episode.reference_stride_share (how a commanded speed is reached; no twist uses it). All four
default to the base policy's own (1, 0, 0 rad and 0 for the bases trained before those fields
existed), not the residual run's.

It also runs a standing robot (action 0, the default pose; at least 64 episodes) under a constant
3 N twist. There the yaw after 4 s under twist left should be minus that under twist right: the
model itself is symmetric (the trunk's COM is 2 mm off-centre).

Per row: the episodes that ended early, and for each intent the motion along the command (twist:
rad of heading change the way the hand pulls, > 0 = followed). Outputs in OUT_DIR:
twist_symmetry.md (command, machine, device, wall time, table), twist_symmetry.json. --tiny (CI,
CPU): 8 episodes x 60 steps.

--phase-profile (instead of the rows above): paired episodes over the whole stride. The start
phase is drawn over the whole cycle (episode.start_phase_max_s = the clip's 0.633 s), and the same
episodes run three times (perturb.feedback_intents): all twist left at 3 N, all twist right at
3 N, and with no force. Per episode the force's share is the heading change the way the hand
pulls minus the no-force episode's, and the onset phase is the clip phase 1 s in, when the force
begins. In a left-right symmetric closed loop the share of twist left at onset phase p equals
that of twist right at p + 0.5 (the pace clip's mirror image is itself half a cycle later), so
over a uniform phase the two mean shares are equal. Per policy (base, mirror image): the mean
shares with their standard errors, the paired difference, and the shares in 8 onset-phase bins.
Outputs: phase_profile.md, phase_profile.json, phase_profile.png (share vs onset phase).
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

FULL = {"episodes": 200, "steps": 165, "out_dir": pt.HERE / "results" / "twist_symmetry"}
TINY = {"episodes": 8, "steps": 60, "out_dir": Path("runs") / "twist_symmetry_tiny"}
INTENTS = ("pull_back", "push_forward", "twist_left", "twist_right")
MODELS = ("follow", "arm0", "constant3", "constant0")


def parse_args(argv=None):
    import correction_probe

    p = argparse.ArgumentParser(description=__doc__.split("\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__)
    p.add_argument("--tiny", action="store_true", help="CPU-sized CI version")
    p.add_argument("--policy", type=Path, default=pt.HERE / "results" / "pretrain_gpu_h200_mirror_yaw" / "policy.msgpack",
                   help="the base policy.msgpack (default: the symmetric H200 base)")
    p.add_argument("--run", type=Path, default=correction_probe.RUN,
                   help="a --stage residual run directory whose env the episodes use")
    p.add_argument("--episodes", type=int, default=None, help="episodes per row (about a quarter per intent)")
    p.add_argument("--steps", type=int, default=None, help="control steps per episode (165 = 1 s + 4 s feedback)")
    p.add_argument("--anchor-phase", type=float, default=None,
                   help="episode.anchor_phase: where in the cycle the reference is re-anchored ([0, 1); "
                        "default: the policy's own)")
    pt.add_anchoring_args(p)  # --anchors-per-cycle (from --anchor-phase on), --hold-heading
    p.add_argument("--models", nargs="+", choices=MODELS, default=list(MODELS), help="force models to run")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--phase-profile", action="store_true",
                   help="paired twist left / right / no-force episodes over the whole stride (see below)")
    p.add_argument("--out-dir", type=Path, default=None)
    a = p.parse_args(argv)
    full = dict(FULL, out_dir=FULL["out_dir"] / "phase_profile") if a.phase_profile else FULL
    pt.fill_unset(a, TINY if a.tiny else full)
    if not a.policy.is_file():
        p.error(f"--policy: {a.policy} is not a file")
    if not (a.run / "config.json").is_file():
        p.error(f"--run: {a.run} has no config.json (a --stage residual run directory)")
    if a.anchor_phase is not None and not 0.0 <= a.anchor_phase < 1.0:
        p.error("--anchor-phase must be in [0, 1) (a fraction of the clip's cycle)")
    pt.check_anchoring_args(p, a)
    if a.episodes < 4:
        p.error("--episodes must be >= 4")
    if a.steps < 40:
        p.error("--steps must be >= 40 (the feedback begins after 1 s = 30 steps)")
    return a


def variants(follow_cfg):
    """{model: (row name, env config)} of the four force models (see the module doc)."""
    pert = follow_cfg.perturb
    const = lambda n: dataclasses.replace(follow_cfg, perturb=dataclasses.replace(
        pert, feedback_model="constant", feedback_force_n=(n, n)))
    return {"follow": ("reactive, arm %g s" % pert.feedback_arm_tau_s, follow_cfg),
            "arm0": ("reactive, arm 0", dataclasses.replace(follow_cfg, perturb=dataclasses.replace(
                pert, feedback_arm_tau_s=0.0))),
            "constant3": ("constant 3 N", const(3.0)), "constant0": ("constant 0 N", const(0.0))}


def standing_yaw(follow_cfg, episodes: int, steps: int, seed: int) -> dict:
    """Mean heading change (rad) over the run of a robot holding action 0 under a constant 3 N
    twist, per twist intent."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    from mjx_guidedog import quat as Q
    from mjx_guidedog.env import GuideDogEnv

    cfg = variants(follow_cfg)["constant3"][1]
    episodes = max(episodes, 64)  # cheap (no policy): enough episodes for both twists
    env = GuideDogEnv(cfg, num_envs=episodes)

    @jax.jit
    def run(key):
        st = jax.vmap(env.reset)(jax.random.split(key, episodes))
        yaw0 = jax.vmap(Q.yaw)(st.pipeline_state.qpos[:, 3:7])
        st, _ = jax.lax.scan(lambda s, _: (jax.vmap(env.step)(s, jnp.zeros((episodes, 12))), None), st, None, steps - 1)
        return (jax.vmap(Q.yaw)(st.pipeline_state.qpos[:, 3:7]) - yaw0, st.info["env"].perturb.feedback.intent)

    dyaw, intent = (np.asarray(x) for x in jax.device_get(run(jax.random.PRNGKey(seed))))
    return {name: (float(dyaw[intent == i].mean()) if (intent == i).any() else None)
            for i, name in enumerate(INTENTS) if name.startswith("twist")}

BINS = 8  # onset-phase bins of the profile


def anchors_text(a) -> str:
    """The re-anchoring phases as the md files name them ("0", "0.5", "0 + k/2"), and the heading
    hold (rad) when there is one."""
    return (f"{a.anchor_phase:g}" + (f" + k/{a.anchors_per_cycle}" if a.anchors_per_cycle > 1 else "")
            + (f", keeping up to {a.hold_heading_max_rad:g} rad of heading error" if a.hold_heading_max_rad else ""))


def run_fields(a, machine: str, device: str, wall: float) -> dict:
    """The JSON fields both outputs share: command, machine, inputs, sizes, the anchoring."""
    return {"command": pt.command_line(), "machine": machine, "device": device, "wall_s": wall,
            "policy": pt.repo_path(a.policy), "run": pt.repo_path(a.run), "episodes": a.episodes, "steps": a.steps,
            "seed": a.seed, "anchor_phase": a.anchor_phase, **pt.anchoring_settings(a)}


def phase_profile(follow_cfg, pol, episodes: int, steps: int, seed: int) -> dict:
    """Paired twist left / twist right / no-force episodes from start phases over the whole cycle
    (module doc, --phase-profile). Returns per policy the per-episode onset phase and shares."""
    import jax
    import numpy as np

    import correction_probe
    from mjx_guidedog import follow_eval
    from mjx_guidedog.controllers import PolicyController
    from mjx_guidedog.env import GuideDogEnv
    from mjx_guidedog.env.perturbations import TWIST_LEFT, TWIST_RIGHT

    const = variants(follow_cfg)["constant3"][1]
    base = pt.whole_cycle_starts(const)
    cycle = base.episode.start_phase_max_s  # the clip's cycle (s)
    runs = {"twist_left": (TWIST_LEFT, 3.0), "twist_right": (TWIST_RIGHT, 3.0), "none": (TWIST_LEFT, 0.0)}
    key = jax.random.PRNGKey(seed)
    out = {}
    for who in ("base", "mirror image"):
        along, alive = {}, None
        for name, (intent, force) in runs.items():
            cfg = dataclasses.replace(base, perturb=dataclasses.replace(
                base.perturb, feedback_intents=(intent,), feedback_force_n=(force, force)))
            env = GuideDogEnv(cfg, num_envs=episodes)
            ctrl = PolicyController(env, pol) if who == "base" else correction_probe.MirrorImage(env, pol)
            per = jax.device_get(follow_eval.make_follow_eval(env, ctrl, episodes, steps)(key))
            along[name] = np.asarray(per["along_command"], np.float64)
            ok = (np.asarray(per["episode_length"]) >= steps) & (np.asarray(per["feedback_steps"]) > 0)
            alive = ok if alive is None else alive & ok
        # the same key, so the same start phases in every run
        onset = (np.asarray(per["start_clip_t"], np.float64) + follow_cfg.perturb.feedback_off_s[0]) / cycle % 1.0
        # "none" ran with the twist-left sign (+ = heading turned left), so it is the left drift
        out[who] = {"onset_phase": onset[alive].tolist(),
                    "share_left": (along["twist_left"] - along["none"])[alive].tolist(),
                    "share_right": (along["twist_right"] + along["none"])[alive].tolist(),
                    "episodes": episodes, "kept": int(alive.sum())}
        print(f"phase profile / {who}: {out[who]['kept']} of {episodes} episodes kept", flush=True)
    return out


def profile_stats(r: dict) -> dict:
    """Mean shares with standard errors, the paired difference, and the 8-bin profile."""
    import numpy as np

    ph, L, R = (np.asarray(r[k]) for k in ("onset_phase", "share_left", "share_right"))
    se = lambda x: float(x.std(ddof=1) / np.sqrt(len(x))) if len(x) > 1 else float("nan")
    mean = lambda x: float(x.mean()) if len(x) else float("nan")
    b = np.minimum((ph * BINS).astype(int), BINS - 1)
    bins = [{"phase": [i / BINS, (i + 1) / BINS], "n": int((b == i).sum()), "left": mean(L[b == i]),
             "right": mean(R[b == i])} for i in range(BINS)]
    return {"n": int(len(L)), "left": mean(L), "left_se": se(L), "right": mean(R), "right_se": se(R),
            "diff": mean(L - R), "diff_se": se(L - R), "bins": bins}


def plot_profile(res: dict, png: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    fig, axes = plt.subplots(1, len(res), figsize=(6 * len(res), 4), sharey=True, squeeze=False)
    for ax, (who, r) in zip(axes[0], res.items()):
        st = profile_stats(r)
        mids = (np.arange(BINS) + 0.5) / BINS
        ax.scatter(r["onset_phase"], r["share_left"], s=6, alpha=0.3, color="tab:blue")
        ax.scatter(r["onset_phase"], r["share_right"], s=6, alpha=0.3, color="tab:red")
        ax.plot(mids, [x["left"] for x in st["bins"]], "o-", color="tab:blue", label="twist left")
        ax.plot(mids, [x["right"] for x in st["bins"]], "s-", color="tab:red", label="twist right")
        later = np.roll([x["right"] for x in st["bins"]], BINS // 2)  # bin i: the right twist at phase i + 0.5
        ax.plot(mids, later, "s--", color="tab:red", alpha=0.5,
                label="twist right half a cycle later (= left if symmetric)")
        ax.axhline(0, color="k", lw=0.5)
        ax.set(title=f"{who}: mean left {st['left']:+.3f}, right {st['right']:+.3f} rad", xlabel="onset phase (cycles)")
        ax.legend(fontsize=7)
    axes[0][0].set_ylabel("force's share of the turn (rad, > 0 = followed)")
    fig.tight_layout()
    fig.savefig(png, dpi=110)
    plt.close(fig)


def write_profile(a, res: dict, follow_cfg, wall: float, machine: str, device: str) -> None:
    num = lambda x: "n/a" if x != x else f"{x:+.3f}"
    lines = ["# Twist left against twist right in paired episodes over the whole stride", "",
             *pt.run_header(machine, device, wall),
             f"Policy `{pt.repo_path(a.policy)}`; env of `{pt.repo_path(a.run)}` (constant 3 N twist from 1 s for "
             f"{(a.steps - 30) / 30:.1f} s, DR off, start phase uniform over the cycle, reference re-anchored at phase "
             f"{anchors_text(a)}); {a.episodes} episodes of {a.steps} steps, seed {a.seed}, each run three times: "
             "all twist left, all twist right, no force. Kept: the episodes up to the end in all three. Share = heading "
             "change the way the hand pulls minus the no-force episode's (rad; > 0 = followed). Symmetric closed loop: "
             "equal means, and left at phase p = right at p + 0.5.", "",
             "| policy | episodes kept | share, twist left | share, twist right | left - right (paired) |",
             "|---|---|---|---|---|"]
    stats = {who: profile_stats(r) for who, r in res.items()}
    for who, st in stats.items():
        lines.append(f"| {who} | {st['n']} | {num(st['left'])} +- {st['left_se']:.3f} | {num(st['right'])} +- "
                     f"{st['right_se']:.3f} | {num(st['diff'])} +- {st['diff_se']:.3f} |")
    lines += ["", "(+- one standard error over the episodes.) By onset phase (cycles; the clip's right pair is in "
              "stance for phase < 0.5):", "",
              "| policy | onset phase | episodes | share, twist left | share, twist right | twist right half a cycle later |",
              "|---|---|---|---|---|---|"]
    for who, st in stats.items():
        for i, x in enumerate(st["bins"]):
            later = st["bins"][(i + BINS // 2) % BINS]["right"]
            lines.append(f"| {who} | {x['phase'][0]:.3f}-{x['phase'][1]:.3f} | {x['n']} | {num(x['left'])} | "
                         f"{num(x['right'])} | {num(later)} |")
    lines += ["", "![share vs onset phase](phase_profile.png)", ""]
    a.out_dir.mkdir(parents=True, exist_ok=True)
    plot_profile(res, a.out_dir / "phase_profile.png")
    (a.out_dir / "phase_profile.md").write_text("\n".join(lines))
    (a.out_dir / "phase_profile.json").write_text(json.dumps(
        {**run_fields(a, machine, device, wall), "stats": stats, "episodes_data": res}, indent=1))
    print(f"wrote {a.out_dir / 'phase_profile.md'} ({wall:.0f} s)")


def main(argv=None) -> int:
    t0 = time.time()
    a = parse_args(argv)
    import jax

    import correction_probe
    import follow_compare
    from mjx_guidedog import follow_eval, policy as policy_lib
    from mjx_guidedog.controllers import PolicyController
    from mjx_guidedog.env import GuideDogEnv

    machine, device = pt.machine_description(), pt.jax_description()
    env_cfg, _ = follow_compare.residual_env(a.run)
    pol = policy_lib.load(a.policy)
    # unset, the anchoring is the one the base was trained with (a base trained with two anchors
    # per cycle would walk a different reference under one)
    pt.own_episode_settings(a, pol, ("anchor_phase", *pt.ANCHORING_FLAGS))
    follow_cfg = follow_eval.follow_env_config(env_cfg, a.steps)
    follow_cfg = dataclasses.replace(follow_cfg, episode=dataclasses.replace(follow_cfg.episode,
                                                                             anchor_phase=a.anchor_phase,
                                                                             **pt.anchoring_settings(a)))
    if a.phase_profile:
        res = phase_profile(follow_cfg, pol, a.episodes, a.steps, a.seed)
        write_profile(a, res, follow_cfg, time.time() - t0, machine, device)
        return 0
    rows = []
    models = variants(follow_cfg)
    for force, cfg in (models[m] for m in a.models):
        env = GuideDogEnv(cfg, num_envs=a.episodes)
        for who, ctrl in (("base", PolicyController(env, pol)), ("mirror image", correction_probe.MirrorImage(env, pol))):
            per = jax.device_get(follow_eval.make_follow_eval(env, ctrl, a.episodes, a.steps)(jax.random.PRNGKey(a.seed)))
            s = follow_eval.follow_summary(per, a.steps)
            rows.append({"force": force, "policy": who, "fell_rate": s["fell_rate"],
                         **{n: s[f"{n}_along"] for n in INTENTS}})
            print(f"{force} / {who}: " + ", ".join(f"{n} {rows[-1][n]:+.3f}" for n in INTENTS), flush=True)
    standing = standing_yaw(follow_cfg, a.episodes, a.steps, a.seed)
    wall = time.time() - t0
    num = lambda x: "n/a" if x is None or x != x else f"{x:+.3f}"
    lines = ["# Twist left against twist right: the base and its mirror image in the same episodes", "",
             *pt.run_header(machine, device, wall),
             f"Policy `{pt.repo_path(a.policy)}`; env of `{pt.repo_path(a.run)}` (follow evaluation: 1 s walking, "
             f"then 4 s of one intent; DR off; reference re-anchored at phase {anchors_text(a)} of its cycle; {a.episodes} episodes of {a.steps} steps per row, seed {a.seed}, the same "
             "episodes in every row). In a symmetric env the mirror image's twist-left column equals the base's "
             "twist-right column and back (experiments/twist_symmetry.py).", "",
             "| force model | policy | ended early | " + " | ".join(n.replace("_", " ") for n in INTENTS) + " |",
             "|---|---|---|" + "---|" * len(INTENTS)]
    for r in rows:
        lines.append(f"| {r['force']} | {r['policy']} | {r['fell_rate']:.2f} | "
                     + " | ".join(num(r[n]) for n in INTENTS) + " |")
    lines += ["", "Along the command: pull / push in m/s of velocity change the way the hand moves (0 for the constant "
              "model, which has no hand), twist in rad of heading change the way the hand pulls (> 0 = followed).", "",
              f"Standing robot (action 0) under a constant 3 N twist, heading change over the episode: twist left "
              f"{num(standing['twist_left'])} rad, twist right {num(standing['twist_right'])} rad "
              "(a symmetric model: equal and opposite).", ""]
    a.out_dir.mkdir(parents=True, exist_ok=True)
    (a.out_dir / "twist_symmetry.md").write_text("\n".join(lines))
    (a.out_dir / "twist_symmetry.json").write_text(json.dumps(
        {**run_fields(a, machine, device, wall), "models": a.models, "rows": rows, "standing_yaw": standing}, indent=2))
    print(f"wrote {a.out_dir / 'twist_symmetry.md'} ({wall:.0f} s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
