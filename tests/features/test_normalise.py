"""The model's front end: CMVN and LSP mean normalisation, recorded in the model and applied."""

from __future__ import annotations

import json

import numpy as np
import pytest

from talkface.errors import ModelFormatError
from talkface.features.normalise import FrontEnd, cmvn


def test_cmvn_moments_and_affine_invariance(rng):
    x = rng.normal(size=(300, 5)) * [1, 2, 3, 4, 5] + [10, -3, 0, 2, 7]
    y = cmvn(x)
    np.testing.assert_allclose(y.mean(0), 0, atol=1e-12)
    np.testing.assert_allclose(y.std(0), 1, atol=1e-12)
    # a per-dimension gain and offset (a channel, another vocal tract's average) disappears
    np.testing.assert_allclose(cmvn(x * [0.5, 3, 1, 2, 9] + [4, 4, -1, 0, 2]), y, atol=1e-10)
    # constant dims (digital silence) give zeros, not NaN
    assert np.array_equal(cmvn(np.ones((10, 3))), np.zeros((10, 3)))
    np.testing.assert_allclose(cmvn(x, variance=False), x - x.mean(0))


def test_front_end_lsp_reference_and_roundtrip(rng):
    lsps = [np.sort(rng.uniform(0.1, 3.0, (50, 4)), axis=1) for _ in range(3)]
    fe = FrontEnd(cmvn=True, lsp_mean=True).fit(lsps)
    np.testing.assert_allclose(fe.lsp_reference, np.vstack(lsps).mean(0))
    out = fe.lsp(lsps[0] + 0.2)  # a shifted voice lands on the training operating point
    np.testing.assert_allclose(out.mean(0), fe.lsp_reference, atol=1e-12)
    back = FrontEnd.from_dict(json.loads(json.dumps(fe.to_dict())))
    assert back == fe and back.name == "cmvn+lsp-mean"
    assert FrontEnd.from_dict(None) == FrontEnd() and FrontEnd().name == "none"
    with pytest.raises(ModelFormatError, match="front_end"):
        FrontEnd.from_dict({"cmvn": True})
    with pytest.raises(ModelFormatError, match="reference"):
        FrontEnd.from_dict({"cmvn": True, "lsp_mean": True})


def test_a_cmvn_model_ignores_a_channel_end_to_end(tmp_path):
    """Trained with the front end, saved, loaded: a constant added to every LPCC and LSP
    frame (a microphone, an average vocal tract) changes nothing; without it, it does."""
    from test_model import _utterance

    from talkface.dbn import DBNConfig
    from talkface.model import TalkingFaceModel, synthesize, train_model

    rng = np.random.default_rng(5)
    feats = [_utterance(rng, f"u{i}") for i in range(8)]
    cfg = DBNConfig(kind="chmm", n_iter_init=3, n_iter_isolated=3, n_iter_embedded=2)
    kw = {"n_components": 4, "lms_seconds": None}
    plain = train_model(feats[:7], cfg, **kw)
    fe = train_model(feats[:7], cfg, front_end=FrontEnd(cmvn=True, lsp_mean=True), **kw)
    fe.save(tmp_path / "m")
    fe = TalkingFaceModel.load(tmp_path / "m")
    assert fe.front_end.name == "cmvn+lsp-mean"
    test = feats[7]
    shift_c, shift_l = rng.normal(size=15) * 2, np.full(17, 0.05)
    for m, same in ((fe, True), (plain, False)):
        a = synthesize(m, test.lpcc, test.lsp, test.phones, trajectory="posterior")
        b = synthesize(m, test.lpcc + shift_c, test.lsp + shift_l, test.phones,
                       trajectory="posterior")
        assert np.allclose(a.vdisp, b.vdisp, atol=1e-8) == same
