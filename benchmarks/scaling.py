"""Tune time against problem size: scenarios (1, 2, 4, 8), reference length (1.5, 3, 6 s) and
free gains (4, 12, 18), one varied at a time from the default (2 scenarios, 1.5 s, 12 gains).

Each point is ``quadtune.tuning.tune.tune`` on the benchmarks' vehicle (``benchmarks/tune.py``)
with the default spec otherwise: the first call (the problem's C code compiled unless the
cache holds that shape; optimised builds finishing in the background are waited for), then the
median wall and process-CPU time of ``--repeats`` warm calls in the same process, the NLP's
share, the IPOPT iterations of the starts and the time per iteration (process CPU time / all
iterations; in the JSON also NLP wall time x the threads the starts share / all iterations). The DE baseline
and the largest safe payload are off: this is the solve and its checks. Scenarios beyond the
nominal are payloads of 50 g, 100 g, ... at 5 cm below the frame centre. Free gains: 4 = rate
P and D with roll and pitch tied; 12 = angle P, rate P, I, D per axis (the default); 18 = those
with the D cutoff and the rate feed-forward.

Growth per series, of the warm wall time, its process-CPU time and that CPU time per IPOPT
iteration of all starts (the cost of an iteration, without the change in iteration counts): a least-squares line ``t = a + b size`` (its
R^2) and the ratio per doubling of the size (the geometric mean over the doublings; 2.0 is
linear growth without a fixed part, 1.0 no growth). On a shared machine the CPU time is the
steadier measure (wall time includes waiting for cores other processes hold).

Prints a table, then JSON; writes a PNG (``--out``: a folder, default /tmp, or a .png path).

    python benchmarks/scaling.py [--repeats N] [--out /tmp]
"""

from __future__ import annotations

import argparse
import json
import math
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
SERIES = {"scenarios": (1, 2, 4, 8), "duration_s": (1.5, 3.0, 6.0), "free_gains": (4, 12, 18)}
DEFAULT = {"scenarios": 2, "duration_s": 1.5, "free_gains": 12}


def growth(sizes, times) -> dict:
    """Least-squares line through ``(size, time)``, its R^2, and the ratio per doubling."""
    n = len(sizes)
    mx, my = sum(sizes) / n, sum(times) / n
    sxx = sum((x - mx) ** 2 for x in sizes)
    b = sum((x - mx) * (y - my) for x, y in zip(sizes, times)) / sxx
    a = my - b * mx
    ss = sum((y - my) ** 2 for y in times)
    r2 = 1 - sum((y - a - b * x) ** 2 for x, y in zip(sizes, times)) / ss if ss > 0 else 1.0
    doublings = math.log2(sizes[-1] / sizes[0])
    per_doubling = (times[-1] / times[0]) ** (1 / doublings)
    return {"intercept_s": a, "slope_s_per_unit": b, "r2": r2, "ratio_per_doubling": per_doubling}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=2, help="warm calls per point (median)")
    ap.add_argument("--out", type=Path, default=Path("/tmp"),
                    help="folder of scaling.png, or a .png path")
    args = ap.parse_args(argv)

    from quadtune.model import Payload
    from quadtune.tuning import tune as tm
    from tune import benchmark_vehicle

    vehicle, base, current, fc = benchmark_vehicle()

    def spec_of(n_scen, duration, n_gains):
        extra = tuple(tm.Scenario(f"payload {50 * k} g", Payload(0.05 * k, (0.0, 0.0, 0.05)))
                      for k in range(1, n_scen))
        return replace(tm.TuneSpec(), de_baseline=False, scenarios=extra, duration_s=duration,
                       **GAINS[n_gains])

    from quadtune.model import compile as model_compile

    # optimised builds compiled in the background after a quick first build (when the library
    # has them) must not run during the warm calls
    wait = getattr(model_compile, "wait_for_builds", lambda: None)

    def timed(spec):
        t0, c0 = time.perf_counter(), time.process_time()
        res = tm.tune(vehicle, base, current, fc, spec, safe_payload=False)
        return res, time.perf_counter() - t0, time.process_time() - c0

    points = {}

    def point(size):
        key = (size["scenarios"], size["duration_s"], size["free_gains"])
        if key not in points:
            spec = spec_of(*key)
            res, first, _ = timed(spec)
            wait()
            warm = [timed(spec) for _ in range(max(1, args.repeats))]
            res = warm[-1][0]
            med = lambda key: statistics.median(getattr(w[0].solver, key) for w in warm)  # noqa: E731
            iters = [s.iterations for s in res.solver.starts]
            threads = min(res.solver.threads, len(iters))
            points[key] = {
                "scenarios": len(spec.all_scenarios()), "duration_s": spec.duration_s,
                "free_gains": len(res.solver.variables), "first_call_s": first,
                "warm_s": statistics.median(w[1] for w in warm),
                "warm_cpu_s": statistics.median(w[2] for w in warm),
                "nlp_s": med("nlp_s"), "build_s": med("build_s"), "check_s": med("check_s"),
                "iterations": iters,
                # the starts share the threads: NLP wall x threads per iteration
                "ms_per_iteration": 1e3 * med("nlp_s") * threads / max(1, sum(iters)),
                # process CPU (all threads) per iteration: steadier on a shared machine
                "cpu_ms_per_iteration": 1e3 * statistics.median(w[2] for w in warm)
                / max(1, sum(iters)),
                "objective_ratio": res.objective_after / res.objective_before, "safe": res.safe}
            print(f"  {key}: warm {points[key]['warm_s']:.2f} s", file=sys.stderr, flush=True)
        return points[key]

    t_all = time.perf_counter()
    series = {}
    for kind, sizes in SERIES.items():
        rows = [point({**DEFAULT, kind: s}) for s in sizes]
        series[kind] = {"sizes": list(sizes), "rows": rows,
                        "growth_warm": growth(list(sizes), [r["warm_s"] for r in rows]),
                        "growth_cpu": growth(list(sizes), [r["warm_cpu_s"] for r in rows]),
                        "growth_per_iteration": growth(list(sizes),
                                                       [r["ms_per_iteration"] for r in rows]),
                        "growth_cpu_per_iteration": growth(
                            list(sizes), [r["cpu_ms_per_iteration"] for r in rows]),
                        "growth_nlp": growth(list(sizes), [r["nlp_s"] for r in rows])}
    out = {"benchmark": "tune_scaling", "threads": tm.default_threads(), "repeats": args.repeats,
           "total_s": time.perf_counter() - t_all, "series": series}

    png = args.out if args.out.suffix == ".png" else args.out / "scaling.png"
    _plot(series, png)
    out["plot"] = str(png)
    print(_table(series))
    print(json.dumps(out, indent=2, default=float))
    return 0


def _table(series) -> str:
    head = (f"{'varied':<11}{'size':>6}{'scen':>6}{'len s':>7}{'gains':>7}{'first s':>9}"
            f"{'warm s':>8}{'cpu s':>8}{'NLP s':>8}{'cpu ms/it':>10}  iterations")
    lines = [head, "-" * len(head)]
    for kind, s in series.items():
        for size, r in zip(s["sizes"], s["rows"]):
            lines.append(f"{kind:<11}{size:>6g}{r['scenarios']:>6}{r['duration_s']:>7g}"
                         f"{r['free_gains']:>7}{r['first_call_s']:>9.2f}{r['warm_s']:>8.2f}"
                         f"{r['warm_cpu_s']:>8.2f}{r['nlp_s']:>8.2f}"
                         f"{r['cpu_ms_per_iteration']:>10.1f}  "
                         f"{r['iterations']}")
        for what, unit in (("warm", "s"), ("cpu", "s"), ("cpu_per_iteration", "ms")):
            g = s[f"growth_{what}"]
            lines.append(f"{'':<11}{what} = {g['intercept_s']:.2f} {unit} + "
                         f"{g['slope_s_per_unit']:.3f} {unit} x size (R^2 {g['r2']:.3f}); "
                         f"x{g['ratio_per_doubling']:.2f} per doubling")
    return "\n".join(lines)


def _plot(series, png: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(12, 3.6))
    for a, (kind, s) in zip(axes, series.items()):
        x = s["sizes"]
        a.plot(x, [r["warm_s"] for r in s["rows"]], "o-", label="tune (warm)")
        a.plot(x, [r["nlp_s"] for r in s["rows"]], "s--", label="NLP share")
        a.plot(x, [r["warm_cpu_s"] for r in s["rows"]], "^-.", label="process CPU")
        g = s["growth_warm"]
        a.plot(x, [g["intercept_s"] + g["slope_s_per_unit"] * v for v in x], ":", color="grey",
               label=f"line fit, R$^2$ {g['r2']:.2f}")
        a.set_title(f"{kind}: x{g['ratio_per_doubling']:.2f} per doubling", fontsize=10)
        a.set_xlabel(kind.replace("_", " "))
        a.set_ylabel("time [s]")
        a.set_ylim(bottom=0)
        a.grid(alpha=0.3)
    axes[0].legend(fontsize=8)
    fig.tight_layout()
    png.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(png, dpi=120)


if __name__ == "__main__":
    sys.exit(main())
