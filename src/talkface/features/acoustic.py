"""Acoustic features at the marker frame rate (paper Sec. 2.1 and 4.1).

Speech is cut into frames centred exactly on the marker times t_k = k / frame_rate, each frame is
pre-emphasised and windowed, and an LPC model of order 16 is fitted by the autocorrelation
method.  Two representations are derived from it:

* ``lsp``  (T, 17): the gain K and the 16 line spectral frequencies in radians, in the layout of
  SPTK's ``lpc2lsp`` (``[K, w_1, ..., w_16]``, 0 < w_1 < ... < w_16 < pi);
* ``lpcc`` (T, 15): the LPC cepstrum c_1 .. c_15 of H(z) = K / A(z).

The fast path frames with stride tricks and runs Levinson-Durbin and the LSP root search in numba
kernels over all frames at once; :func:`acoustic_features_reference` computes the same features
frame by frame with pysptk for benchmarks and cross-checks.  See docs/features-acoustic.md.

Public API
----------
AcousticConfig               frozen analysis settings
acoustic_features            (N,) signal -> {"lpcc": (T, 15), "lsp": (T, 17), ...}
acoustic_features_reference  the same, frame by frame through pysptk (slow, for checking)
frame_centres                (T,) sample index of each frame centre
default_n_frames             number of frames covering a signal
window_length                odd window length in samples
frame_signal                 (N,) -> (T, L) frames centred on the frame times
autocorrelation              (T, L) -> (T, p + 1)
regularise_autocorrelation   white-noise correction and absolute noise floor
levinson_durbin              (T, p + 1) autocorrelation -> (T, p + 1) LPC, (T,) error
lpc2lsp, lsp2lpc             (T, p + 1) <-> (T, p + 1), SPTK layouts with the gain first
lpc2lpcc                     (T, p + 1) -> (T, n) cepstrum c_1 .. c_n
delta                        (T, D) -> (T, D) regression deltas
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from fractions import Fraction

import numba
import numpy as np
import scipy.signal

from talkface.errors import ParameterError, TalkfaceError
from talkface.signal import FRAME_RATE
from talkface.validation import is_int, require

__all__ = [
    "AcousticConfig",
    "acoustic_features",
    "acoustic_features_reference",
    "autocorrelation",
    "default_n_frames",
    "delta",
    "frame_centres",
    "frame_signal",
    "levinson_durbin",
    "lpc2lpcc",
    "lpc2lsp",
    "lsp2lpc",
    "regularise_autocorrelation",
    "window_length",
]


@dataclass(frozen=True)
class AcousticConfig:
    """Settings of the acoustic analysis.

    Attributes
    ----------
    frame_rate : float > 0
        Frames per second; 120 matches the marker rate.  Frame k is centred on t = k / frame_rate.
    window_s : float > 0
        Window length in seconds.  The length in samples is made odd (2 * round(window_s*sr/2)
        + 1) so that the window is symmetric about its centre sample.
    preemphasis : float in [0, 1)
        Coefficient alpha of y[n] - alpha * y[n - 1], applied to the whole signal before framing.
    lpc_order : int >= 1
        Order p of the LPC model (the paper: 16, so ``lsp`` has p + 1 = 17 columns).
    n_lpcc : int >= 1
        Number of cepstral coefficients c_1 .. c_n (the paper: 15).
    window : str
        A symmetric window of :func:`scipy.signal.get_window` ("hamming", "hann", ...).
    deltas : bool
        Also return ``"lpcc_delta"`` (T, n_lpcc).
    log_energy : bool
        Also return ``"log_energy"`` (T, 1).
    analysis_sr : int or None
        Resample to this rate before analysis; None analyses at the native rate.
    white_noise_correction : float >= 0
        r[0] is multiplied by (1 + this): a -90 dB white-noise floor relative to the frame
        power that keeps the normal equations well conditioned.
    noise_floor : float > 0
        Absolute RMS (full scale = 1) of white noise assumed under every frame; it defines the
        LPC of an all-zero frame (A(z) = 1) and the gain floor
        K_min = noise_floor * sqrt(sum(window ** 2)).
    """

    frame_rate: float = FRAME_RATE
    window_s: float = 0.025
    preemphasis: float = 0.97
    lpc_order: int = 16
    n_lpcc: int = 15
    window: str = "hamming"
    deltas: bool = False
    log_energy: bool = False
    analysis_sr: int | None = None
    white_noise_correction: float = 1e-9
    noise_floor: float = 1e-8

    def __post_init__(self) -> None:
        require(self.frame_rate > 0, "frame_rate", "> 0", self.frame_rate)
        require(self.window_s > 0, "window_s", "> 0", self.window_s)
        require(0 <= self.preemphasis < 1, "preemphasis", "in [0, 1)", self.preemphasis)
        require(is_int(self.lpc_order) and self.lpc_order >= 1, "lpc_order", "an int >= 1",
                 self.lpc_order)
        require(is_int(self.n_lpcc) and self.n_lpcc >= 1, "n_lpcc", "an int >= 1", self.n_lpcc)
        require(self.analysis_sr is None or (is_int(self.analysis_sr) and self.analysis_sr > 0),
                 "analysis_sr", "None or an int > 0", self.analysis_sr)
        require(self.white_noise_correction >= 0, "white_noise_correction", ">= 0",
                 self.white_noise_correction)
        require(self.noise_floor > 0, "noise_floor", "> 0", self.noise_floor)
        try:
            scipy.signal.get_window(self.window, 8, fftbins=False)
        except ValueError as exc:
            raise ParameterError(f"window={self.window!r} is not a scipy window ({exc})") from None

    def to_dict(self) -> dict[str, object]:
        """The settings as a JSON-serialisable dict (for model and cache metadata)."""
        return dataclasses.asdict(self)


# --------------------------------------------------------------------------------------------
# Framing


def frame_centres(n_frames: int, sr: float, frame_rate: float = FRAME_RATE) -> np.ndarray:
    """Sample index of the centre of every frame.

    ``(T,) int64``: c_k = floor(k * sr / frame_rate + 1/2), computed for each k directly (never
    by accumulating a hop), in exact rational arithmetic when sr and frame_rate are integers.
    At 44.1 kHz and 120 Hz the hop is 367.5 samples, so odd frames sit half a sample (11 us)
    late; the error never grows with k.

    Parameters
    ----------
    n_frames : int >= 0
    sr : float > 0
        Sampling rate of the signal being framed.
    frame_rate : float > 0
    """
    k = np.arange(int(n_frames), dtype=np.int64)
    if float(sr).is_integer() and float(frame_rate).is_integer():
        # 2 k sr + rate over 2 rate is the exact half-up rounding of k sr / rate, in integers
        num, den = 2 * int(sr), 2 * int(frame_rate)
        return (k * num + int(frame_rate)) // den
    ratio = Fraction(sr) / Fraction(frame_rate)
    return np.array([int(np.floor(Fraction(int(i)) * ratio + Fraction(1, 2))) for i in k],
                    dtype=np.int64)


def default_n_frames(n_samples: int, sr: float, frame_rate: float = FRAME_RATE) -> int:
    """Frames at t = k / frame_rate for every t within the signal: floor(duration * rate) + 1.

    Zero samples give one frame (t = 0), so the result is never 0.
    """
    return int(Fraction(int(n_samples)) * Fraction(frame_rate) / Fraction(sr)) + 1


def window_length(sr: float, window_s: float) -> int:
    """Odd window length in samples closest to ``window_s * sr`` (1103 at 44.1 kHz, 401 at 16)."""
    return 2 * int(round(window_s * sr / 2.0)) + 1


def frame_signal(y: np.ndarray, centres: np.ndarray, length: int) -> np.ndarray:
    """Frames of odd ``length`` centred on ``centres``, zero-padded beyond the signal.

    ``(N,) -> (T, length)``.  A strided view of the padded signal is indexed once, so the cost
    is one copy of the frames.

    Parameters
    ----------
    y : ndarray of shape (N,)
    centres : ndarray of shape (T,), int
        Centre sample of each frame (may lie beyond the signal).
    length : int, odd
    """
    half = length // 2
    last = int(centres[-1]) if len(centres) else 0
    right = max(0, last + half + 1 - len(y))
    padded = np.concatenate([np.zeros(half), np.asarray(y, dtype=np.float64), np.zeros(right)])
    view = np.lib.stride_tricks.sliding_window_view(padded, length)
    return view[np.asarray(centres, dtype=np.int64)]


def _preemphasise(y: np.ndarray, alpha: float) -> np.ndarray:
    out = np.array(y, dtype=np.float64)
    out[1:] -= alpha * out[:-1]
    return out


def _analysis_window(name: str, length: int) -> np.ndarray:
    # symmetric (fftbins=False): an analysis window centred on its middle sample
    return scipy.signal.get_window(name, length, fftbins=False).astype(np.float64)


# --------------------------------------------------------------------------------------------
# Autocorrelation and Levinson-Durbin


# fastmath only reassociates the dot products (SIMD); inputs are checked finite beforehand
@numba.njit(cache=True, nogil=True, fastmath=True, inline="always")
def _lags(x: np.ndarray, order: int, out: np.ndarray) -> None:  # pragma: no cover
    # out[k] = sum_i x[i] x[i + k], k = 0..order: the one loop both kernels below inline
    length = x.shape[0]
    for k in range(order + 1):
        acc = 0.0
        for i in range(length - k):
            acc += x[i] * x[i + k]
        out[k] = acc


@numba.njit(cache=True, nogil=True, fastmath=True)
def _autocorrelation_kernel(frames: np.ndarray, order: int) -> np.ndarray:  # pragma: no cover
    r = np.zeros((frames.shape[0], order + 1))
    for t in range(frames.shape[0]):
        _lags(frames[t], order, r[t])
    return r


@numba.njit(cache=True, nogil=True, fastmath=True)
def _framed_autocorrelation_kernel(e: np.ndarray, centres: np.ndarray, window: np.ndarray,
                                   order: int) -> np.ndarray:  # pragma: no cover
    # autocorrelation(frame_signal(e, centres, len(window)) * window) one frame at a time in
    # a reused buffer: the (T, L) frames (3 MB for an utterance at 44.1 kHz) are never built
    n = e.shape[0]
    length = window.shape[0]
    half = length // 2
    r = np.zeros((centres.shape[0], order + 1))
    x = np.zeros(length)
    for t in range(centres.shape[0]):
        start = centres[t] - half
        for i in range(length):
            k = start + i
            x[i] = e[k] * window[i] if 0 <= k < n else 0.0
        _lags(x, order, r[t])
    return r


def autocorrelation(frames: np.ndarray, order: int) -> np.ndarray:
    """Biased (unnormalised) autocorrelation r[k] = sum_n x[n] x[n + k], k = 0..order.

    ``(T, L) -> (T, order + 1)``.  Unnormalised like SPTK's ``acorr``, so the LPC gain has
    SPTK's scale.
    """
    frames = np.ascontiguousarray(frames, dtype=np.float64)
    return _autocorrelation_kernel(frames, int(order))


def regularise_autocorrelation(
    r: np.ndarray, window: np.ndarray, config: AcousticConfig
) -> np.ndarray:
    """Add white noise to the model: r[0] <- r[0] (1 + wnc) + noise_floor^2 sum(window^2).

    ``(T, p + 1) -> (T, p + 1)``.  The relative term (white-noise correction) bounds the
    condition number of the normal equations; the absolute term is the power of white noise of
    RMS ``noise_floor`` seen through the window, so an all-zero frame becomes that noise:
    A(z) = 1 and K = noise_floor * sqrt(sum(window^2)), the gain floor.
    """
    r = np.array(r, dtype=np.float64)
    floor = config.noise_floor**2 * float(np.sum(window**2))
    r[:, 0] = r[:, 0] * (1.0 + config.white_noise_correction) + floor
    return r


# error_model="numpy": a singular frame yields inf/NaN (caught by the caller), not an exception
@numba.njit(cache=True, nogil=True, error_model="numpy")
def _levinson_kernel(r: np.ndarray) -> tuple[np.ndarray, np.ndarray]:  # pragma: no cover
    n_frames, p1 = r.shape
    order = p1 - 1
    a = np.zeros((n_frames, p1))
    err = np.zeros(n_frames)
    prev = np.zeros(p1)
    for t in range(n_frames):
        a[t, 0] = 1.0
        e = r[t, 0]
        for i in range(1, order + 1):
            # reflection coefficient k_i = -(r[i] + sum_j a_j r[i - j]) / e_{i-1}
            acc = r[t, i]
            for j in range(1, i):
                acc += a[t, j] * r[t, i - j]
            k = -acc / e
            for j in range(i):
                prev[j] = a[t, j]
            for j in range(1, i):
                a[t, j] = prev[j] + k * prev[i - j]
            a[t, i] = k
            e *= 1.0 - k * k
        err[t] = e
    return a, err


def levinson_durbin(r: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Solve the autocorrelation normal equations for every frame.

    ``(T, p + 1) -> (T, p + 1), (T,)``.  Returns ``a`` with ``a[:, 0] = 1`` such that
    A(z) = sum_j a_j z^-j minimises the prediction error, and that error
    e = r[0] + sum_j a_j r[j] (the squared gain K^2).  Same sign convention as SPTK and librosa.

    Parameters
    ----------
    r : ndarray of shape (T, p + 1) or (p + 1,)
        Autocorrelation of a positive definite Toeplitz system (regularise it first).
    """
    r = np.asarray(r, dtype=np.float64)
    one = r.ndim == 1
    a, err = _levinson_kernel(np.ascontiguousarray(np.atleast_2d(r)))
    return (a[0], err[0]) if one else (a, err)


# --------------------------------------------------------------------------------------------
# LPC <-> LSP


def _sum_difference_halves(a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Symmetric cores of P(z) = A(z) + z^-(p+1) A(1/z) and Q(z) = A(z) - z^-(p+1) A(1/z).

    ``(T, p + 1) -> (T, hp + 1), (T, hq + 1)``: P and Q with their trivial roots at z = -1 and
    z = +1 divided out, as Chebyshev coefficients d_j of sum_j d_j cos(j w).
    """
    n_frames, p1 = a.shape
    order = p1 - 1
    ext = np.concatenate([a, np.zeros((n_frames, 1))], axis=1)
    rev = ext[:, ::-1]
    p_full, q_full = ext + rev, ext - rev
    if order % 2 == 0:
        # P / (1 + z^-1) and Q / (1 - z^-1): both symmetric of degree p
        p_core = _deconvolve(p_full, lag=1, sign=-1.0)[:, : order + 1]
        q_core = _deconvolve(q_full, lag=1, sign=+1.0)[:, : order + 1]
    else:
        # P is already symmetric of even degree p + 1; Q / (1 - z^-2) has degree p - 1
        p_core = p_full
        q_core = _deconvolve(q_full, lag=2, sign=+1.0)[:, :order]
    return _chebyshev(p_core), _chebyshev(q_core)


def _deconvolve(poly: np.ndarray, lag: int, sign: float) -> np.ndarray:
    # division by (1 - sign * z^-lag): out[k] = poly[k] + sign * out[k - lag]
    out = np.array(poly)
    for k in range(lag, out.shape[1]):
        out[:, k] += sign * out[:, k - lag]
    return out


def _chebyshev(sym: np.ndarray) -> np.ndarray:
    # a symmetric polynomial of degree 2h on the unit circle: e^{jwh} S = s_h + 2 sum s_{h-j} cos jw
    h = (sym.shape[1] - 1) // 2
    d = 2.0 * sym[:, h::-1]
    d[:, 0] *= 0.5
    return np.ascontiguousarray(d)


@numba.njit(cache=True, nogil=True, inline="always")
def _cheb_eval_x(d: np.ndarray, x: float) -> float:  # pragma: no cover
    # Clenshaw summation of sum_j d_j T_j(x), x = cos w
    b1 = 0.0
    b2 = 0.0
    for j in range(d.shape[0] - 1, 0, -1):
        b0 = 2.0 * x * b1 - b2 + d[j]
        b2 = b1
        b1 = b0
    return x * b1 - b2 + d[0]


@numba.njit(cache=True, nogil=True)
def _refine_root(d: np.ndarray, lo: float, hi: float, f_lo: float,
                 f_hi: float) -> float:  # pragma: no cover
    # Illinois false position on a bracket in x = cos w (no cosine per step; |dw| = |dx| / sin w
    # stays below 1e-13 rad for w > 0.01); superlinear, never leaves the bracket
    if f_lo == 0.0:
        return lo
    if f_hi == 0.0:
        return hi
    side = 0
    c = lo
    for _ in range(100):
        c_new = (lo * f_hi - hi * f_lo) / (f_hi - f_lo)
        # converged: the step or the bracket is down to a few ulps of x (an absolute 1e-16
        # is below one ulp near |x| = 1, where the iteration would then run its 100 steps)
        if abs(c_new - c) <= 1e-16 or abs(hi - lo) <= 4.0 * np.finfo(np.float64).eps * abs(c_new):
            return c_new
        c = c_new
        f_c = _cheb_eval_x(d, c)
        if f_c == 0.0:
            return c
        if (f_c > 0.0) == (f_hi > 0.0):
            hi, f_hi = c, f_c
            if side == -1:
                f_lo *= 0.5
            side = -1
        else:
            lo, f_lo = c, f_c
            if side == 1:
                f_hi *= 0.5
            side = 1
    return c


@numba.njit(cache=True, nogil=True)
def _lsf_search(dp: np.ndarray, dq: np.ndarray, cos_grid: np.ndarray,
                out: np.ndarray) -> int:  # pragma: no cover
    # Roots of P' and Q' in (0, pi) alternate, starting with P' (Q has the root at w = 0).
    # Scan a uniform grid in w, only the polynomial whose root comes next, and restart the scan
    # at each root found, so two roots of different polynomials in one cell are both found.
    order = out.shape[0]
    n_grid = cos_grid.shape[0] - 1
    lo = 1.0  # x = cos w, scanned from w = 0 (x = 1) down to w = pi (x = -1)
    f_lo = _cheb_eval_x(dp, lo)
    found = 0
    g = 1
    while found < order and g <= n_grid:
        # even-numbered roots (0-based) belong to P', odd ones to Q'
        cur = dp if found % 2 == 0 else dq
        hi = cos_grid[g]
        f_hi = _cheb_eval_x(cur, hi)
        if (f_lo > 0.0) != (f_hi > 0.0) or f_hi == 0.0:
            x = _refine_root(cur, lo, hi, f_lo, f_hi)
            out[found] = np.arccos(min(1.0, max(-1.0, x)))
            lo = x
            found += 1
            f_lo = _cheb_eval_x(dp if found % 2 == 0 else dq, lo)
        else:
            lo, f_lo = hi, f_hi
            g += 1
    return found


@numba.njit(cache=True, nogil=True)
def _lsf_kernel(dp: np.ndarray, dq: np.ndarray, order: int,
                n_grid: int) -> np.ndarray:  # pragma: no cover
    n_frames = dp.shape[0]
    out = np.full((n_frames, order), np.nan)
    row = np.zeros(order)
    # the grid's cosines are shared by all frames; finer grids only where roots crowd
    coarse = np.cos(np.arange(n_grid + 1) * (np.pi / n_grid))
    for t in range(n_frames):
        found = _lsf_search(dp[t], dq[t], coarse, row)
        fine = n_grid
        while found < order and fine < 512 * n_grid:
            fine *= 8
            found = _lsf_search(dp[t], dq[t], np.cos(np.arange(fine + 1) * (np.pi / fine)), row)
        if found == order:
            out[t] = row
    return out


def lpc2lsp(lpc: np.ndarray, *, n_grid: int = 256) -> np.ndarray:
    """Line spectral frequencies of an LPC model, in SPTK's layout.

    ``(T, p + 1) -> (T, p + 1)``: ``[K, a_1, ..., a_p] -> [K, w_1, ..., w_p]`` with
    0 < w_1 < ... < w_p < pi in radians, the angles of the unit-circle roots of
    P(z) = A(z) + z^-(p+1) A(1/z) (odd i) and Q(z) = A(z) - z^-(p+1) A(1/z) (even i).
    This is what ``pysptk.lpc2lsp(lpc)`` returns with its defaults (otype=0, linear gain), to
    machine precision rather than SPTK's 4 bisection steps.

    Parameters
    ----------
    lpc : ndarray of shape (T, p + 1) or (p + 1,)
        Gain first, then the coefficients of A(z) = 1 + sum a_j z^-j, which must be minimum
        phase (true of any autocorrelation-method LPC).
    n_grid : int
        Cells of the root-search grid on (0, pi); refined automatically where roots crowd.

    Raises
    ------
    ParameterError
        A frame whose A(z) is not minimum phase (its LSFs do not interlace on the unit circle).
    """
    lpc = np.asarray(lpc, dtype=np.float64)
    one = lpc.ndim == 1
    lpc = np.atleast_2d(lpc)
    lsf = _lsf_rows(lpc, n_grid)
    bad = np.flatnonzero(np.isnan(lsf).any(axis=1))
    if bad.size:
        raise ParameterError(
            f"lpc of frame {int(bad[0])} (and {bad.size - 1} more) is not minimum phase; "
            "its line spectral frequencies do not interlace"
        )
    out = np.concatenate([lpc[:, :1], lsf], axis=1)
    return out[0] if one else out


def _lsf_rows(lpc: np.ndarray, n_grid: int = 256) -> np.ndarray:
    """``(T, p + 1) -> (T, p)`` LSFs, a row of NaN where the search failed."""
    order = lpc.shape[1] - 1
    a = np.concatenate([np.ones((lpc.shape[0], 1)), lpc[:, 1:]], axis=1)
    if not np.all(np.isfinite(a)):
        a = np.nan_to_num(a, nan=1e300, posinf=1e300, neginf=-1e300)  # such rows fail below
    dp, dq = _sum_difference_halves(a)
    return _lsf_kernel(dp, dq, order, int(n_grid))


def lsp2lpc(lsp: np.ndarray) -> np.ndarray:
    """Inverse of :func:`lpc2lsp`: ``(T, p + 1) -> (T, p + 1)``, ``[K, w] -> [K, a]``.

    P'(z) and Q'(z) are rebuilt as products of (1 - 2 cos w_i z^-1 + z^-2), the trivial roots
    multiplied back in, and A(z) = (P(z) + Q(z)) / 2.
    """
    lsp = np.asarray(lsp, dtype=np.float64)
    one = lsp.ndim == 1
    lsp = np.atleast_2d(lsp)
    n_frames, p1 = lsp.shape
    order = p1 - 1
    w = lsp[:, 1:]
    p_poly = _poly_from_lsf(w[:, 0::2])
    q_poly = _poly_from_lsf(w[:, 1::2])
    if order % 2 == 0:
        p_poly = _convolve_rows(p_poly, np.array([1.0, 1.0]))
        q_poly = _convolve_rows(q_poly, np.array([1.0, -1.0]))
    else:
        q_poly = _convolve_rows(q_poly, np.array([1.0, 0.0, -1.0]))
    a = 0.5 * (p_poly + q_poly)[:, : order + 1]
    out = np.concatenate([lsp[:, :1], a[:, 1:]], axis=1)
    return out[0] if one else out


def _poly_from_lsf(w: np.ndarray) -> np.ndarray:
    poly = np.ones((w.shape[0], 1))
    for i in range(w.shape[1]):
        quad = np.stack([np.ones(w.shape[0]), -2.0 * np.cos(w[:, i]), np.ones(w.shape[0])], 1)
        poly = _convolve_rows(poly, quad)
    return poly


def _convolve_rows(x: np.ndarray, h: np.ndarray) -> np.ndarray:
    h = np.broadcast_to(h, (x.shape[0], h.shape[-1]))
    out = np.zeros((x.shape[0], x.shape[1] + h.shape[1] - 1))
    for j in range(h.shape[1]):
        out[:, j : j + x.shape[1]] += h[:, j : j + 1] * x
    return out


# --------------------------------------------------------------------------------------------
# LPC -> cepstrum, deltas


def lpc2lpcc(lpc: np.ndarray, n_ceps: int) -> np.ndarray:
    """LPC cepstrum c_1 .. c_n of H(z) = K / A(z).

    ``(T, p + 1) -> (T, n_ceps)``, by the recursion (a_n = 0 for n > p)
    c_n = -a_n - (1/n) sum_{k=1}^{n-1} k c_k a_{n-k}, the same as SPTK's ``lpc2c`` without c_0
    (c_0 = log K carries the gain, which ``lsp`` already holds).
    """
    lpc = np.asarray(lpc, dtype=np.float64)
    one = lpc.ndim == 1
    lpc = np.atleast_2d(lpc)
    order = lpc.shape[1] - 1
    a = np.zeros((lpc.shape[0], max(order, n_ceps) + 1))
    a[:, 1 : order + 1] = lpc[:, 1:]
    c = _lpcc_kernel(a, int(n_ceps))
    return c[0, 1:] if one else c[:, 1:]


@numba.njit(cache=True, nogil=True)
def _lpcc_kernel(a: np.ndarray, n_ceps: int) -> np.ndarray:  # pragma: no cover
    # c_n = -a_n - (1/n) sum_{k=1}^{n-1} k c_k a_{n-k}, every frame in one pass
    c = np.zeros((a.shape[0], n_ceps + 1))
    for t in range(a.shape[0]):
        for n in range(1, n_ceps + 1):
            acc = 0.0
            for k in range(1, n):
                acc += c[t, k] * k * a[t, n - k]
            c[t, n] = -a[t, n] - acc / n
    return c


def delta(x: np.ndarray, width: int = 2) -> np.ndarray:
    """Regression deltas d_t = sum_{i=1}^{w} i (x_{t+i} - x_{t-i}) / (2 sum_i i^2) (HTK).

    ``(T, D) -> (T, D)``; the first and last frames are repeated at the edges.
    """
    x = np.asarray(x, dtype=np.float64)
    padded = np.pad(x, ((width, width), (0, 0)), mode="edge")
    n = len(x)
    out = np.zeros_like(x)
    for i in range(1, width + 1):
        out += i * (padded[width + i : width + i + n] - padded[width - i : width - i + n])
    return out / (2.0 * sum(i * i for i in range(1, width + 1)))


# --------------------------------------------------------------------------------------------
# The feature extractors


def _check_signal(y: np.ndarray, sr: float) -> np.ndarray:
    y = np.asarray(y)
    if y.ndim != 1:
        raise ParameterError(f"y must be a mono signal of shape (N,); got shape {y.shape}")
    if not np.issubdtype(y.dtype, np.floating) and not np.issubdtype(y.dtype, np.integer):
        raise ParameterError(f"y must be a real numeric array; got dtype {y.dtype}")
    if not (np.isfinite(sr) and sr > 0):
        raise ParameterError(f"sr must be a positive sampling rate; got {sr!r}")
    y = y.astype(np.float64)
    if not np.all(np.isfinite(y)):
        raise ParameterError("y contains NaN or infinite samples")
    return y


def _prepare(
    y: np.ndarray, sr: float, n_frames: int | None, config: AcousticConfig
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Resample, pre-emphasise and frame: (raw frames, emphasised frames, window, centres)."""
    y, raw, window, centres = _prepare_signal(y, sr, n_frames, config)
    emphasised = _emphasised_frames(y, centres, len(window), float(config.preemphasis), window)
    return raw, emphasised, window, centres


def _prepare_signal(
    y: np.ndarray, sr: float, n_frames: int | None, config: AcousticConfig
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Resample and place the frames: (signal, raw frames, window, centres)."""
    y = _check_signal(y, sr)
    if config.analysis_sr is not None and config.analysis_sr != sr:
        import soxr

        y = soxr.resample(y, sr, config.analysis_sr, quality="HQ")
        sr = config.analysis_sr
    if n_frames is None:
        n_frames = default_n_frames(len(y), sr, config.frame_rate)
    require(is_int(n_frames) and n_frames >= 1, "n_frames", "an int >= 1", n_frames)
    centres = frame_centres(n_frames, sr, config.frame_rate)
    length = window_length(sr, config.window_s)
    window = _analysis_window(config.window, length)
    raw = frame_signal(y, centres, length) if config.log_energy else np.zeros((0, length))
    return y, raw, window, centres


@numba.njit(cache=True, nogil=True)
def _emphasised_frames(y: np.ndarray, centres: np.ndarray, length: int, alpha: float,
                       window: np.ndarray) -> np.ndarray:  # pragma: no cover
    # frame_signal(_preemphasise(y, alpha), centres, length) * window in one pass over the
    # output, without the padded copies of the signal (the same operations, the same bits)
    n = y.shape[0]
    half = length // 2
    out = np.zeros((centres.shape[0], length))
    for t in range(centres.shape[0]):
        start = centres[t] - half
        for i in range(max(0, -start), min(length, n - start)):
            k = start + i
            v = y[k] - alpha * y[k - 1] if k > 0 else y[0]
            out[t, i] = v * window[i]
    return out


def _assemble(
    lpcc: np.ndarray, lsp: np.ndarray, raw: np.ndarray, window: np.ndarray,
    config: AcousticConfig,
) -> dict[str, np.ndarray]:
    out = {"lpcc": lpcc, "lsp": lsp}
    if config.deltas:
        out["lpcc_delta"] = delta(lpcc)
    if config.log_energy:
        power = np.sum((raw * window) ** 2, axis=1) / np.sum(window**2)
        out["log_energy"] = np.log(power + config.noise_floor**2)[:, None]
    return out


def acoustic_features(
    y: np.ndarray,
    sr: float,
    n_frames: int | None = None,
    config: AcousticConfig = AcousticConfig(),  # noqa: B008 (frozen, so a shared default is safe)
) -> dict[str, np.ndarray]:
    """LPC cepstra and line spectral pairs at the marker frame times.

    ``(N,) -> {"lpcc": (T, n_lpcc), "lsp": (T, lpc_order + 1)}``, float64, finite for any
    finite input (silence and zeros included).

    Parameters
    ----------
    y : ndarray of shape (N,)
        Mono signal, float (full scale 1) or integer; float32 is upcast.
    sr : float
        Its sampling rate in Hz.
    n_frames : int, optional
        T, e.g. the marker frame count; frames past the signal see zeros.  Default
        :func:`default_n_frames`: floor(N / sr * frame_rate) + 1.
    config : AcousticConfig

    Returns
    -------
    dict of str to ndarray
        ``"lpcc"`` (T, n_lpcc): c_1..c_n; ``"lsp"`` (T, p + 1): [K, w_1..w_p], w in radians;
        with ``config.deltas`` also ``"lpcc_delta"`` (T, n_lpcc); with ``config.log_energy``
        also ``"log_energy"`` (T, 1), the natural log of the windowed mean square.

    Raises
    ------
    ParameterError
        y not 1-D, not finite, or a bad sr / n_frames.

    Examples
    --------
    >>> import numpy as np
    >>> feats = acoustic_features(np.zeros(44100), 44100)
    >>> feats["lsp"].shape, feats["lpcc"].shape
    ((121, 17), (121, 15))
    """
    y, raw, window, centres = _prepare_signal(y, sr, n_frames, config)
    # = autocorrelation(_prepare(...)[1]), the same bits (test_framed_autocorrelation_...)
    r = _framed_autocorrelation_kernel(_preemphasise(y, float(config.preemphasis)),
                                       np.asarray(centres, dtype=np.int64), window,
                                       int(config.lpc_order))
    r = regularise_autocorrelation(r, window, config)
    lpc, lsp = _lpc_and_lsp(r)
    return _assemble(lpc2lpcc(lpc, config.n_lpcc), lsp, raw, window, config)


#: extra white-noise corrections tried, in turn, on a frame whose LSF search failed
_FALLBACK_CORRECTIONS = (1e-6, 1e-3)


def _lpc_and_lsp(r: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(T, p + 1)`` regularised autocorrelation -> LPC [K, a] and LSP [K, w], both (T, p + 1).

    With the default regularisation every frame seen so far is well conditioned; should a frame
    still be too close to singular for the root search (LSFs closer than rounding), it is solved
    again with a stronger white-noise correction rather than failing the whole utterance.
    """
    a, err = levinson_durbin(r)
    lpc = np.concatenate([np.sqrt(np.abs(err))[:, None], a[:, 1:]], axis=1)
    lsf = _lsf_rows(lpc)
    for boost in _FALLBACK_CORRECTIONS:
        bad = np.isnan(lsf).any(axis=1) | ~np.isfinite(lpc).all(axis=1)
        if not bad.any():
            break
        rb = r[bad].copy()
        rb[:, 0] *= 1.0 + boost
        ab, eb = levinson_durbin(rb)
        lpc[bad] = np.concatenate([np.sqrt(np.abs(eb))[:, None], ab[:, 1:]], axis=1)
        lsf[bad] = _lsf_rows(lpc[bad])
    if np.isnan(lsf).any():  # pragma: no cover (a positive definite r cannot get here)
        raise ParameterError("autocorrelation is not positive definite even after correction")
    return lpc, np.concatenate([lpc[:, :1], lsf], axis=1)


def acoustic_features_reference(
    y: np.ndarray,
    sr: float,
    n_frames: int | None = None,
    config: AcousticConfig = AcousticConfig(),  # noqa: B008
) -> dict[str, np.ndarray]:
    """The same features computed frame by frame with numpy and pysptk (slow; for checking).

    Per frame: ``numpy.correlate`` for the autocorrelation, the same regularisation,
    ``pysptk.levdur`` (scipy's Toeplitz solver), ``pysptk.lpc2lsp`` with its default options
    and ``pysptk.lpc2c``.  SPTK's LSP search takes only 4 bisection steps on a 128-cell grid in
    cos(w), so its LSFs agree with :func:`acoustic_features` to about 1e-4 rad, and at high
    sampling rates it can miss crowded low-frequency roots (the frame then raises
    RuntimeError).  Signature and output as :func:`acoustic_features`.

    pysptk is not a dependency of the library (only of this check): ``pip install
    'talkface[bench]'``; without it this raises :class:`~talkface.errors.TalkfaceError`.
    """
    try:
        import pysptk
    except ImportError:
        raise TalkfaceError("acoustic_features_reference needs pysptk: pip install "
                            "'talkface[bench]'") from None

    raw, frames, window, _ = _prepare(y, sr, n_frames, config)
    order = config.lpc_order
    floor = config.noise_floor**2 * float(np.sum(window**2))
    lsp = np.zeros((len(frames), order + 1))
    lpcc = np.zeros((len(frames), config.n_lpcc))
    for t, x in enumerate(frames):
        r = np.correlate(x, x, mode="full")[len(x) - 1 : len(x) + order].copy()
        r[0] = r[0] * (1.0 + config.white_noise_correction) + floor
        lpc = pysptk.levdur(r, use_scipy=True)
        lsp[t] = pysptk.lpc2lsp(lpc)
        lpcc[t] = pysptk.lpc2c(lpc, config.n_lpcc)[1:]
    return _assemble(lpcc, lsp, raw, window, config)
