#!/usr/bin/env bash
# Sets up everything on a fresh machine, then runs the test suite.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
# headless Chromium renders the HTML report in a test (skipped without it)
if [ ! -x /usr/bin/chromium ] && command -v apt-get >/dev/null 2>&1 && [ "$(id -u)" = 0 ]; then
    (apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium >/dev/null) \
        || echo "note: chromium could not be installed; the browser test will be skipped"
fi
. .venv/bin/activate
# one worker per CPU; a module's tests (and the modules that share a session fixture) on one
# worker, the longest first (tests/conftest.py)
python -m pytest -q -n logical --dist loadgroup --no-loadscope-reorder "$@"
