"""From decoded states to visual trajectories (paper Sec. 2.3) and two sturdier generators.

Three trajectory generators for the residual optical features V_rpc (T, K):

``midpoint_spline``  the paper's: one knot per visual-state segment of the decoded path, at the
                     segment's middle, valued at that state's visual Gaussian mean, and a
                     piecewise cubic through the knots (see "Spline choice" below).
``posterior_mean``   E[mu_v(q_t) | audio]: the visual means averaged over the joint-state
                     posteriors of forward-backward with audio-only emissions (HMM inversion);
                     it averages over the visual position the audio does not pin down.
``mlpg``             maximum-likelihood parameter generation (Tokuda et al., ICASSP 2000): the
                     static trajectory c maximising N(W c; mu, Sigma) where W stacks the static,
                     delta and delta-delta windows; needs a model trained on [V_rpc, d, dd].
                     Solved per dimension as a banded symmetric positive-definite system.

Then Eq. 2 maps V_rpc back to displacements and marker positions (:func:`markers_from_vrpc`).

Eq. 2 adds the frame-wise LSP map ``[lsp, 1] W_lms``, which carries the LSPs' frame-to-frame
jitter into the face. ``synthesize(smooth_hz=...)`` (beyond the paper, off unless asked for)
runs the zero-phase Butterworth low-pass :func:`talkface.signal.lowpass` over the final
displacements; ``talkface animate`` applies it at ``DEFAULT_SMOOTH_HZ`` = 12 Hz, the upper end
of the band in which lip and jaw kinematics carry their energy (articulography studies
low-pass at 10-20 Hz). The cut-off is taken from there, not tuned on the built-in corpus; the
paper's tables are computed without it.

Spline choice. The paper says "cubic polynomial interpolation". We use a piecewise cubic
Hermite interpolant with Fritsch-Carlson slopes (``kind="pchip"``, scipy's PchipInterpolator;
C1, through every knot) between the first and the last knot, and hold the first and last knot
values flat outside them (extrapolating a cubic beyond its knots swings far off); one knot gives
a constant, two a straight line. Between two knots it stays inside the interval of their two
values, in every dimension: the curve never leaves what the two decoded states' means span.

``kind="natural"`` (a C2 natural cubic spline; the default until this was measured) does not:
the knots are as uneven as the decoded segments (a 38-frame silence state next to 1-3-frame
states), and C2 continuity carries the steep slope of a dense run of knots into the long
interval beside it, where the cubic bulges out. On the 8 held-out
sentences of the shipped C-HMM it left the interval of its two neighbouring knots by a median
of 10 units of V_rpc in every sentence (the states' standard deviation is about 0.8), and in
the leading silence of utt0313 it opened the lips to 22 mm where every state of the path
gives at most 12 mm and the recording 4 mm; the monotone cubic raised the mean r from 0.635 to
0.717 and lowered the RMSE from 1.34 to 1.16 mm (docs/synthesis.md).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from scipy.interpolate import CubicSpline, PchipInterpolator
from scipy.linalg import solveh_banded

from talkface.errors import ParameterError

#: The interpolant through the knots (see the module docstring): "pchip" or "natural".
DEFAULT_SPLINE = "pchip"
SPLINE_KINDS = ("pchip", "natural")
#: Cut-off (Hz) of the post-filter ``talkface animate`` applies (see the module docstring).
DEFAULT_SMOOTH_HZ = 12.0

# Delta windows as data (left/right extent and coefficients), as in HTS.
DELTA_WINDOWS: tuple[np.ndarray, ...] = (
    np.array([1.0]),
    np.array([-0.5, 0.0, 0.5]),
    np.array([1.0, -2.0, 1.0]),
)


def visual_segments(phone_index: np.ndarray, visual_state: np.ndarray) -> list[tuple[int, int]]:
    """(start, end_exclusive) runs of constant (phone position, visual state): ``(T,) -> list``."""
    key = np.asarray(phone_index, dtype=np.int64) * 1_000_003 + np.asarray(visual_state)
    if key.size == 0:
        return []
    cuts = np.flatnonzero(np.diff(key)) + 1
    starts = np.concatenate([[0], cuts])
    ends = np.concatenate([cuts, [key.size]])
    return [(int(a), int(b)) for a, b in zip(starts, ends, strict=True)]


def segment_knots(
    phone_index: np.ndarray, visual_state: np.ndarray, state_means: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Knot times (frames) and values: ``(T,), (T,), (T, K) -> (n,), (n, K)``.

    ``state_means[t]`` is the visual mean of the state occupied at frame t; a segment
    [a, b) gets one knot at its middle (a + b - 1) / 2 with that state's mean.
    """
    segs = visual_segments(phone_index, visual_state)
    times = np.array([(a + b - 1) / 2.0 for a, b in segs])
    values = np.array([state_means[a] for a, _ in segs])
    return times, values


def interpolate_knots(times: np.ndarray, values: np.ndarray, n_frames: int,
                      kind: str = DEFAULT_SPLINE) -> np.ndarray:
    """Cubic interpolation through knots, flat outside them: ``(n,), (n, K) -> (T, K)``.

    ``kind="pchip"``: for t between knots i and i + 1, every column lies between
    ``values[i]`` and ``values[i + 1]`` (Fritsch & Carlson 1980); ``"natural"``: C2, and free
    to leave that interval (module docstring).
    """
    values = np.asarray(values, dtype=np.float64)
    if len(times) == 0:
        raise ParameterError("at least one knot is needed")
    t = np.arange(n_frames, dtype=np.float64)
    if len(times) == 1:
        return np.repeat(values[:1], n_frames, axis=0)
    if kind == "natural":
        f = CubicSpline(times, values, axis=0, bc_type="natural")
    elif kind == "pchip":
        f = PchipInterpolator(times, values, axis=0)
    else:
        raise ParameterError(f"kind must be one of {', '.join(SPLINE_KINDS)}; got {kind!r}")
    inside = np.clip(t, times[0], times[-1])  # flat beyond the first and last knots
    return f(inside)


def midpoint_spline(result, means_v_of_state: np.ndarray, kind: str = DEFAULT_SPLINE
                    ) -> np.ndarray:
    """The paper's inversion from a decoded path.

    Parameters
    ----------
    result : DecodeResult
        With ``phone_index`` and ``visual_state`` of shape (T,).
    means_v_of_state : ndarray of shape (T, K)
        The visual mean of the state occupied at each frame (static part only).
    """
    times, values = segment_knots(result.phone_index, result.visual_state, means_v_of_state)
    return interpolate_knots(times, values, len(result.phone_index), kind=kind)


def _window_matrix_bands(T: int, windows: Sequence[np.ndarray]) -> list[np.ndarray]:
    """Dense (T, T) window matrices W_d (row t applies window d centred at t; edges repeated)."""
    mats = []
    for w in windows:
        half = len(w) // 2
        m = np.zeros((T, T))
        idx = np.arange(T)
        for k, coef in enumerate(w):
            np.add.at(m, (idx, np.clip(idx + k - half, 0, T - 1)), coef)
        mats.append(m)
    return mats


def apply_windows(c: np.ndarray, windows: Sequence[np.ndarray] = DELTA_WINDOWS) -> np.ndarray:
    """Static trajectory -> [static, delta, delta-delta]: ``(T, K) -> (T, len(windows) K)``.

    The first and last frames are repeated beyond the ends (the convention :func:`mlpg`
    inverts); zero padding instead would pull the ends of every trajectory towards zero.
    """
    c = np.asarray(c, dtype=np.float64)
    outs = []
    for w in windows:
        half = len(w) // 2
        pad = np.pad(c, ((half, half), (0, 0)), mode="edge")
        outs.append(sum(coef * pad[k:k + len(c)] for k, coef in enumerate(w)))
    return np.concatenate(outs, axis=1)


def mlpg(means: np.ndarray, precisions: np.ndarray,
         windows: Sequence[np.ndarray] = DELTA_WINDOWS) -> np.ndarray:
    """Maximum-likelihood parameter generation.

    ``(T, n_win K), (T, n_win K) -> (T, K)``: the static trajectory c maximising
    sum_t sum_d N(W_d c [t]; mu_d[t], 1 / precision_d[t]) per dimension, i.e. the solution of
    (W^T P W) c = W^T P mu, a banded symmetric positive-definite system (bandwidth = the widest
    window's half-width times 2). Beyond the ends the windows see the first and last frame
    repeated (see :func:`apply_windows`).

    Parameters
    ----------
    means, precisions : ndarray of shape (T, n_windows * K)
        Per-frame means and inverse variances of [static, delta, ...], window-major blocks.
    """
    means = np.asarray(means, dtype=np.float64)
    prec = np.asarray(precisions, dtype=np.float64)
    n_win = len(windows)
    T, D = means.shape
    if D % n_win or prec.shape != means.shape:
        raise ParameterError(f"means and precisions must be (T, {n_win} * K); got {means.shape}"
                             f" and {prec.shape}")
    if np.any(prec < 0) or not np.all(np.isfinite(prec)):
        raise ParameterError("precisions must be finite and non-negative")
    K = D // n_win
    half = max(len(w) // 2 for w in windows)
    bw = 2 * half  # bandwidth of W^T P W
    out = np.empty((T, K))
    t = np.arange(T)
    for k in range(K):
        ab = np.zeros((bw + 1, T))  # upper banded form for solveh_banded
        rhs = np.zeros(T)
        for d, w in enumerate(windows):
            p = prec[:, d * K + k]
            m = means[:, d * K + k]
            h = len(w) // 2
            # row t of W_d has coefficient w[a] at column clip(t + a - h) (edges repeated)
            for a, wa in enumerate(w):
                ja = np.clip(t + a - h, 0, T - 1)
                np.add.at(rhs, ja, wa * p * m)
                for b in range(a, len(w)):
                    jb = np.clip(t + b - h, 0, T - 1)
                    val = w[b] * wa * p
                    if b > a:  # the mirror term (b, a) lands on the diagonal where clipped
                        val = np.where(ja == jb, 2.0 * val, val)
                    np.add.at(ab, (bw - (jb - ja), jb), val)
        out[:, k] = solveh_banded(ab, rhs)
    return out


def mlpg_dense(means: np.ndarray, precisions: np.ndarray,
               windows: Sequence[np.ndarray] = DELTA_WINDOWS) -> np.ndarray:
    """The same solution by a dense weighted least-squares solve (a reference for tests)."""
    T, D = means.shape
    n_win = len(windows)
    K = D // n_win
    mats = _window_matrix_bands(T, windows)
    W = np.vstack(mats)
    out = np.empty((T, K))
    for k in range(K):
        p = np.concatenate([precisions[:, d * K + k] for d in range(n_win)])
        m = np.concatenate([means[:, d * K + k] for d in range(n_win)])
        A = W.T @ (p[:, None] * W)
        out[:, k] = np.linalg.solve(A, W.T @ (p * m))
    return out


def posterior_stats(gamma: np.ndarray, state_means: np.ndarray,
                    state_vars: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Posterior-weighted means and precisions for MLPG: ``(T, S), (S, D), (S, D) -> (T, D)x2``.

    The EM form of MLPG: precision_t = sum_s gamma_ts / var_s and
    precision_t * mean_t = sum_s gamma_ts mu_s / var_s.
    """
    prec_s = 1.0 / state_vars
    prec = gamma @ prec_s
    mean = (gamma @ (prec_s * state_means)) / prec
    return mean, prec


def markers_from_vrpc(transform, lsp: np.ndarray, vrpc: np.ndarray,
                      neutral: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Eq. 2 plus the neutral face.

    ``(T, 17), (T, K), (M, 3) -> V_disp (T, 3M), markers (T, M, 3)``.
    """
    vdisp = transform.inverse(lsp, vrpc)
    M = neutral.shape[0]
    if vdisp.shape[1] != 3 * M:
        raise ParameterError(f"the transform gives {vdisp.shape[1]} columns, the neutral face "
                             f"has {M} markers")
    return vdisp, neutral[None] + vdisp.reshape(len(vdisp), M, 3)
