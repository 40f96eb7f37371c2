"""The built-in face mesh, its marker correspondences and the registration helpers."""

from __future__ import annotations

import json

import numpy as np
import pytest

from talkface.errors import DataError, ParameterError
from talkface.synthesis.mesh import (
    FACE_DIR,
    fit_similarity,
    load_face_mesh,
    load_face_rig,
    markers_to_keypoints,
    vertex_normals,
)

CORPUS_LABELS = ["UL", "LL", "ULL", "ULR", "LLL", "LLR", "LCL", "LCR", "CH", "MLS", "JWL", "JWR",
                 "CKL", "CKR", "EBL", "EBR", "NR", "FH", "ZYL", "ZYR"]


def test_builtin_mesh_is_a_face_facing_plus_z():
    mesh = load_face_mesh()
    v, f = mesh.vertices, mesh.faces
    assert v.shape == (2920, 3) and f.shape == (5724, 3) and f.dtype == np.int32
    assert np.unique(f).size == len(v)  # no unreferenced vertices
    np.testing.assert_allclose(np.linalg.norm(mesh.normals, axis=1), 1.0, atol=1e-12)
    front = mesh.normals[v[:, 2] > np.percentile(v[:, 2], 80)]
    assert front[:, 2].mean() > 0.5
    # mirror-symmetric about x = 0 (the MakeHuman base mesh is)
    mirrored = v * [-1, 1, 1]
    d = np.linalg.norm(mirrored[:, None] - v[None, ::7], axis=2).min(axis=0)
    assert d.max() < 1e-6
    span = v.max(0) - v.min(0)
    assert 120 < span[0] < 160 and 150 < span[1] < 180  # a human face in mm


def test_rig_places_all_corpus_markers_by_anatomy():
    mesh = load_face_mesh()
    rig = load_face_rig(n_vertices=len(mesh.vertices))
    assert list(rig.names) == CORPUS_LABELS
    p = dict(zip(rig.names, rig.keypoints(mesh.vertices), strict=True))
    # the talker's left is +X
    for left, right in [("ULL", "ULR"), ("LLL", "LLR"), ("LCL", "LCR"), ("JWL", "JWR"),
                        ("CKL", "CKR"), ("EBL", "EBR"), ("ZYL", "ZYR")]:
        assert p[left][0] > 5 and p[right][0] < -5
        np.testing.assert_allclose(p[left] * [-1, 1, 1], p[right], atol=1e-6)
    for mid in ("UL", "LL", "CH", "MLS", "NR", "FH"):
        assert abs(p[mid][0]) < 1e-6
    ys = [p[n][1] for n in ("CH", "MLS", "LL", "UL", "NR", "FH")]
    assert ys == sorted(ys)  # chin, sulcus, lower lip, upper lip, nose, forehead upwards
    assert 8 < p["UL"][1] - p["LL"][1] < 16
    assert p["UL"][2] > p["LCL"][2] + 10  # lips in front of their corners


def test_rig_registration_is_a_similarity():
    rig = load_face_rig()
    np.testing.assert_allclose(rig.rotation @ rig.rotation.T, np.eye(3), atol=1e-12)
    assert np.linalg.det(rig.rotation) > 0
    assert 0.8 < rig.scale < 1.5
    doc = json.loads((FACE_DIR / "markers.json").read_text())
    assert doc["registration"]["fit_rms_mm"] < 10


def test_fit_similarity_recovers_a_known_transform(rng):
    src = rng.normal(size=(12, 3)) * 40
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    q *= np.sign(np.linalg.det(q))
    dst = 1.3 * src @ q.T + [5.0, -600.0, 100.0]
    s, r, t = fit_similarity(src, dst)
    assert s == pytest.approx(1.3, rel=1e-12)
    np.testing.assert_allclose(r, q, atol=1e-12)
    np.testing.assert_allclose(t, [5.0, -600.0, 100.0], atol=1e-9)
    with pytest.raises(ParameterError, match="src, dst"):
        fit_similarity(src[:2], dst[:2])


def test_markers_to_keypoints_carries_displacements(rng):
    mesh, rig = load_face_mesh(), load_face_rig()
    labels = ["LL", "CH", "UL"]
    neutral = rng.normal(size=(3, 3)) * 20
    disp = rng.normal(size=(5, 3, 3))
    k0, k = markers_to_keypoints(neutral + disp, labels, neutral, rig, mesh)
    np.testing.assert_allclose(k0, rig.select(labels).keypoints(mesh.vertices))
    np.testing.assert_allclose(k - k0, rig.scale * disp @ rig.rotation.T, atol=1e-12)
    with pytest.raises(ParameterError, match="no correspondence"):
        markers_to_keypoints(neutral[None], ["LL", "CH", "XX"], neutral, rig, mesh)
    with pytest.raises(ParameterError, match="markers"):
        markers_to_keypoints(neutral, labels, neutral, rig, mesh)


def test_vertex_normals_batched_and_flat():
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0]], float)
    f = np.array([[0, 1, 2], [1, 3, 2]])
    np.testing.assert_allclose(vertex_normals(v, f), np.tile([0, 0, 1.0], (4, 1)))
    mesh = load_face_mesh()
    frames = mesh.vertices + np.arange(3)[:, None, None] * np.array([0, 0, 0.01]) * \
        mesh.vertices[:, :1]
    batched = vertex_normals(frames, mesh.faces)
    for t in range(3):
        np.testing.assert_allclose(batched[t], vertex_normals(frames[t], mesh.faces), atol=1e-12)


def test_bad_rig_file(tmp_path):
    bad = tmp_path / "markers.json"
    bad.write_text('{"format": "something-else", "version": 1}')
    with pytest.raises(DataError, match="not a talkface-face-markers"):
        load_face_rig(bad)
    bad.write_text("{")
    with pytest.raises(DataError, match="unreadable"):
        load_face_rig(bad)
