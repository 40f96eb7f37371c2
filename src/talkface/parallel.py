"""Parallel execution and progress: where independent tasks run, and one progress bar for them.

A :class:`Pool` runs a list of independent tasks ``fn(*args)`` in one of three places:

* ``serial``: in this process, one after another (``n_jobs=1``, no scheduler);
* ``processes``: a local pool of ``n_jobs`` worker processes (forked where the platform can, so
  module state set before the first task, e.g. the training corpus, is inherited and need not
  be pickled into every task: :attr:`Pool.shares_memory`);
* ``dask``: a Dask distributed cluster, ``scheduler="tcp://host:8786"``: the same call on one
  machine or many (the workers import talkface and see the same file paths).

Anything else with ``submit(fn, *args) -> future`` and ``future.result()`` (a
``concurrent.futures`` executor, a ``dask.distributed.Client``) can be wrapped with
:func:`as_pool`.

Determinism: :meth:`Pool.map` returns results in task order, whatever order the tasks finished
in, so a caller that combines them in that order gets the same bytes from every pool.

Lost workers (Dask): the scheduler reruns a task that was running on, or whose result was still
held by, a worker that died.  :meth:`Pool.imap_unordered` fetches every result as soon as it is
ready and then releases the future, so a task whose result has reached this process is never
computed again; a lost task is computed once more, on another worker.

Task journal: when the environment variable ``TALKFACE_TASK_JOURNAL`` names a file in the
*worker's* environment, every task dispatched to a process pool or cluster appends
``start <label> <pid>`` before it runs and ``end <label> <pid>`` after (one ``write`` each, so
lines from concurrent workers do not mix), and the client of a Dask pool, when the variable is
set in its own environment, ``got <label> <pid>`` once the result has reached it; the cluster
test counts recomputations with it.

Public API
----------
Pool, open_pool, as_pool, progress_bar, one_blas_thread, JOURNAL_ENV
"""

from __future__ import annotations

import contextlib
import itertools
import multiprocessing as mp
import os
import sys
import uuid
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from typing import Any

from talkface.errors import ParameterError

JOURNAL_ENV = "TALKFACE_TASK_JOURNAL"

_CALLS = itertools.count()


def one_blas_thread() -> contextlib.AbstractContextManager[Any]:
    """Limit BLAS to one thread in this block (threadpoolctl; a no-op without it).

    talkface's matrix products are small (an utterance by a few dozen states or coordinates):
    a multithreaded BLAS spends far longer synchronising its threads than computing (measured
    on a loaded 2-core machine: 250 us instead of 4 us per E-step product; marker cleaning 6x
    slower), and pool workers that each start a BLAS thread per core oversubscribe the cores.
    """
    global _BLAS_CONTROLLER
    try:
        from threadpoolctl import ThreadpoolController
    except ImportError:  # pragma: no cover - optional
        return contextlib.nullcontext()
    # Finding the loaded BLAS libraries costs 0.3 ms (each E-step chunk paid it): done again
    # only when a module was imported since (a new native library comes with an import).
    n_modules = len(sys.modules)
    if _BLAS_CONTROLLER is None or _BLAS_CONTROLLER[0] != n_modules:
        _BLAS_CONTROLLER = (n_modules, ThreadpoolController())
    return _BLAS_CONTROLLER[1].limit(limits=1, user_api="blas")


_BLAS_CONTROLLER: tuple[int, Any] | None = None


def progress_bar(total: int, desc: str, *, enabled: bool, initial: int = 0, unit: str = "task",
                 leave: bool = True) -> Any:
    """The one progress bar of talkface (tqdm; a no-op object when ``enabled`` is false)."""
    from tqdm.auto import tqdm

    return tqdm(total=total, initial=initial, desc=desc, unit=unit, leave=leave,
                disable=not enabled)


class _Journaled:
    """``fn`` wrapped to write start/end lines to the task journal (picklable: a plain class)."""

    def __init__(self, fn: Callable[..., Any], label: str) -> None:
        self.fn = fn
        self.label = "_".join(label.split())  # one word: journal lines split on whitespace

    def __call__(self, *args: Any) -> Any:
        path = os.environ.get(JOURNAL_ENV)
        if not path:
            return self.fn(*args)
        _journal(path, f"start {self.label} {os.getpid()}\n")
        result = self.fn(*args)
        _journal(path, f"end {self.label} {os.getpid()}\n")
        return result


def _journal(path: str, line: str) -> None:
    fd = os.open(path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
    try:
        os.write(fd, line.encode())
    finally:
        os.close(fd)


class Pool:
    """Where tasks run: in this process, a local process pool or a Dask cluster.

    Use :func:`open_pool` (a context manager that also shuts the pool down) rather than the
    constructor.  ``n_workers`` is the number of tasks that can run at once (for a Dask cluster,
    its worker threads when the pool was opened).
    """

    def __init__(self, kind: str, executor: Any | None, n_workers: int,
                 shares_memory: bool = False, owned: bool = True) -> None:
        self.kind = kind
        self.executor = executor
        self.n_workers = n_workers
        self.shares_memory = shares_memory
        self._owned = owned

    # -- the executor protocol (so a Pool can go wherever an executor went) ------------------
    def submit(self, fn: Callable[..., Any], *args: Any) -> Any:
        """One task; a future with ``result()`` (computed at once for the serial pool)."""
        if self.executor is None:
            return _Done(fn(*args))
        return self.executor.submit(fn, *args)

    # -- many tasks ---------------------------------------------------------------------------
    def imap_unordered(self, fn: Callable[..., Any], tasks: Sequence[tuple], *,
                       desc: str | None = None, progress: bool = False,
                       unit: str = "task") -> Iterator[tuple[int, Any]]:
        """``(index, fn(*tasks[index]))`` for every task, in the order they finish.

        Each result is fetched as soon as its task finishes and its future is dropped at once
        (on a Dask cluster the result then no longer lives on a worker that could die).
        """
        # unique across processes (nested pools on workers number their calls too)
        call = f"{desc or getattr(fn, '__name__', 'task')}#{next(_CALLS)}-{uuid.uuid4().hex[:8]}"
        bar = progress_bar(len(tasks), desc or call, enabled=progress, unit=unit,
                           leave=self.kind != "serial" or desc is not None)
        try:
            if self.executor is None or len(tasks) == 0:
                for i, args in enumerate(tasks):  # not journaled: nothing was dispatched
                    result = fn(*args)
                    bar.update(1)
                    yield i, result
            elif self.kind == "dask":
                yield from self._dask_unordered(fn, tasks, call, bar)
            else:
                pending = {self.executor.submit(_Journaled(fn, f"{call}:{i}"), *args): i
                           for i, args in enumerate(tasks)}
                while pending:
                    finished, _ = wait(pending, return_when=FIRST_COMPLETED)
                    for fut in finished:
                        i = pending.pop(fut)
                        result = fut.result()
                        bar.update(1)
                        yield i, result
        finally:
            bar.close()

    def _dask_unordered(self, fn: Callable[..., Any], tasks: Sequence[tuple], call: str,
                        bar: Any) -> Iterator[tuple[int, Any]]:
        from dask.distributed import as_completed

        client = self.executor
        assert client is not None  # a "dask" pool always holds its client
        index: dict[str, int] = {}
        futures = []
        for i, args in enumerate(tasks):
            label = f"{call}:{i}"
            fut = client.submit(_Journaled(fn, label), *args, key=label,
                                       pure=False)
            index[fut.key] = i
            futures.append(fut)
        done = as_completed(futures)
        del futures  # as_completed holds each future until it has finished
        for fut in done:
            i = index[fut.key]
            result = fut.result()
            fut.release()  # the cluster may forget it: a finished, fetched task is never rerun
            del fut
            journal = os.environ.get(JOURNAL_ENV)
            if journal:  # the result is here: no lost worker can make it run again
                _journal(journal, f"got {'_'.join(f'{call}:{i}'.split())} {os.getpid()}\n")
            bar.update(1)
            yield i, result

    def map(self, fn: Callable[..., Any], tasks: Sequence[tuple], *, desc: str | None = None,
            progress: bool = False, unit: str = "task") -> list[Any]:
        """``[fn(*args) for args in tasks]`` on the pool, in task order."""
        out: list[Any] = [None] * len(tasks)
        for i, result in self.imap_unordered(fn, tasks, desc=desc, progress=progress,
                                             unit=unit):
            out[i] = result
        return out

    def close(self) -> None:
        if not self._owned or self.executor is None:
            return
        if self.kind == "dask":
            self.executor.close()
        else:
            self.executor.shutdown()

    def __enter__(self) -> Pool:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"Pool(kind={self.kind!r}, n_workers={self.n_workers})"


class _Done:
    """The future of a task already computed in this process."""

    def __init__(self, value: Any) -> None:
        self._value = value

    def result(self) -> Any:
        return self._value


def open_pool(n_jobs: int = 1, scheduler: str | None = None, *, fork: bool = True) -> Pool:
    """A pool of ``n_jobs`` local processes (1: this process), or the Dask cluster at ``scheduler``.

    Parameters
    ----------
    n_jobs : int
        Local worker processes; ignored when ``scheduler`` is given.
    scheduler : str, optional
        Address of a running Dask scheduler (``tcp://host:port``), e.g. one started with
        ``dask scheduler`` and joined by ``dask worker ADDRESS`` on each machine.
    fork : bool
        Fork the local workers where the platform can (they inherit this process's memory).
    """
    if isinstance(n_jobs, bool) or not isinstance(n_jobs, int) or n_jobs < 1:
        raise ParameterError(f"n_jobs must be an integer >= 1; got {n_jobs!r}")
    if scheduler:
        try:
            from dask.distributed import Client
        except ImportError:  # pragma: no cover - the distributed extra is not installed
            raise ParameterError("--scheduler needs dask.distributed: pip install "
                                 "'talkface[distributed]'") from None
        try:
            client = Client(scheduler, timeout=30)
        except (OSError, TimeoutError) as exc:
            raise ParameterError(f"cannot reach the Dask scheduler at {scheduler}: "
                                 f"{exc}") from None
        threads = sum(client.nthreads().values()) or 1
        return Pool("dask", client, threads)
    if n_jobs == 1:
        return Pool("serial", None, 1)
    if fork and "fork" in mp.get_all_start_methods():
        ex = ProcessPoolExecutor(max_workers=n_jobs, mp_context=mp.get_context("fork"))
        return Pool("processes", ex, n_jobs, shares_memory=True)
    ex = ProcessPoolExecutor(max_workers=n_jobs)  # pragma: no cover - platforms without fork
    return Pool("processes", ex, n_jobs)


def as_pool(executor: Any | None, n_jobs: int = 1) -> contextlib.AbstractContextManager[Pool]:
    """A context giving a Pool: ``executor`` itself (not closed on exit) or a new one.

    ``executor`` may be a :class:`Pool`, a ``dask.distributed.Client``, anything with
    ``submit(fn, *args)``, or None (then ``open_pool(n_jobs)``, closed on exit).
    """
    if executor is None:
        return open_pool(n_jobs)
    if isinstance(executor, Pool):
        return contextlib.nullcontext(executor)
    kind = "dask" if type(executor).__name__ == "Client" and hasattr(executor, "nthreads") \
        else "external"
    n = sum(executor.nthreads().values()) if kind == "dask" else max(n_jobs, 2)
    return contextlib.nullcontext(Pool(kind, executor, n, owned=False))
