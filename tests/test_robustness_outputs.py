"""Issue 13, point 1: no command deletes, overwrites or half-writes a file it did not create.

Every refusal is checked three ways: the exit status and the one line on stderr, the bytes of
every file that was there before (hashed before and after), and no temporary file left behind.
"""

from __future__ import annotations

import hashlib
import os
import stat
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from corpus_helpers import mini_corpus

from talkface.errors import DataError
from talkface.io import atomic_folder, atomic_output, check_output_file, check_outputs


def run(*args, env=None):
    return subprocess.run([sys.executable, "-m", "talkface.cli", *map(str, args)],
                          capture_output=True, text=True, env=env)


def snapshot(root: Path) -> dict[str, str]:
    """Every file under root (hidden ones too) -> SHA-256 of its bytes."""
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}


def one_line_refusal(r, *needles):
    assert r.returncode != 0
    assert "Traceback" not in r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1, r.stderr
    for n in needles:
        assert n in lines[0], lines[0]
    return lines[0]


# -- train -o ----------------------------------------------------------------------------------

def test_train_output_the_corpus_itself_is_refused(tmp_path):
    c = mini_corpus(tmp_path / "c")
    before = snapshot(c)
    r = run("train", c, "-o", c, "--jobs", 1)
    one_line_refusal(r, str(c), "input")
    assert snapshot(c) == before


def test_train_output_a_folder_with_notes_is_refused(tmp_path):
    c = mini_corpus(tmp_path / "c")
    notes = tmp_path / "mine"
    notes.mkdir()
    (notes / "notes.txt").write_text("my thesis, do not lose\n")
    r = run("train", c, "-o", notes, "--jobs", 1)
    one_line_refusal(r, str(notes), "not a talkface model folder")
    assert (notes / "notes.txt").read_text() == "my thesis, do not lose\n"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["c", "mine"]  # no temporary left


def test_train_output_a_file_or_parent_of_the_corpus_is_refused(tmp_path):
    c = mini_corpus(tmp_path / "c")
    f = tmp_path / "model.txt"
    f.write_text("x")
    one_line_refusal(run("train", c, "-o", f), "not a folder")
    assert f.read_text() == "x"
    before = snapshot(tmp_path)
    one_line_refusal(run("train", c, "-o", tmp_path), "input")  # the corpus lies inside it
    assert snapshot(tmp_path) == before


def test_model_save_replaces_only_a_model_folder(tmp_path):
    from talkface.model import TalkingFaceModel, is_model_folder

    c = mini_corpus(tmp_path / "c")
    before = snapshot(c)
    with pytest.raises(DataError, match="not a talkface model folder"):
        with atomic_folder(c, is_ours=is_model_folder, what="model folder"):
            pass
    assert snapshot(c) == before
    assert callable(TalkingFaceModel.save)


def test_atomic_folder_swaps_a_folder_of_its_kind_and_keeps_it_on_failure(tmp_path):
    def ours(p):
        return (p / "kind.txt").is_file()

    out = tmp_path / "out"
    with atomic_folder(out, is_ours=ours, what="thing") as tmp:
        (tmp / "kind.txt").write_text("1")
    assert (out / "kind.txt").read_text() == "1"
    with pytest.raises(RuntimeError):
        with atomic_folder(out, is_ours=ours, what="thing") as tmp:
            (tmp / "kind.txt").write_text("2")
            raise RuntimeError("the writer failed half way")
    assert (out / "kind.txt").read_text() == "1"  # the old folder is untouched
    with atomic_folder(out, is_ours=ours, what="thing") as tmp:
        (tmp / "kind.txt").write_text("3")
    assert (out / "kind.txt").read_text() == "3"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]


# -- single files ------------------------------------------------------------------------------

def test_features_extract_output_equal_to_the_input_is_refused(tmp_path, fixtures_dir):
    wav = tmp_path / "speech.wav"
    wav.write_bytes((fixtures_dir / "arctic" / "arctic_a0007.wav").read_bytes())
    digest = hashlib.sha256(wav.read_bytes()).hexdigest()
    link = tmp_path / "link.npz"
    os.link(wav, link)  # the same file under another name and the right suffix
    for out in (wav, link):
        one_line_refusal(run("features", "extract", wav, "-o", out), str(wav))
        assert hashlib.sha256(wav.read_bytes()).hexdigest() == digest


@pytest.mark.parametrize("target", ["/dev/null", "dir"])
def test_a_device_node_or_folder_as_output_is_refused(tmp_path, fixtures_dir, target):
    path = Path(target) if target.startswith("/") else tmp_path / target
    if target == "dir":
        path.mkdir()
        (path / "keep.txt").write_text("k")
    mode = os.stat(path).st_mode
    r = run("features", "extract", fixtures_dir / "arctic" / "arctic_a0007.wav", "-o", path)
    one_line_refusal(r, str(path), "regular file" if target.startswith("/") else "folder")
    assert os.stat(path).st_mode == mode  # /dev/null is still the character device
    if target == "dir":
        assert (path / "keep.txt").read_text() == "k"


def test_check_output_file_refusals(tmp_path):
    inp = tmp_path / "a.c3d"
    inp.write_bytes(b"x")
    (tmp_path / "f").write_text("a file")
    with pytest.raises(DataError, match="is the input"):
        check_output_file(inp, inputs=[inp])
    sym = tmp_path / "s.c3d"
    sym.symlink_to(inp)
    with pytest.raises(DataError, match="is the input"):
        check_output_file(sym, inputs=[inp])
    with pytest.raises(DataError, match="must end with .csv"):
        check_output_file(tmp_path / "speech.wav", suffixes=(".csv",))
    with pytest.raises(DataError, match="not a folder"):
        check_output_file(tmp_path / "f" / "out.csv")
    with pytest.raises(DataError, match="file name too long"):
        check_output_file(tmp_path / ("n" * 249 + ".csv"))
    with pytest.raises(DataError, match="--markers and -o name the same file"):
        check_outputs({"-o": (tmp_path / "x.c3d", None, None),
                       "--markers": (tmp_path / "x.c3d", None, None)})
    fifo = tmp_path / "pipe.csv"
    os.mkfifo(fifo)
    with pytest.raises(DataError, match="not a regular file"):
        check_output_file(fifo)
    assert stat.S_ISFIFO(os.stat(fifo).st_mode)


def test_atomic_output_fsyncs_and_leaves_nothing_on_failure(tmp_path, monkeypatch):
    target = tmp_path / "t.txt"
    target.write_text("old")
    synced = []
    real = os.fsync
    monkeypatch.setattr(os, "fsync", lambda fd: (synced.append(fd), real(fd)))
    with pytest.raises(ZeroDivisionError):
        with atomic_output(target) as tmp:
            tmp.write_text("half")
            1 / 0  # noqa: B018
    assert target.read_text() == "old" and sorted(tmp_path.iterdir()) == [target]
    assert not synced
    with atomic_output(target) as tmp:
        tmp.write_text("new")
    assert target.read_text() == "new" and len(synced) >= 1
    assert sorted(tmp_path.iterdir()) == [target]


def test_atomic_output_turns_os_errors_into_one_line(tmp_path):
    target = tmp_path / "t.bin"
    with pytest.raises(DataError, match=r"t\.bin: cannot write: no space left"):
        with atomic_output(target) as tmp:
            raise OSError(28, "No space left on device", str(tmp))
    assert not target.exists() and not list(tmp_path.iterdir())


# -- animate and demo --------------------------------------------------------------------------

def test_animate_outputs_are_checked_before_anything_runs(tmp_path):
    c = mini_corpus(tmp_path / "c")
    audio = sorted(c.glob("*.flac"))[0]
    c3d = audio.with_suffix(".c3d")
    before = snapshot(c)
    model = tmp_path / "no-model-needed"  # refused before the model is read
    cases = [
        (("-o", tmp_path / "v.mp4", "--compare", c3d, "--markers", c3d), "is the input"),
        (("--csv", audio.with_suffix(".csv"), "--markers", audio.with_suffix(".TextGrid")),
         "must end with .c3d"),
        (("--markers", audio), "must end with .c3d"),    # a typo naming the speech
        (("--csv", tmp_path / "x.csv", "--markers", tmp_path / "x.csv"), "must end with .c3d"),
        (("--csv", "/dev/null"), "regular file"),
        (("-o", tmp_path / "v.mp4", "--compare", tmp_path / "nope.c3d"), "--compare file not"),
        (("--markers", tmp_path / "m.c3d", "--compare", c3d), "--compare shows a recording"),
        (("--markers", tmp_path / "m.c3d", "--phone-map", tmp_path / "nope.txt"),
         "--phone-map file not found"),
        (("--markers", tmp_path / "m.c3d", "--smooth", -5), "--smooth"),
        (("--markers", tmp_path / "m.c3d", "--smooth", "nan"), "--smooth"),
    ]
    for extra, needle in cases:
        r = run("animate", audio, "--model", model, *extra)
        one_line_refusal(r, needle)
    assert snapshot(c) == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["c"]


def test_demo_output_refusals(tmp_path):
    f = tmp_path / "file.txt"
    f.write_text("mine")
    one_line_refusal(run("demo", "-o", f), "not a folder")
    notes = tmp_path / "notes"
    notes.mkdir()
    (notes / "notes.txt").write_text("n")
    one_line_refusal(run("demo", "-o", notes), "not a talkface demo folder", "--overwrite")
    one_line_refusal(run("demo", "-o", tmp_path / "new", "--sentences", -1), "--sentences")
    assert f.read_text() == "mine" and (notes / "notes.txt").read_text() == "n"
    assert not (tmp_path / "new").exists()


def test_experiment_and_corpus_build_refuse_foreign_folders(tmp_path):
    c = mini_corpus(tmp_path / "c")
    before = snapshot(c)
    one_line_refusal(run("experiment", c, "-o", c, "--report-only"), "input")
    notes = tmp_path / "notes"
    notes.mkdir()
    (notes / "notes.txt").write_text("n")
    one_line_refusal(run("experiment", c, "-o", notes), "not a talkface report folder")
    one_line_refusal(run("corpus", "build", notes, "--sentences", 1), "not a talkface corpus")
    assert snapshot(c) == before and (notes / "notes.txt").read_text() == "n"


def test_c3d_writer_detects_a_short_write(tmp_path, monkeypatch):
    """ezc3d reports no error on a full disk; the written file is checked against its header."""
    import ezc3d

    from talkface.corpus.formats import write_c3d

    real_write = ezc3d.c3d.write

    def short_write(self, name, *a, **k):
        real_write(self, name, *a, **k)
        with open(name, "r+b") as fh:
            fh.truncate(24576)

    monkeypatch.setattr(ezc3d.c3d, "write", short_write)
    with pytest.raises(DataError, match="incomplete"):
        write_c3d(tmp_path / "m.c3d", np.zeros((400, 20, 3)), [f"M{i}" for i in range(20)], 120)
    assert not list(tmp_path.iterdir())


def test_feature_cache_is_announced_once_and_configurable(tmp_path):
    c = mini_corpus(tmp_path / "c")
    cache = tmp_path / "my-cache"
    env = dict(os.environ, TALKFACE_CACHE=str(cache))
    r = run("features", c, "--jobs", 1, env=env)
    assert r.returncode == 0, r.stderr
    assert r.stderr.count(f"feature cache: {cache}") == 1
    assert len(list(cache.glob("*.npz"))) == 2
    r = run("features", c, "--jobs", 1, "--cache-dir", tmp_path / "other", env=env)
    assert r.returncode == 0 and f"feature cache: {tmp_path / 'other'}" in r.stderr
    assert len(list((tmp_path / "other").glob("*.npz"))) == 2
