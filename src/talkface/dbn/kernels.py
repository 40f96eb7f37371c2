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
joint emission is never materialised in log form: the scaled kernel exponentiates, per frame,
the chain-state values its active window needs (shifted by their maxima) and multiplies the two
factors per joint state.

The forward-backward recursion runs in the scaled linear domain (alpha normalised every frame);
if a frame's normaliser falls below ``_TINY`` (all reachable joint states far below the
per-frame maxima of the chain tables), that frame is recomputed with the log values and an
exact shift; if no reachable state remains at all the kernel reports failure and the caller
falls back to :func:`fb_log`, the log-domain implementation.  Mass up to ``_FORWARD_DROP`` of a
frame's total is dropped, which loses a path that falls that far behind at one frame and wins later
(one outlier frame suffices, and so does a set of paths that are each worse than the best but
together a good part of p(O)): :func:`scaled_fb` records every drop and bounds what the
dropped mass could have added to p(O) (:func:`dropped_mass_bound`); above 1e-12 of the
answer it reports failure, and the callers (:func:`talkface.dbn.decoding.forward_backward`,
the training E-step) recompute the item with :func:`fb_log`.

Public API (all arrays float64 / int64, C-contiguous)
----------
scaled_fb             the safe scaled forward-backward of one utterance: checks, posteriors,
                      occupancies or Gaussian moments, expected arc counts (status, log p(O))
OK, UNDERFLOW, CHECK_FAILED, NOT_FINITE   its status codes
forward_log           log-domain forward pass (causal decoding fallback)
fb_log                the same in the log domain (slow, robust fallback and cross-check)
viterbi               best joint-state path and its log probability
all_finite            whether every entry of an array is finite (input validation)
scaled_item           one training item's Baum-Welch statistics in one call: the routines
                      below, then scaled_fb (the training E-step's per-item call)
tile_sentence         a sentence model's structure from its phones (topology.build_sentence)
log_table, fill_sentence   its arrays from the arc probabilities (decoding.sentence_arrays)
augment_into, gather_columns_into, table_into   ``[x*x, x]``, the sentence's columns of the
                      Gaussian tables and the chain-state tables (emissions.chain_tables)

Every compiled routine a compiled routine calls is in this file: numba's cache checks the source
of the file a function is in, not of the functions it calls (``tests/test_architecture.py``).
"""

from __future__ import annotations

import math

import numpy as np

# numba's ``np.dot`` (the tables of :func:`table_into`) calls scipy's BLAS, a library of its
# own: loaded here, so that ``one_blas_thread`` finds and limits it (loaded inside the limit,
# it would run its first products on every core).
import scipy.linalg.cython_blas  # noqa: F401
from numba import njit

_NORMAL_MIN = 2.2250738585072014e-308  # the smallest normal double
_MAX_EXP = 700.0  # largest exp() argument in a recomputed frame (exp(709.8) overflows)
_FLUSH = 1e-290  # scaled quantities below this are set to zero (no denormal arithmetic)
# A state whose share of its frame's forward mass is at most this leaves the forward pass's
# window (a drop event the check bounds).  A speed setting, not an accuracy one: any value is
# exact through the check.  Smaller keeps wider windows (1e-290: 1.2x as wide, the forward
# 0.057 s instead of 0.047 s in bench/dbn.py --parts); larger leaves more drops for the check's
# max-plus recursion, since the coarse bound settles a drop only if its share times e^(the
# alignment slack summed over the remaining frames) is below e^-40 (here up to ~510 nats:
# 1.7 nats per frame over 300 frames; at 1e-150 the check cost 4x on the benchmark).
_FORWARD_DROP = 1e-240
# What the products summed into a frame's ``pre`` can lose to underflow (the terms are
# normalised, so each lost one is below the smallest normal double; at most 8 diagonals).
_PRE_FLOOR = 8 * 2.3e-308
# An arc at least this times a kept share (> _FORWARD_DROP) is a normal double: a model whose
# arcs are all 0 or above it sums ``pre`` without underflow.
_EXACT_ARC_MIN = _NORMAL_MIN / _FORWARD_DROP
# Below this a frame's normaliser is recomputed from the log values (shifted by its best
# state, so that it is at least 1): above it, every share the frame keeps (> _FORWARD_DROP of
# the normaliser) and the emission factor behind it are normal doubles, with all their bits
# (at 1e-200, kept shares could be subnormal: log p off by up to 0.05 nats).
_TINY = _NORMAL_MIN / _FORWARD_DROP
_DROPPED_TOL = 1e-12  # the dropped forward mass may be at most this share of p(O)
# A drop event's share is recorded as the share itself where its factors are normal doubles
# (the product of the emission and ``pre`` above this, the emission not capped), times this
# factor for the roundings (those of the exps' arguments, |x| <= 708, are up to 1e-13 of the
# value; the log form has the same), else as its log, from the log values.
_LINEAR_SHARE_MIN = 1e-290
_SHARE_ROUNDING = 1.0 + 1e-9
_LOG_SHARE_ROUNDING = 1e-9  # the same in the log form (above log(1 + 1e-9))
_COARSE_ENOUGH = -40.0  # log of an event's share below which the coarse bound is used
_ETA_SEGMENT = 64  # frames per segment of the shadow bound's suffix bounds
_ETA_STORE = 4_000_000  # up to this many (32 MB) the shadow bound keeps all of them
# Per-frame posterior sums: exactly 1 in exact arithmetic; what the backward pass drops shows
# here (the rounding of a scaled recursion over thousands of frames stays below 1e-12).
_POSTERIOR_TOL = 1e-9
# The backward pass drops a state of a frame whose posterior is at most this share divided by
# the utterance's (frames x states): the paths through a dropped state weigh its posterior, so
# all the dropped paths together weigh at most this share of p(O), one rounding of a double
# (1e-40 per state before: a third wider support, the same statistics to 2e-16).
_POSTERIOR_DROP_TOTAL = 1e-16


# exp by range reduction, x = k ln 2 + r with |r| <= ln 2 / 2 (ln 2 in two parts, Cody-Waite,
# as fdlibm), and e^r by its Taylor polynomial to degree 13 (the remainder is below 1e-17 of
# the value).
_LOG2E = 1.4426950408889634
_LN2_HI = 0.6931471803691238
_LN2_LO = 1.9082149292705877e-10
_EXP_MIN = -708.0  # below this e^x is not a normal double: returned as 0


@njit(cache=True, nogil=True, error_model="numpy", fastmath={"contract"}, inline="always")
def _exp_nonpositive(x, n, bits, shift):
    """``x[:n] = exp(x[:n] - shift)`` in place, for ``x <= shift``: 0 at or below ``_EXP_MIN``
    (-708, where e^x leaves the normal doubles), NaN stays NaN; ``bits`` (>= n,) int64
    scratch.

    Within 2 ulp of ``math.exp`` (tests/dbn/test_kernels.py).  Why not ``math.exp``: that is
    a libm call per value, which the compiler cannot vectorise; these two loops are plain
    arithmetic (2^k is built in the exponent bits), which it does: the forward pass's exps of a
    frame's chain states, about 20 values, 16 -> 11 ms of the benchmark's E-step.
    """
    scale = bits.view(np.float64)
    for i in range(n):
        v = x[i] - shift
        low = v <= _EXP_MIN
        v = _EXP_MIN if low else v
        kf = np.rint(v * _LOG2E)
        r = v - kf * _LN2_HI
        r = r - kf * _LN2_LO
        p = 1.0 / 6227020800.0
        p = p * r + 1.0 / 479001600.0
        p = p * r + 1.0 / 39916800.0
        p = p * r + 1.0 / 3628800.0
        p = p * r + 1.0 / 362880.0
        p = p * r + 1.0 / 40320.0
        p = p * r + 1.0 / 5040.0
        p = p * r + 1.0 / 720.0
        p = p * r + 1.0 / 120.0
        p = p * r + 1.0 / 24.0
        p = p * r + 1.0 / 6.0
        p = p * r + 0.5
        p = p * r + 1.0
        p = p * r + 1.0
        bits[i] = (np.int64(kf) + np.int64(1023)) << np.int64(52)  # 2^k (k >= -1022)
        x[i] = 0.0 if low else p
    for i in range(n):
        x[i] = x[i] * scale[i]


@njit(cache=True, nogil=True)
def exp_nonpositive(x):
    """``exp`` of an array of values ``<= 0`` as the scaled forward pass takes it (a copy;
    for the tests)."""
    out = x.copy()
    _exp_nonpositive(out, out.size, np.empty(out.size, dtype=np.int64), 0.0)
    return out


@njit(cache=True, nogil=True, error_model="numpy", inline="always")
def _viterbi_window(delta, best, bp, t, offsets, dia_lp, la, lv, acol, vcol, lo, hi):
    """Max-plus step of frame ``t`` over the joint states ``lo..hi``; ``delta`` must hold
    ``-inf`` below ``lo`` (it is read there as a predecessor) and is written on ``lo..hi`` only.

    ``best[s] = max_m delta[s - d_m] + log a(s - d_m -> s)`` with the argmax diagonal in
    ``bp[t, s]`` (the first on ties), then ``delta[s] = best[s] + la[t, acol[s]] +
    lv[t, vcol[s]]``.  ``offsets[0] == 0`` (the self loops) initialises the maximum.  Every
    index is unsigned (numba then emits no wraparound test, and the diagonal sweeps vectorise:
    masked compare-and-store, no branch per state), and nothing is sliced: a view per sweep
    cost a reference count each, a quarter of the kernel's time.  Inlined into the frame loop
    (``inline="always"``: the call, a dozen exploded array arguments per frame, cost 7 %).
    """
    ulo = np.uint64(lo)
    end = np.uint64(hi + 1)
    ut = np.uint64(t)
    # The self loops and the first diagonal in one sweep (one pass over best and bp less):
    # the same comparison as the sweeps below, as a select.
    first = min(max(ulo, np.uint64(offsets[1])), end) if offsets.size > 1 else end
    for s in range(ulo, first):
        best[s] = delta[s] + dia_lp[0, s]
        bp[ut, s] = 0
    if offsets.size > 1:
        d = np.uint64(offsets[1])
        one = np.int8(1)
        zero = np.int8(0)
        for s in range(first, end):
            b = delta[s] + dia_lp[0, s]
            v = delta[s - d] + dia_lp[1, s]
            up = v > b
            best[s] = v if up else b
            bp[ut, s] = one if up else zero
    for m in range(2, offsets.size):
        d = np.uint64(offsets[m])
        row = np.uint64(m)
        code = np.int8(m)
        for s in range(max(ulo, d), end):
            v = delta[s - d] + dia_lp[row, s]
            if v > best[s]:
                best[s] = v
                bp[ut, s] = code
    for s in range(ulo, end):
        delta[s] = best[s] + la[ut, np.uint64(acol[s])] + lv[ut, np.uint64(vcol[s])]


@njit(cache=True, nogil=True)
def _frames_to_end(offsets, dia_lp, final_lp, need):
    """``need[s]``: the fewest frames after the current one in which *some* joint state
    ``<= s`` can still reach a final state (0 for a final state itself; an arc is any
    diagonal entry that is not ``-inf``, NaN included).  A prefix minimum, so at a frame with
    ``r`` frames to go every state below the first ``s`` with ``need[s] <= r`` is dead: no
    path through it ends in a final state.  ``S + 1`` where no final state is reachable."""
    S = need.size
    never = S + 1
    for s in range(S - 1, -1, -1):
        best = 0 if final_lp[s] > -np.inf else never
        if best:
            for m in range(1, offsets.size):
                nxt = s + offsets[m]
                if nxt < S and not (dia_lp[m, nxt] == -np.inf) and need[nxt] + 1 < best:
                    best = need[nxt] + 1
        need[s] = best
    for s in range(1, S):
        if need[s - 1] < need[s]:
            need[s] = need[s - 1]


# Return codes of scaled_fb (anything but OK: the caller recomputes in the log domain).
OK = 0
UNDERFLOW = 1  # no reachable joint state in floating point at some frame, or no final state
CHECK_FAILED = 2  # the scaled answer failed one of the exact checks (or no path exists)
NOT_FINITE = 3  # a non-finite statistic


@njit(cache=True, nogil=True, error_model="numpy")
def _coarse_suffix(la, lv, final_lp):
    """``g_t`` (T,): the sum of the later frames' largest audio and visual chain-state
    log-likelihoods plus the largest final weight, so every backward value is at most
    ``exp(g_t)`` (transition rows sum to at most one)."""
    T = la.shape[0]
    g_t = np.empty(T)
    g = -np.inf
    for s in range(final_lp.size):
        g = max(g, final_lp[s])
    for t in range(T - 1, -1, -1):
        g_t[t] = g
        g += _row_max(la, t) + _row_max(lv, t)
    return g_t


@njit(cache=True, nogil=True, inline="always")
def _row_max(x, t):
    """``max_k x[t, k]`` of a table of finite values (or ``-inf``): four independent running
    maxima (one chain of dependent compares was 2.3x slower, ``np.max`` of the row view 4.7x:
    its view and NaN handling cost more than the ~90 compares)."""
    K = np.uint64(x.shape[1])
    ut = np.uint64(t)
    m0 = m1 = m2 = m3 = -np.inf
    k = np.uint64(0)
    while k + np.uint64(4) <= K:
        v0 = x[ut, k]
        v1 = x[ut, k + np.uint64(1)]
        v2 = x[ut, k + np.uint64(2)]
        v3 = x[ut, k + np.uint64(3)]
        m0 = v0 if v0 > m0 else m0
        m1 = v1 if v1 > m1 else m1
        m2 = v2 if v2 > m2 else m2
        m3 = v3 if v3 > m3 else m3
        k += np.uint64(4)
    while k < K:
        v0 = x[ut, k]
        m0 = v0 if v0 > m0 else m0
        k += np.uint64(1)
    return max(max(m0, m1), max(m2, m3))


@njit(cache=True, nogil=True)
def _arc_mask(dia_p):
    """(M, S): 0 where the arc ``s - offsets[m] -> s`` exists, -inf where not."""
    M, S = dia_p.shape
    arc0 = np.empty((M, S))
    for m in range(M):
        for s in range(S):
            arc0[m, s] = 0.0 if dia_p[m, s] > 0.0 else -np.inf
    return arc0


@njit(cache=True, nogil=True)
def _eta_step(eta, nxt, la, lv, t1, acol, vcol, offsets, arc0, s_lo, s_hi, top):
    """``eta`` from ``eta_{t1}`` to ``eta_{t1 - 1}`` in place over the states ``s_lo..top``
    (reading ``eta_{t1}`` over ``s_lo..s_hi``): frame t1's emission added, then the max over
    the arcs out of each state, one contiguous sweep per diagonal (``offsets[0] == 0``).
    Unsigned indices and no views: 3-4x faster than with the diagonals' slices."""
    M = offsets.size
    ut = np.uint64(t1)
    for j in range(np.uint64(s_lo), np.uint64(s_hi + 1)):
        nxt[j] = eta[j] + la[ut, acol[j]] + lv[ut, vcol[j]]
    for s in range(np.uint64(s_lo), np.uint64(top + 1)):
        eta[s] = nxt[s] + arc0[0, s]
    for m in range(1, M):
        d = offsets[m]
        n = min(top, s_hi - d) + 1 - s_lo
        if n <= 0:
            continue
        ud = np.uint64(d)
        um = np.uint64(m)
        for i in range(np.uint64(s_lo), np.uint64(s_lo + n)):
            x = nxt[i + ud] + arc0[um, i + ud]
            e = eta[i]
            eta[i] = x if x > e else e


@njit(cache=True, nogil=True, inline="always")
def _event_log(share):
    """The log of a drop event's recorded share (recorded as the share, > 0, or its log, <= 0:
    :func:`_record_log_share`)."""
    return math.log(share) if share > 0.0 else share


@njit(cache=True, nogil=True, inline="always")
def _record_log_share(lx):
    """How a share known by its log ``lx`` is recorded: as the log where it is at most 0 (the
    share at most 1: nearly always, a dropped share is at most 1e-240 of its frame), else as
    the share itself (``inf`` beyond the doubles), so that a bound above 1, which the floor
    on a near-zero ``pre`` can give in a recomputed frame, is never read as a share below 1."""
    if lx <= 0.0:
        return lx
    return math.exp(lx) if lx < 709.0 else np.inf


@njit(cache=True, nogil=True)
def event_log_of_record(lx):
    """``_event_log(_record_log_share(lx))`` (for the tests)."""
    return _event_log(_record_log_share(lx))


@njit(cache=True, nogil=True, error_model="numpy")
def dropped_mass_bound(la, lv, acol, vcol, offsets, dia_p, final_lp, a_t, log_prob,
                       ev_s, ev_share, ev_ptr, phi0):
    """An upper bound of the forward mass the scaled pass dropped, as a share of its answer.

    Every path the scaled forward pass lost was first dropped at one *drop event* ``(t, s)``
    (a state of frame t whose share of the frame's mass fell to ``_FORWARD_DROP`` or below); the
    events of frame t are ``ev_s[ev_ptr[t]:ev_ptr[t + 1]]``, with ``ev_share`` (an upper bound
    of) the share dropped, ``x`` say, recorded as ``x`` itself (> 0) or as ``log x`` (<= 0; where
    the linear product would have been inexact, see :func:`scaled_fb`).  With ``A_t = sum_{u <=
    t} log c_u + shift_u`` (``a_t`` (T,)) the log of the frame's total forward mass, the mass
    dropped at ``(t, s)`` is at most ``exp(log x + A_t)``, and what it would have added to
    ``p(O)`` is that times the backward value ``beta_t(s)``.  The rows of the transition matrix
    sum to at most one, so
    ``beta_t(s) = sum_j a(s -> j) b_{t+1}(j) beta_{t+1}(j) <= max_j b_{t+1}(j) beta_{t+1}(j)``,
    and by induction ``beta_t(s) <= exp(eta_t(s))`` with the max-plus recursion over the arcs
    that exist, emissions only (no transition probabilities)::

        eta_{T-1}(s) = log final_p(s),
        eta_t(s) = max_{j : a(s -> j) > 0} la[t+1, acol[j]] + lv[t+1, vcol[j]] + eta_{t+1}(j).

    Returns ``sum over events exp(log x + A_t + eta_t(s) - log_prob)``, which bounds the
    relative error of the scaled ``p(O)`` (``inf`` if ``log_prob`` is not finite).  Nothing is
    pruned: ``eta_t`` is computed over every state from the lowest event state of frames
    ``<= t`` to the highest state reachable at t.  It ignores transition probabilities, so it
    is loose by their product along the remaining frames (about 0.3-1 nat per frame), far
    below the e^552 by which a dropped share is smaller than its frame.
    """
    T = la.shape[0]
    S = dia_p.shape[1]
    M = offsets.size
    dmax = offsets[M - 1]
    if not np.isfinite(log_prob):
        return np.inf
    # A coarser bound first: eta_t(s) <= g_t.  Events it already shows negligible count with
    # that bound; only the others need the recursion.
    g_t = _coarse_suffix(la, lv, final_lp)
    # Coarsest first, all events at once: the linear shares summed times the largest frame
    # factor, and n times the largest logged term (no transcendental per frame or event).
    lin = 0.0
    top = -np.inf
    n_log = 0
    base_max = -np.inf
    for t in range(T):
        if ev_ptr[t + 1] == ev_ptr[t]:
            continue
        base = a_t[t] - log_prob + g_t[t]
        base_max = max(base_max, base)
        for i in range(ev_ptr[t], ev_ptr[t + 1]):
            x = ev_share[i]
            if x > 0.0:
                lin += x
            else:
                top = max(top, x + base)
                n_log += 1
    l_all = math.log(lin) + base_max if lin > 0.0 else -np.inf
    if l_all <= _COARSE_ENOUGH and top <= _COARSE_ENOUGH:
        return math.exp(l_all) + n_log * math.exp(top)
    total = 0.0
    need = np.zeros(ev_ptr[T], dtype=np.bool_)
    # The lowest state of the events of frames <= t that need eta: eta_t is computed from there.
    low = np.empty(T, dtype=np.int64)
    cur = S
    for t in range(T):
        base = a_t[t] - log_prob + g_t[t]
        i0 = ev_ptr[t]
        i1 = ev_ptr[t + 1]
        # The frame's events at once where that is negligible: the sum of the linear shares
        # and n times the largest of the logged ones (one log and two exps per frame, not a
        # log and an exp per event; the decisions are never laxer than one per event).
        lin = 0.0
        top = -np.inf
        n_log = 0
        for i in range(i0, i1):
            x = ev_share[i]
            if x > 0.0:
                lin += x
            else:
                top = max(top, x)
                n_log += 1
        l_lin = math.log(lin) if lin > 0.0 else -np.inf
        if l_lin + base <= _COARSE_ENOUGH and top + base <= _COARSE_ENOUGH:
            if lin > 0.0:
                total += math.exp(l_lin + base)
            if n_log:
                total += n_log * math.exp(top + base)
        else:
            for i in range(i0, i1):
                e = _event_log(ev_share[i]) + base
                if e <= _COARSE_ENOUGH:
                    total += math.exp(e)
                else:
                    need[i] = True
                    cur = min(cur, ev_s[i])
        low[t] = cur
    if cur == S:
        return total
    arc0 = _arc_mask(dia_p)
    eta = final_lp.copy()
    nxt = np.empty(S)
    for t in range(T - 1, -1, -1):
        if t < T - 1:
            _eta_step(eta, nxt, la, lv, t + 1, acol, vcol, offsets, arc0, low[t],
                      min(S - 1, phi0 + (t + 1) * dmax), min(S - 1, phi0 + t * dmax))
        base = a_t[t] - log_prob
        for i in range(ev_ptr[t], ev_ptr[t + 1]):
            if need[i]:
                e = _event_log(ev_share[i]) + base + eta[ev_s[i]]
                if e > 0.0:
                    return np.inf
                total += math.exp(e)
        if t <= 0 or low[t - 1] == S:
            break  # no earlier event needs eta
    return total


@njit(cache=True, nogil=True, error_model="numpy")
def shadow_mass_bound(la, lv, acol, vcol, offsets, dia_p, dia_lp, final_lp, alpha, lo, hi, a_t,
                      log_prob, ev_s, ev_share, ev_ptr):
    """A second, tighter upper bound of the dropped forward mass's share of p(O): the dropped
    mass followed forward exactly, until it meets mass the scaled pass kept.

    :func:`dropped_mass_bound` lets dropped mass follow the best emissions at every later frame
    and pay no transition, so over many frames it is loose by the alignment's cost (0.4-0.6
    nat per frame on the built-in corpus).  Here the *shadow* ``D_t(j)`` (log, absolute units)
    is the mass of the paths dropped at some frame ``<= t`` that are in state j at frame t, by
    the forward recursion in the log domain (nothing is flushed):

        D_t(j) = log sum_m exp(D_{t-1}(j - d_m) + log a(j - d_m -> j)) + log b_t(j),

    plus the drop events of frame t.  Where the scaled pass kept mass ``alpha_t(j)`` (absolute:
    ``alpha[t, j] exp(A_t)``), the shadow's future is that of the kept mass, so it adds at most
    ``D_t(j) / alpha_t(j)`` of p(O); anywhere, it adds at most ``exp(D_t(j) + eta_t(j)) /
    p(O)``.  A shadow state where the smaller of the two is below
    ``e^-40`` is charged it and leaves the shadow; the others are followed on (a kept state
    with little mass is a poor yardstick); what is left at the last frame is charged exactly.
    Returns the
    sum of the charges, a bound of the relative error of the scaled ``p(O)`` to first order
    (``inf`` if the shadow grows beyond p(O)).  Shadow states are pruned with ``eta_t`` (the
    emission-only suffix bound of :func:`dropped_mass_bound`, over every state), not with the
    coarse ``g_t``, which cannot prune what a long suffix still lets it hope for: on a 13 s
    item of the built-in corpus the shadow is then about 4 states wide on average (about 200
    with ``g_t``).
    """
    T = la.shape[0]
    S = alpha.shape[1]
    M = offsets.size
    dmax = offsets[M - 1]
    if not np.isfinite(log_prob):
        return np.inf
    # eta_t (the emission-only suffix bound of dropped_mass_bound) of every state at every
    # frame: all T x S of them if they fit in _ETA_STORE numbers (one backward sweep), else
    # kept at the last frame of each segment of K frames and recomputed a segment at a time as
    # the sweep below reaches it ((T / K + K) x S numbers, two sweeps).
    K = T if T * S <= _ETA_STORE else _ETA_SEGMENT
    n_seg = (T + K - 1) // K
    arc0 = _arc_mask(dia_p)
    ck = np.empty((n_seg, S))
    eta = final_lp.copy()
    work = np.empty(S)
    ck[n_seg - 1] = eta
    if n_seg > 1:
        for t in range(T - 2, -1, -1):
            _eta_step(eta, work, la, lv, t + 1, acol, vcol, offsets, arc0, 0, S - 1, S - 1)
            if t % K == K - 1:
                ck[t // K] = eta
    seg = np.empty((K, S))
    i0 = 0
    shadow = np.full(S, -np.inf)
    nxt = np.full(S, -np.inf)
    dlo = S
    dhi = -1
    total = 0.0
    for t in range(T):
        if t % K == 0:  # this segment's eta, backwards from its last frame
            i0 = t
            last = min(t + K - 1, T - 1)
            seg[last - i0] = ck[t // K]
            for u in range(last - 1, i0 - 1, -1):
                row = seg[u - i0]
                row[:] = seg[u - i0 + 1]
                _eta_step(row, work, la, lv, u + 1, acol, vcol, offsets, arc0, 0, S - 1, S - 1)
        eta_t = seg[t - i0]
        if t > 0 and dhi >= 0:
            # The recursion over the shadow's range and one step beyond it.
            top = min(S - 1, dhi + dmax)
            for j in range(dlo, top + 1):
                mx = -np.inf
                for m in range(M):
                    i = j - offsets[m]
                    if dlo <= i <= dhi:
                        v = shadow[i] + dia_lp[m, j]
                        if v > mx:
                            mx = v
                if mx == -np.inf:
                    nxt[j] = -np.inf
                    continue
                acc = 0.0
                for m in range(M):
                    i = j - offsets[m]
                    if dlo <= i <= dhi:
                        acc += math.exp(shadow[i] + dia_lp[m, j] - mx)
                nxt[j] = mx + math.log(acc) + la[t, acol[j]] + lv[t, vcol[j]]
            for j in range(dlo, dhi + 1):
                shadow[j] = -np.inf
            for j in range(dlo, top + 1):
                shadow[j] = nxt[j]
            dhi = top
        elif t > 0:
            dlo = S
        for i in range(ev_ptr[t], ev_ptr[t + 1]):
            j = ev_s[i]
            v = _event_log(ev_share[i]) + a_t[t]
            w = shadow[j]
            if j < dlo or j > dhi or w == -np.inf:
                shadow[j] = v
            else:
                shadow[j] = max(v, w) + math.log1p(math.exp(-abs(v - w)))
            dlo = min(dlo, j)
            dhi = max(dhi, j)
        # Charge what meets kept mass, what the coarse bound shows negligible, and at the end
        # everything; then trim the range.
        nlo = S
        nhi = -1
        for j in range(dlo, dhi + 1):
            v = shadow[j]
            if v == -np.inf:
                continue
            if t == T - 1:
                e = v + final_lp[j] - log_prob
            else:
                e = v + eta_t[j] - log_prob
                if lo[t] <= j <= hi[t] and alpha[t, j] > 0.0:
                    e = min(e, v - (math.log(alpha[t, j]) + a_t[t]))
                if e > _COARSE_ENOUGH:
                    nlo = min(nlo, j)
                    nhi = j
                    continue
            if e > 0.0:
                return np.inf
            total += math.exp(e)
            shadow[j] = -np.inf
        for j in range(dlo, nlo):
            shadow[j] = -np.inf
        dlo, dhi = nlo, nhi
    return total


@njit(cache=True, nogil=True, error_model="numpy")
def scaled_fb(
    la, lv, xa, xv,
    acol, vcol, apos, vpos, apcol, vpcol, offsets, dia_p, dia_lp, start_p, start_lp, final_p,
    final_lp, dia_arc, final_arc,
    alpha, B, ev_s, ev_share, ev_ptr, c, shift, lo, hi,
    gamma, occ_a, occ_v, a_glob, v_glob, occ_ga, sxx_ga, sx_ga, occ_gv, sxx_gv, sx_gv,
    arc_counts, check, backward, store_gamma, occ_tables, moments,
):
    """The safe scaled forward-backward of one utterance, fused with its checks and the E-step sums.

    Emissions: the chain-state tables ``la`` (T, Sa), ``lv`` (T, Sv) (stream-weighted
    log-likelihoods), ``log b_t(s) = la[t, acol[s]] + lv[t, vcol[s]]`` (Eq. 9).  ``xa`` (T, 2Da),
    ``xv`` (T, 2Dv) are the augmented features ``[x*x, x]`` the moments are taken of (zero
    width for a stream without moments).  ``apos`` (S,), ``apcol`` (L*Na,): each joint state's
    audio chain state by position and each position's column (``acol == apcol[apos]``;
    :attr:`~talkface.dbn.topology.SentenceModel.chain_positions`), likewise ``vpos``, ``vpcol``.

    **Forward** (each frame t): only the chain states of the *active window* (the joint states
    whose scaled forward mass is above ``_FORWARD_DROP``: ``lo[t] <= s <= hi[t]``, and their
    successors) are exponentiated, over the contiguous range of chain positions the window
    spans, shifted by their maxima (``shift[t] = max la[t, k] + max lv[t, k]`` over those
    positions' columns k), and ``alpha[t] = p(q_t | O_1..t)`` (rows
    sum to 1, written only inside the window), ``B[t, s]`` the shifted joint emission and
    ``c[t]`` the normaliser, so that
    ``log p(O) = sum_t log c[t] + shift[t] + log sum_s alpha[T-1, s] final_p[s]``.  A frame whose
    normaliser falls below ``_TINY`` is recomputed with an exact shift (its best reachable
    state).  With ``check``, every state the flush drops is recorded as a drop event
    (``ev_s``, ``ev_share``, ``ev_ptr``: its state and its share of the frame's mass, as the
    share or its log: :func:`dropped_mass_bound`).

    **Checks** (``check``): the scaled recursion flushes states whose share of the forward mass
    is at most 1e-240, which loses the true path after an outlier frame, or a crowd of paths
    that each lose to the best one but together weigh.  :func:`dropped_mass_bound` bounds the
    share of p(O) the drop events could have carried (an upper bound, pruning nothing); the
    answer is accepted only if that share is at most 1e-12.  What the backward pass drops
    cannot weigh: the paths through a state it drops weigh its posterior, at most
    ``_POSTERIOR_DROP_TOTAL / (T S)`` of p(O) (all of them together at most 1e-16, one
    rounding), and where it flushes a scaled suffix below 1e-290 (no denormals) the paths have a
    kept prefix of mass at most 1.  Posteriors of every frame must still sum to one within 1e-9
    (a consistency check).

    **Backward** (``backward``): the scaled backward recursion over the same windows, fused with
    the statistics: ``gamma`` (T, S) if ``store_gamma`` (zeroed by the caller); chain-state
    posteriors added to the tables ``occ_a`` (T, Sa), ``occ_v`` if ``occ_tables``, or, if
    ``moments``, summed over the utterance into the *chunk totals* of the model set's chain
    states: ``occ_ga[a_glob[k]] += sum_t gamma_t(k)`` (``a_glob`` (Sa,): the flat chain state
    of local column k), ``sxx_ga[a_glob[k]] += sum_t gamma_t(k) x_t*x_t`` and
    ``sx_ga[a_glob[k]] += sum_t gamma_t(k) x_t`` (P*Na, Da), likewise for the visual stream
    (nothing for a stream whose ``xa`` has zero width); expected arc counts
    ``sum_t xi_t(s - d_m -> s)`` to ``arc_counts[dia_arc[m, s]]`` and the final exit to
    ``arc_counts[final_arc]`` (if ``final_arc >= 0``) when either is accumulated.  The
    utterance's sums are taken in local arrays and added to ``arc_counts`` and the chunk totals
    only once the utterance has passed every check (an item that fails leaves them untouched,
    so the caller can recompute it in the log domain and add that instead).

    Returns
    -------
    status : int
        ``OK``, or why the log domain must recompute the item (``UNDERFLOW``, ``CHECK_FAILED``,
        ``NOT_FINITE``); the outputs are then incomplete.
    log_prob : float
        ``log p(O)`` when ``status == OK``.
    """
    T, S = alpha.shape
    M = offsets.size
    dmax = offsets[M - 1]
    Sa = la.shape[1]
    Sv = lv.shape[1]
    accumulate = occ_tables or moments
    # The range of chain positions a window lo..hi spans: [first_a[lo], last_a[hi]] (a suffix
    # minimum and a prefix maximum of apos; apos rises with s in the lexicographic joint order,
    # so the range is exact for audio and at most a phone's states wider for visual).
    first_a = np.empty(S, dtype=np.int64)
    last_a = np.empty(S, dtype=np.int64)
    first_v = np.empty(S, dtype=np.int64)
    last_v = np.empty(S, dtype=np.int64)
    lo_a = apcol.size
    lo_v = vpcol.size
    for s in range(S - 1, -1, -1):
        lo_a = min(lo_a, apos[s])
        lo_v = min(lo_v, vpos[s])
        first_a[s] = lo_a
        first_v[s] = lo_v
    hi_a = -1
    hi_v = -1
    for s in range(S):
        hi_a = max(hi_a, apos[s])
        hi_v = max(hi_v, vpos[s])
        last_a[s] = hi_a
        last_v[s] = hi_v
    ea = np.empty(apcol.size)  # exps of a frame's range of positions, from its first
    ev = np.empty(vpcol.size)
    exp_bits = np.empty(max(apcol.size, vpcol.size), dtype=np.int64)
    pre = np.zeros(S)
    plo = S
    phi = -1
    for s in range(S):
        if start_p[s] > 0.0:
            plo = min(plo, s)
            phi = max(phi, s)
    if phi < 0:  # no entry state
        return UNDERFLOW, -np.inf
    phi0 = phi
    n_ev = 0
    log_pre_floor = math.log(_PRE_FLOOR)
    # Whether every product in ``pre`` (an arc times a kept share, > _FORWARD_DROP) is a normal
    # double: then ``pre`` loses nothing to underflow, and pre == 0 means no mass at all.
    exact_products = True
    if check:
        for m in range(M):
            for s in range(S):
                p = dia_p[m, s]
                if p != 0.0 and not p >= _EXACT_ARC_MIN:
                    exact_products = False
    ev_ptr[0] = 0
    for t in range(T):
        if t == 0:
            wlo, whi = plo, phi
            for s in range(wlo, whi + 1):
                pre[s] = start_p[s]
        else:
            wlo = plo
            whi = min(S - 1, phi + dmax)
            # One contiguous multiply-add sweep per diagonal over the window.  No views in the
            # frame loops (``alpha[t]`` and the like): each costs a reference count.
            # Unsigned indices in the sweeps: numba then emits no wraparound test (s - d >= 0).
            ut1 = np.uint64(t - 1)
            for s in range(np.uint64(wlo), np.uint64(phi + 1)):
                pre[s] = dia_p[0, s] * alpha[ut1, s]
            for s in range(phi + 1, whi + 1):
                pre[s] = 0.0
            for m in range(1, M):
                d = offsets[m]
                ud = np.uint64(d)
                um = np.uint64(m)
                for s in range(np.uint64(plo + d), np.uint64(min(phi + d, whi) + 1)):
                    pre[s] += dia_p[um, s] * alpha[ut1, s - ud]
        # The chain positions the window spans (exp only of those), shifted by their maxima:
        # a contiguous range, so no per-state bookkeeping of which tied columns are needed.
        ka0 = first_a[wlo]
        kv0 = first_v[wlo]
        na = last_a[whi] + 1 - ka0
        nv = last_v[whi] + 1 - kv0
        ma = -np.inf
        mv = -np.inf
        for i in range(na):
            x = la[t, apcol[ka0 + i]]
            ea[i] = x
            ma = max(ma, x)
        for i in range(nv):
            x = lv[t, vpcol[kv0 + i]]
            ev[i] = x
            mv = max(mv, x)
        if not (np.isfinite(ma) and np.isfinite(mv)):
            return UNDERFLOW, -np.inf
        _exp_nonpositive(ea, na, exp_bits, ma)
        _exp_nonpositive(ev, nv, exp_bits, mv)
        tot = 0.0
        ut = np.uint64(t)
        for s in range(np.uint64(wlo), np.uint64(whi + 1)):
            bb = ea[np.uint64(apos[s] - ka0)] * ev[np.uint64(vpos[s] - kv0)]
            B[ut, s] = bb
            x = bb * pre[s]
            alpha[ut, s] = x
            tot += x
        sh = ma + mv
        if tot < _TINY:
            # Exact recomputation of this frame: shift by the best reachable joint state.
            mx = -np.inf
            for s in range(wlo, whi + 1):
                if pre[s] > 0.0:
                    v = math.log(pre[s]) + la[t, acol[s]] + lv[t, vcol[s]]
                    if v > mx:
                        mx = v
            if not np.isfinite(mx):
                return UNDERFLOW, -np.inf
            tot = 0.0
            for s in range(wlo, whi + 1):
                if pre[s] > 0.0:
                    e = la[t, acol[s]] + lv[t, vcol[s]] - mx
                    if e > _MAX_EXP:
                        # A tiny pre with the frame's best emission: its factor would be
                        # capped and its mass understated (3 nats on a model with arcs of
                        # 3e-68, answered as exact): the log domain takes the item.
                        return UNDERFLOW, -np.inf
                    bb = math.exp(e)
                    B[t, s] = bb
                    x = bb * pre[s]
                    alpha[t, s] = x
                    tot += x
                else:
                    B[t, s] = 0.0
                    alpha[t, s] = 0.0
            sh = mx
        inv = 1.0 / tot
        ltot = np.nan  # log tot, taken at the frame's first event in log form (rare)
        nlo = S
        nhi = -1
        for s in range(wlo, whi + 1):
            # Drop mass below _FORWARD_DROP (it also keeps denormals out).  Usually
            # such states are decaying out of reach; when one was not (it wins later), the
            # check below catches it and the log domain recomputes the item.  Selects, not
            # branches (which states drop is not predictable): 1.5 ms of the forward's 35.
            us = np.uint64(s)
            x = alpha[ut, us] * inv
            keep = x > _FORWARD_DROP
            alpha[ut, us] = x if keep else 0.0
            nlo = min(nlo, s) if keep else nlo
            nhi = s if keep else nhi
            if check and not keep and (pre[us] != 0.0 or not exact_products):
                # (A state no kept predecessor reaches, pre == 0, carries nothing when no
                # product in pre can underflow: no event.  About half the events were those.)
                # An upper bound of the dropped share of the frame's mass, by the floor on
                # what ``pre`` can have lost: ``(pre + floor) b / c``.  Linear where the
                # emission b is an exact normal double (not underflowed, not capped in a
                # recomputed frame) and the product too; else from the log values (no
                # log per event: 5 per frame cost the check a third of its time).
                ev_s[n_ev] = s
                bb = B[ut, us]
                xl = (pre[us] + _PRE_FLOOR) * bb
                if xl > _LINEAR_SHARE_MIN and bb < 1e300:
                    ev_share[n_ev] = xl * inv * _SHARE_ROUNDING
                else:
                    if ltot != ltot:
                        ltot = math.log(tot)
                    # pre == 0 here only for models with arcs below _EXACT_ARC_MIN: its floor's
                    # log is a constant.
                    p = pre[us]
                    lp = log_pre_floor if p == 0.0 else math.log(p + _PRE_FLOOR)
                    ev_share[n_ev] = _record_log_share(lp + la[t, acol[s]] + lv[t, vcol[s]]
                                                       - sh - ltot + _LOG_SHARE_ROUNDING)
                n_ev += 1
        if nhi < 0:  # nothing kept: a non-finite or overflowing normaliser
            return UNDERFLOW, -np.inf
        ev_ptr[t + 1] = n_ev
        c[t] = tot
        shift[t] = sh
        lo[t] = nlo
        hi[t] = nhi
        plo, phi = nlo, nhi
    cf = 0.0
    for s in range(lo[T - 1], hi[T - 1] + 1):
        cf += alpha[T - 1, s] * final_p[s]
    if not cf > 0.0:
        return UNDERFLOW, -np.inf
    log_prob = math.log(cf)
    # A_t = sum_{u <= t} log c_u + shift_u, the log of frame t's total forward mass as the
    # pass kept it (the checks' scale), from the same logs as log p(O).
    a_t = np.empty(T)
    acc = 0.0
    for t in range(T):
        x = math.log(c[t]) + shift[t]
        log_prob += x
        acc += x
        a_t[t] = acc
    if check and not (dropped_mass_bound(la, lv, acol, vcol, offsets, dia_p, final_lp, a_t,
                                         log_prob, ev_s, ev_share, ev_ptr, phi0) <= _DROPPED_TOL
                      or shadow_mass_bound(la, lv, acol, vcol, offsets, dia_p, dia_lp, final_lp,
                                           alpha, lo, hi, a_t, log_prob, ev_s, ev_share, ev_ptr)
                      <= _DROPPED_TOL):
        return CHECK_FAILED, -np.inf
    if not backward:
        return OK, log_prob
    check_post = check and (store_gamma or accumulate)
    post_drop = _POSTERIOR_DROP_TOTAL / (T * S)
    beta = np.zeros(S)
    nb = np.zeros(S)
    g = np.zeros(S)
    xs = np.zeros((M, S)) if accumulate else np.zeros((0, 0))
    oa = np.zeros(Sa if moments else 0)  # one frame's chain-state posteriors (moments)
    ov = np.zeros(Sv if moments else 0)
    # The utterance's sums (added to the chunk totals once every check has passed).
    sum_a = np.zeros(Sa if moments else 0)
    sum_v = np.zeros(Sv if moments else 0)
    mom_a = np.zeros((Sa if moments else 0, xa.shape[1]))
    mom_v = np.zeros((Sv if moments else 0, xv.shape[1]))
    counts = np.zeros(arc_counts.size if accumulate else 0)
    Wa = np.uint64(xa.shape[1])  # widths of [x*x, x]
    Wv = np.uint64(xv.shape[1])

    # Beta is carried only over its *support* [blo, bhi] inside the forward window: half of
    # a window's states have no path to the end that survives the flush (beta exactly 0), and
    # skipping exact zeros changes no bit of any sum.
    blo = S
    bhi = -1
    for s in range(lo[T - 1], hi[T - 1] + 1):
        b = final_p[s] / cf
        beta[s] = b
        if b > 0.0:
            blo = min(blo, s)
            bhi = s
    for t in range(T - 1, -1, -1):
        ut = np.uint64(t)
        # Drop the states whose posterior is at most post_drop: every path through
        # (t, s) then leaves the backward pass, and together they weigh gamma_t(s) of p(O).
        nlo = S
        nhi = -1
        for s in range(blo, bhi + 1):
            b = beta[s]
            if alpha[ut, s] * b > post_drop:
                nlo = min(nlo, s)
                nhi = s
            elif b != 0.0:
                beta[s] = 0.0
        blo, bhi = nlo, nhi
        tot = 0.0
        if store_gamma:
            for s in range(blo, bhi + 1):
                gm = alpha[t, s] * beta[s]
                gamma[t, s] = gm
                tot += gm
        if occ_tables:
            tot = 0.0
            for s in range(blo, bhi + 1):
                gm = alpha[t, s] * beta[s]
                occ_a[t, acol[s]] += gm
                occ_v[t, vcol[s]] += gm
                tot += gm
        if moments and blo <= bhi:
            # Each column's posterior summed over its states, then one moment update per
            # column, found by the chain positions the support spans (a contiguous range:
            # no per-state bookkeeping of which columns were touched; a column a repeated
            # phone visits twice is cleared at its first position and skipped at the next).
            tot = 0.0
            for s in range(blo, bhi + 1):
                gm = alpha[t, s] * beta[s]
                oa[acol[s]] += gm
                ov[vcol[s]] += gm
                tot += gm
            for p in range(first_a[blo], last_a[bhi] + 1):
                k = apcol[p]
                o = oa[k]
                if o == 0.0:
                    continue
                oa[k] = 0.0
                sum_a[k] += o
                uk = np.uint64(k)
                for d in range(Wa):
                    mom_a[uk, d] += o * xa[ut, d]
            for p in range(first_v[blo], last_v[bhi] + 1):
                k = vpcol[p]
                o = ov[k]
                if o == 0.0:
                    continue
                ov[k] = 0.0
                sum_v[k] += o
                uk = np.uint64(k)
                for d in range(Wv):
                    mom_v[uk, d] += o * xv[ut, d]
        if check_post and not abs(tot - 1.0) <= _POSTERIOR_TOL:
            return CHECK_FAILED, -np.inf
        if not np.isfinite(tot):
            return NOT_FINITE, -np.inf
        if t == 0:
            break
        inv = 1.0 / c[t]
        plo, phi = lo[t - 1], hi[t - 1]
        glo = S
        ghi = -1
        for s in range(blo, bhi + 1):
            x = B[t, s] * beta[s] * inv
            if x > _FLUSH:  # as in the forward pass: no denormals
                g[s] = x
                glo = min(glo, s)
                ghi = s
            else:
                g[s] = 0.0
        # beta_{t-1}[j] = sum_m a(j -> j + d_m) g[j + d_m], for j in the window of t - 1 and
        # j + d_m in the support of g.
        j0 = max(plo, glo - dmax)
        j1 = min(phi, ghi)
        for j in range(j0, j1 + 1):
            nb[j] = 0.0
        for m in range(M):
            d = offsets[m]
            s0 = max(plo + d, glo)
            s1 = min(phi + d, ghi)
            if s0 > s1:
                continue
            ud = np.uint64(d)
            um = np.uint64(m)
            ut1 = np.uint64(t - 1)
            if accumulate:
                for s in range(np.uint64(s0), np.uint64(s1 + 1)):
                    gi = g[s]
                    nb[s - ud] += dia_p[um, s] * gi
                    xs[um, s] += alpha[ut1, s - ud] * gi
            else:
                for s in range(np.uint64(s0), np.uint64(s1 + 1)):
                    nb[s - ud] += dia_p[um, s] * g[s]
        blo = S
        bhi = -1
        for j in range(j0, j1 + 1):
            b = nb[j]
            beta[j] = b
            if b > 0.0:
                blo = min(blo, j)
                bhi = j
    if accumulate:
        # xi needs the transition probability once per arc, not once per frame.
        for m in range(M):
            for s in range(S):
                k = dia_arc[m, s]
                if k >= 0:
                    counts[k] += dia_p[m, s] * xs[m, s]
        if final_arc >= 0:
            counts[final_arc] += 1.0  # every utterance leaves by its final exit
        for k in range(counts.size):
            if not np.isfinite(counts[k]):
                return NOT_FINITE, -np.inf
        for k in range(counts.size):
            arc_counts[k] += counts[k]
    if moments:
        _add_moments(a_glob, sum_a, mom_a, occ_ga, sxx_ga, sx_ga)
        _add_moments(v_glob, sum_v, mom_v, occ_gv, sxx_gv, sx_gv)
    return OK, log_prob


# ---------------------------------------------------------------------------------------------
# One training item in one call: sentence structure, arrays, tables, then scaled_fb.  Every
# compiled routine it calls is in this file: numba's cache checks only the file of the function
# it caches, so a compiled caller in another file would keep running an edited callee's old code
# (tests/test_architecture.py checks that no compiled function calls one of another module).
# ---------------------------------------------------------------------------------------------


@njit(cache=True, nogil=True)
def tile_sentence(phone_ids, tdia, entry, exit_arc, n_arcs, states, n_audio, n_visual,
                  dia_arc, audio_col, visual_col, audio_states, visual_states,
                  audio_pos, visual_pos, audio_pos_col, visual_pos_col):
    """The sentence structure of :func:`build_sentence` from the phone template, compiled
    (the training E-step builds one per utterance and iteration).

    ``phone_ids`` (L,); ``tdia``, ``entry``, ``exit_arc``: :attr:`Topology.diagonal_template`;
    ``states`` (K, 2) the phone's joint states.  Writes, with ``S = L * K``: ``dia_arc``
    (M, S) (``phone * n_arcs + arc`` of each phone's arcs, and the exit arc of phone ``l - 1``
    on the entry diagonal of phone ``l``'s first state); the tied emission columns
    ``audio_col``, ``visual_col`` (S,) (distinct phones in increasing order, ``N`` columns
    each) and the flat chain states behind them, ``audio_states`` (first ``n_unique * Na``
    entries of an (L * Na,) buffer), ``visual_states``; the untied chain positions
    ``audio_pos``, ``visual_pos`` (S,) and their columns ``audio_pos_col`` (L * Na,),
    ``visual_pos_col`` (:attr:`SentenceModel.chain_positions`).

    Returns ``(n_unique, final_arc)``: the number of distinct phones and the flat index of the
    last phone's exit arc (the final weight).
    """
    L = phone_ids.size
    M, K = tdia.shape
    rank = np.full(max(phone_ids.max() + 1, 1), -1, dtype=np.int64)
    for p in phone_ids:
        rank[p] = 0
    n_unique = 0
    for p in range(rank.size):
        if rank[p] == 0:
            rank[p] = n_unique
            for i in range(n_audio):
                audio_states[n_unique * n_audio + i] = p * n_audio + i
            for i in range(n_visual):
                visual_states[n_unique * n_visual + i] = p * n_visual + i
            n_unique += 1
    for l in range(L):
        p = phone_ids[l]
        r = rank[p]
        for k in range(K):
            s = l * K + k
            for m in range(M):
                a = tdia[m, k]
                dia_arc[m, s] = p * n_arcs + a if a >= 0 else -1
            ia = states[k, 0]
            iv = states[k, 1]
            audio_col[s] = r * n_audio + ia
            visual_col[s] = r * n_visual + iv
            audio_pos[s] = l * n_audio + ia
            visual_pos[s] = l * n_visual + iv
        for i in range(n_audio):
            audio_pos_col[l * n_audio + i] = r * n_audio + i
        for i in range(n_visual):
            visual_pos_col[l * n_visual + i] = r * n_visual + i
        if l > 0:
            dia_arc[entry, l * K] = phone_ids[l - 1] * n_arcs + exit_arc
    return n_unique, phone_ids[L - 1] * n_arcs + exit_arc


@njit(cache=True, nogil=True)
def log_table(x):
    """``log x`` of a flat probability table (``-inf`` for zeros), for :func:`fill_sentence`:
    one log per table entry, not one per arc of every sentence."""
    out = np.empty(x.size)
    for i in range(x.size):
        out[i] = math.log(x[i]) if x[i] != 0.0 else -np.inf
    return out


@njit(cache=True, nogil=True, error_model="numpy")
def fill_sentence(flat, log_flat, dia_arc, final_arc, self_loops, dia_p, dia_lp, start_p,
                  start_lp, final_p, final_lp):
    """The arrays of :func:`sentence_arrays` and their logs (``-inf`` for zeros): ``dia_p[m, s] =
    flat[dia_arc[m, s]]`` (0 where ``dia_arc < 0``), all entry mass on state 0, the final
    weight ``flat[final_arc]`` on the last state (ones everywhere and the last state's self
    loop 1 with a free end: ``final_arc < 0``, ``self_loops`` its diagonal).  ``log_flat``:
    :func:`log_table` of ``flat``."""
    M, S = dia_arc.shape
    for m in range(M):
        for s in range(S):
            k = dia_arc[m, s]
            p = flat[k] if k >= 0 else 0.0
            lp = log_flat[k] if k >= 0 else -np.inf
            if m == self_loops and s == S - 1:
                p = 1.0
                lp = 0.0
            dia_p[m, s] = p
            dia_lp[m, s] = lp
    for s in range(S):
        start_p[s] = 0.0
        start_lp[s] = -np.inf
        f = 1.0 if final_arc < 0 else 0.0
        final_p[s] = f
        final_lp[s] = 0.0 if f == 1.0 else -np.inf
    start_p[0] = 1.0
    start_lp[0] = 0.0
    if final_arc >= 0:
        final_p[S - 1] = flat[final_arc]
        final_lp[S - 1] = log_flat[final_arc]


@njit(cache=True, nogil=True)
def augment_into(X, out):
    # One pass (numpy's two strided half-width writes cost 8 us for 300 x 15 frames), which
    # also counts the finite entries (|x| < inf is false for NaN and both infinities).
    # Unsigned indices: no wraparound tests (1.5x faster).
    T, D = X.shape
    uD = np.uint64(D)
    n = 0
    for t in range(np.uint64(T)):
        for d in range(uD):
            x = X[t, d]
            out[t, d] = x * x
            out[t, uD + d] = x
            n += abs(x) < np.inf
    return n == T * D


@njit(cache=True, nogil=True)
def table_into(x, W, const, weight, table):
    """``table = weight * (x @ W + const)``: ``x`` (T, 2D) the augmented stream, ``W`` (2D, S)
    C-contiguous, ``const`` (S,), ``table`` (T, S); one compiled call (the training E-step
    calls it inside its own per-item call)."""
    np.dot(x, W, table)
    _add_row(table, const)
    if weight != 1.0:
        table *= weight


@njit(cache=True, nogil=True)
def _add_row(table, row):
    # table += row, the same additions; numpy's broadcast add over (300, 64) took 7.5 us, as
    # much as half the product before it.
    S = np.uint64(row.size)
    for t in range(np.uint64(table.shape[0])):
        for j in range(S):
            table[t, j] += row[j]


@njit(cache=True, nogil=True)
def gather_columns_into(W, c, states, out_w, out_c):
    for j in range(states.size):
        k = states[j]
        out_c[j] = c[k]
        for i in range(W.shape[0]):
            out_w[i, j] = W[i, k]


@njit(cache=True, nogil=True)
def item_pool_sizes(T, L, K, M, Na, Nv, Da, Dv):
    """Float and int scratch an item of ``T`` frames and ``L`` phones needs in
    :func:`scaled_item` (both grow with T and L, so the largest item's fit every item)."""
    S = L * K
    nf = (2 * M * S + 4 * S + (2 * Da + 1) * L * Na + (2 * Dv + 1) * L * Nv
          + T * (2 * Da + 2 * Dv + L * Na + L * Nv) + 3 * T * S + 2 * T)
    ni = M * S + 4 * S + 2 * L * (Na + Nv) + T * S + 3 * T + 1
    return nf, ni


@njit(cache=True, nogil=True, inline="always")
def _carve(pool, start, n):
    return pool[start:start + n], start + n


@njit(cache=True, nogil=True)
def _stream_table(x, W, c, weight, states, table, fpool, j):
    """One stream's table ``weight * ([x*x, x] @ W[:, states] + c[states])`` into ``table``
    (T, S) (:func:`table_into`), with ``[x*x, x]`` carved from ``fpool`` at ``j`` and returned
    for the moments (zero width and a zero table for a stream of weight 0).  Returns
    ``(augmented, next j)``."""
    if weight == 0.0:
        table[:] = 0.0
        return np.empty((0, 0)), j
    T, D = x.shape
    n = states.size
    cols, j = _carve(fpool, j, 2 * D * n)
    cols = cols.reshape(2 * D, n)
    const, j = _carve(fpool, j, n)
    gather_columns_into(W, c, states, cols, const)
    aug, j = _carve(fpool, j, T * 2 * D)
    aug = aug.reshape(T, 2 * D)
    augment_into(x, aug)
    table_into(aug, cols, const, weight, table)
    return aug, j


@njit(cache=True, nogil=True, error_model="numpy")
def scaled_item(audio, visual, phone_ids, tdia, entry, exit_arc, n_arcs, states, offsets, Na,
                 Nv, flat, log_flat, Wa, ca, Wv, cv, wa, wv, fpool, ipool,
                 occ_ga, sxx_ga, sx_ga, occ_gv, sxx_gv, sx_gv, arc_counts):
    """One item's Baum-Welch statistics in one compiled call (the Python steps per utterance it
    replaces cost as much as the kernel's backward pass): its sentence structure
    (:func:`tile_sentence`) and arrays (:func:`fill_sentence`), the columns of its chain
    states, ``[x*x, x]`` and the tables (:func:`~talkface.dbn.emissions.chain_tables`'
    products), then the checked scaled kernel :func:`scaled_fb`, which adds the item's
    occupancies, moments and arc counts to the chunk totals only if it passes its checks.

    ``audio`` (T, Da), ``visual`` (T, Dv) (or (0, Dv) with ``wv == 0``), ``phone_ids`` (L,);
    scratch in ``fpool`` / ``ipool`` (:func:`item_pool_sizes`).  Returns the kernel's
    ``(status, log_prob)``.
    """
    T = audio.shape[0]
    L = phone_ids.size
    M, K = tdia.shape
    S = L * K
    i = 0
    dia_arc, i = _carve(ipool, i, M * S)
    dia_arc = dia_arc.reshape(M, S)
    acol, i = _carve(ipool, i, S)
    vcol, i = _carve(ipool, i, S)
    apos, i = _carve(ipool, i, S)
    vpos, i = _carve(ipool, i, S)
    a_states, i = _carve(ipool, i, L * Na)
    v_states, i = _carve(ipool, i, L * Nv)
    apcol, i = _carve(ipool, i, L * Na)
    vpcol, i = _carve(ipool, i, L * Nv)
    ev_s, i = _carve(ipool, i, T * S)
    ev_ptr, i = _carve(ipool, i, T + 1)
    lo, i = _carve(ipool, i, T)
    hi, i = _carve(ipool, i, T)
    n_unique, final_arc = tile_sentence(phone_ids, tdia, entry, exit_arc, n_arcs, states, Na, Nv,
                                        dia_arc, acol, vcol, a_states, v_states, apos, vpos,
                                        apcol, vpcol)
    Sa, Sv = n_unique * Na, n_unique * Nv
    j = 0
    dia_p, j = _carve(fpool, j, M * S)
    dia_lp, j = _carve(fpool, j, M * S)
    dia_p = dia_p.reshape(M, S)
    dia_lp = dia_lp.reshape(M, S)
    start_p, j = _carve(fpool, j, S)
    start_lp, j = _carve(fpool, j, S)
    final_p, j = _carve(fpool, j, S)
    final_lp, j = _carve(fpool, j, S)
    fill_sentence(flat, log_flat, dia_arc, final_arc, -1, dia_p, dia_lp, start_p, start_lp,
                  final_p, final_lp)
    la, j = _carve(fpool, j, T * Sa)
    la = la.reshape(T, Sa)
    lv, j = _carve(fpool, j, T * Sv)
    lv = lv.reshape(T, Sv)
    xa, j = _stream_table(audio, Wa, ca, wa, a_states[:Sa], la, fpool, j)
    xv, j = _stream_table(visual, Wv, cv, wv, v_states[:Sv], lv, fpool, j)
    alpha, j = _carve(fpool, j, T * S)
    B, j = _carve(fpool, j, T * S)
    ev_share, j = _carve(fpool, j, T * S)
    c_t, j = _carve(fpool, j, T)
    shift, j = _carve(fpool, j, T)
    no_table = np.empty((0, 0))  # no joint-state posteriors or occupancy tables kept
    return scaled_fb(
        la, lv, xa, xv, acol, vcol, apos, vpos, apcol, vpcol, offsets, dia_p, dia_lp, start_p,
        start_lp, final_p, final_lp, dia_arc, final_arc, alpha.reshape(T, S), B.reshape(T, S),
        ev_s, ev_share, ev_ptr, c_t, shift, lo, hi, no_table, no_table, no_table,
        a_states[:Sa], v_states[:Sv], occ_ga, sxx_ga, sx_ga, occ_gv, sxx_gv, sx_gv, arc_counts,
        True, True, False, False, True)


@njit(cache=True, nogil=True)
def _add_moments(glob, occ, mom, occ_g, sxx_g, sx_g):
    """Add one utterance's chain-state sums ``occ`` (S,), ``mom`` (S, 2D) = ``[sum g x*x, sum
    g x]`` to the chunk totals of the flat chain states ``glob`` (S,) (none for a stream
    without moments: zero width)."""
    D = mom.shape[1] // 2
    if D == 0:
        return
    for k in range(glob.size):
        g = glob[k]
        occ_g[g] += occ[k]
        for d in range(D):
            sxx_g[g, d] += mom[k, d]
            sx_g[g, d] += mom[k, D + d]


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
def viterbi(la, lv, acol, vcol, offsets, dia_lp, start_lp, final_lp, bp, path):
    """Best joint-state path.  ``(T, Sa), (T, Sv) -> path (T,)``.

    Log domain (max-plus needs no scaling), transitions in diagonal form
    (``log a(s - offsets[m] -> s) = dia_lp[m, s]``); back-pointers ``bp`` (T, S) are the
    diagonal (int8, a workspace the caller provides; only the entries of live states are
    written).  Frame t visits the joint states reachable from the start in t steps that can
    still reach a final state in the ``T - 1 - t`` frames left (:func:`_frames_to_end`); the
    others cannot lie on a complete path, so they are held at ``-inf`` and never read back.
    That changes no score and no path: a live state's predecessors are live one frame earlier.

    Returns
    -------
    log_prob : float
        ``max_q log p(O, q)``; ``-inf`` (and ``path`` filled with -1) if no path exists.
    """
    T = la.shape[0]
    S = dia_lp.shape[1]
    dmax = offsets[offsets.size - 1]
    delta = np.full(S, -np.inf)
    best = np.empty(S)
    need = np.empty(S, dtype=np.int64)
    _frames_to_end(offsets, dia_lp, final_lp, need)
    vhi = -1
    for s in range(S):
        if start_lp[s] > -np.inf:
            vhi = s
    lo = 0
    while lo < S and need[lo] > T - 1:
        lo += 1
    for s in range(lo, vhi + 1):
        delta[s] = start_lp[s] + la[0, acol[s]] + lv[0, vcol[s]]
    for t in range(1, T):
        vhi = min(S - 1, vhi + dmax)
        lo_before = lo
        while lo < S and need[lo] > T - 1 - t:
            lo += 1
        if lo <= vhi:
            _viterbi_window(delta, best, bp, t, offsets, dia_lp, la, lv, acol, vcol, lo, vhi)
        for s in range(lo_before, min(lo, vhi + 1)):
            delta[s] = -np.inf  # dead from this frame on (the window no longer writes it)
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


@njit(cache=True, nogil=True)
def all_finite(X):
    """``np.isfinite(X).all()`` for a 2-D array without the boolean temporary (decoding
    validates both streams of every utterance).  A count, so that the loop vectorises
    (``|x| < inf`` is false for NaN and both infinities)."""
    n = 0
    for t in range(X.shape[0]):
        for d in range(X.shape[1]):
            n += abs(X[t, d]) < np.inf
    return n == X.shape[0] * X.shape[1]
