"""The plant fitted through the controller as it flew (issue 22 item 2) recovers a known rate
plant from a closed loop simulated here, independently of the package: a PID loop at 2 kHz
with feed-forward smoothing the header does not describe, gyro noise and a prop-wash torque,
logged at 1 kHz."""

import math

import numpy as np
import pytest

from quadtune.identify.rate_closed import (FlownController, closed_loop_response,
                                           fit_closed_loop_plant, flown_controller,
                                           step_from_response)

TRUTH = {"b": 60000.0, "tau": 0.018, "d": 0.003}   # deg/s^2 per command, s, s
K_MIX = 1.0
GAINS = {"kp": 0.0012, "ki": 0.012, "kd": 0.000008, "kf": 0.00002}   # command per deg/s, deg, deg/s^2
LOOP_HZ, LOG_EVERY = 2000.0, 2
D_LPF_HZ, FF_LPF_HZ, RC_LPF_HZ = 100.0, 15.0, 30.0


def _pt1_alpha(fc, dt):
    return dt / (dt + 1.0 / (2 * math.pi * fc))


def _simulate(seconds=40.0, seed=3):
    """The loop sample by sample: stick snaps through RC smoothing, P on the error, I, D on the
    gyro through a PT1, F on the setpoint's derivative through its own PT1 (the firmware's
    smoothing), motor lag, delay, gyro noise, a band-limited disturbance torque."""
    rng = np.random.default_rng(seed)
    dt = 1.0 / LOOP_HZ
    n = int(seconds * LOOP_HZ)
    nd = int(round(TRUTH["d"] / dt))
    a_m = 1 - math.exp(-dt / TRUTH["tau"])
    # pilot: a new stick level every 0.2-0.8 s, +-400 deg/s, back to centre half of the time
    stick, t_next, level = np.zeros(n), 0, 0.0
    for i in range(n):
        if i >= t_next:
            level = 0.0 if rng.random() < 0.5 else rng.uniform(-400, 400)
            t_next = i + int(rng.uniform(0.2, 0.8) * LOOP_HZ)
        stick[i] = level
    dist = np.convolve(rng.normal(0, 1, n), np.ones(40) / 40, mode="same") * 0.04 * TRUTH["b"]
    a_rc, a_d, a_f = (_pt1_alpha(fc, dt) for fc in (RC_LPF_HZ, D_LPF_HZ, FF_LPF_HZ))
    r = y_true = m = integ = d_state = f_state = 0.0
    r_prev = d_prev = 0.0
    u_hist = np.zeros(nd + 1)
    out = {k: np.zeros(n) for k in ("gyro", "setpoint", "p", "i", "d", "f", "u")}
    for i in range(n):
        r += a_rc * (stick[i] - r)
        y = y_true + rng.normal(0, 2.0)                      # gyro noise [deg/s]
        e = r - y
        integ += GAINS["ki"] * e * dt
        d_state += a_d * (y - d_state)
        d_term = -GAINS["kd"] * (d_state - d_prev) / dt
        d_prev = d_state
        f_state += a_f * ((r - r_prev) / dt - f_state)
        r_prev = r
        f_term = GAINS["kf"] * f_state
        u = GAINS["kp"] * e + integ + d_term + f_term      # [PID sum / 1000] = axis command
        for k, v in (("gyro", y), ("setpoint", r), ("p", GAINS["kp"] * e), ("i", integ),
                     ("d", d_term), ("f", f_term), ("u", u)):
            out[k][i] = v
        u_hist = np.r_[u, u_hist[:-1]]
        m += a_m * (K_MIX * u_hist[-1] - m)
        y_true += (TRUTH["b"] * m + dist[i]) * dt
    # the log: every LOG_EVERY-th sample, terms in PID-sum units (x1000)
    log = {k: v[::LOG_EVERY] * (1000.0 if k in "pidfu" else 1.0) for k, v in out.items()}
    return log, LOOP_HZ / LOG_EVERY


@pytest.fixture(scope="module")
def flown():
    log, fs = _simulate()
    spans = [(0, log["gyro"].size)]
    ctl = flown_controller(log["gyro"], log["setpoint"],
                           {t: log[t] for t in ("p", "d", "f")}, spans, fs, GAINS["ki"] * 1000)
    return log, fs, spans, ctl


def test_the_flown_controller_is_read_from_its_logged_terms(flown):
    _, fs, _, ctl = flown
    f = ctl.f_hz
    # the fit's band; 1 Hz Welch bins leak below 4 Hz (the setpoint's spectrum falls as 1/f^2),
    # and above 30 Hz the log's decimation of the 2 kHz loop bends D's phase (15 deg at 40 Hz)
    at = (f >= 4) & (f <= 30)
    kp = GAINS["kp"] * 1000
    assert np.allclose(ctl.h_p[at].real, kp, rtol=0.02) and np.all(abs(ctl.h_p[at].imag) < 0.02 * kp)
    # F: kf s through the firmware's 15 Hz smoothing (which a header's kf alone does not say)
    s = 2j * np.pi * f[at]
    ff = GAINS["kf"] * 1000 * s / (1 + s / (2 * math.pi * FF_LPF_HZ))
    assert np.allclose(ctl.h_f[at], ff, rtol=0.1)
    # D on the gyro: minus kd s through its PT1 at 100 Hz
    dd = -GAINS["kd"] * 1000 * s / (1 + s / (2 * math.pi * D_LPF_HZ))
    assert np.allclose(ctl.h_d[at], dd, rtol=0.1)


def test_the_plant_fitted_through_the_flown_controller_is_the_true_one(flown):
    log, fs, spans, ctl = flown
    plant = fit_closed_loop_plant(ctl, log["gyro"], log["setpoint"], spans, k=K_MIX,
                                  b_start=20000.0).plant
    assert plant.b == pytest.approx(TRUTH["b"], rel=0.1)
    assert plant.tau + plant.d == pytest.approx(TRUTH["tau"] + TRUTH["d"], rel=0.15)
    # its closed loop is the log's: the step from the fitted T against the step of the loop
    # simulated with the true plant, around the same flown controller
    from quadtune.identify.rate_plant import RateAxisPlant

    true = RateAxisPlant(b=TRUTH["b"], tau=TRUTH["tau"], d=TRUTH["d"], k=K_MIX)
    t = np.arange(200) / fs
    y_fit = step_from_response(ctl.f_hz, closed_loop_response(ctl, plant), fs, t)
    y_true = step_from_response(ctl.f_hz, closed_loop_response(ctl, true), fs, t)
    assert np.max(np.abs(y_fit - y_true)) < 0.08


def test_the_header_controller_biases_the_plant(flown):
    """The same fit through the controller the header describes (F = kf s without the
    firmware's smoothing) moves the plant to make up for the feed-forward it assumes: the
    bias the flown controller removes."""
    log, fs, spans, ctl = flown
    s = 2j * np.pi * np.where(ctl.f_hz > 0, ctl.f_hz, 1e-9)
    header = FlownController(f_hz=ctl.f_hz, h_p=np.full(s.size, GAINS["kp"] * 1000, complex),
                             h_d=-GAINS["kd"] * 1000 * s / (1 + s / (2 * math.pi * D_LPF_HZ)),
                             h_f=GAINS["kf"] * 1000 * s, ki=ctl.ki, rate_hz=fs)
    biased = fit_closed_loop_plant(header, log["gyro"], log["setpoint"], spans, k=K_MIX,
                                   b_start=20000.0)
    good = fit_closed_loop_plant(ctl, log["gyro"], log["setpoint"], spans, k=K_MIX,
                                 b_start=20000.0)
    lag = TRUTH["tau"] + TRUTH["d"]

    def error(fitted):
        p = fitted.plant
        return max(abs(p.b / TRUTH["b"] - 1), abs((p.tau + p.d) / lag - 1))

    assert error(biased) > 2 * error(good) and error(biased) > 0.15
    assert biased.rms_residual > good.rms_residual
