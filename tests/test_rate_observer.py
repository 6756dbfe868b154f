"""The rate fit's disturbance observer, the yaw spin-up torque and the yaw spin sense.

The flights here are simulated by an independent implementation: per axis, on a 4 kHz grid, the
command delayed by whole fine steps, the motor lag by ``scipy.signal.lfilter`` (exact first-order
hold-free recursion), the angular acceleration ``(b - b_spin) m + b_spin u_d + disturbance``
integrated by the trapezoidal rule; the disturbance is a piecewise-constant torque (prop wash,
gusts: a new level every 50-300 ms). The log keeps every 8th sample (500 Hz) with white gyro
noise. The commands are doublets (stick snap and back) of random size and length.
"""

from __future__ import annotations

import math

import numpy as np
import pandas as pd
import pytest
from scipy.signal import lfilter

from quadtune.data.recording import Recording
from quadtune.identify.rate_loop import AXES, fit_rate_loop
from quadtune.identify.rate_validate import validate_rate_fit
from quadtune.model.geometry import allocation_matrix, get_layout, rotor_positions

LOG_HZ, SUB = 500.0, 8
FINE = 1.0 / (LOG_HZ * SUB)
TRUTH = {  # axis: b [deg/s^2], tau [s], d [s], b_spin [deg/s^2], disturbance rms [deg/s^2]
    "roll": (30000.0, 0.020, 0.004, 0.0, 600.0),
    "pitch": (25000.0, 0.025, 0.006, 0.0, 600.0),
    "yaw": (8000.0, 0.025, 0.004, 3000.0, 120.0),
}


def _doublets(n, rng, amplitude):
    u = np.zeros(n)
    k = 0
    while k < n:
        half = int(rng.uniform(0.03, 0.12) / FINE)
        gap = int(rng.uniform(0.05, 0.3) / FINE)
        a = rng.uniform(-1, 1) * amplitude
        u[k:k + half] = a
        u[k + half:k + 2 * half] = -a
        k += 2 * half + gap
    e = math.exp(-FINE / 0.005)                        # a pilot's stick is not a step
    return lfilter([1 - e], [1, -e], u)


def _disturbance(n, rng, rms, jumps):
    """Piecewise-constant torque (a new level every 50-300 ms) when ``jumps``, else white noise
    through two 80 ms low-passes (a drift slow against the 50 ms windows); ``rms`` [deg/s^2]."""
    if jumps:
        out = np.zeros(n)
        k = 0
        while k < n:
            length = int(rng.uniform(0.05, 0.3) / FINE)
            out[k:k + length] = rng.normal() * rms
            k += length
        return out
    e = math.exp(-FINE / 0.08)
    out = lfilter([1 - e], [1, -e], lfilter([1 - e], [1, -e], rng.normal(size=n)))
    return out * rms / np.std(out)


def _axis(b, tau, d, b_spin, dist_rms, n, rng, jumps):
    u = _doublets(n, rng, 0.08)
    steps = int(round(d / FINE))
    u_d = np.r_[np.zeros(steps), u[:n - steps]]
    e = math.exp(-FINE / tau)
    m = lfilter([0.0, 1 - e], [1, -e], u_d)            # m[k+1] = e m[k] + (1 - e) u_d[k]
    acc = (b - b_spin) * m + b_spin * u_d + _disturbance(n, rng, dist_rms, jumps)
    w = np.r_[0.0, np.cumsum(0.5 * (acc[1:] + acc[:-1]) * FINE)]
    return u, w


def flight(*, reversed_yaw=False, with_terms=True, duration=16.0, seed=3, jumps=False):
    """A 500 Hz log; ``reversed_yaw``: the props spin opposite to the layout (props out);
    ``jumps``: the disturbance torque jumps (else it drifts)."""
    rng = np.random.default_rng(seed)
    n = int(duration * LOG_HZ) * SUB
    u, w = {}, {}
    for axis in AXES:
        b, tau, d, b_spin, dist = TRUTH[axis]
        u_f, w_f = _axis(b, tau, d, b_spin, dist, n, rng, jumps)
        u[axis], w[axis] = u_f[::SUB], w_f[::SUB] + rng.normal(size=n // SUB) * 0.5
    lay = get_layout("betaflight_quad_x")
    alloc = allocation_matrix(rotor_positions(lay, 1.0), lay.spins, 1.0)
    t = np.arange(u["roll"].size) / LOG_HZ
    sign = {"roll": 1.0, "pitch": 1.0, "yaw": -1.0 if reversed_yaw else 1.0}
    cmd = 0.45 + sum(np.outer(sign[axis] * u[axis], np.sign(alloc[row]))
                     for row, axis in enumerate(AXES, start=1))
    data = {"t": t, "p": w["roll"], "q": w["pitch"], "r": w["yaw"]}
    data.update({f"cmd_{i + 1}": cmd[:, i] for i in range(4)})
    if with_terms:                                      # the FC's PID sum: the physical command
        data.update({f"term_p_{axis}": 1000.0 * u[axis] for axis in AXES})
    meta = {"recording": {"source": "generated", "origin": "tests/test_rate_observer.py"},
            "vehicle": {"layout": "betaflight_quad_x"}}
    return Recording(pd.DataFrame(data), meta, None)


@pytest.fixture(scope="module")
def log():
    return flight()


@pytest.fixture(scope="module")
def fits(log):
    return fit_rate_loop(log), fit_rate_loop(log, observer=False, spin_up=False)


def _acceleration_step(b, tau, d, b_spin, t):
    """Angular acceleration [deg/s^2] after a unit command step at t = 0 (closed form)."""
    after = t - d
    return np.where(after < 0, 0.0, b - (b - b_spin) * np.exp(-np.clip(after, 0, None) / tau))


@pytest.mark.slow
@pytest.mark.parametrize("axis", AXES)
def test_recovers_gain_lag_delay_under_disturbance_torques(fits, axis):
    b, tau, d, b_spin, _ = TRUTH[axis]
    fit = fits[0][axis]
    v = fit.values
    print(axis, {k: round(x, 5) for k, x in v.items()}, fit.fit_percent)
    assert fit.converged
    assert fit.b == pytest.approx(b, rel=0.06 if axis != "yaw" else 0.08)
    assert fit.d == pytest.approx(d, abs=0.002)
    # what the data determine: the acceleration's response to a command step over 0 .. 60 ms
    t = np.linspace(0.0, 0.06, 61)
    truth = _acceleration_step(b, tau, d, b_spin, t)
    got = _acceleration_step(fit.b, fit.tau, fit.d, v["b_spin"], t)
    assert np.sqrt(np.mean((got - truth) ** 2)) < 0.08 * b
    if axis == "yaw":
        assert "b_spin" in fit.free and 0 < v["b_spin"] < fit.b
    else:
        assert "b_spin" not in fit.free and v["b_spin"] == 0.0
        assert fit.lag == pytest.approx(tau + d, abs=0.004)
    assert 2 / LOG_HZ <= v["t_obs"] <= 1.0


@pytest.mark.slow
@pytest.mark.parametrize("axis", AXES)
def test_observer_predicts_better_than_the_bias_only_model(fits, axis):
    with_obs, without = fits[0][axis], fits[1][axis]
    assert with_obs.fit_percent > without.fit_percent + 1.0, (with_obs.fit_percent,
                                                              without.fit_percent)


@pytest.mark.slow
def test_credible_against_both_baselines(log, fits):
    verdicts = validate_rate_fit(log, fits[0])
    for axis, v in verdicts.items():
        assert v.credible, (axis, v.reason)
        assert v.model_percent > v.arx_percent


@pytest.mark.slow
def test_reversed_props_give_a_positive_yaw_gain():
    """Props out: the motor-derived yaw command has the opposite sign of the FC's PID sum; the
    fit follows the FC (b > 0, physical); without the PID terms the layout is trusted (b < 0)."""
    rec = flight(reversed_yaw=True, duration=8.0)
    assert fit_rate_loop(rec, axes=("yaw",))["yaw"].b > 0
    bare = flight(reversed_yaw=True, with_terms=False, duration=8.0)
    assert fit_rate_loop(bare, axes=("yaw",))["yaw"].b < 0


def test_interval_of_an_undetermined_parameter_is_wide_not_a_point(fits):
    """A free parameter whose standard error is NaN (singular Jacobian) gets an interval of
    100 % per sigma, so that a tuner cannot take it for an exact value."""
    import dataclasses

    from quadtune.identify.rate_validate import interval_of

    fit = fits[0]["roll"]
    nan = {**fit.stderr_robust, "b": float("nan"), "d": float("nan")}
    broken = dataclasses.replace(fit, stderr_robust=nan)
    iv = interval_of(broken)
    assert iv.b[0] == 0.0 and iv.b[1] >= 3 * fit.b - 1e-9
    assert iv.d[0] == 0.0 and iv.d[1] > fit.d
    ok = interval_of(fit)
    assert 0 < ok.b[0] < fit.b < ok.b[1] < 2 * fit.b
