"""A real Dask cluster: `dask scheduler` and `dask worker` processes, one worker killed mid-run.

The scheduler and the workers are started with the distributed package's own command line as
separate processes on 127.0.0.1; `talkface experiment --scheduler` and `talkface train
--scheduler` run against them while the test SIGKILLs one worker. The runs must complete,
their results must be byte-identical to local runs (the task JSONs without their wall-clock
``seconds`` field; the model's npz files whole and its model.json without ``train_seconds`` and
``command``), and the task journal (talkface.parallel) must show no task run more often than
once plus once per run lost with the killed worker.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from collections import Counter
from pathlib import Path

import pytest
from corpus_helpers import mini_corpus

from talkface.parallel import JOURNAL_ENV

distributed = pytest.importorskip("dask.distributed")

REPO = Path(__file__).resolve().parents[1]
DASK = Path(sys.executable).with_name("dask")
TIMEOUT = 900  # seconds for any one command (a bound for a hung run, not a timing): the whole
# test takes about 40 s alone and over 10 min on a 2-core machine at load average 30


def _env(tmp: Path) -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(REPO / "src"), env.get("PYTHONPATH", "")])
    env["TALKFACE_CACHE"] = str(tmp / "cache")
    env[JOURNAL_ENV] = str(tmp / "journal.txt")
    env["OMP_NUM_THREADS"] = env["OPENBLAS_NUM_THREADS"] = "1"
    env["DASK_DISTRIBUTED__WORKER__DAEMON"] = "False"
    return env


class Cluster:
    """A scheduler and its workers, each a separate process group; all killed on close."""

    def __init__(self, tmp: Path) -> None:
        self.tmp = tmp
        self.env = _env(tmp)
        self.file = tmp / "scheduler.json"
        self.procs: list[subprocess.Popen] = []
        self._start("scheduler", [str(DASK), "scheduler", "--host", "127.0.0.1", "--port", "0",
                                  "--no-dashboard", "--scheduler-file", str(self.file)])
        deadline = time.monotonic() + 60
        while not self.file.is_file() and time.monotonic() < deadline:
            time.sleep(0.1)
        assert self.file.is_file(), self._logs()
        self.address = json.loads(self.file.read_text())["address"]

    def _start(self, name: str, cmd: list[str]) -> subprocess.Popen:
        log = open(self.tmp / f"{name}.log", "wb")  # noqa: SIM115 - closed with the process
        p = subprocess.Popen(cmd, env=self.env, stdout=log, stderr=subprocess.STDOUT,
                             start_new_session=True, cwd=self.tmp)
        log.close()
        self.procs.append(p)
        return p

    def add_worker(self, name: str) -> int:
        """Start a worker without a nanny (so SIGKILL really loses it); returns its pid."""
        n = len(self.workers())
        p = self._start(name, [str(DASK), "worker", self.address, "--nthreads", "1",
                               "--no-nanny", "--no-dashboard", "--name", name,
                               "--local-directory", str(self.tmp / name)])
        with distributed.Client(self.address, timeout=30) as client:
            client.wait_for_workers(n + 1, timeout=60)
        assert p.poll() is None, self._logs()
        return p.pid

    def workers(self) -> dict[str, int]:
        with distributed.Client(self.address, timeout=30) as client:
            return client.run(os.getpid)

    def _logs(self) -> str:
        return "\n".join(p.read_text(errors="replace")[-2000:] for p in self.tmp.glob("*.log"))

    def close(self) -> None:
        for p in reversed(self.procs):
            if p.poll() is None:
                os.killpg(p.pid, signal.SIGTERM)
        for p in self.procs:
            try:
                p.wait(timeout=15)
            except subprocess.TimeoutExpired:
                os.killpg(p.pid, signal.SIGKILL)
                p.wait(timeout=15)


@pytest.fixture
def cluster(tmp_path):
    c = Cluster(tmp_path)
    try:
        yield c
    finally:
        c.close()


def _talkface(args: list[str], env: dict[str, str]) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "talkface.cli", *args], env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _journal(path: Path) -> list[tuple[str, str, int]]:
    if not path.is_file():
        return []
    return [(w[0], w[1], int(w[2])) for w in
            (line.split() for line in path.read_text().splitlines()) if len(w) == 3]


def _run_killing(cmd: list[str], env: dict[str, str], journal: Path, victim: int,
                 prefix: str, after: int, linger: float) -> tuple[str, str]:
    """Run a talkface command; SIGKILL ``victim`` inside a task: once it has started ``after``
    tasks whose label starts with ``prefix`` and one of them has been running ``linger`` s."""
    proc = _talkface(cmd, env)
    killed = False
    seen: dict[str, float] = {}
    deadline = time.monotonic() + TIMEOUT
    while proc.poll() is None and time.monotonic() < deadline:
        if not killed:
            rows = [r for r in _journal(journal) if r[2] == victim and r[1].startswith(prefix)]
            started = {label for what, label, _ in rows if what == "start"}
            running = started - {label for what, label, _ in rows if what == "end"}
            now = time.monotonic()
            for label in running:
                seen.setdefault(label, now)
            if len(started) >= after and any(now - seen[lb] >= linger for lb in running):
                with journal.open("a") as f:  # what the client had received by now is safe
                    f.write(f"kill - {victim}\n")
                os.kill(victim, signal.SIGKILL)
                killed = True
        time.sleep(0.01)
    if proc.poll() is None:
        proc.kill()
    out, err = proc.communicate(timeout=30)
    assert killed, f"the victim never ran a {prefix} task:\n{err[-3000:]}"
    assert proc.returncode == 0, err[-3000:]
    return out, err


def _recomputation(journal: Path, victim: int, since: int) -> tuple[int, int, Counter]:
    """(tasks lost with the victim, runs beyond the first, runs per label) from line ``since``.

    A task is lost if it ran on the victim and its result had not reached the client when the
    victim was killed: it was still running, or it had finished and its result still lived on
    the victim (the client fetches each result as soon as it is ready, but not instantly)."""
    rows = _journal(journal)[since:]
    kill_at = next(n for n, (what, _, pid) in enumerate(rows) if what == "kill" and pid == victim)
    starts = Counter(label for what, label, _ in rows if what == "start")
    on_victim = {label for what, label, pid in rows if what == "start" and pid == victim}
    received = {label for what, label, _ in rows[:kill_at] if what == "got"}
    ended = {label for what, label, pid in rows[:kill_at] if what == "end" and pid == victim}
    lost = on_victim - received
    # Finished on the victim but not yet fetched: the client fetches each result as soon as it
    # is ready, so at most the one that finished just before the kill (a client that left
    # results on the workers would lose every task the victim had finished).
    assert len(ended - received) <= 1, sorted(ended - received)
    extra = sum(n - 1 for n in starts.values())
    for label, n in starts.items():  # a rerun only for a task that was on the dead worker
        assert n == 1 or (n == 2 and label in on_victim), (label, n)
    return len(lost), extra, starts


def _without_seconds(folder: Path) -> dict[str, str]:
    out = {}
    for p in sorted((folder / "tasks").glob("*.json")):
        doc = json.loads(p.read_text())
        doc.pop("seconds")
        out[p.name] = json.dumps(doc, sort_keys=True)
    return out


def test_cluster_survives_a_killed_worker(tmp_path, cluster):
    corpus = mini_corpus(tmp_path / "corpus", n=4)
    env = cluster.env
    journal = Path(env[JOURNAL_ENV])
    victim = cluster.add_worker("w1")
    cluster.add_worker("w2")

    # -- the experiment: kill w1 0.2 s into a task ------------------------------------------
    args = ["experiment", str(corpus), "--table", "1", "--kinds", "chmm", "--folds", "2",
            "--ratio", "1", "--iterations", "1", "2", "1"]
    _run_killing([*args, "-o", str(tmp_path / "dask"), "--scheduler", cluster.address], env,
                 journal, victim, "run_task", after=1, linger=0.2)
    lost, extra, starts = _recomputation(journal, victim, 0)
    n_tasks = sum(1 for label in starts if label.startswith("run_task"))
    print(f"\nexperiment: {n_tasks} tasks, {lost} lost with the killed worker, "
          f"{extra} recomputed")
    assert lost >= 1  # the kill really cost a task
    assert extra <= lost
    assert len(cluster.workers()) == 1
    local_env = {k: v for k, v in env.items() if k != JOURNAL_ENV}
    proc = _talkface([*args, "-o", str(tmp_path / "local"), "--jobs", "1"], local_env)
    out, err = proc.communicate(timeout=TIMEOUT)
    assert proc.returncode == 0, err[-3000:]
    remote, local = _without_seconds(tmp_path / "dask"), _without_seconds(tmp_path / "local")
    assert len(local) == n_tasks == 6 and remote == local

    # -- training: a fresh second worker, killed inside an E-step chunk after its third -------
    victim = cluster.add_worker("w3")
    since = len(_journal(journal))
    train = ["train", str(corpus), "--model", "chmm", "--states", "3", "3", "--max-async", "1",
             "--iter-init", "2", "--iter-isolated", "3", "--iter-embedded", "2",
             "--components", "6"]
    _run_killing([*train, "-o", str(tmp_path / "model-dask"), "--scheduler", cluster.address],
                 env, journal, victim, "", after=3, linger=0.0)
    lost, extra, starts = _recomputation(journal, victim, since)
    print(f"train: {len(starts)} tasks, {lost} lost with the killed worker, {extra} recomputed")
    assert extra <= lost
    proc = _talkface([*train, "-o", str(tmp_path / "model-local"), "--jobs", "1"], local_env)
    out, err = proc.communicate(timeout=TIMEOUT)
    assert proc.returncode == 0, err[-3000:]
    for name in ("dbn.npz", "optical.npz", "baseline.npz"):
        assert (tmp_path / "model-dask" / name).read_bytes() == \
            (tmp_path / "model-local" / name).read_bytes(), name
    docs = []
    for side in ("model-dask", "model-local"):
        doc = json.loads((tmp_path / side / "model.json").read_text())
        for key in ("train_seconds", "command"):
            doc["meta"].pop(key)
        # the document's own checksum covers the two fields above, which differ by design
        doc.pop("document_sha256")
        docs.append(doc)
    assert docs[0] == docs[1]
