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


def _rotation_factor_by_svd(a: np.ndarray) -> np.ndarray:
    """The earlier implementation, one LAPACK SVD per matrix: U diag(1, 1, sign det) V^T."""
    u, _, vt = np.linalg.svd(a)
    d = np.sign(np.linalg.det(u @ vt))
    d = np.where(d == 0, 1.0, d)
    u[..., :, 2] *= d[..., None]
    return u @ vt


def test_rotation_factor_equals_the_svd_on_every_kind_of_matrix(rng):
    """Newton's polar iteration where it applies, the SVD elsewhere: the same rotation."""
    near = Rotation.random(200, random_state=rng).as_matrix() + rng.normal(0, 1e-3, (200, 3, 3))
    general = [rng.normal(size=(300, 3, 3)) * scale for scale in (1e-6, 1.0, 1e6)]
    ill = rng.normal(size=(50, 3, 3)) @ np.diag([1.0, 1.0, 1e-4])  # condition number ~1e4
    flat = rng.normal(size=(20, 3, 3)) @ np.diag([1.0, 1.0, 0.0])  # rank 2: not unique
    mirror = Rotation.random(20, random_state=rng).as_matrix() @ np.diag([1.0, 1.0, -1.0])
    for m in [near, *general, ill, flat, mirror, np.zeros((1, 3, 3))]:
        got = nearest_rotation(m)
        ref = _rotation_factor_by_svd(m)
        # the polar factor's condition number is 1 / (s_2 + s_3) in units of |m|
        s = np.linalg.svd(m, compute_uv=False)
        cond = s[:, 0] / np.maximum(s[:, 1] + s[:, 2], 1e-300)
        tol = 1e-14 * np.maximum(cond, 1.0)[:, None, None]
        assert (np.abs(got - ref) <= tol).all() or m is flat
        assert np.abs(np.linalg.det(got) - 1.0).max() < 1e-12
        assert np.abs(got @ np.swapaxes(got, 1, 2) - np.eye(3)).max() < 1e-13
    # rank 2 with its two singular vectors well defined: the same rotation (a Kabsch fit of
    # three points, whose third axis the sign rule fixes)
    three = rng.normal(0.0, 40.0, (30, 3, 3))
    r, t = random_motion(rng, 30)
    r_hat, _ = kabsch(three, apply_rigid(r, t, three))
    np.testing.assert_allclose(r_hat, r, atol=1e-11)
    # the leading axes keep their shape
    batch = rng.normal(size=(2, 4, 3, 3))
    np.testing.assert_allclose(nearest_rotation(batch), _rotation_factor_by_svd(batch),
                               atol=1e-12)


def test_kabsch_equals_the_svd_solution_on_head_like_fits(rng):
    """Weighted fits of 4 jittered references (one at weight 0 in some frames, the case of the
    marker cleaning): the Newton path gives the SVD's rotation to rounding."""
    ref = rng.normal(0.0, 60.0, (4, 3)) + [0.0, 0.0, 1400.0]
    r, t = random_motion(rng, 300)
    moved = apply_rigid(r, t, np.broadcast_to(ref, (300, 4, 3))) + rng.normal(0, 0.3, (300, 4, 3))
    w = np.ones((300, 4))
    w[100:150, 1] = 0.0
    r_hat, t_hat = kabsch(moved, ref, w)
    wn = w / w.sum(axis=1, keepdims=True)
    pc, qc = np.einsum("tk,tki->ti", wn, moved), wn @ ref
    h = np.einsum("tk,tki,tkj->tij", wn, moved - pc[:, None], ref[None] - qc[:, None])
    r_ref = _rotation_factor_by_svd(np.swapaxes(h, 1, 2))
    np.testing.assert_allclose(r_hat, r_ref, atol=1e-14)
    np.testing.assert_allclose(t_hat, qc - np.einsum("tij,tj->ti", r_ref, pc), atol=1e-10)
    np.testing.assert_allclose(r_hat, np.swapaxes(r, 1, 2), atol=0.1)  # and near the motion


def test_apply_rigid_equals_the_per_frame_product(rng):
    r, t = random_motion(rng, 7)
    x = rng.normal(0.0, 100.0, (7, 5, 3))
    ref = np.stack([x[k] @ r[k].T + t[k] for k in range(7)])
    np.testing.assert_allclose(apply_rigid(r, t, x), ref, rtol=0, atol=1e-12)
