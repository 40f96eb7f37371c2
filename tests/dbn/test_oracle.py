"""The kernels against brute-force enumeration of every joint-state path (tests/oracles.py)."""

from __future__ import annotations

import numpy as np
import pytest
from oracles import brute_force, random_model

from talkface.dbn import decoding

CASES = [
    # (kind, n_states, max_async, phones, T)
    ("ihmm", (2, 2), 1, ("a", "b"), 5),
    ("chmm", (2, 2), 1, ("a", "b"), 6),
    ("phmm", (2, 2), 1, ("a", "b"), 6),
    ("chmm", (3, 3), 1, ("a", "b"), 8),
    ("phmm", (3, 3), 1, ("a", "b"), 8),
    ("ihmm", (3, 3), 2, ("a", "b"), 8),
    ("phmm", (2, 3), 1, ("a", "a"), 8),  # unequal chains, a repeated (tied) phone
]


def _setup(kind, n_states, max_async, phones, T, seed, audio_only):
    rng = np.random.default_rng(seed)
    model = random_model(kind, ("a", "b"), n_states, max_async, rng=rng, spread=1.0)
    sen = model.sentence(phones)
    sa = model.sentence_arrays(phones)
    audio = rng.normal(size=(T, 2))
    visual = None if audio_only else rng.normal(size=(T, 3))
    la, lv = model.emission_tables(sen, audio, visual)
    return model, sa, la, lv


@pytest.mark.parametrize("audio_only", [False, True])
@pytest.mark.parametrize("case", CASES)
def test_forward_backward_matches_enumeration(case, audio_only):
    model, sa, la, lv = _setup(*case, seed=7, audio_only=audio_only)
    ref = brute_force(sa, la, lv)
    assert ref["n_paths"] > 1
    n_flat = model.arc_p.size
    for force_log in (False, True):
        res = decoding.forward_backward(sa, la, lv, n_flat_arcs=n_flat, accumulate=True,
                                        force_log=force_log)
        np.testing.assert_allclose(res.log_prob, ref["log_prob"], rtol=1e-12)
        np.testing.assert_allclose(res.gamma, ref["gamma"], atol=1e-12)
        # Chain-state occupancies are the marginals of the joint posteriors.
        sen = sa.sentence
        occ_a = np.zeros_like(res.occ_a)
        np.add.at(occ_a.T, sen.audio_col, ref["gamma"].T)
        np.testing.assert_allclose(res.occ_a, occ_a, atol=1e-12)
        # Expected arc counts: map the dense xi onto (phone, arc) slots.
        counts = np.zeros(n_flat)
        pred, arc = sen.pred, sen.arc
        for i in range(sen.n_states):
            for w in range(pred.shape[1]):
                if arc[i, w] >= 0:
                    counts[arc[i, w]] += ref["xi"][pred[i, w], i]
        counts[sa.final_arc] += ref["gamma"][-1, -1]
        np.testing.assert_allclose(res.arc_counts, counts, atol=1e-11)


@pytest.mark.parametrize("audio_only", [False, True])
@pytest.mark.parametrize("case", CASES)
def test_viterbi_and_causal_match_enumeration(case, audio_only):
    model, sa, la, lv = _setup(*case, seed=11, audio_only=audio_only)
    ref = brute_force(sa, la, lv)
    path, lp = decoding.viterbi_path(sa, la, lv)
    np.testing.assert_allclose(lp, ref["best_log_prob"], rtol=1e-12)
    np.testing.assert_array_equal(path, ref["best_path"])
    causal, lp_c = decoding.causal_path(sa, la, lv)
    np.testing.assert_array_equal(causal, ref["partial_argmax"])
    np.testing.assert_allclose(lp_c, ref["log_prob"], rtol=1e-12)


@pytest.mark.parametrize("kind", ["ihmm", "chmm", "phmm"])
def test_model_methods_match_enumeration(kind):
    """The public methods (audio-only decode, posteriors, log-likelihood) on a 2-phone model."""
    rng = np.random.default_rng(3)
    model = random_model(kind, ("a", "b"), (2, 2), 1, rng=rng)
    phones = ["b", "a"]
    audio = rng.normal(size=(6, 2))
    visual = rng.normal(size=(6, 3))
    sa = model.sentence_arrays(phones)
    la, lv = model.emission_tables(model.sentence(phones), audio, None)
    ref = brute_force(sa, la, lv)
    dec = model.decode_audio_only(audio, phones)
    np.testing.assert_array_equal(dec.joint_state, ref["best_path"])
    K = model.topology.n_states
    np.testing.assert_array_equal(dec.phone_index, ref["best_path"] // K)
    np.testing.assert_array_equal(dec.visual_state,
                                  model.topology.states[ref["best_path"] % K, 1])
    post = model.posteriors(audio, phones)
    np.testing.assert_allclose(post.gamma, ref["gamma"], atol=1e-12)
    np.testing.assert_allclose(model.log_likelihood(audio, phones), ref["log_prob"], rtol=1e-12)
    la, lv = model.emission_tables(model.sentence(phones), audio, visual)
    ref_full = brute_force(sa, la, lv)
    np.testing.assert_allclose(model.log_likelihood(audio, phones, visual), ref_full["log_prob"],
                               rtol=1e-12)
    np.testing.assert_array_equal(model.decode(audio, phones, visual).joint_state,
                                  ref_full["best_path"])
    expected_mean = ref["gamma"] @ post.visual_means
    np.testing.assert_allclose(post.visual_mean_trajectory(), expected_mean, atol=1e-12)
