"""Per-chain diagonal Gaussians: densities against scipy, the linear form, the M-step floors."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.stats import norm

from talkface.dbn.emissions import (
    augment,
    chain_tables,
    gaussian_mstep,
    gaussian_table,
    log_gaussian_diag,
    table_log_likelihoods,
)


@pytest.mark.parametrize("dtype", [np.float64, np.float32])
def test_log_density_matches_scipy(rng, dtype):
    X = rng.normal(size=(7, 4)).astype(dtype)
    mu = rng.normal(size=(3, 4))
    var = rng.uniform(0.2, 2.0, size=(3, 4))
    ref = norm.logpdf(X.astype(np.float64)[:, None, :], mu[None], np.sqrt(var)[None]).sum(-1)
    out = log_gaussian_diag(X, mu, var)
    assert out.dtype == np.float64
    np.testing.assert_allclose(out, ref, rtol=1e-12, atol=1e-12)
    W, c = gaussian_table(mu[None], var[None])
    np.testing.assert_allclose(table_log_likelihoods(augment(X), W, c, np.arange(3), 1.0), ref,
                               rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(table_log_likelihoods(augment(X), W, c, np.array([2]), 0.5),
                               0.5 * ref[:, [2]], rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("weights", [(1.0, 1.0), (0.5, 1.7), (1.0, 0.0)])
def test_chain_tables_are_the_weighted_log_densities(rng, weights):
    """Both streams' tables against scipy: ``weight * log N(x; mu_k, var_k)`` per chain state of
    the sentence's columns (zeros for a stream of weight 0)."""
    T, (Da, Dv) = 9, (3, 4)
    streams = []
    for D, n in ((Da, 5), (Dv, 6)):
        X = rng.normal(size=(T, D))
        mu, var = rng.normal(size=(n, D)), rng.uniform(0.2, 2.0, size=(n, D))
        cols = np.array([4, 0, 2])
        W, c = gaussian_table(mu[None], var[None])
        ref = norm.logpdf(X[:, None, :], mu[cols][None], np.sqrt(var[cols])[None]).sum(-1)
        streams.append((augment(X), np.ascontiguousarray(W[:, cols]), c[cols], ref))
    (xa, Wa, ca, ref_a), (xv, Wv, cv, ref_v) = streams
    la, lv = chain_tables(xa, xv, (Wa, ca, Wv, cv), *weights, T)
    np.testing.assert_allclose(la, weights[0] * ref_a, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(lv, weights[1] * ref_v, rtol=1e-12, atol=1e-12)
    la0, lv0 = chain_tables(xa, None, (Wa, ca, Wv, cv), *weights, T)  # a left-out stream
    np.testing.assert_array_equal(lv0, np.zeros((T, 3)))


def test_mstep_moments_floors_and_backoff(rng):
    X = rng.normal(size=(50, 2)) * [1.0, 1e-4]
    occ = np.zeros((50, 3))
    occ[:, 0] = 1.0  # state 0: every frame
    occ[:2, 1] = 1.0  # state 1: two frames (below min_occupancy)
    xa = augment(X)
    mom = occ.T @ xa
    floor = np.array([0.01, 0.01])
    m, v, unvisited, low = gaussian_mstep(
        occ.sum(0), mom[:, 2:], mom[:, :2], floor=floor, fallback_var=np.array([1.0, 2.0]),
        prev_means=np.full((3, 2), 7.0), prev_vars=np.full((3, 2), 3.0), min_occupancy=3.0)
    np.testing.assert_allclose(m[0], X.mean(0))
    assert v[0, 0] == pytest.approx(X[:, 0].var())
    assert v[0, 1] == 0.01  # floored (the sample variance is ~1e-8)
    np.testing.assert_allclose(m[1], X[:2].mean(0))
    np.testing.assert_allclose(v[1], [1.0, 2.0])  # backed off to the global variance
    np.testing.assert_allclose(m[2], 7.0)
    np.testing.assert_allclose(v[2], 3.0)  # unvisited: previous kept
    assert list(unvisited) == [False, False, True] and list(low) == [False, True, False]
