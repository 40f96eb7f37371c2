"""Joint-state topology and sentence-model structure."""

from __future__ import annotations

import numpy as np
import pytest

from talkface.dbn import Topology, build_sentence
from talkface.errors import ParameterError


@pytest.mark.parametrize(
    ("n", "k", "count"), [((3, 3), 1, 7), ((3, 3), 2, 9), ((4, 4), 1, 10), ((4, 4), 2, 14),
                          ((4, 4), 3, 16)],
)
def test_joint_state_counts_match_table3(n, k, count):
    topo = Topology(*n, k)
    assert topo.n_states == count
    assert np.all(np.abs(topo.states[:, 0] - topo.states[:, 1]) <= k)
    assert tuple(topo.states[0]) == (0, 0)
    assert tuple(topo.states[-1]) == (n[0] - 1, n[1] - 1)


@pytest.mark.parametrize(("n", "k"), [((3, 3), 1), ((3, 3), 2), ((4, 4), 3), ((2, 3), 1)])
def test_arcs_are_left_to_right_single_steps_with_one_exit(n, k):
    topo = Topology(*n, k)
    K = topo.n_states
    allowed = topo.allowed_transitions
    assert allowed.shape == (K, K + 1)
    assert np.all(np.diag(allowed[:, :K]))  # every state has its self loop
    assert allowed[:, K].sum() == 1 and allowed[K - 1, K]  # exit only from the last state
    inner = topo.arcs[topo.arcs[:, 1] < K]
    step = topo.states[inner[:, 1]] - topo.states[inner[:, 0]]
    assert set(map(tuple, step)) <= {(0, 0), (0, 1), (1, 0), (1, 1)}
    assert np.all(allowed.sum(axis=1) <= 4)


@pytest.mark.parametrize(("n", "k"), [((3, 3), 1), ((3, 3), 2), ((4, 4), 2), ((2, 4), 2)])
def test_sentence_models_stay_banded(n, k):
    topo = Topology(*n, k)
    K = topo.n_states
    sen = build_sentence(topo, np.array([0, 1, 0, 2]))
    S = sen.n_states
    assert S == 4 * K
    # Successors per state (self loop and exit included) and predecessors: at most 4 each.
    succ = np.zeros(S, dtype=int)
    real = sen.arc >= 0
    np.add.at(succ, sen.pred[real], 1)
    succ[-1] += 1  # the final exit
    assert succ.max() <= 4
    assert real.sum(axis=1).max() <= 4
    # The exit of phone l enters phone l + 1 at its entry state only.
    cross = (sen.pred // K != np.arange(S)[:, None] // K) & real
    rows, cols = np.nonzero(cross)
    assert set(rows % K) == {0}
    assert np.all(sen.pred[rows, cols] % K == K - 1)
    # Diagonal form: every arc s - d -> s has one of the topology's offsets.
    assert np.count_nonzero(sen.dia_arc >= 0) == real.sum()
    assert sen.min_duration == 4 * max(n)


@pytest.mark.parametrize("n, k", [((3, 3), 2), ((3, 3), 1), ((3, 3), 0), ((2, 4), 2), ((4, 2), 3),
                                  ((1, 1), 0), ((4, 4), 3)])
def test_diagonal_arcs_and_tied_columns_against_the_arc_list(n, k):
    """The compiled tiling against a construction straight from ``Topology.arcs``: each
    phone's arc ``src -> dst`` on diagonal ``dst - src`` of state ``l * K + dst``, the exit of
    phone ``l - 1`` on diagonal 1 of phone ``l``'s entry, nothing else; the tied columns the
    rank of each phone among the distinct phones."""
    topo = Topology(*n, k)
    K, n_arcs = topo.n_states, topo.n_arcs + 3  # a wider (P, n_arcs) table than the phone's
    rng = np.random.default_rng(sum(n) * 10 + k)
    for L in (1, 2, 9):
        ids = rng.integers(0, 7, L)
        sen = build_sentence(topo, ids, n_arcs)
        want = -np.ones((sen.offsets.size, L * K), dtype=np.int64)
        for l in range(L):
            for a, (src, dst) in enumerate(topo.arcs):
                if dst < K:
                    m = int(np.flatnonzero(sen.offsets == dst - src)[0])
                    assert want[m, l * K + dst] == -1
                    want[m, l * K + dst] = ids[l] * n_arcs + a
                elif l + 1 < L:
                    m = int(np.flatnonzero(sen.offsets == 1)[0])
                    assert want[m, (l + 1) * K] == -1
                    want[m, (l + 1) * K] = ids[l] * n_arcs + a
                else:
                    assert sen.final_arc == ids[l] * n_arcs + a
        np.testing.assert_array_equal(sen.dia_arc, want)
        uniq, inv = np.unique(ids, return_inverse=True)
        for col, states, N, chain in ((sen.audio_col, sen.audio_states, n[0], 0),
                                      (sen.visual_col, sen.visual_states, n[1], 1)):
            np.testing.assert_array_equal(
                col, (inv[:, None] * N + topo.states[None, :, chain]).reshape(-1))
            np.testing.assert_array_equal(states, (uniq[:, None] * N + np.arange(N)).reshape(-1))


def test_tied_emission_columns_for_repeated_phones():
    topo = Topology(3, 3, 1)
    sen = build_sentence(topo, np.array([2, 0, 2]))
    assert sen.audio_states.size == 2 * 3  # phones 0 and 2, three audio states each
    K = topo.n_states
    np.testing.assert_array_equal(sen.audio_col[:K], sen.audio_col[2 * K:])
    a_ptr, a_idx, v_ptr, v_idx = sen.column_groups
    assert a_ptr[-1] == sen.n_states and v_ptr[-1] == sen.n_states


@pytest.mark.parametrize(
    ("args", "match"),
    [((0, 3, 1), "n_audio"), ((3, 3, -1), "max_async"), ((2, 4, 1), "exit state"),
     ((3.0, 3, 1), "n_audio")],
)
def test_bad_topology_raises(args, match):
    with pytest.raises(ParameterError, match=match):
        Topology(*args)


@pytest.mark.parametrize("free_end", [False, True])
def test_sentence_arrays_are_their_definition(rng, free_end):
    """The compiled fill of :func:`decoding.sentence_arrays` against the definition written with
    numpy: arcs by diagonals, entry on state 0, the exit (or a free end), and the logs."""
    from talkface.dbn import decoding

    topo = Topology(3, 3, 2)
    sen = build_sentence(topo, np.array([4, 1, 4, 0, 2]))
    arc_p = rng.uniform(0.05, 0.6, size=(5, int(sen.dia_arc.max()) // 5 + 1))
    arc_p[1, 0] = 0.0  # a structural zero inside the flat table: its log must be -inf
    sa = decoding.sentence_arrays(sen, arc_p, free_end=free_end)
    flat = arc_p.reshape(-1)
    dia_p = np.where(sen.dia_arc >= 0, flat[np.maximum(sen.dia_arc, 0)], 0.0)
    final_p = np.zeros(sen.n_states)
    if free_end:
        final_p[:] = 1.0
        dia_p[int(np.flatnonzero(sen.offsets == 0)[0]), -1] = 1.0
    else:
        final_p[-1] = flat[sen.final_arc]
    start_p = np.zeros(sen.n_states)
    start_p[0] = 1.0
    with np.errstate(divide="ignore"):
        for got, want in ((sa.dia_p, dia_p), (sa.start_p, start_p), (sa.final_p, final_p),
                          (sa.dia_lp, np.log(dia_p)), (sa.start_lp, np.log(start_p)),
                          (sa.final_lp, np.log(final_p))):
            np.testing.assert_array_equal(got, want)
    assert sa.final_arc == (-1 if free_end else sen.final_arc)


@pytest.mark.parametrize("n, k", [((3, 3), 2), ((3, 3), 1), ((3, 3), 0), ((2, 4), 2), ((4, 2), 3)])
def test_chain_positions_map_back_to_the_tied_columns(n, k):
    """Positions are untied (``l * N + i``); their columns give back the tied columns of every
    joint state, and the positions of consecutive joint states span contiguous ranges."""
    sen = build_sentence(Topology(*n, k), np.array([2, 0, 2, 1, 0, 2]))
    apos, vpos, apcol, vpcol = sen.chain_positions
    np.testing.assert_array_equal(apcol[apos], sen.audio_col)
    np.testing.assert_array_equal(vpcol[vpos], sen.visual_col)
    L = sen.phone_ids.size
    for pos, N in ((apos, n[0]), (vpos, n[1])):
        assert sorted(set(pos.tolist())) == list(range(L * N))
        np.testing.assert_array_equal(pos // N, sen.position)  # a phone's own chain states
