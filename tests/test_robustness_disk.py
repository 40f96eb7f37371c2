"""Issue 13, point 2: every CLI verb on a full disk and on a read-only target.

The full disk is a file-size limit in the child (RLIMIT_FSIZE, as `prlimit --fsize` sets it:
a write past it fails with EFBIG, and a C library that ignores the error leaves a short file,
which is what a full disk does). The read-only target is a read-only tmpfs where mounting is
allowed (root), else a folder without write permission. Each verb must end with one line
naming the output and the problem, a non-zero exit status and no traceback; no output may be
left half-written, no temporary file left behind, and an earlier output stays intact.
"""

from __future__ import annotations

import hashlib
import json
import os
import resource
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from corpus_helpers import REPO, mini_corpus

MODEL = REPO / "data" / "models" / "chmm-3x3-a1"
LIMIT = 16 * 1024  # bytes: every output of these commands is larger


def run(*args, fsize: int | None = None, env=None):
    def limit():
        if fsize is not None:
            resource.setrlimit(resource.RLIMIT_FSIZE, (fsize, fsize))

    e = dict(os.environ, **(env or {}))
    return subprocess.run([sys.executable, "-m", "talkface.cli", *map(str, args)],
                          capture_output=True, text=True, preexec_fn=limit, env=e)


def files(root: Path) -> dict[str, str]:
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}


def failed_cleanly(r, out: Path, *needles):
    assert r.returncode == 1, (r.returncode, r.stdout, r.stderr)
    assert "Traceback" not in r.stderr and "Error:" not in r.stderr.split("talkface:")[0]
    last = r.stderr.strip().splitlines()[-1]
    assert last.startswith("talkface: "), r.stderr
    for n in needles:
        assert n in last, last
    leftovers = [p.name for p in out.parent.iterdir() if p.name.startswith(f".{out.name}")]
    assert not leftovers, leftovers
    return last


@pytest.fixture(scope="module")
def setting(tmp_path_factory):
    if not (MODEL / "model.json").is_file():
        pytest.skip("the shipped model is not present")
    tmp = tmp_path_factory.mktemp("disk")
    c = mini_corpus(tmp / "c", n=3)
    uid = json.loads((MODEL / "model.json").read_text())["meta"]["held_out"][0]
    from corpus_helpers import BUILTIN

    speech = tmp / "speech.flac"
    shutil.copy(BUILTIN / f"{uid}.flac", speech)
    shutil.copy(BUILTIN / f"{uid}.TextGrid", tmp / "speech.TextGrid")
    return tmp, c, speech


def verbs(tmp: Path, c: Path, speech: Path, out: Path):
    """(name, argv, the output path it writes) for every verb that writes something."""
    train = ["train", c, "--holdout", 1, "--iter-init", 1, "--iter-isolated", 1,
             "--iter-embedded", 1, "--components", 3, "--jobs", 1]
    return [
        ("features extract", ["features", "extract", speech, "-o", out / "f.npz"], out / "f.npz"),
        ("train", [*train, "-o", out / "model"], out / "model"),
        ("animate --markers", ["animate", speech, "--model", MODEL, "--markers",
                               out / "m.c3d"], out / "m.c3d"),
        ("animate --csv", ["animate", speech, "--model", MODEL, "--csv", out / "m.csv"],
         out / "m.csv"),
        ("animate --glb", ["animate", speech, "--model", MODEL, "--glb", out / "m.glb"],
         out / "m.glb"),
        ("animate -o", ["animate", speech, "--model", MODEL, "-o", out / "v.mp4", "--size",
                        64], out / "v.mp4"),
        ("experiment", ["experiment", c, "-o", out / "exp", "--table", "2", "--folds", 2,
                        "--kinds", "chmm", "--iterations", 1, 1, 1, "--jobs", 1], out / "exp"),
        ("demo", ["demo", "-o", out / "demo", "--sentences", 1], out / "demo"),
    ]


@pytest.mark.slow
def test_every_verb_on_a_full_disk(setting):
    tmp, c, speech = setting
    out = tmp / "full"
    out.mkdir(exist_ok=True)
    before = files(c)
    seen = {}
    for name, argv, target in verbs(tmp, c, speech, out):
        r = run(*argv, fsize=LIMIT, env={"TALKFACE_CACHE": str(tmp / "cache")})
        seen[name] = failed_cleanly(r, target, "cannot write")
        if target.suffix:  # a file output: nothing under its name
            assert not target.exists(), name
        else:              # a folder output: nothing, or only complete files in it
            for p in target.rglob("*") if target.exists() else []:
                # hidden names are temporaries; the demo's marker is its first, whole file
                assert not p.name.startswith(".") or p.name == ".talkface-demo.json", (name, p)
    assert files(c) == before
    assert len(seen) == 8


def test_a_full_disk_keeps_the_previous_output(setting):
    tmp, c, speech = setting
    out = tmp / "keep"
    out.mkdir(exist_ok=True)
    target = out / "m.c3d"
    r = run("animate", speech, "--model", MODEL, "--markers", target)
    assert r.returncode == 0, r.stderr
    good = target.read_bytes()
    r = run("animate", speech, "--model", MODEL, "--markers", target, fsize=LIMIT)
    failed_cleanly(r, target, "cannot write")
    assert target.read_bytes() == good


@pytest.fixture
def read_only(tmp_path):
    ro = tmp_path / "ro"
    ro.mkdir()
    if os.geteuid() == 0:
        r = subprocess.run(["mount", "-t", "tmpfs", "-o", "ro,size=1m", "tmpfs", str(ro)],
                           capture_output=True)
        if r.returncode != 0:
            pytest.skip("root, but mount is not allowed here: no read-only target to test on")
        yield ro, "read-only file system"
        subprocess.run(["umount", str(ro)], check=False)
    else:
        ro.chmod(0o555)
        yield ro, "permission denied"
        ro.chmod(0o755)


@pytest.mark.slow
def test_every_verb_on_a_read_only_target(setting, read_only):
    tmp, c, speech = setting
    ro, why = read_only
    before = files(c)
    for name, argv, target in verbs(tmp, c, speech, ro):
        r = run(*argv, env={"TALKFACE_CACHE": str(tmp / "cache")})
        last = failed_cleanly(r, target, why)
        assert str(target) in last or str(ro) in last, (name, last)
    assert files(c) == before
    assert not list(ro.iterdir())


def test_a_name_too_long_and_a_folder_for_a_file(setting):
    tmp, c, speech = setting
    long = tmp / ("n" * 249 + ".npz")
    r = run("features", "extract", speech, "-o", long)
    failed_cleanly(r, long, "file name too long")
    d = tmp / "adir.c3d"
    d.mkdir(exist_ok=True)
    r = run("animate", speech, "--model", MODEL, "--markers", d)
    failed_cleanly(r, d, "folder")
