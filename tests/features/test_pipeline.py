"""The corpus feature pipeline: frame segmentation, alignment, cache keyed by content."""

from __future__ import annotations

import numpy as np
import pytest
from corpus_helpers import mini_corpus

from talkface.corpus import load_corpus
from talkface.corpus.formats import Segment, read_textgrid, write_textgrid
from talkface.features.pipeline import corpus_features, frame_segments


def test_frame_segments_cover_all_frames():
    segs = [Segment("sil", 0.0, 0.101), Segment("a", 0.101, 0.105), Segment("b", 0.105, 0.30),
            Segment("sil", 0.30, 0.5)]
    out = frame_segments(segs, n_frames=61)
    assert out[0][1] == 0 and out[-1][2] == 61
    assert all(a[2] == b[1] for a, b in zip(out[:-1], out[1:], strict=True))
    # "a" lasts 4 ms, shorter than a frame: its frames (none) go to the neighbour
    assert [p for p, _, _ in out] == ["sil", "b", "sil"]
    # frame k belongs to the segment containing k / 120 s
    assert out[0] == ("sil", 0, 13) and out[1] == ("b", 13, 36)


def test_frame_segments_merge_repeated_labels():
    segs = [Segment("sil", 0, 0.1), Segment("sil", 0.1, 0.2), Segment("a", 0.2, 0.3)]
    assert frame_segments(segs, 36) == [("sil", 0, 24), ("a", 24, 36)]


def test_corpus_features_shapes_and_cache(tmp_path):
    c = mini_corpus(tmp_path / "c", n=2)
    corpus = load_corpus(c)
    cache = tmp_path / "cache"
    feats, failures, n_cached = corpus_features(corpus, cache_dir=cache)
    assert not failures and n_cached == 0 and len(feats) == 2
    for f in feats.values():
        T = f.n_frames
        assert f.lpcc.shape == (T, 15) and f.lsp.shape == (T, 17)
        assert f.vdisp.shape == (T, 3 * len(f.labels))
        assert "NR" not in f.labels and "EBL" not in f.labels
        assert f.segments[0][1] == 0 and f.segments[-1][2] == T
        assert np.isfinite(f.vdisp).all() and np.isfinite(f.lpcc).all()
    again, _, n_cached = corpus_features(corpus, cache_dir=cache)
    assert n_cached == 2
    for uid in feats:
        np.testing.assert_array_equal(again[uid].vdisp, feats[uid].vdisp)
    # editing one label file recomputes that utterance only
    tg = corpus.utterances[0].labels
    segs = read_textgrid(tg)
    segs[1] = Segment(segs[1].label, segs[1].start + 0.01, segs[1].end)
    segs[0] = Segment(segs[0].label, segs[0].start, segs[0].end + 0.01)
    write_textgrid(tg, segs)
    _, _, n_cached = corpus_features(load_corpus(c), cache_dir=cache)
    assert n_cached == 1


def test_bad_utterance_is_reported_not_fatal(tmp_path):
    c = mini_corpus(tmp_path / "c", n=2)
    corpus = load_corpus(c)
    bad = corpus.utterances[1].audio
    bad.write_bytes(bad.read_bytes()[:500])
    feats, failures, _ = corpus_features(corpus, use_cache=False)
    assert list(failures) == [corpus.utterances[1].id]
    assert failures[corpus.utterances[1].id].startswith(str(bad))
    assert list(feats) == [corpus.utterances[0].id]


def test_extract_audio_features_writes_a_versioned_file(tmp_path, fixtures_dir):
    from talkface.audio import load_audio
    from talkface.errors import ModelFormatError
    from talkface.features.acoustic import AcousticConfig, acoustic_features
    from talkface.features.pipeline import extract_audio_features, load_audio_features

    wav = fixtures_dir / "arctic" / "arctic_a0007.wav"
    cfg = AcousticConfig(deltas=True)
    feats, sr = extract_audio_features(wav, tmp_path / "f.npz", cfg)
    y, sr_direct = load_audio(wav)
    direct = acoustic_features(y, sr_direct, config=cfg)
    arrays, meta = load_audio_features(tmp_path / "f.npz")
    assert sr == sr_direct and int(arrays["sample_rate"]) == sr
    for k, v in direct.items():
        np.testing.assert_array_equal(arrays[k], v)
        np.testing.assert_array_equal(feats[k], v)
    assert meta["config"]["deltas"] is True and meta["source"] == str(wav)
    raw = bytearray((tmp_path / "f.npz").read_bytes())
    raw[len(raw) // 2] ^= 0xFF
    (tmp_path / "g.npz").write_bytes(bytes(raw))
    with pytest.raises(ModelFormatError):
        load_audio_features(tmp_path / "g.npz")


def test_batches_cover_the_work_in_order():
    from talkface.features.pipeline import _batches

    for n in (0, 1, 5, 7, 8, 9, 31, 64, 320, 1001):
        for workers in (1, 2, 3, 16):
            todo = list(range(n))
            got = _batches(todo, workers)
            assert [j for b in got for j in b] == todo  # every utterance once, in order
            assert all(1 <= len(b) <= 16 for b in got)
            assert len(got) >= min(n, 4 * workers)  # enough batches to keep the workers busy


def test_batched_workers_give_the_serial_features_and_plain_cache_files(tmp_path):
    import zipfile

    c = mini_corpus(tmp_path / "c", n=9)
    corpus = load_corpus(c)
    bad = corpus.utterances[4]
    bad.audio.write_bytes(bad.audio.read_bytes()[:500])
    serial, fail_1, _ = corpus_features(corpus, use_cache=False)
    cache = tmp_path / "cache"
    pooled, fail_2, n_cached = corpus_features(corpus, n_jobs=2, cache_dir=cache)
    assert n_cached == 0 and list(fail_1) == list(fail_2) == [bad.id]
    assert list(pooled) == list(serial) == [u.id for u in corpus.utterances if u is not bad]
    for uid, f in serial.items():
        for name in ("lpcc", "lsp", "markers", "vdisp", "filled"):
            np.testing.assert_array_equal(getattr(pooled[uid], name), getattr(f, name))
        assert pooled[uid].segments == f.segments
    files = sorted(cache.glob("*.npz"))
    assert len(files) == 8
    for p in files:
        with zipfile.ZipFile(p) as z:  # the standard library's reader: stored, not deflated
            assert {i.compress_type for i in z.infolist()} == {zipfile.ZIP_STORED}
        uid = p.name.split("-")[0]
        with np.load(p) as raw:
            np.testing.assert_array_equal(raw["markers"], serial[uid].markers)
    again, _, n_cached = corpus_features(corpus, n_jobs=2, cache_dir=cache)
    assert n_cached == 8 and list(again) == list(serial)


def test_torn_or_emptied_cache_files_are_recomputed(tmp_path):
    """The cache is written without syncing to the disk (io.atomic_output durable=False): what
    a machine crash can leave, an empty file or one cut short or damaged, fails its checksum
    and that utterance alone is computed again, to the same features, and rewritten."""
    c = mini_corpus(tmp_path / "c", n=4)
    cache = tmp_path / "cache"
    first, _, _ = corpus_features(load_corpus(c), cache_dir=cache)
    files = sorted(cache.glob("*.npz"))
    assert len(files) == 4
    files[0].write_bytes(b"")
    files[1].write_bytes(files[1].read_bytes()[:3000])
    raw = bytearray(files[2].read_bytes())
    raw[len(raw) // 2] ^= 0x40
    files[2].write_bytes(bytes(raw))
    again, failures, n_cached = corpus_features(load_corpus(c), cache_dir=cache)
    assert not failures and n_cached == 1 and list(again) == list(first)
    for uid, f in first.items():
        np.testing.assert_array_equal(again[uid].markers, f.markers)
        np.testing.assert_array_equal(again[uid].lsp, f.lsp)
    _, _, n_cached = corpus_features(load_corpus(c), cache_dir=cache)
    assert n_cached == 4


def test_a_cache_filled_by_other_feature_code_is_not_served(tmp_path, monkeypatch):
    """The cache key covers the source that computes the features, not a hand-bumped version:
    a cleaning change that moved markers by 0.09 mm once kept the same key and the old
    features were served (FEATURES_VERSION stayed 1)."""
    from talkface.features import pipeline

    c = mini_corpus(tmp_path / "c", n=2)
    cache = tmp_path / "cache"
    _, _, n_cached = corpus_features(load_corpus(c), cache_dir=cache)
    assert n_cached == 0
    _, _, n_cached = corpus_features(load_corpus(c), cache_dir=cache)
    assert n_cached == 2
    monkeypatch.setattr(pipeline, "feature_code_digest", lambda root=None: "other code")
    _, _, n_cached = corpus_features(load_corpus(c), cache_dir=cache)
    assert n_cached == 0


def test_the_feature_code_digest_covers_the_feature_and_reader_sources(tmp_path):
    import shutil
    from pathlib import Path

    import talkface
    from talkface.features.pipeline import feature_code_digest

    src = Path(talkface.__file__).resolve().parent
    copy = tmp_path / "talkface"
    shutil.copytree(src, copy, ignore=shutil.ignore_patterns("__pycache__"))
    base = feature_code_digest(copy)
    assert base == feature_code_digest(src) and len(base) == 64
    for rel in ("features/optical/clean.py", "features/acoustic.py", "corpus/formats.py",
                "signal.py", "geometry.py"):
        f = copy / rel
        text = f.read_bytes()
        f.write_bytes(text + b"\n# changed\n")
        feature_code_digest.cache_clear()
        assert feature_code_digest(copy) != base, rel
        f.write_bytes(text)
        feature_code_digest.cache_clear()
        assert feature_code_digest(copy) == base
    # code that does not compute features leaves the cache alone
    (copy / "model.py").write_bytes(b"# another model\n")
    feature_code_digest.cache_clear()
    assert feature_code_digest(copy) == base
