"""State paths (Table 2): enumeration against a brute-force lattice oracle, classes, entropy."""

from __future__ import annotations

import itertools
import math
from collections import Counter

import numpy as np
import pytest

from talkface.dbn.topology import Topology
from talkface.errors import ParameterError
from talkface.evaluation.paths import (
    PATH_CLASSES,
    class_shares,
    classify_path,
    collapse_path,
    entropy_bound,
    enumerate_paths,
    format_path,
    most_frequent_path,
    n_paths,
    path_distribution,
    path_entropy,
    path_label,
    path_mode,
)

CONFIGS = [(3, 3, 1), (3, 3, 2), (4, 4, 1), (4, 4, 2), (4, 4, 3), (3, 3, 0), (2, 3, 1)]


def brute_force_paths(na: int, nv: int, band: int) -> set[tuple]:
    """Every sequence of (1,0)/(0,1)/(1,1) steps from (0,0) to (na-1, nv-1) inside the band.

    Independent of Topology: tries all step sequences of every feasible length.
    """
    steps = [(1, 0), (0, 1), (1, 1)]
    goal = (na - 1, nv - 1)
    out = set()
    for length in range(max(goal), sum(goal) + 1):
        for seq in itertools.product(steps, repeat=length):
            pos, path = (0, 0), [(0, 0)]
            for da, dv in seq:
                pos = (pos[0] + da, pos[1] + dv)
                path.append(pos)
            if pos == goal and all(abs(a - v) <= band for a, v in path):
                out.add(tuple(path))
    return out


@pytest.mark.parametrize("config", CONFIGS)
def test_enumeration_matches_brute_force(config):
    top = Topology(*config)
    paths = enumerate_paths(top)
    assert len(paths) == len(set(paths))
    assert set(paths) == brute_force_paths(*config)
    assert n_paths(top) == len(paths)


def test_counts_and_the_papers_bound():
    counts = {c: n_paths(Topology(*c)) for c in CONFIGS[:5]}
    # [3,3]/2 and [4,4]/3 are unconstrained: the central Delannoy numbers D(2,2), D(3,3).
    assert counts == {(3, 3, 1): 11, (3, 3, 2): 13, (4, 4, 1): 41, (4, 4, 2): 61, (4, 4, 3): 63}
    assert entropy_bound(Topology(3, 3, 1)) == pytest.approx(math.log2(11))
    assert round(entropy_bound(Topology(3, 3, 1)), 3) == 3.459  # Table 2 caption


def test_uniform_distribution_attains_the_bound():
    top = Topology(3, 3, 1)
    counts = Counter(enumerate_paths(top))
    assert path_entropy(counts) == pytest.approx(entropy_bound(top))


def test_entropy_by_hand():
    assert path_entropy([1, 1]) == pytest.approx(1.0)
    assert path_entropy([2, 1, 1]) == pytest.approx(1.5)
    assert path_entropy([5, 0]) == 0.0
    assert path_entropy({"x": 3, "y": 1}) == pytest.approx(-(0.75 * math.log2(0.75)
                                                             + 0.25 * math.log2(0.25)))


@pytest.mark.parametrize("config", CONFIGS)
def test_every_path_has_exactly_one_class(config):
    for path in enumerate_paths(Topology(*config)):
        assert classify_path(path) in PATH_CLASSES
    shares = class_shares(Counter(enumerate_paths(Topology(*config))))
    assert set(shares) == set(PATH_CLASSES)
    assert sum(shares.values()) == pytest.approx(1.0)


def test_classes_of_the_33_1_model():
    # All 11 paths of [3,3]/1, classified by hand (docs/metrics.md, table of paths).
    expected = {
        "(0,0)-(1,1)-(2,2)": "SYNC",
        "(0,0)-(1,0)-(1,1)-(2,2)": "APV1",
        "(0,0)-(1,1)-(2,1)-(2,2)": "APV2",
        "(0,0)-(1,0)-(1,1)-(2,1)-(2,2)": "APV3",
        "(0,0)-(1,0)-(2,1)-(2,2)": "APV3",
        "(0,0)-(0,1)-(1,1)-(2,2)": "VPA1",
        "(0,0)-(1,1)-(1,2)-(2,2)": "VPA2",
        "(0,0)-(0,1)-(1,1)-(1,2)-(2,2)": "VPA3",
        "(0,0)-(0,1)-(1,2)-(2,2)": "VPA3",
        "(0,0)-(0,1)-(1,1)-(2,1)-(2,2)": "VCA",
        "(0,0)-(1,0)-(1,1)-(1,2)-(2,2)": "ACV",
    }
    got = {format_path(p): path_label(p) for p in enumerate_paths(Topology(3, 3, 1))}
    assert got == expected


def test_mixed_and_longer_examples():
    # [4,4]: visual ahead, then audio ahead, then visual again: starts and ends visual-first.
    mixed = ((0, 0), (0, 1), (1, 1), (2, 1), (2, 2), (2, 3), (3, 3))
    assert classify_path(mixed) == "MIXED"
    # Joint first step, then visual ahead, then audio ahead: the visual chain does not leave
    # its first state before the audio chain (both leave together), so not VCA.
    late = ((0, 0), (1, 1), (1, 2), (2, 2), (3, 2), (3, 3))
    assert classify_path(late) == "MIXED"
    # VCA in a [4,4] model with a synchronous middle
    vca = ((0, 0), (0, 1), (1, 1), (2, 2), (3, 2), (3, 3))
    assert classify_path(vca) == "VCA"
    # audio two states ahead (asynchrony 2), leading at all three transitions
    apv = ((0, 0), (1, 0), (2, 0), (3, 1), (3, 2), (3, 3))
    assert path_label(apv) == "APV7"
    assert path_mode(((0, 0), (1, 1), (2, 2), (3, 3))) == 0


def test_mirror_symmetry(rng):
    # Swapping the chains maps APV<->VPA and VCA<->ACV and keeps the mode.
    swap = {"SYNC": "SYNC", "APV": "VPA", "VPA": "APV", "VCA": "ACV", "ACV": "VCA",
            "MIXED": "MIXED"}
    for path in enumerate_paths(Topology(4, 4, 2)):
        mirrored = tuple((v, a) for a, v in path)
        assert classify_path(mirrored) == swap[classify_path(path)]
        if classify_path(path) in ("APV", "VPA"):
            assert path_mode(mirrored) == path_mode(path)


def test_collapse_pairs_and_indices():
    top = Topology(3, 3, 1)
    frames = [(0, 0), (0, 0), (1, 0), (1, 0), (1, 0), (2, 1), (2, 2), (2, 2)]
    path = ((0, 0), (1, 0), (2, 1), (2, 2))
    assert collapse_path(frames) == path
    assert collapse_path(np.array(frames), top) == path
    idx = [top.index[f] for f in frames]
    assert collapse_path(idx, top) == path


def test_distribution_most_frequent_and_shares():
    top = Topology(3, 3, 1)
    tokens = (
        [[(0, 0), (1, 0), (2, 1), (2, 2)]] * 3
        + [[(0, 0), (0, 0), (0, 1), (1, 1), (2, 1), (2, 2)]] * 2
        + [[(0, 0), (1, 1), (2, 2), (2, 2)]] * 5
    )
    dist = path_distribution(tokens, top)
    assert sum(dist.values()) == 10 and len(dist) == 3
    path, share = most_frequent_path(dist)
    assert path == ((0, 0), (1, 1), (2, 2)) and share == 0.5
    assert path_entropy(dist) == pytest.approx(-(0.3 * math.log2(0.3) + 0.2 * math.log2(0.2)
                                                 + 0.5 * math.log2(0.5)))
    shares = class_shares(tokens, top)
    assert shares["APV"] == pytest.approx(0.3)
    assert shares["VCA"] == pytest.approx(0.2)
    assert shares["SYNC"] == pytest.approx(0.5)
    assert class_shares(dist) == shares


def test_tie_breaks_to_smallest_path():
    a, b = ((0, 0), (1, 1), (2, 2)), ((0, 0), (1, 0), (1, 1), (2, 2))
    assert most_frequent_path({a: 2, b: 2}) == (b, 0.5)


@pytest.mark.parametrize(
    ("token", "use_topology", "match"),
    [
        ([], False, "at least one frame"),
        ([0, 1, 2], False, "need a topology"),
        ([0, 99], True, "out of range"),
        ([(1, 0), (1, 1)], False, "starts at the entry"),
        ([(0, 0), (2, 0)], False, "not allowed"),
        ([(0, 0), (1, 1), (0, 1)], False, "not allowed"),
        ([(0, 0), (1, 0), (2, 0)], True, "band"),
        ([(0, 0), (1, 1)], True, "not at the exit"),
        (np.zeros((2, 3)), False, "shape"),
    ],
)
def test_bad_tokens(token, use_topology, match):
    with pytest.raises(ParameterError, match=match):
        collapse_path(token, Topology(3, 3, 1) if use_topology else None)


def test_bad_counts():
    for bad in ([], [0, 0], [-1, 2], [np.inf]):
        with pytest.raises(ParameterError, match="counts"):
            path_entropy(bad)
    with pytest.raises(ParameterError, match="empty"):
        most_frequent_path({})
    with pytest.raises(ParameterError, match="no paths"):
        class_shares(Counter())
