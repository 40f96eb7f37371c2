"""The blendshape face against the RBF face on every recorded truth utterance.

For each utterance of the built-in corpus with a clean head-fixed recording in ``truth/``
(320), the markers are registered onto the built-in face exactly as ``talkface animate`` does
(:func:`talkface.synthesis.mesh.markers_to_keypoints`, the truth neutral's mean frame as the
neutral) and drive

* the **blendshape face**: weights from :func:`talkface.synthesis.blendshapes.solve_weights`,
  vertices from the 52 targets; then :func:`talkface.synthesis.facecheck.hold_unbroken` (what
  ``talkface animate`` shows); the raw solve's breakage is counted too;
* the **RBF face** (the paper's Eq. 3-5, geodesic kernel, rigid jaw parts):
  :func:`talkface.synthesis.mesh.deform_face`.

Printed: the blendshape fit residual (the solved face's marker points against the registered
markers; RMSE in mm per marker group, and per axis for the lips: x lateral, y vertical,
z protrusion) and, for both faces, the breakage counts of
:mod:`talkface.synthesis.facecheck` (frames with a violation per kind, per 1000 frames, and
the worst values).

``--demo`` instead animates what ``talkface demo`` animates (its held-out sentences with their
recordings, and the real English recording) through ``animate_file`` with each face and counts
the broken frames of every face the demo's videos and glbs show.

Run: ``.venv/bin/python bench/face_truth.py [--start N] [--limit N] [--save F.json]``, several
parts merged with ``--parts A.json B.json ...``; ``--demo``.
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS"):
    os.environ[_var] = "1"

import argparse  # noqa: E402
import json  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402


def truth_takes(limit: int | None = None, start: int = 0):
    """(utterance id, truth markers (T, M, 3), labels, neutral (M, 3), the corpus's marker
    roles) of the built-in corpus."""
    from talkface.corpus import builtin_corpus_dir, load_corpus
    from talkface.corpus.formats import read_c3d

    corpus = load_corpus(builtin_corpus_dir())
    neutral = read_c3d(corpus.spec.truth_folder / "neutral.c3d")
    labels = list(neutral.labels)
    n0 = np.nanmean(neutral.points, axis=0)
    for utt in corpus.utterances[start:limit]:
        m = utt.truth_markers()
        if m is None:
            continue
        pts = m.select(labels)
        if not np.isfinite(pts).all():
            raise SystemExit(f"{utt.id}: the truth has gaps")
        yield utt.id, pts, labels, n0, corpus.spec.roles


def main(argv: list[str] | None = None) -> int:
    from talkface.synthesis.blendshapes import load_blendshape_face, solve_weights
    from talkface.synthesis.facecheck import KINDS, check_frames, face_regions, hold_unbroken
    from talkface.synthesis.mesh import (
        deform_face,
        load_face_rig,
        markers_to_keypoints,
        skin_distances,
    )

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--limit", type=int, default=None, help="stop before utterance N")
    ap.add_argument("--start", type=int, default=0, help="start at utterance N (0-based)")
    ap.add_argument("--parts", type=Path, nargs="*", default=None,
                    help="merge the --save files of runs over parts of the corpus")
    ap.add_argument("--save", type=Path, default=None, help="write the sums to this JSON")
    ap.add_argument("--demo", action="store_true", help="check the demo's faces instead")
    args = ap.parse_args(argv)
    if args.demo:
        return demo_check()
    if args.parts:
        return report(*merge([json.loads(p.read_text()) for p in args.parts]))
    face = load_blendshape_face()
    mesh, rig = face.mesh, load_face_rig()
    regions = face_regions(mesh, rig)
    sq, n_frames, n_utts = None, 0, 0
    broken = {f: dict.fromkeys(KINDS, 0) for f in ("blendshape", "blendshape (raw solve)", "rbf")}
    sq_raw, held, alpha_min = None, 0, 1.0
    any_broken = dict.fromkeys(broken, 0)
    worst = {f: {} for f in broken}
    t_solve = 0.0
    sub = dist = None
    for uid, pts, labels, n0, corpus_roles in truth_takes(args.limit, args.start):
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
        w_held, alpha = hold_unbroken(face, w, regions)
        held += int((alpha < 1).sum())
        alpha_min = min(alpha_min, float(alpha.min()))
        err = np.einsum("tk,kmd->tmd", w_held, basis) - d
        sq = (err**2).sum(0) if sq is None else sq + (err**2).sum(0)
        err = np.einsum("tk,kmd->tmd", w, basis) - d
        sq_raw = (err**2).sum(0) if sq_raw is None else sq_raw + (err**2).sum(0)
        n_frames += len(d)
        n_utts += 1
        for name, verts in (("blendshape", face.vertices(w_held)),
                            ("blendshape (raw solve)", face.vertices(w)),
                            ("rbf", deform_face(mesh, sub, k0, keys, distances=dist))):
            v = check_frames(verts, mesh, regions)
            for kind, c in v.counts.items():
                broken[name][kind] += int((c > 0).sum())
            any_broken[name] += int(v.broken_frames().sum())
            for key, val in v.worst.items():
                old = worst[name].get(key)
                better = min if key == "min_cos" else max
                worst[name][key] = val if old is None else better(old, val)
            if name != "rbf" and v.broken_frames().any():
                print(f"  {uid}: {name} breaks in {int(v.broken_frames().sum())} frames "
                      f"{v.frames_per_kind()}")
    sums = {"sq": sq.tolist(), "sq_raw": sq_raw.tolist(), "n_frames": n_frames,
            "n_utts": n_utts, "t_solve": t_solve, "held": held, "alpha_min": alpha_min,
            "broken": broken, "any_broken": any_broken, "worst": worst, "labels": labels,
            "roles": roles}
    if args.save is not None:
        args.save.write_text(json.dumps(sums))
    return report(sums)


def demo_check() -> int:
    """Broken frames of every face the demo shows, blendshape and RBF."""
    import tempfile

    from talkface.app.animate import animate_file
    from talkface.app.demo import REAL_ENGLISH, default_model_dir
    from talkface.corpus import builtin_corpus_dir, load_corpus
    from talkface.model import TalkingFaceModel
    from talkface.synthesis.blendshapes import load_blendshape_face
    from talkface.synthesis.facecheck import check_frames, face_regions
    from talkface.synthesis.inversion import DEFAULT_SMOOTH_HZ
    from talkface.synthesis.mesh import load_face_rig

    model = TalkingFaceModel.load(default_model_dir())
    corpus = load_corpus(builtin_corpus_dir())
    held = [u for u in corpus.utterances if u.id in set(model.meta["held_out"])][:2]
    face = load_blendshape_face()
    regions = face_regions(face.mesh, load_face_rig())
    jobs = [(u.id, u.audio, {"labels_path": u.labels, "compare_c3d": u.c3d}) for u in held]
    jobs.append((REAL_ENGLISH.stem, REAL_ENGLISH, {"phones": "pocketsphinx"}))
    total = {"blendshape": [0, 0], "rbf": [0, 0]}
    with tempfile.TemporaryDirectory() as tmp:
        for uid, audio, kw in jobs:
            for deform in total:
                res = animate_file(model, audio, glb=f"{tmp}/{uid}.glb", deform=deform,
                                   smooth_hz=DEFAULT_SMOOTH_HZ, **kw)
                for which, frames in (("synthesised", res.frames),
                                      ("recorded", res.compare_frames)):
                    if frames is None:
                        continue
                    v = check_frames(frames[np.arange(len(frames))], face.mesh, regions)
                    n_bad = int(v.broken_frames().sum())
                    total[deform][0] += n_bad
                    total[deform][1] += len(frames)
                    print(f"{uid} {which:11s} {deform:10s}: {n_bad:4d} of {len(frames)} frames "
                          f"broken {v.frames_per_kind()}; worst stretch "
                          f"{v.worst['stretch']:.2f}, nose {v.worst['nose_mm']:.1f} mm, tooth "
                          f"{v.worst['tooth_depth_mm']:.1f} mm")
    for deform, (bad, n) in total.items():
        print(f"demo faces, {deform}: {bad} broken frames of {n} ({1000.0 * bad / n:.1f} per "
              "1000)")
    return 0


def merge(parts: list[dict]) -> list[dict]:
    """Sums of several --save files as one."""
    out = parts[0]
    for p in parts[1:]:
        for key in ("sq", "sq_raw"):
            out[key] = (np.asarray(out[key]) + np.asarray(p[key])).tolist()
        for key in ("n_frames", "n_utts", "t_solve", "held"):
            out[key] += p[key]
        out["alpha_min"] = min(out["alpha_min"], p["alpha_min"])
        for face in out["broken"]:
            out["any_broken"][face] += p["any_broken"][face]
            for kind in out["broken"][face]:
                out["broken"][face][kind] += p["broken"][face][kind]
            for key, val in p["worst"][face].items():
                better = min if key == "min_cos" else max
                out["worst"][face][key] = better(out["worst"][face][key], val)
    return [out]


def report(sums: dict) -> int:
    n_frames, n_utts, labels, roles = (sums["n_frames"], sums["n_utts"], sums["labels"],
                                       sums["roles"])
    broken, any_broken, worst = sums["broken"], sums["any_broken"], sums["worst"]
    if not n_utts:
        print("no truth utterances found", file=sys.stderr)
        return 1
    rms = np.sqrt(np.asarray(sums["sq"]) / n_frames)  # (M, 3)
    rms_raw = np.sqrt(np.asarray(sums["sq_raw"]) / n_frames)
    print(f"{n_utts} truth utterances, {n_frames} frames; blendshape solve "
          f"{n_frames / sums['t_solve']:.0f} frames/s (one core, while the machine was shared)")
    print(f"frames held by hold_unbroken: {sums['held']} of {n_frames} (smallest alpha "
          f"{sums['alpha_min']:.3f})")
    print(f"blendshape fit residual, all markers: {np.sqrt((rms**2).sum(1).mean()):.3f} mm "
          f"(raw solve {np.sqrt((rms_raw**2).sum(1).mean()):.3f} mm)")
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
