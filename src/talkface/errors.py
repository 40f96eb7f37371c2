"""Exception hierarchy.

Every error a user can cause is a :class:`TalkfaceError`; the CLI turns it into one line on
stderr and a non-zero exit status, never a traceback.

TalkfaceError
├── ParameterError (also ValueError)   a bad argument: names the parameter, expectation, value
├── DataError                          a bad input file or corpus: names the file and the problem
│   └── ModelFormatError               a model/transform file of another version or corrupted
└── NotFittedError (also AttributeError)
"""

from __future__ import annotations

from pathlib import Path


class TalkfaceError(Exception):
    """Root of all errors talkface raises on purpose."""


class ParameterError(TalkfaceError, ValueError):
    """A function argument or CLI option is invalid."""


class DataError(TalkfaceError):
    """An input file or corpus is unreadable or inconsistent.

    Parameters
    ----------
    path : str or Path or None
        The file at fault; it leads the message so the user knows where to look.
    problem : str
        What is wrong, in one line.
    """

    def __init__(self, path: str | Path | None, problem: str) -> None:
        self.path = None if path is None else Path(path)
        self.problem = problem
        super().__init__(f"{path}: {problem}" if path is not None else problem)


class ModelFormatError(DataError):
    """A saved model or transform has another format version, wrong shapes or a bad checksum."""


class NotFittedError(TalkfaceError, AttributeError):
    """A model or transform was used before it was fitted."""
