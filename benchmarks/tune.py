"""Tuning speed: 12 gains (3 axes), two scenarios (nominal, +100 g), against differential evolution.

Measured in one run on the emulator's true vehicle:

- quadtune's ``tune`` with the default spec (IPOPT from the screened start: the better of the
  current gains and the classical rule by the penalised objective, its evaluations on every
  thread; then the hard-model and margin checks, the firmware files and the largest safe
  payload), from the call to the verified result: cold (an empty cache: the quick -O1 build of
  the NLP's blocks, the -O3 build in the background; the time until that is in the cache is
  reported too), new process (compiled code on disk, symbolic problem rebuilt), warm (median of
  repeats in one process), each on 1 thread and on the default threads (the cores); warm also
  with both informed starts (``starts = "informed"``, ``multistart = 0``: the current gains and
  the classical rule side by side, one per core) and without the largest safe payload;
- where the time goes (the last warm run): build, each start (iterations, time per
  iteration), tightening, checks, firmware files, largest safe payload; and the CPU time of one
  evaluation of the NLP's functions and of its Jacobian;
- scipy ``differential_evolution`` on the same penalised objective and bounds: once with
  scipy's defaults (its own stopping rule and polish), where it ends; and run without a
  stopping rule (tol 0, no polish) until it comes within 0.5 % of quadtune's objective or
  ``--de-cap`` seconds (120) pass, with scipy's population (15 per variable) on 1 worker against
  quadtune on 1 thread and on as many workers as quadtune's threads against quadtune's default,
  and with population 10 on 1 worker. Reported: the time to match as a multiple of quadtune's
  (never matched: null), and quadtune's objective against the best DE ever found. A DE match
  is also checked like quadtune's answer (hard model, margins).

- one proposal per firmware family (issue 23): the default tune (no target firmware: each
  family's file holds the physical optimum where that firmware can store it, else the proposal
  re-solved inside its box) against the same tune with ``families=False`` (one tune, every
  file the optimum's), alternated in one process on the default threads, warm; medians and
  their ratio (target <= 2), and which families were re-solved at what box cost.
  ``--families`` runs this part alone.

Timed runs share the machine with whatever else runs: the JSON gives medians of one run.

Prints JSON.

    python benchmarks/tune.py [--repeats N] [--quick] [--de-cap S] [--families]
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


def cpu_ms(fn, *args, n=20) -> float:
    """Fastest CPU time of the calling thread over ``n`` calls [ms] (robust to other load)."""
    best = np.inf
    for _ in range(n):
        t0 = time.thread_time()
        fn(*args)
        best = min(best, time.thread_time() - t0)
    return best * 1e3


def families_cost(repeats: int) -> dict:
    """The default tune (a proposal per firmware family) against one tune (``families=False``)
    on the benchmark vehicle and spec, warm, alternated; medians [s] and their ratio."""
    from quadtune.model import Payload
    from quadtune.tuning import tune as tm

    vehicle, base, current, fc = benchmark_vehicle()
    spec = replace(tm.TuneSpec(), de_baseline=False).with_payload(Payload(0.1, (0, 0, 0.05)))
    cores = tm.default_threads()
    times = {True: [], False: []}
    res = None
    for k in range(repeats + 1):       # the first pair warms the caches
        for families in (False, True):
            t0 = time.perf_counter()
            r = tm.tune(vehicle, base, current, fc, spec, threads=cores, families=families)
            if k:
                times[families].append(time.perf_counter() - t0)
            if families:
                res = r
    one, three = statistics.median(times[False]), statistics.median(times[True])
    return {"threads": cores, "repeats": repeats, "one_tune_median_s": one,
            "with_families_median_s": three, "ratio": three / one, "target_ratio": 2.0,
            "families": [dict(f.to_dict(), box_cost=c.box_cost if np.isfinite(c.box_cost) else None,
                              source=c.source,
                              flashable_file=c.file.representable and c.checks_hold is not False
                              and not c.reason, reason=c.reason)
                         for f, c in zip(res.solver.families, res.firmware)],
            "families_s": res.solver.families_s}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--quick", action="store_true", help="skip the DE runs to a match")
    ap.add_argument("--de-cap", type=float, default=120.0, help="DE's time cap to a match [s]")
    ap.add_argument("--families", action="store_true",
                    help="only the cost of one proposal per firmware family")
    args = ap.parse_args(argv)
    if args.families:
        print(json.dumps(families_cost(args.repeats), indent=2))
        return 0
    os.environ["QUADTUNE_CACHE"] = tempfile.mkdtemp(prefix="quadtune_bench_")
    from scipy.optimize import differential_evolution

    from quadtune.model import Payload
    from quadtune.model.compile import wait_for_builds
    from quadtune.tuning import tune as tm

    vehicle, base, current, fc = benchmark_vehicle()
    spec = replace(tm.TuneSpec(), de_baseline=False).with_payload(Payload(0.1, (0, 0, 0.05)))
    cores = tm.default_threads()

    cpu = {}

    def timed(threads, safe_payload=True, spec_=spec, label=None):
        t0, c0 = time.perf_counter(), time.process_time()
        res = tm.tune(vehicle, base, current, fc, spec_, threads=threads, safe_payload=safe_payload)
        if label:
            cpu.setdefault(label, []).append(time.process_time() - c0)
        return time.perf_counter() - t0, res

    t_children = os.times()
    cold, res = timed(cores, label="cold")
    t_children = (os.times().children_user + os.times().children_system
                  - t_children.children_user - t_children.children_system)
    t0 = time.perf_counter()
    wait_for_builds()
    seconds = {"quadtune_cold": cold, "cold_optimised_build_done_after_s": cold + time.perf_counter() - t0}
    for label, threads in (("1_thread", 1), (f"{cores}_threads", cores)):
        tm.clear_structures()
        seconds[f"quadtune_new_process_{label}"] = timed(threads)[0]
        warm = [timed(threads, label=f"warm_{label}") for _ in range(args.repeats)]
        seconds[f"quadtune_warm_median_{label}"] = statistics.median(w[0] for w in warm)
        res = warm[-1][1]
    seconds["quadtune_nlp_only"] = res.solver.nlp_s
    # the largest safe payload's bisections are part of every tune; without them (A/B, one process)
    seconds[f"quadtune_warm_median_{cores}_threads_without_safe_payload"] = statistics.median(
        timed(cores, safe_payload=False)[0] for _ in range(args.repeats))
    informed = replace(spec, multistart=0, starts="informed")
    two = [timed(cores, spec_=informed, label=f"warm_{cores}_threads_two_starts")
           for _ in range(args.repeats)]
    two_1 = [timed(1, spec_=informed, label="warm_1_thread_two_starts")
             for _ in range(args.repeats)]
    seconds["quadtune_warm_median_1_thread_two_starts"] = statistics.median(w[0] for w in two_1)
    # CPU time of this process (every thread; not the background compiler): what the work
    # costs, whatever else loads the machine; on 1 thread it bounds the wall time of an idle one
    cpu_s = {k: statistics.median(v) for k, v in cpu.items()}
    cpu_s["cold_with_the_quick_compile"] = cpu_s["cold"] + t_children
    seconds[f"quadtune_warm_median_{cores}_threads_two_starts"] = statistics.median(w[0] for w in two)
    two_starts = {"ratio": two[-1][1].objective_after / two[-1][1].objective_before,
                  "objective_after": two[-1][1].objective_after}
    sol = res.solver
    profile = {k: getattr(sol, k) for k in ("build_s", "nlp_s", "tighten_s", "check_s",
                                            "firmware_files_s", "largest_safe_payload_s",
                                            "payload_rounds_s", "wall_time_s")}
    profile["start_rule"] = sol.start_rule
    profile["starts"] = [{"start": s_.start, "iterations": s_.iterations,
                          "wall_time_s": s_.wall_time_s, "cpu_time_s": s_.cpu_time_s,
                          "per_iteration_s": s_.wall_time_s / max(s_.iterations, 1),
                          "threads": s_.threads,
                          "cpu_per_iteration_s": (None if s_.cpu_time_s is None
                                                  else s_.cpu_time_s / max(s_.iterations, 1))}
                         for s_ in sol.starts if not s_.tightened_rounds]
    profile["re_solves"] = [{"start": s_.start, "iterations": s_.iterations,
                             "tightened_rounds": s_.tightened_rounds}
                            for s_ in sol.starts if s_.tightened_rounds]

    # the same problem for the derivative-free search
    scen = [tm.scenario_params(vehicle, base, s) for s in spec.all_scenarios()]
    names = [s.name for s in spec.all_scenarios()]
    problem = tm.Problem(spec, scen, fc, current)
    v_at = problem.v_of(res.after)
    profile["evaluation_cpu_ms"] = {  # what IPOPT calls: the values, and values with Jacobian
        "function": cpu_ms(problem.evaluator, v_at, *problem.data),
        "function_and_jacobian": cpu_ms(problem.evaluator_vj, v_at, *problem.data),
        "rollout_steps": sum(tr.n for tr in problem.trajectories) * len(scen)}
    bounds = list(zip(problem.lo, problem.hi))
    target = problem.penalised(v_at)
    def checked(v):
        ev = tm.evaluate(problem, problem.gains_of(v), names)
        return {"safe": all(e.ok for e in ev), "objective_hard_model": tm.aggregate(spec, ev)}

    t0 = time.perf_counter()
    de = differential_evolution(problem.penalised, bounds, seed=0)
    default_run = {"settings": "scipy defaults (popsize 15, tol 0.01, polish, 1 worker)",
                   "seconds": time.perf_counter() - t0, "penalised_objective": float(de.fun),
                   "ratio_to_quadtune": float(de.fun / target), "evaluations": int(de.nfev),
                   "ends_worse": bool(de.fun > target * 1.005), **checked(de.x)}

    def to_match(workers, quadtune_s, popsize, quadtune_cpu_s):
        """DE without a stopping rule until within 0.5 % of quadtune's objective or the cap."""
        best = {"f": np.inf, "t": None, "x": None, "cpu": None}
        t_de, c_de = time.perf_counter(), time.process_time()

        def stop(intermediate_result):
            f = float(intermediate_result.fun)
            if f < best["f"]:
                best.update(f=f, x=np.array(intermediate_result.x))
                if best["t"] is None and f <= target * 1.005:
                    best["t"] = time.perf_counter() - t_de
                    best["cpu"] = time.process_time() - c_de
            return best["t"] is not None or time.perf_counter() - t_de > args.de_cap

        with ThreadPoolExecutor(workers) as pool:
            out = differential_evolution(problem.penalised, bounds, seed=0, maxiter=10 ** 7, tol=0,
                                         popsize=popsize, polish=False, callback=stop,
                                         updating="deferred" if workers > 1 else "immediate",
                                         workers=pool.map if workers > 1 else 1)
        entry = {"workers": workers, "popsize": popsize, "seconds": time.perf_counter() - t_de,
                 "cap_s": args.de_cap, "quadtune_s": quadtune_s,
                 "matched_within_0.5pct": best["t"] is not None, "time_to_match_s": best["t"],
                 "times_quadtune": None if best["t"] is None else best["t"] / quadtune_s,
                 "cpu_to_match_s": best["cpu"], "quadtune_cpu_s": quadtune_cpu_s,
                 "cpu_times_quadtune": None if best["cpu"] is None else best["cpu"] / quadtune_cpu_s,
                 "cap_times_quadtune": args.de_cap / quadtune_s,
                 "best_penalised_objective": best["f"],
                 "best_over_quadtune": best["f"] / target, "evaluations": int(out.nfev)}
        if best["x"] is not None:
            entry.update(checked(best["x"]))
        return entry

    runs = []
    if not args.quick:
        one, many = cpu_s["warm_1_thread"], cpu_s[f"warm_{cores}_threads"]
        runs.append(to_match(1, seconds["quadtune_warm_median_1_thread"], 15, one))  # scipy's population
        if cores > 1:
            runs.append(to_match(cores, seconds[f"quadtune_warm_median_{cores}_threads"], 15, many))
        runs.append(to_match(1, seconds["quadtune_warm_median_1_thread"], 10, one))  # a smaller one
    warm_default = seconds[f"quadtune_warm_median_{cores}_threads"]
    best_de = min([default_run["penalised_objective"]] + [r["best_penalised_objective"] for r in runs])
    out = {"benchmark": "tune_12_gains_2_scenarios", "cores": cores, "seconds": seconds,
           "process_cpu_seconds_median": cpu_s, "load_average": os.getloadavg(),
           "profile_last_warm_run": profile,
           "largest_safe_payload_kg": res.to_dict()["largest_safe_payload_kg"],
           "quadtune": {"objective_before": res.objective_before, "objective_after": res.objective_after,
                        "ratio": res.objective_after / res.objective_before, "safe": res.safe,
                        "penalised_objective": target,
                        "starts": [{"start": s.start, "iterations": s.iterations, "status": s.status,
                                    "wall_time_s": s.wall_time_s} for s in res.solver.starts]},
           "quadtune_two_starts": two_starts,
           "differential_evolution_defaults": default_run,
           "differential_evolution_to_match": runs,
           "nlp_objective_over_best_de": target / best_de,
           "targets": {"warm_2_threads_under_0.5s": warm_default <= 0.5,
                       "warm_1_thread_under_1s": seconds["quadtune_warm_median_1_thread"] <= 1.0,
                       "cold_under_6s": cold <= 6.0,
                       "de_defaults_end_worse": default_run["ends_worse"],
                       "de_needs_50x_or_never_matches": bool(runs) and all(
                           r["times_quadtune"] is None or r["times_quadtune"] >= 50 for r in runs)}}
    print(json.dumps(out, indent=2, default=float))
    return 0


if __name__ == "__main__":
    sys.exit(main())
