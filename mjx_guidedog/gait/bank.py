"""The gait bank: every selected person's trunk acceleration at the control rate, as one pytree.

The environment's human-gait perturbation sampler (written for one env, vmapped) keeps a person
index and a sample index in its state and reads the harness force with `force_at` each control
step (PAPER III-A: force = human mass x trunk acceleration, applied at the harness; the gain and
mask of `force.py` make it a plausible hand-held force).

    bank = load_bank("train", dt=env.ctrl_dt)              # P people, T samples each (padded)
    f = force_at(bank, person, step, DEFAULT_GAIN, DEFAULT_MASK)   # (3,) N, walking frame

Recordings are read from gait_data/ (200 Hz) and resampled to 1 / dt with an anti-aliasing
low-pass (dsp.resample); past its `length` a person's rows are zero and `force_at` wraps the index
modulo the length, so an episode longer than a trial replays the trial from its start.
"""

from __future__ import annotations

from pathlib import Path

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np

from .. import paths
from ..errors import GuidedogInputError
from . import dsp
from .force import DEFAULT_GAIN, DEFAULT_MASK, harness_force
from .io import load_gait_csv, read_subjects, select_subjects


@flax.struct.dataclass
class GaitBank:
    accel: jax.Array  # (P, T, 3) trunk acceleration in the walking frame (fore-aft, lateral, vertical), m/s^2, at the control rate, zero-padded past length
    speed: jax.Array  # (P, T) treadmill speed m/s
    length: jax.Array  # (P,) int32 number of valid samples
    mass: jax.Array  # (P,) kg
    dt: float = flax.struct.field(pytree_node=False)  # s between samples


def bank_ids(split="train", gait_dir=None) -> list[str]:
    """The subject ids, in bank order, that load_bank(split) would load."""
    gait_dir = Path(gait_dir) if gait_dir is not None else paths.gait_dir()
    subjects_csv = gait_dir / "subjects.csv"
    return [s.id for s in select_subjects(read_subjects(subjects_csv), split, subjects_csv)]


def load_bank(split="train", dt: float = 0.033, gait_dir=None) -> GaitBank:
    """Load people of a split ('train' | 'heldout' | 'all' | list of ids) resampled to 1 / dt Hz."""
    if not dt > 0:
        raise GuidedogInputError("dt", f"must be positive, got {dt}")
    gait_dir = Path(gait_dir) if gait_dir is not None else paths.gait_dir()
    subjects_csv = gait_dir / "subjects.csv"
    chosen = select_subjects(read_subjects(subjects_csv), split, subjects_csv)
    accels, speeds = [], []
    for s in chosen:
        rec = load_gait_csv(gait_dir / f"{s.id}.csv")
        accels.append(dsp.resample(rec.accel, rec.fs, 1.0 / dt))
        speeds.append(dsp.resample(rec.speed, rec.fs, 1.0 / dt))
    lengths = np.array([len(a) for a in accels], dtype=np.int32)
    t_max = int(lengths.max())
    accel = np.zeros((len(chosen), t_max, 3), dtype=np.float32)
    speed = np.zeros((len(chosen), t_max), dtype=np.float32)
    for i, (a, v) in enumerate(zip(accels, speeds)):
        accel[i, : len(a)] = a
        speed[i, : len(v)] = v
    return GaitBank(accel=jnp.asarray(accel), speed=jnp.asarray(speed), length=jnp.asarray(lengths),
                    mass=jnp.asarray([s.mass_kg for s in chosen], dtype=jnp.float32), dt=float(dt))


def force_at(bank: GaitBank, person: jax.Array, index: jax.Array, gain: float | jax.Array = DEFAULT_GAIN,
             mask: jax.Array = DEFAULT_MASK) -> jax.Array:
    """Harness force (3,) N in the walking frame of `person` at sample `index` (wraps modulo the
    person's length). Pure and jittable; vmap over person / index / gain / mask as needed."""
    i = jnp.mod(index, bank.length[person])
    a = bank.accel[person, i]
    return harness_force(a, bank.mass[person], gain, jnp.asarray(mask, dtype=jnp.float32)).astype(jnp.float32)
