"""Joint-state paths through a phone model and their statistics (Sec. 4.3, Table 2).

A *path* is the sequence of distinct joint states ``(i_a, i_v)`` a phone token passes through,
from the entry ``(0, 0)`` to the exit ``(N_a - 1, N_v - 1)``, with durations ignored (repeats
collapsed).  Paths are tuples of ``(int, int)`` tuples, so they can key a ``Counter``.  The path
classes and the "mode" of APV/VPA paths are defined in ``docs/metrics.md``.

Public API
----------
collapse_path         one token's frame-level joint states -> its path
enumerate_paths       every entry-to-exit path of a Topology
n_paths, entropy_bound  how many there are; log2 of that (3.459 bits for [3,3]/1)
path_distribution     tokens -> Counter of paths
path_entropy          Counter / counts -> entropy in bits
most_frequent_path    (path, share) of the commonest path
classify_path         SYNC, APV, VPA, VCA, ACV or MIXED
path_mode             bitmask of the transitions the leading chain is ahead at
path_label            class plus mode, e.g. "APV3" (the paper's label)
class_shares          tokens or Counter -> share of each class
format_path           "(0,0)-(1,0)-(2,1)-(2,2)"
"""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Iterable, Mapping, Sequence

import numpy as np

from talkface.dbn.topology import Topology
from talkface.errors import ParameterError

Path = tuple[tuple[int, int], ...]

PATH_CLASSES = ("SYNC", "APV", "VPA", "VCA", "ACV", "MIXED")
_STEPS = {(1, 0), (0, 1), (1, 1)}


def collapse_path(token: Sequence | np.ndarray, topology: Topology | None = None) -> Path:
    """The distinct joint states one phone token visits, in order (durations ignored).

    ``(T,) or (T, 2) -> Path``

    Parameters
    ----------
    token : array-like of shape (T,) or (T, 2)
        Joint-state indices into ``topology.states`` (needs ``topology``), or ``(i_a, i_v)``
        pairs, one per frame of the token.
    topology : Topology, optional
        When given, the path must also stay inside its band and end at its exit state.

    Returns
    -------
    tuple of (int, int)
        Starts at ``(0, 0)``; each step advances one or both chains by one state.

    Raises
    ------
    ParameterError
        An empty token, indices without a topology, or a step no phone model allows.
    """
    arr = np.asarray(token)
    if arr.size == 0:
        raise ParameterError("a phone token needs at least one frame")
    if arr.ndim == 1:
        if topology is None:
            raise ParameterError("joint-state indices need a topology to map them to (i_a, i_v)")
        if arr.min() < 0 or arr.max() >= topology.n_states:
            raise ParameterError(f"joint-state index out of range 0..{topology.n_states - 1}")
        arr = topology.states[arr]
    if arr.ndim != 2 or arr.shape[1] != 2:
        raise ParameterError(f"token must be (T,) indices or (T, 2) pairs; got shape {arr.shape}")
    arr = arr.astype(np.int64)
    keep = np.concatenate([[True], np.any(arr[1:] != arr[:-1], axis=1)])
    path = tuple((int(a), int(v)) for a, v in arr[keep])
    _check_path(path, topology)
    return path


def _check_path(path: Path, topology: Topology | None) -> None:
    if path[0] != (0, 0):
        raise ParameterError(f"a phone path starts at the entry (0, 0); got {path[0]}")
    for s, d in zip(path[:-1], path[1:], strict=False):
        if (d[0] - s[0], d[1] - s[1]) not in _STEPS:
            raise ParameterError(f"step {s} -> {d} is not allowed in a left-to-right phone model")
    if topology is not None:
        if any(abs(a - v) > topology.max_async for a, v in path):
            raise ParameterError(f"path leaves the asynchrony band {topology.max_async}")
        exit_state = (topology.n_audio - 1, topology.n_visual - 1)
        if path[-1] != exit_state:
            raise ParameterError(f"path ends at {path[-1]}, not at the exit {exit_state}")


def enumerate_paths(topology: Topology) -> list[Path]:
    """Every path from the entry ``(0, 0)`` to the exit ``(N_a-1, N_v-1)`` of ``topology``.

    Depth-first over the arcs that change state, so paths come out in lexicographic order of
    their state sequences.
    """
    index = topology.index
    goal = (topology.n_audio - 1, topology.n_visual - 1)
    out: list[Path] = []

    def walk(prefix: list[tuple[int, int]]) -> None:
        a, v = prefix[-1]
        if (a, v) == goal:
            out.append(tuple(prefix))
            return
        for da, dv in sorted(_STEPS, key=lambda s: (s[0], s[1])):
            nxt = (a + da, v + dv)
            if nxt in index:
                prefix.append(nxt)
                walk(prefix)
                prefix.pop()

    walk([(0, 0)])
    # sorting pins the order regardless of the step order above
    return sorted(out)


def n_paths(topology: Topology) -> int:
    """Number of distinct entry-to-exit paths (by dynamic programming over the band)."""
    count = {(0, 0): 1}
    for a, v in sorted(topology.index, key=lambda s: (s[0] + s[1], s)):
        if (a, v) == (0, 0):
            continue
        count[(a, v)] = sum(count.get((a - da, v - dv), 0) for da, dv in _STEPS)
    return count[(topology.n_audio - 1, topology.n_visual - 1)]


def entropy_bound(topology: Topology) -> float:
    """Largest possible path entropy in bits, ``log2(n_paths)``: 3.459 for [3,3]/1."""
    return math.log2(n_paths(topology))


def path_distribution(
    tokens: Iterable[Sequence | np.ndarray], topology: Topology | None = None
) -> Counter[Path]:
    """Count the collapsed path of every token (see :func:`collapse_path`)."""
    return Counter(collapse_path(t, topology) for t in tokens)


def path_entropy(counts: Mapping[object, float] | Sequence[float] | np.ndarray) -> float:
    r"""Entropy of a path distribution in bits, :math:`H = -\sum_k p_k \log_2 p_k`.

    Parameters
    ----------
    counts : mapping of path to count, or array-like of counts
        Non-negative, not all zero; zero counts contribute nothing.
    """
    c = np.asarray(list(counts.values()) if isinstance(counts, Mapping) else counts, float)
    if c.ndim != 1 or c.size == 0 or (c < 0).any() or not np.isfinite(c).all() or c.sum() <= 0:
        raise ParameterError("counts must be a non-empty vector of non-negative, finite values")
    p = c[c > 0] / c.sum()
    return float(max(0.0, -np.sum(p * np.log2(p))))


def most_frequent_path(counts: Mapping[Path, int]) -> tuple[Path, float]:
    """The commonest path and its share; ties go to the lexicographically smallest path."""
    if not counts or sum(counts.values()) <= 0:
        raise ParameterError("counts is empty")
    path = min(counts, key=lambda k: (-counts[k], k))
    return path, counts[path] / sum(counts.values())


def _entry_times(path: Path, chain: int, n: int) -> list[int]:
    """Path position at which ``chain`` first reaches each of its states ``1..n-1``."""
    return [next(k for k, s in enumerate(path) if s[chain] >= j) for j in range(1, n)]


def classify_path(path: Path) -> str:
    """The audio/visual timing class of one path (definitions in docs/metrics.md).

    With ``lead_k = i_a - i_v`` at each state of the path and ``tau_a(j)``, ``tau_v(j)`` the
    positions at which the audio / visual chain enters its state ``j``:

    - ``SYNC``  every ``lead_k = 0`` (all transitions joint);
    - ``APV``   some ``lead_k > 0``, none ``< 0`` (audio transitions ahead of visual ones);
    - ``VPA``   some ``lead_k < 0``, none ``> 0`` (visual ahead);
    - ``VCA``   the visual chain leaves its first state before the audio chain and reaches its
      last state after it: ``tau_v(1) < tau_a(1)`` and ``tau_v(N_v-1) > tau_a(N_a-1)``;
    - ``ACV``   the mirror image: ``tau_a(1) < tau_v(1)`` and ``tau_a(N_a-1) > tau_v(N_v-1)``;
    - ``MIXED`` both signs of lead, but neither containment.

    "Ahead" compares state indices, so the classes are meaningful for ``N_a = N_v`` (the
    paper's models).  A path that never leaves ``(0, 0)`` (a one-state phone) is ``SYNC``.
    """
    _check_path(path, None)
    lead = [a - v for a, v in path]
    if all(x == 0 for x in lead):
        return "SYNC"
    if min(lead) >= 0:
        return "APV"
    if max(lead) <= 0:
        return "VPA"
    # Both signs occur, so both chains have >= 2 states and the entry times below exist.
    na, nv = path[-1][0] + 1, path[-1][1] + 1
    ta, tv = _entry_times(path, 0, na), _entry_times(path, 1, nv)
    if tv[0] < ta[0] and tv[-1] > ta[-1]:
        return "VCA"
    if ta[0] < tv[0] and ta[-1] > tv[-1]:
        return "ACV"
    return "MIXED"


def path_mode(path: Path) -> int:
    """Which transitions the leading chain of an APV or VPA path is ahead at, as a bitmask.

    ``mode = sum_j 2**(j-1) [tau_lead(j) < tau_lag(j)]`` over ``j = 1 .. min(N_a, N_v) - 1``:
    for [3,3], APV1 = audio ahead at its first transition only, APV2 = at its second only,
    APV3 = at both (the audio chain leads through the whole phone).  0 for SYNC; for the other
    classes the audio-ahead bits are returned (only APV/VPA modes are labelled).
    """
    cls = classify_path(path)
    if cls == "SYNC":
        return 0
    n = min(path[-1]) + 1
    ta, tv = _entry_times(path, 0, n), _entry_times(path, 1, n)
    first, second = (tv, ta) if cls == "VPA" else (ta, tv)
    return sum(1 << j for j in range(n - 1) if first[j] < second[j])


def path_label(path: Path) -> str:
    """Class name with the mode appended for APV and VPA paths, e.g. ``"APV3"``, ``"VCA"``."""
    cls = classify_path(path)
    return f"{cls}{path_mode(path)}" if cls in ("APV", "VPA") else cls


def class_shares(
    tokens: Mapping[Path, int] | Iterable[Sequence | np.ndarray],
    topology: Topology | None = None,
) -> dict[str, float]:
    """Share of each path class (all of :data:`PATH_CLASSES`, summing to 1).

    Parameters
    ----------
    tokens : Counter of paths, or iterable of tokens
        A :func:`path_distribution` result, or raw tokens as for :func:`collapse_path`.
    topology : Topology, optional
        Passed to :func:`collapse_path` for raw tokens.
    """
    counts = tokens if isinstance(tokens, Mapping) else path_distribution(tokens, topology)
    total = sum(counts.values())
    if total <= 0:
        raise ParameterError("no paths to classify")
    out = dict.fromkeys(PATH_CLASSES, 0.0)
    for path, c in counts.items():
        out[classify_path(path)] += c / total
    return out


def format_path(path: Path) -> str:
    """A compact, JSON-key-friendly spelling: ``"(0,0)-(1,0)-(2,1)-(2,2)"``."""
    return "-".join(f"({a},{v})" for a, v in path)
