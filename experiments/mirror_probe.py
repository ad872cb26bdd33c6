"""Is the walking base's gait left-right symmetric, and does its mirror image walk?

    python experiments/mirror_probe.py [--policy PATH] [--betas 0 0.25 0.5 0.75 1] [--episodes 32]
        [--steps 300] [--seed 0] [--out-dir DIR] [--tiny]

The walking base drifts right (-0.11 rad/s with no force) and no correction of the residual's size
turns it left (results/correction_probe). The A1, its harness and the pace clip are left-right
symmetric (the clip exactly so, half a stride apart: tests/test_mirror.py), so a symmetric gait
would have equal authority both ways, and the base's mirror image a_m(s) = M_a pi(M_o s)
(mjx_guidedog/mirror.py) would be a second walking policy drifting left: blending the two,
pi + beta (a_m - pi), would steer with no training at all. Both hold only if the base's own gait
is close to symmetric. This script measures that and tries the blend.

1. Gait symmetry: the base walks `--episodes` episodes of `--steps` control steps (no perturbation,
   DR off, deterministic). The gait's limit cycle is the least-squares fit, over the steps after the
   first 2 s, of a few Fourier harmonics of the clip's stride phase (one 0.633 s pace stride per
   clip loop) to each joint's action (and angle). Its mirror half a stride later, M a(phi + 1/2),
   is compared with a(phi): the RMS difference over the stride (per joint, normalised action
   units / rad) against the stride-to-stride spread (RMS of the samples about the fit). A symmetric
   gait has an asymmetry well below its spread; the reference clip itself has about 0.
2. The mirror blend: the same episodes with pi + beta (a_m - pi) from 1 s on (the base alone
   before), for each `--betas`: episodes that reached the step limit, the mean yaw rate (rad/s,
   > 0 = left) over the steps it was up after 1 s, the mean forward speed.

Outputs in OUT_DIR: mirror_probe.md (command, machine, device, wall time, tables), mirror_probe.png
(limit cycles of the four abduction joints against their mirrors; asymmetry vs spread per joint;
the blend's yaw rate and survival vs beta), mirror_probe.json. --tiny (CI, CPU): 2 episodes x 80
steps, betas 0 and 1.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import paper_tables as pt  # noqa: E402

FULL = {"betas": [0.0, 0.25, 0.5, 0.75, 1.0], "episodes": 32, "steps": 300,
        "out_dir": pt.HERE / "results" / "mirror_probe"}
TINY = {"betas": [0.0, 1.0], "episodes": 2, "steps": 80, "out_dir": Path("runs") / "mirror_probe_tiny"}
SETTLE = 60  # control steps (2 s) before the limit cycle is averaged
BLEND_START = 30  # control steps (1 s) of the base alone before the blend acts, as in the follow evaluation


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__)
    p.add_argument("--tiny", action="store_true", help="CPU-sized CI version")
    p.add_argument("--policy", type=Path, default=pt.WALKING, help="policy.msgpack (default: the walking H100 policy)")
    p.add_argument("--betas", type=float, nargs="+", default=None, help="blend weights (0 = base, 1 = its mirror)")
    p.add_argument("--episodes", type=int, default=None)
    p.add_argument("--steps", type=int, default=None, help="control steps per episode")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out-dir", type=Path, default=None)
    a = p.parse_args(argv)
    pt.fill_unset(a, TINY if a.tiny else FULL)
    if a.episodes < 1:
        p.error("--episodes must be >= 1")
    if a.steps < SETTLE + 19:
        p.error(f"--steps must be >= {SETTLE + 19} (2 s of settling, then at least one stride)")
    if any(not -1 <= b <= 2 for b in a.betas):
        p.error("--betas must lie in [-1, 2]")
    if not a.policy.is_file():
        p.error(f"--policy: {a.policy} does not exist")
    return a


HARMONICS = 6  # Fourier harmonics of the stride phase in the limit-cycle fit
GRID = 64  # phases at which the fitted limit cycle is compared with its mirror


def fourier(phase):
    """(n,) stride phase in [0, 1) -> (n, 1 + 2 HARMONICS) basis [1, cos 2 pi k phi, sin 2 pi k phi]."""
    k = np.arange(1, HARMONICS + 1)
    w = 2 * np.pi * np.asarray(phase)[:, None] * k
    return np.concatenate([np.ones((len(phase), 1)), np.cos(w), np.sin(w)], 1)


def symmetry(x, phase, mirror_fn):
    """x (n, 12) samples at stride phases (n,) -> (limit cycle on GRID phases (GRID, 12), its mirror
    half a stride later (GRID, 12), asymmetry RMS per joint (12,), spread RMS about the cycle (12,)).
    The limit cycle is the least-squares Fourier fit of x in the phase."""
    coef, *_ = np.linalg.lstsq(fourier(phase), x, rcond=None)
    grid = np.arange(GRID) / GRID
    cycle = fourier(grid) @ coef
    mirrored = mirror_fn(fourier((grid + 0.5) % 1.0) @ coef)
    asym = np.sqrt(np.mean(np.square(mirrored - cycle), 0))
    spread = np.sqrt(np.mean(np.square(x - fourier(phase) @ coef), 0))
    return cycle, mirrored, asym, spread


def plot(sym, clip_asym, rows, png: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from mjx_guidedog.metrics import save_figure
    from mjx_guidedog.robot import JOINT_NAMES

    fig, axes = plt.subplots(1, 3, figsize=(16, 4.2))
    cycle, mirrored = np.asarray(sym["action"]["cycle"]), np.asarray(sym["action"]["mirrored"])
    steps = np.arange(cycle.shape[0]) / cycle.shape[0]
    for j in (0, 3, 6, 9):  # the abduction joints: what a sideways-drifting gait does differently
        line, = axes[0].plot(steps, cycle[:, j], "-", label=JOINT_NAMES[j].replace("_joint", ""))
        axes[0].plot(steps, mirrored[:, j], ":", color=line.get_color())
    axes[0].set(title="base limit cycle (solid) vs its mirror half a stride later (dotted)",
                xlabel="stride phase", ylabel="action (normalised)")
    axes[0].legend(fontsize=8)
    x = np.arange(12)
    axes[1].bar(x - 0.3, sym["action"]["asymmetry"], 0.3, label="base: asymmetry")
    axes[1].bar(x, sym["action"]["spread"], 0.3, label="base: stride-to-stride spread")
    axes[1].bar(x + 0.3, clip_asym, 0.3, label="reference clip: asymmetry")
    axes[1].set_xticks(x, [j.replace("_joint", "") for j in JOINT_NAMES], rotation=60, fontsize=7)
    axes[1].set(title="action, RMS over the stride (normalised units)")
    axes[1].legend(fontsize=8)
    betas = [r["beta"] for r in rows]
    axes[2].plot(betas, [r["yaw_rate"] for r in rows], "o-", label="yaw rate (rad/s, > 0 left)")
    axes[2].plot(betas, [r["survived"] for r in rows], "s--", label="reached the step limit")
    axes[2].axhline(0, color="k", lw=0.8)
    axes[2].set(title="mirror blend pi + beta (a_m - pi) from 1 s on", xlabel="beta")
    axes[2].legend(fontsize=8)
    for ax in axes:
        ax.grid(alpha=0.3)
    fig.tight_layout()
    save_figure(fig, png)


def main(argv=None) -> int:
    t0 = time.time()
    a = parse_args(argv)
    import jax
    import jax.numpy as jnp

    from mjx_guidedog import mirror, motion, policy as policy_lib, quat as Q
    from mjx_guidedog.env import GuideDogEnv
    from mjx_guidedog.env.control import target_to_action
    from mjx_guidedog.evaluation import eval_env_config
    from mjx_guidedog.progress import Progress
    from mjx_guidedog.robot import JOINT_NAMES

    machine, device = pt.machine_description(), pt.jax_description()
    pol = policy_lib.load(a.policy)
    # a time limit one step past the rollout: `done` within it is always a fall
    env = GuideDogEnv(eval_env_config(pol.env_config, a.steps + 1, "none", dr=False), num_envs=a.episodes)
    E = a.episodes

    @jax.jit
    def run(key, beta):
        s = jax.vmap(env.reset)(jax.random.split(key, E))
        yaw0 = Q.yaw(s.pipeline_state.qpos[:, 3:7])

        def body(c, _):
            s, alive, n, yaw_start, yaw, fwd = c
            o = s.obs[..., : pol.obs_dim]
            a_base = pol.act(o)
            b = jnp.where(s.info["steps"] >= BLEND_START, beta, 0.0)
            act = mirror.blend(a_base, mirror.mirrored_act(pol, o), b)
            nx = jax.vmap(env.step)(s, act)
            up = alive & (nx.done == 0)
            counted = up & (s.info["steps"] >= BLEND_START)
            yaw_now = Q.yaw(nx.pipeline_state.qpos[:, 3:7])
            yaw_start = jnp.where(s.info["steps"] == BLEND_START, yaw_now, yaw_start)
            out = (nx, up, n + counted, yaw_start, jnp.where(counted, yaw_now, yaw),
                   fwd + counted * nx.metrics["forward_speed"])
            phase = (env.clip_time(s.info["env"], s.info["steps"]) / env.clip_duration) % 1.0
            return out, (act, s.pipeline_state.qpos[:, env.qadr], phase)

        init = (s, jnp.ones(E, bool), jnp.zeros(E), yaw0, yaw0, jnp.zeros(E))
        (_, alive, n, yaw_start, yaw, fwd), trace = jax.lax.scan(body, init, None, a.steps)
        dyaw = (yaw - yaw_start + jnp.pi) % (2 * jnp.pi) - jnp.pi
        return dict(n=n, yaw_rate=dyaw / jnp.maximum(n, 1) / env.ctrl_dt, forward=fwd / jnp.maximum(n, 1),
                    survived=alive), trace

    bar = Progress(len(a.betas) + 1, unit="rollouts", desc="mirror probe")
    res, (acts, joints, phases) = jax.device_get(run(jax.random.PRNGKey(a.seed), 0.0))
    bar.update(1)
    if not np.asarray(res["survived"]).all():
        raise SystemExit(f"mirror_probe: {a.policy} fell in a force-free episode; its gait has no limit cycle to compare")
    np_mirror = lambda x: np.asarray(mirror.mirror_action(jnp.asarray(x, jnp.float32)))
    sym = {}
    ph = np.asarray(phases)[SETTLE:].reshape(-1)
    for name, x in (("action", np.asarray(acts)), ("joint_angle", np.asarray(joints))):
        cycle, mirrored, asym, spread = symmetry(x[SETTLE:].reshape(-1, 12), ph, np_mirror)
        # the limit cycles at 1e-4 (normalised units / rad): what the plot needs, a third of the bytes
        sym[name] = {"cycle": cycle.round(4).tolist(), "mirrored": mirrored.round(4).tolist(), "asymmetry": asym.tolist(),
                     "spread": spread.tolist()}
    grid = np.arange(4 * GRID) / (4 * GRID)  # the clip's own joint angles, as actions, over one stride
    clip_act = np.asarray(target_to_action(motion.frame_at(env.clip, jnp.asarray(grid * env.clip_duration, jnp.float32)).joints))
    _, _, clip_asym, _ = symmetry(clip_act, grid, np_mirror)
    rows = []
    for beta in a.betas:
        # beta = 0 is the base run above (the same key, the same episodes)
        out = res if beta == 0.0 else jax.device_get(run(jax.random.PRNGKey(a.seed), beta)[0])
        r = {k: np.asarray(v) for k, v in out.items()}
        rows.append({"beta": beta, "survived": float(r["survived"].mean()), "yaw_rate": float(r["yaw_rate"].mean()),
                     "yaw_rate_std": float(r["yaw_rate"].std()), "forward_speed": float(r["forward"].mean()),
                     "steps_up": float(r["n"].mean() + BLEND_START)})
        bar.update(1, beta=beta)
    bar.close()
    wall = time.time() - t0
    a.out_dir.mkdir(parents=True, exist_ok=True)
    plot(sym, clip_asym.tolist(), rows, a.out_dir / "mirror_probe.png")
    act_s, jnt_s = sym["action"], sym["joint_angle"]
    lines = ["# The walking base's gait against its mirror image", "",
             *pt.run_header(machine, device, wall),
             f"Policy `{pt.repo_path(a.policy)}`; {E} episodes x {a.steps} control steps, no perturbation, DR off, "
             f"deterministic, seed {a.seed} (experiments/mirror_probe.py). Limit cycle: the least-squares fit of "
             f"{HARMONICS} Fourier harmonics of the clip's stride phase ({env.clip_duration:.3f} s stride) to the steps "
             f"after the first {SETTLE}; its mirror is M x(phi + 1/2) (legs swapped, abduction negated, half a stride "
             "later); spread: the RMS of the samples about the fit.", "",
             "Gait symmetry (RMS over the stride, mean over the 12 joints): a symmetric gait's asymmetry is well "
             "below its stride-to-stride spread.", "",
             "| quantity | asymmetry | stride-to-stride spread | reference clip's asymmetry |", "|---|---|---|---|",
             f"| action (normalised units) | {np.mean(act_s['asymmetry']):.3f} | {np.mean(act_s['spread']):.3f} | "
             f"{np.mean(clip_asym):.3f} |",
             f"| joint angle (rad) | {np.mean(jnt_s['asymmetry']):.3f} | {np.mean(jnt_s['spread']):.3f} | |", "",
             "Per joint (action asymmetry / spread):", "",
             "| " + " | ".join(j.replace("_joint", "") for j in JOINT_NAMES) + " |", "|" + "---|" * 12,
             "| " + " | ".join(f"{x:.2f} / {y:.2f}" for x, y in zip(act_s["asymmetry"], act_s["spread"])) + " |", "",
             f"Mirror blend pi + beta (a_m - pi) from step {BLEND_START} on (the base alone before it); yaw rate and "
             "forward speed over the steps it was up after that:", "",
             "| beta | reached the step limit | mean steps up | yaw rate (rad/s, > 0 = left; mean +- std) | forward speed (m/s) |",
             "|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['beta']:g} | {r['survived']:.2f} | {r['steps_up']:.0f} | {r['yaw_rate']:+.3f} +- "
                     f"{r['yaw_rate_std']:.3f} | {r['forward_speed']:.2f} |")
    lines += ["", "![mirror probe](mirror_probe.png)", ""]
    (a.out_dir / "mirror_probe.md").write_text("\n".join(lines))
    (a.out_dir / "mirror_probe.json").write_text(json.dumps(
        {"command": pt.command_line(), "machine": machine, "device": device, "wall_s": wall,
         "policy": pt.repo_path(a.policy), "episodes": E, "steps": a.steps, "seed": a.seed, "harmonics": HARMONICS,
         "settle": SETTLE, "blend_start": BLEND_START, "symmetry": sym, "clip_asymmetry": clip_asym.tolist(),
         "blend": rows}, indent=2))
    print(f"wrote {a.out_dir / 'mirror_probe.md'} ({wall:.0f} s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
