"""Rate-loop identification (quadtune.identify.rate_loop): recovery, physics, real logs, bad input.

The synthetic flights come from an independent fine-step simulation (below): a 4 kHz flight
controller (PI + filtered D on a low-passed gyro, pilot setpoints) driving, per axis, a motor lag
and delay simulated on the 4 kHz grid, with the rate integrated by the trapezoidal rule; the log
keeps every 8th sample (500 Hz) with white gyro noise. The real logs are read from shared/data
(skipped when absent); nothing is written outside tmp_path.
"""

from __future__ import annotations

import importlib
import json
import math

import numpy as np
import pandas as pd
import pytest
from scipy.integrate import solve_ivp

from quadtune.model.errors import InputError
from quadtune.model.geometry import allocation_matrix, get_layout, rotor_positions
from conftest import shared_data
from quadtune.identify.rate_loop import AXES, PARAMETERS, axis_commands, fit_rate_loop, flying_spans
from quadtune.identify.rate_model import RateProblem, command_history
from quadtune.data.recording import Recording

TRUTH = {  # axis: b [deg/s^2 per unit command], tau [s], d [s], c [deg/s^2]
    "roll": (20000.0, 0.020, 0.006, 200.0),
    "pitch": (15000.0, 0.030, 0.004, -100.0),
    "yaw": (5000.0, 0.040, 0.008, 50.0),
}
LOG_HZ, SUB = 500.0, 8                       # log rate [Hz], FC steps per log sample
HOLD_DELAY = 0.5 / (LOG_HZ * SUB)             # [s], see test_recovers_known_parameters


# --------------------------------------------------------------------------------------------
# An independent closed-loop simulation
# --------------------------------------------------------------------------------------------

def _simulate_axis(b, tau, d, c, sp, h, noise, rng, disturbance=None):
    """One axis on the fine grid ``h``: returns (command, measured rate) per fine step;
    ``disturbance`` [deg/s^2] per fine step adds to the acceleration (default none)."""
    n = sp.size
    kp, ki, kd = 0.004, 0.02, 0.00004        # command per deg/s, per deg, per deg/s^2
    a_g = 1 - math.exp(-h * 2 * math.pi * 150.0)     # FC gyro low-pass 150 Hz
    a_d = 1 - math.exp(-h * 2 * math.pi * 80.0)      # D-term low-pass 80 Hz
    lag = math.exp(-h / tau)
    steps = int(round(d / h))
    queue = [0.0] * steps                    # commands on their way to the motors
    w = m = g_f = g_prev = d_f = integ = 0.0
    cmd, meas = np.zeros(n), np.zeros(n)
    noise_samples = rng.normal(size=n) * noise
    for k in range(n):
        gyro = w + noise_samples[k]
        g_f += a_g * (gyro - g_f)
        err = sp[k] - g_f
        integ += ki * err * h
        d_f += a_d * ((g_f - g_prev) / h - d_f)
        g_prev = g_f
        u = min(0.3, max(-0.3, kp * err - kd * d_f + integ))
        cmd[k], meas[k] = u, gyro
        queue.append(u)
        u_delayed = queue.pop(0)
        m_new = lag * m + (1 - lag) * u_delayed
        w += h * (b * 0.5 * (m + m_new) + c
                  + (disturbance[k] if disturbance is not None else 0.0))
        m = m_new
    return cmd, meas


def _setpoints(n, h, amplitude, rng):
    """Pilot-like rate setpoints [deg/s]: random steps every 0.15-0.5 s, smoothed (30 ms)."""
    sp = np.zeros(n)
    k = 0
    while k < n:
        length = int(rng.uniform(0.15, 0.5) / h)
        sp[k:k + length] = rng.uniform(-1, 1) * amplitude * (rng.random() < 0.7)
        k += length
    alpha = 1 - math.exp(-h / 0.03)
    out, acc = np.empty(n), 0.0
    for i, v in enumerate(sp):
        acc += alpha * (v - acc)
        out[i] = acc
    return out


def _drift(n, h, rms, rng):
    """A disturbance torque [deg/s^2] that drifts: white noise through two 80 ms low-passes."""
    x = rng.normal(size=n)
    alpha = 1 - math.exp(-h / 0.08)
    for _ in range(2):
        out, acc = np.empty(n), 0.0
        for i, v in enumerate(x):
            acc += alpha * (v - acc)
            out[i] = acc
        x = out
    return x * rms / np.std(x)


def synthetic_flight(truth=TRUTH, *, duration=14.0, noise=0.5, seed=0, layout="betaflight_quad_x",
                     idle_s=0.0, disturbance_rms=0.0):
    """A 500 Hz log of the simulated closed loop; ``idle_s`` of motors off at start and end;
    ``disturbance_rms`` [deg/s^2] of drifting disturbance torque per axis (prop wash, gusts)."""
    rng = np.random.default_rng(seed)
    h = 1.0 / (LOG_HZ * SUB)
    n = int(duration * LOG_HZ) * SUB
    amplitude = {"roll": 300.0, "pitch": 300.0, "yaw": 150.0}
    u_log, g_log = {}, {}
    for axis in AXES:
        b, tau, d, c = truth[axis]
        dist = _drift(n, h, disturbance_rms, rng) if disturbance_rms else None
        cmd, meas = _simulate_axis(b, tau, d, c, _setpoints(n, h, amplitude[axis], rng), h,
                                   noise, rng, dist)
        u_log[axis], g_log[axis] = cmd[::SUB], meas[::SUB]
    lay = get_layout(layout)
    alloc = allocation_matrix(rotor_positions(lay, 1.0), lay.spins, 1.0)
    t = np.arange(u_log["roll"].size) / LOG_HZ
    throttle = 0.4 + 0.05 * np.sin(2.0 * t)
    # a mixer: each motor gets throttle + sign(its allocation entry) * axis command
    cmd = throttle[:, None] + sum(np.outer(u_log[axis], np.sign(alloc[row]))
                                  for row, axis in enumerate(AXES, start=1))
    idle = (t < idle_s) | (t > t[-1] - idle_s)
    cmd[idle] = 0.0
    data = {"t": t, "p": g_log["roll"], "q": g_log["pitch"], "r": g_log["yaw"]}
    data.update({f"cmd_{i + 1}": cmd[:, i] for i in range(4)})
    meta = {"recording": {"source": "generated", "origin": "tests/test_rate_fit.py simulation"},
            "vehicle": {"layout": layout}}
    return Recording(pd.DataFrame(data), meta, None)


@pytest.fixture(scope="module")
def flight():
    return synthetic_flight()


@pytest.fixture(scope="module")
def fitted(flight):
    """The model without the disturbance observer (the constant bias ``c`` is then fitted) and
    without the yaw spin-up torque: the structure of the simulation."""
    return fit_rate_loop(flight, observer=False, spin_up=False)


# --------------------------------------------------------------------------------------------
# Recovery and physics on synthetic data
# --------------------------------------------------------------------------------------------

def test_the_axes_fitted_side_by_side_give_the_one_thread_answer(flight, fitted, monkeypatch):
    """The axes run on threads (default: the cores, $QUADTUNE_THREADS): each fit is its own,
    bit for bit the one of a single thread."""
    monkeypatch.setenv("QUADTUNE_THREADS", "1")
    alone = fit_rate_loop(flight, observer=False, spin_up=False)
    for axis in AXES:
        assert alone[axis].values == fitted[axis].values
        assert alone[axis].rms == fitted[axis].rms
        assert np.array_equal(alone.traces[axis].y, fitted.traces[axis].y, equal_nan=True)


@pytest.mark.parametrize("axis", AXES)
def test_recovers_known_parameters(fitted, axis):
    b, tau, d, c = TRUTH[axis]
    fit = fitted[axis]
    print(f"{axis}: b {fit.b:.5g} (truth {b:g}), tau {1e3 * fit.tau:.2f} ms ({1e3 * tau:g}), "
          f"d {1e3 * fit.d:.2f} ms ({1e3 * d:g}), c {fit.c:.4g} ({c:g}); fit "
          f"{fit.fit_percent:.2f} %, zero-order {fit.zero_order_percent:.2f} %")
    assert fit.converged
    assert fit.b == pytest.approx(b, rel=0.02)
    assert fit.tau == pytest.approx(tau, rel=0.04)
    # the FC holds each command for one fine step: to a model with the command linear between
    # log samples that looks like half a fine step more delay
    assert fit.d == pytest.approx(d + HOLD_DELAY, abs=0.0003)
    assert fit.c == pytest.approx(c, rel=0.05)
    assert fit.beats_zero_order and fit.fit_percent > 95.0
    for name in fit.free:
        assert 0 < fit.stderr[name] < math.inf and 0 < fit.stderr_robust[name] < math.inf
    assert not fit.warnings


def test_physics_signs_and_ranges_on_synthetic_flight(fitted):
    # the geometry's convention: a positive command accelerates the axis positive
    for axis in ("roll", "pitch"):
        assert fitted[axis].b > 0
    for fit in fitted.axes.values():
        assert 0.005 <= fit.tau <= 0.100
        assert 0.0 <= fit.d <= 0.030


@pytest.mark.slow
def test_observer_reduces_the_closed_loop_bias():
    """Closed loop with strong drifting disturbance torques (1500 deg/s^2 rms): the controller
    answers them, so a model without them fits b far low and pushes tau to its bound and the
    lag into d; the observer's b is nearer the truth and tau leaves the bound. Neither is
    unbiased (measured here: b at 30-40 % of the truth without, 65-80 % with the observer)."""
    rec = synthetic_flight(duration=10.0, disturbance_rms=1500.0, seed=2)
    with_obs = fit_rate_loop(rec, axes=("roll", "pitch"))
    without = fit_rate_loop(rec, axes=("roll", "pitch"), observer=False)
    for axis in ("roll", "pitch"):
        b, tau, d, _ = TRUTH[axis]
        print(axis, with_obs[axis].values, without[axis].values)
        assert abs(with_obs[axis].b - b) < 0.7 * abs(without[axis].b - b)
        assert with_obs[axis].b < 1.05 * b
        assert with_obs[axis].tau > 0.005                   # off its 1 ms bound
        assert abs(with_obs[axis].lag - (tau + d)) < 0.01


def test_fit_lowers_the_cost_from_the_start(flight):
    # with the solver stopped after one iteration the held-out fit is worse than at the optimum
    short = fit_rate_loop(flight, axes=("roll",), max_iter=1)
    full = fit_rate_loop(flight, axes=("roll",))
    assert full["roll"].fit_percent_train > short["roll"].fit_percent_train


def test_other_motor_numbering_is_data(flight):
    """The same flight mixed for PX4's numbering gives the same fit."""
    bf, px4 = get_layout("betaflight_quad_x"), get_layout("px4_quad_x")
    data = flight.data.copy()
    for i, (direction, spin) in enumerate(zip(px4.directions, px4.spins), start=1):
        j = next(k for k, (dd, s) in enumerate(zip(bf.directions, bf.spins), start=1)
                 if dd == direction and s == spin)
        data[f"cmd_{i}"] = flight.data[f"cmd_{j}"]
    px4_flight = Recording(data, {**flight.meta, "vehicle": {"layout": "px4_quad_x"}}, None)
    a = fit_rate_loop(flight, axes=("pitch",))
    b = fit_rate_loop(px4_flight, axes=("pitch",))
    assert b["pitch"].b == pytest.approx(a["pitch"].b, rel=1e-9)
    assert b.layout == "px4_quad_x"


@pytest.mark.parametrize("layout", ["betaflight_quad_x", "px4_quad_x", "paper"])
def test_axis_command_signs_follow_the_geometry(layout):
    lay = get_layout(layout)
    x = np.array([dx for dx, _ in lay.directions])
    y = np.array([dy for _, dy in lay.directions])
    spins = np.array(lay.spins, dtype=float)
    cases = {"roll": y < 0, "pitch": x > 0, "yaw": spins > 0}   # left, front, CCW motors harder
    for axis, harder in cases.items():
        cmd = np.where(harder, 0.6, 0.4)
        data = {"t": [0.0, 0.002], **{f"cmd_{i + 1}": [c, c] for i, c in enumerate(cmd)}}
        rec = Recording(pd.DataFrame(data), {"vehicle": {"layout": layout}}, None)
        u = axis_commands(rec)
        assert u[axis][0] == pytest.approx(0.1)          # the mixer's differential delta
        for other in set(AXES) - {axis}:
            assert u[other][0] == pytest.approx(0.0, abs=1e-12)


def test_flying_part_detected_and_trimmed():
    rec = synthetic_flight(duration=8.0, idle_s=1.0, seed=3)
    spans = flying_spans(rec, edge_s=0.5)
    assert len(spans) == 1
    t0, t1 = rec.t[spans[0][0]], rec.t[spans[0][1] - 1]
    assert t0 == pytest.approx(1.5, abs=0.01) and t1 == pytest.approx(rec.t[-1] - 1.5, abs=0.01)
    result = fit_rate_loop(rec, axes=("roll",))
    assert result.flying_s[0][0] == pytest.approx(1.5, abs=0.01)
    assert result.flying_s[0][0] < result.split_s < result.flying_s[0][1]


def test_discretisation_agrees_with_an_ode_solver():
    """The sampled model against solve_ivp of the continuous one (command linear between
    samples, delayed by a fractional number of periods)."""
    rng = np.random.default_rng(1)
    dt, n, n_buf = 0.002, 300, 17
    u = np.cumsum(rng.normal(size=n + 5)) * 0.01
    t_u = np.arange(u.size) * dt
    problem = RateProblem(n, n_buf)
    data = problem.data(command_history(u, 0, n, n_buf), np.zeros(n + 1), np.zeros(n), np.ones(n),
                        dt, obs=False)
    for b, tau, d, a, c, k in [(2e4, 0.02, 0.0073, 3.0, 50.0, 0.0),
                               (1e4, 0.03, 0.0, 5.0, -20.0, 3e3),
                               (8e3, 0.015, 0.006, 0.0, 0.0, -2e3)]:
        def rhs(t, x):
            u_d = np.interp(t - d, t_u, u, left=u[0])
            return [(b - k) * x[1] + k * u_d - a * x[0] + c, (u_d - x[1]) / tau]

        ref = solve_ivp(rhs, (0, n * dt), [0.0, u[0]], t_eval=t_u[1:n + 1], max_step=dt / 10,
                        rtol=1e-10, atol=1e-10).y[0]
        y = problem.predict([b, tau, d, a, c, 1.0, k], np.ones(len(PARAMETERS)),
                            [0.0, u[0], 0.0, 0.0], data)
        assert np.max(np.abs(y - ref)) < 1e-6 * np.max(np.abs(ref)) + 1e-4


def test_the_fitted_columns_of_the_jacobian_are_the_full_ones_and_finite_differences():
    """The Gauss-Newton step asks only the free parameters' columns (fewer forward directions):
    the same numbers as the full Jacobian's, and central differences of the residual."""
    rng = np.random.default_rng(2)
    dt, n, n_buf = 0.002, 400, 9
    u = np.cumsum(rng.normal(size=n + 5)) * 0.01
    g = np.cumsum(rng.normal(size=n + 1))
    reset = (np.arange(n) % 50 == 0).astype(float)
    problem = RateProblem(n, n_buf)
    data = problem.data(command_history(u, 0, n, n_buf), g, reset, np.ones(n), dt)
    theta = np.array([2e4, 0.02, 0.005, 1.0, 10.0, 0.03, 500.0])
    scale, x0 = np.ones(len(PARAMETERS)), [g[0], u[0], 0.0, 0.0]
    r_all, jac_all = problem.residual_jacobian(theta, scale, x0, data)
    cols = [PARAMETERS.index(p) for p in ("t_obs", "b", "d")]
    r_sel, jac_sel = problem.residual_jacobian(theta, scale, x0, data, columns=cols)
    np.testing.assert_array_equal(r_sel, r_all)
    np.testing.assert_allclose(jac_sel, jac_all[:, cols], rtol=1e-12, atol=1e-12 * np.abs(jac_all).max())
    for j, i in enumerate(cols):
        h = 1e-6 * abs(theta[i])
        up, down = theta.copy(), theta.copy()
        up[i] += h
        down[i] -= h
        fd = (problem.residual(up, scale, x0, data) - problem.residual(down, scale, x0, data)) / (2 * h)
        np.testing.assert_allclose(jac_sel[:, j], fd, rtol=1e-4, atol=1e-6 * np.abs(fd).max())


def test_result_object(fitted, tmp_path):
    summary = fitted.to_dict()
    json.dumps(summary)                                   # JSON-ready
    assert set(summary["axes"]) == set(AXES)
    assert summary["axes"]["roll"]["parameters"]["b"]["unit"] == "deg/s^2 per unit command"
    table = fitted.to_pandas()
    assert list(table.index) == list(AXES)
    for column in ("b", "b_stderr", "tau", "tau_stderr", "d", "d_stderr", "lag", "fit_percent",
                   "zero_order_percent"):
        assert column in table.columns
    assert table.loc["pitch", "b"] == fitted["pitch"].b
    assert fitted["roll"].lag == pytest.approx(fitted["roll"].tau + fitted["roll"].d)
    png = fitted.plot(tmp_path / "rate_fit.png")
    assert (tmp_path / "rate_fit.png").stat().st_size > 10_000 and png is not None


def test_fixed_parameter_is_held(flight):
    result = fit_rate_loop(flight, axes=("roll",), fixed={"tau": 0.02})
    fit = result["roll"]
    assert fit.tau == 0.02 and "tau" not in fit.free and math.isnan(fit.stderr["tau"])
    assert fit.d == pytest.approx(TRUTH["roll"][2] + HOLD_DELAY, abs=0.0003)


# --------------------------------------------------------------------------------------------
# Real Betaflight logs
# --------------------------------------------------------------------------------------------

REAL_LOGS = ["btfl_002.bbl", "LOG00037.BFL"]


@pytest.fixture(scope="module")
def real_logs():
    """The real logs' first sessions and their fits (roll and pitch), each log read from
    shared/data and fitted once per test module: ``get(name) -> (recording, fit)``."""
    cache: dict = {}

    def get(name):
        if name not in cache:
            path = shared_data() / "betaflight_blackbox" / name
            if not path.is_file():
                pytest.skip(f"shared data not available: {path}")
            try:
                importlib.import_module("orangebox")
            except ImportError:
                pytest.skip("orangebox is needed for Betaflight blackbox logs")
            from quadtune.data.importers import read_blackbox

            rec = read_blackbox(path)[0]
            cache[name] = rec, fit_rate_loop(rec, axes=("roll", "pitch"))
        return cache[name]

    return get


@pytest.mark.slow
@pytest.mark.parametrize("name", REAL_LOGS)
def test_real_log_beats_zero_order_prediction(real_logs, name):
    _, result = real_logs(name)
    print(f"\n{name} ({result.log_rate_hz:.0f} Hz, flying {result.flying_s}, held out from "
          f"{result.split_s:.1f} s, {result.wall_time_s:.1f} s):")
    print(result.to_pandas()[["b", "b_stderr", "tau", "d", "lag", "c", "fit_percent",
                              "zero_order_percent"]].to_string())
    for axis in ("roll", "pitch"):
        fit = result[axis]
        assert fit.fit_percent > fit.zero_order_percent, (axis, fit.fit_percent,
                                                         fit.zero_order_percent)


@pytest.mark.slow
@pytest.mark.parametrize("name", REAL_LOGS)
def test_real_log_physics(real_logs, name):
    _, result = real_logs(name)
    for axis in ("roll", "pitch"):
        fit = result[axis]
        assert fit.b > 0, f"{axis}: a positive command must accelerate the axis positive"
        assert 0.0 <= fit.d <= 0.030
        assert 0.005 <= fit.lag <= 0.100         # tau + d: what closed-loop data determine


@pytest.mark.slow
@pytest.mark.parametrize("name", REAL_LOGS)
def test_real_log_motor_lag_in_physical_range_where_credible(real_logs, name):
    """Where the model beats both baselines (rate_validate), the motor lag is a motor's: off
    its 1 ms bound, the failure of the model without the disturbance observer (tau on the
    bound, the lag in d). An axis the log does not excite (btfl_002 pitch) is refused instead."""
    from quadtune.identify.rate_validate import validate_rate_fit

    rec, result = real_logs(name)
    verdicts = validate_rate_fit(rec, result)
    credible = [axis for axis in ("roll", "pitch") if verdicts[axis].credible]
    assert credible, f"{name}: no credible axis"
    for axis in credible:
        assert 0.005 <= result[axis].tau <= 0.100, (axis, result[axis].tau)


# --------------------------------------------------------------------------------------------
# Bad input
# --------------------------------------------------------------------------------------------

def _with(flight, tmp_path, drop=(), **meta):
    data = flight.data.drop(columns=list(drop))
    return Recording(data, {**flight.meta, **meta}, tmp_path / "flight.csv")


def test_missing_gyro_column_names_file_and_column(flight, tmp_path):
    with pytest.raises(InputError) as err:
        fit_rate_loop(_with(flight, tmp_path, drop=["q"]))
    assert err.value.field == "q" and "flight.csv" in str(err.value)


def test_missing_gyro_is_fine_for_axes_not_fitted(flight, tmp_path):
    result = fit_rate_loop(_with(flight, tmp_path, drop=["r"]), axes=("roll",))
    assert list(result.axes) == ["roll"]


def test_missing_motor_column(flight, tmp_path):
    with pytest.raises(InputError) as err:
        fit_rate_loop(_with(flight, tmp_path, drop=["cmd_3"]))
    assert err.value.field == "cmd_3" and "flight.csv" in str(err.value)


def test_no_flying_part(flight, tmp_path):
    rec = _with(flight, tmp_path)
    data = rec.data.copy()
    for i in range(1, 5):
        data[f"cmd_{i}"] = 0.0
    with pytest.raises(InputError, match="no flying part") as err:
        fit_rate_loop(Recording(data, rec.meta, rec.path))
    assert "cmd_1" in err.value.field and "flight.csv" in str(err.value)


def test_no_layout(flight, tmp_path):
    rec = _with(flight, tmp_path)
    meta = {k: v for k, v in rec.meta.items() if k != "vehicle"}
    with pytest.raises(InputError) as err:
        fit_rate_loop(Recording(rec.data, meta, rec.path))
    assert err.value.field == "vehicle.layout"


def test_log_too_slow(flight, tmp_path):
    slow = Recording(flight.data.iloc[::25].reset_index(drop=True), flight.meta,
                     tmp_path / "slow.csv")                     # 20 Hz
    with pytest.raises(InputError, match="100 Hz") as err:
        fit_rate_loop(slow)
    assert err.value.field == "t"


def test_importer_origin_names_the_file_without_a_path(flight):
    data = flight.data.drop(columns=["p"])
    rec = Recording(data, {**flight.meta, "recording": {"origin": "LOG00037.BFL, session 1"}})
    with pytest.raises(InputError, match="LOG00037.BFL"):
        fit_rate_loop(rec)


@pytest.mark.parametrize("kwargs, field", [
    ({"axes": ("roll", "roll")}, "axes"),
    ({"axes": ("heave",)}, "axes"),
    ({"fit_fraction": 1.0}, "fit_fraction"),
    ({"horizon_s": 0.0}, "horizon_s"),
    ({"horizon_s": 0.002}, "horizon_s"),
    ({"max_delay_s": -0.01}, "max_delay_s"),
    ({"fixed": {"k": 1.0}}, "fixed"),
    ({"fixed": {"tau": 5.0}}, "fixed.tau"),
    ({"fixed": {"b": 1.0, "tau": 0.02, "d": 0.0}}, "fixed"),
])
def test_bad_settings(flight, kwargs, field):
    with pytest.raises(InputError) as err:
        fit_rate_loop(flight, **kwargs)
    assert err.value.field == field


def test_unknown_keyword_is_a_type_error(flight):
    with pytest.raises(TypeError):
        fit_rate_loop(flight, horizon=0.05)


@pytest.mark.parametrize("name, rate_hz, match, field", [
    ("sample.ulg", 250.0, "no flying part", "cmd_1,cmd_2,cmd_3,cmd_4"),   # never armed
    ("f450_robologs.ulg", None, "100 Hz", "t"),                            # 20 Hz log
])
def test_px4_logs_without_usable_flight_raise_input_errors(name, rate_hz, match, field):
    path = shared_data() / "px4_ulog" / name
    if not path.is_file():
        pytest.skip(f"shared data not available: {path}")
    from quadtune.data.importers import read_ulog

    rec = read_ulog(path, rate_hz=rate_hz)
    with pytest.raises(InputError, match=match) as err:
        fit_rate_loop(rec)
    assert err.value.field == field and name in str(err.value)
