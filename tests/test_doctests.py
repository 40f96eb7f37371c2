"""Every docstring example in the library runs (``doctest``), so the examples stay true."""

from __future__ import annotations

import doctest
import importlib
import pkgutil

import pytest

import talkface

MODULES = sorted(m.name for m in pkgutil.walk_packages(talkface.__path__, "talkface."))


def _has_examples(name: str) -> bool:
    mod = importlib.import_module(name)
    return any(t.examples for t in doctest.DocTestFinder().find(mod))


@pytest.mark.parametrize("name", [m for m in MODULES if _has_examples(m)])
def test_docstring_examples(name: str) -> None:
    mod = importlib.import_module(name)
    result = doctest.testmod(mod, optionflags=doctest.ELLIPSIS | doctest.NORMALIZE_WHITESPACE,
                             raise_on_error=False, verbose=False)
    assert result.failed == 0, f"{result.failed} of {result.attempted} examples failed in {name}"


def test_the_examples_are_found():
    """The collection above is not empty by accident: these modules carry examples."""
    found = {m for m in MODULES if _has_examples(m)}
    assert {"talkface.features.acoustic", "talkface.validation",
            "talkface.evaluation.metrics", "talkface.dbn.topology"} <= found
