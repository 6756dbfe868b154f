"""Rate-loop identification: wall time and fit quality on the real Betaflight logs.

For each log in shared/data/betaflight_blackbox (btfl_002.bbl, 500 Hz, 134 s; LOG00037.BFL,
1 kHz, 17 s): import time, then the time of ``fit_rate_loop`` on all three axes (the first call
includes building the CasADi functions for that crop length, later calls reuse them), and per axis
b, tau, d, the held-out fit and the zero-order fit. Prints JSON.

    python benchmarks/rate_fit.py [--repeats N] [--shared PATH]
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import sys
import time
from pathlib import Path

import casadi as ca

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from quadtune.data.importers import read_blackbox  # noqa: E402
from quadtune.identify.rate_loop import fit_rate_loop  # noqa: E402

LOGS = ("btfl_002.bbl", "LOG00037.BFL")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=3, help="timed fits per log after the first")
    ap.add_argument("--shared", type=Path, default=ROOT.parent / "shared" / "data",
                    help="the shared/data folder")
    args = ap.parse_args(argv)
    result = {"benchmark": "rate_fit", "machine": platform.machine(),
              "python": platform.python_version(), "casadi": ca.__version__, "logs": {}}
    for name in LOGS:
        path = args.shared / "betaflight_blackbox" / name
        if not path.is_file():
            result["logs"][name] = {"skipped": f"not found: {path}"}
            continue
        t0 = time.perf_counter()
        rec = read_blackbox(path)[0]
        import_s = time.perf_counter() - t0
        t0 = time.perf_counter()
        fit = fit_rate_loop(rec)
        first_s = time.perf_counter() - t0
        times = []
        for _ in range(args.repeats):
            t0 = time.perf_counter()
            fit_rate_loop(rec)
            times.append(time.perf_counter() - t0)
        result["logs"][name] = {
            "log_rate_hz": fit.log_rate_hz, "samples": len(rec.data),
            "flying_s": sum(b - a for a, b in fit.flying_s), "import_s": import_s,
            "first_fit_s": first_s,
            "median_fit_s": statistics.median(times) if times else None,
            "axes": {axis: {"b": f.b, "tau_ms": 1e3 * f.tau, "d_ms": 1e3 * f.d,
                            "lag_ms": 1e3 * f.lag, "c": f.c, "fit_percent": f.fit_percent,
                            "zero_order_percent": f.zero_order_percent,
                            "iterations": f.iterations, "warnings": list(f.warnings)}
                     for axis, f in fit.axes.items()},
        }
    print(json.dumps(result, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
