"""The fit's covariance predicted before the fit, against the scatter of real fits.

The identification chirp is emulated with the truth for several noise seeds (the stand's load
cells, :mod:`quadtune.stand.emulator`) and fitted (ixx, iyy, izz, tau_motor, delay; C_M at the
truth). The spread of the estimates around the truth and their correlations are compared with
:func:`quadtune.identify.information.run_information` at the truth (the stand's noise through
the closed loop, one adjoint sweep), and with the white-noise ``s^2 (J^T J)^-1`` of the same
Jacobian (independent errors of the fit's residual scales) as the baseline. Prints JSON: standard deviations, their ratios, the tau_motor/delay
correlation of each, and the fits' own (calibrated) standard errors.

    python benchmarks/information.py [--seeds 10]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

FREE = ["ixx", "iyy", "izz", "tau_motor", "delay"]


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=10)
    args = ap.parse_args(argv)
    from quadtune.model import load_vehicle
    from quadtune.data.jsonio import dumps_json
    from quadtune.data.recording import Recording
    from quadtune.identify.fit import fit
    from quadtune.identify.information import run_information
    from quadtune.identify.parameters import stand_runs, with_fixed
    from quadtune.stand.emulator import emulate
    from quadtune.stand.noise import stand_noise

    path = ROOT / "datasets" / "vehicles" / "paper_x.toml"
    vehicle = load_vehicle(path)
    errors, reported, first = [], [], None
    for seed in range(args.seeds):
        rec = emulate(vehicle, "ident_chirp", seed=200 + seed)
        rec = Recording(rec.data, dict(rec.meta, vehicle={"file": str(path), "layout": "paper"}))
        truth = rec.meta["truth"]["params"]
        res = fit(rec, free=FREE, fixed={"c_m": truth["c_m"]})
        errors.append([res.values_[n] - truth[n] for n in FREE])
        reported.append([res.stderr_[n] for n in FREE])
        first = first or (rec, truth)
    rec, truth = first
    run = with_fixed(stand_runs(rec)[0], {n: truth[n] for n in FREE + ["c_m"]})
    info = run_information(run, FREE, stand_noise(rec))
    predicted = np.sqrt(np.diag(info.covariance())) * info.scales
    # the textbook baseline: (J^T J)^-1 of the fit's weighted residuals, as if every sample
    # carried independent errors of the fit's residual scales (0.1 deg, 0.02 N)
    inv = np.linalg.inv(info.jtj)
    white = np.sqrt(np.diag(inv)) * info.scales
    errors, reported = np.array(errors), np.array(reported)
    empirical = np.sqrt(np.mean(errors ** 2, axis=0))
    corr = np.corrcoef(errors.T)
    cov_p = info.covariance()
    out = {"benchmark": "predicted_covariance", "seeds": args.seeds, "free": FREE,
           "empirical_sd": dict(zip(FREE, empirical.tolist())),
           "predicted_sd": dict(zip(FREE, predicted.tolist())),
           "predicted_over_empirical": dict(zip(FREE, (predicted / empirical).tolist())),
           "white_over_empirical": dict(zip(FREE, (white / empirical).tolist())),
           "fit_reported_over_empirical": dict(zip(FREE, (reported.mean(axis=0)
                                                          / empirical).tolist())),
           "sampling_error_of_sd": float(1.0 / np.sqrt(2 * args.seeds)),
           "tau_delay_correlation": {
               "empirical": float(corr[3, 4]),
               "predicted": float(cov_p[3, 4] / np.sqrt(cov_p[3, 3] * cov_p[4, 4])),
               "white": float(inv[3, 4] / np.sqrt(inv[3, 3] * inv[4, 4]))}}
    print(dumps_json(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
