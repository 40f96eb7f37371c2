"""Joint-state topology of a two-chain phone model and of sentence models built from it.

A phone model has an audio chain with ``n_audio`` states and a visual chain with ``n_visual``
states, both left-to-right, each advancing at most one state per frame (the paper's maximum
intra-chain asynchrony of one).  Its joint states are the pairs ``(i_a, i_v)`` with
``|i_a - i_v| <= max_async`` (the paper's MICA / MICSA, Sec. 3.1 and Table 3).  Entry is at
``(0, 0)``; the model is left, HTK style, by an *exit arc* from ``(n_audio-1, n_visual-1)``.
The exit is both chains advancing past their last state at once.

Sentence models concatenate phone models: the exit arc of phone ``l`` becomes an ordinary arc
from its last joint state into the entry state of phone ``l + 1``; the exit arc of the last
phone becomes the *final* weight of the sentence.  Every joint state of a sentence model has at
most four predecessors (itself, audio step, visual step, both), so the kernels work on a fixed
width predecessor table (``WIDTH = 4``) instead of a dense ``(S, S)`` matrix.

Public API
----------
Topology         joint states, arcs and the phone-level predecessor template
SentenceModel    the concatenated structure of one phone sequence (indices only)
build_sentence   phone indices -> SentenceModel
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property

import numpy as np

from talkface.dbn.kernels import tile_sentence
from talkface.errors import ParameterError

WIDTH = 4  # predecessors per joint state: self, audio step, visual step, both


def _check_positive_int(name: str, value: object, minimum: int) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < minimum:
        raise ParameterError(f"{name} must be an integer >= {minimum}; got {value!r}")
    return int(value)


@dataclass(frozen=True)
class Topology:
    """Joint states and allowed transitions of one two-chain phone model.

    Parameters
    ----------
    n_audio, n_visual : int >= 1
        States of the audio and of the visual chain.
    max_async : int >= 0
        Largest allowed ``|i_a - i_v|``.  It must let the chains reach the exit state, i.e. be at
        least ``|n_audio - n_visual|``.

    Attributes
    ----------
    states : ndarray of shape (K, 2)
        The joint states ``(i_a, i_v)`` in lexicographic order; ``states[0] == (0, 0)`` is the
        entry and ``states[-1] == (n_audio-1, n_visual-1)`` the exit state.
    n_states : int
        ``K``; Table 3 of the paper: [3,3]/1 -> 7, [3,3]/2 -> 9, [4,4]/1,2,3 -> 10, 14, 16.
    arcs : ndarray of shape (n_arcs, 2)
        ``(src, dst)`` joint-state indices of every allowed arc; ``dst == K`` is the exit arc.
    allowed_transitions : ndarray of bool, shape (K, K + 1)
        Dense view of ``arcs``; the last column is the exit.

    Examples
    --------
    >>> Topology(3, 3, 2).n_states
    9
    """

    n_audio: int
    n_visual: int
    max_async: int

    def __post_init__(self) -> None:
        _check_positive_int("n_audio", self.n_audio, 1)
        _check_positive_int("n_visual", self.n_visual, 1)
        _check_positive_int("max_async", self.max_async, 0)
        if self.max_async < abs(self.n_audio - self.n_visual):
            raise ParameterError(
                f"max_async must be >= |n_audio - n_visual| = {abs(self.n_audio - self.n_visual)}"
                f" so that the exit state is reachable; got {self.max_async}"
            )

    @cached_property
    def states(self) -> np.ndarray:
        pairs = [
            (a, v)
            for a in range(self.n_audio)
            for v in range(self.n_visual)
            if abs(a - v) <= self.max_async
        ]
        out = np.array(pairs, dtype=np.int64).reshape(-1, 2)
        out.setflags(write=False)
        return out

    @property
    def n_states(self) -> int:
        return int(self.states.shape[0])

    @cached_property
    def index(self) -> dict[tuple[int, int], int]:
        """Map ``(i_a, i_v)`` -> joint-state index."""
        return {(int(a), int(v)): k for k, (a, v) in enumerate(self.states)}

    @property
    def exit_state(self) -> int:
        return self.n_states - 1

    @cached_property
    def arcs(self) -> np.ndarray:
        K = self.n_states
        arcs = []
        for k, (a, v) in enumerate(self.states):
            for da in (0, 1):
                for dv in (0, 1):
                    tgt = self.index.get((int(a) + da, int(v) + dv))
                    if tgt is not None:
                        arcs.append((k, tgt))
            if k == self.exit_state:
                arcs.append((k, K))
        out = np.array(arcs, dtype=np.int64)
        out.setflags(write=False)
        return out

    @property
    def n_arcs(self) -> int:
        return int(self.arcs.shape[0])

    @cached_property
    def arc_steps(self) -> np.ndarray:
        """``(n_arcs, 2)`` array of 0/1: does the audio / visual chain advance on each arc?

        The exit arc counts as both chains advancing (past their last states).
        """
        steps = np.ones((self.n_arcs, 2), dtype=np.int64)
        inner = self.arcs[:, 1] < self.n_states
        src = self.states[self.arcs[inner, 0]]
        dst = self.states[self.arcs[inner, 1]]
        steps[inner] = dst - src
        steps.setflags(write=False)
        return steps

    @property
    def allowed_transitions(self) -> np.ndarray:
        out = np.zeros((self.n_states, self.n_states + 1), dtype=bool)
        out[self.arcs[:, 0], self.arcs[:, 1]] = True
        return out

    @cached_property
    def min_duration(self) -> int:
        """Fewest frames a token of this phone can occupy (diagonal steps as far as possible)."""
        return max(self.n_audio, self.n_visual)

    @cached_property
    def template(self) -> tuple[np.ndarray, np.ndarray]:
        """Phone-level predecessor table.

        Returns
        -------
        pred : ndarray of int, shape (K, WIDTH)
            Predecessor joint state of each slot, ``-1`` if the slot is empty.  Slot 1 of the
            entry state is reserved for the previous phone's exit arc.
        arc : ndarray of int, shape (K, WIDTH)
            Arc index (into :attr:`arcs`) of each slot, ``-1`` if empty.
        """
        K = self.n_states
        pred = -np.ones((K, WIDTH), dtype=np.int64)
        arc = -np.ones((K, WIDTH), dtype=np.int64)
        fill = np.ones(K, dtype=np.int64)  # slot 0 is the self loop
        fill[0] = 2  # slot 1 of the entry state: the previous phone's exit
        for n, (s, d) in enumerate(self.arcs):
            if d == K:
                continue
            if s == d:
                slot = 0
            else:
                slot = fill[d]
                fill[d] += 1
            pred[d, slot] = s
            arc[d, slot] = n
        return pred, arc

    @cached_property
    def offsets(self) -> np.ndarray:
        """Distinct ``s - pred`` offsets of arcs in a sentence model (the diagonals), sorted.

        Within a phone they come from the self loop and the three steps; the exit of one phone
        into the entry of the next is offset 1 (last state of phone l, first of phone l + 1).
        """
        pred, _ = self.template
        k = np.repeat(np.arange(self.n_states)[:, None], WIDTH, axis=1)
        d = (k - pred)[pred >= 0]
        out = np.unique(np.concatenate([d, [0, 1]])).astype(np.int64)
        out.setflags(write=False)
        return out

    @cached_property
    def diagonal_template(self) -> tuple[np.ndarray, int, int]:
        """The phone's arcs by diagonal, what :func:`tile_sentence` tiles.

        Returns
        -------
        arc : ndarray of int, shape (M, K)
            Arc index (into :attr:`arcs`) of the arc ``k - offsets[m] -> k`` inside the
            phone, -1 where there is none.
        entry : int
            The diagonal (``offsets[entry] == 1``) of the arc from the previous phone's exit
            state into this phone's entry state.
        exit_arc : int
            Index of the exit arc in :attr:`arcs`.
        """
        pred, arc = self.template
        offsets = self.offsets
        out = -np.ones((offsets.size, self.n_states), dtype=np.int64)
        k, j = np.nonzero(pred >= 0)
        out[np.searchsorted(offsets, k - pred[k, j]), k] = arc[k, j]
        out.setflags(write=False)
        entry = int(np.searchsorted(offsets, 1))
        exit_arc = int(np.flatnonzero(self.arcs[:, 1] == self.n_states)[0])
        return out, entry, exit_arc

    def to_dict(self) -> dict[str, int]:
        return {"n_audio": self.n_audio, "n_visual": self.n_visual, "max_async": self.max_async}


@dataclass(frozen=True, eq=False)
class SentenceModel:
    """Index structure of a sentence model (phone models concatenated); no probabilities.

    Attributes
    ----------
    phone_ids : ndarray of int, shape (L,)
        Model phone index of each position.
    pred : ndarray of int, shape (S, WIDTH)
        Predecessor of each slot (``S = L * K``); empty slots point at state 0 with arc -1.
    arc : ndarray of int, shape (S, WIDTH)
        Flat arc index ``phone * n_arcs + arc`` of each slot into a ``(P, n_arcs)`` table, -1 empty.
    final_arc : int
        Flat arc index of the last phone's exit arc (the final weight of the last state).
    audio_col, visual_col : ndarray of int, shape (S,)
        Column of each joint state in the utterance-local per-chain emission tables.
    audio_states, visual_states : ndarray of int, shape (Sa,), (Sv,)
        Flat chain-state index ``phone * N + i`` of each local emission column.
    position : ndarray of int, shape (S,)
        Phone position ``l`` of each joint state.
    offsets : ndarray of int, shape (M,)
        Diagonal offsets (see :attr:`Topology.offsets`).
    dia_arc : ndarray of int, shape (M, S)
        Flat arc index of the arc ``s - offsets[m] -> s``, -1 where there is none.
    chain_positions : tuple of ndarray of int
        The chain states of the sentence by *position* (untied: ``l * N + i``), for the
        scaled forward pass, which exponentiates a frame's emissions over the contiguous range
        of positions its window spans (no per-state bookkeeping of the tied columns):
        ``(audio_pos, visual_pos, audio_pos_col, visual_pos_col)``, the position of each joint
        state's audio chain state (S,) and the emission column of each audio position
        (L * Na,), so ``audio_col == audio_pos_col[audio_pos]`` (likewise visual).
    """

    topology: Topology
    phone_ids: np.ndarray
    pred: np.ndarray
    arc: np.ndarray
    final_arc: int
    audio_col: np.ndarray
    visual_col: np.ndarray
    audio_states: np.ndarray
    visual_states: np.ndarray
    position: np.ndarray = field(repr=False)
    offsets: np.ndarray = field(repr=False, default_factory=lambda: np.zeros(0, np.int64))
    dia_arc: np.ndarray = field(repr=False, default_factory=lambda: np.zeros((0, 0), np.int64))
    chain_positions: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray] = field(
        repr=False, default=())

    @property
    def n_states(self) -> int:
        return int(self.pred.shape[0])

    @property
    def min_duration(self) -> int:
        return int(self.phone_ids.size * self.topology.min_duration)

    @cached_property
    def column_groups(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """CSR lists of the joint states behind each emission column.

        Returns ``(a_ptr, a_idx, v_ptr, v_idx)``: the joint states whose audio column is ``j``
        are ``a_idx[a_ptr[j]:a_ptr[j + 1]]`` (likewise visual); the kernels sum posteriors over
        them to get chain-state occupancies.
        """
        out = []
        for col, n in ((self.audio_col, self.audio_states.size),
                       (self.visual_col, self.visual_states.size)):
            order = np.argsort(col, kind="stable").astype(np.int64)
            ptr = np.concatenate([[0], np.cumsum(np.bincount(col, minlength=n))]).astype(np.int64)
            out += [ptr, order]
        return tuple(out)

    def local_states(self) -> np.ndarray:
        """``(S, 2)`` chain states ``(i_a, i_v)`` of each sentence joint state."""
        return np.tile(self.topology.states, (self.phone_ids.size, 1))


def build_sentence(
    topology: Topology, phone_ids: np.ndarray, n_arcs: int | None = None
) -> SentenceModel:
    """Concatenate phone models ``phone_ids`` (model phone indices) into a sentence model.

    Emission columns are shared by repeated phones (tying), so the per-chain emission tables of
    an utterance have one column per distinct chain state, not per joint state.
    """
    phone_ids = np.asarray(phone_ids, dtype=np.int64)
    if phone_ids.ndim != 1 or phone_ids.size == 0:
        raise ParameterError("a sentence needs at least one phone")
    K = topology.n_states
    n_arcs = topology.n_arcs if n_arcs is None else n_arcs
    if phone_ids.min() < 0:
        raise ParameterError(f"phone indices must be >= 0; got {int(phone_ids.min())}")
    L = phone_ids.size
    tpred, tarc = topology.template
    tdia, entry, exit_arc = topology.diagonal_template
    offs = (np.arange(L) * K)[:, None, None]
    pred = np.where(tpred[None] >= 0, tpred[None] + offs, -1)
    arc = np.where(tarc[None] >= 0, tarc[None] + (phone_ids * n_arcs)[:, None, None], -1)
    # The exit arc of phone l-1 feeds the entry state of phone l (slot 1).
    pred[1:, 0, 1] = (np.arange(L - 1) * K + K - 1)
    arc[1:, 0, 1] = phone_ids[:-1] * n_arcs + exit_arc
    pred = pred.reshape(L * K, WIDTH)
    arc = arc.reshape(L * K, WIDTH)
    pred[pred < 0] = 0  # empty slots point at state 0 (their arc is -1)
    offsets = topology.offsets
    S = L * K
    dia_arc = np.empty((offsets.size, S), dtype=np.int64)
    cols = np.empty((2, S), dtype=np.int64)
    pos = np.empty((2, S), dtype=np.int64)
    a_states = np.empty(L * topology.n_audio, dtype=np.int64)
    v_states = np.empty(L * topology.n_visual, dtype=np.int64)
    a_pos_col = np.empty(L * topology.n_audio, dtype=np.int64)
    v_pos_col = np.empty(L * topology.n_visual, dtype=np.int64)
    n_unique, final_arc = tile_sentence(
        phone_ids, tdia, entry, exit_arc, n_arcs, topology.states, topology.n_audio,
        topology.n_visual, dia_arc, cols[0], cols[1], a_states, v_states, pos[0], pos[1],
        a_pos_col, v_pos_col)
    return SentenceModel(
        topology=topology,
        phone_ids=phone_ids,
        pred=np.ascontiguousarray(pred),
        arc=np.ascontiguousarray(arc),
        final_arc=int(final_arc),
        audio_col=cols[0],
        visual_col=cols[1],
        audio_states=a_states[:n_unique * topology.n_audio],
        visual_states=v_states[:n_unique * topology.n_visual],
        position=np.repeat(np.arange(L), K),
        offsets=offsets,
        dia_arc=dia_arc,
        chain_positions=(pos[0], pos[1], a_pos_col, v_pos_col),
    )


