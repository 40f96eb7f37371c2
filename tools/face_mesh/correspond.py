"""Place the 20 corpus markers on the built-in face mesh and register the marker frame to it.

Reproduce ``data/face/markers.json`` with::

    .venv/bin/python tools/face_mesh/correspond.py data/vtl-de/neutral.c3d

(any neutral C3D of the corpus layout works, e.g. ``/tmp/c8/truth/neutral.c3d``; only its mean
frame is used). How each marker is chosen is documented in ``docs/face.md``:

1. Anatomical landmarks found by rules on the mesh (all in mesh mm):
   UL / LL   the most anterior midline vertex of the upper / lower lip vermilion;
   LCL / LCR the most lateral vertex of the lip seam (the lips' inner faces, normals pointing
             up or down at each other) in front of the mouth cavity;
   MLS       the deepest (least anterior) midline vertex between the lower lip and the chin;
   CH        the most anterior midline vertex below the sulcus (pogonion);
   EBL / EBR the front surface above the eye centre, 5 mm above the eye socket's top;
   NR / FH   the midline front surface at the corpus's height ratios between lips and brows
             (NR on the upper nasal dorsum, FH on the forehead, at most 8 mm below the
             mesh's top edge).
2. A similarity transform from the corpus's neutral markers to these landmarks, fitted by least
   squares on the bony, rigid-ish markers NR FH EBL EBR plus UL LCL LCR (attached to the maxilla
   at rest; without them the scale of the lower face is unconstrained).
3. The remaining markers (ULL ULR LLL LLR CKL CKR ZYL ZYR) are the corpus positions mapped by that
   transform and projected along -Z onto the front surface (a barycentric point), the lateral
   lip markers onto their own lip (the side nearer along the surface to UL or LL) at the
   corpus's height ratio between the mouth line and UL or LL; JWL / JWR
   (under the mandible, where a Z ray misses) snap to the nearest mesh vertex.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import sys
from pathlib import Path

import numpy as np

from talkface.corpus.formats import read_c3d
from talkface.geometry import fit_similarity
from talkface.synthesis.geodesic import surface_distances
from talkface.synthesis.mesh import (
    DEFAULT_JAW_MARKERS,
    FACE_DIR,
    RIG_FORMAT,
    RIG_VERSION,
    load_face_mesh,
)

FIT_MARKERS = ("NR", "FH", "EBL", "EBR", "UL", "LCL", "LCR")
PROJECTED = ("ULL", "ULR", "LLL", "LLR", "CKL", "CKR", "ZYL", "ZYR")
NEAREST_VERTEX = ("JWL", "JWR")
ORDER = ("UL", "LL", "ULL", "ULR", "LLL", "LLR", "LCL", "LCR", "CH", "MLS", "JWL", "JWR",
         "CKL", "CKR", "EBL", "EBR", "NR", "FH", "ZYL", "ZYR")


def project_z(vertices: np.ndarray, faces: np.ndarray, x: float, y: float,
              allowed: np.ndarray | None = None):
    """The frontmost front-facing triangle under (x, y): (triangle (3,), weights (3,), point).

    ``allowed`` (F,) bool restricts the triangles; if none of them lies under (x, y), the
    point goes to the nearest in (x, y) of their front-facing corners (a lateral lip marker
    whose registered height falls on the other lip).
    """
    if allowed is not None:
        try:
            return project_z(vertices, faces[allowed], x, y)
        except SystemExit:
            n = vertices_normals_front(vertices, faces[allowed])
            cand = np.unique(faces[allowed][n])
            j = int(cand[np.argmin(np.hypot(vertices[cand, 0] - x, vertices[cand, 1] - y))])
            return np.array([j, j, j]), np.array([1.0, 0.0, 0.0]), vertices[j]
    tri = vertices[faces]
    a, b, c = tri[:, 0, :2], tri[:, 1, :2], tri[:, 2, :2]
    p = np.array([x, y])
    v0, v1, v2 = b - a, c - a, p - a
    den = v0[:, 0] * v1[:, 1] - v1[:, 0] * v0[:, 1]
    ok = np.abs(den) > 1e-12
    den = np.where(ok, den, 1.0)
    wb = (v2[:, 0] * v1[:, 1] - v1[:, 0] * v2[:, 1]) / den
    wc = (v0[:, 0] * v2[:, 1] - v2[:, 0] * v0[:, 1]) / den
    wa = 1 - wb - wc
    inside = ok & (wa >= 0) & (wb >= 0) & (wc >= 0) & (den > 0)  # den > 0: faces +Z
    if not inside.any():
        raise SystemExit(f"no front-facing triangle under ({x:.1f}, {y:.1f})")
    w = np.stack([wa, wb, wc], 1)
    z = (w * tri[:, :, 2]).sum(1)
    k = np.flatnonzero(inside)[np.argmax(z[inside])]
    return faces[k], w[k], w[k] @ tri[k]


def vertices_normals_front(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Which triangles (F,) face +Z."""
    n = np.cross(vertices[faces[:, 1]] - vertices[faces[:, 0]],
                 vertices[faces[:, 2]] - vertices[faces[:, 0]])
    return n[:, 2] > 0


def lip_sides(vertices: np.ndarray, faces: np.ndarray, ul: int, ll: int) -> np.ndarray:
    """Per triangle (F,): +1 on the upper-lip side, -1 on the lower (closer along the surface
    to UL or to LL; the two lips touch in space but not on the mesh)."""
    d = surface_distances(vertices, faces, np.array([[ul] * 3, [ll] * 3]),
                          np.array([[1.0, 0.0, 0.0]] * 2)).vertex_key  # (V, 2)
    side = np.where(d[:, 0] < d[:, 1], 1, -1)
    return side[faces].sum(1) // 3  # 0 where the corners disagree (along the corners' line)


def midline(vertices: np.ndarray, normals: np.ndarray) -> np.ndarray:
    """Indices of front-facing vertices on the midline (x == 0, the mesh is symmetric)."""
    return np.flatnonzero((np.abs(vertices[:, 0]) < 1e-6) & (normals[:, 2] > 0.3))


def anatomical_landmarks(vertices: np.ndarray, faces: np.ndarray, normals: np.ndarray) -> dict:
    """The rule-based landmarks of step 1: name -> {"vertex": i} or a projected point."""
    x, y, z = vertices.T
    mid = midline(vertices, normals)

    def argmax_in(idx, score):
        return int(idx[np.argmax(score[idx])])

    # the lip seam: the red lips' inner faces, whose normals point up or down at each other
    # across the closed mouth; z > 135 keeps out the mouth cavity, which reaches further out
    seam = np.flatnonzero((np.abs(normals[:, 1]) > 0.5) & (y > 650) & (y < 672)
                          & (np.abs(x) < 35) & (z > 135))
    out: dict[str, dict] = {}
    lcl = argmax_in(seam, x)
    lcr = argmax_in(seam, -x)
    out["LCL"], out["LCR"] = {"vertex": lcl}, {"vertex": lcr}
    mouth_y = 0.5 * (y[lcl] + y[lcr])
    upper = mid[(y[mid] > mouth_y) & (y[mid] < mouth_y + 12)]
    lower = mid[(y[mid] < mouth_y) & (y[mid] > mouth_y - 12)]
    ul, ll = argmax_in(upper, z), argmax_in(lower, z)
    out["UL"], out["LL"] = {"vertex": ul}, {"vertex": ll}
    below = mid[(y[mid] < y[ll] - 4) & (y[mid] > y[ll] - 18)]
    mls = argmax_in(below, -z)
    out["MLS"] = {"vertex": mls}
    chin = mid[(y[mid] < y[mls] - 4) & (y[mid] > y[mls] - 25)]
    out["CH"] = {"vertex": argmax_in(chin, z)}
    # eye sockets: the back-facing vertices of the eye region, per side
    for name, sign in (("EBL", 1.0), ("EBR", -1.0)):
        eye = np.flatnonzero((sign * x > 15) & (sign * x < 45) & (y > 705) & (y < 750)
                             & (normals[:, 2] < 0))
        cx, top = x[eye].mean(), y[eye].max()
        out[name] = _point(*project_z(vertices, faces, cx, top + 5.0))
    return out


def _point(tri, w, p) -> dict:
    return {"triangle": [int(i) for i in tri], "weights": [float(v) for v in w],
            "_pos": p.tolist()}


def place_proportional(vertices, faces, neutral: dict, land: dict, pos) -> None:
    """NR and FH on the midline at the corpus's height ratios between lips and brows."""
    ul_y = pos(land["UL"])[1]
    eb_y = 0.5 * (pos(land["EBL"])[1] + pos(land["EBR"])[1])
    c_ul, c_eb = neutral["UL"][1], 0.5 * (neutral["EBL"][1] + neutral["EBR"][1])
    for name in ("NR", "FH"):
        ratio = (neutral[name][1] - c_ul) / (c_eb - c_ul)
        # the mesh's forehead is shorter than the talker's: stay 8 mm inside its top edge
        height = min(ul_y + ratio * (eb_y - ul_y), vertices[:, 1].max() - 8.0)
        land[name] = _point(*project_z(vertices, faces, 0.0, height))


def lip_height(name: str, neutral: dict, land: dict, pos) -> float:
    """A lateral lip marker's height on the mesh at the corpus's ratio between the mouth line
    (the corners' mean height) and the midline marker of its lip (UL or LL)."""
    mid = "UL" if name.startswith("U") else "LL"
    c_line = 0.5 * (neutral["LCL"][1] + neutral["LCR"][1])
    m_line = 0.5 * (pos(land["LCL"])[1] + pos(land["LCR"])[1])
    ratio = (neutral[name][1] - c_line) / (neutral[mid][1] - c_line)
    return float(m_line + ratio * (pos(land[mid])[1] - m_line))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("neutral", type=Path, help="neutral-face C3D of the corpus")
    ap.add_argument("--out", type=Path, default=FACE_DIR / "markers.json")
    args = ap.parse_args(argv)
    mesh = load_face_mesh()
    # markers sit on the skin: the inner parts (teeth, tongue, eyes) come after its vertices
    n_skin = int(mesh.skin.sum())
    if not mesh.skin[:n_skin].all():
        raise SystemExit("expected the skin's vertices first in the mesh")
    v, n = mesh.vertices[:n_skin], mesh.normals[:n_skin]
    f = mesh.faces[mesh.skin[mesh.faces].all(axis=1)]
    data = read_c3d(args.neutral)
    neutral = dict(zip(data.labels, np.nanmean(data.points, axis=0), strict=True))

    def pos(spec):
        if "vertex" in spec:
            return v[spec["vertex"]]
        return np.asarray(spec["weights"]) @ v[spec["triangle"]]

    land = anatomical_landmarks(v, f, n)
    place_proportional(v, f, neutral, land, pos)
    src = np.array([neutral[k] for k in FIT_MARKERS])
    dst = np.array([pos(land[k]) for k in FIT_MARKERS])
    scale, rot, trans = fit_similarity(src, dst)
    side = lip_sides(v, f, land["UL"]["vertex"], land["LL"]["vertex"])
    lip_side = {"ULL": 1, "ULR": 1, "LLL": -1, "LLR": -1}
    for name in PROJECTED:
        guess = scale * rot @ neutral[name] + trans
        allowed = None
        if name in lip_side:
            allowed = side == lip_side[name]
            guess[1] = lip_height(name, neutral, land, pos)
        land[name] = _point(*project_z(v, f, guess[0], guess[1], allowed))
    for name in NEAREST_VERTEX:
        guess = scale * rot @ neutral[name] + trans
        land[name] = {"vertex": int(np.argmin(np.linalg.norm(v - guess, axis=1)))}
    residual = {k: float(np.linalg.norm(scale * rot @ neutral[k] + trans - pos(land[k])))
                for k in ORDER}
    fit_rms = float(np.sqrt(np.mean([residual[k] ** 2 for k in FIT_MARKERS])))
    markers = {}
    for k in ORDER:
        spec = {key: val for key, val in land[k].items() if key != "_pos"}
        spec["position_mm"] = [round(float(c), 4) for c in pos(land[k])]
        markers[k] = spec
    mesh_path = FACE_DIR / "face_mesh.npz"
    doc = {
        "format": RIG_FORMAT,
        "version": RIG_VERSION,
        "mesh": "face_mesh.npz",
        "mesh_sha256": hashlib.sha256(mesh_path.read_bytes()).hexdigest(),
        "units": "mm",
        "markers": markers,
        # the markers whose rigid motion carries the lower teeth and the tongue
        "jaw": list(DEFAULT_JAW_MARKERS),
        "registration": {
            "model": "x_mesh = scale * rotation @ x_marker + translation",
            "scale": scale, "rotation": rot.tolist(), "translation": trans.tolist(),
            "fit_markers": list(FIT_MARKERS), "fit_rms_mm": fit_rms,
            "residual_mm": {k: round(r, 3) for k, r in residual.items()},
            "neutral_source": args.neutral.name,
        },
        "method": "see tools/face_mesh/correspond.py and docs/face.md",
    }
    args.out.write_text(json.dumps(doc, indent=1) + "\n")
    print(f"wrote {args.out}: scale {scale:.4f}, fit rms {fit_rms:.2f} mm")
    for k in ORDER:
        print(f"  {k:4s} {np.round(pos(land[k]), 1)}  residual {residual[k]:.1f} mm")
    return 0


if __name__ == "__main__":
    sys.exit(main())
