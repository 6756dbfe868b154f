"""Fit once, tune many: the time of a payload sweep per point against one tune.

One closed-loop fit of the Fig. 16 pitch sequence, then one tune from that fit for a payload of
50 g (the nominal and one payload scenario: the compiled tuning problem of that structure is
built there, or read from the cache), then a sweep over five other payload masses that reuses
the fit and the problem. Prints JSON: the fit's, the one tune's and each sweep point's wall
time [s], and ``ratio`` = sweep time per point / one tune (the library's promise is < 1.5).

    python benchmarks/sweep.py [--masses 0.02,0.04,0.06,0.08,0.1]
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import quadtune as qt

RECORDING = Path(__file__).resolve().parents[1] / "datasets" / "generated" / "paper_pitch_fig16.csv"
MASSES_KG = (0.02, 0.04, 0.06, 0.08, 0.10)   # up to the 100 g of the paper's payload flights
FIRST_KG = 0.05                               # the one tune the sweep is compared with
OFFSET_M = (0.0, 0.0, 0.05)                  # 5 cm below the centre, as in the paper


def main(argv=None) -> int:
    """Run the benchmark and print its JSON; 0 when the ratio is below 1.5.

    Parameters
    ----------
    argv : list of str, optional
        Command-line arguments (default ``sys.argv[1:]``).

    Returns
    -------
    int
        Exit code.
    """
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--masses", default=",".join(f"{m:g}" for m in MASSES_KG),
                        help="payload masses [kg], comma separated")
    args = parser.parse_args(argv)
    masses = [float(m) for m in args.masses.split(",")]

    t0 = time.perf_counter()
    fit = qt.fit(RECORDING)
    t_fit = time.perf_counter() - t0

    t0 = time.perf_counter()
    qt.tune(fit, payload=qt.Payload(FIRST_KG, OFFSET_M))
    t_tune = time.perf_counter() - t0

    points = []
    for m in masses:
        t0 = time.perf_counter()
        run = qt.tune(fit, payload=qt.Payload(m, OFFSET_M))
        points.append({"payload_kg": m, "time_s": time.perf_counter() - t0,
                       "objective_ratio": run.tune.objective_after / run.tune.objective_before})
    per_point = sum(p["time_s"] for p in points) / len(points)
    ratio = per_point / t_tune
    print(json.dumps({"fit_s": t_fit, "tune_s": t_tune, "sweep": points,
                      "sweep_per_point_s": per_point, "ratio": ratio, "acceptance": 1.5},
                     indent=2))
    return 0 if ratio < 1.5 else 1


if __name__ == "__main__":
    raise SystemExit(main())
