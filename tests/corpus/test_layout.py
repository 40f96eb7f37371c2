"""corpus.toml, discovery and `corpus check` on good and bad corpora."""

from __future__ import annotations

import shutil

import numpy as np
import pytest
from corpus_helpers import builtin_or_skip, mini_corpus

from talkface.corpus import CorpusSpec, check_corpus, load_corpus
from talkface.corpus.formats import Segment, read_c3d, read_textgrid, write_c3d, write_textgrid
from talkface.errors import DataError


def test_builtin_corpus_passes_check():
    root = builtin_or_skip()
    report = check_corpus(root)
    assert report.problems == []
    s = report.summary
    assert s["utterances"] >= 300 and s["n_markers"] == 20
    assert s["marker_rates"] == [120.0] and s["audio_rates"] == [44100]
    assert 0.0 < s["gap_percent"] < 5.0
    # every phone of the inventory has enough tokens to train a 3-state model (HTK's HInit needs
    # a few examples per state; the rarest phone, /x/, has 13, see docs/generator.md)
    spec = CorpusSpec.from_toml(root / "corpus.toml")
    assert set(s["phone_counts"]) == set(spec.inventory)
    assert min(s["phone_counts"].values()) >= 10


def test_mini_corpus_ok(tmp_path):
    c = mini_corpus(tmp_path / "c")
    report = check_corpus(c)
    assert report.ok, report.problems
    assert report.summary["utterances"] == 2
    assert "utterances  2" in report.format_summary()


def test_truncated_audio(tmp_path):
    c = mini_corpus(tmp_path / "c")
    flac = sorted(c.glob("*.flac"))[0]
    data = flac.read_bytes()
    flac.write_bytes(data[: len(data) // 2])
    problems = check_corpus(c).problems
    assert len(problems) >= 1
    assert problems[0].startswith(str(flac)) and "\n" not in problems[0]


def test_c3d_missing_markers(tmp_path):
    c = mini_corpus(tmp_path / "c")
    path = sorted(c.glob("utt*.c3d"))[0]
    m = read_c3d(path)
    keep = [i for i, lab in enumerate(m.labels) if lab not in ("NR", "LL")]
    write_c3d(path, m.points[:, keep], [m.labels[i] for i in keep], m.rate)
    problems = check_corpus(c).problems
    assert any(p.startswith(str(path)) and "markers missing from the file: LL, NR" in p
               for p in problems), problems


def test_labels_past_audio(tmp_path):
    c = mini_corpus(tmp_path / "c")
    tg = sorted(c.glob("*.TextGrid"))[0]
    segs = read_textgrid(tg)
    segs.append(Segment("sil", segs[-1].end, segs[-1].end + 0.5))
    write_textgrid(tg, segs)
    problems = check_corpus(c).problems
    assert any(p.startswith(str(tg)) and "labels run past the audio" in p for p in problems)


def test_unknown_phone_symbols(tmp_path):
    c = mini_corpus(tmp_path / "c")
    tg = sorted(c.glob("*.TextGrid"))[0]
    segs = read_textgrid(tg)
    segs[1] = Segment("AA1", segs[1].start, segs[1].end)
    segs[2] = Segment("QQ", segs[2].start, segs[2].end)
    write_textgrid(tg, segs)
    problems = check_corpus(c).problems
    assert any(p.startswith(str(tg)) and "unknown phone symbols AA1 QQ" in p for p in problems)


def test_missing_file_of_an_utterance(tmp_path):
    c = mini_corpus(tmp_path / "c")
    tg = sorted(c.glob("*.TextGrid"))[0]
    tg.unlink()
    report = check_corpus(c)
    assert any("has no labels" in p for p in report.problems)


def test_real_vicon_file_does_not_match_corpus_markers(tmp_path, realdata_dir):
    c = mini_corpus(tmp_path / "c", n=1)
    target = sorted(c.glob("utt*.c3d"))[0]
    shutil.copy(realdata_dir / "c3d" / "Vicon.c3d", target)
    problems = check_corpus(c).problems
    assert any(p.startswith(str(target)) and "marker rate 100 Hz" in p for p in problems)
    assert any(p.startswith(str(target)) and "markers missing from the file" in p
               for p in problems)


def test_arpabet_labels_against_sampa_inventory(tmp_path, realdata_dir):
    c = mini_corpus(tmp_path / "c", n=1)
    tg = sorted(c.glob("*.TextGrid"))[0]
    shutil.copy(realdata_dir / "speech" / "bobby_phones.TextGrid", tg)
    # corpus.toml names the tier "phones"; Praat's file calls it "phone": a one-line error
    problems = check_corpus(c).problems
    assert problems == [f"{tg}: no tier named 'phones' (tiers: phone)"]
    toml = c / "corpus.toml"
    toml.write_text(toml.read_text().replace('tier = "phones"', 'tier = "phone"'))
    problems = check_corpus(c).problems
    assert any("unknown phone symbols" in p and "AA1" in p and "[phones.map]" in p
               for p in problems)


def test_phone_map_and_silence(tmp_path):
    c = mini_corpus(tmp_path / "c", n=1)
    toml = (c / "corpus.toml").read_text()
    toml = toml.replace('silence = ["sil"]', 'silence = ["sil", "pau"]')
    toml += '\n[phones.map]\n"AA1" = "a:"\n'
    (c / "corpus.toml").write_text(toml)
    tg = sorted(c.glob("*.TextGrid"))[0]
    segs = read_textgrid(tg)
    segs[0] = Segment("pau", segs[0].start, segs[0].end)
    segs[1] = Segment("AA1", segs[1].start, segs[1].end)
    write_textgrid(tg, segs)
    utt = load_corpus(c).utterances[0]
    got = utt.segments()
    assert got[0].label == "sil" and got[1].label == "a:"
    assert check_corpus(c).ok


def test_bad_corpus_toml(tmp_path):
    c = mini_corpus(tmp_path / "c", n=1)
    (c / "corpus.toml").write_text("this is = = not toml")
    with pytest.raises(DataError, match="corpus.toml: invalid TOML"):
        check_corpus(c)
    (c / "corpus.toml").unlink()
    with pytest.raises(DataError, match="corpus.toml not found"):
        check_corpus(c)


def test_roles_must_name_known_markers(tmp_path):
    c = mini_corpus(tmp_path / "c", n=1)
    toml = (c / "corpus.toml").read_text().replace('nose_ridge = "NR"', 'nose_ridge = "NOSE"')
    (c / "corpus.toml").write_text(toml)
    with pytest.raises(DataError, match=r"corpus.toml: marker roles: marker role 'nose_ridge' "
                                        r"names \['NOSE'\]"):
        load_corpus(c)


def test_nan_only_track(tmp_path):
    c = mini_corpus(tmp_path / "c", n=1)
    path = sorted(c.glob("utt*.c3d"))[0]
    m = read_c3d(path)
    pts = m.points.copy()
    pts[:, m.labels.index("FH")] = np.nan
    write_c3d(path, pts, m.labels, m.rate)
    problems = check_corpus(c).problems
    assert any("no valid sample at all for marker(s) FH" in p for p in problems)


def test_roles_are_checked_without_labels_in_corpus_toml(tmp_path):
    """Without [markers] labels (they come from the C3D files) the roles' structure is still
    checked when the corpus is read: MarkerRoles is the one check."""
    import re

    c = mini_corpus(tmp_path / "c", n=1)
    toml = re.sub(r"(?ms)^labels = \[.*?\]\n", "", (c / "corpus.toml").read_text(), count=1)
    (c / "corpus.toml").write_text(toml)
    assert load_corpus(c).spec.markers is None  # loads: the roles are consistent
    bad = re.sub(r'head_reference = \[[^\]]*\]', 'head_reference = ["NR", "FH"]', toml)
    (c / "corpus.toml").write_text(bad)
    with pytest.raises(DataError, match="head_reference must name at least 3"):
        load_corpus(c)


@pytest.mark.parametrize("n_refs", [1, 2, 3, 4, 5, 8])
def test_head_centre_median_equals_numpy_nanmedian(rng, n_refs):
    """The screen's per-frame centre is ``np.nanmedian(axis=1)`` bit for bit: odd and even
    counts of seen markers, frames with none, repeated values, coordinates of a lab frame far
    from the origin and one of 1e308 (whose pair sum overflows in numpy too)."""
    import warnings

    from talkface.corpus.layout import _nanmedian_over_markers

    p = rng.normal(1450.0, 80.0, (400, n_refs, 3))
    p[rng.random(p.shape) < 0.3] = np.nan  # single coordinates: every count occurs
    p[rng.random(400) < 0.1] = np.nan  # whole frames
    p[5, :] = 7.0  # ties
    p[6, 0, 0] = 1e308
    p[6, 1:, 0] = 1e308
    p[7] = np.round(p[7])
    with warnings.catch_warnings(), np.errstate(all="ignore"):
        warnings.simplefilter("ignore", RuntimeWarning)
        want = np.nanmedian(p, axis=1)
    got = _nanmedian_over_markers(p)
    assert got.shape == want.shape == (400, 3)
    assert np.array_equal(got, want, equal_nan=True)
    assert np.isnan(got).any() and np.isfinite(got).sum() > 600
