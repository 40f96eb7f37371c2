"""RBF deformation, Eq. 3-5: an independent per-frame oracle, properties, failures."""

from __future__ import annotations

import logging

import numpy as np
import pytest

from talkface.errors import ParameterError
from talkface.synthesis.deform import (
    DEFAULT_TAU,
    deform,
    rbf_sigma_squared,
    rbf_weights,
)
from talkface.synthesis.geodesic import SurfaceDistances, surface_distances
from talkface.synthesis.mesh import load_face_mesh, load_face_rig, markers_to_keypoints


def oracle(p0, v0, v, tau, kernel):
    """Eq. 3-5 written out with loops, one frame and one dimension at a time."""
    t_n, m_n = v.shape[:2]
    out = np.zeros((t_n,) + p0.shape)
    for t in range(t_n):
        sig2 = np.zeros(m_n)
        for m in range(m_n):
            dmin = min(np.sum((v[t, l] - v[t, m]) ** 2) for l in range(m_n) if l != m)
            sig2[m] = -dmin / (2 * np.log(tau))
        for k in range(3):
            phi = np.zeros((m_n, m_n))
            for l in range(m_n):
                for m in range(m_n):
                    d2 = ((v0[l, k] - v0[m, k]) ** 2 if kernel == "paper"
                          else np.sum((v0[l] - v0[m]) ** 2))
                    phi[l, m] = np.exp(-d2 / (2 * sig2[m]))
            w = np.linalg.solve(phi, v[t, :, k] - v0[:, k])
            for j in range(len(p0)):
                d2 = ((p0[j, k] - v0[:, k]) ** 2 if kernel == "paper"
                      else np.sum((p0[j] - v0) ** 2, axis=1))
                out[t, j, k] = p0[j, k] + np.sum(w * np.exp(-d2 / (2 * sig2)))
    return out


def cloud(rng, n_vertices=60, n_keys=6, n_frames=4, motion=1.0):
    """A random 'mesh' in a 100 mm box whose first n_keys vertices are the key points.

    The key points sit on a permuted 5 mm lattice, so that along every axis their neutral
    coordinates are distinct and 5 mm apart: the paper's per-dimension system of Eq. 4 is
    well conditioned only then (random points give condition numbers of 1e13 and more).
    """
    p0 = rng.uniform(-50, 50, size=(n_vertices, 3))
    lattice = np.stack([rng.permutation(n_keys) for _ in range(3)], axis=1) * 5.0 - 40.0
    p0[:n_keys] = lattice + rng.uniform(-0.2, 0.2, size=(n_keys, 3))
    v0 = p0[:n_keys]
    v = v0 + rng.normal(scale=motion, size=(n_frames, n_keys, 3))
    return p0, v0, v


@pytest.mark.parametrize("kernel", ["paper", "euclidean"])
def test_matches_per_frame_oracle(rng, kernel):
    p0, v0, v = cloud(rng)
    got = deform(p0, v0, v, tau=0.3, kernel=kernel, regularization=0.0)
    np.testing.assert_allclose(got, oracle(p0, v0, v, 0.3, kernel), rtol=0, atol=1e-9)


@pytest.mark.parametrize("kernel", ["paper", "euclidean"])
@pytest.mark.parametrize("dtype", [np.float64, np.float32])
def test_passes_through_key_points(rng, kernel, dtype):
    p0, v0, v = cloud(rng, n_vertices=200, n_keys=20, n_frames=30)
    p0, v0, v = p0.astype(dtype), v0.astype(dtype), v.astype(dtype)
    got = deform(p0, v0, v, tau=0.01, kernel=kernel, regularization=0.0)
    assert got.dtype == np.float64 and got.shape == (30, 200, 3)
    np.testing.assert_allclose(got[:, :20], v.astype(np.float64), rtol=0, atol=1e-9)


@pytest.mark.parametrize("tau", [0.05, DEFAULT_TAU, 0.9])
def test_sigma_satisfies_eq5(rng, tau):
    _, _, v = cloud(rng, n_keys=8, n_frames=5)
    sig2 = rbf_sigma_squared(v, tau)
    d2 = np.sum((v[:, :, None] - v[:, None, :]) ** 2, axis=-1)
    d2[:, np.arange(8), np.arange(8)] = np.inf
    np.testing.assert_allclose(np.exp(-d2.min(axis=2) / (2 * sig2)), tau, rtol=1e-12)


@pytest.mark.parametrize("kernel", ["paper", "euclidean"])
def test_zero_displacement_gives_neutral_mesh(rng, kernel):
    p0, v0, _ = cloud(rng)
    got = deform(p0, v0, np.repeat(v0[None], 3, axis=0), kernel=kernel)
    np.testing.assert_array_equal(got, np.broadcast_to(p0, got.shape))


@pytest.mark.parametrize("kernel", ["paper", "euclidean"])
def test_translation_moves_key_points_only(rng, kernel):
    """Eq. 3 has no polynomial term: a rigid shift c of all key points moves the key points
    by c and leaves vertices far from every key point where they were."""
    p0, v0, _ = cloud(rng, n_vertices=40, n_keys=6)
    far = np.array([[1e3, -1e3, 1e3]])
    p0 = np.vstack([p0, far])
    c = np.array([1.5, -2.0, 0.5])
    got = deform(p0, v0, (v0 + c)[None], kernel=kernel, regularization=0.0)[0]
    np.testing.assert_allclose(got[:6] - p0[:6], np.broadcast_to(c, (6, 3)), atol=1e-9)
    np.testing.assert_allclose(got[-1], far[0], atol=1e-12)
    inner = got[6:-1] - p0[6:-1]
    assert not np.allclose(inner, c, atol=1e-3)  # not a rigid translation in between


def test_paper_kernel_is_one_dimensional_per_axis(rng):
    """Per-dimension Gaussians: a vertex that shares key point m's neutral k-th coordinate
    moves along k exactly like key point m, wherever it is in the other two."""
    p0, v0, v = cloud(rng, n_vertices=30, n_keys=6, n_frames=2)
    probe = np.array([[v0[2, 0], 99.0, -99.0], [7.0, v0[4, 1], 33.0]])
    got = deform(np.vstack([p0, probe]), v0, v, kernel="paper", regularization=0.0)
    np.testing.assert_allclose(got[:, -2, 0] - probe[0, 0], v[:, 2, 0] - v0[2, 0], atol=1e-9)
    np.testing.assert_allclose(got[:, -1, 1] - probe[1, 1], v[:, 4, 1] - v0[4, 1], atol=1e-9)


def test_blocks_do_not_change_the_result(rng, monkeypatch):
    import talkface.synthesis.deform as d

    p0, v0, v = cloud(rng, n_frames=7)
    ref = np.stack([deform(p0, v0, v[t:t + 1], regularization=0.0)[0] for t in range(7)])
    monkeypatch.setattr(d, "BLOCK_FRAMES", 3)
    np.testing.assert_allclose(deform(p0, v0, v, regularization=0.0), ref, atol=1e-12)


def test_builtin_rig_with_a_marker_subset(rng):
    """Speech features drop NR and the eyebrows: any subset of the rig must deform."""
    mesh, rig = load_face_mesh(), load_face_rig()
    labels = [n for n in rig.names if n not in ("NR", "EBL", "EBR")]
    neutral = rng.normal(size=(len(labels), 3)) * 30
    markers = neutral + rng.normal(scale=1.5, size=(12, len(labels), 3))
    k0, k = markers_to_keypoints(markers, labels, neutral, rig, mesh)
    for kernel in ("paper", "euclidean"):
        out = deform(mesh.vertices, k0, k, kernel=kernel)
        assert out.shape == (12, len(mesh.vertices), 3) and np.isfinite(out).all()
    out = deform(mesh.vertices, k0, k, kernel="euclidean", regularization=0.0)
    sub = rig.select(labels)
    on_vertex = (sub.weights[:, 0] == 1.0)
    np.testing.assert_allclose(sub.keypoints(out)[:, on_vertex], k[:, on_vertex], atol=1e-9)


def test_coincident_key_points_raise(rng):
    p0, v0, v = cloud(rng, n_frames=3)
    v[1, 3] = v[1, 2]
    with pytest.raises(ParameterError, match="coincide in frame 1"):
        deform(p0, v0, v)


def test_singular_paper_system_raises_without_regularization(rng):
    p0, v0, v = cloud(rng, n_frames=2)
    v0 = v0.copy()
    v0[1, 0] = v0[0, 0]  # two key points share x: identical rows in Eq. 4 for k = x
    with pytest.raises(ParameterError, match="singular or ill-conditioned"):
        deform(p0, v0, v, kernel="paper", regularization=0.0)
    assert np.isfinite(deform(p0, v0, v, kernel="paper", regularization=1e-2)).all()


@pytest.mark.parametrize(("kwargs", "match"), [
    ({"tau": 1.0}, "tau"), ({"tau": 0.0}, "tau"), ({"kernel": "cubic"}, "kernel"),
    ({"regularization": -1.0}, "regularization")])
def test_bad_parameters(rng, kwargs, match):
    p0, v0, v = cloud(rng)
    with pytest.raises(ParameterError, match=match):
        deform(p0, v0, v, **kwargs)


def test_bad_shapes(rng):
    p0, v0, v = cloud(rng)
    with pytest.raises(ParameterError, match="keys"):
        rbf_weights(v0, v[:, :3])
    with pytest.raises(ParameterError, match="vertices"):
        deform(p0[:, :2], v0, v)
    v[0, 0, 0] = np.nan
    with pytest.raises(ParameterError, match="finite"):
        deform(p0, v0, v)


def euclidean_as_surface(p0, v0):
    """SurfaceDistances that are the plain 3-D distances (a flat world)."""
    return SurfaceDistances(np.linalg.norm(p0[:, None] - v0[None], axis=2),
                            np.linalg.norm(v0[:, None] - v0[None], axis=2))


def test_geodesic_kernel_with_straight_distances_is_the_euclidean_kernel(rng):
    # where surface distance = 3-D distance, Eq. 5 with the stretch ratio is Eq. 5 itself
    p0, v0, v = cloud(rng, n_vertices=80, n_keys=8, n_frames=5)
    got = deform(p0, v0, v, kernel="geodesic", distances=euclidean_as_surface(p0, v0))
    np.testing.assert_allclose(got, deform(p0, v0, v, kernel="euclidean"), rtol=0, atol=1e-9)
    np.testing.assert_allclose(got[:, :8], v, atol=1e-9)


def slit_sheet(n=31, half=8):
    """A 1 mm grid cut along y = 0 for |x| < half mm: (V, 3), (F, 3), upper, lower copies."""
    from mesh_helpers import slit_plane

    v, f, upper, lower, _ = slit_plane(n, half)
    return v, f, upper, lower


def test_geodesic_kernel_opens_a_slit_that_the_euclidean_kernel_keeps_shut():
    v, f, upper, lower = slit_sheet()
    # key points 3 mm above and below the slit's middle, and four far corners held still
    def at(x, y):
        return int(np.argmin(np.linalg.norm(v[:, :2] - [x, y], axis=1)))

    keys = [at(0, 3), at(0, -3), at(-14, -14), at(14, -14), at(-14, 14), at(14, 14)]
    tri = np.array([[k] * 3 for k in keys])
    w = np.array([[1.0, 0, 0]] * len(keys))
    v0 = v[keys]
    moved = v0.copy()
    moved[0, 1] += 3.0  # the upper flap up
    moved[1, 1] -= 3.0  # the lower flap down
    dist = surface_distances(v, f, tri, w)
    geo = deform(v, v0, moved[None], kernel="geodesic", distances=dist)[0]
    euc = deform(v, v0, moved[None], kernel="euclidean")[0]
    gap_geo = geo[upper, 1] - geo[lower, 1]
    gap_euc = euc[upper, 1] - euc[lower, 1]
    assert gap_geo > 4.0  # the cut's two edges follow their own flaps
    assert abs(gap_euc) < 1e-9  # one place in space, one displacement


def test_geodesic_kernel_needs_matching_distances(rng):
    p0, v0, v = cloud(rng)
    with pytest.raises(ParameterError, match="distances"):
        deform(p0, v0, v, kernel="geodesic")
    d = euclidean_as_surface(p0, v0)
    with pytest.raises(ParameterError, match="distances"):
        deform(p0[:10], v0, v, kernel="geodesic", distances=d)
    far = SurfaceDistances(d.vertex_key, np.where(np.eye(len(v0)), 0, np.inf))
    with pytest.raises(ParameterError, match="not connected"):
        deform(p0, v0, v, kernel="geodesic", distances=far)


def pleated_cone(k=5, h=1.0, nr=15, nt=120, radius=1.5):
    """z = h r cos(k theta): a smooth, pleated surface on which the Gaussian matrix of surface
    distances goes singular at some tau (it is not positive definite in general)."""
    rs = np.linspace(0, radius, nr + 1)[1:]
    th = np.arange(nt) * 2 * np.pi / nt
    v = np.vstack([[0.0, 0.0, 0.0]] + [[r * np.cos(t), r * np.sin(t), h * r * np.cos(k * t)]
                                       for r in rs for t in th])

    def idx(i, j):
        return 1 + i * nt + (j % nt)

    f = [[0, idx(0, j), idx(0, j + 1)] for j in range(nt)]
    for i in range(nr - 1):
        for j in range(nt):
            a, b, c, d = idx(i, j), idx(i, j + 1), idx(i + 1, j + 1), idx(i + 1, j)
            f += [[a, b, c], [a, c, d]]
    ring = int(np.argmin(np.abs(rs - 1.0)))
    keys = [0] + [idx(ring, j * nt // 6) for j in range(6)]
    return v, np.array(f), keys


def test_an_ill_conditioned_geodesic_system_is_damped_or_refused_never_blown_up(caplog):
    from scipy.optimize import brentq

    v, f, keys = pleated_cone()
    tri = np.array([[q] * 3 for q in keys])
    dist = surface_distances(v, f, tri, np.tile([1.0, 0.0, 0.0], (len(keys), 1)))
    v0 = v[keys]

    def det(tau):
        s = 0.5 / rbf_sigma_squared(v0[None], tau, surface=dist.key_key, keys_neutral=v0)[0]
        return np.linalg.det(np.exp(-dist.key_key**2 * s[None]))

    taus = np.linspace(0.05, 0.95, 91)
    signs = np.sign([det(t) for t in taus])
    cross = np.flatnonzero(signs[1:] != signs[:-1])
    assert cross.size, "the pleated cone should have a singular tau"
    tau_bad = brentq(det, taus[cross[0]], taus[cross[0] + 1])
    moved = (v0 + [0.2, 0.1, 0.0])[None]
    with pytest.raises(ParameterError, match="ill-conditioned in frame 0.*not positive"):
        deform(v, v0, moved, tau=tau_bad, kernel="geodesic", distances=dist, regularization=0.0)
    # the default regularisation never refuses: the bad frame is solved damped, with a notice,
    # and the surface moves no further than the damped solve allows (not 512 mm)
    with caplog.at_level(logging.WARNING, logger="talkface.synthesis.deform"):
        auto = deform(v, v0, moved, tau=tau_bad, kernel="geodesic", distances=dist)[0]
    assert "ill-conditioned in 1 of 1 frames" in caplog.text
    damped = deform(v, v0, moved, tau=tau_bad, kernel="geodesic", distances=dist,
                    regularization=1e-2)[0]
    np.testing.assert_array_equal(auto, damped)
    assert np.abs(auto - v).max() < 1.0
    # with narrow kernels the same keys deform the surface sensibly
    out = deform(v, v0, moved, tau=0.05, kernel="geodesic", distances=dist)[0]
    assert np.abs(out - v).max() <= 0.2237 + 1e-9


def test_key_points_that_touch_in_space_are_fine_for_the_geodesic_kernel():
    # two key points at one place, far apart on the surface (the lips' inner edges)
    v, f, upper, lower = slit_sheet()
    keys = [upper, lower, 0, len(v) // 2 - 1]
    tri = np.array([[k] * 3 for k in keys])
    dist = surface_distances(v, f, tri, np.tile([1.0, 0.0, 0.0], (4, 1)))
    v0 = v[keys]
    s2 = rbf_sigma_squared(v0[None], surface=dist.key_key, keys_neutral=v0)
    assert np.isfinite(s2).all() and (s2 > 0).all()
    with pytest.raises(ParameterError, match="keys_neutral"):
        rbf_sigma_squared(v0[None], surface=dist.key_key)
