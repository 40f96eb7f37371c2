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

import os
import tomllib
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from talkface.corpus.formats import MarkerData, Segment, read_c3d, read_labels
from talkface.corpus.roles import MarkerRoles
from talkface.errors import DataError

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
        path = Path(path)
        if not path.is_file():
            raise DataError(path, "corpus.toml not found (see docs/corpus.md for the format)")
        try:
            doc = tomllib.loads(path.read_text(encoding="utf-8"))
        except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
            raise DataError(path, f"invalid TOML ({exc})") from None
        root = path.parent
        m = doc.get("markers", {})
        roles = {k: m[k] for k in ("head_reference", "nose_ridge", "head_size_pair", "eyebrows",
                                   "lips", "jaw", "cheeks", "lip_width_pair", "lip_height_pair",
                                   "face", "axes")
                 if k in m}
        _check_roles(path, m.get("labels"), roles)
        neutral = doc.get("neutral", {})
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


@dataclass(frozen=True)
class Utterance:
    """Where one utterance's files are; reading is explicit (``markers()``, ``segments()``)."""

    id: str
    audio: Path
    c3d: Path
    labels: Path
    spec: CorpusSpec

    def markers(self) -> MarkerData:
        return read_c3d(self.c3d)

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
            return read_c3d(self.spec.neutral_file)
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
        m = utt.markers()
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
