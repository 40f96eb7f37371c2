"""The experiment: rotations, no leakage from test utterances, Dask = local, report files."""

from __future__ import annotations

import json

import numpy as np
import pytest
from corpus_helpers import mini_corpus

from talkface.evaluation import experiment as ex
from talkface.evaluation.experiment import ExperimentConfig, plan_rotations, plan_tasks

TINY = ExperimentConfig(tables=("1",), kinds=("chmm",), trajectories_table1=("spline",),
                        n_iter=(1, 1, 1), n_components=4, lms_seconds=None, n_sets_table1=2,
                        ratio_table1=1.0)


@pytest.mark.parametrize("ratio,n_sets", [(1.875, None), (7.0, None), (1.0, 4), (20.0, 3)])
def test_every_utterance_is_tested_exactly_once(ratio, n_sets):
    ids = [f"u{i:03d}" for i in range(50)]
    rots = plan_rotations(ids, ratio, n_sets, seed=3)
    tested = [u for _, test in rots for u in test]
    assert sorted(tested) == ids
    for train, test in rots:
        assert not set(train) & set(test)
        expect = min(round(ratio * len(test)), len(ids) - len(test))
        assert len(train) == expect
    assert plan_rotations(ids, ratio, n_sets, seed=3) == rots  # seeded


def test_plan_tasks_covers_tables():
    ids = [f"u{i}" for i in range(40)]
    tasks = plan_tasks(ids, ExperimentConfig())
    t1 = [t for t in tasks if t.study == "table1"]
    t3 = [t for t in tasks if t.study == "table3"]
    assert len({t.rotation for t in t1}) == 3 and len({t.rotation for t in t3}) == 8
    assert {t.config for t in t3 if t.kind != "baselines"} == set(ExperimentConfig().grid)
    assert any(t.deltas for t in t1) and len({t.key for t in tasks}) == len(tasks)


@pytest.mark.slow
def test_no_test_utterance_reaches_any_fitted_part(tmp_path, monkeypatch):
    """Poison the test utterance's features; the fitted model must equal a train-only fit."""
    from talkface.corpus import load_corpus
    from talkface.features.pipeline import corpus_features
    from talkface.model import train_model

    c = mini_corpus(tmp_path / "c", n=4)
    feats, _, _ = corpus_features(load_corpus(c), cache_dir=tmp_path / "cache")
    ids = list(feats)
    task = ex.Task("table1", 0, "chmm", (3, 3, 1), False, ("spline",), tuple(ids[:3]),
                   (ids[3],))
    poison = feats[ids[3]]
    poison.lsp = poison.lsp * 1e6
    poison.vdisp = poison.vdisp + 1e6
    poison.lpcc = poison.lpcc * 1e6
    seen = {}
    import talkface.model as model_mod

    def spy(features, *a, **kw):
        seen["ids"] = [f.id for f in features]
        seen["model"] = train_model(features, *a, **kw)
        return seen["model"]

    monkeypatch.setattr(model_mod, "train_model", spy)
    res = ex.run_task(task, feats, str(c), TINY)
    assert seen["ids"] == ids[:3] and res["test_ids"] == [ids[3]]
    from talkface.parallel import one_blas_thread

    with one_blas_thread():  # as run_task: a multithreaded BLAS sums in another order
        clean = train_model([feats[i] for i in ids[:3]], seen["model"].dbn.config,
                            n_components=4, lms_seconds=None,
                            phone_set=load_corpus(c).spec.inventory)
    np.testing.assert_array_equal(seen["model"].transform.w_lms_, clean.transform.w_lms_)
    np.testing.assert_array_equal(seen["model"].transform.components_, clean.transform.components_)
    np.testing.assert_array_equal(seen["model"].dbn.means_v, clean.dbn.means_v)
    assert np.abs(seen["model"].transform.w_lms_).max() < 1e4


@pytest.mark.slow
def test_dask_gives_the_local_numbers_and_resumes(tmp_path):
    distributed = pytest.importorskip("dask.distributed")
    from talkface.evaluation.report import write_results

    c = mini_corpus(tmp_path / "c", n=4)
    local = ex.run_experiment(c, tmp_path / "local", TINY, n_jobs=1,
                              cache_dir=str(tmp_path / "cache"))
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                                  dashboard_address=":0", scheduler_port=0) as cluster:
        remote = ex.run_experiment(c, tmp_path / "dask", TINY, scheduler=cluster.scheduler_address,
                                   cache_dir=str(tmp_path / "cache"))
    assert [r["key"] for r in local] == [r["key"] for r in remote]
    for a, b in zip(local, remote, strict=True):
        assert a["scores"] == b["scores"]
    # a rerun resumes from the finished tasks (nothing recomputed)
    stamp = {p.name: p.stat().st_mtime_ns for p in (tmp_path / "local" / "tasks").iterdir()}
    again = ex.run_experiment(c, tmp_path / "local", TINY, n_jobs=1,
                              cache_dir=str(tmp_path / "cache"))
    assert [r["scores"] for r in again] == [r["scores"] for r in local]
    assert stamp == {p.name: p.stat().st_mtime_ns for p in (tmp_path / "local" / "tasks").iterdir()}
    doc = write_results(local, tmp_path / "local", config=TINY.to_dict(),
                        corpus={"name": "mini", "root": str(c), "utterances": 4},
                        run_seconds=1.0, table2_config=(3, 3, 1))
    saved = json.loads((tmp_path / "local" / "results.json").read_text())
    assert saved["schema"] == "talkface-experiment-results"
    m = saved["studies"]["table1"]["methods"]
    assert {"Baseline", "Baseline (aligned)", "LSP map", "C-HMM spline"} <= set(m)
    assert len(m["Baseline"]["metrics"]["r"]["per_utterance"]) == 4
    assert "Table 1" in (tmp_path / "local" / "report.md").read_text()
    assert doc["figure4"] is None or (tmp_path / "local" / "figure4.png").is_file()


def test_finished_tasks_and_the_report_only_run(tmp_path):
    from talkface.errors import DataError

    corpus = mini_corpus(tmp_path / "c", n=2)
    out = tmp_path / "out"
    with pytest.raises(DataError, match="no finished task to report"):
        ex.experiment_report(corpus, out, ExperimentConfig(), report_only=True)
    (out / "tasks").mkdir(parents=True)
    (out / "tasks" / "b.json").write_text(json.dumps({"key": "b"}))
    (out / "tasks" / "a.json").write_text(json.dumps({"key": "a"}))
    assert list(ex.finished_tasks(out)) == ["a", "b"]
    assert ex.finished_tasks(out)["b"] == {"key": "b"}
    (out / "tasks" / "c.json").write_text("{cut")
    with pytest.raises(DataError, match="c.json: not a task result"):
        ex.finished_tasks(out)
