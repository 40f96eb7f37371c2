"""The face in silence, with the shipped model: the ARKit weights at rest and the spline.

Two defects seen by users: NoseSneerLeft/Right near 1 in silence in the ARKit exports (the
solver before its lasso term: the two sneers move the upper-lip marker 0.5 mm sideways in
opposite directions, so together they were an almost free nudge that marker noise and the
silence's offset drove to 1), and the spline opening the lips to 22 mm in the leading silence
of utt0313 where every decoded state there gives at most 12 mm (the natural cubic spline
overshooting beside short segments; docs/synthesis.md).
"""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest
from corpus_helpers import REPO, builtin_or_skip, shipped_model_or_skip

MODEL = REPO / "data" / "models" / "chmm-3x3-a1"
ARCTIC = REPO / "tests" / "fixtures" / "arctic" / "arctic_a0009.wav"
#: shapes whose motion is away from the mouth and jaw: speech markers should never drive them
AWAY_FROM_THE_MOUTH = ("eye", "brow", "noseSneer")


@pytest.fixture(scope="module")
def model():
    return shipped_model_or_skip()


@pytest.fixture(scope="module")
def drive(model):
    from talkface.app.animate import drive_face
    from talkface.synthesis.blendshapes import load_blendshape_face
    from talkface.synthesis.mesh import load_face_mesh, load_face_rig

    mesh = load_face_mesh()
    face = drive_face(model, load_face_rig(n_vertices=len(mesh.vertices)), mesh)
    bface = load_blendshape_face(mesh=mesh)
    return face, bface, bface.marker_basis(face.rig)


def test_the_rest_face_and_rest_with_marker_noise_give_near_zero_weights(model, drive, rng):
    """The model's neutral face is all zeros; with 0.15 mm of marker jitter (about the cleaned
    markers' error against their truth, README) every weight stays under 0.1. Without the
    lasso the two sneers went to 0.5-1 on the same jitter."""
    from talkface.app.animate import arkit_weights

    face, bface, _ = drive
    k0, k = face.keypoints(model.neutral[None])
    assert np.abs(arkit_weights(face, k0, k)[1]).max() < 1e-12
    noisy = model.neutral[None] + rng.normal(scale=0.15, size=(240,) + model.neutral.shape)
    k0, k = face.keypoints(noisy)
    w = arkit_weights(face, k0, k)[1]
    assert w.max() < 0.1, bface.names[int(w.max(0).argmax())]


def test_a_mouth_open_face_is_jaw_open(model, drive):
    """The rig's own face at jawOpen 0.5, seen through the marker points, is jawOpen 0.5 in
    every frame, the first included."""
    from talkface.synthesis.blendshapes import solve_weights

    _, bface, basis = drive
    jaw = bface.index("jawOpen")
    d = np.repeat(basis[jaw][None] * 0.5, 3, axis=0)
    w = solve_weights(basis, d, names=bface.names)
    assert np.abs(w[:, jaw] - 0.5).max() < 0.01 and np.delete(w, jaw, axis=1).max() < 0.01


def test_leading_silence_of_a_real_voice_moves_nothing_away_from_the_mouth(tmp_path, model,
                                                                             drive):
    """ARCTIC a0009 (a voice the model never heard), read back from its Live Link Face CSV:
    in the leading silence the nose, brows and eyes stay at rest; over the speech jawOpen
    follows the chin down. (The mouth itself is not at rest there: the model's silence states
    hold the lips about 10 mm apart, as the built-in corpus's silences do.)"""
    from talkface.app.animate import animate_file

    face, bface, _ = drive
    out = tmp_path / "a.csv"
    res = animate_file(model, ARCTIC, labels_path=ARCTIC.with_name("arctic_a0009_phone.lab"),
                       arkit_csv=out, smooth_hz=12.0)
    first, start, end = res.segments[0]
    assert first == "sil" and end > 10
    with open(out, newline="") as fh:
        rows = list(csv.reader(fh))
    header, body = rows[0], rows[1:]
    seconds = np.array([sum(float(x) * s for x, s in zip(r[0].split(":")[:3], (3600, 60, 1),
                                                         strict=True))
                        + float(r[0].split(":")[3]) / 60 for r in body])
    values = np.array([[float(x) for x in r[2:54]] for r in body])
    quiet = seconds < (end - 6) / 120  # the silence, clear of the filters' reach into speech
    assert quiet.sum() >= 4
    away = [i for i, n in enumerate(header[2:54])
            if n[:1].lower() + n[1:] in bface.names
            and (n[:1].lower() + n[1:]).startswith(AWAY_FROM_THE_MOUTH)]
    assert {"NoseSneerLeft", "NoseSneerRight"} <= {header[2 + i] for i in away}
    assert values[quiet][:, away].max() < 0.05
    # speech drives the jaw: jawOpen against the chin marker's lowering (mesh frame, Y up)
    k0, k = face.keypoints(res.markers)
    chin_down = -(k - k0[None])[:, face.points.index("CH"), 1]
    jaw = res.weights[:, bface.index("jawOpen")]
    assert jaw.max() > 0.15 and np.corrcoef(jaw, chin_down)[0, 1] > 0.7


def test_the_spline_stays_within_the_decoded_states_in_leading_silence(model):
    """utt0313 (held out): over the leading silence the spline's lip opening is no wider than
    the widest decoded state there (the recording: 4 mm, the states: 12 mm, the natural spline:
    22 mm); on every held-out sentence each frame's V_rpc lies between the means of the two
    decoded states whose knots surround it."""
    from talkface.corpus import load_corpus
    from talkface.evaluation.lips import lip_curves
    from talkface.features.pipeline import corpus_features
    from talkface.model import synthesize
    from talkface.synthesis.inversion import markers_from_vrpc, segment_knots

    corpus = load_corpus(builtin_or_skip())
    held = json.loads((MODEL / "model.json").read_text())["meta"]["held_out"]
    feats, _, _ = corpus_features(corpus, ids=held)
    dbn, k = model.dbn, model.transform.n_components
    roles = corpus.spec.roles
    for uid in held:
        f = feats[uid]
        res = synthesize(model, f.lpcc, f.lsp, f.phones, bound=False)
        dec = res.decode
        states = dbn.means_v[dbn.phone_ids(f.phones)[dec.phone_index], dec.visual_state][:, :k]
        times, values = segment_knots(dec.phone_index, dec.visual_state, states)
        frames = np.arange(len(states))
        right = np.clip(np.searchsorted(times, frames, side="right"), 1, len(times) - 1)
        lo = np.minimum(values[right - 1], values[right])
        hi = np.maximum(values[right - 1], values[right])
        outside = np.maximum(res.vrpc - hi, lo - res.vrpc).max()
        assert outside <= 1e-9, f"{uid}: V_rpc {outside:.2f} outside its states' means"
        if uid == "utt0313":
            _, held_states = markers_from_vrpc(model.transform, model.front_end.lsp(f.lsp),
                                               states, model.neutral)
            silence = slice(0, f.segments[0][2])
            assert f.segments[0][0] == "sil"
            opening = lip_curves(res.markers, model.labels, roles)[1][silence]
            widest = lip_curves(held_states, model.labels, roles)[1][silence].max()
            assert opening.max() <= widest + 0.5, f"{opening.max():.1f} mm > {widest:.1f} mm"
