"""Trajectory generators: midpoint spline, MLPG, posterior-weighted statistics, Eq. 2."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from talkface.errors import ParameterError
from talkface.synthesis.inversion import (
    DELTA_WINDOWS,
    apply_windows,
    interpolate_knots,
    midpoint_spline,
    mlpg,
    mlpg_dense,
    posterior_stats,
    segment_knots,
    visual_segments,
)


def _path():
    # phone 0: visual states 0,0,1,1,1,2 ; phone 1: 0,1,1,2,2,2,2
    pi = np.array([0] * 6 + [1] * 7)
    vs = np.array([0, 0, 1, 1, 1, 2, 0, 1, 1, 2, 2, 2, 2])
    return pi, vs


def test_knots_sit_at_segment_midpoints_and_curve_passes_through():
    pi, vs = _path()
    means = np.array([[10.0 * p + s, -s] for p, s in zip(pi, vs, strict=True)])
    assert visual_segments(pi, vs) == [(0, 2), (2, 5), (5, 6), (6, 7), (7, 9), (9, 13)]
    t, v = segment_knots(pi, vs, means)
    np.testing.assert_allclose(t, [0.5, 3.0, 5.0, 6.0, 7.5, 10.5])
    np.testing.assert_allclose(v[:, 0], [0, 1, 2, 10, 11, 12])
    res = SimpleNamespace(phone_index=pi, visual_state=vs)
    for kind in ("natural", "pchip"):
        curve = midpoint_spline(res, means, kind=kind)
        assert curve.shape == (13, 2)
        # integer knots are frames: the curve passes through them exactly
        for tk, vk in zip(t, v, strict=True):
            if tk == int(tk):
                np.testing.assert_allclose(curve[int(tk)], vk, atol=1e-12)
        # flat beyond the first and last knots
        np.testing.assert_allclose(curve[0], v[0])
        np.testing.assert_allclose(curve[11:], np.repeat(v[-1:], 2, axis=0))


def test_spline_through_half_frame_knots():
    t = np.array([0.5, 3.0, 7.5])
    v = np.array([[0.0], [2.0], [1.0]])
    from scipy.interpolate import CubicSpline, PchipInterpolator

    inside = np.clip(np.arange(10.0), 0.5, 7.5)
    curve = interpolate_knots(t, v, 10, kind="natural")
    np.testing.assert_allclose(curve, CubicSpline(t, v, bc_type="natural", axis=0)(inside))
    curve = interpolate_knots(t, v, 10, kind="pchip")
    np.testing.assert_allclose(curve, PchipInterpolator(t, v, axis=0)(inside))


def _uneven_knots(rng, n_segments=40, k=3):
    """Knots as the decoded paths make them: segments of 1-40 frames, a knot at each middle."""
    lengths = rng.choice([1, 1, 2, 3, 5, 8, 20, 40], size=n_segments)
    ends = np.cumsum(lengths)
    starts = ends - lengths
    times = (starts + ends - 1) / 2.0
    return times, rng.normal(scale=3.0, size=(n_segments, k)), int(ends[-1])


def test_default_spline_stays_between_its_neighbouring_knots(rng):
    """Between knots i and i + 1 every dimension lies between their two values (the closed form
    of what a decoded path says there); the natural spline on the same knots does not."""
    for _ in range(20):
        times, values, n = _uneven_knots(rng)
        curve = interpolate_knots(times, values, n)
        frames = np.arange(n)
        right = np.clip(np.searchsorted(times, frames, side="right"), 1, len(times) - 1)
        lo = np.minimum(values[right - 1], values[right])
        hi = np.maximum(values[right - 1], values[right])
        inside = (frames >= times[0]) & (frames <= times[-1])
        assert np.all(curve[inside] >= lo[inside] - 1e-12)
        assert np.all(curve[inside] <= hi[inside] + 1e-12)
        np.testing.assert_allclose(curve[frames < times[0]], np.broadcast_to(
            values[0], curve[frames < times[0]].shape))
    natural = interpolate_knots(times, values, n, kind="natural")
    assert np.max(np.maximum(natural - hi, lo - natural)[inside]) > 1.0


def test_a_long_segment_beside_short_ones_is_not_overshot():
    """A 38-frame state at 0 followed by 1-3-frame states that step between 0 and 1 (the start
    of utt0313: a long silence state, then the short states of /p/): from the long state's knot
    to the next the curve rises monotonically from 0 to 1 and never leaves [0, 1]; the natural
    spline bulged there to 4.7."""
    pi = np.array([0] * 40 + [1] * 10)
    vs = np.array([0] * 38 + [1] * 2 + [0, 1, 1, 2, 2, 2, 3, 3, 3, 3])
    level = {(0, 0): 0.0, (0, 1): 1.0, (1, 0): 0.0, (1, 1): 1.0, (1, 2): 0.0, (1, 3): 1.0}
    means = np.array([[level[(p, s)]] for p, s in zip(pi, vs, strict=True)])
    res = SimpleNamespace(phone_index=pi, visual_state=vs)
    curve = midpoint_spline(res, means)
    assert curve.min() >= -1e-12 and curve.max() <= 1.0 + 1e-12
    # between the long state's knot (frame 18.5) and the next (38.5) it rises monotonically
    assert np.all(np.diff(curve[19:39, 0]) >= -1e-12)
    natural = midpoint_spline(res, means, kind="natural")
    assert np.abs(natural[19:39]).max() > 1.0


def test_one_and_two_knots():
    np.testing.assert_allclose(interpolate_knots(np.array([4.0]), np.array([[3.0]]), 6),
                               np.full((6, 1), 3.0))
    two = interpolate_knots(np.array([1.0, 3.0]), np.array([[0.0], [2.0]]), 5)
    np.testing.assert_allclose(two[:, 0], [0.0, 0.0, 1.0, 2.0, 2.0])  # a straight line
    with pytest.raises(ParameterError):
        interpolate_knots(np.array([]), np.zeros((0, 1)), 3)


def test_mlpg_equals_dense_least_squares(rng):
    T, K = 40, 3
    means = rng.normal(size=(T, 3 * K))
    prec = rng.uniform(0.2, 5.0, size=(T, 3 * K))
    np.testing.assert_allclose(mlpg(means, prec), mlpg_dense(means, prec), rtol=1e-9, atol=1e-9)


def test_mlpg_reproduces_a_consistent_trajectory(rng):
    """If statics and deltas are those of one trajectory, MLPG returns that trajectory."""
    T = 60
    c = np.cumsum(rng.normal(size=(T, 2)), axis=0)
    o = apply_windows(c, DELTA_WINDOWS)
    prec = rng.uniform(0.5, 2.0, size=o.shape)
    np.testing.assert_allclose(mlpg(o, prec), c, atol=1e-8)


def test_mlpg_smooths_a_step():
    """With zero-mean deltas and weak statics, MLPG turns a step into a smooth ramp."""
    T = 30
    static = np.r_[np.zeros(15), np.ones(15)][:, None]
    means = np.hstack([static, np.zeros((T, 2))])
    prec = np.hstack([np.full((T, 1), 0.1), np.full((T, 2), 10.0)])
    c = mlpg(means, prec)[:, 0]
    assert np.all(np.diff(c[2:-2]) > -1e-9) and np.abs(np.diff(c)).max() < 0.5


def test_posterior_stats_weighting(rng):
    gamma = rng.dirichlet(np.ones(4), size=7)
    mu = rng.normal(size=(4, 3))
    var = rng.uniform(0.5, 2, size=(4, 3))
    m, p = posterior_stats(gamma, mu, var)
    for t in range(7):
        pt = (gamma[t][:, None] / var).sum(0)
        np.testing.assert_allclose(p[t], pt)
        np.testing.assert_allclose(m[t], (gamma[t][:, None] * mu / var).sum(0) / pt)
    # a one-hot posterior gives that state's statistics
    one = np.zeros((1, 4))
    one[0, 2] = 1.0
    m1, p1 = posterior_stats(one, mu, var)
    np.testing.assert_allclose(m1[0], mu[2])
    np.testing.assert_allclose(p1[0], 1 / var[2])


def test_mlpg_bad_shapes():
    with pytest.raises(ParameterError):
        mlpg(np.zeros((5, 4)), np.ones((5, 4)))
    with pytest.raises(ParameterError):
        mlpg(np.zeros((5, 3)), -np.ones((5, 3)))
