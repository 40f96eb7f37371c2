"""Acoustic features: framing, LPC, LSP, LPCC (paper Sec. 2.1), tested on invariants.

Oracles: scipy's Toeplitz solver for Levinson-Durbin, numpy's polynomial roots for the LSFs,
the FFT cepstrum of the LPC log-spectrum for the LPCC, SPTK (pysptk) for the conventions.
"""

from __future__ import annotations

from fractions import Fraction

import librosa
import numpy as np
import pysptk
import pytest
import scipy.linalg
import scipy.signal
import soundfile as sf

from talkface.errors import ParameterError
from talkface.features.acoustic import (
    AcousticConfig,
    acoustic_features,
    acoustic_features_reference,
    autocorrelation,
    default_n_frames,
    delta,
    frame_centres,
    frame_signal,
    levinson_durbin,
    lpc2lpcc,
    lpc2lsp,
    lsp2lpc,
    regularise_autocorrelation,
    window_length,
)

CFG = AcousticConfig()


def _stable_ar(order: int, rng: np.random.Generator, r_max: float = 0.95) -> np.ndarray:
    """[1, a_1..a_p] of a random minimum-phase A(z): conjugate pole pairs (+ one real pole)."""
    roots = []
    for _ in range(order // 2):
        r, th = rng.uniform(0.3, r_max), rng.uniform(0.05, np.pi - 0.05)
        roots += [r * np.exp(1j * th), r * np.exp(-1j * th)]
    if order % 2:
        roots.append(rng.uniform(-0.9, 0.9))
    return np.real(np.poly(roots))


def _speech_lpc(fixtures_dir, name: str = "arctic_a0007.wav") -> np.ndarray:
    """(T, 17) SPTK-layout LPC [K, a] of every frame of a real recording (fast path)."""
    y, sr = sf.read(fixtures_dir / "arctic" / name)
    n = default_n_frames(len(y), sr)
    length = window_length(sr, CFG.window_s)
    win = scipy.signal.get_window("hamming", length, fftbins=False)
    pre = np.append(y[0], y[1:] - CFG.preemphasis * y[:-1])
    frames = frame_signal(pre, frame_centres(n, sr), length) * win
    r = regularise_autocorrelation(autocorrelation(frames, CFG.lpc_order), win, CFG)
    a, err = levinson_durbin(r)
    return np.concatenate([np.sqrt(err)[:, None], a[:, 1:]], axis=1)


@pytest.fixture(scope="module")
def speech_lpc(fixtures_dir) -> np.ndarray:
    return _speech_lpc(fixtures_dir)


# --- framing ---------------------------------------------------------------------------------


@pytest.mark.parametrize(("sr", "hop"), [(44100, Fraction(735, 2)), (16000, Fraction(400, 3))])
def test_frame_centres_are_exact_and_never_drift(sr, hop):
    k = np.arange(120 * 600)  # ten minutes: accumulating a float hop would drift by now
    expected = np.array([int(i * hop + Fraction(1, 2)) for i in k])
    centres = frame_centres(len(k), sr, 120.0)
    np.testing.assert_array_equal(centres, expected)
    assert np.all(np.abs(centres - k * sr / 120.0) <= 0.5)


def test_frame_centres_non_integer_rate_match_integer_path():
    np.testing.assert_array_equal(frame_centres(500, 44100.0, 120.0),
                                  frame_centres(500, 44100.5 - 0.5, 120.0))
    c = frame_centres(50, 22050.5, 120.0)
    assert np.array_equal(c, [int(Fraction(i) * Fraction(44101, 240) + Fraction(1, 2))
                              for i in range(50)])


@pytest.mark.parametrize("sr", [44100, 16000])
def test_frames_are_centred_on_their_sample_and_zero_padded(sr):
    ramp = np.arange(1.0, sr + 1.0)  # sample n holds n + 1, so a zero means padding
    n = default_n_frames(len(ramp), sr)
    length = window_length(sr, 0.025)
    assert length % 2 == 1
    frames = frame_signal(ramp, frame_centres(n + 3, sr), length)
    centres = frame_centres(n + 3, sr)
    inside = centres < len(ramp)  # t = 1 s is sample sr, one past the last sample
    assert inside.sum() == n - 1
    np.testing.assert_array_equal(frames[inside, length // 2], centres[inside] + 1.0)
    assert np.all(frames[0, : length // 2] == 0) and frames[0, length // 2] == 1.0
    assert np.all(frames[-1, length // 2 :] == 0)  # the frames past the end see zeros


def test_default_frame_count_and_marker_count():
    assert default_n_frames(110250, 44100) == 301  # 2.5 s: t = 0 .. 2.5 s inclusive
    assert default_n_frames(110249, 44100) == 300
    assert default_n_frames(0, 16000) == 1
    y = np.random.default_rng(0).standard_normal(44100) * 0.1
    assert acoustic_features(y, 44100)["lsp"].shape == (121, 17)
    long = acoustic_features(y, 44100, n_frames=130)
    assert long["lsp"].shape == (130, 17) and long["lpcc"].shape == (130, 15)
    np.testing.assert_allclose(long["lpcc"][:110], acoustic_features(y, 44100)["lpcc"][:110])


# --- Levinson-Durbin -------------------------------------------------------------------------


def test_levinson_matches_scipy_toeplitz_solver(rng):
    frames = rng.standard_normal((200, 401)) * rng.uniform(1e-4, 1.0, (200, 1))
    frames = scipy.signal.lfilter([1.0], _stable_ar(8, rng), frames, axis=1)
    r = regularise_autocorrelation(autocorrelation(frames, 16), np.ones(401), CFG)
    a, err = levinson_durbin(r)
    for t in range(len(r)):
        sol = scipy.linalg.solve_toeplitz(r[t, :-1], -r[t, 1:])
        np.testing.assert_allclose(a[t, 1:], sol, rtol=1e-7, atol=1e-9)
        assert err[t] == pytest.approx(r[t, 0] + sol @ r[t, 1:], rel=1e-9)
    assert np.all(a[:, 0] == 1.0) and np.all(err > 0)


def test_autocorrelation_matches_numpy(rng):
    x = rng.standard_normal((5, 300))
    r = autocorrelation(x, 16)
    for t in range(5):
        np.testing.assert_allclose(r[t], np.correlate(x[t], x[t], "full")[299:316], rtol=1e-12)


@pytest.mark.parametrize("order", [4, 7, 10, 16])
def test_lpc_recovers_a_synthetic_ar_process(order, rng):
    a_true = _stable_ar(order, rng, r_max=0.9)
    x = scipy.signal.lfilter([1.0], a_true, rng.standard_normal(200_000))
    win = scipy.signal.get_window("hamming", len(x), fftbins=False)
    r = regularise_autocorrelation(autocorrelation((x * win)[None], order), win, CFG)
    a, err = levinson_durbin(r)
    np.testing.assert_allclose(a[0], a_true, atol=0.03)
    # the prediction error power is the unit innovation variance seen through the window
    assert err[0] / np.sum(win**2) == pytest.approx(1.0, rel=0.03)
    # librosa's LPC (Burg's method, not autocorrelation) agrees on so long a signal
    np.testing.assert_allclose(librosa.lpc(x, order=order), a[0], atol=0.03)


# --- LSP ---------------------------------------------------------------------------------------


def _lsf_oracle(a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Angles in (0, pi) of the roots of P and Q by numpy's companion-matrix roots."""
    ext = np.append(a, 0.0)
    angles = []
    for poly in (ext + ext[::-1], ext - ext[::-1]):
        w = np.angle(np.roots(poly))
        angles.append(np.sort(w[(w > 1e-9) & (w < np.pi - 1e-9)]))
    return angles[0], angles[1]


def test_lsf_are_ordered_interlaced_and_on_the_unit_circle(speech_lpc, rng):
    synth = np.array([np.append(1.0, _stable_ar(16, rng)[1:]) for _ in range(300)])
    for lpc in (speech_lpc, synth):
        lsp = lpc2lsp(lpc)
        w = lsp[:, 1:]
        assert np.all(np.diff(w, axis=1) > 0) and np.all(w > 0) and np.all(w < np.pi)
        np.testing.assert_array_equal(lsp[:, 0], lpc[:, 0])
        for t in range(0, len(lpc), 7):
            a = np.append(1.0, lpc[t, 1:])
            p_roots, q_roots = _lsf_oracle(a)
            # odd LSFs are the roots of P, even ones those of Q: interlaced by construction
            np.testing.assert_allclose(w[t, 0::2], p_roots, atol=1e-6)
            np.testing.assert_allclose(w[t, 1::2], q_roots, atol=1e-6)


@pytest.mark.parametrize("order", [2, 5, 9, 16])
def test_lpc_lsp_lpc_round_trip(order, rng):
    lpc = np.array([np.append(rng.uniform(0.1, 2.0), _stable_ar(order, rng)[1:])
                    for _ in range(200)])
    back = lsp2lpc(lpc2lsp(lpc))
    np.testing.assert_allclose(back, lpc, rtol=0, atol=1e-8)


def test_round_trip_on_real_speech(speech_lpc):
    np.testing.assert_allclose(lsp2lpc(lpc2lsp(speech_lpc)), speech_lpc, rtol=0, atol=1e-8)


def test_lsp_matches_pysptk_defaults(speech_lpc):
    lsp = lpc2lsp(speech_lpc)
    sptk = np.array([pysptk.lpc2lsp(row) for row in speech_lpc])
    np.testing.assert_array_equal(lsp[:, 0], sptk[:, 0])
    # SPTK refines each root with only 4 bisection steps: agreement to its precision
    np.testing.assert_allclose(lsp[:, 1:], sptk[:, 1:], atol=1e-3)
    np.testing.assert_allclose(lsp2lpc(lsp), np.array([pysptk.lsp2lpc(r) for r in lsp]),
                               atol=1e-10)


def test_lpc2lsp_rejects_non_minimum_phase():
    a = np.real(np.poly([1.2, 0.5]))  # a root outside the unit circle
    with pytest.raises(ParameterError, match="not minimum phase"):
        lpc2lsp(np.append(1.0, a[1:]))


# --- LPCC --------------------------------------------------------------------------------------


def test_lpcc_matches_sptk_and_the_fft_cepstrum(speech_lpc):
    c = lpc2lpcc(speech_lpc, 15)
    sptk = np.array([pysptk.lpc2c(row, 15)[1:] for row in speech_lpc])
    np.testing.assert_allclose(c, sptk, rtol=1e-10, atol=1e-12)
    n_fft = 8192
    spectrum = np.fft.rfft(np.concatenate([np.ones((len(c), 1)), speech_lpc[:, 1:]], 1), n_fft)
    log_mag = np.log(speech_lpc[:, :1]) - np.log(np.abs(spectrum))
    # minimum phase: the complex cepstrum is twice the real cepstrum for n >= 1
    fft_ceps = 2.0 * np.fft.irfft(log_mag, n_fft)[:, 1:16]
    np.testing.assert_allclose(c, fft_ceps, atol=1e-8)


def test_lpcc_beyond_the_lpc_order():
    lpc = np.array([1.0, -0.9])  # A(z) = 1 - 0.9 z^-1: c_n = 0.9^n / n
    n = np.arange(1, 21)
    np.testing.assert_allclose(lpc2lpcc(lpc, 20), 0.9**n / n, rtol=1e-12)


# --- the extractor -----------------------------------------------------------------------------


@pytest.mark.parametrize("sr", [44100, 16000])
def test_zero_and_silent_input_give_finite_features(sr):
    for y in (np.zeros(sr), np.full(sr, 1e-12), np.zeros(0)):
        f = acoustic_features(y, sr, config=AcousticConfig(deltas=True, log_energy=True))
        assert all(np.all(np.isfinite(v)) for v in f.values())
        assert np.all(np.diff(f["lsp"][:, 1:], axis=1) > 0)
    z = acoustic_features(np.zeros(sr), sr)
    # an all-zero frame is the noise floor: A(z) = 1, flat cepstrum, gain floor
    np.testing.assert_allclose(z["lpcc"], 0.0, atol=1e-12)
    win = scipy.signal.get_window("hamming", window_length(sr, 0.025), fftbins=False)
    np.testing.assert_allclose(z["lsp"][:, 0], CFG.noise_floor * np.sqrt(np.sum(win**2)))
    np.testing.assert_allclose(z["lsp"][0, 1:], np.pi * np.arange(1, 17) / 17, atol=1e-12)


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_float32_and_float64_input(dtype, fixtures_dir):
    y, sr = sf.read(fixtures_dir / "arctic" / "arctic_a0009.wav", dtype="float64")
    ref = acoustic_features(y, sr)
    got = acoustic_features(y.astype(dtype), sr)
    assert got["lsp"].dtype == np.float64 and got["lpcc"].dtype == np.float64
    tol = 0 if dtype == np.float64 else 1e-3
    np.testing.assert_allclose(got["lsp"][:, 1:], ref["lsp"][:, 1:], atol=tol)
    np.testing.assert_allclose(got["lpcc"], ref["lpcc"], atol=tol * 10)


@pytest.mark.parametrize("name", ["arctic_a0007.wav", "arctic_a0009.wav"])
def test_real_arctic_speech_gives_sane_features(name, fixtures_dir):
    y, sr = sf.read(fixtures_dir / "arctic" / name)
    f = acoustic_features(y, sr, config=AcousticConfig(deltas=True, log_energy=True))
    t = default_n_frames(len(y), sr)
    assert f["lsp"].shape == (t, 17) and f["lpcc"].shape == (t, 15)
    assert f["lpcc_delta"].shape == (t, 15) and f["log_energy"].shape == (t, 1)
    assert all(np.all(np.isfinite(v)) for v in f.values())
    w = f["lsp"][:, 1:]
    assert np.all(np.diff(w, axis=1) > 0) and np.all((w > 0) & (w < np.pi))
    # speech and pauses: tens of dB of level range, and a changing spectral envelope
    assert np.ptp(f["log_energy"]) > np.log(10.0**4)
    assert np.all(f["lpcc"].std(axis=0) > 0.05)


def test_fast_path_matches_the_frame_by_frame_reference(fixtures_dir):
    y, sr = sf.read(fixtures_dir / "arctic" / "arctic_a0009.wav")
    cfg = AcousticConfig(deltas=True, log_energy=True)
    fast, ref = acoustic_features(y, sr, config=cfg), acoustic_features_reference(y, sr, config=cfg)
    assert fast.keys() == ref.keys()
    np.testing.assert_allclose(fast["lsp"][:, 0], ref["lsp"][:, 0], rtol=1e-9)
    np.testing.assert_allclose(fast["lsp"][:, 1:], ref["lsp"][:, 1:], atol=1e-3)
    np.testing.assert_allclose(fast["lpcc"], ref["lpcc"], rtol=1e-7, atol=1e-9)
    np.testing.assert_allclose(fast["log_energy"], ref["log_energy"], rtol=1e-12)


def _speech(which: str, fixtures_dir) -> tuple[np.ndarray, int]:
    if which == "builtin":  # synthetic talker, 44.1 kHz
        from corpus_helpers import builtin_or_skip

        y, sr = sf.read(builtin_or_skip() / "utt0007.flac")
    elif which == "arctic-noisy":  # real talker, 16 kHz, white noise at 10 dB SNR
        y, sr = sf.read(fixtures_dir / "arctic" / "arctic_a0007.wav")
        noise = np.random.default_rng(7).normal(size=len(y))
        y = y + noise * np.sqrt(np.mean(y**2) / 10.0)
    else:  # real talker, resampled to 8 kHz
        y, sr = sf.read(fixtures_dir / "arctic" / "arctic_a0009.wav")
        y, sr = scipy.signal.resample_poly(y, 1, 2), sr // 2
    return y, sr


@pytest.mark.parametrize("which", ["builtin", "arctic-noisy", "arctic-8k"])
def test_batched_path_matches_an_exact_frame_by_frame_oracle(which, fixtures_dir):
    """Framing, autocorrelation, Levinson, LSP roots and cepstra over all frames at once give
    the numbers of a first-principles frame-by-frame computation to 1e-10."""
    from oracles import acoustic_features_exact

    from talkface.features.acoustic import _prepare, autocorrelation, regularise_autocorrelation

    y, sr = _speech(which, fixtures_dir)
    cfg = AcousticConfig()
    fast, exact = acoustic_features(y, sr, config=cfg), acoustic_features_exact(y, sr, cfg)
    assert fast["lsp"].shape == exact["lsp"].shape
    # Two correct float64 computations of one frame differ by up to about cond(R) * eps (the
    # rounding of the autocorrelation alone moves the LPC that much): 1e-10 holds wherever
    # cond(R) <= 1e6 (every frame of the real speech; most of the synthetic voice, whose
    # sharpest frames reach 1.2e7), and cond(R) * eps elsewhere.
    _, frames, window, _ = _prepare(y, sr, None, cfg)
    r = regularise_autocorrelation(autocorrelation(frames, cfg.lpc_order), window, cfg)
    cond = np.array([np.linalg.cond(scipy.linalg.toeplitz(row[:-1])) for row in r])
    tol = np.maximum(1e-10, cond * np.finfo(float).eps)[:, None]
    if which != "builtin":
        assert np.all(cond <= 1e6)
    assert np.mean(cond <= 1e6) > 0.8
    assert np.all(np.abs(fast["lsp"][:, :1] / exact["lsp"][:, :1] - 1) <= tol)
    assert np.all(np.abs(fast["lsp"][:, 1:] - exact["lsp"][:, 1:]) <= tol)
    assert np.all(np.abs(fast["lpcc"] - exact["lpcc"]) <= tol)


@pytest.mark.parametrize("which", ["builtin", "arctic-noisy", "arctic-8k", "short", "long-T"])
def test_framed_autocorrelation_equals_the_autocorrelation_of_the_frames(which, fixtures_dir):
    """acoustic_features correlates each frame in a reused buffer instead of building the (T, L)
    frames: the same numbers bit for bit as autocorrelation() of the pre-emphasised,
    windowed frames that numpy builds here (frame_signal of the pre-emphasised signal times
    the window), at 44.1, 16 and 8 kHz, for a signal shorter than one window and for frames
    past the end of the signal."""
    from talkface.features.acoustic import _framed_autocorrelation_kernel

    n_frames = None
    if which in ("short", "long-T"):
        y, sr = sf.read(fixtures_dir / "arctic" / "arctic_a0009.wav")
        y, n_frames = (y[:300], 5) if which == "short" else (y[:8000], 90)
    else:
        y, sr = _speech(which, fixtures_dir)
    cfg = AcousticConfig()
    n = n_frames or default_n_frames(len(y), sr)
    centres = frame_centres(n, sr)
    length = window_length(sr, cfg.window_s)
    win = scipy.signal.get_window("hamming", length, fftbins=False)
    pre = np.append(y[0], y[1:] - cfg.preemphasis * y[:-1])
    frames = frame_signal(pre, centres, length) * win
    want = autocorrelation(frames, cfg.lpc_order)
    got = _framed_autocorrelation_kernel(pre, centres, win, cfg.lpc_order)
    assert got.shape == (n, cfg.lpc_order + 1) and np.array_equal(got, want)
    assert want[:, 0].max() > 0 and (which != "long-T" or np.all(want[-5:] == 0))
    feats = acoustic_features(y, sr, n_frames=n_frames, config=cfg)
    r = regularise_autocorrelation(want, win, cfg)
    a, err = levinson_durbin(r)
    np.testing.assert_array_equal(feats["lsp"][:, 0], np.sqrt(np.abs(err)))


def test_analysis_rate_resamples_but_keeps_the_frame_times(fixtures_dir):
    y, sr = sf.read(fixtures_dir / "arctic" / "arctic_a0009.wav")
    import soxr

    y44 = soxr.resample(y, sr, 44100)
    native = acoustic_features(y, sr)
    via = acoustic_features(y44, 44100, n_frames=len(native["lsp"]),
                            config=AcousticConfig(analysis_sr=16000))
    assert via["lsp"].shape == native["lsp"].shape
    voiced = native["lsp"][:, 0] > np.median(native["lsp"][:, 0])
    err = np.abs(via["lsp"][voiced, 1:] - native["lsp"][voiced, 1:])
    assert np.median(err) < 0.02


def test_delta_of_a_ramp_is_its_slope():
    x = np.outer(np.arange(20.0), [1.0, -2.0])
    np.testing.assert_allclose(delta(x)[2:-2], np.tile([1.0, -2.0], (16, 1)))


@pytest.mark.parametrize(
    ("y", "match"),
    [(np.zeros((10, 2)), "shape"), (np.array([0.0, np.nan]), "NaN"),
     (np.array(["a"]), "dtype")],
)
def test_bad_signal_is_a_parameter_error(y, match):
    with pytest.raises(ParameterError, match=match):
        acoustic_features(y, 16000)


@pytest.mark.parametrize(
    "kwargs",
    [{"frame_rate": 0}, {"lpc_order": 0}, {"n_lpcc": 2.5}, {"preemphasis": 1.0},
     {"window": "no-such-window"}, {"analysis_sr": -1}, {"noise_floor": 0.0}],
)
def test_bad_config_is_a_parameter_error(kwargs):
    with pytest.raises(ParameterError):
        AcousticConfig(**kwargs)


def test_bad_sr_and_frame_count():
    with pytest.raises(ParameterError, match="sr"):
        acoustic_features(np.zeros(10), 0)
    with pytest.raises(ParameterError, match="n_frames"):
        acoustic_features(np.zeros(10), 16000, n_frames=0)


def test_root_search_grid_refines_where_roots_crowd(speech_lpc):
    # 4 cells on (0, pi) hold several LSFs each: only the automatic refinement finds them
    np.testing.assert_allclose(lpc2lsp(speech_lpc, n_grid=4), lpc2lsp(speech_lpc), atol=1e-12)
    w = np.concatenate([[0.100, 0.1004, 0.1008], np.linspace(0.3, 3.0, 13)])
    lsp = np.append(1.0, w)
    np.testing.assert_allclose(lpc2lsp(lsp2lpc(lsp)), lsp, atol=1e-7)


def test_a_singular_frame_falls_back_to_stronger_correction():
    from talkface.features.acoustic import _lpc_and_lsp

    r = np.vstack([np.ones(17), np.append(1.0, np.zeros(16))])  # DC: rank one, not invertible
    with np.errstate(divide="ignore", invalid="ignore"):
        lpc, lsp = _lpc_and_lsp(r)
    assert np.all(np.isfinite(lpc)) and np.all(np.isfinite(lsp))
    assert np.all(np.diff(lsp[:, 1:], axis=1) > 0)
    np.testing.assert_array_equal(lpc[1], np.append(1.0, np.zeros(16)))
