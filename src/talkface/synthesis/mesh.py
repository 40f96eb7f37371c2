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
fit_similarity           least-squares scale, rotation and translation (Umeyama)
markers_to_keypoints     corpus markers (T, M, 3) -> key points v_m(0), v_m(t) in mesh space
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.sparse import coo_matrix

from talkface.errors import DataError, ParameterError
from talkface.io import load_artifact

FACE_DIR = Path(__file__).resolve().parents[3] / "data" / "face"
MESH_KIND = "face-mesh"
MESH_VERSION = 1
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
    """

    vertices: np.ndarray
    faces: np.ndarray
    normals: np.ndarray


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
    """

    names: tuple[str, ...]
    triangles: np.ndarray
    weights: np.ndarray
    scale: float
    rotation: np.ndarray
    translation: np.ndarray

    def select(self, labels: list[str] | tuple[str, ...]) -> FaceRig:
        """The rig restricted to ``labels`` in that order (any subset of the names)."""
        missing = [lb for lb in labels if lb not in self.names]
        if missing:
            raise ParameterError(
                f"labels: no correspondence on the mesh for {missing}; known: {list(self.names)}"
            )
        idx = [self.names.index(lb) for lb in labels]
        return FaceRig(tuple(labels), self.triangles[idx], self.weights[idx], self.scale,
                       self.rotation, self.translation)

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
    arrays, _ = load_artifact(path, kind=MESH_KIND, versions=MESH_VERSION)
    vertices = arrays["vertices"].astype(np.float64)
    faces = arrays["faces"].astype(np.int32)
    if faces.min() < 0 or faces.max() >= len(vertices):
        raise DataError(path, "face indices outside the vertex array")
    normals = arrays.get("normals")
    if normals is None:
        normals = vertex_normals(vertices, faces)
    return FaceMesh(vertices, faces, normals.astype(np.float64))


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
    names, tris, wts = [], [], []
    for name, spec in doc["markers"].items():
        names.append(name)
        if "vertex" in spec:
            tris.append([spec["vertex"]] * 3)
            wts.append([1.0, 0.0, 0.0])
        else:
            tris.append(spec["triangle"])
            wts.append(spec["weights"])
    triangles = np.asarray(tris, dtype=np.int64)
    weights = np.asarray(wts, dtype=np.float64)
    if n_vertices is not None and (triangles.min() < 0 or triangles.max() >= n_vertices):
        raise DataError(path, "a correspondence refers to a vertex outside the mesh")
    if not np.allclose(weights.sum(axis=1), 1.0, atol=1e-9):
        raise DataError(path, "barycentric weights must sum to 1")
    reg = doc["registration"]
    return FaceRig(tuple(names), triangles, weights, float(reg["scale"]),
                   np.asarray(reg["rotation"], dtype=np.float64),
                   np.asarray(reg["translation"], dtype=np.float64))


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


def fit_similarity(
    src: np.ndarray, dst: np.ndarray
) -> tuple[float, np.ndarray, np.ndarray]:
    """Least-squares similarity ``dst ~ s R src + t`` (Umeyama 1991), a proper rotation.

    Parameters
    ----------
    src, dst : ndarray of shape (N, 3)
        Corresponding points, N >= 3 and not collinear.

    Returns
    -------
    scale : float
    rotation : ndarray of shape (3, 3)
    translation : ndarray of shape (3,)
    """
    src = np.asarray(src, dtype=np.float64)
    dst = np.asarray(dst, dtype=np.float64)
    if src.shape != dst.shape or src.ndim != 2 or src.shape[1] != 3 or len(src) < 3:
        raise ParameterError(f"src, dst: expected two (N>=3, 3) arrays, got {src.shape}, "
                             f"{dst.shape}")
    mu_s, mu_d = src.mean(0), dst.mean(0)
    a, b = src - mu_s, dst - mu_d
    u, sv, vt = np.linalg.svd(b.T @ a / len(src))
    d = np.ones(3)
    if np.linalg.det(u) * np.linalg.det(vt) < 0:
        d[2] = -1.0  # a reflection would fit better; force a proper rotation
    rotation = u @ np.diag(d) @ vt
    scale = float((sv * d).sum() / (a**2).sum(axis=1).mean())
    return scale, rotation, mu_d - scale * rotation @ mu_s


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
