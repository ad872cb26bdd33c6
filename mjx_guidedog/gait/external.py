"""Loaders for third-party trunk-accelerometer layouts, into the walking frame of `io.GaitRecording`.

All three rotate the sensor frame onto gravity (dsp.to_walking_frame: mean acceleration over the
walking bout -> +z, fore-aft = horizontal part of the sensor's anteroposterior axis, lateral =
z x fore-aft = left) and remove gravity. Units are detected from |mean acceleration| (about 1 -> g,
about 9.81 -> m/s^2, else GuidedogInputError 'unknown units'), also where the layout documents them.

1. Camargo et al. 2021 IMU CSV (the paper's gait dataset [13]; `load_camargo_csv`):
   `Header` = time (s), `trunk_Accel_X/Y/Z` at 200 Hz, g or m/s^2; other columns ignored.
   Axis mapping: no Camargo file is available here and its trunk-sensor axes are not documented
   to us, so by default (`forward_axis='auto'`) nothing is assumed beyond "the sensor is fixed to
   the trunk": vertical from gravity; of the two remaining axes the one whose acceleration repeats
   at the stride (not the step) frequency is lateral, the other fore-aft; its sign from the
   inverted-pendulum phase test (dsp.infer_forward_axis, which recovers the documented axes of both
   real layouts below). Pass e.g. forward_axis='+X' when the mapping is known.
   Optionally resampled to `rate_hz` (the env's control rate, 30.3 Hz) with an anti-aliasing FIR.
2. Mobilise-D mobgap example CSV (`load_mobgap_csv`): `samples`, `acc_x/y/z` in g at 100 Hz (gyr_*
   ignored). mobgap's sensor frame (mobgap.utils.conversions.to_body_frame): x -> inferior-superior
   (up), y -> mediolateral, z -> posterior-anterior (forward; x, y, z right-handed, so y points
   right). Fore-aft = +z; the lateral sign follows from the right-handed construction (left).
3. IPOL gait dataset, Voisard et al. 2023 (`load_ipol`): line 1 `Acquisition frequency: 100 Hz`,
   then a tab-separated table `PacketCounter, Acc_X/Y/Z (m/s^2), Gyr_*, Mag_*`, Xsens sensor at L5;
   meta JSON with TrialBoundaries, UTurnBoundaries and Left/RightFootEvents = [toe-off, heel-strike]
   sample pairs (swing phases). Mean acceleration over the walk is (8.41, 0.33, 5.64) m/s^2: X is
   about 34 deg from vertical, tilted in the X-Z plane, so Z is the anteroposterior axis and Y the
   lateral one. Fore-aft = -Z (Z points backward, out of the back). Reasoning, since the mean
   forward acceleration is zero on a straight walk and cannot tell the sign: (a) anatomy: at L5 the
   skin faces backward and up (lumbar lordosis / sacral slope), so an axis normal to the back
   points backward-up and reads +g sin(tilt) > 0, as Z does; mobgap's L5 sensor shows the same
   forward lean of its up-axis (about 17 deg, its forward axis reads -2.9 m/s^2). (b) dynamics: with
   -Z as forward the heel-strike-triggered average shows forward acceleration before heel strike
   and braking (-0.9 to -1.5 m/s^2) 50-100 ms after it while vertical acceleration peaks, and
   corr(fore-aft, d vertical/dt) (dsp.infer_forward_axis) is +0.55, the same signature (+0.62) as
   mobgap with its documented +z; +Z gives the opposite on both counts.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np

from ..errors import GuidedogInputError
from . import dsp
from .io import GaitRecording, check_time, read_numeric_table

CAMARGO_TIME = "Header"
CAMARGO_ACCEL = ("trunk_Accel_X", "trunk_Accel_Y", "trunk_Accel_Z")
CAMARGO_FS = 200.0  # Hz, as recorded; the loader measures it from `Header`
MOBGAP_FS = 100.0  # Hz
MOBGAP_FORWARD = "+Z"
IPOL_FORWARD = "-Z"


def _to_si(path, acc: np.ndarray) -> tuple[np.ndarray, str]:
    units, scale = dsp.detect_units(acc, path)
    return acc * scale, units


def _walking_frame(path, acc, fs, forward_axis, bout):
    if forward_axis == "auto":
        label, diag = dsp.infer_forward_axis(acc, fs, bout)
    else:
        label, diag = forward_axis, {}
    walk, info = dsp.to_walking_frame(acc, dsp.axis_vector(label), bout, source=path)
    info.pop("rotation")
    return walk, dict(info, forward_axis=label, **({"inferred": diag} if diag else {}))


def load_camargo_csv(path, rate_hz: float | None = None, forward_axis: str = "auto") -> GaitRecording:
    """A Camargo-layout IMU CSV -> walking-frame trunk acceleration (m/s^2), at rate_hz if given."""
    cols = read_numeric_table(path, (CAMARGO_TIME,) + CAMARGO_ACCEL)
    t = cols[CAMARGO_TIME]
    fs = check_time(path, t)
    acc, units = _to_si(path, np.stack([cols[c] for c in CAMARGO_ACCEL], axis=1))
    walk, info = _walking_frame(path, acc, fs, forward_axis, slice(None))
    meta = dict(info, units=units, fs_recorded=fs)
    if rate_hz is not None and abs(rate_hz - fs) > 1e-9:
        walk = dsp.resample(walk, fs, rate_hz)
        fs = float(rate_hz)
    time = np.arange(len(walk)) / fs
    return GaitRecording(time=time, accel=walk, speed=None, fs=fs, source=str(path), meta=meta)


def load_mobgap_csv(path, bout: tuple[int, int] | None = None, fs: float = MOBGAP_FS,
                    forward_axis: str = MOBGAP_FORWARD) -> GaitRecording:
    """The mobgap lower-back CSV; gravity is estimated over rows bout = (start, stop) if given.
    forward_axis: the documented '+Z', or 'auto' to infer it from the data."""
    cols = read_numeric_table(path, ("samples", "acc_x", "acc_y", "acc_z"))
    check_time(path, cols["samples"])
    acc, units = _to_si(path, np.stack([cols[c] for c in ("acc_x", "acc_y", "acc_z")], axis=1))
    sl = slice(*bout) if bout else slice(None)
    walk, info = _walking_frame(path, acc, fs, forward_axis, sl)
    time = (cols["samples"] - cols["samples"][0]) / fs
    return GaitRecording(time=time, accel=walk, speed=None, fs=fs, source=str(path),
                         meta=dict(info, units=units, bout=bout))


def _read_ipol_meta(meta_path: Path) -> dict:
    try:
        meta = json.loads(meta_path.read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError) as e:
        raise GuidedogInputError(meta_path, f"unreadable meta JSON ({e})") from None
    keys = ("TrialBoundaries", "UTurnBoundaries", "LeftFootEvents", "RightFootEvents")
    missing = [k for k in keys if k not in meta]
    if missing:
        raise GuidedogInputError(meta_path, f"missing key(s) {', '.join(missing)}")
    return meta


def load_ipol(path, meta_path=None, forward_axis: str = IPOL_FORWARD) -> GaitRecording:
    """An IPOL lower-back file (+ its meta JSON: `<name>_meta.json` beside it unless given).

    forward_axis: '-Z' (module docstring), or 'auto' to infer it from the data.
    meta gets: heel_strikes / toe_offs (sorted sample indices, both feet), trial and uturn
    (start, stop) samples, walking_mask (N,) bool = inside the trial and outside the U-turn (also the
    bout used for the gravity estimate), dropped_packets; without a meta file the whole recording
    is the bout. Sample indices are PacketCounter values (counted from the first row).
    """
    path = Path(path)
    if not path.is_file():
        raise GuidedogInputError(path, "file not found")
    with path.open(encoding="utf-8", errors="replace") as fh:
        first = fh.readline()
    if not first.strip():
        raise GuidedogInputError(path, "empty file")
    m = re.match(r"\s*Acquisition frequency:\s*([0-9.]+)\s*Hz", first)
    if not m:
        raise GuidedogInputError(path, "missing first line 'Acquisition frequency: <f> Hz'")
    fs = float(m.group(1))
    cols = read_numeric_table(path, ("PacketCounter", "Acc_X", "Acc_Y", "Acc_Z"), delimiter="\t",
                              skip_lines=1)
    counter = cols["PacketCounter"]
    check_time(path, counter, uniform=False)
    acc = np.stack([cols[c] for c in ("Acc_X", "Acc_Y", "Acc_Z")], axis=1)
    # Dropped radio packets show as counter jumps (this file: 124, all after its walk ends):
    # interpolate them so that sample index == counter value, which is what the meta's events use.
    full = np.arange(counter[0], counter[-1] + 1)
    dropped = len(full) - len(counter)
    if dropped:
        acc = np.stack([np.interp(full, counter, acc[:, j]) for j in range(3)], axis=1)
    acc, units = _to_si(path, acc)
    n = len(acc)
    meta_path = Path(meta_path) if meta_path else path.with_name(path.name.replace("_lb.txt", "_meta.json"))
    extra: dict = {}
    walking = np.ones(n, dtype=bool)
    if meta_path.is_file():
        meta = _read_ipol_meta(meta_path)
        t0, t1 = meta["TrialBoundaries"]
        u0, u1 = meta["UTurnBoundaries"]
        idx = np.arange(n)
        walking = (idx >= t0) & (idx < t1) & ~((idx >= u0) & (idx < u1))
        ev = meta["LeftFootEvents"] + meta["RightFootEvents"]
        extra = {"trial": (t0, t1), "uturn": (u0, u1),
                 "heel_strikes": np.sort([e[1] for e in ev]), "toe_offs": np.sort([e[0] for e in ev]),
                 "subject": {k: meta.get(k) for k in ("Age", "Gender", "Height", "Weight")}}
    walk, info = _walking_frame(path, acc, fs, forward_axis, walking)
    time = (full - full[0]) / fs
    return GaitRecording(time=time, accel=walk, speed=None, fs=fs, source=str(path),
                         meta=dict(info, units=units, walking_mask=walking, dropped_packets=dropped,
                                   **extra))


def step_frequency_from_heel_strikes(heel_strikes, fs: float, segments) -> float:
    """Mean step frequency (Hz) from heel-strike samples (both feet), over straight segments
    [(start, stop), ...]: sum of steps / sum of time between each segment's first and last strike."""
    hs = np.asarray(heel_strikes)
    steps, span = 0, 0.0
    for lo, hi in segments:
        h = hs[(hs >= lo) & (hs < hi)]
        if len(h) >= 2:
            steps += len(h) - 1
            span += (h[-1] - h[0]) / fs
    if steps == 0:
        raise ValueError("no two heel strikes inside any segment")
    return steps / span
