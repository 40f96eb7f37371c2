"""Per-chain diagonal Gaussians (Eq. 9): log-likelihoods, sufficient statistics, floors.

Emissions are tied across joint states: a phone's audio chain state ``i_a`` has one Gaussian
shared by every joint state ``(i_a, *)``, and likewise for the visual chain.  So they are
evaluated per chain state, ``(T, D) -> (T, S_chain)``, with two matrix products (BLAS), and the
kernels combine the two chains per joint state.

Public API
----------
log_gaussian_diag    (T, D) frames x (S, D) means/variances -> (T, S) log densities
chain_log_likelihoods  stream-weighted log densities of selected chain states of a model set
gaussian_table       means/variances -> linear form of the log densities (one product per table)
augment              (T, D) -> (T, 2D) [x*x, x], for gaussian_table and the moments
augment_checked      the same into a buffer, reporting whether the frames were finite
table_log_likelihoods  (T, 2D) x gaussian_table -> (T, S) log densities of chosen chain states
chain_tables         both streams' (T, Sa), (T, Sv) tables of a sentence, in reusable buffers
gaussian_mstep       moments -> means and floored variances, with a back-off report
"""

from __future__ import annotations

import numpy as np

from talkface.dbn.kernels import augment_into, table_into

_LOG_2PI = float(np.log(2.0 * np.pi))


def log_gaussian_diag(X: np.ndarray, means: np.ndarray, variances: np.ndarray) -> np.ndarray:
    """Log density of diagonal Gaussians at every frame.  ``(T, D) -> (T, S)``.

    Parameters
    ----------
    X : ndarray of shape (T, D)
    means, variances : ndarray of shape (S, D)
        Variances must be positive (they are floored at training time).

    Returns
    -------
    ndarray of shape (T, S), float64
        ``log N(X[t]; means[s], diag(variances[s]))``.
    """
    # Expanded square, one BLAS product with a contiguous (2D, S) operand: [x*x, x] @ W + c
    # (gaussian_table), instead of a (T, S, D) temporary or two products with transposes.
    W, const = gaussian_table(means, variances)
    out = augment(X) @ W
    out += const
    return out


def gaussian_mstep(
    occ: np.ndarray,
    sum_x: np.ndarray,
    sum_xx: np.ndarray,
    *,
    floor: np.ndarray,
    fallback_var: np.ndarray,
    prev_means: np.ndarray,
    prev_vars: np.ndarray,
    min_occupancy: float,
    backoff: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Re-estimate means and variances of chain states from their moments.

    Parameters
    ----------
    occ : ndarray of shape (S,)
    sum_x, sum_xx : ndarray of shape (S, D)
    floor : ndarray of shape (D,)
        Variance floor (HTK style: a fraction of the global variance of the stream).
    fallback_var : ndarray of shape (D,)
        Variance used for states with too little occupancy for a variance estimate.
    prev_means, prev_vars : ndarray of shape (S, D)
        Kept for states with zero occupancy.
    min_occupancy : float
        Occupancy (frames) below which the variance is backed off to ``fallback_var``.
    backoff : ndarray of bool, shape (S,), optional
        The states to back off, given instead of ``min_occupancy`` (training fixes the set at
        the first M-step of a stage so that the stage stays a generalised EM; docs/dbn.md).

    Returns
    -------
    means, variances : ndarray of shape (S, D)
    unvisited : ndarray of bool, shape (S,)
        States with zero occupancy (previous parameters kept).
    backed_off : ndarray of bool, shape (S,)
        States whose variance was backed off.
    """
    unvisited = ~(occ > 0.0)
    low = (~unvisited) & ((occ < min_occupancy) if backoff is None else backoff)
    safe = np.where(unvisited, 1.0, occ)[:, None]
    means = np.where(unvisited[:, None], prev_means, sum_x / safe)
    var = sum_xx / safe - means**2
    var = np.where(unvisited[:, None], prev_vars, var)
    var = np.where(low[:, None], np.maximum(fallback_var, floor)[None, :], var)
    var = np.maximum(var, floor[None, :])
    return means, var, unvisited, low


def chain_log_likelihoods(
    X: np.ndarray | None,
    means: np.ndarray,
    variances: np.ndarray,
    states: np.ndarray,
    weight: float,
    n_frames: int,
) -> np.ndarray:
    """Stream-weighted log-likelihoods of selected chain states.  ``(T, D) -> (T, S)``.

    Parameters
    ----------
    X : ndarray of shape (T, D) or None
        The stream; ``None`` (or ``weight == 0``) gives zeros, i.e. an emission factor of one.
    means, variances : ndarray of shape (P, N, D)
        Gaussians of every phone's chain states.
    states : ndarray of int, shape (S,)
        Flat chain-state indices ``phone * N + i`` to evaluate.
    weight : float
        Stream weight (exponent of the emission factor).
    n_frames : int
        ``T`` (needed when ``X`` is None).
    """
    if X is None or weight == 0.0:
        return np.zeros((n_frames, states.size))
    D = means.shape[-1]
    out = log_gaussian_diag(X, means.reshape(-1, D)[states], variances.reshape(-1, D)[states])
    if weight != 1.0:
        out *= weight
    return out


def gaussian_table(means: np.ndarray, variances: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Linear form of diagonal Gaussian log densities for :func:`table_log_likelihoods`.

    ``(P, N, D)`` (or ``(S, D)``) ``-> W (2D, P*N), const (P*N,)`` with
    ``log N(x; mu, diag(var)) = [x*x, x] @ W + const``: one matrix product per utterance
    instead of several array operations (the E-step evaluates it for every utterance).
    """
    D = means.shape[-1]
    mu = means.reshape(-1, D)
    prec = 1.0 / variances.reshape(-1, D)
    W = np.concatenate([-0.5 * prec, mu * prec], axis=1).T.copy()
    const = -0.5 * (D * _LOG_2PI + np.log(variances.reshape(-1, D)).sum(axis=1)
                    + (mu**2 * prec).sum(axis=1))
    return W, const


def augment(X: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
    """``(T, D) -> (T, 2D)``: ``[X * X, X]``, the features :func:`gaussian_table` expects.

    Also what the Gaussian moments are taken of: ``occ.T @ augment(X)`` gives the second and
    first moments in one product.  ``out`` (T, 2D), or the first 2D columns of a wider buffer:
    written in place (the E-step reuses one buffer per stream; a fresh array per utterance
    costs more than the products).
    """
    X = np.asarray(X, dtype=np.float64)
    if out is None:
        out = np.empty((X.shape[0], 2 * X.shape[1]))
    augment_into(X, out)
    return out


def augment_checked(X: np.ndarray, out: np.ndarray) -> bool:
    """:func:`augment` into ``out``; returns whether every entry of ``X`` is finite (decoding
    validates its input in the same pass)."""
    return augment_into(np.asarray(X, dtype=np.float64), out)


def table_log_likelihoods(
    Xaug: np.ndarray, W: np.ndarray, const: np.ndarray, states: np.ndarray, weight: float
) -> np.ndarray:
    """``(T, 2D) -> (T, S)`` stream-weighted log densities of the chain states ``states``."""
    out = Xaug @ W[:, states]
    out += const[states]
    if weight != 1.0:
        out *= weight
    return out


def chain_tables(xa, xv, tables, wa, wv, T, ws=None):
    """Chain-state log-likelihood tables ``(T, Sa), (T, Sv)`` of an utterance.

    ``xa``, ``xv``: the augmented streams (:func:`augment`, (T, 2D)) or ``None`` for a
    left-out stream (its table is zeros: an emission factor of one); ``tables`` =
    ``(Wa, ca, Wv, cv)``: the columns of :func:`gaussian_table` of the sentence's chain
    states ((2D, S) and (S,) per stream); ``wa``, ``wv``: stream weights.  One product per
    stream, ``weight * ([x*x, x] @ W + const)``, written into the workspace buffers ``la`` /
    ``lv`` of ``ws`` (a :class:`~talkface.dbn.decoding.Workspace`) when it is given: fresh
    arrays per utterance cost page faults.  A C-contiguous ``W`` runs the product about
    1.6x faster than the F-ordered array a column gather ``W[:, states]`` gives (BLAS takes
    the transposed path; (T, 30) x (30, 64): 19 against 30 us), and rounds differently in
    the last bits.  The training E-step and :meth:`PhoneDBNSet.decode
    <talkface.dbn.models.PhoneDBNSet.decode>` both use it.
    """
    out = []
    for name, x, W, c, w in (("la", xa, tables[0], tables[1], wa),
                             ("lv", xv, tables[2], tables[3], wv)):
        S = c.size
        buf = np.zeros((T, S)) if ws is None else ws.get(name, (T, S))
        if x is None:
            buf.fill(0.0)
        else:
            table_into(np.ascontiguousarray(x), np.ascontiguousarray(W), c, w, buf)
        out.append(buf)
    return out[0], out[1]


