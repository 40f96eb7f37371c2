"""The paper's experiment (Sec. 4.3): resampled train/test rotations, every method, statistics.

The utterances are shuffled (seeded) and split into ``n_sets`` disjoint test sets; each is
tested once by models trained on ``ratio`` times as many utterances drawn from the other sets
(all of them when ``ratio >= n_sets - 1``). Everything fitted, from W_lms and the PCA to the
DBNs and the baseline, is fitted on the training side of the rotation only: a task receives
the training features and the test features separately and fits before it sees any test frame.

A *task* is one (rotation, model configuration) pair: it trains one model and synthesises every
test utterance with each trajectory generator; the baselines and the LSP map are one task per
rotation. Tasks are independent: they run in worker processes (or on a Dask cluster) and each
writes ``tasks/<key>.json`` when done, so a rerun resumes where the last one stopped.

Public API
----------
ExperimentConfig, Task, plan_rotations, plan_tasks, run_task, run_experiment
"""

from __future__ import annotations

import json
import logging
import math
import os
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from talkface.errors import DataError, ParameterError
from talkface.evaluation.lips import lip_curves
from talkface.io import atomic_output
from talkface.parallel import one_blas_thread, open_pool, progress_bar

log = logging.getLogger(__name__)

KIND_NAMES = {"ihmm": "I-HMM", "chmm": "C-HMM", "phmm": "P-HMM"}


@dataclass(frozen=True)
class ExperimentConfig:
    """What to run. Grids are lists of (N_a, N_v, max_async)."""

    tables: tuple[str, ...] = ("1", "2", "3")
    ratio_table1: float = 1.875
    ratio_table3: float = 7.0
    n_sets_table1: int | None = None
    n_sets_table3: int | None = None
    table1_config: tuple[int, int, int] = (3, 3, 2)
    table2_config: tuple[int, int, int] = (3, 3, 1)
    grid: tuple[tuple[int, int, int], ...] = ((3, 3, 1), (3, 3, 2), (4, 4, 1), (4, 4, 2),
                                              (4, 4, 3), (3, 3, 0))
    kinds: tuple[str, ...] = ("ihmm", "chmm", "phmm")
    trajectories_table1: tuple[str, ...] = ("spline", "posterior", "mlpg")
    trajectories_table3: tuple[str, ...] = ("spline", "posterior")
    n_components: int = 20
    lms_seconds: float | None = 120.0
    n_iter: tuple[int, int, int] = (5, 8, 4)
    seed: int = 0

    def to_dict(self) -> dict[str, Any]:
        return json.loads(json.dumps(asdict(self)))


@dataclass(frozen=True)
class Task:
    study: str                      # "table1" or "table3" (tables 2 reuse table 3's rotations)
    rotation: int
    kind: str                       # ihmm, chmm, phmm, or "baselines"
    config: tuple[int, int, int]    # (N_a, N_v, max_async); (0, 0, 0) for the baselines
    deltas: bool
    trajectories: tuple[str, ...]
    train_ids: tuple[str, ...] = field(repr=False)
    test_ids: tuple[str, ...] = field(repr=False)

    @property
    def key(self) -> str:
        na, nv, a = self.config
        d = "-d" if self.deltas else ""
        return f"{self.study}-r{self.rotation:02d}-{self.kind}-{na}x{nv}a{a}{d}"


def plan_rotations(ids: Sequence[str], ratio: float, n_sets: int | None,
                   seed: int) -> list[tuple[list[str], list[str]]]:
    """(train, test) id lists of every rotation; every id is tested exactly once."""
    if ratio <= 0:
        raise ParameterError(f"ratio must be > 0; got {ratio}")
    ids = list(ids)
    n_sets = n_sets or max(2, math.ceil(ratio + 1 - 1e-9))
    if not 2 <= n_sets <= len(ids):
        raise ParameterError(f"need 2..{len(ids)} sets; got {n_sets}")
    rng = np.random.default_rng(np.random.SeedSequence([seed, 101]))
    order = [ids[i] for i in rng.permutation(len(ids))]
    sets = [order[k::n_sets] for k in range(n_sets)]
    out = []
    for k, test in enumerate(sets):
        rest = [u for j, s in enumerate(sets) if j != k for u in s]
        n_train = min(len(rest), max(1, round(ratio * len(test))))
        pick = np.random.default_rng(np.random.SeedSequence([seed, 102, k])).permutation(len(rest))
        train = sorted(rest[i] for i in pick[:n_train])
        out.append((train, sorted(test)))
    return out


def plan_tasks(ids: Sequence[str], cfg: ExperimentConfig) -> list[Task]:
    tasks: list[Task] = []
    if "1" in cfg.tables:
        rots = plan_rotations(ids, cfg.ratio_table1, cfg.n_sets_table1, cfg.seed)
        for r, (train, test) in enumerate(rots):
            tasks.append(Task("table1", r, "baselines", (0, 0, 0), False, (),
                              tuple(train), tuple(test)))
            for kind in cfg.kinds:
                plain = tuple(t for t in cfg.trajectories_table1 if t != "mlpg")
                tasks.append(Task("table1", r, kind, cfg.table1_config, False, plain,
                                  tuple(train), tuple(test)))
                if "mlpg" in cfg.trajectories_table1:
                    tasks.append(Task("table1", r, kind, cfg.table1_config, True, ("mlpg",),
                                      tuple(train), tuple(test)))
    if "3" in cfg.tables or "2" in cfg.tables:
        rots = plan_rotations(ids, cfg.ratio_table3, cfg.n_sets_table3, cfg.seed)
        grid = list(cfg.grid) if "3" in cfg.tables else [cfg.table2_config]
        if cfg.table2_config not in grid:
            grid.append(cfg.table2_config)
        for r, (train, test) in enumerate(rots):
            tasks.append(Task("table3", r, "baselines", (0, 0, 0), False, (),
                              tuple(train), tuple(test)))
            for conf in grid:
                for kind in cfg.kinds:
                    tasks.append(Task("table3", r, kind, tuple(conf), False,
                                      cfg.trajectories_table3, tuple(train), tuple(test)))
    return tasks


def _state_paths(dec, phones: Sequence[str]) -> list[list[tuple[int, int]]]:
    """Per phone token of a decoded utterance, its (i_a, i_v) sequence over the token's frames."""
    out: list[list[int]] = []
    pi = np.asarray(dec.phone_index)
    a, v = np.asarray(dec.audio_state), np.asarray(dec.visual_state)
    for pos in range(len(phones)):
        sel = pi == pos
        if sel.any():
            out.append([(int(x), int(y)) for x, y in zip(a[sel], v[sel], strict=True)])
    return out


def run_task(task: Task, features_by_id: dict[str, Any] | None, corpus_root: str,
             cfg: ExperimentConfig, cache_dir: str | None = None) -> dict[str, Any]:
    """Train on the task's training utterances, synthesise its test utterances, score them.

    Runs with one BLAS thread wherever it runs: a multithreaded BLAS sums products in an order
    that depends on its thread count, and EM carries such last-bit differences into the
    scores, so the task would give other numbers on a machine (or Dask worker) with another
    thread count; tasks run side by side in processes anyway.
    """
    with one_blas_thread():
        return _run_task(task, features_by_id, corpus_root, cfg, cache_dir)


def _run_task(task: Task, features_by_id: dict[str, Any] | None, corpus_root: str,
              cfg: ExperimentConfig, cache_dir: str | None) -> dict[str, Any]:
    from talkface.corpus import load_corpus
    from talkface.dbn import DBNConfig
    from talkface.evaluation.metrics import utterance_metrics
    from talkface.features.pipeline import corpus_features
    from talkface.model import synthesize, train_model

    t0 = time.perf_counter()
    corpus = load_corpus(corpus_root)
    if features_by_id is None:
        features_by_id, _, _ = corpus_features(corpus, ids=list(task.train_ids + task.test_ids),
                                               cache_dir=cache_dir)
    train = [features_by_id[i] for i in task.train_ids if i in features_by_id]
    test = [features_by_id[i] for i in task.test_ids if i in features_by_id]
    lips = corpus.spec.roles.get("lips", [])
    na, nv, a = task.config
    kind = "chmm" if task.kind == "baselines" else task.kind
    dbn_cfg = DBNConfig(kind=kind, n_states=(na or 3, nv or 3), max_async=a if na else 1,
                        n_iter_init=cfg.n_iter[0], n_iter_isolated=cfg.n_iter[1],
                        n_iter_embedded=cfg.n_iter[2])
    model = train_model(train, dbn_cfg, lms_seconds=cfg.lms_seconds,
                        n_components=cfg.n_components, visual_deltas=task.deltas,
                        phone_set=corpus.spec.inventory)
    labels = model.labels
    lip_idx = [labels.index(m) for m in lips if m in labels] or None
    if task.kind == "baselines":
        methods = [("Baseline", {"method": "baseline"}, True),
                   ("Baseline (aligned)", {"method": "baseline-aligned"}, False),
                   ("LSP map", {"method": "lsp-map"}, False)]
    else:
        methods = [(f"{KIND_NAMES[task.kind]} {t}", {"trajectory": t}, False)
                   for t in task.trajectories]
    scores: dict[str, dict[str, dict[str, float]]] = {m: {} for m, _, _ in methods}
    tracks: dict[str, dict[str, list]] = {m: {} for m, _, _ in methods}
    paths: list[list[tuple[int, int]]] = []
    for f in test:
        for name, kw, true_segments in methods:
            res = synthesize(model, f.lpcc, f.lsp, f.phones,
                             segments=f.segments if true_segments else None, **kw)
            scores[name][f.id] = utterance_metrics(res.vdisp, f.vdisp, lip_idx=lip_idx)
            tracks[name][f.id] = _lip_tracks(res.markers, labels, corpus.spec.roles)
            if kw.get("trajectory") == "spline" and res.decode is not None:
                paths += _state_paths(res.decode, f.phones)
    recorded = {f.id: _lip_tracks(f.markers, labels, corpus.spec.roles) for f in test}
    return {
        "key": task.key, "study": task.study, "rotation": task.rotation, "kind": task.kind,
        "config": list(task.config), "deltas": task.deltas,
        "train_ids": list(task.train_ids), "test_ids": [f.id for f in test],
        "scores": scores, "paths": paths, "lip_tracks": tracks, "recorded_lip_tracks": recorded,
        "n_components": model.transform.n_components,
        "explained_variance_lms": model.transform.explained_variance_lms,
        "backoff": len(model.dbn.meta.get("backoff", [])),
        "seconds": round(time.perf_counter() - t0, 2),
    }


def _lip_tracks(markers: np.ndarray, labels: Sequence[str], roles: dict) -> list | None:
    """:func:`~talkface.evaluation.lips.lip_curves` as JSON lists (mm, 3 decimals)."""
    curves = lip_curves(markers, labels, roles)
    return None if curves is None else [np.round(c, 3).tolist() for c in curves]


def finished_tasks(out_dir: str | Path) -> dict[str, dict[str, Any]]:
    """The task results a run (also an interrupted one) has written to ``out_dir/tasks``:
    task key -> result, in key order.

    Raises
    ------
    DataError
        A task file that is not a JSON task result.
    """
    out: dict[str, dict[str, Any]] = {}
    for p in sorted((Path(out_dir) / "tasks").glob("*.json")):
        try:
            doc = json.loads(p.read_text(encoding="utf-8"))
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            raise DataError(p, f"not a task result ({exc})") from None
        if not isinstance(doc, dict) or "key" not in doc:
            raise DataError(p, "not a task result (no 'key'); delete it and rerun the "
                               "experiment to redo that task")
        out[p.stem] = doc
    return out


def experiment_report(corpus_root: str | Path, out_dir: str | Path, cfg: ExperimentConfig, *,
                      report_only: bool = False, n_jobs: int = 1, scheduler: str | None = None,
                      progress: bool = False, limit: int | None = None
                      ) -> tuple[dict[str, Any], int]:
    """``talkface experiment``: run (or resume) the experiment, or with ``report_only`` take
    the finished tasks as they are, and write ``results.json`` and ``report.md``.

    Returns the results document (:func:`talkface.evaluation.report.write_results`) and the
    number of task results it was made from.

    Raises
    ------
    DataError
        ``report_only`` and no finished task in ``out_dir/tasks``.
    """
    from talkface.corpus import load_corpus
    from talkface.evaluation.report import write_results

    corpus = load_corpus(corpus_root)
    t0 = time.perf_counter()
    if report_only:  # whatever tasks have finished, e.g. of an interrupted run
        results = list(finished_tasks(out_dir).values())
        if not results:
            raise DataError(Path(out_dir) / "tasks", "no finished task to report")
    else:
        results = run_experiment(corpus.root, out_dir, cfg, n_jobs=n_jobs, scheduler=scheduler,
                                 progress=progress, limit=limit)
    n_utt = len(corpus.utterances)
    doc = write_results(results, out_dir, config=cfg.to_dict(),
                        corpus={"name": corpus.spec.name, "root": str(corpus.root),
                                "utterances": min(n_utt, limit or n_utt),
                                "timing_variation": corpus.spec.provenance.get(
                                    "timing_variation")},
                        run_seconds=time.perf_counter() - t0, table2_config=cfg.table2_config)
    return doc, len(results)


def run_experiment(corpus_root: str | Path, out_dir: str | Path, cfg: ExperimentConfig, *,
                   n_jobs: int = 1, scheduler: str | None = None, cache_dir: str | None = None,
                   progress: bool = False, limit: int | None = None) -> list[dict[str, Any]]:
    """Run (or resume) every task; returns the task results in plan order.

    Tasks run on ``n_jobs`` local processes, or on the Dask cluster at ``scheduler`` (whose
    workers must see ``corpus_root`` and ``cache_dir`` at the same paths); each finished task
    is written to ``tasks/<key>.json`` as soon as its result arrives.  A task's result does not
    depend on where it ran.
    """
    from talkface.corpus import load_corpus
    from talkface.features.pipeline import corpus_features

    corpus = load_corpus(corpus_root)
    out = Path(out_dir)
    (out / "tasks").mkdir(parents=True, exist_ok=True)
    wanted = [u.id for u in corpus.utterances][:limit]
    with open_pool(n_jobs, scheduler) as pool:
        feats, failures, _ = corpus_features(corpus, ids=wanted, pool=pool, cache_dir=cache_dir,
                                             progress=progress)
        for msg in failures.values():
            log.warning("%s", msg)
        ids = [u.id for u in corpus.utterances if u.id in feats]
        tasks = plan_tasks(ids, cfg)
        finished = finished_tasks(out)
        done: dict[str, dict] = {t.key: finished[t.key] for t in tasks if t.key in finished}
        todo = [t for t in tasks if t.key not in done]
        bar = progress_bar(len(tasks), "experiment", enabled=progress, initial=len(done))
        root = str(corpus.root)
        # in this process the features are at hand; workers load them from the cache
        # (cheaper than shipping them)
        local = feats if pool.kind == "serial" else None
        for _, res in pool.imap_unordered(run_task,
                                          [(t, local, root, cfg, cache_dir) for t in todo]):
            _finish(out, done, res)
            bar.update(1)
        bar.close()
    return [done[t.key] for t in tasks]


def _finish(out: Path, done: dict, res: dict) -> None:
    with atomic_output(out / "tasks" / f"{res['key']}.json") as tmp:
        tmp.write_text(json.dumps(res), encoding="utf-8")
    done[res["key"]] = res
    log.info("task %s done in %.1f s", res["key"], res["seconds"])


def cpu_count() -> int:
    return os.cpu_count() or 1
