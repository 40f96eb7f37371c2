"""``talkface demo``: the built-in corpus, the shipped C-HMM, held-out sentences animated.

Writes to the output folder: one MP4 per sentence (synthesised face on the left, the face
driven by the recorded markers on the right, the speech on both), the synthesised markers as
C3D, the mesh animation as glTF binary (``.glb``, for Blender or three.js), a Fig. 4-style plot
(lip spreading width and lip opening height in mm, recorded against synthesised) and
``metrics.md`` (per sentence and method: Pearson r, RMSE in mm, the paper's distances; one row
with the phones recognised from the audio instead of the labels).

Beside the built-in sentences it animates one real English recording, CMU ARCTIC a0009 (a
speaker the model never heard, ``tests/fixtures/arctic``) exactly as ``talkface animate`` does
with no labels: phones from pocketsphinx. It has no recorded face, so its table row has no r or
RMSE; the notes under the table give its phone error rate against the hand labels, the face's
range of lip opening against the built-in sentences', and how close its motion is to the motion
from the hand labels.

The first sentence is also re-voiced (``VOICE_CONDITIONS``: formants x0.85 and x1.2 with a new
pitch, white noise at 10 dB SNR, a room; timing unchanged, so the recorded face is still the
truth) and animated through ``animate``'s path with its labels: one table row per voice, its
r against the recorded face (``bench/voices.py`` runs the whole grid).
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from talkface.errors import DataError, ParameterError
from talkface.evaluation.lips import lip_curves, plot_lip_curves
from talkface.signal import FRAME_RATE

log = logging.getLogger(__name__)


#: the file that marks a folder as a demo output (so a rerun may write into it again)
DEMO_MARKER = ".talkface-demo.json"


def is_demo_folder(path: Path) -> bool:
    """True if ``path`` is a folder talkface demo wrote (it holds the demo's marker file)."""
    from talkface.io import folder_is

    return folder_is(Path(path), DEMO_MARKER, "talkface-demo")


def default_model_dir() -> Path:
    return Path(__file__).resolve().parents[3] / "data" / "models" / "chmm-3x3-a1"


#: The real English recording the demo animates, and its hand-placed phone labels.
REAL_ENGLISH = (Path(__file__).resolve().parents[3] / "tests" / "fixtures" / "arctic" /
                "arctic_a0009.wav")
REAL_ENGLISH_LABELS = REAL_ENGLISH.with_name("arctic_a0009_phone.lab")


def _real_english(model, out: Path, roles: dict, size: int, smooth_hz: float,
                  real: Path, deform: str = "blendshape") -> tuple[list, list[str], list[Path]]:
    """Animate the real recording as a user would (no labels): table rows and notes."""
    from talkface.app.animate import animate_file
    from talkface.corpus.formats import Segment
    from talkface.evaluation.phones import phone_error_rate
    from talkface.features.phones import map_segments

    res = animate_file(model, real, video=out / f"{real.stem}.mp4",
                       markers_c3d=out / f"{real.stem}.c3d", glb=out / f"{real.stem}.glb",
                       size=size, smooth_hz=smooth_hz, phones="pocketsphinx", deform=deform,
                       overwrite=True)  # the demo's folder: see run_demo
    name = f"{real.stem} (real English, CMU ARCTIC)"
    rows = [(name, "C-HMM spline, pocketsphinx phones (the video)", None)]
    notes = []
    labels = real.with_name(f"{real.stem}_phone.lab")
    lips = lip_curves(res.markers, list(model.labels), roles)
    if lips is not None:
        w, h = lips
        notes.append(f"{real.stem}: no recorded face; lip opening {h.min():.1f}-{h.max():.1f} "
                     f"mm, lip width {w.min():.1f}-{w.max():.1f} mm")
    if labels.is_file():
        ref = animate_file(model, real, labels_path=labels, smooth_hz=smooth_hz)
        segs = [Segment(p, a / FRAME_RATE, b / FRAME_RATE) for p, a, b in res.segments]
        truth = [Segment(p, a / FRAME_RATE, b / FRAME_RATE) for p, a, b in ref.segments]
        errors, n = phone_error_rate(truth, map_segments(segs, model.phones)[0])
        motion = [(m.markers - m.markers.mean(0)).ravel() for m in (res, ref)]
        notes.append(f"{real.stem}: pocketsphinx phone error rate {errors / n:.2f} "
                     f"({errors} / {n}) against the hand labels ({labels.name}, ARPAbet map); "
                     f"r of its motion against the motion from the hand labels "
                     f"{np.corrcoef(*motion)[0, 1]:.3f}")
    return rows, notes, res.outputs


#: the demo's other voices for its first sentence (a few of ``bench/voices.py``'s grid): the
#: timing is unchanged, so the recorded face stays the truth.  (name, formant ratio, F0 Hz,
#: SNR dB or None, RT60 s or None)
VOICE_CONDITIONS = (
    ("formants x0.85, F0 150 Hz (a longer vocal tract)", 0.85, 150.0, None, None),
    ("formants x1.2, F0 250 Hz (a shorter vocal tract)", 1.2, 250.0, None, None),
    ("white noise, 10 dB SNR", 1.0, None, 10.0, None),
    ("a room, RT60 0.5 s", 1.0, None, None, 0.5),
)


def _other_voices(model, utt, recorded_vdisp: np.ndarray, lips: list[int], smooth_hz: float,
                  deform: str) -> tuple[list, list[str]]:
    """Table rows for ``utt`` re-voiced (``VOICE_CONDITIONS``), animated as ``animate`` does."""
    import importlib.util
    import tempfile

    import soundfile as sf

    from talkface.app.animate import animate_file
    from talkface.audio import load_audio
    from talkface.evaluation.metrics import utterance_metrics
    from talkface.features.perturb import add_noise, reverberate, revoice

    if importlib.util.find_spec("parselmouth") is None:
        return [], ["other voices: not shown (praat-parselmouth is not installed: "
                    "pip install 'talkface[voices]')"]
    y, sr = load_audio(utt.audio)
    rows = []
    with tempfile.TemporaryDirectory(prefix="talkface-demo-") as tmp:
        for k, (name, formants, f0, snr, rt60) in enumerate(VOICE_CONDITIONS):
            v = y
            if formants != 1.0 or f0 is not None:
                v = revoice(v, sr, formant_ratio=formants, f0_hz=f0, random_state=k)
            if rt60 is not None:
                v = reverberate(v, sr, rt60, random_state=k)
            if snr is not None:
                v = add_noise(v, snr, random_state=k)
            peak = float(np.abs(v).max())
            path = Path(tmp) / f"voice{k}.wav"
            sf.write(path, v / peak * 0.9 if peak > 0.99 else v, sr, subtype="FLOAT")
            res = animate_file(model, path, labels_path=utt.labels, smooth_hz=smooth_hz,
                               deform=deform)
            vdisp = (res.markers - model.neutral[None]).reshape(len(res.markers), -1)
            m = utterance_metrics(vdisp, recorded_vdisp, lip_idx=lips or None)
            warp = "off" if res.warp_alpha is None else f"{res.warp_alpha:.3g}"
            rows.append((f"{utt.id}, {name}", f"C-HMM spline, {smooth_hz:g} Hz low-pass "
                         f"(animate's path; warp {warp})", m))
    return rows, []


def _cell(m: dict | None, key: str, fmt: str) -> str:
    return "-" if m is None else format(m[key], fmt)


def figure4(path: Path, title: str, recorded: np.ndarray, curves: dict[str, np.ndarray],
            labels: list[str], roles: dict) -> Path | None:
    """Lip width (top) and opening (bottom) in mm: recorded and each synthesis (markers
    (T, M, 3) each); None when the corpus names no lip pairs."""
    rec = lip_curves(recorded, labels, roles)
    if rec is None:
        return None
    drawn = {name: lip_curves(m, labels, roles) for name, m in curves.items()}
    return plot_lip_curves(path, rec, {k: v for k, v in drawn.items() if v is not None},
                           title=title)


def run_demo(out_dir: str | Path, *, n_sentences: int = 2, model_dir: str | Path | None = None,
             corpus_dir: str | Path | None = None, size: int = 384,
             real_recording: str | Path | None = REAL_ENGLISH,
             deform: str = "blendshape") -> dict:
    """The demo into ``out_dir``, a folder the caller has checked (``talkface demo``: a demo
    folder, new or empty, or any folder with ``--overwrite``): the files of the demo's names
    in it are the demo's own and are replaced without asking (``overwrite=True``)."""
    import json

    from talkface.app.animate import animate_file, recognize_loop
    from talkface.corpus import builtin_corpus_dir, load_corpus
    from talkface.evaluation.metrics import utterance_metrics
    from talkface.features.pipeline import corpus_features
    from talkface.io import atomic_output
    from talkface.model import TalkingFaceModel, synthesize
    from talkface.synthesis.inversion import DEFAULT_SMOOTH_HZ

    out = Path(out_dir)
    if n_sentences < 1:
        raise ParameterError(f"n_sentences must be >= 1; got {n_sentences}")
    model_dir = Path(model_dir) if model_dir else default_model_dir()
    if not (model_dir / "model.json").is_file():
        raise DataError(model_dir, "the default model is missing; make it with: talkface train "
                                   "data/vtl-de --model chmm --holdout 8 -o " + str(model_dir))
    model = TalkingFaceModel.load(model_dir)
    corpus = load_corpus(corpus_dir or builtin_corpus_dir())
    held = [u for u in corpus.utterances if u.id in set(model.meta.get("held_out", []))]
    if not held:
        raise DataError(model_dir, "the model records no held-out utterance of this corpus")
    held = held[:n_sentences]
    feats, _, _ = corpus_features(corpus, ids=[u.id for u in held])
    with atomic_output(out / DEMO_MARKER) as tmp:  # creates the folder; marks it as ours
        tmp.write_text(json.dumps({"format": "talkface-demo", "version": 1}), encoding="utf-8")
    roles = corpus.spec.roles
    lips = [model.labels.index(m) for m in roles.get("lips", []) if m in model.labels]
    rows, written, drawn = [], [], []
    voice_notes: list[str] = []
    for k, utt in enumerate(held):
        f = feats[utt.id]
        res = animate_file(model, utt.audio, labels_path=utt.labels, video=out / f"{utt.id}.mp4",
                           markers_c3d=out / f"{utt.id}.c3d", glb=out / f"{utt.id}.glb",
                           compare_c3d=utt.c3d, size=size, smooth_hz=DEFAULT_SMOOTH_HZ,
                           deform=deform, overwrite=True)
        written += res.outputs
        curves = {}
        recognised = [p for p, _, _ in recognize_loop(model, f.lpcc)]
        # (name, phones, options, drawn in the figure)
        for name, phones, kw, plot in (
                ("C-HMM spline (paper)", f.phones, {"trajectory": "spline"}, True),
                ("C-HMM posterior mean", f.phones, {"trajectory": "posterior"}, True),
                (f"C-HMM spline, {DEFAULT_SMOOTH_HZ:g} Hz low-pass (the videos)", f.phones,
                 {"trajectory": "spline", "smooth_hz": DEFAULT_SMOOTH_HZ}, False),
                ("C-HMM posterior, recognised phones", recognised, {"trajectory": "posterior"},
                 False),
                ("baseline (true labels)", f.phones, {"method": "baseline",
                                                      "segments": f.segments}, True)):
            r = synthesize(model, f.lpcc, f.lsp, phones, **kw)
            m = utterance_metrics(r.vdisp, f.vdisp, lip_idx=lips or None)
            rows.append((utt.id, name, m))
            if plot:
                curves[name] = r.markers
        if k == 0:
            voice_rows, voice_notes = _other_voices(model, utt, f.vdisp, lips,
                                                    DEFAULT_SMOOTH_HZ, deform)
            rows += voice_rows
            drawn = list(curves)
            fig = figure4(out / "figure4.png", f"{utt.id}: " + " ".join(f.phones), f.markers,
                          curves, model.labels, roles)
            written += [] if fig is None else [fig]
    notes: list[str] = list(voice_notes)
    if real_recording is not None and Path(real_recording).is_file():
        real_rows, real_notes, real_out = _real_english(model, out, roles, size,
                                                        DEFAULT_SMOOTH_HZ, Path(real_recording),
                                                        deform)
        rows += real_rows
        notes += real_notes
        written += real_out
        lips_mm = [c for f in feats.values()
                   if (c := lip_curves(f.markers, model.labels, roles)) is not None]
        if lips_mm:
            w = np.concatenate([c[0] for c in lips_mm])
            h = np.concatenate([c[1] for c in lips_mm])
            notes.append(f"built-in sentences (recorded): lip opening {h.min():.1f}-"
                         f"{h.max():.1f} mm, lip width {w.min():.1f}-{w.max():.1f} mm")
    # rows: (utterance, method, metrics or None where there is no recorded face)
    table = ["| utterance | method | r | RMSE (mm) | N-M | N-E | K-L |",
             "|---|---|---|---|---|---|---|"]
    for uid, name, m in rows:
        table.append(f"| {uid} | {name} | {_cell(m, 'r', '.3f')} | {_cell(m, 'rmse', '.2f')} | "
                     f"{_cell(m, 'nm', '.3f')} | {_cell(m, 'ne', '.3f')} | "
                     f"{_cell(m, 'kl', '.3f')} |")
    table += [""] + [f"- {n}" for n in notes] if notes else []
    with atomic_output(out / "metrics.md") as tmp:
        tmp.write_text("# talkface demo: held-out sentences and a real English recording\n\n"
                       + "\n".join(table) + "\n")
    written.append(out / "metrics.md")
    return {"outputs": written, "table": table, "model": str(model_dir), "figure": drawn}
