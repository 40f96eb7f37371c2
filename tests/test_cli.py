"""The command line: exit codes, one-line errors, no tracebacks."""

from __future__ import annotations

import subprocess
import sys

import pytest
from corpus_helpers import mini_corpus


def run(*args, cwd=None):
    return subprocess.run([sys.executable, "-m", "talkface.cli", *map(str, args)],
                          capture_output=True, text=True, cwd=cwd)


def test_corpus_check_ok(tmp_path):
    c = mini_corpus(tmp_path / "c")
    r = run("corpus", "check", c)
    assert r.returncode == 0, r.stderr
    assert "utterances  2" in r.stdout and "corpus check: ok" in r.stdout


def test_corpus_check_problems_are_one_line_each(tmp_path):
    c = mini_corpus(tmp_path / "c")
    flac = sorted(c.glob("*.flac"))[0]
    flac.write_bytes(flac.read_bytes()[:1000])
    r = run("corpus", "check", c)
    assert r.returncode == 1
    assert "Traceback" not in r.stderr
    first = r.stderr.splitlines()[0]
    assert first.startswith(str(flac))


def test_missing_corpus_folder(tmp_path):
    r = run("corpus", "check", tmp_path / "nope")
    assert r.returncode == 1 and "Traceback" not in r.stderr
    assert r.stderr.strip() == f"talkface: {tmp_path / 'nope'}: corpus folder not found"


def test_usage_error_exit_2():
    r = run("corpus", "frobnicate")
    assert r.returncode == 2


def test_features_extract(tmp_path, fixtures_dir):
    import numpy as np

    out = tmp_path / "f.npz"
    r = run("features", "extract", fixtures_dir / "arctic" / "arctic_a0007.wav", "-o", out)
    assert r.returncode == 0, r.stderr
    with np.load(out) as z:
        assert z["lpcc"].shape[1] == 15 and z["lsp"].shape[1] == 17
        assert z["lpcc"].shape[0] == z["lsp"].shape[0]


def test_features_extract_bad_audio(tmp_path):
    bad = tmp_path / "empty.wav"
    bad.write_bytes(b"")
    r = run("features", "extract", bad, "-o", tmp_path / "o.npz")
    assert r.returncode == 1 and "Traceback" not in r.stderr
    assert r.stderr.startswith(f"talkface: {bad}")
    assert not (tmp_path / "o.npz").exists()


@pytest.mark.slow
def test_train_all_three_kinds_then_animate_markers(tmp_path):
    import json

    c = mini_corpus(tmp_path / "c", n=4)
    for kind in ("ihmm", "chmm", "phmm"):
        out = tmp_path / f"m-{kind}"
        r = run("train", c, "--model", kind, "--states", 3, 3, "--max-async", 1, "-o", out,
                "--holdout", 1, "--iter-init", 2, "--iter-isolated", 2, "--iter-embedded", 1,
                "--components", 5, "--jobs", 1)
        assert r.returncode == 0, r.stderr
        doc = json.loads((out / "model.json").read_text())
        assert doc["meta"]["held_out"] and len(doc["meta"]["training_utterances"]) == 3
        assert f"{kind} [3,3] async 1, 7 joint states" in r.stdout
    held = doc["meta"]["held_out"][0]
    r = run("animate", c / f"{held}.flac", "--model", tmp_path / "m-phmm", "--method", "chmm",
            "--markers", tmp_path / "x.c3d")
    assert r.returncode == 2 and "holds a phmm model" in r.stderr
    r = run("animate", c / f"{held}.flac", "--model", tmp_path / "m-phmm",
            "--markers", tmp_path / "x.c3d", "--csv", tmp_path / "x.csv")
    assert r.returncode == 0, r.stderr
    assert (tmp_path / "x.c3d").is_file() and (tmp_path / "x.csv").is_file()
