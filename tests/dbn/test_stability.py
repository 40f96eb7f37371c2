"""Long utterances, extreme log-likelihoods and outliers: the answer equals the log domain's."""

from __future__ import annotations

import numpy as np
import pytest
from oracles import put_outlier_frame, random_model, sample_utterance

from talkface.dbn import decoding


@pytest.mark.parametrize("kind", ["chmm", "phmm"])
def test_long_utterance_with_extreme_log_likelihoods(kind):
    rng = np.random.default_rng(17)
    model = random_model(kind, ("a", "b", "c"), (3, 3), 2, rng=rng)
    phones = list(rng.choice(model.phones, size=300))
    sen = model.sentence(phones)
    sa = model.sentence_arrays(phones)
    _, _, path, _ = sample_utterance(model, phones, rng)
    T = path.size
    assert T > 2000
    # Huge magnitudes (-1e6 nats per frame) and spreads of up to 3000 nats between chain
    # states, temporally coherent as with sharp models on real data: the sampled path's
    # chain states are the best ones, the others up to 3000 (audio) / 2000 nats worse.
    la = -1e6 + rng.uniform(-3000.0, 0.0, size=(T, sen.audio_states.size))
    lv = -5e5 + rng.uniform(-2000.0, 0.0, size=(T, sen.visual_states.size))
    la[np.arange(T), sen.audio_col[path]] = -1e6 + 1.0
    lv[np.arange(T), sen.visual_col[path]] = -5e5 + 1.0
    n_flat = model.arc_p.size
    fast = decoding.forward_backward(sa, la, lv, n_flat_arcs=n_flat, accumulate=True)
    slow = decoding.forward_backward(sa, la, lv, n_flat_arcs=n_flat, accumulate=True,
                                     force_log=True)
    assert np.isfinite(fast.log_prob)
    np.testing.assert_allclose(fast.log_prob, slow.log_prob, rtol=1e-13)
    assert np.all(np.isfinite(fast.gamma))
    np.testing.assert_allclose(fast.gamma.sum(axis=1), 1.0, atol=1e-9)
    # The log-domain reference itself is only good to ~|log p| * eps ~ 1e-6 here (its
    # log-probabilities are ~1e10), while the scaled posteriors sum to one within 1e-12.
    np.testing.assert_allclose(fast.gamma, slow.gamma, atol=1e-4)
    np.testing.assert_allclose(fast.arc_counts, slow.arc_counts, rtol=1e-4, atol=1e-4)
    path, lp = decoding.viterbi_path(sa, la, lv)
    assert np.isfinite(lp) and np.all(path >= 0)
    assert np.all(np.diff(path) >= 0)  # left to right
    causal, lpc = decoding.causal_path(sa, la, lv)
    np.testing.assert_allclose(lpc, slow.log_prob, rtol=1e-13)


@pytest.mark.parametrize("extra", [0, 1, 3, 40])
def test_ordinary_utterances_keep_the_scaled_answer_down_to_the_minimum_duration(extra):
    """The checks send nothing to the log domain that does not need it: on ordinary data the
    scaled answer is kept and equals the log domain's, also at and just above the sentence's
    minimum duration, where the check's Viterbi recursion may visit only the few joint states
    that can still reach a final state in the frames left (one path at the minimum)."""
    rng = np.random.default_rng(23 + extra)
    model = random_model("chmm", ("a", "b", "c"), (3, 3), 2, rng=rng)
    phones = list(rng.choice(model.phones, size=8))
    sen = model.sentence(phones)
    sa = model.sentence_arrays(phones)
    T = sen.min_duration + extra
    Da, Dv = model.dims
    la, lv = model.emission_tables(sen, rng.normal(size=(T, Da)), rng.normal(size=(T, Dv)))
    n_flat = model.arc_p.size
    fast = decoding.forward_backward(sa, la, lv, n_flat_arcs=n_flat, accumulate=True)
    slow = decoding.forward_backward(sa, la, lv, n_flat_arcs=n_flat, accumulate=True,
                                     force_log=True)
    assert not fast.log_domain
    np.testing.assert_allclose(fast.log_prob, slow.log_prob, rtol=1e-12)
    np.testing.assert_allclose(fast.gamma, slow.gamma, atol=1e-9)
    np.testing.assert_allclose(fast.arc_counts, slow.arc_counts, rtol=1e-9, atol=1e-9)


def test_beyond_the_scaled_dynamic_range_the_answer_is_the_log_domain_one():
    """Spreads of thousands of nats per frame: competing paths more than ~e^667 apart at a
    frame are beyond the scaled recursion; its checks send the item to the log domain, and
    the answer equals the log domain's."""
    rng = np.random.default_rng(3)
    model = random_model("chmm", ("a", "b"), (3, 3), 2, rng=rng)
    phones = list(rng.choice(model.phones, size=60))
    sen = model.sentence(phones)
    sa = model.sentence_arrays(phones)
    T = 2000
    la = -1e6 + rng.uniform(-3000.0, 0.0, size=(T, sen.audio_states.size))
    lv = rng.uniform(-2000.0, 0.0, size=(T, sen.visual_states.size))
    n_flat = model.arc_p.size
    fast = decoding.forward_backward(sa, la, lv, n_flat_arcs=n_flat, accumulate=True)
    exact = decoding.forward_backward(sa, la, lv, n_flat_arcs=n_flat, accumulate=True,
                                      force_log=True)
    unchecked = decoding.forward_backward(sa, la, lv, check=False)
    assert unchecked.log_prob < exact.log_prob - 1.0  # the scaled pass alone is wrong here
    assert fast.log_domain
    np.testing.assert_allclose(fast.log_prob, exact.log_prob, rtol=1e-12)
    np.testing.assert_allclose(fast.gamma.sum(axis=1), 1.0, atol=1e-9)
    np.testing.assert_allclose(fast.gamma, exact.gamma, atol=1e-9)
    np.testing.assert_allclose(fast.arc_counts, exact.arc_counts, atol=1e-9)
    _, lp_vit = decoding.viterbi_path(sa, la, lv)
    assert lp_vit <= exact.log_prob


def _outlier_case():
    """A sharp model (15 + 20 dims, variances 0.01-0.02) and one of its utterances with one
    frame replaced by the means of the next joint state on the true path."""
    rng = np.random.default_rng(8)
    model = random_model("chmm", ("a", "b", "c", "d"), (3, 3), 1, dims=(15, 20), rng=rng,
                         spread=1.0, var_range=(0.01, 0.02))
    phones = list(rng.choice(model.phones, size=12))
    audio, visual, path, _ = sample_utterance(model, phones, rng)
    put_outlier_frame(model, phones, audio, visual, path)
    return model, phones, audio, visual


def test_one_outlier_frame_gives_the_log_domain_answer():
    model, phones, audio, visual = _outlier_case()
    sen = model.sentence(phones)
    sa = model.sentence_arrays(phones)
    la, lv = model.emission_tables(sen, audio, visual)
    n_flat = model.arc_p.size
    unchecked = decoding.forward_backward(sa, la, lv, check=False)
    safe = decoding.forward_backward(sa, la, lv, n_flat_arcs=n_flat, accumulate=True)
    exact = decoding.forward_backward(sa, la, lv, n_flat_arcs=n_flat, accumulate=True,
                                      force_log=True)
    assert unchecked.log_prob < exact.log_prob - 100.0  # the true path was flushed
    np.testing.assert_allclose(safe.log_prob, exact.log_prob, rtol=1e-9)
    np.testing.assert_allclose(safe.gamma, exact.gamma, atol=1e-9)
    np.testing.assert_allclose(safe.arc_counts, exact.arc_counts, atol=1e-8)
    # Every public entry point that runs a forward pass gives the exact answer too.
    assert model.log_likelihood(audio, phones, visual) == pytest.approx(exact.log_prob,
                                                                        rel=1e-9)
    post = model.posteriors(audio, phones, visual)
    np.testing.assert_allclose(post.gamma, exact.gamma, atol=1e-9)
    causal = model.decode_causal(audio, phones)
    la0, lv0 = model.emission_tables(sen, audio, None)
    exact_a = decoding.forward_backward(sa, la0, lv0, force_log=True)
    assert causal.log_prob == pytest.approx(exact_a.log_prob, rel=1e-9)


def test_impossible_utterance_is_reported_not_nan(rng):
    model = random_model("chmm", ("a", "b"), (3, 3), 1, rng=rng)
    sa = model.sentence_arrays(["a", "b"])
    sen = sa.sentence
    la = rng.normal(size=(5, sen.audio_states.size))  # 5 frames < the 6 two phones need
    lv = np.zeros((5, sen.visual_states.size))
    res = decoding.forward_backward(sa, la, lv)
    assert res.log_prob == -np.inf and res.gamma is None
    path, lp = decoding.viterbi_path(sa, la, lv)
    assert lp == -np.inf and np.all(path == -1)
