"""Does a deformed face break? Five per-frame checks on posed meshes (T, V, 3).

A frame of the face model *breaks* when any of these holds (the limits are module constants):

flipped     a triangle whose normal turns by more than 90 degrees against the rest pose
            (``n_t . n_0 < 0``): the surface folded over;
stretched   an edge longer than ``MAX_STRETCH`` (2.5) times its rest length: skin does not
            stretch to two and a half times its length in speech (the blendshape face driven
            by the 320 truth utterances stays near 2.1, at the mouth corners; only extreme
            poses of the rig such as jawOpen = 1, or eyeBlink, exceed it);
lips_cross  at the midline, the lower lip's highest vertex above the upper lip's lowest by
            more than ``CONTACT_MM`` (1 mm; the lips touch at rest with the lower one 0.2 mm
            below): the lower lip went through the upper one;
tooth_out   a tooth vertex in front of the skin of the lips and chin: inside the (x, y)
            outline of a front-facing skin triangle of the mouth region (``mouth_triangles``)
            and more than ``TOOTH_MARGIN_MM`` (0) anterior to it, i.e. a tooth poking through
            the lip as seen from the front;
nose_moved  a skin vertex of the nose above the nostrils (``nose``: the region from 3 mm under
            the nose tip up to the nose-ridge marker, |x| <= 15 mm, at most 25 mm behind the
            tip) displaced more than ``NOSE_MM`` (3 mm) from rest. The built-in corpus's nose
            marker is part of the head frame, so motion there comes from the lip and jaw
            markers. A real nose moves a little with the lips (the levator of the lip and the
            ala is one muscle), and the rig's artist-made targets do so too: no single one of
            the 52 at full weight moves this region by more than 2.8 mm (jawOpen); more than
            3 mm is the nose being dragged by the lips (the RBF drags it by up to 31 mm).

The regions are found on the neutral mesh from the marker correspondences by the rules in
:func:`face_regions`.

Public API
----------
FaceRegions      vertex / triangle index sets the checks use
face_regions     find them on a mesh from its rig (UL, LL, MLS, LCL, NR placed)
FaceViolations   per-frame counts of each kind and the worst values
check_frames     run the five checks on posed meshes
hold_unbroken    scale the blendshape weights of breaking frames until the face is whole
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numba import njit
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from talkface.errors import ParameterError

MAX_STRETCH = 2.5
CONTACT_MM = 1.0
TOOTH_MARGIN_MM = 0.0
NOSE_MM = 3.0
#: |x| below this is the midline (the mesh is symmetric; midline vertices have x = 0)
MIDLINE_MM = 0.5
#: bisection steps of :func:`hold_unbroken` (alpha to 1/64)
HOLD_STEPS = 6
KINDS = ("flipped", "stretched", "lips_cross", "tooth_out", "nose_moved")


@dataclass(frozen=True)
class FaceRegions:
    """Index sets on one face mesh (vertex indices unless said otherwise).

    lower_lip, upper_lip : the skin's midline vertices of each lip (from the lip markers to
        where the lip turns into the mouth)
    teeth : every tooth vertex
    mouth_triangles : triangles (rows of ``mesh.faces``) of the outer skin around the mouth
    nose : skin vertices of the nose above the nostrils
    """

    lower_lip: np.ndarray
    upper_lip: np.ndarray
    teeth: np.ndarray
    mouth_triangles: np.ndarray
    nose: np.ndarray


def _component_with(faces: np.ndarray, keep: np.ndarray, seed: int) -> np.ndarray:
    """Vertices of ``keep`` joined to ``seed`` by mesh edges between kept vertices."""
    e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    e = e[keep[e].all(1)]
    n = len(keep)
    graph = coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(n, n))
    _, label = connected_components(graph, directed=False)
    return np.flatnonzero(keep & (label == label[seed]))


def face_regions(mesh, rig) -> FaceRegions:
    """The regions of the checks on ``mesh`` (rest pose), from the rig's UL, LL, MLS, LCL, NR.

    Rules (mm, mesh frame): the midline skin is ``|x| < MIDLINE_MM`` of part SKIN (not the
    mouth cavity). The lower lip is the midline chain through LL's vertex above MLS; the
    upper lip the midline chain through UL's vertex below the nose tip (the lips meet only
    through the mouth cavity, so the two chains are separate). The nose tip is the most
    anterior midline vertex between UL and NR. The mouth region's triangles are the skin's
    (all three corners SKIN) with every corner inside |x| <= |LCL.x| + 10, MLS.y - 5 <= y <=
    UL.y + 8. The nose: SKIN vertices with |x| <= 15, tip.y - 3 <= y <= NR.y and z >= tip.z - 25.
    """
    from talkface.synthesis.mesh import LOWER_TEETH, SKIN, UPPER_TEETH

    need = ("UL", "LL", "MLS", "LCL", "NR")
    missing = [n for n in need if n not in rig.names]
    if missing:
        raise ParameterError(f"face_regions: the rig places no {', '.join(missing)}")
    v, faces, part = mesh.vertices, mesh.faces, mesh.part
    kp = dict(zip(rig.names, rig.keypoints(v), strict=True))
    nearest = {n: int(rig.triangles[rig.names.index(n)][np.argmax(
        rig.weights[rig.names.index(n)])]) for n in need}
    x, y, z = v[:, 0], v[:, 1], v[:, 2]
    skin = part == SKIN
    mid = skin & (np.abs(x) < MIDLINE_MM)
    above = mid & (y > kp["UL"][1]) & (y < kp["NR"][1])
    tip = int(np.flatnonzero(above)[np.argmax(z[above])])
    lower = _component_with(faces, mid & (y > kp["MLS"][1]) & (y < kp["UL"][1]), nearest["LL"])
    upper = _component_with(faces, mid & (y > kp["LL"][1]) & (y < y[tip]), nearest["UL"])
    if np.intersect1d(lower, upper).size:
        raise ParameterError("face_regions: the lips are joined at the midline on this mesh")
    box = (skin & (np.abs(x) <= abs(kp["LCL"][0]) + 10) & (y >= kp["MLS"][1] - 5)
           & (y <= kp["UL"][1] + 8))
    tris = np.flatnonzero(box[faces].all(1))
    nose = np.flatnonzero(skin & (np.abs(x) <= 15) & (y >= y[tip] - 3) & (y <= kp["NR"][1])
                          & (z >= z[tip] - 25))
    teeth = np.flatnonzero(np.isin(part, (UPPER_TEETH, LOWER_TEETH)))
    return FaceRegions(lower, upper, teeth, tris, nose)


@dataclass
class FaceViolations:
    """Per-frame results of :func:`check_frames`.

    counts : dict kind -> (T,) int, how many triangles / edges / vertices broke that rule
        (``lips_cross`` is 0 or 1 per frame)
    worst : dict of the worst values over all frames: ``stretch`` (ratio), ``lip_overlap_mm``
        (lower above upper), ``tooth_depth_mm`` (in front of the skin), ``nose_mm``,
        ``min_cos`` (smallest cosine between a triangle's normal and its rest normal)
    """

    counts: dict[str, np.ndarray]
    worst: dict[str, float] = field(default_factory=dict)

    @property
    def n_frames(self) -> int:
        return len(next(iter(self.counts.values())))

    def broken_frames(self) -> np.ndarray:
        """(T,) bool: frames with at least one violation of any kind."""
        return np.any([c > 0 for c in self.counts.values()], axis=0)

    def frames_per_kind(self) -> dict[str, int]:
        return {k: int((c > 0).sum()) for k, c in self.counts.items()}


def _face_normals(v: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Unnormalised triangle normals: (..., V, 3) -> (..., F, 3)."""
    tri = v[..., faces, :]
    return np.cross(tri[..., 1, :] - tri[..., 0, :], tri[..., 2, :] - tri[..., 0, :])


@njit(cache=True, nogil=True)
def _flips_and_stretch(verts, faces, rest_normals, edges, rest_lengths, max_ratio):
    """Per frame: triangles with n_t . n_0 < 0, edges longer than max_ratio x rest; the smallest
    cosine and the largest ratio over all frames."""
    n_t = verts.shape[0]
    flipped = np.zeros(n_t, np.int64)
    stretched = np.zeros(n_t, np.int64)
    min_cos, max_r = np.inf, 0.0
    for t in range(n_t):
        for f in range(faces.shape[0]):
            a, b, c = faces[f, 0], faces[f, 1], faces[f, 2]
            ux = verts[t, b, 0] - verts[t, a, 0]
            uy = verts[t, b, 1] - verts[t, a, 1]
            uz = verts[t, b, 2] - verts[t, a, 2]
            vx = verts[t, c, 0] - verts[t, a, 0]
            vy = verts[t, c, 1] - verts[t, a, 1]
            vz = verts[t, c, 2] - verts[t, a, 2]
            nx, ny, nz = uy * vz - uz * vy, uz * vx - ux * vz, ux * vy - uy * vx
            norm = np.sqrt(nx * nx + ny * ny + nz * nz)
            cos = (nx * rest_normals[f, 0] + ny * rest_normals[f, 1] + nz * rest_normals[f, 2])
            cos = cos / norm if norm > 0 else -1.0  # a collapsed triangle counts as turned
            min_cos = min(min_cos, cos)
            if cos < 0.0:
                flipped[t] += 1
        for e in range(edges.shape[0]):
            i, j = edges[e, 0], edges[e, 1]
            dx = verts[t, i, 0] - verts[t, j, 0]
            dy = verts[t, i, 1] - verts[t, j, 1]
            dz = verts[t, i, 2] - verts[t, j, 2]
            r = np.sqrt(dx * dx + dy * dy + dz * dz) / rest_lengths[e]
            max_r = max(max_r, r)
            if r > max_ratio:
                stretched[t] += 1
    return flipped, stretched, min_cos, max_r


@njit(cache=True, nogil=True)
def _teeth_in_front(verts, teeth, tris, margin):
    """Per frame: tooth vertices inside a front-facing triangle's (x, y) outline and more than
    ``margin`` in front of it (counts (T,), the largest depth)."""
    n_t, n_f = verts.shape[0], tris.shape[0]
    counts = np.zeros(n_t, np.int64)
    deepest = -np.inf
    box = np.empty((n_f, 4))
    for t in range(n_t):
        for b in range(n_f):  # the triangles' (x, y) boxes, once per frame
            i, j, k = tris[b, 0], tris[b, 1], tris[b, 2]
            box[b, 0] = min(verts[t, i, 0], verts[t, j, 0], verts[t, k, 0])
            box[b, 1] = max(verts[t, i, 0], verts[t, j, 0], verts[t, k, 0])
            box[b, 2] = min(verts[t, i, 1], verts[t, j, 1], verts[t, k, 1])
            box[b, 3] = max(verts[t, i, 1], verts[t, j, 1], verts[t, k, 1])
        for a in range(teeth.size):
            px, py, pz = verts[t, teeth[a], 0], verts[t, teeth[a], 1], verts[t, teeth[a], 2]
            out = False
            for b in range(n_f):
                if px < box[b, 0] or px > box[b, 1] or py < box[b, 2] or py > box[b, 3]:
                    continue
                i, j, k = tris[b, 0], tris[b, 1], tris[b, 2]
                ax, ay, az = verts[t, i, 0], verts[t, i, 1], verts[t, i, 2]
                bx, by, bz = verts[t, j, 0], verts[t, j, 1], verts[t, j, 2]
                cx, cy, cz = verts[t, k, 0], verts[t, k, 1], verts[t, k, 2]
                den = (bx - ax) * (cy - ay) - (cx - ax) * (by - ay)
                if den <= 1e-12:  # back-facing seen from +Z, or degenerate
                    continue
                wb = ((px - ax) * (cy - ay) - (cx - ax) * (py - ay)) / den
                wc = ((bx - ax) * (py - ay) - (px - ax) * (by - ay)) / den
                wa = 1.0 - wb - wc
                if wa < 0.0 or wb < 0.0 or wc < 0.0:
                    continue
                depth = pz - (wa * az + wb * bz + wc * cz)
                deepest = max(deepest, depth)
                if depth > margin:
                    out = True
            if out:
                counts[t] += 1
    return counts, deepest


def check_frames(vertices: np.ndarray, mesh, regions: FaceRegions) -> FaceViolations:
    """Run the five checks (module docstring) on posed meshes.

    Parameters
    ----------
    vertices : ndarray of shape (T, V, 3)
        Posed vertex positions in the mesh's frame, mm.
    mesh : talkface.synthesis.mesh.FaceMesh
        Its rest pose and triangles.
    regions : FaceRegions
        From :func:`face_regions` on the same mesh.
    """
    v = np.asarray(vertices, dtype=np.float64)
    if v.ndim != 3 or v.shape[1:] != mesh.vertices.shape:
        raise ParameterError(f"vertices: expected shape (T, {len(mesh.vertices)}, 3), got "
                             f"{v.shape}")
    faces = mesh.faces.astype(np.int64)
    n0 = _face_normals(mesh.vertices, faces)
    n0 /= np.linalg.norm(n0, axis=1, keepdims=True)
    edges = np.unique(np.sort(np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]],
                                              faces[:, [2, 0]]]), axis=1), axis=0)
    rest = np.linalg.norm(mesh.vertices[edges[:, 0]] - mesh.vertices[edges[:, 1]], axis=1)
    v = np.ascontiguousarray(v)
    flipped, stretched, min_cos, max_ratio = _flips_and_stretch(v, faces, n0, edges, rest,
                                                                MAX_STRETCH)
    overlap = v[:, regions.lower_lip, 1].max(1) - v[:, regions.upper_lip, 1].min(1)
    tooth_counts, deepest = _teeth_in_front(v, regions.teeth.astype(np.int64),
                                            faces[regions.mouth_triangles], TOOTH_MARGIN_MM)
    nose = np.linalg.norm(v[:, regions.nose] - mesh.vertices[regions.nose], axis=-1)
    counts = {
        "flipped": flipped,
        "stretched": stretched,
        "lips_cross": (overlap > CONTACT_MM).astype(np.int64),
        "tooth_out": tooth_counts,
        "nose_moved": (nose > NOSE_MM).sum(1),
    }
    worst = {"stretch": float(max_ratio), "lip_overlap_mm": float(overlap.max()),
             "tooth_depth_mm": float(deepest), "nose_mm": float(nose.max(initial=0)),
             "min_cos": float(min_cos)}
    return FaceViolations(counts, worst)


def hold_unbroken(face, weights: np.ndarray, regions: FaceRegions,
                  steps: int = HOLD_STEPS) -> tuple[np.ndarray, np.ndarray]:
    """Blendshape weights with every breaking frame scaled towards the neutral face until whole.

    A frame whose pose ``face.vertices(w_t)`` breaks any check gets ``alpha_t * w_t`` with the
    largest ``alpha_t`` in [0, 1] found by ``steps`` bisections for which the frame passes (the
    neutral face, alpha = 0, passes all checks, so some alpha always does). Frames that pass
    are untouched. The rig's weights stay in [0, 1] and ``mouthClose <= jawOpen`` still holds.

    Parameters
    ----------
    face : talkface.synthesis.blendshapes.BlendshapeFace
    weights : ndarray of shape (T, 52)
    regions : FaceRegions
        Of ``face.mesh``.

    Returns
    -------
    weights : ndarray of shape (T, 52)
    alpha : ndarray of shape (T,)
        1 where the frame was whole.
    """
    w = np.array(weights, dtype=np.float64)
    alpha = np.ones(len(w))
    if not len(w):
        return w, alpha
    broken = np.flatnonzero(check_frames(face.vertices(w), face.mesh, regions).broken_frames())
    for t in broken:
        lo, hi = 0.0, 1.0  # lo passes, hi breaks
        for _ in range(steps):
            mid = 0.5 * (lo + hi)
            ok = not check_frames(face.vertices(mid * w[t])[None], face.mesh,
                                  regions).broken_frames()[0]
            lo, hi = (mid, hi) if ok else (lo, mid)
        alpha[t] = lo
        w[t] *= lo
    return w, alpha
