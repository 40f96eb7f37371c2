"""Saving and loading phone DBN sets: npz + versioned JSON header, no pickle."""

from __future__ import annotations

import json
import zipfile

import numpy as np
import pytest
from oracles import random_model

from talkface.dbn import PhoneDBNSet
from talkface.errors import ModelFormatError
from talkface.io import load_artifact, save_artifact


@pytest.mark.parametrize("kind", ["ihmm", "chmm", "phmm"])
def test_roundtrip(tmp_path, rng, kind):
    model = random_model(kind, ("sil", "a", "b"), (3, 3), 2, rng=rng)
    model.meta = {"backoff": [{"phone": "a", "what": "x"}], "tokens": {"a": 1}}
    path = model.save(tmp_path / "m.npz")
    back = PhoneDBNSet.load(path)
    assert back.phones == model.phones and back.config == model.config
    assert back.meta == model.meta
    for name in model._ARRAYS:
        np.testing.assert_array_equal(getattr(back, name), getattr(model, name))
    audio = rng.normal(size=(20, 2))
    assert back.log_likelihood(audio, ["sil", "a", "sil"]) == model.log_likelihood(
        audio, ["sil", "a", "sil"])
    with zipfile.ZipFile(path) as z:  # data only: every member is a plain .npy
        assert all(n.endswith(".npy") for n in z.namelist())


def test_changed_byte_is_detected(tmp_path, rng):
    path = random_model("chmm", ("a", "b"), rng=rng).save(tmp_path / "m.npz")
    arrays, meta = load_artifact(path, kind="dbn-model", versions=1)
    # Rewrite one array with a changed value but the old header: the checksum catches it.
    with np.load(path) as z:
        members = {n: z[n] for n in z.files}
    members["means_a"] = members["means_a"].copy()
    members["means_a"].flat[3] += 1e-9
    np.savez(tmp_path / "bad.npz", **members)
    with pytest.raises(ModelFormatError, match="checksum"):
        PhoneDBNSet.load(tmp_path / "bad.npz")
    raw = bytearray(path.read_bytes())
    raw[len(raw) // 2] ^= 0xFF
    (tmp_path / "flip.npz").write_bytes(bytes(raw))
    with pytest.raises(ModelFormatError):
        PhoneDBNSet.load(tmp_path / "flip.npz")


def test_other_version_or_kind_is_refused(tmp_path, rng):
    model = random_model("phmm", ("a", "b"), rng=rng)
    arrays = {n: getattr(model, n) for n in model._ARRAYS}
    meta = {"config": model.config.to_dict(), "phones": list(model.phones), "training": {}}
    save_artifact(tmp_path / "v2.npz", kind="dbn-model", version=2, arrays=arrays, meta=meta)
    with pytest.raises(ModelFormatError, match="version 2"):
        PhoneDBNSet.load(tmp_path / "v2.npz")
    save_artifact(tmp_path / "k.npz", kind="optical-transform", version=1, arrays=arrays,
                  meta=meta)
    with pytest.raises(ModelFormatError, match="expected a 'dbn-model'"):
        PhoneDBNSet.load(tmp_path / "k.npz")
    bad = dict(arrays, arc_p=arrays["arc_p"][:, :-1])
    save_artifact(tmp_path / "s.npz", kind="dbn-model", version=1, arrays=bad, meta=meta)
    with pytest.raises(ModelFormatError, match="arc_p"):
        PhoneDBNSet.load(tmp_path / "s.npz")
    meta_bad = json.loads(json.dumps(meta))
    meta_bad["config"]["kind"] = "hmm"
    save_artifact(tmp_path / "c.npz", kind="dbn-model", version=1, arrays=arrays, meta=meta_bad)
    with pytest.raises(ModelFormatError, match="metadata"):
        PhoneDBNSet.load(tmp_path / "c.npz")


def test_sentence_arrays_follow_changes_of_the_transitions(rng):
    model = random_model("chmm", ("a", "b"), (3, 3), 1, rng=rng)
    phones = ["a", "b", "a"]
    before = model.sentence_arrays(phones)
    np.testing.assert_array_equal(before.flat, model.arc_p.reshape(-1))
    model.arc_p[0, 0] *= 0.5  # edited in place
    model.arc_p[0, 1] += model.arc_p[0, 0]
    after = model.sentence_arrays(phones)
    np.testing.assert_array_equal(after.flat, model.arc_p.reshape(-1))
    model.arc_p = model.arc_p.copy() * 1.0  # rebound (same values): still consistent
    model.arc_p[1, 0] = 0.25
    np.testing.assert_array_equal(model.sentence_arrays(phones).flat, model.arc_p.reshape(-1))
