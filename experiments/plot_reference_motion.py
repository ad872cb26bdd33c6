"""Plot the project's pace reference clip: 12 joint trajectories and 4 foot heights over two cycles.

`frame_at` is sampled finely (what the environment sees between the 60 Hz frames); foot heights come
from C MuJoCo kinematics of those samples; the generator's stance phases are shaded.

    JAX_PLATFORMS=cpu python experiments/plot_reference_motion.py [--clip FILE] [--out PNG]
"""

from __future__ import annotations

import argparse
from pathlib import Path

import jax
import jax.numpy as jnp
import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from mjx_guidedog import motion, robot  # noqa: E402
from mjx_guidedog.motion import generate  # noqa: E402

HERE = Path(__file__).resolve().parent


def shade_stance(ax, t, stance, color):
    for a, b in generate._stance_runs(stance):
        ax.axvspan(t[a], t[min(b, len(t) - 1)], color=color, alpha=0.12, lw=0)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--clip", default=str(motion.default_clip_path()))
    ap.add_argument("--out", default=str(HERE / "reference_motion.png"))
    args = ap.parse_args(argv)

    model, spec = robot.default_robot()
    clip = motion.load_clip(args.clip)
    t = np.linspace(0.0, 2 * motion.duration(clip), 2 * (clip.num_frames - 1) * 10 + 1)
    ref = jax.jit(motion.frame_at)(clip, jnp.asarray(t))
    feet = generate.mujoco_feet(model, spec, ref.root_pos, ref.root_quat, ref.joints)
    height = (feet[..., 2] - robot.FOOT_RADIUS) * 100.0  # foot-sphere bottom, cm
    stance = generate.stance_mask(generate.PaceParams(), t)
    q = np.asarray(ref.joints)
    colors = ["tab:red", "tab:blue", "tab:orange", "tab:green"]

    fig, axes = plt.subplots(5, 3, figsize=(13, 13), sharex=True)
    for leg, name in enumerate(robot.LEGS):
        for k, kind in enumerate(("abduction", "hip (thigh)", "knee (calf)")):
            ax = axes[leg, k]
            j = 3 * leg + k
            shade_stance(ax, t, stance[:, leg], colors[leg])
            ax.plot(t, q[:, j], color=colors[leg])
            ax.plot(np.arange(2 * clip.num_frames - 1) * clip.frame_dt,
                    np.concatenate([np.asarray(clip.joints[:, j]), np.asarray(clip.joints[1:, j])]),
                    ".", color="k", ms=2.5)
            ax.axhline(robot.DEFAULT_POSE[j], color="0.6", lw=0.7, ls="--")
            ax.set_title(f"{name} {kind}", fontsize=9)
            ax.set_xlim(t[0], t[-1])
            if k == 0:
                ax.set_ylabel("rad")
    axes[4, 1].remove()
    axes[4, 2].remove()
    ax = fig.add_subplot(5, 1, 5)
    axes[4, 0].remove()
    for leg, name in enumerate(robot.LEGS):
        front = name[0] == "F"  # rear legs drawn thin over the thick front ones (pairs coincide)
        ax.plot(t, height[:, leg], color=colors[leg], label=name, lw=3.5 if front else 1.3,
                alpha=0.5 if front else 1.0, ls="-" if front else "--")
    for leg in (0, 1):  # one shade per lateral pair (FR = RR, FL = RL)
        shade_stance(ax, t, stance[:, leg], colors[leg])
    ax.axhline(0.0, color="k", lw=0.7)
    ax.set_xlabel("time (s)")
    ax.set_ylabel("foot bottom height (cm)")
    ax.set_xlim(t[0], t[-1])
    ax.legend(ncol=4, fontsize=8, loc="upper right")
    ax.set_title("foot heights (MuJoCo kinematics); shaded: stance (red right pair, blue left pair)",
                 fontsize=9)
    fig.suptitle(f"{Path(args.clip).name}: pace {motion.forward_speed(clip):.3f} m/s, cycle "
                 f"{motion.duration(clip):.4f} s, frame_at sampled at 600 Hz (dots: 60 Hz frames)")
    fig.tight_layout()
    fig.savefig(args.out, dpi=110)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
