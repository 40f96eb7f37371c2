"""The plausibility bound: independent distances, enforcement properties, persistence."""

from __future__ import annotations

import numpy as np
import pytest

from talkface.errors import ModelFormatError, ParameterError
from talkface.synthesis import plausibility as pl
from talkface.synthesis.plausibility import PlausibilityBound


def _walks(rng, n=6, T=400, D=6):
    """Correlated, smooth random-walk 'faces' (T, D): every variance well above the floor."""
    mix = rng.normal(size=(D, D))
    out = []
    for _ in range(n):
        z = np.cumsum(rng.normal(size=(T, D)) * 0.3, axis=0)
        z -= z.mean(axis=0)
        out.append(z @ mix)
    return out


@pytest.fixture()
def fitted(rng):
    train = _walks(rng)
    return PlausibilityBound().fit(train, [x[:, :3] for x in train]), train


def test_distance_is_the_mahalanobis_distance_of_the_training_covariance(fitted):
    bound, train = fitted
    v = np.vstack(train)
    cov = np.cov(v, rowvar=False)
    assert np.linalg.eigvalsh(cov).min() > pl.VARIANCE_FLOOR * np.linalg.eigvalsh(cov).max()
    x = np.random.default_rng(1).normal(size=(50, v.shape[1])) * 5
    dev = x - v.mean(axis=0)
    ref = np.sqrt(np.einsum("td,de,te->t", dev, np.linalg.inv(cov), dev))
    np.testing.assert_allclose(bound.distance(x) * bound.radius_, ref, rtol=1e-8)
    # the radius: RADIUS_MARGIN x the training percentile
    d_train = np.sqrt(np.einsum("td,de,te->t", v - v.mean(0), np.linalg.inv(cov), v - v.mean(0)))
    assert bound.radius_ == pytest.approx(pl.RADIUS_MARGIN * np.percentile(d_train,
                                                                          pl.PERCENTILE))
    # the box and the velocity bound from the training ranges
    lo, hi = v.min(0), v.max(0)
    np.testing.assert_allclose(bound.high_, hi + pl.BOX_MARGIN * (hi - lo) + pl.BOX_FLOOR_MM)
    step = np.max([np.abs(np.diff(x, axis=0)).max(0) for x in train], axis=0)
    np.testing.assert_allclose(bound.max_step_, pl.STEP_MARGIN * step + 1e-6)


def test_training_frames_are_inside(fitted):
    bound, train = fitted
    for x in train:
        assert not bound.violations(x).any()
        y, rep = bound.enforce(x)
        np.testing.assert_array_equal(y, x)  # untouched, bit for bit
        assert rep.touched == 0


def test_violations_flag_each_condition(fitted):
    bound, train = fitted
    x = train[0][:50].copy()
    assert not bound.violations(x).any()
    far = x.copy()
    far[10] = bound.mean_ + 1.01 * bound.radius_ * bound.scales_[0] * bound.axes_[0]
    assert bound.violations(far)[10]
    boxed = x.copy()
    boxed[20, 2] = bound.high_[2] + 1e-3
    assert bound.violations(boxed)[20]
    jump = x.copy()
    jump[30:] += 1.2 * bound.max_step_  # each coordinate moves 1.2 x its bound in one frame
    v = bound.violations(jump)
    assert v[30] and not v[31]
    nan = x.copy()
    nan[5, 0] = np.nan
    assert bound.violations(nan)[5]


@pytest.mark.parametrize("scale", [3.0, 30.0, 1e6])
def test_enforce_brings_wild_trajectories_inside(fitted, scale):
    bound, train = fitted
    rng = np.random.default_rng(int(scale) % 97)
    wild = np.vstack([train[1][:100], rng.normal(size=(200, bound.dim)) * scale * 3,
                      np.full((20, bound.dim), np.inf), train[2][:100] * scale])
    assert bound.violations(wild).sum() > 200
    y, rep = bound.enforce(wild)
    assert np.isfinite(y).all()
    assert bound.violations(y).sum() == 0
    assert rep.pulled > 0 and rep.n_frames == len(wild)
    # the velocity bound holds everywhere, the box everywhere
    assert (np.abs(np.diff(y, axis=0)) <= bound.max_step_ * (1 + 1e-9)).all()
    assert ((y >= bound.low_ - 1e-9) & (y <= bound.high_ + 1e-9)).all()


def test_pulling_keeps_the_direction_from_the_mean_face(fitted):
    bound, train = fitted
    rng = np.random.default_rng(3)
    far = bound.mean_ + rng.normal(size=(5, bound.dim)) * 100
    pulled, mask = bound._pull(far)
    assert mask.all()
    for a, b in zip(far - bound.mean_, pulled - bound.mean_, strict=True):
        s = np.dot(a, b) / np.dot(a, a)
        assert 0 < s < 1
        np.testing.assert_allclose(b, s * a, atol=1e-9)
    # on the boundary of the set: the ellipsoid or the box is active
    d = bound.distance(pulled)
    on_box = np.isclose(pulled, bound.high_).any(1) | np.isclose(pulled, bound.low_).any(1)
    assert (np.isclose(d, 1.0) | on_box).all()


def test_vrpc_radius(fitted):
    bound, _ = fitted
    x = np.random.default_rng(4).normal(size=(30, 3)) * 1e3
    y = bound.bound_vrpc(x)
    d = np.linalg.norm(y / bound.rpc_scales_, axis=1)
    assert (d <= bound.rpc_radius_ * (1 + 1e-12)).all()
    np.testing.assert_allclose(y / np.linalg.norm(y, axis=1, keepdims=True),
                               x / np.linalg.norm(x, axis=1, keepdims=True))
    small = x * 1e-6
    np.testing.assert_array_equal(bound.bound_vrpc(small), small)


def test_save_load_and_tamper(fitted, tmp_path):
    bound, train = fitted
    bound.save(tmp_path / "b.npz")
    back = PlausibilityBound.load(tmp_path / "b.npz")
    wild = train[0] * 40
    np.testing.assert_array_equal(back.enforce(wild)[0], bound.enforce(wild)[0])
    raw = bytearray((tmp_path / "b.npz").read_bytes())
    raw[len(raw) // 2] ^= 0x01
    (tmp_path / "b.npz").write_bytes(bytes(raw))
    with pytest.raises(ModelFormatError):
        PlausibilityBound.load(tmp_path / "b.npz")


def test_shape_checks(fitted):
    bound, _ = fitted
    with pytest.raises(ParameterError, match="expected shape"):
        bound.enforce(np.zeros((3, bound.dim + 1)))
    with pytest.raises(ParameterError, match="training utterances"):
        PlausibilityBound().fit([])
