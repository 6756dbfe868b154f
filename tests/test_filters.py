"""The firmware's filters in the loop: the phase each default filter costs at the crossover, as the
model runs it, against the firmware's own formula run at the firmware's own rate (written out
here sample by sample), and the margins of the loop with the filters against python-control
margins of an independent transfer-function build of that loop, per firmware."""

import math

import control
import numpy as np
import pytest

from quadtune.model import AXES, FCConfig, Gains, ModelOptions
from quadtune.model.filters import phase_at
from quadtune.tuning.firmware_check import structure_options
from quadtune.tuning.margins import hover_loop_margins
from quadtune.tuning.sensitivity import torque_effectiveness


# -- the firmwares' formulas, written out (not the package's code) -----------------------------

def _lowpass2p(fc, fs):
    """PX4 / ArduPilot ``LowPassFilter2p::set_cutoff_frequency`` (``ohm = tan(pi fc / fs)``),
    as ``(b, a)`` of its direct-form-II update."""
    ohm = math.tan(math.pi * fc / fs)
    c = 1 + 2 * math.cos(math.pi / 4) * ohm + ohm * ohm
    b0 = ohm * ohm / c
    return [b0, 2 * b0, b0], [1.0, 2 * (ohm * ohm - 1) / c, (1 - 2 * math.cos(math.pi / 4) * ohm + ohm * ohm) / c]


def _bf_biquad_lpf(fc, fs):
    """Betaflight ``biquadFilterInitLPF`` (``filter.c``: the cookbook low-pass, Q = 1/sqrt(2))."""
    w = 2 * math.pi * fc / fs
    sn, cs = math.sin(w), math.cos(w)
    alpha = sn / (2 / math.sqrt(2))
    a0 = 1 + alpha
    return [(1 - cs) / 2 / a0, (1 - cs) / a0, (1 - cs) / 2 / a0], [1.0, -2 * cs / a0, (1 - alpha) / a0]


def _bf_notch(f0, q, fs):
    """Betaflight ``biquadFilterInit`` with ``FILTER_NOTCH`` (the cookbook notch)."""
    w = 2 * math.pi * f0 / fs
    sn, cs = math.sin(w), math.cos(w)
    alpha = sn / (2 * q)
    a0 = 1 + alpha
    return [1 / a0, -2 * cs / a0, 1 / a0], [1.0, -2 * cs / a0, (1 - alpha) / a0]


def _run(x, stage, fs):
    """``x`` through one stage sample by sample, as the firmware runs it at ``fs`` [Hz]."""
    kind, fc = stage[0], stage[1]
    y = np.empty_like(x)
    if kind == "pt1":   # pt1FilterGain / AlphaFilter / calc_lowpass_alpha_dt
        k = (1 / fs) / (1 / fs + 1 / (2 * math.pi * fc))
        s = 0.0
        for n, v in enumerate(x):
            s += k * (v - s)
            y[n] = s
        return y
    b, a = {"px4": _lowpass2p, "ardupilot": _lowpass2p, "betaflight": _bf_biquad_lpf}[kind[1]](fc, fs) \
        if kind[0] == "biquad" else _bf_notch(fc, stage[2], fs)
    d1 = d2 = 0.0
    for n, v in enumerate(x):   # direct form II, as LowPassFilter2p::apply
        d0 = v - d1 * a[1] - d2 * a[2]
        y[n] = d0 * b[0] + d1 * b[1] + d2 * b[2]
        d2, d1 = d1, d0
    return y


def _measured_phase(stage, f_hz, fs):
    """Phase [deg] of a sine at ``f_hz`` after the stage: a lock-in over whole periods after the
    start-up transient."""
    n_per = int(round(fs / f_hz))
    t = np.arange(40 * n_per) / fs
    y = _run(np.sin(2 * math.pi * f_hz * t), stage, fs)[20 * n_per:]
    tt = t[20 * n_per:]
    i, q = np.mean(y * np.sin(2 * math.pi * f_hz * tt)), np.mean(y * np.cos(2 * math.pi * f_hz * tt))
    return math.degrees(math.atan2(q, i))


# Default filters, firmware, the rate the firmware runs them at [Hz], the model's stage.
# PX4 IMU_GYRO_CUTOFF 40 Hz (LowPassFilter2p at the gyro rate, 1 kHz here), IMU_DGYRO_CUTOFF 20 Hz
# (AlphaFilter, v1.15+); ArduPilot INS_GYRO_FILTER 20 Hz (LowPassFilter2p at the backend rate,
# 1 kHz), ATC_RAT_*_FLTD 20 Hz (PT1 at the 400 Hz loop); Betaflight 4.5 gyro_lpf1 250 Hz and
# gyro_lpf2 500 Hz PT1 at 8 kHz, three dynamic notches at 100 Hz with Q 3, D-term lpf1 75 Hz
# and lpf2 150 Hz PT1.
DEFAULTS = [
    ("px4 IMU_GYRO_CUTOFF", (("biquad", "px4"), 40.0), 1000.0, ("biquad", 40.0)),
    ("px4 IMU_DGYRO_CUTOFF", ("pt1", 20.0), 1000.0, ("pt1", 20.0)),
    ("ardupilot INS_GYRO_FILTER", (("biquad", "ardupilot"), 20.0), 1000.0, ("biquad", 20.0)),
    ("ardupilot ATC_RAT_RLL_FLTD", ("pt1", 20.0), 400.0, ("pt1", 20.0)),
    ("betaflight gyro_lpf1", ("pt1", 250.0), 8000.0, ("pt1", 250.0)),
    ("betaflight gyro_lpf2", ("pt1", 500.0), 8000.0, ("pt1", 500.0)),
    ("betaflight dyn_notch", (("notch", "betaflight"), 100.0, 3.0), 8000.0, ("notch", 100.0, 3.0)),
    ("betaflight dterm_lpf1", ("pt1", 75.0), 8000.0, ("pt1", 75.0)),
    ("betaflight dterm_lpf2", ("pt1", 150.0), 8000.0, ("pt1", 150.0)),
    ("betaflight biquad 100 Hz", (("biquad", "betaflight"), 100.0), 8000.0, ("biquad", 100.0)),
]


@pytest.mark.parametrize("name, firmware_stage, fs, model_stage", DEFAULTS, ids=[d[0] for d in DEFAULTS])
@pytest.mark.parametrize("model_hz", [500.0, 1000.0])
def test_phase_at_the_crossover_matches_the_firmware_formula(name, firmware_stage, fs, model_stage,
                                                             model_hz):
    """At 3, 5 and 10 Hz the stage as the model runs it (at the model's loop rate) lags as the
    firmware's own formula at the firmware's rate, within 0.3 deg (5 % for the larger lags)."""
    for f in (3.0, 5.0, 10.0):
        measured = _measured_phase(firmware_stage, f, fs)
        model = phase_at((model_stage,), f, 1.0 / model_hz)
        assert measured < 0 and model < 0          # a lag
        assert model == pytest.approx(measured, abs=max(0.3, 0.05 * abs(measured))), (name, f)


def test_the_issue_s_headline_lags():
    """A 20-40 Hz second-order filter costs 6-43 deg at a 3-10 Hz crossover; ArduPilot's 20 Hz
    default about 20 deg at 5 Hz (measured on LowPassFilter2p)."""
    ap = _measured_phase((("biquad", "ardupilot"), 20.0), 5.0, 1000.0)
    assert -22 < ap < -19
    lags = [-_measured_phase((("biquad", "px4"), fc), f, 1000.0) for fc in (20, 40) for f in (3, 10)]
    assert 5 < min(lags) and max(lags) < 45


# -- margins of the loop with the filters, against an independent python-control build -------

def _filter_tf(stages, dt):
    """The firmware's filters at the model's rate as python-control transfer functions (the
    formulas above; a notch as the PT1 at Q f0 the model runs)."""
    out = control.tf([1.0], [1.0], dt)
    for st in stages:
        kind, fc = st[0], st[1]
        if kind in ("biquad", "butterworth2"):
            b, a = _lowpass2p(fc, 1 / dt)
            out = out * control.tf(b, a, dt)
            continue
        cut = st[2] * fc if kind == "notch" else fc
        k = dt / (dt + 1 / (2 * math.pi * cut))
        out = out * control.tf([k, 0.0], [1.0, k - 1.0], dt)
    return out


def _independent_loop(p, g, fc, axis, gyro_stages, delay_steps):
    """``L(z)`` of one axis at hover opened at the plant input, built from transfer functions:
    motor lag (exact for the held command) behind the whole-step delay, torque to rate and rate
    to angle by the trapezoid (the model's RK4 step on this linear plant to ~1e-4), the gyro
    through the filters, angle P, rate PI (integrator updated after the output), D on the
    PT1-filtered measured rate."""
    dt = fc.dt
    i = AXES.index(axis)
    ax = getattr(g, axis)
    a = math.exp(-dt / p.tau_motor)
    ss = control.ss    # products of state spaces: no polynomial products to lose precision in
    motor = ss(control.tf([1 - a], [1.0, -a], dt)) * ss(control.tf([1.0], [1.0] + [0.0] * delay_steps, dt))
    trap = ss(control.tf([dt / 2, dt / 2], [1.0, -1.0], dt))
    inertia = p.inertia[i, i]
    p_rate = torque_effectiveness(p, fc)[i] / inertia * trap * motor
    p_angle = trap * p_rate
    gyro = ss(_filter_tf(gyro_stages, dt)) * p_rate
    pi = ss(control.tf([ax.rate_p, ax.rate_i * dt - ax.rate_p], [1.0, -1.0], dt))
    alpha = (2 * math.pi * ax.d_cutoff_hz * dt) / (2 * math.pi * ax.d_cutoff_hz * dt + 1)
    d = ss(control.tf([ax.rate_d * alpha / dt, -ax.rate_d * alpha / dt], [1.0, alpha - 1.0], dt))
    torque = pi * (-ax.angle_p * p_angle - gyro) + ax.rate_ff * (-ax.angle_p * p_angle) - d * gyro
    return -torque


@pytest.mark.filterwarnings("ignore::RuntimeWarning")
@pytest.mark.parametrize("firmware", ["px4@1.16", "ardupilot@4.5", "betaflight@4.5", "betaflight@4.2"])
def test_margins_with_the_firmware_filters_match_python_control(paper_vehicle, firmware):
    """Per firmware, the verdict's margins (the model's linearisation with the firmware's
    default filters) are python-control's margins of the independent build within 0.5 deg and
    1 %; the filters cost phase margin roughly by their lag at the crossover."""
    steps = 2
    fc = FCConfig.from_vehicle(paper_vehicle)
    p = paper_vehicle.physical_params().with_values(delay=steps * fc.dt, tau_motor=0.035)
    g = Gains.from_dict(paper_vehicle.fc["gains"])
    so = structure_options(firmware, paper_vehicle)
    so["d_term"] = "measurement"        # the independent build differentiates the measurement
    opts = ModelOptions(loop_rate_hz=fc.loop_rate_hz, translation=False, delay_steps=steps, **so)
    bare = hover_loop_margins(p, g, fc, ModelOptions(loop_rate_hz=fc.loop_rate_hz,
                                                     translation=False, delay_steps=steps))
    with_filters = hover_loop_margins(p, g, fc, opts)
    for axis in ("pitch", "yaw"):
        lt = _independent_loop(p, g, fc, axis, so["gyro_filters"], steps)
        # python-control's frequency response on a fine grid; the loops are conditionally
        # stable, the margin is read at the main (highest) gain crossover
        w = np.logspace(0, math.log10(0.95 * math.pi / fc.dt), 6000)
        resp = control.frequency_response(lt, w)
        mag, lv = np.ravel(resp.magnitude), np.ravel(resp.complex)
        k = np.nonzero((mag[:-1] >= 1) & (mag[1:] < 1))[0][-1]
        wgc, pm = w[k], 180.0 - abs(math.degrees(np.angle(lv[k])))
        m = with_filters[axis]
        assert m.phase_margin_deg == pytest.approx(pm, abs=0.5)
        assert m.crossover_hz == pytest.approx(wgc / (2 * math.pi), rel=0.01)
        assert m.stable
        lag = -phase_at(so["gyro_filters"], m.crossover_hz, fc.dt)
        loss = bare[axis].phase_margin_deg - m.phase_margin_deg
        assert loss > 0
        assert loss == pytest.approx(lag, abs=0.3 + 0.25 * lag)


@pytest.mark.parametrize("firmware", ["px4@1.16", "betaflight@4.5"])
def test_the_nlp_s_per_axis_loop_carries_the_filters(paper_vehicle, firmware):
    """The NLP's sensitivity bound sees the firmware's filters: its |1 + L| matches the exact
    linearisation with them (2e-3), and differs from the loop without them."""
    import casadi as ca

    from quadtune.tuning.margins import loop_response, loop_transfer
    from quadtune.tuning.sensitivity import axis_sensitivity

    fc = FCConfig.from_vehicle(paper_vehicle)
    p = paper_vehicle.physical_params().with_values(delay=0.0046, tau_motor=0.035)
    g = Gains.from_dict(paper_vehicle.fc["gains"])
    so = structure_options(firmware, paper_vehicle)
    dt = fc.dt
    w = np.logspace(math.log10(2 * math.pi * 0.3), math.log10(0.95 * math.pi / dt), 120)
    approx = np.sqrt(np.asarray(ca.evalf(axis_sensitivity(
        ca.DM(p.to_vector()), ca.DM(g.to_vector()), ca.DM(torque_effectiveness(p, fc)),
        ca.DM(np.cos(w * dt)), ca.DM(np.sin(w * dt)), dt, so["gyro_filters"]))).ravel())
    for i, axis in enumerate(("roll", "pitch")):
        opts = ModelOptions(translation=False, delay_steps=3, gyro_filters=so["gyro_filters"])
        exact = np.abs(1 + loop_response(loop_transfer(p, g, fc, axis, opts), w))
        bare = np.abs(1 + loop_response(loop_transfer(p, g, fc, axis, ModelOptions(
            translation=False, delay_steps=3)), w))
        assert np.max(np.abs(approx[i * 120:(i + 1) * 120] / exact - 1)) < 2e-3
        assert np.max(np.abs(bare / exact - 1)) > 1e-2


def test_a_log_s_gyro_filters_are_written_as_flown(paper_vehicle):
    """The file pins the gyro filter the model assumed: the firmware's default without more, a
    log's flown value (PX4, Betaflight logs), the vehicle's ``[fc.params]`` (ArduPilot)."""
    from dataclasses import replace

    from quadtune.firmware.base import parse_firmware
    from quadtune.firmware.propose import propose

    g = Gains.from_dict(paper_vehicle.fc["gains"])
    for firmware, name, default, flown in (("px4@1.15", "IMU_GYRO_CUTOFF", 40.0, 80.0),
                                           ("betaflight@4.5", "gyro_lpf2_static_hz", 500, 300),
                                           ("ardupilot@4.5", "INS_GYRO_FILTER", 20, 40)):
        adapter, _ = parse_firmware(firmware)
        assert propose(paper_vehicle, g, firmware).values()[name] == default
        if adapter.log is not None:
            given = adapter.log.vehicle_for_file(paper_vehicle, {name: flown, "p_roll": 40}, None)
        else:
            given = replace(paper_vehicle, fc={**paper_vehicle.fc, "params": {name: flown}})
        assert propose(given, g, firmware).values()[name] == flown
        assert flown in [st[1] for st in structure_options(firmware, given)["gyro_filters"]]
