"""Test-time speaker adaptation of the audio chain: unsupervised constrained MLLR (fMLLR).

One global affine transform of the audio features, ``x'_t = A x_t + b = W xi_t`` with
``W = [A b]`` (D, D+1) and ``xi_t = [x_t; 1]`` (D+1,), chosen to make the utterance most
likely under the model's audio-chain Gaussians (Gales 1998, "Maximum likelihood linear
transformations for HMM-based speech recognition"; HTK's CMLLR, Kaldi's fMLLR).  It is the
feature-space form of constrained MLLR: transforming every Gaussian's mean and covariance by
the same ``A`` is equivalent to transforming the features, with the Jacobian ``|det A|``.

Unsupervised, on the input itself: the first audio-only decode of the utterance (against the
phone sequence it is animated with) gives the posteriors ``gamma_t(j)`` of the audio chain's
Gaussians ``j``; ``W`` is estimated from them; the transformed features are decoded again; a
few passes (:func:`adapt_features`).

The auxiliary function (the EM bound on ``log p(x | W)`` up to a constant)::

    Q(W) = beta log|det A| + sum_t sum_j gamma_t(j) log N(W xi_t; mu_j, diag(sigma2_j))
         = beta log|det A| + sum_i (w_i . k_i - 1/2 w_i G_i w_i^T) + c0

with ``beta = sum_tj gamma_t(j)``, ``w_i`` the i-th row of ``W`` and, because the covariances
are diagonal, one quadratic per row::

    G_i = sum_j (1 / sigma2_ji) sum_t gamma_t(j) xi_t xi_t^T        (D+1, D+1)
    k_i = sum_j (mu_ji / sigma2_ji) sum_t gamma_t(j) xi_t            (D+1,)
    c0  = -1/2 sum_tj gamma_t(j) sum_i (log 2 pi sigma2_ji + mu_ji^2 / sigma2_ji)

Row-by-row maximisation (Gales 1998, Kaldi's ``ComputeFmllrMatrixDiagGmmFull``): with the
other rows fixed, ``log|det A| = log|p_i . w_i| + const`` where ``p_i = [c_i, 0]`` is the
i-th row of the cofactors of ``A`` (any positive multiple does: here the i-th column of
``A^-1``, i.e. the cofactors over ``det A``).  Setting the gradient of the row objective
``f(w) = beta log|p . w| + k . w - 1/2 w G w^T`` to zero gives ``w = (alpha p + k) G^-1`` with
``alpha = beta / (p . w)``; substituting ``p . w = alpha eps1 + eps2`` gives the quadratic::

    eps1 alpha^2 + eps2 alpha - beta = 0,   eps1 = p G^-1 p^T,  eps2 = p G^-1 k^T

Both roots are real (``eps1 > 0``, ``beta > 0``); each is the maximiser of ``f`` on one side of
the hyperplane ``p . w = 0`` (``f`` is concave on each side and ``-inf`` on it), and the one
with the larger ``f`` is the row's maximiser.  Each row update therefore cannot lower ``Q``.

Short utterances: a prior towards the identity and count thresholds (:class:`FmllrConfig`).

* The prior is ``tau`` frames of *model statistics*: what the statistics would be if the
  speech were the model's own Gaussians, ``E[xi xi^T] = [[diag(sigma2_j) + mu_j mu_j^T, mu_j],
  [mu_j^T, 1]]``, spread over the utterance's Gaussians in proportion to their first-pass
  occupancy.  For those statistics ``Q`` is maximised exactly by the identity (Gibbs: the
  transformed density ``|det A| N_j(A x + b)`` is a density, so ``E_{N_j}[log of it] <=
  E_{N_j}[log N_j]``), so they pull the estimate towards ``[I 0]`` with the weight of ``tau``
  frames and keep every ``G_i`` positive definite (silence, a constant feature, two frames).
* Below ``min_frames_full`` frames of occupancy the full transform (D (D+1) = 240 numbers for
  15 cepstra) is not estimated: a diagonal ``A`` with a bias (2 per row) down to
  ``min_frames_diag``, a bias only (1 per row) down to ``min_frames_bias``, the identity below
  that.  Each row of a full transform has D+1 = 16 free numbers estimated from the row's T
  scalar residuals; ten frames per number is where the estimate stops being dominated by its
  noise (Kaldi's gmm-est-fmllr likewise refuses to update below its ``--fmllr-min-count``).

Public API
----------
FmllrStats        the statistics beta, K (D, D+1), G (D, D+1, D+1), c0; from data or the prior
fmllr_stats       (T, D) features x (T, J) posteriors x (J, D) Gaussians -> FmllrStats
prior_stats       the identity prior: tau frames of model statistics
auxiliary         Q(W) of a set of statistics
row_objective     f(w) of one row (the others fixed), for checks
estimate_fmllr    row-by-row maximisation of Q over a transform family (full, diag, bias)
apply_transform   (T, D) -> (T, D): A x + b
FmllrConfig, DEFAULT_CONFIG, AdaptationResult, adapt_features (decode -> estimate -> decode)
MODES, ADAPT_METHODS
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from talkface.errors import DataError, ParameterError

log = logging.getLogger(__name__)

_LOG_2PI = float(np.log(2.0 * np.pi))
#: Transform families, richest first: full A and b, diagonal A and b, b only, the identity.
MODES = ("full", "diag", "bias", "none")
#: What ``synthesize(..., adapt=)`` and ``talkface animate --adapt`` accept.
ADAPT_METHODS = ("none", "fmllr")


@dataclass(frozen=True)
class FmllrStats:
    """Sufficient statistics of the fMLLR auxiliary function (see the module docstring).

    Attributes
    ----------
    beta : float
        Total occupancy ``sum_tj gamma_t(j)`` (frames).
    K : ndarray of shape (D, D+1)
        Row ``i`` is ``k_i``.
    G : ndarray of shape (D, D+1, D+1)
        ``G[i]`` is ``G_i`` (symmetric).
    c0 : float
        The part of ``Q`` that does not depend on ``W``.
    """

    beta: float
    K: np.ndarray
    G: np.ndarray
    c0: float

    @property
    def dim(self) -> int:
        return int(self.K.shape[0])

    def __add__(self, other: FmllrStats) -> FmllrStats:
        return FmllrStats(self.beta + other.beta, self.K + other.K, self.G + other.G,
                          self.c0 + other.c0)


def _check_gaussians(means: np.ndarray, variances: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    means = np.asarray(means, dtype=np.float64)
    variances = np.asarray(variances, dtype=np.float64)
    if means.ndim != 2 or variances.shape != means.shape:
        raise ParameterError(f"means and variances must both have shape (J, D); got "
                             f"{means.shape} and {variances.shape}")
    if not np.all(variances > 0) or not np.all(np.isfinite(means)):
        raise ParameterError("variances must be positive and means finite")
    return means, variances


def _constant(occ: np.ndarray, means: np.ndarray, variances: np.ndarray) -> float:
    """``c0 = -1/2 sum_j occ_j sum_i (log 2 pi sigma2_ji + mu_ji^2 / sigma2_ji)``."""
    per_gauss = (_LOG_2PI + np.log(variances) + means**2 / variances).sum(axis=1)
    return float(-0.5 * occ @ per_gauss)


def fmllr_stats(X: np.ndarray, gamma: np.ndarray, means: np.ndarray,
                variances: np.ndarray) -> FmllrStats:
    """The statistics of ``Q`` from features and Gaussian posteriors.

    Parameters
    ----------
    X : ndarray of shape (T, D)
        The features the transform applies to (untransformed).
    gamma : ndarray of shape (T, J)
        ``gamma_t(j)``, the posterior of Gaussian ``j`` at frame ``t`` (rows need not sum to one;
        a Viterbi path is a 0/1 gamma).
    means, variances : ndarray of shape (J, D)
        The Gaussians (diagonal covariances).

    Returns
    -------
    FmllrStats
        ``G_i = sum_t omega_ti xi_t xi_t^T`` with ``omega_ti = sum_j gamma_t(j) / sigma2_ji``,
        ``k_i = sum_t (sum_j gamma_t(j) mu_ji / sigma2_ji) xi_t``.
    """
    means, variances = _check_gaussians(means, variances)
    X = np.asarray(X, dtype=np.float64)
    gamma = np.asarray(gamma, dtype=np.float64)
    if X.ndim != 2 or X.shape[1] != means.shape[1] or gamma.shape != (X.shape[0],
                                                                      means.shape[0]):
        raise ParameterError(f"expected X (T, {means.shape[1]}) and gamma (T, {means.shape[0]});"
                             f" got {X.shape} and {gamma.shape}")
    prec = 1.0 / variances
    xi = np.concatenate([X, np.ones((len(X), 1))], axis=1)          # (T, D+1)
    omega = gamma @ prec                                             # (T, D)
    G = np.einsum("ti,ta,tb->iab", omega, xi, xi, optimize=True)     # (D, D+1, D+1)
    K = (gamma @ (means * prec)).T @ xi                              # (D, D+1)
    occ = gamma.sum(axis=0)
    return FmllrStats(float(occ.sum()), K, G, _constant(occ, means, variances))


def prior_stats(weights: np.ndarray, means: np.ndarray, variances: np.ndarray,
                tau: float) -> FmllrStats:
    """``tau`` frames of the model's own statistics: the prior towards the identity.

    ``weights`` (J,) is how the ``tau`` frames are spread over the Gaussians (normalised here).
    Expected statistics of ``x ~ N(mu_j, diag(sigma2_j))``: ``E[xi xi^T] = [[diag(sigma2_j) +
    mu_j mu_j^T, mu_j], [mu_j^T, 1]]``; ``Q`` of these statistics is maximised by ``W = [I 0]``
    (see the module docstring), and its value there is ``-tau/2 sum_j w_j sum_i (log 2 pi
    sigma2_ji + 1)`` (the negative entropy), which the tests check.
    """
    means, variances = _check_gaussians(means, variances)
    weights = np.asarray(weights, dtype=np.float64)
    if weights.shape != (means.shape[0],) or not np.all(weights >= 0) or weights.sum() <= 0:
        raise ParameterError("prior weights must be (J,) non-negative with a positive sum")
    if not tau >= 0:
        raise ParameterError(f"the prior's weight tau must be >= 0 frames; got {tau!r}")
    occ = tau * weights / weights.sum()
    J, D = means.shape
    prec = 1.0 / variances
    # E[xi xi^T] of every Gaussian, (J, D+1, D+1)
    E = np.zeros((J, D + 1, D + 1))
    E[:, :D, :D] = means[:, :, None] * means[:, None, :]
    idx = np.arange(D)
    E[:, idx, idx] += variances
    E[:, :D, D] = E[:, D, :D] = means
    E[:, D, D] = 1.0
    G = np.einsum("j,ji,jab->iab", occ, prec, E, optimize=True)
    mu_xi = np.concatenate([means, np.ones((J, 1))], axis=1)        # E[xi], (J, D+1)
    K = np.einsum("j,ji,jb->ib", occ, means * prec, mu_xi, optimize=True)
    return FmllrStats(float(occ.sum()), K, G, _constant(occ, means, variances))


def _check_transform(W: np.ndarray, D: int) -> np.ndarray:
    W = np.asarray(W, dtype=np.float64)
    if W.shape != (D, D + 1):
        raise ParameterError(f"the transform must have shape ({D}, {D + 1}); got {W.shape}")
    return W


def auxiliary(stats: FmllrStats, W: np.ndarray) -> float:
    """``Q(W) = beta log|det A| + sum_i (w_i . k_i - 1/2 w_i G_i w_i^T) + c0``.

    Equal to ``beta log|det A| + sum_tj gamma_t(j) log N(A x_t + b; mu_j, sigma2_j)`` for the
    statistics of :func:`fmllr_stats`; ``-inf`` for a singular ``A``.
    """
    W = _check_transform(W, stats.dim)
    sign, logdet = np.linalg.slogdet(W[:, :-1])
    if sign == 0:
        return -np.inf
    quad = np.einsum("ia,iab,ib->", W, stats.G, W)
    return float(stats.beta * logdet + (W * stats.K).sum() - 0.5 * quad + stats.c0)


def _cofactor_row(A: np.ndarray, i: int) -> np.ndarray:
    """``p_i`` (D+1,): row ``i`` of the cofactor matrix of ``A`` over ``det A``, bias entry 0.

    ``det A = sum_j a_ij C_ij`` for every ``i``, and ``C / det A = A^-T``: row ``i`` of
    ``A^-T`` is column ``i`` of ``A^-1``.  Scaling by ``1 / det A`` (fixed while row ``i``
    changes) only shifts the row objective by a constant.
    """
    D = A.shape[0]
    e = np.zeros(D)
    e[i] = 1.0
    p = np.zeros(D + 1)
    p[:D] = np.linalg.solve(A, e)  # A^-1 e_i: column i of A^-1
    return p


def row_objective(stats: FmllrStats, W: np.ndarray, i: int, w: np.ndarray) -> float:
    """``Q`` with row ``i`` of ``W`` replaced by ``w`` (D+1,); the other rows as in ``W``."""
    W2 = np.array(W, dtype=np.float64)
    W2[i] = w
    return auxiliary(stats, W2)


def _free(mode: str, i: int, D: int) -> np.ndarray:
    """Indices of row ``i``'s entries that the family ``mode`` estimates (the rest are the
    identity's: ``a_ij = [i == j]``, ``b_i = 0``)."""
    if mode == "full":
        return np.arange(D + 1)
    if mode == "diag":
        return np.array([i, D])
    if mode == "bias":
        return np.array([D])
    raise ParameterError(f"fMLLR mode must be one of {', '.join(MODES[:3])}; got {mode!r}")


def _update_row(stats: FmllrStats, W: np.ndarray, i: int, mode: str) -> np.ndarray:
    """The maximiser of the row objective over row ``i``'s free entries (module docstring).

    With ``w = w_fix + E u`` (``E`` selects the free entries, ``w_fix`` the identity's values
    of the fixed ones): ``f(u) = beta log|p_E u + p . w_fix| + h u - 1/2 u G_EE u`` with
    ``h = (k - G w_fix)_E``.  In the full and diagonal families every entry of ``A`` that can
    be non-zero is free, so ``p . w_fix = 0`` and the quadratic in ``alpha`` applies; in the
    bias family ``A`` is fixed, ``p_E = 0``, and ``u = G_EE^-1 h``.
    """
    D = stats.dim
    free = _free(mode, i, D)
    w_fix = np.zeros(D + 1)
    if mode == "bias":
        w_fix[i] = 1.0
    G, k = stats.G[i], stats.K[i]
    G_ee = G[np.ix_(free, free)]
    h = (k - G @ w_fix)[free]
    if mode == "bias":
        u = np.linalg.solve(G_ee, h)
    else:
        p = _cofactor_row(W[:, :-1], i)[free]
        Gi_p = np.linalg.solve(G_ee, p)
        Gi_h = np.linalg.solve(G_ee, h)
        eps1 = float(p @ Gi_p)
        eps2 = float(p @ Gi_h)
        disc = np.sqrt(eps2 * eps2 + 4.0 * eps1 * stats.beta)
        candidates, values = [], []
        for alpha in ((-eps2 + disc) / (2.0 * eps1), (-eps2 - disc) / (2.0 * eps1)):
            u = alpha * Gi_p + Gi_h
            pw = float(p @ u)  # = beta / alpha
            f = (stats.beta * np.log(abs(pw)) if pw != 0 else -np.inf) + h @ u \
                - 0.5 * u @ G_ee @ u
            candidates.append(u)
            values.append(f if np.isfinite(f) else -np.inf)
        u = candidates[int(np.argmax(values))]
    w = w_fix.copy()
    w[free] += u
    return w


def identity_transform(D: int) -> np.ndarray:
    """``[I 0]``, shape (D, D+1)."""
    return np.concatenate([np.eye(D), np.zeros((D, 1))], axis=1)


def estimate_fmllr(stats: FmllrStats, *, mode: str = "full", n_iter: int = 20,
                   tol: float = 1e-8, W0: np.ndarray | None = None,
                   ) -> tuple[np.ndarray, list[float]]:
    """Maximise ``Q`` row by row over the family ``mode``; returns ``W`` (D, D+1) and ``Q``
    after every row update (non-decreasing: each update is the row's exact maximiser).

    ``W0`` is the starting point (default the identity; its entries outside the family are
    reset to the identity's).  Stops after ``n_iter`` sweeps over the rows, or when a sweep
    raises ``Q`` by less than ``tol`` per frame.  ``mode="none"`` returns the identity.
    """
    D = stats.dim
    if mode == "none":
        W = identity_transform(D)
        return W, [auxiliary(stats, W)]
    _free(mode, 0, D)  # validates mode
    if not stats.beta > 0:
        raise ParameterError("fMLLR needs a positive occupancy")
    W = identity_transform(D) if W0 is None else _check_transform(W0, D).copy()
    if mode != "full":
        keep = np.zeros_like(W, dtype=bool)
        keep[np.arange(D), np.arange(D)] = mode == "diag"
        keep[:, D] = True
        W = np.where(keep, W, identity_transform(D))
    history = [auxiliary(stats, W)]
    if not np.isfinite(history[0]):
        W = identity_transform(D)
        history = [auxiliary(stats, W)]
    for _ in range(n_iter):
        start = history[-1]
        for i in range(D):
            W[i] = _update_row(stats, W, i, mode)
            history.append(auxiliary(stats, W))
        if history[-1] - start < tol * stats.beta:
            break
    return W, history


def apply_transform(X: np.ndarray, W: np.ndarray) -> np.ndarray:
    """``(T, D) -> (T, D)``: ``x'_t = A x_t + b``."""
    X = np.asarray(X, dtype=np.float64)
    W = _check_transform(W, X.shape[1])
    return X @ W[:, :-1].T + W[:, -1]


# ---------------------------------------------------------------------------------------------
# Decode -> estimate -> decode
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class FmllrConfig:
    """Settings of the unsupervised fMLLR of :func:`adapt_features`.

    Parameters
    ----------
    passes : int
        Estimate-and-decode passes after the first decode.
    prior_frames : float
        ``tau``: frames of model statistics added as the prior towards the identity.
    min_frames_full, min_frames_diag, min_frames_bias : float
        Occupancy (frames) needed for a full transform, a diagonal one with a bias, a bias
        only; below the last, the identity.
    n_iter : int
        Row sweeps per estimate.
    """

    passes: int = 2
    prior_frames: float = 50.0
    min_frames_full: float = 160.0
    min_frames_diag: float = 32.0
    min_frames_bias: float = 8.0
    n_iter: int = 20

    def __post_init__(self) -> None:
        if isinstance(self.passes, bool) or not isinstance(self.passes, int) or self.passes < 1:
            raise ParameterError(f"passes must be an integer >= 1; got {self.passes!r}")
        if not self.prior_frames > 0:
            raise ParameterError(f"prior_frames must be > 0; got {self.prior_frames!r}")
        if not (0 <= self.min_frames_bias <= self.min_frames_diag <= self.min_frames_full):
            raise ParameterError("the count thresholds must satisfy 0 <= bias <= diag <= full")
        if isinstance(self.n_iter, bool) or not isinstance(self.n_iter, int) or self.n_iter < 1:
            raise ParameterError(f"n_iter must be an integer >= 1; got {self.n_iter!r}")

    def mode_for(self, frames: float) -> str:
        """The transform family an occupancy of ``frames`` supports."""
        if frames >= self.min_frames_full:
            return "full"
        if frames >= self.min_frames_diag:
            return "diag"
        if frames >= self.min_frames_bias:
            return "bias"
        return "none"


#: The settings :func:`adapt_features` uses when given none (``synthesize``, ``animate``).
DEFAULT_CONFIG = FmllrConfig()


@dataclass
class AdaptationResult:
    """What :func:`adapt_features` did.

    Attributes
    ----------
    features : ndarray of shape (T, D)
        The transformed features ``A x_t + b`` (the input itself when ``mode == "none"``).
    transform : ndarray of shape (D, D+1)
        ``W = [A b]``.
    mode : str
        The family estimated (:data:`MODES`).
    log_likelihoods : list of float
        ``log p(x | W) = log p(W xi | model) + T log|det A|`` after each pass; entry 0 is the
        unadapted decode.  Never below entry 0 (the prior is maximised by the identity).
    objectives : list of float
        The same plus the prior's ``Q`` (the penalised likelihood EM maximises): never falls.
    reason : str
        Why the transform is the identity, when it is.
    """

    features: np.ndarray
    transform: np.ndarray
    mode: str
    log_likelihoods: list[float] = field(default_factory=list)
    objectives: list[float] = field(default_factory=list)
    reason: str = ""


def gaussian_posteriors(dbn, X: np.ndarray, phones: Sequence[str]
                        ) -> tuple[np.ndarray, np.ndarray, float]:
    """Audio-only forward-backward posteriors of the audio chain's Gaussians.

    Returns ``gamma`` (T, J) over the ``J`` distinct audio Gaussians of the sentence, their flat
    indices ``phone * N_a + i_a`` (J,) into ``dbn.means_a.reshape(-1, D)``, and ``log p(X)``.
    """
    post = dbn.posteriors(X, phones)
    flat = dbn.phone_ids(phones)[post.phone_index] * dbn.topology.n_audio + post.audio_state
    ids, col = np.unique(flat, return_inverse=True)
    gamma = np.zeros((post.gamma.shape[0], ids.size))
    np.add.at(gamma.T, col, post.gamma.T)  # sum the joint states sharing an audio Gaussian
    return gamma, ids, float(post.log_prob)


def adapt_features(dbn, X: np.ndarray, phones: Sequence[str],
                   config: FmllrConfig | None = None) -> AdaptationResult:
    """Unsupervised fMLLR of an utterance: decode -> estimate -> decode, ``config.passes``.

    Parameters
    ----------
    dbn : PhoneDBNSet
        Its audio chain Gaussians (``means_a``, ``vars_a``; stream weight not applied: the
        transform is fitted to the Gaussians themselves).
    X : ndarray of shape (T, D_a)
        The audio chain's observations (after the model's front end).
    phones : sequence of str
        The utterance's phone sequence (the decodes are over its sentence model).

    Each pass takes the audio-only forward-backward posteriors of the audio Gaussians at the
    current transform, accumulates :func:`fmllr_stats` of the *untransformed* ``X`` plus the
    prior (its Gaussian weights fixed at the first pass, so the penalised objective is one
    function of ``W`` throughout), and re-estimates ``W`` from the current one.  This is EM
    on ``log p(X | W) + Q_prior(W)``, so the objective never falls; a pass that would lower
    it (round-off) is not taken.  The occupancy ``T`` selects the family
    (:meth:`FmllrConfig.mode_for`).  The identity is returned, with ``reason``, when the
    utterance is too short or the model gives it probability zero.
    """
    config = DEFAULT_CONFIG if config is None else config
    X = np.asarray(X, dtype=np.float64)
    T, D = X.shape
    Wid = identity_transform(D)
    mode = config.mode_for(T)
    if mode == "none":
        return AdaptationResult(X, Wid, "none", reason=f"{T} frames (< "
                                f"{config.min_frames_bias:g} needed for a bias)")
    means = dbn.means_a.reshape(-1, D)
    variances = dbn.vars_a.reshape(-1, D)
    try:
        gamma, ids, ll = gaussian_posteriors(dbn, X, phones)
    except DataError as exc:  # probability zero under the sentence model
        return AdaptationResult(X, Wid, "none", reason=str(exc))
    prior = prior_stats(gamma.sum(axis=0), means[ids], variances[ids], config.prior_frames)
    W = Wid
    lls, objs = [ll], [ll + auxiliary(prior, W)]
    features = X
    for _ in range(config.passes):
        stats = fmllr_stats(X, gamma, means[ids], variances[ids]) + prior
        W_new, _ = estimate_fmllr(stats, mode=mode, n_iter=config.n_iter, W0=W)
        if not np.all(np.isfinite(W_new)):
            break
        Y = apply_transform(X, W_new)
        try:
            gamma_new, ids_new, ll_y = gaussian_posteriors(dbn, Y, phones)
        except DataError:
            break
        ll_new = ll_y + T * float(np.linalg.slogdet(W_new[:, :-1])[1])
        obj_new = ll_new + auxiliary(prior, W_new)
        if not obj_new >= objs[-1] - 1e-9 * abs(objs[-1]):
            break
        W, features = W_new, Y
        lls.append(ll_new)
        objs.append(obj_new)
        # the sentence model, hence its set of Gaussians, is the same in every pass
        assert np.array_equal(ids_new, ids)
        gamma = gamma_new
    return AdaptationResult(features, W, mode, lls, objs)
