"""`talkface corpus build`: resumable, and bit-for-bit reproducible against data/vtl-de."""

from __future__ import annotations

import subprocess
import sys

import pytest
from corpus_helpers import REPO, builtin_or_skip

pytest.importorskip("vocaltractlab_cython")
GENERATOR = REPO / "tools" / "vtl_corpus" / "generate.py"


@pytest.mark.slow
def test_regenerates_two_builtin_utterances_bit_for_bit(tmp_path):
    root = builtin_or_skip()
    prov = (root / "corpus.toml").read_text()
    assert "seed = 1" in prov and "sentences = 320" in prov
    out = tmp_path / "re"
    r = subprocess.run([sys.executable, str(GENERATOR), str(out), "--sentences", "320",
                        "--seed", "1", "--jobs", "2", "--only", "utt0001,utt0002",
                        "--no-progress"], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr[-2000:]
    for uid in ("utt0001", "utt0002"):
        for rel in (f"{uid}.flac", f"{uid}.c3d", f"{uid}.TextGrid", f"truth/{uid}.c3d",
                    f"truth/{uid}.json"):
            assert (out / rel).read_bytes() == (root / rel).read_bytes(), rel


@pytest.mark.slow
def test_build_checks_and_resumes(tmp_path):
    out = tmp_path / "c"
    cmd = [sys.executable, "-m", "talkface.cli", "corpus", "build", str(out), "--sentences", "2",
           "--seed", "7", "--jobs", "2"]
    r = subprocess.run(cmd, capture_output=True, text=True)
    assert r.returncode == 0, r.stderr[-2000:]
    assert "utterances  2" in r.stdout
    assert "synthesising" in r.stderr  # the progress bar
    mtimes = {p: p.stat().st_mtime_ns for p in out.glob("utt*")}
    r2 = subprocess.run(cmd, capture_output=True, text=True)
    assert r2.returncode == 0
    assert "2 already there, 0 synthesised" in r2.stderr
    assert {p: p.stat().st_mtime_ns for p in out.glob("utt*")} == mtimes
    other = subprocess.run(cmd[:-4] + ["--seed", "8", "--jobs", "2"], capture_output=True,
                           text=True)
    assert other.returncode != 0 and "other settings" in other.stderr
