"""The built-in face mesh, its marker correspondences and the registration helpers."""

from __future__ import annotations

import json

import numpy as np
import pytest

from talkface.errors import DataError, ParameterError
from talkface.synthesis.geodesic import surface_distances
from talkface.synthesis.mesh import (
    EYES,
    FACE_DIR,
    LOWER_TEETH,
    MOUTH_CAVITY,
    PART_NAMES,
    SKIN,
    TONGUE,
    UPPER_TEETH,
    deform_face,
    load_face_mesh,
    load_face_rig,
    markers_to_keypoints,
    rigid_fits,
    vertex_normals,
)

CORPUS_LABELS = ["UL", "LL", "ULL", "ULR", "LLL", "LLR", "LCL", "LCR", "CH", "MLS", "JWL", "JWR",
                 "CKL", "CKR", "EBL", "EBR", "NR", "FH", "ZYL", "ZYR"]


def test_builtin_mesh_is_a_face_facing_plus_z():
    mesh = load_face_mesh()
    v, f = mesh.vertices, mesh.faces
    # the skin comes first (2,920 vertices, 5,724 triangles, as in version 1), then the parts
    assert mesh.skin.sum() == 2920 and mesh.skin[:2920].all() and f.dtype == np.int32
    assert (mesh.skin[f].all(1)).sum() == 5724 and not (mesh.skin[f].any(1)
                                                         & ~mesh.skin[f].all(1)).any()
    assert {PART_NAMES[p] for p in np.unique(mesh.part)} == set(PART_NAMES)
    assert np.unique(f).size == len(v)  # no unreferenced vertices
    np.testing.assert_allclose(np.linalg.norm(mesh.normals, axis=1), 1.0, atol=1e-12)
    front = mesh.normals[v[:, 2] > np.percentile(v[:, 2], 80)]
    assert front[:, 2].mean() > 0.5
    # mirror-symmetric about x = 0 (the MakeHuman base mesh is)
    mirrored = v * [-1, 1, 1]
    d = np.linalg.norm(mirrored[:, None] - v[None, ::7], axis=2).min(axis=0)
    assert d.max() < 1e-6
    skin = v[mesh.skin]
    span = skin.max(0) - skin.min(0)
    assert 120 < span[0] < 160 and 150 < span[1] < 180  # a human face in mm


def test_inner_parts_sit_inside_the_face():
    mesh = load_face_mesh()
    v, part = mesh.vertices, mesh.part
    ul = v[load_face_rig().triangles[0, 0]]  # UL, the most anterior midline upper lip
    for pid in (UPPER_TEETH, LOWER_TEETH, TONGUE):
        p = v[part == pid]
        assert p[:, 2].max() < ul[2] - 5  # behind the lips
        assert abs(p[:, 1].mean() - ul[1]) < 30  # at mouth height
    eyes = v[part == EYES]
    assert (eyes[:, 0] > 0).sum() == (eyes[:, 0] < 0).sum()  # two, mirrored
    cavity = v[part == MOUTH_CAVITY]
    assert len(cavity) > 100 and cavity[:, 2].max() < ul[2]
    # every part's triangles face outwards: the signed volume of a closed-ish part is > 0
    for pid in (UPPER_TEETH, LOWER_TEETH, TONGUE, EYES):
        tri = v[mesh.faces[(part[mesh.faces] == pid).all(1)]]
        c = tri.reshape(-1, 3).mean(0)
        vol = np.einsum("fd,fd->f", tri[:, 0] - c, np.cross(tri[:, 1] - c, tri[:, 2] - c))
        assert vol.sum() > 0, PART_NAMES[pid]


def test_lateral_lip_markers_sit_on_their_own_lip():
    # the lips touch in space; on the surface, a lower-lip marker is near LL, far from UL
    mesh, rig = load_face_mesh(), load_face_rig()
    d = surface_distances(mesh.vertices, mesh.faces, rig.triangles, rig.weights).key_key
    i = {n: k for k, n in enumerate(rig.names)}
    for name, own, other in (("ULL", "UL", "LL"), ("ULR", "UL", "LL"), ("LLL", "LL", "UL"),
                             ("LLR", "LL", "UL")):
        assert d[i[name], i[own]] < 0.5 * d[i[name], i[other]], name


def jaw_drop(rig, k0, amount):
    k = k0.copy()
    for name, share in (("LL", 1.0), ("LLL", 0.9), ("LLR", 0.9), ("MLS", 0.9), ("CH", 0.8),
                        ("JWL", 0.6), ("JWR", 0.6)):
        k[rig.names.index(name), 1] -= share * amount
    return k


def midline_lip_edges(mesh, rig):
    """The midline skin vertices at the two lips' meeting line: (upper, lower)."""
    v = mesh.vertices
    i = {n: k for k, n in enumerate(rig.names)}
    d = surface_distances(v, mesh.faces, rig.triangles, rig.weights).vertex_key
    ul, ll = rig.keypoints(v)[i["UL"]], rig.keypoints(v)[i["LL"]]
    mid = np.flatnonzero(mesh.skin & (np.abs(v[:, 0]) < 1e-6) & (v[:, 2] > ul[2] - 8)
                         & (v[:, 1] > ll[1]) & (v[:, 1] < ul[1]))
    up = mid[d[mid, i["UL"]] < d[mid, i["LL"]]]
    lo = mid[d[mid, i["UL"]] >= d[mid, i["LL"]]]
    return up[np.argmin(v[up, 1])], lo[np.argmax(v[lo, 1])]


@pytest.mark.parametrize("kernel", ["geodesic", "euclidean"])
def test_the_mouth_opens_with_the_surface_kernel_only(kernel):
    mesh, rig = load_face_mesh(), load_face_rig()
    k0 = rig.keypoints(mesh.vertices)
    up, lo = midline_lip_edges(mesh, rig)
    assert abs(mesh.vertices[up, 1] - mesh.vertices[lo, 1]) < 2  # closed at rest
    out = deform_face(mesh, rig, k0, jaw_drop(rig, k0, 10.0)[None], kernel=kernel)[0]
    gap = (out[up, 1] - out[lo, 1]) - (mesh.vertices[up, 1] - mesh.vertices[lo, 1])
    if kernel == "geodesic":
        assert gap > 6.0  # of the 10 mm the lower lip marker moved
    else:
        assert gap < 3.0  # the lips' edges share one smooth field: the mouth stays shut


def test_deform_face_moves_the_jaw_parts_rigidly_and_keeps_the_skull_still(rng):
    mesh, rig = load_face_mesh(), load_face_rig()
    k0 = rig.keypoints(mesh.vertices)
    k = jaw_drop(rig, k0, 8.0)
    shift = np.array([0.5, -7.0, 1.0])
    for name in rig.jaw:  # the jaw markers move as one rigid body: a translation
        k[rig.names.index(name)] = k0[rig.names.index(name)] + shift
    out = deform_face(mesh, rig, k0, k[None])[0]
    jaw = np.isin(mesh.part, (LOWER_TEETH, TONGUE))
    np.testing.assert_allclose(out[jaw] - mesh.vertices[jaw],
                               np.broadcast_to(shift, (jaw.sum(), 3)), atol=1e-9)
    still = np.isin(mesh.part, (UPPER_TEETH, EYES))
    np.testing.assert_array_equal(out[still], mesh.vertices[still])
    assert np.abs(out[mesh.part == SKIN] - mesh.vertices[mesh.part == SKIN]).max() > 5


def test_rigid_fits_recover_a_rotation_and_fall_back_to_a_shift(rng):
    src = rng.normal(size=(5, 3)) * 20
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    q *= np.sign(np.linalg.det(q))
    dst = np.stack([src @ q.T + [1.0, 2.0, 3.0], src - 4.0])
    rot, c = rigid_fits(src, dst)
    np.testing.assert_allclose(rot[0], q, atol=1e-12)
    np.testing.assert_allclose(c[0], [1.0, 2.0, 3.0], atol=1e-9)
    np.testing.assert_allclose(rot[1], np.eye(3), atol=1e-12)
    line = np.c_[np.linspace(0, 60, 3), np.zeros(3), [0.0, 1e-3, 0.0]]  # bent by 1 um
    rot3, _ = rigid_fits(line, line[None] + rng.normal(scale=0.05, size=(1, 3, 3)))
    np.testing.assert_array_equal(rot3[0], np.eye(3))  # too straight to pin a rotation
    with pytest.raises(ParameterError, match="finite"):
        rigid_fits(src, np.full_like(dst, np.nan))
    rot2, c2 = rigid_fits(src[:2], dst[:, :2])  # two points: the mean displacement only
    np.testing.assert_array_equal(rot2, np.broadcast_to(np.eye(3), (2, 3, 3)))
    np.testing.assert_allclose(c2[1], [-4.0] * 3)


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


def test_deform_face_in_place_equals_the_skin_deformed_alone_and_any_vertex_order(rng):
    """The whole face written in place (skin a range) = deform() of the skin alone, and the
    same face with its vertices shuffled (skin no longer a range) gives the same positions."""
    from dataclasses import replace

    from talkface.synthesis.deform import deform
    from talkface.synthesis.mesh import skin_distances

    mesh, rig = load_face_mesh(), load_face_rig()
    k0 = rig.keypoints(mesh.vertices)
    k = np.stack([jaw_drop(rig, k0, d) for d in (2.0, 5.0, 8.0)])
    k += rng.normal(0.0, 0.3, k.shape)
    dist = skin_distances(mesh, rig)
    whole = deform_face(mesh, rig, k0, k, distances=dist)
    skin = mesh.skin
    alone = deform(mesh.vertices[skin], k0, k, kernel="geodesic", distances=dist)
    np.testing.assert_array_equal(whole[:, skin], alone)
    perm = rng.permutation(len(mesh.vertices))
    inv = np.argsort(perm)
    shuffled = replace(mesh, vertices=mesh.vertices[perm], faces=inv[mesh.faces],
                       part=mesh.part[perm])
    assert not np.all(np.diff(np.flatnonzero(shuffled.skin)) == 1)
    # row of shuffled skin vertex i (new index) = the old skin row of vertex perm[i]
    old_row = np.full(len(mesh.vertices), -1)
    old_row[np.flatnonzero(skin)] = np.arange(skin.sum())
    dist_s = type(dist)(dist.vertex_key[old_row[perm[np.flatnonzero(shuffled.skin)]]],
                        dist.key_key)
    again = deform_face(shuffled, rig, k0, k, distances=dist_s)
    np.testing.assert_allclose(again[:, inv], whole, rtol=0, atol=1e-9)
    with pytest.raises(ParameterError, match="out"):
        deform(mesh.vertices[skin], k0, k, kernel="geodesic", distances=dist,
               out=np.empty((3, 5, 3)))
