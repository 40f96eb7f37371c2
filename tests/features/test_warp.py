"""The LSP frequency warp (VTLN): its closed form, the re-derived LPCC, the Jacobian and the
maximum-likelihood choice of the warp factor against a model."""

from __future__ import annotations

import json

import numpy as np
import pytest
import soundfile as sf
from corpus_helpers import REPO, builtin_or_skip
from scipy.optimize import brentq

from talkface.errors import ModelFormatError, ParameterError
from talkface.features.acoustic import acoustic_features, lpc2lsp, lsp2lpc
from talkface.features.normalise import FrontEnd, cmvn
from talkface.features.warp import (
    BREAK_FRACTION,
    WARP_GRID,
    choose_warp,
    lpcc_from_lsp,
    unwarp_frequencies,
    warp_frequencies,
    warp_log_jacobian,
    warp_lsp,
    warped_features,
)

ALPHAS = (0.5, 0.8, 0.87, 0.95, 1.05, 1.176, 1.25, 2.0)
MODEL = REPO / "data" / "models" / "chmm-3x3-a1"


@pytest.fixture(scope="module")
def speech(fixtures_dir):
    """LPCC and LSP of a real recording (ARCTIC, another talker, 16 kHz)."""
    y, sr = sf.read(fixtures_dir / "arctic" / "arctic_a0009.wav")
    return acoustic_features(y, sr)


@pytest.mark.parametrize("alpha", ALPHAS)
def test_warp_is_the_piecewise_linear_map_monotone_with_its_closed_form_inverse(alpha):
    w = np.linspace(0.0, np.pi, 20001)
    out = warp_frequencies(w, alpha)
    # an independent statement of the same warp: the polygon (0, 0), (w_b, alpha w_b), (pi, pi)
    wb = BREAK_FRACTION * np.pi * min(1.0, 1.0 / alpha)
    np.testing.assert_allclose(out, np.interp(w, [0.0, wb, np.pi], [0.0, alpha * wb, np.pi]),
                               rtol=0, atol=1e-13)
    assert out[0] == 0.0 and abs(out[-1] - np.pi) < 1e-15
    assert np.all(np.diff(out) > 0)  # strictly monotone: LSFs stay ordered
    back = unwarp_frequencies(out, alpha)
    np.testing.assert_allclose(back, w, rtol=0, atol=1e-13)
    np.testing.assert_allclose(warp_frequencies(unwarp_frequencies(w, alpha), alpha), w,
                               rtol=0, atol=1e-13)
    # the closed-form inverse against a root finder on phi(w) = v
    for v in (0.3, 1.7, 2.9, 3.1):
        ref = brentq(lambda x, v=v: float(warp_frequencies(x, alpha)) - v, 0.0, np.pi,
                     xtol=1e-15)
        assert abs(float(unwarp_frequencies(v, alpha)) - ref) < 1e-12


def test_warp_one_is_the_identity_bit_for_bit(speech):
    w = np.random.default_rng(3).uniform(0, np.pi, 5000)
    assert np.array_equal(warp_frequencies(w, 1.0), w)
    assert np.array_equal(unwarp_frequencies(w, 1.0), w)
    assert np.array_equal(warp_lsp(speech["lsp"], 1.0), speech["lsp"])
    lpcc, lsp = warped_features(speech["lpcc"], speech["lsp"], 1.0)
    assert np.array_equal(lpcc, speech["lpcc"]) and np.array_equal(lsp, speech["lsp"])


def test_bad_warp_factors_are_refused():
    for bad in (0.0, -1.0, 3.0, float("nan")):
        with pytest.raises(ParameterError, match="warp factor"):
            warp_frequencies(np.array([1.0]), bad)


@pytest.mark.parametrize("alpha", (0.8, 0.9283, 1.1604, 1.25))
def test_warped_lsps_are_valid_and_their_lpcc_match_an_independent_conversion(speech, alpha):
    """Warped LSFs stay inside (0, pi), ordered, and define a minimum-phase A(z); their LPCC
    equal the cepstrum of the all-pole model built from the LSFs with numpy.poly and the
    roots of A(z): c_n = (1/n) sum_k z_k^n for H = K / A(z) with poles z_k."""
    warped = warp_lsp(speech["lsp"], alpha)
    w = warped[:, 1:]
    assert np.all(w > 0) and np.all(w < np.pi) and np.all(np.diff(w, axis=1) > 0)
    # the warped LSFs are those of the LPC rebuilt from them (A(z) minimum phase)
    np.testing.assert_allclose(lpc2lsp(lsp2lpc(warped))[:, 1:], w, rtol=0, atol=1e-8)
    ours = lpcc_from_lsp(warped, 15)
    p = w.shape[1]
    rng = np.random.default_rng(0)
    for t in rng.choice(len(w), 40, replace=False):
        odd, even = w[t, 0::2], w[t, 1::2]
        roots_p = np.concatenate([np.exp(1j * odd), np.exp(-1j * odd), [-1.0]])
        roots_q = np.concatenate([np.exp(1j * even), np.exp(-1j * even), [1.0]])
        a = (0.5 * (np.poly(roots_p) + np.poly(roots_q))).real[: p + 1]
        poles = np.roots(a)
        assert np.all(np.abs(poles) < 1)
        n = np.arange(1, 16)
        ref = (poles[None, :] ** n[:, None]).sum(axis=1).real / n
        np.testing.assert_allclose(ours[t], ref, rtol=0, atol=1e-10)


def test_lpcc_from_lsp_matches_pysptk(speech):
    pysptk = pytest.importorskip("pysptk")
    warped = warp_lsp(speech["lsp"], 1.1604)
    ours = lpcc_from_lsp(warped, 15)
    for t in range(0, len(warped), 7):
        lpc = pysptk.lsp2lpc(warped[t])
        np.testing.assert_allclose(ours[t], pysptk.lpc2c(lpc, 15)[1:], rtol=0, atol=1e-10)


def test_the_jacobian_term_is_the_log_determinant_of_the_linear_feature_map():
    """For z = S^-1 (A c - m) (a linear warp of the cepstra, then CMVN), the sum over frames of
    log |det dz/dc| = T log |det S^-1 A|; warp_log_jacobian gives it up to a constant that
    does not depend on A (the same c for every warp)."""
    rng = np.random.default_rng(11)
    T, D = 400, 6
    c = rng.normal(size=(T, D)) @ rng.normal(size=(D, D)) + rng.normal(size=D)
    ref0 = warp_log_jacobian(c)
    for _ in range(4):
        A = np.eye(D) + 0.4 * rng.normal(size=(D, D))
        ca = c @ A.T + rng.normal(size=D)
        z = cmvn(ca)
        S = ca.std(axis=0)  # the scales CMVN divides by
        direct = T * (np.linalg.slogdet(A)[1] - np.log(S).sum())
        assert abs((warp_log_jacobian(z) - ref0) - direct) < 1e-6 * T
        # under CMVN it is T/2 log det of the correlation matrix of the warped cepstra
        assert abs(warp_log_jacobian(z) - 0.5 * T * np.linalg.slogdet(np.corrcoef(ca.T))[1]
                   - 0.5 * T * D * np.log(T / (T - 1))) < 1e-6 * T
        # without normalisation: T log |det A| exactly
        assert abs(warp_log_jacobian(ca) - ref0 - T * np.linalg.slogdet(A)[1]) < 1e-6 * T


def test_choose_warp_recovers_a_known_warp_of_a_gaussian_reference(speech):
    """A model with one diagonal Gaussian per frame centred on the reference's normalised
    LPCC (a template, known alignment); the test utterance is the reference (another talker:
    ARCTIC) with its LSP frequencies warped by 1 / alpha_true; the search must give alpha_true
    back, with and without the Jacobian."""
    ref = cmvn(speech["lpcc"])
    var = 0.25 * ref.var(0)

    def loglik(z):
        return float(-0.5 * (((z - ref) ** 2) / var + np.log(2 * np.pi * var)).sum())

    for alpha_true in (0.8618, 1.0, 1.1604):
        lsp = speech["lsp"].copy()
        lsp[:, 1:] = unwarp_frequencies(lsp[:, 1:], alpha_true)
        lpcc = lpcc_from_lsp(lsp, 15)
        got = choose_warp(lpcc, lsp, loglik, normalise=cmvn)
        assert got.alpha == alpha_true, (alpha_true, got.alpha)
        assert got.score.argmax() == WARP_GRID.index(alpha_true)
        assert choose_warp(lpcc, lsp, loglik, normalise=cmvn, jacobian=False).alpha == alpha_true


def test_choose_warp_is_deterministic_and_prefers_no_warp_on_ties(speech):
    got = choose_warp(speech["lpcc"], speech["lsp"], lambda z: 0.0, jacobian=False)
    assert got.alpha == 1.0
    a = choose_warp(speech["lpcc"], speech["lsp"], lambda z: float(z.sum()))
    b = choose_warp(speech["lpcc"], speech["lsp"], lambda z: float(z.sum()))
    assert a.alpha == b.alpha and np.array_equal(a.score, b.score)
    assert choose_warp(speech["lpcc"], speech["lsp"], lambda z: -np.inf).alpha == 1.0
    assert choose_warp(speech["lpcc"], speech["lsp"], lambda z: np.nan).alpha == 1.0


def test_the_jacobian_is_added_to_the_log_likelihood(speech):
    """With a flat likelihood the choice is the warp of the largest Jacobian term (of the
    normalised warped features), and the reported parts add up to the score."""
    got = choose_warp(speech["lpcc"], speech["lsp"], lambda z: 5.0, normalise=cmvn)
    lj = [warp_log_jacobian(cmvn(warped_features(speech["lpcc"], speech["lsp"], a)[0]))
          for a in WARP_GRID]
    assert got.alpha == WARP_GRID[int(np.argmax(lj))]
    np.testing.assert_array_equal(got.log_jacobian, lj)
    np.testing.assert_array_equal(got.score, 5.0 + np.asarray(lj))
    flat = choose_warp(speech["lpcc"], speech["lsp"], lambda z: 5.0, jacobian=False)
    assert np.array_equal(flat.log_jacobian, np.zeros(len(WARP_GRID))) and flat.alpha == 1.0


def test_front_end_records_the_warp():
    fe = FrontEnd(cmvn=True, warp="ml")
    assert fe.name == "cmvn+warp-ml"
    back = FrontEnd.from_dict(json.loads(json.dumps(fe.to_dict())))
    assert back == fe
    old = {"name": "cmvn", "cmvn": True, "lsp_mean": False, "lsp_reference": []}
    assert FrontEnd.from_dict(old).warp == "none"  # models from before the warp
    with pytest.raises(ModelFormatError, match="warp"):
        FrontEnd.from_dict({**old, "warp": "bilinear"})


@pytest.fixture(scope="module")
def shipped():
    from talkface.corpus import load_corpus
    from talkface.features.pipeline import corpus_features
    from talkface.model import TalkingFaceModel

    if not (MODEL / "model.json").is_file():
        pytest.skip("the shipped model data/models/chmm-3x3-a1 is not present")
    model = TalkingFaceModel.load(MODEL)
    corpus = load_corpus(builtin_or_skip())
    uid = model.meta["held_out"][0]
    feats, _, _ = corpus_features(corpus, ids=[uid])
    return model, feats[uid]


@pytest.mark.parametrize("alpha_true", (0.8303, 0.8944, 1.0, 1.118, 1.2044))
def test_the_ml_search_against_the_shipped_model_recovers_a_known_warp(shipped, alpha_true):
    """A held-out sentence of the model's talker with its LSP frequencies warped by
    1 / alpha_true (and its LPCC re-derived): the forward likelihood of the audio chain plus
    the Jacobian is largest at alpha_true, and synthesis warps the features back."""
    from talkface.model import synthesize, warp_to_model

    model, f = shipped
    lsp = f.lsp.copy()
    lsp[:, 1:] = unwarp_frequencies(lsp[:, 1:], alpha_true)
    lpcc = lpcc_from_lsp(lsp, 15) if alpha_true != 1.0 else f.lpcc
    lpcc_w, lsp_w, choice = warp_to_model(model, lpcc, lsp, f.phones)
    assert choice.alpha == alpha_true, (alpha_true, choice.alpha, choice.score)
    np.testing.assert_allclose(lsp_w, f.lsp, rtol=0, atol=1e-12)
    res = synthesize(model, lpcc, lsp, f.phones, warp="ml")
    assert res.warp.alpha == alpha_true
    assert synthesize(model, lpcc, lsp, f.phones, warp="ml", bound=False).warp.alpha == alpha_true
    # the synthesis runs on the features warped back: the talker's own face
    plain = synthesize(model, f.lpcc, f.lsp, f.phones, warp="none")
    assert plain.warp is None
    np.testing.assert_allclose(res.vdisp, plain.vdisp, rtol=0, atol=1e-6)
    if alpha_true == 1.0:  # the warp that picks 1 gives exactly what no warp gives
        assert np.array_equal(res.vdisp, plain.vdisp)


def test_warp_to_model_needs_the_phones(shipped):
    from talkface.model import synthesize, warp_to_model

    model, f = shipped
    with pytest.raises(ParameterError, match="phones"):
        warp_to_model(model, f.lpcc, f.lsp, None)
    with pytest.raises(ParameterError, match="warp"):
        synthesize(model, f.lpcc, f.lsp, f.phones, warp="bilinear")
    # segments are enough (the baseline with true segments)
    segs = f.segments
    res = synthesize(model, f.lpcc, f.lsp, None, method="baseline", segments=segs, warp="ml")
    assert res.warp.alpha == 1.0


def test_animate_warps_a_longer_vocal_tract_back_and_follows_the_face_better(shipped, tmp_path):
    """A held-out sentence re-voiced by Praat with formants x 0.85 (a longer vocal tract),
    through ``talkface animate --warp ml`` and animate_file: the factor chosen is near
    1 / 0.85 = 1.18, and the face follows the recorded one better than without the warp
    (fMLLR off in both, to see the warp's own effect): it wins back at least a third of the
    correlation the re-voicing cost, against the face from the sentence's own audio (at
    the monotone spline's 407ba30: 0.762 own voice, 0.692 re-voiced, 0.722 warped; an
    absolute margin of 0.03 r, set when the natural spline gave 0.594 / 0.629, no longer
    meant the same once the spline fix raised every r)."""
    import subprocess
    import sys

    pytest.importorskip("parselmouth")
    from talkface.app.animate import animate_file
    from talkface.audio import load_audio
    from talkface.corpus import load_corpus
    from talkface.evaluation.metrics import pearson_r
    from talkface.features.perturb import revoice

    model, f = shipped
    u = {u.id: u for u in load_corpus(builtin_or_skip()).utterances}[f.id]
    y, sr = load_audio(u.audio)
    wav = tmp_path / "longer.wav"
    sf.write(wav, revoice(y, sr, formant_ratio=0.85, f0_hz=120.0, random_state=3), sr,
             subtype="FLOAT")
    r = {}
    for name, path, warp in (("own", u.audio, "none"), ("none", wav, "none"), ("ml", wav, "ml")):
        res = animate_file(model, path, labels_path=u.labels, warp=warp, adapt="none",
                           smooth_hz=12.0)
        v = (res.markers - model.neutral[None]).reshape(len(res.markers), -1)
        n = min(len(v), len(f.vdisp))
        r[name] = pearson_r(v[:n], f.vdisp[:n])
    assert res.warp_alpha in (1.1604, 1.2044)
    assert r["own"] > r["none"] + 0.03, r  # the re-voicing really costs the face something
    assert r["ml"] - r["none"] >= (r["own"] - r["none"]) / 3, r
    out = subprocess.run([sys.executable, "-m", "talkface.cli", "animate", wav, "--model",
                          MODEL, "--labels", u.labels, "--warp", "ml", "--csv",
                          tmp_path / "m.csv"], capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    assert f"frequency warp {res.warp_alpha:.4g}" in out.stdout


def test_warp_normalised_training_copies_are_brought_back_to_the_talker():
    """Speaker-adaptive training: copies of built-in sentences whose LSP frequencies were
    warped by 1 / alpha (a known other vocal tract) are warped back by alpha against a first
    model of the originals, and their features become the originals' again."""
    from dataclasses import replace

    from talkface.corpus import load_corpus
    from talkface.dbn import DBNConfig
    from talkface.features.pipeline import corpus_features
    from talkface.model import warp_normalised_copies

    corpus = load_corpus(builtin_or_skip())
    ids = [u.id for u in corpus.utterances][:6]
    feats, _, _ = corpus_features(corpus, ids=ids)
    originals = [feats[i] for i in ids]
    truth = (0.8618, 1.0379, 1.1604, 0.9283, 1.25, 0.8)
    copies = []
    for f, alpha in zip(originals, truth, strict=True):
        lsp = f.lsp.copy()
        lsp[:, 1:] = unwarp_frequencies(lsp[:, 1:], alpha)
        copies.append(replace(f, id=f"{f.id}~v0", lsp=lsp, lpcc=lpcc_from_lsp(lsp, 15)))
    cfg = DBNConfig(kind="chmm", n_iter_init=3, n_iter_isolated=3, n_iter_embedded=2)
    out, alphas = warp_normalised_copies(originals, copies, cfg, FrontEnd(cmvn=True),
                                         n_components=5, lms_seconds=None)
    assert alphas == {f"{f.id}~v0": a for f, a in zip(originals, truth, strict=True)}
    for f, g in zip(originals, out, strict=True):
        assert g.id == f"{f.id}~v0"
        np.testing.assert_allclose(g.lsp, f.lsp, rtol=0, atol=1e-12)
        np.testing.assert_allclose(g.lpcc, f.lpcc, rtol=0, atol=1e-9)
        assert np.array_equal(g.vdisp, f.vdisp)


def test_train_warp_ml_records_the_factors_and_synthesis_warps_by_default(tmp_path):
    """``talkface train --perturb 1 --warp ml`` on a small corpus: every copy's factor is in
    the model's meta, the front end says warp ml after a save and load, and synthesis then
    warps without being asked (and not when told ``warp="none"``)."""
    pytest.importorskip("parselmouth")
    from corpus_helpers import mini_corpus

    from talkface.dbn import DBNConfig
    from talkface.model import TalkingFaceModel, synthesize, train_from_corpus

    corpus = mini_corpus(tmp_path / "c", n=4)
    cfg = DBNConfig(kind="chmm", n_iter_init=2, n_iter_isolated=2, n_iter_embedded=1)
    run = train_from_corpus(corpus, cfg, holdout=1, n_components=5, lms_seconds=None,
                            front_end=FrontEnd(cmvn=True, warp="ml"), perturb=1)
    alphas = run.model.meta["warp_normalised"]
    assert sorted(alphas) == sorted(f"{i}~v0" for i in run.used_ids)
    assert all(a in WARP_GRID for a in alphas.values())
    run.model.save(tmp_path / "m")
    model = TalkingFaceModel.load(tmp_path / "m")
    assert model.front_end.warp == "ml" and model.front_end.name == "cmvn+warp-ml"
    from talkface.corpus import load_corpus
    from talkface.features.pipeline import corpus_features

    held = run.held_out[0]
    f = corpus_features(load_corpus(corpus), ids=[held])[0][held]
    assert synthesize(model, f.lpcc, f.lsp, f.phones).warp is not None
    assert synthesize(model, f.lpcc, f.lsp, f.phones, warp="none").warp is None


def test_the_warp_runs_before_fmllr(shipped):
    """``warp="ml"`` with ``adapt="fmllr"``: the warp is chosen and applied first, and fMLLR
    adapts the warped LPCC, so a sentence warped by 1 / alpha comes out as the original
    sentence adapted alone."""
    from talkface.model import synthesize

    model, f = shipped
    alpha = 1.1604
    lsp = f.lsp.copy()
    lsp[:, 1:] = unwarp_frequencies(lsp[:, 1:], alpha)
    lpcc = lpcc_from_lsp(lsp, 15)
    both = synthesize(model, lpcc, lsp, f.phones, warp="ml", adapt="fmllr")
    assert both.warp.alpha == alpha and both.adaptation is not None
    alone = synthesize(model, f.lpcc, f.lsp, f.phones, warp="none", adapt="fmllr")
    np.testing.assert_allclose(both.adaptation.transform, alone.adaptation.transform,
                               rtol=0, atol=1e-6)
    np.testing.assert_allclose(both.vdisp, alone.vdisp, rtol=0, atol=1e-6)


def test_animate_warp_defaults_agree():
    """The CLI's --warp default is animate_file's and bench/voices.py's (DEFAULT_WARP)."""
    import inspect

    from talkface.app import animate
    from talkface.app.cli import build_parser

    args = build_parser().parse_args(["animate", "x.wav", "--model", "m", "--csv", "x.csv"])
    assert args.warp == animate.DEFAULT_WARP == "ml"
    assert inspect.signature(animate.animate_file).parameters["warp"].default == "ml"
    assert "default=DEFAULT_WARP" in (REPO / "bench" / "voices.py").read_text()
