"""The project's gait file format: one CSV per person in gait_data/, plus gait_data/subjects.csv.

Person file (written by `mjx_guidedog.gait.generate`, read by `load_gait_csv`):
    header  time,fore_aft,lateral,vertical,treadmill_speed
    units   s, m/s^2 x3 (trunk acceleration, gravity removed, walking frame x forward / y left /
            z up), m/s; uniform sampling (200 Hz for the generated people).
subjects.csv: id,mass_kg,height_m,preferred_speed,variability,split[,model extras...]; split is
"train" or "heldout" (held-out people are used only for evaluation, PAPER Table II).

Every reader validates what it reads and raises `GuidedogInputError(path, problem)` with a one-line
message: empty file, missing column, malformed row, NaN, non-monotonic time, unknown units.
Writers write to a temporary name and rename, so no half-written file is left behind.
"""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path

import numpy as np

from ..errors import GuidedogInputError

COLUMNS = ("time", "fore_aft", "lateral", "vertical", "treadmill_speed")
ACCEL_COLUMNS = ("fore_aft", "lateral", "vertical")
SUBJECT_COLUMNS = ("id", "mass_kg", "height_m", "preferred_speed", "variability", "split")
SPLITS = ("train", "heldout")


@dataclasses.dataclass(frozen=True)
class GaitRecording:
    """A trunk-acceleration recording in the walking frame.

    time (N,) s from 0 · accel (N, 3) m/s^2 (fore-aft, lateral, vertical), gravity removed ·
    speed (N,) m/s treadmill/walking speed, or None when unknown · fs Hz · source: the file ·
    meta: layout-specific extras (units detected, tilt, foot events, walking bout, ...).
    """

    time: np.ndarray
    accel: np.ndarray
    speed: np.ndarray | None
    fs: float
    source: str
    meta: dict = dataclasses.field(default_factory=dict)


def read_numeric_table(path, required, delimiter=",", skip_lines: int = 0) -> dict[str, np.ndarray]:
    """Header line + numeric rows -> {column: (N,) float64} for the `required` columns.

    Checks: file exists and is not empty, header has every required column, every row parses,
    at least one row, no NaN/inf in the required columns.
    """
    path = Path(path)
    if not path.is_file():
        raise GuidedogInputError(path, "file not found")
    text = path.read_text(encoding="utf-8", errors="replace")
    lines = text.splitlines()[skip_lines:]
    lines = [ln for ln in lines if ln.strip()]
    if not lines:
        raise GuidedogInputError(path, "empty file (no header, no rows)")
    header = [h.strip().strip('"') for h in lines[0].split(delimiter)]
    missing = [c for c in required if c not in header]
    if missing:
        raise GuidedogInputError(path, f"missing column(s) {', '.join(missing)} (header has: "
                                       f"{', '.join(header[:12])}{' ...' if len(header) > 12 else ''})")
    rows = lines[1:]
    if not rows:
        raise GuidedogInputError(path, "empty file (header only, no data rows)")
    try:
        data = np.loadtxt(rows, delimiter=delimiter, ndmin=2, dtype=np.float64)
    except ValueError:
        _raise_first_bad_field(path, header, rows, delimiter)
    if data.shape[1] != len(header):
        raise GuidedogInputError(path, f"rows have {data.shape[1]} fields, header has {len(header)}")
    out = {c: data[:, header.index(c)] for c in required}
    for c, col in out.items():
        bad = ~np.isfinite(col)
        if bad.any():
            i = int(np.argmax(bad))
            raise GuidedogInputError(path, f"NaN or inf in column {c!r} at data row {i + 1} "
                                           f"({int(bad.sum())} bad value(s))")
    return out


def _raise_first_bad_field(path, header, rows, delimiter):
    """Slow path after a parse failure: name the first empty (-> NaN) or non-numeric field."""
    for i, row in enumerate(rows, start=1):
        fields = row.split(delimiter)
        if len(fields) != len(header):
            raise GuidedogInputError(path, f"data row {i} has {len(fields)} fields, header has {len(header)}")
        for name, field in zip(header, fields):
            if not field.strip():
                raise GuidedogInputError(path, f"NaN (empty field) in column {name!r} at data row {i}")
            try:
                float(field)
            except ValueError:
                raise GuidedogInputError(path, f"malformed value {field.strip()[:20]!r} in column "
                                               f"{name!r} at data row {i}") from None
    raise GuidedogInputError(path, "malformed data rows")


def check_time(path, t: np.ndarray, uniform: bool = True) -> float:
    """Strictly increasing (and, if `uniform`, evenly spaced) time -> the sampling rate (1 / median
    step)."""
    if len(t) < 2:
        raise GuidedogInputError(path, "need at least 2 samples")
    d = np.diff(t)
    if np.any(d <= 0):
        i = int(np.argmax(d <= 0))
        raise GuidedogInputError(path, f"non-monotonic time at data row {i + 2} "
                                       f"({t[i]:.6g} s then {t[i + 1]:.6g} s)")
    dt = float(np.median(d))
    if uniform and np.max(np.abs(d - dt)) > 0.01 * dt + 1e-6:
        raise GuidedogInputError(path, f"non-uniform sampling (median step {dt:.6g} s, "
                                       f"extremes {d.min():.6g}..{d.max():.6g} s)")
    return 1.0 / dt


def load_gait_csv(path) -> GaitRecording:
    """Read one person file of the project's format (module docstring)."""
    cols = read_numeric_table(path, COLUMNS)
    t = cols["time"]
    fs = check_time(path, t)
    accel = np.stack([cols[c] for c in ACCEL_COLUMNS], axis=1)
    mean = np.abs(accel.mean(axis=0))
    if mean.max() > 1.5:
        # walking-frame trunk acceleration averages to ~0; a ~9.8 (or ~1) mean means gravity was
        # left in (or the file is in g / another frame)
        raise GuidedogInputError(path, f"unknown units: mean acceleration {np.round(mean, 3).tolist()} "
                                       "is not ~0 (expected m/s^2 with gravity removed)")
    if float(np.sqrt(np.mean(accel**2))) > 30.0:
        raise GuidedogInputError(path, "unknown units: RMS acceleration above 30 (expected m/s^2)")
    speed = cols["treadmill_speed"]
    if np.any(speed < 0) or np.any(speed > 5):
        raise GuidedogInputError(path, "unknown units: treadmill_speed outside 0-5 (expected m/s)")
    return GaitRecording(time=t - t[0], accel=accel, speed=speed, fs=fs, source=str(path))


def atomic_write(path, text: str) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    tmp.write_text(text, encoding="utf-8")
    os.replace(tmp, path)


def format_gait_csv(time, accel, speed) -> str:
    """CSV text: time to 1 ms, accelerations to 1e-4 m/s^2, speed to 1 mm/s."""
    lines = [",".join(COLUMNS)]
    lines += [f"{t:.3f},{a[0]:.4f},{a[1]:.4f},{a[2]:.4f},{v:.3f}" for t, a, v in zip(time, accel, speed)]
    return "\n".join(lines) + "\n"


def write_gait_csv(path, time, accel, speed) -> None:
    atomic_write(path, format_gait_csv(time, accel, speed))


@dataclasses.dataclass(frozen=True)
class Subject:
    """One row of subjects.csv. `extras` holds any model columns after the required ones."""

    id: str
    mass_kg: float
    height_m: float
    preferred_speed: float
    variability: float
    split: str
    extras: dict = dataclasses.field(default_factory=dict)


def read_subjects(path) -> list[Subject]:
    path = Path(path)
    if not path.is_file():
        raise GuidedogInputError(path, "file not found (run python -m mjx_guidedog.gait.generate)")
    lines = [ln for ln in path.read_text(encoding="utf-8").splitlines() if ln.strip()]
    if not lines:
        raise GuidedogInputError(path, "empty file")
    header = [h.strip() for h in lines[0].split(",")]
    missing = [c for c in SUBJECT_COLUMNS if c not in header]
    if missing:
        raise GuidedogInputError(path, f"missing column(s) {', '.join(missing)}")
    if len(lines) < 2:
        raise GuidedogInputError(path, "empty file (header only)")
    subjects = []
    for i, ln in enumerate(lines[1:], start=2):
        f = dict(zip(header, (x.strip() for x in ln.split(","))))
        if len(f) != len(header) or len(ln.split(",")) != len(header):
            raise GuidedogInputError(path, f"line {i}: expected {len(header)} fields")
        try:
            nums = {c: float(f[c]) for c in SUBJECT_COLUMNS[1:5]}
            extras = {c: float(f[c]) for c in header if c not in SUBJECT_COLUMNS}
        except ValueError:
            raise GuidedogInputError(path, f"line {i}: non-numeric value") from None
        if any(not np.isfinite(x) for x in list(nums.values()) + list(extras.values())):
            raise GuidedogInputError(path, f"line {i}: NaN value")
        if f["split"] not in SPLITS:
            raise GuidedogInputError(path, f"line {i}: split {f['split']!r} is not one of {SPLITS}")
        subjects.append(Subject(id=f["id"], split=f["split"], extras=extras, **nums))
    ids = [s.id for s in subjects]
    if len(set(ids)) != len(ids):
        raise GuidedogInputError(path, "duplicate subject id")
    return subjects


def write_subjects(path, subjects: list[Subject]) -> None:
    extra_cols = list(subjects[0].extras) if subjects else []
    lines = [",".join(SUBJECT_COLUMNS + tuple(extra_cols))]
    for s in subjects:
        vals = [s.id, f"{s.mass_kg:.1f}", f"{s.height_m:.3f}", f"{s.preferred_speed:.3f}",
                f"{s.variability:.4f}", s.split] + [f"{s.extras[c]:.4f}" for c in extra_cols]
        lines.append(",".join(vals))
    atomic_write(path, "\n".join(lines) + "\n")


def select_subjects(subjects: list[Subject], split, source=None) -> list[Subject]:
    """split: 'train' | 'heldout' | 'all' | a list of ids (kept in the given order)."""
    if isinstance(split, str):
        if split == "all":
            return list(subjects)
        if split not in SPLITS:
            raise GuidedogInputError(source, f"unknown split {split!r}: use 'train', 'heldout', "
                                             "'all' or a list of subject ids")
        chosen = [s for s in subjects if s.split == split]
    else:
        by_id = {s.id: s for s in subjects}
        unknown = [i for i in split if i not in by_id]
        if unknown:
            raise GuidedogInputError(source, f"unknown subject id(s) {unknown}")
        chosen = [by_id[i] for i in split]
    if not chosen:
        raise GuidedogInputError(source, f"no subjects in split {split!r}")
    return chosen
