"""The Viterbi decoder against the dense max-plus oracle (tests/oracles.py: every state at every
frame, no band, no pruning) on sentences too long to enumerate, and the decode path's caches.

The kernel skips the joint states that cannot reach a final state in the frames left (and
those not yet reachable from the start); these cases put the length at and near the minimum
duration (where that pruning removes most states), include zero-probability arcs, repeated
(tied) phones, several topologies (so several diagonal sets) and the free end.
"""

from __future__ import annotations

import threading
import tracemalloc

import numpy as np
import pytest
from oracles import dense_viterbi, random_model
from scipy.stats import norm

from talkface.dbn import decoding

TOPOLOGIES = [((3, 3), 2), ((3, 3), 1), ((4, 4), 1), ((2, 3), 1), ((4, 3), 2)]
PHONES = ("a", "b", "c")


def _model(kind, n_states, max_async, seed):
    rng = np.random.default_rng(seed)
    return random_model(kind, PHONES, n_states, max_async, rng=rng, spread=1.0), rng


def _scipy_tables(model, sen, audio, visual):
    """Chain-state log densities by scipy, independently of talkface's table products."""
    def table(X, means, variances, states):
        D = means.shape[-1]
        mu, var = means.reshape(-1, D)[states], variances.reshape(-1, D)[states]
        return norm.logpdf(X[:, None, :], mu[None], np.sqrt(var)[None]).sum(axis=2)

    la = table(audio, model.means_a, model.vars_a, sen.audio_states)
    lv = (np.zeros((audio.shape[0], sen.visual_states.size)) if visual is None
          else table(visual, model.means_v, model.vars_v, sen.visual_states))
    return la, lv


@pytest.mark.parametrize("free_end", [False, True])
@pytest.mark.parametrize("topology", TOPOLOGIES)
@pytest.mark.parametrize("kind", ["chmm", "phmm", "ihmm"])
def test_viterbi_matches_the_dense_oracle(kind, topology, free_end):
    n_states, max_async = topology
    model, rng = _model(kind, n_states, max_async, seed=5)
    phones = ["a", "b", "a", "c", "b", "b"]
    sa = model.sentence_arrays(phones, free_end=free_end)
    T_min = sa.sentence.min_duration
    Da, Dv = model.dims
    for T in (T_min, T_min + 1, T_min + 3, 2 * T_min, 4 * T_min):
        for audio_only in (False, True):
            audio = rng.normal(size=(T, Da))
            visual = None if audio_only else rng.normal(size=(T, Dv))
            la, lv = model.emission_tables(sa.sentence, audio, visual)
            ref_path, ref_lp = dense_viterbi(sa, la, lv)
            assert np.isfinite(ref_lp)
            path, lp = decoding.viterbi_path(sa, la, lv)
            np.testing.assert_allclose(lp, ref_lp, rtol=1e-12)
            np.testing.assert_array_equal(path, ref_path)


@pytest.mark.parametrize("topology", TOPOLOGIES)
def test_viterbi_with_zero_probability_arcs(topology):
    """Arcs of probability zero (-inf diagonal entries) are no arcs: states that need them to
    reach the end must still be decoded right (or be dead), and the path must avoid them."""
    n_states, max_async = topology
    model, rng = _model("phmm", n_states, max_async, seed=9)
    topo = model.topology
    arc_p = model.arc_p.copy()
    # In every phone, zero one arc that is neither the self loop nor the exit (rows keep an
    # exit route through the other arcs), and renormalise the rows.
    K = topo.n_states
    moves = [n for n, (j, i) in enumerate(topo.arcs) if j != i and i != K]
    for p in range(arc_p.shape[0]):
        arc_p[p, moves[(3 * p) % len(moves)]] = 0.0
        for j in range(K):
            row = topo.arcs[:, 0] == j
            arc_p[p, row] /= arc_p[p, row].sum()
    model.arc_p = arc_p
    phones = ["c", "a", "b", "a"]
    sa = model.sentence_arrays(phones)
    assert np.isneginf(sa.dia_lp).sum() > (sa.sentence.dia_arc < 0).sum()  # zeroed arcs
    T_min = sa.sentence.min_duration
    for T in (T_min, T_min + 1, T_min + 2, 3 * T_min):
        audio = rng.normal(size=(T, model.dims[0]))
        visual = rng.normal(size=(T, model.dims[1]))
        la, lv = model.emission_tables(sa.sentence, audio, visual)
        ref_path, ref_lp = dense_viterbi(sa, la, lv)
        path, lp = decoding.viterbi_path(sa, la, lv)
        if not np.isfinite(ref_lp):  # the zeroed arcs can lengthen the shortest path
            assert lp == -np.inf and (path == -1).all()
            continue
        np.testing.assert_allclose(lp, ref_lp, rtol=1e-12)
        np.testing.assert_array_equal(path, ref_path)


def test_viterbi_too_short_has_no_path():
    model, rng = _model("chmm", (3, 3), 2, seed=2)
    sa = model.sentence_arrays(["a", "b", "c"])
    T = sa.sentence.min_duration - 1
    la, lv = model.emission_tables(sa.sentence, rng.normal(size=(T, 2)), rng.normal(size=(T, 3)))
    assert dense_viterbi(sa, la, lv)[1] == -np.inf
    path, lp = decoding.viterbi_path(sa, la, lv)
    assert lp == -np.inf
    assert (path == -1).all()


def test_decode_follows_parameters_changed_in_place():
    """decode caches per-sentence emission operands and arrays; changing a mean, a variance
    or a transition in place (or rebinding it) must be seen by the next decode."""
    model, rng = _model("chmm", (3, 3), 2, seed=4)
    phones = ["b", "a", "c", "a"]
    T = 40
    audio, visual = rng.normal(size=(T, 2)), rng.normal(size=(T, 3))

    def check():
        sa = model.sentence_arrays(phones)
        la, lv = _scipy_tables(model, sa.sentence, audio, visual)
        ref_path, ref_lp = dense_viterbi(sa, la, lv)
        res = model.decode(audio, phones, visual)
        np.testing.assert_allclose(res.log_prob, ref_lp, rtol=1e-12)
        np.testing.assert_array_equal(res.joint_state, ref_path)
        K, st = model.topology.n_states, model.topology.states
        np.testing.assert_array_equal(res.phone_index, ref_path // K)
        np.testing.assert_array_equal(res.audio_state, st[ref_path % K, 0])
        np.testing.assert_array_equal(res.visual_state, st[ref_path % K, 1])
        return res.log_prob

    lps = [check()]
    model.means_a[1] += 0.7  # phone "b", audio chain
    lps.append(check())
    model.vars_v[0, 2] *= 3.0
    lps.append(check())
    model.arc_p[2] = model.arc_p[2] ** 2  # not normalised: any positive weights decode
    lps.append(check())
    model.means_v = model.means_v + 0.25  # rebinding
    lps.append(check())
    assert len(set(lps)) == len(lps)  # every change moved the score


def test_decode_in_threads_equals_serial():
    """The decode buffers are per thread: concurrent decodes of different utterances on one
    model set give the serial results."""
    model, rng = _model("chmm", (3, 3), 2, seed=6)
    utts = []
    for n in range(8):
        phones = [PHONES[i] for i in rng.integers(0, 3, size=3 + n % 4)]
        T = 9 * len(phones) + 7 * n
        utts.append((rng.normal(size=(T, 2)), phones, rng.normal(size=(T, 3))))
    serial = [model.decode(*u) for u in utts]
    out: dict[int, list] = {}

    def work(k: int) -> None:
        out[k] = [model.decode(*utts[(k + j) % len(utts)]) for j in range(12 * len(utts))]

    threads = [threading.Thread(target=work, args=(k,)) for k in range(4)]
    for th in threads:
        th.start()
    for th in threads:
        th.join()
    for k, results in out.items():
        for j, r in enumerate(results):
            ref = serial[(k + j) % len(utts)]
            np.testing.assert_array_equal(r.joint_state, ref.joint_state)
            assert r.log_prob == ref.log_prob


def test_decode_rejects_non_finite_frames_and_reads_any_layout():
    """Validation of both streams (one clear error, no traceback from the kernels), and
    inputs that are strided views or Fortran-ordered decode exactly like their copies."""
    from talkface.errors import ParameterError

    model, rng = _model("chmm", (3, 3), 2, seed=8)
    phones = ["a", "c", "b"]
    T = 35
    audio, visual = rng.normal(size=(T, 2)), rng.normal(size=(T, 3))
    ref = model.decode(audio, phones, visual)
    for stream, t, d, value in (("audio", 0, 1, np.nan), ("audio", T - 1, 0, np.inf),
                                ("visual", 17, 2, -np.inf), ("visual", 3, 0, np.nan)):
        a, v = audio.copy(), visual.copy()
        (a if stream == "audio" else v)[t, d] = value
        with pytest.raises(ParameterError, match=f"{stream} contains NaN or infinite values"):
            model.decode(a, phones, v)
    # A stream of weight zero is not evaluated, but it is still checked.
    import dataclasses

    model.config = dataclasses.replace(model.config, stream_weights=(1.0, 0.0))
    v = visual.copy()
    v[5, 1] = np.nan
    with pytest.raises(ParameterError, match="visual contains NaN or infinite values"):
        model.decode(audio, phones, v)
    model.config = dataclasses.replace(model.config, stream_weights=(1.0, 1.0))
    wide = np.zeros((T, 7))
    wide[:, 1:3], wide[:, 4:7] = audio, visual
    for a, v in ((wide[:, 1:3], wide[:, 4:7]), (np.asfortranarray(audio), visual[::-1][::-1])):
        res = model.decode(a, phones, v)
        np.testing.assert_array_equal(res.joint_state, ref.joint_state)
        assert res.log_prob == ref.log_prob


def _long_utterance(model, rng, n_phones, frames_per_phone):
    phones = [PHONES[i] for i in rng.integers(0, 3, size=n_phones)]
    T = frames_per_phone * n_phones
    return rng.normal(size=(T, 2)), phones, rng.normal(size=(T, 3))


def test_decode_buffers_are_released_after_a_long_item(monkeypatch):
    """A thread keeps at most DECODE_BUFFERS_KEPT_BYTES of decode buffers once a decode
    returns, whatever it needed; below that a repeated decode reuses its buffers; results are
    bit-identical to decoding with buffers never released, and equal the dense oracle."""
    from talkface.dbn import models

    model, rng = _model("chmm", (3, 3), 2, seed=11)
    short = _long_utterance(model, rng, 4, 9)
    long = _long_utterance(model, rng, 40, 12)  # 480 frames, 360 joint states

    def run() -> dict:
        out = {"short": model.decode(*short)}
        out["short_bytes"] = models.decode_buffer_bytes()
        kept = dict(models._decode_workspace()._buffers)
        out["again"] = model.decode(*short)
        out["reused"] = all(models._decode_workspace()._buffers[k] is v for k, v in kept.items())
        before = tracemalloc.get_traced_memory()[0]  # numpy reports its allocations
        out["long"] = model.decode(*long)
        out["long_traced"] = tracemalloc.get_traced_memory()[0] - before
        out["long_bytes"] = models.decode_buffer_bytes()
        out["short_after"] = model.decode(*short)
        return out

    def in_thread() -> dict:  # the buffers are per thread: each run starts with none
        box: dict = {}
        th = threading.Thread(target=lambda: box.update(run()))
        th.start()
        th.join()
        return box

    for u in (short, long):  # the model set's sentence caches (shared by threads) warmed
        model.decode(*u)
    monkeypatch.setattr(models, "DECODE_BUFFERS_KEPT_BYTES", float("inf"))
    tracemalloc.start()
    try:
        kept_all = in_thread()
        monkeypatch.setattr(models, "DECODE_BUFFERS_KEPT_BYTES", 2 * kept_all["short_bytes"])
        bounded = in_thread()
    finally:
        tracemalloc.stop()
    need = kept_all["long_bytes"]
    cap = 2 * kept_all["short_bytes"]
    assert need > 4 * cap  # the long item needs far more than is kept
    assert bounded["long_bytes"] <= cap
    # What the long decode left allocated, measured independently (tracemalloc): the growth
    # of the kept buffers, the result (4 int64 arrays of T) and < 10 kB of Python objects.
    result_bytes = 4 * 8 * long[0].shape[0]
    for run in (kept_all, bounded):
        grown = run["long_bytes"] - run["short_bytes"]
        assert abs(run["long_traced"] - result_bytes - grown) < 16_384
    assert bounded["short_bytes"] == kept_all["short_bytes"] and bounded["reused"]
    for key in ("short", "again", "long", "short_after"):
        a, b = bounded[key], kept_all[key]
        np.testing.assert_array_equal(a.joint_state, b.joint_state)
        assert a.log_prob == b.log_prob
    sa = model.sentence_arrays(long[1])
    ref_path, ref_lp = dense_viterbi(sa, *_scipy_tables(model, sa.sentence, long[0], long[2]))
    np.testing.assert_array_equal(bounded["long"].joint_state, ref_path)
    np.testing.assert_allclose(bounded["long"].log_prob, ref_lp, rtol=1e-12)


def test_sentence_caches_are_bounded_by_bytes(monkeypatch):
    """A model set's sentence caches hold at most _SENTENCE_CACHE_BYTES of arrays each, however
    many distinct long items it decodes (their byte counts checked against a recount of what
    the entries hold), and decoding with them bounded gives the same bits as unbounded."""
    from talkface.dbn import models

    model, rng = _model("chmm", (3, 3), 2, seed=12)
    items = [_long_utterance(model, rng, 30, 6) for _ in range(12)]
    unbounded = [model.decode(*u) for u in items]
    caches = (model._cache, model._arcs_cache, model._gauss_cache)
    full = [c.nbytes for c in caches]
    assert all(len(c) == len(items) for c in caches)
    bound = 3 * max(full) // len(items)  # about three entries of the largest cache
    monkeypatch.setattr(models, "_SENTENCE_CACHE_BYTES", bound)
    fresh, _ = _model("chmm", (3, 3), 2, seed=12)
    caches = (fresh._cache, fresh._arcs_cache, fresh._gauss_cache)
    def held(entry) -> int:  # the arrays an entry holds and owns, now
        fields = entry if isinstance(entry, tuple) else vars(entry).values()
        return sum(v.nbytes for v in fields if isinstance(v, np.ndarray) and v.base is None)

    for u, ref in zip(items, unbounded, strict=True):
        res = fresh.decode(*u)
        for c in caches:
            newest, counted = c.last
            others = sum(held(e) for k, e in c.items() if k != newest)
            assert c.nbytes == others + counted <= bound
            assert held(c[newest]) <= 3 * counted  # what it computed since it was stored
        np.testing.assert_array_equal(res.joint_state, ref.joint_state)
        assert res.log_prob == ref.log_prob
    assert len(fresh._cache) < len(items)  # it really was emptied on the way
