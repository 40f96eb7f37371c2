"""Readers and writers for the formats labs use, through maintained libraries.

* C3D (motion capture; Vicon, Qualisys, OptiTrack, Optotrak export it): float point data
  from an Intel-order file is sliced out of the data section with numpy, every other variant
  is read by ezc3d (the same arrays bit for bit where both apply; ezc3d's Python wrapper
  builds every parameter of the file, 3 ms per utterance). Points are returned as (T, M, 3)
  float64 in millimetres whatever the file's POINT:UNITS (m, cm, mm; one unit or one per
  marker), with NaN where the residual is negative (the C3D convention for a missing sample)
  or the coordinates are not finite. Written by ezc3d with talkface's mark in the standard's
  place for the writing program, ``MANUFACTURER:COMPANY`` and ``SOFTWARE`` ("talkface") and
  ``VERSION_LABEL``, and the file's SHA-256 (with these 64 digits read as zeros) in a
  parameter of its own group, ``TALKFACE:FILE_SHA256`` (C3D readers skip groups they do not
  know; vendors and ezc3d add their own): :func:`is_talkface_c3d` recognises talkface's own
  files by both, so a C3D another tool rewrote with the parameters copied along is not one.
* Praat TextGrid (short and long text format; UTF-8, UTF-16 or Latin-1) by a strict reader of
  Praat's token stream (:func:`parse_textgrid`: every declared interval must be there, every
  time finite and in order); written with praatio. The phone tier is chosen by name.
* HTK label files: ``start end label`` per line in 100 ns units (integer milliseconds and
  seconds with decimals are detected from the phone durations and logged); HTS full-context
  names such as ``x^x-sil+ao=th@x_x/...`` are reduced to their centre phone.

Every reader raises :class:`talkface.errors.DataError` naming the file and the problem.
"""

from __future__ import annotations

import logging
import os
import re
import struct
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from talkface import __version__
from talkface.errors import DataError, ParameterError
from talkface.io import DIGEST_BLANK, GENERATOR_NAME, atomic_output, file_sha256, sign_file

log = logging.getLogger(__name__)

_UNIT_TO_MM = {"mm": 1.0, "cm": 10.0, "m": 1000.0, "dm": 100.0, "in": 25.4}
HTK_UNITS_PER_S = 1e7


@dataclass(frozen=True)
class MarkerData:
    """Marker trajectories from a C3D file.

    Attributes
    ----------
    points : ndarray of shape (T, M, 3)
        Positions in mm; NaN where a marker was not seen.
    labels : list of str, length M
    rate : float
        Frame rate in Hz.
    """

    points: np.ndarray
    labels: list[str]
    rate: float

    @property
    def n_frames(self) -> int:
        return int(self.points.shape[0])

    @property
    def duration(self) -> float:
        return self.n_frames / self.rate

    def select(self, labels: list[str]) -> np.ndarray:
        """(T, len(labels), 3) points of the named markers, in the order given."""
        idx = {lab: i for i, lab in enumerate(self.labels)}
        return self.points[:, [idx[lab] for lab in labels]]


@dataclass(frozen=True)
class Segment:
    """One labelled interval in seconds: [start, end)."""

    label: str
    start: float
    end: float


def _param(c3d, group: str, name: str, default=None):
    try:
        return c3d["parameters"][group][name]["value"]
    except KeyError:
        return default


C3D_BLOCK = 512
_C3D_PROCESSORS = {84: "<", 85: "<", 86: ">"}  # Intel, DEC (little-endian words), MIPS
#: a C3D header declaring more than this is refused before ezc3d allocates anything
C3D_MAX_BYTES = 4 << 30


@dataclass(frozen=True)
class C3DLayout:
    """What a C3D file's header and parameters declare, and how much of it the file holds."""

    size: int           # bytes in the file
    declared: int       # bytes the header and POINT:FRAMES declare (a lower bound)
    n_frames: int       # frames declared
    complete: int       # frames whose data lies entirely inside the file
    byte_order: str

    @property
    def truncated(self) -> bool:
        return self.size < self.declared


def c3d_layout(path: str | Path) -> C3DLayout:
    """Check a C3D file's structure without reading its data; a DataError when malformed.

    Reads the 512-byte header and the parameter section: the parameter blocks must lie in the
    file, every parameter record inside its section (a malformed one is refused here, before
    the C3D library walks it), POINT:SCALE must be a finite non-zero number of the header's
    sign, and a header declaring more than 4 GB is refused before anything is allocated.
    ``frames x (points x 4 + analog samples) x word`` data bytes should follow the data start
    block, counted as ezc3d reads them (the parameters overrule the header); a shorter file is
    truncated (a full disk, an interrupted copy).
    """
    return _c3d_scan(Path(path)).layout


@dataclass(frozen=True)
class _C3DScan:
    """A C3D file's header and parameter section, walked once (:func:`_c3d_scan`)."""

    layout: C3DLayout
    processor: int          # 84 Intel, 85 DEC, 86 MIPS
    header_words: tuple     # the header's 256 16-bit words
    header_scale: float     # the header's point scale (< 0: float data)
    records: list           # [(group, name, type, dims, data bytes, exact)], file order
    data_start: int         # byte offset of the first frame
    frame_bytes: int        # bytes per frame (points and analog samples), as ezc3d reads it
    n_points: int           # points per frame (POINT:USED, else the header's)
    n_analog: int           # analog samples per frame (ANALOG:USED x the rate ratio, else
                            # the header's)


def _c3d_scan(path: Path) -> _C3DScan:
    try:
        with open(path, "rb") as fh:
            head = fh.read(C3D_BLOCK)
            size = os.fstat(fh.fileno()).st_size
            if len(head) < C3D_BLOCK:
                raise DataError(path, f"not a C3D file (only {size} bytes; the header alone "
                                      f"is {C3D_BLOCK})")
            if head[1] != 0x50:
                raise DataError(path, "not a C3D file (no C3D signature in byte 2)")
            param_block = head[0]
            if param_block < 2:
                raise DataError(path, f"not a C3D file (parameter block {param_block})")
            fh.seek((param_block - 1) * C3D_BLOCK)
            phead = fh.read(4)
            section = b""
            if len(phead) == 4:
                fh.seek((param_block - 1) * C3D_BLOCK)
                section = fh.read(phead[2] * C3D_BLOCK)
    except OSError as exc:
        raise DataError(path, f"unreadable ({exc.strerror})") from None
    if len(phead) < 4:
        raise DataError(path, f"truncated C3D file: {size} bytes, the parameter section "
                              f"starts at {(param_block - 1) * C3D_BLOCK}")
    order = _C3D_PROCESSORS.get(phead[3])
    if order is None:
        raise DataError(path, f"not a C3D file (unknown processor type {phead[3]})")
    n_param_blocks = phead[2]
    param_start = (param_block - 1) * C3D_BLOCK
    param_end = param_start + n_param_blocks * C3D_BLOCK
    if size < param_end:
        raise DataError(path, f"truncated C3D file: {size} bytes, the parameter section alone "
                              f"ends at {param_end}")
    records = _c3d_parameter_records(section, order, path)
    params = {(g, n): (t, d, b) for g, n, t, d, b, _ in records}
    words = struct.unpack(order + "256H", head)
    dec = phead[3] == 85
    first, last = words[3], words[4]
    data_block = words[8]
    header_scale = _c3d_float(head[12:16], order, dec=dec)
    n_frames = last - first + 1 if last >= first else 0
    # The frame layout as ezc3d reads it (its updateHeader): the parameters overrule the
    # header: POINT:USED points (else the header's), POINT:SCALE's sign (else the header's),
    # ANALOG:USED x int(ANALOG:RATE / POINT:RATE) analog samples (none without them),
    # POINT:FRAMES frames unless it is 0. A scale that is no number, or one whose sign the
    # header contradicts, leaves the samples' format unknown: refused.
    def value(group: str, name: str) -> float | None:
        return _c3d_first_value(params.get((group, name)), order, dec)

    n_points = _c3d_count(value("POINT", "USED"), words[1])
    scale = value("POINT", "SCALE")
    if scale is None:
        scale = header_scale
    elif not (np.isfinite(scale) and scale != 0.0):
        raise DataError(path, f"C3D POINT:SCALE is {scale:g}; it must be a finite non-zero "
                              "number (negative: float data)")
    elif np.isfinite(header_scale) and header_scale != 0.0 and (header_scale < 0) != (scale < 0):
        raise DataError(path, f"C3D header and POINT:SCALE disagree on the point format: "
                              f"{header_scale:g} ({'float' if header_scale < 0 else 'integer'}) "
                              f"in the header, {scale:g} ({'float' if scale < 0 else 'integer'})"
                              " in the parameters")
    word = 4 if scale < 0 else 2
    point_rate, analog_rate = value("POINT", "RATE"), value("ANALOG", "RATE")
    per_frame = 1  # ezc3d's rule, also for a file without an ANALOG group (no samples)
    if point_rate is not None and np.isfinite(point_rate) and abs(point_rate) >= 1:
        ratio = (analog_rate or 0.0) / point_rate
        per_frame = int(ratio) if np.isfinite(ratio) and 0 <= ratio < 65536 else 0
    n_analog = _c3d_count(value("ANALOG", "USED"), 0) * per_frame
    frames_value = value("POINT", "FRAMES")
    if frames_value is not None and np.isfinite(frames_value) and 0 < frames_value < 1e9:
        n_frames = int(frames_value)
    frame_bytes = (4 * n_points + n_analog) * word
    data_start = (max(data_block, 1) - 1) * C3D_BLOCK
    declared = max(param_end, data_start + n_frames * frame_bytes if n_frames else 0)
    if declared > C3D_MAX_BYTES:
        raise DataError(path, f"C3D header declares {declared / 1e9:.1f} GB of data; refused")
    complete = n_frames
    if n_frames and data_block >= 2 and size < declared:
        complete = max(0, (size - data_start) // frame_bytes) if frame_bytes else 0
    layout = C3DLayout(size, declared, n_frames, int(complete), order)
    return _C3DScan(layout, phead[3], words, header_scale, records, data_start, frame_bytes,
                    n_points, n_analog)


def _c3d_first_value(param: tuple | None, order: str, dec: bool) -> float | None:
    """The first value of a BYTE (1), INT (2, unsigned as ezc3d's counts) or FLOAT (4)
    parameter; None if absent, empty or of another type."""
    if param is None:
        return None
    ptype, _, data = param
    if ptype == 4 and len(data) >= 4:
        return _c3d_float(data[:4], order, dec)
    if ptype == 2 and len(data) >= 2:
        return float(struct.unpack(order + "H", data[:2])[0])
    if ptype == 1 and len(data) >= 1:
        return float(data[0])
    return None


def _c3d_count(value: float | None, default: int) -> int:
    """A count parameter's value as ezc3d takes it (``default`` where absent or not a count)."""
    if value is None or not (np.isfinite(value) and 0 <= value < 65536):
        return default
    return int(value)


_C3D_TYPE_BYTES = {-1: 1, 1: 1, 2: 2, 4: 4}


def _c3d_parameters(section: bytes, order: str, path: Path) -> dict:
    """Walk a C3D parameter section: {(GROUP, NAME): (type, dims, data bytes)}.

    Every record must lie inside the section and its data must fit its dimensions; a
    malformed section is a DataError here, before the C3D library walks it.
    """
    return {(g, n): (t, d, b)
            for g, n, t, d, b, _ in _c3d_parameter_records(section, order, path)}


def _c3d_parameter_records(section: bytes, order: str, path: Path) -> list:
    """The records of :func:`_c3d_parameters` in file order: [(GROUP, NAME, type, dims, data
    bytes, exact)] (a name may repeat; the dict keeps the last). ``exact``: the group's and
    the parameter's names are stored upper case without padding, as they are returned."""
    groups: dict[int, str] = {}
    exact_groups: dict[int, bool] = {}
    raw: list[tuple[int, str, int, tuple[int, ...], bytes, bool]] = []
    pos = 4
    n = len(section)
    for _ in range(100_000):
        if pos + 2 > n:
            break
        name_len = abs(struct.unpack("b", section[pos:pos + 1])[0])
        gid = struct.unpack("b", section[pos + 1:pos + 2])[0]
        if name_len == 0 or gid == 0:
            break
        name_end = pos + 2 + name_len
        if name_end + 2 > n:
            raise DataError(path, f"malformed C3D parameter section (record at byte {pos} "
                                  "runs past it)")
        raw_name = section[pos + 2:name_end].decode("latin-1")
        name = raw_name.strip().upper()
        offset = struct.unpack(order + "h", section[name_end:name_end + 2])[0]
        body = name_end + 2
        if gid < 0:
            if -gid in groups or name in groups.values():
                raise DataError(path, f"malformed C3D parameter section (group {name!r} "
                                      f"defined twice)")
            groups[-gid] = name
            exact_groups[-gid] = raw_name == name
        else:
            if body + 2 > n:
                raise DataError(path, f"malformed C3D parameter {name!r}")
            ptype = struct.unpack("b", section[body:body + 1])[0]
            ndims = section[body + 1]
            if ptype not in _C3D_TYPE_BYTES or ndims > 7 or body + 2 + ndims > n:
                raise DataError(path, f"malformed C3D parameter {name!r} (type {ptype}, "
                                      f"{ndims} dimensions)")
            dims = tuple(section[body + 2:body + 2 + ndims])
            if ptype == -1 and not dims:  # ezc3d crashes (segfault) on a text without a length
                raise DataError(path, f"malformed C3D parameter {name!r} (text without "
                                      "dimensions)")
            count = int(np.prod(dims)) if dims else 1
            data_start = body + 2 + ndims
            data_end = data_start + count * _C3D_TYPE_BYTES[ptype]
            if data_end > n:
                raise DataError(path, f"malformed C3D parameter {name!r} (its data runs past "
                                      "the parameter section)")
            raw.append((gid, name, ptype, dims, section[data_start:data_end],
                        raw_name == name))
            body = data_end
        # the description (a length byte and the text) ends the record, before the next one
        if body >= n or body + 1 + section[body] > n:
            raise DataError(path, f"malformed C3D parameter section (record {name!r} runs "
                                  "past it)")
        record_end = body + 1 + section[body]
        nxt = name_end + offset
        if offset != 0 and nxt < record_end:
            raise DataError(path, f"malformed C3D parameter section (record {name!r} is "
                                  f"longer than its offset to the next one)")
        if offset == 0:
            break
        if nxt <= pos or nxt > n:
            raise DataError(path, f"malformed C3D parameter section (record {name!r} points "
                                  f"to byte {nxt})")
        pos = nxt
    return [(groups.get(gid, f"#{gid}"), name, ptype, dims, data,
             exact and exact_groups.get(gid, False))
            for gid, name, ptype, dims, data, exact in raw]


def _c3d_float(raw: bytes, order: str, dec: bool) -> float:
    """A 4-byte C3D float (IEEE, or DEC F-float on DEC processors)."""
    if dec:  # DEC F-float: the two 16-bit words in the other order, exponent bias 2 higher
        return struct.unpack("<f", raw[2:4] + raw[0:2])[0] / 4.0
    return struct.unpack(order + "f", raw)[0]


def read_c3d(path: str | Path) -> MarkerData:
    """Read marker trajectories from a C3D file (see the module docstring for conventions).

    Files with float point data from an Intel-order processor (what Vicon, Qualisys,
    Optotrak and talkface write) are read directly (:func:`_c3d_points_direct`: the point
    records sliced out of the data section with numpy); every other variant (DEC or MIPS
    processors, integer data, parameters that disagree with the header) goes through ezc3d.
    Both give the same arrays bit for bit where the direct path applies
    (``tests/corpus/test_formats.py::test_direct_c3d_reader_equals_ezc3d_*``).
    """
    path = Path(path)
    if not path.is_file():
        raise DataError(path, "file not found")
    scan = _c3d_scan(path)  # a malformed parameter section never reaches ezc3d
    layout = scan.layout
    direct = _c3d_points_direct(path, scan)
    pts, missing, labels, rate, units = direct if direct is not None else _c3d_points_ezc3d(
        path, layout)
    if layout.truncated:
        # only the frames wholly inside the file are kept
        log.warning("%s: truncated C3D file: %d of %d bytes, %d of the %d declared frames "
                    "complete (only those are read)", path, layout.size, layout.declared,
                    layout.complete, layout.n_frames)
    if pts.ndim != 3 or pts.shape[2] < 3 or pts.shape[0] == 0:
        raise DataError(path, "C3D file holds no 3-D point data")
    n_markers = pts.shape[1]
    labels = [str(s).strip() for s in labels][:n_markers]
    if len(labels) < n_markers or any(not lab for lab in labels):
        raise DataError(path, f"C3D file has {n_markers} markers but "
                              f"{sum(bool(lab) for lab in labels)} labels (POINT:LABELS)")
    if len(set(labels)) != len(labels):
        dup = sorted({lab for lab in labels if labels.count(lab) > 1})
        raise DataError(path, f"duplicate marker labels: {', '.join(dup)}")
    rate = float(rate[0]) if len(rate) else 0.0
    if not rate > 0:
        raise DataError(path, "C3D POINT:RATE is missing or not positive")
    if not np.isfinite(rate):
        raise DataError(path, f"C3D POINT:RATE is {rate:g}; it must be a finite number of "
                              "frames per second")
    xyz = pts[:, :, :3]
    if missing is not None:
        if missing.shape[1] == xyz.shape[1]:
            n = min(len(missing), len(xyz))
            xyz[:n][missing[:n]] = np.nan
        else:
            raise DataError(path, f"C3D residuals cover {missing.shape[1]} markers, the points "
                                  f"{xyz.shape[1]}")
    xyz[~np.isfinite(xyz)] = np.nan
    units = [str(u).strip().lower() for u in (units or ["mm"])]
    scale = np.ones(n_markers)
    for m in range(n_markers):
        u = units[m] if len(units) == n_markers else units[0]
        if u not in _UNIT_TO_MM:
            raise DataError(path, f"unknown POINT:UNITS {u!r} (expected mm, cm or m)")
        scale[m] = _UNIT_TO_MM[u]
    xyz *= scale[None, :, None]
    return MarkerData(points=xyz, labels=labels, rate=rate)


#: the raw pieces of a C3D file's markers: (T, M, 3+) float64 points (a fresh array), (T, M)
#: bool missing samples (negative residual) or None, the label strings, POINT:RATE's values
#: and POINT:UNITS's strings (None: absent)
_RawPoints = tuple


def _c3d_points_ezc3d(path: Path, layout: C3DLayout) -> _RawPoints:
    """The markers of any C3D file ezc3d reads (the general path of :func:`read_c3d`)."""
    import ezc3d

    try:
        c = ezc3d.c3d(str(path))
    except Exception as exc:  # ezc3d raises plain RuntimeError/IOError on bad files
        why = str(exc).strip() or type(exc).__name__
        raise DataError(path, f"not a readable C3D file ({why})") from None
    pts = np.asarray(c["data"]["points"], dtype=float)  # (4, M, T)
    if layout.truncated and pts.ndim == 3:
        pts = pts[:, :, :layout.complete]  # ezc3d reads what there is
    if pts.ndim != 3 or pts.shape[0] < 3 or pts.shape[2] == 0:
        raise DataError(path, "C3D file holds no 3-D point data")
    labels = list(_param(c, "POINT", "LABELS", []) or [])
    for extra in ("LABELS2", "LABELS3", "LABELS4"):
        labels += list(_param(c, "POINT", extra, []) or [])
    rate = _param(c, "POINT", "RATE", [0.0])
    res = c["data"].get("meta_points", {}).get("residuals")
    missing = np.asarray(res)[0].T < 0 if res is not None and np.size(res) else None
    units = _param(c, "POINT", "UNITS", None)
    return np.transpose(pts[:3], (2, 1, 0)).copy(), missing, labels, rate, units


_C3D_DIRECT_KEYS = ("USED", "SCALE", "RATE", "FRAMES", "DATA_START", "UNITS", "LABELS",
                    "LABELS2", "LABELS3", "LABELS4")


def _c3d_points_direct(path: Path, scan: _C3DScan) -> _RawPoints | None:
    """The markers of a plain float, Intel-order C3D file read with numpy; None where the file
    is any other variant (then ezc3d reads it).

    A frame is ``points x (x, y, z, residual word) x float32`` followed by the analog samples;
    a sample is missing where its residual word, read as a float32, is negative (not -0.0,
    not NaN), as ezc3d 1.7 reads it. Taken only where the header and the
    parameters agree on every number ezc3d uses (points, analog samples per frame, frames,
    data start, scale) and the texts are printable ASCII, so that both readers see the same
    file.
    """
    w = scan.header_words
    lay = scan.layout
    n_points = w[1]
    if (scan.processor != 84 or not (scan.header_scale < 0 and np.isfinite(scan.header_scale))
            or not 0 < n_points < 32768 or lay.complete == 0 or w[8] < 2
            or not 0 < w[3] <= w[4] < 32768  # counts ezc3d reads as signed words
            or n_points != scan.n_points or w[2] != scan.n_analog  # the layout ezc3d reads
            or (w[2] and (not w[9] or w[2] % w[9]))):
        return None
    point: dict[str, tuple] = {}
    for group, name, ptype, dims, data, exact in scan.records:
        if group == "POINT" and name in _C3D_DIRECT_KEYS:
            if name in point or not exact:
                return None  # ezc3d might see another one
            point[name] = (ptype, dims, data)
    used, scale, rate = (_c3d_number(point.get(k), t) for k, t in
                         (("USED", 2), ("SCALE", 4), ("RATE", 4)))
    frames, start = _c3d_number(point.get("FRAMES"), 2), _c3d_number(point.get("DATA_START"), 2)
    if (used != n_points or scale is None or not (scale < 0 and np.isfinite(scale))
            or rate is None or ("FRAMES" in point and frames != w[4] - w[3] + 1)
            or ("DATA_START" in point and start != w[8]) or lay.n_frames != w[4] - w[3] + 1):
        return None
    texts = {k: _c3d_texts(point[k]) for k in _C3D_DIRECT_KEYS[5:] if k in point}
    if "LABELS" not in texts or any(t is None for t in texts.values()):
        return None
    with open(path, "rb") as fh:
        fh.seek(scan.data_start)
        raw = fh.read(lay.complete * scan.frame_bytes)
    if len(raw) < lay.complete * scan.frame_bytes:
        return None
    frames_u8 = np.frombuffer(raw, np.uint8).reshape(lay.complete, scan.frame_bytes)
    words = np.ascontiguousarray(frames_u8[:, :16 * n_points]).view("<f4").reshape(
        lay.complete, n_points, 4)
    with np.errstate(invalid="ignore"):  # signalling NaNs become quiet ones, as in ezc3d
        pts = words[:, :, :3].astype(np.float64)
    missing = words[:, :, 3] < 0  # -0.0 and NaN are not negative
    labels = [lab for k in ("LABELS", "LABELS2", "LABELS3", "LABELS4") for lab in
              (texts.get(k) or [])]
    return pts, missing, labels, [rate], texts.get("UNITS")


def _c3d_number(param: tuple | None, ptype: int) -> float | None:
    """The one value of a scalar INT (2, read unsigned as ezc3d's counts) or FLOAT (4)
    Intel-order parameter; None if absent, of another type or not one value."""
    if param is None or param[0] != ptype or int(np.prod(param[1])) != 1:
        return None
    return struct.unpack("<H" if ptype == 2 else "<f", param[2])[0]


def _c3d_texts(param: tuple) -> list[str] | None:
    """A CHAR parameter of one or two dimensions as its strings (trailing blanks dropped);
    None for any other shape, an empty dimension or bytes that are not printable ASCII."""
    ptype, dims, data = param
    if ptype != -1 or not 1 <= len(dims) <= 2 or 0 in dims or any(
            b < 0x20 or b > 0x7e for b in data):
        return None
    text = data.decode("ascii")
    n = dims[0]
    return [text[i:i + n].rstrip() for i in range(0, len(text), n)]


def write_c3d(path: str | Path, points: np.ndarray, labels: list[str], rate: float) -> Path:
    """Write (T, M, 3) positions in mm (NaN = missing, residual -1) to a C3D file atomically."""
    import ezc3d

    points = np.asarray(points, dtype=float)
    if points.ndim != 3 or points.shape[2] != 3 or points.shape[1] != len(labels):
        raise ParameterError(f"points must be (T, {len(labels)}, 3); got {points.shape}")
    T, M, _ = points.shape
    c = ezc3d.c3d()
    c["parameters"]["POINT"]["RATE"]["value"] = [float(rate)]
    c["parameters"]["POINT"]["LABELS"]["value"] = list(labels)
    c["parameters"]["POINT"]["UNITS"]["value"] = ["mm"]
    data = np.ones((4, M, T))
    data[:3] = np.transpose(points, (2, 1, 0))
    missing = ~np.isfinite(points).all(axis=2).T
    data[:3, missing] = np.nan
    c["data"]["points"] = data
    res = np.zeros((1, M, T))
    res[0, missing] = -1.0
    c["data"]["meta_points"]["residuals"] = res
    c.add_parameter("MANUFACTURER", "COMPANY", GENERATOR_NAME)
    c.add_parameter("MANUFACTURER", "SOFTWARE", GENERATOR_NAME)
    c.add_parameter("MANUFACTURER", "VERSION_LABEL", __version__)
    c.add_parameter(*_C3D_DIGEST, DIGEST_BLANK)
    path = Path(path)
    with atomic_output(path, suffix=".c3d") as tmp:
        c.write(str(tmp))
        # ezc3d reports no write error: a full disk leaves a short file, caught here
        try:
            written = c3d_layout(tmp)
        except DataError as exc:
            raise DataError(path, f"cannot write: the C3D came out malformed ({exc.problem}); "
                                  "no space left?") from None
        if written.truncated or written.n_frames != T:
            raise DataError(path, f"cannot write: the C3D came out incomplete ({written.size} "
                                  f"of {written.declared} bytes); no space left?")
        at = _c3d_digest_offset(tmp, DIGEST_BLANK)
        if at is None:
            raise DataError(path, "cannot write: the C3D's digest parameter is not where "
                                  "talkface expects it")
        sign_file(tmp, at)
    return path


#: the parameter holding a talkface C3D's SHA-256 (:func:`write_c3d`)
_C3D_DIGEST = ("TALKFACE", "FILE_SHA256")


def _c3d_digest_offset(path: Path, digest: str) -> int | None:
    """The file offset of the digest parameter's 64 characters: where ``digest`` occurs,
    exactly once, in the parameter section (None otherwise)."""
    with open(path, "rb") as fh:
        head = fh.read(C3D_BLOCK)
        start = (head[0] - 1) * C3D_BLOCK
        fh.seek(start)
        phead = fh.read(4)
        if len(phead) < 4:
            return None
        fh.seek(start)
        section = fh.read(phead[2] * C3D_BLOCK)
    at = section.find(digest.encode("ascii"))
    if at < 0 or section.find(digest.encode("ascii"), at + 1) >= 0:
        return None
    return start + at


def is_talkface_c3d(path: str | Path) -> bool:
    """True if ``path`` is a C3D :func:`write_c3d` wrote and nothing changed since:
    ``MANUFACTURER:SOFTWARE`` is talkface and ``TALKFACE:FILE_SHA256`` is the file's digest."""
    path = Path(path)
    try:
        scan = _c3d_scan(path)
    except DataError:
        return False
    if scan.processor != 84:
        return False
    params = {(g, n): (t, d, b) for g, n, t, d, b, _ in scan.records}
    texts = {key: _c3d_texts(params[key]) if key in params else None
             for key in (("MANUFACTURER", "SOFTWARE"), _C3D_DIGEST)}
    software, digest = texts[("MANUFACTURER", "SOFTWARE")], texts[_C3D_DIGEST]
    if software != [GENERATOR_NAME] or digest is None or len(digest) != 1:
        return False
    value = digest[0]
    if len(value) != 64 or value == DIGEST_BLANK:
        return False
    at = _c3d_digest_offset(path, value)
    return at is not None and file_sha256(path, blank=at) == value


_HTS_CENTRE = re.compile(r"^[^-]*-([^+]+)\+")


def centre_phone(label: str) -> str:
    """Reduce an HTS full-context label to its centre phone; plain labels pass through."""
    m = _HTS_CENTRE.match(label)
    return m.group(1) if m else label


#: a plausible median phone duration (s); label times are read in the unit that gives one
PHONE_MEDIAN_RANGE_S = (0.01, 2.0)
#: label files larger than this are refused
LAB_MAX_BYTES = 64 << 20


def read_htk_lab(path: str | Path) -> list[Segment]:
    """Read an HTK label file (``start end label``) into segments in seconds.

    HTK's unit is 100 ns. Files written by other tools also come in integer milliseconds or
    in seconds with decimals; the unit is detected from the median phone duration (it must be
    10 ms - 2 s in the unit chosen) and any unit other than 100 ns is logged. Times must be
    finite, non-negative, each segment must end at or after its start and must not overlap
    the one before.
    """
    path = Path(path)
    try:
        if path.stat().st_size > LAB_MAX_BYTES:
            raise DataError(path, "far too large for a label file")
        text = path.read_text(encoding="utf-8", errors="strict")
    except FileNotFoundError:
        raise DataError(path, "file not found") from None
    except UnicodeDecodeError as exc:
        raise DataError(path, f"unreadable label file (not UTF-8: {exc.reason})") from None
    except OSError as exc:
        raise DataError(path, f"unreadable label file ({exc.strerror})") from None
    rows: list[tuple[int, float, float, str]] = []
    integers = True
    for n, line in enumerate(text.splitlines(), 1):
        fields = line.split()
        if not fields or fields[0] == "." or fields[0].startswith("#"):
            continue  # "." ends an HTK master label file; "#" starts a comment
        if fields[0].startswith('"') or fields[0] == "#!MLF!#":
            continue
        if len(fields) < 3:
            raise DataError(path, f"line {n}: expected 'start end label', got {line.strip()!r}")
        try:
            start, end = float(fields[0]), float(fields[1])
        except ValueError:
            raise DataError(path, f"line {n}: times must be numbers, got {fields[0]!r} "
                                  f"{fields[1]!r}") from None
        if not (np.isfinite(start) and np.isfinite(end)):
            raise DataError(path, f"line {n}: time {fields[0]} {fields[1]} is not finite")
        integers &= fields[0].lstrip("+-").isdigit() and fields[1].lstrip("+-").isdigit()
        rows.append((n, start, end, fields[2]))
    if not rows:
        raise DataError(path, "no labels in file")
    scale, unit = _lab_unit(path, rows, integers)
    if unit != "100 ns":
        log.warning("%s: label times read in %s (HTK labels are in 100 ns units)", path, unit)
    segs: list[Segment] = []
    for n, start, end, label in rows:
        start, end = start * scale, end * scale
        if start < 0:
            raise DataError(path, f"line {n}: negative time {start:.4f} s")
        if end < start:
            raise DataError(path, f"line {n}: end {end:.4f} s before start {start:.4f} s")
        if segs and start < segs[-1].end - 1e-6:
            raise DataError(path, f"line {n}: starts at {start:.4f} s, before the previous "
                                  f"label ends ({segs[-1].end:.4f} s)")
        segs.append(Segment(centre_phone(label), start, end))
    return segs


def _lab_unit(path: Path, rows, integers: bool) -> tuple[float, str]:
    """(seconds per unit, unit name) for label times, from the median segment duration."""
    durations = np.array([e - s for _, s, e, _ in rows])
    positive = durations[durations > 0]
    median = float(np.median(positive)) if positive.size else 0.0
    candidates = ([(1.0 / HTK_UNITS_PER_S, "100 ns"), (1e-3, "milliseconds")] if integers
                  else [(1.0, "seconds"), (1e-3, "milliseconds")])
    lo, hi = PHONE_MEDIAN_RANGE_S
    if median == 0.0:
        return candidates[0]
    for scale, unit in candidates:
        if lo <= median * scale <= hi:
            return scale, unit
    if len(rows) == 1 and integers:  # one long segment (e.g. a whole-file silence)
        return candidates[0]
    raise DataError(path, f"label times fit no unit: the median segment lasts {median:g} "
                          f"units, which is {median * candidates[0][0]:g} s in "
                          f"{candidates[0][1]} and {median * candidates[1][0]:g} s in "
                          f"{candidates[1][1]} (a phone lasts 10 ms - 2 s)")


def write_htk_lab(path: str | Path, segments: list[Segment]) -> Path:
    """Write segments as an HTK label file (100 ns units) atomically."""
    lines = [f"{round(s.start * HTK_UNITS_PER_S)} {round(s.end * HTK_UNITS_PER_S)} {s.label}"
             for s in segments]
    path = Path(path)
    with atomic_output(path) as tmp:
        tmp.write_text("\n".join(lines) + "\n", encoding="utf-8")
    return path


PHONE_TIER_NAMES = ("phones", "phone", "phonemes", "phoneme", "segments", "segment")


_TG_TOKEN = re.compile(
    r'"(?:[^"]|"")*"'                       # a string; "" is an escaped quote
    r'|\[[^\]\n]*\]'                        # an index of the long format: item [1], intervals [2]
    r'|<exists>|<absent>'
    r'|--undefined--'
    r'|(?<![\w.])[-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?(?![\w.])'
    r'|(?<![\w.])[-+]?(?:nan|inf|infinity)(?![\w.])', re.IGNORECASE)
#: TextGrid files larger than this are refused (a phone tier of hours is a few MB)
TEXTGRID_MAX_BYTES = 256 << 20


@dataclass(frozen=True)
class _Tier:
    kind: str                                    # "IntervalTier" or "TextTier"
    name: str
    xmin: float
    xmax: float
    entries: list[tuple[float, float, str]]      # (start, end, text); points have start == end


class _Truncated(Exception):
    """The token stream of a TextGrid ended early (turned into a DataError by the parser)."""


def _decode_text(raw: bytes) -> str:
    for bom, codec in ((b"\xef\xbb\xbf", "utf-8"), (b"\xfe\xff", "utf-16-be"),
                       (b"\xff\xfe", "utf-16-le")):
        if raw.startswith(bom):
            return raw[len(bom):].decode(codec, errors="strict")
    try:
        return raw.decode("utf-8")
    except UnicodeDecodeError:
        return raw.decode("latin-1")  # older tools write Latin-1; every byte decodes


def parse_textgrid(path: str | Path) -> tuple[float, float, list[_Tier]]:
    """Parse a Praat TextGrid in the short or the long text format (UTF-8, UTF-16, Latin-1).

    Praat reads both formats as one stream of numbers and quoted strings (the long format's
    ``key =`` names and ``[k]`` indices are decoration), and so does this reader. Every count
    the file declares must be met: a file cut short is refused, naming the tier and how many
    of its intervals are there. Every time must be finite, intervals must not run backwards,
    overlap or leave their tier's range.

    Returns
    -------
    xmin, xmax : float
    tiers : list of _Tier
    """
    path = Path(path)
    try:
        size = path.stat().st_size
        if size > TEXTGRID_MAX_BYTES:
            raise DataError(path, f"{size / 2**20:.0f} MB is far too large for a TextGrid")
        raw = path.read_bytes()
    except FileNotFoundError:
        raise DataError(path, "file not found") from None
    except OSError as exc:
        raise DataError(path, f"unreadable ({exc.strerror})") from None
    if raw.startswith(b"ooBinaryFile"):
        raise DataError(path, "binary TextGrid: save it as a text file in Praat")
    try:
        text = _decode_text(raw)
    except UnicodeDecodeError as exc:
        raise DataError(path, f"not a readable TextGrid (bad text encoding: {exc.reason})"
                        ) from None
    tokens = [t for t in _TG_TOKEN.findall(text) if not t.startswith("[")]
    pos = 0

    def take(what: str, where: str) -> str:
        nonlocal pos
        if pos >= len(tokens):
            raise _Truncated(where)
        tok = tokens[pos]
        pos += 1
        if what == "string":
            if not tok.startswith('"'):
                raise DataError(path, f"malformed TextGrid: expected a quoted {where}, got "
                                      f"{tok[:40]!r}")
            return tok[1:-1].replace('""', '"')
        if tok.startswith('"') or tok.startswith("<"):
            raise DataError(path, f"malformed TextGrid: expected a number for {where}, got "
                                  f"{tok[:40]!r}")
        return tok

    def number(where: str) -> float:
        tok = take("number", where)
        value = float("nan") if tok == "--undefined--" else float(tok)
        if not np.isfinite(value):
            raise DataError(path, f"{where}: time {tok[:40]!r} is not finite")
        return value

    def count(where: str) -> int:
        tok = take("number", where)
        try:
            value = int(tok)
        except ValueError:
            raise DataError(path, f"malformed TextGrid: {where} must be a whole number, got "
                                  f"{tok[:40]!r}") from None
        if value < 0:
            raise DataError(path, f"malformed TextGrid: {where} is negative ({value})")
        return value

    try:
        if len(tokens) < 2 or not tokens[0].strip('"').startswith("ooTextFile"):
            raise DataError(path, "not a TextGrid (no 'File type = \"ooTextFile\"' header)")
        if tokens[1].strip('"') != "TextGrid":
            raise DataError(path, f"not a TextGrid (object class {tokens[1][:40]!r})")
        pos = 2
        xmin, xmax = number("xmin"), number("xmax")
        flag = tokens[pos] if pos < len(tokens) else ""
        if flag in ("<exists>", "<absent>"):
            pos += 1
        n_tiers = 0 if flag == "<absent>" else count("the number of tiers")
        tiers: list[_Tier] = []
        for k in range(n_tiers):
            where = f"tier {k + 1} of {n_tiers}"
            kind = take("string", f"class of {where}")
            if kind not in ("IntervalTier", "TextTier"):
                raise DataError(path, f"malformed TextGrid: {where} has class {kind!r}")
            name = take("string", f"name of {where}")
            where = f"tier {name!r}"
            t0, t1 = number(f"{where} xmin"), number(f"{where} xmax")
            n = count(f"{where}: the number of entries")
            entries: list[tuple[float, float, str]] = []
            for i in range(n):
                try:
                    if kind == "IntervalTier":
                        a = number(f"{where} interval {i + 1}")
                        b = number(f"{where} interval {i + 1}")
                    else:
                        a = b = number(f"{where} point {i + 1}")
                    label = take("string", f"{where} entry {i + 1} text")
                except _Truncated:
                    raise DataError(path, f"truncated TextGrid: {where} declares {n} entries, "
                                          f"the file ends after {i}") from None
                entries.append((a, b, label))
            tiers.append(_Tier(kind, name, t0, t1, entries))
    except _Truncated as exc:
        raise DataError(path, f"truncated TextGrid: the file ends before {exc}") from None
    if xmax < xmin:
        raise DataError(path, f"TextGrid xmax {xmax:g} before xmin {xmin:g}")
    for t in tiers:
        _check_tier(path, t)
    return xmin, xmax, tiers


def _check_tier(path: Path, t: _Tier, tol: float = 1e-6) -> None:
    prev_end = t.xmin
    for i, (a, b, _) in enumerate(t.entries, 1):
        if b < a - tol:
            raise DataError(path, f"tier {t.name!r} interval {i}: end {b:g} s before start "
                                  f"{a:g} s")
        if a < prev_end - tol:
            what = "overlaps the one before" if t.kind == "IntervalTier" else "out of order"
            raise DataError(path, f"tier {t.name!r} entry {i} at {a:g} s {what} (ends "
                                  f"{prev_end:g} s)")
        if b > t.xmax + tol or a < t.xmin - tol:
            raise DataError(path, f"tier {t.name!r} entry {i} ({a:g}-{b:g} s) lies outside the "
                                  f"tier ({t.xmin:g}-{t.xmax:g} s)")
        prev_end = b


def read_textgrid(path: str | Path, tier: str | None = None,
                  empty_label: str = "sil") -> list[Segment]:
    """Read the phone tier of a Praat TextGrid (short or long format).

    Parameters
    ----------
    tier : str, optional
        Tier name. By default the first interval tier named like a phone tier
        (phones, phone, phonemes, segments, ...), or the only interval tier.
    empty_label : str
        Label given to empty intervals (Praat leaves silence unlabelled).

    Raises
    ------
    DataError
        Not a text TextGrid, truncated (fewer intervals than declared), non-finite or
        overlapping times, no phone tier (see :func:`parse_textgrid`).
    """
    path = Path(path)
    if not path.is_file():
        raise DataError(path, "file not found")
    _, _, tiers = parse_textgrid(path)
    interval_tiers = [t.name for t in tiers if t.kind == "IntervalTier"]
    if tier is None:
        named = [n for n in interval_tiers if n.strip().lower() in PHONE_TIER_NAMES]
        if named:
            tier = named[0]
        elif len(interval_tiers) == 1:
            tier = interval_tiers[0]
        else:
            raise DataError(path, f"no phone tier found (interval tiers: "
                                  f"{', '.join(interval_tiers) or 'none'}); "
                                  "name one in corpus.toml")
    elif tier not in [t.name for t in tiers]:
        raise DataError(path, f"no tier named {tier!r} (tiers: "
                              f"{', '.join(t.name for t in tiers)})")
    t = next(t for t in tiers if t.name == tier)
    if t.kind != "IntervalTier":
        raise DataError(path, f"tier {tier!r} is a point tier; phones need an interval tier")
    segs: list[Segment] = []
    cursor = t.xmin
    # Praat tiers cover their whole range; files written by other tools may leave unlabelled
    # stretches out, so gaps are filled with silence to keep the segmentation contiguous.
    for a, b, label in t.entries:
        if a > cursor + 1e-9:
            segs.append(Segment(empty_label, cursor, a))
        segs.append(Segment(label.strip() or empty_label, a, b))
        cursor = b
    if segs and t.xmax > cursor + 1e-9:
        segs.append(Segment(empty_label, cursor, t.xmax))
    if not segs:
        raise DataError(path, f"tier {tier!r} is empty")
    return segs


def write_textgrid(path: str | Path, segments: list[Segment], tier: str = "phones") -> Path:
    """Write segments as a one-tier Praat TextGrid (short text format) atomically."""
    from praatio import textgrid

    tg = textgrid.Textgrid()
    start, end = min(s.start for s in segments), max(s.end for s in segments)
    tg.addTier(textgrid.IntervalTier(tier, [(s.start, s.end, s.label) for s in segments],
                                     min(0.0, start), end))
    path = Path(path)
    with atomic_output(path, suffix=".TextGrid") as tmp:
        tg.save(str(tmp), format="short_textgrid", includeBlankSpaces=True)
    return path


def read_labels(path: str | Path, tier: str | None = None) -> list[Segment]:
    """Read phone labels from a ``.TextGrid`` or an HTK ``.lab`` file, by suffix."""
    path = Path(path)
    if path.suffix.lower() == ".textgrid":
        return read_textgrid(path, tier=tier)
    if path.suffix.lower() in (".lab", ".rec", ".mlf"):
        return read_htk_lab(path)
    raise DataError(path, "unknown label format (expected .TextGrid or .lab)")


def read_pairs(path: str | Path, what: str, expected: str) -> list[tuple[int, str, str]]:
    """A text file of two-column lines (``#`` starts a comment, blank lines skipped), e.g. a
    phone map (``label phone``) or a marker map (``marker point``): ``-> [(line number, first,
    second)]``.

    Raises
    ------
    DataError
        The file is missing or unreadable (``what`` names it, e.g. ``"phone map"``), or a line
        does not have two columns (``expected`` says what it should hold).
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise DataError(path, "file not found") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise DataError(path, f"unreadable {what} ({exc})") from None
    out: list[tuple[int, str, str]] = []
    for n, line in enumerate(text.splitlines(), 1):
        line = line.split("#", 1)[0].strip()
        if not line:
            continue
        parts = line.split()
        if len(parts) != 2:
            raise DataError(path, f"line {n}: expected {expected}, got {line!r}")
        out.append((n, parts[0], parts[1]))
    return out
