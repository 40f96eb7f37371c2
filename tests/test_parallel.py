"""talkface.parallel: every pool gives the tasks' results in task order; the journal counts runs."""

from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import pytest

from talkface.errors import ParameterError
from talkface.parallel import JOURNAL_ENV, Pool, as_pool, open_pool


def _slow_square(i: int, delay: float) -> tuple[int, int]:
    import time

    time.sleep(delay)
    return i * i, os.getpid()


def test_every_pool_returns_results_in_task_order():
    # later tasks finish first (decreasing delays), so the order is not the finishing order
    tasks = [(i, 0.02 * (5 - i)) for i in range(6)]
    expect = [i * i for i in range(6)]
    with open_pool(1) as serial, open_pool(2) as procs, \
            ThreadPoolExecutor(3) as threads:
        assert serial.kind == "serial" and procs.kind == "processes"
        got_serial = serial.map(_slow_square, tasks)
        got_procs = procs.map(_slow_square, tasks)
        with as_pool(threads) as wrapped:
            assert isinstance(wrapped, Pool)
            finished = [i for i, _ in wrapped.imap_unordered(_slow_square, tasks)]
    assert [r for r, _ in got_serial] == expect == [r for r, _ in got_procs]
    assert {pid for _, pid in got_serial} == {os.getpid()}
    assert os.getpid() not in {pid for _, pid in got_procs}
    assert sorted(finished) == list(range(6)) and finished != list(range(6))


def test_forked_workers_inherit_state_set_before_the_first_task():
    import talkface.parallel as par

    par._TEST_STATE = np.arange(5.0)  # type: ignore[attr-defined]
    try:
        with open_pool(2) as pool:
            assert pool.shares_memory
            assert pool.map(_read_state, [(), ()]) == [10.0, 10.0]
    finally:
        del par._TEST_STATE  # type: ignore[attr-defined]


def _read_state() -> float:
    import talkface.parallel as par

    return float(par._TEST_STATE.sum())  # type: ignore[attr-defined]


def test_journal_records_each_run_once(tmp_path, monkeypatch):
    journal = tmp_path / "journal.txt"
    monkeypatch.setenv(JOURNAL_ENV, str(journal))
    with open_pool(2) as pool:  # forked workers inherit the environment
        pool.map(_slow_square, [(i, 0.0) for i in range(5)], desc="sq")
    lines = journal.read_text().split()
    starts = [lines[i + 1] for i in range(0, len(lines), 3) if lines[i] == "start"]
    ends = [lines[i + 1] for i in range(0, len(lines), 3) if lines[i] == "end"]
    assert sorted(starts) == sorted(ends) and len(set(starts)) == 5 == len(starts)
    assert all(s.startswith("sq#") for s in starts)


def test_open_pool_rejects_bad_arguments():
    with pytest.raises(ParameterError, match="n_jobs"):
        open_pool(0)
    with pytest.raises(ParameterError, match="n_jobs"):
        open_pool(True)


def test_one_blas_thread_limits_a_blas_loaded_after_its_first_use():
    """In a fresh process (BLAS free to use both cores): the limit holds inside the block for
    numpy's BLAS and for scipy's, loaded only after a first use, and is lifted after it."""
    import json
    import subprocess
    import sys

    code = (
        "import json, numpy, threadpoolctl\n"
        "from talkface.parallel import one_blas_thread\n"
        "def n(): return sorted(d['num_threads'] for d in threadpoolctl.threadpool_info()"
        " if d['user_api'] == 'blas')\n"
        "with one_blas_thread(): first = n()\n"
        "import scipy.linalg\n"
        "with one_blas_thread(): inside = n()\n"
        "print(json.dumps([first, inside, n()]))\n")
    env = {k: v for k, v in os.environ.items()
           if k not in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")}
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True,
                         check=True).stdout
    first, inside, after = json.loads(out.strip().splitlines()[-1])
    assert first == [1]
    assert inside == [1, 1]  # numpy's and scipy's
    if (os.cpu_count() or 1) > 1:
        assert max(after) > 1  # lifted again
