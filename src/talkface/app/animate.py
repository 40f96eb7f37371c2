"""Speech in, talking face out: the whole synthesis chain for one utterance.

audio -> LPCC/LSP (120 Hz) -> audio-only DBN decoding with the utterance's phone labels (see
:func:`phone_source` for where they come from: a label file, the words aligned by pocketsphinx,
English phones recognised by pocketsphinx, or the model's own phone loop) ->
trajectory -> Eq. 2 -> markers -> the face: by default the ARKit-52 blendshape face posed by
weights solved from the markers (``--deform rbf``: the paper's RBF deformation of the mesh,
surface-distance kernel, teeth and tongue riding on the jaw) -> MP4 with the speech;
optionally markers as C3D / CSV and the mesh animation as glTF (.glb).

Public API
----------
phones_from_labels, phone_source, animate_file, AnimateResult, DeformedFace, BlendshapeFrames,
choose_deform, PHONE_SOURCES, DEFAULT_ADAPT, DEFAULT_WARP
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from talkface.corpus.formats import Segment, read_c3d, read_labels
from talkface.errors import DataError, ParameterError
from talkface.features.phones import SILENCE_LABELS, map_segments, read_phone_map  # noqa: F401
from talkface.signal import FRAME_RATE

log = logging.getLogger(__name__)

LABEL_TOLERANCE_S = 0.010
#: Where speech without labels gets its phones (``--phones``); see :func:`phone_source`.
PHONE_SOURCES = ("auto", "pocketsphinx", "loop")
#: ``--adapt``: no test-time fMLLR by default. Alone it was selected (bench/voices.py:
#: robustness 0.901 -> 0.937), but on top of the default warp it adds nothing measurable to
#: the re-voiced r (-0.003, p = 0.19) and costs the talker's own voice 0.010 (docs/voices.md)
DEFAULT_ADAPT = "none"
#: ``--warp``: the LSP frequency warp of maximum likelihood (VTLN) by default, before any
#: fMLLR (selected by bench/voices.py: robustness 0.901 -> 0.937; docs/voices.md)
DEFAULT_WARP = "ml"


@dataclass
class AnimateResult:
    markers: np.ndarray            # (T, M, 3) mm, model head frame
    labels: list[str]
    segments: list[tuple[str, int, int]]
    warnings: list[str] = field(default_factory=list)
    outputs: list[Path] = field(default_factory=list)
    labels_from: str = ""          # the label file, "aligned", "pocketsphinx" or "recognised"
    phone_map_used: str = ""       # the shipped map applied to the labels (ARPAbet, IPA) or ""
    deform: str = ""               # the face that moved: "blendshape" or "rbf"
    #: (T, 52) ARKit blendshape weights at 120 Hz (names: blendshapes.ARKIT_NAMES), when the
    #: blendshape face was posed or the ARKit exports written; else None
    weights: np.ndarray | None = None
    #: the posed face as a lazy frame source (``len()``, ``[index_array] -> (n, V, 3)`` mm) and
    #: the face driven by ``--compare``'s recording; None without video / glb output
    frames: object = None
    compare_frames: object = None
    #: the LSP frequency warp factor chosen by maximum likelihood (``warp="ml"``), else None
    warp_alpha: float | None = None


def phones_from_labels(path: str | Path, model_phones, *, n_frames: int, duration: float,
                       phone_map: dict[str, str] | None = None, tier: str | None = None,
                       frame_rate: float = FRAME_RATE) -> list[tuple[str, int, int]]:
    """Read a label file and map it onto the model's phone set (frame segments).

    Silence labels (empty, sil, sp, pau, ...) become the model's silence phone; other labels go
    through ``phone_map`` and, when they are not model phones, the shipped ARPAbet or IPA map
    (:func:`talkface.features.phones.map_segments`); labels none of them covers are an error
    that lists all of them and says how to map them.
    """
    return _framed(_read_mapped(path, model_phones, duration, phone_map, tier)[0], n_frames,
                   frame_rate)


def _read_mapped(path, model_phones, duration, phone_map, tier=None):
    segs = read_labels(path, tier=tier)
    if segs[-1].end > duration + LABEL_TOLERANCE_S:
        raise DataError(path, f"labels run past the audio ({segs[-1].end:.3f} s > "
                              f"{duration:.3f} s)")
    segs = [Segment(s.label, s.start, min(s.end, duration)) for s in segs]
    return map_segments(segs, model_phones, user_map=phone_map, source=path)


def _framed(segs, n_frames: int, frame_rate: float = FRAME_RATE) -> list[tuple[str, int, int]]:
    from talkface.features.pipeline import frame_segments

    return frame_segments(segs, n_frames, frame_rate)


class DeformedFace:
    """The face model deformed on demand by key-point trajectories (a lazy frame source).

    ``len()`` is the number of frames T; ``face[index_array]`` deforms just those frames,
    (n, V, 3) mm (Eq. 3-5 are per frame). See :func:`talkface.synthesis.mesh.deform_face`.
    The surface distances are computed on the first frame asked for (or taken from ``share``,
    another source on the same rig), so a source nobody reads costs nothing.
    """

    def __init__(self, mesh, rig, keys_neutral: np.ndarray, keys: np.ndarray,
                 distances=None, share: DeformedFace | None = None) -> None:
        self.mesh, self.rig, self.distances, self.share = mesh, rig, distances, share
        self.keys_neutral, self.keys = keys_neutral, keys

    def __len__(self) -> int:
        return len(self.keys)

    def surface_distances(self):
        if self.distances is None:
            from talkface.synthesis.mesh import skin_distances

            self.distances = (self.share.surface_distances() if self.share is not None
                              else skin_distances(self.mesh, self.rig))
        return self.distances

    def __getitem__(self, index) -> np.ndarray:
        from talkface.synthesis.mesh import deform_face

        index = np.atleast_1d(np.asarray(index, dtype=np.int64))
        return deform_face(self.mesh, self.rig, self.keys_neutral, self.keys[index],
                           distances=self.surface_distances())


class BlendshapeFrames:
    """The blendshape face posed by solved weights (a lazy frame source like DeformedFace).

    ``face[index_array]`` gives (n, V, 3) mm from ``weights[index_array]`` (T, 52); see
    :class:`talkface.synthesis.blendshapes.BlendshapeFace`.
    """

    def __init__(self, face, weights: np.ndarray) -> None:
        self.face, self.weights = face, weights

    def __len__(self) -> int:
        return len(self.weights)

    def __getitem__(self, index) -> np.ndarray:
        index = np.atleast_1d(np.asarray(index, dtype=np.int64))
        return self.face.vertices(self.weights[index])


DEFORMS = ("blendshape", "rbf")


def choose_deform(deform: str | None, face_mesh) -> str:
    """The face to pose: the blendshape face unless asked otherwise or a mesh of the user's own
    (which has no blendshapes) is given."""
    if deform is None:
        return "rbf" if face_mesh is not None else "blendshape"
    if deform not in DEFORMS:
        raise ParameterError(f"deform: expected one of {', '.join(DEFORMS)}, got {deform!r}")
    if deform == "blendshape" and face_mesh is not None:
        raise ParameterError("the blendshape face exists for the built-in mesh only; give "
                             "--deform rbf with --mesh")
    return deform


def recognize_loop(model, lpcc: np.ndarray, adapt: str = "none") -> list[tuple[str, int, int]]:
    """Phone segments of an utterance from its audio alone (the model's phone loop).

    ``adapt="fmllr"``: the phones recognised first give the fMLLR transform of the LPCC
    (:func:`talkface.dbn.adaptation.adapt_features`), and the phones are recognised again from
    the transformed LPCC.
    """
    from talkface.dbn.recognition import recognize_phones

    if model.bigram is None:
        log.warning("the model has no phone bigram (trained before talkface 0.2?): recognising "
                    "with a uniform phone loop")
    features = model.front_end.lpcc(lpcc)
    segments, _ = recognize_phones(model.dbn, features, model.bigram)
    if adapt == "fmllr":
        from talkface.dbn.adaptation import adapt_features

        adapted = adapt_features(model.dbn, features, [p for p, _, _ in segments])
        segments, _ = recognize_phones(model.dbn, adapted.features, model.bigram)
    return segments


def phone_source(model, y: np.ndarray, sr: int, lpcc: np.ndarray, *, audio_path: Path,
                 labels_path: str | Path | None = None, text: str | None = None,
                 text_source: str | Path = "--text", recognize: bool = False,
                 phones: str = "auto", language: str = "en",
                 phone_map: dict[str, str] | None = None, adapt: str = "none"
                 ) -> tuple[list[tuple[str, int, int]], str, str]:
    """The utterance's phone segments in the model's phone set, and where they came from.

    In order: the label file given; the transcript ``text`` force-aligned by pocketsphinx
    through the CMU dictionary; a label file beside the audio (``NAME.TextGrid``/``.lab``);
    else recognised from the audio (also with ``recognize=True``, which ignores label files):
    ``phones="pocketsphinx"`` (English, speaker-independent), ``"loop"`` (the model's phone
    loop, which knows the voices it was trained on), or ``"auto"``: pocketsphinx when the
    speech is English (``language``) and the model's phones cover the ARPAbet map's, else the
    loop. Labels in ARPAbet or IPA are mapped with the shipped maps. Returns ``(segments
    (phone, start, end_exclusive) in 120 Hz frames, "path" | "aligned" | "pocketsphinx" |
    "recognised", shipped map used)``. ``adapt`` is passed to :func:`recognize_loop`.
    """
    from talkface.features.phones import PhoneMap, align_english, recognize_english

    if phones not in PHONE_SOURCES:
        raise ParameterError(f"phones: expected one of {', '.join(PHONE_SOURCES)}, got {phones!r}")
    if labels_path is not None and text is not None:
        raise ParameterError("give phone labels or a transcript, not both")
    T, duration = len(lpcc), len(y) / sr
    if labels_path is None and text is None and not recognize:
        labels_path = find_labels(audio_path)
    if labels_path is not None and not recognize:
        segs, used = _read_mapped(labels_path, model.phones, duration, phone_map)
        return _framed(segs, T), str(labels_path), used
    english = language.lower().split("-")[0].split("_")[0] == "en"
    sphinx_fits = PhoneMap.arpabet().targets() <= set(model.phones)
    if text is not None:
        if not sphinx_fits:
            raise ParameterError("forced alignment gives ARPAbet phones, which the shipped map "
                                 "cannot put onto this model's phone set")
        segs = align_english(y, sr, text, source=text_source)
        how = "aligned"
    elif phones == "pocketsphinx" or (phones == "auto" and english and sphinx_fits):
        if not sphinx_fits:
            raise ParameterError("pocketsphinx gives ARPAbet phones, which the shipped map "
                                 "cannot put onto this model's phone set; use --phones loop")
        segs = recognize_english(y, sr)
        how = "pocketsphinx"
    else:
        return recognize_loop(model, lpcc, adapt), "recognised", ""
    mapped, used = map_segments(segs, model.phones, user_map=phone_map,
                                maps=[PhoneMap.arpabet()], source=text_source
                                if text is not None else audio_path)
    return _framed(mapped, T), how, used


def find_labels(audio: Path) -> Path | None:
    for suffix in (".TextGrid", ".lab", ".textgrid"):
        p = audio.with_suffix(suffix)
        if p.is_file():
            return p
    return None


def animate_outputs(video=None, markers_c3d=None, markers_csv=None, glb=None, arkit_csv=None,
                    *, names: dict[str, str] | None = None) -> dict:
    """The outputs of :func:`animate_file` as :func:`talkface.io.check_outputs` takes them:
    ``{name: (path, suffixes, recogniser of talkface's own files)}``, named by the parameter
    or by ``names`` (the CLI's options)."""
    from talkface.corpus.formats import is_talkface_c3d
    from talkface.synthesis.export import (
        is_talkface_arkit_csv,
        is_talkface_glb,
        is_talkface_markers_csv,
    )

    def is_talkface_mp4(path: Path) -> bool:  # the renderer's package is imported only here
        from talkface.synthesis.render.media import is_talkface_mp4

        return is_talkface_mp4(path)

    specs = {"video": (video, (".mp4",), is_talkface_mp4),
             "markers_c3d": (markers_c3d, (".c3d",), is_talkface_c3d),
             "markers_csv": (markers_csv, (".csv",), is_talkface_markers_csv),
             "glb": (glb, (".glb",), is_talkface_glb),
             "arkit_csv": (arkit_csv, (".csv",), is_talkface_arkit_csv)}
    return {(names or {}).get(k, k): v for k, v in specs.items()}


def animate_file(
    model,
    audio_path: str | Path,
    *,
    labels_path: str | Path | None = None,
    video: str | Path | None = None,
    markers_c3d: str | Path | None = None,
    markers_csv: str | Path | None = None,
    glb: str | Path | None = None,
    compare_c3d: str | Path | None = None,
    method: str = "dbn",
    trajectory: str = "spline",
    phone_map: dict[str, str] | None = None,
    size: int = 512,
    backend: str = "auto",
    recognize: bool = False,
    phones: str = "auto",
    language: str = "en",
    text: str | None = None,
    text_source: str | Path = "--text",
    smooth_hz: float | None = None,
    face_mesh: str | Path | None = None,
    face_rig: str | Path | None = None,
    marker_map: dict[str, str | None] | None = None,
    marker_map_source: str | Path | None = None,
    arkit_csv: str | Path | None = None,
    arkit_rate: float = 60.0,
    deform: str | None = None,
    adapt: str = DEFAULT_ADAPT,
    warp: str | None = DEFAULT_WARP,
    overwrite: bool = False,
) -> AnimateResult:
    """Animate one speech file with a trained :class:`~talkface.model.TalkingFaceModel`.

    Phone labels come from ``labels_path``, the transcript ``text`` (force-aligned), a label
    file beside the audio with the same name, else (or with ``recognize=True``) from a phone
    recogniser chosen by ``phones`` and ``language`` (:func:`phone_source`). ``smooth_hz``
    low-pass filters the synthesised displacements (see ``talkface.model.synthesize``).
    ``face_mesh`` / ``face_rig`` replace the built-in face (``data/face/face_mesh.npz``) and
    its marker correspondences (``markers.json``); markers the rig does not place are left
    out of the deformation with a warning (at least three must be placed). ``marker_map``
    (marker -> face point, None for "not on the face"; read from ``marker_map_source``)
    replaces the model's own (corpus.toml ``[markers.face]``); see :func:`drive_face`.
    ``arkit_csv`` writes the ARKit-52 weights solved from the markers as a Live Link Face CSV
    at ``arkit_rate`` fps; with the built-in face the ``glb`` carries the 52 ARKit-named
    morph targets and their weights (docs/exports.md), with another mesh its PCA targets.
    ``deform`` picks the face: ``"blendshape"`` (the default with the built-in mesh: the
    ARKit-52 rig posed by weights solved from the markers, :mod:`talkface.synthesis.blendshapes`,
    and held back where the pose would break, :func:`talkface.synthesis.facecheck.hold_unbroken`;
    the weights are in ``AnimateResult.weights``) or ``"rbf"`` (the paper's Eq. 3-5; the
    default with ``face_mesh``). ``adapt="fmllr"`` adapts the audio chain to the speaker on
    the input itself (``talkface.model.synthesize``; with the phone loop, the phones are
    recognised again from the adapted LPCC, :func:`recognize_loop`); ``"none"`` (the
    default, :data:`DEFAULT_ADAPT`) is the unadapted chain.
    ``warp``: ``"ml"`` (the default, :data:`DEFAULT_WARP`) first warps the LSP frequencies
    towards the model by the factor of maximum likelihood against the utterance's phones
    (VTLN, :func:`talkface.model.warp_to_model`; the factor is in
    ``AnimateResult.warp_alpha``; the phone loop recognises from the unwarped LPCC), and
    fMLLR, when on, adapts the warped LPCC; ``"none"`` does not warp, None follows the
    model's front end.
    An output file that exists is replaced only if talkface wrote it (recognised from the
    file: :func:`animate_outputs`) or with ``overwrite``; anything else is refused before any
    work starts.
    """
    from talkface.audio import check_audio_quality, load_audio, match_model_rate
    from talkface.features.acoustic import acoustic_features, default_n_frames
    from talkface.io import check_outputs
    from talkface.model import synthesize

    deform = choose_deform(deform, face_mesh)
    audio_path = Path(audio_path)
    check_outputs(animate_outputs(video, markers_c3d, markers_csv, glb, arkit_csv),
                  inputs=[audio_path, labels_path, compare_c3d, face_mesh, face_rig,
                          marker_map_source], overwrite=overwrite)
    y, sr = load_audio(audio_path)
    warnings = check_audio_quality(y, sr, audio_path)
    y, sr, notice = match_model_rate(y, sr, model.meta.get("audio_rate_hz"), audio_path)
    warnings += [notice] if notice else []
    T = default_n_frames(len(y), sr)
    ac = acoustic_features(y, sr, n_frames=T)
    segments, labels_from, map_used = phone_source(
        model, y, sr, ac["lpcc"], audio_path=audio_path, labels_path=labels_path, text=text,
        text_source=text_source, recognize=recognize, phones=phones, language=language,
        phone_map=phone_map, adapt=adapt)
    phone_seq = [p for p, _, _ in segments]
    kw: dict = {"method": method}
    if method == "dbn":
        kw["trajectory"] = trajectory
    elif method == "baseline":
        kw["segments"] = segments
    res = synthesize(model, ac["lpcc"], ac["lsp"], phone_seq, smooth_hz=smooth_hz,
                     adapt=adapt, warp=warp, **kw)
    if res.bound is not None and res.bound.touched:
        warnings.append(f"{audio_path}: the face left the range of the training faces in "
                        f"{res.bound.touched} of {res.bound.n_frames} frames and was held "
                        "inside it (speech unlike the model's training voice, or not speech; "
                        "docs/voices.md)")
    out = AnimateResult(res.markers, list(model.labels), segments, warnings,
                        labels_from=labels_from, phone_map_used=map_used,
                        warp_alpha=None if res.warp is None else res.warp.alpha)
    # every input (the recording to compare, the mesh, the rig) is read before the first write
    rec = recorded_markers(model, compare_c3d) if compare_c3d is not None else None
    if video is None and glb is None and arkit_csv is None:
        _write_marker_files(out, res.markers, model.labels, markers_c3d, markers_csv)
        return out
    from talkface.synthesis.mesh import load_face_mesh, load_face_rig

    mesh = load_face_mesh(face_mesh)
    rig = load_face_rig(face_rig, n_vertices=len(mesh.vertices))
    face = drive_face(model, rig, mesh, marker_map=marker_map, map_source=marker_map_source,
                      rig_source=face_rig)
    out.warnings.extend(face.warnings)
    keys0, keys = face.keypoints(res.markers)
    rec_keys = face.keypoints(rec)[1] if rec is not None else None
    _write_marker_files(out, res.markers, model.labels, markers_c3d, markers_csv)
    out.deform = deform
    arkit = None  # (the blendshape face, its weights (T, 52)): posed, and the ARKit exports
    if deform == "blendshape" or arkit_csv is not None or glb is not None:
        arkit = arkit_weights(face, keys0, keys, warnings=out.warnings, source=audio_path)
        if arkit is not None:
            out.weights = arkit[1]
    if arkit_csv is not None:
        from talkface.synthesis.export import write_arkit_csv

        if arkit is None:
            raise DataError(face_mesh, "this face mesh has no ARKit blendshapes; --arkit "
                                       "needs the built-in face")
        out.outputs.append(write_arkit_csv(arkit_csv, arkit[0].names, arkit[1],
                                           out_rate=arkit_rate))
    compare = None
    if deform == "blendshape":
        frames = BlendshapeFrames(*arkit)
        if rec_keys is not None:
            compare = BlendshapeFrames(*arkit_weights(face, keys0, rec_keys))
    else:
        frames = DeformedFace(mesh, face.rig, keys0, keys)
        if rec_keys is not None:  # the recording shares the synthesis's surface distances
            compare = DeformedFace(mesh, face.rig, keys0, rec_keys, share=frames)
    out.frames, out.compare_frames = frames, compare
    if video is None and (glb is None or arkit is not None):
        if glb is not None:
            out.outputs.append(_write_arkit_glb(glb, *arkit))
        return out
    # the outputs fetch only the frames they show (the video's 30 fps, the glb's keys) and in
    # blocks, so long speech never holds every deformed frame in memory
    if glb is not None and arkit is not None:
        out.outputs.append(_write_arkit_glb(glb, *arkit))
    elif glb is not None:
        from talkface.synthesis.export import write_glb
        from talkface.synthesis.render import vertex_colours

        write_glb(glb, frames, mesh.faces, neutral=mesh.vertices,
                  colours=vertex_colours(mesh.vertices, mesh.part))
        out.outputs.append(Path(glb))
    if video is not None:
        from talkface.synthesis.render import render_video

        render_video(video, frames, mesh.faces, audio_samples=y, audio_rate=sr,
                     neutral=mesh.vertices, compare=compare, size=size, backend=backend,
                     part=mesh.part)
        out.outputs.append(Path(video))
    return out


def arkit_weights(face: FaceDrive, keys0: np.ndarray, keys: np.ndarray, *,
                  warnings: list[str] | None = None, source: str | Path = ""):
    """The ARKit-52 weights (T, 52) that put the blendshape face's marker points on the key
    points (:func:`talkface.synthesis.blendshapes.solve_weights`), held back where the pose
    would break (:func:`talkface.synthesis.facecheck.hold_unbroken`; a line is added to
    ``warnings`` when it acted), with the face; None when the face mesh is not the built-in
    one (the blendshapes are made for that mesh only)."""
    from talkface.synthesis.blendshapes import load_blendshape_face, solve_weights
    from talkface.synthesis.facecheck import face_regions, hold_unbroken
    from talkface.synthesis.mesh import load_face_mesh, load_face_rig

    builtin = load_face_mesh()
    if not (np.array_equal(face.mesh.vertices, builtin.vertices)
            and np.array_equal(face.mesh.faces, builtin.faces)):
        return None
    bface = load_blendshape_face(mesh=face.mesh)
    weights = solve_weights(bface.marker_basis(face.rig), keys - keys0[None],
                            names=bface.names)
    # the checks' regions come from the built-in face's own landmarks, whatever the rig
    weights, alpha = hold_unbroken(bface, weights, face_regions(bface.mesh, load_face_rig()))
    if warnings is not None and (alpha < 1).any():
        warnings.append(f"{source}: the blendshape face would have broken in "
                        f"{int((alpha < 1).sum())} of {len(alpha)} frames and was held back "
                        f"there (down to {alpha.min():.2f} of the pose; docs/face.md)")
    return bface, weights


def _write_arkit_glb(path, bface, weights) -> Path:
    from talkface.synthesis.export import write_blendshape_glb
    from talkface.synthesis.render import vertex_colours

    mesh = bface.mesh
    write_blendshape_glb(path, mesh.vertices, mesh.faces, bface.deltas, weights, bface.names,
                         colours=vertex_colours(mesh.vertices, mesh.part))
    return Path(path)


@dataclass
class FaceDrive:
    """How the model's markers drive the face: which markers, which points, the registration.

    ``index`` are the positions of the driving markers among the model's (M,), ``rig`` the
    face rig restricted to their points in that order, with the registration fitted from the
    model's neutral face (:func:`talkface.synthesis.registration.register_neutral`).
    """

    index: list[int]
    points: list[str]
    rig: object
    mesh: object
    neutral: np.ndarray            # (N, 3) the driving markers' neutral, model frame
    warnings: list[str] = field(default_factory=list)

    def keypoints(self, markers: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Model markers (T, M, 3) -> key points v(0) (N, 3) and v(t) (T, N, 3), mesh mm."""
        from talkface.synthesis.mesh import markers_to_keypoints

        return markers_to_keypoints(np.asarray(markers)[:, self.index], self.points,
                                    self.neutral, self.rig, self.mesh)


def model_neutral_face(model) -> tuple[list[str], np.ndarray]:
    """Every marker of the model's corpus on the neutral face, in the model's marker frame.

    The model keeps the cleaned neutral of its speech markers only; the head-reference, nose
    and eyebrow markers (bony places a registration is best fitted on) are in
    ``meta["neutral_face_mm"]`` (the same neutral, all markers). A model trained before that
    has the corpus's recorded neutral (``meta["recorded_neutral_mm"]``, a per-axis median of
    the take), brought into the model's frame by the similarity that fits its speech markers
    onto the model's. Returns labels and (N, 3) mm.
    """
    from talkface.geometry import fit_similarity

    labels, neutral = list(model.labels), np.asarray(model.neutral, dtype=np.float64)
    roles = model.meta.get("marker_roles") or {}
    raw_labels = roles.get("labels")
    face = model.meta.get("neutral_face_mm")  # written by talkface train (newer models)
    if (face is not None and raw_labels and np.shape(face) == (len(raw_labels), 3)
            and set(labels) <= set(raw_labels)):
        return list(raw_labels), np.asarray(face, dtype=np.float64)
    raw = model.meta.get("recorded_neutral_mm")
    if raw is None or not raw_labels or np.shape(raw) != (len(raw_labels), 3):
        return labels, neutral
    raw = np.asarray(raw, dtype=np.float64)
    common = [lab for lab in labels if lab in raw_labels]
    extra = [i for i, lab in enumerate(raw_labels)
             if lab not in labels and np.isfinite(raw[i]).all()]
    if len(common) < 3 or not extra:
        return labels, neutral
    s, r, t = fit_similarity(raw[[raw_labels.index(lab) for lab in common]],
                             neutral[[labels.index(lab) for lab in common]])
    return (labels + [raw_labels[i] for i in extra],
            np.vstack([neutral, s * raw[extra] @ r.T + t]))


def drive_face(model, rig, mesh, *, marker_map: dict[str, str | None] | None = None,
               map_source: str | Path | None = None,
               rig_source: str | Path | None = None) -> FaceDrive:
    """Map the model's markers onto the face rig and register the model's frame to the mesh.

    The marker map is ``marker_map`` (``--marker-map``), else the model's corpus.toml
    ``[markers.face]``, else each marker drives the point of its own name. The lab axes are
    the corpus's ``[markers] axes``. The registration is fitted on the model's own neutral
    face (:func:`model_neutral_face`), so it follows the corpus's lab frame.
    """
    from talkface.synthesis.registration import map_markers, register_neutral

    roles = model.meta.get("marker_roles") or {}
    if marker_map is None and roles.get("face"):
        marker_map = {str(k): (None if v == "-" else str(v)) for k, v in roles["face"].items()}
        map_source = map_source or "the model's corpus.toml [markers.face]"
    all_labels, all_neutral = model_neutral_face(model)
    index, points, unmapped = map_markers(model.labels, rig.names, marker_map,
                                          known=all_labels, source=map_source)
    if len(index) < 3:
        raise DataError(rig_source or "data/face/markers.json",
                        f"only {len(index)} of the model's markers ({', '.join(model.labels)})"
                        " have a place on the face mesh; name the face point of each with "
                        "--marker-map FILE or corpus.toml [markers.face], or give --rig FILE "
                        "with their correspondences (docs/face.md)")
    warnings = []
    if unmapped:
        warnings.append(f"markers without a place on the face mesh do not move it: "
                        f"{', '.join(unmapped)} (name their face points with --marker-map "
                        "FILE, or give --rig FILE to place them)")
    reg_index, reg_points, _ = map_markers(all_labels, rig.names, marker_map,
                                           known=all_labels, source=map_source)
    registered = register_neutral(all_neutral[reg_index], reg_points, rig, mesh,
                                  axes=roles.get("axes"), source=map_source)
    neutral = np.asarray(model.neutral, dtype=np.float64)[index]
    return FaceDrive(index, points, registered.select(points), mesh, neutral, warnings)


def _write_marker_files(out: AnimateResult, markers: np.ndarray, labels: list[str],
                        markers_c3d: str | Path | None, markers_csv: str | Path | None) -> None:
    if markers_c3d is not None:
        from talkface.synthesis.export import write_markers_c3d

        out.outputs.append(write_markers_c3d(markers_c3d, markers, labels))
    if markers_csv is not None:
        from talkface.synthesis.export import write_markers_csv

        out.outputs.append(write_markers_csv(markers_csv, markers, labels))


def recorded_markers(model, path: str | Path) -> np.ndarray:
    """A recorded C3D cleaned like the training data, in the model's frame: (T, M', 3)."""
    from talkface.corpus.roles import MarkerRoles
    from talkface.features.optical import clean_markers

    roles_doc = model.meta.get("marker_roles")
    raw_neutral = model.meta.get("recorded_neutral_mm")
    if not roles_doc or raw_neutral is None:
        raise ParameterError("this model does not record its corpus's marker roles; retrain it "
                             "to use --compare")
    roles = MarkerRoles.from_mapping(roles_doc, source=path)
    m = read_c3d(path)
    missing = [lab for lab in roles.labels if lab not in m.labels]
    if missing:
        raise DataError(path, f"markers missing from the file: {', '.join(missing)}")
    clean = clean_markers(m.select(list(roles.labels)), np.asarray(raw_neutral), roles,
                          source=path)
    if list(clean.labels) != list(model.labels):
        raise DataError(path, "its markers do not match the model's")
    # the cleaned neutral of this take and the model's neutral are the same face
    return clean.markers - clean.neutral + model.neutral
