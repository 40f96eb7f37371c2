"""Damaged C3D files: read_c3d returns what ezc3d returns, or refuses with one line.

The damaged files are derived from valid ones by ``bench/c3d_damage.py`` (its catalogue:
truncations, wrong pointers, frame counts larger than the data, inconsistent scales and
formats, header garbage, NaN / inf, bad labels and units). ezc3d is the peer: wherever
``read_c3d`` returns markers, ezc3d read alone (outside talkface's checks) must return the
same arrays; where the file contradicts itself on what its data are, ``read_c3d`` refuses.
"""

from __future__ import annotations

import importlib.util
import logging
import struct
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest

from talkface.corpus import formats
from talkface.corpus.formats import read_c3d, write_c3d
from talkface.errors import DataError

REPO = Path(__file__).resolve().parents[2]


def _bench():
    if "c3d_damage" not in sys.modules:
        spec = importlib.util.spec_from_file_location("c3d_damage",
                                                      REPO / "bench" / "c3d_damage.py")
        mod = importlib.util.module_from_spec(spec)
        sys.modules["c3d_damage"] = mod
        spec.loader.exec_module(mod)
    return sys.modules["c3d_damage"]


def _ezc3d_markers(path):
    """(T, M, 3) points (NaN where the residual is negative), labels and rate by ezc3d alone."""
    import ezc3d

    c = ezc3d.c3d(str(path))
    pts = np.asarray(c["data"]["points"], dtype=float)
    xyz = np.transpose(pts[:3], (2, 1, 0)).copy()
    res = np.asarray(c["data"]["meta_points"]["residuals"])
    xyz[res[0].T < 0] = np.nan
    xyz[~np.isfinite(xyz)] = np.nan
    return xyz, list(c["parameters"]["POINT"]["LABELS"]["value"]), \
        float(c["parameters"]["POINT"]["RATE"]["value"][0])


def _assert_read_as_ezc3d(path):
    m = read_c3d(path)
    xyz, labels, rate = _ezc3d_markers(path)
    assert m.points.shape == xyz.shape, path.name
    assert np.array_equal(m.points, xyz, equal_nan=True), path.name  # bit for bit
    assert m.labels == [s.strip() for s in labels][:xyz.shape[1]] and m.rate == rate
    return m


def _took_direct(path) -> bool:
    return formats._c3d_points_direct(Path(path), formats._c3d_scan(Path(path))) is not None


def _with_analog(path: Path, n_frames=15, ratio=10, n_channels=4) -> Path:
    """A C3D with analog channels between the frames (as Vicon and Qualisys write), by ezc3d."""
    import ezc3d

    rng = np.random.default_rng(1)
    c = ezc3d.c3d()
    c["parameters"]["POINT"]["RATE"]["value"] = [100.0]
    c["parameters"]["POINT"]["LABELS"]["value"] = ["a", "b", "c"]
    c["parameters"]["POINT"]["UNITS"]["value"] = ["mm"]
    c["parameters"]["ANALOG"]["RATE"]["value"] = [100.0 * ratio]
    c["parameters"]["ANALOG"]["LABELS"]["value"] = [f"ch{i}" for i in range(n_channels)]
    pts = np.ones((4, 3, n_frames))
    pts[:3] = rng.normal(0, 50, (3, 3, n_frames))
    c["data"]["points"] = pts
    c["data"]["analogs"] = rng.normal(size=(1, n_channels, n_frames * ratio))
    c.write(str(path))
    # without the padding after the last frame: a reader that takes frames for longer than
    # they are finds the file cut short
    raw = path.read_bytes()
    data_start = (struct.unpack("<H", raw[16:18])[0] - 1) * 512
    path.write_bytes(raw[:data_start + n_frames * (4 * 3 + n_channels * ratio) * 4])
    return path


@pytest.fixture
def small(tmp_path):
    pts = np.random.default_rng(4).normal(0, 50, (12, 4, 3))
    return write_c3d(tmp_path / "s.c3d", pts, ["A", "B", "C", "D"], 120.0)


@pytest.mark.parametrize("value", [np.nan, np.inf, -np.inf, 0.0, -0.0])
@pytest.mark.parametrize("where", ["POINT:SCALE", "header and POINT:SCALE"])
def test_a_point_scale_that_is_not_a_finite_non_zero_number_is_refused(small, tmp_path,
                                                                         value, where):
    """NaN, +inf and +-0 are not negative, so ezc3d reads integer samples and multiplies them
    by the scale: all NaN, infinite or zero markers, returned as data. (-inf reads float
    samples, which carry no scale; the residuals, which do, become infinite: refused too.)
    A header scale alone is what ezc3d ignores (it reads POINT:SCALE)."""
    b = _bench()
    s = b.Seed("s", small.read_bytes())
    raw = (b._header_and_param_scale(s, s.raw, value) if where.startswith("header")
           else b._point_param(s, s.raw, "SCALE", "<f", value))
    f = tmp_path / "scale.c3d"
    f.write_bytes(raw)
    if value != -np.inf:  # what ezc3d makes of it: no marker position
        assert (np.nan_to_num(_ezc3d_markers(f)[0], nan=0.0) == 0).all()
    with pytest.raises(DataError, match=rf"scale\.c3d: C3D POINT:SCALE is {value:g}; it must "
                                        "be a finite non-zero number"):
        read_c3d(f)


@pytest.mark.parametrize("header,param", [(1.0, -1.0), (-1.0, 0.01), (0.5, -2.0)])
def test_header_and_point_scale_that_disagree_on_the_format_are_refused(small, tmp_path,
                                                                        header, param):
    """A negative scale means float samples (4-byte words), a positive one integers (2-byte):
    a file that says both cannot be read; ezc3d follows POINT:SCALE and returns garbage
    where the header was right."""
    b = _bench()
    s = b.Seed("s", small.read_bytes())
    raw = b._point_param(s, s.raw[:12] + struct.pack("<f", header) + s.raw[16:], "SCALE", "<f",
                         param)
    f = tmp_path / "format.c3d"
    f.write_bytes(raw)
    with pytest.raises(DataError, match=r"format\.c3d: C3D header and POINT:SCALE disagree on "
                                        r"the point format"):
        read_c3d(f)


@pytest.mark.parametrize("damage", ["header analog samples +ratio", "header analog samples 0",
                                    "header analog samples +1", "header points +1",
                                    "header points -1", "header samples per frame x2"])
def test_frames_are_laid_out_by_the_parameters_as_ezc3d_reads_them(tmp_path, damage):
    """The header's point and analog counts (or samples per frame) disagree with POINT:USED
    and ANALOG:USED x ANALOG:RATE / POINT:RATE. ezc3d reads the frames the parameters
    describe; so must read_c3d (the direct reader declines such a file, and talkface's
    truncation check must not take frames for longer than the parameters make them: the file
    ends right after its last frame)."""
    f = _with_analog(tmp_path / "a.c3d")
    raw = f.read_bytes()
    words = list(struct.unpack("<256H", raw[:512]))
    assert words[2] == 40 and words[9] == 10
    assert _took_direct(f)
    ref = _assert_read_as_ezc3d(f)
    assert ref.n_frames == 15
    field, change = {"header analog samples +ratio": (2, 10), "header analog samples 0": (2, -40),
                     "header analog samples +1": (2, 1), "header points +1": (1, 1),
                     "header points -1": (1, -1), "header samples per frame x2": (9, 10)}[damage]
    words[field] += change
    g = tmp_path / "d.c3d"
    g.write_bytes(struct.pack("<256H", *words) + raw[512:])
    if field != 9:  # (the direct reader does not use the header's samples per frame)
        assert not _took_direct(g)
    m = _assert_read_as_ezc3d(g)
    assert m.n_frames == 15 and np.array_equal(m.points, ref.points, equal_nan=True)


@pytest.mark.parametrize("name", ["Optotrak", "Qualisys", "Vicon"])
def test_real_files_read_as_ezc3d_alone_reads_them(realdata_dir, name):
    """The real files through read_c3d (the direct reader) and through ezc3d alone, outside
    talkface's checks: the same markers bit for bit (Optotrak: the 29 whole frames)."""
    f = realdata_dir / "c3d" / f"{name}.c3d"
    assert _took_direct(f)
    m = _assert_read_as_ezc3d(f)
    assert m.n_frames == {"Optotrak": 29, "Qualisys": 340, "Vicon": 580}[name]


def test_real_files_with_a_header_analog_count_off_read_as_ezc3d(realdata_dir, tmp_path):
    """Qualisys (69 channels x 10) and Vicon (38 x 20), their header's analog count changed by
    a whole number of samples per frame and to 0: the direct reader took both and sliced
    misaligned frames (the analog count it skipped was the header's)."""
    for name in ("Qualisys", "Vicon"):
        raw = (realdata_dir / "c3d" / f"{name}.c3d").read_bytes()
        words = list(struct.unpack("<256H", raw[:512]))
        for n_analog in (words[2] + words[9], 0):
            f = tmp_path / f"{name}-{n_analog}.c3d"
            f.write_bytes(raw[:4] + struct.pack("<H", n_analog) + raw[6:])
            assert not _took_direct(f)
            _assert_read_as_ezc3d(f)


def test_the_damage_catalogue_is_read_as_ezc3d_reads_it_or_refused(tmp_path):
    """Every damaged file of the catalogue derived from talkface-written files, the built-in
    neutral.c3d and a file with analog channels: where read_c3d returns markers, ezc3d alone
    returns the same arrays."""
    b = _bench()
    seeds = [s for s in b.seeds(tmp_path) if not s.name.endswith(("Optotrak.c3d",
                                                                 "Qualisys.c3d", "Vicon.c3d"))]
    seeds.append(b.Seed("analog", _with_analog(tmp_path / "an.c3d").read_bytes()))
    read = refused = 0
    logging.disable(logging.WARNING)
    try:
        for s in seeds:
            for i, (what, data) in enumerate(b.damages(s)):
                f = tmp_path / f"{s.name}-{i}.c3d"
                f.write_bytes(data)
                try:
                    read_c3d(f)
                except DataError as exc:
                    assert "\n" not in str(exc) and str(f) in str(exc), what
                    refused += 1
                    continue
                try:
                    _assert_read_as_ezc3d(f)
                except AssertionError:
                    raise AssertionError(f"{s.name}: {what}: read_c3d and ezc3d differ") from None
                read += 1
                f.unlink()
    finally:
        logging.disable(logging.NOTSET)
    assert read > 300 and refused > 150  # both outcomes are exercised


def test_an_infinite_point_rate_is_refused(small, tmp_path):
    """ezc3d returns the markers with a rate of inf (any duration computed from it is 0)."""
    b = _bench()
    s = b.Seed("s", small.read_bytes())
    f = tmp_path / "rate.c3d"
    f.write_bytes(b._point_param(s, s.raw, "RATE", "<f", np.inf))
    assert _ezc3d_markers(f)[2] == np.inf
    with pytest.raises(DataError, match=r"rate\.c3d: C3D POINT:RATE is inf; it must be a finite"):
        read_c3d(f)


def test_the_cli_prints_one_line_for_a_damaged_c3d(tmp_path, small):
    """``animate --compare`` with damaged C3D files: one line naming the file and the
    problem, exit status 1, no traceback, nothing written."""
    import json
    import subprocess

    from corpus_helpers import SHIPPED_MODEL as model
    from corpus_helpers import builtin_or_skip

    corpus = builtin_or_skip()
    if not (model / "model.json").is_file():
        pytest.skip("the shipped model data/models/chmm-3x3-a1 is not present")
    uid = json.loads((model / "model.json").read_text())["meta"]["held_out"][0]
    b = _bench()
    s = b.Seed("s", small.read_bytes())
    cases = {"scale.c3d": (b._point_param(s, s.raw, "SCALE", "<f", np.nan),
                           "C3D POINT:SCALE is nan; it must be a finite non-zero number"),
             "format.c3d": (s.raw[:12] + struct.pack("<f", 1.0) + s.raw[16:],
                            "C3D header and POINT:SCALE disagree on the point format")}
    for name, (data, problem) in cases.items():
        bad = tmp_path / name
        bad.write_bytes(data)
        out = tmp_path / "v.mp4"
        r = subprocess.run([sys.executable, "-m", "talkface.cli", "animate",
                            str(corpus / f"{uid}.flac"), "--model", str(model), "--labels",
                            str(corpus / f"{uid}.TextGrid"), "-o", str(out), "--compare",
                            str(bad), "--size", "64"], capture_output=True, text=True)
        lines = r.stderr.strip().splitlines()
        assert r.returncode == 1 and "Traceback" not in r.stderr, r.stderr
        assert len(lines) == 1 and lines[0].startswith(f"talkface: {bad}: {problem}"), r.stderr
        assert not out.exists()


def test_a_damaged_rotation_group_ezc3d_refuses_is_read(small, tmp_path):
    """ezc3d writes a ROTATION group (its own extension, not in the C3D standard) and
    refuses a file whose ROTATION:DATA_START or :USED is missing, though nothing of the point
    data depends on it. The direct reader reads the points; they are those of the undamaged
    file, and the independent reader (the ``c3d`` package) reads the same."""
    import ezc3d

    pyc3d = pytest.importorskip("c3d")
    raw = small.read_bytes()
    fields = _bench().parameter_fields(raw)
    assert ("ROTATION", "DATA_START") in fields
    at = fields[("ROTATION", "DATA_START")][0]
    name_at = raw.rindex(b"DATA_START", 0, at)
    ref = read_c3d(small)
    for new in (b"DATA_STXRT", b"DATA_START"[:4] + b"\x00" * 6):
        f = tmp_path / "rot.c3d"
        f.write_bytes(raw[:name_at] + new + raw[name_at + 10:])
        with pytest.raises(RuntimeError, match="DATA_START is not present in ROTATION"):
            ezc3d.c3d(str(f))
        assert _took_direct(f)
        m = read_c3d(f)
        assert np.array_equal(m.points, ref.points, equal_nan=True) and m.labels == ref.labels
        with open(f, "rb") as fh, warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)
            frames = np.array([p for _, p, _ in pyc3d.Reader(fh).read_frames()])
        xyz = frames[:, :, :3].copy()
        xyz[frames[:, :, 3] < 0] = np.nan
        assert np.array_equal(xyz, m.points, equal_nan=True)
