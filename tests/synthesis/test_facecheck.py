"""The face-breakage check (talkface.synthesis.facecheck) and the faces it judges."""

from __future__ import annotations

import numpy as np
import pytest

from talkface.synthesis.blendshapes import load_blendshape_face, solve_weights
from talkface.synthesis.facecheck import (
    CONTACT_MM,
    MAX_STRETCH,
    NOSE_MM,
    check_frames,
    face_regions,
)
from talkface.synthesis.mesh import (
    LOWER_TEETH,
    deform_face,
    load_face_rig,
    markers_to_keypoints,
    skin_distances,
)


@pytest.fixture(scope="module")
def face():
    return load_blendshape_face()


@pytest.fixture(scope="module")
def regions(face):
    return face_regions(face.mesh, load_face_rig())


def _count(face, regions, verts):
    return check_frames(np.asarray(verts)[None] if np.ndim(verts) == 2 else verts,
                        face.mesh, regions)


def test_regions_are_the_lips_teeth_and_nose(face, regions):
    v, rig = face.mesh.vertices, load_face_rig()
    ul = rig.triangles[rig.names.index("UL")][0]
    ll = rig.triangles[rig.names.index("LL")][0]
    assert ul in regions.upper_lip and ll in regions.lower_lip
    assert np.abs(v[np.r_[regions.lower_lip, regions.upper_lip], 0]).max() < 0.5
    # at rest the lips touch: the lower lip's top 0.24 mm under the upper lip's bottom
    gap = v[regions.upper_lip, 1].min() - v[regions.lower_lip, 1].max()
    assert 0 < gap < 1
    assert (face.mesh.part[regions.teeth] >= 2).all() and len(regions.teeth) == 136
    nose = v[regions.nose]
    assert nose[:, 1].min() > v[ul, 1] + 15 and np.abs(nose[:, 0]).max() <= 15


def test_rest_pose_passes(face, regions):
    res = _count(face, regions, face.mesh.vertices)
    assert not res.broken_frames().any()
    assert res.worst["min_cos"] > 0.999 and res.worst["tooth_depth_mm"] < -4


def test_flips_match_trimesh_face_normals(face, regions, rng):
    import trimesh

    mesh = face.mesh
    verts = mesh.vertices + rng.normal(0, 1.2, mesh.vertices.shape)
    res = _count(face, regions, verts)
    ref0 = trimesh.Trimesh(mesh.vertices, mesh.faces, process=False).face_normals
    ref1 = trimesh.Trimesh(verts, mesh.faces, process=False).face_normals
    expected = int(((ref0 * ref1).sum(1) < 0).sum())
    assert expected > 10 and res.counts["flipped"][0] == expected


def test_stretch_is_the_edge_length_ratio(face, regions):
    v0 = face.mesh.vertices
    centre = v0.mean(0)
    below = _count(face, regions, centre + (MAX_STRETCH - 0.01) * (v0 - centre))
    above = _count(face, regions, centre + (MAX_STRETCH + 0.01) * (v0 - centre))
    n_edges = len({tuple(sorted(e)) for f in face.mesh.faces for e in
                   ((f[0], f[1]), (f[1], f[2]), (f[2], f[0]))})
    assert below.counts["stretched"][0] == 0 and above.counts["stretched"][0] == n_edges
    assert above.worst["stretch"] == pytest.approx(MAX_STRETCH + 0.01)


def test_lower_lip_above_the_upper_lip_beyond_contact(face, regions):
    v = face.mesh.vertices.copy()
    gap = v[regions.upper_lip, 1].min() - v[regions.lower_lip, 1].max()
    for lift, broken in ((gap + CONTACT_MM - 0.05, 0), (gap + CONTACT_MM + 0.05, 1)):
        w = v.copy()
        w[regions.lower_lip, 1] += lift
        assert _count(face, regions, w).counts["lips_cross"][0] == broken


def _rays_hit(origins, direction, tri):
    """Moller-Trumbore: does the ray from each origin (N, 3) hit any triangle (F, 3, 3)?"""
    e1, e2 = tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]
    pvec = np.cross(direction, e2)                      # (F, 3)
    det = (e1 * pvec).sum(1)
    ok = np.abs(det) > 1e-12
    inv = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)
    tvec = origins[:, None, :] - tri[None, :, 0]        # (N, F, 3)
    u = (tvec * pvec).sum(-1) * inv
    qvec = np.cross(tvec, e1[None])
    v = (qvec * direction).sum(-1) * inv
    dist = (qvec * e2[None]).sum(-1) * inv
    return (ok & (u >= 0) & (v >= 0) & (u + v <= 1) & (dist > 0)).any(1)


def test_tooth_in_front_of_the_lips_matches_a_ray_cast(face, regions):
    mesh = face.mesh
    lower = mesh.part == LOWER_TEETH
    for push in (3.0, 8.0, 14.0):
        v = mesh.vertices.copy()
        v[lower, 2] += push
        v[lower, 1] -= 4.0
        res = _count(face, regions, v)
        # independent: a ray from each tooth vertex backwards (-Z) meets front-facing skin of the
        # mouth region, so that skin is behind the tooth
        tri = v[mesh.faces[regions.mouth_triangles]]
        normal_z = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])[:, 2]
        hits = _rays_hit(v[regions.teeth], np.array([0.0, 0.0, -1.0]), tri[normal_z > 0])
        assert res.counts["tooth_out"][0] == int(hits.sum()), push
    assert res.counts["tooth_out"][0] > 10


def test_nose_motion(face, regions):
    for drop, broken in ((NOSE_MM - 0.1, 0), (NOSE_MM + 0.1, len(regions.nose))):
        v = face.mesh.vertices.copy()
        v[regions.nose, 1] -= drop
        assert _count(face, regions, v).counts["nose_moved"][0] == broken


def test_single_rig_targets_keep_the_nose_within_the_limit(face, regions):
    # the documented reason for NOSE_MM: the artist-made targets move the nose up to 2.8 mm
    res = check_frames(face.vertices(np.eye(52)), face.mesh, regions)
    assert 2.5 < res.worst["nose_mm"] < NOSE_MM
    assert not res.counts["nose_moved"].any()


@pytest.fixture(scope="module")
def truth_takes():
    from talkface.corpus import builtin_corpus_dir, load_corpus
    from talkface.corpus.formats import read_c3d

    corpus = load_corpus(builtin_corpus_dir())
    neutral = read_c3d(corpus.spec.truth_folder / "neutral.c3d")
    labels = list(neutral.labels)
    # utt0313 and utt0314 are the demo's sentences; the others a spread of the corpus
    ids = ("utt0313", "utt0314", "utt0006", "utt0150")
    utts = [u for u in corpus.utterances if u.id in ids]
    return [(u.id, u.truth_markers().select(labels)) for u in utts], labels, \
        np.nanmean(neutral.points, axis=0)


def test_blendshape_face_does_not_break_where_the_rbf_face_does(face, regions, truth_takes):
    takes, labels, n0 = truth_takes
    rig = load_face_rig()
    sub = rig.select(labels)
    basis = face.marker_basis(sub)
    dist = skin_distances(face.mesh, sub)
    rbf_broken = 0
    for uid, pts in takes:
        k0, keys = markers_to_keypoints(pts, labels, n0, rig, face.mesh)
        w = solve_weights(basis, keys - k0)
        res = check_frames(face.vertices(w), face.mesh, regions)
        assert not res.broken_frames().any(), (uid, res.frames_per_kind(), res.worst)
        rbf = check_frames(deform_face(face.mesh, sub, k0, keys, distances=dist), face.mesh,
                           regions)
        rbf_broken += int(rbf.broken_frames().sum())
    assert rbf_broken > 0  # the check sees the RBF's breakage on the same motion


def test_hold_unbroken_scales_breaking_frames_just_enough(face, regions):
    from talkface.synthesis.facecheck import HOLD_STEPS, hold_unbroken

    w = np.zeros((4, 52))
    w[0, face.index("jawOpen")] = 0.3                          # whole
    w[1, face.index("mouthClose")] = 1.0                       # lower lip through the upper
    w[2, face.index("mouthFunnel")] = 1.0                      # folds the inner lip
    w[3, [face.index("mouthFunnel"), face.index("mouthRollUpper")]] = 0.8
    before = check_frames(face.vertices(w), face.mesh, regions).broken_frames()
    assert list(before) == [False, True, True, True]
    held, alpha = hold_unbroken(face, w, regions)
    assert alpha[0] == 1.0 and np.array_equal(held[0], w[0])
    assert (alpha[1:] < 1).all() and (alpha[1:] > 0).all()
    assert not check_frames(face.vertices(held), face.mesh, regions).broken_frames().any()
    # as much of the pose as the bisection can keep: a step further breaks it
    step = 0.5 ** HOLD_STEPS
    more = np.minimum(alpha[1:] + step, 1.0)[:, None] * w[1:]
    assert check_frames(face.vertices(more), face.mesh, regions).broken_frames().all()
    np.testing.assert_allclose(held[1:], alpha[1:, None] * w[1:])
