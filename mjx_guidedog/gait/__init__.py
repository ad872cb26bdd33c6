"""Human gait data and the harness force model (PAPER III-A, REFERENCE §9).

* `model`    — lower-trunk 3-axis acceleration of a walking person (cadence, harmonics, speed law,
               per-person variability); `simulate(params, speed, fs, rng)`.
* `generate` — `python -m mjx_guidedog.gait.generate`: the simulated people in gait_data/.
* `io`       — the project's CSV format and subjects.csv (validated readers, atomic writers).
* `external` — Camargo IMU CSV, mobgap CSV and IPOL loaders into the walking frame.
* `dsp`      — units, gravity alignment, resampling, spectra (numpy only).
* `force`    — F = gain x mass x a x mask with DEFAULT_GAIN / DEFAULT_MASK and why.
* `bank`     — GaitBank / load_bank / force_at for the environment (JAX).

`bank` names are imported lazily so that the numpy-only tools start without JAX.
"""

from .external import load_camargo_csv, load_ipol, load_mobgap_csv
from .force import DEFAULT_GAIN, DEFAULT_MASK, harness_force
from .io import GaitRecording, load_gait_csv, read_subjects
from .model import GaitParams, simulate, step_frequency

_LAZY = {"GaitBank", "load_bank", "force_at", "bank_ids"}


def __getattr__(name):
    if name in _LAZY:
        from . import bank

        return getattr(bank, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


__all__ = [
    "DEFAULT_GAIN", "DEFAULT_MASK", "GaitBank", "GaitParams", "GaitRecording", "bank_ids", "force_at",
    "harness_force", "load_bank", "load_camargo_csv", "load_gait_csv", "load_ipol", "load_mobgap_csv",
    "read_subjects", "simulate", "step_frequency",
]
