"""Step 4: noise removal (zero-phase low-pass, Wiener shrinkage of the principal
components)."""

from __future__ import annotations

import numpy as np
import scipy.interpolate
import scipy.signal

from talkface.features.optical.config import _require


def lowpass(
    x: np.ndarray, cutoff_hz: float, frame_rate: float = 120.0, order: int = 4
) -> np.ndarray:
    """Zero-phase Butterworth low-pass along the first (time) axis.

    ``(T, ...) -> (T, ...)``.  ``sosfiltfilt`` runs the order-``order`` filter forwards and
    backwards: no delay (lip events stay aligned with the audio), magnitude |H|^2, i.e. -6 dB
    at ``cutoff_hz`` and an effective order 2 * ``order``.  The ends are odd-extended by
    3 * frame_rate / cutoff_hz samples (at most T - 1), which carries a linear trend through
    the edges without a start-up transient.
    """
    _require(0 < cutoff_hz < frame_rate / 2, "cutoff_hz", f"in (0, {frame_rate / 2})", cutoff_hz)
    x = np.asarray(x, dtype=np.float64)
    sos = scipy.signal.butter(order, cutoff_hz, fs=frame_rate, output="sos")
    # the odd extension must outlast the filter's transient (about fs / fc samples), or a low
    # cutoff leaves edge artefacts; scipy's default (3 * (2 * sections + 1)) is for high cutoffs
    padlen = min(max(3 * (2 * len(sos) + 1), int(np.ceil(3 * frame_rate / cutoff_hz))),
                 x.shape[0] - 1)
    return scipy.signal.sosfiltfilt(sos, x, axis=0, padlen=padlen)


def _noise_gains(cutoff_hz: float, frame_rate: float, order: int) -> tuple[float, float]:
    """Power fractions of white noise passed by :func:`lowpass` and by its complement."""
    sos = scipy.signal.butter(order, cutoff_hz, fs=frame_rate, output="sos")
    _, h = scipy.signal.sosfreqz(sos, worN=4096)
    h2 = np.abs(h) ** 2  # filtfilt: |H|^2 in amplitude
    return float(np.mean(h2**2)), float(np.mean((1.0 - h2) ** 2))


def spatial_denoise(
    smooth: np.ndarray, residual: np.ndarray, cutoff_hz: float, frame_rate: float = 120.0,
    order: int = 4,
) -> np.ndarray:
    """Wiener shrinkage of the low-passed markers along their principal axes.

    ``(T, M, 3), (T, M, 3) -> (T, M, 3)``.  The jitter that survives the low-pass is spread over
    all 3M coordinates, the facial motion over a few principal axes.  The per-coordinate noise
    variance is estimated from ``residual`` (what the low-pass removed, which is nearly all
    noise), scaled to the pass band; each principal component of ``smooth`` (variance lambda) is
    then multiplied by max(0, 1 - sigma^2 / lambda), the Wiener gain: axes carrying motion keep
    it, axes carrying only noise are removed.
    """
    x = np.asarray(smooth, dtype=np.float64)
    T = len(x)
    y = x.reshape(T, -1)
    passed, removed = _noise_gains(cutoff_hz, frame_rate, order)
    sigma2 = float(np.mean(np.asarray(residual) ** 2)) / removed * passed
    mu = y.mean(axis=0)
    u, s, vt = np.linalg.svd(y - mu, full_matrices=False)
    lam = s**2 / max(T - 1, 1)
    gain = np.clip(1.0 - sigma2 / np.maximum(lam, np.finfo(float).tiny), 0.0, 1.0)
    return (mu + (u * (s * gain)) @ vt).reshape(x.shape)
