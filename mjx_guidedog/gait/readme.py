"""Writes gait_data/README.md: what the generated files are, how they were made, who is held out.

Kept apart from `generate` because it is mostly text. The README is regenerated with the data, so
the seed, the command, the split and the per-person numbers in it always describe the files beside it.
"""

from __future__ import annotations

from .force import DEFAULT_GAIN, DEFAULT_MASK
from .io import atomic_write
from .model import RMS_AT_PREFERRED, SPEED_EXPONENT

_TEMPLATE = """# gait_data — simulated human gait for the harness perturbation

Lower-trunk 3-axis acceleration of {n_people} simulated people walking on a treadmill with speed
changes, used as the human-gait perturbation at the harness (PAPER III-A: force = human mass x
trunk acceleration). The paper used recordings from Camargo et al. 2021; those are not
redistributable, so these files come from the project's gait model (`mjx_guidedog/gait/model.py`),
calibrated and checked against two real lower-back recordings (`experiments/gait_validation.md`).
They are synthetic: nothing here is a measurement of a real person.

## How they were made

    {command} --seed {seed} --people {n_people} --heldout {n_heldout}

Same command, same files (person i uses only `numpy.random.default_rng([seed, i])`; the tests
regenerate one person in memory and compare it with its file).

## Files

* `P01.csv` ... one per person, 200 Hz, header
  `time,fore_aft,lateral,vertical,treadmill_speed`: time (s, from 0), trunk acceleration (m/s^2,
  gravity removed) in the person's walking frame (x forward, y left, z up), treadmill belt speed
  (m/s). Accelerations to 1e-4 m/s^2, time to 1 ms, speed to 1 mm/s.
* `subjects.csv`: `id,mass_kg,height_m,preferred_speed,variability,split` (variability = stride-time
  coefficient of variation; split = train | heldout) followed by the remaining model parameters:
  `cadence_scale` (x the cadence law), `rms_fore_aft,rms_lateral,rms_vertical` (m/s^2, RMS at the
  preferred speed), `noise_std` (m/s^2, sensor noise).
* Read them with `mjx_guidedog.gait.load_gait_csv` / `read_subjects`, or all at once at the
  control rate with `mjx_guidedog.gait.load_bank(split, dt)`.

## Model (summary; the module docstring of `model.py` has the details and the calibration)

* Step frequency c (0.87 + 0.74 v) Hz (REFERENCE §9), phase integrated from the instantaneous
  frequency so speed ramps bend the rhythm smoothly; stride-to-stride period jitter (CV =
  variability) and amplitude jitter (CV = 2.5 x variability).
* Vertical and fore-aft repeat at the step frequency with harmonics, mediolateral at the stride
  frequency (half) with odd harmonics; waveform shape from the two real recordings.
* Per-axis RMS = R (v / v_pref)^p with nominal R = {rms_nominal} m/s^2 (fore-aft, lateral,
  vertical) and p = {exponents}; the part a stride average removes is stride-to-stride waveform
  variability (weight 0.40) plus band-limited 0.3-8 Hz noise (0.20); plus white sensor noise.
* People: height N(1.72, 0.09) m, BMI N(24, 2.5), preferred speed from a Froude number U(0.16, 0.22),
  variability U(1.5%, 3.5%), RMS at preferred speed lognormal around the nominal person and inside
  REFERENCE §9's ranges (1.0-1.8, 0.7-1.2, 1.5-2.5 m/s^2).
* Treadmill protocol like Camargo's: four speed plateaus of 12-18 s on the 0.05 m/s grid over
  0.50-1.85 m/s (preferred first, then one <= 0.75, one >= 1.60, one other), cosine ramps at a mean
  0.15 m/s^2.

## Train / held-out split (by person)

The held-out people are drawn from the seed (`default_rng([seed, 10000])`) and are used only for
evaluation, as the paper evaluates on "a person not seen in training" (Table II). Training code
must load `split="train"`; `load_bank("heldout")` is for evaluation.

| id | split | mass kg | height m | pref. speed m/s | variability | trial s | speeds m/s | RMS @ pref. (fa / lat / vert) m/s^2 | peak abs(F) N | RMS abs(F) N |
|---|---|---|---|---|---|---|---|---|---|---|
{rows}

Force columns: the default harness force model `F = gain x mass x a x mask` with gain
{gain} and mask {mask} (fore-aft, lateral, vertical), over the whole trial resampled to the
control rate (dt = 0.033 s). See `mjx_guidedog/gait/force.py` for why the gain is 0.05
(a relaxed arm on a rigid handle; the raw mass x acceleration would be 150-300 N).
Training people: peak abs(F) {train_peak}, RMS abs(F) {train_rms}.
"""


def write_readme(path, seed, n_people, n_heldout, rows) -> None:
    """rows: (PersonTrial, split, generate.trial_summary(...)) per person."""
    from .generate import GENERATE_COMMAND

    lines, peaks, rmss = [], [], []
    for tr, split, s in rows:
        p = tr.params
        f = s["force"]
        r = s["rms_pref"]
        lines.append(
            f"| {tr.id} | {split} | {p.mass_kg:.1f} | {p.height_m:.2f} | {p.preferred_speed:.2f} | "
            f"{100 * p.variability:.1f}% | {s['duration']:.0f} | {s['speed_range'][0]:.2f}-"
            f"{s['speed_range'][1]:.2f} | {r[0]:.2f} / {r[1]:.2f} / {r[2]:.2f} | {f['peak_norm']:.1f} | "
            f"{f['rms_norm']:.1f} |")
        if split == "train":
            peaks.append(f["peak_norm"])
            rmss.append(f["rms_norm"])
    text = _TEMPLATE.format(
        n_people=n_people, command=GENERATE_COMMAND, seed=seed, n_heldout=n_heldout,
        rms_nominal=tuple(float(x) for x in RMS_AT_PREFERRED),
        exponents=tuple(float(x) for x in SPEED_EXPONENT), rows="\n".join(lines),
        gain=DEFAULT_GAIN, mask=tuple(float(x) for x in DEFAULT_MASK),
        train_peak=f"{min(peaks):.1f}-{max(peaks):.1f} N" if peaks else "n/a",
        train_rms=f"{min(rmss):.1f}-{max(rmss):.1f} N" if rmss else "n/a")
    atomic_write(path, text)
