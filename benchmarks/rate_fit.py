"""Rate-loop identification: wall time and fit quality on the real Betaflight logs.

For each log in shared/data/betaflight_blackbox (btfl_002.bbl, 500 Hz, 134 s; LOG00037.BFL,
1 kHz, 17 s): import time, then the time of ``fit_rate_loop`` on all three axes (the first call
includes building the CasADi functions for that crop length, later calls reuse them) and of
``validate_rate_fit``; per axis b, tau, d, b_spin, t_obs, and the held-out fit of the model, the
ARX baseline and the zero-order prediction with the verdict. With ``--compare`` the same log is
also fitted by the model without the disturbance observer and the yaw spin-up torque (the model
before them), in the same run, and the ratio of wall times is printed. Prints JSON.

    python benchmarks/rate_fit.py [--repeats N] [--compare] [--shared PATH]
"""

from __future__ import annotations

import argparse
import json
import os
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
from quadtune.identify.rate_validate import validate_rate_fit  # noqa: E402

LOGS = ("btfl_002.bbl", "LOG00037.BFL")
VARIANTS = {"model": {}, "without_observer": {"observer": False, "spin_up": False}}


def _run(rec, options, repeats):
    t0 = time.perf_counter()
    fit = fit_rate_loop(rec, **options)
    first_s = time.perf_counter() - t0
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fit_rate_loop(rec, **options)
        times.append(time.perf_counter() - t0)
    t0 = time.perf_counter()
    verdicts = validate_rate_fit(rec, fit)
    validate_s = time.perf_counter() - t0
    return {
        "first_fit_s": first_s, "median_fit_s": statistics.median(times) if times else None,
        "validate_s": validate_s,
        "axes": {axis: {"b": f.b, "tau_ms": 1e3 * f.tau, "d_ms": 1e3 * f.d,
                        "lag_ms": 1e3 * f.lag, "b_spin": f.values["b_spin"],
                        "t_obs_ms": 1e3 * f.values["t_obs"], "c": f.c,
                        "model_percent": verdicts[axis].model_percent,
                        "arx_percent": verdicts[axis].arx_percent,
                        "zero_order_percent": verdicts[axis].zero_order_percent,
                        "span_deg_s": verdicts[axis].span_deg_s,
                        "credible": verdicts[axis].credible, "reason": verdicts[axis].reason,
                        "iterations": f.iterations, "warnings": list(f.warnings)}
                 for axis, f in fit.axes.items()},
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=1, help="timed fits per log after the first")
    ap.add_argument("--compare", action="store_true",
                    help="also fit without the observer and the spin-up torque")
    ap.add_argument("--shared", type=Path, default=ROOT.parent / "shared" / "data",
                    help="the shared/data folder")
    args = ap.parse_args(argv)
    result = {"benchmark": "rate_fit", "machine": platform.machine(),
              "python": platform.python_version(), "casadi": ca.__version__,
              "load_average": os.getloadavg(), "logs": {}}
    variants = VARIANTS if args.compare else {"model": {}}
    for name in LOGS:
        path = args.shared / "betaflight_blackbox" / name
        if not path.is_file():
            result["logs"][name] = {"skipped": f"not found: {path}"}
            continue
        t0 = time.perf_counter()
        rec = read_blackbox(path)[0]
        entry = {"samples": len(rec.data), "import_s": time.perf_counter() - t0}
        for label, options in variants.items():
            entry[label] = _run(rec, options, args.repeats)
        if args.compare:
            entry["fit_time_ratio"] = (entry["model"]["first_fit_s"]
                                       / entry["without_observer"]["first_fit_s"])
        result["logs"][name] = entry
    print(json.dumps(result, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
