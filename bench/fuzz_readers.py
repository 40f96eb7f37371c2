"""Fuzz every talkface reader with mutated files: only DataError (or a valid result) may come out.

Readers: WAV and FLAC (``talkface.audio.load_audio``), C3D (``read_c3d``), Praat TextGrid
(``read_textgrid``), HTK labels (``read_htk_lab``), corpus.toml (``CorpusSpec.from_toml``),
talkface artefacts (``load_artifact``, the npz of every model component) and model folders
(``TalkingFaceModel.load``: model.json mutated, half of the mutants re-signed so that the
checks behind the checksum are reached too).

Each input is a seed file (written here, with the library's own writers or by hand, several
per format) mutated by a seeded random mutator: bit flips, byte overwrites with boundary
values (0, 0xFF, 0x7F, 0x80, 2^31, 2^32 - 1 in 2- and 4-byte fields), truncation, insertion,
deletion and duplication of ranges; for the text formats also line and token mutations
(numbers replaced by nan / inf / -1 / 1e308, lines dropped, doubled or swapped); for
corpus.toml and model.json value-type mutations of the parsed document (a string where a list
belongs, a list where a number belongs, keys dropped or added).

Outcome per input: ``ok`` (the reader returned a result, which is then checked: finite where
it must be, the shapes it documents), ``refused`` (a TalkfaceError: one line naming the file),
or ``uncaught`` (any other exception, or an ok result that breaks its contract): a failure.
The process exits 1 if any input is uncaught and prints the first tracebacks.

Run: ``.venv/bin/python bench/fuzz_readers.py [--n 10000] [--seed 0] [--only wav,c3d]``.
"""

from __future__ import annotations

import argparse
import hashlib
import io
import json
import logging
import math
import shutil
import sys
import tempfile
import time
import traceback
import warnings
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
if str(REPO / "src") not in sys.path:
    sys.path.insert(0, str(REPO / "src"))

from talkface.errors import TalkfaceError  # noqa: E402

INTERESTING_16 = (0, 1, 0x7FFF, 0x8000, 0xFFFF)
INTERESTING_32 = (0, 1, 2, 0x7FFFFFFF, 0x80000000, 0xFFFFFFFF, 1000, 44100)
INTERESTING_TOKENS = ("nan", "inf", "-inf", "-1", "0", "1e308", "-1e308", "1e-320", '""', "x",
                      "<exists>", "99999999999999999999", "0.5")


# ----------------------------------------------------------------------------------------------
# mutators

def mutate_bytes(raw: bytes, rng: np.random.Generator) -> bytes:
    """One to four random byte-level mutations of ``raw``."""
    b = bytearray(raw)
    for _ in range(int(rng.integers(1, 5))):
        op = int(rng.integers(0, 8))
        n = len(b)
        if n == 0:
            b += rng.bytes(int(rng.integers(1, 64)))
            continue
        i = int(rng.integers(0, n))
        if op == 0:  # flip bits
            b[i] ^= 1 << int(rng.integers(0, 8))
        elif op == 1:  # boundary byte
            b[i] = int(rng.choice([0, 0xFF, 0x7F, 0x80, 0x01]))
        elif op == 2 and n >= 2:  # boundary 16-bit word
            i = min(i, n - 2)
            b[i:i + 2] = int(rng.choice(INTERESTING_16)).to_bytes(2, "little")
        elif op == 3 and n >= 4:  # boundary 32-bit word
            i = min(i, n - 4)
            b[i:i + 4] = int(rng.choice(INTERESTING_32)).to_bytes(4, "little")
        elif op == 4:  # truncate
            del b[i:]
        elif op == 5:  # insert random bytes
            b[i:i] = rng.bytes(int(rng.integers(1, 32)))
        elif op == 6:  # delete a range
            del b[i:i + int(rng.integers(1, 64))]
        else:  # duplicate a range
            j = min(n, i + int(rng.integers(1, 256)))
            b[i:i] = b[i:j]
    return bytes(b)


def mutate_text(raw: bytes, rng: np.random.Generator) -> bytes:
    """Line and token mutations (half of the time), else byte mutations."""
    if rng.random() < 0.35:
        return mutate_bytes(raw, rng)
    lines = raw.decode("utf-8", errors="replace").splitlines()
    for _ in range(int(rng.integers(1, 4))):
        if not lines:
            lines = ["0 1 x"]
        op = int(rng.integers(0, 5))
        k = int(rng.integers(0, len(lines)))
        if op == 0:  # a token replaced by an interesting one
            toks = lines[k].split(" ")
            toks[int(rng.integers(0, len(toks)))] = str(rng.choice(INTERESTING_TOKENS))
            lines[k] = " ".join(toks)
        elif op == 1:
            del lines[k]
        elif op == 2:
            lines.insert(k, lines[int(rng.integers(0, len(lines)))])
        elif op == 3:
            j = int(rng.integers(0, len(lines)))
            lines[k], lines[j] = lines[j], lines[k]
        else:  # cut the file here
            lines = lines[:k]
    return ("\n".join(lines) + "\n").encode("utf-8")


def _random_value(rng: np.random.Generator, depth: int = 0):
    kind = int(rng.integers(0, 8 if depth < 2 else 6))
    if kind == 0:
        return str(rng.choice(["sil", "", "UL", "x" * 300, "n.c3d", "../../etc", "é"]))
    if kind == 1:
        return int(rng.choice([0, -1, 3, 2**40, 120]))
    if kind == 2:
        return float(rng.choice([0.0, -1.0, 120.0, 1e308, math.nan, math.inf]))
    if kind == 3:
        return bool(rng.integers(0, 2))
    if kind == 4:
        return [str(s) for s in rng.choice(["A", "B", "C", "UL", "sil"],
                                           int(rng.integers(0, 5)))]
    if kind == 5:
        return [int(x) for x in rng.integers(-5, 50, int(rng.integers(0, 4)))]
    if kind == 6:
        return {"k": _random_value(rng, depth + 1)}
    return [_random_value(rng, depth + 1) for _ in range(int(rng.integers(0, 3)))]


def mutate_doc(doc, rng: np.random.Generator):
    """Value-type mutations of a parsed TOML / JSON document (a deep copy is changed)."""
    doc = json.loads(json.dumps(doc, allow_nan=True))
    for _ in range(int(rng.integers(1, 4))):
        # walk to a random table
        node = doc
        for _ in range(int(rng.integers(0, 3))):
            tables = [k for k, v in node.items() if isinstance(v, dict)]
            if not tables:
                break
            node = node[str(rng.choice(tables))]
        keys = list(node)
        op = int(rng.integers(0, 4))
        if op == 0 and keys:  # another type for a value
            node[str(rng.choice(keys))] = _random_value(rng)
        elif op == 1 and keys:
            del node[str(rng.choice(keys))]
        elif op == 2:
            node[str(rng.choice(["extra", "silense", "labels", "file", "frames"]))] = \
                _random_value(rng)
        elif keys:  # shorten or lengthen a list
            k = str(rng.choice(keys))
            if isinstance(node[k], list):
                node[k] = node[k][: int(rng.integers(0, len(node[k]) + 1))] \
                    if rng.random() < 0.5 else node[k] * 2
    return doc


def dump_toml(doc: dict) -> str:
    """A small TOML writer for the fuzzer (tables, arrays, scalars; no dates)."""
    def scalar(v) -> str:
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, int):
            return str(v)
        if isinstance(v, float):
            return "nan" if math.isnan(v) else ("inf" if v == math.inf else
                                                "-inf" if v == -math.inf else repr(v))
        if isinstance(v, str):
            return json.dumps(v)
        if isinstance(v, list):
            return "[" + ", ".join(scalar(x) for x in v) + "]"
        if isinstance(v, dict):
            return "{" + ", ".join(f"{json.dumps(k)} = {scalar(x)}" for k, x in v.items()) + "}"
        raise TypeError(type(v))

    out: list[str] = []

    def table(prefix: str, d: dict) -> None:
        plain = {k: v for k, v in d.items() if not isinstance(v, dict)}
        subs = {k: v for k, v in d.items() if isinstance(v, dict)}
        if prefix:
            out.append(f"[{prefix}]")
        out.extend(f"{json.dumps(k)} = {scalar(v)}" for k, v in plain.items())
        for k, v in subs.items():
            table(f"{prefix}.{json.dumps(k)}" if prefix else json.dumps(k), v)

    table("", doc)
    return "\n".join(out) + "\n"


# ----------------------------------------------------------------------------------------------
# seeds

def _wav_seeds() -> list[tuple[str, bytes]]:
    import soundfile as sf

    rng = np.random.default_rng(7)
    y = 0.3 * np.sin(np.arange(1600) / 5.0) + 0.01 * rng.normal(size=1600)
    seeds = []
    for fmt, sub, ch, sr in (("WAV", "PCM_16", 1, 16000), ("WAV", "FLOAT", 2, 44100),
                             ("WAV", "PCM_U8", 1, 8000), ("WAV", "PCM_24", 1, 48000),
                             ("FLAC", "PCM_16", 1, 16000), ("FLAC", "PCM_24", 2, 22050)):
        buf = io.BytesIO()
        data = y if ch == 1 else np.stack([y, -y], axis=1)
        sf.write(buf, data, sr, format=fmt, subtype=sub)
        raw = buf.getvalue()
        if fmt == "WAV" and sub == "PCM_16":
            raw += b"LIST" + (4).to_bytes(4, "little") + b"INFO"
        seeds.append((f".{fmt.lower()}", raw))
    return seeds


def _c3d_seeds(tmp: Path) -> list[tuple[str, bytes]]:
    """The talkface-written files, neutral.c3d and the real Optotrak file of
    ``bench/c3d_damage.py``'s seeds (one place makes them)."""
    import importlib.util

    spec = importlib.util.spec_from_file_location("c3d_damage",
                                                  Path(__file__).with_name("c3d_damage.py"))
    assert spec is not None and spec.loader is not None
    damage = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(damage)
    return [(".c3d", s.raw) for s in damage.seeds(tmp)
            if not s.name.startswith(("Qualisys", "Vicon"))]


def _textgrid_seeds(tmp: Path) -> list[tuple[str, bytes]]:
    from praatio import textgrid

    seeds = []
    t = np.cumsum(np.r_[0.0, np.full(8, 0.08)])
    tg = textgrid.Textgrid()
    tg.addTier(textgrid.IntervalTier("phones", [(float(a), float(b), lab) for a, b, lab in
                                                zip(t[:-1], t[1:], "sil a b c d e f sil".split(),
                                                    strict=True)], 0.0, float(t[-1])))
    tg.addTier(textgrid.PointTier("events", [(0.1, "x"), (0.3, "y")], 0.0, float(t[-1])))
    for fmt in ("short_textgrid", "long_textgrid"):
        p = tmp / f"seed-{fmt}.TextGrid"
        tg.save(str(p), format=fmt, includeBlankSpaces=True)
        seeds.append((".TextGrid", p.read_bytes()))
    seeds.append((".TextGrid", seeds[1][1].decode().encode("utf-16")))
    return seeds


def _lab_seeds() -> list[tuple[str, bytes]]:
    rows = [(0, 1200000, "sil"), (1200000, 2100000, "x^x-h+a=l@1_1"), (2100000, 3000000, "a"),
            (3000000, 4100000, "l"), (4100000, 6000000, "sil")]
    htk = "".join(f"{a} {b} {lab}\n" for a, b, lab in rows).encode()
    ms = "".join(f"{a // 10000} {b // 10000} {lab}\n" for a, b, lab in rows).encode()
    sec = "".join(f"{a / 1e7:.3f} {b / 1e7:.3f} {lab}\n" for a, b, lab in rows).encode()
    return [(".lab", htk), (".lab", ms), (".lab", sec)]


CORPUS_TOML = """format = "talkface-corpus"
format_version = 1
name = "fuzz"
[markers]
units = "mm"
frame_rate_hz = 120.0
labels = ["A", "B", "C", "UL", "LL"]
head_reference = ["A", "B", "C"]
head_size_pair = ["A", "B"]
lips = ["UL", "LL"]
lip_height_pair = ["UL", "LL"]
[neutral]
utterance = "u1"
frames = [0, 10]
[phones]
tier = "phones"
silence = ["sil", "sp"]
inventory = ["a", "b", "sil"]
[phones.map]
"AA1" = "a"
[provenance]
seed = 1
"""


# ----------------------------------------------------------------------------------------------
# readers and the contracts of their results

def _check_audio(res) -> None:
    y, sr = res
    assert isinstance(y, np.ndarray) and y.ndim == 1 and y.dtype == np.float64 and y.size > 0
    assert np.isfinite(y).all() and 4000 <= sr <= 768000


def _check_c3d(m) -> None:
    assert m.points.ndim == 3 and m.points.shape[1:] == (len(m.labels), 3)
    assert m.points.shape[0] >= 1 and m.rate > 0 and math.isfinite(m.rate)
    assert not np.isinf(m.points).any()
    assert len(set(m.labels)) == len(m.labels) and all(m.labels)


def _check_segments(segs) -> None:
    assert segs
    for s in segs:
        assert math.isfinite(s.start) and math.isfinite(s.end) and s.end >= s.start - 1e-9
        assert isinstance(s.label, str)
    for a, b in zip(segs[:-1], segs[1:], strict=True):
        assert b.start >= a.end - 1e-6


def _check_spec(spec) -> None:
    assert isinstance(spec.silence, list) and spec.silence
    assert all(isinstance(s, str) for s in spec.silence)
    assert len(spec.roles["head_reference"]) >= 3
    assert spec.markers is None or all(isinstance(m, str) for m in spec.markers)
    assert spec.frame_rate is None or spec.frame_rate > 0
    assert isinstance(spec.phone_map, dict)


def _check_artifact(res) -> None:
    arrays, meta = res
    assert isinstance(arrays, dict) and isinstance(meta, dict)


def _check_model(model) -> None:
    assert np.isfinite(model.neutral).all()
    assert model.neutral.shape == (len(model.labels), 3)
    assert len(set(model.labels)) == len(model.labels)


@dataclass
class Reader:
    name: str
    seeds: list[tuple[str, bytes]]
    mutate: Callable
    read: Callable[[Path], object]
    check: Callable[[object], None]
    prepare: Callable[[Path, bytes, str], Path] | None = None


@dataclass
class Tally:
    ok: int = 0
    refused: int = 0
    uncaught: int = 0
    seconds: float = 0.0
    examples: list[str] = field(default_factory=list)

    @property
    def total(self) -> int:
        return self.ok + self.refused + self.uncaught


def _write_file(tmp: Path, raw: bytes, suffix: str) -> Path:
    p = tmp / f"input{suffix}"
    p.write_bytes(raw)
    return p


def make_readers(tmp: Path, small_model: Path | None = None) -> dict[str, Reader]:
    """Every reader with its seeds, mutator, call and result contract."""
    import tomllib

    from talkface.audio import load_audio
    from talkface.corpus.formats import read_c3d, read_htk_lab, read_textgrid
    from talkface.corpus.layout import CorpusSpec
    from talkface.io import load_artifact, save_artifact

    tmp.mkdir(parents=True, exist_ok=True)
    art = save_artifact(tmp / "seed.npz", kind="fuzz", version=1,
                        arrays={"w": np.arange(12.0).reshape(3, 4),
                                "i": np.arange(5, dtype=np.int32)}, meta={"k": [1, "x"]})
    toml_doc = tomllib.loads(CORPUS_TOML)

    def toml_mutate(raw: bytes, rng):
        if rng.random() < 0.4:
            return mutate_text(raw, rng)
        return dump_toml(mutate_doc(toml_doc, rng)).encode()

    readers = {
        "wav/flac": Reader("wav/flac", _wav_seeds(), mutate_bytes, load_audio, _check_audio),
        "c3d": Reader("c3d", _c3d_seeds(tmp), mutate_bytes, read_c3d, _check_c3d),
        "textgrid": Reader("textgrid", _textgrid_seeds(tmp), mutate_text, read_textgrid,
                           _check_segments),
        "htk-lab": Reader("htk-lab", _lab_seeds(), mutate_text, read_htk_lab, _check_segments),
        "corpus.toml": Reader("corpus.toml", [(".toml", CORPUS_TOML.encode())], toml_mutate,
                              CorpusSpec.from_toml, _check_spec,
                              prepare=lambda d, raw, s: _write_named(d, "corpus.toml", raw)),
        "artefact.npz": Reader("artefact.npz", [(".npz", art.read_bytes())], mutate_bytes,
                               lambda p: load_artifact(p, kind="fuzz", versions=1),
                               _check_artifact),
    }
    if small_model is not None:
        readers["model"] = _model_reader(tmp, small_model)
    return readers


def _write_named(folder: Path, name: str, raw: bytes) -> Path:
    p = folder / name
    p.write_bytes(raw)
    return p


def _model_reader(tmp: Path, model_dir: Path) -> Reader:
    """model.json of a real model folder, mutated; half of the mutants re-signed."""
    from talkface.model import TalkingFaceModel, model_document_digest

    work = tmp / "model"
    if work.exists():
        shutil.rmtree(work)
    shutil.copytree(model_dir, work)
    doc = json.loads((model_dir / "model.json").read_text())
    raw_doc = (model_dir / "model.json").read_bytes()
    state = {"resign": False}

    def mutate(raw: bytes, rng):
        state["resign"] = bool(rng.random() < 0.5)
        if rng.random() < 0.3:
            return mutate_bytes(raw, rng)
        new = mutate_doc(doc, rng)
        if state["resign"]:
            new["document_sha256"] = model_document_digest(new)
        return json.dumps(new, allow_nan=True).encode()

    def prepare(folder: Path, raw: bytes, suffix: str) -> Path:
        (work / "model.json").write_bytes(raw)
        return work

    return Reader("model", [(".json", raw_doc)], mutate, TalkingFaceModel.load, _check_model,
                  prepare=prepare)


def fuzz(reader: Reader, n: int, seed: int, tmp: Path, max_examples: int = 5,
         start: int = 0, progress=None) -> Tally:
    """Run inputs ``start .. n - 1`` through one reader; count the outcomes.

    Input ``i`` depends only on (seed, reader, i), so a run can resume after a crash.
    ``progress`` (a shared integer) holds the index of the input being read.
    """
    tally = Tally()
    t0 = time.perf_counter()
    folder = tmp / reader.name.replace("/", "-")
    folder.mkdir(parents=True, exist_ok=True)
    for i in range(start, n):
        if progress is not None:  # [input index, ok, refused, uncaught] so far
            progress[0] = i
            progress[1], progress[2], progress[3] = tally.ok, tally.refused, tally.uncaught
        rng = np.random.default_rng(np.random.SeedSequence([seed, _stable(reader.name), i]))
        suffix, raw = reader.seeds[int(rng.integers(0, len(reader.seeds)))]
        data = reader.mutate(raw, rng)
        path = (reader.prepare(folder, data, suffix) if reader.prepare
                else _write_file(folder, data, suffix))
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                res = reader.read(path)
            reader.check(res)
            tally.ok += 1
        except TalkfaceError as exc:
            msg = str(exc)
            if "\n" in msg.strip() or not msg:
                tally.uncaught += 1
                _example(tally, max_examples, data, f"multi-line error: {msg!r}")
            else:
                tally.refused += 1
        except Exception:  # noqa: BLE001 (counting them is the point)
            tally.uncaught += 1
            _example(tally, max_examples, data, traceback.format_exc(limit=6))
    tally.seconds = time.perf_counter() - t0
    return tally


def fuzz_isolated(name: str, n: int, seed: int, tmp: Path, model: Path | None) -> Tally:
    """:func:`fuzz` in child processes: an input that kills the process (a crash in a C
    library) is counted as uncaught, saved under ``tmp/crashes`` and the run goes on."""
    import multiprocessing as mp

    ctx = mp.get_context("fork")
    total = Tally()
    start = 0
    t0 = time.perf_counter()
    while start < n:
        progress = ctx.Array("q", [start, 0, 0, 0])
        queue = ctx.Queue()
        proc = ctx.Process(target=_child, args=(name, n, seed, tmp, model, start, progress,
                                                queue))
        proc.start()
        part = None
        while proc.is_alive() or not queue.empty():  # read before join: a full pipe blocks
            try:
                part = queue.get(timeout=0.5)
                break
            except Exception:  # noqa: BLE001 (queue.Empty)
                continue
        proc.join()
        if proc.exitcode == 0 and part is not None:
            _add(total, part)
            break
        i = int(progress[0])
        total.ok += int(progress[1])
        total.refused += int(progress[2])
        total.uncaught += int(progress[3]) + 1
        total.examples.append(f"input {i}: the process died (exit {proc.exitcode}); "
                              f"saved in {_save_crash(name, seed, i, tmp, model)}")
        start = i + 1
    total.seconds = time.perf_counter() - t0
    return total


def _child(name, n, seed, tmp, model, start, progress, queue) -> None:
    logging.disable(logging.WARNING)
    readers = make_readers(tmp / f"w{start}", model)
    part = fuzz(readers[name], n, seed, tmp / f"w{start}", start=start, progress=progress)
    queue.put(part)


def _add(total: Tally, part: Tally) -> None:
    total.ok += part.ok
    total.refused += part.refused
    total.uncaught += part.uncaught
    total.examples += part.examples


def _save_crash(name, seed, i, tmp, model) -> Path:
    readers = make_readers(tmp / "again", model)
    reader = readers[name]
    rng = np.random.default_rng(np.random.SeedSequence([seed, _stable(reader.name), i]))
    suffix, raw = reader.seeds[int(rng.integers(0, len(reader.seeds)))]
    out = Path(tempfile.gettempdir()) / "talkface-fuzz-crashes"
    out.mkdir(exist_ok=True)
    p = out / f"{name.replace('/', '-')}-{seed}-{i}{suffix}"
    p.write_bytes(reader.mutate(raw, rng))
    return p


def _example(tally: Tally, limit: int, data: bytes, text: str) -> None:
    if len(tally.examples) < limit:
        tally.examples.append(f"input sha256 {hashlib.sha256(data).hexdigest()[:12]} "
                              f"({len(data)} bytes): {text}")


def _stable(name: str) -> int:
    return int(hashlib.sha256(name.encode()).hexdigest()[:8], 16)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=10000, help="inputs per reader")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--only", default="", help="comma-separated reader names")
    ap.add_argument("--model", type=Path, default=REPO / "data" / "models" / "chmm-3x3-a1",
                    help="the model folder whose model.json is mutated")
    args = ap.parse_args()
    logging.disable(logging.WARNING)  # the readers' notices (resampled, truncated ...) are noise
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        model = args.model if (args.model / "model.json").is_file() else None
        readers = make_readers(tmp, model)
        names = [s for s in args.only.split(",") if s] or list(readers)
        failed = 0
        print(f"{'reader':14s} {'inputs':>7s} {'ok':>7s} {'refused':>8s} {'uncaught':>8s} "
              f"{'s':>7s}")
        for name in names:
            t = fuzz_isolated(name, args.n, args.seed, tmp, model)
            failed += t.uncaught
            print(f"{name:14s} {t.total:7d} {t.ok:7d} {t.refused:8d} {t.uncaught:8d} "
                  f"{t.seconds:7.1f}", flush=True)
            for e in t.examples:
                print("   ", e.replace("\n", "\n    "))
    print(f"seed {args.seed}: {'FAILED, ' + str(failed) + ' uncaught' if failed else 'ok'}")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
