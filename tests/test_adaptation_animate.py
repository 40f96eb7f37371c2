"""``--adapt fmllr`` through animate's code path: every input gives a finite face inside the
bound (silence, noise, 0.2 s of speech, a tone), the option composes with every method, and the
parts that do not read the audio chain are unchanged by it."""

from __future__ import annotations

import numpy as np
import pytest
import soundfile as sf
from corpus_helpers import REPO, shipped_model_or_skip

from talkface.features.perturb import probe_signals

MODEL = REPO / "data" / "models" / "chmm-3x3-a1"
SR = 16000


@pytest.fixture(scope="module")
def model():
    return shipped_model_or_skip()


def _inputs(rng):
    probes = probe_signals(SR, 3)
    t = np.arange(int(0.2 * SR)) / SR
    short = 0.3 * np.sin(2 * np.pi * 180 * t) * np.sin(np.pi * t / 0.2)  # 0.2 s
    return {"silence": probes["silence"], "white-noise": probes["white-noise"],
            "tone-sweep": probes["tone-sweep"], "short-0.2s": short,
            "silence-0.2s": np.zeros(int(0.2 * SR))}


@pytest.mark.parametrize("phones", ["auto", "loop"])
def test_no_input_aborts_or_gives_nan(model, tmp_path, rng, phones):
    from talkface.app.animate import animate_file

    for name, y in _inputs(rng).items():
        path = tmp_path / f"{name}.wav"
        sf.write(path, y, SR, subtype="PCM_16")
        for kw in ({"trajectory": "spline"}, {"trajectory": "posterior"},
                   {"method": "baseline-aligned"}):
            res = animate_file(model, path, recognize=True, phones=phones, adapt="fmllr", **kw)
            vdisp = (res.markers - model.neutral[None]).reshape(len(res.markers), -1)
            assert np.isfinite(vdisp).all(), (name, kw)
            assert model.plausibility.violations(vdisp).sum() == 0, (name, kw)


def test_synthesize_adapts_what_reads_the_audio_chain_only(model, rng):
    from talkface.model import synthesize

    phones = [model.phones[0], model.phones[4], model.phones[7], model.phones[0]]
    T = 240
    lpcc = rng.normal(size=(T, model.dbn.dims[0])) * 0.3 + 0.1
    from talkface.features.acoustic import acoustic_features

    y = 0.1 * rng.normal(size=2 * SR)
    lsp = acoustic_features(y, SR, n_frames=T)["lsp"]
    plain = synthesize(model, lpcc, lsp, phones)
    adapted = synthesize(model, lpcc, lsp, phones, adapt="fmllr")
    assert plain.adaptation is None and adapted.adaptation.mode == "full"
    # the decode is over the transformed LPCC: its path is that of the adapted features
    dec = model.dbn.decode_audio_only(adapted.adaptation.features, phones)
    np.testing.assert_array_equal(dec.joint_state, adapted.decode.joint_state)
    for kw in ({"method": "lsp-map"}, {"method": "baseline", "segments": [
            (phones[0], 0, 60), (phones[1], 60, 120), (phones[2], 120, 180),
            (phones[3], 180, 240)]}):
        a = synthesize(model, lpcc, lsp, phones, adapt="fmllr", **kw)
        b = synthesize(model, lpcc, lsp, phones, **kw)
        assert a.adaptation is None
        np.testing.assert_array_equal(a.vdisp, b.vdisp)
    with pytest.raises(Exception, match="adapt must be one of"):
        synthesize(model, lpcc, lsp, phones, adapt="mllr")


def test_cli_adapt_option(model, tmp_path):
    import csv
    import subprocess
    import sys

    from talkface.features.perturb import probe_signals as probes

    wav = tmp_path / "whisper.wav"
    sf.write(wav, probes(SR, 5)["whisper"], SR, subtype="PCM_16")

    def run(*args):
        return subprocess.run([sys.executable, "-m", "talkface.cli", "animate", str(wav),
                               "--model", str(MODEL), *args], capture_output=True, text=True)

    r = run("--csv", str(tmp_path / "m.csv"), "--adapt", "fmllr", "--phones", "loop")
    assert r.returncode == 0, r.stderr
    with open(tmp_path / "m.csv", newline="") as fh:
        rows = list(csv.reader(fh))
    values = np.array([[float(v) for v in row[1:]] for row in rows[1:]])
    assert values.shape[0] > 100 and np.isfinite(values).all()
    r = run("--csv", str(tmp_path / "n.csv"), "--adapt", "mllr")
    assert r.returncode == 2 and "--adapt" in r.stderr and "Traceback" not in r.stderr
    assert not (tmp_path / "n.csv").exists()


def test_animate_defaults_agree():
    """The CLI's --adapt default is animate_file's (the CLI spells it out to start fast)."""
    import inspect

    from talkface.app import animate
    from talkface.app.cli import build_parser

    args = build_parser().parse_args(["animate", "x.wav", "--model", "m", "--csv", "x.csv"])
    assert args.adapt == animate.DEFAULT_ADAPT
    assert inspect.signature(animate.animate_file).parameters["adapt"].default == \
        animate.DEFAULT_ADAPT
