"""Tuning speed: 12 gains (3 axes), two scenarios (nominal, +100 g), against differential evolution.

Measured in one run on the emulator's true vehicle: quadtune's ``tune`` (IPOPT from the current
gains, the classical rule and random starts, then the hard-model and margin checks) cold (the
problem's C code compiled into an empty cache) and warm (cache reused); scipy
``differential_evolution`` on the same penalised objective and bounds, run until it matches
quadtune's objective (within 0.5 %) or spends 20 times quadtune's warm time. Prints JSON.

    python benchmarks/tune.py [--repeats N]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args(argv)
    os.environ["QUADTUNE_CACHE"] = tempfile.mkdtemp(prefix="quadtune_bench_")
    from scipy.optimize import differential_evolution

    from model import FCConfig, Gains, Payload, PhysicalParams, load_vehicle
    from tuner import tune as tune_module
    from tuner.recording import load_recording

    vehicle = load_vehicle(ROOT / "datasets" / "vehicles" / "paper_x.toml")
    rec = load_recording(ROOT / "datasets" / "generated" / "paper_pitch_fig16.csv")
    truth = PhysicalParams.from_vector(list(rec.meta["truth"]["params"].values()))
    base = vehicle.physical_params().replace(inertia=truth.inertia, tau_motor=truth.tau_motor,
                                             delay=truth.delay, c_m=truth.c_m)
    current = Gains.from_dict(vehicle.fc["gains"])
    fc = FCConfig.from_vehicle(vehicle)
    spec = replace(tune_module.TuneSpec(), de_baseline=False).with_payload(Payload(0.1, (0, 0, 0.05)))

    t0 = time.perf_counter()
    res = tune_module.tune(vehicle, base, current, fc, spec)
    cold = time.perf_counter() - t0
    warm = []
    for _ in range(args.repeats):
        t0 = time.perf_counter()
        res = tune_module.tune(vehicle, base, current, fc, spec)
        warm.append(time.perf_counter() - t0)
    warm_s = statistics.median(warm)

    # the same problem for the derivative-free search
    scen = [tune_module.scenario_params(vehicle, base, s) for s in spec.all_scenarios()]
    problem = tune_module._Problem(spec, scen, fc, current)
    g = res.after.to_vector()
    v_q = np.array([np.mean(g[idx]) for idx in problem.var_index]) / problem.scale
    target = problem.penalised(v_q)
    budget = 20 * warm_s
    best = {"f": np.inf, "t_match": None}
    t_de = time.perf_counter()

    def objective(v):
        f = problem.penalised(v)
        if f < best["f"]:
            best["f"] = f
            if best["t_match"] is None and f <= target * 1.005:
                best["t_match"] = time.perf_counter() - t_de
        return f

    def stop(*_args, **_kw):
        return best["t_match"] is not None or time.perf_counter() - t_de > budget

    de = differential_evolution(objective, list(zip(problem.lo, problem.hi)), popsize=10, seed=0,
                                maxiter=100000, tol=0, polish=False, callback=stop)
    de_s = time.perf_counter() - t_de
    out = {"benchmark": "tune_12_gains_2_scenarios",
           "seconds": {"quadtune_cold": cold, "quadtune_warm_median": warm_s,
                       "quadtune_nlp_only": res.solver["nlp_s"], "differential_evolution": de_s},
           "quadtune": {"objective_before": res.objective_before, "objective_after": res.objective_after,
                        "ratio": res.objective_after / res.objective_before, "safe": res.safe,
                        "penalised_objective": target},
           "differential_evolution": {"best_penalised_objective": best["f"],
                                      "matched_within_0.5pct": best["t_match"] is not None,
                                      "time_to_match_s": best["t_match"], "evaluations": int(de.nfev),
                                      "budget_s": budget},
           "targets": {"quadtune_warm_under_10s": warm_s < 10.0,
                       "de_worse_or_20x_slower": best["t_match"] is None or best["t_match"] >= 20 * warm_s}}
    print(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
