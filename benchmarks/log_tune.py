"""Flight-log tuning: a 60 s, 2 kHz Betaflight-like log from import to report, time per stage.

No shipped real log is that long at that rate, so one is synthesised by emulating a rate loop:
per axis the plant ``b / (s (tau s + 1))`` behind a delay ``d``, driven by a Betaflight PID
(P, I, D on the measurement through a PT1, FF on the setpoint derivative) at 2 kHz in PID-sum
units, the mixer of ``betaflight_quad_x`` moving the motors by ``pidSum / 1000``, stick snaps of
100-300 deg/s as setpoints, coloured torque disturbances and gyro noise. The log is written as a
recording (CSV + sidecar with the PID header), then :func:`quadtune.app.commands.tune_log_to_folder`
runs; its stages' wall times are printed as JSON with the total (target < 30 s) and the rate
fit's Gauss-Newton iterations per axis.

    python benchmarks/log_tune.py [--seconds 60] [--rate 2000] [--out DIR]
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

TRUTH = {"roll": (20000.0, 0.02, 0.004), "pitch": (18000.0, 0.02, 0.004),
         "yaw": (6000.0, 0.03, 0.004)}            # b [deg/s^2 per command], tau [s], d [s]
PID_SUM_SHARE = 300.0     # [PID sum] per axis: motors clip only when all three axes saturate
NATIVE = {"p_roll": 45, "i_roll": 80, "d_roll": 30, "f_roll": 100, "p_pitch": 47,
          "i_pitch": 84, "d_pitch": 32, "f_pitch": 100, "p_yaw": 45, "i_yaw": 30, "d_yaw": 0,
          "f_yaw": 100, "dterm_lowpass_hz": 100, "dterm_lowpass2_hz": 0, "dterm_filter_type": 0,
          "dterm_lowpass_dyn_min_hz": 0, "pidsum_limit": 500, "pidsum_limit_yaw": 400}


def synthesise(seconds: float, rate: float, seed: int = 0):
    """Emulated log: a pandas DataFrame of the recording columns."""
    import pandas as pd
    from quadtune.firmware.betaflight import BF_SCALES, YAW_I_FACTOR
    from quadtune.model.geometry import allocation_matrix, get_layout, rotor_positions

    rng = np.random.default_rng(seed)
    n = int(seconds * rate)
    dt = 1.0 / rate
    t = np.arange(n) * dt
    lay = get_layout("betaflight_quad_x")
    alloc = allocation_matrix(rotor_positions(lay, 1.0), lay.spins, 1.0)
    data = {"t": t}
    throttle = 0.5 + 0.05 * np.sin(2 * np.pi * 0.2 * t)
    cmd = np.tile(throttle[:, None], (1, lay.n_motors))
    alpha = dt / (dt + 1 / (2 * np.pi * NATIVE["dterm_lowpass_hz"]))
    for row, (axis, gyro) in enumerate((("roll", "p"), ("pitch", "q"), ("yaw", "r")), start=1):
        b, tau, d = TRUTH[axis]
        kp = NATIVE[f"p_{axis}"] * BF_SCALES["p"]
        ki = NATIVE[f"i_{axis}"] * BF_SCALES["i"] * (YAW_I_FACTOR if axis == "yaw" else 1.0)
        kd = NATIVE[f"d_{axis}"] * BF_SCALES["d"]
        kf = NATIVE[f"f_{axis}"] * BF_SCALES["f"] / 100
        snaps = rng.uniform(100, 300, n // int(0.6 * rate) + 1) * rng.choice([-1, 0, 1], n // int(0.6 * rate) + 1)
        sp = np.repeat(snaps, int(0.6 * rate))[:n]
        sp = np.convolve(sp, np.ones(int(0.03 * rate)) / int(0.03 * rate), mode="same")
        dist = np.convolve(rng.normal(0, 400, n), np.ones(40) / 40, mode="same")
        nd = int(round(d / dt))
        w = m = integ = dfilt = prev_g = prev_sp = 0.0
        u_hist = np.zeros(nd + 1)
        g_log, terms, pid_out = np.zeros(n), np.zeros((n, 4)), np.zeros(n)
        for k in range(n):
            g_meas = w + rng.normal(0, 2.0)
            e = sp[k] - g_meas
            integ = float(np.clip(integ + ki * e * dt, -PID_SUM_SHARE, PID_SUM_SHARE))  # iterm_limit
            dfilt += alpha * ((g_meas - prev_g) / dt - dfilt)
            p_t, d_t, f_t = kp * e, -kd * dfilt, kf * (sp[k] - prev_sp) / dt
            # per-axis share of the motor range: the three axes together never clip a motor
            pidsum = float(np.clip(p_t + integ + d_t + f_t, -PID_SUM_SHARE, PID_SUM_SHARE))
            prev_g, prev_sp = g_meas, sp[k]
            u_hist = np.roll(u_hist, 1)
            u_hist[0] = pidsum / 1000.0
            m += dt / tau * (u_hist[nd] - m)
            w += dt * (b * m + dist[k])
            g_log[k] = g_meas
            terms[k] = (p_t, integ, d_t, f_t)
            pid_out[k] = pidsum
        data[gyro], data[f"{gyro}_sp"] = g_log, sp
        for j, x in enumerate("pidf"):
            data[f"term_{x}_{axis}"] = terms[:, j]
        a = alloc[row]
        cmd = cmd + np.outer(pid_out / 1000.0, np.sign(a))
    for i in range(lay.n_motors):
        data[f"cmd_{i + 1}"] = np.clip(cmd[:, i], 0.0, 1.0)
    data["rc_throttle"] = throttle
    return pd.DataFrame(data)


def write_log(folder: Path, seconds: float, rate: float) -> Path:
    """The synthetic log as a recording (CSV + sidecar) in ``folder``."""
    df = synthesise(seconds, rate)
    csv = folder / "synthetic_bf.csv"
    df.to_csv(csv, index=False)
    native = "\n".join(f"{k} = {v}" for k, v in NATIVE.items())
    (folder / "synthetic_bf.toml").write_text(
        f'[recording]\nsource = "betaflight_blackbox"\norigin = "benchmarks/log_tune.py"\n'
        f'log_rate_hz = {rate}\n\n[vehicle]\nlayout = "betaflight_quad_x"\n\n[fc]\n'
        f'firmware = "betaflight"\nloop_rate_hz = 8000.0\nfirmware_version = "Betaflight 4.3.0"'
        f'\n\n[fc.native]\n{native}\n', encoding="utf-8")
    return csv


def main(argv=None) -> int:
    """Synthesise, tune, print the stage times."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=60.0)
    ap.add_argument("--rate", type=float, default=2000.0)
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args(argv)
    from quadtune.app.commands import tune_log_to_folder

    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        csv = write_log(Path(tmp), args.seconds, args.rate)
        synth = time.perf_counter() - t0
        out = args.out or Path(tmp) / "out"
        t0 = time.perf_counter()
        result = tune_log_to_folder(csv, out).result
        total = time.perf_counter() - t0
    print(json.dumps({"seconds": args.seconds, "rate_hz": args.rate, "synthesis_s": synth,
                      "stages_s": result.stage_s, "total_s": total,
                      "rate_fit_iterations": {a: f.iterations
                                              for a, f in result.prepared.fit.axes.items()},
                      "under_30_s": total < 30.0, "verdict": result.verdict,
                      "reasons": list(result.reasons), "gains": result.gains}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
