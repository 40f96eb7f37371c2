"""talkface command line: one subcommand per pipeline stage.

Thin by design: parse, call the library, write, summarise, set the exit status. Every error a
user can cause is one line on stderr (``talkface: <file>: <problem>``), never a traceback.
Exit status: 0 success, 1 failure, 2 usage error.
"""

from __future__ import annotations

import argparse
import logging
import os
import sys
from pathlib import Path

from talkface import __version__
from talkface.errors import TalkfaceError
from talkface.signal import FRAME_RATE

log = logging.getLogger("talkface")


class UsageError(TalkfaceError):
    """A command line that parses but makes no sense; exit status 2."""


def _progress() -> bool:
    """Progress bars on a terminal, or when TALKFACE_PROGRESS is set."""
    return sys.stderr.isatty() or bool(os.environ.get("TALKFACE_PROGRESS"))


# ----------------------------------------------------------------------------------------------
# corpus


def cmd_corpus_check(args: argparse.Namespace) -> int:
    from talkface.corpus import builtin_corpus_dir, check_corpus

    report = check_corpus(args.dir or builtin_corpus_dir())
    for p in report.problems:
        print(p, file=sys.stderr)
    print(report.format_summary())
    if report.problems:
        print(f"corpus check: {len(report.problems)} problem(s)", file=sys.stderr)
        return 1
    print("corpus check: ok")
    return 0


def cmd_corpus_build(args: argparse.Namespace) -> int:
    from talkface.corpus.generator import build_corpus
    from talkface.io import check_output_folder

    # a corpus, or a build the generator started (its settings file; a rerun resumes it)
    check_output_folder(args.out, is_ours=lambda p: (p / "corpus.toml").is_file()
                        or (p / ".generator.json").is_file(), what="corpus folder")
    report = build_corpus(args.out, sentences=args.sentences, seed=args.seed, jobs=args.jobs,
                          timing_variation=not args.no_timing_variation,
                          visual_only=not args.no_visual_only, recording=not args.no_recording,
                          noise=args.noise, snr=args.snr)
    for p in report.problems:
        print(p, file=sys.stderr)
    print(report.format_summary())
    return 0 if report.ok else 1


# ----------------------------------------------------------------------------------------------
# features


def cmd_features(args: argparse.Namespace) -> int:
    if args.target[0] == "extract":
        if len(args.target) != 2 or args.output is None:
            raise UsageError("usage: talkface features extract AUDIO -o OUT.npz")
        args.audio = Path(args.target[1])
        return cmd_features_extract(args)
    if len(args.target) != 1:
        raise UsageError("usage: talkface features CORPUS [--jobs J]")
    return cmd_features_corpus(args)


def cmd_features_corpus(args: argparse.Namespace) -> int:
    from talkface.corpus import load_corpus
    from talkface.features.pipeline import corpus_features

    corpus = load_corpus(args.target[0])
    feats, failures, n_cached = corpus_features(
        corpus, n_jobs=args.jobs, cache_dir=args.cache_dir, use_cache=not args.no_cache,
        progress=_progress())
    for msg in failures.values():
        print(msg, file=sys.stderr)
    frames = sum(f.n_frames for f in feats.values())
    filled = sum(int(f.filled.sum()) for f in feats.values())
    samples = sum(f.filled.size for f in feats.values())
    dims = next(iter(feats.values())).vdisp.shape[1] if feats else 0
    print(f"features: {len(feats)} utterances, {frames} frames "
          f"({frames / FRAME_RATE / 60:.1f} min), lpcc 15 + lsp 17 dims, V_disp {dims} dims; "
          f"{n_cached} from the cache")
    if samples:
        print(f"gap fill: {filled} of {samples} marker samples reconstructed "
              f"({100 * filled / samples:.2f} %)")
    total = len(corpus.utterances)
    print(f"done {len(feats)} of {total}")
    return 0 if len(feats) == total else 1


def cmd_features_extract(args: argparse.Namespace) -> int:
    from talkface.features.acoustic import AcousticConfig
    from talkface.features.pipeline import extract_audio_features
    from talkface.io import check_outputs, is_talkface_artifact

    check_outputs({"-o": (args.output, (".npz",), is_talkface_artifact)}, inputs=[args.audio],
                  overwrite=args.overwrite)
    cfg = AcousticConfig(deltas=args.deltas, log_energy=args.log_energy)
    feats, sr = extract_audio_features(args.audio, args.output, cfg)
    shapes = ", ".join(f"{k} {v.shape}" for k, v in feats.items())
    print(f"{args.output}: {shapes} at {cfg.frame_rate:g} Hz from {args.audio} ({sr} Hz)")
    return 0


# ----------------------------------------------------------------------------------------------
# train


#: DBNConfig fields offered by ``talkface train`` (option names as they have always been)
DBN_OPTIONS = {"kind": "--model", "n_states": "--states", "max_async": "--max-async",
               "n_iter_init": "--iter-init", "n_iter_isolated": "--iter-isolated",
               "n_iter_embedded": "--iter-embedded"}


def cmd_train(args: argparse.Namespace) -> int:
    from talkface.app.options import config_from_options
    from talkface.dbn import DBNConfig
    from talkface.features.normalise import FrontEnd
    from talkface.io import check_output_folder
    from talkface.model import is_model_folder, train_from_corpus

    # refused now, not after the training: -o must be new, empty or a model folder
    check_output_folder(args.output, is_ours=is_model_folder, what="model folder",
                        inputs=[args.corpus])
    config = config_from_options(DBNConfig, args, DBN_OPTIONS)
    run = train_from_corpus(
        args.corpus, config, exclude=[i for i in args.exclude.split(",") if i],
        holdout=args.holdout, lms_seconds=args.lms_seconds, n_components=args.components,
        variance=args.variance, visual_deltas=args.visual_deltas,
        front_end=FrontEnd(cmvn="cmvn" in args.front_end, lsp_mean="lsp-mean" in args.front_end,
                           warp=args.warp),
        perturb=args.perturb, perturb_seed=args.perturb_seed, n_jobs=args.jobs,
        scheduler=args.scheduler, progress=_progress(),
        command=" ".join(["talkface", *sys.argv[1:]]))
    for msg in run.failures.values():
        print(msg, file=sys.stderr)
    model = run.model
    model.save(args.output)
    hist = model.dbn.meta.get("history", {})
    last = {k: v[-1] for k, v in hist.items() if v}
    ll = "; ".join(f"{k} {v:.3f}" for k, v in last.items())
    na, nv = config.n_states
    print(f"{args.output}: {config.kind} [{na},{nv}] async {config.max_async}, "
          f"{config.topology.n_states} joint states, {len(model.phones)} phones, "
          f"{run.n_used} utterances ({model.meta['n_frames'] / FRAME_RATE / 60:.1f} min), "
          f"V_rpc {model.transform.n_components} dims, trained in "
          f"{model.meta['train_seconds']:.1f} s")
    if ll:
        print(f"log-likelihood per frame: {ll}")
    print(f"done {run.n_used} of {len(run.train_ids)}")
    return 0 if run.n_used == len(run.train_ids) else 1


# ----------------------------------------------------------------------------------------------
# animate


def cmd_animate(args: argparse.Namespace) -> int:
    from talkface.app.animate import animate_file, read_phone_map
    from talkface.model import TalkingFaceModel
    from talkface.synthesis.registration import read_marker_map

    outputs = [p for p in (args.output, args.markers, args.csv, args.glb, args.arkit)
               if p is not None]
    if not outputs:
        raise UsageError("nothing to write: give -o OUT.mp4 and/or --markers/--csv/--glb/"
                         "--arkit")
    if args.arkit_rate <= 0:
        raise UsageError(f"--arkit-rate must be > 0, got {args.arkit_rate:g}")
    _check_animate_options(args)
    model = TalkingFaceModel.load(args.model)
    method, trajectory = args.method, args.trajectory
    if method in ("ihmm", "chmm", "phmm"):
        if method != model.dbn.kind:
            raise UsageError(f"{args.model} holds a {model.dbn.kind} model; train a {method} "
                             f"with: talkface train CORPUS --model {method} -o MODEL")
        method = "dbn"
    res = animate_file(
        model, args.speech, labels_path=args.labels, video=args.output, markers_c3d=args.markers,
        markers_csv=args.csv, glb=args.glb, compare_c3d=args.compare, method=method,
        trajectory=trajectory, size=args.size, recognize=args.recognize,
        smooth_hz=args.smooth if args.smooth > 0 else None, face_mesh=args.mesh,
        face_rig=args.rig, deform=args.deform, phones=args.phones, language=args.language,
        adapt=args.adapt, overwrite=args.overwrite,
        **_transcript(args),
        phone_map=read_phone_map(args.phone_map) if args.phone_map else None,
        marker_map=read_marker_map(args.marker_map) if args.marker_map else None,
        marker_map_source=args.marker_map, arkit_csv=args.arkit, arkit_rate=args.arkit_rate,
        warp=args.warp)
    for w in res.warnings:
        print(f"talkface: warning: {w}", file=sys.stderr)
    T = len(res.markers)
    source = {"recognised": "recognised from the audio by the model's phone loop",
              "pocketsphinx": "recognised from the audio by pocketsphinx, English",
              "aligned": "the words aligned by pocketsphinx"}.get(res.labels_from,
                                                                  f"from {res.labels_from}")
    if res.phone_map_used:
        source += f", {res.phone_map_used} map"
    if res.warp_alpha is not None:
        source += f"; frequency warp {res.warp_alpha:.4g}"
    print(f"{args.speech}: {T} frames ({T / FRAME_RATE:.2f} s), {len(res.segments)} phones "
          f"({source}), {len(res.labels)} markers; wrote {', '.join(map(str, res.outputs))}")
    return 0


def _transcript(args: argparse.Namespace) -> dict:
    """--text / --transcript as animate_file's text and text_source."""
    if args.text is not None and args.transcript is not None:
        raise UsageError("give --text or --transcript, not both")
    if (args.text is not None or args.transcript is not None) and args.labels is not None:
        raise UsageError("give --labels or a transcript (--text/--transcript), not both")
    if args.transcript is not None:
        from talkface.features.phones import read_transcript

        return {"text": read_transcript(args.transcript), "text_source": args.transcript}
    return {"text": args.text} if args.text is not None else {}


def _check_animate_options(args: argparse.Namespace) -> None:
    """Every option and output of animate, checked before the model runs or anything is written."""
    import math

    from talkface.app.animate import animate_outputs
    from talkface.io import check_outputs

    if args.compare is not None and args.output is None:
        raise UsageError("--compare shows a recording beside the synthesis in the video: "
                         "give -o OUT.mp4 too")
    if not (math.isfinite(args.smooth) and args.smooth >= 0):
        raise UsageError(f"--smooth must be a cut-off in Hz >= 0 (0 = off); got {args.smooth}")
    if args.size < 16 or args.size > 4320:
        raise UsageError(f"--size must be a video height in pixels (16-4320); got {args.size}")
    for option, path in (("--labels", args.labels), ("--phone-map", args.phone_map),
                         ("--compare", args.compare), ("--mesh", args.mesh),
                         ("--rig", args.rig), ("--transcript", args.transcript),
                         ("--marker-map", args.marker_map)):
        if path is not None and not path.is_file():
            raise TalkfaceError(f"{path}: {option} file not found")
    model_files = ([args.model / n for n in ("model.json", "dbn.npz", "optical.npz",
                                             "baseline.npz")] if args.model.is_dir() else [])
    check_outputs(animate_outputs(args.output, args.markers, args.csv, args.glb, args.arkit,
                                  names={"video": "-o", "markers_c3d": "--markers",
                                         "markers_csv": "--csv", "glb": "--glb",
                                         "arkit_csv": "--arkit"}), overwrite=args.overwrite,
                  inputs=[args.speech, args.labels, args.phone_map, args.compare, args.mesh,
                          args.rig, args.transcript, args.marker_map, *model_files,
                          *(args.speech.with_suffix(x) for x in (".TextGrid", ".lab"))])


# ----------------------------------------------------------------------------------------------
# face


def cmd_face_place(args: argparse.Namespace) -> int:
    import json

    import numpy as np

    from talkface.io import atomic_output, check_outputs, is_talkface_json, mark_json
    from talkface.synthesis.mesh import FACE_DIR, load_face_mesh, load_face_rig
    from talkface.synthesis.registration import place_point, read_marker_map

    rig_path = args.rig or FACE_DIR / "markers.json"
    if Path(args.output).resolve() == Path(rig_path).resolve():
        raise UsageError(f"{args.output}: is the input rig; write the new rig to another file")
    check_outputs({"-o": (args.output, None, is_talkface_json)}, overwrite=args.overwrite,
                  inputs=[rig_path, args.mesh, args.marker_map])
    mesh = load_face_mesh(args.mesh)
    rig = load_face_rig(rig_path, n_vertices=len(mesh.vertices))  # checks the file
    doc = json.loads(Path(rig_path).read_text())
    if args.xyz and len(args.xyz) != 3:
        raise UsageError(f"expected three coordinates X Y Z, got {len(args.xyz)}")
    if (args.marker is None) == (not args.xyz):
        raise UsageError("give the point's coordinates X Y Z, or --marker LABEL with --model")
    where = "mesh"
    if args.model is not None:
        from talkface.app.animate import drive_face, model_neutral_face
        from talkface.model import TalkingFaceModel

        model = TalkingFaceModel.load(args.model)
        face = drive_face(model, rig, mesh, rig_source=rig_path, map_source=args.marker_map,
                          marker_map=read_marker_map(args.marker_map) if args.marker_map
                          else None)
        if args.marker is not None:
            labels, neutral = model_neutral_face(model)
            if args.marker not in labels:
                raise UsageError(f"--marker: {args.marker!r} is not a marker of {args.model} "
                                 f"(it has: {' '.join(labels)})")
            point = neutral[labels.index(args.marker)]
        else:
            point = np.asarray(args.xyz, dtype=np.float64)
        position = face.rig.to_mesh_frame(point)
        where = f"{args.model}'s marker frame"
    elif args.marker is not None:
        raise UsageError("--marker needs --model (the marker's neutral position is the model's)")
    else:
        position = np.asarray(args.xyz, dtype=np.float64)
    new_doc, entry = place_point(doc, mesh, args.name, position)
    with atomic_output(args.output, suffix=".json") as tmp:
        Path(tmp).write_text(json.dumps(mark_json(new_doc), indent=1) + "\n")
    print(f"{args.output}: {args.name} on triangle {entry['face']} (vertices "
          f"{' '.join(map(str, entry['triangle']))}, weights "
          f"{' '.join(f'{w:.4f}' for w in entry['weights'])}) at "
          f"{' '.join(f'{x:.2f}' for x in entry['position_mm'])} mesh mm, "
          f"{entry['distance_mm']:.2f} mm from the point given in {where}")
    return 0


# ----------------------------------------------------------------------------------------------
# experiment


def _grid(text: str) -> tuple[tuple[int, int, int], ...]:
    """'3x3/1,3x3/2,4x4/1' -> ((3, 3, 1), (3, 3, 2), (4, 4, 1))."""
    out = []
    for item in text.split(","):
        try:
            states, a = item.strip().split("/")
            na, nv = states.lower().split("x")
            out.append((int(na), int(nv), int(a)))
        except ValueError:
            raise UsageError(f"--grid: expected items like 3x3/1, got {item!r}") from None
    return tuple(out)


def cmd_experiment(args: argparse.Namespace) -> int:
    from dataclasses import replace

    from talkface.evaluation.experiment import ExperimentConfig, experiment_report

    tables = ("1", "2", "3") if args.table == "all" else (args.table,)
    cfg = ExperimentConfig(tables=tables, seed=args.seed)
    if args.ratio is not None:
        cfg = replace(cfg, ratio_table1=args.ratio, ratio_table3=args.ratio)
    if args.folds is not None:
        cfg = replace(cfg, n_sets_table1=args.folds, n_sets_table3=args.folds)
    if args.grid:
        cfg = replace(cfg, grid=_grid(args.grid))
    if args.kinds:
        cfg = replace(cfg, kinds=tuple(args.kinds.split(",")))
    if args.iterations:
        cfg = replace(cfg, n_iter=tuple(args.iterations))
    from talkface.io import check_output_folder

    check_output_folder(args.output, is_ours=_is_experiment_folder, what="report folder",
                        inputs=[args.corpus])
    doc, n_tasks = experiment_report(args.corpus, args.output, cfg, report_only=args.report_only,
                            n_jobs=args.jobs, scheduler=args.scheduler, progress=_progress(),
                            limit=args.utterances)
    for study, s in doc["studies"].items():
        best = sorted(s["methods"].items(), key=lambda kv: -kv[1]["metrics"]["r"]["mean"])
        print(f"{study}: " + "; ".join(f"{n} r={m['metrics']['r']['mean']:.3f}"
                                       for n, m in best[:8]))
    print(f"wrote {args.output / 'results.json'}, {args.output / 'report.md'} "
          f"({n_tasks} tasks, {doc['run_seconds']:.0f} s)")
    return 0


def _is_experiment_folder(path: Path) -> bool:
    """A folder talkface experiment wrote: its results.json, or only task files in tasks/."""
    from talkface.io import folder_is

    if (path / "results.json").is_file():
        import json

        try:
            doc = json.loads((path / "results.json").read_text(encoding="utf-8"))
        except (OSError, ValueError):
            return False
        return isinstance(doc, dict) and doc.get("schema") == "talkface-experiment-results"
    tasks = path / "tasks"
    others = [p for p in path.iterdir() if p.name != "tasks"]
    return (folder_is(path, ".talkface-experiment.json", "talkface-experiment")
            or (tasks.is_dir() and not others
                and all(p.suffix == ".json" for p in tasks.iterdir())))


# ----------------------------------------------------------------------------------------------
# demo


def cmd_demo(args: argparse.Namespace) -> int:
    import time

    from talkface.app.demo import is_demo_folder, run_demo
    from talkface.corpus import builtin_corpus_dir, check_corpus
    from talkface.io import check_output_folder

    if args.sentences < 1:
        raise UsageError(f"--sentences must be >= 1; got {args.sentences}")
    if not args.overwrite:
        check_output_folder(args.output, is_ours=is_demo_folder, what="demo folder",
                            force_hint=", an empty one, or add --overwrite to write into it")
    t0 = time.perf_counter()
    report = check_corpus(builtin_corpus_dir())
    print(report.format_summary())
    for p in report.problems:
        print(p, file=sys.stderr)
    if report.problems:
        return 1
    res = run_demo(args.output, n_sentences=args.sentences, model_dir=args.model,
                   deform=args.deform)
    print()
    print("\n".join(res["table"]))
    print(f"\ndemo: {len(res['outputs'])} files in {args.output} "
          f"({time.perf_counter() - t0:.0f} s): " + ", ".join(p.name for p in res["outputs"]))
    return 0


# ----------------------------------------------------------------------------------------------


def _add_overwrite(parser: argparse.ArgumentParser) -> None:
    """The one option that lets a command replace an output file talkface did not write."""
    parser.add_argument("--overwrite", action="store_true",
                        help="replace output files that exist and that talkface did not write "
                        "(its own earlier outputs, recognised from the file, are replaced "
                        "without it; anything else is refused before any work starts)")


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="talkface", description="Speech in, talking 3-D face out.")
    ap.add_argument("--version", action="version", version=f"talkface {__version__}")
    ap.add_argument("-v", "--verbose", action="store_true", help="log progress details")
    sub = ap.add_subparsers(dest="command", required=True)

    corpus = sub.add_parser("corpus", help="check or build an audio-visual corpus")
    csub = corpus.add_subparsers(dest="corpus_command", required=True)
    chk = csub.add_parser("check", help="validate a corpus folder and print its summary")
    chk.add_argument("dir", nargs="?", type=Path, help="corpus folder (default: built-in)")
    chk.set_defaults(func=cmd_corpus_check)
    bld = csub.add_parser("build", help="generate a corpus by articulatory synthesis (VTL)")
    bld.add_argument("out", type=Path)
    bld.add_argument("--sentences", type=int, default=320)
    bld.add_argument("--seed", type=int, default=1)
    bld.add_argument("--jobs", type=int, default=os.cpu_count() or 1)
    bld.add_argument("--no-timing-variation", action="store_true",
                     help="plain VTL gesture timing (no lip lead/lag or jitter)")
    bld.add_argument("--no-visual-only", action="store_true",
                     help="no smile/jaw-posture/eyebrow motion beyond VTL's geometry")
    bld.add_argument("--no-recording", action="store_true",
                     help="no head motion, jitter or gaps: recorded = truth")
    bld.add_argument("--noise", choices=["none", "white", "pink", "babble"], default="none")
    bld.add_argument("--snr", type=float, default=20.0, help="SNR in dB for --noise")
    bld.set_defaults(func=cmd_corpus_build)

    feats = sub.add_parser(
        "features", help="acoustic and optical features",
        usage="talkface features CORPUS [--jobs J] [--no-cache]\n"
              "       talkface features extract AUDIO -o OUT.npz [--deltas] [--log-energy]")
    feats.add_argument("target", nargs="+", metavar="CORPUS | extract AUDIO")
    feats.add_argument("-o", "--output", type=Path, help="output .npz (extract)")
    feats.add_argument("--deltas", action="store_true", help="also LPCC deltas (extract)")
    feats.add_argument("--log-energy", action="store_true", help="also log energy (extract)")
    feats.add_argument("--jobs", type=int, default=os.cpu_count() or 1)
    feats.add_argument("--no-cache", action="store_true", help="recompute everything")
    feats.add_argument("--cache-dir", type=Path, default=None)
    _add_overwrite(feats)
    feats.set_defaults(func=cmd_features)

    tr = sub.add_parser("train", help="train a talking-face model (DBN + optical transform)")
    tr.add_argument("corpus", type=Path)
    from talkface.app.options import add_config_options
    from talkface.dbn import KINDS, DBNConfig

    add_config_options(tr, DBNConfig, DBN_OPTIONS, choices={"kind": KINDS},
                       metavars={"n_states": ("NA", "NV")})
    tr.add_argument("-o", "--output", type=Path, required=True, help="model folder to write")
    tr.add_argument("--components", type=int, default=20, help="PCA dimensions of V_rpc")
    tr.add_argument("--variance", type=float, default=None,
                    help="choose the PCA size by variance fraction instead (e.g. 0.99)")
    tr.add_argument("--lms-seconds", type=float, default=120.0,
                    help="training speech for W_lms (the paper: 2 minutes)")
    tr.add_argument("--front-end", choices=("none", "cmvn", "cmvn+lsp-mean"), default="none",
                    help="per-utterance feature normalisation recorded in the model "
                         "(docs/voices.md)")
    tr.add_argument("--perturb", type=int, default=0, metavar="N",
                    help="add N voice-perturbed copies of each training utterance "
                         "(re-voiced, noise, rooms; docs/voices.md)")
    tr.add_argument("--perturb-seed", type=int, default=0)
    tr.add_argument("--warp", choices=("none", "ml"), default="none",
                    help="ml: warp each voice-perturbed copy's LSP frequencies to a first "
                    "model of the corpus's talker (speaker-adaptive VTLN); the model then "
                    "warps by default at synthesis (docs/voices.md)")
    tr.add_argument("--visual-deltas", action="store_true",
                    help="train the visual stream with deltas (needed by --trajectory mlpg)")
    tr.add_argument("--exclude", default="", help="comma-separated utterance ids to hold out")
    tr.add_argument("--holdout", type=int, default=0, help="hold out the last N utterances")
    tr.add_argument("--jobs", type=int, default=os.cpu_count() or 1)
    tr.add_argument("--scheduler", default=None,
                    help="run features and E-steps on the Dask cluster at this address "
                    "(tcp://host:8786); overrides --jobs")
    tr.set_defaults(func=cmd_train)

    from talkface.synthesis.inversion import DEFAULT_SMOOTH_HZ

    # = talkface.app.animate.DEFAULT_ADAPT (not imported: it would slow every command's start)
    DEFAULT_ADAPT = "none"
    DEFAULT_WARP = "ml"  # = talkface.app.animate.DEFAULT_WARP

    an = sub.add_parser("animate", help="speech in, talking face out (MP4, C3D, CSV, glb)")
    an.add_argument("speech", type=Path, help="WAV or FLAC, any rate (stereo is mixed down)")
    an.add_argument("--model", type=Path, required=True, help="a folder from talkface train")
    an.add_argument("--labels", type=Path, help="phone labels (.TextGrid or .lab; ARPAbet and IPA "
                    "are mapped); default: beside the speech file, else recognised")
    an.add_argument("--recognize", action="store_true",
                    help="recognise the phones from the audio even if labels exist")
    an.add_argument("--text", help="the words spoken (English): force-aligned through the CMU "
                    "dictionary by pocketsphinx")
    an.add_argument("--transcript", type=Path, help="a text file of the words spoken, as --text")
    an.add_argument("--phones", default="auto", choices=["auto", "pocketsphinx", "loop"],
                    help="recogniser for speech without labels or words: pocketsphinx "
                    "(English, any speaker), the model's phone loop (the voices it was trained "
                    "on), or auto: pocketsphinx for English (--language), else the loop "
                    "(docs/phones.md)")
    an.add_argument("--language", default="en", help="language of the speech (default en); "
                    "--phones auto uses the model's phone loop for any other")
    an.add_argument("-o", "--output", type=Path, help="the MP4 to write")
    an.add_argument("--markers", type=Path, help="also write the markers as C3D")
    an.add_argument("--csv", type=Path, help="also write the markers as CSV")
    an.add_argument("--glb", type=Path, help="also write the mesh animation as glTF binary "
                    "(the built-in face: its 52 ARKit-named morph targets)")
    an.add_argument("--arkit", type=Path, metavar="OUT.csv", help="also write the ARKit-52 "
                    "weights as a Live Link Face CSV (docs/exports.md)")
    an.add_argument("--arkit-rate", type=float, default=60.0, metavar="FPS",
                    help="rows per second of --arkit (default 60)")
    an.add_argument("--compare", type=Path, help="a recorded C3D shown beside the synthesis")
    an.add_argument("--method", default="dbn",
                    choices=["dbn", "ihmm", "chmm", "phmm", "baseline", "baseline-aligned",
                             "lsp-map"])
    an.add_argument("--trajectory", default="spline", choices=["spline", "posterior", "mlpg"])
    an.add_argument("--phone-map", type=Path, help="file of 'label phone' lines")
    an.add_argument("--smooth", type=float, default=DEFAULT_SMOOTH_HZ, metavar="HZ",
                    help="low-pass the synthesised motion at HZ (zero phase; default "
                    f"{DEFAULT_SMOOTH_HZ:g}; 0 = off, the paper's raw output)")
    an.add_argument("--adapt", default=DEFAULT_ADAPT, choices=["none", "fmllr"],
                    help="fmllr: adapt the audio chain to the speaker on the input itself "
                    "(unsupervised constrained MLLR, decode -> estimate -> decode; "
                    f"docs/voices.md); none: the unadapted chain (default {DEFAULT_ADAPT})")
    an.add_argument("--warp", choices=["none", "ml"], default=DEFAULT_WARP,
                    help="ml: warp the speech's LSP frequencies towards the model by the factor "
                    "of maximum likelihood (VTLN, for voices with another vocal tract length; "
                    f"before --adapt); none: as analysed (default {DEFAULT_WARP}; "
                    "docs/voices.md)")
    an.add_argument("--size", type=int, default=512, help="video height in pixels")
    an.add_argument("--mesh", type=Path, help="a face mesh file (default: the built-in face)")
    an.add_argument("--rig", type=Path, help="marker correspondences on the mesh, a "
                    "markers.json (default: the built-in face's)")
    an.add_argument("--marker-map", type=Path, help="file of 'marker point' lines: the face "
                    "point of each marker (default: the model's corpus.toml [markers.face])")
    an.add_argument("--deform", choices=["blendshape", "rbf"], default=None,
                    help="the face: the ARKit-52 blendshape face solved from the markers "
                    "(default with the built-in mesh) or the paper's RBF deformation (default "
                    "with --mesh); docs/face.md")
    _add_overwrite(an)
    an.set_defaults(func=cmd_animate)

    face = sub.add_parser("face", help="the face rig: place a new point on the mesh")
    fsub = face.add_subparsers(dest="face_command", required=True)
    fp = fsub.add_parser("place", help="add a point to a rig at the surface nearest to a "
                         "coordinate (writes its triangle and barycentric weights)")
    fp.add_argument("name", help="the new point's name (e.g. your marker's)")
    fp.add_argument("xyz", type=float, nargs="*", metavar="X Y Z",
                    help="the coordinate: mesh mm (X left, Y up, Z anterior), or with --model "
                    "the model's marker frame")
    fp.add_argument("--marker", help="with --model: take the coordinate from this marker on "
                    "the model's neutral face")
    fp.add_argument("--model", type=Path, help="map the coordinate through this model's "
                    "registration")
    fp.add_argument("--marker-map", type=Path, help="the model's marker map (see animate)")
    fp.add_argument("--rig", type=Path, help="the rig to extend (default: the built-in face's)")
    fp.add_argument("--mesh", type=Path, help="a face mesh file (default: the built-in face)")
    fp.add_argument("-o", "--output", type=Path, required=True, help="the new rig file")
    _add_overwrite(fp)
    fp.set_defaults(func=cmd_face_place)

    ex = sub.add_parser("experiment", help="the paper's Tables 1-3 and Figure 4 on a corpus")
    ex.add_argument("corpus", type=Path)
    ex.add_argument("-o", "--output", type=Path, required=True, help="report folder")
    ex.add_argument("--table", choices=["1", "2", "3", "all"], default="all")
    ex.add_argument("--ratio", type=float, default=None,
                    help="training:testing ratio (default: 1.875 for Table 1, 7 for Table 3)")
    ex.add_argument("--folds", type=int, default=None, help="number of test sets")
    ex.add_argument("--grid", default=None,
                    help="Table 3 grid, e.g. 3x3/1,3x3/2,4x4/1,4x4/2,4x4/3,3x3/0")
    ex.add_argument("--kinds", default=None, help="comma-separated: ihmm,chmm,phmm")
    ex.add_argument("--iterations", type=int, nargs=3, default=None,
                    metavar=("INIT", "ISOLATED", "EMBEDDED"), help="training iteration caps")
    ex.add_argument("--jobs", type=int, default=os.cpu_count() or 1)
    ex.add_argument("--scheduler", default=None, help="a Dask scheduler address (tcp://...)")
    ex.add_argument("--seed", type=int, default=0)
    ex.add_argument("--report-only", action="store_true",
                    help="write results.json and report.md from the finished tasks only")
    ex.add_argument("--utterances", type=int, default=None,
                    help="use only the first N utterances of the corpus")
    ex.set_defaults(func=cmd_experiment)

    demo = sub.add_parser("demo", help="the main job on the built-in corpus")
    demo.add_argument("-o", "--output", type=Path, default=Path("demo-output"))
    demo.add_argument("--sentences", type=int, default=2, help="held-out sentences to animate")
    demo.add_argument("--model", type=Path, default=None, help="default: the shipped C-HMM")
    demo.add_argument("--deform", choices=["blendshape", "rbf"], default="blendshape",
                      help="the face: the ARKit-52 blendshape face (default) or the paper's RBF")
    demo.add_argument("--overwrite", "--force", action="store_true",
                      help="write into an existing folder that is not a demo folder (files of "
                      "the demo's names in it are replaced)")
    demo.set_defaults(func=cmd_demo)
    return ap


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING,
                        format="talkface: %(message)s")
    try:
        return int(args.func(args) or 0)
    except UsageError as exc:
        print(f"talkface: {_one_line(exc)}", file=sys.stderr)
        return 2
    except TalkfaceError as exc:  # one line, whatever a file name or label holds
        print(f"talkface: {_one_line(exc)}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("talkface: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:  # output piped into head & co.
        sys.stderr.close()
        return 0
    except OSError as exc:  # a file error no reader or writer turned into a DataError
        import errno

        where = f"{exc.filename}: " if exc.filename is not None else ""
        full = exc.errno in (errno.ENOSPC, errno.EFBIG, errno.EDQUOT, errno.EROFS)
        # e.g. a library's own cache (numba) on a full disk
        print(f"talkface: {where}{'cannot write: ' if full else ''}{exc.strerror or exc}"
              f"{' (no space left or a file-size limit?)' if full else ''}", file=sys.stderr)
        return 1
    except MemoryError:
        print("talkface: out of memory (an input is far larger than it should be?)",
              file=sys.stderr)
        return 1
    except Exception as exc:  # a bug: still one line, the traceback only with -v
        if args.verbose:
            raise
        print(f"talkface: internal error: {type(exc).__name__}: {_one_line(exc)[:300]} (a bug; "
              "run with -v for the traceback and report it)", file=sys.stderr)
        return 1


def _one_line(exc: BaseException) -> str:
    text = " ".join(str(exc).split())
    return text if len(text) <= 600 else text[:597] + "..."


if __name__ == "__main__":
    sys.exit(main())
