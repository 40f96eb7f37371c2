"""Small corpora for tests, made by copying utterances of the built-in corpus; the shipped
model."""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent
BUILTIN = Path(os.environ.get("TALKFACE_TEST_CORPUS", REPO / "data" / "vtl-de"))


SHIPPED_MODEL = REPO / "data" / "models" / "chmm-3x3-a1"


def shipped_model_or_skip():
    """The shipped model, loaded afresh (each test module gets its own, as they may change it);
    skips where it is absent."""
    from talkface.model import TalkingFaceModel

    if not (SHIPPED_MODEL / "model.json").is_file():
        pytest.skip("the shipped model data/models/chmm-3x3-a1 is not present")
    return TalkingFaceModel.load(SHIPPED_MODEL)


def builtin_or_skip() -> Path:
    if not (BUILTIN / "corpus.toml").is_file():
        pytest.skip("the built-in corpus data/vtl-de is not present")
    return BUILTIN


def mini_corpus(dst: Path, n: int = 2) -> Path:
    """Copy corpus.toml, the neutral face and the first n utterances into dst."""
    src = builtin_or_skip()
    dst.mkdir(parents=True, exist_ok=True)
    for name in ("corpus.toml", "neutral.c3d"):
        shutil.copy(src / name, dst / name)
    ids = sorted(p.stem for p in src.glob("utt*.c3d"))[:n]
    for uid in ids:
        for suffix in (".flac", ".c3d", ".TextGrid"):
            shutil.copy(src / f"{uid}{suffix}", dst / f"{uid}{suffix}")
    return dst
