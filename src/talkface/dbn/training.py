"""HTK-style training of phone DBNs: HInit, HRest and HERest over joint states (Sec. 2.2).

1. **Viterbi initialisation** (HInit): per phone, from its labelled segments: a uniform
   segmentation, then alternating Viterbi alignment and re-estimation.
2. **Isolated re-estimation** (HRest): Baum-Welch on the labelled segments, each a one-phone
   sentence model.
3. **Embedded re-estimation** (HERest): Baum-Welch over whole utterances with sentence models
   (phone models concatenated), so that phone boundaries can move.

Every stage reports the log-likelihood per frame after each E-step (``logging`` at INFO and in
the model's ``meta["history"]``) and stops when it changes by less than ``config.tol``
(relative) or after its iteration cap.  Phones are independent in stages 1 and 2, so their
segments are processed together in one E-step whose statistics are per phone anyway.

The E-step is a sum over utterances (or segments): it runs in ``N_CHUNKS`` chunks on a
:class:`talkface.parallel.Pool` (this process, ``n_jobs`` forked local processes, or a Dask
cluster; any ``submit``/``result`` executor is wrapped) and the chunk statistics are added in
chunk order, so the model has the same bits whichever pool trained it.

I-HMMs (Eq. 6, 10) train an audio HMM on the audio stream and a visual HMM on the visual
stream, each through the three stages as a one-chain model, and combine their transitions.

Back-off (recorded in ``meta["backoff"]``, announced with a :class:`BackoffWarning`):

* a phone without usable tokens keeps the global mean and variance of each stream and even
  step probabilities;
* a chain state with zero occupancy keeps its previous parameters; with occupancy below
  ``config.min_occupancy`` its variance backs off to the global variance;
* every variance is floored at ``config.var_floor`` x the global variance of its stream;
* a P-HMM source state visited fewer than ``config.min_trans_count`` times (expected) has its
  row tied to the factored (C-HMM) estimate from the same counts;
* every allowed transition is floored at ``config.trans_floor`` (exact constrained M-step);
* segments shorter than the phone's minimum duration, and utterances shorter than their
  sentence's, are left out of the stage (counted).

Public API
----------
fit_dbn          corpus features + phone segments -> PhoneDBNSet
BackoffWarning   warning category of the back-off report
"""

from __future__ import annotations

import contextlib
import logging
import warnings
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from functools import lru_cache
from typing import Any

import numpy as np

from talkface.dbn import decoding, kernels
from talkface.dbn.emissions import augment, chain_tables, gaussian_mstep, gaussian_table
from talkface.dbn.models import (
    DBNConfig,
    PhoneDBNSet,
    chmm_transition_mstep,
    factored_arc_probs,
    floor_rows,
    free_arc_probs,
    kron_step_probs,
)
from talkface.dbn.topology import Topology, build_sentence
from talkface.errors import DataError, ParameterError
from talkface.parallel import Pool, as_pool, one_blas_thread

log = logging.getLogger(__name__)

#: a phone segment in frames: (phone, start, end_exclusive); corpus.Segment is in seconds
FrameSegment = tuple[str, int, int]


class BackoffWarning(UserWarning):
    """Some phone had too little data for its parameters; see the model's ``meta["backoff"]``."""


# ---------------------------------------------------------------------------------------------
# Working parameters and statistics
# ---------------------------------------------------------------------------------------------


@dataclass
class _Params:
    """Mutable parameters of one training run (one chain pair, or one chain for I-HMMs)."""

    n_audio: int
    n_visual: int
    max_async: int
    weights: tuple[float, float]
    means_a: np.ndarray
    vars_a: np.ndarray
    means_v: np.ndarray
    vars_v: np.ndarray
    arc_p: np.ndarray
    step_a: np.ndarray
    step_v: np.ndarray

    @property
    def topology(self) -> Topology:
        return _topology(self.n_audio, self.n_visual, self.max_async)

    def payload(self) -> dict[str, Any]:
        """What a worker needs (plain arrays and numbers: cheap to pickle)."""
        return {k: getattr(self, k) for k in ("n_audio", "n_visual", "max_async", "weights",
                                              "means_a", "vars_a", "means_v", "vars_v", "arc_p")}


@lru_cache(maxsize=16)
def _topology(n_audio: int, n_visual: int, max_async: int) -> Topology:
    return Topology(n_audio, n_visual, max_async)


@dataclass
class _Stats:
    occ_a: np.ndarray
    sx_a: np.ndarray
    sxx_a: np.ndarray
    occ_v: np.ndarray
    sx_v: np.ndarray
    sxx_v: np.ndarray
    arcs: np.ndarray
    log_prob: float = 0.0
    n_frames: int = 0
    n_items: int = 0
    failed: list[int] = field(default_factory=list)

    @classmethod
    def zeros(cls, P: int, Na: int, Nv: int, Da: int, Dv: int, n_arcs: int) -> _Stats:
        return cls(np.zeros(P * Na), np.zeros((P * Na, Da)), np.zeros((P * Na, Da)),
                   np.zeros(P * Nv), np.zeros((P * Nv, Dv)), np.zeros((P * Nv, Dv)),
                   np.zeros(P * n_arcs))

    def add(self, other: _Stats) -> None:
        for name in ("occ_a", "sx_a", "sxx_a", "occ_v", "sx_v", "sxx_v", "arcs"):
            getattr(self, name).__iadd__(getattr(other, name))
        self.log_prob += other.log_prob
        self.n_frames += other.n_frames
        self.n_items += other.n_items
        self.failed.extend(other.failed)


@lru_cache(maxsize=4096)
def _sentence(n_audio: int, n_visual: int, max_async: int, ids: tuple[int, ...]):
    return build_sentence(_topology(n_audio, n_visual, max_async), np.array(ids, dtype=np.int64))


def _uniform_path(topo: Topology, T: int) -> np.ndarray:
    """HInit's first segmentation: each chain split into equal parts, clipped into the band."""
    t = np.arange(T)
    ia = np.minimum(t * topo.n_audio // T, topo.n_audio - 1)
    iv = np.minimum(t * topo.n_visual // T, topo.n_visual - 1)
    iv = np.clip(iv, ia - topo.max_async, ia + topo.max_async)
    return np.array([topo.index[(int(a), int(v))] for a, v in zip(ia, iv, strict=True)])


def _hard_counts(sen, sa, path: np.ndarray, n_flat: int):
    """Arc counts and one-hot chain-state occupancies of a fixed joint-state path (Viterbi)."""
    T = path.size
    counts = np.zeros(n_flat)
    prev, cur = path[:-1], path[1:]
    m = np.searchsorted(sen.offsets, cur - prev)
    ok = (m < sen.offsets.size)
    ok[ok] &= sen.offsets[m[ok]] == (cur - prev)[ok]
    arcs = np.full(cur.shape, -1)
    arcs[ok] = sen.dia_arc[m[ok], cur[ok]]
    arcs = arcs[arcs >= 0]  # uniform paths may jump; those frames add no transition count
    counts += np.bincount(arcs, minlength=n_flat)
    if sa.final_p[path[-1]] > 0:
        counts[sen.final_arc] += 1.0
    occ_a = np.zeros((T, sen.audio_states.size))
    occ_v = np.zeros((T, sen.visual_states.size))
    occ_a[np.arange(T), sen.audio_col[path]] = 1.0
    occ_v[np.arange(T), sen.visual_col[path]] = 1.0
    return counts, occ_a, occ_v


# The training corpus, set while a fit_dbn owns a fork-started worker pool: workers inherit
# it, so E-step tasks carry (utterance, start, end) references instead of pickled frames.
_FORK_CORPUS: tuple[list[np.ndarray], list[np.ndarray]] | None = None


def _estep_shared(payload: dict[str, Any], refs: Sequence[tuple], mode: str) -> _Stats:
    """:func:`estep_chunk` on items ``(index, utterance, start, end, phone_ids)`` of the
    inherited corpus (worker side of a fork-started pool)."""
    if _FORK_CORPUS is None:  # pragma: no cover - only if misused
        raise RuntimeError("no shared corpus in this process")
    A, V = _FORK_CORPUS
    items = [(idx, A[u][s:e], V[u][s:e], ids) for idx, u, s, e, ids in refs]
    return estep_chunk(payload, items, mode)


def _columns(Wa, ca, Wv, cv, sen):
    """The sentence's chain-state columns of the :func:`gaussian_table` forms, for
    :func:`chain_tables`: C-contiguous, because a column gather ``W[:, states]`` is F-ordered
    and runs the product 1.3-1.6x slower (the E-step tables 93 -> 71 us per utterance)."""
    return (*_gather_columns(Wa, ca, sen.audio_states), *_gather_columns(Wv, cv, sen.visual_states))


def _gather_columns(W, c, states):
    """``W[:, states]`` (C-contiguous) and ``c[states]``, in one compiled call (four numpy
    gathers per utterance cost the E-step 3.8 ms of its 0.12 s)."""
    out_w = np.empty((W.shape[0], states.size))
    out_c = np.empty(states.size)
    kernels.gather_columns_into(W, c, states, out_w, out_c)
    return out_w, out_c


def _moments(occ, x):
    """Chain-state occupancies (T, S) -> their sums (S,) and moments ``occ.T @ x`` (S, 2D)."""
    if x is None:
        return None, None
    return occ.sum(axis=0), occ.T @ x


def estep_chunk(payload: dict[str, Any], items: Sequence[tuple], mode: str) -> _Stats:
    """E-step statistics of a chunk of items ``(index, audio, visual, phone_ids[, ref])``.

    ``mode`` is ``"bw"`` (Baum-Welch), ``"viterbi"`` (hard alignment) or ``"uniform"`` (HInit's
    first pass: one-phone items split uniformly).  Top-level so that worker processes can run it.
    """
    with one_blas_thread():
        return _estep_chunk(payload, items, mode)


def _estep_chunk(payload: dict[str, Any], items: Sequence[tuple], mode: str) -> _Stats:
    Na, Nv, K_async = payload["n_audio"], payload["n_visual"], payload["max_async"]
    ma, va, mv, vv = (payload[k] for k in ("means_a", "vars_a", "means_v", "vars_v"))
    P, n_arcs = payload["arc_p"].shape
    Da, Dv = ma.shape[-1], mv.shape[-1]
    st = _Stats.zeros(P, Na, Nv, Da, Dv, n_arcs)
    job = _Job(_topology(Na, Nv, K_async), payload["arc_p"], (*gaussian_table(ma, va),
               *gaussian_table(mv, vv)), payload["weights"],
               decoding.thread_workspace("estep"))
    try:
        if mode == "bw":
            _baum_welch_items(job, items, st)
        else:
            _hard_items(job, items, st, mode == "uniform")
    finally:  # a long item's buffers are not kept for the thread's lifetime
        job.ws.release(ESTEP_BUFFERS_KEPT_BYTES)
    return st


#: Up to this size the E-step's scratch buffers are kept for the next chunk in the same
#: thread (fresh ones cost page faults: about 1 ms per chunk of the built-in corpus).
ESTEP_BUFFERS_KEPT_BYTES = 64 << 20


def _hard_items(job: _Job, items: Sequence[tuple], st: _Stats, uniform: bool) -> None:
    """Hard-alignment statistics (HInit) of ``items`` added to ``st``: the uniform split of
    each one-phone item (``uniform``) or its Viterbi path."""
    P, n_arcs = job.arc_p.shape
    arrays_cache: dict[tuple[int, ...], tuple[decoding.SentenceArrays, tuple]] = {}
    for item in items:
        idx, audio, visual, ids = item[:4]
        key = ids if isinstance(ids, tuple) else tuple(np.asarray(ids).tolist())
        cached = arrays_cache.get(key)
        if cached is None:  # one-phone segments of the same phone share their arrays
            cached = job.sentence(key)
            if len(key) == 1:
                arrays_cache[key] = cached
        sa, columns = cached
        xa, xv = job.augmented(audio, visual)
        if uniform:
            path = _uniform_path(job.topology, audio.shape[0])
            lp = 0.0
        else:
            la, lv = chain_tables(xa, xv, columns, *job.weights, audio.shape[0], job.ws)
            path, lp = decoding.viterbi_path(sa, la, lv, workspace=job.ws)
            if not np.isfinite(lp):
                st.failed.append(idx)
                continue
        counts, occ_a, occ_v = _hard_counts(sa.sentence, sa, path, P * n_arcs)
        _add_item(st, sa.sentence, lp, counts, occ_a, occ_v, xa, xv)


@dataclass
class _Job:
    """What every item of an E-step chunk shares: the topology, the arc probabilities
    (P, n_arcs), the :func:`gaussian_table` forms ``(Wa, ca, Wv, cv)`` of both streams, the
    stream weights and the scratch buffers."""

    topology: Topology
    arc_p: np.ndarray
    tables: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]
    weights: tuple[float, float]
    ws: decoding.Workspace

    def sentence(self, key: tuple[int, ...]) -> tuple[decoding.SentenceArrays, tuple]:
        topo = self.topology
        sa = decoding.sentence_arrays(
            _sentence(topo.n_audio, topo.n_visual, topo.max_async, key), self.arc_p)
        return sa, _columns(*self.tables, sa.sentence)

    def augmented(self, audio, visual) -> tuple[np.ndarray | None, np.ndarray | None]:
        """``[x*x, x]`` of each stream with a non-zero weight (``None`` for the others)."""
        T = audio.shape[0]
        wa, wv = self.weights
        xa = augment(audio, self.ws.get("xa", (T, 2 * audio.shape[1]))) if wa != 0.0 else None
        xv = augment(visual, self.ws.get("xv", (T, 2 * visual.shape[1]))) if wv != 0.0 else None
        return xa, xv


def _add_item(st: _Stats, sen, lp: float, counts, occ_a, occ_v, xa, xv) -> None:
    """Add one item's arc counts and its chain-state occupancies (T, S) with their moments of
    ``[x*x, x]`` (second moments first) to the chunk totals."""
    st.arcs += counts
    for occ, x, states, occ_g, sxx, sx in ((occ_a, xa, sen.audio_states, st.occ_a, st.sxx_a,
                                             st.sx_a),
                                            (occ_v, xv, sen.visual_states, st.occ_v, st.sxx_v,
                                             st.sx_v)):
        if x is None:
            continue
        sums, mom = _moments(occ, x)
        D = mom.shape[1] // 2
        occ_g[states] += sums
        sxx[states] += mom[:, :D]
        sx[states] += mom[:, D:]
    st.log_prob += lp
    st.n_frames += occ_a.shape[0]
    st.n_items += 1


def _baum_welch_items(job: _Job, items: Sequence[tuple], st: _Stats) -> None:
    """Baum-Welch statistics of ``items`` added to ``st``: one compiled call per item
    (:func:`~talkface.dbn.kernels.scaled_item`: sentence structure, tables and the checked
    scaled kernel fused with the moments), the log domain for the items it refuses, in item
    order."""
    topo, (Wa, ca, Wv, cv), (wa, wv) = job.topology, job.tables, job.weights
    flat = np.ascontiguousarray(job.arc_p, dtype=np.float64).reshape(-1)
    tdia, entry, exit_arc = topo.diagonal_template
    T_max = max(it[1].shape[0] for it in items) if items else 0
    L_max = max(len(it[3]) for it in items) if items else 0
    Da, Dv = Wa.shape[0] // 2, Wv.shape[0] // 2
    nf, ni = kernels.item_pool_sizes(T_max, L_max, topo.n_states, topo.offsets.size,
                                     topo.n_audio, topo.n_visual, Da, Dv)
    fpool = job.ws.get("item_f", (nf,))
    ipool = job.ws.get("item_i", (ni,), dtype=np.int64)
    no_frames = np.empty((0, Dv))  # the visual stream of an item without one (weight 0)
    fixed = (tdia, entry, exit_arc, job.arc_p.shape[1], topo.states, topo.offsets,
             topo.n_audio, topo.n_visual, flat, kernels.log_table(flat), Wa, ca, Wv, cv, wa, wv,
             fpool, ipool, st.occ_a, st.sxx_a, st.sx_a, st.occ_v, st.sxx_v, st.sx_v, st.arcs)
    for item in items:
        idx, audio, visual, ids = item[:4]
        audio = np.asarray(audio, dtype=np.float64)
        visual = no_frames if visual is None else np.asarray(visual, dtype=np.float64)
        phone_ids = np.asarray(ids, dtype=np.int64)
        status, lp = kernels.scaled_item(audio, visual, phone_ids, *fixed)
        if status == kernels.OK:
            st.log_prob += lp
            st.n_frames += audio.shape[0]
            st.n_items += 1
            continue
        # The log domain recomputes what the scaled kernel refused (nothing was added).
        sa, columns = job.sentence(tuple(phone_ids.tolist()))
        xa, xv = job.augmented(audio, visual)
        la, lv = chain_tables(xa, xv, columns, wa, wv, audio.shape[0], job.ws)
        res = decoding.forward_backward(sa, la, lv, n_flat_arcs=flat.size, store_gamma=False,
                                        accumulate=True, force_log=True, workspace=job.ws)
        if not np.isfinite(res.log_prob):
            st.failed.append(idx)
            continue
        _add_item(st, sa.sentence, res.log_prob, res.arc_counts, res.occ_a, res.occ_v, xa, xv)


# ---------------------------------------------------------------------------------------------
# Running E-steps (serial or on an executor)
# ---------------------------------------------------------------------------------------------


#: The E-step sum is always taken over this many chunks, in the same order, so every pool
#: (serial, local processes, a Dask cluster) gives the same bits.
N_CHUNKS = 8


class _Runner:
    """Splits items into chunks and sums the chunk statistics in chunk order, on a pool."""

    def __init__(self, pool: Pool, progress: bool, shared: bool = False) -> None:
        self.pool = pool
        self.progress = progress
        self.shared = shared  # workers hold the corpus: send references, not frames

    def __call__(self, params: _Params, items: list[tuple], mode: str, desc: str) -> _Stats:
        payload = params.payload()
        # Balance by frames: items sorted by length are dealt round-robin.
        order = sorted(range(len(items)), key=lambda i: -items[i][1].shape[0])
        n = max(1, min(N_CHUNKS, len(items)))
        chunks = [[items[i] for i in order[c::n]] for c in range(n)]
        P, n_arcs = params.arc_p.shape
        total = _Stats.zeros(P, params.n_audio, params.n_visual, params.means_a.shape[-1],
                             params.means_v.shape[-1], n_arcs)
        if self.pool.kind == "serial":
            work, fn = chunks, estep_chunk
        elif self.shared:
            work = [[(it[0], *it[4], it[3]) for it in ch] for ch in chunks]
            fn = _estep_shared
        else:
            work = [[it[:4] for it in ch] for ch in chunks]
            fn = estep_chunk
        for st in self.pool.map(fn, [(payload, w, mode) for w in work], desc=desc,
                                progress=self.progress, unit="chunk"):
            total.add(st)
        return total


# ---------------------------------------------------------------------------------------------
# M-step
# ---------------------------------------------------------------------------------------------


# Back-off codes (``meta["backoff"][i]["code"]``) and how the summary warning names them.
BACKOFF_CODES = {
    "no-tokens": "phones without tokens",
    "few-tokens": "phones with few tokens",
    "unvisited-state": "unvisited chain states",
    "variance-backoff": "variance back-offs",
    "row-tied": "P-HMM rows tied",
    "left-out": "left-out segment/utterance groups",
    "impossible": "impossible-item groups",
}


@dataclass
class _Context:
    """What the M-step needs besides statistics: floors, phone names, the back-off log.

    ``fixed`` holds the back-off decisions of the running stage (which chain states back off
    their variance, which P-HMM rows are tied): made at the stage's first M-step and kept for
    the rest of it, so that every later M-step maximises over the same parameter set and the
    stage is a generalised EM (docs/dbn.md, "Monotonicity").
    """

    config: DBNConfig
    phones: tuple[str, ...]
    floor_a: np.ndarray
    floor_v: np.ndarray
    gvar_a: np.ndarray
    gvar_v: np.ndarray
    records: list[dict[str, Any]]
    seen: set[tuple] = field(default_factory=set)
    chain: str = "joint"
    fixed: dict[str, np.ndarray] = field(default_factory=dict)

    def record(
        self, stage: str, phone: int | None, code: str, what: str, detail: Any = None
    ) -> None:
        """Log one back-off action once per (chain, stage, phone, action)."""
        if code not in BACKOFF_CODES:  # pragma: no cover - programming error
            raise ValueError(f"unknown back-off code {code!r}")
        key = (self.chain, stage, phone, what)
        if key in self.seen:
            return
        self.seen.add(key)
        name = "*" if phone is None else self.phones[phone]
        rec = {"chain": self.chain, "stage": stage, "phone": name, "code": code, "what": what}
        if detail is not None:
            rec["detail"] = detail
        self.records.append(rec)

    def decide(self, name: str, mask: np.ndarray) -> np.ndarray:
        """The stage's fixed back-off set ``name``: ``mask`` at its first M-step, then kept."""
        return self.fixed.setdefault(name, mask)


def _mstep_emissions(params: _Params, st: _Stats, ctx: _Context, stage: str) -> None:
    cfg = ctx.config
    for stream, w in (("audio", params.weights[0]), ("visual", params.weights[1])):
        if w == 0.0:
            continue
        sfx = "a" if stream == "audio" else "v"
        means, vars_ = getattr(params, f"means_{sfx}"), getattr(params, f"vars_{sfx}")
        P, N, D = means.shape
        occ = getattr(st, f"occ_{sfx}")
        backoff = ctx.decide(f"variance_{sfx}", (occ > 0) & (occ < cfg.min_occupancy))
        m, v, unvisited, low = gaussian_mstep(
            occ, getattr(st, f"sx_{sfx}"), getattr(st, f"sxx_{sfx}"),
            floor=getattr(ctx, f"floor_{sfx}"), fallback_var=getattr(ctx, f"gvar_{sfx}"),
            prev_means=means.reshape(P * N, D), prev_vars=vars_.reshape(P * N, D),
            min_occupancy=cfg.min_occupancy, backoff=backoff,
        )
        setattr(params, f"means_{sfx}", m.reshape(P, N, D))
        setattr(params, f"vars_{sfx}", v.reshape(P, N, D))
        for flat in np.flatnonzero(unvisited):
            ctx.record(stage, int(flat // N), "unvisited-state", f"{stream} state "
                       f"{int(flat % N)} unvisited: previous parameters kept")
        for flat in np.flatnonzero(low):
            ctx.record(stage, int(flat // N), "variance-backoff", f"{stream} state "
                       f"{int(flat % N)} occupancy below {cfg.min_occupancy:g}: variance backed "
                       "off to the global variance")


# ---------------------------------------------------------------------------------------------
# The DBN kinds: initial transitions, transition M-step, assembly of the model set
# ---------------------------------------------------------------------------------------------


class _Kind:
    """One DBN kind behind the shared EM loop (:func:`_run_stage`).

    ``initial_transitions`` gives the arcs training starts from, ``transition_mstep``
    re-estimates them from expected (or hard) arc counts, ``fit`` runs the stages and
    assembles the :class:`PhoneDBNSet`.
    """

    name = ""

    def initial_transitions(self, topo: Topology, P: int) -> tuple[np.ndarray, ...]:
        """``arc_p, step_a, step_v``: even step probabilities, every arc of a row alike."""
        even = np.full((P, topo.n_states), 0.5)
        return factored_arc_probs(topo, even, even), even.copy(), even.copy()

    def transition_mstep(
        self, params: _Params, counts: np.ndarray, ctx: _Context, stage: str, uniform: bool
    ) -> None:
        raise NotImplementedError

    def fit(self, run: Any, ctx: _Context, P: int) -> PhoneDBNSet:
        """Train (``run(topology, weights, kind, ctx) -> _Params``) and assemble the set."""
        cfg = ctx.config
        params = run(cfg.topology, cfg.stream_weights, self, ctx)
        Na, Nv = cfg.n_states
        return PhoneDBNSet(
            cfg, ctx.phones, params.means_a, params.vars_a, params.means_v, params.vars_v,
            params.arc_p, *self.step_probs(params), np.full((P, Na), np.nan),
            np.full((P, Nv), np.nan))

    def step_probs(self, params: _Params) -> tuple[np.ndarray, np.ndarray]:
        return params.step_a, params.step_v


class _Coupled(_Kind):
    """C-HMM (Eq. 7, 11): the exact log-linear M-step of every row (docs/dbn.md)."""

    name = "chmm"

    def transition_mstep(self, params, counts, ctx, stage, uniform) -> None:
        params.arc_p, params.step_a, params.step_v, _ = chmm_transition_mstep(
            params.topology, counts, ctx.config.trans_floor, params.arc_p, params.step_a,
            params.step_v)


class _Product(_Kind):
    """P-HMM (Eq. 8): free rows; rarely visited rows tied to the exact C-HMM estimate.

    HInit's uniform first pass moves both chains together, so it counts diagonal arcs only:
    free rows would start every asynchronous arc at the floor, where Viterbi training never
    leaves it.  That pass therefore gives every row the C-HMM estimate (asynchronous arcs
    start near ``p (1 - p)``, as the C-HMM's do).
    """

    name = "phmm"

    def transition_mstep(self, params, counts, ctx, stage, uniform) -> None:
        cfg = ctx.config
        topo = params.topology
        coupled, pa, pv, total = chmm_transition_mstep(
            topo, counts, cfg.trans_floor, params.arc_p, params.step_a, params.step_v)
        params.step_a, params.step_v = pa, pv
        if uniform:
            params.arc_p = coupled
            return
        free = free_arc_probs(topo, counts, cfg.trans_floor)
        src = topo.arcs[:, 0]
        visited = total > 0
        # One-chain topologies have two-arc rows, where the free estimate is the C-HMM's.
        two_chains = topo.n_audio > 1 and topo.n_visual > 1
        tied = ctx.decide("tied_rows", visited & (total < cfg.min_trans_count) & two_chains)
        new = np.where(visited[:, src], free, params.arc_p)
        params.arc_p = np.where((tied & visited)[:, src], coupled, new)
        for p, k in zip(*np.nonzero(tied & visited), strict=True):
            # The visits go to ``detail``: in ``what`` (the record's key) they made one record
            # per EM iteration instead of one per stage.
            ctx.record(stage, int(p), "row-tied", f"joint state {int(k)} visited fewer than "
                       f"{cfg.min_trans_count:g} times: transition row tied to the factored "
                       "(C-HMM) estimate", detail={"visits": float(total[p, k])})

    def step_probs(self, params):
        nan = np.full(params.step_a.shape, np.nan)
        return nan, nan.copy()


class _Chain(_Kind):
    """One chain HMM of an I-HMM: two-arc rows, whose normalised counts are exact."""

    name = "chain"

    def transition_mstep(self, params, counts, ctx, stage, uniform) -> None:
        topo = params.topology
        src = topo.arcs[:, 0]
        visited = np.stack([np.bincount(src, weights=c, minlength=topo.n_states)
                            for c in np.atleast_2d(counts)]) > 0
        free = free_arc_probs(topo, counts, ctx.config.trans_floor)
        params.arc_p = np.where(visited[:, src], free, params.arc_p)


class _Independent(_Kind):
    """I-HMM (Eq. 6, 10): an audio and a visual chain HMM, trained apart; their restricted,
    renormalised Kronecker product, every arc floored at ``trans_floor``."""

    name = "ihmm"

    def fit(self, run, ctx, P) -> PhoneDBNSet:
        cfg = ctx.config
        Na, Nv = cfg.n_states
        wa, wv = cfg.stream_weights
        chains = []
        for chain, t, w in (("audio", Topology(Na, 1, Na), (wa, 0.0)),
                            ("visual", Topology(1, Nv, Nv), (0.0, wv))):
            cctx = replace(ctx, chain=chain, fixed={})
            cctx.seen = ctx.seen
            chains.append(run(t, w, _Chain(), cctx))
        pa_chain = _chain_advance(chains[0].arc_p, chains[0].topology, axis=0)
        pv_chain = _chain_advance(chains[1].arc_p, chains[1].topology, axis=1)
        topo = cfg.topology
        step_a, step_v = kron_step_probs(topo, pa_chain, pv_chain)
        arc_p = floor_rows(topo, factored_arc_probs(topo, step_a, step_v), cfg.trans_floor)
        return PhoneDBNSet(
            cfg, ctx.phones, chains[0].means_a, chains[0].vars_a, chains[1].means_v,
            chains[1].vars_v, arc_p, step_a, step_v, pa_chain, pv_chain)


KIND_STRATEGIES: dict[str, _Kind] = {k.name: k for k in (_Coupled(), _Product(), _Independent())}


def _converged(history: list[float], tol: float) -> bool:
    if len(history) < 2:
        return False
    a, b = history[-2], history[-1]
    return abs(b - a) <= tol * max(abs(a), 1e-300)


def _run_stage(
    params: _Params, items: list[tuple], ctx: _Context, runner: _Runner, *, stage: str,
    mode: str, n_iter: int, kind: _Kind,
) -> list[float]:
    """One training stage: E-step, M-step, until converged or ``n_iter`` iterations.

    The back-off decisions are fixed at the stage's first M-step after HInit's uniform pass
    (``ctx.fixed``); from then on every M-step is exact over the same parameter set, so the
    likelihood (Viterbi score in HInit) never decreases within the stage.
    """
    history: list[float] = []
    ctx.fixed.clear()
    for it in range(n_iter):
        this_mode = "uniform" if (mode == "viterbi" and it == 0) else mode
        st = runner(params, items, this_mode, f"{ctx.chain} {stage} {it + 1}")
        if st.n_items == 0:
            raise DataError(None, f"{stage}: no usable training item (all too short or impossible)")
        if this_mode != "uniform":
            ll = st.log_prob / st.n_frames
            history.append(ll)
            log.info("%s %s iteration %d: log-likelihood per frame %.6f (%d items, %d failed)",
                     ctx.chain, stage, it + 1, ll, st.n_items, len(st.failed))
        if st.failed:
            ctx.record(stage, None, "impossible",
                       f"{len(st.failed)} items impossible under the model: skipped")
        if this_mode == "uniform":
            ctx.fixed.clear()
        _mstep_emissions(params, st, ctx, stage)
        P = params.arc_p.shape[0]
        kind.transition_mstep(params, st.arcs.reshape(P, params.topology.n_arcs), ctx, stage,
                              this_mode == "uniform")
        if this_mode == "uniform":
            ctx.fixed.clear()
        if _converged(history, ctx.config.tol):
            break
    return history


# ---------------------------------------------------------------------------------------------
# Entry point
# ---------------------------------------------------------------------------------------------


def _validate(audio_list, visual_list, segments_list) -> tuple[list, list, list]:
    if not (len(audio_list) == len(visual_list) == len(segments_list)):
        raise ParameterError(
            "audio_list, visual_list and segments_list must have the same length; got "
            f"{len(audio_list)}, {len(visual_list)}, {len(segments_list)}"
        )
    if len(audio_list) == 0:
        raise ParameterError("no training utterances")
    A, V, S = [], [], []
    Da = Dv = None
    for u, (a, v, segs) in enumerate(zip(audio_list, visual_list, segments_list, strict=True)):
        a = np.asarray(a, dtype=np.float64)
        v = np.asarray(v, dtype=np.float64)
        if a.ndim != 2 or v.ndim != 2:
            raise ParameterError(f"utterance {u}: audio and visual must be 2-D (T, D) arrays")
        if a.shape[0] != v.shape[0]:
            raise DataError(None, f"utterance {u}: {a.shape[0]} audio frames but {v.shape[0]} "
                            "visual frames")
        Da = a.shape[1] if Da is None else Da
        Dv = v.shape[1] if Dv is None else Dv
        if a.shape[1] != Da or v.shape[1] != Dv:
            raise DataError(None, f"utterance {u}: feature dimensions {a.shape[1]}, {v.shape[1]}"
                            f" differ from the first utterance's {Da}, {Dv}")
        if not (np.all(np.isfinite(a)) and np.all(np.isfinite(v))):
            raise DataError(None, f"utterance {u}: features contain NaN or infinite values")
        segs = [(str(p), int(s), int(e)) for p, s, e in segs]
        if not segs:
            raise DataError(None, f"utterance {u}: no phone segments")
        pos = 0
        for p, s, e in segs:
            if s != pos or e <= s:
                raise DataError(None, f"utterance {u}: segment {p!r} [{s}, {e}) does not follow "
                                f"the previous one (expected start {pos}, positive length)")
            pos = e
        if pos != a.shape[0]:
            raise DataError(None, f"utterance {u}: segments end at frame {pos} but the "
                            f"utterance has {a.shape[0]} frames")
        A.append(a)
        V.append(v)
        S.append(segs)
    return A, V, S


def _chain_run(
    A: list, V: list, S: list, index: dict[str, int], topo: Topology, weights: tuple[float, float],
    init: tuple[np.ndarray, ...], kind: _Kind, ctx: _Context, runner: _Runner,
    history: dict[str, list[float]],
) -> _Params:
    """HInit -> HRest -> HERest for one topology (the joint one, or one chain for I-HMMs)."""
    cfg = ctx.config
    P = len(index)
    gmean_a, gvar_a, gmean_v, gvar_v = init
    Na, Nv = topo.n_audio, topo.n_visual
    arc_p, step_a, step_v = kind.initial_transitions(topo, P)
    params = _Params(
        topo.n_audio, topo.n_visual, topo.max_async, weights,
        means_a=np.broadcast_to(gmean_a, (P, Na, gmean_a.size)).copy(),
        vars_a=np.broadcast_to(np.maximum(gvar_a, ctx.floor_a), (P, Na, gvar_a.size)).copy(),
        means_v=np.broadcast_to(gmean_v, (P, Nv, gmean_v.size)).copy(),
        vars_v=np.broadcast_to(np.maximum(gvar_v, ctx.floor_v), (P, Nv, gvar_v.size)).copy(),
        arc_p=arc_p, step_a=step_a, step_v=step_v,
    )
    min_dur = topo.min_duration
    seg_items, short = [], 0
    for u, (a, v, segs) in enumerate(zip(A, V, S, strict=True)):
        for j, (p, s, e) in enumerate(segs):
            if e - s < min_dur:
                short += 1
                continue
            seg_items.append(((u, j), a[s:e], v[s:e], (index[p],), (u, s, e)))
    if short:
        ctx.record("init", None, "left-out", f"{short} segments shorter than {min_dur} frames"
                   " left out of isolated training")
    if seg_items:
        history[f"{ctx.chain}/init"] = _run_stage(
            params, seg_items, ctx, runner, stage="init", mode="viterbi",
            n_iter=cfg.n_iter_init, kind=kind)
        history[f"{ctx.chain}/isolated"] = _run_stage(
            params, seg_items, ctx, runner, stage="isolated", mode="bw",
            n_iter=cfg.n_iter_isolated, kind=kind)
    utt_items, skipped = [], 0
    for u, (a, v, segs) in enumerate(zip(A, V, S, strict=True)):
        ids = tuple(index[p] for p, _, _ in segs)
        if a.shape[0] < len(ids) * min_dur:
            skipped += 1
            continue
        utt_items.append((u, a, v, ids, (u, 0, a.shape[0])))
    if skipped:
        ctx.record("embedded", None, "left-out", f"{skipped} utterances shorter than their "
                   "sentence model's minimum duration left out")
    if utt_items and cfg.n_iter_embedded > 0:
        history[f"{ctx.chain}/embedded"] = _run_stage(
            params, utt_items, ctx, runner, stage="embedded", mode="bw",
            n_iter=cfg.n_iter_embedded, kind=kind)
    return params


def fit_dbn(
    audio_list: Sequence[np.ndarray],
    visual_list: Sequence[np.ndarray],
    segments_list: Sequence[Sequence[FrameSegment]],
    config: DBNConfig | None = None,
    *,
    phone_set: Sequence[str] | None = None,
    n_jobs: int = 1,
    executor: Any | None = None,
    progress: bool = False,
) -> PhoneDBNSet:
    """Train one phone DBN per phone label: HInit, HRest, HERest (Sec. 2.2).

    Parameters
    ----------
    audio_list : sequence of ndarray of shape (T_u, D_a)
        Acoustic features (LPCC) per utterance.
    visual_list : sequence of ndarray of shape (T_u, D_v)
        Visual features (V_RPC) per utterance, frame-synchronous with the audio.
    segments_list : sequence of sequence of (str, int, int)
        Per utterance, ``(phone, start_frame, end_frame_exclusive)`` segments covering it
        contiguously.  The pause / silence label is an ordinary phone.
    config : DBNConfig, optional
        Kind, topology, floors, iteration caps (default ``DBNConfig()``).
    phone_set : sequence of str, optional
        The model's phones (default: the sorted labels of the segments).  Phones listed but
        absent from the segments are backed off to global statistics.
    n_jobs : int
        Worker processes for the E-step (1: in this process).
    executor : Pool or object, optional
        A :class:`talkface.parallel.Pool` (e.g. ``open_pool(scheduler="tcp://...")``) or
        anything with ``submit(fn, *args)`` returning futures with ``result()`` (e.g. a
        ``dask.distributed.Client``); overrides ``n_jobs``.
    progress : bool
        Show a tqdm progress bar per E-step.

    Returns
    -------
    PhoneDBNSet

    Raises
    ------
    ParameterError
        Inconsistent arguments, or segment labels missing from ``phone_set``.
    DataError
        Features and segments that disagree (frame counts, gaps, NaN).

    Warns
    -----
    BackoffWarning
        When some phone had too little data; what was done is in ``model.meta["backoff"]``.
    """
    config = DBNConfig() if config is None else config
    if not isinstance(config, DBNConfig):
        raise ParameterError(f"config must be a DBNConfig; got {type(config).__name__}")
    if isinstance(n_jobs, bool) or not isinstance(n_jobs, int) or n_jobs < 1:
        raise ParameterError(f"n_jobs must be an integer >= 1; got {n_jobs!r}")
    A, V, S = _validate(audio_list, visual_list, segments_list)
    labels = sorted({p for segs in S for p, _, _ in segs})
    if phone_set is None:
        phones = tuple(labels)
    else:
        phones = tuple(dict.fromkeys(str(p) for p in phone_set))
        missing = sorted(set(labels) - set(phones))
        if missing:
            raise ParameterError(f"segment label(s) {', '.join(map(repr, missing))} are not in "
                                 f"phone_set ({' '.join(phones)})")
    index = {p: i for i, p in enumerate(phones)}
    tokens = {p: 0 for p in phones}
    for segs in S:
        for p, _, _ in segs:
            tokens[p] += 1

    Xa = np.concatenate(A)
    Xv = np.concatenate(V)
    gmean_a, gvar_a = Xa.mean(axis=0), Xa.var(axis=0)
    gmean_v, gvar_v = Xv.mean(axis=0), Xv.var(axis=0)
    # Constant feature dimensions would make the floor zero; fall back to a tiny positive floor.
    gvar_a = np.where(gvar_a > 0, gvar_a, 1e-6)
    gvar_v = np.where(gvar_v > 0, gvar_v, 1e-6)
    records: list[dict[str, Any]] = []
    ctx = _Context(config, phones, config.var_floor * gvar_a, config.var_floor * gvar_v,
                   gvar_a, gvar_v, records)
    for p, n in tokens.items():
        if n == 0:
            ctx.record("setup", index[p], "no-tokens", "no training tokens: global mean and "
                       "variance, even step probabilities")
        elif n < config.min_tokens:
            ctx.record("setup", index[p], "few-tokens",
                       f"only {n} training token(s) (< {config.min_tokens})")

    global _FORK_CORPUS
    if executor is None and n_jobs > 1:
        # Forked workers inherit the corpus: tasks then carry index references instead of
        # pickled frames (the frames dominated the task cost).
        _FORK_CORPUS = (A, V)
    stack = contextlib.ExitStack()
    pool = stack.enter_context(as_pool(executor, n_jobs))
    runner = _Runner(pool, progress=progress, shared=executor is None and pool.shares_memory)
    history: dict[str, list[float]] = {}
    init = (gmean_a, gvar_a, gmean_v, gvar_v)

    def run(topo: Topology, weights: tuple[float, float], kind: _Kind, cctx: _Context):
        return _chain_run(A, V, S, index, topo, weights, init, kind, cctx, runner, history)

    try:
        model = KIND_STRATEGIES[config.kind].fit(run, ctx, len(phones))
    finally:
        stack.close()
        _FORK_CORPUS = None
    model.meta = {"backoff": records, "tokens": tokens, "history": history,
                  "n_utterances": len(A), "n_frames": int(Xa.shape[0])}
    _warn_backoff(records)
    return model


def _chain_advance(arc_p: np.ndarray, topo: Topology, axis: int) -> np.ndarray:
    """Advance (exit, for the last state) probability per state of a one-chain model."""
    self_arcs = np.flatnonzero(topo.arcs[:, 0] == topo.arcs[:, 1])
    order = np.argsort(topo.states[topo.arcs[self_arcs, 0], axis])
    return 1.0 - arc_p[:, self_arcs[order]]


def _warn_backoff(records: list[dict[str, Any]]) -> None:
    """One warning summarising the back-off report by code."""
    if not records:
        return
    counts: dict[str, int] = {}
    for r in records:
        label = BACKOFF_CODES[r["code"]]
        counts[label] = counts.get(label, 0) + 1
    phones = sorted({r["phone"] for r in records if r["phone"] != "*"})
    summary = ", ".join(f"{n} {label}" for label, n in counts.items())
    msg = (f"{len(records)} back-off action(s) ({summary}) for {len(phones)} phone(s) "
           f"({', '.join(phones[:10])}{', ...' if len(phones) > 10 else ''}); "
           "see model.meta['backoff']")
    log.warning(msg)
    warnings.warn(msg, BackoffWarning, stacklevel=3)
