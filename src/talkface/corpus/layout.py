"""What a corpus is: a folder of utterances and the corpus.toml that describes them.

Layout (docs/corpus.md has the full description)::

    corpus.toml            speaker, marker roles, neutral face, phone set, provenance
    <id>.wav | <id>.flac   mono speech (any rate; resampled on load)
    <id>.c3d               3-D markers in mm (missing samples: residual -1 / NaN)
    <id>.TextGrid | <id>.lab   phone labels (Praat tier, or HTK 100 ns units)
    neutral.c3d            the neutral face (or a frame range given in corpus.toml)
    truth/                 optional clean truth (the built-in corpus has it)

Public API
----------
CorpusSpec.from_toml, Utterance, Corpus, load_corpus, check_corpus, CheckReport,
builtin_corpus_dir
"""

from __future__ import annotations

import logging
import os
import tomllib
import warnings
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from talkface.corpus.formats import MarkerData, Segment, c3d_layout, read_c3d, read_labels
from talkface.corpus.roles import MarkerRoles
from talkface.errors import DataError

log = logging.getLogger(__name__)

AUDIO_SUFFIXES = (".wav", ".flac")
LABEL_SUFFIXES = (".TextGrid", ".lab")
LABEL_TOLERANCE_S = 0.010  # labels may end up to 10 ms after the audio (rounding)
MARKER_AUDIO_TOLERANCE_S = 0.1


@dataclass(frozen=True)
class CorpusSpec:
    """The parsed corpus.toml.

    Attributes
    ----------
    markers : list of str or None
        Marker labels every C3D must contain (others are ignored).
    roles : dict
        ``head_reference`` (>= 3 rigid markers), ``nose_ridge`` (dropped after head-motion
        compensation), ``head_size_pair`` (2 markers), ``eyebrows`` (excluded from speech
        features), and optional ``lips``, ``lip_width_pair``, ``lip_height_pair``, ``face``
        (marker -> built-in face point, ``[markers.face]``) and ``axes`` (the talker
        directions of the lab's +x, +y, +z; see docs/face.md).
    neutral_file : Path or None
        C3D of the neutral face; or ``neutral_frames`` = (utterance id, first, last) frames.
    silence : list of str
        Labels meaning silence/pause; they are all mapped to ``silence[0]``.
    inventory : list of str or None
        The phone set; labels outside it (after ``phone_map``) are errors.
    phone_map : dict
        Label -> phone mapping applied on reading (e.g. ARPAbet stress digits removed).
    """

    root: Path
    name: str = ""
    speaker: str = ""
    markers: list[str] | None = None
    frame_rate: float | None = None
    roles: dict[str, Any] = field(default_factory=dict)
    neutral_file: Path | None = None
    neutral_frames: tuple[str, int, int] | None = None
    phone_tier: str | None = None
    silence: list[str] = field(default_factory=lambda: ["sil"])
    inventory: list[str] | None = None
    phone_map: dict[str, str] = field(default_factory=dict)
    truth_folder: Path | None = None
    provenance: dict[str, Any] = field(default_factory=dict)

    @classmethod
    def from_toml(cls, path: str | Path) -> CorpusSpec:
        """Parse and validate corpus.toml against :data:`CORPUS_SCHEMA`.

        Wrong types (a string where a list belongs, ``silence = "sil"``), missing required
        keys and an unsupported ``format_version`` are DataErrors naming the key; unknown
        keys are logged as warnings (a typo would otherwise be silently ignored).
        """
        path = Path(path)
        if not path.is_file():
            raise DataError(path, "corpus.toml not found (see docs/corpus.md for the format)")
        try:
            doc = tomllib.loads(path.read_text(encoding="utf-8"))
        except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
            raise DataError(path, f"invalid TOML ({_one_line(exc)})") from None
        except OSError as exc:
            raise DataError(path, f"unreadable ({exc.strerror})") from None
        validate_corpus_toml(doc, path)
        root = path.parent
        m = doc["markers"]
        roles = {k: m[k] for k in ("head_reference", "nose_ridge", "head_size_pair", "eyebrows",
                                   "lips", "jaw", "cheeks", "lip_width_pair", "lip_height_pair",
                                   "face", "axes")
                 if k in m}
        _check_roles(path, m.get("labels"), roles)
        neutral = doc["neutral"]
        nfile = root / neutral["file"] if "file" in neutral else None
        nframes = None
        if "utterance" in neutral:
            fr = neutral.get("frames", [0, 0])
            nframes = (str(neutral["utterance"]), int(fr[0]), int(fr[1]))
        if nfile is None and nframes is None:
            raise DataError(path, "[neutral] needs 'file' or 'utterance' + 'frames'")
        ph = doc.get("phones", {})
        silence = list(ph.get("silence", ["sil"])) or ["sil"]
        truth = doc.get("truth", {}).get("folder")
        return cls(
            root=root, name=str(doc.get("name", root.name)), speaker=str(doc.get("speaker", "")),
            markers=list(m["labels"]) if "labels" in m else None,
            frame_rate=float(m["frame_rate_hz"]) if "frame_rate_hz" in m else None,
            roles=roles, neutral_file=nfile, neutral_frames=nframes,
            phone_tier=ph.get("tier"), silence=silence,
            inventory=list(ph["inventory"]) if "inventory" in ph else None,
            phone_map={str(k): str(v) for k, v in ph.get("map", {}).items()},
            truth_folder=root / truth if truth else None,
            provenance=dict(doc.get("provenance", {})),
        )

    def map_phone(self, label: str) -> str:
        """Corpus label -> phone: phone_map first, then every silence label to silence[0]."""
        p = self.phone_map.get(label, label)
        return self.silence[0] if p in self.silence or p == "" else p


CORPUS_FORMAT = "talkface-corpus"
CORPUS_FORMAT_VERSIONS = (1,)

# the schema of corpus.toml: key -> (type, required); a dict is a table of its own keys.
# Types: "str", "number" (int or float), "int", "list[str]" (optionally with a length: (n, m)
# min/max), "list[int]", "table" (free-form), "map[str,str]".
_MARKERS_SCHEMA: dict[str, Any] = {
    "units": ("str", False), "frame_rate_hz": ("number", False),
    "labels": ("list[str]", False), "up_axis": ("str", False), "forward_axis": ("str", False),
    "head_reference": ("list[str]", True), "nose_ridge": ("str", False),
    "head_size_pair": ("list[str]", False), "eyebrows": ("list[str]", False),
    "lips": ("list[str]", False), "jaw": ("list[str]", False), "cheeks": ("list[str]", False),
    "lip_width_pair": ("list[str]", False),   # role sizes: MarkerRoles, the one check
    "lip_height_pair": ("list[str]", False),
    "face": ("map[str,str]", False),           # marker -> built-in face point ("-": none)
    "axes": ("list[str]", False),              # the talker directions of the lab x, y, z
}
CORPUS_SCHEMA: dict[str, Any] = {
    "format": ("str", False), "format_version": ("int", False), "name": ("str", False),
    "speaker": ("str", False), "language": ("str", False), "description": ("str", False),
    "markers": (_MARKERS_SCHEMA, True),
    "neutral": ({"file": ("str", False), "utterance": ("str", False),
                 "frames": (("list[int]", 2, 2), False)}, True),
    "phones": ({"tier": ("str", False), "alphabet": ("str", False),
                "silence": (("list[str]", 1, None), False), "inventory": ("list[str]", False),
                "map": ("map[str,str]", False)}, False),
    "truth": ({"folder": ("str", False), "markers": ("str", False), "audio": ("str", False)},
              False),
    "provenance": ("table", False),
}
_TYPE_WORDS = {"str": "a string", "number": "a number", "int": "a whole number",
               "list[str]": "a list of strings", "list[int]": "a list of whole numbers",
               "table": "a table", "map[str,str]": "a table of strings"}
_UNITS = ("mm", "cm", "m")


def _type_ok(value: Any, kind: str) -> bool:
    if kind == "str":
        return isinstance(value, str)
    if kind == "number":
        return isinstance(value, int | float) and not isinstance(value, bool)
    if kind == "int":
        return isinstance(value, int) and not isinstance(value, bool)
    if kind == "list[str]":
        return isinstance(value, list) and all(isinstance(v, str) for v in value)
    if kind == "list[int]":
        return isinstance(value, list) and all(isinstance(v, int) and not isinstance(v, bool)
                                               for v in value)
    if kind == "table":
        return isinstance(value, dict)
    if kind == "map[str,str]":
        return isinstance(value, dict) and all(isinstance(v, str) for v in value.values())
    raise AssertionError(kind)  # pragma: no cover


def _validate_table(doc: dict, schema: dict, path: Path, where: str) -> None:
    for key, (kind, required) in schema.items():
        name = f"{where}{key}" if not where else f"[{where.rstrip('.')}] {key}"
        if key not in doc:
            if required:
                what = "table" if isinstance(kind, dict) else "key"
                hint = (f"[{key}]" if isinstance(kind, dict) else name)
                raise DataError(path, f"missing required {what} {hint} (see docs/corpus.md)")
            continue
        value = doc[key]
        if isinstance(kind, dict):
            if not isinstance(value, dict):
                raise DataError(path, f"{name} must be a table ([{key}]), got "
                                      f"{type(value).__name__} {_short(value)}")
            _validate_table(value, kind, path, f"{where}{key}.")
            continue
        lo = hi = None
        if isinstance(kind, tuple):
            kind, lo, hi = kind
        if not _type_ok(value, kind):
            raise DataError(path, f"{name} must be {_TYPE_WORDS[kind]}, got "
                                  f"{type(value).__name__} {_short(value)}")
        if lo is not None and len(value) < lo or hi is not None and len(value) > hi:
            size = f"exactly {lo}" if lo == hi else f"at least {lo}"
            raise DataError(path, f"{name} must hold {size} entries, got {len(value)}")
    for key in doc:
        if key not in schema:
            log.warning("%s: unknown key %s%s ignored (a typo? see docs/corpus.md)", path,
                        f"[{where.rstrip('.')}] " if where else "", key)


def _short(value: Any) -> str:
    text = repr(value)
    return text if len(text) <= 40 else text[:37] + "..."


def validate_corpus_toml(doc: dict, path: str | Path) -> None:
    """Check a parsed corpus.toml against :data:`CORPUS_SCHEMA` (see ``from_toml``)."""
    path = Path(path)
    fmt = doc.get("format", CORPUS_FORMAT)
    if fmt != CORPUS_FORMAT:
        raise DataError(path, f"format {fmt!r} is not {CORPUS_FORMAT!r}")
    version = doc.get("format_version")
    if version is None:
        log.warning("%s: no format_version; read as version %d", path, CORPUS_FORMAT_VERSIONS[-1])
    elif isinstance(version, int) and not isinstance(version, bool) and \
            version not in CORPUS_FORMAT_VERSIONS:
        raise DataError(path, f"format_version {version} is not supported (this talkface reads "
                              f"{', '.join(map(str, CORPUS_FORMAT_VERSIONS))})")
    _validate_table(doc, CORPUS_SCHEMA, path, "")
    m = doc["markers"]
    if "units" in m and m["units"] not in _UNITS:
        raise DataError(path, f"[markers] units must be one of {', '.join(_UNITS)}; got "
                              f"{m['units']!r}")
    if "frame_rate_hz" in m and not (0 < m["frame_rate_hz"] < 1e5):
        raise DataError(path, f"[markers] frame_rate_hz must be a rate in Hz; got "
                              f"{m['frame_rate_hz']}")
    fr = doc["neutral"].get("frames")
    if fr is not None and not 0 <= fr[0] <= fr[1]:
        raise DataError(path, f"[neutral] frames must be [first, last] with 0 <= first <= last;"
                              f" got {fr}")


def _one_line(exc: BaseException) -> str:
    return " ".join(str(exc).split())


def _check_roles(path: Path, labels: list[str] | None, roles: dict[str, Any]) -> None:
    """The roles' one check (:class:`MarkerRoles`); without ``labels`` in corpus.toml (they
    come from the C3D files then) only against the labels the roles themselves name."""
    m_labels = labels
    if labels is None:
        named: list[str] = []
        for key in ("head_reference", "head_size_pair", "eyebrows", "lips", "nose_ridge"):
            value = roles.get(key) or []
            for name in [value] if isinstance(value, str) else value:
                if isinstance(name, str) and name not in named:
                    named.append(name)
        labels = named
    MarkerRoles.from_mapping(roles, labels=labels, source=path)
    _check_face_map(path, m_labels, roles)


def _check_face_map(path: Path, labels: list[str] | None, roles: dict[str, Any]) -> None:
    """``[markers.face]`` (marker -> face point) and ``axes``, as far as the corpus can tell:
    the face points themselves are checked against the face rig when the face is driven."""
    face = roles.get("face", {})
    if not isinstance(face, dict) or not all(isinstance(v, str) for v in face.values()):
        raise DataError(path, "[markers.face] must map marker labels to face point names "
                              "(strings; \"-\" for a marker not on the face)")
    unknown = sorted(set(face) - set(labels)) if labels is not None else []
    if unknown:
        raise DataError(path, f"[markers.face] names markers not in labels: {', '.join(unknown)}")
    axes = roles.get("axes")
    if axes is not None and (not isinstance(axes, list) or len(axes) != 3
                             or not all(isinstance(a, str) for a in axes)):
        raise DataError(path, "[markers] axes must list the talker directions of +x, +y, +z, "
                              "e.g. [\"anterior\", \"up\", \"right\"]")


#: the distance between the head-size markers (or the span of the head reference) in mm
HEAD_SIZE_RANGE_MM = (40.0, 400.0)
#: a sample further than this many head sizes from the head's centre is not a face marker
OUTLIER_HEAD_SIZES = 3.0
_UNIT_GUESSES = (("metres", 1000.0), ("centimetres", 10.0), ("inches", 25.4),
                 ("micrometres", 1e-3))


def screen_markers(m: MarkerData, spec: CorpusSpec, path: str | Path
                   ) -> tuple[MarkerData, int]:
    """Check marker values against the physical size of a head; drop impossible samples.

    The head size (distance of ``head_size_pair``, else the span of ``head_reference``; median
    over frames) must be 40-400 mm: anything else means the file's units are not what it says
    (metres labelled mm gives 0.13 mm) and is a DataError that names the likely unit. A sample
    further than 3 head sizes from the head's centre in its frame (the median of the head
    reference markers) cannot be on the face (a ghost marker, a 1e30 glitch); it is set
    missing (NaN, gap-filled like any gap) and counted.

    Returns
    -------
    MarkerData
        With the impossible samples set to NaN.
    int
        How many samples were dropped.
    """
    size = _head_size(m, spec)
    if size is None:
        return m, 0
    lo, hi = HEAD_SIZE_RANGE_MM
    if not lo <= size <= hi:
        guess = next((name for name, f in _UNIT_GUESSES if lo <= size * f <= hi), None)
        hint = f"; the coordinates look like {guess} (check POINT:UNITS)" if guess else ""
        raise DataError(path, f"head size {size:.4g} mm is not a head's ({lo:g}-{hi:g} mm)"
                              f"{hint}")
    ref = [m.labels.index(r) for r in spec.roles.get("head_reference", []) if r in m.labels]
    if not ref:
        return m, 0
    centre = _nanmedian_over_markers(m.points[:, ref])  # (T, 3); all-NaN frames: no centre
    dist = np.linalg.norm(m.points - centre[:, None], axis=2)  # (T, M)
    with np.errstate(invalid="ignore"):
        bad = dist > OUTLIER_HEAD_SIZES * size
    n_bad = int(bad.sum())
    if not n_bad:
        return m, 0
    pts = m.points.copy()
    pts[bad] = np.nan
    return MarkerData(pts, m.labels, m.rate), n_bad


def _nanmedian_over_markers(p: np.ndarray) -> np.ndarray:
    """(T, R, 3) -> (T, 3): ``np.nanmedian(p, axis=1)`` (NaN where a frame has no value), the
    same numbers as numpy's small-array path (sort, then the mean (low + high) / 2 of the middle
    pair, one element taken twice for an odd count) without its masked-array machinery, which
    cost 1 ms per utterance."""
    s = np.sort(p, axis=1)  # NaN sorts last
    n = np.sum(~np.isnan(p), axis=1, keepdims=True)  # (T, 1, 3) values per frame
    high = n // 2
    low = np.where(n % 2 == 1, high, high - 1)
    top = max(p.shape[1] - 1, 0)
    with np.errstate(invalid="ignore", over="ignore"):  # as numpy: inf + -inf, 1e308 + 1e308
        pair = (np.take_along_axis(s, np.clip(low, 0, top), axis=1)
                + np.take_along_axis(s, np.clip(high, 0, top), axis=1))
        med = (pair / 2.0)[:, 0]
    med[n[:, 0] == 0] = np.nan
    return med


def _head_size(m: MarkerData, spec: CorpusSpec) -> float | None:
    pair = spec.roles.get("head_size_pair") or []
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        if len(pair) == 2 and all(p in m.labels for p in pair):
            a, b = m.select(list(pair)).transpose(1, 0, 2)
            d = np.linalg.norm(a - b, axis=1)
        else:
            ref = [r for r in spec.roles.get("head_reference", []) if r in m.labels]
            if len(ref) < 2:
                return None
            p = m.select(ref)  # (T, R, 3)
            d = np.nanmax(np.linalg.norm(p[:, :, None] - p[:, None], axis=3), axis=(1, 2))
        d = d[np.isfinite(d)]
    return float(np.median(d)) if d.size else None


def _screened(m: MarkerData, spec: CorpusSpec, path: Path) -> MarkerData:
    m, n_bad = screen_markers(m, spec, path)
    if n_bad:
        log.warning("%s: %d marker samples lie further than %g head sizes from the head; "
                    "treated as missing", path, n_bad, OUTLIER_HEAD_SIZES)
    return m


@dataclass(frozen=True)
class Utterance:
    """Where one utterance's files are; reading is explicit (``markers()``, ``segments()``)."""

    id: str
    audio: Path
    c3d: Path
    labels: Path
    spec: CorpusSpec

    def markers(self) -> MarkerData:
        """The markers in mm, screened against the head's size (see :func:`screen_markers`)."""
        return _screened(read_c3d(self.c3d), self.spec, self.c3d)

    def segments(self) -> list[Segment]:
        """Phone segments in seconds with the corpus's phone map and silence applied."""
        return [Segment(self.spec.map_phone(s.label), s.start, s.end)
                for s in read_labels(self.labels, tier=self.spec.phone_tier)]

    def truth_markers(self) -> MarkerData | None:
        if self.spec.truth_folder is None:
            return None
        p = self.spec.truth_folder / f"{self.id}.c3d"
        return read_c3d(p) if p.is_file() else None


@dataclass(frozen=True)
class Corpus:
    spec: CorpusSpec
    utterances: list[Utterance]
    orphans: list[str]  # files that belong to no complete utterance (one line each)

    @property
    def root(self) -> Path:
        return self.spec.root

    def __len__(self) -> int:
        return len(self.utterances)

    def neutral(self) -> MarkerData:
        """The neutral-face markers (T_n, M, 3)."""
        if self.spec.neutral_file is not None:
            return _screened(read_c3d(self.spec.neutral_file), self.spec,
                             self.spec.neutral_file)
        uid, a, b = self.spec.neutral_frames  # type: ignore[misc]
        utt = {u.id: u for u in self.utterances}.get(uid)
        if utt is None:
            raise DataError(self.root / "corpus.toml", f"[neutral] utterance {uid!r} not found")
        m = utt.markers()
        if not 0 <= a <= b < m.n_frames:
            raise DataError(utt.c3d, f"neutral frames {a}..{b} outside 0..{m.n_frames - 1}")
        return MarkerData(m.points[a:b + 1], m.labels, m.rate)


def _first_existing(root: Path, stem: str, suffixes) -> Path | None:
    for s in suffixes:
        p = root / f"{stem}{s}"
        if p.is_file():
            return p
    return None


def load_corpus(root: str | Path) -> Corpus:
    """Discover the utterances of a corpus folder (files are not read yet)."""
    root = Path(root)
    if not root.is_dir():
        raise DataError(root, "corpus folder not found")
    spec = CorpusSpec.from_toml(root / "corpus.toml")
    stems: set[str] = set()
    for p in root.iterdir():
        if p.is_file() and not p.name.startswith("."):
            if p.suffix.lower() in AUDIO_SUFFIXES + (".c3d",) or p.suffix in LABEL_SUFFIXES:
                stems.add(p.stem)
    if spec.neutral_file is not None:
        stems.discard(spec.neutral_file.stem)
    utts, orphans = [], []
    for stem in sorted(stems):
        audio = _first_existing(root, stem, AUDIO_SUFFIXES + (".WAV", ".FLAC"))
        c3d = _first_existing(root, stem, (".c3d", ".C3D"))
        lab = _first_existing(root, stem, LABEL_SUFFIXES + (".textgrid",))
        missing = [what for what, p in (("audio (.wav/.flac)", audio), ("markers (.c3d)", c3d),
                                        ("labels (.TextGrid/.lab)", lab)) if p is None]
        if missing:
            orphans.append(f"{root / stem}: utterance {stem!r} has no {' and no '.join(missing)}")
            continue
        utts.append(Utterance(stem, audio, c3d, lab, spec))  # type: ignore[arg-type]
    return Corpus(spec, utts, orphans)


@dataclass
class CheckReport:
    problems: list[str]
    summary: dict[str, Any]

    @property
    def ok(self) -> bool:
        return not self.problems

    def format_summary(self) -> str:
        s = self.summary
        lines = [
            f"corpus      {s['root']}  ({s['name']}; speaker: {s['speaker']})",
            f"utterances  {s['utterances']}  ({s['duration_s'] / 60:.1f} min of speech, "
            f"{s['min_duration_s']:.2f}-{s['max_duration_s']:.2f} s each)",
            f"markers     {s['n_markers']} at {', '.join(f'{r:g}' for r in s['marker_rates'])} Hz"
            f": {' '.join(s['markers'])}",
            f"gaps        {s['gap_percent']:.2f} % of marker samples missing",
            f"audio       {', '.join(f'{r} Hz' for r in s['audio_rates'])}",
            f"phones      {len(s['phone_counts'])} types, {sum(s['phone_counts'].values())} tokens;"
            f" fewest: " + ", ".join(f"{p} {n}" for p, n in
                                     sorted(s['phone_counts'].items(), key=lambda x: x[1])[:5]),
        ]
        counts = sorted(s["phone_counts"].items(), key=lambda x: -x[1])
        row = "  ".join(f"{p}:{n}" for p, n in counts)
        lines.append(f"            {row}")
        return "\n".join(lines)


def _audio_info(path: Path) -> tuple[float, int]:
    """(duration s, sample rate) of an audio file, checking that it decodes completely."""
    from talkface.audio import load_audio

    y, sr = load_audio(path)
    return len(y) / sr, sr


def check_utterance(utt: Utterance, spec: CorpusSpec) -> tuple[list[str], dict[str, Any]]:
    """Validate one utterance; return its problems (one line each) and its statistics."""
    problems: list[str] = []
    stats: dict[str, Any] = {}
    try:
        dur, sr = _audio_info(utt.audio)
        stats.update(duration_s=dur, audio_rate=sr)
    except DataError as e:
        problems.append(str(e))
        dur = None
    try:
        layout = c3d_layout(utt.c3d)
        if layout.truncated:
            problems.append(f"{utt.c3d}: truncated C3D file: {layout.size} of {layout.declared} "
                            f"bytes, {layout.complete} of {layout.n_frames} frames complete")
        m, n_bad = screen_markers(read_c3d(utt.c3d), spec, utt.c3d)
        if n_bad:
            problems.append(f"{utt.c3d}: {n_bad} marker samples lie further than "
                            f"{OUTLIER_HEAD_SIZES:g} head sizes from the head (training treats "
                            "them as missing)")
        stats.update(marker_rate=m.rate, n_frames=m.n_frames)
        if spec.frame_rate is not None and abs(m.rate - spec.frame_rate) > 1e-6:
            problems.append(f"{utt.c3d}: marker rate {m.rate:g} Hz, corpus.toml says "
                            f"{spec.frame_rate:g} Hz")
        want = spec.markers or m.labels
        missing = [lab for lab in want if lab not in m.labels]
        if missing:
            more = "..." if len(m.labels) > 8 else ""
            problems.append(f"{utt.c3d}: markers missing from the file: {', '.join(missing)}"
                            f" (file has {', '.join(m.labels[:8])}{more})")
        else:
            pts = m.select(want)
            nan = np.isnan(pts).any(axis=2)
            stats.update(missing_samples=int(nan.sum()), samples=int(nan.size))
            dead = [want[i] for i in np.flatnonzero(nan.all(axis=0))]
            if dead:
                problems.append(f"{utt.c3d}: no valid sample at all for marker(s) "
                                f"{', '.join(dead)}")
        if dur is not None and abs(m.duration - dur) > MARKER_AUDIO_TOLERANCE_S:
            problems.append(f"{utt.c3d}: markers last {m.duration:.3f} s but the audio "
                            f"{dur:.3f} s")
    except DataError as e:
        problems.append(str(e))
    try:
        segs = utt.segments()
        stats["phones"] = Counter(s.label for s in segs)
        if dur is not None and segs[-1].end > dur + LABEL_TOLERANCE_S:
            problems.append(f"{utt.labels}: labels run past the audio ({segs[-1].end:.3f} s > "
                            f"{dur:.3f} s of {utt.audio.name})")
        for a, b in zip(segs[:-1], segs[1:], strict=True):
            if abs(b.start - a.end) > 1e-6:
                problems.append(f"{utt.labels}: labels not contiguous at {a.end:.4f} s "
                                f"({a.label} -> {b.label})")
                break
        if spec.inventory is not None:
            unknown = sorted({s.label for s in segs} - set(spec.inventory))
            if unknown:
                problems.append(f"{utt.labels}: unknown phone symbols {' '.join(unknown)} "
                                f"(not in corpus.toml [phones] inventory; map them with "
                                f"[phones.map])")
    except DataError as e:
        problems.append(str(e))
    return problems, stats


def check_corpus(root: str | Path) -> CheckReport:
    """Validate a corpus folder: every problem is one line naming the file."""
    corpus = load_corpus(root)
    spec = corpus.spec
    problems = list(corpus.orphans)
    if not corpus.utterances:
        problems.append(f"{corpus.root}: no complete utterance (audio + .c3d + labels)")
    try:
        neutral = corpus.neutral()
        if spec.markers:
            miss = [lab for lab in spec.markers if lab not in neutral.labels]
            if miss:
                problems.append(f"{spec.neutral_file}: neutral face lacks markers "
                                f"{', '.join(miss)}")
    except DataError as e:
        problems.append(str(e))
    durations, phones = [], Counter()
    a_rates, m_rates = set(), set()
    miss = total = 0
    for utt in corpus.utterances:
        p, st = check_utterance(utt, spec)
        problems += p
        if "duration_s" in st:
            durations.append(st["duration_s"])
            a_rates.add(st["audio_rate"])
        if "marker_rate" in st:
            m_rates.add(st["marker_rate"])
        miss += st.get("missing_samples", 0)
        total += st.get("samples", 0)
        phones.update(st.get("phones", {}))
    summary = {
        "root": str(corpus.root), "name": spec.name, "speaker": spec.speaker,
        "utterances": len(corpus.utterances), "duration_s": float(sum(durations)),
        "min_duration_s": float(min(durations, default=0.0)),
        "max_duration_s": float(max(durations, default=0.0)),
        "markers": spec.markers or [], "n_markers": len(spec.markers or []),
        "marker_rates": sorted(m_rates), "audio_rates": sorted(a_rates),
        "gap_percent": 100.0 * miss / total if total else 0.0,
        "phone_counts": dict(phones),
    }
    return CheckReport(problems, summary)


def builtin_corpus_dir() -> Path:
    """The built-in corpus: $TALKFACE_CORPUS, else data/vtl-de in the source checkout."""
    env = os.environ.get("TALKFACE_CORPUS")
    if env:
        return Path(env)
    return Path(__file__).resolve().parents[3] / "data" / "vtl-de"
