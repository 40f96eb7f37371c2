"""Other voices from a recording: re-voicing, noise, a room, perturbed training copies."""

from __future__ import annotations

import numpy as np
import pytest

from talkface.features import perturb

SR = 16000


def _vowel(f0=110.0, seconds=1.5):
    """A pulse train at f0 through two resonators: a steady voiced vowel."""
    from scipy.signal import lfilter

    x = np.zeros(int(seconds * SR))
    x[:: int(SR / f0)] = 1.0
    for f in (700.0, 1200.0):
        r = np.exp(-np.pi * 80 / SR)
        x = lfilter([1 - r], [1, -2 * r * np.cos(2 * np.pi * f / SR), r * r], x)
    return 0.3 * x / np.abs(x).max()


def _f0_autocorr(y):
    """Median F0 by the autocorrelation peak of 40 ms frames (an estimator Praat is not)."""
    n, out = int(0.04 * SR), []
    for a in range(SR // 4, len(y) - n - SR // 4, n):  # skip the edges
        w = y[a:a + n] - y[a:a + n].mean()
        ac = np.correlate(w, w, "full")[n - 1:]
        lo, hi = SR // 400, SR // 60
        out.append(SR / (lo + np.argmax(ac[lo:hi])))
    return float(np.median(out))


def test_revoice_keeps_the_timing_and_moves_the_pitch():
    pytest.importorskip("parselmouth")
    y = _vowel(110.0)
    assert _f0_autocorr(y) == pytest.approx(110.0, rel=0.03)
    for f0 in (80.0, 200.0):
        z = perturb.revoice(y, SR, formant_ratio=1.0, f0_hz=f0)
        assert len(z) == len(y) and np.isfinite(z).all()
        assert _f0_autocorr(z) == pytest.approx(f0, rel=0.05)


def test_revoice_shifts_the_formants():
    pytest.importorskip("parselmouth")
    y = _vowel(110.0)

    def centroid(x):
        spec = np.abs(np.fft.rfft(x * np.hanning(len(x)))) ** 2
        f = np.fft.rfftfreq(len(x), 1 / SR)
        band = f < 3000
        return float((f[band] * spec[band]).sum() / spec[band].sum())

    up = perturb.revoice(y, SR, formant_ratio=1.2, f0_hz=110.0)
    down = perturb.revoice(y, SR, formant_ratio=0.85, f0_hz=110.0)
    assert centroid(up) > 1.08 * centroid(y) > 1.08 * centroid(down)


def test_noise_at_the_asked_snr():
    y = _vowel()
    z = perturb.add_noise(y, 10.0, random_state=3)
    snr = 10 * np.log10(np.mean(y**2) / np.mean((z - y) ** 2))
    assert snr == pytest.approx(10.0, abs=0.2)
    np.testing.assert_array_equal(z, perturb.add_noise(y, 10.0, random_state=3))


def test_room_decays_at_the_asked_rt60():
    h = perturb.room_impulse_response(SR, 0.5, random_state=1)
    late = h[int(0.003 * SR) + 1:]
    edc = np.cumsum(late[::-1] ** 2)[::-1]  # Schroeder backward integration
    db = 10 * np.log10(edc / edc[0])
    t = np.arange(len(db)) / SR
    fit = (db <= -5) & (db >= -25)  # T20 extrapolated to 60 dB
    slope = np.polyfit(t[fit], db[fit], 1)[0]
    assert -60 / slope == pytest.approx(0.5, rel=0.1)
    z = perturb.reverberate(_vowel(), SR, 0.5)
    assert len(z) == len(_vowel())


def test_probe_signals():
    sig = perturb.probe_signals(SR, 0)
    assert set(sig) == {"white-noise", "tone-sweep", "silence", "clipped-shout", "whisper"}
    assert len(sig["silence"]) == 10 * SR and not sig["silence"].any()
    assert np.mean(np.abs(sig["clipped-shout"]) >= 1.0) > 0.05
    assert all(np.abs(y).max() <= 1.0 for y in sig.values())


def test_perturbed_copies_keep_the_face_and_frames(tmp_path):
    pytest.importorskip("parselmouth")
    import soundfile as sf
    from test_model import _utterance

    rng = np.random.default_rng(2)
    f = _utterance(rng, "u0")
    audio = tmp_path / "u0.wav"
    sf.write(audio, _vowel(seconds=f.n_frames / 120), SR)
    kw = {"cache_dir": str(tmp_path / "cache"), "audio": {"u0": audio}}
    a = perturb.perturbed_features([f], 2, 5, **kw)
    assert [g.id for g in a] == ["u0~v0", "u0~v1"]
    for g in a:
        assert g.lpcc.shape == f.lpcc.shape and g.lsp.shape == f.lsp.shape
        assert g.segments == f.segments and g.vdisp is f.vdisp
    assert not np.allclose(a[0].lpcc, a[1].lpcc)
    b = perturb.perturbed_features([f], 2, 5, **kw)  # from the cache
    np.testing.assert_array_equal(a[1].lsp, b[1].lsp)
    c = perturb.perturbed_features([f], 2, 5, cache_dir=None, audio={"u0": audio})
    np.testing.assert_array_equal(a[0].lpcc, c[0].lpcc)  # the cache returns what it computes


def test_revoice_is_seeded():
    pytest.importorskip("parselmouth")
    y = _vowel()
    a = perturb.revoice(y, SR, formant_ratio=1.1, f0_hz=150.0, random_state=4)
    np.testing.assert_array_equal(a, perturb.revoice(y, SR, formant_ratio=1.1, f0_hz=150.0,
                                                     random_state=4))
    assert not np.array_equal(a, perturb.revoice(y, SR, formant_ratio=1.1, f0_hz=150.0,
                                                 random_state=5))



def test_a_perturbed_copy_cached_by_other_feature_code_is_recomputed(tmp_path, monkeypatch):
    pytest.importorskip("parselmouth")
    import soundfile as sf
    from test_model import _utterance

    from talkface.features import pipeline

    f = _utterance(np.random.default_rng(2), "u0")
    audio = tmp_path / "u0.wav"
    sf.write(audio, _vowel(seconds=f.n_frames / 120), SR)
    cache = tmp_path / "cache"
    kw = {"cache_dir": str(cache), "audio": {"u0": audio}}
    perturb.perturbed_features([f], 1, 5, **kw)
    first = sorted(p.name for p in cache.rglob("*.npz"))
    perturb.perturbed_features([f], 1, 5, **kw)
    assert sorted(p.name for p in cache.rglob("*.npz")) == first  # served from the cache
    monkeypatch.setattr(pipeline, "feature_code_digest", lambda root=None: "other code")
    perturb.perturbed_features([f], 1, 5, **kw)
    assert len(list(cache.rglob("*.npz"))) == 2 * len(first)  # recomputed under a new key
