#!/usr/bin/env bash
# Create or reuse .venv and install talkface with everything the demo, the tests and the
# corpus generator need. Sourced by ./run.sh and ./test.sh; reinstalls only when
# pyproject.toml or the generator's requirements change.
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."

PY=${PYTHON:-}
if [ -z "$PY" ]; then
  for cand in python3.11 python3.12 python3.13 python3; do
    if command -v "$cand" >/dev/null 2>&1 && "$cand" -c 'import sys; sys.exit(sys.version_info < (3, 11))'; then
      PY=$cand; break
    fi
  done
fi
[ -n "$PY" ] || { echo "setup: Python >= 3.11 not found (set PYTHON=...)" >&2; exit 1; }

# Headless rendering uses EGL on Mesa's software rasteriser; without it talkface falls back to
# matplotlib (slower, flatter). Install the four Debian packages when we can.
if ! ldconfig -p 2>/dev/null | grep -q 'libEGL.so.1'; then
  if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null 2>&1; then
    echo "setup: installing Mesa EGL for headless rendering (apt-get)" >&2
    (apt-get update -qq && apt-get install -y -qq libegl1 libegl-mesa0 libgl1-mesa-dri libgbm1) \
      >/dev/null 2>&1 || echo "setup: EGL not installed; rendering will use matplotlib" >&2
  else
    echo "setup: no libEGL; rendering will use matplotlib (apt-get install libegl1 libegl-mesa0 libgl1-mesa-dri libgbm1)" >&2
  fi
fi

# The voice tests speak English with espeak-ng (a second synthetic voice, unlike the built-in
# one); they skip without it. Install it when we can.
if ! command -v espeak-ng >/dev/null 2>&1 && [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null 2>&1; then
  echo "setup: installing espeak-ng for the voice tests (apt-get)" >&2
  (apt-get update -qq && apt-get install -y -qq espeak-ng) >/dev/null 2>&1 \
    || echo "setup: espeak-ng not installed; its voice test will skip" >&2
fi

if [ ! -x .venv/bin/python ]; then
  echo "setup: creating .venv with $PY" >&2
  "$PY" -m venv .venv
fi
stamp=.venv/.talkface-installed
want=$(cat pyproject.toml tools/vtl_corpus/requirements.txt | sha256sum | cut -d' ' -f1)
if [ ! -f "$stamp" ] || [ "$(cat "$stamp")" != "$want" ]; then
  echo "setup: installing talkface and its dependencies into .venv (first run takes a few minutes)" >&2
  .venv/bin/python -m pip install --quiet --upgrade pip
  .venv/bin/python -m pip install --quiet -e ".[render,distributed,dev]" -r tools/vtl_corpus/requirements.txt
  echo "$want" > "$stamp"
fi
