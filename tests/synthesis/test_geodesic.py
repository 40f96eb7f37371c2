"""Surface distances against closed forms: a plane, a cylinder, and a plane with a slit."""

from __future__ import annotations

import numpy as np
import pytest
from mesh_helpers import grid, slit_plane

from talkface.errors import ParameterError
from talkface.synthesis.geodesic import surface_distances, surface_graph


def vertex_sources(*vertices):
    return np.array([[v] * 3 for v in vertices]), np.array([[1.0, 0.0, 0.0]] * len(vertices))


def test_plane_distances_are_euclidean_within_three_percent():
    v, f, idx = grid(40, 40)
    tri = np.array([[idx[5, 5]] * 3, [idx[20, 12], idx[20, 13], idx[21, 13]]])
    w = np.array([[1.0, 0, 0], [0.2, 0.3, 0.5]])
    d = surface_distances(v, f, tri, w)
    pts = np.einsum("mkd,mk->md", v[tri], w)
    exact = np.linalg.norm(v[:, None] - pts[None], axis=2)
    far = exact > 3
    rel = d.vertex_key[far] / exact[far] - 1
    assert rel.min() > -1e-9  # a path on the surface is never shorter than the chord
    assert rel.max() < 0.03
    assert d.key_key[0, 1] == pytest.approx(np.linalg.norm(pts[0] - pts[1]), rel=0.03)
    np.testing.assert_allclose(d.key_key, d.key_key.T)
    assert d.vertex_key[idx[5, 5], 0] == pytest.approx(0.0, abs=1e-8)


def test_plain_edge_paths_would_be_far_worse():
    # the refinement is what buys the accuracy: one ring is the mesh's edge graph
    v, f, idx = grid(30, 30)
    tri, w = vertex_sources(idx[15, 15])
    exact = np.linalg.norm(v - v[idx[15, 15]], axis=1)
    far = exact > 3
    rel1 = surface_distances(v, f, tri, w, rings=1).vertex_key[:, 0]
    rel3 = surface_distances(v, f, tri, w).vertex_key[:, 0]
    assert (rel1[far] / exact[far]).max() > 1.4  # against the grid's diagonals: sqrt(2)
    assert (rel3[far] / exact[far]).max() < 1.03


def test_cylinder_distances_match_the_unrolled_plane():
    r, n_a, n_z = 20.0, 90, 30
    ang = np.arange(n_a) * 2 * np.pi / n_a
    z = np.arange(n_z) * 1.5
    aa, zz = np.meshgrid(ang, z)
    v = np.c_[r * np.cos(aa.ravel()), r * np.sin(aa.ravel()), zz.ravel()]
    idx = np.arange(n_a * n_z).reshape(n_z, n_a)
    a, b = idx[:-1], np.roll(idx, -1, axis=1)[:-1]
    c, d = np.roll(idx, -1, axis=1)[1:], idx[1:]
    f = np.r_[np.c_[a.ravel(), b.ravel(), c.ravel()], np.c_[a.ravel(), c.ravel(), d.ravel()]]
    tri, w = vertex_sources(idx[0, 0])
    dist = surface_distances(v, f, tri, w).vertex_key[:, 0]
    dtheta = np.minimum(aa.ravel(), 2 * np.pi - aa.ravel())
    exact = np.hypot(r * dtheta, zz.ravel())
    far = exact > 6
    rel = dist[far] / exact[far] - 1
    # cells of 1.40 x 1.5 (less regular than the plane's squares); chords of the 90-gon are
    # 0.02 % shorter than the arcs
    assert np.abs(rel).max() < 0.04


def test_a_slit_separates_points_that_touch_in_space():
    v, f, upper, lower, a = slit_plane()
    assert np.linalg.norm(v[upper] - v[lower]) == 0
    tri, w = vertex_sources(upper)
    d = surface_distances(v, f, tri, w).vertex_key[:, 0]
    # from the middle of one edge of the cut to the other: round the end of the cut
    assert d[lower] == pytest.approx(2 * a, rel=0.03)
    # a point h below the cut's middle: to the cut's end and back, 2 * hypot(a, h) / 2 + ...
    h = 4
    below = np.flatnonzero((np.abs(v[:, 0]) < 1e-9) & (np.abs(v[:, 1] + h) < 1e-9))[0]
    assert d[below] == pytest.approx(a + np.hypot(a, h), rel=0.03)


def test_bad_arguments_are_named():
    v, f, _ = grid(4, 4)
    with pytest.raises(ParameterError, match="triangles"):
        surface_distances(v, f, np.array([[99, 0, 1]]), np.array([[1.0, 0, 0]]))
    with pytest.raises(ParameterError, match="faces"):
        surface_graph(v, f + 100)
    with pytest.raises(ParameterError, match="rings"):
        surface_graph(v, f, rings=0)


def test_points_inside_triangles_do_not_cross_the_slit_or_help_each_other():
    v, f, upper, lower, a = slit_plane()
    # a point on an upper-side triangle next to the slit, 1 mm from its end
    near_end = np.flatnonzero((np.abs(v[:, 1]) < 1e-9) & (np.abs(v[:, 0] + a + 1) < 1e-9))
    upper_tris = [t for t in range(len(f)) if v[f[t]].mean(0)[1] > 0
                  and np.abs(v[f[t], 0] + a - 0.5).max() < 1.0 and v[f[t], 1].max() <= 1]
    tri = f[upper_tris[0]]
    w = np.array([0.1, 0.8, 0.1])
    p = w @ v[tri]
    target = np.flatnonzero((np.abs(v[:, 0] - (-a + 2)) < 1e-9) & (np.abs(v[:, 1]) < 1e-9))
    target = [t for t in target if t >= len(v) - (2 * a - 1)]  # the lower copy
    end = np.array([-a, 0.0])
    exact = np.linalg.norm(p[:2] - end) + np.linalg.norm(v[target[0], :2] - end)
    d = surface_distances(v, f, tri[None], w[None])
    assert d.vertex_key[target[0], 0] == pytest.approx(exact, rel=0.05)
    # a second key point by the slit's end changes nothing for the first
    tri2, w2 = vertex_sources(int(near_end[0]))
    both = surface_distances(v, f, np.vstack([tri[None], tri2]), np.vstack([w[None], w2]))
    np.testing.assert_array_equal(both.vertex_key[:, 0], d.vertex_key[:, 0])


def test_close_points_on_one_triangle_are_joined_directly():
    v, f, _ = grid(10, 10, step=4.0)
    tri = np.array([f[40], f[40]])
    w = np.array([[0.30, 0.35, 0.35], [0.40, 0.30, 0.30]])
    d = surface_distances(v, f, tri, w)
    pts = np.einsum("mkd,mk->md", v[tri], w)
    assert d.key_key[0, 1] == pytest.approx(np.linalg.norm(pts[0] - pts[1]), rel=1e-9)


def test_weights_are_checked():
    v, f, _ = grid(4, 4)
    with pytest.raises(ParameterError, match="weights"):
        surface_distances(v, f, np.array([f[0]]), np.array([[2.0, -1.0, 0.0]]))
    with pytest.raises(ParameterError, match="M>=1"):
        surface_distances(v, f, np.zeros((0, 3), int), np.zeros((0, 3)))
