"""C3D, TextGrid and HTK label files: round trips on generated and real files, and errors."""

from __future__ import annotations

import struct
import warnings
from pathlib import Path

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

REPO = Path(__file__).resolve().parents[2]
BUILTIN = REPO / "data" / "vtl-de"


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


def _read_both_ways(path, monkeypatch):
    """read_c3d of ``path`` twice: as it is (direct where it can) and with ezc3d only."""
    from talkface.corpus import formats

    direct = formats._c3d_points_direct(Path(path), formats._c3d_scan(Path(path)))
    fast = read_c3d(path)
    with monkeypatch.context() as m:
        m.setattr(formats, "_c3d_points_direct", lambda p, scan: None)
        ref = read_c3d(path)
    return direct is not None, fast, ref


def _assert_same_markers(a, b):
    assert a.labels == b.labels and a.rate == b.rate and a.points.shape == b.points.shape
    assert a.points.dtype == b.points.dtype == np.float64
    np.testing.assert_array_equal(np.isnan(a.points), np.isnan(b.points))
    assert np.array_equal(a.points, b.points, equal_nan=True)  # bit for bit, not to a tolerance


@pytest.mark.parametrize("name", ["Optotrak", "Qualisys", "Vicon"])
def test_direct_c3d_reader_equals_ezc3d_on_real_files(realdata_dir, name, monkeypatch):
    """Optotrak (truncated: 29 of 1,149 frames), Qualisys and Vicon (analog channels between
    the frames, Vicon with gaps): the direct path is taken and gives ezc3d's arrays."""
    took, fast, ref = _read_both_ways(realdata_dir / "c3d" / f"{name}.c3d", monkeypatch)
    assert took
    _assert_same_markers(fast, ref)


def test_direct_c3d_reader_equals_ezc3d_on_the_built_in_corpus(monkeypatch):
    files = sorted(BUILTIN.glob("*.c3d")) + sorted((BUILTIN / "truth").glob("*.c3d"))
    assert len(files) > 600
    n_gaps = 0
    for f in files:
        took, fast, ref = _read_both_ways(f, monkeypatch)
        assert took, f
        _assert_same_markers(fast, ref)
        n_gaps += int(np.isnan(fast.points).any())
    assert n_gaps > 250  # most recordings have gaps (264 of 320); the truth has none


def test_direct_c3d_reader_reads_the_residual_word_as_ezc3d(tmp_path, monkeypatch):
    """Missing means the residual word read as a float32 is negative: -1.0 (what Vicon,
    Qualisys and ezc3d write), any negative float and -inf, but not -0.0 or a NaN, whatever
    its sign bit (ezc3d 1.7 keeps those samples)."""
    patterns = [0x00000000, 0x80000000, 0xBF800000, 0xBF000000, 0xFF9E0000, 0x7FC00000,
                0xFF800000, 0x7F800000, 0x00010000, 0x0001FFFF, 0x3F800000, 0xC1200000,
                0x00008000, 0x80000001, 0x80010000, 0xFFFF0000, 0x0000FFFF, 0xFFFFFFFF]
    n = len(patterns)
    p = write_c3d(tmp_path / "r.c3d", np.full((4, n, 3), 100.0), [f"m{i}" for i in range(n)],
                  120.0)
    from talkface.corpus import formats

    scan = formats._c3d_scan(p)
    raw = bytearray(p.read_bytes())
    for t in range(4):
        for m, word in enumerate(patterns):
            at = scan.data_start + t * scan.frame_bytes + 16 * m + 12
            raw[at:at + 4] = struct.pack("<I", word)
    p.write_bytes(bytes(raw))
    took, fast, ref = _read_both_ways(p, monkeypatch)
    assert took
    _assert_same_markers(fast, ref)
    as_float = np.array(patterns, dtype="<u4").view("<f4")
    with np.errstate(invalid="ignore"):
        np.testing.assert_array_equal(np.isnan(fast.points[0, :, 0]), as_float < 0)
    assert 4 < int(np.isnan(fast.points[0, :, 0]).sum()) < n - 4


def test_c3d_variants_the_direct_reader_does_not_take_go_through_ezc3d(tmp_path, monkeypatch):
    """Integer point data (a positive POINT:SCALE), a DEC or MIPS processor, or a header
    that disagrees with POINT:FRAMES: the direct path declines and ezc3d reads the file."""
    import ezc3d

    from talkface.corpus import formats

    # a plain ezc3d file (write_c3d's without talkface's MANUFACTURER and TALKFACE groups): the
    # MIPS variant below only flips the processor byte, and the walk of its parameters read in
    # the wrong byte order must end at once, as it does for this layout
    c = ezc3d.c3d()
    c["parameters"]["POINT"]["RATE"]["value"] = [120.0]
    c["parameters"]["POINT"]["LABELS"]["value"] = ["a", "b"]
    c["parameters"]["POINT"]["UNITS"]["value"] = ["mm"]
    c["data"]["points"] = np.vstack([np.full((3, 2, 6), 10.0), np.ones((1, 2, 6))])
    c["data"]["meta_points"]["residuals"] = np.zeros((1, 2, 6))
    p = tmp_path / "v.c3d"
    c.write(str(p))
    raw = p.read_bytes()
    assert formats._c3d_points_direct(p, formats._c3d_scan(p)) is not None
    params = formats._c3d_scan(p).records
    scale_at = raw.index(b"SCALE") + len("SCALE") + 2 + 2  # offset, type, dims: the value
    assert next(r for r in params if r[:2] == ("POINT", "SCALE"))[3] == ()
    page = (raw[0] - 1) * 512
    variants = {
        "integer": (raw[:12] + struct.pack("<f", 0.01) + raw[16:scale_at]
                    + struct.pack("<f", 0.01) + raw[scale_at + 4:]),  # header and POINT:SCALE
        # DEC, its header scale and POINT:SCALE -1.0 as DEC floats (the 16-bit halves of 4 x -1.0
        # swapped)
        "dec": (raw[:12] + bytes.fromhex("80c00000") + raw[16:page + 3] + bytes([85])
                + raw[page + 4:scale_at] + bytes.fromhex("80c00000") + raw[scale_at + 4:]),
        "mips": raw[:page + 3] + bytes([86]) + raw[page + 4:],
        "frames": raw[:8] + struct.pack("<H", 5) + raw[10:],  # header: last frame 5, not 6
    }
    calls = []
    real = formats._c3d_points_ezc3d
    monkeypatch.setattr(formats, "_c3d_points_ezc3d",
                        lambda path, layout: calls.append(path.name) or real(path, layout))
    for name, data in variants.items():
        f = tmp_path / f"{name}.c3d"
        f.write_bytes(data)
        assert formats._c3d_points_direct(f, formats._c3d_scan(f)) is None, name
        try:
            read_c3d(f)
        except DataError:
            pass  # ezc3d may refuse the variant; what counts is that it was asked
        assert calls[-1] == f.name
    read_c3d(p)
    assert calls[-1] != p.name  # and the plain file did not go there


def test_direct_c3d_reader_equals_ezc3d_on_mutated_files(tmp_path, monkeypatch):
    """Differential fuzzing: byte mutants of talkface-written, built-in and Optotrak files.
    Wherever both readers accept a mutant the arrays are identical; a mutant only ezc3d
    refuses is damaged outside the point data (its header's event area, a parameter record
    pointing past others, a ROTATION group without DATA_START)."""
    import importlib.util
    import logging
    import sys

    spec = importlib.util.spec_from_file_location("fuzz_readers",
                                                  REPO / "bench" / "fuzz_readers.py")
    fz = importlib.util.module_from_spec(spec)
    sys.modules["fuzz_readers"] = fz
    spec.loader.exec_module(fz)

    seeds = fz._c3d_seeds(tmp_path)
    rng = np.random.default_rng(2)
    both = 0
    logging.disable(logging.WARNING)
    try:
        for i in range(300):
            f = tmp_path / f"m{i}.c3d"
            f.write_bytes(fz.mutate_bytes(seeds[i % len(seeds)][1], rng))
            try:
                took, fast, ref = _read_both_ways(f, monkeypatch)
            except DataError:
                continue
            if took:
                _assert_same_markers(fast, ref)
                both += 1
    finally:
        logging.disable(logging.NOTSET)
    assert both > 150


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
