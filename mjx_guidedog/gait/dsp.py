"""Signal tools for trunk accelerometry (numpy only): units, gravity alignment, resampling, spectra.

Used by the recording loaders (`io`, `external`), the validation script and the bank. Conventions:
arrays are (N,) or (N, 3) with time on axis 0; accelerations in m/s^2; the *walking frame* is
x forward (fore-aft), y left (lateral), z up (vertical), gravity removed (PAPER III-A, REFERENCE §9).

Gravity alignment (the usual static tilt correction of trunk accelerometry, Moe-Nilssen 1998): an
accelerometer reads specific force, so its mean over a walking bout (trunk acceleration averages to
about zero) is +g along the sensor's "up". That direction becomes +z; fore-aft is the horizontal part
of a chosen sensor axis; lateral = z x forward (right-handed); then the bout's mean is subtracted.
The sensor tilt is treated as constant over the bout (pelvic rocking of a few degrees is ignored).
"""

from __future__ import annotations

import numpy as np

from ..errors import GuidedogInputError

G = 9.80665  # standard gravity, m/s^2
AXIS_NAMES = ("fore_aft", "lateral", "vertical")

# |mean specific force| bands for unit detection: about 1 in g, about 9.81 in m/s^2. Real sensors are
# off by a few percent (the IPOL Xsens reads 10.13 m/s^2 at rest), hence the +-20% bands.
_G_BAND = (0.8, 1.2)
_MS2_BAND = (0.8 * G, 1.2 * G)


def detect_units(acc: np.ndarray, source) -> tuple[str, float]:
    """('g', 9.80665) or ('m/s^2', 1.0) from the magnitude of the mean acceleration (gravity).

    Raises GuidedogInputError(source, 'unknown units ...') when the magnitude is near neither.
    """
    mag = float(np.linalg.norm(np.mean(acc, axis=0)))
    if _G_BAND[0] <= mag <= _G_BAND[1]:
        return "g", G
    if _MS2_BAND[0] <= mag <= _MS2_BAND[1]:
        return "m/s^2", 1.0
    raise GuidedogInputError(
        source, f"unknown units: |mean acceleration| = {mag:.3g} (expected about 1 for g or "
        f"about 9.81 for m/s^2; is gravity already removed or the column scaled?)")


def axis_vector(label: str) -> np.ndarray:
    """'+X', '-z', 'Y' ... -> the signed unit vector of that sensor axis."""
    s = label.strip().upper()
    sign = -1.0 if s.startswith("-") else 1.0
    name = s.lstrip("+-")
    if name not in ("X", "Y", "Z"):
        raise GuidedogInputError(None, f"bad axis label {label!r}: use one of +X, -X, +Y, -Y, +Z, -Z")
    v = np.zeros(3)
    v["XYZ".index(name)] = sign
    return v


def gravity_frame(acc: np.ndarray, forward: np.ndarray, bout=slice(None),
                  source=None) -> tuple[np.ndarray, float]:
    """Rotation R (rows: forward, left, up, in sensor coordinates) and |g| measured over the bout.

    forward: the sensor axis (unit 3-vector) that points roughly forward; only its horizontal part
    is used, so a tilted sensor is fine as long as that axis is not near vertical.
    """
    mean = np.mean(acc[bout], axis=0)
    g_mag = float(np.linalg.norm(mean))
    up = mean / g_mag
    fwd = forward - np.dot(forward, up) * up
    n = np.linalg.norm(fwd)
    if n < 0.3:  # the chosen axis is within ~17 deg of vertical: its horizontal part is noise
        raise GuidedogInputError(source, f"forward axis {forward} is nearly vertical in this recording")
    fwd = fwd / n
    left = np.cross(up, fwd)
    return np.stack([fwd, left, up]), g_mag


def to_walking_frame(acc: np.ndarray, forward: np.ndarray, bout=slice(None),
                     source=None) -> tuple[np.ndarray, dict]:
    """Sensor-frame specific force (N, 3) m/s^2 -> walking-frame acceleration, gravity removed.

    Returns (walk (N, 3), info) with info = {'tilt_deg': angle between sensor up-axis and gravity,
    'g_measured': |mean| over the bout, 'rotation': R}. The bout's mean is zero afterwards.
    """
    R, g_mag = gravity_frame(acc, forward, bout, source)
    walk = acc @ R.T
    walk = walk - np.mean(walk[bout], axis=0)
    # tilt: angle between gravity and the sensor axis closest to it
    tilt = float(np.degrees(np.arccos(np.max(np.abs(R[2])))))
    return walk, {"tilt_deg": tilt, "g_measured": g_mag, "rotation": R}


def step_frequency_spectral(vertical: np.ndarray, fs: float, fmin: float = 1.0, fmax: float = 3.0) -> float:
    """Step frequency (Hz) = the peak of the vertical amplitude spectrum in [fmin, fmax]."""
    return spectral_peak(vertical, fs, fmin, fmax)


def spectral_peak(x: np.ndarray, fs: float, fmin: float, fmax: float) -> float:
    """Frequency of the largest amplitude-spectrum peak in [fmin, fmax] (Hann window, zero-padded
    to a 0.005 Hz grid, so short bouts still resolve a few-percent frequency difference)."""
    n = len(x)
    nfft = max(int(2 ** np.ceil(np.log2(fs / 0.005))), n)
    f, a = amplitude_spectrum(x, fs, nfft)
    band = (f >= fmin) & (f <= fmax)
    return float(f[band][np.argmax(a[band])])


def amplitude_spectrum(x: np.ndarray, fs: float, nfft: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Single-sided amplitude spectrum (same unit as x): a pure tone of amplitude A peaks at ~A."""
    x = np.asarray(x, dtype=np.float64)
    x = x - x.mean()
    w = np.hanning(len(x))
    nfft = nfft or len(x)
    spec = np.abs(np.fft.rfft(x * w, nfft)) * 2.0 / w.sum()
    return np.fft.rfftfreq(nfft, 1.0 / fs), spec


def band_power_ratio(x: np.ndarray, fs: float, f_a: float, f_b: float, half_width: float = 0.15) -> float:
    """Amplitude near f_a over amplitude near f_b (peak within +-half_width Hz of each)."""
    f, a = amplitude_spectrum(x, fs, max(len(x), int(fs / 0.01)))

    def peak(fc):
        m = np.abs(f - fc) <= half_width
        return a[m].max()

    return float(peak(f_a) / max(peak(f_b), 1e-12))


def infer_forward_axis(acc: np.ndarray, fs: float, bout=slice(None)) -> tuple[str, dict]:
    """Guess which signed sensor axis points forward, from the data alone.

    1. up = direction of the mean (gravity); the two sensor axes farthest from it are horizontal-ish.
    2. Lateral vs fore-aft: mediolateral trunk acceleration repeats once per stride (left/right
       sway), fore-aft once per step, so the axis with the larger stride/step amplitude ratio is
       lateral, the other fore-aft.
    3. Sign: in an inverted-pendulum gait the trunk brakes after each heel strike while the vertical
       acceleration peaks, so fore-aft acceleration follows the time derivative of vertical
       acceleration with a small positive lag: corr(fore_aft, d vertical/dt) > 0 at lags 0-80 ms.
       (Checked on both real layouts with documented axes: mobgap +z, IPOL -Z.)
    Returns (label like '-Z', diagnostics: step_freq_hz, stride/step amplitude ratio of the two
    candidate axes, pendulum_corr = the correlation for the chosen axis taken with + sign).
    """
    a = acc[bout]
    mean = a.mean(axis=0)
    up = mean / np.linalg.norm(mean)
    order = np.argsort(np.abs(up))  # the two smallest |cos| are the horizontal-ish axes
    cand = order[:2]
    vertical = (a - mean) @ up
    f_step = step_frequency_spectral(vertical, fs, 1.0, 3.0)
    ratios = {}
    for k in cand:
        e = np.zeros(3)
        e[k] = 1.0
        h = e - np.dot(e, up) * up
        ratios[int(k)] = band_power_ratio((a - mean) @ h, fs, f_step / 2, f_step)
    fwd_idx = min(ratios, key=ratios.get)
    e = np.zeros(3)
    e[fwd_idx] = 1.0
    walk, _ = to_walking_frame(acc, e, bout)
    w = lowpass(walk[bout], fs, 8.0)
    dv = np.gradient(w[:, 2]) * fs
    lags = range(0, max(1, int(0.08 * fs)) + 1)
    n = len(w)
    cors = [np.corrcoef(w[lag:, 0], dv[: n - lag])[0, 1] for lag in lags]
    best = float(cors[int(np.argmax(np.abs(cors)))])
    sign = "+" if best > 0 else "-"
    label = sign + "XYZ"[fwd_idx]
    return label, {"step_freq_hz": f_step, "stride_step_ratio": {"XYZ"[k]: r for k, r in ratios.items()},
                   "pendulum_corr": best}


def fir_lowpass(fs: float, cutoff: float, numtaps: int | None = None) -> np.ndarray:
    """Linear-phase windowed-sinc (Blackman) low-pass taps with unit DC gain."""
    if numtaps is None:
        # Blackman transition width is about 5.5 fs / numtaps; aim for ~0.2 * cutoff.
        numtaps = int(np.ceil(5.5 * fs / (0.2 * cutoff))) | 1
        numtaps = min(max(numtaps, 31), 1001)
    n = np.arange(numtaps) - (numtaps - 1) / 2
    h = np.sinc(2 * cutoff / fs * n) * np.blackman(numtaps)
    return h / h.sum()


def lowpass(x: np.ndarray, fs: float, cutoff: float, numtaps: int | None = None) -> np.ndarray:
    """Zero-phase FIR low-pass along axis 0 (reflect-padded ends)."""
    h = fir_lowpass(fs, cutoff, numtaps)
    x = np.asarray(x, dtype=np.float64)
    pad = min(len(h) // 2, len(x) - 1)
    two_d = x.ndim == 2
    xs = x if two_d else x[:, None]
    out = np.empty_like(xs)
    for j in range(xs.shape[1]):
        xp = np.pad(xs[:, j], pad, mode="reflect")
        y = np.convolve(xp, h, mode="same")
        out[:, j] = y[pad: pad + len(x)]
    return out if two_d else out[:, 0]


def resample(x: np.ndarray, fs_in: float, fs_out: float) -> np.ndarray:
    """Resample along axis 0 from fs_in to fs_out (Hz). Decimation low-passes first at 0.4 fs_out
    (80% of the new Nyquist) so step harmonics above it do not alias; then linear interpolation at
    t = k / fs_out for every k with t <= the last input time."""
    x = np.asarray(x, dtype=np.float64)
    if fs_out < fs_in:
        x = lowpass(x, fs_in, 0.4 * fs_out)
    t_in = np.arange(len(x)) / fs_in
    n_out = int(np.floor(t_in[-1] * fs_out + 1e-9)) + 1
    t_out = np.arange(n_out) / fs_out
    if x.ndim == 1:
        return np.interp(t_out, t_in, x)
    return np.stack([np.interp(t_out, t_in, x[:, j]) for j in range(x.shape[1])], axis=1)


def rms(x: np.ndarray, axis=0) -> np.ndarray:
    x = np.asarray(x, dtype=np.float64)
    return np.sqrt(np.mean(np.square(x - np.mean(x, axis=axis, keepdims=True)), axis=axis))
