"""Transition parameterisations of the three kinds (Eq. 6-8, 10-11) and their M-steps."""

from __future__ import annotations

import numpy as np
import pytest
from oracles import restricted_kron
from scipy.optimize import minimize

from talkface.dbn import Topology
from talkface.dbn.models import (
    chain_step_probs,
    factored_arc_probs,
    floored_normalise,
    free_arc_probs,
    kron_step_probs,
)


def _row_sums(topo, arc_p):
    return np.stack([np.bincount(topo.arcs[:, 0], weights=r, minlength=topo.n_states)
                     for r in np.atleast_2d(arc_p)])


@pytest.mark.parametrize(("n", "k"), [((3, 3), 1), ((3, 3), 2), ((4, 4), 2), ((2, 3), 1)])
def test_ihmm_is_restricted_renormalised_kronecker(rng, n, k):
    topo = Topology(*n, k)
    ca = rng.uniform(0.1, 0.9, size=n[0])
    cv = rng.uniform(0.1, 0.9, size=n[1])
    pa, pv = kron_step_probs(topo, ca[None], cv[None])
    arc = factored_arc_probs(topo, pa, pv)[0]
    dense = np.zeros((topo.n_states, topo.n_states + 1))
    dense[topo.arcs[:, 0], topo.arcs[:, 1]] = arc
    np.testing.assert_allclose(dense, restricted_kron(topo, ca, cv), atol=1e-14)


@pytest.mark.parametrize(("n", "k"), [((3, 3), 1), ((4, 4), 2)])
def test_chmm_rows_factorise_as_eq7_and_eq11(rng, n, k):
    topo = Topology(*n, k)
    pa = rng.uniform(0.1, 0.9, size=(2, topo.n_states))
    pv = rng.uniform(0.1, 0.9, size=(2, topo.n_states))
    arc = factored_arc_probs(topo, pa, pv)
    np.testing.assert_allclose(_row_sums(topo, arc), 1.0, atol=1e-14)
    src = topo.arcs[:, 0]
    da, dv = topo.arc_steps.T
    raw = np.where(da, pa[:, src], 1 - pa[:, src]) * np.where(dv, pv[:, src], 1 - pv[:, src])
    ratio = arc / raw  # Eq. 7 up to the per-row renormalisation constant
    for j in range(topo.n_states):
        r = ratio[:, src == j]
        np.testing.assert_allclose(r, r[:, :1].repeat(r.shape[1], axis=1), rtol=1e-12)
    # Rows where all four step combinations are allowed: exactly Eq. 11 (product of marginals).
    for j in range(topo.n_states):
        sel = src == j
        if sel.sum() != 4:
            continue
        for p in range(2):
            a = arc[p, sel]
            ma = np.array([a[da[sel] == 0].sum(), a[da[sel] == 1].sum()])
            mv = np.array([a[dv[sel] == 0].sum(), a[dv[sel] == 1].sum()])
            np.testing.assert_allclose(a, ma[da[sel]] * mv[dv[sel]], rtol=1e-12)


def test_chain_step_probs_are_marginals_of_joint_counts(rng):
    topo = Topology(3, 3, 1)
    counts = rng.uniform(0, 5, size=(1, topo.n_arcs))
    pa, pv, total = chain_step_probs(topo, counts)
    src = topo.arcs[:, 0]
    for j in range(topo.n_states):
        sel = src == j
        assert total[0, j] == pytest.approx(counts[0, sel].sum())
        assert pa[0, j] == pytest.approx(counts[0, sel & (topo.arc_steps[:, 0] == 1)].sum()
                                         / counts[0, sel].sum())
    pa0, _, _ = chain_step_probs(topo, np.zeros((1, topo.n_arcs)))
    assert np.all(np.isnan(pa0))


def test_floored_normalise_is_the_constrained_optimum(rng):
    counts = np.array([50.0, 0.0, 1e-3, 3.0, 0.0, 7.0, 0.2])
    groups = np.array([0, 0, 0, 0, 1, 1, 1])
    floor = 0.02
    p = floored_normalise(counts, groups, 2, floor)
    assert np.all(p >= floor - 1e-15)
    np.testing.assert_allclose(np.bincount(groups, weights=p), 1.0)
    for g in (0, 1):
        c = counts[groups == g]
        cons = [{"type": "eq", "fun": lambda q: q.sum() - 1}]
        res = minimize(lambda q, c=c: -(c * np.log(q)).sum(), np.full(c.size, 1 / c.size),
                       bounds=[(floor, 1)] * c.size, constraints=cons, method="SLSQP",
                       options={"ftol": 1e-14, "maxiter": 500})
        ours = -(c * np.log(p[groups == g])).sum()
        assert ours <= res.fun + 1e-7
    np.testing.assert_allclose(floored_normalise(counts, groups, 2, 0.0)[:4], counts[:4] / 53.001)


def test_free_arc_probs_rows_sum_to_one(rng):
    topo = Topology(4, 4, 2)
    arc = free_arc_probs(topo, rng.uniform(0, 3, size=(3, topo.n_arcs)), 1e-5)
    np.testing.assert_allclose(_row_sums(topo, arc), 1.0, atol=1e-12)


@pytest.mark.parametrize(("n", "k"), [((3, 3), 1), ((4, 4), 2)])
def test_factored_rows_hold_every_arc_at_the_floor(rng, n, k):
    """Tiny chain factors would put a product arc at ~1e-8; the floor holds per arc."""
    topo = Topology(*n, k)
    floor = 1e-5
    pa = rng.choice([1e-4, 0.5, 1 - 1e-4], size=(3, topo.n_states))
    pv = rng.choice([1e-4, 0.5, 1 - 1e-4], size=(3, topo.n_states))
    raw = factored_arc_probs(topo, pa, pv)
    arc = factored_arc_probs(topo, pa, pv, floor)
    assert raw.min() < 0.1 * floor
    assert arc.min() >= floor * (1 - 1e-12)
    np.testing.assert_allclose(_row_sums(topo, arc), 1.0, atol=1e-12)
    # Arcs above the floor keep their proportions (the KKT form max(floor, a / mu)).
    src = topo.arcs[:, 0]
    for p in range(3):
        for j in range(topo.n_states):
            sel = (src == j) & (arc[p] > floor * (1 + 1e-9))
            if sel.sum() >= 2:
                r = arc[p, sel] / raw[p, sel]
                np.testing.assert_allclose(r, r[0], rtol=1e-9)
