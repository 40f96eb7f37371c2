#!/usr/bin/env bash
# The test suite: lint, type check (settings in pyproject.toml [tool.mypy]), then pytest
# (warnings are errors). Extra arguments go to pytest.
set -euo pipefail
cd "$(dirname "$0")"
source scripts/setup.sh
.venv/bin/ruff check --quiet src tests bench tools
.venv/bin/python -m mypy
exec .venv/bin/python -m pytest -q "$@"
