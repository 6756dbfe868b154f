"""What the firmware's filters cost the tune: one run, the same vehicle and spec as
``benchmarks/tune.py`` (12 gains, nominal and +100 g) with ``firmware = "px4@1.16"``, tuned with
the firmware's gyro chain in the loop (IMU_GYRO_CUTOFF's biquad: 6 more controller states) and,
as the baseline in the same run, with the same structure but the chain taken out.

Reported (JSON): warm medians on 1 thread and on the default threads, their ratios (filters /
baseline), the controller states of each, and the worst-case ITAE ratio and the pitch phase
margin each ends with.

    python benchmarks/filters.py [--repeats N] [--firmware NAME]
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

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--firmware", default="px4@1.16")
    args = ap.parse_args(argv)
    os.environ["QUADTUNE_CACHE"] = tempfile.mkdtemp(prefix="quadtune_bench_")
    from tune import benchmark_vehicle

    from quadtune.model import ClosedLoop, ModelOptions, Payload
    from quadtune.model.compile import wait_for_builds
    from quadtune.tuning import search
    from quadtune.tuning import tune as tm
    from quadtune.tuning.firmware_check import structure_options

    vehicle, base, current, fc = benchmark_vehicle()
    spec = replace(tm.TuneSpec(), de_baseline=False, firmware=args.firmware).with_payload(
        Payload(0.1, (0, 0, 0.05)))
    cores = tm.default_threads()

    def without_filters(firmware, vehicle_=None):
        return {**structure_options(firmware, vehicle_), "gyro_filters": (), "d_filters": ()}

    variants = {"filters": structure_options, "baseline": without_filters}
    out = {"firmware": args.firmware, "states": {}, "seconds": {}, "result": {}}
    for label, fn in variants.items():
        search.structure_options = fn
        so = fn(args.firmware, vehicle)
        out["states"][label] = ClosedLoop(ModelOptions(translation=False, **so)).n_states
        res = tm.tune(vehicle, base, current, fc, spec, threads=cores)     # cold: builds
        wait_for_builds()
        for threads in (1, cores):
            times = []
            for _ in range(args.repeats):
                t0 = time.perf_counter()
                res = tm.tune(vehicle, base, current, fc, spec, threads=threads)
                times.append(time.perf_counter() - t0)
            out["seconds"][f"{label}_warm_median_{threads}_threads"] = statistics.median(times)
        pitch = min(s.after.axes["pitch"].margins.phase_margin_deg for s in res.results)
        out["result"][label] = {"ratio": res.objective_after / res.objective_before,
                                "safe": res.safe, "pitch_phase_margin_deg": pitch}
    search.structure_options = structure_options
    out["ratio"] = {f"{t}_threads": out["seconds"][f"filters_warm_median_{t}_threads"]
                    / out["seconds"][f"baseline_warm_median_{t}_threads"] for t in (1, cores)}
    print(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
