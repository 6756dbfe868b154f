"""Identification speed: a 60 s stand recording at 500 Hz, 5 free parameters.

Measured in one run: quadtune's closed-loop fit with a cold cache (building and compiling the
chunk function) and warm (the compiled function reused, as for every further recording), and a
baseline of scipy ``least_squares`` with finite-difference Jacobians on the same residuals
(plain CasADi rollouts). Prints JSON with medians, ratios and the parameter errors against the
emulator's truth.

    python benchmarks/fit.py [--repeats N]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

FREE = ["ixx", "iyy", "izz", "tau_motor", "delay"]


def make_recording():
    from quadtune.model import load_vehicle
    from quadtune.stand.emulator import emulate
    from quadtune.data.recording import Recording

    vehicle = load_vehicle(ROOT / "datasets" / "vehicles" / "paper_x.toml")
    rec = emulate(vehicle, "ident_chirp_60s", seed=60)
    meta = dict(rec.meta, vehicle={"file": str(ROOT / "datasets" / "vehicles" / "paper_x.toml"),
                                   "layout": "paper"})
    return Recording(rec.data, meta)


def scipy_baseline(rec, fixed):
    """least_squares (trf, 2-point Jacobian) on the closed-loop output error, plain rollout."""
    import casadi as ca
    from scipy.optimize import least_squares

    from quadtune.model import OUTPUT_NAMES, ClosedLoop
    from quadtune.identify.parameters import directions, with_fixed
    from quadtune.stand.run import stand_run

    run = with_fixed(stand_run(rec), fixed)
    dirs = directions(run, FREE)
    d, scales, lo, hi = dirs.matrix, dirs.scales, dirs.lower, dirs.upper
    theta0 = dirs.nominal.copy()
    theta0[FREE.index("delay")] += 0.5 * run.options.dt / scales[FREE.index("delay")]
    loop = ClosedLoop(run.options)
    f = loop.rollout(run.n)
    x0 = loop.initial_state(run.params, thrust=run.thrust[:10].mean(axis=0))
    x0[6:9] = run.angles[0]
    rows = [OUTPUT_NAMES.index(n) for n in ("roll", "pitch", "yaw")] + \
        [OUTPUT_NAMES.index(f"thrust_{i}") for i in range(1, 5)]
    meas = np.vstack([run.angles.T, run.thrust.T])
    w = np.array([1 / np.radians(0.1)] * 3 + [1 / 0.02] * 4)[:, None]
    n_fit = run.n - int(round(0.25 * run.n))
    sp, gv, fv, pn = ca.DM(run.setpoints.T), run.gains.to_vector(), run.fc.to_vector(), run.params.to_vector()

    def residual(theta):
        p = pn + d @ (theta - theta0)
        y = np.asarray(f(x0, sp, p, gv, fv)[1])[rows]
        return (w * (y - meas))[:, :n_fit].ravel()

    sol = least_squares(residual, theta0, bounds=(lo, hi), method="trf", x_scale="jac")
    return {n: float(sol.x[j] * scales[j]) for j, n in enumerate(FREE)}, int(sol.nfev)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--skip-baseline", action="store_true")
    args = ap.parse_args(argv)
    os.environ["QUADTUNE_CACHE"] = tempfile.mkdtemp(prefix="quadtune_bench_")  # cold start
    from quadtune.identify import fit as fit_module

    rec = make_recording()
    truth = rec.meta["truth"]["params"]
    fixed = {"c_m": truth["c_m"]}
    t0 = time.perf_counter()
    res = fit_module.fit(rec, free=FREE, fixed=fixed)
    cold = time.perf_counter() - t0
    warm = []
    for _ in range(args.repeats):
        t0 = time.perf_counter()
        res = fit_module.fit(rec, free=FREE, fixed=fixed)
        warm.append(time.perf_counter() - t0)
    out = {"benchmark": "closed_loop_fit", "recording_s": float(rec.t[-1] - rec.t[0] + rec.dt),
           "samples": len(rec.data), "free": FREE,
           "seconds": {"quadtune_cold": cold, "quadtune_warm_median": statistics.median(warm)},
           "iterations": res.status_["iterations"],
           "relative_error": {n: res.values_[n] / truth[n] - 1 for n in FREE},
           "truth_in_ci95": {n: bool(res.ci95_[n][0] <= truth[n] <= res.ci95_[n][1]) for n in FREE}}
    if not args.skip_baseline:
        t0 = time.perf_counter()
        values, nfev = scipy_baseline(rec, fixed)
        out["seconds"]["scipy_least_squares_fd"] = time.perf_counter() - t0
        out["scipy_relative_error"] = {n: values[n] / truth[n] - 1 for n in FREE}
        out["scipy_function_evaluations"] = nfev
        out["speedup_vs_scipy"] = {"warm": out["seconds"]["scipy_least_squares_fd"] / out["seconds"]["quadtune_warm_median"],
                                   "cold": out["seconds"]["scipy_least_squares_fd"] / cold}
    out["targets"] = {"warm_under_10s": out["seconds"]["quadtune_warm_median"] < 10.0,
                      "cold_under_10s": cold < 10.0}
    print(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
