"""All features of a corpus, computed once and cached by file content.

``corpus_features(corpus)`` gives, per utterance, the acoustic features (lpcc, lsp), the
cleaned markers and their displacements V_disp, and the phone segments in frames. Results are
cached as talkface artefacts (npz + versioned JSON header) under a key that hashes the bytes
of the utterance's audio, C3D and label files, the neutral face, the marker roles, both
configurations, the feature format version and the source code that computes the features
(:func:`feature_code_digest`): editing any of them recomputes that utterance and nothing else,
so a cache filled by an older talkface is never served to a newer one. The transforms fitted
on training data (W_lms, PCA) are not cached here: they depend on the training split.

Public API
----------
UtteranceFeatures, FeatureConfig, utterance_features, corpus_features, frame_segments,
default_cache_dir, feature_code_digest
"""

from __future__ import annotations

import contextlib
import functools
import hashlib
import json
import logging
import os
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from talkface.corpus.formats import MarkerData, Segment
from talkface.corpus.layout import Corpus, Utterance
from talkface.corpus.roles import MarkerRoles
from talkface.errors import DataError
from talkface.features.acoustic import AcousticConfig, acoustic_features
from talkface.features.optical import OpticalConfig, clean_markers, displacements
from talkface.io import load_artifact, save_artifact
from talkface.parallel import Pool, one_blas_thread, open_pool, progress_bar
from talkface.signal import FRAME_RATE

log = logging.getLogger(__name__)

FEATURES_KIND = "utterance-features"
FEATURES_VERSION = 1


@dataclass(frozen=True)
class FeatureConfig:
    acoustic: AcousticConfig = field(default_factory=AcousticConfig)
    optical: OpticalConfig = field(default_factory=OpticalConfig)

    def to_dict(self) -> dict:
        return {"acoustic": asdict(self.acoustic), "optical": asdict(self.optical)}


@dataclass
class UtteranceFeatures:
    """Features of one utterance, all at the marker frame rate.

    Attributes
    ----------
    lpcc : ndarray of shape (T, 15)
    lsp : ndarray of shape (T, 17)
    markers : ndarray of shape (T, M', 3)
        Cleaned markers (mm, neutral head frame), M' = speech markers.
    neutral : ndarray of shape (M', 3)
    vdisp : ndarray of shape (T, 3M')
        Displacements from the neutral face, marker-major.
    filled : ndarray of shape (T, M') bool
        Samples reconstructed by the gap fill.
    labels : list of str, length M'
    segments : list of (phone, start_frame, end_frame)
        Contiguous, covering frames 0..T (end exclusive).
    """

    id: str
    lpcc: np.ndarray
    lsp: np.ndarray
    markers: np.ndarray
    neutral: np.ndarray
    vdisp: np.ndarray
    filled: np.ndarray
    labels: list[str]
    segments: list[tuple[str, int, int]]
    audio_path: str = ""

    @property
    def n_frames(self) -> int:
        return int(self.lpcc.shape[0])

    @property
    def phones(self) -> list[str]:
        return [p for p, _, _ in self.segments]


def frame_segments(segments: Sequence[Segment], n_frames: int,
                   frame_rate: float = FRAME_RATE) -> list[tuple[str, int, int]]:
    """Segments in seconds -> (phone, start_frame, end_frame) covering 0..n_frames.

    Frame k (centred at k / frame_rate) belongs to the segment that contains its centre, so a
    boundary at time b falls at frame ceil(b * frame_rate). Segments shorter than one frame
    vanish (their frames go to the neighbour); the first starts at 0 and the last ends at T.
    """
    bounds = [int(np.ceil(s.start * frame_rate - 1e-9)) for s in segments] + [n_frames]
    bounds[0] = 0
    bounds = [min(max(b, 0), n_frames) for b in bounds]
    for i in range(1, len(bounds)):
        bounds[i] = max(bounds[i], bounds[i - 1])
    out: list[tuple[str, int, int]] = []
    for s, a, b in zip(segments, bounds[:-1], bounds[1:], strict=True):
        if b <= a:
            continue
        if out and out[-1][0] == s.label:  # two silences in a row, say
            out[-1] = (s.label, out[-1][1], b)
        else:
            out.append((s.label, a, b))
    return out


#: the source that turns files into cached features: the readers, the acoustic and optical
#: feature code and the base modules they call.  A change to any of them (even a fix that
#: moves the cleaned markers by 0.1 mm) must invalidate the cache; a version number bumped by
#: hand was not (FEATURES_VERSION stayed 1 through every cleaning change).
_FEATURE_SOURCES = ("audio.py", "signal.py", "geometry.py", "validation.py", "_random.py",
                    "corpus", "features")


@functools.lru_cache(maxsize=4)
def feature_code_digest(root: Path | None = None) -> str:
    """SHA-256 of the source files listed in ``_FEATURE_SOURCES`` (sorted by path).

    ``root`` is the ``talkface`` package folder (default: this one's).
    """
    root = Path(__file__).resolve().parents[1] if root is None else Path(root)
    files: list[Path] = []
    for name in _FEATURE_SOURCES:
        p = root / name
        files.extend(sorted(p.rglob("*.py")) if p.is_dir() else [p])
    h = hashlib.sha256()
    for f in files:
        h.update(f.relative_to(root).as_posix().encode() + b"\0")
        h.update(f.read_bytes())
    return h.hexdigest()


def _hash_files(paths: Sequence[Path], extra: dict) -> str:
    h = hashlib.sha256()
    for p in paths:
        h.update(p.name.encode())
        with open(p, "rb") as fh:
            for chunk in iter(lambda: fh.read(1 << 20), b""):
                h.update(chunk)
    h.update(json.dumps(extra, sort_keys=True, default=str).encode())
    return h.hexdigest()


def _roles_for(corpus: Corpus) -> MarkerRoles:
    spec = corpus.spec
    mapping = dict(spec.roles)
    return MarkerRoles.from_mapping(mapping, labels=spec.markers,
                                    source=corpus.root / "corpus.toml")


def utterance_features(utt: Utterance, neutral: MarkerData, roles: MarkerRoles,
                       config: FeatureConfig = FeatureConfig()) -> UtteranceFeatures:  # noqa: B008
    """Compute the features of one utterance (no cache)."""
    from talkface.audio import load_audio

    y, sr = load_audio(utt.audio)
    rec = utt.markers()
    missing = [lab for lab in roles.labels if lab not in rec.labels]
    if missing:
        raise DataError(utt.c3d, f"markers missing from the file: {', '.join(missing)}")
    if abs(rec.rate - config.optical.frame_rate) > 1e-6:
        raise DataError(utt.c3d, f"marker rate {rec.rate:g} Hz; the features use "
                                 f"{config.optical.frame_rate:g} Hz")
    pts = rec.select(list(roles.labels))
    clean = clean_markers(pts, neutral.select(list(roles.labels)), roles, config.optical,
                          source=utt.c3d)
    T = clean.markers.shape[0]
    ac = acoustic_features(y, sr, n_frames=T, config=config.acoustic)
    segs = frame_segments(utt.segments(), T, config.optical.frame_rate)
    return UtteranceFeatures(
        id=utt.id, lpcc=ac["lpcc"], lsp=ac["lsp"], markers=clean.markers,
        neutral=clean.neutral, vdisp=displacements(clean.markers, clean.neutral),
        filled=clean.filled, labels=list(clean.labels), segments=segs,
        audio_path=str(utt.audio),
    )


def default_cache_dir() -> Path:
    """$TALKFACE_CACHE, else $XDG_CACHE_HOME/talkface/features, else ~/.cache/talkface/features."""
    env = os.environ.get("TALKFACE_CACHE")
    if env:
        return Path(env)
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(Path.home(), ".cache")
    return Path(base) / "talkface" / "features"


_ANNOUNCED: set[str] = set()


def _announce_cache(cache: Path) -> None:
    """Say once per process where the feature cache lives (it may grow to 100s of MB)."""
    if str(cache) not in _ANNOUNCED:
        _ANNOUNCED.add(str(cache))
        log.warning("feature cache: %s (set TALKFACE_CACHE or --cache-dir to move it)", cache)


def _save(path: Path, f: UtteranceFeatures, key: str) -> None:
    seg_frames = np.array([[a, b] for _, a, b in f.segments], dtype=np.int64).reshape(-1, 2)
    save_artifact(path, kind=FEATURES_KIND, version=FEATURES_VERSION, arrays={
        "lpcc": f.lpcc, "lsp": f.lsp, "markers": f.markers, "neutral": f.neutral,
        "filled": f.filled, "segment_frames": seg_frames,
    }, meta={"id": f.id, "key": key, "labels": f.labels, "phones": f.phones,
             "audio_path": f.audio_path},
        compress=False,  # deflating took 1/5 of the time
        durable=False)  # a cache: a file torn by a crash fails its checksum and is recomputed


def _load(path: Path, key: str) -> UtteranceFeatures | None:
    try:
        a, meta = load_artifact(path, kind=FEATURES_KIND, versions=FEATURES_VERSION)
    except DataError:
        return None
    if meta.get("key") != key:
        return None
    segs = [(p, int(s), int(e)) for p, (s, e) in zip(meta["phones"], a["segment_frames"],
                                                     strict=True)]
    return UtteranceFeatures(
        id=meta["id"], lpcc=a["lpcc"], lsp=a["lsp"], markers=a["markers"],
        neutral=a["neutral"], vdisp=displacements(a["markers"], a["neutral"]),
        filled=a["filled"], labels=list(meta["labels"]), segments=segs,
        audio_path=meta.get("audio_path", ""),
    )


def _job(utt, neutral, roles, config, path, key) -> tuple[str, UtteranceFeatures | str]:
    """One utterance's features (written to the cache at ``path``), or its one-line error."""
    try:
        f = utterance_features(utt, neutral, roles, config)
    except DataError as exc:
        return utt.id, str(exc)
    if path is not None:
        try:
            _save(path, f, key)
        except DataError as exc:  # the cache is an optimisation: a full disk must not stop us
            log.warning("feature cache not written (%s)", exc)
    return utt.id, f


def _batch_job(jobs) -> list[tuple[str, UtteranceFeatures | str]]:
    """:func:`_job` for several utterances under one BLAS-thread limit.

    Small products; threads would only contend (see parallel).  Setting the limit costs 1-3 ms
    (threadpoolctl scans the loaded libraries), a tenth of an utterance's features, so it is
    paid once per batch rather than once per utterance.
    """
    with one_blas_thread():
        return [_job(*job) for job in jobs]


def _batches(todo: list, n_workers: int) -> list[list]:
    """``todo`` in contiguous batches of at most 16, at least 4 batches per worker where
    there are enough utterances (so that the last batches still spread over the workers)."""
    size = max(1, min(16, len(todo) // (4 * max(n_workers, 1))))
    return [todo[i:i + size] for i in range(0, len(todo), size)]


def corpus_features(
    corpus: Corpus,
    config: FeatureConfig = FeatureConfig(),  # noqa: B008
    *,
    ids: Sequence[str] | None = None,
    n_jobs: int = 1,
    pool: Pool | None = None,
    cache_dir: str | Path | None = None,
    use_cache: bool = True,
    progress: bool = False,
) -> tuple[dict[str, UtteranceFeatures], dict[str, str], int]:
    """Features of the corpus's utterances, from the cache where it holds them.

    The utterances missing from the cache are computed on ``pool`` (a
    :class:`talkface.parallel.Pool`, e.g. a Dask cluster whose workers see the same paths),
    else on ``n_jobs`` local processes; the workers write the cache files.

    Returns
    -------
    features : dict of id to UtteranceFeatures
    failures : dict of id to one-line error
        Utterances that could not be processed (bad files); the others are still returned.
    n_cached : int
        How many came from the cache.
    """
    roles = _roles_for(corpus)
    neutral = corpus.neutral()
    cache = Path(cache_dir) if cache_dir is not None else default_cache_dir()
    if use_cache:
        _announce_cache(cache)
    wanted = None if ids is None else set(ids)
    utts = [u for u in corpus.utterances if wanted is None or u.id in wanted]
    neutral_path = corpus.spec.neutral_file
    extra = {"config": config.to_dict(), "roles": asdict(roles), "version": FEATURES_VERSION,
             "code": feature_code_digest()}
    out: dict[str, UtteranceFeatures] = {}
    todo = []
    for u in utts:
        files = [u.audio, u.c3d, u.labels] + ([neutral_path] if neutral_path else [])
        key = _hash_files(files, {**extra, "phone_map": corpus.spec.phone_map,
                                  "silence": corpus.spec.silence})
        path = cache / f"{u.id}-{key[:20]}.npz" if use_cache else None
        cached = _load(path, key) if path is not None and path.is_file() else None
        if cached is not None:
            out[u.id] = cached
        else:
            todo.append((u, neutral, roles, config, path, key))
    n_cached = len(out)
    failures: dict[str, str] = {}
    bar = progress_bar(len(utts), "features", enabled=progress, initial=n_cached, unit="utt")
    with contextlib.ExitStack() as stack:
        if pool is None:
            pool = stack.enter_context(open_pool(min(n_jobs, len(todo)) if len(todo) > 1 else 1))
        for _, done in pool.imap_unordered(_batch_job, [(b,) for b in
                                                        _batches(todo, pool.n_workers)]):
            for uid, res in done:
                _collect(uid, res, out, failures)
            bar.update(len(done))
    bar.close()
    ordered = {u.id: out[u.id] for u in utts if u.id in out}
    return ordered, failures, n_cached


def _collect(uid, res, out, failures) -> None:
    if isinstance(res, str):
        failures[uid] = res
        log.warning("%s", res)
    else:
        out[uid] = res


#: the artefact kind of one file's acoustic features (``talkface features extract``)
AUDIO_FEATURES_KIND = "acoustic-features"
AUDIO_FEATURES_VERSION = 1


def extract_audio_features(
    audio: str | Path, output: str | Path,
    config: AcousticConfig = AcousticConfig(),  # noqa: B008 (frozen)
) -> tuple[dict[str, np.ndarray], int]:
    """One speech file's acoustic features written to ``output`` (``talkface features
    extract``): ``-> (features, sample rate)``.

    The file is a versioned artefact (:func:`talkface.io.save_artifact`, kind
    ``acoustic-features`` v1, read it with :func:`load_audio_features` or any npz reader):
    the arrays of :func:`~talkface.features.acoustic.acoustic_features` ((T, 15) ``lpcc``,
    (T, 17) ``lsp``, ...), 0-d ``sample_rate`` and ``frame_rate``, and in the header the
    configuration and the source file.
    """
    from talkface.audio import load_audio

    y, sr = load_audio(audio)
    feats = acoustic_features(y, sr, config=config)
    arrays = dict(feats, sample_rate=np.array(sr), frame_rate=np.array(config.frame_rate))
    save_artifact(output, kind=AUDIO_FEATURES_KIND, version=AUDIO_FEATURES_VERSION,
                  arrays=arrays, meta={"config": config.to_dict(), "source": str(audio)})
    return feats, int(sr)


def load_audio_features(path: str | Path) -> tuple[dict[str, np.ndarray], dict]:
    """Read a file of :func:`extract_audio_features`: ``-> (arrays, header meta)``.

    Raises
    ------
    ModelFormatError
        Not such a file, another version, or a modified one.
    """
    return load_artifact(path, kind=AUDIO_FEATURES_KIND, versions=AUDIO_FEATURES_VERSION)
