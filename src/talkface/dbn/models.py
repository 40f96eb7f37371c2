"""The three DBN kinds: parameters, transition constraints (Eq. 6-8, 10-11), a trained model set.

All kinds share the joint-state structure of :class:`~talkface.dbn.topology.Topology` and the
tied per-chain Gaussians of Eq. 9; they differ in how the joint transition probabilities
``a(i | j)`` on the allowed arcs (the exit arc included) are parameterised:

``phmm`` (Eq. 8)
    free: one probability per allowed arc, rows summing to one.
``chmm`` (Eq. 7, 11)
    each chain's step is conditioned on the previous *joint* state:
    ``a(i | j) = a^a(d_a | j) a^v(d_v | j) / Z_j`` where ``d_s in {0, 1}`` is whether chain s
    advances, and ``Z_j`` renormalises over the allowed arcs of ``j`` (the band and the exit,
    which is both chains advancing past their last states, remove some of the four combinations).
``ihmm`` (Eq. 6, 10)
    each chain's step depends on its own previous state only: an audio HMM and a visual HMM,
    with ``a^s(d_s | j_s)`` taken from the chain HMMs; the joint matrix is their Kronecker
    product restricted to the allowed joint states and renormalised the same way.

Public API
----------
DBNConfig          the hyperparameters (frozen; saved in the model file)
PhoneDBNSet        trained phone models: scoring, decoding, posteriors, save / load
DecodeResult, PosteriorResult
factored_arc_probs, chain_step_probs, free_arc_probs, floor_rows   transition parameterisations
chmm_transition_mstep, chmm_row_mstep   the exact C-HMM transition M-step (docs/dbn.md)
"""

from __future__ import annotations

import dataclasses
import functools
import logging
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from talkface.dbn import decoding, kernels
from talkface.dbn.emissions import augment_checked, chain_tables, gaussian_table
from talkface.dbn.topology import SentenceModel, Topology, build_sentence
from talkface.errors import DataError, ModelFormatError, ParameterError
from talkface.io import load_artifact, save_artifact

log = logging.getLogger(__name__)

KINDS = ("ihmm", "chmm", "phmm")
MODEL_KIND = "dbn-model"
FORMAT_VERSION = 1


@dataclass(frozen=True)
class DBNConfig:
    """Hyperparameters of a phone DBN set and of its training.

    Parameters
    ----------
    kind : {"ihmm", "chmm", "phmm"}
    n_states : (int, int)
        ``(N_a, N_v)`` states of the audio and visual chains.
    max_async : int
        Maximum inter-chain state asynchrony ``|i_a - i_v|``.
    var_floor : float
        Variance floor as a fraction of the global variance of each stream (HTK's ``-f``).
    stream_weights : (float, float)
        Exponents of the audio and visual emission factors (``log b = w_a log b_a + w_v log b_v``).
    n_iter_init, n_iter_isolated, n_iter_embedded : int
        Iteration caps of Viterbi initialisation (HInit), isolated (HRest) and embedded
        (HERest) re-estimation; 0 skips a stage.
    tol : float
        Convergence: stop a stage when the log-likelihood per frame changes by less than
        ``tol`` relative.
    trans_floor : float
        Lower bound of every allowed transition probability (an exact constrained M-step).
    min_occupancy : float
        Expected frames a chain state needs for its own variance; below it the variance backs
        off to the global (floored) variance of the stream.
    min_tokens : int
        Phones with fewer training tokens are reported as under-trained.
    min_trans_count : float
        P-HMM rows (source joint states) with fewer expected visits are tied to the factored
        (C-HMM) estimate from the same counts, which has 2 instead of up to 3 free parameters.
    """

    kind: str = "chmm"
    n_states: tuple[int, int] = (3, 3)
    max_async: int = 1
    var_floor: float = 0.01
    stream_weights: tuple[float, float] = (1.0, 1.0)
    n_iter_init: int = 10
    n_iter_isolated: int = 20
    n_iter_embedded: int = 10
    tol: float = 1e-5
    trans_floor: float = 1e-5
    min_occupancy: float = 3.0
    min_tokens: int = 3
    min_trans_count: float = 5.0

    def __post_init__(self) -> None:
        if self.kind not in KINDS:
            raise ParameterError(f"kind must be one of {', '.join(KINDS)}; got {self.kind!r}")
        object.__setattr__(self, "n_states", tuple(int(n) for n in self.n_states))
        object.__setattr__(self, "stream_weights", tuple(float(w) for w in self.stream_weights))
        if len(self.n_states) != 2:
            raise ParameterError(f"n_states must be (N_a, N_v); got {self.n_states!r}")
        Topology(self.n_states[0], self.n_states[1], self.max_async)  # validates
        if not 0.0 < self.var_floor < 1.0:
            raise ParameterError(f"var_floor must be in (0, 1); got {self.var_floor!r}")
        if len(self.stream_weights) != 2 or min(self.stream_weights) < 0:
            raise ParameterError(
                f"stream_weights must be two non-negative numbers; got {self.stream_weights!r}"
            )
        for name in ("n_iter_init", "n_iter_isolated", "n_iter_embedded", "min_tokens"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 0:
                raise ParameterError(f"{name} must be an integer >= 0; got {v!r}")
        if not self.tol > 0:
            raise ParameterError(f"tol must be > 0; got {self.tol!r}")
        if not 0.0 <= self.trans_floor < 0.25:
            raise ParameterError(f"trans_floor must be in [0, 0.25); got {self.trans_floor!r}")
        for name in ("min_occupancy", "min_trans_count"):
            if not getattr(self, name) >= 0:
                raise ParameterError(f"{name} must be >= 0; got {getattr(self, name)!r}")

    @property
    def topology(self) -> Topology:
        return _topology(self.n_states[0], self.n_states[1], self.max_async)

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["n_states"] = list(self.n_states)
        d["stream_weights"] = list(self.stream_weights)
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> DBNConfig:
        return cls(**{**d, "n_states": tuple(d["n_states"]),
                      "stream_weights": tuple(d["stream_weights"])})


# ---------------------------------------------------------------------------------------------
# Transition parameterisations
# ---------------------------------------------------------------------------------------------


@functools.lru_cache(maxsize=64)
def _topology(n_audio: int, n_visual: int, max_async: int) -> Topology:
    """One (immutable) :class:`Topology` per shape: its joint states and templates are cached
    properties, and decoding reads them for every utterance."""
    return Topology(n_audio, n_visual, max_async)


@functools.lru_cache(maxsize=256)
def _chain_states(topology: Topology, n_states: int) -> tuple[np.ndarray, np.ndarray]:
    """``(i_a (S,), i_v (S,))``: the chain states of each joint state of a sentence model of
    ``n_states`` joint states (decode results take them per frame; an integer division per
    frame cost as much)."""
    L = n_states // topology.n_states
    return np.tile(topology.states[:, 0], L), np.tile(topology.states[:, 1], L)


def floored_normalise(
    counts: np.ndarray, groups: np.ndarray, n_groups: int, floor: float
) -> np.ndarray:
    """Exact M-step of a categorical with every probability >= ``floor``.

    Maximises ``sum_i c_i log p_i`` per group subject to ``sum p = 1`` and ``p_i >= floor``:
    the KKT solution is ``p_i = max(floor, c_i / mu)`` with ``mu`` set so the group sums to
    one (found by fixing the floored set and iterating; at most group-size rounds).
    Groups with zero total count are returned uniform.
    """
    counts = np.maximum(np.asarray(counts, dtype=np.float64), 0.0)
    size = np.bincount(groups, minlength=n_groups).astype(np.float64)
    tot = np.bincount(groups, weights=counts, minlength=n_groups)
    p = np.where(tot[groups] > 0, counts / np.where(tot[groups] > 0, tot[groups], 1.0),
                 1.0 / size[groups])
    if floor <= 0:
        return p
    fixed = np.zeros(counts.shape, dtype=bool)
    for _ in range(int(size.max()) + 1):
        new_fixed = fixed | (p < floor)
        if np.array_equal(new_fixed, fixed) and np.all(p >= floor * (1 - 1e-12)):
            break
        fixed = new_fixed
        free_mass = 1.0 - floor * np.bincount(groups, weights=fixed.astype(float),
                                              minlength=n_groups)
        free_cnt = np.bincount(groups, weights=np.where(fixed, 0.0, counts), minlength=n_groups)
        free_size = size - np.bincount(groups, weights=fixed.astype(float), minlength=n_groups)
        share = np.where(
            free_cnt[groups] > 0,
            counts / np.where(free_cnt[groups] > 0, free_cnt[groups], 1.0),
            1.0 / np.maximum(free_size[groups], 1.0),
        )
        p = np.where(fixed, floor, free_mass[groups] * share)
    return p


def free_arc_probs(topology: Topology, counts: np.ndarray, floor: float) -> np.ndarray:
    """P-HMM M-step (Eq. 8): ``(P, n_arcs)`` expected counts -> arc probabilities per source."""
    counts = np.atleast_2d(counts)
    P, n = counts.shape
    src = topology.arcs[:, 0]
    K = topology.n_states
    groups = (np.arange(P)[:, None] * K + src[None, :]).reshape(-1)
    return floored_normalise(counts.reshape(-1), groups, P * K, floor).reshape(P, n)


def chain_step_probs(
    topology: Topology, counts: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Marginal step probabilities of each chain given the previous joint state.

    ``(P, n_arcs)`` expected joint counts -> ``pa, pv, total`` of shape (P, K): the probability
    that the audio (visual) chain advances out of joint state ``j``, from the marginals of the
    joint counts, and the expected visits of ``j``.  The marginals are the C-HMM's ML estimate
    (Eq. 11) only on rows where all four step combinations are allowed (``Z_j = 1``); the exact
    M-step of every row is :func:`chmm_transition_mstep`.  Rows with zero total are returned
    as NaN.
    """
    counts = np.atleast_2d(counts)
    P = counts.shape[0]
    K = topology.n_states
    src = topology.arcs[:, 0]
    steps = topology.arc_steps
    total = np.zeros((P, K))
    adv_a = np.zeros((P, K))
    adv_v = np.zeros((P, K))
    for p in range(P):
        total[p] = np.bincount(src, weights=counts[p], minlength=K)
        adv_a[p] = np.bincount(src, weights=counts[p] * steps[:, 0], minlength=K)
        adv_v[p] = np.bincount(src, weights=counts[p] * steps[:, 1], minlength=K)
    with np.errstate(invalid="ignore", divide="ignore"):
        pa = np.where(total > 0, adv_a / np.where(total > 0, total, 1.0), np.nan)
        pv = np.where(total > 0, adv_v / np.where(total > 0, total, 1.0), np.nan)
    return pa, pv, total


def factored_arc_probs(
    topology: Topology, pa: np.ndarray, pv: np.ndarray, floor: float = 0.0
) -> np.ndarray:
    """Joint arc probabilities of a factored kind (C-HMM Eq. 7, I-HMM Eq. 6/10).

    ``a(i | j) = f_a(d_a) f_v(d_v) / Z_j`` with ``f_s(1) = p_s[j]``, ``f_s(0) = 1 - p_s[j]`` and
    ``Z_j`` the sum over the allowed arcs of ``j``.  With ``floor > 0`` every row is then
    lifted to the floored distribution nearest to it, ``max(floor, a / mu)`` renormalised
    (:func:`floored_normalise` with the row as its counts), so that every allowed arc is
    ``>= floor`` itself (clipping ``p_a``, ``p_v`` would only bound arcs by ``floor^2``).

    Returns
    -------
    ndarray of shape (P, n_arcs)
    """
    pa = np.atleast_2d(pa)
    pv = np.atleast_2d(pv)
    src = topology.arcs[:, 0]
    da, dv = topology.arc_steps[:, 0], topology.arc_steps[:, 1]
    raw = np.where(da == 1, pa[:, src], 1.0 - pa[:, src]) * np.where(dv == 1, pv[:, src],
                                                                     1.0 - pv[:, src])
    K = topology.n_states
    Z = np.stack([np.bincount(src, weights=r, minlength=K) for r in raw])
    out = raw / Z[:, src]
    if floor > 0:
        out = floor_rows(topology, out, floor)
    return out


def floor_rows(topology: Topology, arc_p: np.ndarray, floor: float) -> np.ndarray:
    """Every row of ``arc_p`` (P, n_arcs) lifted to ``>= floor``: ``max(floor, a / mu)``."""
    arc_p = np.atleast_2d(arc_p)
    P, n = arc_p.shape
    K = topology.n_states
    groups = (np.arange(P)[:, None] * K + topology.arcs[:, 0][None, :]).reshape(-1)
    return floored_normalise(arc_p.reshape(-1), groups, P * K, floor).reshape(P, n)


def kron_step_probs(
    topology: Topology, chain_a: np.ndarray, chain_v: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """I-HMM: per-joint-state step probabilities from the chain HMMs (Eq. 6).

    ``chain_a`` (P, N_a) is the audio HMM's advance (exit, for the last state) probability per
    chain state; likewise ``chain_v``.  Returns ``pa, pv`` of shape (P, K) for
    :func:`factored_arc_probs`, which then gives the restricted, renormalised ``A^a (x) A^v``.
    """
    st = topology.states
    return np.atleast_2d(chain_a)[:, st[:, 0]], np.atleast_2d(chain_v)[:, st[:, 1]]


# ---------------------------------------------------------------------------------------------
# The exact C-HMM transition M-step (docs/dbn.md, "The C-HMM transition M-step")
# ---------------------------------------------------------------------------------------------

# Step codes of an arc: 2 d_a + d_v, so 0 = both stay, 1 = visual steps, 2 = audio steps,
# 3 = both step (the exit counts as 3).
_STAY, _V, _A, _BOTH = 0, 1, 2, 3


def _sigmoid(x: np.ndarray) -> np.ndarray:
    return 0.5 * (1.0 + np.tanh(0.5 * x))


def loglinear_row_probs(codes: np.ndarray, pa: float, pv: float) -> np.ndarray:
    """``a(d | j) = f_a(d_a) f_v(d_v) / Z_j`` on one row's arcs (step codes ``codes``)."""
    da, dv = codes >> 1, codes & 1
    raw = np.where(da == 1, pa, 1.0 - pa) * np.where(dv == 1, pv, 1.0 - pv)
    return raw / raw.sum()


def _log_arcs(codes: np.ndarray, theta: np.ndarray) -> np.ndarray:
    """``log a(d | j)`` of one row in its natural parameters ``theta = logit(p_a, p_v)``.

    ``a_k = exp(d_k . theta) / sum_l exp(d_l . theta)`` evaluated in the log domain, so it is
    finite for every finite ``theta``: an optimiser's trial step far out (an arc probability
    below 1e-308) must not turn into ``log 0``.
    """
    z = (codes >> 1) * theta[0] + (codes & 1) * theta[1]
    top = z.max()
    return z - (top + np.log(np.exp(z - top).sum()))


def _row_loglik(counts: np.ndarray, log_q: np.ndarray) -> float:
    used = counts > 0
    return float((counts[used] * log_q[used]).sum())


def _newton_row(codes: np.ndarray, counts: np.ndarray) -> tuple[float, float]:
    """ML chain-step probabilities of one row by damped Newton on its natural parameters.

    The row is the log-linear model ``a_k(theta) = exp(d_k . theta) / sum_l exp(d_l . theta)``
    with features ``d_k = (d_a, d_v)`` of its arcs; ``L(theta) = sum_k c_k log a_k`` is concave
    (gradient ``c_d - n E[d]``, Hessian ``-n Cov(d)``).  The pseudo-inverse handles the
    directions the arc set does not identify; a backtracking line search keeps every step an
    ascent step, so the M-step can only raise ``L`` (generalised EM).
    """
    D = np.stack([codes >> 1, codes & 1], axis=1).astype(np.float64)
    n = counts.sum()
    obs = counts @ D
    theta = np.zeros(2)

    def value(th: np.ndarray) -> tuple[float, np.ndarray]:
        log_q = _log_arcs(codes, th)
        return _row_loglik(counts, log_q), np.exp(log_q)

    cur, q = value(theta)
    for _ in range(100):
        mean = q @ D
        grad = obs - n * mean
        cov = (D - mean).T @ ((D - mean) * q[:, None])
        step = np.linalg.pinv(n * cov, rcond=1e-12) @ grad
        if not np.all(np.isfinite(step)) or np.abs(grad).max() <= 1e-12 * max(n, 1.0):
            break
        t = 1.0
        while t > 1e-10:
            new, q_new = value(theta + t * step)
            if new >= cur - 1e-15 * abs(cur):
                break
            t *= 0.5
        else:
            break
        theta, cur, q = theta + t * step, new, q_new
        if np.abs(t * step).max() < 1e-13:
            break
    theta = np.clip(theta, -700.0, 700.0)
    return float(_sigmoid(theta[0])), float(_sigmoid(theta[1]))


def _floored_factored_row(
    codes: np.ndarray, counts: np.ndarray, floor: float, start: tuple[float, float]
) -> tuple[float, float]:
    """ML ``(p_a, p_v)`` of a factored row subject to every arc probability ``>= floor``.

    ``L(p_a, p_v)`` is concave in the natural parameters and each constraint
    ``log a_k >= log floor`` (linear minus the convex ``log Z``) is convex there, so the
    problem is convex: SLSQP from a feasible point finds its optimum.
    """
    from scipy.optimize import minimize

    lf = np.log(floor)

    def log_arcs(th: np.ndarray) -> np.ndarray:
        return _log_arcs(codes, th)

    # The objective per unit count: SLSQP's tolerances and line search are absolute, so raw
    # counts of 1e6 and more (or 1e-12) stopped it at its start, the uniform row, far from the
    # optimum (tests/dbn/test_mstep_extremes.py).
    weights = counts / counts.sum()

    def neg(th: np.ndarray) -> float:
        return -_row_loglik(weights, log_arcs(th))

    cons = [{"type": "ineq", "fun": lambda th: log_arcs(th) - lf}]
    x0 = np.log(np.clip(start, 1e-3, 1 - 1e-3)) - np.log1p(-np.clip(start, 1e-3, 1 - 1e-3))
    if np.any(log_arcs(x0) < lf):
        x0 = np.zeros(2)  # p_a = p_v = 1/2: every arc >= 1/4 > floor
    res = minimize(neg, x0, method="SLSQP", constraints=cons,
                   options={"ftol": 1e-15, "maxiter": 500})
    th = res.x if np.all(log_arcs(res.x) >= lf - 1e-9) else x0
    return float(_sigmoid(th[0])), float(_sigmoid(th[1]))


def chmm_row_mstep(
    codes: np.ndarray, counts: np.ndarray, floor: float = 0.0
) -> tuple[np.ndarray, float, float]:
    """Exact M-step of one C-HMM transition row (Eq. 7): arc probabilities and ``p_a, p_v``.

    Maximises ``sum_k c_k log a(d_k | j)`` over ``a = f_a f_v / Z_j`` with every arc
    ``>= floor``.  ``codes`` are the arcs' step codes ``2 d_a + d_v`` (distinct), ``counts``
    their expected counts (total > 0).  Closed forms per arc set (derivation in docs/dbn.md):

    * ``{00, 01, 10, 11}``: ``Z = 1``; the marginals ``p_a = (c10 + c11) / n`` and
      ``p_v = (c01 + c11) / n``.
    * ``{00, 01, 11}`` (and the mirror ``{00, 10, 11}``): two free ratios
      ``a01 / a00 = p_v / (1 - p_v)`` and ``a11 / a01 = p_a / (1 - p_a)``, so any distribution
      over the three arcs is a C-HMM row: the (floored) normalised counts ``q``, and
      ``p_v = q01 / (q00 + q01)``, ``p_a = q11 / (q01 + q11)``.
    * ``{00, 01}`` (``{00, 10}``): one free ratio: ``q`` again; ``p_v = q01``, and ``p_a = 0``
      (the audio chain cannot advance; ``p_a`` cancels in ``Z``).
    * ``{00, 11}`` (the exit row; every row at asynchrony 0): only
      ``a11 / a00 = p_a p_v / ((1 - p_a)(1 - p_v))`` is identified: ``q`` again, and the
      symmetric solution ``p_a = p_v = r / (1 + r)``, ``r = sqrt(q11 / q00)``.
    * any other arc set: damped Newton to the optimum (:func:`_newton_row`).

    Where the floor binds on a product row, the convex constrained problem is solved
    numerically (:func:`_floored_factored_row`).
    """
    codes = np.asarray(codes, dtype=np.int64)
    counts = np.maximum(np.asarray(counts, dtype=np.float64), 0.0)
    kinds = frozenset(int(c) for c in codes)
    n = counts.sum()
    ix = {int(c): i for i, c in enumerate(codes)}

    def free_row() -> np.ndarray:
        return floored_normalise(counts, np.zeros(codes.size, dtype=np.int64), 1, floor)

    def ratio(num: float, den: float) -> float:
        return num / (num + den) if num + den > 0 else 0.5

    if kinds == {_STAY, _V, _A, _BOTH}:
        pa = (counts[ix[_A]] + counts[ix[_BOTH]]) / n
        pv = (counts[ix[_V]] + counts[ix[_BOTH]]) / n
        q = loglinear_row_probs(codes, pa, pv)
        if floor > 0 and q.min() < floor:
            pa, pv = _floored_factored_row(codes, counts, floor, (pa, pv))
            q = loglinear_row_probs(codes, pa, pv)
        return q, float(pa), float(pv)
    if kinds in ({_STAY, _V, _BOTH}, {_STAY, _A, _BOTH}, {_STAY, _V}, {_STAY, _A},
                 {_STAY, _BOTH}):
        q = free_row()
        g = {c: q[i] for c, i in ix.items()}
        if kinds == {_STAY, _V, _BOTH}:
            return q, ratio(g[_BOTH], g[_V]), ratio(g[_V], g[_STAY])
        if kinds == {_STAY, _A, _BOTH}:
            return q, ratio(g[_A], g[_STAY]), ratio(g[_BOTH], g[_A])
        if kinds == {_STAY, _V}:
            return q, 0.0, ratio(g[_V], g[_STAY])
        if kinds == {_STAY, _A}:
            return q, ratio(g[_A], g[_STAY]), 0.0
        r = np.sqrt(g[_BOTH] / g[_STAY]) if g[_STAY] > 0 else np.inf
        p = 1.0 if not np.isfinite(r) else r / (1.0 + r)
        return q, float(p), float(p)
    pa, pv = _newton_row(codes, counts)
    q = loglinear_row_probs(codes, pa, pv)
    if floor > 0 and q.min() < floor:
        pa, pv = _floored_factored_row(codes, counts, floor, (pa, pv))
        q = loglinear_row_probs(codes, pa, pv)
    return q, pa, pv


def arc_codes(topology: Topology) -> np.ndarray:
    """Step code ``2 d_a + d_v`` of every arc, shape (n_arcs,)."""
    return topology.arc_steps[:, 0] * 2 + topology.arc_steps[:, 1]


def chmm_transition_mstep(
    topology: Topology, counts: np.ndarray, floor: float, prev_arc_p: np.ndarray,
    prev_pa: np.ndarray, prev_pv: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Exact C-HMM M-step of every row: ``(P, n_arcs)`` counts -> ``arc_p, pa, pv, total``.

    Rows with no expected visit keep their previous arcs and step probabilities (they do not
    enter the likelihood).  ``pa``, ``pv`` (P, K) are the chain-step probabilities that
    reproduce ``arc_p`` through :func:`factored_arc_probs` (``floor = 0``); ``total`` (P, K)
    the expected visits of each source state.
    """
    counts = np.atleast_2d(np.asarray(counts, dtype=np.float64))
    P = counts.shape[0]
    K = topology.n_states
    src = topology.arcs[:, 0]
    codes = arc_codes(topology)
    arc_p = np.array(prev_arc_p, dtype=np.float64, copy=True).reshape(P, -1)
    pa = np.array(np.broadcast_to(prev_pa, (P, K)), dtype=np.float64)
    pv = np.array(np.broadcast_to(prev_pv, (P, K)), dtype=np.float64)
    total = np.zeros((P, K))
    rows = [np.flatnonzero(src == j) for j in range(K)]
    for p in range(P):
        for j, sel in enumerate(rows):
            c = np.maximum(counts[p, sel], 0.0)
            total[p, j] = c.sum()
            if total[p, j] <= 0:
                continue
            arc_p[p, sel], pa[p, j], pv[p, j] = chmm_row_mstep(codes[sel], c, floor)
    return arc_p, pa, pv, total


# ---------------------------------------------------------------------------------------------
# Results
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class DecodeResult:
    """A decoded joint-state sequence.

    Attributes
    ----------
    joint_state : ndarray of int, shape (T,)
        Sentence joint-state index per frame (``position * K + k``).
    phone_index : ndarray of int, shape (T,)
        Position in the phone sequence per frame.
    audio_state, visual_state : ndarray of int, shape (T,)
        Chain states ``i_a``, ``i_v`` within the phone per frame.
    log_prob : float
        Log probability of the path (Viterbi) or of the observation (causal decoder).
    phones : tuple of str
        The phone sequence decoded against.
    """

    joint_state: np.ndarray
    phone_index: np.ndarray
    audio_state: np.ndarray
    visual_state: np.ndarray
    log_prob: float
    phones: tuple[str, ...]

    def segments(self) -> list[tuple[str, int, int]]:
        """``(phone, start, end_exclusive)`` runs of :attr:`phone_index`."""
        pi = self.phone_index
        cuts = np.flatnonzero(np.diff(pi)) + 1
        starts = np.concatenate([[0], cuts])
        ends = np.concatenate([cuts, [pi.size]])
        return [(self.phones[pi[s]], int(s), int(e)) for s, e in zip(starts, ends, strict=True)]


@dataclass(frozen=True)
class PosteriorResult:
    """Joint-state posteriors of an utterance.

    Attributes
    ----------
    gamma : ndarray of shape (T, S)
        ``p(q_t = s | O)``; rows sum to one.
    log_prob : float
        ``log p(O)`` of the observations used (audio only or audio + visual).
    phone_index, audio_state, visual_state : ndarray of int, shape (S,)
        What each sentence joint state is.
    visual_means : ndarray of shape (S, D_v)
        Visual Gaussian mean of each sentence joint state; ``gamma @ visual_means`` is the
        posterior-mean visual trajectory ``E[mu_v(q_t) | O]`` (T, D_v).
    """

    gamma: np.ndarray
    log_prob: float
    phone_index: np.ndarray
    audio_state: np.ndarray
    visual_state: np.ndarray
    visual_means: np.ndarray

    def visual_mean_trajectory(self) -> np.ndarray:
        """``E[mu_v(q_t) | O]`` of shape (T, D_v)."""
        return self.gamma @ self.visual_means


# ---------------------------------------------------------------------------------------------
# The trained model set
# ---------------------------------------------------------------------------------------------


#: Sentence models (and their numeric arrays) kept per model set: a corpus's worth (the
#: paper's 320 sentences; 256 made every decode of a 320-sentence loop rebuild its sentence).
_SENTENCE_CACHE = 1024
#: ... and at most this many bytes of arrays in each of the three caches: the built-in
#: corpus's 320 sentences take 3.5 MB (structures), 2.7 MB (arc arrays) and 9.4 MB (Gaussian
#: columns), but one 111 s item 0.42 and 0.35 MB in the first two (before its lazily computed
#: arrays), so 1024 distinct long items held about a gigabyte.
_SENTENCE_CACHE_BYTES = 64 << 20


class _SentenceCache(dict):
    """Per-sentence values of a model set, emptied before an entry would make it hold more than
    ``_SENTENCE_CACHE`` entries or ``_SENTENCE_CACHE_BYTES`` bytes of the arrays its entries
    own (:func:`_owned_bytes`; ``nbytes``).

    An entry may compute arrays on first use after it was stored (a :class:`SentenceArrays`'
    logarithms, about as large again): the newest entry's bytes are counted again when the next
    one arrives, by when the decode that stored it has used it, so ``nbytes`` is exact but for
    what the newest entry has computed since (``last``: its key and counted bytes)."""

    def __init__(self) -> None:
        super().__init__()
        self.nbytes = 0
        self.last: tuple[Any, int] | None = None

    def put(self, key: Any, value: Any) -> Any:
        if self.last is not None:
            prev, counted = self.last
            self.nbytes += _owned_bytes(self[prev]) - counted
        n = _owned_bytes(value)
        if len(self) >= _SENTENCE_CACHE or self.nbytes + n > _SENTENCE_CACHE_BYTES:
            self.clear()
        self[key] = value
        self.nbytes += n
        self.last = (key, n)
        return value

    def clear(self) -> None:
        super().clear()
        self.nbytes = 0
        self.last = None


def _owned_bytes(value: Any) -> int:
    """Bytes of the numpy arrays that ``value`` (an array, a tuple of them, or an object with
    array fields) holds and owns: views (``flat`` of an arc table) and the arrays of the objects
    its fields refer to (a :class:`SentenceArrays`' sentence) are not counted."""
    if isinstance(value, np.ndarray):
        return value.nbytes if value.base is None else 0
    items = value if isinstance(value, tuple) else vars(value).values()
    return sum(v.nbytes for v in items if isinstance(v, np.ndarray) and v.base is None)


#: Bytes of decode buffers a thread keeps between decodes.  A decode needs about ``T x S``
#: bytes of back-pointers plus ``8 T (S_a + S_v + 2 D_a)`` of tables and features: 0.7 MiB
#: for the longest built-in utterance (4 s), 5.4 MiB for a 13 s item, 123 MiB for 111 s.
#: Up to this size a repeated decode reuses its buffers (fresh ones cost page faults
#: comparable to the recursion); beyond it the largest are released when the decode returns.
DECODE_BUFFERS_KEPT_BYTES = 16 << 20

def _decode_workspace() -> decoding.Workspace:
    """Scratch buffers of :meth:`PhoneDBNSet.decode` (augmented features, emission tables,
    back-pointers), one set per thread: decodes may run in threads that share a model set."""
    return decoding.thread_workspace("decode")


def decode_buffer_bytes() -> int:
    """Bytes of decode buffers the calling thread holds (at most
    :data:`DECODE_BUFFERS_KEPT_BYTES` between decodes)."""
    return decoding.thread_workspace("decode").nbytes


def _fingerprint(*arrays: np.ndarray) -> tuple:
    """Shapes, dtypes and bytes of arrays: equal iff they hold the same numbers.  The model
    set's caches are keyed by it (its arrays are mutable, and rebinding them is allowed too);
    comparing bytes costs about a microsecond per array, a hash ten."""
    return tuple((a.shape, a.dtype, a.tobytes()) for a in arrays)  # tobytes: C order


def _as_frames(name: str, X: Any, dim: int, check_finite: bool = True) -> np.ndarray:
    """``X`` as (T, dim) float64 frames; ParameterError naming the stream and the problem.
    ``check_finite=False``: the caller checks finiteness (:func:`_augmented`)."""
    X = np.asarray(X)
    if X.ndim != 2 or X.shape[1] != dim:
        raise ParameterError(f"{name} must have shape (T, {dim}); got {X.shape}")
    if X.dtype.kind not in "fiu":  # floating or integer (np.issubdtype, ten times cheaper)
        raise ParameterError(f"{name} must be numeric; got dtype {X.dtype}")
    X = X.astype(np.float64, copy=False)
    if check_finite and not kernels.all_finite(X):
        raise ParameterError(f"{name} contains NaN or infinite values")
    return X


def _augmented(name: str, X: np.ndarray, ws: decoding.Workspace | None) -> np.ndarray:
    """``[X*X, X]`` (T, 2D) (in the workspace buffer ``name`` if ``ws``), checking in the same
    pass that the frames are finite (the check :func:`_as_frames` was told to skip)."""
    T, D = X.shape
    out = np.empty((T, 2 * D)) if ws is None else ws.get(name, (T, 2 * D))
    if not augment_checked(X, out):
        raise ParameterError(f"{'audio' if name == 'xa' else 'visual'} contains NaN or infinite"
                             " values")
    return out


@dataclass(eq=False)
class PhoneDBNSet:
    """A set of trained phone DBNs of one kind (the result of :func:`~talkface.dbn.fit_dbn`).

    Attributes
    ----------
    config : DBNConfig
    phones : tuple of str
        The model's phone set; index ``p`` in every array.
    means_a, vars_a : ndarray of shape (P, N_a, D_a)
        Audio chain Gaussians.
    means_v, vars_v : ndarray of shape (P, N_v, D_v)
        Visual chain Gaussians.
    arc_p : ndarray of shape (P, n_arcs)
        Joint transition probability of every allowed arc (``topology.arcs``), exit included.
    step_a, step_v : ndarray of shape (P, K)
        Factored kinds: the per-chain advance probabilities given the previous joint state
        (NaN for ``phmm``).
    chain_a, chain_v : ndarray of shape (P, N_a), (P, N_v)
        ``ihmm``: advance / exit probabilities of the separately trained chain HMMs (NaN else).
    meta : dict
        Training report: back-off records, tokens per phone, log-likelihood history.
    """

    config: DBNConfig
    phones: tuple[str, ...]
    means_a: np.ndarray
    vars_a: np.ndarray
    means_v: np.ndarray
    vars_v: np.ndarray
    arc_p: np.ndarray
    step_a: np.ndarray
    step_v: np.ndarray
    chain_a: np.ndarray
    chain_v: np.ndarray
    meta: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.phones = tuple(self.phones)
        self._index = {p: i for i, p in enumerate(self.phones)}
        self._cache = _SentenceCache()  # phone key -> SentenceModel
        self._arcs_cache = _SentenceCache()  # (phone key, free_end) -> SentenceArrays
        self._arcs_stamp: tuple | None = None
        self._gauss_stamp: tuple | None = None
        self._gauss_cache = _SentenceCache()  # phone key -> the sentence's Gaussian columns
        self._gauss_full: tuple[np.ndarray, ...] = ()

    # -- structure ---------------------------------------------------------------------------
    @property
    def kind(self) -> str:
        return self.config.kind

    @property
    def topology(self) -> Topology:
        return self.config.topology

    @property
    def dims(self) -> tuple[int, int]:
        """``(D_a, D_v)``."""
        return int(self.means_a.shape[2]), int(self.means_v.shape[2])

    def phone_ids(self, phones: Sequence[str]) -> np.ndarray:
        """Model indices of ``phones``.

        Raises
        ------
        ParameterError
            Listing every label not in the model's phone set (and the phone set).
        """
        if isinstance(phones, str) or len(phones) == 0:
            raise ParameterError("phones must be a non-empty sequence of phone labels")
        unknown = sorted({p for p in phones if p not in self._index})
        if unknown:
            raise ParameterError(
                f"unknown phone label(s) {', '.join(map(repr, unknown))}; the model's phone set"
                f" is {' '.join(self.phones)}"
            )
        return np.array([self._index[p] for p in phones], dtype=np.int64)

    def sentence(self, phones: Sequence[str]) -> SentenceModel:
        """The sentence model (structure) of a phone sequence."""
        return self._sentence(self._key(phones))

    def _key(self, phones: Sequence[str]) -> tuple[int, ...]:
        """:meth:`phone_ids` as a tuple (the caches' key); its checks and messages apply."""
        if not isinstance(phones, str):
            try:
                key = tuple(map(self._index.__getitem__, phones))
            except (KeyError, TypeError):
                key = ()
            if key:
                return key
        return tuple(self.phone_ids(phones).tolist())

    def _sentence(self, key: tuple[int, ...]) -> SentenceModel:
        sen = self._cache.get(key)
        if sen is None:
            sen = self._cache.put(key, build_sentence(self.topology,
                                                      np.array(key, dtype=np.int64)))
        return sen

    def sentence_arrays(
        self, phones: Sequence[str], *, free_end: bool = False
    ) -> decoding.SentenceArrays:
        """Numeric sentence model of a phone sequence.

        Cached, keyed by the phone sequence; the cache is dropped whenever :attr:`arc_p`
        changed since it was filled (the array is mutable, and rebinding it is allowed too).
        """
        return self._sentence_arrays(self._key(phones), free_end)

    def _sentence_arrays(self, key: tuple[int, ...], free_end: bool) -> decoding.SentenceArrays:
        stamp = _fingerprint(self.arc_p)
        if stamp != self._arcs_stamp:
            self._arcs_cache.clear()
            self._arcs_stamp = stamp
        sa = self._arcs_cache.get((key, free_end))
        if sa is None:
            sa = self._arcs_cache.put((key, free_end), decoding.sentence_arrays(
                self._sentence(key), self.arc_p, free_end=free_end))
        return sa

    def _sentence_gaussians(
        self, sen: SentenceModel, key: tuple[int, ...] | None = None
    ) -> tuple[np.ndarray, ...]:
        """``(Wa, ca, Wv, cv)``: the columns of :func:`~talkface.dbn.emissions.gaussian_table`
        of a sentence's chain states, C-contiguous (the fast operand of
        :func:`~talkface.dbn.emissions.chain_tables`).  Cached per sentence; the cache is
        dropped whenever a mean or variance changed."""
        stamp = _fingerprint(self.means_a, self.vars_a, self.means_v, self.vars_v)
        if stamp != self._gauss_stamp:
            self._gauss_cache.clear()
            self._gauss_full = (*gaussian_table(self.means_a, self.vars_a),
                                *gaussian_table(self.means_v, self.vars_v))
            self._gauss_stamp = stamp
        key = tuple(sen.phone_ids.tolist()) if key is None else key
        tables = self._gauss_cache.get(key)
        if tables is None:
            Wa, ca, Wv, cv = self._gauss_full
            a, v = sen.audio_states, sen.visual_states
            tables = self._gauss_cache.put(key, (np.ascontiguousarray(Wa[:, a]), ca[a],
                                                 np.ascontiguousarray(Wv[:, v]), cv[v]))
        return tables

    def emission_tables(
        self, sen: SentenceModel, audio: np.ndarray | None, visual: np.ndarray | None
    ) -> tuple[np.ndarray, np.ndarray]:
        """Stream-weighted chain-state log-likelihoods ``(T, Sa), (T, Sv)`` of an utterance.

        A missing stream (``None``) or a zero stream weight contributes a factor of one (zeros).
        """
        return self._emission_tables(sen, audio, visual, None)

    def _emission_tables(
        self, sen: SentenceModel, audio: np.ndarray | None, visual: np.ndarray | None,
        ws: decoding.Workspace | None, key: tuple[int, ...] | None = None,
    ) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`emission_tables`, in the buffers of ``ws`` when it is given (views valid
        until its next use); ``key``: the sentence's phone key if the caller has it."""
        Da, Dv = self.dims
        wa, wv = self.config.stream_weights
        T = None
        if audio is not None:
            audio = _as_frames("audio", audio, Da, check_finite=wa == 0.0)
            T = audio.shape[0]
        if visual is not None:
            visual = _as_frames("visual", visual, Dv, check_finite=wv == 0.0)
            if T is not None and visual.shape[0] != T:
                raise ParameterError(
                    f"audio and visual must have the same number of frames; got {T} and"
                    f" {visual.shape[0]}"
                )
            T = visual.shape[0]
        if T is None:
            raise ParameterError("at least one of audio and visual is needed")
        if T == 0:
            raise ParameterError("the utterance has no frames")
        xa = None if audio is None or wa == 0.0 else _augmented("xa", audio, ws)
        xv = None if visual is None or wv == 0.0 else _augmented("xv", visual, ws)
        return chain_tables(xa, xv, self._sentence_gaussians(sen, key), wa, wv, T, ws)

    def _check_feasible(self, sen: SentenceModel, T: int) -> None:
        if T < sen.min_duration:
            raise ParameterError(
                f"the utterance has {T} frames but its {sen.phone_ids.size} phones need at least"
                f" {sen.min_duration} ({self.topology.min_duration} per phone)"
            )

    def _result(
        self, sen: SentenceModel, path: np.ndarray, lp: float, phones: Sequence[str]
    ) -> DecodeResult:
        a_of, v_of = _chain_states(self.topology, sen.n_states)
        return DecodeResult(
            joint_state=path, phone_index=sen.position.take(path), audio_state=a_of.take(path),
            visual_state=v_of.take(path), log_prob=lp, phones=tuple(phones),
        )

    # -- inference ---------------------------------------------------------------------------
    def decode_audio_only(self, audio: np.ndarray, phones: Sequence[str]) -> DecodeResult:
        """Viterbi over the sentence model's joint states with the audio factor only (Eq. 12-13).

        Parameters
        ----------
        audio : ndarray of shape (T, D_a)
        phones : sequence of str
            The utterance's phone sequence (pauses included as their own labels).

        Returns
        -------
        DecodeResult
            The joint path, hence the visual state path (``visual_state``) per frame.
        """
        return self.decode(audio, phones, visual=None)

    def decode(
        self, audio: np.ndarray | None, phones: Sequence[str], visual: np.ndarray | None = None
    ) -> DecodeResult:
        """Viterbi path using the streams given (audio + visual when ``visual`` is passed)."""
        key = self._key(phones)
        sen = self._sentence(key)
        sa = self._sentence_arrays(key, False)
        ws = _decode_workspace()
        try:
            la, lv = self._emission_tables(sen, audio, visual, ws, key)
            self._check_feasible(sen, la.shape[0])
            path, lp = decoding.viterbi_path(sa, la, lv, workspace=ws)
        finally:  # a long item's buffers are not kept for the thread's lifetime
            ws.release(DECODE_BUFFERS_KEPT_BYTES)
        return self._result(sen, path, lp, phones)

    def decode_causal(self, audio: np.ndarray, phones: Sequence[str]) -> DecodeResult:
        """Eq. 12 literally: per frame, the argmax of the partial (audio-only) forward probability.

        The state sequence is causal but need not be a path of the model.  ``log_prob`` is the
        audio-only log-likelihood.
        """
        sen = self.sentence(phones)
        sa = self.sentence_arrays(phones)
        la, lv = self.emission_tables(sen, audio, None)
        self._check_feasible(sen, la.shape[0])
        path, lp = decoding.causal_path(sa, la, lv)
        if not np.isfinite(lp):
            raise DataError(None, "the utterance has probability zero under its sentence model")
        return self._result(sen, path, lp, phones)

    def posteriors(
        self, audio: np.ndarray | None, phones: Sequence[str], visual: np.ndarray | None = None
    ) -> PosteriorResult:
        """Forward-backward joint-state posteriors ``(T, S)``; audio only unless ``visual``."""
        sen = self.sentence(phones)
        sa = self.sentence_arrays(phones)
        la, lv = self.emission_tables(sen, audio, visual)
        self._check_feasible(sen, la.shape[0])
        res = decoding.forward_backward(sa, la, lv, store_gamma=True)
        if res.gamma is None:
            raise DataError(None, "the utterance has probability zero under its sentence model")
        st = sen.local_states()
        Dv = self.dims[1]
        vm = self.means_v.reshape(-1, Dv)[sen.phone_ids[sen.position] * self.topology.n_visual
                                          + st[:, 1]]
        return PosteriorResult(res.gamma, res.log_prob, sen.position, st[:, 0], st[:, 1], vm)

    def log_likelihood(
        self, audio: np.ndarray | None, phones: Sequence[str], visual: np.ndarray | None = None
    ) -> float:
        """``log p(O)`` of an utterance under its sentence model (audio only unless ``visual``)."""
        sen = self.sentence(phones)
        sa = self.sentence_arrays(phones)
        la, lv = self.emission_tables(sen, audio, visual)
        if la.shape[0] < sen.min_duration:
            return -np.inf
        return decoding.log_likelihood(sa, la, lv)

    def forced_align(self, audio: np.ndarray, phones: Sequence[str]) -> list[tuple[str, int, int]]:
        """Phone boundaries from audio alone: ``[(phone, start, end_exclusive), ...]``."""
        return self.decode_audio_only(audio, phones).segments()

    def visual_mean_path(self, result: DecodeResult) -> np.ndarray:
        """Visual Gaussian mean of the decoded state at every frame, shape (T, D_v).

        The piecewise-constant trajectory behind the synthesis knots (Sec. 2.3): the means of
        the inferred visual states, which the synthesis places at segment midpoints.
        """
        ids = self.phone_ids(result.phones)
        return self.means_v[ids[result.phone_index], result.visual_state]

    def visual_means(self, phone: str) -> np.ndarray:
        """Visual chain state means of ``phone``, shape (N_v, D_v)."""
        return self.means_v[self.phone_ids([phone])[0]].copy()

    def audio_means(self, phone: str) -> np.ndarray:
        """Audio chain state means of ``phone``, shape (N_a, D_a)."""
        return self.means_a[self.phone_ids([phone])[0]].copy()

    def transition_matrix(self, phone: str) -> np.ndarray:
        """Dense joint transition matrix of ``phone``, shape (K, K + 1) (last column: exit)."""
        p = self.phone_ids([phone])[0]
        K = self.topology.n_states
        A = np.zeros((K, K + 1))
        A[self.topology.arcs[:, 0], self.topology.arcs[:, 1]] = self.arc_p[p]
        return A

    # -- persistence -------------------------------------------------------------------------
    _ARRAYS = ("means_a", "vars_a", "means_v", "vars_v", "arc_p", "step_a", "step_v",
               "chain_a", "chain_v")

    def save(self, path: str | Path) -> Path:
        """Write the model set (npz + versioned JSON header; no pickle)."""
        meta = {"config": self.config.to_dict(), "phones": list(self.phones), "training": self.meta}
        return save_artifact(path, kind=MODEL_KIND, version=FORMAT_VERSION,
                             arrays={n: getattr(self, n) for n in self._ARRAYS}, meta=meta)

    @classmethod
    def load(cls, path: str | Path) -> PhoneDBNSet:
        """Read a model set written by :meth:`save`.

        Raises
        ------
        ModelFormatError
            Another format version, a modified or truncated file, or arrays inconsistent with the
            stored configuration.
        """
        arrays, meta = load_artifact(path, kind=MODEL_KIND, versions=FORMAT_VERSION)
        try:
            config = DBNConfig.from_dict(meta["config"])
            phones = tuple(meta["phones"])
        except (KeyError, TypeError, ParameterError) as exc:
            raise ModelFormatError(path, f"bad model metadata ({exc})") from None
        topo = config.topology
        P = len(phones)
        missing = set(cls._ARRAYS) - set(arrays)
        if missing:
            raise ModelFormatError(path, f"missing arrays {sorted(missing)}")
        Na, Nv, K = topo.n_audio, topo.n_visual, topo.n_states
        Da = arrays["means_a"].shape[-1]
        Dv = arrays["means_v"].shape[-1]
        expect = {"means_a": (P, Na, Da), "vars_a": (P, Na, Da), "means_v": (P, Nv, Dv),
                  "vars_v": (P, Nv, Dv), "arc_p": (P, topo.n_arcs), "step_a": (P, K),
                  "step_v": (P, K), "chain_a": (P, Na), "chain_v": (P, Nv)}
        for n, shp in expect.items():
            if arrays[n].shape != shp:
                raise ModelFormatError(path, f"array {n!r} has shape {arrays[n].shape}, "
                                             f"expected {shp}")
        return cls(config=config, phones=phones, meta=meta.get("training", {}),
                   **{n: np.asarray(arrays[n], dtype=np.float64) for n in cls._ARRAYS})
