"""A Fig. 3-style filmstrip: the robot walking under the human gait force, the harness force drawn
as an arrow at the handle, N frames side by side over a trace of the force.

    python experiments/filmstrip.py [--policy PATH] [--perturb gait] [--gait-split heldout]
        [--frames 8] [--steps 600] [--candidates 8] [--seed 0] [--width 320] [--height 240]
        [--arrow-m-per-n 0.02] [--out experiments/results/filmstrip.png] [--tiny]

The rollout is the MJX env itself (mjx_guidedog.env.GuideDogEnv with the policy's training config
made an evaluation config: no curriculum, `--steps` long episodes, the chosen perturbation, domain
randomisation off): `--candidates` episodes in one jitted lax.scan, recording qpos and the force
applied at the handle (`info["env"].handle_force`, world frame, N) at every control step. The
candidate that stays up longest is shown (stated in the md, with every candidate's length), from
its start to its last step before a fall or the time limit, at `--frames` evenly spaced times.
Each frame is the recorded qpos put into a C MjData (mj_forward) and rendered offscreen
(mujoco.Renderer) by a camera that follows the trunk; the handle force is an arrow geom
(mjv_connector) added to the renderer's scene from the handle site, `--arrow-m-per-n` metres per
newton (0.02: a 10 N force is 0.2 m long).

Rendering backend: MUJOCO_GL=egl on a machine with an NVIDIA GPU (/dev/nvidia0 present), else
MUJOCO_GL=osmesa (Debian's libosmesa6, software rendering on the CPU); a MUJOCO_GL already set is
kept. The md names the backend used. Without a working backend the script says so and exits 3
(tests skip on that code) before any simulation.

Outputs: OUT (the PNG), OUT with .md (command, machine, device, backend, policy, episode choice,
wall times) and .json (the shown episode's force trace and frame times).

--tiny (CI): 4 frames, 2 candidates, 120 steps, 200 x 150 pixels, XLA CPU at -O0, out
experiments/results/filmstrip_tiny.png.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import paper_tables as pt  # noqa: E402

DEFAULT_POLICY = pt.HERE / "results" / "pretrain_gpu_h100_both_rsi" / "policy.msgpack"
RENDER_UNAVAILABLE = 3
TINY = {"frames": 4, "candidates": 2, "steps": 120, "width": 200, "height": 150,
        "out": pt.HERE / "results" / "filmstrip_tiny.png"}
FULL = {"frames": 8, "candidates": 8, "steps": 600, "width": 320, "height": 240,
        "out": pt.HERE / "results" / "filmstrip.png"}


def choose_gl_backend() -> str:
    """MUJOCO_GL if set; else egl with an NVIDIA device, else osmesa. Call before importing mujoco."""
    if not os.environ.get("MUJOCO_GL"):
        os.environ["MUJOCO_GL"] = "egl" if Path("/dev/nvidia0").exists() else "osmesa"
    os.environ.setdefault("PYOPENGL_PLATFORM", os.environ["MUJOCO_GL"])
    return os.environ["MUJOCO_GL"]


def probe_renderer(model) -> str | None:
    """None when offscreen rendering works, else the reason."""
    import mujoco

    try:
        r = mujoco.Renderer(model, 32, 32)
        try:
            r.update_scene(mujoco.MjData(model))
            r.render()
        finally:
            r.close()
    except Exception as e:  # no OpenGL backend (libosmesa6 / EGL missing)
        return f"{type(e).__name__}: {e}"
    return None


def rollout(policy, perturb: str, gait_split: str, steps: int, candidates: int, seed: int):
    """(env, init_qpos (C, nq), qpos (T, C, nq), handle_force (T, C, 3), done (T, C),
    truncation (T, C)) as numpy; output t is the state after step t + 1 (a reset one when done)."""
    import jax
    import numpy as np

    from mjx_guidedog.env import GuideDogEnv
    from mjx_guidedog.evaluation import eval_env_config

    cfg = eval_env_config(policy.env_config, steps, perturb, gait_split, dr=False)
    env = GuideDogEnv(cfg, num_envs=candidates)

    def run(pol, key):
        state = jax.vmap(env.reset)(jax.random.split(key, candidates))

        def body(s, _):
            n = jax.vmap(env.step)(s, pol.act(s.obs))
            return n, (n.pipeline_state.qpos, n.info["env"].handle_force, n.done, n.info["truncation"])

        _, out = jax.lax.scan(body, state, None, length=steps)
        return state.pipeline_state.qpos, out

    q0, (qpos, force, done, trunc) = jax.device_get(jax.jit(run)(policy, jax.random.PRNGKey(seed)))
    return env, np.asarray(q0), np.asarray(qpos), np.asarray(force), np.asarray(done), np.asarray(trunc)


def first_done(done):
    """Per candidate, the scan index of the step that ended its first episode (a fall or the time
    limit), or T when none did."""
    import numpy as np

    T = done.shape[0]
    hit = done > 0
    return np.where(hit.any(0), hit.argmax(0), T)


def render_frames(env, qposes, forces, width: int, height: int, m_per_n: float):
    import mujoco
    import numpy as np

    m = env.mj_model
    d = mujoco.MjData(m)
    site = env.spec.handle_site
    r = mujoco.Renderer(m, height, width)
    opt = mujoco.MjvOption()
    opt.sitegroup[:] = 1
    imgs = []
    try:
        for q, f in zip(qposes, forces):
            d.qpos[:] = q
            d.qvel[:] = 0.0
            mujoco.mj_forward(m, d)
            cam = mujoco.MjvCamera()
            # side view from the robot's right, slightly from behind, following the trunk; high
            # enough to show the handle (0.42 m above the trunk origin) and the arrow
            w, x, y, z = d.qpos[3:7]
            yaw = np.degrees(np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z)))
            cam.lookat[:] = [d.qpos[0], d.qpos[1], 0.36]
            # the same view relative to the robot's heading in every frame (it turns as it walks)
            cam.distance, cam.azimuth, cam.elevation = 1.35, yaw + 75.0, -10.0
            r.update_scene(d, cam, opt)
            scn = r.scene
            fn = float(np.linalg.norm(f))
            if fn > 0.5 and scn.ngeom < scn.maxgeom:
                p0 = d.site_xpos[site].astype(np.float64)
                g = scn.geoms[scn.ngeom]
                mujoco.mjv_initGeom(g, mujoco.mjtGeom.mjGEOM_ARROW, np.zeros(3), np.zeros(3), np.eye(3).ravel(),
                                    np.array([0.95, 0.1, 0.1, 1.0], np.float32))
                mujoco.mjv_connector(g, mujoco.mjtGeom.mjGEOM_ARROW, 0.015, p0, p0 + m_per_n * np.asarray(f, np.float64))
                scn.ngeom += 1
            imgs.append(r.render().copy())
    finally:
        r.close()
    return imgs


def compose(imgs, times, fnorm, trace_t, trace_f, png: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from mjx_guidedog.metrics import save_figure

    n = len(imgs)
    aspect = imgs[0].shape[0] / imgs[0].shape[1]
    w = max(2.2 * n, 8.0)
    fig = plt.figure(figsize=(w, w / n * aspect * 1.25 + 2.2))
    gs = fig.add_gridspec(2, n, height_ratios=(w / n * aspect * 1.25, 2.0), hspace=0.25, wspace=0.03)
    for i, (img, t, f) in enumerate(zip(imgs, times, fnorm)):
        ax = fig.add_subplot(gs[0, i])
        ax.imshow(img)
        ax.set_axis_off()
        ax.set_title(f"t = {t:.1f} s\n|F| = {f:.0f} N", fontsize=8)
    ax = fig.add_subplot(gs[1, :])
    for k, name in enumerate(("x (world)", "y (world)", "z (world)")):
        ax.plot(trace_t, trace_f[:, k], lw=1.0, label=f"F {name}")
    ax.plot(trace_t, (trace_f ** 2).sum(1) ** 0.5, "k", lw=1.4, label="|F|")
    for t in times:
        ax.axvline(t, color="0.6", lw=0.8, ls=":")
    ax.set_xlabel("time (s)")
    ax.set_ylabel("handle force (N)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, ncol=4, loc="upper left")
    fig.suptitle(title, fontsize=9, y=1.0 + 0.3 / fig.get_size_inches()[1])
    save_figure(fig, png, palette=False, bbox_inches="tight")


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__)
    p.add_argument("--tiny", action="store_true")
    p.add_argument("--policy", type=Path, default=DEFAULT_POLICY)
    p.add_argument("--perturb", choices=("gait", "both", "none", "random"), default="gait")
    p.add_argument("--gait-split", choices=("heldout", "train", "all"), default="heldout")
    p.add_argument("--frames", type=int, default=None)
    p.add_argument("--steps", type=int, default=None)
    p.add_argument("--candidates", type=int, default=None)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--width", type=int, default=None)
    p.add_argument("--height", type=int, default=None)
    p.add_argument("--arrow-m-per-n", type=float, default=0.02)
    p.add_argument("--out", type=Path, default=None)
    a = p.parse_args(argv)
    pt.fill_unset(a, TINY if a.tiny else FULL)
    if a.frames < 1 or a.steps < 1 or a.candidates < 1 or a.width < 16 or a.height < 16:
        p.error("--frames, --steps, --candidates must be >= 1 and the image at least 16 x 16")
    return a


def main(argv=None) -> int:
    t_start = time.time()
    a = parse_args(argv)
    backend = choose_gl_backend()
    cache = pt.setup_jax_env(a.tiny)
    machine = pt.machine_description()
    cache_at_start = pt.cache_note(cache)
    from mjx_guidedog import robot

    why = probe_renderer(robot.load_model())
    if why:
        print(f"offscreen rendering unavailable with MUJOCO_GL={backend} ({why}); install libosmesa6 "
              "(CPU) or use MUJOCO_GL=egl (GPU)", file=sys.stderr)
        return RENDER_UNAVAILABLE
    pt.enable_compile_cache(cache)
    import numpy as np

    from mjx_guidedog import policy as policy_lib
    from mjx_guidedog.errors import GuidedogInputError

    try:
        pol = policy_lib.load(a.policy)
    except GuidedogInputError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    t0 = time.time()
    env, q0, qpos, force, done, trunc = rollout(pol, a.perturb, a.gait_split, a.steps, a.candidates, a.seed)
    t_roll = time.time() - t0
    ends = first_done(done)
    lengths = np.minimum(ends + 1, a.steps)  # episode length in control steps (evaluation.py's count)
    c = int(np.argmax(ends))
    L = int(ends[c])  # scan outputs 0..L-1 are states before the ending step (output L is a reset one)
    # state k (k = 0..L): k = 0 the reset state, k >= 1 the state after step k; the force shown with
    # state k is the one applied during the step that led to it (none for k = 0)
    states = np.concatenate([q0[c][None], qpos[:L, c]], 0)
    forces = np.concatenate([np.zeros((1, 3)), force[:L, c]], 0)
    dt = env.ctrl_dt
    idx = np.unique(np.round(np.linspace(0, L, a.frames)).astype(int))
    t1 = time.time()
    imgs = render_frames(env, states[idx], forces[idx], a.width, a.height, a.arrow_m_per_n)
    t_render = time.time() - t1
    times = idx * dt
    fnorm = np.linalg.norm(forces[idx], axis=1)
    trace_t = np.arange(L + 1) * dt
    travel = float(np.linalg.norm(states[-1, :2] - states[0, :2]))  # m, start to last shown state
    speed = travel / max(L * dt, 1e-9)
    from mjx_guidedog.motion import forward_speed

    clip_speed = forward_speed(env.clip)
    if L >= a.steps or trunc[L, c] > 0:
        ended = f"reached the time limit ({a.steps} steps)"
    else:
        ended = f"fell at step {L + 1} ({(L + 1) * dt:.2f} s)"
    policy_name = pt.repo_path(a.policy)
    title = (f"{a.policy.parent.name}/{a.policy.name}: perturbation {a.perturb} ({a.gait_split} people), "
             f"candidate {c} of {a.candidates} (longest), {ended}\nred arrow = handle force, "
             f"{a.arrow_m_per_n * 100:g} cm per N")
    compose(imgs, times, fnorm, trace_t, forces, a.out, title)
    import jax

    total = time.time() - t_start
    active = float((np.linalg.norm(forces, axis=1) > 0).mean())
    md = (f"# Filmstrip (Fig. 3 style): the robot under the human gait force at the harness\n\n"
          f"![filmstrip]({a.out.name})\n\n"
          f"Command: `{pt.command_line()}`\n\n"
          f"Machine: {machine}. JAX device for the rollout: {pt.jax_description()}; {cache_at_start}. Rendering: "
          f"`mujoco.Renderer` offscreen with MUJOCO_GL={backend}"
          f"{' (OSMesa software rendering on the CPU)' if backend == 'osmesa' else ''}"
          f"{' (EGL on the GPU)' if backend == 'egl' else ''}, {a.width} x {a.height} per frame.\n\n"
          f"Policy: `{policy_name}`. Rollout: the MJX env, {a.candidates} candidate episode(s) of at most {a.steps} "
          f"control steps ({a.steps * dt:.1f} s), perturbation `{a.perturb}` (gait people: {a.gait_split}), "
          f"domain randomisation off, deterministic policy, seed {a.seed}. Episode length (control steps) per "
          f"candidate: {', '.join(map(str, lengths.tolist()))}; shown: candidate {c}, the longest, which {ended}. "
          f"It covered {travel:.2f} m in {L * dt:.1f} s "
          f"(straight-line, {speed:.2f} m/s; the reference clip's mean is {clip_speed:.2f} m/s). The handle force was on during {active * 100:.0f}% of the shown steps (the gait force comes in "
          f"on/off intervals; each episode starts with an off interval of 1-3 s).\n\n"
          f"Frames at t = {', '.join(f'{t:.2f}' for t in times)} s; the red arrow starts at the handle and is "
          f"{a.arrow_m_per_n} m per N of the force applied there during the preceding control step (frames "
          f"with |F| < 0.5 N have none). Below: the force's world components and magnitude over the episode.\n\n"
          f"Wall time: rollout {t_roll:.0f} s (compile included), rendering {t_render:.1f} s, whole command "
          f"{total:.0f} s.\n")
    a.out.parent.mkdir(parents=True, exist_ok=True)
    pt.write_atomic(a.out.with_suffix(".md"), md)
    blob = {"command": pt.command_line(), "machine": machine, "device": pt.jax_description(), "mujoco_gl": backend,
            "policy": policy_name, "perturb": a.perturb, "gait_split": a.gait_split, "seed": a.seed,
            "steps": a.steps, "candidates": a.candidates, "lengths": lengths.tolist(), "shown": c,
            "ended": ended, "travel_m": travel, "mean_speed_mps": speed, "ctrl_dt": dt, "frame_steps": idx.tolist(), "frame_times_s": times.tolist(),
            "frame_force_n": forces[idx].tolist(), "force_trace_n": forces.tolist(),
            "wall_time_s": {"rollout": t_roll, "render": t_render, "total": total},
            "jax_version": jax.__version__}
    pt.write_atomic(a.out.with_suffix(".json"), json.dumps(blob, indent=1))
    print(md)
    print(f"wrote {a.out} (+ .md, .json) in {total:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
