"""Phone error rates of the two phone sources of ``talkface animate``, on real recordings.

For every real recording with hand-placed phone labels (``../shared/realdata/speech``: mary,
bobby in its three file formats; the CMU ARCTIC fixture ``tests/fixtures/arctic``) and for the
built-in corpus's held-out synthetic sentences (the one voice the model was trained on), the
phones of

* the model's phone loop (``talkface.dbn.recognition``, the shipped C-HMM and its bigram),
* pocketsphinx allphone (en-US acoustic model + phone LM, ``talkface.features.phones``),
* pocketsphinx forced alignment of the words (the CMU dictionary; the recording's text),

(and the ARCTIC sentence degraded: telephone band, white noise at 20 and 10 dB SNR)
are scored against the labels after mapping everything onto one common set, the model's
phones (labels and pocketsphinx's ARPAbet through ``data/phones/*.map``): PER = (S + D + I) /
N with silence removed. For ARPAbet references pocketsphinx is also scored in ARPAbet (39
phones, stress removed), which shows what the map merges. The aligner's phone start times are
compared with the hand-placed boundaries (phones paired by a minimum-edit alignment). What a
phone source costs the face: the RMS distance of the markers synthesised from its phones from
those synthesised from the hand labels (same audio, shipped model and path as ``animate``).

Run: ``PYTHONPATH=src .venv/bin/python bench/phones.py``; the last lines are the headline.
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS"):
    os.environ[_var] = "1"

import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
# the real recordings (not part of the project): TALKFACE_REALDATA, else ../shared/realdata
REALDATA = Path(os.environ.get("TALKFACE_REALDATA", REPO.parent / "shared" / "realdata")) / "speech"
ARCTIC = REPO / "tests" / "fixtures" / "arctic"

#: (name, audio, labels, words spoken, alphabet of the labels)
RECORDINGS = (
    ("mary", REALDATA / "mary.wav", REALDATA / "mary.TextGrid", "mary rolled the barrel", "IPA"),
    ("bobby", REALDATA / "bobby.wav", REALDATA / "bobby_phones.TextGrid",
     "bobby ripped the ledger", "ARPAbet"),
    ("bobby 16 kHz stereo", REALDATA / "bobby_16bit_16khz_2ch.wav",
     REALDATA / "bobby_phones.TextGrid", "bobby ripped the ledger", "ARPAbet"),
    ("bobby 48 kHz 32-bit", REALDATA / "bobby_32bit_48khz.wav",
     REALDATA / "bobby_phones.TextGrid", "bobby ripped the ledger", "ARPAbet"),
    ("arctic_a0009", ARCTIC / "arctic_a0009.wav", ARCTIC / "arctic_a0009_phone.lab",
     "he turned sharply and faced gregson across the table", "ARPAbet"),
)


def reference(path: Path):
    """Hand labels; bobby's one "PT" interval (the p and t of "ripped", labelled as one) is
    split into P and T halves so that it is scored as the two phones it holds."""
    from talkface.corpus.formats import Segment, read_labels

    out = []
    for s in read_labels(path):
        if s.label == "PT":
            mid = (s.start + s.end) / 2
            out += [Segment("P", s.start, mid), Segment("T", mid, s.end)]
        else:
            out.append(s)
    return out


def to_model(segs, phones):
    from talkface.features.phones import map_segments

    return map_segments(segs, phones)[0]


def arpabet39(segs):
    from talkface.corpus.formats import Segment

    return [Segment(s.label.upper().rstrip("012"), s.start, s.end) for s in segs]


def features(y, sr):
    from talkface.features.acoustic import acoustic_features, default_n_frames

    return acoustic_features(y, sr, n_frames=default_n_frames(len(y), sr))


def loop_segments(model, ac):
    """The phone loop's segments in seconds (frames at 120 Hz, as animate decodes them)."""
    from talkface.app.animate import recognize_loop
    from talkface.corpus.formats import Segment

    return [Segment(p, a / 120.0, b / 120.0) for p, a, b in recognize_loop(model, ac["lpcc"])]


def face(model, ac, segs):
    """The markers animate synthesises from these phones (C-HMM spline, default low-pass)."""
    from talkface.features.pipeline import frame_segments
    from talkface.model import synthesize
    from talkface.synthesis.inversion import DEFAULT_SMOOTH_HZ

    phones = [p for p, _, _ in frame_segments(segs, len(ac["lpcc"]))]
    return synthesize(model, ac["lpcc"], ac["lsp"], phones, smooth_hz=DEFAULT_SMOOTH_HZ).markers


def main() -> int:
    from talkface.app.demo import default_model_dir
    from talkface.audio import load_audio
    from talkface.evaluation.phones import boundary_errors, phone_error_rate
    from talkface.features.phones import align_english, recognize_english
    from talkface.model import TalkingFaceModel

    model = TalkingFaceModel.load(default_model_dir())
    phones = model.phones
    rows = []
    totals = {k: [0, 0] for k in ("loop", "pocketsphinx", "aligned")}
    timing = {"loop": 0.0, "pocketsphinx": 0.0}
    bounds = []
    seconds = 0.0
    real = [r for r in RECORDINGS if r[1].is_file() and r[2].is_file()]
    missing = [r[0] for r in RECORDINGS if r not in real]
    cases = [(name, load_audio(audio), labels, words, alphabet)
             for name, audio, labels, words, alphabet in real]
    # the same ARCTIC speech degraded: telephone band, white noise (seeded) at 20 and 10 dB SNR
    degraded = []
    if ARCTIC.is_dir():
        import soxr

        y, sr = load_audio(ARCTIC / "arctic_a0009.wav")
        rng = np.random.default_rng(10)
        noise = rng.standard_normal(len(y))
        degraded.append(("  8 kHz telephone", (soxr.resample(y, sr, 8000), 8000)))
        for snr in (20, 10):
            gain = np.sqrt(np.mean(y ** 2) / np.mean(noise ** 2) / 10 ** (snr / 10))
            degraded.append((f"  white noise {snr} dB", (y + gain * noise, sr)))
        labels, words = ARCTIC / "arctic_a0009_phone.lab", RECORDINGS[-1][3]
        cases += [(name, ysr, labels, words, "ARPAbet") for name, ysr in degraded]
    degraded_names = {name for name, _ in degraded}
    for name, (y, sr), labels, words, alphabet in cases:
        seconds += len(y) / sr
        ref_native = reference(labels)
        ref = to_model(ref_native, phones)
        t0 = time.perf_counter()
        ac = features(y, sr)
        loop = loop_segments(model, ac)
        t1 = time.perf_counter()
        sphinx_native = recognize_english(y, sr)
        t2 = time.perf_counter()
        timing["loop"] += t1 - t0
        timing["pocketsphinx"] += t2 - t1
        sphinx = to_model(sphinx_native, phones)
        aligned = to_model(align_english(y, sr, words), phones)
        row = {"name": name, "n": len([s for s in ref if s.label != "sil"])}
        for key, hyp in (("loop", loop), ("pocketsphinx", sphinx), ("aligned", aligned)):
            e, n = phone_error_rate(ref, hyp)
            row[key] = e / n
            if name not in degraded_names:  # the totals are over the recordings as they are
                totals[key][0] += e
                totals[key][1] += n
        # what each phone source costs the face: RMS distance (mm) of its markers from the
        # markers synthesised from the hand labels (the same audio, model and path)
        truth = face(model, ac, ref)
        for key, hyp in (("loop", loop), ("pocketsphinx", sphinx), ("aligned", aligned)):
            row["face_" + key] = float(np.sqrt(np.mean((face(model, ac, hyp) - truth) ** 2)))
        if alphabet == "ARPAbet":
            e, n = phone_error_rate(arpabet39(ref_native), arpabet39(sphinx_native))
            row["arpabet"] = e / n
        b = boundary_errors(ref, aligned)
        row["bound_ms"] = 1000 * float(np.median(b))
        row["within20"] = float(np.mean(b <= 0.020))
        if name not in degraded_names:
            bounds.append(b)
        rows.append(row)
    # the built-in voice (the only one the phone loop was trained on), held-out sentences
    from talkface.corpus import builtin_corpus_dir, load_corpus
    from talkface.corpus.formats import read_labels

    builtin = {k: [0, 0] for k in ("loop", "pocketsphinx")}
    try:
        corpus = load_corpus(builtin_corpus_dir())
        held = [u for u in corpus.utterances if u.id in set(model.meta.get("held_out", []))]
    except Exception as exc:  # the built-in corpus is generated on first use
        print(f"(built-in corpus unavailable: {exc})")
        held = []
    for utt in held:
        y, sr = load_audio(utt.audio)
        ref = to_model(read_labels(utt.labels), phones)
        for key, hyp in (("loop", loop_segments(model, features(y, sr))),
                         ("pocketsphinx", to_model(recognize_english(y, sr), phones))):
            e, n = phone_error_rate(ref, hyp)
            builtin[key][0] += e
            builtin[key][1] += n

    print("phone error rate, common set = the model's phones (German SAMPA), silence removed")
    print(f"{'recording':<22}{'phones':>7}{'loop':>8}{'pocketsphinx':>14}{'aligned':>9}"
          f"{'psphinx ARPAbet':>17}{'align |dt| median':>19}{'<=20 ms':>9}")
    for r in rows:
        arp = f"{r['arpabet']:.2f}" if "arpabet" in r else "-"
        print(f"{r['name']:<22}{r['n']:>7}{r['loop']:>8.2f}{r['pocketsphinx']:>14.2f}"
              f"{r['aligned']:>9.2f}{arp:>17}{r['bound_ms']:>16.1f} ms{r['within20']:>9.0%}")
    if missing:
        print(f"(absent, not measured: {', '.join(missing)})")
    print("face from these phones: RMS distance (mm) from the face synthesised from the hand "
          "labels")
    print(f"{'recording':<22}{'loop':>8}{'pocketsphinx':>14}{'aligned':>9}")
    for r in rows:
        print(f"{r['name']:<22}{r['face_loop']:>8.2f}{r['face_pocketsphinx']:>14.2f}"
              f"{r['face_aligned']:>9.2f}")
    if held:
        print(f"{'built-in, held out':<22}{builtin['loop'][1]:>7}"
              f"{builtin['loop'][0] / builtin['loop'][1]:>8.2f}"
              f"{builtin['pocketsphinx'][0] / builtin['pocketsphinx'][1]:>14.2f}"
              f"{'-':>9}   ({len(held)} synthetic sentences, the loop's own voice)")
    if not rows:
        print("no real recordings found")
        return 1
    allb = np.concatenate(bounds)
    print(f"speed over the rows above ({seconds:.1f} s of speech): pocketsphinx / loop "
          f"time = {timing['pocketsphinx'] / timing['loop']:.2f}")
    print(f"aligned phone starts within 20 ms of the hand labels: {np.mean(allb <= 0.02):.0%} "
          f"of {len(allb)}")
    plain = [r for r in rows if r["name"] not in degraded_names]
    for key in ("loop", "pocketsphinx", "aligned"):
        print(f"PER real speech, {key}: {totals[key][0] / totals[key][1]:.3f} "
              f"({totals[key][0]} / {totals[key][1]}); face RMS from the hand-label face "
              f"{np.mean([r['face_' + key] for r in plain]):.2f} mm")
    return 0


if __name__ == "__main__":
    sys.exit(main())
