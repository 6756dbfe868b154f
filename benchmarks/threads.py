"""Interleaved A/B in one process: the tune on 1 against 2 threads, and the rollout blocks'
values with Jacobian as lanes (4 pairs per call) against one (scenario, step axis) pair per call.

The machine's speed drifts by tens of percent within minutes, so the variants alternate
rep by rep and the JSON gives medians and minima of each, and their ratios.

Prints JSON.

    python benchmarks/threads.py [--repeats N]
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))


def _stats(ts) -> dict:
    return {"median_s": statistics.median(ts), "min_s": min(ts), "n": len(ts)}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=12)
    args = ap.parse_args(argv)

    import casadi as ca

    from quadtune.model import Payload
    from quadtune.model.c_lanes import LANES
    from quadtune.model.compile import wait_for_builds
    from quadtune.tuning.tune import TuneSpec, tune
    from tune import benchmark_vehicle

    vehicle, params, current, fc = benchmark_vehicle()
    spec = replace(TuneSpec(), de_baseline=False).with_payload(Payload(0.1, (0, 0, 0.05)))
    tune(vehicle, params, current, fc, spec=spec, threads=1)  # compiled, in the cache
    wait_for_builds()

    # the tune, 1 and 2 threads alternating
    tunes = {1: [], 2: []}
    for threads in tunes:
        tune(vehicle, params, current, fc, spec=spec, threads=threads)
    for _ in range(args.repeats):
        for threads, ts in tunes.items():
            ts.append(tune(vehicle, params, current, fc, spec=spec, threads=threads).solver.wall_time_s)

    # one block's calls: 6 pairs one per call against 8 lanes (the 6 pairs padded) in 2 calls
    from quadtune.tuning.problem import Problem
    from quadtune.tuning.search import gain_limits, structure_options, tied_gains
    from quadtune.tuning.spec import scenario_params

    scen = [scenario_params(vehicle, params, s) for s in spec.all_scenarios()]
    pr = Problem(spec, scen, fc, current, (), limits=gain_limits(vehicle, spec.firmware),
                 structure=structure_options(spec.firmware, vehicle),
                 tied_roll_pitch=tied_gains(spec.firmware))
    wait_for_builds()
    blk = pr.built.blocks[0]
    name = blk.function.name()
    d = dict(zip(pr.evaluator.name_in()[1:], pr.data))
    one = [pr.gains_of(pr.v_current).to_vector(), d["x0s"][:, 0],
           d["ps"][:, 0], d["fc"], d["ref0"], d["tw0"], d["w0"], d["s0"], np.eye(3)[0],
           d["effort_weight"], d["rate_weight"], d["rate_norm"], d["limits"]]

    def stacked(k):
        return [ca.DM(np.hstack([np.reshape(a, blk.function.size_in(i), order="F")] * k))
                for i, a in enumerate(one)]

    variants = {
        "one_pair_per_call_6": (blk.companions[f"{name}_vj"].map(6, "serial"), stacked(6)),
        f"lanes_{LANES}_per_call_8": (blk.companions[f"{name}_vj_x{LANES}"].map(8 // LANES, "serial"),
                                      stacked(8)),
        f"lanes_{LANES}_per_call_8_2_threads": (
            blk.companions[f"{name}_vj_x{LANES}"].map(8 // LANES, "thread", 2), stacked(8)),
    }
    calls = {k: [] for k in variants}
    for fn, a in variants.values():
        fn(*a)
    for _ in range(4 * args.repeats):
        for k, (fn, a) in variants.items():
            t0 = time.perf_counter()
            fn(*a)
            calls[k].append(time.perf_counter() - t0)
    base = statistics.median(calls["one_pair_per_call_6"])
    out = {
        "benchmark": "threads_and_lanes",
        "repeats": args.repeats,
        "tune_warm": {f"{k}_thread{'s' if k > 1 else ''}": _stats(v) for k, v in tunes.items()},
        "tune_2_over_1_thread_median": statistics.median(tunes[2]) / statistics.median(tunes[1]),
        "block_values_with_jacobian": {k: _stats(v) for k, v in calls.items()},
        "block_median_over_one_pair_per_call": {k: statistics.median(v) / base
                                                for k, v in calls.items()},
    }
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
