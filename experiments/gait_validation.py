"""Validate the gait model against the two real lower-back recordings in ../shared/data/gait/.

    python experiments/gait_validation.py        # writes experiments/gait_validation.{md,png}

Needs ../shared/data (or MJX_GUIDEDOG_SHARED); the numbers come from mjx_guidedog.gait.validation,
which the tests also use.
"""

from __future__ import annotations

import os
import sys
import time
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from mjx_guidedog import paths  # noqa: E402
from mjx_guidedog.gait import dsp, model, validation  # noqa: E402
from mjx_guidedog.gait.force import DEFAULT_GAIN  # noqa: E402
from mjx_guidedog.gait.io import atomic_write  # noqa: E402

OUT = Path(__file__).resolve().parent
NFFT = 8192  # at 100 Hz: a 0.012 Hz grid


def _err(x: float) -> str:
    return f"{100 * x:+.0f}%"


def speed_table() -> list[str]:
    p = model.GaitParams(preferred_speed=1.25)
    rows = ["| speed m/s | step freq Hz | RMS fore-aft | RMS lateral | RMS vertical |", "|---|---|---|---|---|"]
    for v in (0.5, 0.75, 1.0, 1.25, 1.5, 1.85):
        r = model.rms_amplitude(p, v)
        rows.append(f"| {v:.2f} | {float(model.step_frequency(v)):.2f} | {r[0]:.2f} | {r[1]:.2f} | {r[2]:.2f} |")
    return rows


def write_markdown(comps, seconds: float) -> None:
    lines = [
        "# Gait model vs real lower-back recordings",
        "",
        "Command: `python experiments/gait_validation.py` (2-core CPU dev machine, "
        f"{seconds:.1f} s). Numbers from `mjx_guidedog.gait.validation`; `tests/test_gait.py` "
        "checks the same thresholds.",
        "",
        f"Criteria: model step frequency within {100 * validation.STEP_FREQ_TOL:.0f}% of the "
        f"recording's, model RMS of vertical and fore-aft acceleration within "
        f"{100 * validation.RMS_TOL:.0f}% (over the walking bout, U-turn excluded); lateral reported only.",
        "",
        "| recording | speed m/s | step freq Hz rec / model | RMS vertical m/s^2 rec / model | "
        "RMS fore-aft rec / model | RMS lateral rec / model | result |",
        "|---|---|---|---|---|---|---|",
    ]
    for c in comps:
        r, m, e = c.rms_rec, c.rms_model, c.rms_err
        lines.append(
            f"| {c.name} | {c.speed:.2f} | {c.step_freq_rec:.3f} / {c.step_freq_model:.3f} "
            f"({_err(c.step_freq_err)}) | {r[2]:.2f} / {m[2]:.2f} ({_err(e[2])}) | "
            f"{r[0]:.2f} / {m[0]:.2f} ({_err(e[0])}) | {r[1]:.2f} / {m[1]:.2f} ({_err(e[1])}) | "
            f"{'pass' if c.passed else 'FAIL'} |")
    lines += ["", "## How each number was obtained", ""]
    for c in comps:
        meta = c.meta
        lines += [
            f"**{c.name}** (`{Path(meta['path']).name}`)",
            f"* speed {c.speed:.3f} m/s: {c.speed_note}.",
            f"* step frequency (recording): {c.step_freq_method}. Model: the cadence law "
            f"0.87 + 0.74 v; the simulated signal's own spectral peak is {c.step_freq_model_measured:.3f} Hz.",
            f"* units detected: {meta['units']}; sensor up-axis {meta['tilt_deg']:.1f} deg from gravity "
            f"(|g| measured {meta['g_measured']:.2f} m/s^2); fore-aft = horizontal part of sensor axis "
            f"{meta['forward_axis']}.",
            f"* model person: {c.mass_kg:.0f} kg, {c.height_m:.2f} m, preferred speed = the recording's "
            f"comfortable speed, nominal amplitudes, simulated {validation.MODEL_SECONDS:.0f} s at "
            f"{c.fs:.0f} Hz.",
            "",
        ]
    mob, ipol = comps
    lines += [
        "## Axis mapping and its check",
        "",
        "* mobgap: sensor x = up, y = mediolateral, z = anterior (mobgap's sensor-frame convention); "
        "fore-aft = +z.",
        "* IPOL: X about 34 deg off vertical in the X-Z plane, so Z is anteroposterior and Y lateral; "
        "fore-aft = -Z (Z points out of the back). The mean forward acceleration is zero on a straight "
        "walk and cannot tell the sign; the reasoning is anatomical (an axis normal to the skin at L5 "
        "points backward-up and reads +g sin(tilt), as Z does; mobgap's L5 sensor leans the same way) "
        "and dynamic: fore-aft acceleration follows d(vertical)/dt with a small lag in an "
        "inverted-pendulum gait (braking after heel strike while vertical acceleration peaks).",
        "* `dsp.infer_forward_axis` (stride vs step content picks lateral vs fore-aft, the pendulum "
        "correlation picks the sign; it is the default for Camargo files) recovers "
        f"{_infer(mob)} for mobgap and {_infer(ipol)} for IPOL, agreeing with the mapping above.",
        "",
        "## Caveats (what this does and does not show)",
        "",
        "* The model's nominal RMS at preferred speed (fore-aft 1.25, lateral 1.05, vertical 1.80 "
        "m/s^2) is the rounded geometric mean of these two recordings, and its waveform shape "
        "(harmonic amplitudes and phases) was taken from them; so the RMS rows check that one nominal "
        "person fits both subjects within 35%, and the spectra are similar partly by construction. "
        "Independent checks are the cadence law (REFERENCE §9, not fitted) and the REFERENCE ranges "
        "below. Both recordings are at comfortable speed, so they cannot test the speed exponents.",
        "* Both subjects step faster than the cadence law (+7% and +6%); the model is on the slow side.",
        f"* Lateral RMS: the IPOL subject sways more ({ipol.rms_rec[1]:.2f} m/s^2) than the typical "
        "range 0.7-1.2; the model keeps the REFERENCE range.",
        f"* Peaks: the recordings' vertical peaks are {np.abs(np.concatenate(mob.segments))[:, 2].max():.1f} "
        f"and {np.abs(np.concatenate(ipol.segments))[:, 2].max():.1f} m/s^2, i.e. mass x acceleration "
        f"peaks of {73 * np.abs(np.concatenate(mob.segments))[:, 2].max():.0f}-"
        f"{75 * np.abs(np.concatenate(ipol.segments))[:, 2].max():.0f} N: the raw force is far above "
        f"the robot's weight, hence the transmission gain {DEFAULT_GAIN} in `mjx_guidedog/gait/force.py`.",
        "",
        "## Model RMS vs speed (nominal person, preferred speed 1.25 m/s)",
        "",
        "REFERENCE §9 typical at preferred speed: vertical 1.5-2.5, fore-aft 1.0-1.8, lateral 0.7-1.2 "
        "m/s^2, all rising with speed.",
        "",
        *speed_table(),
        "",
        "![spectra](gait_validation.png)",
        "",
        "`gait_validation.png`: amplitude spectra (Hann window over the walking bout; IPOL averages its "
        "two straight parts; the model is cut into windows of the same length and averaged), vertical "
        "and fore-aft, dashed lines at the recording's and the model's step frequency.",
        "",
    ]
    atomic_write(OUT / "gait_validation.md", "\n".join(lines))


def _infer(c) -> str:
    return c.meta.get("inferred_forward", "?")


def plot(comps) -> None:
    fig, axes = plt.subplots(len(comps), 2, figsize=(11, 3.6 * len(comps)), squeeze=False)
    for row, c in zip(axes, comps):
        f, a_rec = validation.mean_spectrum(c.segments, c.fs, NFFT)
        window = min(len(s) for s in c.segments)
        fm, a_mod = validation.model_spectrum(c.model_accel, c.fs, window, NFFT)
        for ax, j, label in ((row[0], 2, "vertical"), (row[1], 0, "fore-aft")):
            ax.plot(f, a_rec[:, j], color="k", lw=1.2, label="recording")
            ax.plot(fm, a_mod[:, j], color="tab:orange", lw=1.2, label="model")
            ax.axvline(c.step_freq_rec, color="k", ls="--", lw=0.8)
            ax.axvline(c.step_freq_model, color="tab:orange", ls="--", lw=0.8)
            ax.set_xlim(0, 8)
            ax.set_title(f"{c.name}: {label}, {c.speed:.2f} m/s", fontsize=9)
            ax.set_xlabel("frequency (Hz)")
            ax.set_ylabel("amplitude (m/s$^2$)")
            ax.legend(fontsize=8)
    fig.tight_layout()
    tmp = OUT / ".gait_validation.png.tmp.png"
    fig.savefig(tmp, dpi=110)
    plt.close(fig)
    os.replace(tmp, OUT / "gait_validation.png")


def main() -> int:
    shared = paths.shared_data_dir()
    if shared is None:
        print("error: ../shared/data not found (set MJX_GUIDEDOG_SHARED)", file=sys.stderr)
        return 2
    t0 = time.time()
    comps = validation.validate(shared)
    inferred = validation.inferred_forward_axes(shared)  # data-driven check of the documented axes
    for c, key in zip(comps, ("mobgap", "ipol")):
        c.meta["inferred_forward"] = inferred[key]
    plot(comps)
    write_markdown(comps, time.time() - t0)
    for c in comps:
        print(f"{c.name}: step {c.step_freq_rec:.3f}/{c.step_freq_model:.3f} Hz, RMS rec "
              f"{np.round(c.rms_rec, 2)} model {np.round(c.rms_model, 2)} -> {'pass' if c.passed else 'FAIL'}")
    return 0 if all(c.passed for c in comps) else 1


if __name__ == "__main__":
    sys.exit(main())
