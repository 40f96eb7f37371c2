"""Small meshes with known surface distances, shared by the geodesic and RBF tests."""

from __future__ import annotations

import numpy as np


def grid(nx: int, ny: int, step: float = 1.0):
    """A triangulated (nx, ny) grid in the plane z = 0: vertices (nx*ny, 3), faces, index."""
    x, y = np.meshgrid(np.arange(nx) * step, np.arange(ny) * step)
    verts = np.c_[x.ravel(), y.ravel(), np.zeros(x.size)]
    idx = np.arange(nx * ny).reshape(ny, nx)
    a, b = idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel()
    c, d = idx[1:, 1:].ravel(), idx[1:, :-1].ravel()
    return verts, np.r_[np.c_[a, b, c], np.c_[a, c, d]], idx


def slit_plane(n: int = 41, half_slit: int = 10):
    """A grid cut along y = 0 for |x| <= half_slit: the two edges of the cut are separate
    vertices at the same place (like the two lips of a closed mouth)."""
    v, f, idx = grid(n, n)
    centre = n // 2
    v = v - v[idx[centre, centre]]
    cut_cols = np.arange(centre - half_slit + 1, centre + half_slit)  # inner cut vertices
    dup = idx[centre, cut_cols]
    new = np.arange(len(v), len(v) + len(dup))
    remap = dict(zip(dup.tolist(), new.tolist(), strict=True))
    v = np.vstack([v, v[dup]])
    # triangles below the cut line use the duplicated copy
    below = v[f].mean(1)[:, 1] < 0
    f = f.copy()
    for t in np.flatnonzero(below):
        f[t] = [remap.get(int(i), int(i)) for i in f[t]]
    upper = idx[centre, centre]
    lower = remap[int(upper)]
    return v, f, upper, lower, half_slit
