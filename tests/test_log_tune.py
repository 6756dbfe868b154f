"""Flight-log tuning: the ARX baseline, the Wiener step response and the pipeline's verdict."""

import json

import numpy as np
import pytest
from scipy.signal import cont2discrete, lfilter

from quadtune.analysis.defaults import SETTLE_BAND
from quadtune.analysis.step_response import measured_step_response, step_metrics
from quadtune.tuning.rate_tune import PidGains, RateAxisPlant, closed_loop_step, rate_loop_margins


def _loop(fs=1000.0, seconds=60, seed=0):
    rng = np.random.default_rng(seed)
    sp = np.repeat(rng.uniform(-300, 300, int(seconds * 2)), int(fs / 2))
    sp = lfilter([0.05], [1, -0.95], sp)
    wn, z = 2 * np.pi * 15, 0.5
    b, a, _ = cont2discrete(([wn * wn], [1, 2 * z * wn, wn * wn]), 1 / fs)
    return sp, lfilter(b.ravel(), a, sp) + rng.normal(0, 3, sp.size), fs


def test_wiener_step_recovers_a_known_loop_gain_and_speed():
    sp, y, fs = _loop()
    r = measured_step_response(sp, y, fs, axis="roll")
    assert r is not None and r.windows > 50
    assert abs(r.metrics.final - 1.0) < 0.15            # unit steady-state gain
    assert 0.01 < r.metrics.rise_time_s < 0.05                # 15 Hz loop, low-passed at 25 Hz


def test_step_metrics_of_a_first_order_response():
    t = np.linspace(0, 0.5, 2001)
    m = step_metrics(t, 1 - np.exp(-t / 0.02), settle_band=SETTLE_BAND)
    assert m.rise_time_s == pytest.approx(0.02 * np.log(9), rel=0.02)
    assert m.overshoot_pct < 0.1                  # none, up to the final-value estimate


def test_more_p_raises_crossover_and_lowers_phase_margin():
    plant = RateAxisPlant(b=20000.0, tau=0.02, d=0.005, k=1.0)
    soft = PidGains(kp=1.0, ki=5.0, kd=0.01, d_filter=(("pt1", 100.0),))
    hard = PidGains(kp=3.0, ki=5.0, kd=0.01, d_filter=(("pt1", 100.0),))
    ms, mh = rate_loop_margins(plant, soft), rate_loop_margins(plant, hard)
    assert mh.crossover_hz > ms.crossover_hz
    assert mh.phase_margin_deg < ms.phase_margin_deg
    t, y, _ = closed_loop_step(plant, soft, duration_s=3.0)
    assert abs(y[-1] - 1.0) < 0.05                      # the integrator removes the error


@pytest.mark.slow
def test_shipped_log_is_tuned_or_refused_with_reasons(tmp_path):
    from quadtune.app.commands import tune_log_to_folder

    r = tune_log_to_folder("datasets/real/bf_gecko_flips/bf_gecko_flips.csv", tmp_path).result
    data = json.loads((tmp_path / "report.json").read_text())
    assert data["verdict"] == r.verdict
    assert (tmp_path / "report.html").is_file()
    for axis in ("roll", "pitch", "yaw"):
        assert "validation" in data["axes"][axis]
    text = r.files["fc_file"].read_text()          # written either way, as the stand path does
    assert ("DO NOT FLASH" in text) == (r.verdict != "FLASH")
    from conftest import assert_fc_files_follow_the_verdict

    assert assert_fc_files_follow_the_verdict(tmp_path) == [r.files["fc_file"]]
    if r.verdict != "FLASH":
        assert r.reasons and r.reasons[0] in text
    from quadtune.firmware.betaflight import ADAPTER
    from quadtune.firmware.propose import read_params

    version = data["firmware"].split("@")[1]
    pid_max, f_max = ADAPTER.gain_max(version)     # the firmware's ranges (pid.h of the version)
    values = read_params(r.files["fc_file"], data["firmware"])
    gains = {k: v for k, v in values.items() if k.split("_")[0] in ("p", "i", "d", "f")
             and k.split("_")[-1] in ("roll", "pitch", "yaw")}
    assert len(gains) >= 9
    for name, value in gains.items():
        assert 0 <= value <= (f_max if name.startswith("f_") else pid_max), name
    kept = data["kept_as_flown"]
    names = ADAPTER.dterm_names(version)
    if kept:
        # an axis kept as flown keeps the filters, and with them every other axis: the file
        # holds the flown D cutoff and gyro low-pass, the kept axes' flown gains and F, and
        # the tuned axes were tuned at those filters
        assert r.verdict == "FLASH" and len(kept) < 3 and len(r.notes) == len(kept)
        flown_cut = r.prepared.conventions.proposed_filter(r.prepared.native)[0][1]
        assert values[names["dterm_lpf1_static_hz"]] == round(flown_cut)
        assert values[names["gyro_lpf1_static_hz"]] == 300                # 4.2 header, flown
        for axis in ("roll", "pitch", "yaw"):
            native = r.prepared.native
            assert values[f"f_{axis}"] == native[f"f_{axis}"]           # the feed-forward flown
            if axis in kept:
                assert [values[f"{k}_{axis}"] for k in "pid"] == [native[f"{k}_{axis}"]
                                                                 for k in "pid"]
                assert any(n.startswith(f"{axis} kept as flown: ") for n in r.notes)
            else:
                assert data["axes"][axis]["tune"]["d_filter"][0][1] == round(flown_cut)
                assert data["axes"][axis]["tune"]["ok"]
                assert data["axes"][axis]["step_agreement"]["agrees"]
        return
    # the D cutoff was tuned against the log's gyro noise: one for every axis (Betaflight's
    # dterm_lpf1 is one setting), in its range, the file's, and the D noise within its limit
    from quadtune.flightlog.tune import d_cutoff_range

    cut = {a: data["axes"][a]["tune"]["d_filter"][0][1] for a in ("roll", "pitch", "yaw")}
    assert len(set(cut.values())) == 1
    low, high = d_cutoff_range(r.prepared, _bounds(r), "roll")
    assert low <= cut["roll"] <= high
    name = names["dterm_lpf1_static_hz"]
    assert values[name] == cut["roll"] and values[names["dterm_lpf2_static_hz"]] == 0
    for axis in ("roll", "pitch"):
        tune = data["axes"][axis]["tune"]
        assert tune["d_noise"] <= 1.2 * tune["d_noise_flown"] * (1 + 1e-6) or not tune["ok"]
    # and the gyro low-pass: one for every axis, from the flown one (4.2 header's
    # gyro_lowpass_hz = 300), in its range, written static (its dynamic low end 0)
    from quadtune.flightlog.tune import gyro_cutoff_range

    change = {a: data["axes"][a]["tune"]["gyro_change"] for a in ("roll", "pitch", "yaw")}
    gyro = {c[0][3] for c in change.values()}
    assert len(gyro) == 1 and all(c[0][:2] == ["pt1", 300.0] for c in change.values())
    low, high = gyro_cutoff_range(r.prepared)
    assert low <= min(gyro) <= high and high == 300.0      # a 500 Hz log shows no noise above
    assert values[names["gyro_lpf1_static_hz"]] == min(gyro)
    assert values[names["gyro_lpf1_dyn_min_hz"]] == 0


def _bounds(result):
    from quadtune.firmware.propose import physical_bounds
    from quadtune.flightlog.tune import _vehicle_for

    vehicle = _vehicle_for(None, result.prepared)
    return physical_bounds(vehicle, result.firmware,
                           result.prepared.conventions.params(result.prepared.native))


def _emulated_log(tmp_path, seconds=20.0, rate=1000.0):
    import importlib.util
    from pathlib import Path

    spec = importlib.util.spec_from_file_location(
        "bench_log_tune", Path(__file__).resolve().parents[1] / "benchmarks" / "log_tune.py")
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    return bench, bench.write_log(tmp_path, seconds, rate)


@pytest.mark.slow
def test_arx_baseline_and_verdict_on_an_emulated_rate_loop(tmp_path):
    from quadtune.flightlog.source import read_flight_log
    from quadtune.identify.rate_arx import fit_arx_baseline, rate_windows
    from quadtune.identify.rate_loop import fit_rate_loop
    from quadtune.identify.rate_validate import validate_rate_fit

    bench, csv = _emulated_log(tmp_path)
    rec = read_flight_log(csv)
    fit = fit_rate_loop(rec)
    train, held = rate_windows(fit, rec.t)
    assert train.size > 0 and held.size == fit.axes["roll"].windows_validation
    assert train.max() < held.min()                      # training precedes the held-out part
    arx = fit_arx_baseline(rec, fit)
    for axis in ("roll", "pitch"):
        assert arx[axis].fit_percent > fit[axis].zero_order_percent   # ARX is a real baseline
        assert fit[axis].b == pytest.approx(bench.TRUTH[axis][0], rel=0.3)
    verdict = validate_rate_fit(rec, fit)
    assert verdict["roll"].credible and verdict["pitch"].credible
    assert not verdict["roll"].reason and not verdict["roll"].manoeuvre


def test_step_agreement_is_the_models_credential():
    from quadtune.analysis.step_response import StepResponse
    from quadtune.flightlog.tune import step_agreement

    t = np.arange(500) / 1000.0
    y = 1 - np.exp(-t / 0.02)
    meas = StepResponse(axis="roll", t=t, mean=y, spread=np.full(t.size, 0.1), windows=8,
                        metrics=step_metrics(t, y, settle_band=SETTLE_BAND))

    def pred(curve):
        return StepResponse(axis="roll", t=t, mean=curve, spread=np.zeros(t.size), windows=0,
                            metrics=step_metrics(t, curve, settle_band=SETTLE_BAND))

    assert step_agreement(meas, pred(y + 0.05)).agrees             # within the spread
    far = step_agreement(meas, pred(1 - np.exp(-t / 0.08)))        # 4x slower loop
    assert not far.agrees and far.rms_error > far.rms_spread
    assert step_agreement(meas, None) is None


@pytest.mark.slow
def test_a_file_tuned_without_a_vehicle_names_the_craft_not_the_nominal_vehicle(tmp_path):
    from quadtune.flightlog.tune import tune_flight_log

    r = tune_flight_log("datasets/real/bf_ar8_acro/bf_ar8_acro.csv", tmp_path)
    lines = r.files["fc_file"].read_text().splitlines()
    title = lines[1] if r.verdict != "FLASH" else lines[0]     # after the DO NOT FLASH banner
    assert title.startswith("# quadtune gains for bf_ar8_acro (no vehicle file")
