"""Cost of the exported stand model (``quadtune export-c``): one step in microseconds and in
operations, in float and double, against the same step evaluated by CasADi from Python.

The model is the fit of the shipped identification chirp (``quadtune fit``, C_M from the
emulator's truth as a torque cell would give it). Each precision's harness is built with the
Makefile's flags (-std=c99 -Wall -Werror -O2) and times N stand steps alone (``qt_harness --time
N``, medians of rounds); the baseline in the same run is CasADi's numeric evaluation of the
identical step function (``StandFunctions.stand``) from a Python loop. Prints JSON.

    python benchmarks/export_c.py [--steps 200000] [--rounds 5]
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=200000)
    ap.add_argument("--rounds", type=int, default=5)
    args = ap.parse_args(argv)
    from quadtune.model.c_export import operations, stand_functions
    from quadtune.app.cli import main as cli
    from quadtune.app.commands import read_fit_folder
    from quadtune.stand.run import stand_options

    tmp = Path(tempfile.mkdtemp(prefix="quadtune_export_bench_"))
    chirp = ROOT / "datasets" / "generated" / "paper_ident_chirp.csv"
    if cli(["fit", str(chirp), "--fix", "c_m=0.0145", "--out", str(tmp / "fit")]) != 0:
        raise SystemExit("the fit failed")
    out = {"benchmark": "export_c_step", "steps": args.steps, "us_per_step": {}}
    for precision in ("float", "double"):
        folder = tmp / precision
        cli(["export-c", str(tmp / "fit"), "--precision", precision, "--out", str(folder)])
        subprocess.run(["make", "-s", "-C", str(folder)], check=True)
        rounds = []
        for _ in range(args.rounds):
            text = subprocess.run([str(folder / "qt_harness"), "--time", str(args.steps)],
                                  capture_output=True, text=True, check=True).stdout
            rounds.append(float(text.split()[0]))
        out["us_per_step"][precision] = statistics.median(rounds)
        out["operations_per_step"] = json.loads((folder / "export.json").read_text())[
            "operations_per_step"]
    params, gains, fc, _ = read_fit_folder(tmp / "fit")
    fns = stand_functions(params, gains, fc, stand_options(fc))
    x, hover = fns.stand_x0.copy(), fns.stand_x0[6:10].copy()
    thrust = hover.copy()
    n = min(args.steps, 20000)
    t0 = time.perf_counter()
    for k in range(n):        # the harness's square wave
        thrust[k & 3] = hover[k & 3] + (0.01 if (k >> 7) & 1 else -0.01)
        x = np.asarray(fns.stand(x, thrust)[0]).ravel()
    casadi_us = 1e6 * (time.perf_counter() - t0) / n
    out["us_per_step"]["casadi_from_python"] = casadi_us
    out["operations_per_step_check"] = operations(fns.stand)
    out["speedup_vs_casadi_python"] = {p: casadi_us / out["us_per_step"][p]
                                       for p in ("float", "double")}
    out["real_time_share_at_loop_rate"] = {p: out["us_per_step"][p] * 1e-6 * fc.loop_rate_hz
                                           for p in ("float", "double")}
    from quadtune.data.jsonio import dumps_json

    print(dumps_json(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
