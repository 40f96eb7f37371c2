"""numba kernels over banded joint-state models: forward-backward, Viterbi, causal decoding.

Every kernel works on a *predecessor table*: joint state ``s`` has at most ``W`` predecessors
``pred[s, w]`` with transition probability ``pred_p[s, w]`` (``0`` / ``-inf`` in empty slots),
and emissions are passed *per chain state*: ``la`` (T, Sa) and ``lv`` (T, Sv), the (stream
weighted) log-likelihoods of the audio and visual chain states, with ``acol[s]`` / ``vcol[s]``
the columns of joint state ``s`` (Eq. 9: ``log b_t(s) = la[t, acol[s]] + lv[t, vcol[s]]``).  The
joint emission is never materialised in log form: the scaled kernels exponentiate the Sa + Sv
chain-state values once per frame (shifted by their per-frame maxima) and multiply the two
factors per joint state.

The forward-backward recursion runs in the scaled linear domain (alpha normalised every frame);
if a frame's normaliser falls below ``_TINY`` (all reachable joint states far below the
per-frame maxima of the chain tables), that frame is recomputed with the log values and an
exact shift, so the result stays exact; if no reachable state remains at all the kernel reports
failure and the caller falls back to :func:`fb_log`, the log-domain implementation.

Public API (all arrays float64 / int64, C-contiguous)
----------
forward_scaled        alpha-hat (T, S), scaled emissions (T, S), normalisers (T,) -> log p(O)
backward_accumulate   gamma, chain-state occupancies and expected arc counts from forward output
forward_log           log-domain forward pass (causal decoding fallback)
fb_log                the same in the log domain (slow, robust fallback and cross-check)
viterbi               best joint-state path and its log probability
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

_TINY = 1e-200  # below this a frame's normaliser is recomputed from the log values
_MAX_EXP = 700.0  # exp() argument cap in the recomputed frames (exp(709) overflows)


@njit(cache=True, nogil=True)
def forward_scaled(la, lv, acol, vcol, pred, pred_p, start_p, alpha, B, c, shift):
    """Scaled forward pass.  ``(T, Sa), (T, Sv) -> alpha-hat (T, S)``.

    Writes ``alpha[t] = p(q_t | O_1..t)`` (rows sum to 1), ``B[t, s]`` the emission of joint state
    ``s`` divided by ``exp(shift[t])``, and ``c[t]`` the normaliser, so that
    ``log p(O_1..T, q_T) = sum_t log c[t] + shift[t] + log alpha[T-1]``.

    Returns
    -------
    ok : bool
        False when some frame has no reachable joint state in floating point (the caller falls
        back to the log-domain kernel, which tells true impossibility from underflow).
    """
    T, S = alpha.shape
    W = pred.shape[1]
    Sa = la.shape[1]
    Sv = lv.shape[1]
    ea = np.empty(Sa)
    ev = np.empty(Sv)
    pre = np.empty(S)
    for t in range(T):
        ma = -np.inf
        for k in range(Sa):
            if la[t, k] > ma:
                ma = la[t, k]
        mv = -np.inf
        for k in range(Sv):
            if lv[t, k] > mv:
                mv = lv[t, k]
        if not (np.isfinite(ma) and np.isfinite(mv)):
            return False
        for k in range(Sa):
            ea[k] = math.exp(la[t, k] - ma)
        for k in range(Sv):
            ev[k] = math.exp(lv[t, k] - mv)
        if t == 0:
            for s in range(S):
                pre[s] = start_p[s]
        else:
            for s in range(S):
                acc = 0.0
                for w in range(W):
                    acc += alpha[t - 1, pred[s, w]] * pred_p[s, w]
                pre[s] = acc
        tot = 0.0
        for s in range(S):
            b = ea[acol[s]] * ev[vcol[s]]
            B[t, s] = b
            a = b * pre[s]
            alpha[t, s] = a
            tot += a
        sh = ma + mv
        if tot < _TINY:
            # Exact recomputation of this frame: shift by the best reachable joint state.
            m = -np.inf
            for s in range(S):
                if pre[s] > 0.0:
                    v = math.log(pre[s]) + la[t, acol[s]] + lv[t, vcol[s]]
                    if v > m:
                        m = v
            if not np.isfinite(m):
                return False
            tot = 0.0
            for s in range(S):
                if pre[s] > 0.0:
                    e = la[t, acol[s]] + lv[t, vcol[s]] - m
                    b = math.exp(min(e, _MAX_EXP))
                    B[t, s] = b
                    a = b * pre[s]
                    alpha[t, s] = a
                    tot += a
                else:
                    B[t, s] = 0.0
                    alpha[t, s] = 0.0
            sh = m
        inv = 1.0 / tot
        for s in range(S):
            alpha[t, s] *= inv
        c[t] = tot
        shift[t] = sh
    return True


@njit(cache=True, nogil=True)
def backward_accumulate(
    B, c, alpha, pred, pred_p, parc, final_p, final_arc, acol, vcol,
    gamma, occ_a, occ_v, arc_counts, store_gamma, accumulate,
):
    """Scaled backward pass fused with the E-step accumulation.

    Uses the output of :func:`forward_scaled`.  Adds the state posteriors to ``occ_a[t, acol[s]]``
    and ``occ_v[t, vcol[s]]`` and the expected arc counts ``sum_t xi_t`` to
    ``arc_counts[parc[s, w]]`` (and the final weight's count to ``arc_counts[final_arc]`` when
    ``final_arc >= 0``) if ``accumulate``; writes ``gamma`` (T, S) if ``store_gamma``.

    Returns
    -------
    log_cf : float
        ``log sum_s alpha[T-1, s] final_p[s]``, the final term of ``log p(O)``.
    """
    T, S = alpha.shape
    W = pred.shape[1]
    beta = np.empty(S)
    nb = np.empty(S)
    cf = 0.0
    for s in range(S):
        cf += alpha[T - 1, s] * final_p[s]
    if cf <= 0.0:
        return -np.inf
    for s in range(S):
        beta[s] = final_p[s] / cf
    if accumulate and final_arc >= 0:
        fin = 0.0
        for s in range(S):
            if final_p[s] > 0.0:
                fin += alpha[T - 1, s] * beta[s]
        arc_counts[final_arc] += fin
    for t in range(T - 1, -1, -1):
        for s in range(S):
            g = alpha[t, s] * beta[s]
            if store_gamma:
                gamma[t, s] = g
            if accumulate:
                occ_a[t, acol[s]] += g
                occ_v[t, vcol[s]] += g
        if t == 0:
            break
        for s in range(S):
            nb[s] = 0.0
        inv = 1.0 / c[t]
        for i in range(S):
            g = B[t, i] * beta[i] * inv
            if g == 0.0:
                continue
            for w in range(W):
                p = pred_p[i, w]
                if p == 0.0:
                    continue
                j = pred[i, w]
                term = p * g
                nb[j] += term
                if accumulate:
                    arc_counts[parc[i, w]] += alpha[t - 1, j] * term
        for s in range(S):
            beta[s] = nb[s]
    return math.log(cf)


@njit(cache=True, nogil=True)
def _logaddexp(a, b):
    if a == -np.inf:
        return b
    if b == -np.inf:
        return a
    if a > b:
        return a + math.log1p(math.exp(b - a))
    return b + math.log1p(math.exp(a - b))


@njit(cache=True, nogil=True)
def forward_log(la, lv, acol, vcol, pred, pred_lp, start_lp, lalpha):
    """Log-domain forward pass: ``lalpha[t, s] = log p(O_1..t, q_t = s)``.  ``-> (T, S)``."""
    T = la.shape[0]
    S = pred.shape[0]
    W = pred.shape[1]
    for s in range(S):
        lalpha[0, s] = start_lp[s] + la[0, acol[s]] + lv[0, vcol[s]]
    for t in range(1, T):
        for s in range(S):
            acc = -np.inf
            for w in range(W):
                acc = _logaddexp(acc, lalpha[t - 1, pred[s, w]] + pred_lp[s, w])
            lalpha[t, s] = acc + la[t, acol[s]] + lv[t, vcol[s]]


@njit(cache=True, nogil=True)
def fb_log(
    la, lv, acol, vcol, pred, pred_lp, parc, start_lp, final_lp, final_arc,
    gamma, occ_a, occ_v, arc_counts, store_gamma, accumulate,
):
    """Log-domain forward-backward with the same outputs as the scaled pair.

    Slower (a log and an exp per arc) but immune to underflow; used when the scaled kernel
    reports failure, and in the tests as an independent implementation.

    Returns
    -------
    log_prob : float
        ``log p(O)``; ``-inf`` when the observation is impossible under the model.
    """
    T = la.shape[0]
    S = pred.shape[0]
    W = pred.shape[1]
    la_ = np.empty((T, S))
    for t in range(T):
        for s in range(S):
            la_[t, s] = la[t, acol[s]] + lv[t, vcol[s]]
    lalpha = np.empty((T, S))
    forward_log(la, lv, acol, vcol, pred, pred_lp, start_lp, lalpha)
    lp = -np.inf
    for s in range(S):
        lp = _logaddexp(lp, lalpha[T - 1, s] + final_lp[s])
    if lp == -np.inf:
        return lp
    lbeta = np.empty(S)
    nb = np.empty(S)
    for s in range(S):
        lbeta[s] = final_lp[s]
    if accumulate and final_arc >= 0:
        fin = 0.0
        for s in range(S):
            fin += math.exp(lalpha[T - 1, s] + final_lp[s] - lp)
        arc_counts[final_arc] += fin
    for t in range(T - 1, -1, -1):
        for s in range(S):
            g = math.exp(lalpha[t, s] + lbeta[s] - lp)
            if store_gamma:
                gamma[t, s] = g
            if accumulate:
                occ_a[t, acol[s]] += g
                occ_v[t, vcol[s]] += g
        if t == 0:
            break
        for s in range(S):
            nb[s] = -np.inf
        for i in range(S):
            g = la_[t, i] + lbeta[i]
            for w in range(W):
                if pred_lp[i, w] == -np.inf:
                    continue
                j = pred[i, w]
                term = pred_lp[i, w] + g
                nb[j] = _logaddexp(nb[j], term)
                if accumulate:
                    arc_counts[parc[i, w]] += math.exp(lalpha[t - 1, j] + term - lp)
        for s in range(S):
            lbeta[s] = nb[s]
    return lp


@njit(cache=True, nogil=True)
def viterbi(la, lv, acol, vcol, pred, pred_lp, start_lp, final_lp, path):
    """Best joint-state path.  ``(T, Sa), (T, Sv) -> path (T,)``.

    Log domain (max-plus needs no scaling); back-pointers are the slot index (int8).

    Returns
    -------
    log_prob : float
        ``max_q log p(O, q)``; ``-inf`` (and ``path`` filled with -1) if no path exists.
    """
    T = la.shape[0]
    S = pred.shape[0]
    W = pred.shape[1]
    bp = np.zeros((T, S), dtype=np.int8)
    delta = np.empty(S)
    nd = np.empty(S)
    for s in range(S):
        delta[s] = start_lp[s] + la[0, acol[s]] + lv[0, vcol[s]]
    for t in range(1, T):
        for s in range(S):
            best = -np.inf
            arg = 0
            for w in range(W):
                v = delta[pred[s, w]] + pred_lp[s, w]
                if v > best:
                    best = v
                    arg = w
            nd[s] = best + la[t, acol[s]] + lv[t, vcol[s]]
            bp[t, s] = arg
        for s in range(S):
            delta[s] = nd[s]
    best = -np.inf
    arg = -1
    for s in range(S):
        v = delta[s] + final_lp[s]
        if v > best:
            best = v
            arg = s
    if arg < 0 or best == -np.inf:
        for t in range(T):
            path[t] = -1
        return -np.inf
    s = arg
    for t in range(T - 1, -1, -1):
        path[t] = s
        if t > 0:
            s = pred[s, bp[t, s]]
    return best
