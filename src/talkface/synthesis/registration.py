"""Your own marker set on the built-in face: the marker map, the registration, new points.

A corpus recorded with other marker names and in another lab frame drives the built-in face
once three things are known:

1. **which face point each marker is** (the marker map): ``[markers.face]`` in corpus.toml or
   ``--marker-map FILE``, one ``marker point`` pair each, ``point`` a name of the face rig
   (``UL``, ``LL``, ``LCL``, ... in ``data/face/markers.json``, or a point added with
   :func:`place_point`), or ``-`` for a marker that is not on the face;
2. **the lab frame's axes** (``[markers] axes``): the talker direction of the lab's +x, +y and
   +z, e.g. ``["anterior", "up", "right"]``. They may form a left-handed frame;
3. **the registration**, computed here from the user's own neutral face: a least-squares
   similarity (Umeyama) from the mapped neutral markers to their points on the mesh,

       x_mesh = s R A x_lab + t,

   where A is the signed permutation of the axes (the identity when none are given) and R a
   proper rotation. It is fitted on the mapped markers that the rig lists as registration
   points (``registration.fit_markers``: bony or rigid-at-rest places) when at least three
   non-collinear ones are mapped, else on all mapped markers. The fit is refused when the
   face's mirror image fits far better (left and right swapped in the map, or a left-handed
   lab without its axes), when its residual is large against the points' spread, and, with
   axes given, when R turns the face by more than ``MAX_AXES_TURN_DEG`` from them.

Only the displacement ``x(t) - x(neutral)`` is carried over, scaled and turned by ``s R A``
(:func:`talkface.synthesis.mesh.markers_to_keypoints`), so a corpus converted by any rotation,
translation and axis permutation moves the face exactly as the original does.

Public API
----------
axes_matrix         ["anterior", "up", "right"] -> A (3, 3), x_head = A x_lab
read_marker_map     a ``marker point`` file -> {marker: point or None}
map_markers         the model's marker labels -> (their indices, face points) on a rig
register_neutral    neutral markers (N, 3) + their face points -> the rig with its registration
closest_surface_point  a point (3,) -> the nearest point on the mesh's triangles
place_point         a rig document with one more point (triangle, barycentric weights)
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from dataclasses import replace
from pathlib import Path

import numpy as np

from talkface.corpus.formats import read_pairs
from talkface.errors import DataError, ParameterError
from talkface.geometry import fit_similarity
from talkface.synthesis.mesh import FaceMesh, FaceRig

#: the talker directions a lab axis may point to, in the head frame (X left, Y up, Z anterior)
DIRECTIONS = {
    "left": (1, 0, 0), "right": (-1, 0, 0),
    "up": (0, 1, 0), "down": (0, -1, 0),
    "anterior": (0, 0, 1), "posterior": (0, 0, -1),
}
#: the face may turn at most this much away from the axes corpus.toml declares (degrees)
MAX_AXES_TURN_DEG = 45.0
#: the fit's RMS residual may be at most this fraction of the fitted points' RMS spread
MAX_RELATIVE_RESIDUAL = 0.35
#: a mirrored fit this much better than the proper one means the map or the axes are mirrored
MIRROR_RATIO = 0.5
#: a point placed farther than this from the surface (mm) is refused
MAX_PLACE_DISTANCE_MM = 20.0
NOT_ON_FACE = "-"


def axes_matrix(axes: Sequence[str], source: str | Path | None = None) -> np.ndarray:
    """The signed permutation A (3, 3) with ``x_head = A @ x_lab``.

    ``axes`` names the talker direction of the lab's +x, +y, +z (``left``, ``right``, ``up``,
    ``down``, ``anterior``, ``posterior``); together they must cover the three body axes.
    """
    if isinstance(axes, str) or len(axes) != 3:
        raise DataError(source, f"[markers] axes: expected three directions for +x, +y, +z "
                                f"(e.g. [\"anterior\", \"up\", \"right\"]), got {axes!r}")
    cols = []
    for a in axes:
        key = str(a).strip().lower()
        if key not in DIRECTIONS:
            raise DataError(source, f"[markers] axes: unknown direction {a!r} (known: "
                                    f"{', '.join(DIRECTIONS)})")
        cols.append(DIRECTIONS[key])
    m = np.array(cols, dtype=np.float64).T
    if abs(abs(np.linalg.det(m)) - 1.0) > 1e-9:
        raise DataError(source, f"[markers] axes: {list(axes)} name a body axis twice")
    return m


def read_marker_map(path: str | Path) -> dict[str, str | None]:
    """A marker map file: one ``marker point`` pair per line (``#`` comments); ``point`` is a
    face rig name or ``-`` (the marker is not on the face)."""
    out: dict[str, str | None] = {}
    pairs = read_pairs(path, "marker map",
                       "'marker point' (point '-' if the marker is not on the face)")
    for n, marker, point in pairs:
        if marker in out:
            raise DataError(path, f"line {n}: marker {marker!r} is mapped twice")
        out[marker] = None if point == NOT_ON_FACE else point
    if not out:
        raise DataError(path, "the marker map is empty")
    return out


def map_markers(
    labels: Sequence[str],
    rig_names: Sequence[str],
    mapping: Mapping[str, str | None] | None = None,
    *,
    known: Sequence[str] | None = None,
    source: str | Path | None = None,
) -> tuple[list[int], list[str], list[str]]:
    """Which of the model's markers move which face point.

    Parameters
    ----------
    labels : sequence of str, length M
        The model's markers.
    rig_names : sequence of str
        The face points of the rig.
    mapping : mapping, optional
        marker -> face point (None: not on the face). Without it a marker drives the point of
        its own name, and a marker with another name is left out (reported in ``unmapped``).
        With it, a marker it does not name drives the point of its own name if there is one;
        otherwise it is an error (the map is expected to be complete).
    known : sequence of str, optional
        All marker names of the corpus (default ``labels``); a map key outside them is an error.
    source : str or Path, optional
        The map's file, named in errors.

    Returns
    -------
    index : list of int
        Positions in ``labels`` of the markers that have a face point.
    points : list of str
        Their face points, in that order.
    unmapped : list of str
        Markers with no face point (only without ``mapping``; explicit ``-`` are not listed).
    """
    names = set(rig_names)
    index, points, unmapped = [], [], []
    if mapping is not None:
        unknown = sorted(set(mapping) - set(known if known is not None else labels))
        if unknown:
            raise DataError(source, f"the marker map names markers the corpus does not have: "
                                    f"{', '.join(unknown)}")
        bad = sorted({p for p in mapping.values() if p is not None and p not in names})
        if bad:
            raise DataError(source, f"the marker map names face points the rig does not have: "
                                    f"{', '.join(bad)} (known: {' '.join(rig_names)}; place a "
                                    "new one with: talkface face place)")
    for i, lab in enumerate(labels):
        if mapping is not None and lab in mapping:
            point = mapping[lab]
            if point is None:
                continue
        elif lab in names:
            point = lab
        elif mapping is not None:
            raise DataError(source, f"marker {lab!r} has no face point: add a line "
                                    f"'{lab} POINT' (POINT one of {' '.join(rig_names)}, or "
                                    f"'-' if it is not on the face)")
        else:
            unmapped.append(lab)
            continue
        index.append(i)
        points.append(point)
    twice = sorted({p for p in points if points.count(p) > 1})
    if twice:
        who = {p: [labels[i] for i, q in zip(index, points, strict=True) if q == p]
               for p in twice}
        raise DataError(source, "several markers map to one face point: " + "; ".join(
            f"{p} <- {', '.join(w)}" for p, w in who.items()))
    return index, points, unmapped


def _turn_degrees(rotation: np.ndarray) -> float:
    c = (np.trace(rotation) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))


def _fit_rms(src: np.ndarray, dst: np.ndarray, scale: float, rot: np.ndarray,
             trans: np.ndarray) -> float:
    return float(np.sqrt(((scale * src @ rot.T + trans - dst) ** 2).sum(1).mean()))


def _spread_ok(points: np.ndarray) -> bool:
    """At least three points, not (nearly) collinear."""
    if len(points) < 3:
        return False
    sv = np.linalg.svd(points - points.mean(0), compute_uv=False)
    return bool(sv[1] >= 1e-2 * sv[0] > 0)


def register_neutral(
    neutral: np.ndarray,
    points: Sequence[str],
    rig: FaceRig,
    mesh: FaceMesh,
    *,
    axes: Sequence[str] | None = None,
    source: str | Path | None = None,
) -> FaceRig:
    """The rig with its registration fitted from the user's own neutral face.

    Parameters
    ----------
    neutral : ndarray of shape (N, 3)
        Neutral positions of the mapped markers, mm, in the frame of the markers to animate.
    points : sequence of str, length N
        Their face points (rig names).
    rig : FaceRig
    mesh : FaceMesh
    axes : sequence of 3 str, optional
        The lab's axes (:func:`axes_matrix`).

    Returns
    -------
    FaceRig
        ``rig`` with ``scale``, ``rotation`` (= R A; improper for a left-handed lab frame) and
        ``translation`` replaced.

    Raises
    ------
    DataError
        Fewer than three usable points, a fit that disagrees with the axes, or a residual that
        says the map is wrong.
    """
    neutral = np.asarray(neutral, dtype=np.float64)
    if neutral.shape != (len(points), 3):
        raise ParameterError(f"neutral: expected shape ({len(points)}, 3), got {neutral.shape}")
    if not np.isfinite(neutral).all():
        raise DataError(source, "the neutral face has missing marker positions")
    a = np.eye(3) if axes is None else axes_matrix(axes, source)
    src_all = neutral @ a.T
    dst_all = rig.select(list(points)).keypoints(mesh.vertices)
    fit = [i for i, p in enumerate(points) if p in rig.fit]
    if not _spread_ok(src_all[fit]):
        fit = list(range(len(points)))
    if not _spread_ok(src_all[fit]):
        raise DataError(source, f"the registration needs at least 3 mapped markers that are "
                                f"not on one line; mapped: {', '.join(points) or 'none'}")
    scale, rot, trans = fit_similarity(src_all[fit], dst_all[fit])
    rms = _fit_rms(src_all[fit], dst_all[fit], scale, rot, trans)
    # a face is nearly symmetric, so a mirrored one (left and right swapped in the map, or a
    # left-handed lab frame without its axes) still fits a proper rotation fairly well, turned
    # about; the mirror image fitting far better is the tell-tale
    flip = np.diag([-1.0, 1.0, 1.0])
    rms_mirror = _fit_rms(src_all[fit] @ flip, dst_all[fit],
                          *fit_similarity(src_all[fit] @ flip, dst_all[fit]))
    fitted = ", ".join(points[i] for i in fit)
    if rms_mirror < MIRROR_RATIO * rms:
        raise DataError(source, f"the mapped markers fit the face's mirror image ({rms_mirror:.1f}"
                                f" mm RMS against {rms:.1f} mm over {fitted}): left and right "
                                "are swapped in the marker map, or the lab frame is "
                                "left-handed and [markers] axes must say so")
    spread = float(np.sqrt(((dst_all[fit] - dst_all[fit].mean(0)) ** 2).sum(1).mean()))
    if rms > MAX_RELATIVE_RESIDUAL * spread:
        raise DataError(source, f"the mapped markers do not fit the face ({rms:.1f} mm RMS over "
                                f"{fitted}, spread {spread:.1f} mm): check the marker map and "
                                "[markers] axes")
    if axes is not None and _turn_degrees(rot) > MAX_AXES_TURN_DEG:
        raise DataError(source, f"the mapped markers turn the face by {_turn_degrees(rot):.0f} "
                                f"degrees from [markers] axes {list(axes)}: check the axes and "
                                "the marker map")
    return replace(rig, scale=float(scale), rotation=rot @ a, translation=trans)


def closest_surface_point(
    vertices: np.ndarray, faces: np.ndarray, point: np.ndarray
) -> tuple[int, np.ndarray, np.ndarray, float]:
    """The point of a triangle mesh nearest to ``point`` (3,).

    Every triangle's closest point is found by projecting onto its plane and, if that falls
    outside, onto its three edges (clamped segment projections); the nearest of all wins.

    Returns
    -------
    face : int
        The triangle's index in ``faces``.
    weights : ndarray of shape (3,)
        Barycentric weights of the point on that triangle (>= 0, sum 1).
    position : ndarray of shape (3,)
    distance : float
    """
    p = np.asarray(point, dtype=np.float64)
    tri = np.asarray(vertices, dtype=np.float64)[faces]  # (F, 3, 3)
    a, b, c = tri[:, 0], tri[:, 1], tri[:, 2]
    e1, e2 = b - a, c - a
    # barycentric coordinates of the plane projection: solve the 2x2 normal equations
    d00, d01, d11 = (e1 * e1).sum(1), (e1 * e2).sum(1), (e2 * e2).sum(1)
    r = p - a
    d20, d21 = (r * e1).sum(1), (r * e2).sum(1)
    den = d00 * d11 - d01**2
    ok = den > 1e-18
    den = np.where(ok, den, 1.0)
    v = (d11 * d20 - d01 * d21) / den
    w = (d00 * d21 - d01 * d20) / den
    bary = np.stack([1 - v - w, v, w], axis=1)
    inside = ok & (bary >= 0).all(1)
    cand = [(np.where(inside[:, None], bary, np.nan))]
    for i, j in ((0, 1), (1, 2), (2, 0)):  # the edges, for projections outside the triangle
        pi, pj = tri[:, i], tri[:, j]
        e = pj - pi
        ee = np.maximum((e * e).sum(1), 1e-18)
        s = np.clip(((p - pi) * e).sum(1) / ee, 0.0, 1.0)
        bw = np.zeros((len(tri), 3))
        bw[np.arange(len(tri)), i] = 1 - s
        bw[np.arange(len(tri)), j] = s
        cand.append(bw)
    best_d, best = np.inf, (0, np.array([1.0, 0.0, 0.0]))
    for bw in cand:
        pos = np.einsum("fk,fkd->fd", np.nan_to_num(bw, nan=0.0), tri)
        dist = np.where(np.isnan(bw[:, 0]), np.inf, np.linalg.norm(pos - p, axis=1))
        f = int(np.argmin(dist))
        if dist[f] < best_d:
            best_d, best = float(dist[f]), (f, bw[f].copy())
    f, bw = best
    return f, bw, bw @ tri[f], best_d


def place_point(
    rig_doc: dict,
    mesh: FaceMesh,
    name: str,
    position: np.ndarray,
    *,
    parts: Sequence[int] | None = None,
    max_distance: float = MAX_PLACE_DISTANCE_MM,
) -> tuple[dict, dict]:
    """A copy of a rig document (``markers.json``) with one more face point.

    The point is the nearest point of the mesh's surface to ``position`` (mesh mm), restricted
    to triangles whose vertices all belong to ``parts`` (default: the skin, ``mesh.skin``).

    Returns
    -------
    doc : dict
        The new rig document.
    entry : dict
        The new point: ``face`` (triangle index in ``mesh.faces``), ``triangle`` (its vertex
        indices), ``weights`` (barycentric), ``position_mm``, ``distance_mm``.
    """
    if not name or any(ch.isspace() for ch in name) or name == NOT_ON_FACE:
        raise ParameterError(f"name: expected a name without spaces, got {name!r}")
    if name in rig_doc.get("markers", {}):
        raise ParameterError(f"the rig already has a point named {name!r}")
    position = np.asarray(position, dtype=np.float64)
    if position.shape != (3,) or not np.isfinite(position).all():
        raise ParameterError(f"position: expected three finite coordinates, got {position}")
    allowed = mesh.skin if parts is None else np.isin(mesh.part, list(parts))
    keep = np.flatnonzero(allowed[mesh.faces].all(axis=1))
    if keep.size == 0:
        raise ParameterError("no triangle of the mesh belongs to the parts asked for")
    f, bw, pos, dist = closest_surface_point(mesh.vertices, mesh.faces[keep], position)
    if dist > max_distance:
        raise ParameterError(f"the point is {dist:.1f} mm from the face surface (at most "
                             f"{max_distance:g} mm; coordinates are mesh mm: X left, Y up, "
                             "Z anterior)")
    face = int(keep[f])
    entry = {"face": face, "triangle": [int(i) for i in mesh.faces[face]],
             "weights": [float(x) for x in bw], "position_mm": [round(float(x), 4) for x in pos],
             "distance_mm": round(dist, 4)}
    doc = json.loads(json.dumps(rig_doc))  # a deep copy of plain JSON data
    doc["markers"][name] = entry
    return doc, entry
