"""talkface.corpus.generator: how the generator is run (with a stand-in that records it)."""

from __future__ import annotations

import json
import sys

import pytest

from talkface.corpus.generator import build_corpus, generator_script
from talkface.errors import DataError, TalkfaceError

FAKE = """
import json, sys
from pathlib import Path
Path(sys.argv[1]).mkdir(parents=True, exist_ok=True)
Path(sys.argv[1], "argv.json").write_text(json.dumps(sys.argv[1:]))
sys.exit(int(__import__("os").environ.get("FAKE_EXIT", "0")))
"""


@pytest.fixture
def fake(tmp_path, monkeypatch):
    script = tmp_path / "generate.py"
    script.write_text(FAKE)
    monkeypatch.setenv("TALKFACE_VTL_GENERATOR", str(script))
    return script


def test_the_options_reach_the_generator(tmp_path, fake):
    out = tmp_path / "c"
    # the stand-in writes no corpus: the check after it says so
    with pytest.raises(DataError, match="corpus.toml not found"):
        build_corpus(out, sentences=5, seed=9, jobs=2, timing_variation=False,
                     recording=False, noise="pink", snr=10.0)
    argv = json.loads((out / "argv.json").read_text())
    assert argv == [str(out), "--sentences", "5", "--seed", "9", "--jobs", "2",
                    "--no-timing-variation", "--no-recording", "--noise", "pink", "--snr",
                    "10.0"]


def test_a_failing_or_missing_generator_is_one_error(tmp_path, fake, monkeypatch):
    assert generator_script() == fake
    monkeypatch.setenv("FAKE_EXIT", "3")
    with pytest.raises(TalkfaceError, match="corpus generator failed \\(exit status 3\\)"):
        build_corpus(tmp_path / "c")
    monkeypatch.setenv("TALKFACE_VTL_GENERATOR", str(tmp_path / "nowhere.py"))
    with pytest.raises(DataError, match="nowhere.py: corpus generator not found"):
        build_corpus(tmp_path / "c")


def test_the_default_generator_is_the_source_checkout():
    script = generator_script()
    assert script.parts[-3:] == ("tools", "vtl_corpus", "generate.py")
    assert script.is_file() or "site-packages" in str(sys.modules["talkface"].__file__)
