"""The phone-loop recogniser against brute force over every phone sequence."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from oracles import random_model

from talkface.dbn.recognition import PhoneBigram, edit_distance, recognize_phones
from talkface.errors import ParameterError


def brute_force(dbn, audio, bigram, lm_weight, penalty):
    """max over phone sequences of (best segmentation's score + weighted LM + penalties)."""
    start, nxt, end = bigram.log_probs()
    index = {p: i for i, p in enumerate(bigram.phones)}
    T = len(audio)
    best = (-np.inf, None)
    min_dur = dbn.topology.min_duration
    for n in range(1, T // min_dur + 1):
        for seq in itertools.product(dbn.phones, repeat=n):
            res = dbn.decode_audio_only(audio, list(seq))
            ids = [index[p] for p in seq]
            lm = start[ids[0]] + sum(nxt[a, b] for a, b in itertools.pairwise(ids)) + end[ids[-1]]
            score = res.log_prob + lm_weight * lm + penalty * n
            if score > best[0]:
                best = (score, res.segments())
    return best


@pytest.mark.parametrize("kind", ["ihmm", "chmm", "phmm"])
@pytest.mark.parametrize("lm_weight,penalty", [(1.0, 0.0), (5.0, -2.0)])
def test_recogniser_finds_the_best_sequence_and_segmentation(kind, lm_weight, penalty, rng):
    dbn = random_model(kind, ["a", "b", "sil"], n_states=(2, 2), max_async=1, dims=(2, 2),
                       rng=rng, spread=1.0)
    bigram = PhoneBigram.from_sequences(dbn.phones, [["sil", "a", "b", "sil"], ["a", "a"]])
    audio = rng.normal(size=(7, 2))
    segs, score = recognize_phones(dbn, audio, bigram, lm_weight=lm_weight,
                                   insertion_penalty=penalty)
    want_score, want_segs = brute_force(dbn, audio, bigram, lm_weight, penalty)
    assert score == pytest.approx(want_score, abs=1e-9)
    assert segs == want_segs
    assert segs[0][1] == 0 and segs[-1][2] == 7


def test_recogniser_reads_speech_sampled_from_the_models(rng):
    from oracles import sample_utterance

    dbn = random_model("chmm", ["a", "b", "c"], dims=(3, 2), rng=rng, spread=4.0,
                       var_range=(0.2, 0.4))
    truth = ["a", "b", "c", "a", "c", "b"]
    audio, _, _, segs = sample_utterance(dbn, truth, rng)
    got, _ = recognize_phones(dbn, audio, None, lm_weight=0.0)
    assert [p for p, _, _ in got] == truth
    # boundaries within two frames of the sampled ones
    assert max(abs(a[1] - b[1]) for a, b in zip(got, segs, strict=True)) <= 2


def test_a_phone_may_follow_itself(rng):
    # three short "a"s score better than one long one: the segments must say so
    dbn = random_model("chmm", ["a", "b"], n_states=(2, 2), max_async=1, dims=(2, 2),
                       rng=np.random.default_rng(0))
    audio = np.tile(dbn.means_a[0], (3, 1))
    segs, score = recognize_phones(dbn, audio, None, lm_weight=0.0)
    phones = [p for p, _, _ in segs]
    assert score == pytest.approx(dbn.decode_audio_only(audio, phones).log_prob, abs=1e-9)
    assert phones == ["a", "a", "a"] and [s[1] for s in segs] == [0, 2, 4]


@pytest.mark.parametrize("seed", range(20))
def test_returned_segments_score_what_the_recogniser_says(seed):
    rng = np.random.default_rng(seed)
    dbn = random_model("phmm", ["a", "b", "c"], n_states=(2, 2), max_async=1, dims=(2, 2),
                       rng=rng, spread=1.0)
    audio = rng.normal(size=(int(rng.integers(4, 14)), 2))
    segs, score = recognize_phones(dbn, audio, None, lm_weight=0.0)
    phones = [p for p, _, _ in segs]
    assert score == pytest.approx(dbn.decode_audio_only(audio, phones).log_prob, abs=1e-9)
    assert segs == dbn.decode_audio_only(audio, phones).segments()


def test_bigram_counts_round_trip_and_normalise():
    bg = PhoneBigram.from_sequences(["a", "b"], [["a", "b", "b"], ["b"]])
    assert bg.counts[2].tolist() == [1, 1, 0]  # starts
    assert bg.counts[:, 2].tolist() == [0, 2, 0]  # ends
    again = PhoneBigram.from_dict(bg.to_dict())
    np.testing.assert_array_equal(again.counts, bg.counts)
    start, nxt, end = bg.log_probs()
    assert np.exp(start).sum() == pytest.approx(1.0)
    np.testing.assert_allclose(np.exp(nxt).sum(1) + np.exp(end), 1.0)
    with pytest.raises(ParameterError, match="bigram"):
        PhoneBigram.from_dict({"phones": ["a"], "counts": [[1]]})
    with pytest.raises(ParameterError, match="smoothing"):
        PhoneBigram.from_sequences(["a", "b", "c"], [["a", "b"]], smoothing=0.0)
    frac = PhoneBigram(("a",), np.array([[0.5, 1.0], [2.0, 0.0]]))
    np.testing.assert_array_equal(PhoneBigram.from_dict(frac.to_dict()).counts, frac.counts)


def test_edit_distance():
    assert edit_distance("kitten", "sitting") == 3
    assert edit_distance([], ["a"]) == 1 and edit_distance(["a", "b"], ["a", "b"]) == 0


def test_recogniser_rejects_bad_audio(rng):
    dbn = random_model("chmm", ["a"], rng=rng)
    with pytest.raises(ParameterError, match="audio"):
        recognize_phones(dbn, np.zeros((5, 7)))
    with pytest.raises(ParameterError, match="too few"):
        recognize_phones(dbn, np.zeros((1, 2)))
    with pytest.raises(ParameterError, match="no entry for the model's phones a"):
        recognize_phones(dbn, np.zeros((5, 2)), PhoneBigram.from_sequences(["b"], []))
