"""The marker map, the registration from the user's neutral, and placing new face points."""

from __future__ import annotations

import json

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from talkface.corpus.layout import CorpusSpec
from talkface.errors import DataError, ParameterError
from talkface.synthesis.mesh import FACE_DIR, load_face_mesh, load_face_rig
from talkface.synthesis.registration import (
    axes_matrix,
    closest_surface_point,
    map_markers,
    place_point,
    read_marker_map,
    register_neutral,
)


@pytest.fixture(scope="module")
def face():
    mesh = load_face_mesh()
    return mesh, load_face_rig(n_vertices=len(mesh.vertices))


def test_axes_matrix_maps_lab_directions_to_the_head_frame():
    a = axes_matrix(["anterior", "up", "right"])
    # the lab's +x is the talker's anterior (+Z of the head frame), +z the talker's right (-X)
    np.testing.assert_array_equal(a @ [1, 0, 0], [0, 0, 1])
    np.testing.assert_array_equal(a @ [0, 1, 0], [0, 1, 0])
    np.testing.assert_array_equal(a @ [0, 0, 1], [-1, 0, 0])
    assert np.linalg.det(a) == pytest.approx(1.0)
    assert np.linalg.det(axes_matrix(["anterior", "up", "left"])) == pytest.approx(-1.0)
    for bad, why in ((["anterior", "up"], "three directions"),
                     (["anterior", "up", "front"], "unknown direction 'front'"),
                     (["anterior", "posterior", "up"], "body axis twice")):
        with pytest.raises(DataError, match=why):
            axes_matrix(bad, source="corpus.toml")


def _lab_neutral(face, names, s, r, t):
    """Face points of ``names`` put into a lab frame: x_lab = (R^-1 (x_mesh - t)) / s."""
    mesh, rig = face
    pts = rig.select(names).keypoints(mesh.vertices)
    return (pts - t) @ np.linalg.inv(r).T / s


@pytest.mark.parametrize("axes, handed", [(None, 1), (["anterior", "up", "right"], 1),
                                          (["anterior", "up", "left"], -1)])
def test_registration_recovers_a_known_lab_frame(face, rng, axes, handed):
    mesh, rig = face
    names = ["UL", "LL", "LCL", "LCR", "CH", "NR", "FH", "EBL", "EBR", "CKL"]
    a = np.eye(3) if axes is None else axes_matrix(axes)
    # a lab frame: the declared axes plus a 25-degree turn, a scale and a shift
    turn = Rotation.from_rotvec(np.radians(25) * np.array([0.3, 0.9, 0.1]) /
                                np.linalg.norm([0.3, 0.9, 0.1])).as_matrix()
    true_m, true_t = 1.7 * turn @ a, rng.normal(0, 500, 3)
    lab = _lab_neutral(face, names, 1.0, true_m, true_t)
    reg = register_neutral(lab, names, rig, mesh, axes=axes)
    np.testing.assert_allclose(reg.scale * reg.rotation, true_m, atol=1e-9)
    np.testing.assert_allclose(reg.translation, true_t, atol=1e-6)
    assert np.sign(np.linalg.det(reg.rotation)) == handed
    if handed < 0:  # without the axes a proper fit cannot follow a mirrored lab
        with pytest.raises(DataError, match="fit the face's mirror image"):
            register_neutral(lab, names, rig, mesh)
    # left and right swapped in the map: the same mirror, whatever the axes
    swap = {"LCL": "LCR", "LCR": "LCL", "EBL": "EBR", "EBR": "EBL"}
    with pytest.raises(DataError, match="left and right are swapped in the marker map"):
        register_neutral(lab, [swap.get(n, n) for n in names], rig, mesh, axes=axes)


def test_registration_fits_on_the_rigs_bony_points_when_mapped(face):
    mesh, rig = face
    names = ["UL", "LCL", "LCR", "NR", "FH", "EBL", "EBR", "CH"]
    lab = _lab_neutral(face, names, 1.0, np.eye(3), np.zeros(3))
    lab[names.index("CH")] += [0.0, -15.0, 5.0]  # a chin that is not where the mesh has it
    reg = register_neutral(lab, names, rig, mesh)
    # the chin is not a registration point: the fit is exact on the others
    np.testing.assert_allclose(reg.rotation, np.eye(3), atol=1e-9)
    assert reg.scale == pytest.approx(1.0, abs=1e-9)
    with pytest.raises(DataError, match="at least 3 mapped markers"):
        register_neutral(lab[:2], names[:2], rig, mesh)


def test_map_markers_defaults_and_errors(face):
    _, rig = face
    labels = ["UL", "lip_low", "X1"]
    idx, pts, unmapped = map_markers(labels, rig.names)
    assert (idx, pts, unmapped) == ([0], ["UL"], ["lip_low", "X1"])
    idx, pts, unmapped = map_markers(labels, rig.names, {"lip_low": "LL", "X1": None})
    assert (idx, pts, unmapped) == ([0, 1], ["UL", "LL"], [])
    with pytest.raises(DataError, match="marker 'X1' has no face point"):
        map_markers(labels, rig.names, {"lip_low": "LL"}, source="m.txt")
    with pytest.raises(DataError, match="several markers map to one face point: LL <- UL, "
                                        "lip_low"):
        map_markers(labels, rig.names, {"UL": "LL", "lip_low": "LL", "X1": None})


def test_read_marker_map(tmp_path):
    p = tmp_path / "m.txt"
    p.write_text("# lab  face\nlip_top UL   # the upper lip\n\nhead_top -\n")
    assert read_marker_map(p) == {"lip_top": "UL", "head_top": None}
    for text, why in (("lip_top UL extra\n", "line 1: expected 'marker point'"),
                      ("a UL\na LL\n", "line 2: marker 'a' is mapped twice"),
                      ("# nothing\n", "empty")):
        p.write_text(text)
        with pytest.raises(DataError, match=why):
            read_marker_map(p)
    with pytest.raises(DataError, match="absent.txt: file not found"):
        read_marker_map(tmp_path / "absent.txt")


def test_closest_surface_point_against_brute_force(rng):
    # a small random surface; the reference samples each triangle on a fine barycentric grid
    v = rng.normal(0, 10, (12, 3))
    f = np.array([rng.choice(12, 3, replace=False) for _ in range(15)])
    g = np.linspace(0, 1, 121)
    u, w = np.meshgrid(g, g)
    keep = u + w <= 1
    bary = np.stack([1 - u[keep] - w[keep], u[keep], w[keep]], 1)  # (S, 3)
    samples = np.einsum("sk,fkd->fsd", bary, v[f])  # (F, S, 3)
    for p in rng.normal(0, 15, (20, 3)):
        face_i, bw, pos, dist = closest_surface_point(v, f, p)
        ref = np.linalg.norm(samples - p, axis=2).min()
        assert dist <= ref + 1e-9 and dist >= ref - 0.2  # the grid is 1/120 of a triangle
        assert bw.min() >= -1e-12 and bw.sum() == pytest.approx(1.0)
        np.testing.assert_allclose(pos, bw @ v[f[face_i]], atol=1e-9)
        assert np.linalg.norm(pos - p) == pytest.approx(dist)


def test_place_point_writes_a_rig_entry_that_loads_back(face, tmp_path):
    mesh, rig = face
    doc = json.loads((FACE_DIR / "markers.json").read_text())
    # a point 2 mm in front of the skin at the left cheek marker
    ckl = rig.select(["CKL"]).keypoints(mesh.vertices)[0]
    normal = np.array([0.3, 0.0, 1.0]) / np.linalg.norm([0.3, 0.0, 1.0])
    new, entry = place_point(doc, mesh, "cheek_puff_L", ckl + 2.0 * normal)
    assert "cheek_puff_L" not in doc["markers"]  # the input is left as it was
    assert entry["triangle"] == mesh.faces[entry["face"]].tolist()
    assert mesh.skin[entry["triangle"]].all() and entry["distance_mm"] <= 2.0 + 1e-9
    path = tmp_path / "rig.json"
    path.write_text(json.dumps(new))
    back = load_face_rig(path, n_vertices=len(mesh.vertices))
    np.testing.assert_allclose(back.select(["cheek_puff_L"]).keypoints(mesh.vertices)[0],
                               entry["position_mm"], atol=1e-3)
    assert np.linalg.norm(np.asarray(entry["position_mm"]) - ckl) < 3.0
    with pytest.raises(ParameterError, match="already has a point named 'CKL'"):
        place_point(doc, mesh, "CKL", ckl)
    with pytest.raises(ParameterError, match="from the face surface"):
        place_point(doc, mesh, "far", ckl + 60.0 * normal)


def test_corpus_toml_face_map_and_axes_are_checked(tmp_path):
    base = """format = "talkface-corpus"
format_version = 1
[markers]
labels = ["a", "b", "c", "d"]
head_reference = ["a", "b", "c"]
head_size_pair = ["a", "b"]
{extra}
[neutral]
file = "neutral.c3d"
"""
    p = tmp_path / "corpus.toml"
    p.write_text(base.format(extra='axes = ["anterior", "up", "right"]\n'
                                   '[markers.face]\na = "UL"\nd = "-"\n'))
    spec = CorpusSpec.from_toml(p)
    assert spec.roles["face"] == {"a": "UL", "d": "-"}
    assert spec.roles["axes"] == ["anterior", "up", "right"]
    for extra, why in (('[markers.face]\nz = "UL"\n', "names markers not in labels: z"),
                       ('axes = ["up"]\n', "axes must list")):
        p.write_text(base.format(extra=extra))
        with pytest.raises(DataError, match=why):
            CorpusSpec.from_toml(p)


def _cli(*args):
    import subprocess
    import sys

    return subprocess.run([sys.executable, "-m", "talkface.cli", *map(str, args)],
                          capture_output=True, text=True)


def test_face_place_command(face, tmp_path):
    mesh, rig = face
    out = tmp_path / "rig.json"
    r = _cli("face", "place", "P1", 40, 650, 120, "-o", out)
    assert r.returncode == 0, r.stderr
    back = load_face_rig(out, n_vertices=len(mesh.vertices))
    assert back.names[:-1] == rig.names and back.names[-1] == "P1"
    entry = json.loads(out.read_text())["markers"]["P1"]
    _, bw, pos, dist = closest_surface_point(mesh.vertices, mesh.faces[mesh.skin[mesh.faces]
                                                                      .all(1)], [40, 650, 120])
    np.testing.assert_allclose(entry["position_mm"], pos, atol=1e-3)
    assert entry["distance_mm"] == pytest.approx(dist, abs=1e-3)
    # errors: one line, non-zero, nothing written
    for args, code, why in ((("P2", 40, 650, 400), 1, "from the face surface"),
                            (("UL", 0, 668, 160), 1, "already has a point named 'UL'"),
                            (("P3", 1, 2), 2, "three coordinates"),
                            (("P4", "--marker", "CKL"), 2, "--marker needs --model")):
        bad = tmp_path / f"{args[0]}.json"
        r = _cli("face", "place", *args, "-o", bad)
        assert r.returncode == code and why in r.stderr, r.stderr
        assert len(r.stderr.strip().splitlines()) == 1 and not bad.exists()
    r = _cli("face", "place", "P5", 40, 650, 120, "--rig", out, "-o", out)
    assert r.returncode == 2 and "is the input rig" in r.stderr


def test_face_place_from_the_shipped_models_neutral(face, tmp_path):
    # the shipped model's own neutral CKL, placed through its registration, lands where the
    # built-in rig has CKL (placed by tools/face_mesh/correspond.py another way)
    mesh, rig = face
    model = FACE_DIR.parents[0] / "models" / "chmm-3x3-a1"
    if not (model / "model.json").is_file():
        pytest.skip("the shipped model is not present")
    out = tmp_path / "rig.json"
    r = _cli("face", "place", "CKL_again", "--model", model, "--marker", "CKL", "-o", out)
    assert r.returncode == 0, r.stderr
    back = load_face_rig(out, n_vertices=len(mesh.vertices))
    a, b = back.select(["CKL", "CKL_again"]).keypoints(mesh.vertices)
    print(f"CKL placed from the model's neutral is {np.linalg.norm(a - b):.2f} mm from the rig's")
    assert np.linalg.norm(a - b) < 2.0
