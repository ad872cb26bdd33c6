"""The human-gait harness force: F(t) = gain x mass x a(t) (x) mask (PAPER III-A, REFERENCE §9).

a(t) is the person's lower-trunk acceleration in the walking frame (fore-aft, lateral, vertical;
m/s^2), mass in kg, F in N on the robot at the harness handle, same frame (a forward surge of the
person pushes the handle, and the robot, forward).

Why a transmission gain (a modelling choice the paper leaves implicit): mass x raw acceleration is
the force that accelerates the person's whole body; for 70 kg that is 150-300 N vertical peaks,
more than the robot's whole weight (about 122-128 N), and the person's legs, not the handle, carry
that. A relaxed hand on a rigid handle passes on roughly what it takes to move the arm with the
trunk. Two independent estimates agree:
  * inertial: the arm (upper arm 2.8% + forearm 1.6% + hand 0.6% = 5% of body mass, Dempster /
    Winter segment tables) follows the shoulder, so F ~ 0.05 m a;
  * elastic: the trunk's vertical excursion at the step frequency is a / (2 pi f)^2, about 2.3 cm
    amplitude at 1.25 m/s; through an arm endpoint stiffness of 300-500 N/m that is 7-12 N, the
    same as 0.05 x 72 kg x (sqrt(2) x 1.8 m/s^2) = 9 N.
So DEFAULT_GAIN = 0.05 (dimensionless: the fraction of body mass coupled to the handle) and
DEFAULT_MASK = (1, 1, 1): a rigid handle transmits all three axes; the mask is there to study
single axes (e.g. (1, 0, 0) fore-aft only). With these defaults the generated people (63-87 kg)
give, over their 0.5-1.8 m/s treadmill trials at the control rate, peak |F| of 24-44 N and RMS
|F| of 6-10 N (gait_data/README.md lists them per person): 20-35% of the robot's weight at peak,
a real perturbation that neither lifts nor drags a 12.5 kg robot.
"""

from __future__ import annotations

import numpy as np

DEFAULT_GAIN = 0.05  # fraction of the person's mass whose trunk acceleration reaches the handle
DEFAULT_MASK = np.array([1.0, 1.0, 1.0], dtype=np.float32)  # (fore-aft, lateral, vertical) weights
# Plausible band for a hand on a rigid handle (per-trial peak / RMS of |F| at the control rate, N):
# a noticeable push (>= 15 N) but under 40% of the robot's ~122 N weight; tests check the default
# people stay inside.
PLAUSIBLE_PEAK_N = (15.0, 50.0)
PLAUSIBLE_RMS_N = (4.0, 15.0)


def harness_force(accel, mass, gain=DEFAULT_GAIN, mask=DEFAULT_MASK):
    """F = gain * mass * accel * mask (N). accel (..., 3) m/s^2; mass kg, scalar or accel.shape[:-1].

    Pure arithmetic: works on numpy and jax arrays alike (jit/vmap-safe).
    """
    m = mass if np.ndim(mass) == 0 else mass[..., None]
    return gain * m * accel * mask


def force_stats(accel: np.ndarray, mass: float, gain=DEFAULT_GAIN, mask=DEFAULT_MASK) -> dict:
    """Peak and RMS of |F| and of each axis (N) over a recording (N, 3)."""
    f = np.asarray(harness_force(np.asarray(accel, np.float64), float(mass), gain, np.asarray(mask)))
    norm = np.linalg.norm(f, axis=1)
    return {
        "peak_norm": float(norm.max()),
        "rms_norm": float(np.sqrt(np.mean(norm**2))),
        "peak_axis": np.abs(f).max(axis=0),
        "rms_axis": np.sqrt(np.mean(f**2, axis=0)),
    }
