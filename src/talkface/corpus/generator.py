"""``talkface corpus build``: the corpus generator, run as a separate program.

The generator (``tools/vtl_corpus/generate.py``, GPL-3.0, VocalTractLab articulatory
synthesis) is a program of its own that talkface runs and never imports, so that its licence
stays with it.  :func:`build_corpus` runs it on a folder (resumable: the generator skips what
is there and refuses a folder made with other settings) and checks the result.

Public API
----------
generator_script   where the generator is (``TALKFACE_VTL_GENERATOR`` overrides)
build_corpus       run the generator, then :func:`talkface.corpus.layout.check_corpus`
"""

from __future__ import annotations

import logging
import os
import subprocess
import sys
from pathlib import Path

from talkface.corpus.layout import CheckReport, check_corpus
from talkface.errors import DataError, TalkfaceError

__all__ = ["build_corpus", "generator_script"]

log = logging.getLogger(__name__)

#: noises the generator can mix into the speech
NOISES = ("none", "white", "pink", "babble")


def generator_script() -> Path:
    """The GPL-3.0 corpus generator, a separate program that talkface runs and never imports:
    ``$TALKFACE_VTL_GENERATOR``, else ``tools/vtl_corpus/generate.py`` of the source checkout."""
    env = os.environ.get("TALKFACE_VTL_GENERATOR")
    return Path(env) if env else (Path(__file__).resolve().parents[3] / "tools" / "vtl_corpus"
                                  / "generate.py")


def build_corpus(out: str | Path, *, sentences: int = 320, seed: int = 1, jobs: int = 1,
                 timing_variation: bool = True, visual_only: bool = True,
                 recording: bool = True, noise: str = "none", snr: float = 20.0) -> CheckReport:
    """Generate (or complete) a corpus in ``out`` and check it.

    Parameters
    ----------
    sentences, seed, jobs
        How many utterances, the seed of every random choice, worker processes.
    timing_variation
        Lip lead/lag and jitter on VTL's gesture timing (False: plain VTL timing).
    visual_only
        Smile, jaw-posture and eyebrow motion beyond VTL's geometry.
    recording
        Head motion, jitter and gaps of a recording (False: recorded = truth).
    noise, snr
        Noise mixed into the speech (one of :data:`NOISES`) at ``snr`` dB.

    Raises
    ------
    TalkfaceError
        The generator is not there, or it failed (its own messages are on stderr).
    """
    script = generator_script()
    if not script.is_file():
        raise DataError(script, "corpus generator not found (it ships in the source checkout "
                                "under tools/vtl_corpus)")
    cmd = [sys.executable, str(script), str(out), "--sentences", str(sentences),
           "--seed", str(seed), "--jobs", str(jobs)]
    for flag, on in (("--no-timing-variation", not timing_variation),
                     ("--no-visual-only", not visual_only), ("--no-recording", not recording)):
        if on:
            cmd.append(flag)
    if noise != "none":
        cmd += ["--noise", noise, "--snr", str(snr)]
    log.info("running %s", " ".join(cmd))
    rc = subprocess.call(cmd)
    if rc != 0:
        raise TalkfaceError(f"{out}: corpus generator failed (exit status {rc})")
    return check_corpus(out)
