"""`talkface animate` / `demo` pick their face: the blendshape face by default, the RBF on ask."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest
from corpus_helpers import REPO, builtin_or_skip, shipped_model_or_skip

from talkface.errors import ParameterError

MODEL = REPO / "data" / "models" / "chmm-3x3-a1"


@pytest.fixture(scope="module")
def model():
    return shipped_model_or_skip()


@pytest.fixture(scope="module")
def held_out():
    root = builtin_or_skip()
    uid = json.loads((MODEL / "model.json").read_text())["meta"]["held_out"][0]
    return root / f"{uid}.flac", root / f"{uid}.TextGrid", root / f"{uid}.c3d"


def test_default_face_is_the_blendshape_face_and_never_breaks(tmp_path, model, held_out):
    from talkface.app.animate import animate_file
    from talkface.synthesis.blendshapes import load_blendshape_face
    from talkface.synthesis.facecheck import check_frames, face_regions
    from talkface.synthesis.mesh import load_face_rig

    audio, labels, c3d = held_out
    res = animate_file(model, audio, labels_path=labels, glb=tmp_path / "b.glb",
                       compare_c3d=c3d)
    assert res.deform == "blendshape"
    w = res.weights
    assert w.shape == (len(res.markers), 52) and w.min() >= 0 and w.max() <= 1
    face = load_blendshape_face()
    jaw = face.index("jawOpen")
    assert w[:, jaw].max() > 0.1  # the mouth opens
    regions = face_regions(face.mesh, load_face_rig())
    idx = np.arange(len(res.frames))
    for frames in (res.frames, res.compare_frames):
        verts = frames[idx]
        np.testing.assert_allclose(verts[::50], face.vertices(frames.weights[::50]))
        assert not check_frames(verts, face.mesh, regions).broken_frames().any()
    rbf = animate_file(model, audio, labels_path=labels, glb=tmp_path / "r.glb", deform="rbf")
    assert rbf.deform == "rbf" and type(rbf.frames).__name__ == "DeformedFace"
    # the same markers drive both faces: their marker points agree where the rig can follow
    rig = load_face_rig()
    lips = rig.select(["UL", "LL"])
    jaw_gap = [np.linalg.norm(np.subtract(*lips.keypoints(f[idx]).transpose(1, 0, 2)), axis=-1)
               for f in (res.frames, rbf.frames)]
    assert np.corrcoef(*jaw_gap)[0, 1] > 0.9


def test_choice_of_face_and_a_mesh_of_ones_own(tmp_path, model, held_out):
    from talkface.app.animate import animate_file, choose_deform

    assert choose_deform(None, None) == "blendshape"
    assert choose_deform(None, "my.npz") == "rbf"
    with pytest.raises(ParameterError, match="built-in mesh only"):
        choose_deform("blendshape", "my.npz")
    with pytest.raises(ParameterError, match="expected one of"):
        choose_deform("morph", None)
    audio, labels, _ = held_out
    res = animate_file(model, audio, labels_path=labels, glb=tmp_path / "m.glb",
                       face_mesh=REPO / "data" / "face" / "face_mesh.npz")
    assert res.deform == "rbf"


def test_cli_deform_option(tmp_path, held_out, model):
    audio, labels, _ = held_out
    base = [sys.executable, "-m", "talkface.cli", "animate", str(audio), "--model", str(MODEL),
            "--labels", str(labels)]
    r = subprocess.run(base + ["--deform", "rbf", "--glb", str(tmp_path / "a.glb")],
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    r = subprocess.run(base + ["--deform", "morph", "--glb", str(tmp_path / "b.glb")],
                       capture_output=True, text=True)
    assert r.returncode == 2 and "invalid choice" in r.stderr
    assert not (tmp_path / "b.glb").exists()
