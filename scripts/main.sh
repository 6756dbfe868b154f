#!/usr/bin/env bash
# Sets up everything on a fresh machine, then runs the main job on the shipped data into reports/.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
. .venv/bin/activate
quadtune batch datasets/ --out reports/ --no-progress
