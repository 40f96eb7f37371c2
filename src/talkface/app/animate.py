"""Speech in, talking face out: the whole synthesis chain for one utterance.

audio -> LPCC/LSP (120 Hz) -> audio-only DBN decoding with the utterance's phone labels (see
:func:`phone_source` for where they come from: a label file, the words aligned by pocketsphinx,
English phones recognised by pocketsphinx, or the model's own phone loop) ->
trajectory -> Eq. 2 -> markers -> RBF deformation of the face mesh (surface-distance kernel,
so the lips part; teeth and tongue ride on the jaw) -> MP4 with the speech;
optionally markers as C3D / CSV and the mesh animation as glTF (.glb).

Public API
----------
phones_from_labels, phone_source, animate_file, AnimateResult, DeformedFace, PHONE_SOURCES
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from talkface.corpus.formats import Segment, read_c3d, read_labels
from talkface.errors import DataError, ParameterError
from talkface.features.phones import SILENCE_LABELS, map_segments, read_phone_map  # noqa: F401

log = logging.getLogger(__name__)

LABEL_TOLERANCE_S = 0.010
#: Where speech without labels gets its phones (``--phones``); see :func:`phone_source`.
PHONE_SOURCES = ("auto", "pocketsphinx", "loop")


@dataclass
class AnimateResult:
    markers: np.ndarray            # (T, M, 3) mm, model head frame
    labels: list[str]
    segments: list[tuple[str, int, int]]
    warnings: list[str] = field(default_factory=list)
    outputs: list[Path] = field(default_factory=list)
    labels_from: str = ""          # the label file, "aligned", "pocketsphinx" or "recognised"
    phone_map_used: str = ""       # the shipped map applied to the labels (ARPAbet, IPA) or ""


def phones_from_labels(path: str | Path, model_phones, *, n_frames: int, duration: float,
                       phone_map: dict[str, str] | None = None, tier: str | None = None,
                       frame_rate: float = 120.0) -> list[tuple[str, int, int]]:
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


def _framed(segs, n_frames: int, frame_rate: float = 120.0) -> list[tuple[str, int, int]]:
    from talkface.features.pipeline import frame_segments

    return frame_segments(segs, n_frames, frame_rate)


class DeformedFace:
    """The face model deformed on demand by key-point trajectories (a lazy frame source).

    ``len()`` is the number of frames T; ``face[index_array]`` deforms just those frames,
    (n, V, 3) mm (Eq. 3-5 are per frame). See :func:`talkface.synthesis.mesh.deform_face`.
    """

    def __init__(self, mesh, rig, keys_neutral: np.ndarray, keys: np.ndarray,
                 distances=None) -> None:
        self.mesh, self.rig, self.distances = mesh, rig, distances
        self.keys_neutral, self.keys = keys_neutral, keys

    def __len__(self) -> int:
        return len(self.keys)

    def __getitem__(self, index) -> np.ndarray:
        from talkface.synthesis.mesh import deform_face

        index = np.atleast_1d(np.asarray(index, dtype=np.int64))
        return deform_face(self.mesh, self.rig, self.keys_neutral, self.keys[index],
                           distances=self.distances)


def recognise(model, lpcc: np.ndarray) -> list[tuple[str, int, int]]:
    """Phone segments of an utterance from its audio alone (the model's phone loop)."""
    from talkface.dbn.recognition import recognize_phones

    if model.bigram is None:
        log.warning("the model has no phone bigram (trained before talkface 0.2?): recognising "
                    "with a uniform phone loop")
    segments, _ = recognize_phones(model.dbn, lpcc, model.bigram)
    return segments


def phone_source(model, y: np.ndarray, sr: int, lpcc: np.ndarray, *, audio_path: Path,
                 labels_path: str | Path | None = None, text: str | None = None,
                 text_source: str | Path = "--text", recognize: bool = False,
                 phones: str = "auto", language: str = "en",
                 phone_map: dict[str, str] | None = None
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
    "recognised", shipped map used)``.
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
        return recognise(model, lpcc), "recognised", ""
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
) -> AnimateResult:
    """Animate one speech file with a trained :class:`~talkface.model.TalkingFaceModel`.

    Phone labels come from ``labels_path``, the transcript ``text`` (force-aligned), a label
    file beside the audio with the same name, else (or with ``recognize=True``) from a phone
    recogniser chosen by ``phones`` and ``language`` (:func:`phone_source`). ``smooth_hz``
    low-pass filters the synthesised displacements (see ``talkface.model.synthesize``).
    ``face_mesh`` / ``face_rig`` replace the built-in face (``data/face/face_mesh.npz``) and
    its marker correspondences (``markers.json``); markers the rig does not place are left
    out of the deformation with a warning (at least three must be placed).
    """
    from talkface.audio import check_audio_quality, load_audio
    from talkface.features.acoustic import acoustic_features, default_n_frames
    from talkface.model import synthesize

    audio_path = Path(audio_path)
    y, sr = load_audio(audio_path)
    warnings = check_audio_quality(y, sr, audio_path)
    T = default_n_frames(len(y), sr)
    ac = acoustic_features(y, sr, n_frames=T)
    segments, labels_from, map_used = phone_source(
        model, y, sr, ac["lpcc"], audio_path=audio_path, labels_path=labels_path, text=text,
        text_source=text_source, recognize=recognize, phones=phones, language=language,
        phone_map=phone_map)
    phone_seq = [p for p, _, _ in segments]
    kw: dict = {"method": method}
    if method == "dbn":
        kw["trajectory"] = trajectory
    elif method == "baseline":
        kw["segments"] = segments
    res = synthesize(model, ac["lpcc"], ac["lsp"], phone_seq, smooth_hz=smooth_hz, **kw)
    if res.bound is not None and res.bound.touched:
        warnings.append(f"{audio_path}: the face left the range of the training faces in "
                        f"{res.bound.touched} of {res.bound.n_frames} frames and was held "
                        "inside it (speech unlike the model's training voice, or not speech; "
                        "docs/voices.md)")
    out = AnimateResult(res.markers, list(model.labels), segments, warnings,
                        labels_from=labels_from, phone_map_used=map_used)
    if markers_c3d is not None:
        from talkface.synthesis.export import write_markers_c3d

        out.outputs.append(write_markers_c3d(markers_c3d, res.markers, model.labels))
    if markers_csv is not None:
        from talkface.synthesis.export import write_markers_csv

        out.outputs.append(write_markers_csv(markers_csv, res.markers, model.labels))
    if video is None and glb is None:
        return out
    from talkface.synthesis.mesh import (
        load_face_mesh,
        load_face_rig,
        markers_to_keypoints,
        skin_distances,
    )

    mesh = load_face_mesh(face_mesh)
    rig = load_face_rig(face_rig, n_vertices=len(mesh.vertices))
    placed = [i for i, lab in enumerate(model.labels) if lab in rig.names]
    if len(placed) < 3:
        raise DataError(face_rig or "data/face/markers.json",
                        f"only {len(placed)} of the model's markers ({', '.join(model.labels)})"
                        " have a place on the face mesh; give --rig FILE with their "
                        "correspondences (docs/face.md)")
    if len(placed) < len(model.labels):
        left_out = [lab for lab in model.labels if lab not in rig.names]
        out.warnings.append(f"markers without a place on the face mesh do not move it: "
                            f"{', '.join(left_out)} (give --rig FILE to place them)")
    labels = [model.labels[i] for i in placed]
    sub = rig.select(labels)
    distances = skin_distances(mesh, sub)  # shared by the synthesis and the recording
    neutral = model.neutral[placed]
    keys0, keys = markers_to_keypoints(res.markers[:, placed], labels, neutral, rig, mesh)
    frames = DeformedFace(mesh, sub, keys0, keys, distances)
    compare = None
    if compare_c3d is not None:
        rec = recorded_markers(model, compare_c3d)
        rec_keys = markers_to_keypoints(rec[:, placed], labels, neutral, rig, mesh)[1]
        compare = DeformedFace(mesh, sub, keys0, rec_keys, distances)
    # the outputs fetch only the frames they show (the video's 30 fps, the glb's keys) and in
    # blocks, so long speech never holds every deformed frame in memory
    if glb is not None:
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


def recorded_markers(model, path: str | Path) -> np.ndarray:
    """A recorded C3D cleaned like the training data, in the model's frame: (T, M', 3)."""
    from talkface.features.optical import MarkerRoles, clean_markers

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
