"""Metrics of Sec. 2.5: hand-computed cases, an integration oracle for K-L, and invariances."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import integrate, stats

from talkface.errors import ParameterError
from talkface.evaluation.metrics import (
    kl_distance,
    lip_vertex_error,
    normalised_euclidean,
    normalised_manhattan,
    pearson_r,
    rmse,
    utterance_metrics,
)

# Recorded: dim 0 = 0,1,2,3 (range 3); dim 1 = 0,2,4,6 (range 6).
TRUE = np.array([[0.0, 0.0], [1.0, 2.0], [2.0, 4.0], [3.0, 6.0]])
# Synthesised: errors dim 0 = 0, 0, +1, -1; dim 1 = +1, 0, 0, 0 ... then frame 3 gets +3 in dim 1.
PRED = np.array([[0.0, 1.0], [1.0, 2.0], [3.0, 4.0], [2.0, 9.0]])


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_normalised_manhattan_by_hand(dtype):
    # |e|/R: dim 0 -> 0, 0, 1/3, 1/3; dim 1 -> 1/6, 0, 0, 1/2.  Mean of the 8 values.
    expected = (0 + 0 + 1 / 3 + 1 / 3 + 1 / 6 + 0 + 0 + 1 / 2) / 8
    got = normalised_manhattan(PRED.astype(dtype), TRUE.astype(dtype))
    assert got == pytest.approx(expected, rel=1e-7)


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_normalised_euclidean_by_hand(dtype):
    # Per-frame norms of (e/R): 1/6, 0, 1/3, sqrt(1/9 + 1/4); mean over frames, / D = 2.
    norms = [1 / 6, 0.0, 1 / 3, math.sqrt(1 / 9 + 1 / 4)]
    expected = sum(norms) / 4 / 2
    got = normalised_euclidean(PRED.astype(dtype), TRUE.astype(dtype))
    assert got == pytest.approx(expected, rel=1e-7)


def test_pearson_by_hand():
    # dim 0: pred 0,1,3,2 vs 0,1,2,3 -> Sxy = 4, Sxx = Syy = 5 -> r = 0.8.
    # dim 1: pred 1,2,4,9 (mean 4) vs 0,2,4,6 (mean 3): deviations -3,-2,0,5 and -3,-1,1,3:
    #        Sxy = 9 + 2 + 0 + 15 = 26, Sxx = 9+4+0+25 = 38, Syy = 20.
    expected = (0.8 + 26 / math.sqrt(38 * 20)) / 2
    assert pearson_r(PRED, TRUE) == pytest.approx(expected, rel=1e-12)


def test_pearson_matches_numpy_corrcoef(rng):
    y = rng.normal(size=(50, 6))
    x = y + rng.normal(size=(50, 6))
    ref = np.mean([np.corrcoef(x[:, d], y[:, d])[0, 1] for d in range(6)])
    assert pearson_r(x, y) == pytest.approx(ref, rel=1e-12)


def test_kl_by_hand():
    # dim 0: pred values 0,1,3,2 have the same mean (1.5) and variance (1.25) as 0,1,2,3 -> 0.
    # dim 1: recorded mean 3, var 5; synthesised 1,2,4,9: mean 4, var (9+4+0+25)/4 = 9.5.
    vp, vq, dmu2 = 5.0, 9.5, 1.0
    dim1 = 0.25 * (vp / vq + vq / vp) - 0.5 + 0.25 * dmu2 * (1 / vp + 1 / vq)
    assert kl_distance(PRED, TRUE) == pytest.approx(dim1 / 2, rel=1e-12)


def test_kl_matches_numerical_integration():
    # Oracle: integrate p log(p/q) and q log(q/p) for the dim-1 Gaussians above.
    p = stats.norm(3.0, math.sqrt(5.0))
    q = stats.norm(4.0, math.sqrt(9.5))
    kl_pq = integrate.quad(lambda x: p.pdf(x) * (p.logpdf(x) - q.logpdf(x)), -60, 60)[0]
    kl_qp = integrate.quad(lambda x: q.pdf(x) * (q.logpdf(x) - p.logpdf(x)), -60, 60)[0]
    assert kl_distance(PRED[:, 1:], TRUE[:, 1:]) == pytest.approx((kl_pq + kl_qp) / 2, rel=1e-8)


def test_rmse_by_hand():
    # squared errors: 0,1 | 0,0 | 1,0 | 1,9 -> 12 / 8
    assert rmse(PRED, TRUE) == pytest.approx(math.sqrt(12 / 8), rel=1e-12)


def test_lve_by_hand():
    true = np.zeros((2, 3, 3))
    pred = np.zeros((2, 3, 3))
    pred[0, 0] = [3.0, 4.0, 0.0]  # lip marker 0, error 5
    pred[0, 2] = [0.0, 0.0, 2.0]  # lip marker 2, error 2 -> frame max 5
    pred[1, 1] = [100.0, 0, 0]  # not a lip marker: ignored
    pred[1, 2] = [1.0, 2.0, 2.0]  # error 3 -> frame max 3
    assert lip_vertex_error(pred, true, [0, 2]) == pytest.approx(4.0)


def test_utterance_metrics_reshapes_marker_major():
    true = np.zeros((3, 2, 3))
    true[:, :, 0] = [[0, 1], [1, 2], [2, 0]]  # x moves so the recording is not constant
    pred = true.copy()
    pred[1, 1] += [0.0, 3.0, 4.0]  # marker 1, frame 1: error 5
    m = utterance_metrics(pred.reshape(3, 6), true.reshape(3, 6), lip_idx=[1])
    assert m["lve"] == pytest.approx(5 / 3)
    assert m["rmse"] == pytest.approx(math.sqrt(25 / 18))
    assert set(m) == {"nm", "ne", "kl", "r", "rmse", "lve"}
    assert "lve" not in utterance_metrics(pred.reshape(3, 6), true.reshape(3, 6))


def test_identical_inputs(rng):
    y = rng.normal(size=(40, 9))
    m = utterance_metrics(y, y.copy(), lip_idx=[0, 2])
    assert m["r"] == pytest.approx(1.0)
    for key in ("nm", "ne", "kl", "rmse", "lve"):
        assert m[key] == pytest.approx(0.0, abs=1e-15)


def test_per_dim_affine_invariance(rng):
    # The same a_d x + b_d applied to both inputs changes no normalised metric.
    y = rng.normal(size=(60, 6))
    x = 0.5 * y + rng.normal(scale=0.7, size=(60, 6))
    a = np.array([1e-3, 2.0, 50.0, 0.3, 7.0, 1.0])
    b = rng.normal(scale=100, size=6)
    for f in (normalised_manhattan, normalised_euclidean, kl_distance, pearson_r):
        assert f(a * x + b, a * y + b) == pytest.approx(f(x, y), rel=1e-9), f.__name__
    # Corr is invariant to a positive affine map of the prediction alone (a gain error).
    assert pearson_r(3 * x + 1, y) == pytest.approx(pearson_r(x, y), rel=1e-12)
    # RMSE scales with the units.
    assert rmse(10 * x, 10 * y) == pytest.approx(10 * rmse(x, y), rel=1e-12)


def test_norm_ordering(rng):
    y = rng.normal(size=(30, 12))
    x = rng.normal(size=(30, 12))
    nm, ne = normalised_manhattan(x, y), normalised_euclidean(x, y)
    assert nm / math.sqrt(12) <= ne <= nm


def test_kl_symmetric_and_shift_tolerant(rng):
    y = rng.normal(size=(200, 3))
    x = 2 * rng.normal(size=(200, 3)) + 1
    assert kl_distance(x, y) == pytest.approx(kl_distance(y, x), rel=1e-12)
    # a circular time shift keeps the marginal distributions, so K-L is exactly 0
    assert kl_distance(np.roll(y, 7, axis=0), y) == pytest.approx(0.0, abs=1e-12)


def test_constant_dims():
    true = np.array([[0.0, 5.0], [1.0, 5.0], [2.0, 5.0]])  # dim 1 does not move
    pred = np.array([[0.0, 9.0], [1.0, -3.0], [2.0, 4.0]])
    # dim 1 is left out, so everything equals the dim-0-only value
    assert normalised_manhattan(pred, true) == 0.0
    assert pearson_r(pred, true) == pytest.approx(1.0)
    # a synthesised dim frozen where the recording moves counts r = 0 and a large finite K-L
    frozen = np.array([[1.0, 5.0], [1.0, 5.0], [1.0, 5.0]])
    assert pearson_r(frozen, true) == 0.0
    assert 1e4 < kl_distance(frozen, true) < np.inf


@pytest.mark.parametrize(
    ("pred", "true", "match"),
    [
        (np.zeros((4, 2)), np.zeros((4, 3)), "one shape"),
        (np.zeros(4), np.zeros(4), "one shape"),
        (np.zeros((1, 2)), np.zeros((1, 2)), "T >= 2"),
        (np.full((3, 2), np.nan), np.ones((3, 2)), "finite"),
        (np.zeros((3, 2)), np.ones((3, 2)), "constant in every"),
    ],
)
def test_bad_input(pred, true, match):
    with pytest.raises(ParameterError, match=match):
        utterance_metrics(pred, true)


def test_bad_lip_input():
    x = np.arange(12.0).reshape(2, 6)
    with pytest.raises(ParameterError, match="3 \\* markers"):
        utterance_metrics(x[:, :5], x[:, :5] + 1, lip_idx=[0])
    with pytest.raises(ParameterError, match="distinct indices"):
        lip_vertex_error(x.reshape(2, 2, 3), x.reshape(2, 2, 3), [0, 2])
    with pytest.raises(ParameterError, match="non-empty"):
        lip_vertex_error(x.reshape(2, 2, 3), x.reshape(2, 2, 3), [])
    with pytest.raises(ParameterError, match="var_floor"):
        kl_distance(x, x, var_floor=0.0)
