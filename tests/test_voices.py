"""The plausibility guarantee with the shipped model: non-speech, other voices, real recordings.

Every input goes through :func:`talkface.app.animate.animate_file` (the code path of
``talkface animate``) without labels, so the phones are recognised from the audio; every
synthesised frame must lie inside the model's bound, for every method and trajectory the
model supports. The same inputs without the bound break it (the bound is doing the work).
"""

from __future__ import annotations

import shutil
import subprocess

import numpy as np
import pytest
import soundfile as sf
from corpus_helpers import shipped_model_or_skip

from talkface.features.perturb import probe_signals

SR = 16000
RUNS = ({"method": "dbn", "trajectory": "spline"},
        {"method": "dbn", "trajectory": "spline", "smooth_hz": 12.0},
        {"method": "dbn", "trajectory": "posterior"},
        {"method": "lsp-map"}, {"method": "baseline"}, {"method": "baseline-aligned"})


@pytest.fixture(scope="module")
def model():
    return shipped_model_or_skip()


def _check_all_runs(model, path):
    from talkface.app.animate import animate_file

    bound = model.plausibility
    for kw in RUNS:
        res = animate_file(model, path, recognize=True, **kw)
        vdisp = (res.markers - model.neutral[None]).reshape(len(res.markers), -1)
        assert np.isfinite(vdisp).all()
        bad = bound.violations(vdisp)
        assert bad.sum() == 0, (path.name, kw, int(bad.sum()))


@pytest.mark.parametrize("name", sorted(probe_signals(SR)))
def test_non_speech_stays_inside_the_bound(model, name, tmp_path):
    y = probe_signals(SR)[name]
    path = tmp_path / f"{name}.wav"
    sf.write(path, y, SR, subtype="PCM_16")
    _check_all_runs(model, path)


def test_the_bound_is_what_keeps_them_inside(model):
    """Without the bound, the clipped shout leaves the space of training faces (by the LSP map,
    whatever the trajectory); with it, neither the shout nor white noise does. (White noise left
    it too while the spline overshot: 79 % of its frames with the natural cubic spline, 0.4 %
    with the monotone one, docs/synthesis.md.)"""
    from talkface.dbn.recognition import recognize_phones
    from talkface.features.acoustic import acoustic_features, default_n_frames
    from talkface.model import synthesize

    sig = probe_signals(SR)
    for name in ("white-noise", "clipped-shout"):
        y = sig[name]
        ac = acoustic_features(y, SR, n_frames=default_n_frames(len(y), SR))
        segs, _ = recognize_phones(model.dbn, ac["lpcc"], model.bigram)
        phones = [p for p, _, _ in segs]
        kept = synthesize(model, ac["lpcc"], ac["lsp"], phones)
        assert not model.plausibility.violations(kept.vdisp).any(), name
        if name == "clipped-shout":
            raw = synthesize(model, ac["lpcc"], ac["lsp"], phones, bound=False)
            assert model.plausibility.violations(raw.vdisp).mean() > 0.5
            assert kept.bound.pulled > 0


def test_espeak_english_stays_inside_the_bound(model, tmp_path):
    exe = shutil.which("espeak-ng")
    if exe is None:
        pytest.skip("espeak-ng is not installed")
    path = tmp_path / "espeak.wav"
    subprocess.run([exe, "-w", str(path), "The birch canoe slid on the smooth planks. "
                    "Glue the sheet to the dark blue background."], check=True)
    _check_all_runs(model, path)


def test_real_recordings_stay_inside_the_bound(model, realdata_dir):
    files = sorted((realdata_dir / "speech").glob("*.wav"))
    assert files
    for path in files:
        _check_all_runs(model, path)
