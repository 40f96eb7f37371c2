"""Optical preprocessing against the corpus's clean truth, and the sizes of Eq. 1-2.

Usage::

    PYTHONPATH=src .venv/bin/python bench/optical_truth.py [CORPUS] [--jobs 2] [--json OUT]

CORPUS defaults to data/vtl-de.  For every utterance the recorded markers are cleaned with the
default :class:`OpticalConfig` and compared with truth/<id>.c3d as in
:func:`talkface.features.optical.marker_errors` (cleaned displacement, rotated into the truth's
axes, minus the true displacement; Euclidean, mm).  Then an :class:`OpticalTransform` is fitted
on all utterances in id order: W_lms on the first 120 s of speech (the paper's 2 minutes), the
PCA on the residual of all frames.  Printed: RMS and 99th percentile of the error overall,
outside and inside filled gaps; frames filled by method; the variance W_lms explains (on all
frames, and on the frames after its 2 minutes); the PCA dimension for 99 % of the residual
variance.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
import tomllib
from pathlib import Path

import ezc3d
import numpy as np

from talkface.audio import load_audio
from talkface.corpus.roles import MarkerRoles
from talkface.features.acoustic import acoustic_features
from talkface.features.optical import (
    OpticalConfig,
    OpticalTransform,
    clean_markers,
    displacements,
    marker_errors,
)


def read_c3d(path: Path) -> tuple[np.ndarray, list[str]]:
    c = ezc3d.c3d(str(path))
    pts = c["data"]["points"][:3].transpose(2, 1, 0).astype(np.float64)
    return pts, list(c["parameters"]["POINT"]["LABELS"]["value"])


def one(args: tuple[Path, Path]) -> dict:
    root, path = args
    toml = tomllib.loads((root / "corpus.toml").read_text())
    neutral, labels = read_c3d(root / toml.get("neutral", {}).get("file", "neutral.c3d"))
    truth_neutral, _ = read_c3d(root / "truth" / "neutral.c3d")
    roles = MarkerRoles.from_mapping(toml["markers"], labels=labels, source=root / "corpus.toml")
    rec, rec_labels = read_c3d(path)
    if rec_labels != labels:
        roles = MarkerRoles.from_mapping(toml["markers"], labels=rec_labels)
    t0 = time.perf_counter()
    res = clean_markers(rec, neutral, roles, OpticalConfig(), source=path)
    seconds = time.perf_counter() - t0
    truth, truth_labels = read_c3d(root / "truth" / path.name)
    keep = [truth_labels.index(n) for n in res.labels]
    keep_n = [labels.index(n) for n in res.labels]
    dist = marker_errors(res.markers, truth[:, keep], clean_neutral=res.neutral,
                         truth_neutral=truth_neutral[0, keep_n])
    y, sr = load_audio(path.with_suffix(".flac"))
    lsp = acoustic_features(y, sr, n_frames=len(rec))["lsp"]
    methods: dict[str, int] = {}
    for fill in res.fill_report.values():
        for _, n, m in fill.gaps:
            methods[m] = methods.get(m, 0) + n
    return {"id": path.stem, "dist": dist, "gaps": res.filled, "lsp": lsp,
            "vdisp": displacements(res.markers, res.neutral), "methods": methods,
            "seconds": seconds, "labels": res.labels}


def summary(d: np.ndarray) -> str:
    if d.size == 0:
        return "none"
    return f"RMS {np.sqrt(np.mean(d**2)):.3f} mm, p99 {np.percentile(d, 99):.3f} mm (n={d.size})"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("corpus", nargs="?", default="data/vtl-de", type=Path)
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--json", type=Path, default=None, help="also write the numbers here")
    a = ap.parse_args(argv)
    root = a.corpus
    every = sorted(p for p in root.glob("*.c3d") if p.stem != "neutral")
    # a corpus still being generated may lack the truth or audio of its newest utterance
    paths = [p for p in every
             if (root / "truth" / p.name).exists() and p.with_suffix(".flac").exists()]
    if len(paths) < len(every):
        print(f"skipped {len(every) - len(paths)} utterances without truth or audio")
    if not paths:
        print(f"{root}: no utterances", file=sys.stderr)
        return 1
    t0 = time.perf_counter()
    from talkface.parallel import open_pool

    with open_pool(a.jobs) as pool:
        rows = pool.map(one, [((root, p),) for p in paths])
    wall = time.perf_counter() - t0
    d = np.concatenate([r["dist"].ravel() for r in rows])
    g = np.concatenate([r["gaps"].ravel() for r in rows])
    methods: dict[str, int] = {}
    for r in rows:
        for m, n in r["methods"].items():
            methods[m] = methods.get(m, 0) + n
    n_frames = sum(len(r["lsp"]) for r in rows)

    tr = OpticalTransform(labels=rows[0]["labels"], config=OpticalConfig()).fit(
        [r["lsp"] for r in rows], [r["vdisp"] for r in rows], lms_seconds=120.0)
    a_all = np.vstack([r["lsp"] for r in rows])
    v_all = np.vstack([r["vdisp"] for r in rows])
    rest = slice(tr.n_lms_frames_, None)
    ev_rest = float("nan")
    if len(v_all) - tr.n_lms_frames_ > 1:
        resid = v_all[rest] - tr.predict_lms(a_all[rest])
        ev_rest = 1.0 - np.sum(np.var(resid, axis=0)) / np.sum(np.var(v_all[rest], axis=0))
    full = OpticalTransform().fit([a_all], [v_all], lms_seconds=None)
    v_only = np.linalg.svd(v_all - v_all.mean(0), compute_uv=False) ** 2
    k_vdisp = int(np.searchsorted(np.cumsum(v_only) / v_only.sum(), 0.99) + 1)

    out = {
        "corpus": str(root), "utterances": len(rows), "frames": n_frames,
        "markers_kept": list(rows[0]["labels"]), "dims": int(v_all.shape[1]),
        "error_overall": summary(d), "error_outside_gaps": summary(d[~g]),
        "error_inside_gaps": summary(d[g]),
        "rms_outside_gaps_mm": float(np.sqrt(np.mean(d[~g] ** 2))),
        "rms_outside_gaps_per_coordinate_mm": float(np.sqrt(np.mean(d[~g] ** 2) / 3)),
        "frames_filled_by_method": methods,
        "lms_frames": tr.n_lms_frames_,
        "w_lms_explained_variance_all_frames": tr.explained_variance_lms,
        "w_lms_explained_variance_after_its_2_minutes": float(ev_rest),
        "w_lms_explained_variance_fit_on_all": full.explained_variance_lms,
        "pca_components_for_99pct_of_residual": tr.n_components_for(0.99),
        "pca_components_for_99pct_of_vdisp": k_vdisp,
        "residual_variance_in_20_components": float(
            np.sum(tr.explained_variance_ratio_[:20])),
        "clean_seconds_per_utterance": float(np.mean([r["seconds"] for r in rows])),
        "wall_seconds": wall,
    }
    for k, v in out.items():
        if k != "markers_kept":
            print(f"{k}: {v}")
    if a.json is not None:
        a.json.write_text(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
