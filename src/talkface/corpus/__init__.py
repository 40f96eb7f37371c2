"""Utterances on disk: audio, C3D markers, phone labels and the corpus.toml that ties them.

Public API
----------
formats   read_c3d, write_c3d, read_labels, read_textgrid, read_htk_lab, write_textgrid,
          write_htk_lab, MarkerData, Segment
layout    Corpus, CorpusSpec, Utterance, load_corpus, check_corpus, builtin_corpus_dir
roles     MarkerRoles: which marker is a head reference, the nose ridge, an eyebrow, a lip
"""

from talkface.corpus.formats import (
    MarkerData,
    Segment,
    read_c3d,
    read_htk_lab,
    read_labels,
    read_textgrid,
    write_c3d,
    write_htk_lab,
    write_textgrid,
)
from talkface.corpus.layout import (
    Corpus,
    CorpusSpec,
    Utterance,
    builtin_corpus_dir,
    check_corpus,
    load_corpus,
)
from talkface.corpus.roles import MarkerRoles

__all__ = [
    "Corpus",
    "CorpusSpec",
    "MarkerData",
    "MarkerRoles",
    "Segment",
    "Utterance",
    "builtin_corpus_dir",
    "check_corpus",
    "load_corpus",
    "read_c3d",
    "read_htk_lab",
    "read_labels",
    "read_textgrid",
    "write_c3d",
    "write_htk_lab",
    "write_textgrid",
]
