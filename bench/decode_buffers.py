"""What bounding the per-thread decode buffers costs: decode loops, bounded against unbounded.

``PhoneDBNSet.decode`` keeps its scratch buffers (augmented features, emission tables,
back-pointers) per thread and releases the largest beyond ``DECODE_BUFFERS_KEPT_BYTES`` (16 MiB)
when a decode returns. The peer, measured in the same run on the same items, is the buffers
never released (the behaviour before the bound). For each set of items (the built-in corpus's
320 utterances, 2-4 s; 8 items of 5 joined utterances, 13 s; 2 items of 40, 111 s) this
prints the CPU time of one loop of decodes (min over repetitions, the two alternating), their
ratio, the bytes the thread keeps after the loop, and whether every path and score is
identical.

Run (under the bench lock on a shared machine):
``PYTHONPATH=src .venv/bin/python bench/decode_buffers.py [--reps 7]``.
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS"):
    os.environ[_var] = "1"

import argparse  # noqa: E402
import threading  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402


def _items():
    from talkface.app.demo import default_model_dir
    from talkface.corpus import builtin_corpus_dir, load_corpus
    from talkface.features.pipeline import corpus_features
    from talkface.model import TalkingFaceModel

    model = TalkingFaceModel.load(default_model_dir())
    feats = corpus_features(load_corpus(builtin_corpus_dir()))[0]
    utts = [(model.front_end.lpcc(f.lpcc), [p for p, _, _ in f.segments])
            for _, f in sorted(feats.items())]

    def joined(k: int, n: int):
        return [(np.concatenate([x for x, _ in utts[i:i + k]]),
                 [q for _, p in utts[i:i + k] for q in p]) for i in range(0, n * k, k)]

    return model.dbn, {"320 utterances (2-4 s)": utts, "8 items of 13 s": joined(5, 8),
                       "2 items of 111 s": joined(40, 2)}


def _loop(dbn, items, cap: float, reps: int, out: dict) -> None:
    """In a fresh thread (fresh buffers): decode ``items`` once to warm up, then ``reps``
    timed loops; ``out``: CPU seconds per loop, bytes kept, the results."""
    from talkface.dbn import models

    models.DECODE_BUFFERS_KEPT_BYTES = cap
    out["results"] = [dbn.decode_audio_only(x, p) for x, p in items]
    times = []
    for _ in range(reps):
        t0 = time.thread_time()
        for x, p in items:
            dbn.decode_audio_only(x, p)
        times.append(time.thread_time() - t0)
    out["times"], out["kept"] = times, models.decode_buffer_bytes()


def main() -> int:
    from talkface.dbn import models

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--reps", type=int, default=7)
    args = ap.parse_args()
    dbn, sets = _items()
    cap = models.DECODE_BUFFERS_KEPT_BYTES
    print(f"{'items':24s} {'bounded s':>10s} {'unbounded s':>12s} {'ratio':>6s} "
          f"{'kept MiB':>9s} {'unbounded MiB':>14s} identical")
    for name, items in sets.items():
        runs: dict[str, dict] = {"bounded": {}, "unbounded": {}}
        for _ in range(2):  # alternate the two, so that drift in the machine hits both
            for kind, c in (("bounded", cap), ("unbounded", float("inf"))):
                part: dict = {}
                th = threading.Thread(target=_loop, args=(dbn, items, c, args.reps, part))
                th.start()
                th.join()
                runs[kind].setdefault("times", []).extend(part["times"])
                runs[kind].update(kept=part["kept"], results=part["results"])
        models.DECODE_BUFFERS_KEPT_BYTES = cap
        b, u = (min(runs[k]["times"]) for k in ("bounded", "unbounded"))
        same = all(np.array_equal(r.joint_state, s.joint_state) and r.log_prob == s.log_prob
                   for r, s in zip(runs["bounded"]["results"], runs["unbounded"]["results"],
                                   strict=True))
        print(f"{name:24s} {b:10.3f} {u:12.3f} {b / u:6.2f} "
              f"{runs['bounded']['kept'] / 2**20:9.2f} "
              f"{runs['unbounded']['kept'] / 2**20:14.2f} {'yes' if same else 'NO'}", flush=True)
        if not same:
            return 1
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
