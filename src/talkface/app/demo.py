"""``talkface demo``: the built-in corpus, the shipped C-HMM, held-out sentences animated.

Writes to the output folder: one MP4 per sentence (synthesised face on the left, the face
driven by the recorded markers on the right, the speech on both), the synthesised markers as
C3D, the mesh animation as glTF binary (``.glb``, for Blender or three.js), a Fig. 4-style plot
(lip spreading width and lip opening height in mm, recorded against synthesised) and
``metrics.md`` (per sentence and method: Pearson r, RMSE in mm, the paper's distances; one row
with the phones recognised from the audio instead of the labels).
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from talkface.errors import DataError

log = logging.getLogger(__name__)


def default_model_dir() -> Path:
    return Path(__file__).resolve().parents[3] / "data" / "models" / "chmm-3x3-a1"


def _lip_curves(markers: np.ndarray, labels: list[str], roles: dict) -> tuple[np.ndarray, ...]:
    w, h = roles["lip_width_pair"], roles["lip_height_pair"]
    i = [labels.index(m) for m in (*w, *h)]
    return (np.linalg.norm(markers[:, i[0]] - markers[:, i[1]], axis=1),
            np.linalg.norm(markers[:, i[2]] - markers[:, i[3]], axis=1))


def figure4(path: Path, title: str, recorded: np.ndarray, curves: dict[str, np.ndarray],
            labels: list[str], roles: dict) -> Path:
    """Lip width (top) and opening (bottom) in mm: recorded and each synthesis."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from talkface.io import atomic_output

    t = np.arange(len(recorded)) / 120.0
    fig, ax = plt.subplots(2, 1, figsize=(8, 5), sharex=True)
    rw, rh = _lip_curves(recorded, labels, roles)
    ax[0].plot(t, rw, "k", lw=2, label="recorded")
    ax[1].plot(t, rh, "k", lw=2, label="recorded")
    for name, m in curves.items():
        w, h = _lip_curves(m, labels, roles)
        ax[0].plot(t, w, lw=1.2, label=name)
        ax[1].plot(t, h, lw=1.2, label=name)
    ax[0].set_ylabel("lip width (mm)")
    ax[1].set_ylabel("lip opening (mm)")
    ax[1].set_xlabel("time (s)")
    ax[0].set_title(title)
    ax[0].legend(fontsize=8, ncol=2)
    fig.tight_layout()
    with atomic_output(path, suffix=".png") as tmp:
        fig.savefig(tmp, dpi=110, format="png")
    plt.close(fig)
    return path


def run_demo(out_dir: str | Path, *, n_sentences: int = 2, model_dir: str | Path | None = None,
             corpus_dir: str | Path | None = None, size: int = 384) -> dict:
    from talkface.app.animate import animate_file, recognise
    from talkface.corpus import builtin_corpus_dir, load_corpus
    from talkface.evaluation.metrics import utterance_metrics
    from talkface.features.pipeline import corpus_features
    from talkface.model import TalkingFaceModel, synthesize
    from talkface.synthesis.inversion import DEFAULT_SMOOTH_HZ

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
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
    roles = corpus.spec.roles
    lips = [model.labels.index(m) for m in roles.get("lips", []) if m in model.labels]
    rows, written, drawn = [], [], []
    for k, utt in enumerate(held):
        f = feats[utt.id]
        res = animate_file(model, utt.audio, labels_path=utt.labels, video=out / f"{utt.id}.mp4",
                           markers_c3d=out / f"{utt.id}.c3d", glb=out / f"{utt.id}.glb",
                           compare_c3d=utt.c3d, size=size, smooth_hz=DEFAULT_SMOOTH_HZ)
        written += res.outputs
        curves = {}
        recognised = [p for p, _, _ in recognise(model, f.lpcc)]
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
            drawn = list(curves)
            written.append(figure4(out / "figure4.png", f"{utt.id}: " + " ".join(f.phones),
                                   f.markers, curves, model.labels, roles))
    table = ["| utterance | method | r | RMSE (mm) | N-M | N-E | K-L |",
             "|---|---|---|---|---|---|---|"]
    for uid, name, m in rows:
        table.append(f"| {uid} | {name} | {m['r']:.3f} | {m['rmse']:.2f} | "
                     f"{m['nm']:.3f} | {m['ne']:.3f} | {m['kl']:.3f} |")
    from talkface.io import atomic_output

    with atomic_output(out / "metrics.md") as tmp:
        tmp.write_text("# talkface demo: held-out sentences\n\n" + "\n".join(table) + "\n")
    written.append(out / "metrics.md")
    return {"outputs": written, "table": table, "model": str(model_dir), "figure": drawn}
