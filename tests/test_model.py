"""The trained-model bundle: training on features, every synthesis method, save/load checks."""

from __future__ import annotations

import json

import numpy as np
import pytest

from talkface.dbn import DBNConfig
from talkface.errors import ModelFormatError, ParameterError
from talkface.features.pipeline import UtteranceFeatures
from talkface.model import TalkingFaceModel, model_document_digest, synthesize, train_model

M = 4  # markers


def _utterance(rng, uid, phones=("sil", "a", "m", "a", "sil")):
    """Random-walk features whose visual side depends on the phone (a learnable relation)."""
    segs, t = [], 0
    for p in phones:
        n = int(rng.integers(6, 12))
        segs.append((p, t, t + n))
        t += n
    T = t
    target = {"sil": 0.0, "a": 3.0, "m": -2.0}
    drive = np.concatenate([np.full(b - a, target[p]) for p, a, b in segs])
    lpcc = rng.normal(size=(T, 15)) * 0.3 + drive[:, None] * 0.5
    lsp = np.sort(rng.uniform(0.1, 3.0, size=(T, 17)), axis=1)
    vdisp = drive[:, None] * rng.uniform(0.5, 1.5, 3 * M)[None] + rng.normal(0, 0.1, (T, 3 * M))
    neutral = rng.normal(size=(M, 3)) * 30
    return UtteranceFeatures(uid, lpcc, lsp, neutral + vdisp.reshape(T, M, 3), neutral, vdisp,
                             np.zeros((T, M), bool), [f"m{i}" for i in range(M)], segs)


@pytest.fixture(scope="module")
def trained():
    rng = np.random.default_rng(5)
    feats = [_utterance(rng, f"u{i}") for i in range(8)]
    cfg = DBNConfig(kind="chmm", n_iter_init=3, n_iter_isolated=3, n_iter_embedded=2)
    model = train_model(feats[:7], cfg, n_components=4, lms_seconds=None, visual_deltas=True)
    return model, feats[7]


def test_every_method_synthesises(trained):
    model, test = trained
    T = test.n_frames
    for kw in ({"trajectory": "spline"}, {"trajectory": "posterior"}, {"trajectory": "mlpg"},
               {"trajectory": "spline", "decoder": "causal"}, {"method": "lsp-map"},
               {"method": "baseline", "segments": test.segments},
               {"method": "baseline-aligned"}):
        r = synthesize(model, test.lpcc, test.lsp, test.phones, **kw)
        assert r.vdisp.shape == (T, 3 * M) and r.markers.shape == (T, M, 3), kw
        assert np.isfinite(r.markers).all()
        np.testing.assert_allclose(r.markers, model.neutral[None] + r.vdisp.reshape(T, M, 3))
    # the DBN has learnt the phone-dependent face: r with the truth is clearly positive
    r = synthesize(model, test.lpcc, test.lsp, test.phones, trajectory="posterior")
    assert np.corrcoef(r.vdisp[:, 0], test.vdisp[:, 0])[0, 1] > 0.5


def test_smoothing_is_a_post_filter_of_the_displacements(trained):
    from talkface.signal import lowpass

    model, test = trained
    raw = synthesize(model, test.lpcc, test.lsp, test.phones, bound=False)
    smooth = synthesize(model, test.lpcc, test.lsp, test.phones, smooth_hz=12.0, bound=False)
    np.testing.assert_allclose(smooth.vdisp, lowpass(raw.vdisp, 12.0))
    # the bound acts after the smoothing, on what the user gets
    np.testing.assert_array_equal(model.plausibility.bound_vrpc(raw.vrpc), raw.vrpc)
    bounded = synthesize(model, test.lpcc, test.lsp, test.phones, smooth_hz=12.0)
    np.testing.assert_array_equal(bounded.vdisp, model.plausibility.enforce(smooth.vdisp)[0])
    np.testing.assert_allclose(smooth.markers, model.neutral[None] + smooth.vdisp.reshape(
        raw.markers.shape))
    np.testing.assert_array_equal(smooth.vrpc, raw.vrpc)
    # less frame-to-frame jitter than the paper's output
    assert np.abs(np.diff(smooth.vdisp, 2, axis=0)).mean() < 0.5 * np.abs(
        np.diff(raw.vdisp, 2, axis=0)).mean()


def test_every_method_stays_inside_the_plausibility_bound(trained):
    """Audio unlike the training speech: wild LPCC and LSP, for every method and trajectory."""
    model, test = trained
    rng = np.random.default_rng(11)
    lpcc = rng.normal(size=test.lpcc.shape) * 20
    lsp = np.sort(rng.uniform(0, 3.1, size=test.lsp.shape), axis=1) * 4
    broke = 0
    for kw in ({"trajectory": "spline"}, {"trajectory": "posterior"}, {"trajectory": "mlpg"},
               {"trajectory": "spline", "decoder": "causal"}, {"method": "lsp-map"},
               {"method": "baseline", "segments": test.segments},
               {"method": "baseline-aligned"}, {"trajectory": "mlpg", "smooth_hz": 12.0}):
        r = synthesize(model, lpcc, lsp, test.phones, **kw)
        assert not model.plausibility.violations(r.vdisp).any(), kw
        np.testing.assert_allclose(r.markers, model.neutral[None] + r.vdisp.reshape(
            r.markers.shape))
        broke += model.plausibility.violations(synthesize(
            model, lpcc, lsp, test.phones, bound=False, **kw).vdisp).sum()
    assert broke > 0  # unbounded, these inputs do leave the training faces


def test_mlpg_needs_delta_model(trained):
    model, test = trained
    plain = TalkingFaceModel(model.dbn, model.transform, model.baseline, model.labels,
                             model.neutral, visual_deltas=False,
                             plausibility=model.plausibility)
    with pytest.raises(ParameterError, match="visual deltas"):
        synthesize(plain, test.lpcc, test.lsp, test.phones, trajectory="mlpg")


def test_save_load_roundtrip_and_tamper(trained, tmp_path):
    model, test = trained
    model.save(tmp_path / "m")
    back = TalkingFaceModel.load(tmp_path / "m")
    a = synthesize(model, test.lpcc, test.lsp, test.phones)
    b = synthesize(back, test.lpcc, test.lsp, test.phones)
    np.testing.assert_array_equal(a.markers, b.markers)
    # the phone bigram of the training labels travels with the model
    assert back.bigram is not None and back.bigram.phones == model.bigram.phones
    np.testing.assert_array_equal(back.bigram.counts, model.bigram.counts)
    assert back.bigram.counts.sum() > 0
    model.save(tmp_path / "m")  # overwriting an existing model folder works
    # a changed byte in a component
    raw = bytearray((tmp_path / "m" / "optical.npz").read_bytes())
    raw[len(raw) // 3] ^= 0x01
    (tmp_path / "m" / "optical.npz").write_bytes(bytes(raw))
    with pytest.raises(ModelFormatError, match="checksum mismatch"):
        TalkingFaceModel.load(tmp_path / "m")
    # another format version
    model.save(tmp_path / "v")
    doc = json.loads((tmp_path / "v" / "model.json").read_text())
    doc["version"] = 99
    (tmp_path / "v" / "model.json").write_text(json.dumps(doc))
    with pytest.raises(ModelFormatError, match="version 99 is not supported"):
        TalkingFaceModel.load(tmp_path / "v")
    doc["version"] = 1  # before the plausibility bound: refused with what to do
    (tmp_path / "v" / "model.json").write_text(json.dumps(doc))
    with pytest.raises(ModelFormatError, match="version 1 has no plausibility bound.*retrain"):
        TalkingFaceModel.load(tmp_path / "v")
    with pytest.raises(ModelFormatError, match="no model.json"):
        TalkingFaceModel.load(tmp_path)
    # a bigram that does not fit the model's phones
    doc["version"] = json.loads((tmp_path / "m" / "model.json").read_text())["version"]
    doc["phone_bigram"]["phones"] = doc["phone_bigram"]["phones"][:-1]
    (tmp_path / "v" / "model.json").write_text(json.dumps(doc))
    with pytest.raises(ModelFormatError, match="model.json was modified"):
        TalkingFaceModel.load(tmp_path / "v")
    doc["document_sha256"] = model_document_digest(doc)  # re-signed: the content check itself
    (tmp_path / "v" / "model.json").write_text(json.dumps(doc))
    with pytest.raises(ModelFormatError, match="phone_bigram"):
        TalkingFaceModel.load(tmp_path / "v")


def test_unknown_phone_is_a_clear_error(trained):
    model, test = trained
    with pytest.raises(Exception, match="AA1"):
        synthesize(model, test.lpcc, test.lsp, ["sil", "AA1", "sil"])


def test_holdout_split():
    from talkface.model import holdout_split

    ids = ["a", "b", "c", "d", "e"]
    assert holdout_split(ids) == (ids, [])
    assert holdout_split(ids, holdout=2) == (["a", "b", "c"], ["d", "e"])
    assert holdout_split(ids, exclude=["b", "e"], holdout=2) == (["a", "c"], ["b", "e", "d"])
    with pytest.raises(ParameterError, match="not in the corpus: x"):
        holdout_split(ids, exclude=["x"])
    for bad in (5, -1):
        with pytest.raises(ParameterError, match="holdout must be between 1 and 4"):
            holdout_split(ids, holdout=bad)


def test_train_from_corpus_keeps_the_held_out_out_and_records_provenance(tmp_path):
    from corpus_helpers import mini_corpus

    from talkface.model import train_from_corpus

    root = mini_corpus(tmp_path / "c", n=3)
    cfg = DBNConfig(n_iter_init=1, n_iter_isolated=1, n_iter_embedded=1)
    run = train_from_corpus(root, cfg, holdout=1, n_components=4, command="talkface train x")
    ids = sorted(p.stem for p in root.glob("utt*.c3d"))
    assert run.train_ids == ids[:2] and run.held_out == ids[2:] and not run.failures
    meta = run.model.meta
    assert meta["training_utterances"] == ids[:2] and run.used_ids == ids[:2]
    assert meta["held_out"] == ids[2:] and meta["command"] == "talkface train x"
    labels = meta["marker_roles"]["labels"]
    assert np.asarray(meta["neutral_face_mm"]).shape == (len(labels), 3)
