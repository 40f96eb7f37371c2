"""Phone recognition from audio alone: a phone loop over the DBNs' joint states.

``talkface animate`` needs the phone sequence of the speech (Sec. 2.3 decodes over the sentence
model of a known transcription). A user with no labels gets them from this recogniser: every
phone model of a :class:`~talkface.dbn.models.PhoneDBNSet` in a loop, entered at its first
joint state and left through its exit arc, phone-to-phone transitions weighted by a smoothed
phone bigram estimated from the training labels, emissions from the audio chain only (the
joint state's audio Gaussian, as in audio-only decoding). One Viterbi pass gives the phone
sequence and its boundaries; the synthesis then decodes that sequence as if it had been
given.

Scores: ``log p(audio, states | phones) + lm_weight * log P(phones) + insertion_penalty *
n_phones``. The per-frame audio log-likelihoods of 15 cepstra dwarf a log bigram
probability, so the language model is weighted as in HTK's ``HVite -s`` (``DEFAULT_LM_WEIGHT``
= 5, a common choice for phone recognition with a bigram; not tuned on the built-in corpus).

Public API
----------
PhoneBigram        smoothed phone bigram with sentence start and end, from label sequences
recognize_phones   Viterbi phone loop: audio (T, D_a) -> [(phone, start, end_exclusive), ...]
edit_distance      Levenshtein distance between two label sequences (for phone error rates)
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from talkface.dbn.emissions import chain_log_likelihoods
from talkface.errors import ParameterError

#: Language-model weight (HTK's grammar scale factor) and per-phone insertion log-penalty.
DEFAULT_LM_WEIGHT = 5.0
DEFAULT_INSERTION_PENALTY = 0.0
#: Additive smoothing of the bigram counts (every phone pair stays possible).
DEFAULT_SMOOTHING = 0.5


@dataclass(frozen=True)
class PhoneBigram:
    """A phone bigram with sentence boundaries, kept as counts (so it can be saved as data).

    Attributes
    ----------
    phones : tuple of str, length P
    counts : ndarray of shape (P + 1, P + 1)
        Row ``P`` is the sentence start, column ``P`` the sentence end: ``counts[a, b]`` is
        how often phone b followed phone a in the training labels.
    smoothing : float
        Added to every count before normalising.
    """

    phones: tuple[str, ...]
    counts: np.ndarray
    smoothing: float = DEFAULT_SMOOTHING

    def __post_init__(self) -> None:
        n = len(self.phones)
        if self.counts.shape != (n + 1, n + 1) or not np.all(self.counts >= 0):
            raise ParameterError(f"phone bigram: expected ({n + 1}, {n + 1}) counts >= 0, got "
                                 f"shape {np.shape(self.counts)}")
        if not self.smoothing > 0:
            # an unseen phone's row would be 0 / 0
            raise ParameterError(f"phone bigram: smoothing must be > 0, got {self.smoothing}")

    @classmethod
    def from_sequences(cls, phones: Sequence[str], sequences: Sequence[Sequence[str]],
                       smoothing: float = DEFAULT_SMOOTHING) -> PhoneBigram:
        """Count the bigrams of label sequences over the phone set ``phones``."""
        index = {p: i for i, p in enumerate(phones)}
        n = len(phones)
        counts = np.zeros((n + 1, n + 1))
        for seq in sequences:
            ids = [n] + [index[p] for p in seq] + [n]
            np.add.at(counts, (ids[:-1], ids[1:]), 1.0)
        return cls(tuple(phones), counts, float(smoothing))

    def to_dict(self) -> dict:
        whole = np.array_equal(self.counts, np.round(self.counts))
        counts = self.counts.astype(int) if whole else self.counts
        return {"phones": list(self.phones), "counts": counts.tolist(),
                "smoothing": self.smoothing}

    @classmethod
    def from_dict(cls, doc: dict) -> PhoneBigram:
        counts = np.asarray(doc["counts"], dtype=np.float64)
        return cls(tuple(doc["phones"]), counts, float(doc.get("smoothing", DEFAULT_SMOOTHING)))

    def log_probs(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(log_start (P,), log_next (P, P), log_end (P,))``, each row normalised over the
        phones and the sentence end (the start row over the phones only)."""
        c = self.counts + self.smoothing
        n = len(self.phones)
        start = c[n, :n] / c[n, :n].sum()
        rows = c[:n] / c[:n].sum(axis=1, keepdims=True)
        return np.log(start), np.log(rows[:, :n]), np.log(rows[:, n])


def _phone_tables(dbn) -> tuple[np.ndarray, np.ndarray]:
    """Per phone, the log transition table (P, K, K + 1) (last column: exit) and the joint
    states' audio-state index (K,)."""
    topo = dbn.topology
    K = topo.n_states
    A = np.zeros((len(dbn.phones), K, K + 1))
    A[:, topo.arcs[:, 0], topo.arcs[:, 1]] = dbn.arc_p
    with np.errstate(divide="ignore"):
        return np.log(A), topo.states[:, 0]


def recognize_phones(
    dbn,
    audio: np.ndarray,
    bigram: PhoneBigram | None = None,
    *,
    lm_weight: float = DEFAULT_LM_WEIGHT,
    insertion_penalty: float = DEFAULT_INSERTION_PENALTY,
) -> tuple[list[tuple[str, int, int]], float]:
    """The best phone sequence and segmentation of an utterance (audio only).

    Parameters
    ----------
    dbn : PhoneDBNSet
    audio : ndarray of shape (T, D_a)
        The acoustic stream the models were trained on (LPCC by default).
    bigram : PhoneBigram, optional
        Over ``dbn.phones`` (in any order); default: a uniform phone loop.
    lm_weight, insertion_penalty : float
        See the module docstring.

    Returns
    -------
    segments : list of (phone, start, end_exclusive)
        Frame segments covering ``0..T``.
    score : float
        The path's total score (see the module docstring).
    """
    audio = np.asarray(audio, dtype=np.float64)
    Da = dbn.dims[0]
    if audio.ndim != 2 or audio.shape[1] != Da or len(audio) == 0:
        raise ParameterError(f"audio: expected shape (T>0, {Da}), got {audio.shape}")
    P = len(dbn.phones)
    log_a, a_of = _phone_tables(dbn)
    K = log_a.shape[1]
    if bigram is None:
        start, nxt, end = np.full(P, -np.log(P)), np.full((P, P), -np.log(P + 1)), \
            np.full(P, -np.log(P + 1))
    else:
        missing = sorted(set(dbn.phones) - set(bigram.phones))
        if missing:
            raise ParameterError(f"phone bigram: no entry for the model's phones "
                                 f"{' '.join(missing)}")
        order = [bigram.phones.index(p) for p in dbn.phones]
        s0, n0, e0 = bigram.log_probs()
        start, nxt, end = s0[order], n0[np.ix_(order, order)], e0[order]
    start, nxt, end = lm_weight * start, lm_weight * nxt + insertion_penalty, lm_weight * end
    T = len(audio)
    n_a = dbn.topology.n_audio
    la = chain_log_likelihoods(audio, dbn.means_a, dbn.vars_a, np.arange(P * n_a),
                               dbn.config.stream_weights[0], T).reshape(T, P, n_a)
    em = la[:, :, a_of]  # (T, P, K)
    stay, leave = log_a[:, :, :K], log_a[:, :, K]  # (P, K, K), (P, K)
    delta = np.full((P, K), -np.inf)
    delta[:, 0] = start + insertion_penalty + em[0, :, 0]
    back_state = np.zeros((T, P, K), dtype=np.int16)  # previous joint state, -1: entered
    back_phone = np.zeros((T, P), dtype=np.int32)     # the phone left when entering
    exit_state = np.zeros((T, P), dtype=np.int16)     # each phone's best exit at t - 1
    for t in range(1, T):
        cand = delta[:, :, None] + stay                 # (P, from K, to K)
        best = cand.max(axis=1)
        back_state[t] = cand.argmax(axis=1)
        leaving = delta + leave
        exit_state[t] = leaving.argmax(axis=1)
        exit_score = leaving.max(axis=1)                # (P,)
        enter = exit_score[:, None] + nxt               # (from P, to P)
        back_phone[t] = enter.argmax(axis=0)
        enter_best = enter.max(axis=0)
        entered = enter_best > best[:, 0]
        best[:, 0] = np.where(entered, enter_best, best[:, 0])
        back_state[t, entered, 0] = -1
        delta = best + em[t]
    final = (delta + leave).max(axis=1) + end
    if not np.isfinite(final.max()):
        raise ParameterError(f"the utterance has {T} frames, too few for any phone model")
    p = int(np.argmax(final))
    k = int(np.argmax(delta[p] + leave[p]))
    score = float(final[p])
    # walk back, noting each frame's phone and the frames where a phone was entered (a phone
    # may follow itself, so runs of one phone label are not enough to cut segments)
    phone_at = np.empty(T, dtype=np.int64)
    starts = [0]
    for t in range(T - 1, 0, -1):
        phone_at[t] = p
        prev = int(back_state[t, p, k])
        if prev < 0:  # entered phone p at t, from the exit of back_phone[t, p] at t - 1
            starts.append(t)
            q = int(back_phone[t, p])
            k = int(exit_state[t, q])
            p = q
        else:
            k = prev
    phone_at[0] = p
    starts = np.array(sorted(starts))
    ends = np.r_[starts[1:], T]
    segments = [(dbn.phones[int(phone_at[a])], int(a), int(b))
                for a, b in zip(starts, ends, strict=True)]
    return segments, score


def edit_distance(ref: Sequence[str], hyp: Sequence[str]) -> int:
    """Levenshtein distance (substitutions, insertions, deletions all cost 1)."""
    prev = list(range(len(hyp) + 1))
    for i, r in enumerate(ref, 1):
        cur = [i] + [0] * len(hyp)
        for j, h in enumerate(hyp, 1):
            cur[j] = min(prev[j] + 1, cur[j - 1] + 1, prev[j - 1] + (r != h))
        prev = cur
    return prev[-1]
