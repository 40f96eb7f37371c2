"""Inference over sentence models: scoring, forward-backward, Viterbi, the causal decoder.

These are functions of arrays.  A :class:`SentenceArrays` is a sentence model with numbers in
it (transition probabilities in predecessor-table form); the emission tables ``la`` (T, Sa) and
``lv`` (T, Sv) hold the stream-weighted log-likelihoods of the utterance-local chain states.
Audio-only inference (Eq. 12-13, "incomplete feature inference") is the same computation with
``lv`` set to zeros, i.e. the visual factor of every joint state equal to one.

Public API
----------
SentenceArrays       numeric sentence model (predecessor table, start and final weights)
sentence_arrays      SentenceModel + (P, n_arcs) arc probabilities -> SentenceArrays
Workspace            reusable scratch buffers for loops over utterances
run_scaled           one call of the fused scaled kernel with workspace buffers (the training
                     E-step's path: Gaussian moments accumulated in the kernel)
forward_backward     log p(O), posteriors and E-step statistics (scaled kernel, checked; log
                     domain where the check fails)
viterbi_path         best joint-state path
causal_path          per-frame argmax of the partial forward probability (Eq. 12)
FBResult             the output of forward_backward
"""

from __future__ import annotations

import math
import threading
from dataclasses import dataclass
from functools import cached_property
from typing import Any

import numpy as np

from talkface.dbn import kernels
from talkface.dbn.topology import SentenceModel


@dataclass(frozen=True)
class SentenceArrays:
    """A sentence model with its transition probabilities.

    Attributes
    ----------
    sentence : SentenceModel
    dia_p : ndarray of shape (M, S)
        Transitions by diagonals, ``a(s - offsets[m] -> s)`` (the fast kernels' form).
    start_p : ndarray of shape (S,)
        Entry distribution (all mass on the first joint state of the first phone).
    final_p : ndarray of shape (S,)
        Final weights: the exit probability of the last phone's exit state, 0 elsewhere (or
        all ones with ``free_end``).
    final_arc : int
        Flat arc index the final weight's count goes to (-1 with ``free_end``).
    pred_p, pred_lp : ndarray of shape (S, WIDTH)
        The same transitions as a predecessor table (log-domain kernels, oracles); computed on
        first use.
    dia_lp, start_lp, final_lp
        Logs of the above (``-inf`` for structural zeros); computed on first use.
    """

    sentence: SentenceModel
    dia_p: np.ndarray
    start_p: np.ndarray
    final_p: np.ndarray
    final_arc: int
    flat: np.ndarray
    free_end: bool

    @property
    def n_states(self) -> int:
        return self.sentence.n_states

    @cached_property
    def pred_p(self) -> np.ndarray:
        arc = self.sentence.arc
        p = np.where(arc >= 0, self.flat[np.maximum(arc, 0)], 0.0)
        if self.free_end:
            p[self.n_states - 1, 0] = 1.0
        return np.ascontiguousarray(p)

    @cached_property
    def pred_lp(self) -> np.ndarray:
        return _log(self.pred_p)

    @cached_property
    def dia_lp(self) -> np.ndarray:
        return _log(self.dia_p)

    @cached_property
    def start_lp(self) -> np.ndarray:
        return _log(self.start_p)

    @cached_property
    def final_lp(self) -> np.ndarray:
        return _log(self.final_p)


def _log(x: np.ndarray) -> np.ndarray:
    """``log x`` with ``-inf`` for zeros (``where`` instead of ``np.errstate``: the E-step takes
    three of these per utterance and the context manager costs more than the logs)."""
    out = np.full(x.shape, -np.inf)
    return np.log(x, out=out, where=x != 0.0)


def sentence_arrays(
    sentence: SentenceModel, arc_p: np.ndarray, *, free_end: bool = False
) -> SentenceArrays:
    """Fill a sentence structure with the arc probabilities ``arc_p`` (P, n_arcs).

    ``free_end=True`` gives the model hmmlearn computes (end in any state, the last state's
    exit folded into its self loop): only the speed benchmark and the cross-checks use it.
    """
    flat = np.ascontiguousarray(arc_p, dtype=np.float64).reshape(-1)
    S = sentence.n_states
    dia_arc = sentence.dia_arc
    M = dia_arc.shape[0]
    dia_p, dia_lp = np.empty((M, S)), np.empty((M, S))
    start_p, start_lp, final_p, final_lp = np.empty(S), np.empty(S), np.empty(S), np.empty(S)
    final_arc = -1 if free_end else sentence.final_arc
    # The last state absorbs with a free end: its row sums to one without the exit.
    self_loops = int(np.flatnonzero(sentence.offsets == 0)[0]) if free_end else -1
    kernels.fill_sentence(flat, kernels.log_table(flat), dia_arc, final_arc, self_loops, dia_p,
                          dia_lp, start_p, start_lp, final_p, final_lp)
    sa = SentenceArrays(sentence, dia_p, start_p, final_p, final_arc, flat, free_end)
    # The logs, taken in the same pass (three numpy logs per utterance cost the E-step more
    # than the kernel's backward pass), stored as the cached properties would compute them.
    sa.__dict__.update(dia_lp=dia_lp, start_lp=start_lp, final_lp=final_lp)
    return sa


class Workspace:
    """Scratch buffers reused across utterances.

    Fresh multi-megabyte arrays per utterance cost page faults comparable to the recursion
    itself; arrays handed out by :meth:`get` are views valid until the next request of the
    same name.
    """

    def __init__(self) -> None:
        self._buffers: dict[str, np.ndarray] = {}

    def get(self, name: str, shape: tuple[int, ...], zero: bool = False,
            dtype: type = np.float64) -> np.ndarray:
        n = math.prod(shape)
        buf = self._buffers.get(name)
        if buf is None or buf.size < n or buf.dtype != dtype:
            buf = np.empty(max(n, 1), dtype=dtype)
            self._buffers[name] = buf
        out = buf[:n].reshape(shape)
        if zero:
            out.fill(0.0)
        return out

    @property
    def nbytes(self) -> int:
        """Bytes held by the buffers (the whole allocation behind each)."""
        return sum((buf if buf.base is None else buf.base).nbytes
                   for buf in self._buffers.values())

    def release(self, max_bytes: int) -> None:
        """Drop buffers, largest first, until at most ``max_bytes`` are held.  Views handed
        out earlier stay valid (numpy keeps their memory alive); the next request of a
        dropped name allocates afresh."""
        held = {name: (buf if buf.base is None else buf.base).nbytes
                for name, buf in self._buffers.items()}
        total = sum(held.values())
        for name in sorted(held, key=held.__getitem__, reverse=True):
            if total <= max_bytes:
                break
            del self._buffers[name]
            total -= held[name]


_THREAD_WORKSPACES = threading.local()


def thread_workspace(purpose: str) -> Workspace:
    """This thread's :class:`Workspace` for ``purpose`` (``"decode"``, ``"estep"``): reused by
    the next call in the same thread (threads that share a model set get their own)."""
    spaces = getattr(_THREAD_WORKSPACES, "spaces", None)
    if spaces is None:
        spaces = _THREAD_WORKSPACES.spaces = {}
    ws = spaces.get(purpose)
    if ws is None:
        ws = spaces[purpose] = Workspace()
    return ws


# Placeholders for outputs a call does not want (the kernels never write to them).
_EMPTY1 = np.zeros(0)
_EMPTY2 = np.zeros((0, 0))


@dataclass(frozen=True)
class FBResult:
    """Output of :func:`forward_backward`.

    Attributes
    ----------
    log_prob : float
        ``log p(O)`` under the sentence model (``-inf`` if impossible).
    gamma : ndarray of shape (T, S) or None
        Joint-state posteriors ``p(q_t = s | O)`` (rows sum to one), if requested.
    occ_a, occ_v : ndarray of shape (T, Sa), (T, Sv) or None
        Chain-state posteriors (the marginals of ``gamma``), if accumulated.
    arc_counts : ndarray of shape (P * n_arcs,) or None
        Expected number of uses of every (phone, arc), if accumulated.
    log_domain : bool
        The answer came from the log-domain kernel (the scaled pass underflowed or failed one
        of its checks).
    """

    log_prob: float
    gamma: np.ndarray | None
    occ_a: np.ndarray | None
    occ_v: np.ndarray | None
    arc_counts: np.ndarray | None
    log_domain: bool = False


def run_scaled(sa: SentenceArrays, ws: Workspace, la: np.ndarray, lv: np.ndarray,
               **options: Any) -> tuple[int, float]:
    """One call of :func:`talkface.dbn.kernels.scaled_fb` with workspace buffers; ``options``
    are :func:`scaled_fb_args`' (``check``, ``backward``, ``gamma``, ``occ_a``, ``occ_v``,
    ``moments``, ``arc_counts``).

    ``moments`` = ``(xa, xv, occ_a, sxx_a, sx_a, occ_v, sxx_v, sx_v)``: the augmented features
    ``[x*x, x]`` (T, 2D) (zero width: no moments of that stream) and the chunk totals over the
    model set's flat chain states ((P*N,), (P*N, D), (P*N, D)) the utterance's occupancies and
    moments are added to, only if it passes the checks (``arc_counts`` likewise).  Returns the
    kernel's ``(status, log_prob)``; its forward output stays in the workspace buffers
    ``alpha``, ``lo``, ``hi``.
    """
    status, log_prob = kernels.scaled_fb(*scaled_fb_args(sa, ws, la, lv, **options))
    return int(status), float(log_prob)


def scaled_fb_args(
    sa: SentenceArrays,
    ws: Workspace,
    la: np.ndarray,
    lv: np.ndarray,
    *,
    check: bool = True,
    backward: bool = True,
    gamma: np.ndarray = _EMPTY2,
    occ_a: np.ndarray = _EMPTY2,
    occ_v: np.ndarray = _EMPTY2,
    moments: tuple[np.ndarray, ...] | None = None,
    arc_counts: np.ndarray = _EMPTY1,
) -> tuple:
    """The arguments of :func:`talkface.dbn.kernels.scaled_fb` for :func:`run_scaled` (and
    ``bench/dbn.py``, which times the kernel without the Python around it)."""
    sen = sa.sentence
    T, S = la.shape[0], sa.n_states
    if moments is None:
        xa = xv = sxx_a = sx_a = sxx_v = sx_v = _EMPTY2
        occ_ga = occ_gv = _EMPTY1
    else:
        xa, xv, occ_ga, sxx_a, sx_a, occ_gv, sxx_v, sx_v = moments
    return (
        la, lv, xa, xv, sen.audio_col, sen.visual_col, *sen.chain_positions, sen.offsets,
        sa.dia_p, sa.dia_lp, sa.start_p, sa.start_lp, sa.final_p, sa.final_lp, sen.dia_arc,
        sa.final_arc, ws.get("alpha", (T, S)), ws.get("B", (T, S)),
        ws.get("ev_s", (T * S,), dtype=np.int64),  # drop events (the check's records)
        ws.get("ev_share", (T * S,)), ws.get("ev_ptr", (T + 1,), dtype=np.int64),
        ws.get("c", (T,)), ws.get("shift", (T,)), ws.get("lo", (T,), dtype=np.int64),
        ws.get("hi", (T,), dtype=np.int64), gamma, occ_a, occ_v, sen.audio_states,
        sen.visual_states, occ_ga, sxx_a, sx_a, occ_gv, sxx_v, sx_v, arc_counts,
        check, backward, gamma.size > 0, occ_a.size > 0, moments is not None,
    )


def forward_backward(
    sa: SentenceArrays,
    la: np.ndarray,
    lv: np.ndarray,
    *,
    n_flat_arcs: int = 0,
    store_gamma: bool = True,
    accumulate: bool = False,
    force_log: bool = False,
    check: bool = True,
    workspace: Workspace | None = None,
) -> FBResult:
    """Forward-backward over a sentence model.  ``(T, Sa), (T, Sv) -> (T, S)``.

    Parameters
    ----------
    sa : SentenceArrays
    la, lv : ndarray of shape (T, Sa), (T, Sv)
        Stream-weighted chain-state log-likelihoods (``lv`` zeros for audio-only inference).
    n_flat_arcs : int
        Size of the arc-count accumulator (``P * n_arcs``) when ``accumulate``.
    store_gamma, accumulate : bool
        Return the joint posteriors / the E-step statistics.
    force_log : bool
        Use the log-domain kernel (tests).
    check : bool
        Check the scaled answer against exact bounds (the checks of
        :func:`talkface.dbn.kernels.scaled_fb`) and recompute it in the log domain where it
        fails them.  Off only to time the unchecked
        kernel.
    workspace : Workspace, optional
        Scratch buffers to reuse; the returned ``occ_a``, ``occ_v`` then are views into it,
        valid until the next call with the same workspace.

    Returns
    -------
    FBResult
        With ``log_prob = -inf`` and no statistics when the utterance is impossible.
    """
    la = np.ascontiguousarray(la, dtype=np.float64)
    lv = np.ascontiguousarray(lv, dtype=np.float64)
    T = la.shape[0]
    S = sa.n_states
    sen = sa.sentence
    ws = Workspace() if workspace is None else workspace
    gamma = np.zeros((T, S)) if store_gamma else _EMPTY2
    occ_a = ws.get("occ_a", (T, la.shape[1]), zero=True) if accumulate else _EMPTY2
    occ_v = ws.get("occ_v", (T, lv.shape[1]), zero=True) if accumulate else _EMPTY2
    counts = np.zeros(n_flat_arcs) if accumulate else _EMPTY1
    ok = False
    if not force_log:
        status, log_prob = run_scaled(
            sa, ws, la, lv, check=check, backward=store_gamma or accumulate, gamma=gamma,
            occ_a=occ_a, occ_v=occ_v, arc_counts=counts)
        ok = status == kernels.OK
    if not ok:
        # Underflow in the scaled domain, or truly impossible: the log kernel decides.
        for arr in (gamma, occ_a, occ_v, counts):
            if arr.size:
                arr.fill(0.0)
        la_s, lv_s, base = _frame_shifted(la, lv)
        log_prob = float(kernels.fb_log(
            la_s, lv_s, sen.audio_col, sen.visual_col, sen.pred, sa.pred_lp, sen.arc,
            sa.start_lp, sa.final_lp, sa.final_arc, gamma, occ_a, occ_v, counts, store_gamma,
            accumulate,
        )) + base
        if not np.isfinite(log_prob):
            return FBResult(-np.inf, None, None, None, None, True)
    return FBResult(
        log_prob,
        gamma if store_gamma else None,
        occ_a if accumulate else None,
        occ_v if accumulate else None,
        counts if accumulate else None,
        not ok,
    )


def _frame_shifted(la: np.ndarray, lv: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """``la - max la[t]``, ``lv - max lv[t]`` per frame, and the sum of the shifts.

    A per-frame constant changes ``log p(O)`` by that constant and no posterior, so the log
    domain works on values of the size of the spreads between states instead of their
    magnitudes (-1e6 nats per frame would leave the posteriors good to only ~1e-5).
    """
    ma = la.max(axis=1, keepdims=True)
    mv = lv.max(axis=1, keepdims=True)
    ma = np.where(np.isfinite(ma), ma, 0.0)
    mv = np.where(np.isfinite(mv), mv, 0.0)
    return (np.ascontiguousarray(la - ma), np.ascontiguousarray(lv - mv),
            float(ma.sum() + mv.sum()))


def log_likelihood(sa: SentenceArrays, la: np.ndarray, lv: np.ndarray) -> float:
    """``log p(O)`` only (forward pass; falls back to the log kernel on underflow)."""
    return forward_backward(sa, la, lv, store_gamma=False).log_prob


def viterbi_path(
    sa: SentenceArrays, la: np.ndarray, lv: np.ndarray, workspace: Workspace | None = None
) -> tuple[np.ndarray, float]:
    """Best joint-state path.  ``(T, Sa), (T, Sv) -> (T,)`` sentence joint-state indices.

    Returns ``(path, log_prob)``; ``path`` is all -1 and ``log_prob`` is ``-inf`` if no path
    of length T exists (fewer frames than the sentence's minimum duration).
    """
    la = np.ascontiguousarray(la, dtype=np.float64)
    lv = np.ascontiguousarray(lv, dtype=np.float64)
    sen = sa.sentence
    T = la.shape[0]
    path = np.empty(T, dtype=np.int64)
    bp = (workspace or Workspace()).get("bp", (T, sa.n_states), dtype=np.int8)
    lp = kernels.viterbi(
        la, lv, sen.audio_col, sen.visual_col, sen.offsets, sa.dia_lp, sa.start_lp, sa.final_lp,
        bp, path,
    )
    return path, float(lp)


def causal_path(sa: SentenceArrays, la: np.ndarray, lv: np.ndarray) -> tuple[np.ndarray, float]:
    """Eq. 12 read literally: ``q(t) = argmax_i phi_i(t)``, the partial forward probability.

    A causal decoder: frame t's state depends on frames 1..t only.  The sequence is not
    necessarily a path of the model (it may jump back or skip states).

    Returns
    -------
    path : ndarray of int, shape (T,)
    log_prob : float
        ``log p(O)`` (forward).
    """
    la = np.ascontiguousarray(la, dtype=np.float64)
    lv = np.ascontiguousarray(lv, dtype=np.float64)
    T = la.shape[0]
    S = sa.n_states
    sen = sa.sentence
    ws = Workspace()
    alpha = ws.get("alpha", (T, S), zero=True)  # zeros: the kernel writes only the windows
    status, lp = run_scaled(sa, ws, la, lv, backward=False)
    ok = status == kernels.OK
    if not ok:
        # Underflow, a failed check or impossible: the log-domain forward decides.
        lalpha = np.empty((T, S))
        la_s, lv_s, base = _frame_shifted(la, lv)
        kernels.forward_log(
            la_s, lv_s, sen.audio_col, sen.visual_col, sen.pred, sa.pred_lp, sa.start_lp, lalpha
        )
        fin_l = lalpha[-1] + sa.final_lp
        m = fin_l.max()
        lp = float(m + np.log(np.exp(fin_l - m).sum())) + base if np.isfinite(m) else -np.inf
        return lalpha.argmax(axis=1).astype(np.int64), lp
    return alpha.argmax(axis=1).astype(np.int64), lp
