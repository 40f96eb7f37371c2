"""Issue 13, point 4: property tests of every reader (hypothesis) and a small fuzz sample.

Round trips check the readers against the writers and against independent readers (praatio
for TextGrids, soundfile's own writer for WAV/FLAC); the fuzz sample runs the mutators of
bench/fuzz_readers.py (which runs 10,000 inputs per reader) through every reader: a valid
result or a one-line TalkfaceError, nothing else.
"""

from __future__ import annotations

import importlib.util
import logging
import math
import sys
from pathlib import Path

import numpy as np
import pytest
import soundfile as sf
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from talkface.audio import load_audio
from talkface.corpus.formats import (
    Segment,
    read_c3d,
    read_htk_lab,
    read_textgrid,
    write_c3d,
    write_htk_lab,
    write_textgrid,
)
from talkface.errors import DataError

REPO = Path(__file__).resolve().parents[1]
SETTINGS = settings(max_examples=40, deadline=None,
                    suppress_health_check=[HealthCheck.function_scoped_fixture,
                                           HealthCheck.too_slow])


def _fuzz_module():
    spec = importlib.util.spec_from_file_location("fuzz_readers",
                                                  REPO / "bench" / "fuzz_readers.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules["fuzz_readers"] = mod
    spec.loader.exec_module(mod)
    return mod


labels = st.text(alphabet=st.characters(blacklist_categories=("Cs", "Cc", "Zl", "Zp")),
                 min_size=1, max_size=6).filter(lambda s: s.strip() == s and s.strip()
                                                and '"' not in s)
durations = st.lists(st.floats(0.005, 0.5, allow_nan=False), min_size=1, max_size=30)


@SETTINGS
@given(durations, st.data())
def test_textgrid_round_trip_and_praatio_agree(tmp_path, durs, data):
    from praatio import textgrid

    t = np.concatenate([[0.0], np.cumsum(durs)])
    names = data.draw(st.lists(labels, min_size=len(durs), max_size=len(durs)))
    segs = [Segment(n, float(a), float(b)) for n, a, b in zip(names, t[:-1], t[1:],
                                                              strict=True)]
    for fmt in ("short_textgrid", "long_textgrid"):
        p = tmp_path / f"x-{fmt}.TextGrid"
        tg = textgrid.Textgrid()
        tg.addTier(textgrid.IntervalTier("phones", [(s.start, s.end, s.label) for s in segs],
                                         0.0, float(t[-1])))
        tg.save(str(p), format=fmt, includeBlankSpaces=True)
        got = read_textgrid(p)
        assert [s.label for s in got] == names
        np.testing.assert_allclose([s.end for s in got], t[1:], rtol=0, atol=1e-9)
    p = write_textgrid(tmp_path / "w.TextGrid", segs)
    assert [(s.label, s.start, s.end) for s in read_textgrid(p)] == \
        [(s.label, s.start, s.end) for s in segs]


@SETTINGS
@given(st.lists(st.integers(1, 30_000_000), min_size=1, max_size=40), st.data())
def test_htk_lab_round_trip_in_100ns(tmp_path, durs, data):
    t = np.concatenate([[0], np.cumsum(durs)])
    # a plausible phone duration (10 ms - 2 s median) keeps the 100 ns unit unambiguous
    if not 1e5 <= np.median(durs) <= 2e7:
        return
    names = data.draw(st.lists(st.sampled_from(["a", "sil", "x^y-b+c=d@1", "9"]),
                               min_size=len(durs), max_size=len(durs)))
    p = tmp_path / "x.lab"
    p.write_text("".join(f"{a} {b} {n}\n" for a, b, n in zip(t[:-1], t[1:], names,
                                                              strict=True)))
    got = read_htk_lab(p)
    np.testing.assert_allclose([s.end for s in got], t[1:] / 1e7, atol=1e-12)
    write_htk_lab(tmp_path / "y.lab", got)
    assert [(s.start, s.end) for s in read_htk_lab(tmp_path / "y.lab")] == \
        [(s.start, s.end) for s in got]


@SETTINGS
@given(st.sampled_from([8000, 16000, 22050, 44100, 48000, 96000]),
       st.sampled_from([("WAV", "PCM_16", 2**-15), ("WAV", "FLOAT", 1e-7),
                        ("FLAC", "PCM_24", 2**-23), ("WAV", "PCM_U8", 2**-7)]),
       st.integers(1, 3), st.integers(1, 4000))
def test_audio_round_trip_any_rate_format_channels(tmp_path, rate, fmt, channels, n):
    rng = np.random.default_rng(n)
    y = rng.uniform(-0.9, 0.9, (n, channels))
    name, subtype, tol = fmt
    p = tmp_path / f"a.{name.lower()}"
    sf.write(p, y, rate, format=name, subtype=subtype)
    got, sr = load_audio(p)
    assert sr == rate and got.shape == (n,)
    np.testing.assert_allclose(got, y.mean(axis=1), atol=2 * tol)


@SETTINGS
@given(st.integers(1, 60), st.integers(1, 12), st.floats(1.0, 1000.0), st.integers(0, 2**31))
def test_c3d_round_trip_with_gaps(tmp_path, T, M, rate, seed):
    rng = np.random.default_rng(seed)
    pts = rng.normal(0, 300, (T, M, 3))
    pts[rng.random((T, M)) < 0.1] = np.nan
    labels = [f"m{i}" for i in range(M)]
    got = read_c3d(write_c3d(tmp_path / "x.c3d", pts, labels, rate))
    assert got.labels == labels and math.isclose(got.rate, rate, rel_tol=1e-6)
    np.testing.assert_array_equal(np.isnan(got.points), np.isnan(pts))
    np.testing.assert_allclose(got.points, pts, rtol=1e-6, atol=1e-3)


@pytest.fixture(scope="module")
def readers(tmp_path_factory):
    fz = _fuzz_module()
    model = REPO / "data" / "models" / "chmm-3x3-a1"
    tmp = tmp_path_factory.mktemp("fuzz")
    return fz, tmp, fz.make_readers(tmp, model if (model / "model.json").is_file() else None)


@pytest.mark.parametrize("name", ["wav/flac", "c3d", "textgrid", "htk-lab", "corpus.toml",
                                  "artefact.npz", "model"])
def test_fuzz_sample_every_reader(readers, name, caplog):
    fz, tmp, rs = readers
    if name not in rs:
        pytest.skip("the shipped model is not present")
    with caplog.at_level(logging.ERROR):
        tally = fz.fuzz(rs[name], 150, seed=12345, tmp=tmp)
    assert tally.uncaught == 0, "\n".join(tally.examples)
    assert tally.total == 150
    assert tally.refused > 0  # the mutators do reach the checks


@SETTINGS
@given(st.integers(0, 2**32 - 1))
def test_hypothesis_driven_mutants_of_every_text_reader(readers, seed):
    fz, tmp, rs = readers
    for name in ("textgrid", "htk-lab", "corpus.toml"):
        r = rs[name]
        rng = np.random.default_rng(seed)
        suffix, raw = r.seeds[seed % len(r.seeds)]
        data = r.mutate(raw, rng)
        folder = tmp / f"h-{name}"
        folder.mkdir(exist_ok=True)
        path = r.prepare(folder, data, suffix) if r.prepare else fz._write_file(folder, data,
                                                                                  suffix)
        try:
            r.check(r.read(path))
        except DataError as exc:
            assert "\n" not in str(exc).strip()
