#!/usr/bin/env python3
"""Generate talkface's built-in audio-visual corpus by articulatory synthesis (VocalTractLab).

    python tools/vtl_corpus/generate.py OUT --sentences 320 --seed 1 --jobs 2

Per utterance: a German-like sentence (phonology.py) becomes a VTL segment sequence, VTL turns
it into a gestural score, the score's timing is varied (score.py), and from the edited score VTL
gives both the audio and the tract states whose lip surfaces and jaw carry a 20-marker face
(face.py). Visual-only motion and a motion-capture recording layer (recording.py) are added;
the clean truth is stored beside the recording. Output: OUT/<id>.flac, <id>.c3d, <id>.TextGrid,
OUT/truth/<id>.c3d (clean, head-fixed), truth/<id>.json (edits and measurements), neutral.c3d,
corpus.toml.

Everything is seeded: the same arguments give bit-identical files, in any order and with any
number of jobs. A rerun skips utterances already finished (truth/<id>.json is written last).

This program is GPL-3.0 (it uses vocaltractlab-cython); talkface runs it as a separate process
and never imports it.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import sys
import tempfile
from dataclasses import asdict
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

import vocaltractlab_cython as vtl  # noqa: E402
from face import MARKERS, ROLES, markers_from_state, markers_from_states, standard_state  # noqa: E402
from face import vtl_to_marker_frame  # noqa: E402
from phonology import INVENTORY, SILENCE, SentenceMaker, Segment, to_vtl_segments  # noqa: E402
from recording import RecordingConfig, VisualOnlyConfig, add_visual_only, record  # noqa: E402
from score import BILABIALS, TimingConfig, adjust_labels, edit_score, lip_gesture_intervals  # noqa: E402
from writers import commit, write_c3d, write_flac, write_textgrid, write_toml  # noqa: E402

GENERATOR_VERSION = 2  # 2: closed-lips neutral face
SR = 44100
FRAME_RATE = 120.0
AUDIO_GAIN = 4.0  # VTL's output peaks near 0.1-0.2 full scale
MIN_LIP_MOTION_MM = 1.0


def read_tract_file(path: str) -> tuple[np.ndarray, float]:
    """VTL tract-sequence file -> (n_states, 19) tract parameters and the state rate in Hz."""
    lines = [ln for ln in Path(path).read_text().splitlines() if ln and not ln.startswith("#")]
    n = int(lines[1])
    tract = np.array([[float(x) for x in lines[2 + 2 * i + 1].split()] for i in range(n)])
    c = vtl.get_constants()
    return tract, c["sr_audio"] / c["n_samples_per_state"]


def states_at(tract: np.ndarray, rate: float, times: np.ndarray) -> np.ndarray:
    """Linear interpolation of tract parameters at ``times`` (s)."""
    src = np.arange(len(tract)) / rate
    return np.stack([np.interp(times, src, tract[:, j]) for j in range(tract.shape[1])], 1)


def closing_leads(aperture: np.ndarray, phones: list[str], bounds: np.ndarray) -> list[float]:
    """Lead (s) of the lip-closing onset before the label start of each bilabial (+ = lips first).

    The onset is where the closing velocity first exceeds 20 % of its peak in the 300 ms before
    the label start (linear interpolation between frames).
    """
    v = np.gradient(aperture) * FRAME_RATE
    leads = []
    for i, p in enumerate(phones):
        if p not in BILABIALS or (i > 0 and phones[i - 1] in BILABIALS):
            continue
        s = bounds[i]
        lo, hi = max(0, int((s - 0.3) * FRAME_RATE)), min(len(v) - 1, int((s + 0.06) * FRAME_RATE))
        if hi - lo < 4:
            continue
        seg = v[lo:hi + 1]
        k = int(np.argmin(seg))
        peak = seg[k]
        if peak > -5.0:  # mm/s: no real closing movement
            continue
        thr = 0.2 * peak
        j = k
        while j > 0 and seg[j - 1] < thr:
            j -= 1
        if j == 0:
            t_on = lo / FRAME_RATE
        else:  # crossing between j-1 (above threshold) and j (below)
            f = (seg[j - 1] - thr) / (seg[j - 1] - seg[j])
            t_on = (lo + j - 1 + f) / FRAME_RATE
        leads.append(float(s - t_on))
    return leads


def make_utterance(job: dict) -> dict:
    out = Path(job["out"])
    uid = job["id"]
    ss = np.random.SeedSequence([job["seed"], 1, job["index"]])
    rng_score, rng_vis, rng_rec = (np.random.default_rng(s) for s in ss.spawn(3))
    segs = [Segment(*s) for s in job["segments"]]
    timing = TimingConfig(**job["timing"])
    with tempfile.TemporaryDirectory() as tmp:
        seg_file, ges_plain, ges_edit = (os.path.join(tmp, n) for n in ("s.seg", "p.ges", "e.ges"))
        Path(seg_file).write_text(to_vtl_segments(segs))
        vtl.phoneme_file_to_gesture_file(seg_file, ges_plain)
        plain_xml = Path(ges_plain).read_text()
        edit_xml, edits = edit_score(plain_xml, rng_score, timing)
        Path(ges_edit).write_text(edit_xml)
        vtl.gesture_file_to_motor_file(ges_plain, os.path.join(tmp, "p.tract"))
        vtl.gesture_file_to_motor_file(ges_edit, os.path.join(tmp, "e.tract"))
        tract_p, rate = read_tract_file(os.path.join(tmp, "p.tract"))
        tract_e, _ = read_tract_file(os.path.join(tmp, "e.tract"))
        audio = vtl.gesture_file_to_audio(ges_edit) * AUDIO_GAIN
    phones = [s.phone for s in segs]
    bounds = np.concatenate([[0.0], np.cumsum([s.duration_s for s in segs])])
    bounds = adjust_labels(phones, bounds, tract_p[:, 5], tract_e[:, 5], rate,
                           lip_gesture_intervals(plain_xml), lip_gesture_intervals(edit_xml))
    peak = float(np.max(np.abs(audio)))
    if peak >= 1.0:
        raise RuntimeError(f"{uid}: audio clips (peak {peak:.2f}); lower AUDIO_GAIN")
    duration = len(audio) / SR
    bounds[-1] = min(bounds[-1], duration)
    n_frames = int(np.floor(duration * FRAME_RATE + 1e-9)) + 1
    times = np.arange(n_frames) / FRAME_RATE
    states = states_at(tract_e, rate, times)
    head_fixed = markers_from_states(states)
    truth, visual = add_visual_only(head_fixed, rng_vis, VisualOnlyConfig(**job["visual"]))
    lips = [MARKERS.index(m) for m in ROLES["lips"]]
    motion = float(np.max(np.linalg.norm(np.ptp(truth[:, lips], axis=0), axis=-1)))
    if motion < MIN_LIP_MOTION_MM:
        raise RuntimeError(f"{uid}: lip markers move only {motion:.2f} mm; refusing to write it")
    recorded, rec = record(truth, rng_rec, RecordingConfig(**job["recording"]))
    ul, ll = MARKERS.index("UL"), MARKERS.index("LL")
    aperture = np.linalg.norm(truth[:, ul] - truth[:, ll], axis=1)
    leads = closing_leads(aperture, phones, bounds)

    (out / "truth").mkdir(parents=True, exist_ok=True)
    finals = [out / f"{uid}.flac", out / f"{uid}.c3d", out / f"{uid}.TextGrid",
              out / "truth" / f"{uid}.c3d"]
    tmps = [write_flac(finals[0], audio, SR),
            write_c3d(finals[1], recorded, MARKERS, FRAME_RATE),
            write_textgrid(finals[2], phones, bounds),
            write_c3d(finals[3], truth, MARKERS, FRAME_RATE)]
    info = {
        "id": uid, "phones": phones, "label_bounds_s": np.round(bounds, 6).tolist(),
        "duration_s": duration, "n_frames": n_frames, "edits": edits, "visual_only": visual,
        "recording": rec, "bilabial_leads_s": leads, "lip_motion_mm": motion,
        "audio_peak": peak, "ld_cm": np.round(states[:, 5], 6).tolist(),
    }
    info_final = out / "truth" / f"{uid}.json"
    info_tmp = info_final.with_name(f".{info_final.name}.part")
    info_tmp.write_text(json.dumps(info, indent=1))
    commit(tmps + [info_tmp], finals + [info_final])
    return {"id": uid, "duration_s": duration}


def plan_sentences(n: int, seed: int, min_s: float, max_s: float) -> list[list[tuple]]:
    rng = np.random.default_rng(np.random.SeedSequence([seed, 0]))
    maker = SentenceMaker(rng)
    out = []
    for _ in range(n):
        # The sentence maker's target excludes the leading and trailing silences (~0.45 s).
        segs = maker.sentence(float(rng.uniform(min_s, max_s)) - 0.45)
        out.append([(s.phone, s.duration_s, s.start_of_word, s.stressed) for s in segs])
    return out


NEUTRAL_LIP_DISTANCE_CM = 0.0  # a relaxed face with the lips just touching


def write_neutral(out: Path, seed: int, recording: dict) -> None:
    """The neutral take: VTL's standard tract shape with the lips closed, recorded still.

    Labs record the neutral face relaxed with the lips closed, and a face mesh is modelled with
    a closed mouth; VTL's standard shape has the lips 9.5 mm apart, so LD is set to 0.
    (Generator version 1 used the open standard shape; the utterances are the same in both.)
    """
    state = standard_state()
    state[5] = NEUTRAL_LIP_DISTANCE_CM
    neutral = vtl_to_marker_frame(markers_from_state(state))
    still = np.repeat(neutral[None], 60, axis=0)
    rng = np.random.default_rng(np.random.SeedSequence([seed, 2]))
    cfg = RecordingConfig(**{**recording, "gaps_per_utterance": 0.0})
    rec, _ = record(still, rng, cfg)
    (out / "truth").mkdir(parents=True, exist_ok=True)
    commit([write_c3d(out / "neutral.c3d", rec, MARKERS, FRAME_RATE),
            write_c3d(out / "truth" / "neutral.c3d", still, MARKERS, FRAME_RATE)],
           [out / "neutral.c3d", out / "truth" / "neutral.c3d"])


def add_noise(out: Path, ids: list[str], kind: str, snr_db: float, seed: int) -> None:
    """Mix noise into every utterance at ``snr_db``; the clean audio goes to truth/<id>.flac."""
    import soundfile as sf

    clean = {}
    for uid in ids:
        src = out / "truth" / f"{uid}.flac"
        if not src.exists():
            os.replace(out / f"{uid}.flac", src)
        clean[uid], _ = sf.read(str(src))
    for k, uid in enumerate(ids):
        rng = np.random.default_rng(np.random.SeedSequence([seed, 3, k]))
        y = clean[uid]
        if kind == "white":
            n = rng.standard_normal(len(y))
        elif kind == "pink":
            spec = np.fft.rfft(rng.standard_normal(len(y)))
            f = np.arange(len(spec))
            spec[1:] /= np.sqrt(f[1:])
            spec[0] = 0
            n = np.fft.irfft(spec, len(y))
        else:  # babble: four other talkers' utterances of this corpus, summed
            others = rng.choice([i for i in ids if i != uid], size=min(4, len(ids) - 1),
                                replace=False)
            n = np.zeros(len(y))
            for o in others:
                z = np.resize(clean[str(o)], len(y))
                n += np.roll(z, int(rng.integers(len(y))))
        p_s, p_n = np.mean(y ** 2), np.mean(n ** 2)
        mixed = y + n * np.sqrt(p_s / (p_n * 10 ** (snr_db / 10)))
        mixed /= max(1.0, float(np.max(np.abs(mixed))) / 0.99)
        tmp = write_flac(out / f"{uid}.flac", mixed, SR)
        os.replace(tmp, out / f"{uid}.flac")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("out", type=Path)
    ap.add_argument("--sentences", type=int, default=320)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--jobs", type=int, default=max(1, (os.cpu_count() or 1)))
    ap.add_argument("--min-duration", type=float, default=2.0)
    ap.add_argument("--max-duration", type=float, default=3.0)
    ap.add_argument("--no-timing-variation", action="store_true")
    ap.add_argument("--no-visual-only", action="store_true")
    ap.add_argument("--no-recording", action="store_true")
    ap.add_argument("--noise", choices=["none", "white", "pink", "babble"], default="none")
    ap.add_argument("--snr", type=float, default=20.0)
    ap.add_argument("--name", default="vtl-de")
    ap.add_argument("--no-progress", action="store_true")
    ap.add_argument("--only", default="",
                    help="comma-separated utterance ids to (re)generate, e.g. utt0001,utt0002; "
                         "the sentences are still planned for the whole corpus, so the files are "
                         "identical to those of a full run (no corpus.toml is written)")
    args = ap.parse_args(argv)

    out: Path = args.out
    out.mkdir(parents=True, exist_ok=True)
    timing = asdict(TimingConfig(enabled=not args.no_timing_variation))
    visual = asdict(VisualOnlyConfig(enabled=not args.no_visual_only))
    recording = asdict(RecordingConfig(enabled=not args.no_recording))
    settings = {
        "generator_version": GENERATOR_VERSION, "sentences": args.sentences, "seed": args.seed,
        "min_duration_s": args.min_duration, "max_duration_s": args.max_duration,
        "timing": timing, "visual": visual, "recording": recording,
        "noise": args.noise, "snr_db": args.snr,
    }
    settings_path = out / ".generator.json"
    if settings_path.exists():
        old = json.loads(settings_path.read_text())
        if old != json.loads(json.dumps(settings)):
            print(f"error: {out} holds a corpus generated with other settings; "
                  "use an empty folder", file=sys.stderr)
            return 2
    else:
        settings_path.write_text(json.dumps(settings, indent=1))

    plan = plan_sentences(args.sentences, args.seed, args.min_duration, args.max_duration)
    ids = [f"utt{k + 1:04d}" for k in range(args.sentences)]
    jobs = [{"out": str(out), "id": uid, "index": k, "seed": args.seed, "segments": plan[k],
             "timing": timing, "visual": visual, "recording": recording}
            for k, uid in enumerate(ids) if not (out / "truth" / f"{uid}.json").exists()]
    if args.only:
        only = set(args.only.split(","))
        unknown = only - set(ids)
        if unknown:
            print(f"error: --only names unknown ids {sorted(unknown)}", file=sys.stderr)
            return 2
        jobs = [j for j in jobs if j["id"] in only]
    skipped = len(ids) - len(jobs)
    from tqdm import tqdm

    bar = tqdm(total=len(ids), initial=skipped, desc="synthesising", unit="utt",
               disable=args.no_progress, file=sys.stderr)
    if jobs:
        if args.jobs > 1:
            with mp.get_context("spawn").Pool(min(args.jobs, len(jobs))) as pool:
                for _ in pool.imap_unordered(make_utterance, jobs):
                    bar.update(1)
        else:
            for j in jobs:
                make_utterance(j)
                bar.update(1)
    bar.close()
    if args.only:
        return 0
    if not (out / "neutral.c3d").exists():
        write_neutral(out, args.seed, recording)
    if args.noise != "none" and not (out / ".noise-done").exists():
        add_noise(out, ids, args.noise, args.snr, args.seed)
        (out / ".noise-done").write_text("")
    write_manifest(out, args, ids, settings)
    print(f"corpus: {len(ids)} utterances in {out} ({skipped} already there, "
          f"{len(jobs)} synthesised)", file=sys.stderr)
    return 0


def write_manifest(out: Path, args, ids: list[str], settings: dict) -> None:
    used = set()
    for uid in ids:
        used.update(json.loads((out / "truth" / f"{uid}.json").read_text())["phones"])
    inventory = [p for p in INVENTORY if p in used] + [SILENCE]
    doc = {
        "format": "talkface-corpus",
        "format_version": 1,
        "name": args.name,
        "speaker": "VocalTractLab 2.x speaker JD3 (synthetic adult male)",
        "language": "de",
        "description": "Built-in audio-visual corpus: articulatory synthesis of German-like "
                       "sentences; audio and lip/jaw geometry from the same simulated tract.",
        "markers": {
            "units": "mm", "frame_rate_hz": FRAME_RATE, "labels": MARKERS,
            "up_axis": "y", "forward_axis": "z",
            "head_reference": ROLES["head_reference"], "nose_ridge": ROLES["nose_ridge"],
            "head_size_pair": ROLES["head_size_pair"], "eyebrows": ROLES["eyebrows"],
            "lips": ROLES["lips"], "jaw": ROLES["jaw"], "cheeks": ROLES["cheeks"],
            "lip_width_pair": ROLES["lip_width_pair"],
            "lip_height_pair": ROLES["lip_height_pair"],
        },
        "neutral": {"file": "neutral.c3d"},
        "phones": {"tier": "phones", "alphabet": "SAMPA (German)", "silence": [SILENCE],
                   "inventory": inventory},
        "truth": {"folder": "truth", "markers": "head-fixed clean markers, same labels and rate",
                  "audio": "truth/<id>.flac holds the clean audio when noise was added"},
        "provenance": {
            "generator": "tools/vtl_corpus/generate.py (GPL-3.0)",
            "generator_version": GENERATOR_VERSION,
            "vocaltractlab_cython": _vtl_version(),
            "seed": args.seed, "sentences": args.sentences,
            "timing_variation": settings["timing"]["enabled"],
            "visual_only_motion": settings["visual"]["enabled"],
            "recording_layer": settings["recording"]["enabled"],
            "noise": args.noise, "snr_db": args.snr,
            "command": f"talkface corpus build OUT --sentences {args.sentences} "
                       f"--seed {args.seed}",
        },
    }
    write_toml(out / "corpus.toml", doc)


def _vtl_version() -> str:
    from importlib.metadata import version

    try:
        return version("vocaltractlab-cython")
    except Exception:
        return "unknown"


if __name__ == "__main__":
    sys.exit(main())
