"""Acceptance of ``quadtune plan``: the planned programme against the paper's step sequence of
the same length, both flown on the emulated stand with a known truth and fitted.

The plan is designed on the nominal vehicle file (17 s, the length of the paper's Fig. 16
sequence). Each programme is emulated (``quadtune.stand.emulator``: the truth differs from the
file in inertia, motor lag, delay and C_M; the stand's load cells add noise) for a few noise
seeds and fitted with the fit's defaults (ixx, iyy, izz, tau_motor, delay free), once with C_M
at the truth (measured on a torque cell, as the plan advises: the stand cannot separate C_M from
Izz) and once at the vehicle file's value. Prints JSON: the fits' own 95 % half-widths, their
ratios paper / plan (the acceptance: >= 2 on every free parameter), the errors against the
truth, the emulated motor commands and angles against the limits, the plan's predicted
half-widths against the fits', and the time to plan (warm: the stand's candidate library
cached).

    python benchmarks/plan.py [--seeds 2]
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

DURATION_S = 17.0


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=2)
    args = ap.parse_args(argv)
    from quadtune.model import load_vehicle
    from quadtune.data.recording import Recording
    from quadtune.identify.defaults import DEFAULT_FREE
    from quadtune.identify.fit import fit
    from quadtune.identify.plan import BASELINE_PROFILE, plan
    from quadtune.stand.emulator import emulate, table_profile

    path = ROOT / "datasets" / "vehicles" / "paper_x.toml"
    vehicle = load_vehicle(path)
    t0 = time.perf_counter()
    planned = plan(vehicle, DURATION_S)
    first = time.perf_counter() - t0
    warm = []
    for _ in range(3):
        t0 = time.perf_counter()
        planned = plan(vehicle, DURATION_S)
        warm.append(time.perf_counter() - t0)
    programmes = {"plan": table_profile(planned.recording()), "paper": BASELINE_PROFILE}
    limits = planned.limits
    free = list(DEFAULT_FREE)
    half = {}
    errors = {}
    envelope = {}
    fit_s = {}
    for seed in range(args.seeds):
        for label, profile in programmes.items():
            rec = emulate(vehicle, profile, seed=100 + seed)
            rec = Recording(rec.data, dict(rec.meta, vehicle={"file": str(path),
                                                              "layout": "paper"}))
            truth = rec.meta["truth"]["params"]
            cmd = rec.data[[f"cmd_{i}" for i in range(1, 5)]].to_numpy()
            ang = rec.data[["roll", "pitch", "yaw"]].abs().max()
            env = envelope.setdefault(label, {"cmd_min": 1.0, "cmd_max": 0.0,
                                              "angle_deg": {a: 0.0 for a in ang.index}})
            env["cmd_min"] = min(env["cmd_min"], float(cmd.min()))
            env["cmd_max"] = max(env["cmd_max"], float(cmd.max()))
            for a in ang.index:
                env["angle_deg"][a] = max(env["angle_deg"][a], float(ang[a]))
            for c_m, fixed in (("c_m_truth", {"c_m": truth["c_m"]}), ("c_m_file", None)):
                t0 = time.perf_counter()
                res = fit(rec, free=free, fixed=fixed)
                fit_s.setdefault(label, []).append(time.perf_counter() - t0)
                key = (label, c_m)
                half.setdefault(key, []).append(
                    {n: (res.ci95_[n][1] - res.ci95_[n][0]) / 2 for n in free})
                errors.setdefault(key, []).append(
                    {n: res.values_[n] / truth[n] - 1 for n in free})

    def median(key):
        return {n: statistics.median(h[n] for h in half[key]) for n in free}

    def worst_error(key):
        return {n: max(abs(e[n]) for e in errors[key]) for n in free}

    out = {"benchmark": "plan_acceptance", "duration_s": DURATION_S, "seeds": args.seeds,
           "free": free, "programme": [f"{s['t_start_s']:.1f} s {s['manoeuvre']['label']} "
                                       f"({s['part']})" for s in planned.segments],
           "seconds": {"plan_first": first, "plan_warm_median": statistics.median(warm),
                       "fit_plan_median": statistics.median(fit_s["plan"]),
                       "fit_paper_median": statistics.median(fit_s["paper"])},
           "limits": {"cmd_range": list(limits.cmd_range),
                      "angle_range_deg": list(limits.angle_range_deg)},
           "emulated_envelope": envelope}
    lo, hi = limits.cmd_range
    out["inside_limits"] = {label: bool(lo <= e["cmd_min"] and e["cmd_max"] <= hi and all(
        e["angle_deg"][a] <= r for a, r in zip(("roll", "pitch", "yaw"), limits.angle_range_deg)))
        for label, e in envelope.items()}
    for c_m in ("c_m_truth", "c_m_file"):
        p, b = median(("plan", c_m)), median(("paper", c_m))
        out[c_m] = {"fit_ci95_half_plan": p, "fit_ci95_half_paper": b,
                    "ratio_paper_over_plan": {n: b[n] / p[n] for n in free},
                    "worst_relative_error_plan": worst_error(("plan", c_m)),
                    "worst_relative_error_paper": worst_error(("paper", c_m))}
    predicted = {q.name: 1.96 * q.stderr for q in planned.prediction.parameters}
    out["predicted_ci95_half_plan"] = predicted
    out["fit_over_predicted_plan"] = {n: out["c_m_truth"]["fit_ci95_half_plan"][n] / predicted[n]
                                      for n in free}
    out["predicted_ratio_paper_over_plan"] = planned.improvement
    out["inseparable"] = [g.sentence() for g in planned.inseparable]
    ratios = out["c_m_truth"]["ratio_paper_over_plan"]
    out["targets"] = {"every_interval_2x_narrower": all(r >= 2.0 for r in ratios.values()),
                      "inside_limits": all(out["inside_limits"].values())}
    from quadtune.data.jsonio import dumps_json

    print(dumps_json(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
