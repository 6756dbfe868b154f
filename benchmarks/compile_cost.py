"""What the compiler costs a command on a cold compile cache: every gcc call timed.

Runs a command (default: the README's test command) with ``$CC`` set to a wrapper that logs
each compile's wall time, optimisation flag and library, and ``$QUADTUNE_CACHE`` set to a new
empty folder, then prints JSON: the command's wall time, the number of compiles, their summed
gcc wall time by flag and by library (the generated source's name without its hash), and the
tuning blocks compiled more than once with the same flags (two processes building one at once;
only their source names carry the hash of what they hold).

    python benchmarks/compile_cost.py                       # the test suite (~8 min here)
    python benchmarks/compile_cost.py -- python -c "..."    # any command
"""

from __future__ import annotations

import argparse
import collections
import json
import os
import re
import shlex
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SUITE = [sys.executable, "-m", "pytest", "-q", "-n", "logical", "--dist", "loadgroup",
         "--no-loadscope-reorder", "-p", "no:cacheprovider"]
WRAPPER = """#!/bin/sh
s=$(date +%s.%N); {cc} "$@"; rc=$?; e=$(date +%s.%N)
src=""; for a in "$@"; do case "$a" in *.c) src=$(basename "$a");; esac; done
opt=$(printf '%s\\n' "$@" | grep -m1 -- '^-O')
echo "$s $e ${{opt:-link}} ${{src:--}}" >> {log}
exit $rc
"""


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("command", nargs="*", help="the command (default: the test suite)")
    args = ap.parse_args(argv)
    command = args.command or SUITE
    with tempfile.TemporaryDirectory(prefix="quadtune-compile-cost-") as tmp:
        log, cc = Path(tmp) / "gcc.log", Path(tmp) / "cc"
        cc.write_text(WRAPPER.format(cc=shlex.quote(os.environ.get("CC", "gcc")),
                                     log=shlex.quote(str(log))))
        cc.chmod(0o755)
        env = {**os.environ, "CC": str(cc), "QUADTUNE_CACHE": str(Path(tmp) / "cache")}
        t0 = time.perf_counter()
        proc = subprocess.run(command, cwd=ROOT, env=env, stdout=subprocess.DEVNULL)
        wall = time.perf_counter() - t0
        time.sleep(2.0)   # background -O3 builds still finishing write their lines
        rows = [line.split() for line in log.read_text().splitlines()] if log.exists() else []
    compiles = [r for r in rows if len(r) == 4 and r[2] != "link"]
    by_flag, by_library, count = collections.Counter(), collections.Counter(), collections.Counter()
    for start, end, flag, src in compiles:
        seconds = float(end) - float(start)
        by_flag[flag] += seconds
        library = re.sub(r"_[0-9a-f]{10}$", "", src.removesuffix(".c"))
        by_library[library] += seconds
        count[(src, flag)] += 1
    print(json.dumps({
        "command": command, "returncode": proc.returncode, "wall_s": wall,
        "compiles": len(compiles), "gcc_s": sum(by_flag.values()),
        "gcc_s_by_flag": dict(by_flag),
        "gcc_s_by_library": dict(by_library.most_common()),
        "built_more_than_once": {f"{src} {flag}": n for (src, flag), n in count.items()
                                 if n > 1 and re.search(r"_[0-9a-f]{10}\.c$", src)},
    }, indent=1))
    return proc.returncode


if __name__ == "__main__":
    sys.exit(main())
