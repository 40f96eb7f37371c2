"""Speech in, talking face out: the whole synthesis chain for one utterance.

audio -> LPCC/LSP (120 Hz) -> audio-only DBN decoding with the utterance's phone labels (from
a label file, or recognised from the audio by the phone loop of
:mod:`talkface.dbn.recognition` when there is none) ->
trajectory -> Eq. 2 -> markers -> RBF deformation of the face mesh (surface-distance kernel,
so the lips part; teeth and tongue ride on the jaw) -> MP4 with the speech;
optionally markers as C3D / CSV and the mesh animation as glTF (.glb).

Public API
----------
phones_from_labels, animate_file, AnimateResult, DeformedFace
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from talkface.corpus.formats import Segment, read_c3d, read_labels
from talkface.errors import DataError, ParameterError

log = logging.getLogger(__name__)

SILENCE_LABELS = ("", "sil", "SIL", "sp", "pau", "<p:>", "#", "h#", "silence")
LABEL_TOLERANCE_S = 0.010


@dataclass
class AnimateResult:
    markers: np.ndarray            # (T, M, 3) mm, model head frame
    labels: list[str]
    segments: list[tuple[str, int, int]]
    warnings: list[str] = field(default_factory=list)
    outputs: list[Path] = field(default_factory=list)
    labels_from: str = ""          # the label file, or "recognised"


def phones_from_labels(path: str | Path, model_phones, *, n_frames: int, duration: float,
                       phone_map: dict[str, str] | None = None, tier: str | None = None,
                       frame_rate: float = 120.0) -> list[tuple[str, int, int]]:
    """Read a label file and map it onto the model's phone set.

    Silence labels (empty, sil, sp, pau, ...) become the model's silence phone; labels outside
    the model's phones are an error that lists all of them and says how to map them.
    """
    from talkface.features.pipeline import frame_segments

    segs = read_labels(path, tier=tier)
    if segs[-1].end > duration + LABEL_TOLERANCE_S:
        raise DataError(path, f"labels run past the audio ({segs[-1].end:.3f} s > "
                              f"{duration:.3f} s)")
    phones = set(model_phones)
    silence = next((s for s in ("sil", "sp", "pau") if s in phones), None)
    mapping = dict(phone_map or {})
    out = []
    for s in segs:
        lab = mapping.get(s.label, s.label)
        if lab in SILENCE_LABELS and lab not in phones and silence is not None:
            lab = silence
        out.append(Segment(lab, s.start, min(s.end, duration)))
    unknown = sorted({s.label for s in out} - phones)
    if unknown:
        raise DataError(path, f"phone labels not in the model's phone set: {' '.join(unknown)}"
                              f" (the model knows: {' '.join(sorted(phones))}); map them with "
                              "--phone-map FILE (lines 'label phone')")
    return frame_segments(out, n_frames, frame_rate)


def read_phone_map(path: str | Path) -> dict[str, str]:
    """A phone map file: one ``label phone`` pair per line (# comments)."""
    out = {}
    for n, line in enumerate(Path(path).read_text(encoding="utf-8").splitlines(), 1):
        line = line.split("#", 1)[0].strip()
        if not line:
            continue
        parts = line.split()
        if len(parts) != 2:
            raise DataError(path, f"line {n}: expected 'label phone'")
        out[parts[0]] = parts[1]
    return out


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
    smooth_hz: float | None = None,
    face_mesh: str | Path | None = None,
    face_rig: str | Path | None = None,
) -> AnimateResult:
    """Animate one speech file with a trained :class:`~talkface.model.TalkingFaceModel`.

    Phone labels come from ``labels_path``, else from a label file beside the audio with the
    same name, else (or with ``recognize=True``) from the phone recogniser. ``smooth_hz``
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
    if labels_path is None and not recognize:
        labels_path = find_labels(audio_path)
    if labels_path is None or recognize:
        segments = recognise(model, ac["lpcc"])
        labels_from = "recognised"
    else:
        segments = phones_from_labels(labels_path, model.phones, n_frames=T,
                                      duration=len(y) / sr, phone_map=phone_map)
        labels_from = str(labels_path)
    phones = [p for p, _, _ in segments]
    kw: dict = {"method": method}
    if method == "dbn":
        kw["trajectory"] = trajectory
    elif method == "baseline":
        kw["segments"] = segments
    res = synthesize(model, ac["lpcc"], ac["lsp"], phones, smooth_hz=smooth_hz, **kw)
    out = AnimateResult(res.markers, list(model.labels), segments, warnings,
                        labels_from=labels_from)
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
