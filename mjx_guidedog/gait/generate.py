"""Generate the project's simulated gait recordings into gait_data/ (reproducible from a seed).

    python -m mjx_guidedog.gait.generate                # seed 2021, 10 people, 2 held out
    python -m mjx_guidedog.gait.generate --seed 7 --out /tmp/gait --people 12 --heldout 3

Each person is a treadmill trial like Camargo et al. 2021's (PAPER [13]): four speed plateaus of
12-18 s on the 0.05 m/s grid over 0.50-1.85 m/s (the person's preferred speed first, then one slow
(<= 0.75), one fast (>= 1.60) and one other, shuffled), joined by smooth cosine ramps at a mean
0.15 m/s^2; 60-90 s in all, sampled at 200 Hz, trunk acceleration from `model.simulate`.

Person i uses only np.random.default_rng([seed, i]) (parameters, then speed profile, then signal),
so any one person can be regenerated alone (the tests do). The held-out people are drawn with
default_rng([seed, 10000]); they are used only for evaluation (PAPER Table II: "a person not seen
in training").
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

import numpy as np

from .. import paths
from ..errors import GuidedogInputError, cli_main
from . import dsp, model
from .force import DEFAULT_GAIN, DEFAULT_MASK, force_stats
from .io import Subject, write_gait_csv, write_subjects

DEFAULT_SEED = 2021
N_PEOPLE = 10
N_HELDOUT = 2
FS = 200.0  # Hz, as Camargo's IMUs
SPEED_GRID = np.round(np.arange(0.50, 1.8501, 0.05), 2)  # m/s, Camargo's treadmill speeds
PLATEAU_S = (12.0, 18.0)
RAMP_MEAN_ACCEL = 0.15  # m/s^2 (cosine ramp: peak 0.24 m/s^2)
MIN_DURATION_S = 60.0
CONTROL_DT = 0.033  # s, the env's control step (REFERENCE §2), for the force summary
GENERATE_COMMAND = "python -m mjx_guidedog.gait.generate"


@dataclasses.dataclass(frozen=True)
class PersonTrial:
    id: str
    params: model.GaitParams
    time: np.ndarray  # (N,) s
    speed: np.ndarray  # (N,) m/s
    accel: np.ndarray  # (N, 3) m/s^2, walking frame


def person_id(index: int) -> str:
    return f"P{index + 1:02d}"


def _truncated(rng: np.random.Generator, draw, lo, hi):
    """Redraw until every element lies in [lo, hi] (a truncated distribution, no pile-up at bounds)."""
    for _ in range(1000):
        x = draw()
        if np.all((x >= lo) & (x <= hi)):
            return x
    raise RuntimeError("truncated draw did not converge")


def draw_params(rng: np.random.Generator) -> model.GaitParams:
    """Per-person parameters (adult population, healthy gait); normal draws truncated to ranges."""
    height = float(_truncated(rng, lambda: rng.normal(1.72, 0.09), 1.55, 1.92))  # m
    bmi = float(_truncated(rng, lambda: rng.normal(24.0, 2.5), 19.0, 30.0))  # kg/m^2
    # Preferred speed from the Froude number Fr = v^2 / (g L), L = leg length ~ 0.53 height;
    # adults choose Fr ~ 0.16-0.22 on level ground -> 1.2-1.4 m/s at 1.72 m.
    froude = rng.uniform(0.16, 0.22)
    v_pref = float(np.clip(np.sqrt(froude * dsp.G * 0.53 * height), 1.05, 1.45))
    variability = float(rng.uniform(0.015, 0.035))  # stride-time CV
    cadence_scale = float(_truncated(rng, lambda: rng.normal(1.0, 0.03), 0.94, 1.06))
    # per-axis RMS at the preferred speed: lognormal around the nominal person, kept inside
    # REFERENCE §9's typical ranges
    rms = _truncated(rng, lambda: model.RMS_AT_PREFERRED * np.exp(0.12 * rng.standard_normal(3)),
                     model.RMS_RANGE[:, 0], model.RMS_RANGE[:, 1])
    noise = float(rng.uniform(0.02, 0.05))  # m/s^2
    return model.GaitParams(
        mass_kg=round(bmi * height**2, 1), height_m=round(height, 3), preferred_speed=round(v_pref, 3),
        variability=round(variability, 4), cadence_scale=round(cadence_scale, 4),
        rms_at_preferred=tuple(round(float(r), 4) for r in rms), noise_std=round(noise, 4))


def _ramp(v0: float, v1: float, fs: float) -> np.ndarray:
    duration = max(abs(v1 - v0) / RAMP_MEAN_ACCEL, 1.0)
    s = np.arange(1, int(round(duration * fs)) + 1) / (duration * fs)
    return v0 + (v1 - v0) * 0.5 * (1.0 - np.cos(np.pi * s))


def treadmill_profile(rng: np.random.Generator, preferred_speed: float, fs: float = FS) -> np.ndarray:
    """(N,) belt speed (m/s): four plateaus with cosine ramps between (module docstring)."""
    grid = SPEED_GRID
    pref = float(grid[np.argmin(np.abs(grid - preferred_speed))])
    slow = float(rng.choice(grid[grid <= 0.75]))
    fast = float(rng.choice(grid[grid >= 1.60]))
    spaced = [v for v in grid if min(abs(v - pref), abs(v - slow), abs(v - fast)) >= 0.15 - 1e-9]
    other = float(rng.choice(spaced))
    rest = [slow, fast, other]
    for _ in range(100):  # shuffle until every change is at least 0.15 m/s
        order = [pref] + [rest[i] for i in rng.permutation(3)]
        if min(abs(a - b) for a, b in zip(order, order[1:])) >= 0.15 - 1e-9:
            break
    plateaus = rng.uniform(*PLATEAU_S, size=4)
    ramps = [_ramp(a, b, fs) for a, b in zip(order, order[1:])]
    total = plateaus.sum() + sum(len(r) for r in ramps) / fs
    if total < MIN_DURATION_S:
        plateaus *= (MIN_DURATION_S - (total - plateaus.sum())) / plateaus.sum()
    parts = []
    for i, v in enumerate(order):
        parts.append(np.full(int(round(plateaus[i] * fs)), v))
        if i < 3:
            parts.append(ramps[i])
    return np.concatenate(parts)


def generate_person(seed: int, index: int, fs: float = FS) -> PersonTrial:
    rng = np.random.default_rng([seed, index])
    params = draw_params(rng)
    speed = treadmill_profile(rng, params.preferred_speed, fs)
    accel = model.simulate(params, speed, fs, rng)
    return PersonTrial(person_id(index), params, np.arange(len(speed)) / fs, speed, accel)


def heldout_indices(seed: int, n_people: int, n_heldout: int) -> list[int]:
    rng = np.random.default_rng([seed, 10000])
    return sorted(int(i) for i in rng.choice(n_people, size=n_heldout, replace=False))


def subject_row(trial: PersonTrial, split: str) -> Subject:
    p = trial.params
    extras = {"cadence_scale": p.cadence_scale, "rms_fore_aft": p.rms_at_preferred[0],
              "rms_lateral": p.rms_at_preferred[1], "rms_vertical": p.rms_at_preferred[2],
              "noise_std": p.noise_std}
    return Subject(trial.id, p.mass_kg, p.height_m, p.preferred_speed, p.variability, split, extras)


def trial_summary(trial: PersonTrial, gain=DEFAULT_GAIN, mask=DEFAULT_MASK) -> dict:
    """Acceleration RMS on the preferred-speed plateau and force stats at the control rate."""
    p = trial.params
    on_pref = np.abs(trial.speed - trial.speed[0]) < 1e-9  # the first plateau is the preferred speed
    on_pref[: int(2 * FS)] = False  # skip the start-up
    acc_ctrl = dsp.resample(trial.accel, FS, 1.0 / CONTROL_DT)
    st = force_stats(acc_ctrl, p.mass_kg, gain, mask)
    return {"rms_pref": dsp.rms(trial.accel[on_pref]), "speed_range": (trial.speed.min(), trial.speed.max()),
            "duration": trial.time[-1], "force": st}


def write_gait_data(out_dir, seed: int = DEFAULT_SEED, n_people: int = N_PEOPLE,
                    n_heldout: int = N_HELDOUT, log=print) -> list[PersonTrial]:
    if not 0 < n_heldout < n_people:
        raise GuidedogInputError("--heldout", f"need 0 < heldout < people, got {n_heldout} of {n_people}")
    out_dir = Path(out_dir)
    held = set(heldout_indices(seed, n_people, n_heldout))
    trials, subjects, rows = [], [], []
    for i in range(n_people):
        tr = generate_person(seed, i)
        write_gait_csv(out_dir / f"{tr.id}.csv", tr.time, tr.accel, tr.speed)
        split = "heldout" if i in held else "train"
        subjects.append(subject_row(tr, split))
        s = trial_summary(tr)
        rows.append((tr, split, s))
        trials.append(tr)
        log(f"{tr.id} {split:7s} {s['duration']:5.1f} s  speed {s['speed_range'][0]:.2f}-"
            f"{s['speed_range'][1]:.2f} m/s  RMS@pref (fa, lat, vert) "
            f"{np.array2string(s['rms_pref'], precision=2)} m/s^2  |F| peak {s['force']['peak_norm']:.1f} N "
            f"RMS {s['force']['rms_norm']:.1f} N")
    write_subjects(out_dir / "subjects.csv", subjects)
    from .readme import write_readme  # the README template is long; keep it out of this module

    write_readme(out_dir / "README.md", seed, n_people, n_heldout, rows)
    return trials


@cli_main
def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog=GENERATE_COMMAND, description=__doc__.splitlines()[0])
    ap.add_argument("--seed", type=int, default=DEFAULT_SEED)
    ap.add_argument("--out", type=Path, default=None, help="output folder (default: gait_data/)")
    ap.add_argument("--people", type=int, default=N_PEOPLE)
    ap.add_argument("--heldout", type=int, default=N_HELDOUT)
    args = ap.parse_args(argv)
    out = args.out if args.out is not None else paths.gait_dir()
    write_gait_data(out, args.seed, args.people, args.heldout)
    print(f"wrote {args.people} people to {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
