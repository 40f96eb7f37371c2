"""Long utterances, extreme log-likelihoods and outliers: the answer equals the log domain's."""

from __future__ import annotations

import numpy as np
import pytest
from oracles import (
    all_paths,
    brute_force,
    dense_tables,
    joint_log_emissions,
    put_outlier_frame,
    random_model,
    sample_utterance,
)
from scipy.special import logsumexp

from talkface.dbn import decoding, kernels


def _assert_scaled_answer_kept_and_exact(model, sa, la, lv):
    """The checked scaled forward-backward keeps its answer (no log domain) and it equals the
    log-domain kernel's: log p(O), posteriors, expected arc counts."""
    n_flat = model.arc_p.size
    fast = decoding.forward_backward(sa, la, lv, n_flat_arcs=n_flat, accumulate=True)
    exact = decoding.forward_backward(sa, la, lv, n_flat_arcs=n_flat, accumulate=True,
                                      force_log=True)
    assert not fast.log_domain
    np.testing.assert_allclose(fast.log_prob, exact.log_prob, rtol=1e-12)
    np.testing.assert_allclose(fast.gamma, exact.gamma, atol=1e-9)
    np.testing.assert_allclose(fast.arc_counts, exact.arc_counts, rtol=1e-9, atol=1e-9)


def _both_bounds(sa, ws, la, lv, log_prob):
    """The kernel's two bounds of the dropped share, from the records a checked forward pass
    left in ``ws``: ``(dropped_mass_bound, shadow_mass_bound)``."""
    sen = sa.sentence
    T, S = la.shape[0], sa.n_states
    ev = (ws.get("ev_s", (T * S,), dtype=np.int64), ws.get("ev_share", (T * S,)),
          ws.get("ev_ptr", (T + 1,), dtype=np.int64))
    # A_t = sum_{u <= t} log c_u + shift_u, the log of each frame's kept forward mass.
    a_t = np.cumsum(np.log(ws.get("c", (T,))) + ws.get("shift", (T,)))
    head = (la, lv, sen.audio_col, sen.visual_col, sen.offsets)
    coarse = kernels.dropped_mass_bound(*head, sa.dia_p, sa.final_lp, a_t, log_prob, *ev,
                                        int(np.flatnonzero(sa.start_p).max()))
    shadow = kernels.shadow_mass_bound(*head, sa.dia_p, sa.dia_lp, sa.final_lp,
                                       ws.get("alpha", (T, S)),
                                       ws.get("lo", (T,), dtype=np.int64),
                                       ws.get("hi", (T,), dtype=np.int64), a_t, log_prob, *ev)
    return coarse, shadow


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
    minimum duration, where only the few joint states that can still reach a final state in
    the frames left carry mass (one path at the minimum)."""
    rng = np.random.default_rng(23 + extra)
    model = random_model("chmm", ("a", "b", "c"), (3, 3), 2, rng=rng)
    phones = list(rng.choice(model.phones, size=8))
    sen = model.sentence(phones)
    sa = model.sentence_arrays(phones)
    T = sen.min_duration + extra
    Da, Dv = model.dims
    la, lv = model.emission_tables(sen, rng.normal(size=(T, Da)), rng.normal(size=(T, Dv)))
    _assert_scaled_answer_kept_and_exact(model, sa, la, lv)


def test_beyond_the_scaled_dynamic_range_the_answer_is_the_log_domain_one():
    """Spreads of thousands of nats per frame: competing paths more than ~e^552 apart at a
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


@pytest.mark.parametrize("bad", [np.nan, np.inf])
def test_a_non_finite_table_entry_is_refused_by_the_scaled_kernel(rng, bad):
    """A NaN (or +inf) log-likelihood in a frame: the scaled pass must refuse the item (the
    log domain decides), not carry NaN on or read past its arrays at the next frame.  Two
    guards say so: the frame's non-finite maximum, and a frame that keeps no state."""
    model = random_model("chmm", ("a", "b", "c"), (3, 3), 2, rng=rng)
    sa = model.sentence_arrays(["a", "b", "c", "a"])
    sen = sa.sentence
    T = 40
    la = rng.normal(size=(T, sen.audio_states.size))
    lv = rng.normal(size=(T, sen.visual_states.size))
    la[7, :] = bad
    ws = decoding.Workspace()
    for check in (True, False):
        status, lp = decoding.run_scaled(sa, ws, la, lv, check=check)
        assert status != kernels.OK and lp == -np.inf


def _dropped_case(shortfall: float):
    """One C-HMM phone, seven frames, visual stream flat.  At frame 1 the states of the second
    audio state are 700 nats below the first's (their forward share, ~e^-700, is dropped);
    at frame 2 the first two audio states are ``700 + shortfall`` nats below the third.  The
    paths that took the second audio state at frame 1 then reach the third at frame 2 at no
    further cost: what was dropped is as large as what was kept (``shortfall`` ~ 0)."""
    model = random_model("chmm", ("a",), (3, 3), 1, rng=np.random.default_rng(1))
    sa = model.sentence_arrays(["a"])
    sen = sa.sentence
    T = 7
    la = np.zeros((T, sen.audio_states.size))
    lv = np.zeros((T, sen.visual_states.size))
    la[1, 1] = la[1, 2] = -700.0
    la[2, 0] = la[2, 1] = -700.0 - shortfall
    return sa, la, lv


@pytest.mark.parametrize("shortfall", [-0.5, 0.0, 0.5])
def test_dropped_mass_the_best_path_does_not_carry_is_caught(shortfall):
    """The dropped paths are worse one by one than the best kept one, so the best path keeps
    its forward mass and the scaled answer is above the Viterbi score, yet their sum is a
    good part of p(O): only a bound on the dropped mass itself sees it."""
    sa, la, lv = _dropped_case(shortfall)
    exact = brute_force(sa, la, lv)
    ws = decoding.Workspace()
    status, unchecked = decoding.run_scaled(sa, ws, la, lv, check=False, backward=False)
    assert status == kernels.OK
    assert unchecked < exact["log_prob"] - 0.05  # the scaled pass alone is wrong
    assert unchecked > exact["best_log_prob"]  # ... though above the best path's score
    alpha = ws.get("alpha", la.shape[:1] + (sa.n_states,))
    assert np.all(alpha[np.arange(la.shape[0]), exact["best_path"]] > 0)  # ... which it keeps
    assert decoding.log_likelihood(sa, la, lv) == pytest.approx(exact["log_prob"], rel=1e-13)
    fb = decoding.forward_backward(sa, la, lv)
    assert fb.log_domain
    np.testing.assert_allclose(fb.gamma, exact["gamma"], atol=1e-10)
    _, lp_causal = decoding.causal_path(sa, la, lv)
    assert lp_causal == pytest.approx(exact["log_prob"], rel=1e-13)


def test_the_dropped_mass_bound_is_an_upper_bound():
    """On small models with swings of 650-750 nats (forward mass is dropped, and what is
    dropped may come back level), neither of the kernel's two bounds is ever below the dropped
    share of p(O) measured by enumerating every path, and a bound at or below the tolerance
    means an exact answer."""
    rng = np.random.default_rng(5)
    n_dropped = n_tight = 0
    for case in range(90):
        kind = ("chmm", "phmm", "ihmm")[case % 3]
        phones = ("a", "b")
        model = random_model(kind, phones, (3, 3) if case % 2 else (2, 2), 1, rng=rng)
        seq = list(rng.choice(phones, size=1 + case % 2))
        sa = model.sentence_arrays(seq)
        sen = sa.sentence
        T = int(rng.integers(6, 9))
        # Densities are not probabilities: log-likelihoods far above or below 0 per frame.
        la = rng.normal(rng.uniform(-200.0, 200.0), 1.0, size=(T, sen.audio_states.size))
        lv = rng.normal(0.0, 1.0, size=(T, sen.visual_states.size))
        # Two frames that penalise complementary sets of audio states by about the same
        # 650-750 nats: what one frame drops, the other may bring back level.
        t1 = int(rng.integers(1, T - 2))
        t2 = int(rng.integers(t1 + 1, T - 1))
        hit = rng.random(la.shape[1]) < 0.5
        swing = rng.uniform(650.0, 750.0)
        la[t1, hit] -= swing
        la[t2, ~hit] -= swing + rng.normal(0.0, 2.0)
        exact = logsumexp([lp for _, lp in all_paths(*dense_tables(sa),
                                                     joint_log_emissions(sa, la, lv))])
        ws = decoding.Workspace()
        status, unchecked = decoding.run_scaled(sa, ws, la, lv, check=False, backward=False)
        if status != kernels.OK:
            continue
        decoding.run_scaled(sa, ws, la, lv, check=True, backward=False)  # records the drops
        bound, shadow = _both_bounds(sa, ws, la, lv, unchecked)
        share = np.expm1(exact - unchecked)  # dropped / kept
        rounding = 1e-14 * abs(exact)  # two float64 sums over the paths
        assert share <= bound * (1 + 1e-9) + rounding, (case, bound, share)
        assert share <= shadow * (1 + 1e-9) + rounding, (case, shadow, share)
        bound = min(bound, shadow)
        if bound <= 1e-12:
            assert abs(exact - unchecked) <= 1e-12 * abs(exact) + 1e-12
            n_tight += 1
        n_dropped += share > 1e-6
    assert n_dropped >= 10 and n_tight >= 10  # both kinds of case were exercised


@pytest.mark.parametrize("seed", [3, 4, 5])
def test_the_coarse_bound_of_all_events_at_once_is_above_the_per_event_one(seed):
    """Where the dropped-mass bound settles an item at once (every drop negligible), its value
    must still be at least the per-event coarse bound ``sum_i exp(log x_i + A_t - log p + g_t)``
    computed here from the pass's own records with numpy (the shares dropped are ~e^-560, far
    below what the enumeration of the test above can see, so only the records tell)."""
    rng = np.random.default_rng(seed)
    model = random_model("chmm", ("a", "b", "c"), (3, 3), 2, rng=rng)
    phones = list(rng.choice(model.phones, size=12))
    sa = model.sentence_arrays(phones)
    sen = sa.sentence
    _, _, path, _ = sample_utterance(model, phones, rng)
    T = path.size
    la = rng.normal(-30.0, 8.0, size=(T, sen.audio_states.size))
    lv = rng.normal(-40.0, 8.0, size=(T, sen.visual_states.size))
    la[np.arange(T), sen.audio_col[path]] += 25.0  # the sampled path's states stand out
    lv[np.arange(T), sen.visual_col[path]] += 25.0
    ws = decoding.Workspace()
    status, log_prob = decoding.run_scaled(sa, ws, la, lv, check=True, backward=False)
    assert status == kernels.OK
    S = sa.n_states
    ev_ptr = ws.get("ev_ptr", (T + 1,), dtype=np.int64)
    x = ws.get("ev_share", (T * S,))[:ev_ptr[T]]
    assert x.size > 100  # the pass dropped mass
    log_x = np.where(x > 0, np.log(np.where(x > 0, x, 1.0)), x)
    frame = np.repeat(np.arange(T), np.diff(ev_ptr))
    a_t = np.cumsum(np.log(ws.get("c", (T,))) + ws.get("shift", (T,)))
    peak = la.max(axis=1) + lv.max(axis=1)
    g_t = np.concatenate([np.cumsum(peak[::-1])[::-1][1:], [0.0]]) + sa.final_lp.max()
    per_event = logsumexp(log_x + (a_t - log_prob + g_t)[frame])
    assert per_event <= -100.0  # every event negligible: settled at once
    bound, _ = _both_bounds(sa, ws, la, lv, log_prob)
    assert 0.0 < bound <= np.exp(-40.0)
    assert np.log(bound) >= per_event - 1e-9, (np.log(bound), per_event)


def test_a_long_utterance_keeps_the_scaled_answer_through_the_shadow_bound():
    """Over thousands of frames the coarse bounds, which let dropped mass follow the best
    emissions and pay no transition, exceed the tolerance; the shadow bound, which follows the
    dropped mass exactly until it meets kept mass, does not, so the scaled answer is kept, and
    it equals the log domain's."""
    rng = np.random.default_rng(29)
    model = random_model("chmm", ("a", "b", "c", "d"), (3, 3), 2, dims=(6, 8), rng=rng)
    phones = list(rng.choice(model.phones, size=400))
    audio, visual, _, _ = sample_utterance(model, phones, rng)
    sen = model.sentence(phones)
    sa = model.sentence_arrays(phones)
    la, lv = model.emission_tables(sen, audio, visual)
    assert la.shape[0] > 3000
    ws = decoding.Workspace()
    status, lp = decoding.run_scaled(sa, ws, la, lv, backward=False)
    assert status == kernels.OK
    coarse, _ = _both_bounds(sa, ws, la, lv, lp)
    assert coarse > 1e-12  # the first bound alone would send it to the log domain
    _assert_scaled_answer_kept_and_exact(model, sa, la, lv)


def test_an_outlier_far_from_the_end_of_a_long_utterance_gives_the_log_domain_answer():
    """The shadow bound on a long item (its suffix bounds kept by segments): mass that matters
    is dropped at an outlier frame with thousands of frames still to come; the shadow carries
    it on, the check fails, and the answer is the log domain's."""
    rng = np.random.default_rng(8)
    model = random_model("chmm", ("a", "b", "c", "d"), (3, 3), 1, dims=(15, 20), rng=rng,
                         spread=1.0, var_range=(0.01, 0.02))
    phones = list(rng.choice(model.phones, size=600))
    audio, visual, path, _ = sample_utterance(model, phones, rng)
    sen = model.sentence(phones)
    sa = model.sentence_arrays(phones)
    T = audio.shape[0]
    assert T * sa.n_states > 4_000_000  # beyond what the bound keeps whole: segments
    put_outlier_frame(model, phones, audio, visual, path)
    la, lv = model.emission_tables(sen, audio, visual)
    n_flat = model.arc_p.size
    unchecked = decoding.forward_backward(sa, la, lv, check=False, store_gamma=False)
    fast = decoding.forward_backward(sa, la, lv, n_flat_arcs=n_flat, accumulate=True)
    exact = decoding.forward_backward(sa, la, lv, n_flat_arcs=n_flat, accumulate=True,
                                      force_log=True)
    assert unchecked.log_prob < exact.log_prob - 0.1  # the scaled pass alone is short
    assert fast.log_domain
    np.testing.assert_allclose(fast.log_prob, exact.log_prob, rtol=1e-12)


@pytest.mark.parametrize("tiny_arc", [False, True])
def test_drop_events_are_the_dropped_states_that_can_carry_mass(tiny_arc):
    """The events a checked forward pass records, against their definition recomputed from its
    own output: the states of each frame's window it dropped (share at most 1e-240, written as
    0), except, when no product summed into ``pre`` can underflow (every arc 0 or at least
    ``_EXACT_ARC_MIN``), those no kept predecessor reaches (``pre == 0``: no mass at all).  An
    arc of 1e-100 makes such products possible: then every dropped state is an event."""
    rng = np.random.default_rng(11)
    model = random_model("chmm", ("a", "b", "c"), (3, 3), 2, rng=rng)
    phones = list(rng.choice(model.phones, size=8))
    audio, visual, _, _ = sample_utterance(model, phones, rng)
    sen = model.sentence(phones)
    arc_p = model.arc_p.copy()
    if tiny_arc:
        arc_p.reshape(-1)[sen.dia_arc[1, 1]] = 1e-100  # an arc of the first phone
    sa = decoding.sentence_arrays(sen, arc_p)
    assert (sa.dia_p[sa.dia_p > 0].min() < kernels._EXACT_ARC_MIN) == tiny_arc
    la, lv = model.emission_tables(sen, audio, visual)
    ws = decoding.Workspace()
    status, _ = decoding.run_scaled(sa, ws, la, lv, check=True, backward=False)
    assert status == kernels.OK
    T, S = la.shape[0], sa.n_states
    alpha = ws.get("alpha", (T, S)).copy()
    lo, hi = ws.get("lo", (T,), dtype=np.int64).copy(), ws.get("hi", (T,), dtype=np.int64).copy()
    ev_s = ws.get("ev_s", (T * S,), dtype=np.int64).copy()
    ev_ptr = ws.get("ev_ptr", (T + 1,), dtype=np.int64).copy()
    offsets, dmax = sen.offsets, sen.offsets[-1]
    n_unreached = 0
    for t in range(1, T):
        prev = np.zeros(S)
        prev[lo[t - 1]:hi[t - 1] + 1] = alpha[t - 1, lo[t - 1]:hi[t - 1] + 1]
        pre = np.zeros(S)
        for m, d in enumerate(offsets):
            pre[d:] += sa.dia_p[m, d:] * prev[:S - d]
        window = np.arange(lo[t - 1], min(S - 1, hi[t - 1] + dmax) + 1)
        dropped = window[alpha[t, window] == 0.0]
        unreached = dropped[pre[dropped] == 0.0]
        n_unreached += unreached.size
        want = set(dropped.tolist()) - (set() if tiny_arc else set(unreached.tolist()))
        assert set(ev_s[ev_ptr[t]:ev_ptr[t + 1]].tolist()) == want, t
        assert ev_ptr[t + 1] - ev_ptr[t] == len(want)
    assert n_unreached > 10  # the case the rule is about occurs


def _one_phone(arcs):
    """A [2, 2] / 1 phone (joint states (0,0), (0,1), (1,0), (1,1); diagonals 0, 1, 2, 3)
    with the arcs ``{(m, s): p}`` set in its sentence arrays."""
    model = random_model("chmm", ("a",), (2, 2), 1, rng=np.random.default_rng(1))
    sen = model.sentence(["a"])
    arc_p = model.arc_p.copy().reshape(-1)
    for (m, s), p in arcs.items():
        arc_p[sen.dia_arc[m, s]] = p
    return decoding.sentence_arrays(sen, arc_p.reshape(model.arc_p.shape))


def test_a_frame_recomputed_around_a_tiny_pre_is_not_understated():
    """Kept shares of e^-548 through arcs of 3e-68 give a pre of e^-703 at the frame's best
    state: a recomputed frame would cap its emission factor at e^700 and return 3 nats too
    little as exact.  (Every arc is above the underflow limit, so this is the exact-products
    case.)  The answer must be the enumeration's, from whichever kernel."""
    sa = _one_phone({(3, 3): 0.0, (2, 3): 3e-68, (1, 3): 3e-68})
    assert sa.dia_p[sa.dia_p > 0].min() >= kernels._EXACT_ARC_MIN
    la, lv = np.zeros((3, 2)), np.zeros((3, 2))
    la[1, 1] = lv[1, 1] = -548.0
    la[2, 0] = lv[2, 0] = -710.0
    exact = brute_force(sa, la, lv)
    fb = decoding.forward_backward(sa, la, lv)
    assert fb.log_prob == pytest.approx(exact["log_prob"], rel=1e-12)
    np.testing.assert_allclose(fb.gamma, exact["gamma"], atol=1e-9)
    assert decoding.log_likelihood(sa, la, lv) == pytest.approx(exact["log_prob"], rel=1e-12)


@pytest.mark.parametrize("depth", [362.0, 366.0, 370.0, 371.5])
def test_a_kept_share_has_all_its_bits(depth):
    """A frame whose normaliser is e^-2 depth (one path, through an arc of 1/2): at a
    normaliser of 1e-200 or so the kept share was a subnormal product with a few bits left
    (log p off by up to 0.05 nats, the posterior check blind to it).  Now such a frame is
    recomputed: log p equals the enumeration's."""
    sa = _one_phone({(0, 0): 0.0, (1, 1): 0.25, (2, 2): 0.25, (3, 3): 0.5})
    la, lv = np.zeros((2, 2)), np.zeros((2, 2))
    la[1, 1] = lv[1, 1] = -depth
    exact = brute_force(sa, la, lv)["log_prob"]
    assert decoding.log_likelihood(sa, la, lv) == pytest.approx(exact, rel=1e-13)
    assert decoding.forward_backward(sa, la, lv).log_prob == pytest.approx(exact, rel=1e-13)


def test_the_backward_pass_keeps_the_predecessor_on_the_widest_diagonal():
    """Nearly all the mass on (0,0) (0,0) (1,1): at the last frame beta's support is the exit
    state, whose predecessor at the frame before sits on the widest diagonal (both chains
    step): its posterior is ~1 and must survive the backward pass."""
    sa = _one_phone({(1, 1): 0.0, (2, 2): 0.0})  # no single-chain steps out of (0,0)
    la, lv = np.zeros((3, 2)), np.zeros((3, 2))
    la[1, 1] = lv[1, 1] = -30.0  # (1,1) unlikely at the middle frame
    exact = brute_force(sa, la, lv)
    fb = decoding.forward_backward(sa, la, lv)
    assert not fb.log_domain
    np.testing.assert_allclose(fb.gamma, exact["gamma"], atol=1e-12)
    assert exact["gamma"][1, 0] > 0.999
