"""Issue 13, point 3: checks of meaning, not just of form, on every kind of input.

Each test builds the bad input the issue names (or one like it), and checks the outcome the
docs/robustness.md table promises: a one-line DataError naming the file and the problem, or a
repair with a notice, never a silently wrong result.
"""

from __future__ import annotations

import json
import logging
import shutil
import struct
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import soundfile as sf
from corpus_helpers import REPO, builtin_or_skip, mini_corpus

from talkface.audio import load_audio, match_model_rate
from talkface.corpus.formats import (
    Segment,
    parse_textgrid,
    read_c3d,
    read_htk_lab,
    read_textgrid,
    write_c3d,
    write_textgrid,
)
from talkface.corpus.layout import CorpusSpec, check_corpus, screen_markers
from talkface.errors import DataError, ModelFormatError

MODEL = REPO / "data" / "models" / "chmm-3x3-a1"


def run(*args):
    return subprocess.run([sys.executable, "-m", "talkface.cli", *map(str, args)],
                          capture_output=True, text=True)


def _segments(n=24, seed=0):
    rng = np.random.default_rng(seed)
    t = np.concatenate([[0.0], np.cumsum(rng.uniform(0.03, 0.2, n))])
    return [Segment(f"p{i % 7}", float(t[i]), float(t[i + 1])) for i in range(n)]


# -- TextGrid ----------------------------------------------------------------------------------

@pytest.mark.parametrize("fmt", ["short_textgrid", "long_textgrid"])
def test_textgrid_cut_in_half_is_refused(tmp_path, fmt):
    from praatio import textgrid

    segs = _segments()
    tg = textgrid.Textgrid()
    tg.addTier(textgrid.IntervalTier("phones", [(s.start, s.end, s.label) for s in segs],
                                     0.0, segs[-1].end))
    full = tmp_path / "full.TextGrid"
    tg.save(str(full), format=fmt, includeBlankSpaces=True)
    assert len(read_textgrid(full)) == 24
    raw = full.read_bytes()
    cut = tmp_path / "cut.TextGrid"
    cut.write_bytes(raw[: len(raw) // 2])
    with pytest.raises(DataError, match=r"truncated TextGrid: tier 'phones' declares 24 entries"):
        read_textgrid(cut)


def test_textgrid_nan_time_is_refused(tmp_path):
    p = write_textgrid(tmp_path / "a.TextGrid", _segments(5))
    text = p.read_text().splitlines()
    k = next(i for i, line in enumerate(text) if line.strip() == '"p0"')
    text[k + 1] = "nan"  # the start of the second interval
    p.write_text("\n".join(text))
    with pytest.raises(DataError, match="not finite"):
        read_textgrid(p)


def test_textgrid_overlap_and_outside_tier_are_refused(tmp_path):
    p = write_textgrid(tmp_path / "a.TextGrid", _segments(5))
    lines = p.read_text().splitlines()
    k = next(i for i, line in enumerate(lines) if line.strip() == '"p0"')
    lines[k + 1] = str(float(lines[k - 1]) - 0.01)  # starts before the first one ends
    p.write_text("\n".join(lines))
    with pytest.raises(DataError, match="overlaps the one before"):
        read_textgrid(p)


def test_textgrid_reader_agrees_with_praatio_on_real_files(realdata_dir):
    from praatio import textgrid

    files = sorted((realdata_dir / "speech").glob("*.TextGrid"))
    assert len(files) >= 3
    for f in files:
        ref = textgrid.openTextgrid(str(f), includeEmptyIntervals=True)
        tier = next(n for n in ref.tierNames if n in ("phone", "phones"))
        _, _, tiers = parse_textgrid(f)
        assert [t.name for t in tiers] == list(ref.tierNames)
        for t in tiers:
            theirs = ref.getTier(t.name).entries
            if t.kind == "IntervalTier":
                assert t.entries == [(e.start, e.end, e.label) for e in theirs]
            else:
                assert t.entries == [(e.time, e.time, e.label) for e in theirs]
        # the phone tier with its gaps filled by silence: contiguous from xmin to xmax
        segs = read_textgrid(f, tier=tier)
        assert all(a.end == b.start for a, b in zip(segs[:-1], segs[1:], strict=True))


# -- HTK labels --------------------------------------------------------------------------------

def test_htk_lab_in_integer_milliseconds_is_detected(tmp_path, caplog):
    segs = _segments(12)
    p = tmp_path / "ms.lab"
    p.write_text("".join(f"{round(s.start * 1000)} {round(s.end * 1000)} {s.label}\n"
                         for s in segs))
    with caplog.at_level(logging.WARNING):
        got = read_htk_lab(p)
    assert len(got) == 12 and "milliseconds" in caplog.text
    np.testing.assert_allclose([s.end for s in got], [s.end for s in segs], atol=1e-3)
    p.write_text("".join(f"{s.start:.4f} {s.end:.4f} {s.label}\n" for s in segs))
    got = read_htk_lab(p)
    np.testing.assert_allclose([s.end for s in got], [s.end for s in segs], atol=1e-4)
    p.write_text("".join(f"{round(s.start * 1e7)} {round(s.end * 1e7)} {s.label}\n"
                         for s in segs))
    np.testing.assert_allclose([s.end for s in read_htk_lab(p)], [s.end for s in segs],
                               atol=1e-7)


@pytest.mark.parametrize("text,needle", [
    ("0 1000000 a\n1000000 nan b\n", "not finite"),
    ("0 2000000 a\n1000000 3000000 b\n", "before the previous label ends"),
    ("0 3 a\n3 6 b\n6 9 c\n", "fit no unit"),
    ("-5 1000000 a\n", "fit no unit|negative"),
    ("0 1000000\n", "expected 'start end label'"),
])
def test_htk_lab_bad_times(tmp_path, text, needle):
    p = tmp_path / "x.lab"
    p.write_text(text)
    with pytest.raises(DataError, match=needle):
        read_htk_lab(p)


# -- corpus.toml -------------------------------------------------------------------------------

def _toml(tmp_path, text):
    p = tmp_path / "corpus.toml"
    p.write_text(text)
    return p


GOOD = """format_version = 1
[markers]
head_reference = ["A", "B", "C"]
head_size_pair = ["A", "B"]
[neutral]
file = "n.c3d"
"""


@pytest.mark.parametrize("text,needle", [
    ("", r"missing required table \[markers\]"),
    ('markers = "UL LL"\n[neutral]\nfile = "n.c3d"\n', "markers must be a table"),
    (GOOD + '[phones]\nsilence = "sil"\n', r"\[phones\] silence must be a list of strings"),
    (GOOD.replace("[markers]", "[markers]\nframe_rate_hz = [120]"), "must be a number"),
    (GOOD.replace('["A", "B", "C"]', '["A", "B"]'), "at least 3"),
    (GOOD.replace('["A", "B", "C"]', '"A B C"'), "must be a list of strings"),
    (GOOD.replace("format_version = 1", "format_version = 9"), "format_version 9 is not"),
    (GOOD.replace("format_version = 1", 'format_version = "1"'), "must be a whole number"),
    (GOOD + "[phones.map]\nAA1 = 1\n", "must be a table of strings"),
    (GOOD.replace('[neutral]\nfile = "n.c3d"', "[neutral]\nutterance = 'u'\nframes = [5, 2]"),
     "0 <= first <= last"),
    (GOOD.replace("[markers]", '[markers]\nunits = "furlong"'), "units must be one of"),
    ("[markers\n", "invalid TOML"),
])
def test_corpus_toml_schema(tmp_path, text, needle):
    with pytest.raises(DataError, match=needle):
        CorpusSpec.from_toml(_toml(tmp_path, text))


def test_corpus_toml_unknown_keys_warn(tmp_path, caplog):
    with caplog.at_level(logging.WARNING):
        spec = CorpusSpec.from_toml(_toml(tmp_path, GOOD + "[phones]\nsilense = ['sil']\n"))
    assert "unknown key [phones] silense" in caplog.text
    assert spec.silence == ["sil"]


def test_silence_string_does_not_turn_letters_into_silence(tmp_path):
    # the bug: list("sil") == ["s", "i", "l"] made /s/ and /l/ silence
    with pytest.raises(DataError, match="silence must be a list"):
        CorpusSpec.from_toml(_toml(tmp_path, GOOD + '[phones]\nsilence = "sil"\n'))
    spec = CorpusSpec.from_toml(_toml(tmp_path, GOOD + '[phones]\nsilence = ["sil", "sp"]\n'))
    assert spec.map_phone("s") == "s" and spec.map_phone("l") == "l"
    assert spec.map_phone("sp") == "sil"


# -- WAV ---------------------------------------------------------------------------------------

def _wav_bytes(y, sr):
    import io

    buf = io.BytesIO()
    sf.write(buf, y, sr, format="WAV", subtype="PCM_16")
    return bytearray(buf.getvalue())


def _data_chunk_offset(raw: bytes) -> int:
    pos = 12
    while raw[pos:pos + 4] != b"data":
        pos += 8 + struct.unpack("<I", raw[pos + 4:pos + 8])[0]
    return pos


def test_wav_data_chunk_shorter_than_the_audio_is_refused(tmp_path):
    y = 0.1 * np.sin(np.arange(int(2.4 * 16000)) / 10.0)
    raw = _wav_bytes(y, 16000)
    pos = _data_chunk_offset(raw)
    raw[pos + 4:pos + 8] = struct.pack("<I", 1000)
    p = tmp_path / "short.wav"
    p.write_bytes(bytes(raw))
    with pytest.raises(DataError, match=r"declares 1000 bytes but \d+ more bytes of audio"):
        load_audio(p)
    # a proper chunk after the data (a LIST chunk) is fine
    good = _wav_bytes(y, 16000) + b"LIST" + struct.pack("<I", 4) + b"INFO"
    (tmp_path / "list.wav").write_bytes(bytes(good))
    assert len(load_audio(tmp_path / "list.wav")[0]) == len(y)


@pytest.mark.parametrize("rate", [1, 100, 3_000_000])
def test_absurd_sample_rate_is_refused_before_decoding(tmp_path, rate):
    raw = _wav_bytes(np.zeros(16000), 16000)
    raw[24:28] = struct.pack("<I", rate)
    raw[28:32] = struct.pack("<I", rate * 2)
    p = tmp_path / "r.wav"
    p.write_bytes(bytes(raw))
    with pytest.raises(DataError, match=f"sampling rate {rate} Hz is not a speech"):
        load_audio(p)


def test_gigabytes_declared_are_refused_before_allocating(tmp_path, monkeypatch):
    import talkface.audio as audio

    p = tmp_path / "a.wav"
    sf.write(p, np.zeros(48000), 48000)
    monkeypatch.setattr(audio, "MAX_DECODED_BYTES", 1000)
    calls = []
    monkeypatch.setattr(audio.sf, "read", lambda *a, **k: calls.append(1))
    with pytest.raises(DataError, match="refused before reading"):
        load_audio(p)
    assert not calls  # nothing was decoded


def test_truncated_wav_is_refused(tmp_path):
    p = tmp_path / "a.wav"
    sf.write(p, 0.1 * np.ones(16000), 16000)
    raw = p.read_bytes()
    p.write_bytes(raw[: len(raw) // 2])
    with pytest.raises(DataError, match="truncated"):
        load_audio(p)


def test_rate_matched_to_the_model():
    y = np.sin(np.arange(96000) / 7.0)
    out, sr, note = match_model_rate(y, 96000, 44100, "x.wav")
    assert sr == 44100 and abs(len(out) - 44100) <= 1 and "resampled from 96000 Hz" in note
    with pytest.raises(DataError, match="no band above 4 kHz"):
        match_model_rate(y, 8000, 44100, "x.wav")
    up, sr, note = match_model_rate(y[:16000], 16000, 44100, "x.wav")
    assert sr == 44100 and abs(len(up) - 44100) <= 1 and "above 8 kHz" in note
    same, sr, note = match_model_rate(y, 44100, 44100)
    assert same is y and note is None


# -- markers -----------------------------------------------------------------------------------

def _spec():
    return CorpusSpec(root=Path("."), roles={"head_reference": ["A", "B", "C"],
                                             "head_size_pair": ["A", "B"]})


def _head(T=50, scale=1.0, seed=0):
    rng = np.random.default_rng(seed)
    base = np.array([[-65, 0, 0], [65, 0, 0], [0, 40, 60], [0, -60, 80], [10, -55, 85]], float)
    pts = base[None] + rng.normal(0, 0.5, (T, 5, 3)) + np.array([300.0, 1200.0, -50.0])
    from talkface.corpus.formats import MarkerData

    return MarkerData(pts * scale, ["A", "B", "C", "UL", "LL"], 120.0)


def test_metres_labelled_mm_are_refused_with_the_likely_unit():
    with pytest.raises(DataError, match="look like metres"):
        screen_markers(_head(scale=1e-3), _spec(), "m.c3d")
    with pytest.raises(DataError, match="look like centimetres"):
        screen_markers(_head(scale=0.1), _spec(), "m.c3d")
    m, n = screen_markers(_head(), _spec(), "m.c3d")
    assert n == 0


def test_a_1e30_marker_sample_is_dropped_not_trained_on():
    m = _head()
    m.points[10, 3, 1] = 1e30
    m.points[20, 0, 0] = -5e3  # on a head reference marker: the median centre is robust
    out, n = screen_markers(m, _spec(), "m.c3d")
    assert n == 2 and np.isnan(out.points[10, 3]).all() and np.isnan(out.points[20, 0]).all()
    assert np.isfinite(np.delete(out.points.reshape(-1, 3), [10 * 5 + 3, 20 * 5], 0)).all()


def test_corpus_check_reports_metres_and_outliers(tmp_path):
    c = mini_corpus(tmp_path / "c")
    utt = sorted(c.glob("utt*.c3d"))
    m = read_c3d(utt[0])
    write_c3d(utt[0], m.points / 1000.0, m.labels, m.rate)  # metres, still labelled mm
    m1 = read_c3d(utt[1])
    pts = m1.points.copy()
    pts[5, 0, 0] = 1e30
    write_c3d(utt[1], pts, m1.labels, m1.rate)
    report = check_corpus(c)
    text = "\n".join(report.problems)
    assert f"{utt[0]}: head size" in text and "metres" in text
    assert f"{utt[1]}: 1 marker samples lie further" in text


def test_truncated_c3d_is_reported_and_read_only_whole_frames(tmp_path, caplog):
    c = mini_corpus(tmp_path / "c")
    f = sorted(c.glob("utt*.c3d"))[0]
    n_full = read_c3d(f).n_frames
    raw = f.read_bytes()
    f.write_bytes(raw[:24576])  # what a full disk left in the issue
    with caplog.at_level(logging.WARNING):
        m = read_c3d(f)
    assert 0 < m.n_frames < n_full and "truncated C3D" in caplog.text
    assert any(p.startswith(f"{f}: truncated C3D file") for p in check_corpus(c).problems)


# -- the model file ----------------------------------------------------------------------------

def _model_copy(tmp_path):
    if not (MODEL / "model.json").is_file():
        pytest.skip("the shipped model is not present")
    dst = tmp_path / "model"
    shutil.copytree(MODEL, dst)
    return dst, json.loads((dst / "model.json").read_text())


def test_swapped_labels_or_nan_neutral_in_model_json_are_detected(tmp_path):
    from talkface.model import TalkingFaceModel, model_document_digest

    dst, doc = _model_copy(tmp_path)
    swapped = dict(doc, labels=[doc["labels"][1], doc["labels"][0], *doc["labels"][2:]])
    (dst / "model.json").write_text(json.dumps(swapped))
    with pytest.raises(ModelFormatError, match="model.json was modified"):
        TalkingFaceModel.load(dst)
    nan = dict(doc)
    nan["neutral_mm"] = [[float("nan")] * 3] + doc["neutral_mm"][1:]
    (dst / "model.json").write_text(json.dumps(nan))
    with pytest.raises(ModelFormatError, match="model.json was modified"):
        TalkingFaceModel.load(dst)
    nan["document_sha256"] = model_document_digest(nan)  # even when re-signed
    (dst / "model.json").write_text(json.dumps(nan))
    with pytest.raises(ModelFormatError, match="NaN"):
        TalkingFaceModel.load(dst)
    (dst / "model.json").write_text(json.dumps(doc))
    assert TalkingFaceModel.load(dst).labels == doc["labels"]


# -- animate on the shipped model --------------------------------------------------------------

@pytest.fixture(scope="module")
def held_out():
    if not (MODEL / "model.json").is_file():
        pytest.skip("the shipped model is not present")
    root = builtin_or_skip()
    uid = json.loads((MODEL / "model.json").read_text())["meta"]["held_out"][0]
    return root / f"{uid}.flac", root / f"{uid}.TextGrid", root / f"{uid}.c3d"


def test_speech_at_8k_is_refused_and_at_96k_resampled(tmp_path, held_out):
    audio, labels, _ = held_out
    y, sr = sf.read(str(audio))
    assert sr == 44100
    import soxr

    results = {}
    for rate in (44100, 96000, 8000):
        p = tmp_path / f"s{rate}.wav"
        sf.write(p, soxr.resample(y, sr, rate) if rate != sr else y, rate, subtype="FLOAT")
        r = run("animate", p, "--model", MODEL, "--labels", labels, "--markers",
                tmp_path / f"m{rate}.c3d", "--smooth", 0)
        results[rate] = r
    assert results[44100].returncode == 0, results[44100].stderr
    r8 = results[8000]
    assert r8.returncode == 1 and "Traceback" not in r8.stderr
    assert "no band above 4 kHz" in r8.stderr and not (tmp_path / "m8000.c3d").exists()
    r96 = results[96000]
    assert r96.returncode == 0 and "resampled from 96000 Hz" in r96.stderr
    a = read_c3d(tmp_path / "m44100.c3d").points
    b = read_c3d(tmp_path / "m96000.c3d").points
    assert a.shape == b.shape
    # the speech the model sees after the resampling has the features of the original (the
    # decoded face itself is sensitive to tiny input changes: see the report)
    from talkface.features.acoustic import acoustic_features

    z, zr = sf.read(str(tmp_path / "s96000.wav"))
    back, rate, _ = match_model_rate(z, zr, 44100)
    fa = acoustic_features(y, sr, n_frames=len(a))["lsp"]
    fb = acoustic_features(back, rate, n_frames=len(a))["lsp"]
    assert rate == 44100
    assert np.corrcoef(fa[:, 1:].ravel(), fb[:, 1:].ravel())[0, 1] > 0.99


def test_compare_with_a_bad_c3d_writes_nothing(tmp_path, held_out):
    audio, labels, _ = held_out
    bad = tmp_path / "bad.c3d"
    bad.write_bytes(b"\x02\x50" + b"\x00" * 100)
    outs = [tmp_path / "v.mp4", tmp_path / "m.c3d", tmp_path / "m.csv"]
    r = run("animate", audio, "--model", MODEL, "--labels", labels, "-o", outs[0],
            "--markers", outs[1], "--csv", outs[2], "--compare", bad, "--size", 64)
    assert r.returncode == 1 and "Traceback" not in r.stderr and str(bad) in r.stderr
    assert not any(p.exists() for p in outs)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bad.c3d"]


def test_experiment_report_only_with_a_corrupt_task_file(tmp_path):
    c = mini_corpus(tmp_path / "c")
    out = tmp_path / "exp"
    (out / "tasks").mkdir(parents=True)
    for text in ('{"key": "a", "seco', '{"not": "a task"}', "[1, 2]"):
        (out / "tasks" / "t1.json").write_text(text)
        r = run("experiment", c, "-o", out, "--report-only")
        assert r.returncode == 1 and "Traceback" not in r.stderr
        assert r.stderr.startswith(f"talkface: {out / 'tasks' / 't1.json'}: ")
        assert len(r.stderr.strip().splitlines()) == 1


# -- found by the fuzzer -----------------------------------------------------------------------

def _param_record_offsets(raw: bytes):
    """(record start, group id) of every record of a C3D parameter section (little-endian)."""
    start = (raw[0] - 1) * 512
    pos, out = start + 4, []
    while True:
        name_len = abs(struct.unpack("b", raw[pos:pos + 1])[0])
        if name_len == 0:
            return out
        out.append((pos, struct.unpack("b", raw[pos + 1:pos + 2])[0], name_len))
        off = struct.unpack("<h", raw[pos + 2 + name_len:pos + 4 + name_len])[0]
        if off == 0:
            return out
        pos = pos + 2 + name_len + off


def test_malformed_c3d_parameters_that_crashed_ezc3d_are_refused(tmp_path):
    """Each of these killed the process with a segmentation fault inside ezc3d."""
    p = write_c3d(tmp_path / "a.c3d", np.zeros((12, 4, 3)), ["a", "b", "c", "d"], 120.0)
    raw = p.read_bytes()
    recs = _param_record_offsets(raw)
    # a parameter turned into a second definition of group 1 (POINT)
    pos, gid, _ = next(r for r in recs if r[1] > 0 and r != recs[1])
    bad = bytearray(raw)
    bad[pos + 1] = 0xFF
    (tmp_path / "g.c3d").write_bytes(bytes(bad))
    with pytest.raises(DataError, match="defined twice"):
        read_c3d(tmp_path / "g.c3d")
    # a parameter whose dimension count runs over the records behind it
    pos, gid, name_len = next(r for r in recs if r[1] > 0)
    bad = bytearray(raw)
    bad[pos + 4 + name_len + 1] = 232
    (tmp_path / "d.c3d").write_bytes(bytes(bad))
    with pytest.raises(DataError, match="malformed C3D parameter"):
        read_c3d(tmp_path / "d.c3d")
    # a text parameter whose dimension count became 0 (EZC3D:VERSION, ROTATION:DESCRIPTIONS)
    for pos, _gid, name_len in [r for r in recs if r[1] > 0]:
        if struct.unpack("b", raw[pos + 4 + name_len:pos + 5 + name_len])[0] == -1:
            break
    bad = bytearray(raw)
    bad[pos + 4 + name_len + 1] = 0
    (tmp_path / "t.c3d").write_bytes(bytes(bad))
    with pytest.raises(DataError, match="text without dimensions"):
        read_c3d(tmp_path / "t.c3d")


def test_npz_members_declaring_huge_arrays_or_encryption_are_refused(tmp_path):
    import io as _io
    import zipfile

    from numpy.lib import format as npy

    from talkface.io import load_artifact, save_artifact

    p = save_artifact(tmp_path / "a.npz", kind="k", version=1, arrays={"w": np.zeros(4)})
    with zipfile.ZipFile(p) as z, zipfile.ZipFile(tmp_path / "big.npz", "w") as out:
        out.writestr("__header__.npy", z.read("__header__.npy"))
        buf = _io.BytesIO()  # a header declaring 10^12 float64 in front of 32 bytes of data
        npy.write_array_header_1_0(buf, {"descr": "<f8", "fortran_order": False,
                                         "shape": (10**12,)})
        out.writestr("w.npy", buf.getvalue() + np.zeros(4).tobytes())
    with pytest.raises(ModelFormatError, match="declares 8000000000000 bytes"):
        load_artifact(tmp_path / "big.npz", kind="k", versions=1)
    raw = bytearray(p.read_bytes())
    with zipfile.ZipFile(p) as z:
        first = z.infolist()[0]
    raw[first.header_offset + 6] |= 0x01  # the local header's "encrypted" flag
    cd = raw.rfind(b"PK\x01\x02")
    while cd != -1:
        raw[cd + 8] |= 0x01
        cd = raw.rfind(b"PK\x01\x02", 0, cd)
    (tmp_path / "enc.npz").write_bytes(bytes(raw))
    with pytest.raises(ModelFormatError, match="unreadable or corrupted"):
        load_artifact(tmp_path / "enc.npz", kind="k", versions=1)


def test_model_json_with_wrong_types_is_refused_even_when_re_signed(tmp_path):
    from talkface.model import TalkingFaceModel, model_document_digest

    dst, doc = _model_copy(tmp_path)
    for change in ({"meta": ["a"]}, {"visual_deltas": "no"}, {"phone_bigram": [1]},
                   {"labels": ["UL"] * len(doc["labels"])}):
        bad = dict(doc, **change)
        bad["document_sha256"] = model_document_digest(bad)
        (dst / "model.json").write_text(json.dumps(bad))
        with pytest.raises(ModelFormatError):
            TalkingFaceModel.load(dst)
