"""Your own marker set on the built-in face: other names, another lab frame, same face motion.

A few utterances of the built-in corpus are converted to 17 markers with other names
(``UL_mid_outer``, ``corner_L``, ...) in another lab frame (x anterior, y up, z to the talker's
right, turned 20 degrees about the vertical and moved by a metre), mapped back to the face
points in corpus.toml ``[markers.face]``. A model trained on it must move the face as a model
trained on the same 17 markers with the built-in names and frame does.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys

import numpy as np
import pytest
from corpus_helpers import builtin_or_skip

from talkface.app.animate import drive_face, phones_from_labels
from talkface.audio import load_audio
from talkface.corpus.formats import read_c3d, write_c3d
from talkface.errors import DataError
from talkface.features.acoustic import acoustic_features, default_n_frames
from talkface.model import TalkingFaceModel, synthesize
from talkface.synthesis.mesh import (
    deform_face,
    load_face_mesh,
    load_face_rig,
    markers_to_keypoints,
)
from talkface.synthesis.registration import axes_matrix, read_marker_map

RENAME = {"UL": "UL_mid_outer", "LL": "LL_mid_outer", "ULL": "UL_L", "ULR": "UL_R",
          "LLL": "LL_L", "LLR": "LL_R", "LCL": "corner_L", "LCR": "corner_R", "CH": "chin",
          "MLS": "mentolabial", "CKL": "cheek_L", "EBL": "brow_L", "EBR": "brow_R",
          "NR": "nose_bridge", "FH": "forehead", "ZYL": "zygoma_L", "ZYR": "zygoma_R"}
KEPT = list(RENAME)  # 17 of the 20: JWL, JWR and CKR are not in this lab's set
AXES = ["anterior", "up", "right"]
TURN_DEG = 20.0
SHIFT_MM = np.array([850.0, -40.0, 1200.0])
N_UTT = 5
#: vertices of the two faces agree to this (mm); the face itself moves by tens of mm. The C3D
#: files hold float32 (1e-4 mm at 1.5 m), and since the C-HMM's floored transition rows are
#: solved by SLSQP (to its tolerance) that rounding reaches the trained model: the faces agreed
#: to 2.5e-4 mm before that M-step, 1.9e-2 mm with it
TOLERANCE_MM = 0.05


def _lab_transform() -> tuple[np.ndarray, np.ndarray]:
    """x_lab = Q x_builtin + b: the built-in frame's axes permuted to AXES, then turned."""
    a = axes_matrix(AXES)  # x_head = a x_lab, so x_lab = a.T x_head
    t = np.radians(TURN_DEG)
    turn = np.array([[np.cos(t), 0, np.sin(t)], [0, 1, 0], [-np.sin(t), 0, np.cos(t)]])
    return turn @ a.T, SHIFT_MM


def _toml_list(xs) -> str:
    return "[" + ", ".join(f'"{x}"' for x in xs) + "]"


def _corpus(dst, names: dict[str, str], transform, extra: str = "") -> None:
    """The first N_UTT utterances with markers KEPT renamed by ``names`` and moved by
    ``transform`` (Q, b); corpus.toml with the roles renamed and ``extra`` in [markers]."""
    src = builtin_or_skip()
    dst.mkdir()
    q, b = transform
    ids = sorted(p.stem for p in src.glob("utt*.c3d"))[:N_UTT]
    for stem in ["neutral", *ids]:
        m = read_c3d(src / f"{stem}.c3d")
        write_c3d(dst / f"{stem}.c3d", m.select(KEPT) @ q.T + b, [names[k] for k in KEPT],
                  m.rate)
        for suffix in (".flac", ".TextGrid"):
            if (src / f"{stem}{suffix}").is_file():
                shutil.copy(src / f"{stem}{suffix}", dst / f"{stem}{suffix}")
    text = (src / "corpus.toml").read_text()
    head, rest = text.split("[markers]", 1)
    rest = rest[rest.index("[neutral]"):]
    rest = rest[:rest.index("[truth]")] + rest[rest.index("[provenance]"):]
    n = names.get
    markers = f"""[markers]
units = "mm"
frame_rate_hz = 120.0
labels = {_toml_list(n(k) for k in KEPT)}
head_reference = {_toml_list(n(k) for k in ("NR", "FH", "ZYL", "ZYR"))}
nose_ridge = "{n("NR")}"
head_size_pair = {_toml_list(n(k) for k in ("ZYL", "ZYR"))}
eyebrows = {_toml_list(n(k) for k in ("EBL", "EBR"))}
lips = {_toml_list(n(k) for k in ("UL", "LL", "ULL", "ULR", "LLL", "LLR", "LCL", "LCR"))}
{extra}
"""
    (dst / "corpus.toml").write_text(head + markers + "\n" + rest)


def _train(corpus, out, cache) -> TalkingFaceModel:
    env = dict(os.environ, TALKFACE_CACHE=str(cache))
    r = subprocess.run([sys.executable, "-m", "talkface.cli", "train", str(corpus), "--model",
                        "chmm", "--holdout", "1", "--iter-init", "3", "--iter-isolated", "3",
                        "--iter-embedded", "2", "--components", "6", "--jobs", "1", "-o",
                        str(out)], capture_output=True, text=True, env=env)
    assert r.returncode == 0, r.stderr
    return TalkingFaceModel.load(out)


@pytest.fixture(scope="module")
def two_models(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("markermap")
    same = {k: k for k in KEPT}
    _corpus(tmp / "orig", same, (np.eye(3), np.zeros(3)))
    face_map = "\n".join(f'{RENAME[k]} = "{k}"' for k in KEPT)
    _corpus(tmp / "conv", RENAME, _lab_transform(),
            extra=f"axes = {_toml_list(AXES)}\n\n[markers.face]\n{face_map}")
    orig = _train(tmp / "orig", tmp / "m-orig", tmp / "cache")
    conv = _train(tmp / "conv", tmp / "m-conv", tmp / "cache")
    return tmp, orig, conv


def _markers(model, corpus_dir, bound: bool = False) -> np.ndarray:
    """The held-out utterance's synthesised markers (T, M, 3), the model's frame.

    The plausibility bound is off by default here: its per-coordinate box and velocity limits
    are taken along the lab's axes, so they act differently in a turned lab (measured and
    printed in the test, not asserted: the bound belongs to talkface.synthesis.plausibility).
    """
    uid = model.meta["held_out"][0]
    y, sr = load_audio(corpus_dir / f"{uid}.flac")
    n = default_n_frames(len(y), sr)
    ac = acoustic_features(y, sr, n_frames=n)
    segs = phones_from_labels(corpus_dir / f"{uid}.TextGrid", model.phones, n_frames=n,
                              duration=len(y) / sr)
    return synthesize(model, ac["lpcc"], ac["lsp"], [p for p, _, _ in segs],
                      bound=bound).markers


def _face(model, markers, rig, mesh) -> np.ndarray:
    """The face (T, V, 3) mm driven by the model's markers through its registration."""
    drive = drive_face(model, rig, mesh)
    k0, k = drive.keypoints(markers)
    return deform_face(mesh, drive.rig, k0, k)


@pytest.mark.slow
def test_other_names_and_lab_frame_move_the_face_the_same_way(two_models):
    tmp, orig, conv = two_models
    assert conv.labels == [RENAME[k] for k in orig.labels]  # what the model learnt is renamed
    assert conv.meta["held_out"] == orig.meta["held_out"]
    mesh, rig = load_face_mesh(), load_face_rig()
    m_orig, m_conv = _markers(orig, tmp / "orig"), _markers(conv, tmp / "conv")
    # the synthesised markers themselves are the original ones in the other lab frame
    q, b = _lab_transform()
    marker_err = np.abs(m_orig @ q.T + b - m_conv).max()
    a, c = _face(orig, m_orig, rig, mesh), _face(conv, m_conv, rig, mesh)
    motion = np.abs(a - mesh.vertices).max()
    err = np.abs(a - c).max()
    print(f"markers differ by {marker_err:.2e} mm after the frame change; face motion up to "
          f"{motion:.2f} mm; the two faces differ by at most {err:.2e} mm")
    assert motion > 3.0  # the face moves, so the agreement says something
    assert err < TOLERANCE_MM
    # the same markers with the registration fixed to the built-in frame (what there was
    # before): the converted corpus's displacements go to the wrong axes
    pts = [{RENAME[k]: k for k in KEPT}[lab] for lab in conv.labels]
    k0, k = markers_to_keypoints(m_conv, pts, conv.neutral, rig, mesh)
    wrong = deform_face(mesh, rig.select(pts), k0, k)
    print(f"with the fixed registration: {np.abs(wrong - a).max():.2f} mm")
    assert np.abs(wrong - a).max() > 20 * TOLERANCE_MM
    with_bound = np.abs(_markers(orig, tmp / "orig", bound=True) @ q.T + b
                        - _markers(conv, tmp / "conv", bound=True)).max()
    print(f"with the plausibility bound (axis-aligned box and velocity limits) the markers "
          f"differ by {with_bound:.2f} mm")


def test_marker_map_file_overrides_and_errors(two_models, tmp_path):
    tmp, orig, conv = two_models
    mesh, rig = load_face_mesh(), load_face_rig()
    # the map as a file (--marker-map) gives the same face as corpus.toml's
    good = tmp_path / "map.txt"
    good.write_text("# lab name   face point\n" + "".join(f"{RENAME[k]} {k}\n" for k in KEPT))
    a = drive_face(conv, rig, mesh)
    b = drive_face(conv, rig, mesh, marker_map=read_marker_map(good), map_source=good)
    assert a.points == b.points
    np.testing.assert_allclose(a.rig.rotation, b.rig.rotation, atol=1e-12)
    # unknown face point, unknown marker, unmapped marker, left/right swapped: one line each
    cases = {
        "unknown-point": ({**{RENAME[k]: k for k in KEPT}, "corner_L": "LCX"},
                          "face points the rig does not have: LCX"),
        "unknown-marker": ({**{RENAME[k]: k for k in KEPT}, "cornr_L": "LCL"},
                           "markers the corpus does not have: cornr_L"),
        "unmapped": ({RENAME[k]: k for k in KEPT if k != "CH"},
                     "marker 'chin' has no face point"),
        "swapped": ({**{RENAME[k]: k for k in KEPT}, "brow_L": "EBR", "brow_R": "EBL",
                     "corner_L": "LCR", "corner_R": "LCL", "zygoma_L": "ZYR",
                     "zygoma_R": "ZYL", "UL_L": "ULR", "UL_R": "ULL"},
                    "fit the face's mirror image"),
    }
    for name, (mapping, why) in cases.items():
        path = tmp_path / f"{name}.txt"
        path.write_text("".join(f"{m} {p}\n" for m, p in mapping.items()))
        with pytest.raises(DataError) as exc:
            drive_face(conv, rig, mesh, marker_map=read_marker_map(path), map_source=path)
        msg = str(exc.value)
        assert why in msg and str(path) in msg and "\n" not in msg, msg


def test_wrong_axes_in_corpus_toml_are_reported(two_models, tmp_path):
    tmp, orig, conv = two_models
    mesh, rig = load_face_mesh(), load_face_rig()
    roles = dict(conv.meta["marker_roles"], axes=["posterior", "up", "left"])  # turned 180
    conv_bad = TalkingFaceModel(conv.dbn, conv.transform, conv.baseline, conv.labels,
                                conv.neutral, conv.visual_deltas,
                                dict(conv.meta, marker_roles=roles), conv.bigram)
    with pytest.raises(DataError, match="degrees from \\[markers\\] axes"):
        drive_face(conv_bad, rig, mesh)


def test_animate_cli_with_marker_map(two_models, tmp_path):
    tmp, orig, conv = two_models
    uid = conv.meta["held_out"][0]
    audio = tmp / "conv" / f"{uid}.flac"
    bad = tmp_path / "bad.txt"
    bad.write_text("UL_mid_outer UL\n")
    env = dict(os.environ, TALKFACE_CACHE=str(tmp / "cache"))
    r = subprocess.run([sys.executable, "-m", "talkface.cli", "animate", str(audio), "--model",
                        str(tmp / "m-conv"), "--marker-map", str(bad), "--glb",
                        str(tmp_path / "a.glb")], capture_output=True, text=True, env=env)
    assert r.returncode == 1 and "Traceback" not in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1 and str(bad) in r.stderr
    assert "has no face point" in r.stderr and not (tmp_path / "a.glb").exists()
    json.loads((tmp / "m-conv" / "model.json").read_text())  # untouched
