"""Check the gait model against the real lower-back recordings in ../shared/data/gait/.

For each recording, at its walking speed, a nominal model person (the recording subject's mass and
height, preferred speed = the recording's comfortable speed, nominal amplitudes, cadence scale 1)
is simulated for 120 s at the recording's sampling rate and compared:
  * step frequency: model = the cadence law at that speed; recording = from its foot events where
    the file has them (IPOL heel strikes), else the spectral peak of vertical acceleration (mobgap);
    must agree within STEP_FREQ_TOL (10%);
  * RMS of vertical and fore-aft acceleration over the walking bout (U-turn excluded) within
    RMS_TOL (35%); lateral is reported, not required.
Used by experiments/gait_validation.py (table + spectra) and tests/test_gait.py (thresholds).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

from . import dsp, model
from .external import load_ipol, load_mobgap_csv, step_frequency_from_heel_strikes

STEP_FREQ_TOL = 0.10
RMS_TOL = 0.35
MODEL_SECONDS = 120.0
MODEL_SEED = 0

MOBGAP_FILE = "gait/mobgap_HA001_Test5_Trial1_lowerback.csv"
MOBGAP_BOUT = (503, 1053)  # rows of the reference walking bout, 5.03-10.52 s (data README)
MOBGAP_SPEED = 0.97  # m/s, camera reference (data README)
IPOL_FILE = "gait/ipol_1-1_lb.txt"
IPOL_DISTANCE = 20.0  # m: 10 m out, 10 m back
IPOL_SPEED_SOURCE = ("20 m over the walking time minus the U-turn "
                     "((2464 - 459) - (1474 - 1316) samples = 18.47 s)")


@dataclasses.dataclass
class Comparison:
    name: str
    speed: float  # m/s
    speed_note: str
    fs: float
    mass_kg: float
    height_m: float
    step_freq_rec: float  # Hz
    step_freq_method: str
    step_freq_model: float  # Hz (cadence law)
    step_freq_model_measured: float  # Hz (spectral peak of the simulated vertical)
    rms_rec: np.ndarray  # (3,) fore-aft, lateral, vertical
    rms_model: np.ndarray  # (3,)
    segments: list  # [(N_i, 3)] walking-bout pieces of the recording (walking frame)
    model_accel: np.ndarray  # (M, 3) the simulated nominal person
    meta: dict

    @property
    def step_freq_err(self) -> float:
        return self.step_freq_model / self.step_freq_rec - 1.0

    @property
    def rms_err(self) -> np.ndarray:
        return self.rms_model / self.rms_rec - 1.0

    @property
    def passed(self) -> bool:
        return bool(abs(self.step_freq_err) <= STEP_FREQ_TOL
                    and abs(self.rms_err[0]) <= RMS_TOL and abs(self.rms_err[2]) <= RMS_TOL)


def nominal_person(mass_kg: float, height_m: float, speed: float) -> model.GaitParams:
    return model.GaitParams(mass_kg=mass_kg, height_m=height_m, preferred_speed=speed)


def _simulate(params: model.GaitParams, speed: float, fs: float) -> np.ndarray:
    rng = np.random.default_rng(MODEL_SEED)
    return model.simulate(params, np.full(int(MODEL_SECONDS * fs), speed), fs, rng)


def _compare(name, speed, speed_note, fs, mass, height, f_rec, method, segments, meta) -> Comparison:
    params = nominal_person(mass, height, speed)
    sim = _simulate(params, speed, fs)
    bout = np.concatenate(segments)
    return Comparison(
        name=name, speed=speed, speed_note=speed_note, fs=fs, mass_kg=mass, height_m=height,
        step_freq_rec=f_rec, step_freq_method=method,
        step_freq_model=float(model.step_frequency(speed)),
        step_freq_model_measured=dsp.step_frequency_spectral(sim[:, 2], fs),
        rms_rec=np.sqrt(np.mean(bout**2, axis=0)), rms_model=dsp.rms(sim), segments=segments,
        model_accel=sim, meta=meta)


def compare_mobgap(shared_dir) -> Comparison:
    path = Path(shared_dir) / MOBGAP_FILE
    rec = load_mobgap_csv(path, bout=MOBGAP_BOUT)
    seg = rec.accel[slice(*MOBGAP_BOUT)]
    f_rec = dsp.step_frequency_spectral(seg[:, 2], rec.fs)
    return _compare("mobgap HA001 (L5, 100 Hz, g)", MOBGAP_SPEED, "camera reference (data README)",
                    rec.fs, 73.0, 1.59, f_rec, "spectral peak of vertical (no foot events in file)",
                    [seg], dict(rec.meta, path=str(path)))


def compare_ipol(shared_dir) -> Comparison:
    path = Path(shared_dir) / IPOL_FILE
    rec = load_ipol(path)
    m = rec.meta
    (t0, t1), (u0, u1) = m["trial"], m["uturn"]
    walking_s = ((t1 - t0) - (u1 - u0)) / rec.fs
    speed = IPOL_DISTANCE / walking_s
    straight = [(t0, u0), (u1, t1)]
    f_rec = step_frequency_from_heel_strikes(m["heel_strikes"], rec.fs, straight)
    segments = [rec.accel[a:b] for a, b in straight]
    subj = m["subject"]
    return _compare("IPOL 1-1 (L5 Xsens, 100 Hz, m/s^2)", speed, IPOL_SPEED_SOURCE, rec.fs,
                    float(subj["Weight"]), float(subj["Height"]) / 100.0, f_rec,
                    "heel strikes from the meta JSON (straight parts)", segments,
                    dict(rec.meta, path=str(path)))


def validate(shared_dir) -> list[Comparison]:
    return [compare_mobgap(shared_dir), compare_ipol(shared_dir)]


def inferred_forward_axes(shared_dir) -> dict[str, str]:
    """What dsp.infer_forward_axis finds for each recording (to compare with the documented axes)."""
    d = Path(shared_dir)
    mob = load_mobgap_csv(d / MOBGAP_FILE, bout=MOBGAP_BOUT, forward_axis="auto")
    ipol = load_ipol(d / IPOL_FILE, forward_axis="auto")
    return {"mobgap": mob.meta["forward_axis"], "ipol": ipol.meta["forward_axis"]}


def mean_spectrum(segments, fs: float, nfft: int) -> tuple[np.ndarray, np.ndarray]:
    """Average amplitude spectrum (N, 3 axes) over segments, on a common zero-padded grid."""
    specs = []
    for s in segments:
        f, a = zip(*(dsp.amplitude_spectrum(s[:, j], fs, nfft) for j in range(3)))
        specs.append(np.stack(a, axis=1))
    return f[0], np.mean(specs, axis=0)


def model_spectrum(sim: np.ndarray, fs: float, window: int, nfft: int):
    """The simulated signal cut into recording-length windows, spectra averaged (like for like)."""
    pieces = [sim[i: i + window] for i in range(0, len(sim) - window + 1, window // 2)]
    return mean_spectrum(pieces, fs, nfft)
