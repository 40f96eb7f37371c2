"""C3D, TextGrid and HTK label files: round trips on generated and real files, and errors."""

from __future__ import annotations

import warnings

import numpy as np
import pytest

from talkface.corpus.formats import (
    Segment,
    centre_phone,
    read_c3d,
    read_htk_lab,
    read_labels,
    read_textgrid,
    write_c3d,
    write_htk_lab,
    write_textgrid,
)
from talkface.errors import DataError


def test_c3d_roundtrip_with_gaps(tmp_path, rng):
    pts = rng.normal(0, 50, (37, 5, 3))
    pts[3:9, 2] = np.nan
    labels = ["A", "B", "C", "D", "E"]
    write_c3d(tmp_path / "x.c3d", pts, labels, 120.0)
    m = read_c3d(tmp_path / "x.c3d")
    assert m.labels == labels and m.rate == 120.0 and m.points.shape == (37, 5, 3)
    np.testing.assert_array_equal(np.isnan(m.points), np.isnan(pts))
    ok = ~np.isnan(pts)
    np.testing.assert_allclose(m.points[ok], pts[ok], atol=1e-4)  # float32 on disk


def test_c3d_read_by_independent_reader(tmp_path, rng):
    """The file talkface writes opens in the other maintained C3D library too (c3d)."""
    c3d = pytest.importorskip("c3d")
    pts = rng.normal(0, 50, (10, 3, 3))
    write_c3d(tmp_path / "y.c3d", pts, ["a", "b", "c"], 120.0)
    with open(tmp_path / "y.c3d", "rb") as fh, warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)  # "No analog data found in file."
        frames = [p for _, p, _ in c3d.Reader(fh).read_frames()]
    np.testing.assert_allclose(np.array(frames)[:, :, :3], pts, atol=1e-4)


@pytest.mark.parametrize("name,n_markers,rate", [("Optotrak", 54, 30.0), ("Qualisys", 55, 200.0),
                                                 ("Vicon", 51, 100.0)])
def test_real_c3d_files_read_and_roundtrip(realdata_dir, tmp_path, name, n_markers, rate):
    m = read_c3d(realdata_dir / "c3d" / f"{name}.c3d")
    assert m.points.shape[1:] == (n_markers, 3) and m.rate == rate
    assert len(set(m.labels)) == n_markers
    if name == "Vicon":
        assert m.labels[0].startswith("boite:") and np.isnan(m.points).any()
    write_c3d(tmp_path / "r.c3d", m.points, m.labels, m.rate)
    back = read_c3d(tmp_path / "r.c3d")
    assert back.labels == m.labels
    np.testing.assert_array_equal(np.isnan(back.points), np.isnan(m.points))
    ok = ~np.isnan(m.points)
    np.testing.assert_allclose(back.points[ok], m.points[ok], rtol=1e-6, atol=1e-3)


def test_c3d_missing_labels_is_a_data_error(tmp_path):
    import ezc3d

    c = ezc3d.c3d()
    c["parameters"]["POINT"]["RATE"]["value"] = [120.0]
    c["parameters"]["POINT"]["LABELS"]["value"] = ["A", " "]
    c["data"]["points"] = np.ones((4, 2, 5))
    c.write(str(tmp_path / "nolabels.c3d"))
    with pytest.raises(DataError, match=r"nolabels\.c3d: C3D file has 2 markers but 1 labels"):
        read_c3d(tmp_path / "nolabels.c3d")


def test_c3d_garbage_is_a_data_error(tmp_path):
    (tmp_path / "bad.c3d").write_bytes(b"not a c3d file at all" * 10)
    with pytest.raises(DataError, match=r"bad\.c3d"):
        read_c3d(tmp_path / "bad.c3d")


def test_textgrid_roundtrip(tmp_path):
    segs = [Segment("sil", 0.0, 0.21), Segment("a:", 0.21, 0.4), Segment("m", 0.4, 0.52)]
    write_textgrid(tmp_path / "t.TextGrid", segs)
    assert read_textgrid(tmp_path / "t.TextGrid") == segs


@pytest.mark.parametrize("name", ["bobby_phones.TextGrid", "mary.TextGrid",
                                  "mary_longfile.TextGrid"])
def test_real_textgrids(realdata_dir, tmp_path, name):
    segs = read_textgrid(realdata_dir / "speech" / name)
    assert len(segs) > 3
    assert all(b.start == pytest.approx(a.end) for a, b in zip(segs[:-1], segs[1:], strict=True))
    write_textgrid(tmp_path / "r.TextGrid", segs)
    assert read_textgrid(tmp_path / "r.TextGrid") == segs


def test_long_and_short_textgrid_agree(realdata_dir):
    short = read_textgrid(realdata_dir / "speech" / "mary.TextGrid")
    long = read_textgrid(realdata_dir / "speech" / "mary_longfile.TextGrid")
    assert [s.label for s in short] == [s.label for s in long]


def test_htk_lab_fixture_and_roundtrip(fixtures_dir, tmp_path):
    segs = read_htk_lab(fixtures_dir / "arctic" / "arctic_a0009_phone.lab")
    assert segs[0].label == "sil" and segs[0].start == 0.0
    assert all("+" not in s.label and "-" not in s.label for s in segs)
    write_htk_lab(tmp_path / "x.lab", segs)
    back = read_htk_lab(tmp_path / "x.lab")
    assert [s.label for s in back] == [s.label for s in segs]
    np.testing.assert_allclose([s.end for s in back], [s.end for s in segs], atol=1e-7)
    assert read_labels(tmp_path / "x.lab") == back


def test_centre_phone():
    assert centre_phone("x^x-sil+ao=th@x_x/A:0_0_0") == "sil"
    assert centre_phone("ao^th-ah+r=iy@1_2") == "ah"
    assert centre_phone("a:") == "a:"


def test_htk_lab_errors(tmp_path):
    (tmp_path / "bad.lab").write_text("0 100000\n")
    with pytest.raises(DataError, match=r"bad\.lab: line 1"):
        read_htk_lab(tmp_path / "bad.lab")
    (tmp_path / "neg.lab").write_text("200 100 a\n")
    with pytest.raises(DataError, match="before start"):
        read_htk_lab(tmp_path / "neg.lab")


def test_textgrid_without_phone_tier(tmp_path):
    from praatio import textgrid

    tg = textgrid.Textgrid()
    tg.addTier(textgrid.IntervalTier("words", [(0, 1, "a")], 0, 1))
    tg.addTier(textgrid.IntervalTier("syllables", [(0, 1, "a")], 0, 1))
    tg.save(str(tmp_path / "w.TextGrid"), format="short_textgrid", includeBlankSpaces=True)
    with pytest.raises(DataError, match="no phone tier found"):
        read_textgrid(tmp_path / "w.TextGrid")


def test_read_pairs(tmp_path):
    from talkface.corpus.formats import read_pairs

    p = tmp_path / "map.txt"
    p.write_text("# a comment\nAA a:  # trailing comment\n\n  EH E\n")
    assert read_pairs(p, "phone map", "'label phone'") == [(2, "AA", "a:"), (4, "EH", "E")]
    p.write_text("AA a:\nAA\n")
    with pytest.raises(DataError, match="map.txt: line 2: expected 'label phone', got 'AA'"):
        read_pairs(p, "phone map", "'label phone'")
    with pytest.raises(DataError, match="nope.txt: file not found"):
        read_pairs(tmp_path / "nope.txt", "phone map", "'label phone'")
    p.write_bytes(b"\xff\xfe\x00")
    with pytest.raises(DataError, match="unreadable phone map"):
        read_pairs(p, "phone map", "'label phone'")
