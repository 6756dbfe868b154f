"""Closed-loop rollout speed: CasADi (plain, compiled) against scipy solve_ivp with a ZOH controller.

4 s at 500 Hz (2000 FC periods) of the paper's quad, pitch step 12 deg with roll 5 deg and yaw
3 deg (all three axes active). Prints JSON: median wall and process-CPU times [ms], ratios
against the solve_ivp baseline measured in the same run, the largest difference between the
variants [deg] (measured in rounds of one solve_ivp run and ``--repeats`` runs of each
variant, so that all see the same load; DM in and out, as CasADi calls it, and numpy in and out: through DM
conversions, or ``ClosedLoop.rollout_numpy`` without them), and the arithmetic operations per step (the public step; the per-step part the
rollouts run, with the work on parameters, gains and FC settings done once per rollout). The
compiled rollout is one C loop over that part (``quadtune.model.c_rollout``).

    python benchmarks/rollout.py [--repeats N]
"""

from __future__ import annotations

import argparse
import json
import math
import platform
import statistics
import sys
import time
from pathlib import Path

import casadi as ca
import numpy as np
from scipy.integrate import solve_ivp

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from quadtune.model import ClosedLoop, FCConfig, Gains, ModelOptions, load_vehicle  # noqa: E402
from quadtune.model.compile import compiler_available  # noqa: E402

VEHICLE = Path(__file__).resolve().parents[1] / "datasets" / "vehicles" / "paper_x.toml"


def scenario(n=2000):
    v = load_vehicle(VEHICLE)
    p = v.physical_params()
    g = Gains.from_dict(v.fc["gains"])
    fc = FCConfig.from_vehicle(v)
    sp = np.zeros((n, 4))
    sp[:, 3] = p.mass * p.g
    sp[250:, :3] = np.radians([5.0, 12.0, 3.0])
    return p, g, fc, sp


def solve_ivp_rollout(p, g, fc, sp, method="RK45"):
    """What a user writes without quadtune: a numpy FC at 500 Hz, scipy integrating the plant."""
    dt = fc.dt
    inertia = np.diag(p.inertia)
    rx, ry, spins = p.rotor_xy[:, 0], p.rotor_xy[:, 1], p.spins
    mixer = fc.mixer
    gains = g.to_vector().reshape(3, 6)
    k_ang, k_p, k_i, k_d, f_c, k_ff = gains.T
    omega_c = 2 * math.pi * f_c * dt
    alpha = omega_c / (omega_c + 1)

    def rhs(_t, x, target):
        phi, theta, psi = x[6:9]
        rates = x[9:12]
        thrust = x[12:16]
        u = thrust.sum()
        tau = np.array([-(ry @ thrust), rx @ thrust, p.c_m * (spins @ thrust)])
        hz = -p.j_rotor * (spins @ np.sqrt(np.maximum(thrust, 0) / p.k_thrust + 1e-9))
        r3 = np.array([math.cos(psi) * math.sin(theta) * math.cos(phi) + math.sin(psi) * math.sin(phi),
                       math.sin(psi) * math.sin(theta) * math.cos(phi) - math.cos(psi) * math.sin(phi),
                       math.cos(theta) * math.cos(phi)])
        acc = np.array([0, 0, p.g]) - u / p.mass * r3
        fd, td, sd = rates
        ix, iy, iz = inertia
        rdot = np.array([(td * sd * (iy - iz) - td * hz + tau[0]) / ix,
                         (fd * sd * (iz - ix) + fd * hz + tau[1]) / iy,
                         (td * fd * (ix - iy) + tau[2]) / iz])
        return np.concatenate([x[3:6], acc, rates, rdot, (target - thrust) / p.tau_motor])

    x = np.zeros(16)
    x[12:16] = p.hover_thrust()
    integ, lpf = np.zeros(3), np.zeros(3)
    out = np.empty((sp.shape[0], 3))
    rate_max, i_lim = np.array(fc.rate_max), np.array(fc.i_limit)
    for k in range(sp.shape[0]):
        out[k] = x[6:9]
        err = sp[k, :3] - x[6:9]
        err[2] = (err[2] + math.pi) % (2 * math.pi) - math.pi
        rate_sp = np.clip(k_ang * err, -rate_max, rate_max)
        rates = x[9:12]
        lpf_new = lpf + alpha * (rates - lpf)
        torque = k_p * (rate_sp - rates) + integ + k_ff * rate_sp - k_d * (lpf_new - lpf) / dt
        integ = np.clip(integ + k_i * (rate_sp - rates) * dt, -i_lim, i_lim)
        lpf = lpf_new
        d = mixer[:, 1:] @ torque
        span = d.max() - d.min()
        d *= min(1.0, (fc.thrust_max - fc.thrust_min) / max(span, 1e-12))
        lo = np.max((fc.thrust_min - d) / mixer[:, 0])
        hi = np.min((fc.thrust_max - d) / mixer[:, 0])
        target = np.clip(d + mixer[:, 0] * min(max(sp[k, 3], lo), hi), fc.thrust_min, fc.thrust_max)
        target = np.clip(p.thrust_min + (target - fc.thrust_min) / (fc.thrust_max - fc.thrust_min)
                         * (p.thrust_max - p.thrust_min), p.thrust_min, p.thrust_max)
        sol = solve_ivp(rhs, (0, dt), x, method=method, args=(target,), rtol=1e-8, atol=1e-10)
        x = sol.y[:, -1]
    return out


def timed(fn):
    """Wall and process-CPU time of ``fn()`` [s] (CPU time is not inflated by other processes
    holding the cores; wall time is what a caller waits)."""
    t0, c0 = time.perf_counter(), time.process_time()
    fn()
    return time.perf_counter() - t0, time.process_time() - c0


def step_ops(f):
    """Arithmetic operations of an SX function (inputs, outputs and constants not counted)."""
    skip = (ca.OP_INPUT, ca.OP_OUTPUT, ca.OP_CONST)
    return sum(1 for k in range(f.n_instructions()) if f.instruction_id(k) not in skip)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=20, help="runs of each variant per round")
    ap.add_argument("--baseline-repeats", type=int, default=3,
                    help="rounds (one solve_ivp run each)")
    args = ap.parse_args(argv)
    p, g, fc, sp = scenario()
    n = sp.shape[0]
    result = {"benchmark": "closed_loop_rollout", "steps": n, "loop_rate_hz": fc.loop_rate_hz,
              "duration_s": n * fc.dt, "machine": platform.machine(), "python": platform.python_version(),
              "casadi": ca.__version__, "compiler": compiler_available(), "median_ms": {},
              "max_diff_deg": {}}

    result["median_cpu_ms"] = {}
    result["ops_per_step"] = {}
    ref = solve_ivp_rollout(p, g, fc, sp)
    base = "solve_ivp_rk45"
    calls = {base: lambda: solve_ivp_rollout(p, g, fc, sp)}
    variants = {}
    for label, opts, compiled in [
            ("casadi_plain", ModelOptions(), False),
            ("casadi_compiled", ModelOptions(), True),
            ("casadi_compiled_attitude_only", ModelOptions(translation=False), True),
            ("casadi_compiled_newton_euler", ModelOptions(rotational="newton_euler"), True)]:
        loop = ClosedLoop(opts)
        f = loop.rollout(n, compiled=compiled)
        x0 = loop.initial_state(p)
        call_args = [ca.DM(a) for a in (x0, sp.T, p.to_vector(), g.to_vector(), fc.to_vector())]
        calls[label] = lambda f=f, a=call_args: f(*a)
        # the public step and the per-step part the rollouts run (held inputs' work done once)
        result["ops_per_step"][label] = {"step": step_ops(loop.step),
                                         "rollout_core": step_ops(loop.held_split()[1])}
    # numpy in and out, as checks and simulations call it: through DM conversions, or without
    loop = ClosedLoop(ModelOptions())
    np_args = (loop.initial_state(p), sp.T, p.to_vector(), g.to_vector(), fc.to_vector())
    f, fn = loop.rollout(n, compiled=True), loop.rollout_numpy(n)
    calls["casadi_compiled_numpy_via_dm"] = lambda: [np.asarray(v) for v in f(*np_args)]
    calls["casadi_compiled_rollout_numpy"] = lambda: fn(*np_args)
    for label, call in calls.items():
        if label != base:  # warm up (and compile); the angles for the comparison
            variants[label] = np.degrees(np.asarray(call()[1])[:3].T)
    # rounds of one baseline run and `repeats` runs of each variant: all see the same load
    times = {label: [] for label in calls}
    for _ in range(args.baseline_repeats):
        times[base].append(timed(calls[base]))
        for label, call in calls.items():
            if label != base:
                times[label] += [timed(call) for _ in range(args.repeats)]
    for label, ts in times.items():
        result["median_ms"][label] = 1e3 * statistics.median(t[0] for t in ts)
        result["median_cpu_ms"][label] = 1e3 * statistics.median(t[1] for t in ts)
    for label, angles in variants.items():
        result["max_diff_deg"][f"{label}_vs_solve_ivp"] = float(np.abs(angles - np.degrees(ref)).max())
    for key, times in (("speedup_vs_solve_ivp", result["median_ms"]),
                       ("speedup_vs_solve_ivp_cpu", result["median_cpu_ms"])):
        result[key] = {k: times[base] / v for k, v in times.items() if k != base}
    comp = result["median_ms"]["casadi_compiled"]
    ratio = min(result[k]["casadi_compiled"] for k in ("speedup_vs_solve_ivp",
                                                       "speedup_vs_solve_ivp_cpu"))
    result["targets"] = {"compiled_speedup_at_least_1000x": ratio >= 1000,  # wall and CPU
                         "compiled_under_1ms": comp < 1.0}
    print(json.dumps(result, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
