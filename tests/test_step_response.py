"""Measured step response (quadtune.analysis.step_response) against known rate loops.

The loops are simulated here with scipy (``cont2discrete`` + ``lfilter``), independently of the
estimator, and driven as a pilot drives a quad: stick snaps to a rate held 0.15-1.2 s, centred
stick for 40 % of the holds, the RC smoothing of a PT1 at 30 Hz; the gyro carries white noise and
a motor-noise tone. The estimator returns the loop's response to a setpoint step smoothed by its
band limit (a PT2, -3 dB at 25 Hz), so the truth is the simulated loop's unit step through that
filter, written here as two PT1 recursions.

Tolerances, from the worst of 4 seeds x 500/1000/4000 Hz x 4 loops (max error 0.015, rise 2 ms,
overshoot 1.3 points, final 0.01): max error of the curve 0.05, rise time 3 ms, overshoot
3 points, final value 0.03.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from scipy.signal import butter, cont2discrete, csd, lfilter, welch

from conftest import ROOT, shared_data
from quadtune.analysis.defaults import SETTLE_BAND
from quadtune.analysis.step_response import (band_limit_coefficients, band_limit_response,
                                             measured_step_response, step_metrics)

CUTOFF = 25.0
MAX_ERROR, RISE_TOL_S, OVERSHOOT_TOL, FINAL_TOL = 0.05, 0.003, 3.0, 0.03


def pilot_setpoint(fs, seconds, rng, amp=400.0, zero_share=0.4):
    """Stick snaps to uniform rates in +-amp [deg/s], held 0.15-1.2 s, smoothed by a 30 Hz PT1."""
    holds, n = [], int(seconds * fs)
    while sum(h.size for h in holds) < n:
        level = 0.0 if rng.random() < zero_share else rng.uniform(-amp, amp)
        holds.append(np.full(int(rng.uniform(0.15, 1.2) * fs), level))
    k = 1.0 / (1.0 + fs / (2 * math.pi * 30.0))
    return lfilter([k], [1.0, k - 1.0], np.concatenate(holds)[:n])


def loop(name, fs):
    """``(b, a)`` of a known rate loop setpoint -> gyro at ``fs``."""
    ts = 1.0 / fs
    if name == "identity":
        return np.array([1.0]), np.array([1.0])
    if name == "lag_20ms":
        b, a, _ = cont2discrete(([1.0], [0.02, 1.0]), ts, method="zoh")
        return b.ravel(), a
    if name == "second_order_20pct":
        zeta = -math.log(0.2) / math.sqrt(math.pi ** 2 + math.log(0.2) ** 2)
        wn = 2 * math.pi * 12.0
        b, a, _ = cont2discrete(([wn * wn], [1.0, 2 * zeta * wn, wn * wn]), ts, method="zoh")
        return b.ravel(), a
    if name == "delay_5ms":
        return np.r_[np.zeros(int(round(0.005 * fs))), 1.0], np.array([1.0])
    raise ValueError(name)


def band_limited(y, fs):
    """``y`` through two PT1 stages at 25 Hz / sqrt(2^(1/2) - 1) (Betaflight's PT2 at 25 Hz)."""
    k = 1.0 / (1.0 + fs / (2 * math.pi * CUTOFF / math.sqrt(math.sqrt(2.0) - 1.0)))
    for _ in range(2):
        y = lfilter([k], [1.0, k - 1.0], y)
    return y


def gyro_of(sp, b, a, fs, rng, noise=3.0, motor=20.0):
    t = np.arange(sp.size) / fs
    tone = motor * np.sin(2 * math.pi * (180.0 + 30.0 * np.sin(0.3 * t)) * t) if fs > 500 else 0.0
    return lfilter(b, a, sp) + rng.normal(0.0, noise, sp.size) + tone


def wander(rng, n, fs, rms, hz=5.0):
    """Gyro motion the setpoint did not ask for (wind, prop wash): low-passed noise [deg/s]."""
    w = lfilter(*butter(2, hz, fs=fs), rng.normal(0.0, 1.0, n))
    return w * rms / w.std()


LOOPS = ["identity", "lag_20ms", "second_order_20pct", "delay_5ms"]


@pytest.mark.parametrize("name", LOOPS)
@pytest.mark.parametrize("fs", [1000.0, 4000.0])
def test_known_loops_are_recovered(name, fs):
    rng = np.random.default_rng(7)
    sp = pilot_setpoint(fs, 60, rng)
    b, a = loop(name, fs)
    r = measured_step_response(sp, gyro_of(sp, b, a, fs, rng), fs, axis="roll")
    assert r is not None and r.windows > 80 and r.data_share > 0.95
    truth = band_limited(lfilter(b, a, np.ones(r.t.size)), fs)
    want = step_metrics(r.t, truth, settle_band=SETTLE_BAND)
    assert np.max(np.abs(r.mean - truth)) < MAX_ERROR
    assert abs(r.metrics.final - 1.0) < FINAL_TOL            # not 0.5 (the zero-phase cut's)
    assert abs(r.metrics.rise_time_s - want.rise_time_s) < RISE_TOL_S
    assert abs(r.metrics.overshoot_pct - want.overshoot_pct) < OVERSHOOT_TOL
    assert abs(r.before_step) < 0.03                          # a causal loop does not lead


def test_the_second_order_loop_has_20_percent_overshoot_before_the_band_limit():
    fs = 1000.0
    t = np.arange(500) / fs
    raw = step_metrics(t, lfilter(*loop("second_order_20pct", fs), np.ones(t.size)),
                       settle_band=SETTLE_BAND)
    assert raw.overshoot_pct == pytest.approx(20.0, abs=0.5)


def test_the_steady_state_gain_is_measured_not_normalised():
    fs = 1000.0
    rng = np.random.default_rng(3)
    sp = pilot_setpoint(fs, 60, rng)
    b, a = loop("lag_20ms", fs)
    r = measured_step_response(sp, gyro_of(sp, 0.7 * b, a, fs, rng), fs)
    assert r.metrics.final == pytest.approx(0.7, abs=FINAL_TOL)
    truth = band_limited(lfilter(0.7 * b, a, np.ones(r.t.size)), fs)
    assert np.max(np.abs(r.mean - truth)) < MAX_ERROR


def test_a_gyro_leading_the_logged_setpoint_keeps_its_gain():
    # the logged setpoint 6 ms behind the loop's input: the gyro moves before it
    fs, lead = 1000.0, 6
    rng = np.random.default_rng(4)
    drive = pilot_setpoint(fs, 60, rng)
    b, a = loop("lag_20ms", fs)
    gyro = gyro_of(drive, b, a, fs, rng)
    r = measured_step_response(np.r_[np.zeros(lead), drive[:-lead]], gyro, fs)
    truth = band_limited(lfilter(b, a, np.ones(r.t.size + lead)), fs)
    assert r.metrics.final == pytest.approx(1.0, abs=FINAL_TOL)
    assert r.before_step == pytest.approx(truth[lead - 1], abs=0.03)
    assert np.max(np.abs(r.mean - truth[lead - 1:lead - 1 + r.t.size])) < MAX_ERROR


def test_a_noise_free_model_output_gives_the_models_step():
    # log_tune runs the model's prediction through the same estimator
    fs = 500.0
    rng = np.random.default_rng(5)
    sp = pilot_setpoint(fs, 30, rng)
    b, a = loop("second_order_20pct", fs)
    r = measured_step_response(sp, lfilter(b, a, sp), fs)
    truth = band_limited(lfilter(b, a, np.ones(r.t.size)), fs)
    assert np.max(np.abs(r.mean - truth)) < 0.02
    assert np.max(r.spread) < 0.1


def test_windows_are_weighted_by_excitation():
    # 20 s of snaps, then 40 s of centred stick with small blips and much wind: the quiet part
    # alone says little, and it may not drag the estimate from the snaps'
    fs = 1000.0
    rng = np.random.default_rng(6)
    b, a = loop("second_order_20pct", fs)
    loud = pilot_setpoint(fs, 20, rng)
    quiet = pilot_setpoint(fs, 40, rng, amp=25.0, zero_share=0.7)
    sp = np.r_[loud, quiet]
    gyro = gyro_of(sp, b, a, fs, rng) + np.r_[np.zeros(loud.size),
                                              wander(rng, quiet.size, fs, 40.0)]
    r = measured_step_response(sp, gyro, fs)
    truth = band_limited(lfilter(b, a, np.ones(r.t.size)), fs)
    assert np.max(np.abs(r.mean - truth)) < MAX_ERROR
    alone = measured_step_response(quiet, gyro[loud.size:], fs)
    assert alone is None or np.max(np.abs(alone.mean - truth)) > 2 * MAX_ERROR


def test_a_log_with_little_movement_gives_no_answer():
    fs = 1000.0
    rng = np.random.default_rng(8)
    b, a = loop("second_order_20pct", fs)
    sp = pilot_setpoint(fs, 60, rng, amp=8.0)                 # never spans 20 deg/s
    assert measured_step_response(sp, gyro_of(sp, b, a, fs, rng), fs) is None
    sp = pilot_setpoint(fs, 60, rng, amp=15.0)                # moves, but the wind is larger
    gyro = gyro_of(sp, b, a, fs, rng) + wander(rng, sp.size, fs, 30.0)
    assert measured_step_response(sp, gyro, fs) is None       # data share < 0.5


@pytest.mark.parametrize("seed", [0, 1])
def test_weak_excitation_is_not_a_confident_wrong_answer(seed):
    fs = 1000.0
    rng = np.random.default_rng(seed)
    b, a = loop("second_order_20pct", fs)
    sp = pilot_setpoint(fs, 60, rng, amp=30.0)
    gyro = gyro_of(sp, b, a, fs, rng) + wander(rng, sp.size, fs, 30.0)
    r = measured_step_response(sp, gyro, fs)
    if r is not None:
        truth = band_limited(lfilter(b, a, np.ones(r.t.size)), fs)
        late = r.t >= 0.2
        assert np.all(np.abs(r.mean - truth)[late] <= 2 * r.spread[late])
        assert np.min(r.spread[late]) > 0.3                   # and says it is unsure


def test_band_limit_is_betaflights_pt2():
    fs = 1000.0
    num, den = band_limit_coefficients(CUTOFF, fs)
    x = np.r_[1.0, np.zeros(299)]
    # two pt2FilterApply stages written out (betaflight src/main/common/filter.c)
    k = (1 / fs) / (1 / fs + 1 / (2 * math.pi * 1.553773974 * CUTOFF))
    s1 = s2 = 0.0
    ref = []
    for v in x:
        s1 += k * (v - s1)
        s2 += k * (s1 - s2)
        ref.append(s2)
    assert np.allclose(lfilter(num, den, x), ref, atol=1e-12)
    # -3 dB at the cutoff (at 8 kHz, where the discrete PT1 is close to the analogue one)
    assert abs(band_limit_response(np.array([CUTOFF]), CUTOFF, 8000.0)[0]) == pytest.approx(
        1 / math.sqrt(2), rel=0.01)
    assert abs(band_limit_response(np.array([0.0]), CUTOFF, fs)[0]) == pytest.approx(1.0)


def test_step_metrics_need_a_step():
    t = np.arange(500) / 1000.0
    # 2 % of the step: no response
    m = step_metrics(t, 0.02 * (1 - np.exp(-t / 0.02)), settle_band=SETTLE_BAND)
    assert math.isnan(m.rise_time_s) and math.isnan(m.overshoot_pct)
    assert m.final == pytest.approx(0.02, rel=0.01)


# -- the one definition of rise, overshoot and settling, against closed forms -----------------

DT = 1e-5   # fine grid: a metric read on it is within one step of the exact time


@pytest.mark.parametrize("band", [0.02, 0.05])
def test_step_metrics_of_a_first_order_step(band):
    """y = 1 - exp(-t / tau): rise tau ln 9, settling tau ln(1 / band), no overshoot."""
    tau = 0.02
    t = np.arange(0.0, 0.5, DT)
    m = step_metrics(t, 1 - np.exp(-t / tau), final=1.0, settle_band=band)
    assert m.rise_time_s == pytest.approx(tau * math.log(9), abs=2 * DT)
    assert m.settling_time_s == pytest.approx(tau * math.log(1 / band), abs=2 * DT)
    assert m.overshoot_pct == 0.0 and m.final == 1.0


def _second_order(t, zeta, wn):
    wd = wn * math.sqrt(1 - zeta ** 2)
    return 1 - np.exp(-zeta * wn * t) * (np.cos(wd * t) + zeta / math.sqrt(1 - zeta ** 2)
                                          * np.sin(wd * t))


@pytest.mark.parametrize("band", [0.02, 0.05])
def test_step_metrics_of_a_second_order_step(band):
    """Underdamped second order: overshoot exp(-pi zeta / sqrt(1 - zeta^2)); rise and settling
    where the closed-form response crosses 10 %, 90 % and, for the last time, 1 -+ band (its
    extrema at k pi / wd have |y - 1| = exp(-zeta wn k pi / wd))."""
    from scipy.optimize import brentq

    zeta, wn = 0.5, 30.0
    wd = wn * math.sqrt(1 - zeta ** 2)

    def y(x):
        return float(_second_order(np.array([x]), zeta, wn)[0])

    peak = math.pi / wd
    rise = brentq(lambda x: y(x) - 0.9, 0, peak) - brentq(lambda x: y(x) - 0.1, 0, peak)
    k = math.floor(math.log(band) / (-zeta * wn * math.pi / wd))   # last extremum beyond the band
    sign = 1 if k % 2 else -1                                      # odd: above 1, even: below
    settle = brentq(lambda x: sign * (y(x) - 1) - band, k * math.pi / wd, (k + 1) * math.pi / wd)
    t = np.arange(0.0, 1.0, DT)
    m = step_metrics(t, _second_order(t, zeta, wn), final=1.0, settle_band=band)
    overshoot = 100 * math.exp(-math.pi * zeta / math.sqrt(1 - zeta ** 2))
    assert m.overshoot_pct == pytest.approx(overshoot, abs=1e-6)
    assert m.rise_time_s == pytest.approx(rise, abs=2 * DT)
    assert m.settling_time_s == pytest.approx(settle, abs=2 * DT)


def test_the_settling_band_is_an_argument_and_the_log_default():
    """A log's measured step: 5 % (analysis/defaults.py), relative to the estimated final value;
    the stand's checks: 2 % of a response divided by its step, as evaluate calls it."""
    from quadtune.tuning.defaults import SETTLE_BAND as STAND_BAND

    LOG_BAND = SETTLE_BAND

    assert (STAND_BAND, LOG_BAND) == (0.02, 0.05)
    t = np.arange(0.0, 1.0, DT)
    unit = _second_order(t, 0.5, 30.0)
    narrow = step_metrics(t, unit, final=1.0, settle_band=STAND_BAND)
    wide = step_metrics(t, unit, final=1.0, settle_band=LOG_BAND)
    assert wide.settling_time_s < narrow.settling_time_s
    with pytest.raises(TypeError):          # the band is named at every call
        step_metrics(t, unit)
    assert step_metrics(t, 0.7 * unit, settle_band=LOG_BAND) == step_metrics(
        t, 0.7 * unit, final=float(np.mean(0.7 * unit[t >= 0.2])), settle_band=LOG_BAND)


def _shipped(path: Path):
    from quadtune.flightlog.source import read_flight_log
    from quadtune.identify.rate_inputs import AXES, GYRO_COLUMNS

    if not path.is_file():
        pytest.skip(f"{path} is not here")
    rec = read_flight_log(path)
    rate = 1.0 / rec.dt
    checked = 0
    for axis in AXES:
        col = GYRO_COLUMNS[axis]
        if f"{col}_sp" not in rec.data:
            continue
        sp = rec.data[f"{col}_sp"].to_numpy(float)
        gyro = rec.data[col].to_numpy(float)
        r = measured_step_response(sp, gyro, rate, axis=axis)
        if r is None:
            continue
        # independent gain: Welch cross/auto spectra at the lowest frequency resolved
        seg = int(min(4 * rate, sp.size // 4))
        f, pxy = csd(sp, gyro, fs=rate, nperseg=seg)
        _, pxx = welch(sp, fs=rate, nperseg=seg)
        assert r.metrics.final == pytest.approx(abs(pxy[1] / pxx[1]), abs=0.15), axis
        assert 0.005 < r.metrics.rise_time_s < 0.1, axis
        checked += 1
    assert checked >= 2


@pytest.mark.parametrize("name", ["bf_gecko_flips", "bf_ar8_acro"])
def test_shipped_csv_logs_agree_with_welch_gain(name):
    _shipped(ROOT / "datasets" / "real" / name / f"{name}.csv")


@pytest.mark.slow
@pytest.mark.parametrize("name", ["LOG00037.BFL", "btfl_002.bbl"])
def test_shipped_blackbox_logs_agree_with_welch_gain(name):
    pytest.importorskip("orangebox")
    _shipped(shared_data() / "betaflight_blackbox" / name)
