"""numba kernels over banded joint-state models: forward-backward, Viterbi, causal decoding.

The fast kernels store transitions by *diagonals*: in a sentence model every arc goes from
``s - d`` to ``s`` for one of a handful of offsets ``d`` (self loop 0, visual step, audio step,
both, the exit into the next phone), so ``dia_p[m, s]`` is the probability of the arc
``s - offsets[m] -> s`` (0 where there is none).  Each recursion step is then a few contiguous
multiply-add sweeps, which vectorise, instead of gathers through a predecessor list.  The
log-domain fallback uses the equivalent *predecessor table* ``pred[s, w]``, ``pred_lp[s, w]``.
Emissions are passed *per chain state*: ``la`` (T, Sa) and ``lv`` (T, Sv), the (stream
weighted) log-likelihoods of the audio and visual chain states, with ``acol[s]`` / ``vcol[s]``
the columns of joint state ``s`` (Eq. 9: ``log b_t(s) = la[t, acol[s]] + lv[t, vcol[s]]``).  The
joint emission is never materialised in log form: the scaled kernels exponentiate the Sa + Sv
chain-state values once per frame (shifted by their per-frame maxima) and multiply the two
factors per joint state.

The forward-backward recursion runs in the scaled linear domain (alpha normalised every frame);
if a frame's normaliser falls below ``_TINY`` (all reachable joint states far below the
per-frame maxima of the chain tables), that frame is recomputed with the log values and an
exact shift; if no reachable state remains at all the kernel reports failure and the caller
falls back to :func:`fb_log`, the log-domain implementation.  Mass below ``_FLUSH`` of a frame's
total is dropped, which loses a path that falls that far behind at one frame and wins later
(one outlier frame suffices): :func:`talkface.dbn.decoding.forward_backward` checks every
scaled answer against exact bounds and recomputes it with :func:`fb_log` where they fail.

Public API (all arrays float64 / int64, C-contiguous)
----------
shifted_tables        per-frame shifted exp of the chain-state tables (numpy)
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
_MAX_EXP = 700.0  # exp() argument cap in recomputed frames (exp(709) overflows)
_FLUSH = 1e-290  # scaled quantities below this are set to zero (no denormal arithmetic)


@njit(cache=True, nogil=True, error_model="numpy")
def forward_scaled(
    la, lv, ea, ev, base, acol, vcol, offsets, dia_p, start_p, alpha, B, c, shift, lo, hi,
):
    """Scaled forward pass over the active window.  ``(T, Sa), (T, Sv) -> alpha-hat (T, S)``.

    ``ea = exp(la - max_k la[:, k])`` and ``ev`` likewise are the per-frame shifted chain-state
    emissions and ``base[t]`` the sum of the two per-frame maxima (see :func:`shifted_tables`;
    numpy's vectorised exp makes them cheaper outside the kernel).  Transitions are in diagonal
    form: ``a(s - offsets[m] -> s) = dia_p[m, s]``.  Writes ``alpha[t] = p(q_t | O_1..t)`` (rows
    sum to 1), ``B[t, s]`` the emission of joint state ``s`` divided by ``exp(shift[t])``, and
    ``c[t]`` the normaliser, so that
    ``log p(O_1..T, q_T) = sum_t log c[t] + shift[t] + log alpha[T-1]``.

    Only the *active window* ``lo[t] <= s <= hi[t]`` (first and last state with non-zero
    alpha) is computed and valid; ``alpha`` and ``B`` are not written outside it.  In a
    left-to-right sentence model the window is a few phones wide (states behind decay below
    ``_FLUSH``, states ahead are not reachable yet), so the work per frame is a fraction of S.

    Returns
    -------
    ok : bool
        False when some frame has no reachable joint state in floating point (the caller falls
        back to the log-domain kernel, which tells true impossibility from underflow).
    """
    T, S = alpha.shape
    M = offsets.size
    dmax = offsets[M - 1]
    pre = np.zeros(S)
    plo = S
    phi = -1
    for s in range(S):
        if start_p[s] > 0.0:
            plo = min(plo, s)
            phi = max(phi, s)
    for t in range(T):
        if not np.isfinite(base[t]):
            return False
        if t == 0:
            wlo, whi = plo, phi
            for s in range(wlo, whi + 1):
                pre[s] = start_p[s]
        else:
            prev = alpha[t - 1]
            wlo = plo
            whi = min(S - 1, phi + dmax)
            # One contiguous multiply-add sweep per diagonal over the window (this vectorises;
            # plain loop counters as indices keep numba from emitting wraparound tests).
            # offsets[0] == 0 (the self loops) initialises the sum.
            row0 = dia_p[0]
            for s in range(wlo, phi + 1):
                pre[s] = row0[s] * prev[s]
            for s in range(phi + 1, whi + 1):
                pre[s] = 0.0
            for m in range(1, M):
                d = offsets[m]
                s0 = plo + d
                s1 = min(phi + d, whi)
                row = dia_p[m]
                for s in range(s0, s1 + 1):
                    pre[s] += row[s] * prev[s - d]
        eat = ea[t]
        evt = ev[t]
        Bt = B[t]
        at = alpha[t]
        tot = 0.0
        for s in range(wlo, whi + 1):
            bb = eat[acol[s]] * evt[vcol[s]]
            Bt[s] = bb
            x = bb * pre[s]
            at[s] = x
            tot += x
        sh = base[t]
        if tot < _TINY:
            # Exact recomputation of this frame: shift by the best reachable joint state.
            mx = -np.inf
            for s in range(wlo, whi + 1):
                if pre[s] > 0.0:
                    v = math.log(pre[s]) + la[t, acol[s]] + lv[t, vcol[s]]
                    if v > mx:
                        mx = v
            if not np.isfinite(mx):
                return False
            tot = 0.0
            for s in range(wlo, whi + 1):
                if pre[s] > 0.0:
                    e = la[t, acol[s]] + lv[t, vcol[s]] - mx
                    bb = math.exp(min(e, _MAX_EXP))
                    Bt[s] = bb
                    x = bb * pre[s]
                    at[s] = x
                    tot += x
                else:
                    Bt[s] = 0.0
                    at[s] = 0.0
            sh = mx
        inv = 1.0 / tot
        nlo = S
        nhi = -1
        for s in range(wlo, whi + 1):
            # Flush mass below _FLUSH to zero: denormal arithmetic is ~100x slower.  Usually
            # such states are decaying out of reach; when one was not (it wins later), the
            # caller's checks catch it and the log domain recomputes the item.
            x = at[s] * inv
            if x > _FLUSH:
                at[s] = x
                nhi = s
            else:
                at[s] = 0.0
        for s in range(wlo, whi + 1):
            if at[s] > 0.0:
                nlo = s
                break
        c[t] = tot
        shift[t] = sh
        lo[t] = nlo
        hi[t] = nhi
        plo, phi = nlo, nhi
    return True


@njit(cache=True, nogil=True, error_model="numpy")
def _shift_rows(x, out, base):
    """``out[t] = x[t] - max x[t]``; adds the row maxima to ``base`` (-inf rows stay -inf)."""
    T, S = x.shape
    for t in range(T):
        r = x[t]
        m = -np.inf
        for k in range(S):
            v = r[k]
            m = v if v > m else m
        o = out[t]
        if np.isfinite(m):
            for k in range(S):
                o[k] = r[k] - m
        else:
            for k in range(S):
                o[k] = 0.0
        base[t] += m


def shifted_tables(la, lv):
    """``(T, Sa), (T, Sv) -> ea, ev, base``: chain-state emissions shifted by per-frame maxima.

    ``ea[t] = exp(la[t] - max la[t])`` (in (0, 1], the best state is 1), likewise ``ev``, and
    ``base[t] = max la[t] + max lv[t]``; ``base`` is -inf on frames where a chain has no finite
    value (the forward kernel then reports failure).  The shift runs in numba (row maxima of
    short rows are slow in numpy), the exp in numpy (vectorised).
    """
    T = la.shape[0]
    base = np.zeros(T)
    ea = np.empty_like(la)
    ev = np.empty_like(lv)
    _shift_rows(la, ea, base)
    _shift_rows(lv, ev, base)
    np.exp(ea, out=ea)
    np.exp(ev, out=ev)
    return ea, ev, base


@njit(cache=True, nogil=True, error_model="numpy")
def backward_accumulate(
    B, c, alpha, lo, hi, offsets, dia_p, final_p, acol, vcol,
    gamma, occ_a, occ_v, dia_arc, final_arc, arc_counts, store_gamma, accumulate,
):
    """Scaled backward pass over the forward's active windows, fused with the E-step sums.

    Uses the output of :func:`forward_scaled` (``lo``, ``hi``: its windows).  Beta is only
    needed where alpha is non-zero (the posterior is their product), so the recursion runs over
    the same windows.  If ``accumulate``, adds the chain-state posteriors to
    ``occ_a[t, acol[s]]`` and ``occ_v[t, vcol[s]]`` (zeroed by the caller) and the expected
    number of uses of every arc, ``sum_t xi_t(s - offsets[m] -> s)``, to
    ``arc_counts[dia_arc[m, s]]`` (and one final exit to ``arc_counts[final_arc]`` if
    ``final_arc >= 0``); writes ``gamma`` (T, S; zeroed by the caller) if ``store_gamma``.

    Returns
    -------
    log_cf : float
        ``log sum_s alpha[T-1, s] final_p[s]``, the final term of ``log p(O)`` (``-inf`` when
        no final state is active: the caller falls back to the log domain).
    """
    T, S = alpha.shape
    M = offsets.size
    beta = np.zeros(S)
    nb = np.zeros(S)
    g = np.zeros(S)
    xs = np.zeros((M, S)) if accumulate else np.zeros((0, 0))
    cf = 0.0
    wlo, whi = lo[T - 1], hi[T - 1]
    for s in range(wlo, whi + 1):
        cf += alpha[T - 1, s] * final_p[s]
    if cf <= 0.0:
        return -np.inf
    for s in range(wlo, whi + 1):
        beta[s] = final_p[s] / cf
    for t in range(T - 1, -1, -1):
        at = alpha[t]
        wlo, whi = lo[t], hi[t]
        if store_gamma or accumulate:
            gt = gamma[t] if store_gamma else g  # g is free at this point
            oa = occ_a[t] if accumulate else g
            ov = occ_v[t] if accumulate else g
            for s in range(wlo, whi + 1):
                gm = at[s] * beta[s]
                if store_gamma:
                    gt[s] = gm
                if accumulate:
                    oa[acol[s]] += gm
                    ov[vcol[s]] += gm
        if t == 0:
            break
        inv = 1.0 / c[t]
        Bt = B[t]
        plo, phi = lo[t - 1], hi[t - 1]
        for s in range(wlo, whi + 1):
            x = Bt[s] * beta[s] * inv
            g[s] = x if x > _FLUSH else 0.0  # as in the forward pass: no denormals
        # beta_{t-1}[j] = sum_m a(j -> j + d_m) g[j + d_m], for j in the window of t - 1 and
        # j + d_m in the window of t.
        row0 = dia_p[0]
        for j in range(plo, phi + 1):
            nb[j] = 0.0
        j0 = max(plo, wlo)
        j1 = min(phi, whi)
        for j in range(j0, j1 + 1):
            nb[j] = row0[j] * g[j]
        prev = alpha[t - 1]
        if accumulate:
            x0 = xs[0]
            for j in range(j0, j1 + 1):
                x0[j] += prev[j] * g[j]
        for m in range(1, M):
            d = offsets[m]
            s0 = max(plo + d, wlo)
            s1 = min(phi + d, whi)
            row = dia_p[m]
            if accumulate:
                xrow = xs[m]
                for s in range(s0, s1 + 1):
                    gi = g[s]
                    nb[s - d] += row[s] * gi
                    xrow[s] += prev[s - d] * gi
            else:
                for s in range(s0, s1 + 1):
                    nb[s - d] += row[s] * g[s]
        for j in range(plo, phi + 1):
            beta[j] = nb[j]
    if accumulate:
        # xi needs the transition probability once per arc, not once per frame.
        for m in range(M):
            for s in range(S):
                k = dia_arc[m, s]
                if k >= 0:
                    arc_counts[k] += dia_p[m, s] * xs[m, s]
        if final_arc >= 0:
            arc_counts[final_arc] += 1.0  # every utterance leaves by its final exit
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


@njit(cache=True, nogil=True, error_model="numpy")
def viterbi(la, lv, acol, vcol, offsets, dia_lp, start_lp, final_lp, path):
    """Best joint-state path.  ``(T, Sa), (T, Sv) -> path (T,)``.

    Log domain (max-plus needs no scaling), transitions in diagonal form
    (``log a(s - offsets[m] -> s) = dia_lp[m, s]``); back-pointers are the diagonal (int8).

    Returns
    -------
    log_prob : float
        ``max_q log p(O, q)``; ``-inf`` (and ``path`` filled with -1) if no path exists.
    """
    T = la.shape[0]
    S = dia_lp.shape[1]
    M = offsets.size
    bp = np.zeros((T, S), dtype=np.int8)
    delta = np.empty(S)
    best = np.empty(S)
    for s in range(S):
        delta[s] = start_lp[s] + la[0, acol[s]] + lv[0, vcol[s]]
    for t in range(1, T):
        bpt = bp[t]
        for s in range(S):
            best[s] = -np.inf
        for m in range(M):
            d = offsets[m]
            n = S - d
            row = dia_lp[m, d:]
            src = delta[:n]
            bst = best[d:]
            bpm = bpt[d:]
            for i in range(n):
                v = src[i] + row[i]
                if v > bst[i]:
                    bst[i] = v
                    bpm[i] = m
        lat = la[t]
        lvt = lv[t]
        for s in range(S):
            delta[s] = best[s] + lat[acol[s]] + lvt[vcol[s]]
    top = -np.inf
    arg = -1
    for s in range(S):
        v = delta[s] + final_lp[s]
        if v > top:
            top = v
            arg = s
    if arg < 0 or top == -np.inf:
        for t in range(T):
            path[t] = -1
        return -np.inf
    s = arg
    for t in range(T - 1, -1, -1):
        path[t] = s
        if t > 0:
            s = s - offsets[bp[t, s]]
    return top
