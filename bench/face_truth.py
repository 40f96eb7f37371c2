"""The blendshape face against the RBF face on every recorded truth utterance.

For each utterance of the built-in corpus with a clean head-fixed recording in ``truth/``
(320), the markers are registered onto the built-in face exactly as ``talkface animate`` does
(:func:`talkface.synthesis.mesh.markers_to_keypoints`, the truth neutral's mean frame as the
neutral) and drive

* the **blendshape face**: weights from :func:`talkface.synthesis.blendshapes.solve_weights`,
  vertices from the 52 targets;
* the **RBF face** (the paper's Eq. 3-5, geodesic kernel, rigid jaw parts):
  :func:`talkface.synthesis.mesh.deform_face`.

Printed: the blendshape fit residual (the solved face's marker points against the registered
markers; RMSE in mm per marker group, and per axis for the lips: x lateral, y vertical,
z protrusion) and, for both faces, the breakage counts of
:mod:`talkface.synthesis.facecheck` (frames with a violation per kind, per 1000 frames, and
the worst values).

Run: ``.venv/bin/python bench/face_truth.py [--limit N]``.
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS"):
    os.environ[_var] = "1"

import argparse  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402


def truth_takes(limit: int | None = None):
    """(utterance id, truth markers (T, M, 3), labels, neutral (M, 3), the corpus's marker
    roles) of the built-in corpus."""
    from talkface.corpus import builtin_corpus_dir, load_corpus
    from talkface.corpus.formats import read_c3d

    corpus = load_corpus(builtin_corpus_dir())
    neutral = read_c3d(corpus.spec.truth_folder / "neutral.c3d")
    labels = list(neutral.labels)
    n0 = np.nanmean(neutral.points, axis=0)
    for utt in corpus.utterances[:limit]:
        m = utt.truth_markers()
        if m is None:
            continue
        pts = m.select(labels)
        if not np.isfinite(pts).all():
            raise SystemExit(f"{utt.id}: the truth has gaps")
        yield utt.id, pts, labels, n0, corpus.spec.roles


def main(argv: list[str] | None = None) -> int:
    from talkface.synthesis.blendshapes import load_blendshape_face, solve_weights
    from talkface.synthesis.facecheck import KINDS, check_frames, face_regions
    from talkface.synthesis.mesh import (
        deform_face,
        load_face_rig,
        markers_to_keypoints,
        skin_distances,
    )

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--limit", type=int, default=None, help="only the first N utterances")
    args = ap.parse_args(argv)
    face = load_blendshape_face()
    mesh, rig = face.mesh, load_face_rig()
    regions = face_regions(mesh, rig)
    sq, n_frames, n_utts = None, 0, 0
    broken = {f: dict.fromkeys(KINDS, 0) for f in ("blendshape", "rbf")}
    any_broken = dict.fromkeys(broken, 0)
    worst = {f: {} for f in broken}
    t_solve = 0.0
    sub = dist = None
    for uid, pts, labels, n0, corpus_roles in truth_takes(args.limit):
        roles = corpus_roles
        if sub is None:
            sub = rig.select(labels)
            dist = skin_distances(mesh, sub)
            basis = face.marker_basis(sub)
        k0, keys = markers_to_keypoints(pts, labels, n0, rig, mesh)
        d = keys - k0
        t0 = time.perf_counter()
        w = solve_weights(basis, d)
        t_solve += time.perf_counter() - t0
        err = np.einsum("tk,kmd->tmd", w, basis) - d
        sq = (err**2).sum(0) if sq is None else sq + (err**2).sum(0)
        n_frames += len(d)
        n_utts += 1
        for name, verts in (("blendshape", face.vertices(w)),
                            ("rbf", deform_face(mesh, sub, k0, keys, distances=dist))):
            v = check_frames(verts, mesh, regions)
            for kind, c in v.counts.items():
                broken[name][kind] += int((c > 0).sum())
            any_broken[name] += int(v.broken_frames().sum())
            for key, val in v.worst.items():
                old = worst[name].get(key)
                better = min if key == "min_cos" else max
                worst[name][key] = val if old is None else better(old, val)
            if name == "blendshape" and v.broken_frames().any():
                print(f"  {uid}: blendshape breaks in {int(v.broken_frames().sum())} frames "
                      f"{v.frames_per_kind()}")
    if not n_utts:
        print("no truth utterances found", file=sys.stderr)
        return 1
    rms = np.sqrt(sq / n_frames)  # (M, 3)
    print(f"{n_utts} truth utterances, {n_frames} frames; blendshape solve "
          f"{n_frames / t_solve:.0f} frames/s (one core)")
    groups = {"lips": roles.get("lips", []), "jaw": roles.get("jaw", []),
              "cheeks": roles.get("cheeks", []), "eyebrows": roles.get("eyebrows", []),
              "head reference": roles.get("head_reference", [])}
    print("blendshape fit residual, RMSE mm per marker (all axes; x / y / z):")
    for g, names in groups.items():
        idx = [labels.index(n) for n in names if n in labels]
        tot = np.sqrt((rms[idx] ** 2).sum(1).mean())
        ax = np.sqrt((rms[idx] ** 2).mean(0))
        print(f"  {g:15s} {tot:5.2f}   ({ax[0]:.2f} / {ax[1]:.2f} / {ax[2]:.2f})  "
              f"[{', '.join(names)}]")
    for i, n in enumerate(labels):
        print(f"    {n:4s} {np.sqrt((rms[i]**2).sum()):5.2f}  ({rms[i, 0]:.2f} / "
              f"{rms[i, 1]:.2f} / {rms[i, 2]:.2f})")
    for name in broken:
        per_k = 1000.0 * any_broken[name] / n_frames
        print(f"{name}: {any_broken[name]} broken frames of {n_frames} ({per_k:.1f} per 1000); "
              + ", ".join(f"{k} {c}" for k, c in broken[name].items())
              + "; worst " + ", ".join(f"{k} {v:.2f}" for k, v in worst[name].items()))
    print(f"face violations per 1000 frames (blendshape / rbf): "
          f"{1000.0 * any_broken['blendshape'] / n_frames:.1f} / "
          f"{1000.0 * any_broken['rbf'] / n_frames:.1f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
