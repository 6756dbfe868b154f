"""Coverage of the closed-loop fit's 95 % intervals over emulator noise seeds.

Each seed emulates the Fig. 16 pitch sequence with its own stand noise, fits Iyy, tau_motor and
delay, and records ``(estimate - truth) / stderr`` with the uncalibrated (Newey-West) and the
reported (calibrated, :data:`quadtune.identify.defaults.CLOSED_LOOP_SE_FACTOR`) standard
errors. Prints JSON with the spread of these z-values and the share of intervals that hold the truth.

    python benchmarks/fit_coverage.py [--seeds 12]
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

FREE = ["iyy", "tau_motor", "delay"]


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=12)
    args = ap.parse_args(argv)
    from quadtune.model import load_vehicle
    from quadtune.identify import fit as fit_module
    from quadtune.stand.emulator import emulate
    from quadtune.data.recording import Recording

    path = ROOT / "datasets" / "vehicles" / "paper_x.toml"
    vehicle = load_vehicle(path)
    z_raw, z_cal = [], []
    for seed in range(args.seeds):
        rec = emulate(vehicle, "pitch_fig16", seed=100 + seed)
        rec = Recording(rec.data, dict(rec.meta, vehicle={"file": str(path), "layout": "paper"}))
        truth = rec.meta["truth"]["params"]
        res = fit_module.fit(rec, free=FREE)
        raw = res.status_["stderr_uncalibrated"]
        z_raw.append([(res.values_[n] - truth[n]) / raw[n] for n in FREE])
        z_cal.append([(res.values_[n] - truth[n]) / res.stderr_[n] for n in FREE])
    z_raw, z_cal = np.array(z_raw), np.array(z_cal)
    out = {"benchmark": "fit_interval_coverage", "seeds": args.seeds, "free": FREE,
           "se_factor": fit_module.CLOSED_LOOP_SE_FACTOR,
           "z_std_uncalibrated": dict(zip(FREE, z_raw.std(axis=0).round(3).tolist())),
           "coverage_uncalibrated": float(np.mean(np.abs(z_raw) <= 1.96)),
           "coverage_reported": float(np.mean(np.abs(z_cal) <= 1.96)),
           "target": "coverage_reported >= 0.95"}
    print(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
