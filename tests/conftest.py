"""Shared fixtures.

The tests are not an importable package (VocalTractLab's wheel installs a top-level ``tests``
package into site-packages); helpers shared between test files live beside this file and are
imported by plain name, which this conftest makes possible.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

import numpy as np
import pytest

TESTS_DIR = Path(__file__).resolve().parent
REPO_DIR = TESTS_DIR.parent
if str(TESTS_DIR) not in sys.path:
    sys.path.insert(0, str(TESTS_DIR))

np.seterr(over="warn", divide="warn", invalid="warn", under="ignore")  # warnings are errors here

SEED = int(os.environ.get("TALKFACE_TEST_SEED", "20061"))


def pytest_report_header(config: pytest.Config) -> str:
    return f"talkface test seed: {SEED} (set TALKFACE_TEST_SEED to change)"


@pytest.fixture
def rng() -> np.random.Generator:
    """One fixed-seed generator per test."""
    return np.random.default_rng(SEED)


@pytest.fixture(scope="session")
def fixtures_dir() -> Path:
    return TESTS_DIR / "fixtures"


@pytest.fixture(scope="session")
def realdata_dir() -> Path:
    """Files written by other tools (../shared/realdata); tests using it skip where it is absent."""
    candidates = [
        Path(os.environ["TALKFACE_REALDATA"]) if "TALKFACE_REALDATA" in os.environ else None,
        REPO_DIR.parent / "shared" / "realdata",
    ]
    for c in candidates:
        if c is not None and c.is_dir():
            return c
    pytest.skip("../shared/realdata is not present")
