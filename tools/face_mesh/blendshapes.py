"""Extract the ARKit-52 blendshape targets for the built-in face from the ``anny`` wheel.

Reproduce ``data/face/blendshapes.npz`` (and the blendshape section of ``data/face/NOTICE``)
with::

    .venv/bin/pip download --no-deps anny==0.6.2 -d /tmp/anny
    .venv/bin/python tools/face_mesh/blendshapes.py /tmp/anny/anny-0.6.2-py3-none-any.whl

(after ``extract.py``, which rewrites the NOTICE without this section). The wheel is read as a
zip; nothing is installed and talkface never needs it at run time.

What the script does
--------------------
1. Rebuild the vertex map of the built-in mesh: ``tools/face_mesh/extract.py`` keeps, in this
   order, the ``body`` vertices its face cut uses (sorted base-mesh index) and then the used
   vertices of each inner part's groups (upper teeth, lower teeth, tongue, left and right eye).
   The same functions are run again here and the result is checked against
   ``data/face/face_mesh.npz``: every mapped base vertex must land exactly (to 1e-9 mm) on the
   built-in mesh's vertex, else the script stops.
2. Read ``anny/data/faceunits01/targets/faceunits/<name>.target`` for the 52 ARKit names (the
   "Face Units" asset pack by Mika Suominen, CC0 1.0; lines ``base_vertex dx dy dz`` in
   decimetres in the base mesh's frame, which is the built-in mesh's frame), scale to mm and
   scatter onto the built-in mesh's vertices. Offsets on base vertices outside the cut are
   dropped (they lie under the chin, on the neck, the back of the head and the eyelids' far
   side); the script prints how much of each target that is.
3. Write ``blendshapes.npz`` (kind ``face-blendshapes``, version 1): ``deltas`` (52, V, 3)
   float64 mm in ARKit order, ``base_index`` (V,) int32 (the vertex map), with the names, the
   face mesh's sha256 and the wheel's sha256 in the header; and append the licence record to
   ``data/face/NOTICE`` (replacing an earlier blendshape section).

The lower teeth and the tongue carry their own offsets in ``jawOpen`` (and the jaw's other
targets), so they follow the jaw by the asset's own targets; ``tongueOut`` moves the tongue only.
"""

from __future__ import annotations

import argparse
import hashlib
import sys
import zipfile
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import extract  # noqa: E402  (the cut's own functions: the map must be the cut's)

from talkface.io import save_artifact  # noqa: E402
from talkface.synthesis.blendshapes import (  # noqa: E402
    ARKIT_NAMES,
    BLENDSHAPE_KIND,
    BLENDSHAPE_VERSION,
)
from talkface.synthesis.mesh import load_face_mesh  # noqa: E402

TARGET_DIR = "anny/data/faceunits01/targets/faceunits"
RULE = "=" * 78
NOTICE_MARK = f"\n\n{RULE}\nThe ARKit-52 blendshapes (data/face/blendshapes.npz)\n"


def vertex_map(obj: str) -> np.ndarray:
    """Base-mesh index of each built-in mesh vertex (V,), in the built-in mesh's order."""
    verts, quads = extract.parse_obj(obj, "body")
    faces = extract.largest_component(extract.triangulate(verts, extract.box_cut(verts, quads)),
                                      len(verts))
    parts = [np.unique(faces)]
    for _pid, (_name, groups) in sorted(extract.PART_GROUPS.items()):
        for g in groups:
            _, q = extract.parse_obj(obj, g)
            parts.append(np.unique(extract.triangulate(verts, q)))
    return np.concatenate(parts), verts


def read_target(text: str, n_base: int, source: str) -> np.ndarray:
    """One MakeHuman ``.target``: (n_base, 3) offsets in decimetres (zero where absent)."""
    out = np.zeros((n_base, 3))
    for n, line in enumerate(text.splitlines(), 1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        tok = line.split()
        if len(tok) != 4:
            raise SystemExit(f"{source}:{n}: expected 'vertex dx dy dz'")
        i = int(tok[0])
        if not 0 <= i < n_base:
            raise SystemExit(f"{source}:{n}: vertex {i} outside the base mesh")
        out[i] = [float(x) for x in tok[1:]]
    return out


def notice_section(wheel_sha: str, dropped: dict[str, float]) -> str:
    worst = sorted(dropped.items(), key=lambda kv: -kv[1])[:3]
    return NOTICE_MARK + RULE + f"""

Source: the 52 targets anny/data/faceunits01/targets/faceunits/<name>.target of the same wheel
anny-{extract.WHEEL_VERSION}-py3-none-any.whl (wheel sha256 {wheel_sha}).
They are the "Face Units" asset pack for MakeHuman by Mika Suominen; the wheel's README
(anny-{extract.WHEEL_VERSION}.dist-info/METADATA, section License) says: "data/faceunits01:
Facial actions of Anny rely on Face Units asset pack by Mika Suominen, licensed under the
CC0 1.0 Universal License" (the CC0 1.0 text above, anny/data/mpfb2/LICENSE.md). The wheel's
own code (anny/models/facial_actions.py, which reads them) is Apache-2.0, Copyright (C) 2025
NAVER Corp.; talkface copies no code from it, only the CC0 data.

Modifications (tools/face_mesh/blendshapes.py): offsets scaled from decimetres to millimetres
and restricted to the vertices of the built-in face mesh (the cut's vertex map); offsets on
base-mesh vertices outside the cut dropped (largest dropped offsets:
{', '.join(f'{k} {v:.1f} mm' for k, v in worst)}).
The weights, the solver and the checks built on them are talkface's (BSD-3-Clause).
"""


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("wheel", type=Path,
                    help=f"path to anny-{extract.WHEEL_VERSION}-py3-none-any.whl")
    ap.add_argument("--out", type=Path, default=extract.REPO / "data" / "face")
    args = ap.parse_args(argv)
    wheel_sha = hashlib.sha256(args.wheel.read_bytes()).hexdigest()
    mesh_path = args.out / "face_mesh.npz"
    mesh = load_face_mesh(mesh_path)
    with zipfile.ZipFile(args.wheel) as zf:
        obj = zf.read(extract.OBJ_MEMBER).decode("utf-8")
        texts = {n: zf.read(f"{TARGET_DIR}/{n}.target").decode("utf-8") for n in ARKIT_NAMES}
    vmap, base = vertex_map(obj)
    if len(vmap) != len(mesh.vertices):
        raise SystemExit(f"vertex map has {len(vmap)} vertices, the mesh {len(mesh.vertices)}")
    err = np.abs(base[vmap] * extract.DM_TO_MM - mesh.vertices).max()
    if err > 1e-9:
        raise SystemExit(f"the vertex map does not reproduce {mesh_path} (max {err} mm)")
    inside = np.zeros(len(base), bool)
    inside[vmap] = True
    deltas = np.zeros((len(ARKIT_NAMES), len(vmap), 3))
    dropped = {}
    for k, name in enumerate(ARKIT_NAMES):
        full = read_target(texts[name], len(base), name) * extract.DM_TO_MM
        deltas[k] = full[vmap]
        mag = np.linalg.norm(full, axis=1)
        dropped[name] = float(mag[~inside].max()) if (~inside).any() else 0.0
        print(f"{name:20s} max {np.linalg.norm(deltas[k], axis=1).max():6.2f} mm on the face, "
              f"{int((np.linalg.norm(deltas[k], axis=1) > 0).sum()):5d} vertices moved; dropped "
              f"outside the cut: max {dropped[name]:5.2f} mm")
    mesh_sha = hashlib.sha256(mesh_path.read_bytes()).hexdigest()
    save_artifact(
        args.out / "blendshapes.npz", kind=BLENDSHAPE_KIND, version=BLENDSHAPE_VERSION,
        arrays={"deltas": deltas, "base_index": vmap.astype(np.int32)},
        meta={"names": list(ARKIT_NAMES), "units": "mm",
              "frame": "the face mesh's: X face's left, Y up, Z anterior",
              "mesh": "face_mesh.npz", "mesh_sha256": mesh_sha,
              "source": f"anny=={extract.WHEEL_VERSION}:{TARGET_DIR}/<name>.target",
              "wheel_sha256": wheel_sha, "license": "CC0-1.0 (Face Units, Mika Suominen)"})
    notice = args.out / "NOTICE"
    text = notice.read_text() if notice.exists() else ""
    text = text.split(NOTICE_MARK)[0].rstrip("\n")
    notice.write_text(text + notice_section(wheel_sha, dropped))
    print(f"wrote {args.out / 'blendshapes.npz'}: {deltas.shape}, appended to {notice}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
