"""A biomechanical model of the lower-trunk 3-axis acceleration of a walking person (PAPER III-A).

The paper perturbs the robot with F = human mass x trunk acceleration from recorded treadmill gait
(Camargo et al. 2021). Those recordings are not redistributable, so the project simulates people
with this model, calibrated against two real lower-back recordings (experiments/gait_validation.md).

Model, per axis j in the walking frame (fore-aft, lateral, vertical; m/s^2, gravity removed):

    a_j(t) = A_j(t) [ sqrt(1 - q_h^2 - q_b^2) s_j(phi) + q_h r_j(phi) + q_b n_j(t) ] + sigma e_j(t)

* Cadence (REFERENCE §9): step frequency f_step(v) = c (0.87 + 0.74 v) Hz, v the treadmill speed
  (m/s), c a per-person cadence scale (nominal 1). Stride frequency = f_step / 2.
* Phase phi (stride cycles) is integrated from the instantaneous frequency,
  dphi/dt = f_stride(v(t)) (1 + CV_T xi(phi)), so speed changes bend the rhythm smoothly, never
  jump it. xi is one standard-normal draw per stride, linearly interpolated in phase: stride-to-stride
  period jitter with coefficient of variation CV_T = the person's `variability` (healthy adults
  1.5-3%).
* Waveform s_j: a Fourier series over stride harmonics k = 1..8, unit RMS. Vertical and fore-aft
  are dominated by even k (k = 2 is the step frequency), mediolateral by odd k (k = 1 is the stride
  frequency: the trunk sways left then right once per stride). Amplitude ratios are the mean of the
  two real recordings, phases come from the IPOL stride-averaged waveform (phase 0 = left heel
  strike); rounded. The shape is fixed; only its amplitude and rhythm change with speed.
* Amplitude A_j(t) = R_j (v(t) / v_pref)^p_j (1 + CV_A eta(phi)): R_j is the person's RMS at their
  preferred speed v_pref (inside REFERENCE §9's typical ranges), p_j the speed exponent, CV_A =
  2.5 CV_T the stride-to-stride amplitude jitter. Scaling by v / v_pref (not absolute v) follows
  dynamic similarity: preferred speed grows with sqrt(leg length) (about the same Froude number for
  everyone), and at equal Froude number trunk accelerations are about equal in units of g.
* The part a stride average removes (IPOL: RMS around the stride-averaged waveform is 0.41-0.52
  of the total) has two pieces, both unit RMS before weighting: q_h r_j(phi), stride-to-stride
  waveform variability (every harmonic's complex coefficient gets a fresh random offset per stride,
  linearly interpolated in phase; weight |c_k| + 0.3 so the weak, asymmetric harmonics vary too),
  which spreads energy around the harmonics as in the recordings' spectra; and q_b n_j(t),
  band-limited noise (0.3-8 Hz) for the rest. q_h = 0.40, q_b = 0.20 (sqrt(q_h^2 + q_b^2) = 0.45).
* sigma e_j: white sensor noise (MEMS accelerometer at 100-200 Hz: 0.02-0.05 m/s^2).

Calibration of the constants (experiments/gait_validation.py re-checks them):
  R nominal = (fore-aft 1.25, lateral 1.05, vertical 1.80) m/s^2 = the rounded geometric mean of the
  two recordings' RMS (mobgap 1.15/0.86/1.56 at 0.97 m/s, IPOL 1.41/1.28/2.06 at about 1.08 m/s, both
  at comfortable speed), which lies inside REFERENCE §9's ranges (1.0-1.8 / 0.7-1.2 / 1.5-2.5).
  p = (1.5, 0.7, 1.5): RMS rises with speed faster than linearly for vertical and fore-aft and
  weakly for lateral, the usual finding in trunk accelerometry; a modelling choice, since both
  recordings are at comfortable speed and cannot fix p.
  The cadence law is used as REFERENCE gives it, without a height term: both subjects step faster
  than it (+7% mobgap, 1.59 m; +6% IPOL, 1.75 m). A dynamic-similarity height term would put the
  shorter subject on the law (-1%) and move the taller one slightly away (-7%); two subjects are no
  evidence either way.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from .dsp import AXIS_NAMES

CADENCE_INTERCEPT = 0.87  # Hz
CADENCE_SLOPE = 0.74  # Hz per m/s
# Per-axis constants, order (fore-aft, lateral, vertical).
RMS_AT_PREFERRED = np.array([1.25, 1.05, 1.80])  # m/s^2, nominal person at v_pref
RMS_RANGE = np.array([[1.0, 1.8], [0.7, 1.2], [1.5, 2.5]])  # m/s^2, REFERENCE §9 typical at v_pref
SPEED_EXPONENT = np.array([1.5, 0.7, 1.5])
WAVEFORM_VARIABILITY = 0.40  # q_h
APERIODIC_FRACTION = 0.20  # q_b
AMPLITUDE_JITTER_PER_PERIOD_JITTER = 2.5  # CV_A / CV_T
APERIODIC_BAND = (0.3, 8.0)  # Hz

# Stride-harmonic shape, k = 1..8 (k = 2 is the step frequency). Amplitudes relative (normalised to
# unit RMS below); phases in degrees, 0 = left heel strike.
HARMONIC_AMPLITUDE = np.array([
    [0.15, 1.25, 0.10, 0.25, 0.15, 0.65, 0.05, 0.20],  # fore-aft
    [0.65, 0.25, 0.45, 0.10, 0.60, 0.15, 0.30, 0.15],  # lateral
    [0.05, 1.85, 0.10, 0.50, 0.10, 0.95, 0.05, 0.85],  # vertical
])
HARMONIC_PHASE_DEG = np.array([
    [145, 90, 35, -115, 145, 30, 155, -135],
    [95, -65, -120, -60, 150, 145, 70, 100],
    [-135, -20, 45, -25, 180, 5, -140, -80],
], dtype=np.float64)
_HARMONIC_COEF = HARMONIC_AMPLITUDE / np.sqrt(0.5 * np.sum(HARMONIC_AMPLITUDE**2, axis=1, keepdims=True))


@dataclasses.dataclass(frozen=True)
class GaitParams:
    """One simulated person. Units: kg, m, m/s, m/s^2; `variability` is the stride-time CV."""

    mass_kg: float = 72.0
    height_m: float = 1.72
    preferred_speed: float = 1.25
    variability: float = 0.02
    cadence_scale: float = 1.0
    rms_at_preferred: tuple[float, float, float] = tuple(RMS_AT_PREFERRED)  # fore-aft, lateral, vertical
    noise_std: float = 0.03


def step_frequency(speed, cadence_scale: float = 1.0):
    """Step frequency (Hz) at treadmill speed v (m/s): c (0.87 + 0.74 v) (REFERENCE §9)."""
    return cadence_scale * (CADENCE_INTERCEPT + CADENCE_SLOPE * np.asarray(speed, dtype=np.float64))


def rms_amplitude(params: GaitParams, speed) -> np.ndarray:
    """Expected per-axis RMS (m/s^2, shape speed.shape + (3,)) at speed v, sensor noise excluded."""
    v = np.maximum(np.asarray(speed, dtype=np.float64), 0.0)[..., None]
    return np.asarray(params.rms_at_preferred) * (v / params.preferred_speed) ** SPEED_EXPONENT


def waveform(phase) -> np.ndarray:
    """Unit-RMS periodic shape s_j at stride phase phi (cycles): shape phase.shape + (3,)."""
    phi = np.asarray(phase, dtype=np.float64)[..., None, None]
    k = np.arange(1, HARMONIC_AMPLITUDE.shape[1] + 1)
    arg = 2 * np.pi * k * phi + np.radians(HARMONIC_PHASE_DEG)
    return np.sum(_HARMONIC_COEF * np.cos(arg), axis=-1)


def _waveform_variability(rng: np.random.Generator, phase: np.ndarray, n_strides: int) -> np.ndarray:
    """(N, 3) unit-RMS r_j(phi): per-stride random harmonic coefficients, interpolated in phase."""
    k = np.arange(1, HARMONIC_AMPLITUDE.shape[1] + 1)
    weight = _HARMONIC_COEF + 0.3  # (3, K)
    delta = rng.standard_normal((n_strides, 3, len(k))) + 1j * rng.standard_normal((n_strides, 3, len(k)))
    i0 = np.clip(np.floor(phase).astype(int), 0, n_strides - 2)
    u = (phase - i0)[:, None, None]
    d = (1.0 - u) * delta[i0] + u * delta[i0 + 1]  # (N, 3, K)
    r = np.sum(weight * np.real(d * np.exp(2j * np.pi * k * phase[:, None, None])), axis=-1)
    return r / np.sqrt(np.mean(r**2, axis=0, keepdims=True))


def _band_noise(rng: np.random.Generator, n: int, fs: float) -> np.ndarray:
    """(n, 3) unit-RMS noise with a flat band APERIODIC_BAND (smooth 4th-order edges)."""
    white = rng.standard_normal((n, 3))
    spec = np.fft.rfft(white, axis=0)
    f = np.fft.rfftfreq(n, 1.0 / fs)
    lo, hi = APERIODIC_BAND
    gain = 1.0 / np.sqrt(1.0 + (lo / np.maximum(f, 1e-9)) ** 8) / np.sqrt(1.0 + (f / hi) ** 8)
    out = np.fft.irfft(spec * gain[:, None], n, axis=0)
    return out / np.sqrt(np.mean(out**2, axis=0, keepdims=True))


def simulate(params: GaitParams, speed: np.ndarray, fs: float, rng: np.random.Generator,
             return_phase: bool = False):
    """Trunk acceleration (N, 3) m/s^2 for a treadmill speed profile `speed` (N,) sampled at fs Hz.

    Draws from `rng` in a fixed order (phase start, period jitter, amplitude jitter, waveform
    variability, band noise, sensor noise), so the same generator state gives the same signal.
    """
    v = np.asarray(speed, dtype=np.float64)
    n = len(v)
    dt = 1.0 / fs
    f_stride = 0.5 * step_frequency(v, params.cadence_scale)
    phi0 = rng.uniform(0.0, 1.0)
    base = phi0 + np.concatenate([[0.0], np.cumsum(f_stride[:-1]) * dt])  # unjittered phase
    n_strides = int(np.ceil(base[-1])) + 2
    xi = rng.standard_normal(n_strides)
    eta = rng.standard_normal(n_strides)
    strides = np.arange(n_strides)
    period_mod = 1.0 + params.variability * np.interp(base, strides, xi)
    phase = phi0 + np.concatenate([[0.0], np.cumsum(f_stride[:-1] * period_mod[:-1]) * dt])
    cv_amp = AMPLITUDE_JITTER_PER_PERIOD_JITTER * params.variability
    amp = rms_amplitude(params, v) * (1.0 + cv_amp * np.interp(phase, strides, eta))[:, None]
    qh, qb = WAVEFORM_VARIABILITY, APERIODIC_FRACTION
    shape = np.sqrt(1.0 - qh**2 - qb**2) * waveform(phase)
    shape = shape + qh * _waveform_variability(rng, phase, n_strides)
    shape = shape + qb * _band_noise(rng, n, fs)
    acc = amp * shape + params.noise_std * rng.standard_normal((n, 3))
    return (acc, phase) if return_phase else acc


__all__ = [
    "AXIS_NAMES", "GaitParams", "step_frequency", "rms_amplitude", "waveform", "simulate",
    "RMS_AT_PREFERRED", "RMS_RANGE", "SPEED_EXPONENT", "WAVEFORM_VARIABILITY", "APERIODIC_FRACTION",
]
