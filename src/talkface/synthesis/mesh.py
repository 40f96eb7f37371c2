"""The face mesh, its marker correspondences, and the marker -> mesh registration.

The built-in mesh is the face of the MakeHuman base mesh (CC0 1.0; ``data/face/NOTICE``),
extracted by ``tools/face_mesh/extract.py``. Its frame is the talkface head frame: millimetres,
X to the face's left, Y up, Z anterior (the face looks down +Z).

``data/face/markers.json`` places each of the 20 corpus markers on the mesh (a vertex index or
a point on a triangle with barycentric weights) and stores a similarity transform
``x_mesh = scale * R @ x_marker + t`` fitted from the corpus's neutral markers to those points.

Public API
----------
FaceMesh                 vertices (V, 3) mm, faces (F, 3) int32, neutral normals (V, 3)
FaceRig                  marker names, triangles (M, 3), weights (M, 3), the similarity transform
load_face_mesh           read ``face_mesh.npz`` (the built-in one by default)
load_face_rig            read ``markers.json`` (the built-in one by default)
vertex_normals           area-weighted unit normals of one mesh (V, 3) or many (T, V, 3)
markers_to_keypoints     corpus markers (T, M, 3) -> key points v_m(0), v_m(t) in mesh space
rigid_fits               per-frame rotation and translation (talkface.geometry.kabsch), or
                         only the shift where the points are nearly collinear
deform_face              key points -> the whole face (T, V, 3): skin by RBF, jaw parts rigid
skin_distances           surface distances from the skin's vertices to a rig's key points
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.sparse import coo_matrix

from talkface.errors import DataError, ParameterError
from talkface.geometry import kabsch
from talkface.io import load_artifact
from talkface.synthesis.geodesic import SurfaceDistances, surface_distances

FACE_DIR = Path(__file__).resolve().parents[3] / "data" / "face"
MESH_KIND = "face-mesh"
MESH_VERSION = 2
#: versions this talkface reads (1 has the skin only, every vertex part 0)
MESH_VERSIONS = (1, 2)
#: ``FaceMesh.part`` values (``tools/face_mesh/extract.py`` writes them)
SKIN, MOUTH_CAVITY, UPPER_TEETH, LOWER_TEETH, TONGUE, EYES = range(6)
PART_NAMES = ("skin", "mouth-cavity", "upper-teeth", "lower-teeth", "tongue", "eyes")
#: the parts carried by the jaw (rigidly); the other inner parts sit in the skull
JAW_PARTS = (LOWER_TEETH, TONGUE)
#: rigid_fits needs points spread at least this much (relative) off their main line
COLLINEAR_RATIO = 1e-2
#: markers whose motion is the jaw's, if the rig does not name its own ("jaw" in markers.json)
DEFAULT_JAW_MARKERS = ("CH", "JWL", "JWR", "MLS")
RIG_FORMAT = "talkface-face-markers"
RIG_VERSION = 1


@dataclass(frozen=True)
class FaceMesh:
    """A triangle mesh in millimetres.

    Attributes
    ----------
    vertices : ndarray of shape (V, 3), float64
        Neutral vertex positions p_j(0).
    faces : ndarray of shape (F, 3), int32
        Counter-clockwise seen from outside.
    normals : ndarray of shape (V, 3), float64
        Unit vertex normals of the neutral mesh.
    part : ndarray of shape (V,), int8
        What each vertex belongs to: ``SKIN``, ``MOUTH_CAVITY`` (skin inside the mouth),
        ``UPPER_TEETH``, ``LOWER_TEETH``, ``TONGUE`` or ``EYES``. The skin (both skin values)
        is one connected surface that the RBF moves; the other parts share no vertex with it.
    """

    vertices: np.ndarray
    faces: np.ndarray
    normals: np.ndarray
    part: np.ndarray

    @property
    def skin(self) -> np.ndarray:
        """Boolean (V,): the vertices the RBF deformation moves."""
        return self.part <= MOUTH_CAVITY


@dataclass(frozen=True)
class FaceRig:
    """Marker correspondences on a mesh and the marker-frame -> mesh-frame similarity.

    Attributes
    ----------
    names : tuple of str
        Marker labels, length M.
    triangles : ndarray of shape (M, 3), int64
        Vertex indices carrying each key point (a vertex key point repeats its index).
    weights : ndarray of shape (M, 3), float64
        Barycentric weights (rows sum to 1).
    scale : float
    rotation : ndarray of shape (3, 3)
    translation : ndarray of shape (3,)
        ``x_mesh = scale * rotation @ x_marker + translation``.
    jaw : tuple of str
        Points whose motion is the jaw's.
    fit : tuple of str
        Points a registration is fitted on when they are mapped (bony or rigid at rest;
        ``registration.fit_markers`` in markers.json; see
        :func:`talkface.synthesis.registration.register_neutral`).
    """

    names: tuple[str, ...]
    triangles: np.ndarray
    weights: np.ndarray
    scale: float
    rotation: np.ndarray
    translation: np.ndarray
    jaw: tuple[str, ...] = DEFAULT_JAW_MARKERS
    fit: tuple[str, ...] = ()

    def select(self, labels: list[str] | tuple[str, ...]) -> FaceRig:
        """The rig restricted to ``labels`` in that order (any subset of the names)."""
        missing = [lb for lb in labels if lb not in self.names]
        if missing:
            raise ParameterError(
                f"labels: no correspondence on the mesh for {missing}; known: {list(self.names)}"
            )
        idx = [self.names.index(lb) for lb in labels]
        return FaceRig(tuple(labels), self.triangles[idx], self.weights[idx], self.scale,
                       self.rotation, self.translation, self.jaw, self.fit)

    def keypoints(self, vertices: np.ndarray) -> np.ndarray:
        """Key-point positions on a mesh: (..., V, 3) -> (..., M, 3)."""
        return np.einsum("...mkd,mk->...md", vertices[..., self.triangles, :], self.weights)

    def to_mesh_frame(self, points: np.ndarray) -> np.ndarray:
        """Apply the similarity to positions in the marker frame: (..., 3) -> (..., 3)."""
        return self.scale * points @ self.rotation.T + self.translation


def load_face_mesh(path: str | Path | None = None) -> FaceMesh:
    """Read a face mesh written by ``tools/face_mesh/extract.py``.

    Parameters
    ----------
    path : str or Path, optional
        Defaults to the built-in ``data/face/face_mesh.npz``.

    Raises
    ------
    ModelFormatError
        Missing, corrupted, or of another format version.
    """
    path = Path(path) if path is not None else FACE_DIR / "face_mesh.npz"
    arrays, _ = load_artifact(path, kind=MESH_KIND, versions=MESH_VERSIONS)
    vertices = arrays["vertices"].astype(np.float64)
    faces = arrays["faces"].astype(np.int32)
    if faces.min() < 0 or faces.max() >= len(vertices):
        raise DataError(path, "face indices outside the vertex array")
    normals = arrays.get("normals")
    if normals is None:
        normals = vertex_normals(vertices, faces)
    part = arrays.get("part")
    part = np.zeros(len(vertices), np.int8) if part is None else part.astype(np.int8)
    if part.shape != (len(vertices),) or part.min() < 0 or part.max() >= len(PART_NAMES):
        raise DataError(path, f"part: expected one value in 0..{len(PART_NAMES) - 1} per vertex")
    return FaceMesh(vertices, faces, normals.astype(np.float64), part)


def load_face_rig(path: str | Path | None = None, n_vertices: int | None = None) -> FaceRig:
    """Read marker correspondences (``markers.json``).

    Parameters
    ----------
    path : str or Path, optional
        Defaults to the built-in ``data/face/markers.json``.
    n_vertices : int, optional
        If given, vertex indices are checked against it.
    """
    path = Path(path) if path is not None else FACE_DIR / "markers.json"
    try:
        doc = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise DataError(path, f"unreadable marker correspondence file ({exc})") from None
    if doc.get("format") != RIG_FORMAT or doc.get("version") != RIG_VERSION:
        raise DataError(path, f"not a {RIG_FORMAT} file of version {RIG_VERSION}")
    try:
        rig = _rig_from_doc(doc)
    except (KeyError, TypeError, ValueError, AttributeError) as exc:
        raise DataError(path, f"malformed marker correspondences ({type(exc).__name__}: "
                              f"{exc})") from None
    if n_vertices is not None and (rig.triangles.min() < 0
                                   or rig.triangles.max() >= n_vertices):
        raise DataError(path, "a correspondence refers to a vertex outside the mesh")
    if not np.allclose(rig.weights.sum(axis=1), 1.0, atol=1e-9):
        raise DataError(path, "barycentric weights must sum to 1")
    return rig


def _rig_from_doc(doc: dict) -> FaceRig:
    names, tris, wts = [], [], []
    if not doc["markers"]:
        raise ValueError("no markers")
    for name, spec in doc["markers"].items():
        names.append(name)
        if "vertex" in spec:
            tris.append([int(spec["vertex"])] * 3)
            wts.append([1.0, 0.0, 0.0])
        else:
            tris.append(spec["triangle"])
            wts.append(spec["weights"])
    triangles = np.asarray(tris, dtype=np.int64).reshape(len(names), 3)
    weights = np.asarray(wts, dtype=np.float64).reshape(len(names), 3)
    reg = doc["registration"]
    rotation = np.asarray(reg["rotation"], dtype=np.float64).reshape(3, 3)
    translation = np.asarray(reg["translation"], dtype=np.float64).reshape(3)
    jaw = tuple(str(j) for j in doc.get("jaw", DEFAULT_JAW_MARKERS))
    fit = tuple(str(j) for j in reg.get("fit_markers", ()))
    return FaceRig(tuple(names), triangles, weights, float(reg["scale"]), rotation,
                   translation, jaw, fit)


def vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Area-weighted unit vertex normals.

    (V, 3) -> (V, 3) or (T, V, 3) -> (T, V, 3); the cross product of two edges is twice the
    triangle's area times its normal, so summing it weights faces by area.
    """
    v = np.asarray(vertices, dtype=np.float64)
    tri = v[..., faces, :]  # (..., F, 3, 3)
    fn = np.cross(tri[..., 1, :] - tri[..., 0, :], tri[..., 2, :] - tri[..., 0, :])
    # scatter-add of face normals to their corners as one sparse (V, F) product
    n_f = len(faces)
    inc = coo_matrix((np.ones(3 * n_f), (faces.T.ravel(), np.tile(np.arange(n_f), 3))),
                     shape=(v.shape[-2], n_f)).tocsr()
    fn_cols = np.moveaxis(fn, -2, 0).reshape(n_f, -1)  # (F, ...*3)
    out = np.moveaxis((inc @ fn_cols).reshape((v.shape[-2],) + fn.shape[:-2] + (3,)), 0, -2)
    norm = np.linalg.norm(out, axis=-1, keepdims=True)
    return out / np.where(norm > 0, norm, 1.0)


def markers_to_keypoints(
    markers: np.ndarray,
    labels: list[str] | tuple[str, ...],
    neutral: np.ndarray,
    rig: FaceRig,
    mesh: FaceMesh,
) -> tuple[np.ndarray, np.ndarray]:
    """Map marker trajectories to key points on the mesh.

    ``v_m(0)`` is the correspondence point on the neutral mesh; ``v_m(t) = v_m(0) + s R
    (x_m(t) - x_m(neutral))``: only the talker's displacement is carried over (scaled and
    rotated into the mesh frame), so the talker's face shape never distorts the mesh.

    Parameters
    ----------
    markers : ndarray of shape (T, M, 3)
        Marker positions in mm, head frame.
    labels : sequence of str, length M
        Any subset of the rig's names, in the order of ``markers``.
    neutral : ndarray of shape (M, 3)
        The same markers on the neutral face.
    rig : FaceRig
    mesh : FaceMesh

    Returns
    -------
    keys_neutral : ndarray of shape (M, 3)
        v_m(0) in mesh mm.
    keys : ndarray of shape (T, M, 3)
        v_m(t) in mesh mm.
    """
    markers = np.asarray(markers, dtype=np.float64)
    neutral = np.asarray(neutral, dtype=np.float64)
    m = len(labels)
    if markers.ndim != 3 or markers.shape[1:] != (m, 3):
        raise ParameterError(f"markers: expected shape (T, {m}, 3), got {markers.shape}")
    if neutral.shape != (m, 3):
        raise ParameterError(f"neutral: expected shape ({m}, 3), got {neutral.shape}")
    sub = rig.select(list(labels))
    keys0 = sub.keypoints(mesh.vertices)
    disp = (markers - neutral) @ (sub.scale * sub.rotation).T
    return keys0, keys0 + disp


def rigid_fits(src: np.ndarray, dst: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Least-squares proper rotations and translations ``dst[t] ~ R[t] src + c[t]``.

    (J, 3), (T, J, 3) -> R (T, 3, 3), c (T, 3). With fewer than three points (or nearly
    collinear ones: the second singular value of the centred points below
    ``COLLINEAR_RATIO`` of the first) the rotation is the identity and only the mean
    displacement is kept.
    """
    src = np.asarray(src, dtype=np.float64)
    dst = np.asarray(dst, dtype=np.float64)
    if src.ndim != 2 or src.shape[1] != 3 or len(src) == 0 or dst.shape[1:] != src.shape:
        raise ParameterError(f"src, dst: expected (J>=1, 3) and (T, J, 3), got {src.shape}, "
                             f"{dst.shape}")
    if not (np.isfinite(src).all() and np.isfinite(dst).all()):
        raise ParameterError("src, dst: points must be finite")
    sv = np.linalg.svd(src - src.mean(0), compute_uv=False) if len(src) >= 3 else np.zeros(1)
    # nearly collinear points pin no rotation about their line: a 1 um bend of a 60 mm line
    # gave rotations of 70-157 degrees from 0.05 mm of noise; 1 % of the spread is required
    if len(src) >= 3 and sv[1] >= COLLINEAR_RATIO * sv[0]:
        return kabsch(src, dst)
    rot = np.broadcast_to(np.eye(3), (len(dst), 3, 3)).copy()
    return rot, dst.mean(1) - src.mean(0)


def deform_face(
    mesh: FaceMesh,
    rig: FaceRig,
    keys_neutral: np.ndarray,
    keys: np.ndarray,
    *,
    kernel: str = "geodesic",
    tau: float | None = None,
    distances=None,
) -> np.ndarray:
    """Move the whole face model with the key points: (T, M, 3) -> (T, V, 3) mm.

    The skin (``mesh.skin``) follows the RBF deformation of Sec. 2.4
    (:func:`talkface.synthesis.deform.deform`; the geodesic kernel by default, so that the
    lips part). The lower teeth and the tongue follow the jaw rigidly: the per-frame rigid fit
    of the key points named in ``rig.jaw`` (the mean displacement if fewer than three are
    present, nothing if none). The upper teeth and the eyes stay where they are: they sit in
    the skull, which is the head frame.

    Parameters
    ----------
    mesh : FaceMesh
    rig : FaceRig
        Restricted to the key points, in their order (``rig.select(labels)``).
    keys_neutral : ndarray of shape (M, 3)
    keys : ndarray of shape (T, M, 3)
        From :func:`markers_to_keypoints`.
    kernel : {"geodesic", "euclidean", "paper"}
    tau : float, optional
        Eq. 5's threshold (default ``talkface.synthesis.deform.DEFAULT_TAU``).
    distances : SurfaceDistances, optional
        Surface distances of the skin vertices to these key points, if already computed.
    """
    from talkface.synthesis.deform import DEFAULT_TAU, deform

    keys = np.asarray(keys, dtype=np.float64)
    if len(rig.names) != len(keys_neutral):
        raise ParameterError(f"rig: {len(rig.names)} key points, keys_neutral has "
                             f"{len(keys_neutral)}")
    skin = np.flatnonzero(mesh.skin)
    if kernel == "geodesic" and distances is None:
        distances = skin_distances(mesh, rig)
    out = np.empty((len(keys),) + mesh.vertices.shape)
    tau = DEFAULT_TAU if tau is None else tau
    if skin.size and skin[-1] - skin[0] + 1 == skin.size:
        # the skin is a range of vertices (the built-in face): deform writes into it in place
        # and the rest is copied by slices
        lo, hi = int(skin[0]), int(skin[-1]) + 1
        out[:, :lo] = mesh.vertices[:lo]
        out[:, hi:] = mesh.vertices[hi:]
        deform(mesh.vertices[lo:hi], keys_neutral, keys, tau=tau, kernel=kernel,
               distances=distances, out=out[:, lo:hi])
    else:
        still = ~np.asarray(mesh.skin, dtype=bool)
        out[:, still] = mesh.vertices[still]
        out[:, skin] = deform(mesh.vertices[skin], keys_neutral, keys, tau=tau, kernel=kernel,
                              distances=distances)
    jaw_parts = np.flatnonzero(np.isin(mesh.part, JAW_PARTS))
    jaw = [i for i, n in enumerate(rig.names) if n in rig.jaw]
    if jaw_parts.size and jaw:
        rot, shift = rigid_fits(np.asarray(keys_neutral)[jaw], keys[:, jaw])
        # p' = R p + t for every jaw vertex: one (V_jaw, 3) x (3, 3) product per frame
        moved = np.matmul(mesh.vertices[jaw_parts][None], np.swapaxes(rot, 1, 2))
        moved += shift[:, None, :]
        out[:, jaw_parts] = moved
    return out


def skin_distances(mesh: FaceMesh, rig: FaceRig) -> SurfaceDistances:
    """Surface distances from the skin's vertices (in order) to the rig's key points."""
    d = surface_distances(mesh.vertices, mesh.faces, rig.triangles, rig.weights)
    return SurfaceDistances(d.vertex_key[mesh.skin], d.key_key)
