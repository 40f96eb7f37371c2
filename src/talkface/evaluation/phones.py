"""Phone recognition and alignment scores: phone error rate and boundary errors.

PER = (substitutions + deletions + insertions) / reference length, over the phone sequences
with silence removed (the usual convention: the recogniser is not scored on pauses), the
Levenshtein distance of :func:`talkface.dbn.recognition.edit_distance`. Boundary errors
compare the start times of the phones a minimum-edit alignment pairs with an identical
reference phone (what a forced aligner is judged on against hand-placed boundaries).

Public API
----------
phone_error_rate, matched_pairs, boundary_errors
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from talkface.corpus.formats import Segment
from talkface.dbn.recognition import edit_distance
from talkface.features.phones import is_silence


def _speech(segments: Sequence[Segment]) -> list[Segment]:
    return [s for s in segments if not is_silence(s.label)]


def phone_error_rate(ref: Sequence[Segment], hyp: Sequence[Segment]) -> tuple[int, int]:
    """``(errors, reference phones)`` with silence removed from both; PER = errors / phones."""
    r, h = [s.label for s in _speech(ref)], [s.label for s in _speech(hyp)]
    return edit_distance(r, h), len(r)


def matched_pairs(ref: Sequence[str], hyp: Sequence[str]) -> list[tuple[int, int]]:
    """Index pairs ``(i, j)`` with ``ref[i] == hyp[j]`` on one minimum-edit alignment."""
    n, m = len(ref), len(hyp)
    d = np.zeros((n + 1, m + 1), dtype=np.int64)
    d[:, 0], d[0, :] = np.arange(n + 1), np.arange(m + 1)
    for i in range(1, n + 1):
        for j in range(1, m + 1):
            d[i, j] = min(d[i - 1, j] + 1, d[i, j - 1] + 1,
                          d[i - 1, j - 1] + (ref[i - 1] != hyp[j - 1]))
    pairs = []
    i, j = n, m
    while i > 0 and j > 0:
        if d[i, j] == d[i - 1, j - 1] + (ref[i - 1] != hyp[j - 1]):
            if ref[i - 1] == hyp[j - 1]:
                pairs.append((i - 1, j - 1))
            i, j = i - 1, j - 1
        elif d[i, j] == d[i - 1, j] + 1:
            i -= 1
        else:
            j -= 1
    return pairs[::-1]


def boundary_errors(ref: Sequence[Segment], hyp: Sequence[Segment]) -> np.ndarray:
    """|start time difference| in seconds of every hypothesis phone matched to an identical
    reference phone (silence removed), shape (n_matched,)."""
    r, h = _speech(ref), _speech(hyp)
    pairs = matched_pairs([s.label for s in r], [s.label for s in h])
    return np.array([abs(r[i].start - h[j].start) for i, j in pairs], dtype=np.float64)
