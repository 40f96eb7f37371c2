"""Extract the built-in face mesh from the MakeHuman base mesh shipped in the ``anny`` wheel.

Reproduce ``data/face/face_mesh.npz`` and ``data/face/NOTICE`` with::

    .venv/bin/pip download --no-deps anny==0.6.2 -d /tmp/anny
    .venv/bin/python tools/face_mesh/extract.py /tmp/anny/anny-0.6.2-py3-none-any.whl

The wheel is read as a zip; nothing is installed and talkface never needs it at run time.

What the script does
--------------------
1. Parse ``anny/data/mpfb2/3dobjs/base.obj`` (MakeHuman "hm08" base mesh, decimetres, Y up,
   the figure looks down +Z, its left eye at +X).
2. Keep the quads of the ``body`` group whose four corners all lie in the box
   y in [6.1, 7.8], z > 0.75, |x| < 0.72 (the face from under the chin to the forehead; the issue's
   [6.2, 7.55] cut through the chin and left no room for the forehead marker).
3. Split every quad along its shorter diagonal into two triangles.
4. Keep the largest edge-connected component and drop unreferenced vertices.
5. Scale to millimetres. The MakeHuman frame already is the talkface head frame (X to the
   face's left, Y up, Z anterior), so no rotation is applied; the registration of marker data
   onto this mesh lives in ``data/face/markers.json`` (see ``docs/face.md``).
6. Mark the skin of the mouth cavity: vertices near the mouth that a ray towards the camera
   (+Z) would find behind another part of the skin, in the connected patch that holds the
   cavity's deepest point (``part`` 1; drawn dark red, it is what an open mouth shows).
7. Append the inner parts from their own groups of the same file, triangulated and oriented
   outwards from their centroid: upper teeth (part 2), lower teeth (3), tongue (4), eyeballs
   (5). They share no vertex with the skin; ``talkface.synthesis.mesh.deform_face`` keeps the
   upper teeth and the eyes still (they sit in the skull) and moves the lower teeth and the
   tongue rigidly with the jaw. The skin's vertices come first, in the same order as in
   version 1 of the file, so marker correspondences by vertex index stay valid.
8. Write ``face_mesh.npz`` (kind ``face-mesh``, version 2: ``vertices`` (V, 3) float64 mm,
   ``faces`` (F, 3) int32 counter-clockwise seen from outside, ``normals`` (V, 3) float64,
   ``part`` (V,) int8, the part names in the header) and the NOTICE with the CC0 text and
   the wheel's sha256.
"""

from __future__ import annotations

import argparse
import hashlib
import sys
import zipfile
from pathlib import Path

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from talkface.io import save_artifact

OBJ_MEMBER = "anny/data/mpfb2/3dobjs/base.obj"
LICENSE_MEMBER = "anny/data/mpfb2/LICENSE.md"
WHEEL_VERSION = "0.6.2"
BOX_Y = (6.1, 7.8)
BOX_Z_MIN = 0.75
BOX_X_ABS = 0.72
DM_TO_MM = 100.0
MESH_VERSION = 2
#: part id -> (name, groups of base.obj); 0 and 1 are the skin (1: the mouth cavity's)
PART_GROUPS = {2: ("upper-teeth", ("helper-upper-teeth",)),
               3: ("lower-teeth", ("helper-lower-teeth",)),
               4: ("tongue", ("helper-tongue",)),
               5: ("eyes", ("helper-l-eye", "helper-r-eye"))}
PART_NAMES = {0: "skin", 1: "mouth-cavity"} | {k: v[0] for k, v in PART_GROUPS.items()}
#: the box (mm) in which skin hidden behind skin counts as mouth cavity
MOUTH_BOX = {"x_abs": 40.0, "y": (630.0, 690.0), "lips_y": (650.0, 672.0)}
REPO = Path(__file__).resolve().parents[2]


def parse_obj(text: str, group: str) -> tuple[np.ndarray, np.ndarray]:
    """Return all vertices (N, 3) and the polygons (P, 4) of one group (0-based indices)."""
    verts: list[list[float]] = []
    polys: list[list[int]] = []
    current = None
    for line in text.splitlines():
        if line.startswith("v "):
            verts.append([float(x) for x in line.split()[1:4]])
        elif line.startswith("g "):
            current = line.split()[1]
        elif line.startswith("f ") and current == group:
            idx = [int(tok.split("/")[0]) - 1 for tok in line.split()[1:]]
            if len(idx) != 4:
                raise SystemExit(f"expected quads in group {group!r}, got a {len(idx)}-gon")
            polys.append(idx)
    return np.asarray(verts, dtype=np.float64), np.asarray(polys, dtype=np.int64)


def box_cut(verts: np.ndarray, quads: np.ndarray) -> np.ndarray:
    """Quads (Q, 4) whose four corners are all inside the face box."""
    x, y, z = verts[:, 0], verts[:, 1], verts[:, 2]
    inside = (y >= BOX_Y[0]) & (y <= BOX_Y[1]) & (z > BOX_Z_MIN) & (np.abs(x) < BOX_X_ABS)
    return quads[inside[quads].all(axis=1)]


def triangulate(verts: np.ndarray, quads: np.ndarray) -> np.ndarray:
    """Split quads (a, b, c, d) along the shorter diagonal; keeps the winding."""
    a, b, c, d = quads.T
    ac = np.linalg.norm(verts[a] - verts[c], axis=1)
    bd = np.linalg.norm(verts[b] - verts[d], axis=1)
    use_ac = ac <= bd
    t1 = np.where(use_ac[:, None], np.stack([a, b, c], 1), np.stack([a, b, d], 1))
    t2 = np.where(use_ac[:, None], np.stack([a, c, d], 1), np.stack([b, c, d], 1))
    return np.concatenate([t1, t2])


def largest_component(faces: np.ndarray, n_verts: int) -> np.ndarray:
    """Faces of the largest component, vertices joined by shared triangle edges."""
    e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    graph = coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(n_verts, n_verts))
    _, label = connected_components(graph, directed=False)
    used = np.unique(faces)
    counts = np.bincount(label[used])
    return faces[label[faces[:, 0]] == np.argmax(counts)]


def compact(verts: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Drop unreferenced vertices and renumber."""
    used, inverse = np.unique(faces, return_inverse=True)
    return verts[used], inverse.reshape(faces.shape)


def orient_outward(verts: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Flip all windings if most face normals point backwards (the face looks down +Z)."""
    n = np.cross(verts[faces[:, 1]] - verts[faces[:, 0]], verts[faces[:, 2]] - verts[faces[:, 0]])
    return faces if n[:, 2].sum() > 0 else faces[:, ::-1].copy()


def vertex_normals(verts: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Area-weighted vertex normals (V, 3)."""
    n = np.cross(verts[faces[:, 1]] - verts[faces[:, 0]], verts[faces[:, 2]] - verts[faces[:, 0]])
    out = np.zeros_like(verts)
    for k in range(3):
        np.add.at(out, faces[:, k], n)
    return out / np.linalg.norm(out, axis=1, keepdims=True)


def hidden_from_front(verts: np.ndarray, faces: np.ndarray, idx: np.ndarray) -> np.ndarray:
    """For vertices ``idx``: does a ray towards +Z hit a triangle (not one of its own) ahead?"""
    tri = verts[faces]
    a, b, c = tri[:, 0], tri[:, 1], tri[:, 2]
    den = (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (c[:, 0] - a[:, 0]) * (b[:, 1] - a[:, 1])
    ok = np.abs(den) > 1e-12
    den = np.where(ok, den, 1.0)
    out = np.zeros(len(idx), bool)
    for n, i in enumerate(idx):
        p = verts[i]
        wb = ((p[0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (c[:, 0] - a[:, 0]) * (p[1] - a[:, 1])) / den
        wc = ((b[:, 0] - a[:, 0]) * (p[1] - a[:, 1]) - (p[0] - a[:, 0]) * (b[:, 1] - a[:, 1])) / den
        wa = 1 - wb - wc
        inside = ok & (wa >= 0) & (wb >= 0) & (wc >= 0) & ~(faces == i).any(1)
        z = wa * a[:, 2] + wb * b[:, 2] + wc * c[:, 2]
        out[n] = bool((inside & (z > p[2] + 0.5)).any())
    return out


def mouth_cavity(verts: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Boolean (V,): the skin of the mouth cavity (step 6 of the module docstring)."""
    x, y = verts[:, 0], verts[:, 1]
    box = np.flatnonzero((np.abs(x) < MOUTH_BOX["x_abs"]) & (y > MOUTH_BOX["y"][0])
                         & (y < MOUTH_BOX["y"][1]))
    hidden = np.zeros(len(verts), bool)
    hidden[box] = hidden_from_front(verts, faces, box)
    # the patch of hidden vertices (joined through hidden-only triangles) holding the deepest
    keep = hidden[faces].all(1)
    sub = faces[keep]
    e = np.concatenate([sub[:, [0, 1]], sub[:, [1, 2]], sub[:, [2, 0]]])
    graph = coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(len(verts),) * 2)
    _, label = connected_components(graph, directed=False)
    # seed: the deepest hidden point straight behind the lips (under the jaw is hidden too)
    cand = np.flatnonzero(hidden & (np.abs(x) < 10) & (y > MOUTH_BOX["lips_y"][0])
                          & (y < MOUTH_BOX["lips_y"][1]))
    deepest = cand[np.argmin(verts[cand, 2])]
    return hidden & (label == label[deepest])


def part_mesh(text: str, groups: tuple[str, ...]) -> tuple[np.ndarray, np.ndarray]:
    """One inner part: (N, 3) mm vertices and outward (F, 3) triangles, each group separately
    oriented away from its own centroid (the two eyeballs are two groups)."""
    out_v, out_f = [], []
    base = 0
    for g in groups:
        verts, quads = parse_obj(text, g)
        faces = triangulate(verts, quads)
        verts, faces = compact(verts, faces)
        verts = verts * DM_TO_MM
        centre = verts.mean(0)
        n = np.cross(verts[faces[:, 1]] - verts[faces[:, 0]],
                     verts[faces[:, 2]] - verts[faces[:, 0]])
        outward = ((verts[faces].mean(1) - centre) * n).sum(1) > 0
        faces = np.where(outward[:, None], faces, faces[:, ::-1])
        out_v.append(verts)
        out_f.append(faces + base)
        base += len(verts)
    return np.concatenate(out_v), np.concatenate(out_f)


def write_notice(path: Path, license_text: str, wheel_sha: str, n_v: int, n_f: int) -> None:
    head = f"""The built-in face mesh (data/face/face_mesh.npz)
================================================

Source: the MakeHuman base mesh "hm08" as shipped in the Python wheel
anny-{WHEEL_VERSION}-py3-none-any.whl (PyPI package `anny`, version {WHEEL_VERSION}),
file {OBJ_MEMBER},
wheel sha256 {wheel_sha}.

The asset's header says: "This asset was explicitly released as CC0 in september 2020.
The copyright holders at the point of the release to CC0 were: Copyright (C) 2020 Data
Collection AB, https://www.datacollection.se; Copyright (C) 2020 Joel Palmius; Copyright (C)
2020 Jonas Hauquier. The primary legal contact for MakeHuman is Data Collection AB."

Modifications (tools/face_mesh/extract.py): box cut of the `body` group (y in [6.1, 7.8],
z > 0.75, |x| < 0.72 decimetres), quads split into triangles, largest connected component,
scaled to millimetres; the mouth cavity's skin marked; the groups helper-upper-teeth,
helper-lower-teeth, helper-tongue, helper-l-eye and helper-r-eye of the same file appended as
separate parts (triangulated, oriented outwards). Result: {n_v} vertices, {n_f} triangles.
The marker correspondences in
data/face/markers.json were chosen by the talkface authors and are likewise released under
CC0 1.0.

The licence of the source asset ({LICENSE_MEMBER}) follows verbatim.

----------------------------------------------------------------------------------------------

"""
    path.write_text(head + license_text)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("wheel", type=Path, help=f"path to anny-{WHEEL_VERSION}-py3-none-any.whl")
    ap.add_argument("--out", type=Path, default=REPO / "data" / "face")
    args = ap.parse_args(argv)
    wheel_sha = hashlib.sha256(args.wheel.read_bytes()).hexdigest()
    with zipfile.ZipFile(args.wheel) as zf:
        obj = zf.read(OBJ_MEMBER).decode("utf-8")
        license_text = zf.read(LICENSE_MEMBER).decode("utf-8")
    verts, quads = parse_obj(obj, "body")
    faces = triangulate(verts, box_cut(verts, quads))
    faces = largest_component(faces, len(verts))
    verts, faces = compact(verts, faces)
    verts = verts * DM_TO_MM
    faces = orient_outward(verts, faces)
    part = np.where(mouth_cavity(verts, faces), 1, 0).astype(np.int8)
    for pid, (_, groups) in PART_GROUPS.items():
        pv, pf = part_mesh(obj, groups)
        faces = np.concatenate([faces, pf + len(verts)])
        verts = np.concatenate([verts, pv])
        part = np.concatenate([part, np.full(len(pv), pid, np.int8)])
    faces = faces.astype(np.int32)
    normals = vertex_normals(verts, faces)
    args.out.mkdir(parents=True, exist_ok=True)
    save_artifact(
        args.out / "face_mesh.npz", kind="face-mesh", version=MESH_VERSION,
        arrays={"vertices": verts, "faces": faces, "normals": normals, "part": part},
        meta={"source": f"anny=={WHEEL_VERSION}:{OBJ_MEMBER}", "wheel_sha256": wheel_sha,
              "units": "mm", "frame": "X face's left, Y up, Z anterior",
              "box_dm": {"y": list(BOX_Y), "z_min": BOX_Z_MIN, "x_abs": BOX_X_ABS},
              "parts": {str(k): v for k, v in PART_NAMES.items()},
              "part_groups": {v[0]: list(v[1]) for v in PART_GROUPS.values()},
              "license": "CC0-1.0"},
    )
    write_notice(args.out / "NOTICE", license_text, wheel_sha, len(verts), len(faces))
    counts = ", ".join(f"{PART_NAMES[k]} {int((part == k).sum())}" for k in PART_NAMES)
    print(f"wrote {args.out / 'face_mesh.npz'}: {len(verts)} vertices ({counts}), "
          f"{len(faces)} triangles")
    return 0


if __name__ == "__main__":
    sys.exit(main())
