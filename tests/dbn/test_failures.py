"""Ill-formed calls raise talkface errors with messages that say what is wrong."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from oracles import random_model

from talkface.dbn import DBNConfig
from talkface.errors import DataError, ParameterError


@pytest.fixture
def model(rng):
    return random_model("chmm", ("sil", "a", "b"), (3, 3), 1, rng=rng)


def test_unknown_phones_are_all_listed_with_the_phone_set(model, rng):
    audio = rng.normal(size=(30, 2))
    with pytest.raises(ParameterError, match=r"'x', 'zz'.*phone set is sil a b"):
        model.decode_audio_only(audio, ["sil", "zz", "a", "x", "zz"])


@pytest.mark.parametrize(
    ("method", "kwargs"),
    [("decode_audio_only", {}), ("posteriors", {}), ("decode_causal", {}),
     ("forced_align", {})],
)
def test_bad_audio_shapes(model, rng, method, kwargs):
    with pytest.raises(ParameterError, match=r"audio must have shape \(T, 2\)"):
        getattr(model, method)(rng.normal(size=(30, 3)), ["a"], **kwargs)
    with pytest.raises(ParameterError, match="NaN"):
        getattr(model, method)(np.full((30, 2), np.nan), ["a"], **kwargs)


def test_too_short_and_mismatched(model, rng):
    with pytest.raises(ParameterError, match="need at least 9"):
        model.decode_audio_only(rng.normal(size=(8, 2)), ["sil", "a", "sil"])
    assert model.log_likelihood(rng.normal(size=(8, 2)), ["sil", "a", "sil"]) == -np.inf
    with pytest.raises(ParameterError, match="same number of frames"):
        model.posteriors(rng.normal(size=(20, 2)), ["a"], visual=rng.normal(size=(19, 3)))
    with pytest.raises(ParameterError, match="non-empty"):
        model.decode_audio_only(rng.normal(size=(20, 2)), [])


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [({"n_states": (3,)}, "n_states"), ({"var_floor": 0.0}, "var_floor"),
     ({"stream_weights": (1.0, -1.0)}, "stream_weights"), ({"tol": 0.0}, "tol"),
     ({"n_iter_init": -1}, "n_iter_init"), ({"trans_floor": 0.5}, "trans_floor"),
     ({"n_states": (2, 4), "max_async": 1}, "max_async")],
)
def test_bad_config(kwargs, match):
    with pytest.raises(ParameterError, match=match):
        DBNConfig(**kwargs)


def test_forced_alignment_covers_the_utterance(model, rng):
    from oracles import sample_utterance

    phones = ["sil", "a", "b", "a", "sil"]
    audio, _, path, segs = sample_utterance(model, phones, rng)
    out = model.forced_align(audio, phones)
    assert [p for p, _, _ in out] == phones
    assert out[0][1] == 0 and out[-1][2] == audio.shape[0]
    assert all(e1 == s2 for (_, _, e1), (_, s2, _) in zip(out[:-1], out[1:], strict=True))
    assert all(e - s >= 3 for _, s, e in out)


def test_visual_mean_path_follows_the_decoded_states(model, rng):
    from oracles import sample_utterance

    phones = ["sil", "b", "a"]
    audio, _, _, _ = sample_utterance(model, phones, rng)
    dec = model.decode_audio_only(audio, phones)
    path = model.visual_mean_path(dec)
    assert path.shape == (audio.shape[0], model.dims[1])
    for t in range(audio.shape[0]):
        expect = model.visual_means(phones[dec.phone_index[t]])[dec.visual_state[t]]
        np.testing.assert_array_equal(path[t], expect)
    # A result whose chains disagree everywhere: the path follows the visual chain.
    T = audio.shape[0]
    skewed = dataclasses.replace(dec, audio_state=np.zeros(T, dtype=np.int64),
                                 visual_state=np.ones(T, dtype=np.int64))
    ids = model.phone_ids(phones)
    np.testing.assert_array_equal(model.visual_mean_path(skewed),
                                  model.means_v[ids[dec.phone_index], 1])


def test_causal_decoding_of_an_impossible_utterance_raises_not_minus_inf(model, rng):
    """With a zero exit probability no path ends: the causal decoder says so."""
    model.arc_p[:, -1] = 0.0
    with pytest.raises(DataError, match="probability zero"):
        model.decode_causal(rng.normal(size=(20, 2)), ["sil", "a"])
