"""Step 4: noise removal: the zero-phase low-pass (:func:`talkface.signal.lowpass`), then Wiener
shrinkage of the principal components."""

from __future__ import annotations

import functools

import numpy as np
import scipy.interpolate
import scipy.signal

from talkface.signal import FRAME_RATE


@functools.lru_cache(maxsize=16)  # designing and sampling the filter cost more than using it
def _noise_gains(cutoff_hz: float, frame_rate: float, order: int) -> tuple[float, float]:
    """Power fractions of white noise passed by :func:`talkface.signal.lowpass` and by its
    complement."""
    sos = scipy.signal.butter(order, cutoff_hz, fs=frame_rate, output="sos")
    _, h = scipy.signal.sosfreqz(sos, worN=4096)
    h2 = np.abs(h) ** 2  # filtfilt: |H|^2 in amplitude
    return float(np.mean(h2**2)), float(np.mean((1.0 - h2) ** 2))


def spatial_denoise(
    smooth: np.ndarray, residual: np.ndarray, cutoff_hz: float, frame_rate: float = FRAME_RATE,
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
    yc = y - mu
    # the shrinkage is a smooth function of the scatter matrix, yc V diag(gain) V^T, so the
    # eigenvectors of the (3M x 3M) scatter give it as well as an SVD of the (T x 3M) data (to
    # rounding even where eigenvalues crowd: there the gains are equal too) at a third of the
    # cost; a null direction (T < 3M) gets lambda 0 and gain 0, and carries nothing anyway
    ev, vec = np.linalg.eigh(yc.T @ yc)
    lam = np.maximum(ev, 0.0) / max(T - 1, 1)
    gain = np.clip(1.0 - sigma2 / np.maximum(lam, np.finfo(float).tiny), 0.0, 1.0)
    return (mu + ((yc @ vec) * gain) @ vec.T).reshape(x.shape)
