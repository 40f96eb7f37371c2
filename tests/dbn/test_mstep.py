"""The exact transition M-steps (docs/dbn.md): C-HMM rows against scipy, own counts, tying."""

from __future__ import annotations

import numpy as np
import pytest
from oracles import scipy_row_optimum

from talkface.dbn import Topology
from talkface.dbn.models import (
    _newton_row,
    arc_codes,
    chain_step_probs,
    chmm_row_mstep,
    chmm_transition_mstep,
    factored_arc_probs,
    loglinear_row_probs,
)
from talkface.dbn.training import KIND_STRATEGIES, _Context, _Params

TOPOLOGIES = [(3, 3, 0), (3, 3, 1), (3, 3, 2), (2, 4, 2), (4, 2, 3), (4, 4, 2), (4, 4, 3)]


def _nll(counts, q):
    used = counts > 0
    return -float((counts[used] * np.log(q[used])).sum())


def _row_types(topo):
    codes = arc_codes(topo)
    src = topo.arcs[:, 0]
    return {tuple(sorted(codes[src == j])) for j in range(topo.n_states)}


def test_topologies_cover_every_row_type():
    seen = set().union(*(_row_types(Topology(*t)) for t in TOPOLOGIES))
    assert seen == {(0, 1, 2, 3), (0, 1, 3), (0, 2, 3), (0, 3), (0, 1), (0, 2)}


@pytest.mark.parametrize("topo_args", TOPOLOGIES)
@pytest.mark.parametrize("floor", [0.0, 0.03])
def test_chmm_rows_are_the_scipy_optimum(topo_args, floor):
    topo = Topology(*topo_args)
    rng = np.random.default_rng(sum(topo_args) + int(floor * 100))
    codes = arc_codes(topo)
    src = topo.arcs[:, 0]
    counts = rng.gamma(0.7, 20.0, size=(3, topo.n_arcs))
    counts[rng.random(counts.shape) < 0.15] = 0.0  # empty arcs: boundary optima
    prev = np.full((3, topo.n_arcs), 0.3)
    arc_p, pa, pv, total = chmm_transition_mstep(topo, counts, floor, prev, np.zeros((3, 1)),
                                                 np.zeros((3, 1)))
    for p in range(3):
        for j in range(topo.n_states):
            sel = src == j
            c = counts[p, sel]
            if c.sum() == 0:
                np.testing.assert_array_equal(arc_p[p, sel], 0.3)  # unvisited: kept
                continue
            ours = _nll(c, arc_p[p, sel])
            ref, q_ref = scipy_row_optimum(codes[sel], c, floor)
            # Closed forms are exact; where the floor binds on a four-arc row both sides are
            # numerical (SLSQP) solutions of the constrained problem.
            tol = 1e-9 if floor == 0 else 1e-7
            assert ours <= ref + tol * max(abs(ref), 1.0), (topo_args, j, ours, ref)
            assert arc_p[p, sel].sum() == pytest.approx(1.0, abs=1e-12)
            assert arc_p[p, sel].min() >= floor - 1e-12
            if np.all(c > 0):  # interior optimum: unique, and scipy reaches it
                np.testing.assert_allclose(arc_p[p, sel], q_ref, atol=2e-4)
    # The step probabilities reproduce the arcs through Eq. 7 wherever they are interior.
    interior = np.isfinite(pa) & (pa > 0) & (pa < 1) & (pv > 0) & (pv < 1)
    again = factored_arc_probs(topo, np.where(interior, pa, 0.5), np.where(interior, pv, 0.5))
    rows = interior[:, src]
    np.testing.assert_allclose(again[rows], arc_p[rows], atol=1e-9)


def test_newton_fallback_on_an_arc_set_no_topology_has():
    rng = np.random.default_rng(4)
    for codes in (np.array([0, 1, 2]), np.array([1, 2, 3]), np.array([0, 1, 2, 3])):
        for _ in range(5):
            c = rng.gamma(1.0, 10.0, size=codes.size)
            q, _, _ = chmm_row_mstep(codes, c)
            pa, pv = _newton_row(codes, c)
            ref, q_ref = scipy_row_optimum(codes, c)
            assert _nll(c, q) <= ref + 1e-9 * abs(ref)
            np.testing.assert_allclose(loglinear_row_probs(codes, pa, pv), q_ref, atol=2e-4)


@pytest.mark.parametrize("topo_args", TOPOLOGIES)
def test_own_expected_counts_return_the_chmm(topo_args):
    """Counts proportional to a C-HMM's rows are maximised by that C-HMM (and nothing else)."""
    topo = Topology(*topo_args)
    rng = np.random.default_rng(7)
    K = topo.n_states
    pa = rng.uniform(0.05, 0.95, size=(3, K))
    pv = rng.uniform(0.05, 0.95, size=(3, K))
    arc = factored_arc_probs(topo, pa, pv)
    visits = rng.uniform(5.0, 500.0, size=(3, K))
    counts = arc * visits[:, topo.arcs[:, 0]]
    est, pa2, pv2, total = chmm_transition_mstep(topo, counts, 0.0, arc * 0, pa * 0, pv * 0)
    np.testing.assert_allclose(est, arc, rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(total, visits, rtol=1e-12)
    np.testing.assert_allclose(factored_arc_probs(topo, pa2, pv2), arc, rtol=1e-10, atol=1e-14)
    if topo_args != (3, 3, 0):
        # The marginals (the old M-step) are wrong wherever a row has fewer than four arcs.
        ma, mv, _ = chain_step_probs(topo, counts)
        assert np.abs(factored_arc_probs(topo, ma, mv) - arc).max() > 1e-3


def test_phmm_tied_rows_are_the_exact_chmm_estimate():
    topo = Topology(3, 3, 2)
    rng = np.random.default_rng(9)
    P, K = 2, topo.n_states
    counts = rng.gamma(1.0, 3.0, size=(P, topo.n_arcs))
    counts[0] *= 0.05  # phone 0: every row below min_trans_count -> tied
    counts[1] *= 100.0  # phone 1: every row free
    from talkface.dbn import DBNConfig

    cfg = DBNConfig(kind="phmm", n_states=(3, 3), max_async=2, min_trans_count=5.0)
    ctx = _Context(cfg, ("a", "b"), np.ones(1), np.ones(1), np.ones(1), np.ones(1), [])
    even = np.full((P, K), 0.5)
    params = _Params(3, 3, 2, (1.0, 1.0), *([np.zeros((P, 3, 1))] * 4),
                     arc_p=factored_arc_probs(topo, even, even), step_a=even, step_v=even)
    KIND_STRATEGIES["phmm"].transition_mstep(params, counts, ctx, "embedded", False)
    exact, _, _, total = chmm_transition_mstep(topo, counts, cfg.trans_floor,
                                               params.arc_p, even, even)
    assert np.all(total[0] < 5.0) and np.all(total[1] >= 5.0)
    np.testing.assert_allclose(params.arc_p[0], exact[0], rtol=1e-12)
    src = topo.arcs[:, 0]
    free = counts[1] / total[1][src]
    np.testing.assert_allclose(params.arc_p[1], free, rtol=1e-9)
    assert {r["code"] for r in ctx.records} == {"row-tied"}
    assert len(ctx.records) == K
