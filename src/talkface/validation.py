"""Checks of user-given settings, one wording for every module (base layer).

A bad setting is a :class:`~talkface.errors.ParameterError` whose message names the setting,
what it must be and what it got: ``"lpc_order must be an int >= 1; got 0"``.

Public API
----------
require   raise ParameterError("<name> must be <expected>; got <value>") unless ok
is_int    a Python or numpy integer, and not a bool
"""

from __future__ import annotations

import numpy as np

from talkface.errors import ParameterError

__all__ = ["is_int", "require"]


def require(ok: bool, name: str, expected: str, got: object) -> None:
    """Raise ``ParameterError(f"{name} must be {expected}; got {got!r}")`` unless ``ok``.

    >>> require(3 > 0, "n", "> 0", 3)
    >>> require(-1 > 0, "n", "> 0", -1)
    Traceback (most recent call last):
    ...
    talkface.errors.ParameterError: n must be > 0; got -1
    """
    if not ok:
        raise ParameterError(f"{name} must be {expected}; got {got!r}")


def is_int(value: object) -> bool:
    """True for a Python or numpy integer, False for a bool (``True`` is not a count).

    >>> is_int(3), is_int(np.int64(3)), is_int(True), is_int(3.0)
    (True, True, False, False)
    """
    return isinstance(value, int | np.integer) and not isinstance(value, bool)
