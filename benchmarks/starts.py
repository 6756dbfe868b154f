"""The start rule: does IPOPT from the screened start reach what both informed starts reach?

The default tune (``starts = "screened"``) runs IPOPT from one start: whichever of the current
gains and the classical rule has the lower penalised objective on the smooth model; the other,
and the random starts, only when it does not converge. This benchmark tests that rule on every
shipped vehicle (and the benchmarks' emulated one) over a set of specs (payload mass and
offset, ITAE or ISE, worst case or mean): each is tuned with both informed starts
(``starts = "informed"``, ``multistart = 0``) and reports, per case, both starts' converged
smooth objectives and their gap, which start the screening picks, and whether that start
reached the best of the two (within ``--rtol``). A case where the screened start did not
converge counts as reached when the other one would have been run and won.

Prints JSON; exits 1 when the screened start loses a case.

    python benchmarks/starts.py [--rtol 1e-4] [--quick]
"""

from __future__ import annotations

import argparse
import itertools
import json
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

SPECS = [  # (payload mass [kg], offset z [m], objective, aggregate)
    (0.1, 0.05, "itae", "worst"), (0.2, 0.02, "itae", "worst"), (0.05, 0.0, "ise", "worst"),
    (0.3, 0.05, "itae", "mean"), (0.15, 0.1, "itae", "worst"),
]


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rtol", type=float, default=1e-4,
                    help="the screened start's objective may exceed the best by this fraction")
    ap.add_argument("--quick", action="store_true", help="the first two specs only")
    args = ap.parse_args(argv)
    from tune import benchmark_vehicle

    from quadtune.model import FCConfig, Gains, Payload, load_vehicle
    from quadtune.tuning.baselines import simc_gains
    from quadtune.tuning.tune import Problem, TuneSpec, scenario_params, tune

    vehicles = [("emulated paper_x", *benchmark_vehicle())]
    for path in sorted((ROOT / "datasets" / "vehicles").glob("*.toml")):
        v = load_vehicle(path)
        vehicles.append((path.stem, v, v.physical_params(), Gains.from_dict(v.fc["gains"]),
                         FCConfig.from_vehicle(v)))
    cases, t0 = [], time.perf_counter()
    for (name, vehicle, params, current, fc), (mass, dz, objective, aggregate) in itertools.product(
            vehicles, SPECS[:2] if args.quick else SPECS):
        spec = replace(TuneSpec(), de_baseline=False, objective=objective, aggregate=aggregate,
                       starts="informed", multistart=0).with_payload(Payload(mass, (0, 0, dz)))
        res = tune(vehicle, params, current, fc, spec, threads=2, safe_payload=False)
        runs = {s.start: s for s in res.solver.starts if not s.tightened_rounds}
        # the screening, as the default tune does it (the same problem, its bounds)
        problem = Problem(spec, [scenario_params(vehicle, params, s) for s in spec.all_scenarios()],
                          fc, current)
        simc = problem.in_bounds(simc_gains(params, fc, current))
        screen = {"current": problem.penalised(np.clip(problem.v_current, problem.lo, problem.hi)),
                  "classical rule": problem.penalised(problem.v_of(simc))}
        picked = min(screen, key=screen.get)
        other = next(k for k in screen if k != picked)
        objs = {k: float(r.objective_smooth) for k, r in runs.items()}
        ok = {k: bool(r.success) for k, r in runs.items()}
        converged = [objs[k] for k in objs if ok[k]]
        best = min(converged) if converged else float("nan")
        if ok[picked]:
            reached = objs[picked] <= best * (1 + args.rtol)
        else:  # the rule then runs the other start too and keeps the better
            reached = ok[other]
        cases.append({"vehicle": name, "payload_kg": mass, "offset_z_m": dz, "objective": objective,
                      "aggregate": aggregate, "objective_smooth": objs, "converged": ok,
                      "iterations": {k: r.iterations for k, r in runs.items()},
                      "gap": abs(objs["current"] - objs["classical rule"]) / min(objs.values()),
                      "penalised_start": screen, "screened": picked,
                      "screened_converged": ok[picked], "screened_reached_best": bool(reached)})
    lost = [c for c in cases if not c["screened_reached_best"]]
    out = {"benchmark": "start_rule", "cases": len(cases), "seconds": time.perf_counter() - t0,
           "rtol": args.rtol, "screened_reached_best": len(cases) - len(lost),
           "informed_starts_agree_within_1e-6": sum(c["gap"] <= 1e-6 for c in cases),
           "screened_did_not_converge": sum(not c["screened_converged"] for c in cases),
           "screened_picks": {k: sum(c["screened"] == k for c in cases)
                              for k in ("current", "classical rule")},
           "lost": lost, "per_case": cases}
    print(json.dumps(out, indent=2, default=float))
    return 1 if lost else 0


if __name__ == "__main__":
    sys.exit(main())
