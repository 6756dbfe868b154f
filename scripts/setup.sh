#!/usr/bin/env bash
# Creates .venv (if missing) and installs quadtune with its test dependencies into it.
# Needs only python3 (>= 3.11) with venv and pip; gcc is optional (compiled rollouts).
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
if [ ! -x .venv/bin/python ]; then
    "$PY" -m venv .venv
fi
. .venv/bin/activate
python -m pip install --quiet --upgrade pip
python -m pip install --quiet -e ".[test,betaflight,cluster,fast]"
