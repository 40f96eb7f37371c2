"""Time to compute every feature of the built-in corpus from a cold cache, against a reference.

talkface: ``talkface.features.pipeline.corpus_features`` with an empty cache folder and
``--jobs`` worker processes (default 2): audio decoding, LPC/LSP/LPCC at 120 Hz (vectorised
framing, numba Levinson-Durbin and LSP root search), the five optical preprocessing steps and
the displacements, written to the cache.

Reference, measured in the same run on the same utterances, the same number of processes and
the same batches of utterances per task: the same pipeline with the acoustic features computed
by plain library calls frame by frame (``acoustic_features_reference``: numpy
autocorrelation, pysptk's levdur, lpc2lsp and lpc2c per frame); the optical part is the same
code in both, so the ratio is the acoustic speed-up diluted by the shared work.  Both sides
run with one BLAS thread per process.

Second line pair: the acoustic features alone (decoded audio in memory, one process), the
batched path (framing, autocorrelation, Levinson-Durbin and the LSP root search over all
frames of an utterance at once) against the same frame-by-frame reference.

Every time is reported twice, measured in the same run: wall clock, and CPU seconds of this
process and of its worker processes (``time.process_time`` plus
``resource.getrusage(RUSAGE_CHILDREN)``, the workers counted once the pool has been shut down
and they have been reaped).  On a shared machine the wall clock also counts other people's
jobs; the CPU time does not (to within the cache misses they cause), so its ratio is the one
that carries over to another machine.

Run: ``.venv/bin/python bench/features.py [CORPUS] [--jobs 2] [--limit N]``.
"""

from __future__ import annotations

import argparse
import resource
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def _clock() -> tuple[float, float]:
    """(wall seconds, CPU seconds of this process and of its reaped children)."""
    kids = resource.getrusage(resource.RUSAGE_CHILDREN)
    return time.perf_counter(), time.process_time() + kids.ru_utime + kids.ru_stime


def _since(start: tuple[float, float]) -> tuple[float, float]:
    now = _clock()
    return now[0] - start[0], now[1] - start[1]


def _reference_batch(batch):
    from talkface.parallel import one_blas_thread

    with one_blas_thread():  # as the talkface side: once per batch of utterances
        return [_reference_features(*args) for args in batch]


def _reference_features(utt, neutral, roles, config):
    from talkface.audio import load_audio
    from talkface.features.acoustic import acoustic_features_reference
    from talkface.features.optical import clean_markers, displacements

    y, sr = load_audio(utt.audio)
    rec = utt.markers()
    clean = clean_markers(rec.select(list(roles.labels)), neutral.select(list(roles.labels)),
                          roles, config.optical)
    T = clean.markers.shape[0]
    displacements(clean.markers, clean.neutral)
    utt.segments()
    try:
        ac = acoustic_features_reference(y, sr, n_frames=T, config=config.acoustic)
    except RuntimeError:  # pysptk's lpc2lsp gives up on some frames (see docs/features-acoustic)
        return -1
    return ac["lsp"].shape[0]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("corpus", nargs="?", default=str(REPO / "data" / "vtl-de"))
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--limit", type=int, default=None, help="only the first N utterances")
    ap.add_argument("--acoustic", type=int, default=40,
                    help="utterances for the acoustic-only comparison")
    args = ap.parse_args(argv)

    from talkface.corpus import load_corpus
    from talkface.features.pipeline import FeatureConfig, _batches, _roles_for, corpus_features

    corpus = load_corpus(args.corpus)
    ids = [u.id for u in corpus.utterances][: args.limit]
    # warm the numba caches once so that neither side pays the compile
    with tempfile.TemporaryDirectory() as warm:
        corpus_features(corpus, ids=ids[:1], cache_dir=warm)
    with tempfile.TemporaryDirectory() as cache:
        t0 = _clock()
        feats, failures, _ = corpus_features(corpus, ids=ids, n_jobs=args.jobs, cache_dir=cache)
        t_fast, c_fast = _since(t0)
    if failures:
        print(f"error: {len(failures)} utterances failed: {next(iter(failures.values()))}",
              file=sys.stderr)
        return 1
    roles, neutral, cfg = _roles_for(corpus), corpus.neutral(), FeatureConfig()
    utts = [u for u in corpus.utterances if u.id in set(ids)]
    from talkface.parallel import open_pool

    t0 = _clock()
    with open_pool(args.jobs) as pool:  # the same batches as corpus_features
        batches = _batches([(u, neutral, roles, cfg) for u in utts], pool.n_workers)
        n = [k for done in pool.map(_reference_batch, [(b,) for b in batches]) for k in done]
    t_ref, c_ref = _since(t0)
    (t_ac, c_ac), (t_ac_ref, c_ac_ref), n_ac = _acoustic_only(utts[: args.acoustic])
    failed = sum(1 for k in n if k < 0)
    frames = sum(f.n_frames for f in feats.values())
    print(f"{len(feats)} utterances, {frames} frames ({frames / 120:.0f} s of speech), "
          f"{args.jobs} processes")
    print(f"talkface (cold cache): {t_fast:.1f} s wall, {c_fast:.1f} s CPU; reference "
          f"(frame-by-frame pysptk acoustic features, same optical code): {t_ref:.1f} s wall, "
          f"{c_ref:.1f} s CPU (CPU: this process and its {args.jobs} workers); pysptk's lpc2lsp "
          f"gave up on {failed} of {len(utts)} utterances (they count with the time spent until "
          f"it did)")
    print(f"features seconds for the built-in corpus: {t_fast:.1f}")
    print(f"features speedup vs reference: {t_ref / t_fast:.1f}x wall clock, "
          f"{c_ref / c_fast:.1f}x CPU time")
    print(f"acoustic features alone, {n_ac} utterances, one process: batched {t_ac:.2f} s wall, "
          f"{c_ac:.2f} s CPU; frame-by-frame reference {t_ac_ref:.2f} s wall, {c_ac_ref:.2f} s "
          f"CPU")
    print(f"acoustic features speedup vs reference: {t_ac_ref / t_ac:.1f}x wall clock, "
          f"{c_ac_ref / c_ac:.1f}x CPU time")
    return 0


def _acoustic_only(utts) -> tuple[tuple[float, float], tuple[float, float], int]:
    """(wall, CPU) seconds of the batched and of the frame-by-frame acoustic features on
    decoded audio, and the number of utterances."""
    from talkface.audio import load_audio
    from talkface.features.acoustic import acoustic_features, acoustic_features_reference

    signals = [load_audio(u.audio) for u in utts]
    t0 = _clock()
    for y, sr in signals:
        acoustic_features(y, sr)
    t_fast = _since(t0)
    t0 = _clock()
    n = 0
    for y, sr in signals:
        try:
            acoustic_features_reference(y, sr)
            n += 1
        except RuntimeError:  # pysptk's lpc2lsp gave up on a frame; timed until it did
            pass
    return t_fast, _since(t0), len(signals)


if __name__ == "__main__":
    sys.exit(main())
