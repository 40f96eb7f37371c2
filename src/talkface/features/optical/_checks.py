"""Input checks and small helpers on marker arrays (T, M, 3)."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from talkface.errors import ParameterError


def _check_markers(markers: np.ndarray, name: str) -> np.ndarray:
    x = np.asarray(markers, dtype=np.float64)
    if x.ndim != 3 or x.shape[2] != 3:
        raise ParameterError(f"{name} must have shape (T, M, 3); got {x.shape}")
    return x


def _check_labels(x: np.ndarray, labels: Sequence[str]) -> tuple[str, ...]:
    labels = tuple(labels)
    if len(labels) != x.shape[1]:
        raise ParameterError(f"{len(labels)} labels for {x.shape[1]} markers")
    return labels


def _missing(x: np.ndarray) -> np.ndarray:
    """(T, M, 3) -> (T, M) True where any coordinate is not finite (the marker was not seen)."""
    return ~np.isfinite(x).all(axis=2)


def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """(T,) bool -> [(start, length)] of the True runs."""
    d = np.diff(np.concatenate([[0], mask.astype(np.int8), [0]]))
    starts = np.flatnonzero(d == 1)
    ends = np.flatnonzero(d == -1)
    return [(int(s), int(e - s)) for s, e in zip(starts, ends, strict=True)]
