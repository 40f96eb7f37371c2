"""Cost curves: training and the Table 1 study on 1x, 3x and 10x the built-in corpus.

The bigger corpora are copies of the built-in corpus's 320 utterances (features from the
cache), copy 0 the original and copy j >= 1 perturbed with a generator seeded by (seed, j,
utterance index):

* acoustic: every LPCC coefficient plus Gaussian noise of 0.1 x that coefficient's corpus
  standard deviation; the LSP gain times exp(N(0, 0.1^2)) per utterance and the LSFs plus
  N(0, 0.002^2) rad, re-sorted;
* visual: every cleaned marker coordinate plus N(0, 0.2^2) mm, the displacements recomputed
  from them (so W_lms, the PCA and the DBN all see new numbers);
* labels and timing unchanged.

Each (stage, size) runs in its own process (so peak memory is that of the stage alone) and
prints wall-clock seconds, CPU seconds (the process and its workers; on a shared machine the
wall clock also counts other people's jobs) and peak resident memory (the process and, for the
training's two E-step workers, the largest worker).  Stages:

* ``train``: ``train_model`` (W_lms, PCA, C-HMM [3,3] asynchrony 1, baseline) on all copies,
  2 E-step processes, iteration caps ``--iterations``;
* ``table1``: one rotation of the Table 1 study (train on 1.875 x the test set, then every
  test utterance synthesised and scored): the baselines task and the C-HMM task, run one
  after the other in one process.

The growth exponent between sizes is log(t2 / t1) / log(n2 / n1) on the frame counts; 1 is
linear.  Run: ``.venv/bin/python bench/cost.py [--sizes 1 3 10] [--iterations 2 3 2]``.
"""

from __future__ import annotations

import argparse
import json
import math
import resource
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]


def replicated(features: list, copies: int, seed: int) -> list:
    """``copies`` copies of the corpus features, copy 0 as it is, the others perturbed."""
    from dataclasses import replace

    from talkface.features.optical import displacements

    lpcc_sd = np.concatenate([f.lpcc for f in features]).std(axis=0)
    out = list(features)
    for j in range(1, copies):
        for i, f in enumerate(features):
            rng = np.random.default_rng([seed, j, i])
            lpcc = f.lpcc + rng.normal(size=f.lpcc.shape) * 0.1 * lpcc_sd
            lsp = f.lsp.copy()
            lsp[:, 0] *= math.exp(rng.normal(0.0, 0.1))
            lsp[:, 1:] = np.sort(np.clip(lsp[:, 1:] + rng.normal(0.0, 0.002, lsp[:, 1:].shape),
                                         1e-4, np.pi - 1e-4), axis=1)
            markers = f.markers + rng.normal(0.0, 0.2, f.markers.shape)
            vdisp = displacements(markers, f.neutral)
            out.append(replace(f, id=f"{f.id}-c{j}", lpcc=lpcc, lsp=lsp, markers=markers,
                               vdisp=vdisp))
    return out


def _cpu_seconds() -> float:
    """CPU seconds of this process and of its finished children (the E-step workers)."""
    own, kids = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(
        resource.RUSAGE_CHILDREN)
    return own.ru_utime + own.ru_stime + kids.ru_utime + kids.ru_stime


def _peak_mb(who: int) -> float:
    return resource.getrusage(who).ru_maxrss / 1024.0


def run_stage(stage: str, copies: int, iterations: tuple[int, int, int], seed: int) -> dict:
    from talkface.corpus import load_corpus
    from talkface.dbn import DBNConfig
    from talkface.evaluation.experiment import ExperimentConfig, Task, plan_rotations, run_task
    from talkface.features.pipeline import corpus_features
    from talkface.model import train_model

    corpus = load_corpus(REPO / "data" / "vtl-de")
    feats, failures, _ = corpus_features(corpus)
    assert not failures, failures
    features = replicated(list(feats.values()), copies, seed)
    n_frames = sum(f.n_frames for f in features)
    t0, c0 = time.perf_counter(), _cpu_seconds()
    if stage == "train":
        cfg = DBNConfig(kind="chmm", n_states=(3, 3), max_async=1, n_iter_init=iterations[0],
                        n_iter_isolated=iterations[1], n_iter_embedded=iterations[2])
        train_model(features, cfg, phone_set=corpus.spec.inventory, n_jobs=2)
    else:
        cfg = ExperimentConfig(tables=("1",), kinds=("chmm",), trajectories_table1=("spline",),
                               n_iter=iterations, seed=seed)
        by_id = {f.id: f for f in features}
        train, test = plan_rotations(list(by_id), cfg.ratio_table1, None, seed)[0]
        for kind, conf in (("baselines", (0, 0, 0)), ("chmm", cfg.table1_config)):
            task = Task("table1", 0, kind, conf, False, ("spline",) if kind != "baselines"
                        else (), tuple(train), tuple(test))
            run_task(task, by_id, str(corpus.root), cfg)
    return {"stage": stage, "copies": copies, "utterances": len(features), "frames": n_frames,
            "seconds": round(time.perf_counter() - t0, 1),
            "cpu_seconds": round(_cpu_seconds() - c0, 1),
            "peak_mb": round(_peak_mb(resource.RUSAGE_SELF)),
            "worker_peak_mb": round(_peak_mb(resource.RUSAGE_CHILDREN))}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--sizes", type=int, nargs="+", default=[1, 3, 10])
    ap.add_argument("--stages", nargs="+", default=["train", "table1"])
    ap.add_argument("--iterations", type=int, nargs=3, default=[2, 3, 2])
    ap.add_argument("--seed", type=int, default=14)
    ap.add_argument("--json", type=Path, default=None, help="append one JSON line per run")
    ap.add_argument("--one", nargs=2, metavar=("STAGE", "COPIES"), help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    if a.one:
        print(json.dumps(run_stage(a.one[0], int(a.one[1]), tuple(a.iterations), a.seed)))
        return 0
    rows = []
    for stage in a.stages:
        for k in a.sizes:
            cmd = [sys.executable, __file__, "--one", stage, str(k), "--seed", str(a.seed),
                   "--iterations", *map(str, a.iterations)]
            out = subprocess.run(cmd, capture_output=True, text=True, check=False)
            if out.returncode != 0:
                print(out.stderr[-2000:], file=sys.stderr)
                return 1
            row = json.loads(out.stdout.strip().splitlines()[-1])
            rows.append(row)
            if a.json:
                with open(a.json, "a", encoding="utf-8") as fh:
                    fh.write(json.dumps(row) + "\n")
            print(f"{stage} {k}x: {row['utterances']} utterances, {row['frames']} frames, "
                  f"{row['seconds']} s wall, {row['cpu_seconds']} s CPU (with its workers), peak "
                  f"{row['peak_mb']} MB (largest worker {row['worker_peak_mb']} MB)", flush=True)
    for stage in a.stages:
        got = [r for r in rows if r["stage"] == stage]
        for r1, r2 in zip(got, got[1:], strict=False):
            ln = math.log(r2["frames"] / r1["frames"])
            print(f"{stage} growth exponent {r1['copies']}x -> {r2['copies']}x: wall time "
                  f"{math.log(r2['seconds'] / r1['seconds']) / ln:.2f}, CPU time "
                  f"{math.log(r2['cpu_seconds'] / r1['cpu_seconds']) / ln:.2f}, peak memory "
                  f"{math.log(r2['peak_mb'] / r1['peak_mb']) / ln:.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
