"""`talkface animate --arkit OUT.csv --glb OUT.glb` with the shipped model: read back."""

from __future__ import annotations

import csv
import json
import subprocess
import sys

import numpy as np
import pygltflib
import pytest
from corpus_helpers import REPO, builtin_or_skip

from talkface.synthesis.blendshapes import ARKIT_NAMES, load_blendshape_face

MODEL = REPO / "data" / "models" / "chmm-3x3-a1"


def run(*args):
    return subprocess.run([sys.executable, "-m", "talkface.cli", *map(str, args)],
                          capture_output=True, text=True)


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    if not (MODEL / "model.json").is_file():
        pytest.skip("the shipped model data/models/chmm-3x3-a1 is not present")
    root = builtin_or_skip()
    uid = json.loads((MODEL / "model.json").read_text())["meta"]["held_out"][0]
    tmp = tmp_path_factory.mktemp("arkit")
    r = run("animate", root / f"{uid}.flac", "--model", MODEL, "--arkit", tmp / "a.csv",
            "--glb", tmp / "a.glb", "--markers", tmp / "a.c3d")
    assert r.returncode == 0, r.stderr
    r30 = run("animate", root / f"{uid}.flac", "--model", MODEL, "--arkit", tmp / "b.csv",
              "--arkit-rate", 30)
    assert r30.returncode == 0, r30.stderr
    return tmp, r


def test_csv_and_glb_carry_the_same_arkit_animation(exported):
    tmp, r = exported
    with open(tmp / "a.csv", newline="") as fh:
        rows = list(csv.reader(fh))
    header, rows = rows[0], rows[1:]
    shapes = [h[0].lower() + h[1:] for h in header[2:54]]
    assert sorted(shapes) == sorted(ARKIT_NAMES) and header[1] == "BlendShapeCount"
    n_frames = int(r.stdout.split(": ")[1].split(" frames")[0])
    assert len(rows) == (n_frames - 1) // 2 + 1  # 60 rows per second from 120 Hz frames
    assert rows[60][0] == "00:00:01:00.000"
    with open(tmp / "b.csv", newline="") as fh:
        rows30 = list(csv.reader(fh))
    assert rows30[0] == header and len(rows30) - 1 == (n_frames - 1) // 4 + 1
    assert rows30[31][0] == "00:00:01:00.000"
    csv_w = np.array([[float(x) for x in row[2:54]] for row in rows])
    assert 0 <= csv_w.min() and csv_w.max() <= 1 and csv_w.max() > 0.3  # the face moves

    doc = pygltflib.GLTF2().load(str(tmp / "a.glb"))
    mesh = doc.meshes[0]
    assert mesh.extras["targetNames"] == list(ARKIT_NAMES)
    blob = doc.binary_blob()

    def arr(i):
        acc = doc.accessors[i]
        view = doc.bufferViews[acc.bufferView]
        n = {"SCALAR": 1, "VEC3": 3}[acc.type]
        a = np.frombuffer(blob, np.float32, acc.count * n, view.byteOffset + (acc.byteOffset or 0))
        return a.reshape(acc.count, n) if n > 1 else a

    sampler = doc.animations[0].samplers[0]
    times = arr(sampler.input)
    glb_w = arr(sampler.output).reshape(len(times), 52)
    # the glb's keys are the CSV's rows (both at 60 Hz), plus one at the last 120 Hz frame
    order = [ARKIT_NAMES.index(s) for s in shapes]
    n = len(csv_w)
    assert len(times) in (n, n + 1)
    np.testing.assert_allclose(times[:n], np.arange(n) / 60, atol=1e-6)
    assert np.abs(glb_w[:n][:, order] - csv_w).max() < 1e-6
    # the targets are the blendshape face's own offsets (metres)
    face = load_blendshape_face()
    targets = np.stack([arr(t["POSITION"]) for t in mesh.primitives[0].targets])
    np.testing.assert_allclose(targets, face.deltas * 1e-3, atol=1e-8)


def test_arkit_rate_must_be_positive(exported, tmp_path):
    tmp, _ = exported
    root = builtin_or_skip()
    uid = json.loads((MODEL / "model.json").read_text())["meta"]["held_out"][0]
    r = run("animate", root / f"{uid}.flac", "--model", MODEL, "--arkit", tmp_path / "b.csv",
            "--arkit-rate", 0)
    assert r.returncode == 2 and "--arkit-rate must be > 0" in r.stderr
    assert not (tmp_path / "b.csv").exists()


def test_arkit_with_another_mesh_and_with_the_builtin_one_named(exported, tmp_path):
    from talkface.io import load_artifact, save_artifact
    from talkface.synthesis.mesh import FACE_DIR, MESH_KIND

    root = builtin_or_skip()
    uid = json.loads((MODEL / "model.json").read_text())["meta"]["held_out"][0]
    # the built-in mesh named explicitly is the built-in face: the CSV is written
    r = run("animate", root / f"{uid}.flac", "--model", MODEL, "--arkit", tmp_path / "a.csv",
            "--mesh", FACE_DIR / "face_mesh.npz")
    assert r.returncode == 0, r.stderr
    # another mesh (the same one, 10 % larger) has no ARKit blendshapes: one line, no CSV
    arrays, meta = load_artifact(FACE_DIR / "face_mesh.npz", kind=MESH_KIND,
                                 versions=(1, 2))
    arrays = dict(arrays, vertices=arrays["vertices"] * 1.1)
    other = save_artifact(tmp_path / "big.npz", kind=MESH_KIND, version=2, arrays=arrays,
                          meta=meta)
    r = run("animate", root / f"{uid}.flac", "--model", MODEL, "--arkit", tmp_path / "b.csv",
            "--mesh", other)
    assert r.returncode == 1 and "no ARKit blendshapes" in r.stderr, r.stderr
    assert len(r.stderr.strip().splitlines()) == 1 and not (tmp_path / "b.csv").exists()
