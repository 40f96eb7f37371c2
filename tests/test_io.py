"""Versioned npz artefacts and atomic outputs."""

from __future__ import annotations

import os
import stat

import numpy as np
import pytest

from talkface.errors import ModelFormatError, ParameterError
from talkface.io import atomic_output, load_artifact, save_artifact


def test_roundtrip_and_checks(tmp_path, rng):
    a = {"w": rng.normal(size=(3, 4)), "i": np.arange(5, dtype=np.int32)}
    p = save_artifact(tmp_path / "x.npz", kind="thing", version=2, arrays=a, meta={"k": [1, 2]})
    back, meta = load_artifact(p, kind="thing", versions=(1, 2))
    assert meta == {"k": [1, 2]}
    for k in a:
        np.testing.assert_array_equal(back[k], a[k])
    with pytest.raises(ModelFormatError, match="holds a 'thing', expected a 'other'"):
        load_artifact(p, kind="other", versions=2)
    with pytest.raises(ModelFormatError, match="format version 2 .* not supported"):
        load_artifact(p, kind="thing", versions=1)
    raw = bytearray(p.read_bytes())
    raw[len(raw) // 2] ^= 0x01
    (tmp_path / "bad.npz").write_bytes(bytes(raw))
    with pytest.raises(ModelFormatError):
        load_artifact(tmp_path / "bad.npz", kind="thing", versions=2)
    (tmp_path / "cut.npz").write_bytes(p.read_bytes()[:100])
    with pytest.raises(ModelFormatError, match="cut.npz"):
        load_artifact(tmp_path / "cut.npz", kind="thing", versions=2)
    with pytest.raises(ParameterError, match="dtype object"):
        save_artifact(tmp_path / "o.npz", kind="t", version=1,
                      arrays={"o": np.array([object()], dtype=object)})


def test_atomic_output_leaves_nothing_on_error_and_normal_permissions(tmp_path):
    target = tmp_path / "out.txt"
    target.write_text("old")
    with pytest.raises(RuntimeError), atomic_output(target) as tmp:
        tmp.write_text("half")
        raise RuntimeError("boom")
    assert target.read_text() == "old"
    assert [p.name for p in tmp_path.iterdir()] == ["out.txt"]
    with atomic_output(target) as tmp:
        tmp.write_text("new")
    assert target.read_text() == "new"
    mask = os.umask(0)
    os.umask(mask)
    assert stat.S_IMODE(target.stat().st_mode) == 0o666 & ~mask


def test_uncompressed_artefact_stores_its_members_and_reads_back_the_same(tmp_path, rng):
    import zipfile

    a = {"w": rng.normal(size=(40, 7)), "m": rng.random((5, 3)) < 0.5}
    packed = save_artifact(tmp_path / "z.npz", kind="thing", version=1, arrays=a, meta={"k": 1})
    plain = save_artifact(tmp_path / "s.npz", kind="thing", version=1, arrays=a, meta={"k": 1},
                          compress=False)
    # the zip directory, read by the standard library: deflated members vs stored ones
    with zipfile.ZipFile(packed) as z:
        assert {i.compress_type for i in z.infolist()} == {zipfile.ZIP_DEFLATED}
    with zipfile.ZipFile(plain) as z:
        assert {i.compress_type for i in z.infolist()} == {zipfile.ZIP_STORED}
        assert z.getinfo("w.npy").compress_size == z.getinfo("w.npy").file_size
    for p in (packed, plain):
        back, meta = load_artifact(p, kind="thing", versions=1)
        assert meta == {"k": 1}
        with np.load(p) as raw:  # any npz reader
            for k in a:
                np.testing.assert_array_equal(back[k], a[k])
                np.testing.assert_array_equal(raw[k], a[k])
    # a stored member is checked like a deflated one: one flipped bit is refused
    raw = bytearray(plain.read_bytes())
    with zipfile.ZipFile(plain) as z:
        info = z.getinfo("w.npy")
    raw[info.header_offset + 30 + len(info.filename) + len(info.extra) + 200] ^= 0x01
    (tmp_path / "bad.npz").write_bytes(bytes(raw))
    with pytest.raises(ModelFormatError, match="bad.npz"):
        load_artifact(tmp_path / "bad.npz", kind="thing", versions=1)


def test_only_a_durable_output_is_synced_to_the_disk(tmp_path, monkeypatch):
    """atomic_output syncs the file and its folder before and after the rename; with
    durable=False (the feature cache) it does neither and the file is written the same."""
    synced = []
    real = os.fsync
    monkeypatch.setattr(os, "fsync", lambda fd: synced.append(fd) or real(fd))
    with atomic_output(tmp_path / "d.txt") as tmp:
        tmp.write_text("kept")
    assert len(synced) == 2 and (tmp_path / "d.txt").read_text() == "kept"
    synced.clear()
    p = save_artifact(tmp_path / "c.npz", kind="t", version=1, arrays={"w": np.arange(3.0)},
                      durable=False)
    assert synced == []
    np.testing.assert_array_equal(load_artifact(p, kind="t", versions=1)[0]["w"], np.arange(3.0))
    assert sorted(q.name for q in tmp_path.iterdir()) == ["c.npz", "d.txt"]
