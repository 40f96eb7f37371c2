"""Rigid and similarity fits (talkface.geometry) against scipy and closed forms."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.linalg
import scipy.optimize
from scipy.spatial.transform import Rotation

from talkface.errors import ParameterError
from talkface.geometry import apply_rigid, fit_similarity, kabsch, nearest_rotation


def random_motion(rng: np.random.Generator, T: int) -> tuple[np.ndarray, np.ndarray]:
    """Per-frame random rotations (T, 3, 3) and translations (T, 3) mm."""
    return Rotation.random(T, random_state=rng).as_matrix(), rng.normal(0.0, 500.0, (T, 3))



def test_kabsch_recovers_a_known_motion(rng):
    p = rng.normal(0.0, 50.0, (100, 6, 3))
    r, t = random_motion(rng, 100)
    q = apply_rigid(r, t, p)
    r_hat, t_hat = kabsch(p, q)
    assert np.abs(r_hat - r).max() < 1e-12
    assert np.abs(t_hat - t).max() < 1e-9
    assert np.allclose(np.linalg.det(r_hat), 1.0)


def test_kabsch_equals_scipy_align_vectors(rng):
    for _ in range(20):
        p = rng.normal(0.0, 30.0, (7, 3))
        q = rng.normal(0.0, 30.0, (7, 3))  # unrelated clouds: a real least-squares problem
        w = rng.uniform(0.1, 2.0, 7)
        r_hat, t_hat = kabsch(p, q, w)
        pc, qc = np.average(p, axis=0, weights=w), np.average(q, axis=0, weights=w)
        ref, _ = Rotation.align_vectors(q - qc, p - pc, weights=w)
        assert np.abs(r_hat - ref.as_matrix()).max() < 1e-10
        assert np.abs(t_hat - (qc - ref.as_matrix() @ pc)).max() < 1e-9


def test_kabsch_never_reflects(rng):
    p = rng.normal(0.0, 10.0, (5, 3))
    q = p * np.array([1.0, 1.0, -1.0])  # a mirror image: the best proper rotation is not it
    r, _ = kabsch(p, q)
    assert np.linalg.det(r) == pytest.approx(1.0)


def test_fit_similarity_recovers_a_known_transform(rng):
    src = rng.normal(size=(12, 3)) * 40
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    q *= np.sign(np.linalg.det(q))
    dst = 1.3 * src @ q.T + [5.0, -600.0, 100.0]
    s, r, t = fit_similarity(src, dst)
    assert s == pytest.approx(1.3, rel=1e-12)
    np.testing.assert_allclose(r, q, atol=1e-12)
    np.testing.assert_allclose(t, [5.0, -600.0, 100.0], atol=1e-9)
    with pytest.raises(ParameterError, match="src, dst"):
        fit_similarity(src[:2], dst[:2])


def test_kabsch_broadcasts_a_fixed_source_against_many_targets(rng):
    src = rng.normal(0.0, 20.0, (5, 3))
    r, t = random_motion(rng, 8)
    dst = apply_rigid(r, t, np.broadcast_to(src, (8, 5, 3)))
    r_hat, t_hat = kabsch(src, dst)
    np.testing.assert_allclose(r_hat, r, atol=1e-12)
    np.testing.assert_allclose(t_hat, t, atol=1e-9)


def test_fit_similarity_is_the_least_squares_optimum(rng):
    """On unrelated clouds (no exact fit) no other scale, rotation, translation does better:
    a general optimiser started at the answer and at random points finds nothing lower."""
    src = rng.normal(0.0, 10.0, (9, 3))
    dst = rng.normal(0.0, 10.0, (9, 3))
    s, r, t = fit_similarity(src, dst)

    def cost(z):
        return float(np.sum((z[0] * src @ Rotation.from_rotvec(z[1:4]).as_matrix().T + z[4:]
                             - dst) ** 2))

    best = cost(np.r_[s, Rotation.from_matrix(r).as_rotvec(), t])
    for _ in range(5):
        z0 = np.r_[rng.uniform(0.1, 2), rng.normal(size=3), rng.normal(size=3)]
        found = scipy.optimize.minimize(cost, z0, method="BFGS").fun
        assert found >= best - 1e-6 * best


def test_nearest_rotation_is_the_polar_factor(rng):
    m = np.eye(3) + 0.2 * rng.normal(size=(10, 3, 3))
    m = m[np.linalg.det(m) > 0]
    out = nearest_rotation(m)
    for a, b in zip(m, out, strict=True):
        np.testing.assert_allclose(b, scipy.linalg.polar(a)[0], atol=1e-12)
    mirror = np.diag([1.0, 1.0, -1.0])
    assert np.linalg.det(nearest_rotation(mirror)) == pytest.approx(1.0)
