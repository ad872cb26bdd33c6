"""Plot one training person's harness force (3 axes, N) and treadmill speed across a speed change.

    python experiments/plot_gait_force.py [--person P01] [--window 20]   # -> experiments/gait_force.png

What the environment sees: the person's recording from gait_data/ loaded into the GaitBank at the
control rate (dt = 0.033 s) and read with force_at and the default gain / mask.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from mjx_guidedog.gait import DEFAULT_GAIN, DEFAULT_MASK, bank_ids, force_at, load_bank  # noqa: E402

OUT = Path(__file__).resolve().parent / "gait_force.png"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--person", default=None, help="a training subject id (default: the first)")
    ap.add_argument("--window", type=float, default=20.0, help="seconds shown around the first ramp")
    args = ap.parse_args(argv)
    ids = bank_ids("train")
    person = args.person or ids[0]
    if person not in ids:
        print(f"error: {person} is not a training subject ({', '.join(ids)})", file=sys.stderr)
        return 2
    bank = load_bank("train", dt=0.033)
    p = ids.index(person)
    n = int(bank.length[p])
    steps = jnp.arange(n)
    force = np.asarray(jax.vmap(lambda i: force_at(bank, p, i, DEFAULT_GAIN, DEFAULT_MASK))(steps))
    speed = np.asarray(bank.speed[p, :n])
    t = np.arange(n) * bank.dt
    # first ramp: where the belt speed first leaves its initial plateau
    moving = np.flatnonzero(np.abs(speed - speed[0]) > 0.005)
    start = t[moving[0]] if len(moving) else 0.0
    lo = max(0.0, start - 0.35 * args.window)
    sel = (t >= lo) & (t <= lo + args.window)

    fig, (ax_f, ax_v) = plt.subplots(2, 1, figsize=(10, 6), sharex=True,
                                     gridspec_kw={"height_ratios": [3, 1]})
    for j, (name, color) in enumerate(zip(("fore-aft", "lateral", "vertical"),
                                          ("tab:blue", "tab:green", "tab:red"))):
        ax_f.plot(t[sel], force[sel, j], color=color, lw=0.9, label=name)
    norm = np.linalg.norm(force, axis=1)
    ax_f.set_ylabel("harness force (N)")
    ax_f.set_title(f"{person} ({float(bank.mass[p]):.1f} kg): F = {DEFAULT_GAIN} x mass x trunk "
                   f"acceleration, mask {tuple(float(m) for m in DEFAULT_MASK)}; whole-trial peak "
                   f"|F| {norm.max():.1f} N, RMS {np.sqrt(np.mean(norm**2)):.1f} N", fontsize=9)
    ax_f.legend(loc="upper right", fontsize=8, ncol=3)
    ax_f.grid(alpha=0.3)
    ax_v.plot(t[sel], speed[sel], color="k")
    ax_v.set_ylabel("treadmill (m/s)")
    ax_v.set_xlabel(f"time (s), control rate {1 / bank.dt:.1f} Hz")
    ax_v.grid(alpha=0.3)
    fig.tight_layout()
    tmp = OUT.with_name(".gait_force.tmp.png")
    fig.savefig(tmp, dpi=110)
    plt.close(fig)
    os.replace(tmp, OUT)
    print(f"wrote {OUT}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
