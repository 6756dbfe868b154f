"""Tuning speed: 12 gains (3 axes), two scenarios (nominal, +100 g), against differential evolution.

Measured in one run on the emulator's true vehicle:

- quadtune's ``tune`` (IPOPT from a screened random start, the current gains and the classical
  rule, then the hard-model and margin checks): cold (the problem's C code compiled into an
  empty cache), new process (compiled code on disk, symbolic problem rebuilt), warm (median of
  repeats in one process), each on 1 thread and on the default threads (the cores);
- scipy ``differential_evolution`` on the same penalised objective and bounds: once with
  scipy's defaults (its own stopping rule and polish), where it ends; and once run until it
  matches quadtune's objective within 0.5 % (or 25x quadtune's time), with scipy's population
  (15 per variable) and a smaller one (10), on 1 worker against quadtune on 1 thread and on as
  many workers as quadtune's threads against quadtune's default.
  A match is also checked like quadtune's answer (hard model, margins).

Prints JSON.

    python benchmarks/tune.py [--repeats N] [--quick]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import replace
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def benchmark_vehicle():
    """The benchmarks' vehicle: paper_x with the emulator's true inertia, motor lag, delay and
    yaw moment coefficient, as ``(vehicle, params, current gains, fc)``."""
    from quadtune.data.recording import load_recording
    from quadtune.model import FCConfig, Gains, PhysicalParams, load_vehicle

    vehicle = load_vehicle(ROOT / "datasets" / "vehicles" / "paper_x.toml")
    rec = load_recording(ROOT / "datasets" / "generated" / "paper_pitch_fig16.csv")
    truth = PhysicalParams.from_vector(list(rec.meta["truth"]["params"].values()))
    base = vehicle.physical_params().replace(inertia=truth.inertia, tau_motor=truth.tau_motor,
                                             delay=truth.delay, c_m=truth.c_m)
    return vehicle, base, Gains.from_dict(vehicle.fc["gains"]), FCConfig.from_vehicle(vehicle)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--quick", action="store_true", help="skip the DE runs to a match")
    args = ap.parse_args(argv)
    os.environ["QUADTUNE_CACHE"] = tempfile.mkdtemp(prefix="quadtune_bench_")
    from scipy.optimize import differential_evolution

    from quadtune.model import Payload
    from quadtune.tuning import tune as tm

    vehicle, base, current, fc = benchmark_vehicle()
    spec = replace(tm.TuneSpec(), de_baseline=False).with_payload(Payload(0.1, (0, 0, 0.05)))
    cores = tm.default_threads()

    def timed(threads, safe_payload=True):
        t0 = time.perf_counter()
        res = tm.tune(vehicle, base, current, fc, spec, threads=threads, safe_payload=safe_payload)
        return time.perf_counter() - t0, res

    cold, res = timed(cores)
    seconds = {"quadtune_cold": cold}
    for label, threads in (("1_thread", 1), (f"{cores}_threads", cores)):
        tm.clear_structures()
        seconds[f"quadtune_new_process_{label}"] = timed(threads)[0]
        warm = [timed(threads) for _ in range(args.repeats)]
        seconds[f"quadtune_warm_median_{label}"] = statistics.median(w[0] for w in warm)
        res = warm[-1][1]
    seconds["quadtune_nlp_only"] = res.solver["nlp_s"]
    # the largest safe payload's bisections are part of every tune; without them (A/B, one process)
    seconds[f"quadtune_warm_median_{cores}_threads_without_safe_payload"] = statistics.median(
        timed(cores, safe_payload=False)[0] for _ in range(args.repeats))
    profile = {k: res.solver.get(k) for k in ("build_s", "nlp_s", "check_s", "largest_safe_payload_s",
                                              "wall_time_s")}
    profile["starts"] = [{k: s_.get(k) for k in ("start", "iterations", "wall_time_s")}
                         for s_ in res.solver["starts"]]
    profile["per_iteration_s"] = [s_["wall_time_s"] / max(s_["iterations"], 1)
                                  for s_ in res.solver["starts"] if "wall_time_s" in s_]

    # the same problem for the derivative-free search
    scen = [tm.scenario_params(vehicle, base, s) for s in spec.all_scenarios()]
    names = [s.name for s in spec.all_scenarios()]
    problem = tm.Problem(spec, scen, fc, current)
    bounds = list(zip(problem.lo, problem.hi))
    target = problem.penalised(problem.v_of(res.after))

    def checked(v):
        ev = tm.evaluate(problem, problem.gains_of(v), names)
        return {"safe": all(e.ok for e in ev), "objective_hard_model": tm.aggregate(spec, ev)}

    t0 = time.perf_counter()
    de = differential_evolution(problem.penalised, bounds, seed=0)
    default_run = {"settings": "scipy defaults (popsize 15, tol 0.01, polish, 1 worker)",
                   "seconds": time.perf_counter() - t0, "penalised_objective": float(de.fun),
                   "ratio_to_quadtune": float(de.fun / target), "evaluations": int(de.nfev),
                   "ends_worse": bool(de.fun > target * 1.005), **checked(de.x)}

    def to_match(workers, quadtune_s, popsize):
        budget = 25 * quadtune_s
        best = {"f": np.inf, "t": None, "x": None}
        t_de = time.perf_counter()

        def stop(intermediate_result):
            f = float(intermediate_result.fun)
            if f < best["f"]:
                best.update(f=f, x=np.array(intermediate_result.x))
                if best["t"] is None and f <= target * 1.005:
                    best["t"] = time.perf_counter() - t_de
            return best["t"] is not None or time.perf_counter() - t_de > budget

        with ThreadPoolExecutor(workers) as pool:
            out = differential_evolution(problem.penalised, bounds, seed=0, maxiter=100000, tol=0,
                                         popsize=popsize, polish=False, callback=stop,
                                         updating="deferred" if workers > 1 else "immediate",
                                         workers=pool.map if workers > 1 else 1)
        entry = {"workers": workers, "popsize": popsize, "seconds": time.perf_counter() - t_de, "budget_s": budget,
                 "matched_within_0.5pct": best["t"] is not None, "time_to_match_s": best["t"],
                 "best_penalised_objective": best["f"], "evaluations": int(out.nfev),
                 "times_quadtune": (best["t"] or np.inf) / quadtune_s}
        if best["x"] is not None:
            entry.update(checked(best["x"]))
        return entry

    runs = []
    if not args.quick:
        for popsize in (15, 10):  # scipy's default, and the smaller population that matched first
            runs.append(to_match(1, seconds["quadtune_warm_median_1_thread"], popsize))
            if cores > 1:
                runs.append(to_match(cores, seconds[f"quadtune_warm_median_{cores}_threads"], popsize))
    warm_default = seconds[f"quadtune_warm_median_{cores}_threads"]
    out = {"benchmark": "tune_12_gains_2_scenarios", "cores": cores, "seconds": seconds,
           "profile_last_warm_run": profile,
           "largest_safe_payload_kg": res.to_dict()["largest_safe_payload_kg"],
           "quadtune": {"objective_before": res.objective_before, "objective_after": res.objective_after,
                        "ratio": res.objective_after / res.objective_before, "safe": res.safe,
                        "penalised_objective": target,
                        "starts": [{k: s[k] for k in ("start", "iterations", "status", "wall_time_s")}
                                   for s in res.solver["starts"]]},
           "differential_evolution_defaults": default_run,
           "differential_evolution_to_match": runs,
           "targets": {"quadtune_warm_under_10s": warm_default < 10.0,
                       "de_defaults_end_worse": default_run["ends_worse"],
                       "de_needs_20x_to_match": bool(runs) and all(r["times_quadtune"] >= 20 for r in runs)}}
    print(json.dumps(out, indent=2, default=float))
    return 0


if __name__ == "__main__":
    sys.exit(main())
