"""Frequency warping of the line spectral pairs: vocal-tract length normalisation (VTLN).

A longer or shorter vocal tract than the training talker's scales every formant by about the
same factor, and the line spectral frequencies (LSFs) sit on the formants, so a voice is
brought towards the model by warping the frequency axis of its LSP vectors. The warp is the
piecewise-linear one of HTK's VTLN (Lee & Rose 1998): for a warp factor ``alpha``,

    phi_alpha(w) = alpha w                                           for w <= w_b
    phi_alpha(w) = w + (alpha - 1) w_b (pi - w) / (pi - w_b)          for w >  w_b

with the break ``w_b = b pi min(1, 1 / alpha)`` (``b`` = :data:`BREAK_FRACTION`), so that
``alpha w_b < pi``. Both pieces have positive slope (``alpha`` and
``(pi - alpha w_b) / (pi - w_b)``), the endpoints 0 and pi are fixed and the pieces meet at
w_b: phi is a monotone bijection of [0, pi], the warped LSFs stay strictly increasing inside
(0, pi) and so remain a valid (minimum-phase) LSP vector. ``alpha > 1`` moves the low
frequencies up (it normalises a voice whose formants are lower than the model's, a longer
vocal tract), ``alpha < 1`` down; the inverse is the same kind of map in closed form
(:func:`unwarp_frequencies`). ``alpha = 1`` is the identity bit for bit: the second piece is
written as ``w + (alpha - 1) ...`` so that its correction is exactly zero.

The audio chain's LPCC are re-derived from the warped LSPs through the conversions of
:mod:`talkface.features.acoustic` (LSP -> LPC -> LPCC, :func:`lsp2lpc` and :func:`lpc2lpcc`),
and the same warped LSPs feed the LSP map (W_lms) and the baseline; the gain K is unchanged.

The warp factor is chosen by maximum likelihood against the model (:func:`choose_warp`): for
each ``alpha`` of a grid the utterance's features are warped, normalised as the model's front
end does, and scored by ``log p(O_alpha | model)``; the score includes the Jacobian of the warp
on the modelled features (:func:`warp_log_jacobian`), so that no warp can win by squeezing the
features together.

Public API
----------
warp_frequencies, unwarp_frequencies, warp_lsp, lpcc_from_lsp, warped_features,
warp_log_jacobian, choose_warp, WarpChoice, WARP_GRID, BREAK_FRACTION, WARP_CHOICES
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from talkface.errors import ParameterError
from talkface.features.acoustic import lpc2lpcc, lsp2lpc

#: The break of the piecewise-linear warp as a fraction of pi (HTK's upper cut-off: 0.85).
BREAK_FRACTION = 0.85
#: Warp factors searched at test time: 13 points log-spaced over 0.80-1.25 (steps of 3.8 %,
#: about the spread of vocal-tract lengths between adult talkers' neighbours), 1.0 included.
WARP_GRID: tuple[float, ...] = tuple(float(np.round(np.exp(v), 4)) for v in
                                     np.linspace(np.log(0.8), np.log(1.25), 13))
#: ``--warp``: none, or the factor chosen by maximum likelihood.
WARP_CHOICES = ("none", "ml")
#: Warp factors outside this range are refused (the bound of the grid's meaning).
ALPHA_RANGE = (0.5, 2.0)


def _check_alpha(alpha: float) -> float:
    alpha = float(alpha)
    if not (np.isfinite(alpha) and ALPHA_RANGE[0] <= alpha <= ALPHA_RANGE[1]):
        raise ParameterError(f"warp factor: expected in [{ALPHA_RANGE[0]}, {ALPHA_RANGE[1]}], "
                             f"got {alpha}")
    return alpha


def _break(alpha: float, fraction: float) -> float:
    return fraction * np.pi * min(1.0, 1.0 / alpha)


def warp_frequencies(w: np.ndarray, alpha: float, *,
                     fraction: float = BREAK_FRACTION) -> np.ndarray:
    """``phi_alpha(w)`` of any array of frequencies in [0, pi] (radians), same shape."""
    alpha = _check_alpha(alpha)
    w = np.asarray(w, dtype=np.float64)
    wb = _break(alpha, fraction)
    high = w + (alpha - 1.0) * wb * (np.pi - w) / (np.pi - wb)
    return np.where(w <= wb, alpha * w, high)


def unwarp_frequencies(v: np.ndarray, alpha: float, *,
                       fraction: float = BREAK_FRACTION) -> np.ndarray:
    """The inverse ``phi_alpha^-1(v)`` in closed form, same shape.

    ``v <= alpha w_b``: ``v / alpha``; above: the second piece solved for w,
    ``w = v - (alpha - 1) w_b (pi - v) / (pi - alpha w_b)`` (written so that alpha = 1 is the
    identity bit for bit, as the forward map).
    """
    alpha = _check_alpha(alpha)
    v = np.asarray(v, dtype=np.float64)
    wb = _break(alpha, fraction)
    high = v - (alpha - 1.0) * wb * (np.pi - v) / (np.pi - alpha * wb)
    return np.where(v <= alpha * wb, v / alpha, high)


def warp_lsp(lsp: np.ndarray, alpha: float) -> np.ndarray:
    """Warp the LSFs of LSP vectors ``[K, w_1..w_p]``: ``(T, p + 1) -> (T, p + 1)``, K kept."""
    lsp = np.asarray(lsp, dtype=np.float64)
    if lsp.ndim != 2 or lsp.shape[1] < 2:
        raise ParameterError(f"lsp: expected shape (T, p + 1), got {lsp.shape}")
    out = lsp.copy()
    out[:, 1:] = warp_frequencies(lsp[:, 1:], alpha)
    return out


def lpcc_from_lsp(lsp: np.ndarray, n_ceps: int) -> np.ndarray:
    """The LPC cepstrum c_1..c_n of LSP vectors: ``(T, p + 1) -> (T, n_ceps)`` (LSP -> LPC ->
    LPCC through :func:`~talkface.features.acoustic.lsp2lpc` and
    :func:`~talkface.features.acoustic.lpc2lpcc`)."""
    return lpc2lpcc(lsp2lpc(np.atleast_2d(lsp)), n_ceps)


def warped_features(lpcc: np.ndarray, lsp: np.ndarray, alpha: float
                    ) -> tuple[np.ndarray, np.ndarray]:
    """``(T, n), (T, p + 1)`` -> the warped LSPs' LPCC ``(T, n)`` and the warped LSPs.

    ``alpha = 1`` returns the inputs unchanged (the analysis's own LPCC: the round trip through
    LSP -> LPC would change them by rounding, ~1e-13), so ``--warp ml`` choosing 1 gives
    exactly what no warp gives.
    """
    lpcc = np.asarray(lpcc, dtype=np.float64)
    lsp = np.asarray(lsp, dtype=np.float64)
    if lpcc.ndim != 2 or len(lpcc) != len(lsp):
        raise ParameterError(f"lpcc {lpcc.shape} and lsp {lsp.shape}: expected (T, n) and "
                             "(T, p + 1) with the same T")
    if _check_alpha(alpha) == 1.0:
        return lpcc, lsp
    warped = warp_lsp(lsp, alpha)
    return lpcc_from_lsp(warped, lpcc.shape[1]), warped


def warp_log_jacobian(z: np.ndarray) -> float:
    """``log |det dz_alpha / dc|`` summed over frames, up to a constant independent of alpha.

    ``z`` (T, D) are the modelled features of the warped utterance (after the front end's
    normalisation). With the warp acting on the cepstra as an invertible linear map
    ``c_alpha = A_alpha c + b`` (exact for the bilinear warp of the full cepstrum, first order
    for the piecewise-linear one) and the normalisation ``z = S^-1 (c_alpha - m)`` with the
    utterance's fixed mean m and scales S (CMVN; S = I without it), ``Cov z =
    S^-1 A Sigma_c A^T S^-1`` gives

        sum_t log |det dz_t / dc_t| = T (1/2 log det Cov z - 1/2 log det Sigma_c),

    and Sigma_c, the covariance of the unwarped cepstra, is the same for every alpha. So
    ``T/2 log det Cov z`` is the Jacobian term to add to ``log p(z | model)``, computed from
    the features alone. Under CMVN, Cov z is the correlation matrix (det <= 1): a warp is
    charged for making the cepstra redundant, not for their scale, which CMVN fixes.
    """
    z = np.asarray(z, dtype=np.float64)
    if z.ndim != 2:
        raise ParameterError(f"warp_log_jacobian: expected (T, D), got {z.shape}")
    if len(z) < 2:  # no covariance from one frame: the same (zero) term for every warp
        return 0.0
    cov = np.cov(z, rowvar=False).reshape(z.shape[1], z.shape[1])
    # a ridge at 1e-12 of the mean variance keeps constant dimensions (silence) finite
    cov += np.eye(len(cov)) * (1e-12 * max(float(np.trace(cov)) / len(cov), 1e-300))
    sign, logdet = np.linalg.slogdet(cov)
    return 0.5 * len(z) * float(logdet) if sign > 0 else -np.inf


@dataclass(frozen=True)
class WarpChoice:
    """What :func:`choose_warp` found.

    Attributes
    ----------
    alpha : float
        The warp factor of the largest score.
    grid : tuple of float
        The factors tried, (G,).
    log_likelihood : ndarray of shape (G,)
        ``log p(z_alpha | model)`` of each (nats).
    log_jacobian : ndarray of shape (G,)
        :func:`warp_log_jacobian` of each (nats; 0 when not included).
    """

    alpha: float
    grid: tuple[float, ...]
    log_likelihood: np.ndarray
    log_jacobian: np.ndarray

    @property
    def score(self) -> np.ndarray:
        """``log p(z_alpha | model) + log |J_alpha|`` (G,), the quantity maximised."""
        return self.log_likelihood + self.log_jacobian


def choose_warp(lpcc: np.ndarray, lsp: np.ndarray,
                log_likelihood: Callable[[np.ndarray], float], *,
                normalise: Callable[[np.ndarray], np.ndarray] | None = None,
                grid: Sequence[float] = WARP_GRID, jacobian: bool = True) -> WarpChoice:
    """The warp factor of maximum likelihood on a grid.

    Parameters
    ----------
    lpcc, lsp : ndarray of shape (T, n), (T, p + 1)
        The utterance's unwarped features.
    log_likelihood : callable
        ``z (T, n) -> log p(z | model)`` in nats (e.g. the forward log-likelihood of the
        audio chain against the utterance's sentence model); ``-inf`` allowed.
    normalise : callable, optional
        The model's normalisation of the LPCC, ``(T, n) -> (T, n)`` (the front end's CMVN).
    grid : sequence of float
        Factors tried; ties go to the one closest to 1 (then the first).
    jacobian : bool
        Add :func:`warp_log_jacobian` (default); False compares the likelihoods alone.

    Deterministic: no random step, the same input gives the same choice.
    """
    grid = tuple(_check_alpha(a) for a in grid)
    if not grid:
        raise ParameterError("warp grid: empty")
    normalise = normalise or (lambda c: np.asarray(c, dtype=np.float64))
    ll, lj = np.full(len(grid), -np.inf), np.zeros(len(grid))
    for i, alpha in enumerate(grid):
        z = normalise(warped_features(lpcc, lsp, alpha)[0])
        ll[i] = float(log_likelihood(z))
        if jacobian:
            lj[i] = warp_log_jacobian(z)
    score = ll + lj
    if not np.isfinite(score).any():
        return WarpChoice(1.0, grid, ll, lj)
    best = np.flatnonzero(score == score.max())
    pick = int(best[np.argmin(np.abs(np.log(np.asarray(grid)[best])), axis=0)])
    return WarpChoice(grid[pick], grid, ll, lj)
