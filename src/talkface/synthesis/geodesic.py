"""Distances along a triangle mesh's surface, for the RBF kernel that respects the lips.

The upper and lower lips of a face mesh touch in space but are far apart on the surface: a
path from one to the other runs round a lip corner or through the mouth cavity. A Gaussian of
the 3-D distance (``kernel="euclidean"`` in :mod:`talkface.synthesis.deform`) gives the
inner edges of both lips nearly the same displacement, so the mouth cannot open; a Gaussian
of the surface distance moves each lip with its own markers (``kernel="geodesic"``).

The distance is the shortest path in a graph whose edges are the straight chords between
vertices at most ``RINGS`` (3) mesh edges apart. Paths along mesh edges alone zig-zag and
overestimate by up to 41 % on a regular triangulated grid; three rings of chords bring the
error to a few per cent (tested against closed forms on a plane and a cylinder). Because the
rings are topological, a chord never joins surfaces that are close in space but far apart on
the mesh (the two lips); near the end of such a gap (a mouth corner) a chord would cross it,
so a chord is kept only if it is at least ``CHORD_RATIO`` of the edge path it replaces.
Chords within about one ring of a gap's end (and across tight folds) can still pass the
filter: against a 4x subdivided copy of the built-in face, distances are off by a median of
-1 % and at worst -19 % (a mouth-cavity vertex to a lip marker, across the lip's roll). A
barycentric source point is an extra node with filtered chords to its triangle's corners and
what they reach, searched from alone (see :func:`surface_distances`).

Public API
----------
SurfaceDistances        vertex -> key point (V, M) and key point -> key point (M, M), mm
surface_graph           the refined edge graph of a mesh, (V, V) sparse
surface_distances       shortest surface paths from barycentric points to every vertex
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.sparse import coo_matrix, csr_matrix
from scipy.sparse.csgraph import dijkstra

from talkface.errors import ParameterError

#: Chords join vertices up to this many edges apart (see the module docstring).
RINGS = 3
#: A chord is kept only if at least this fraction of the edge path it short-cuts: on a flat
#: triangulated grid every chord is at least 0.707 of its edge path; across a slit in the
#: surface (the lips' seam near a mouth corner) the chord is far shorter and is dropped.
CHORD_RATIO = 0.6
#: csgraph drops explicitly stored zeros; a key point on a vertex is tied to it by this length.
_ZERO_LENGTH = 1e-9


@dataclass(frozen=True)
class SurfaceDistances:
    """Surface distances between mesh vertices and key points, mm.

    Attributes
    ----------
    vertex_key : ndarray of shape (V, M)
        From every vertex to every key point; ``inf`` where they are not connected (e.g. a
        separate part of the model such as the teeth).
    key_key : ndarray of shape (M, M)
        Between key points (symmetric, zero diagonal).
    """

    vertex_key: np.ndarray
    key_key: np.ndarray

    def select(self, index) -> SurfaceDistances:
        """The distances of a subset of the key points, in the order of ``index``."""
        index = np.asarray(index, dtype=np.int64)
        return SurfaceDistances(self.vertex_key[:, index], self.key_key[np.ix_(index, index)])


def _check_mesh(vertices: np.ndarray, faces: np.ndarray, rings: int):
    vertices = np.asarray(vertices, dtype=np.float64)
    faces = np.asarray(faces, dtype=np.int64)
    if vertices.ndim != 2 or vertices.shape[1] != 3:
        raise ParameterError(f"vertices: expected shape (V, 3), got {vertices.shape}")
    if faces.ndim != 2 or faces.shape[1] != 3 or faces.size == 0:
        raise ParameterError(f"faces: expected shape (F>=1, 3), got {faces.shape}")
    if faces.min() < 0 or faces.max() >= len(vertices):
        raise ParameterError("faces: vertex index outside the mesh")
    if rings < 1:
        raise ParameterError(f"rings: expected >= 1, got {rings}")
    return vertices, faces


def ring_paths(vertices: np.ndarray, faces: np.ndarray, rings: int = RINGS) -> csr_matrix:
    """Shortest edge-path lengths between vertices at most ``rings`` edges apart: (V, V).

    A min-plus power of the edge lengths, pruned to the shortest walk per pair after each
    step (which gives the same result as keeping every walk, at a fraction of the cost).
    The diagonal is not stored.
    """
    vertices, faces = _check_mesh(vertices, faces, rings)
    n = len(vertices)
    e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    e = np.unique(np.concatenate([e, e[:, ::-1]]), axis=0)
    length = np.linalg.norm(vertices[e[:, 0]] - vertices[e[:, 1]], axis=1)
    edges = coo_matrix((length, (e[:, 0], e[:, 1])), shape=(n, n)).tocsr()
    paths = (e[:, 0], e[:, 1], length)
    best = paths
    for _ in range(rings - 1):
        paths = _shortest(_extend(paths, edges))
        best = _shortest(tuple(np.concatenate(x) for x in zip(best, paths, strict=True)))
    r, c, along = best
    off = r != c
    return coo_matrix((np.maximum(along[off], _ZERO_LENGTH), (r[off], c[off])),
                      shape=(n, n)).tocsr()


def surface_graph(vertices: np.ndarray, faces: np.ndarray, rings: int = RINGS,
                  paths: csr_matrix | None = None) -> csr_matrix:
    """Chords between vertices at most ``rings`` edges apart, weighted by length: (V, V).

    Parameters
    ----------
    vertices : ndarray of shape (V, 3)
    faces : ndarray of shape (F, 3)
    rings : int >= 1
        1 is the plain edge graph.
    paths : sparse (V, V), optional
        :func:`ring_paths` of the mesh for ``rings``, if already computed.
    """
    vertices, faces = _check_mesh(vertices, faces, rings)
    along = ring_paths(vertices, faces, rings) if paths is None else paths
    a = coo_matrix(along)
    chord = np.linalg.norm(vertices[a.row] - vertices[a.col], axis=1)
    # a chord much shorter than the surface path it replaces crosses a gap in the surface
    keep = chord >= CHORD_RATIO * a.data
    return coo_matrix((np.maximum(chord[keep], _ZERO_LENGTH), (a.row[keep], a.col[keep])),
                      shape=along.shape).tocsr()


def _extend(paths, edges: csr_matrix):
    """Every path (start, end, length) extended by one edge out of its end."""
    start, end, length = paths
    counts = np.diff(edges.indptr)[end]
    pos = np.repeat(edges.indptr[end], counts) + (
        np.arange(counts.sum()) - np.repeat(np.cumsum(counts) - counts, counts))
    return (np.repeat(start, counts), edges.indices[pos],
            np.repeat(length, counts) + edges.data[pos])


def _shortest(paths):
    """The shortest of the listed paths between each (start, end) pair."""
    start, end, length = paths
    order = np.lexsort((length, end, start))
    start, end, length = start[order], end[order], length[order]
    first = np.ones(len(start), bool)
    first[1:] = (start[1:] != start[:-1]) | (end[1:] != end[:-1])
    return start[first], end[first], length[first]


def _point_links(p: np.ndarray, corners: np.ndarray, vertices: np.ndarray,
                 paths: csr_matrix) -> tuple[np.ndarray, np.ndarray]:
    """Chords from a point on a triangle to the vertices its corners reach: (targets, lengths).

    A chord is kept, as between vertices, only if it is at least ``CHORD_RATIO`` of the
    surface path it replaces (from the point to a corner, then the corner's edge path).
    """
    to_corner = np.linalg.norm(vertices[corners] - p, axis=1)
    near = np.union1d(corners, paths[corners].indices)
    along = np.full(len(near), np.inf)
    for c, dc in zip(corners, to_corner, strict=True):
        row = paths[c]
        pos = np.searchsorted(near, row.indices)
        along[pos] = np.minimum(along[pos], dc + row.data)
        along[np.searchsorted(near, c)] = min(along[np.searchsorted(near, c)], dc)
    chord = np.linalg.norm(vertices[near] - p, axis=1)
    keep = chord >= CHORD_RATIO * along - 1e-12
    return near[keep], np.maximum(chord[keep], _ZERO_LENGTH)


def surface_distances(
    vertices: np.ndarray,
    faces: np.ndarray,
    triangles: np.ndarray,
    weights: np.ndarray,
    rings: int = RINGS,
) -> SurfaceDistances:
    """Shortest surface paths from M barycentric points to every vertex and to each other.

    Each point is a graph node of its own, with chords to its triangle's corners and what they
    reach (filtered like the vertices' chords), and is searched from alone: one point never
    offers a shortcut to another. Two points whose triangles share an edge (or are one triangle)
    are also joined directly, and so are points whose triangles share one corner if the
    straight line passes the same filter against the path through it, so close key points
    are not made to detour through a vertex.

    Parameters
    ----------
    vertices : ndarray of shape (V, 3)
    faces : ndarray of shape (F, 3)
    triangles : ndarray of shape (M, 3)
        The corners carrying each point (a point on a vertex repeats its index).
    weights : ndarray of shape (M, 3)
        Barycentric weights, >= 0, rows summing to 1.
    rings : int
        See :func:`surface_graph`.

    Returns
    -------
    SurfaceDistances
    """
    vertices, faces = _check_mesh(vertices, faces, rings)
    triangles = np.asarray(triangles, dtype=np.int64)
    weights = np.asarray(weights, dtype=np.float64)
    if (triangles.ndim != 2 or triangles.shape[1] != 3 or weights.shape != triangles.shape
            or len(triangles) == 0):
        raise ParameterError(f"triangles, weights: expected two (M>=1, 3) arrays, got "
                             f"{triangles.shape}, {weights.shape}")
    if triangles.min() < 0 or triangles.max() >= len(vertices):
        raise ParameterError("triangles: vertex index outside the mesh")
    if (weights < -1e-9).any() or not np.allclose(weights.sum(axis=1), 1.0, atol=1e-6):
        raise ParameterError("weights: barycentric weights must be >= 0 and sum to 1")
    paths = ring_paths(vertices, faces, rings)
    graph = coo_matrix(surface_graph(vertices, faces, rings, paths=paths))
    n, m = len(vertices), len(triangles)
    points = np.einsum("mkd,mk->md", vertices[triangles], weights)  # (M, 3)
    links = [_point_links(p, np.unique(tri), vertices, paths)
             for tri, p in zip(triangles, points, strict=True)]
    vertex_key = np.empty((n, m))
    for i, (targets, lengths) in enumerate(links):
        rows = np.concatenate([graph.row, np.full(len(targets), n), targets])
        cols = np.concatenate([graph.col, targets, np.full(len(targets), n)])
        vals = np.concatenate([graph.data, lengths, lengths])
        g = coo_matrix((vals, (rows, cols)), shape=(n + 1, n + 1)).tocsr()
        vertex_key[:, i] = dijkstra(g, directed=True, indices=n)[:n]
    key_key = np.zeros((m, m))
    for i in range(m):
        for j in range(m):
            if i != j:
                targets, lengths = links[j]
                key_key[i, j] = (vertex_key[targets, i] + lengths).min()
    # direct chords between points whose triangles touch: across a shared edge (or inside one
    # triangle) the chord lies on the surface or next to it; across a single shared corner it
    # must pass the filter against the path through that corner (the two sides of a slit
    # meet only in a corner)
    for i in range(m):
        for j in range(i + 1, m):
            shared = np.intersect1d(triangles[i], triangles[j])
            if shared.size:
                via = (np.linalg.norm(vertices[shared] - points[i], axis=1)
                       + np.linalg.norm(vertices[shared] - points[j], axis=1)).min()
                chord = float(np.linalg.norm(points[i] - points[j]))
                if shared.size >= 2 or chord >= CHORD_RATIO * via - 1e-12:
                    key_key[i, j] = min(key_key[i, j], chord)
                    key_key[j, i] = min(key_key[j, i], chord)
    key_key = np.minimum(key_key, key_key.T)
    return SurfaceDistances(vertex_key, key_key)
