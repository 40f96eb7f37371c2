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
so a chord is kept only if it is at least ``CHORD_RATIO`` of the edge path it replaces. A
barycentric source point joins the graph as an extra node with chords to its triangle's
corners and everything they reach.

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


def surface_graph(vertices: np.ndarray, faces: np.ndarray, rings: int = RINGS) -> csr_matrix:
    """Chords between vertices at most ``rings`` edges apart, weighted by length: (V, V).

    Parameters
    ----------
    vertices : ndarray of shape (V, 3)
    faces : ndarray of shape (F, 3)
    rings : int >= 1
        1 is the plain edge graph.
    """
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
    n = len(vertices)
    e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    e = np.unique(np.concatenate([e, e[:, ::-1]]), axis=0)
    edges = coo_matrix((np.linalg.norm(vertices[e[:, 0]] - vertices[e[:, 1]], axis=1),
                        (e[:, 0], e[:, 1])), shape=(n, n)).tocsr()
    # edge-path lengths to everything within `rings` edges: a min-plus power of the edges
    paths = (e[:, 0], e[:, 1], np.linalg.norm(vertices[e[:, 0]] - vertices[e[:, 1]], axis=1))
    best = paths
    for _ in range(rings - 1):
        paths = _extend(paths, edges)
        best = _shortest(tuple(np.concatenate(x) for x in zip(best, paths, strict=True)))
    r, c, along = best
    off = r != c
    r, c, along = r[off], c[off], along[off]
    chord = np.linalg.norm(vertices[r] - vertices[c], axis=1)
    # a chord much shorter than the surface path it replaces crosses a gap in the surface
    keep = chord >= CHORD_RATIO * along
    length = np.maximum(chord[keep], _ZERO_LENGTH)
    return coo_matrix((length, (r[keep], c[keep])), shape=(n, n)).tocsr()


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


def surface_distances(
    vertices: np.ndarray,
    faces: np.ndarray,
    triangles: np.ndarray,
    weights: np.ndarray,
    graph: csr_matrix | None = None,
) -> SurfaceDistances:
    """Shortest surface paths from M barycentric points to every vertex and to each other.

    Parameters
    ----------
    vertices : ndarray of shape (V, 3)
    faces : ndarray of shape (F, 3)
    triangles : ndarray of shape (M, 3)
        The corners carrying each point (a point on a vertex repeats its index).
    weights : ndarray of shape (M, 3)
        Barycentric weights, rows summing to 1.
    graph : sparse (V, V), optional
        :func:`surface_graph` of the mesh, if already built.

    Returns
    -------
    SurfaceDistances
    """
    vertices = np.asarray(vertices, dtype=np.float64)
    triangles = np.asarray(triangles, dtype=np.int64)
    weights = np.asarray(weights, dtype=np.float64)
    if triangles.ndim != 2 or triangles.shape[1] != 3 or weights.shape != triangles.shape:
        raise ParameterError(f"triangles, weights: expected two (M, 3) arrays, got "
                             f"{triangles.shape}, {weights.shape}")
    if triangles.min() < 0 or triangles.max() >= len(vertices):
        raise ParameterError("triangles: vertex index outside the mesh")
    if graph is None:
        graph = surface_graph(vertices, faces)
    n, m = len(vertices), len(triangles)
    points = np.einsum("mkd,mk->md", vertices[triangles], weights)  # (M, 3)
    # a point is tied by chords to its corners and to everything they reach by a chord
    rows, cols, vals = [], [], []
    for i, (tri, p) in enumerate(zip(triangles, points, strict=True)):
        corners = np.unique(tri)
        near = np.union1d(corners, graph[corners].indices)
        rows.append(np.full(len(near), n + i))
        cols.append(near)
        vals.append(np.maximum(np.linalg.norm(vertices[near] - p, axis=1), _ZERO_LENGTH))
    rows, cols, vals = np.concatenate(rows), np.concatenate(cols), np.concatenate(vals)
    tie = coo_matrix((vals, (rows, cols)), shape=(n + m, n + m)).tocsr()
    g = coo_matrix(graph)
    full = coo_matrix((g.data, (g.row, g.col)), shape=(n + m, n + m)).tocsr() + tie + tie.T
    d = dijkstra(full, directed=False, indices=np.arange(n, n + m))  # (M, V + M)
    key_key = 0.5 * (d[:, n:] + d[:, n:].T)
    np.fill_diagonal(key_key, 0.0)
    return SurfaceDistances(np.ascontiguousarray(d[:, :n].T), key_key)
