"""Other voices: how well the shipped model's face follows speakers it never heard.

The held-out built-in sentences of the model (``meta.held_out``, never seen in training) are
re-voiced on a grid, with the timing unchanged so the recorded face stays the truth:

* formant ratio x new median F0 with Praat's "Change gender" (PSOLA, praat-parselmouth):
  formants 0.85, 1.0, 1.1, 1.2 x F0 80, 150, 250 Hz;
* white noise at 20 and 10 dB SNR (seeded);
* a reverberant room (seeded synthetic impulse response, RT60 0.5 s);
* the combination formants 1.2 / F0 250 Hz at 20 dB SNR.

Each is written to a WAV file and animated through :func:`talkface.app.animate.animate_file`
(the code path of ``talkface animate``: features, the model's front end, decoding, trajectory,
the 12 Hz post-filter, the plausibility bound) with the sentence's true labels. It prints the
mean Pearson r against the recorded V_disp per condition (spline, the default, and the
posterior mean) and how many frames the plausibility bound had to move; then it animates the
real recordings in ``../shared/realdata/speech`` (no labels: phones from the audio) and the
non-speech probes of :func:`talkface.features.perturb.probe_signals`, and counts the frames
outside the bound over everything. The last two lines are

    voice robustness (re-voiced r / original r): X      (mean over the re-voiced conditions,
                                                          spline, as `talkface animate` runs)
    implausible frames: N of M

Run: ``.venv/bin/python bench/voices.py [--model DIR] [--sentences N] [--adapt none|fmllr]
[--warp none|ml]`` (``--warp``: animate's LSP frequency warp; the line of each condition then
gives the range of the warp factors chosen).
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS"):
    os.environ[_var] = "1"

import argparse  # noqa: E402
import logging  # noqa: E402
import tempfile  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
FORMANTS = (0.85, 1.0, 1.1, 1.2)
PITCHES = (80.0, 150.0, 250.0)
SEED = 7


def conditions():
    """name -> function (y, sr, seed) -> re-voiced y."""
    from talkface.features.perturb import add_noise, reverberate, revoice

    out = {"original": lambda y, sr, s: y}
    for f in FORMANTS:
        for p in PITCHES:
            out[f"formants {f:.2f}, F0 {p:.0f} Hz"] = (
                lambda y, sr, s, f=f, p=p: revoice(y, sr, formant_ratio=f, f0_hz=p,
                                                   random_state=s))
    out["noise 20 dB SNR"] = lambda y, sr, s: add_noise(y, 20.0, s)
    out["noise 10 dB SNR"] = lambda y, sr, s: add_noise(y, 10.0, s)
    out["room RT60 0.5 s"] = lambda y, sr, s: reverberate(y, sr, 0.5, s)
    out["formants 1.20, F0 250 Hz, 20 dB"] = (
        lambda y, sr, s: add_noise(revoice(y, sr, formant_ratio=1.2, f0_hz=250.0,
                                           random_state=s), 20.0, s))
    return out


def realdata_dir() -> Path | None:
    for c in (os.environ.get("TALKFACE_REALDATA"), REPO.parent / "shared" / "realdata",
              "/work/shared/realdata"):
        if c and Path(c, "speech").is_dir():
            return Path(c)
    return None


def _write(path: Path, y: np.ndarray, sr: int) -> Path:
    import soundfile as sf

    peak = np.abs(y).max()
    sf.write(path, y / peak * 0.9 if peak > 0.99 else y, sr, subtype="FLOAT")
    return path


def main() -> None:
    from talkface.app.animate import DEFAULT_ADAPT, DEFAULT_WARP, animate_file
    from talkface.audio import load_audio
    from talkface.corpus import load_corpus
    from talkface.evaluation.metrics import pearson_r
    from talkface.features.perturb import probe_signals
    from talkface.features.pipeline import corpus_features
    from talkface.model import TalkingFaceModel
    from talkface.synthesis.inversion import DEFAULT_SMOOTH_HZ

    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--model", default=str(REPO / "data" / "models" / "chmm-3x3-a1"))
    ap.add_argument("--sentences", type=int, default=8, help="held-out sentences used")
    ap.add_argument("--adapt", default=DEFAULT_ADAPT, choices=["none", "fmllr"],
                    help="animate's --adapt (test-time fMLLR of the audio chain; default "
                    f"animate's, {DEFAULT_ADAPT})")
    ap.add_argument("--json", type=Path, default=None, metavar="FILE",
                    help="also write every sentence's r per condition and trajectory (for "
                    "paired comparisons between runs)")
    ap.add_argument("--fmllr-prior", type=float, default=None, metavar="FRAMES",
                    help="ablation: the fMLLR prior's weight (default: DEFAULT_CONFIG's)")
    ap.add_argument("--fmllr-largest", choices=("full", "diag", "bias"), default="full",
                    help="ablation: the richest transform family fMLLR may estimate")
    ap.add_argument("--warp", choices=("none", "ml"), default=DEFAULT_WARP,
                    help=f"animate's --warp (the LSP frequency warp; default animate's, "
                    f"{DEFAULT_WARP})")
    args = ap.parse_args()
    logging.getLogger("talkface").setLevel(logging.ERROR)
    if args.fmllr_prior is not None or args.fmllr_largest != "full":
        import dataclasses

        from talkface.dbn import adaptation

        cfg = adaptation.DEFAULT_CONFIG
        cap = {"full": {}, "diag": {"min_frames_full": float("inf")},
               "bias": {"min_frames_full": float("inf"), "min_frames_diag": float("inf")}}
        adaptation.DEFAULT_CONFIG = dataclasses.replace(
            cfg, **cap[args.fmllr_largest],
            **({} if args.fmllr_prior is None else {"prior_frames": args.fmllr_prior}))

    model = TalkingFaceModel.load(args.model)
    bound = model.plausibility
    corpus = load_corpus(model.meta.get("corpus_root", REPO / "data" / "vtl-de"))
    held = list(model.meta["held_out"])[: args.sentences]
    feats, _, _ = corpus_features(corpus, ids=held)
    utts = {u.id: u for u in corpus.utterances}
    perturbed = model.meta.get("voice_perturbation")
    print(f"model {args.model} (front end: {model.front_end.name}; voice-perturbed copies: "
          f"{perturbed['copies'] if perturbed else 0}); {len(held)} held-out "
          f"sentences; animate's path with the true labels, post-filter {DEFAULT_SMOOTH_HZ} Hz;"
          f" adaptation: {args.adapt}"
          + (f" (prior {args.fmllr_prior} frames, largest {args.fmllr_largest})"
             if args.adapt == "fmllr" else "") + f"; warp: {args.warp}")

    n_bad, n_all = 0, 0

    def run(path, labels=None):
        nonlocal n_bad, n_all
        out = {}
        for traj in ("spline", "posterior"):
            res = animate_file(model, path, labels_path=labels, recognize=labels is None,
                               trajectory=traj, smooth_hz=DEFAULT_SMOOTH_HZ, adapt=args.adapt,
                               warp=args.warp)
            vdisp = (res.markers - model.neutral[None]).reshape(len(res.markers), -1)
            bad = int(bound.violations(vdisp).sum())
            n_bad += bad
            n_all += len(vdisp)
            moved = sum("held inside it" in w for w in res.warnings)
            out[traj] = (vdisp, bad, moved)
        out["alpha"] = res.warp_alpha
        return out

    rows = []
    per_sentence: dict[str, dict[str, list[float]]] = {}
    with tempfile.TemporaryDirectory(prefix="talkface-voices-") as tmp:
        for ci, (name, fn) in enumerate(conditions().items()):
            r_sp, r_po, touched, bad_c, frames, alphas = [], [], 0, 0, 0, []
            for k, uid in enumerate(held):
                u = utts[uid]
                y, sr = load_audio(u.audio)
                z = fn(y, sr, SEED + 100 * ci + k)
                path = _write(Path(tmp, f"{uid}-{ci}.wav"), z, sr)
                got = run(path, labels=u.labels)
                truth = feats[uid].vdisp
                for traj, acc in (("spline", r_sp), ("posterior", r_po)):
                    v = got[traj][0]
                    n = min(len(v), len(truth))
                    acc.append(pearson_r(v[:n], truth[:n]))
                touched += got["spline"][2]
                bad_c += got["spline"][1] + got["posterior"][1]
                frames += len(got["spline"][0])
                alphas += [] if got["alpha"] is None else [got["alpha"]]
            rows.append((name, float(np.mean(r_sp)), float(np.mean(r_po)), touched, bad_c))
            per_sentence[name] = {"spline": [float(v) for v in r_sp],
                                  "posterior": [float(v) for v in r_po]}
            print(f"{name:34s} r spline {rows[-1][1]:.3f}  posterior {rows[-1][2]:.3f}  "
                  f"sentences the bound acted on {touched}/{len(held)}  outside {bad_c}"
                  + (f"  warp {np.min(alphas):.3f}-{np.max(alphas):.3f}" if alphas else ""),
                  flush=True)

        real = realdata_dir()
        if real is None:
            print("real recordings: ../shared/realdata is not present (skipped)")
        else:
            for path in sorted((real / "speech").glob("*.wav")):
                got = run(path)
                print(f"real {path.name:28s} frames {len(got['spline'][0])}, bound acted: "
                      f"{'yes' if got['spline'][2] else 'no'}, outside "
                      f"{got['spline'][1] + got['posterior'][1]}", flush=True)
        for name, y in probe_signals(16000, SEED).items():
            path = _write(Path(tmp, f"probe-{name}.wav"), y, 16000)
            got = run(path)
            print(f"probe {name:27s} frames {len(got['spline'][0])}, bound acted: "
                  f"{'yes' if got['spline'][2] else 'no'}, outside "
                  f"{got['spline'][1] + got['posterior'][1]}", flush=True)

    base = rows[0][1]
    ratio = float(np.mean([r[1] for r in rows[1:]]) / base)
    ratio_po = float(np.mean([r[2] for r in rows[1:]]) / rows[0][2])
    worst = min(rows[1:], key=lambda r: r[1])
    print(f"posterior mean: re-voiced r / original r {ratio_po:.3f}; worst spline condition: "
          f"{worst[0]} (r {worst[1]:.3f})")
    print(f"voice robustness (re-voiced r / original r): {ratio:.3f}")
    print(f"implausible frames: {n_bad} of {n_all}")
    if args.json is not None:
        import json

        args.json.write_text(json.dumps({"sentences": held, "adapt": args.adapt,
                                         "r": per_sentence, "robustness": ratio,
                                         "implausible": [n_bad, n_all]}, indent=1))


if __name__ == "__main__":
    main()
