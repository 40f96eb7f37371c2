"""The direct C3D reader against ezc3d on damaged C3D files derived from valid ones.

``talkface.corpus.formats.read_c3d`` reads plain float, Intel-order C3D files with numpy (the
direct reader) and everything else with ezc3d. This derives, from each seed (talkface-written
files, the built-in corpus's neutral.c3d and the real Optotrak, Qualisys and Vicon files in
``../shared/realdata/c3d`` where present), a catalogue of damaged files: the data section cut
short (mid-frame, on a frame boundary, at its start, inside the parameters), wrong
parameter-block and data-start pointers, frame counts larger than the data or inconsistent
between the header and POINT:FRAMES, first frame after the last, inconsistent or non-finite
scales and rates, point and analog counts that disagree, garbage in the header's free words,
NaN / inf in the point data, bad labels and units, and seeded random byte mutations of the
header and the parameter section.

Each file is read three ways, each in a child process (ezc3d can crash on bad files):

* ``read_c3d`` as it is (the direct reader where it applies),
* ``read_c3d`` with the direct reader turned off (ezc3d behind talkface's own checks),
* ``ezc3d.c3d`` alone (points converted as talkface does: (T, M, 3), NaN where the residual is
  negative).

and classified: ``both, same`` (the same markers, bit for bit), ``both refuse``, ``ezc3d only``
(talkface refuses what ezc3d reads: its own checks), ``direct only`` (talkface returns markers
where ezc3d refuses the file) and ``differ`` (both return markers, not the same). A ``direct
only`` case whose markers equal those of the undamaged seed is ``direct only, = undamaged``:
ezc3d refused damage outside the point data. The cases that matter, ``direct only`` and
``differ``, are printed with their damage, and so are the ``= undamaged`` ones; the exit
status is 1 if any of the first remains.

Run: ``PYTHONPATH=src .venv/bin/python bench/c3d_damage.py [--seed 0] [--random 30]`` (about
8 minutes; each file is read in three child processes).
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import struct
import sys
import tempfile
import time
from collections import Counter
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
if str(REPO / "src") not in sys.path:
    sys.path.insert(0, str(REPO / "src"))

BLOCK = 512


# ----------------------------------------------------------------------------------------------
# locating fields in a little-endian (Intel) C3D file, independently of talkface's reader

def parameter_fields(raw: bytes) -> dict[tuple[str, str], tuple[int, int, tuple[int, ...]]]:
    """{(GROUP, NAME): (byte offset of the value, type, dims)} of an Intel-order C3D file."""
    start = (raw[0] - 1) * BLOCK
    pos = start + 4
    groups: dict[int, str] = {}
    out: dict[tuple[str, str], tuple[int, int, tuple[int, ...]]] = {}
    while pos + 2 <= len(raw):
        name_len = abs(struct.unpack("b", raw[pos:pos + 1])[0])
        gid = struct.unpack("b", raw[pos + 1:pos + 2])[0]
        if name_len == 0 or gid == 0:
            break
        name = raw[pos + 2:pos + 2 + name_len].decode("latin-1").upper()
        off_at = pos + 2 + name_len
        offset = struct.unpack("<h", raw[off_at:off_at + 2])[0]
        if gid < 0:
            groups[-gid] = name
        else:
            body = off_at + 2
            ptype = struct.unpack("b", raw[body:body + 1])[0]
            ndims = raw[body + 1]
            dims = tuple(raw[body + 2:body + 2 + ndims])
            out[(groups.get(gid, f"#{gid}"), name)] = (body + 2 + ndims, ptype, dims)
        if offset == 0:
            break
        pos = off_at + offset
    return out


class Seed:
    """A valid C3D file and where its fields are."""

    def __init__(self, name: str, raw: bytes) -> None:
        self.name, self.raw = name, raw
        w = struct.unpack("<256H", raw[:BLOCK])
        self.words = w
        self.n_points, self.n_analog, self.first, self.last = w[1], w[2], w[3], w[4]
        self.data_block = w[8]
        scale = struct.unpack("<f", raw[12:16])[0]
        self.word = 4 if scale < 0 else 2
        self.frame_bytes = (4 * self.n_points + self.n_analog) * self.word
        self.data_start = (self.data_block - 1) * BLOCK
        self.n_frames = self.last - self.first + 1
        self.complete = min(self.n_frames, (len(raw) - self.data_start) // self.frame_bytes)
        self.param_start = (raw[0] - 1) * BLOCK
        self.fields = parameter_fields(raw)

    def value_at(self, group: str, name: str) -> int:
        return self.fields[(group, name)][0]


def _put(raw: bytes, at: int, data: bytes) -> bytes:
    return raw[:at] + data + raw[at + len(data):]


def _word(raw: bytes, index: int, value: int) -> bytes:
    return _put(raw, 2 * index, struct.pack("<H", value & 0xFFFF))


def _point_param(s: Seed, raw: bytes, name: str, fmt: str, value) -> bytes:
    if ("POINT", name) not in s.fields:
        return raw
    return _put(raw, s.value_at("POINT", name), struct.pack(fmt, value))


def _header_and_param_scale(s: Seed, raw: bytes, value: float) -> bytes:
    raw = _put(raw, 12, struct.pack("<f", value))
    return _point_param(s, raw, "SCALE", "<f", value)


def _sample(s: Seed, t: int, m: int, coord: int) -> int:
    """Byte offset of frame t's marker m's coordinate (0-2) or residual word (3)."""
    return s.data_start + t * s.frame_bytes + 16 * m + 4 * coord


def damages(s: Seed) -> list[tuple[str, bytes]]:
    """The catalogue of damaged files derived from ``s`` (deterministic)."""
    raw, out = s.raw, []
    end_data = s.data_start + s.complete * s.frame_bytes
    k = max(1, s.complete // 2)
    out += [
        ("cut mid-frame", raw[:s.data_start + k * s.frame_bytes + s.frame_bytes // 2]),
        ("cut on a frame boundary", raw[:s.data_start + k * s.frame_bytes]),
        ("cut inside the first frame", raw[:s.data_start + s.frame_bytes // 3]),
        ("cut at the data start", raw[:s.data_start]),
        ("cut inside the parameters", raw[:s.param_start + BLOCK // 2]),
        ("cut inside the header", raw[:100]),
        ("last frame cut by one byte", raw[:end_data - 1]),
    ]
    # pointers
    for pb in (0, 1, raw[0] + 1, 255):
        out.append((f"parameter block pointer {pb}", bytes([pb]) + raw[1:]))
    nb = raw[s.param_start + 2]
    for n in (0, max(1, nb - 1), nb + 5, 255):
        out.append((f"parameter block count {n} (was {nb})",
                    _put(raw, s.param_start + 2, bytes([n]))))
    for db in (0, 1, raw[0], s.data_block - 1, s.data_block + 1, 0xFFFF):
        out.append((f"header data block {db} (was {s.data_block})", _word(raw, 8, db)))
        out.append((f"header and POINT:DATA_START {db}",
                    _point_param(s, _word(raw, 8, db), "DATA_START", "<H", db)))
    # frame counts
    for extra in (1, 10, 1000):
        last = s.last + extra
        out.append((f"header last frame +{extra}", _word(raw, 4, last)))
        both = _point_param(s, _word(raw, 4, last), "FRAMES", "<H", s.n_frames + extra)
        out.append((f"header and POINT:FRAMES +{extra}", both))
        out.append((f"POINT:FRAMES +{extra}",
                    _point_param(s, raw, "FRAMES", "<H", s.n_frames + extra)))
    out += [
        ("POINT:FRAMES 0", _point_param(s, raw, "FRAMES", "<H", 0)),
        ("header last frame -1", _word(raw, 4, s.last - 1)),
        ("first frame after the last", _word(_word(raw, 3, s.last + 1), 4, s.last)),
        ("first frame 0", _word(raw, 3, 0)),
        ("first and last frame 0", _word(_word(raw, 3, 0), 4, 0)),
        ("last frame 0xFFFF", _word(raw, 4, 0xFFFF)),
        ("first frame 0x8000, last 0xFFFF", _word(_word(raw, 3, 0x8000), 4, 0xFFFF)),
    ]
    # scale and format
    for v in (float("nan"), float("inf"), float("-inf"), 0.0, -0.0, 1.0, -1e30):
        out.append((f"header and POINT:SCALE {v}", _header_and_param_scale(s, raw, v)))
        out.append((f"header scale {v}", _put(raw, 12, struct.pack("<f", v))))
        out.append((f"POINT:SCALE {v}", _point_param(s, raw, "SCALE", "<f", v)))
    # rates
    for v in (float("nan"), float("inf"), 0.0, -120.0, 1e-30, 1e30):
        out.append((f"POINT:RATE {v}", _point_param(s, raw, "RATE", "<f", v)))
        out.append((f"header rate {v}", _put(raw, 20, struct.pack("<f", v))))
        out.append((f"header rate and POINT:RATE {v}",
                    _point_param(s, _put(raw, 20, struct.pack("<f", v)), "RATE", "<f", v)))
    # counts
    for d in (-1, 1):
        n = s.n_points + d
        out.append((f"header points {n} (was {s.n_points})", _word(raw, 1, n)))
        out.append((f"header points and POINT:USED {n}",
                    _point_param(s, _word(raw, 1, n), "USED", "<H", n)))
        out.append((f"POINT:USED {n}", _point_param(s, raw, "USED", "<H", n)))
    for a in (s.n_analog + 1, s.n_analog + 10, 0 if s.n_analog else 20):
        out.append((f"header analog samples {a} (was {s.n_analog})", _word(raw, 2, a)))
    out.append(("analog samples per frame 0", _word(raw, 9, 0)))
    out.append(("analog samples per frame 3", _word(raw, 9, 3)))
    # signature and processor
    out.append(("signature byte 0x51", raw[:1] + b"\x51" + raw[2:]))
    for proc in (83, 87, 0):
        out.append((f"processor type {proc}", _put(raw, s.param_start + 3, bytes([proc]))))
    # garbage in the header's other words
    rng = np.random.default_rng(len(raw))
    for lo, hi, what in ((5, 6, "max gap"), (6, 8, "reserved words 6-7"), (10, 12, "header rate"),
                         (12, 147, "words 13-147"), (147, 150, "label/range words"),
                         (150, 256, "event area"), (12, 256, "words 13-256")):
        out.append((f"garbage in the header's {what}",
                    raw[:2 * lo] + rng.bytes(2 * (hi - lo)) + raw[2 * hi:]))
    # point data
    for value, what in ((float("nan"), "NaN"), (float("inf"), "+inf"), (-float("inf"), "-inf"),
                        (3e38, "3e38")):
        b = bytearray(raw)
        b[_sample(s, 0, 0, 0):_sample(s, 0, 0, 0) + 4] = struct.pack("<f", value)
        out.append((f"x of frame 0 marker 0 {what}", bytes(b)))
        b = bytearray(raw)
        b[_sample(s, 0, 0, 3):_sample(s, 0, 0, 3) + 4] = struct.pack("<f", value)
        out.append((f"residual of frame 0 marker 0 {what}", bytes(b)))
    # labels and units
    if ("POINT", "LABELS") in s.fields:
        at, _, dims = s.fields[("POINT", "LABELS")]
        out.append(("a label byte 0xE9", _put(raw, at, b"\xe9")))
        out.append(("a label byte NUL", _put(raw, at, b"\x00")))
        out.append(("first label blank", _put(raw, at, b" " * dims[0])))
        if len(dims) == 2:
            out.append(("second label equals the first",
                        _put(raw, at + dims[0], raw[at:at + dims[0]])))
    if ("POINT", "UNITS") in s.fields:
        at, _, dims = s.fields[("POINT", "UNITS")]
        out.append(("POINT:UNITS 'xx'", _put(raw, at, b"xx" + b" " * max(0, dims[0] - 2))))
    return out


def random_damages(s: Seed, n: int, seed: int) -> list[tuple[str, bytes]]:
    """``n`` seeded random overwrites of 1-4 bytes in the header or the parameter section."""
    rng = np.random.default_rng(np.random.SeedSequence([seed, len(s.raw), s.n_points]))
    out = []
    param_end = s.param_start + s.raw[s.param_start + 2] * BLOCK
    for i in range(n):
        b = bytearray(s.raw)
        where = "header" if rng.random() < 0.4 else "parameters"
        lo, hi = (0, BLOCK) if where == "header" else (s.param_start, param_end)
        for _ in range(int(rng.integers(1, 5))):
            at = int(rng.integers(lo, hi))
            b[at] = int(rng.choice([0, 1, 0x7F, 0x80, 0xFF, int(rng.integers(0, 256))]))
        out.append((f"random {where} bytes #{i}", bytes(b)))
    return out


def seeds(tmp: Path) -> list[Seed]:
    """talkface-written files, the built-in neutral.c3d and the real files where present."""
    from talkface.corpus.formats import write_c3d

    rng = np.random.default_rng(3)
    out = []
    for T, M in ((12, 4), (40, 20)):
        pts = rng.normal(0, 50, (T, M, 3))
        pts[3, 1] = np.nan
        p = write_c3d(tmp / f"seed{T}.c3d", pts, [f"M{i}" for i in range(M)], 120.0)
        out.append(Seed(f"talkface {T}x{M}", p.read_bytes()))
    out.append(Seed("neutral.c3d", (REPO / "data" / "vtl-de" / "neutral.c3d").read_bytes()))
    for folder in (REPO.parent / "shared" / "realdata" / "c3d",
                   Path("/work/shared/realdata/c3d")):
        if folder.is_dir():
            for name in ("Optotrak", "Qualisys", "Vicon"):
                if (folder / f"{name}.c3d").is_file():
                    out.append(Seed(f"{name}.c3d", (folder / f"{name}.c3d").read_bytes()))
            break
    return out


# ----------------------------------------------------------------------------------------------
# the three readings

def _read(path: str, how: str):
    """('ok', points, labels, rate) or ('refused', message) or ('error', type: message)."""
    import logging

    logging.disable(logging.WARNING)
    from talkface.corpus import formats
    from talkface.errors import TalkfaceError

    try:
        if how == "ezc3d":
            import ezc3d

            c = ezc3d.c3d(path)
            pts = np.asarray(c["data"]["points"], dtype=float)
            xyz = np.transpose(pts[:3], (2, 1, 0)).copy()
            res = c["data"].get("meta_points", {}).get("residuals")
            if res is not None and np.size(res):
                xyz[np.asarray(res)[0].T < 0] = np.nan
            xyz[~np.isfinite(xyz)] = np.nan
            labels = list(c["parameters"]["POINT"].get("LABELS", {}).get("value", []))
            rate = c["parameters"]["POINT"].get("RATE", {}).get("value", [np.nan])
            return ("ok", xyz, labels, float(rate[0]) if len(rate) else np.nan)
        if how == "talkface-ezc3d":
            formats._c3d_points_direct = lambda p, scan: None
        took = False
        direct = formats._c3d_points_direct

        def spy(p, scan):
            nonlocal took
            out = direct(p, scan)
            took = out is not None
            return out

        formats._c3d_points_direct = spy
        m = formats.read_c3d(path)
        return ("ok", m.points, m.labels, m.rate, took)
    except TalkfaceError as exc:
        return ("refused", str(exc))
    except Exception as exc:  # noqa: BLE001 (ezc3d raises plain RuntimeError etc.)
        return ("error", f"{type(exc).__name__}: {str(exc).strip()[:120]}")


#: address space of a reading child: a damaged header can make a reader allocate gigabytes
CHILD_MEMORY_BYTES = 3 << 30


def _child(path: str, how: str, queue) -> None:
    import resource

    resource.setrlimit(resource.RLIMIT_AS, (CHILD_MEMORY_BYTES, CHILD_MEMORY_BYTES))
    queue.put(_read(path, how))


def read_isolated(path: Path, how: str, timeout: float = 20.0):
    """:func:`_read` in a child process: a crash is ('crash', exit code)."""
    ctx = mp.get_context("fork")
    queue = ctx.Queue()
    proc = ctx.Process(target=_child, args=(str(path), how, queue))
    proc.start()
    try:
        result = queue.get(timeout=timeout)
    except Exception:  # noqa: BLE001 (queue.Empty: the child died or hung)
        result = None
    proc.join(5)
    if proc.is_alive():
        proc.kill()
        proc.join()
    return result if result is not None else ("crash", proc.exitcode)


def _same(a, b) -> bool:
    """Equal points (bit for bit, NaN where NaN), labels (stripped) and rate."""
    pa, la, ra = a[1:4]
    pb, lb, rb = b[1:4]
    labels_a = [str(x).strip() for x in la][:pa.shape[1]]
    labels_b = [str(x).strip() for x in lb][:pb.shape[1]]
    return (pa.shape == pb.shape and labels_a == labels_b and (ra == rb or ra != ra and rb != rb)
            and np.array_equal(pa, pb, equal_nan=True))


def classify(direct, via_ezc3d, ezc3d_alone) -> str:
    """What the pair (direct reader, ezc3d) did with a file."""
    d, e = direct[0], ezc3d_alone[0]
    if d == "ok" and e != "ok":
        return "direct only"
    if d == "ok" and e == "ok":
        if direct[1].shape != ezc3d_alone[1].shape:
            return "differ (shape)"
        return "both, same" if _same(direct, ezc3d_alone) else "differ"
    if d == "refused" and e == "ok":
        return "ezc3d only"
    if d == "refused":
        return "both refuse"
    return f"direct {d}"  # the direct reader raised something else or crashed: a bug


def _brief(r) -> str:
    if r[0] != "ok":
        return f"{r[0]}: {r[1]}"[:150]
    return f"ok {r[1].shape}" + (" (direct)" if r[4:] == (True,) else "")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--random", type=int, default=30, help="random damages per seed file")
    ap.add_argument("--show", default="direct only,differ,differ (shape),direct error,"
                                      "direct crash", help="classes to print one by one")
    args = ap.parse_args()
    show = set(args.show.split(","))
    import ezc3d  # noqa: F401 (imported once here: the forked children inherit it)

    import talkface.corpus.formats  # noqa: F401
    counts: Counter = Counter()
    bad = 0
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        for s in seeds(tmp):
            cases = damages(s) + random_damages(s, args.random, args.seed)
            print(f"-- {s.name}: {len(cases)} damaged files", file=sys.stderr, flush=True)
            (tmp / "seed.c3d").write_bytes(s.raw)
            undamaged = read_isolated(tmp / "seed.c3d", "talkface")
            for i, (what, data) in enumerate(cases):
                f = tmp / f"d{i}.c3d"
                f.write_bytes(data)
                t0 = time.perf_counter()
                direct = read_isolated(f, "talkface")
                alone = read_isolated(f, "ezc3d")
                via = read_isolated(f, "talkface-ezc3d")
                if time.perf_counter() - t0 > 5:
                    print(f"   slow ({time.perf_counter() - t0:.0f} s): {s.name} {what}",
                          file=sys.stderr, flush=True)
                cls = classify(direct, via, alone)
                if cls == "direct only" and _same(direct, undamaged):
                    # ezc3d refused damage outside the point data: the markers are those of
                    # the undamaged file
                    cls = "direct only, = undamaged"
                counts[cls] += 1
                if cls in show or cls == "direct only, = undamaged":
                    bad += cls in show and cls != "ezc3d only"
                    print(f"{s.name:16s} {what:42s} {cls}\n    direct: {_brief(direct)}\n"
                          f"    ezc3d: {_brief(alone)}\n    talkface via ezc3d: {_brief(via)}",
                          flush=True)
    print(" ".join(f"{k}: {v}" for k, v in sorted(counts.items())))
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
