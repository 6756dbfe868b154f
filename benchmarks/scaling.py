"""Tune time against problem size: scenarios (1, 2, 4, 8), reference length (1.5, 3, 6 s) and
free gains (4, 12, 18), one varied at a time from the default (2 scenarios, 1.5 s, 12 gains).

Each row: the first call (the problem's C code compiled unless the cache already holds that
shape), the warm median of ``--repeats`` calls in the same process, the NLP's share and the
IPOPT iterations of the starts. The largest safe payload and the DE baseline are off: this is
the solve and its checks. Free gains: 4 = rate P and D with roll and pitch tied; 12 = angle P,
rate P, I, D per axis (the default); 18 = those with the D cutoff and feed-forward.

Prints JSON (``rows``, plus the warm time per unit of each size, whose spread says how linear
the growth is); ``--plot PATH`` writes a PNG.

    python benchmarks/scaling.py [--repeats N] [--plot scaling.png]
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from dataclasses import replace
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(Path(__file__).resolve().parent))

GAINS = {4: dict(variables=("rate_p", "rate_d"), tie_roll_pitch=True),
         12: dict(variables=("angle_p", "rate_p", "rate_i", "rate_d")),
         18: dict(variables=("angle_p", "rate_p", "rate_i", "rate_d", "d_cutoff_hz", "rate_ff"))}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--plot", type=Path, default=None)
    args = ap.parse_args(argv)

    from quadtune.model import Payload
    from quadtune.tuning import tune as tm
    from tune import benchmark_vehicle

    vehicle, base, current, fc = benchmark_vehicle()

    def spec_of(n_scen, duration, n_gains):
        extra = tuple(tm.Scenario(f"payload {k}", Payload(0.05 * k, (0.0, 0.0, 0.05)))
                      for k in range(1, n_scen))
        return replace(tm.TuneSpec(), de_baseline=False, scenarios=extra, duration_s=duration,
                       **GAINS[n_gains])

    def row(kind, size, spec):
        t0 = time.perf_counter()
        res = tm.tune(vehicle, base, current, fc, spec, safe_payload=False)
        first = time.perf_counter() - t0
        warm = []
        for _ in range(args.repeats):
            t0 = time.perf_counter()
            res = tm.tune(vehicle, base, current, fc, spec, safe_payload=False)
            warm.append(time.perf_counter() - t0)
        return {"varied": kind, "size": size, "scenarios": len(spec.all_scenarios()),
                "duration_s": spec.duration_s, "free_gains": len(res.solver["variables"]),
                "first_call_s": first, "warm_median_s": statistics.median(warm),
                "nlp_s": res.solver["nlp_s"],
                "iterations": [s["iterations"] for s in res.solver["starts"]],
                "objective_ratio": res.objective_after / res.objective_before, "safe": res.safe}

    rows = [row("scenarios", n, spec_of(n, 1.5, 12)) for n in (1, 2, 4, 8)]
    rows += [row("duration_s", d, spec_of(2, d, 12)) for d in (1.5, 3.0, 6.0)]
    rows += [row("free_gains", g, spec_of(2, 1.5, g)) for g in (4, 12, 18)]
    per_unit = {}
    for kind in ("scenarios", "duration_s", "free_gains"):
        sel = [r for r in rows if r["varied"] == kind]
        per_unit[kind] = [r["warm_median_s"] / r["size"] for r in sel]
    out = {"benchmark": "tune_scaling", "threads": tm.default_threads(), "rows": rows,
           "warm_s_per_unit": per_unit}
    if args.plot:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, axes = plt.subplots(1, 3, figsize=(11, 3.2))
        for a, kind in zip(axes, ("scenarios", "duration_s", "free_gains")):
            sel = [r for r in rows if r["varied"] == kind]
            a.plot([r["size"] for r in sel], [r["warm_median_s"] for r in sel], "o-", label="warm")
            a.plot([r["size"] for r in sel], [r["nlp_s"] for r in sel], "s--", label="NLP")
            a.set_xlabel(kind)
            a.set_ylabel("tune time [s]")
        axes[0].legend()
        fig.tight_layout()
        fig.savefig(args.plot, dpi=120)
    print(json.dumps(out, indent=2, default=float))
    return 0


if __name__ == "__main__":
    sys.exit(main())
