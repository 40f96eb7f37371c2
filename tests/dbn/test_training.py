"""HInit / HRest / HERest training: EM properties, constraints, recovery, back-off, parallelism."""

from __future__ import annotations

import warnings
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import pytest
from oracles import random_model, restricted_kron, sample_utterance, scipy_row_optimum

from talkface.dbn import BackoffWarning, DBNConfig, fit_dbn
from talkface.dbn import training as training_mod
from talkface.dbn.models import arc_codes, factored_arc_probs
from talkface.errors import DataError, ParameterError

PHONES = ("a", "b", "c")


def _corpus(gen, n_utt, rng, n_phones=5):
    A, V, S, P = [], [], [], []
    for _ in range(n_utt):
        seq = list(rng.choice(gen.phones, size=n_phones))
        a, v, p, segs = sample_utterance(gen, seq, rng)
        A.append(a)
        V.append(v)
        S.append(segs)
        P.append(p)
    return A, V, S, P


def _lead_model(rng):
    """A C-HMM whose visual chain tends to move first (a visual lead of up to one state)."""
    gen = random_model("chmm", PHONES, (3, 3), 1, dims=(3, 4), rng=rng, spread=3.0)
    topo = gen.topology
    st = topo.states
    pv = np.where(st[:, 1] <= st[:, 0], 0.6, 0.15)[None].repeat(len(PHONES), 0)
    pa = np.where(st[:, 0] < st[:, 1], 0.5, 0.12)[None].repeat(len(PHONES), 0)
    gen.step_a[:] = pa
    gen.step_v[:] = pv
    gen.arc_p[:] = factored_arc_probs(topo, pa, pv)
    return gen


def _per_frame(model, A, V, S):
    total = sum(model.log_likelihood(a, [p for p, _, _ in s], v)
                for a, v, s in zip(A, V, S, strict=True))
    return total / sum(a.shape[0] for a in A)


@pytest.fixture(scope="module")
def corpus():
    rng = np.random.default_rng(11)
    gen = random_model("chmm", PHONES, (3, 3), 1, dims=(2, 3), rng=rng, spread=2.5)
    return gen, _corpus(gen, 30, rng)


def _monotone(h):
    h = np.asarray(h)
    return np.all(np.diff(h) >= -1e-9 * np.abs(h[:-1]))


@pytest.mark.parametrize("kind", ["ihmm", "chmm", "phmm"])
@pytest.mark.parametrize("backoff", [False, True])
def test_em_never_lowers_the_training_likelihood(corpus, kind, backoff):
    """Without back-off every stage is monotone from its first iteration.  With back-off the
    stage's back-off sets are fixed at its first M-step (after HInit's uniform pass), so the
    likelihood may drop at that step only and never after it (docs/dbn.md)."""
    _, (A, V, S, _) = corpus
    limits = ({"min_trans_count": 150.0, "min_occupancy": 150.0} if backoff
              else {"min_trans_count": 0.0, "min_occupancy": 0.0})
    cfg = DBNConfig(kind=kind, n_iter_init=4, n_iter_isolated=6, n_iter_embedded=6,
                    tol=1e-14, **limits)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", BackoffWarning)
        model = fit_dbn(A, V, S, cfg)
    codes = {r["code"] for r in model.meta["backoff"]}
    if backoff:
        assert "variance-backoff" in codes
        assert ("row-tied" in codes) == (kind == "phmm")
    else:
        assert not codes & {"variance-backoff", "row-tied"}
    stages = [k for k in model.meta["history"] if not k.endswith("/init")]
    assert len(stages) == (4 if kind == "ihmm" else 2)
    for stage, h in model.meta["history"].items():
        h = h[1:] if backoff else h
        assert len(h) >= 2, stage
        assert _monotone(h), (stage, np.diff(h))


def test_chmm_training_mstep_is_the_row_optimum(corpus, monkeypatch):
    """Every C-HMM M-step of a real training run, row by row against scipy's optimum."""
    _, (A, V, S, _) = corpus
    strategy = training_mod.KIND_STRATEGIES["chmm"]
    original = strategy.transition_mstep
    seen = []

    def capturing(params, counts, ctx, stage, uniform):
        original(params, counts, ctx, stage, uniform)
        seen.append((stage, counts.copy(), params.arc_p.copy()))

    monkeypatch.setattr(strategy, "transition_mstep", capturing)
    cfg = DBNConfig(kind="chmm", n_iter_init=2, n_iter_isolated=2, n_iter_embedded=2,
                    tol=1e-14, trans_floor=0.0)
    fit_dbn(A, V, S, cfg)
    assert {s for s, _, _ in seen} == {"init", "isolated", "embedded"}
    topo = cfg.topology
    codes = arc_codes(topo)
    src = topo.arcs[:, 0]
    checked = 0
    for _, counts, arc_p in seen[-2:]:
        for p in range(counts.shape[0]):
            for j in range(topo.n_states):
                c = counts[p, src == j]
                if c.sum() <= 0:
                    continue
                used = c > 0
                ours = -float((c[used] * np.log(arc_p[p, src == j][used])).sum())
                ref, _ = scipy_row_optimum(codes[src == j], c)
                assert ours <= ref + 1e-9 * max(abs(ref), 1.0)
                checked += 1
    assert checked >= 30


def test_recovers_the_exit_probabilities_of_sampled_data():
    """Exit arcs of a known C-HMM from 150 sampled utterances, within 0.05 absolute.

    The marginal M-step this replaced estimated an exit of 0.30 as about 0.1 (rows with two
    arcs have Z < 1)."""
    rng = np.random.default_rng(21)
    gen = random_model("chmm", PHONES, (3, 3), 1, dims=(3, 4), rng=rng, spread=3.0)
    topo = gen.topology
    exit_arc = topo.n_arcs - 1
    target = np.array([0.2, 0.3, 0.45])
    r = np.sqrt(target / (1 - target))
    gen.step_a[:, -1] = gen.step_v[:, -1] = r / (1 + r)
    gen.arc_p[:] = factored_arc_probs(topo, gen.step_a, gen.step_v)
    np.testing.assert_allclose(gen.arc_p[:, exit_arc], target, rtol=1e-12)
    A, V, S, _ = _corpus(gen, 150, rng)
    cfg = DBNConfig(kind="chmm", n_iter_isolated=20, n_iter_embedded=20, tol=1e-7)
    model = fit_dbn(A, V, S, cfg)
    np.testing.assert_allclose(model.arc_p[:, exit_arc], target, atol=0.05)


def test_phmm_asynchronous_arcs_start_like_the_chmm_ones(corpus, monkeypatch):
    """HInit's uniform split counts diagonal arcs only; the P-HMM's rows after that pass are
    the C-HMM estimate of the same counts, so no asynchronous arc starts at the floor."""
    _, (A, V, S, _) = corpus
    after_uniform = {}
    for kind in ("phmm", "chmm"):
        strategy = training_mod.KIND_STRATEGIES[kind]
        original = strategy.transition_mstep

        def capturing(params, counts, ctx, stage, uniform, kind=kind, original=original):
            original(params, counts, ctx, stage, uniform)
            if uniform:
                after_uniform[kind] = params.arc_p.copy()

        monkeypatch.setattr(strategy, "transition_mstep", capturing)
        fit_dbn(A, V, S, DBNConfig(kind=kind, n_iter_init=1, n_iter_isolated=0,
                                   n_iter_embedded=0))
    topo = DBNConfig().topology
    steps = topo.arc_steps
    asynchronous = steps[:, 0] != steps[:, 1]
    assert asynchronous.any()
    assert after_uniform["phmm"][:, asynchronous].min() > 0.05
    np.testing.assert_allclose(after_uniform["phmm"], after_uniform["chmm"], rtol=1e-12)


def test_ihmm_transitions_are_the_restricted_kronecker_product(corpus):
    _, (A, V, S, _) = corpus
    cfg = DBNConfig(kind="ihmm", n_iter_init=2, n_iter_isolated=3, n_iter_embedded=2)
    model = fit_dbn(A, V, S, cfg)
    topo = model.topology
    for p, phone in enumerate(model.phones):
        dense = model.transition_matrix(phone)
        np.testing.assert_allclose(dense, restricted_kron(topo, model.chain_a[p],
                                                          model.chain_v[p]), atol=1e-14)
    # The chains were trained on their own streams: two separate histories.
    assert {"audio/embedded", "visual/embedded"} <= set(model.meta["history"])


def test_recovers_a_chmm_with_a_visual_lead():
    rng = np.random.default_rng(5)
    gen = _lead_model(rng)
    A, V, S, _ = _corpus(gen, 60, rng)
    At, Vt, St, Pt = _corpus(gen, 30, rng)
    cfg = DBNConfig(kind="chmm", n_iter_isolated=40, n_iter_embedded=40, tol=1e-8)
    model = fit_dbn(A, V, S, cfg)
    ll_fit, ll_gen = _per_frame(model, At, Vt, St), _per_frame(gen, At, Vt, St)
    assert abs(ll_fit - ll_gen) <= 0.01 * abs(ll_gen), (ll_fit, ll_gen)
    st = gen.topology.states
    true_lead = np.mean(np.concatenate([st[p % 7, 1] - st[p % 7, 0] for p in Pt]))
    dec = [model.decode(a, [p for p, _, _ in s], v) for a, v, s in zip(At, Vt, St, strict=True)]
    lead = np.concatenate([d.visual_state - d.audio_state for d in dec])
    assert true_lead > 0.15
    assert lead.mean() > 0.6 * true_lead
    assert (lead > 0).mean() > 5 * (lead < 0).mean()
    # The audio-only decoder (synthesis) also puts the visual chain ahead.
    dec_a = [model.decode_audio_only(a, [p for p, _, _ in s]) for a, s in zip(At, St, strict=True)]
    assert np.mean(np.concatenate([d.visual_state - d.audio_state for d in dec_a])) > 0.1


@pytest.mark.parametrize("kind", ["ihmm", "chmm", "phmm"])
def test_few_token_phone_backs_off_without_nan(corpus, kind):
    gen, (A, V, S, _) = corpus
    rng = np.random.default_rng(2)
    # One extra utterance holds the only token of "z" (4 frames); "q" has no token at all.
    a = np.vstack([A[0], rng.normal(size=(4, 2)) + 5.0])
    v = np.vstack([V[0], rng.normal(size=(4, 3)) - 5.0])
    segs = list(S[0]) + [("z", A[0].shape[0], A[0].shape[0] + 4)]
    cfg = DBNConfig(kind=kind, n_iter_init=2, n_iter_isolated=3, n_iter_embedded=2)
    with pytest.warns(BackoffWarning, match="back-off"):
        model = fit_dbn(A[1:] + [a], V[1:] + [v], S[1:] + [segs], cfg,
                        phone_set=list(PHONES) + ["z", "q"])
    for name in model._ARRAYS:
        arr = getattr(model, name)
        assert np.all(np.isfinite(arr) | np.isnan(arr) & (name in ("step_a", "step_v",
                                                                    "chain_a", "chain_v")))
    assert np.all(np.isfinite(model.arc_p)) and np.all(model.vars_a > 0)
    recs = model.meta["backoff"]
    assert any(r["phone"] == "z" and r["code"] == "few-tokens" for r in recs)
    assert any(r["phone"] == "q" and r["code"] == "no-tokens" for r in recs)
    assert model.meta["tokens"]["q"] == 0 and model.meta["tokens"]["z"] == 1
    # The backed-off phones still decode to finite scores.
    audio = rng.normal(size=(12, 2))
    assert np.isfinite(model.log_likelihood(audio, ["q", "z"]))


def test_parallel_and_plugged_executors_match_serial(corpus):
    _, (A, V, S, _) = corpus
    cfg = DBNConfig(kind="phmm", n_iter_init=2, n_iter_isolated=2, n_iter_embedded=2,
                    min_trans_count=0.0)
    serial = fit_dbn(A, V, S, cfg)
    parallel = fit_dbn(A, V, S, cfg, n_jobs=2)
    with ThreadPoolExecutor(2) as ex:  # anything with submit()/result(), e.g. a dask Client
        plugged = fit_dbn(A, V, S, cfg, executor=ex, progress=True)
    # the E-step sums the same chunks in the same order on every pool: identical bits
    for other in (parallel, plugged):
        for name in serial._ARRAYS:
            np.testing.assert_array_equal(getattr(other, name), getattr(serial, name))


def test_fit_rejects_inconsistent_input(corpus):
    _, (A, V, S, _) = corpus
    with pytest.raises(ParameterError, match="same length"):
        fit_dbn(A, V[:-1], S)
    with pytest.raises(DataError, match="does not follow"):
        fit_dbn([A[0]], [V[0]], [[(S[0][0][0], 1, A[0].shape[0])]])
    with pytest.raises(DataError, match="segments end"):
        fit_dbn([A[0]], [V[0]], [S[0][:-1]])
    with pytest.raises(DataError, match="visual frames"):
        fit_dbn([A[0]], [V[0][:-1]], [S[0]])
    with pytest.raises(ParameterError, match="not in phone_set"):
        fit_dbn(A, V, S, phone_set=["a"])
    with pytest.raises(ParameterError, match="n_jobs"):
        fit_dbn(A, V, S, n_jobs=0)
    with pytest.raises(ParameterError, match="kind"):
        DBNConfig(kind="hmm")
