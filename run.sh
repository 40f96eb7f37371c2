#!/usr/bin/env bash
# The main job on the built-in default: ./run.sh [talkface demo options]
set -euo pipefail
cd "$(dirname "$0")"
source scripts/setup.sh
exec .venv/bin/talkface demo "$@"
