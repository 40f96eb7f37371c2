"""A trained talking-face model: everything synthesis needs, saved as one folder of data.

``MODEL/`` holds ``model.json`` (format version, the feature configuration, the marker labels
and neutral face, what was trained on, the SHA-256 of each component) and the components as
talkface artefacts (npz + versioned JSON header, no pickle): ``dbn.npz`` (the phone DBN set),
``optical.npz`` (W_lms and the PCA of its residual), ``baseline.npz`` (the per-phone
regression) and ``plausibility.npz`` (the bound on synthesised faces fitted on the training
frames, :mod:`talkface.synthesis.plausibility`). ``model.json`` also carries the phone bigram
counts of the training labels (``phone_bigram``), which the phone recogniser uses when speech
comes without labels.
``model.json`` is itself inside a checksum (``document_sha256``, over its whole content), so
swapped marker labels or an edited neutral face are detected too; the neutral face must be
finite and plausible. ``meta["audio_rate_hz"]`` is the sampling rate of the training speech
(speech at another rate is resampled to it, or refused when it lacks part of the band).
Loading checks every version and checksum: a changed byte in any file, or a component
swapped in from another model, is a :class:`ModelFormatError`. Format version 2 added the
plausibility bound; a version-1 model is refused with a message to retrain it (the bound is
fitted on the training frames, which a model file does not hold).

Public API
----------
TalkingFaceModel, train_model, synthesize, warp_to_model, SynthesisResult, METHODS, TRAJECTORIES
"""

from __future__ import annotations

import hashlib
import json
import logging
import warnings
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from talkface import __version__
from talkface.dbn import BackoffWarning, DBNConfig, PhoneDBNSet, fit_dbn
from talkface.dbn.adaptation import ADAPT_METHODS, adapt_features
from talkface.dbn.recognition import PhoneBigram
from talkface.errors import DataError, ModelFormatError, ParameterError
from talkface.features.normalise import FrontEnd
from talkface.features.optical import OpticalTransform
from talkface.parallel import open_pool
from talkface.signal import lowpass
from talkface.synthesis import inversion
from talkface.synthesis.baseline import PhoneRegression
from talkface.synthesis.plausibility import BoundReport, PlausibilityBound

log = logging.getLogger(__name__)

MODEL_FORMAT = "talkface-model"
MODEL_VERSION = 3  # 2: plausibility.npz; 3: model.json carries the SHA-256 of its content
METHODS = ("ihmm", "chmm", "phmm", "baseline", "baseline-aligned", "lsp-map")
TRAJECTORIES = ("spline", "posterior", "mlpg")
#: no coordinate of a neutral face lies this far (mm) from the head frame's origin
MAX_NEUTRAL_MM = 2000.0


@dataclass
class TalkingFaceModel:
    """The DBN set, the optical transform, the baseline and the face they describe."""

    dbn: PhoneDBNSet
    transform: OpticalTransform
    baseline: PhoneRegression
    labels: list[str]
    neutral: np.ndarray  # (M', 3) mm
    visual_deltas: bool = False
    meta: dict[str, Any] = field(default_factory=dict)
    bigram: PhoneBigram | None = None
    plausibility: PlausibilityBound | None = None
    front_end: FrontEnd = field(default_factory=FrontEnd)

    @property
    def phones(self) -> tuple[str, ...]:
        return tuple(self.dbn.phones)

    # -- persistence --------------------------------------------------------------------------
    def save(self, path: str | Path) -> Path:
        """Write the model folder atomically (a temporary folder swapped into place).

        An existing ``path`` is replaced only if it is a talkface model folder (its
        model.json says so) or empty; anything else (a corpus, a folder of notes, a file) is
        refused with a :class:`DataError` and left untouched.
        """
        from talkface.io import atomic_folder, atomic_output

        with atomic_folder(path, is_ours=is_model_folder, what="model folder") as tmp:
            self.dbn.save(tmp / "dbn.npz")
            self.transform.save(tmp / "optical.npz")
            self.baseline.save(tmp / "baseline.npz")
            components = ["dbn.npz", "optical.npz", "baseline.npz"]
            if self.plausibility is not None:
                self.plausibility.save(tmp / "plausibility.npz")
                components.append("plausibility.npz")
            doc = {
                "format": MODEL_FORMAT, "version": MODEL_VERSION, "talkface_version": __version__,
                "labels": list(self.labels), "neutral_mm": np.asarray(self.neutral).tolist(),
                "visual_deltas": bool(self.visual_deltas), "meta": self.meta,
                "phone_bigram": None if self.bigram is None else self.bigram.to_dict(),
                "front_end": self.front_end.to_dict(),
                "sha256": {n: _sha256(tmp / n) for n in components},
            }
            doc["document_sha256"] = model_document_digest(doc)
            with atomic_output(tmp / "model.json") as out:
                out.write_text(json.dumps(doc, indent=1), encoding="utf-8")
        return Path(path)

    @classmethod
    def load(cls, path: str | Path) -> TalkingFaceModel:
        path = Path(path)
        doc_path = path / "model.json"
        if not doc_path.is_file():
            raise ModelFormatError(path, "not a talkface model folder (no model.json)")
        try:
            doc = json.loads(doc_path.read_text(encoding="utf-8"))
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            raise ModelFormatError(doc_path, f"unreadable ({exc})") from None
        except OSError as exc:
            raise ModelFormatError(doc_path, f"unreadable ({exc.strerror})") from None
        if not isinstance(doc, dict) or doc.get("format") != MODEL_FORMAT:
            raise ModelFormatError(doc_path, "not a talkface model")
        if doc.get("version") == 1:
            raise ModelFormatError(doc_path, "model format version 1 has no plausibility bound "
                                             "on the synthesised face (added in version 2); "
                                             "retrain the model with this talkface")
        if doc.get("version") != MODEL_VERSION:
            raise ModelFormatError(doc_path, f"model format version {doc.get('version')} is not "
                                             f"supported (this talkface reads {MODEL_VERSION}); "
                                             "retrain the model")
        if doc.get("document_sha256") != model_document_digest(doc):
            raise ModelFormatError(doc_path, "checksum mismatch: model.json was modified or "
                                             "corrupted (labels, neutral face, meta)")
        digests = doc.get("sha256")
        required = {"dbn.npz", "optical.npz", "baseline.npz", "plausibility.npz"}
        if not isinstance(digests, dict) or set(digests) != required:
            raise ModelFormatError(doc_path, f"sha256 must list {', '.join(sorted(required))}")
        for name, digest in digests.items():
            if not (path / name).is_file():
                raise ModelFormatError(path / name, "component missing")
            if _sha256(path / name) != digest:
                raise ModelFormatError(path / name, "checksum mismatch: the file was modified, "
                                                    "corrupted or comes from another model")
        dbn = PhoneDBNSet.load(path / "dbn.npz")
        transform = OpticalTransform.load(path / "optical.npz")
        baseline = PhoneRegression.load(path / "baseline.npz")
        if "plausibility.npz" not in doc.get("sha256", {}):
            raise ModelFormatError(path / "plausibility.npz", "component missing")
        bound = PlausibilityBound.load(path / "plausibility.npz")
        try:
            neutral = np.asarray(doc["neutral_mm"], dtype=np.float64)
            labels = list(doc["labels"])
            visual_deltas = doc["visual_deltas"]
        except (KeyError, TypeError, ValueError) as exc:
            raise ModelFormatError(doc_path, f"neutral_mm, labels, visual_deltas: {exc}") from None
        meta = doc.get("meta", {})
        if not isinstance(visual_deltas, bool) or not isinstance(meta, dict):
            raise ModelFormatError(doc_path, "visual_deltas must be true/false and meta a table")
        rate = meta.get("audio_rate_hz")
        if rate is not None and (not isinstance(rate, int) or isinstance(rate, bool)
                                 or not 1000 <= rate <= 768_000):
            raise ModelFormatError(doc_path, f"meta.audio_rate_hz must be a sampling rate in "
                                             f"Hz; got {rate!r}")
        if (not all(isinstance(lab, str) and lab for lab in labels)
                or len(set(labels)) != len(labels)):
            raise ModelFormatError(doc_path, "labels must be distinct marker names")
        if (neutral.shape != (len(labels), 3) or transform.components_.shape[1] != 3 * len(labels)
                or bound.dim != 3 * len(labels)):
            raise ModelFormatError(path, "marker labels, neutral face and transform disagree")
        if not np.all(np.isfinite(neutral)) or np.abs(neutral).max() > MAX_NEUTRAL_MM:
            raise ModelFormatError(doc_path, f"neutral_mm holds NaN, infinite or implausible "
                                             f"values (beyond {MAX_NEUTRAL_MM:g} mm)")
        bigram = None
        if doc.get("phone_bigram") is not None:
            try:
                bigram = PhoneBigram.from_dict(doc["phone_bigram"])
            except (KeyError, TypeError, ValueError, AttributeError, ParameterError) as exc:
                raise ModelFormatError(doc_path, f"phone_bigram: {exc}") from None
            if set(bigram.phones) != set(dbn.phones):
                raise ModelFormatError(doc_path, "phone_bigram: not the DBN set's phones")
        front_end = FrontEnd.from_dict(doc.get("front_end"), doc_path)
        return cls(dbn, transform, baseline, labels, neutral, bool(visual_deltas),
                   dict(meta), bigram, bound, front_end)


def is_model_folder(path: Path) -> bool:
    """True if ``path`` is a folder that talkface train wrote (model.json of this format)."""
    from talkface.io import folder_is

    return folder_is(Path(path), "model.json", MODEL_FORMAT)


def model_document_digest(doc: dict) -> str:
    """SHA-256 of model.json's content except the digest itself (labels, neutral face, ...)."""
    body = {k: v for k, v in doc.items() if k != "document_sha256"}
    return hashlib.sha256(json.dumps(body, sort_keys=True, allow_nan=True).encode()).hexdigest()


def _sha256(p: Path) -> str:
    return hashlib.sha256(p.read_bytes()).hexdigest()


def visual_stream(vrpc: np.ndarray, deltas: bool) -> np.ndarray:
    """The DBN's visual observations: V_rpc, or [V_rpc, delta, delta-delta] for MLPG."""
    return inversion.apply_windows(vrpc) if deltas else vrpc


def train_model(
    features: Sequence[Any],
    config: DBNConfig | None = None,
    *,
    lms_seconds: float | None = 120.0,
    n_components: int | None = 20,
    variance: float | None = None,
    visual_deltas: bool = False,
    ridge: float = 1.0,
    front_end: FrontEnd | None = None,
    phone_set: Sequence[str] | None = None,
    n_jobs: int = 1,
    executor: Any | None = None,
    progress: bool = False,
) -> TalkingFaceModel:
    """Fit the optical transform, the DBN set and the baseline on training utterances.

    Parameters
    ----------
    features : sequence of UtteranceFeatures
        Training utterances only (nothing of a test utterance may reach any fitted part).
    config : DBNConfig
    lms_seconds : float or None
        Training speech used for W_lms (the paper: 2 minutes); None = all.
    n_components, variance
        PCA size: a fixed number (the paper: 20) or a variance fraction (the paper: 99 %).
    visual_deltas : bool
        Train the visual stream on [V_rpc, delta, delta-delta] (needed by MLPG).
    front_end : FrontEnd, optional
        Feature normalisation applied to every training utterance and recorded in the model,
        so synthesis applies the same one (:mod:`talkface.features.normalise`); default none.
    """
    if not features:
        raise ParameterError("no training utterances")
    config = DBNConfig() if config is None else config
    labels = list(features[0].labels)
    neutral = features[0].neutral
    for f in features:
        if list(f.labels) != labels:
            raise DataError(f.audio_path or f.id, "marker labels differ between utterances")
    front_end = FrontEnd() if front_end is None else front_end
    front_end.fit([f.lsp for f in features])
    lsp = [front_end.lsp(f.lsp) for f in features]
    vdisp = [f.vdisp for f in features]
    segs = [f.segments for f in features]
    transform = OpticalTransform(labels=labels).fit(
        lsp, vdisp, lms_seconds=lms_seconds, n_components=n_components if variance is None
        else None, variance=variance)
    visual = [visual_stream(transform.transform(a, v), visual_deltas)
              for a, v in zip(lsp, vdisp, strict=True)]
    # fit_dbn logs its back-off actions and also issues them as BackoffWarning; the record in
    # model.meta["backoff"] is what counts, so the warnings are not raised twice here.
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", BackoffWarning)
        dbn = fit_dbn([front_end.lpcc(f.lpcc) for f in features], visual, segs, config,
                      phone_set=phone_set, n_jobs=n_jobs, executor=executor, progress=progress)
    baseline = PhoneRegression(ridge=ridge).fit(lsp, vdisp, segs)
    bound = PlausibilityBound().fit(vdisp, [transform.transform(a, v)
                                            for a, v in zip(lsp, vdisp, strict=True)])
    meta = {"training_utterances": [f.id for f in features],
            "n_frames": int(sum(f.n_frames for f in features)),
            "lms_seconds": lms_seconds, "n_components": transform.n_components,
            "explained_variance_lms": transform.explained_variance_lms}
    bigram = PhoneBigram.from_sequences(dbn.phones, [[p for p, _, _ in s] for s in segs])
    return TalkingFaceModel(dbn, transform, baseline, labels, np.asarray(neutral), visual_deltas,
                            meta, bigram, bound, front_end)


def holdout_split(
    ids: Sequence[str], exclude: Sequence[str] = (), holdout: int = 0
) -> tuple[list[str], list[str]]:
    """Training and held-out utterance ids: the ``exclude`` ones and the last ``holdout``.

    ``ids`` in corpus order -> ``(train_ids, held_out)``, both in that order except that
    ``held_out`` lists ``exclude`` first.

    Raises
    ------
    ParameterError
        ``exclude`` names an id not in ``ids``, or ``holdout`` is not in [0, len(ids) - 1].
    """
    ids = list(ids)
    held = [i for i in exclude if i]
    unknown = sorted(set(held) - set(ids))
    if unknown:
        raise ParameterError(f"exclude names utterances not in the corpus: {', '.join(unknown)}")
    if holdout:
        if not 0 < holdout < len(ids):
            raise ParameterError(f"holdout must be between 1 and {len(ids) - 1}; got {holdout}")
        held += [i for i in ids[-holdout:] if i not in held]
    return [i for i in ids if i not in held], held


@dataclass
class CorpusTraining:
    """What :func:`train_from_corpus` did: the model, the split and the utterances it lost."""

    model: TalkingFaceModel
    train_ids: list[str]
    held_out: list[str]
    #: the training utterances that gave features and reached the model (before any
    #: voice-perturbed copies)
    used_ids: list[str] = field(default_factory=list)
    #: utterance id -> one-line reason, for training utterances whose features failed
    failures: dict[str, str] = field(default_factory=dict)

    @property
    def n_used(self) -> int:
        """Training utterances that reached the model (each counted once)."""
        return len(self.used_ids)


def train_from_corpus(
    corpus_root: str | Path,
    config: DBNConfig | None = None,
    *,
    exclude: Sequence[str] = (),
    holdout: int = 0,
    lms_seconds: float | None = 120.0,
    n_components: int | None = 20,
    variance: float | None = None,
    visual_deltas: bool = False,
    front_end: FrontEnd | None = None,
    perturb: int = 0,
    perturb_seed: int = 0,
    n_jobs: int = 1,
    scheduler: str | None = None,
    progress: bool = False,
    command: str | None = None,
) -> CorpusTraining:
    """Train a model on a corpus folder (``talkface train``): split, features, training and the
    model's provenance (corpus, held-out ids, marker roles, the neutral face, timing, command).

    The held-out utterances (:func:`holdout_split`) never reach the features of the training
    set.  ``model.meta`` gains ``corpus``, ``corpus_root``, ``held_out``, ``marker_roles``,
    ``neutral_face_mm`` (every marker's neutral in the model's marker frame: the face
    registration is fitted on it), ``recorded_neutral_mm``, ``train_seconds``,
    ``voice_perturbation`` and ``command``.  ``perturb`` adds that many voice-perturbed copies
    of each training utterance (:func:`talkface.features.perturb.perturbed_features`, seeded by
    ``perturb_seed``), interleaved so that W_lms's first minutes mix voices; ``front_end`` as
    in :func:`train_model`.  The features and the E-steps run on ``n_jobs`` local processes, or
    on the Dask cluster at ``scheduler`` (:func:`talkface.parallel.open_pool`); the model has
    the same bits either way.

    Raises
    ------
    DataError
        No training utterance gave features (each failure is in ``failures``).
    """
    import time

    from talkface.corpus import load_corpus
    from talkface.corpus.roles import MarkerRoles
    from talkface.features.optical import neutral_frame
    from talkface.features.perturb import TRAINING_GRID
    from talkface.features.pipeline import corpus_features

    corpus = load_corpus(corpus_root)
    train_ids, held = holdout_split([u.id for u in corpus.utterances], exclude, holdout)
    # a cluster serves both stages; local pools are opened by each stage itself
    pool = open_pool(scheduler=scheduler) if scheduler else None
    try:
        feats, failures, _ = corpus_features(corpus, ids=train_ids, n_jobs=n_jobs, pool=pool,
                                             progress=progress)
        if not feats:
            raise DataError(corpus.root, "no usable training utterance")
        t0 = time.perf_counter()
        train = list(feats.values())
        warp_alphas = None
        if perturb:  # voice-perturbed copies, interleaved so W_lms's first minutes mix voices
            from talkface.features.perturb import perturbed_features

            extra = perturbed_features(train, perturb, perturb_seed, n_jobs=n_jobs,
                                       audio={u.id: u.audio for u in corpus.utterances})
            if front_end is not None and front_end.warp == "ml":
                extra, warp_alphas = warp_normalised_copies(
                    train, extra, config, front_end, lms_seconds=lms_seconds,
                    n_components=None if variance else n_components, variance=variance,
                    visual_deltas=visual_deltas, phone_set=corpus.spec.inventory,
                    n_jobs=n_jobs, executor=pool)
            train = [g for i, f in enumerate(train)
                     for g in (f, *extra[i * perturb:(i + 1) * perturb])]
        model = train_model(train, config, lms_seconds=lms_seconds, front_end=front_end,
                            n_components=None if variance else n_components, variance=variance,
                            visual_deltas=visual_deltas, phone_set=corpus.spec.inventory,
                            n_jobs=n_jobs, executor=pool, progress=progress)
    finally:
        if pool is not None:
            pool.close()
    neutral = corpus.neutral()
    # corpus.toml may leave the labels to the C3D files
    markers = corpus.spec.markers if corpus.spec.markers is not None else list(neutral.labels)
    roles = dict(corpus.spec.roles, labels=markers)
    # every marker's neutral in the frame of the model's (the face registration is fitted on
    # it; a per-axis median of the take would depend on the lab's axes)
    neutral_face = neutral_frame(neutral.select(markers),
                                 MarkerRoles.from_mapping(roles, source=corpus.spec.root))
    from collections import Counter

    from talkface.audio import audio_rate

    rates = Counter(audio_rate(u.audio) for u in corpus.utterances if u.id in feats)
    model.meta["audio_rate_hz"] = rates.most_common(1)[0][0]  # speech is matched to it
    model.meta.update({"corpus": corpus.spec.name, "corpus_root": str(corpus.root),
                       "held_out": held, "marker_roles": roles,
                       "neutral_face_mm": neutral_face.round(6).tolist(),
                       "recorded_neutral_mm": np.nanmedian(
                           neutral.select(markers), axis=0).round(4).tolist(),
                       "train_seconds": round(time.perf_counter() - t0, 2),
                       "voice_perturbation": None if not perturb else {
                           "copies": perturb, "seed": perturb_seed, "grid": TRAINING_GRID}})
    if warp_alphas is not None:
        model.meta["warp_normalised"] = warp_alphas
    if command is not None:
        model.meta["command"] = command
    return CorpusTraining(model, train_ids, held, list(feats), dict(failures))


def warp_normalised_copies(originals: Sequence[Any], copies: Sequence[Any],
                           config: DBNConfig | None, front_end: FrontEnd, **train_kw: Any
                           ) -> tuple[list[Any], dict[str, float]]:
    """Voice-perturbed training copies warped to the talker's model (speaker-adaptive VTLN).

    A first model is trained on the ``originals`` alone (the corpus's own talker, with the
    front end's normalisations but no warp); each copy's LSP frequencies are then warped by
    the factor of maximum likelihood of its audio chain against that model and its phones
    (:func:`warp_to_model`), and its LPCC re-derived, so the final model sees every copy's
    vocal tract brought to the talker's. Returns the warped copies (ids kept) and
    ``{copy id: warp factor}``.
    """
    from dataclasses import replace

    first = train_model(list(originals), config,
                        front_end=FrontEnd(front_end.cmvn, front_end.lsp_mean), **train_kw)
    out, alphas = [], {}
    for g in copies:
        lpcc, lsp, choice = warp_to_model(first, g.lpcc, g.lsp, g.phones)
        out.append(replace(g, lpcc=lpcc, lsp=lsp))
        alphas[g.id] = choice.alpha
    log.info("warp-normalised %d voice-perturbed copies (factors %.3f-%.3f)", len(out),
             min(alphas.values(), default=1.0), max(alphas.values(), default=1.0))
    return out, alphas


@dataclass
class SynthesisResult:
    """Synthesised trajectories of one utterance.

    Attributes
    ----------
    vdisp : ndarray of shape (T, 3M)
    markers : ndarray of shape (T, M, 3) (mm, the model's neutral head frame)
    vrpc : ndarray of shape (T, K) or None (baselines)
    decode : DecodeResult or None
    bound : BoundReport or None
        What the plausibility bound did (None when it was not applied).
    warp : WarpChoice or None
        The LSP frequency warp chosen by maximum likelihood (None without ``warp="ml"``).
    """

    vdisp: np.ndarray
    markers: np.ndarray
    vrpc: np.ndarray | None
    decode: Any = None
    bound: BoundReport | None = None
    #: what the test-time fMLLR did (:class:`talkface.dbn.adaptation.AdaptationResult`), or
    #: None without ``adapt="fmllr"``
    adaptation: Any = None
    warp: Any = None


def synthesize(
    model: TalkingFaceModel,
    lpcc: np.ndarray,
    lsp: np.ndarray,
    phones: Sequence[str] | None = None,
    *,
    method: str = "dbn",
    trajectory: str = "spline",
    segments: Sequence[tuple[str, int, int]] | None = None,
    decoder: str = "viterbi",
    spline: str = inversion.DEFAULT_SPLINE,
    smooth_hz: float | None = None,
    bound: bool = True,
    adapt: str = "none",
    warp: str | None = None,
) -> SynthesisResult:
    """Speech features to marker trajectories.

    Parameters
    ----------
    lpcc : ndarray of shape (T, 15)
    lsp : ndarray of shape (T, 17)
    phones : sequence of str
        The utterance's phone sequence (from its labels); needed by every method but
        ``lsp-map`` and ``baseline`` with ``segments``.
    method : {"dbn", "baseline", "baseline-aligned", "lsp-map"}
        The model's DBN; the per-phone regression with the given true ``segments`` (the
        paper's baseline) or with boundaries from forced alignment; or W_lms alone.
    trajectory : {"spline", "posterior", "mlpg"}
        The paper's midpoint spline, the posterior mean, or MLPG (needs visual_deltas).
    decoder : {"viterbi", "causal"}
        Audio-only Viterbi (default) or the literal Eq. 12 causal decoder (spline only).
    spline : {"pchip", "natural"}
        The spline's interpolant through the knots: the monotone piecewise cubic (default;
        never leaves the interval of two neighbouring states' means) or the C2 natural cubic
        spline, which overshoots beside short segments
        (:func:`talkface.synthesis.inversion.interpolate_knots`).
    smooth_hz : float, optional
        Low-pass the displacements at this cut-off (zero phase; beyond the paper, see
        :func:`talkface.signal.lowpass`). None (default) is the paper's output.
    bound : bool
        Apply the model's plausibility bound (default; :mod:`talkface.synthesis.plausibility`):
        the DBN's V_rpc trajectory is held inside the training radius before Eq. 2, and the
        final displacements (after smoothing) inside the space of training faces, whatever
        the audio. False gives the unbounded output (for studying the bound itself).
    adapt : {"none", "fmllr"}
        ``"fmllr"``: test-time unsupervised constrained MLLR of the audio chain
        (:func:`talkface.dbn.adaptation.adapt_features`): the LPCC (T, 15), after the front
        end, go through the affine transform ``A x + b`` that makes them most likely under the
        audio chain's Gaussians given the first decode against ``phones``, a few passes, and
        everything that reads the audio chain (the decoders, the posteriors, the forced
        alignment of ``baseline-aligned``) reads the transformed LPCC. The LSPs of Eq. 2 and
        of the baseline are not transformed (the transform lives in the cepstral space; W_lms
        is a regression with no density to adapt against). ``lsp-map`` and ``baseline`` with
        ``segments`` do not read the audio chain and are unaffected. See docs/voices.md.
    warp : {"none", "ml"}, optional
        ``"ml"``: warp the LSP frequencies towards the model first (VTLN), by the factor of
        maximum likelihood of the audio chain against the sentence model of ``phones``
        (:func:`warp_to_model`); the LSP map, the baseline and the DBN all see the warped
        features. Default: the model's front end (``"ml"`` if it was trained
        warp-normalised, else ``"none"``). The warp comes first; the front end's
        normalisation and then ``adapt`` act on the warped features.
    """
    if adapt not in ADAPT_METHODS:
        raise ParameterError(f"adapt must be one of {', '.join(ADAPT_METHODS)}; got {adapt!r}")
    plaus = model.plausibility if bound else None
    if bound and plaus is None:
        raise ParameterError("this model has no plausibility bound; train it with train_model "
                             "or pass bound=False")
    choice = None
    if (model.front_end.warp if warp is None else warp) != "none":
        lpcc, lsp, choice = warp_to_model(model, lpcc, lsp, phones, segments=segments,
                                          warp=warp or model.front_end.warp)
    res = _synthesize(model, lpcc, lsp, phones, method=method, trajectory=trajectory,
                      segments=segments, decoder=decoder, spline=spline, plaus=plaus,
                      adapt=adapt)
    res.warp = choice
    if smooth_hz is None and plaus is None:
        return res
    vdisp = res.vdisp if smooth_hz is None else lowpass(res.vdisp, smooth_hz)
    report = None
    if plaus is not None:
        vdisp, report = plaus.enforce(vdisp)
        if report.touched:
            log.info("plausibility bound: %d of %d frames pulled towards the training faces, "
                     "%d slowed (largest distance %.2f radii)", report.pulled, report.n_frames,
                     report.rate_limited, report.max_distance)
    M = len(model.labels)
    return SynthesisResult(vdisp, model.neutral[None] + vdisp.reshape(len(vdisp), M, 3),
                           res.vrpc, res.decode, report, adaptation=res.adaptation,
                           warp=choice)


def warp_to_model(model: TalkingFaceModel, lpcc: np.ndarray, lsp: np.ndarray,
                  phones: Sequence[str] | None, *, segments=None, warp: str = "ml",
                  grid: Sequence[float] | None = None):
    """An utterance's features warped towards the model (VTLN, :mod:`talkface.features.warp`).

    ``(T, 15), (T, 17) -> (T, 15), (T, 17), WarpChoice``: the warp factor maximises
    ``log p(front_end(lpcc_alpha) | sentence model of phones) + log |J_alpha|`` (the forward
    log-likelihood of the audio chain, :meth:`PhoneDBNSet.log_likelihood`, and the warp's
    Jacobian on the modelled features) over ``grid`` (default
    :data:`~talkface.features.warp.WARP_GRID`); the returned features are unnormalised (the
    front end is applied after, as without a warp).
    """
    from talkface.features.warp import WARP_CHOICES, WARP_GRID, choose_warp, warped_features

    if warp not in WARP_CHOICES:
        raise ParameterError(f"warp: expected one of {', '.join(WARP_CHOICES)}, got {warp!r}")
    if phones is None and segments is not None:
        phones = [p for p, _, _ in segments]
    if phones is None:
        raise ParameterError("the frequency warp is chosen against the utterance's phones; "
                             "give them (or segments)")
    phones = list(phones)
    choice = choose_warp(lpcc, lsp, lambda z: model.dbn.log_likelihood(z, phones),
                         normalise=model.front_end.lpcc,
                         grid=WARP_GRID if grid is None else grid)
    log.info("frequency warp: alpha %.4f (log-likelihood %+.1f against no warp)", choice.alpha,
             float(choice.score.max() - choice.score[list(choice.grid).index(1.0)])
             if 1.0 in choice.grid else float("nan"))
    return (*warped_features(lpcc, lsp, choice.alpha), choice)


def _synthesize(model, lpcc, lsp, phones, *, method, trajectory, segments, decoder,
                spline, plaus=None, adapt="none") -> SynthesisResult:
    T = len(lpcc)
    lpcc, lsp = model.front_end.lpcc(lpcc), model.front_end.lsp(lsp)
    if len(lsp) != T:
        raise ParameterError(f"lpcc has {T} frames, lsp {len(lsp)}")
    adaptation = None
    reads_audio_chain = method == "dbn" or method == "baseline-aligned" or (
        method == "baseline" and segments is None)
    if adapt == "fmllr" and reads_audio_chain and phones is not None:
        adaptation = adapt_features(model.dbn, lpcc, list(phones))
        lpcc = adaptation.features
    res = _synthesize_normalised(model, lpcc, lsp, phones, method=method,
                                 trajectory=trajectory, segments=segments, decoder=decoder,
                                 spline=spline, plaus=plaus)
    res.adaptation = adaptation
    return res


def _synthesize_normalised(model, lpcc, lsp, phones, *, method, trajectory, segments,
                           decoder, spline, plaus=None) -> SynthesisResult:
    T = len(lpcc)
    if method == "lsp-map":
        vrpc = np.zeros((T, model.transform.n_components))
        return _result(model, lsp, vrpc, None, plaus)
    if method in ("baseline", "baseline-aligned"):
        if method == "baseline-aligned" or segments is None:
            if phones is None:
                raise ParameterError("the baseline needs segments or a phone sequence")
            segments = model.dbn.forced_align(lpcc, list(phones))
        vdisp = model.baseline.predict(lsp, segments)
        M = len(model.labels)
        return SynthesisResult(vdisp, model.neutral[None] + vdisp.reshape(T, M, 3), None, None)
    if method != "dbn":
        raise ParameterError(f"method must be dbn, baseline, baseline-aligned or lsp-map; "
                             f"got {method!r}")
    if phones is None:
        raise ParameterError("DBN synthesis needs the utterance's phone sequence")
    K = model.transform.n_components
    dbn = model.dbn
    if trajectory == "spline":
        dec = (dbn.decode_audio_only(lpcc, phones) if decoder == "viterbi"
               else dbn.decode_causal(lpcc, phones))
        pid = dbn.phone_ids(phones)[dec.phone_index]
        state_means = dbn.means_v[pid, dec.visual_state][:, :K]
        vrpc = inversion.midpoint_spline(dec, state_means, kind=spline)
        return _result(model, lsp, vrpc, dec, plaus)
    post = dbn.posteriors(lpcc, phones)
    if trajectory == "posterior":
        return _result(model, lsp, post.visual_mean_trajectory()[:, :K], None, plaus)
    if trajectory == "mlpg":
        if not model.visual_deltas:
            raise ParameterError("MLPG needs a model trained with visual deltas "
                                 "(talkface train --visual-deltas)")
        pid = dbn.phone_ids(phones)[post.phone_index]
        state_vars = dbn.vars_v[pid, post.visual_state]
        mean, prec = inversion.posterior_stats(post.gamma, post.visual_means, state_vars)
        return _result(model, lsp, inversion.mlpg(mean, prec), None, plaus)
    raise ParameterError(f"trajectory must be one of {', '.join(TRAJECTORIES)}; "
                         f"got {trajectory!r}")


def _result(model: TalkingFaceModel, lsp: np.ndarray, vrpc: np.ndarray, dec,
            plaus: PlausibilityBound | None = None) -> SynthesisResult:
    if plaus is not None:
        vrpc = plaus.bound_vrpc(vrpc)
    vdisp, markers = inversion.markers_from_vrpc(model.transform, lsp, vrpc, model.neutral)
    return SynthesisResult(vdisp, markers, vrpc, dec)
