"""Packaging habits: the version is written once; the library runs without the bench extras."""

from __future__ import annotations

import importlib.metadata
import subprocess
import sys
import tomllib
from pathlib import Path

import talkface

ROOT = Path(__file__).resolve().parents[1]


def test_the_version_is_written_once():
    """pyproject takes it from talkface.__version__ (setuptools reads the assignment), so the
    package metadata and the code cannot disagree."""
    doc = tomllib.loads((ROOT / "pyproject.toml").read_text())
    assert "version" not in doc["project"] and "version" in doc["project"]["dynamic"]
    assert doc["tool"]["setuptools"]["dynamic"]["version"] == {"attr": "talkface.__version__"}
    assert talkface.__version__ not in (ROOT / "pyproject.toml").read_text()
    assert importlib.metadata.version("talkface") == talkface.__version__


def test_pysptk_is_an_extra_not_a_dependency():
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    assert not any(d.startswith("pysptk") for d in project["dependencies"])
    assert any(d.startswith("pysptk") for d in project["optional-dependencies"]["bench"])


BLOCKED = """
import importlib.abc, importlib, pkgutil, sys
import numpy as np

class Block(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] == "pysptk":
            raise ImportError("pysptk is blocked")
        return None

sys.meta_path.insert(0, Block())
import talkface
for m in pkgutil.walk_packages(talkface.__path__, "talkface."):
    importlib.import_module(m.name)
from talkface.errors import TalkfaceError
from talkface.features.acoustic import acoustic_features, acoustic_features_reference
y = np.random.default_rng(0).normal(size=16000)
f = acoustic_features(y, 16000)
assert f["lpcc"].shape[1] == 15 and np.isfinite(f["lsp"]).all()
try:
    acoustic_features_reference(y, 16000)
except TalkfaceError as exc:
    print("reference:", exc)
"""


def test_the_library_runs_without_pysptk():
    """Every module imports and the features compute with pysptk unimportable; only the
    reference needs it, and says how to get it."""
    env_path = str(ROOT / "src")
    out = subprocess.run([sys.executable, "-c", BLOCKED], capture_output=True, text=True,
                         env={"PYTHONPATH": env_path, "PATH": "/usr/bin:/bin"}, timeout=600)
    assert out.returncode == 0, out.stderr
    assert "reference: acoustic_features_reference needs pysptk" in out.stdout
