"""Speed and agreement of ``quadtune check`` on the shipped generated recordings.

Measured in one run: the check as a library call (first, then warm: compiled code and the
stand's candidate library cached, medians), the command line in a new process (warm cache),
and, as the baseline, the closed-loop fit of the same recordings that the check predicts,
whose warnings must name the same weak parameters. Prints JSON with the times, their ratio and
both lists.

    python benchmarks/check.py [--repeats 5]
"""

from __future__ import annotations

import argparse
import glob
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args(argv)
    from quadtune.identify.check import check
    from quadtune.identify.defaults import DEFAULT_FREE
    from quadtune.identify.fit import fit

    paths = sorted(glob.glob(str(ROOT / "datasets" / "generated" / "*.csv")))
    t0, c0 = time.perf_counter(), time.process_time()
    result = check(paths)
    first = time.perf_counter() - t0
    wall, cpu = [], []
    for _ in range(args.repeats):
        t0, c0 = time.perf_counter(), time.process_time()
        result = check(paths)
        wall.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    t0 = time.perf_counter()
    proc = subprocess.run([sys.executable, "-m", "quadtune", "check", *paths],
                          capture_output=True, text=True, env=dict(os.environ), cwd=ROOT)
    cli = time.perf_counter() - t0
    t0 = time.perf_counter()
    fitted = fit(paths)
    fit_s = time.perf_counter() - t0
    flagged = sorted({n for w in fitted.warnings_ for n in DEFAULT_FREE if n in w})
    out = {"benchmark": "check_generated", "recordings": len(paths),
           "seconds": {"check_first": first, "check_warm_median": statistics.median(wall),
                       "check_warm_cpu_median": statistics.median(cpu),
                       "check_cli_new_process": cli, "fit_same_recordings": fit_s},
           "fit_over_check_warm": fit_s / statistics.median(wall),
           "check_weak": list(result.weak), "check_warnings": result.prediction.warnings,
           "check_weak_pairs": result.prediction.weak_pairs,
           "fit_warnings": fitted.warnings_, "fit_flagged": flagged,
           "suggestion": result.lines()[-2] if result.suggestions else None,
           "cli_status": proc.returncode}
    out["targets"] = {"warm_under_5s": out["seconds"]["check_warm_median"] < 5.0,
                      "same_weak_parameters": sorted(result.weak) == flagged}
    from quadtune.data.jsonio import dumps_json

    print(dumps_json(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
