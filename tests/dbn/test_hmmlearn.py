"""With one chain (or a sentence model written densely) the engine agrees with hmmlearn."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
from oracles import dense_tables

from talkface.dbn import DBNConfig, PhoneDBNSet
from talkface.dbn.models import free_arc_probs

hmm = pytest.importorskip("hmmlearn.hmm")


def _one_chain_model(rng, n=4, dim=3):
    # Audio chain only: Topology(n, 1, n) has joint states (i, 0); the visual weight is 0.
    cfg = DBNConfig(kind="phmm", n_states=(n, 1), max_async=n, stream_weights=(1.0, 0.0))
    topo = cfg.topology
    arc = free_arc_probs(topo, rng.uniform(0.2, 1.0, size=(1, topo.n_arcs)), 0.0)
    nan = np.full((1, topo.n_states), np.nan)
    return PhoneDBNSet(
        cfg, ("x",), rng.normal(size=(1, n, dim)) * 2, rng.uniform(0.5, 2.0, size=(1, n, dim)),
        np.zeros((1, 1, 1)), np.ones((1, 1, 1)), arc, nan, nan, np.full((1, n), np.nan),
        np.full((1, 1), np.nan),
    )


def _as_hmmlearn(model, phones, free_end):
    sa = model.sentence_arrays(phones, free_end=free_end)
    _, lt, _ = dense_tables(sa)
    sen = sa.sentence
    st = sen.local_states()
    pid = sen.phone_ids[sen.position]
    h = hmm.GaussianHMM(n_components=sen.n_states, covariance_type="diag", init_params="",
                        params="", implementation="log")
    h.n_features = model.dims[0]
    h.startprob_ = sa.start_p
    h.transmat_ = np.exp(lt)
    h.means_ = model.means_a[pid, st[:, 0]]
    h.covars_ = model.vars_a[pid, st[:, 0]]
    return h, sa


@pytest.mark.parametrize("dtype", [np.float64, np.float32])
def test_one_chain_matches_hmmlearn(rng, dtype):
    model = _one_chain_model(rng)
    X = (model.means_a[0][np.repeat(np.arange(4), 6)] + rng.normal(size=(24, 3))).astype(dtype)
    h, sa = _as_hmmlearn(model, ["x"], free_end=True)
    la, lv = model.emission_tables(sa.sentence, X, None)
    from talkface.dbn import decoding

    with warnings.catch_warnings(), np.errstate(divide="ignore"):
        warnings.simplefilter("ignore", RuntimeWarning)
        ref_ll, ref_post = h.score_samples(X.astype(np.float64))
        ref_vit_lp, ref_path = h.decode(X.astype(np.float64), algorithm="viterbi")
    res = decoding.forward_backward(sa, la, lv)
    np.testing.assert_allclose(res.log_prob, ref_ll, rtol=1e-10)
    np.testing.assert_allclose(res.gamma, ref_post, atol=1e-9)
    path, lp = decoding.viterbi_path(sa, la, lv)
    np.testing.assert_allclose(lp, ref_vit_lp, rtol=1e-10)
    np.testing.assert_array_equal(path, ref_path)


def test_sentence_model_matches_dense_hmmlearn(rng):
    """Three phones concatenated, both streams: hmmlearn on the concatenated features."""
    from oracles import random_model

    model = random_model("chmm", ("a", "b", "c"), (3, 3), 2, dims=(2, 3), rng=rng)
    phones = ["c", "a", "b", "a"]
    sa = model.sentence_arrays(phones, free_end=True)
    _, lt, _ = dense_tables(sa)
    sen = sa.sentence
    st = sen.local_states()
    pid = sen.phone_ids[sen.position]
    h = hmm.GaussianHMM(n_components=sen.n_states, covariance_type="diag", init_params="",
                        params="", implementation="log")
    h.n_features = 5
    h.startprob_ = sa.start_p
    h.transmat_ = np.exp(lt)
    h.means_ = np.hstack([model.means_a[pid, st[:, 0]], model.means_v[pid, st[:, 1]]])
    h.covars_ = np.hstack([model.vars_a[pid, st[:, 0]], model.vars_v[pid, st[:, 1]]])
    audio = rng.normal(size=(40, 2))
    visual = rng.normal(size=(40, 3))
    la, lv = model.emission_tables(sen, audio, visual)
    from talkface.dbn import decoding

    with warnings.catch_warnings(), np.errstate(divide="ignore"):
        warnings.simplefilter("ignore", RuntimeWarning)
        ref_ll, ref_post = h.score_samples(np.hstack([audio, visual]))
    res = decoding.forward_backward(sa, la, lv)
    np.testing.assert_allclose(res.log_prob, ref_ll, rtol=1e-10)
    np.testing.assert_allclose(res.gamma, ref_post, atol=1e-9)
