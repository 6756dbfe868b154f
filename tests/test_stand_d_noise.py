"""The stand tune's D-term noise (issue 23, item 3): the recordings' gyro noise where the
setpoints hold still, the D path's gain against a sample-by-sample filter, the noise at the
motors against a simulation, and the NLP holding the limit with the D cutoff a variable."""

import dataclasses
import math

import numpy as np
import pytest

from conftest import ROOT, betaflight_pt1
from quadtune.analysis.noise import GyroNoise, Spectrum, gyro_noise, quiet_spans, spans_psd
from quadtune.data.recording import load_recording
from quadtune.model import AXES, FCConfig, Gains, load_vehicle
from quadtune.stand.run import stand_run
from quadtune.tuning.d_noise import d_noise_of, d_path_gain2
from quadtune.tuning.evaluate import evaluate
from quadtune.tuning.problem import Problem
from quadtune.tuning.spec import TuneSpec

GENERATED = ROOT / "datasets" / "generated"
VEHICLE = ROOT / "datasets" / "vehicles" / "paper_x.toml"
DT = 0.002


def test_quiet_spans_leave_out_the_settling_after_each_setpoint_change():
    sp = np.zeros((1000, 2))
    sp[300:, 0] = 10.0          # a step at sample 300 on one column
    sp[700:, 1] = -5.0          # another at 700 on the other
    spans = quiet_spans(sp, rate_hz=500.0, after_s=0.2)   # 100 samples
    assert spans == [(100, 300), (400, 700), (800, 1000)]


def test_spans_psd_recovers_white_noise_and_needs_a_whole_segment():
    rng = np.random.default_rng(1)
    sigma, fs = 0.01, 500.0
    x = rng.normal(0.0, sigma, 20000)
    spec, used = spans_psd(x, fs, [(0, 10000), (12000, 20000), (10000, 10050)])
    assert used == pytest.approx(18000 / fs)          # the 50-sample span is shorter than one segment
    inner = (spec.f_hz > 5) & (spec.f_hz < 245)
    # one-sided PSD of white noise: 2 sigma^2 / fs
    assert np.median(spec.psd[inner]) == pytest.approx(2 * sigma ** 2 / fs, rel=0.1)
    assert spans_psd(x, fs, [(0, 20)]) == (None, 0.0)


def _runs(names):
    vehicle = load_vehicle(VEHICLE)
    return [stand_run(load_recording(GENERATED / f"{n}.csv"), vehicle) for n in names]


def test_the_gyro_noise_of_an_excited_axis_is_that_of_a_still_one():
    """Roll's noise measured in the quiet spans of the roll steps equals roll's noise in the
    pitch recording, where roll never moves (the same load cells): the steps do not leak in."""
    excited = gyro_noise(_runs(["paper_roll_fig16"])).spectra[0]
    still = gyro_noise(_runs(["paper_pitch_fig16"])).spectra[0]
    band = (excited.f_hz > 30) & (excited.f_hz < 240)
    ratio = np.mean(excited.psd[band]) / np.mean(still.psd[band])
    assert 0.8 < ratio < 1.25
    # the whole recording, steps included, is far above it: what quiet_spans keeps out
    run = _runs(["paper_roll_fig16"])[0]
    whole, _ = spans_psd(np.radians(run.recording.data["p"].to_numpy()), 1 / DT, [(0, run.n)])
    assert np.mean(whole.psd[band]) > 3 * np.mean(still.psd[band])


def test_recordings_without_body_rates_give_no_gyro_noise():
    run = _runs(["paper_yaw_steps"])[0]
    data = run.recording.data.drop(columns=["p", "q", "r"])
    bare = dataclasses.replace(run, recording=type(run.recording)(data, run.recording.meta,
                                                                    run.recording.path))
    assert gyro_noise([bare]) is None


@pytest.mark.parametrize("cutoff_hz", [20.0, 60.0, 200.0])
def test_the_d_path_gain_is_the_controllers_filter_and_difference(cutoff_hz):
    """|H_D|^2 against the D path run sample by sample (Betaflight's PT1, the tests' own, then
    the difference over dt) on sines: amplitude ratio squared."""
    t = np.arange(4000) * DT
    for f in (5.0, 40.0, 120.0):
        x = np.sin(2 * math.pi * f * t)
        d = np.diff(betaflight_pt1(x, cutoff_hz, DT)) / DT
        tail = d[2000:]
        measured = 2 * np.mean(tail ** 2)        # a sine's amplitude^2 is twice its mean square
        expected = d_path_gain2(cutoff_hz, math.cos(2 * math.pi * f * DT), DT)
        assert measured == pytest.approx(expected, rel=0.02)
    # higher cutoff, more gain at a high frequency: the trade the NLP makes
    c = math.cos(2 * math.pi * 100.0 * DT)
    assert d_path_gain2(2 * cutoff_hz, c, DT) > d_path_gain2(cutoff_hz, c, DT)


def _white_noise(sigma, n_freq=129):
    f = np.linspace(0, 250.0, n_freq)
    spec = Spectrum(name="gyro", f_hz=f, psd=np.full(n_freq, 2 * sigma ** 2 * DT), unit="rad/s")
    return GyroNoise(spectra=(spec, spec, None), quiet_s=(10.0, 10.0, 0.0), source="test")


def test_the_noise_at_the_motors_matches_a_simulation():
    """White gyro noise through kd, the PT1 and the difference, then the mixer to one motor's
    command: the rms of a simulation is DNoise's."""
    vehicle = load_vehicle(VEHICLE)
    fc = FCConfig.from_vehicle(vehicle)
    gains = Gains.from_dict(vehicle.fc["gains"])
    sigma = 0.02
    noise = d_noise_of(_white_noise(sigma), gains, fc.mixer, fc.thrust_max - fc.thrust_min, DT,
                       crossover_hz=0.0, growth_max=0.2, floor_pct=0.0)
    rng = np.random.default_rng(3)
    gyro = rng.normal(0.0, sigma, 200000)
    kd, fcut = gains.roll.rate_d, gains.roll.d_cutoff_hz
    torque = kd * np.diff(betaflight_pt1(gyro, fcut, DT)) / DT
    motor = np.abs(fc.mixer[:, 1]).max() * torque / (fc.thrust_max - fc.thrust_min)
    assert noise.rms(gains)["roll"] == pytest.approx(np.std(motor[1000:]), rel=0.05)
    assert noise.current[0] == pytest.approx(noise.rms(gains)["roll"], rel=1e-9)
    # yaw has no spectrum: unbounded; roll's limit is 1.2 x its current noise (no floor)
    assert noise.rms(gains)["yaw"] is None and not noise.active[2]
    assert noise.limit[0] == pytest.approx(1.2 * noise.current[0])


@pytest.fixture(scope="module")
def loud():
    """The paper vehicle's problem with a gyro noise loud enough that the D term's limit is
    the current gains' x 1.2 (no floor), and its solution."""
    vehicle = load_vehicle(VEHICLE)
    fc = FCConfig.from_vehicle(vehicle)
    current = Gains.from_dict(vehicle.fc["gains"])
    spec = TuneSpec(variables=("angle_p", "rate_p", "rate_i", "rate_d", "d_cutoff_hz"),
                    de_baseline=False, d_noise_floor_pct=0.0)
    problem = Problem(spec, [vehicle.physical_params()], fc, current,
                      gyro_noise=_white_noise(0.5))
    return problem, problem.solve(problem.v_current)


def test_the_nlp_row_is_the_check_and_the_proposal_holds_it(loud):
    problem, sol = loud
    assert problem.d_noise is not None and list(problem.d_noise.active) == [True, True, False]
    # at the current gains each bounded row is (1 / 1.2)^2: variance over the limit's
    _, g = problem.numeric(problem.v_current)
    rows = g[-3:]
    assert rows[:2] == pytest.approx([1 / 1.2 ** 2] * 2, rel=1e-6)
    # doubling roll's D (cutoff kept) quadruples its row and breaks the limit, in both models
    doubled = dataclasses.replace(problem.current, roll=dataclasses.replace(
        problem.current.roll, rate_d=2 * problem.current.roll.rate_d))
    _, g2 = problem.numeric(problem.v_of(doubled))
    assert g2[-3] == pytest.approx(4 * rows[0], rel=1e-6)
    ev = evaluate(problem, doubled, ["nominal"])[0]
    assert ev.checks["d_noise"] is False
    assert ev.axes["roll"].d_noise_pct == pytest.approx(200 * problem.d_noise.current[0], rel=1e-6)
    # the solve: D noise within the limit on every bounded axis, the cost lowered
    tuned = problem.gains_of(sol.v)
    after = evaluate(problem, tuned, ["nominal"])[0]
    assert after.checks["d_noise"]
    for i, axis in enumerate(AXES[:2]):
        assert after.axes[axis].d_noise_pct <= 100 * problem.d_noise.limit[i] * (1 + 1e-5)
    assert problem.smooth_objective(sol.v) < problem.smooth_objective(problem.v_current)


def test_a_quiet_stand_frees_the_d_term_and_a_loud_one_holds_it(loud):
    """The same problem with the paper stand's own (tiny) gyro noise: the 1 % floor leaves the
    D term free, and the tuned roll cutoff goes up (less lag); those gains would break the loud
    gyro's limit, which the loud problem's own answer holds."""
    problem, sol = loud
    quiet_problem = Problem(dataclasses.replace(problem.spec, d_noise_floor_pct=1.0),
                            problem.scen_params, problem.fc, problem.current,
                            gyro_noise=gyro_noise(_runs(["paper_roll_fig16",
                                                         "paper_pitch_fig16"])))
    assert quiet_problem.d_noise.limit[:2] == pytest.approx([0.01, 0.01])   # the floor
    assert np.all(quiet_problem.d_noise.current[:2] < 1e-3)
    quiet = quiet_problem.gains_of(quiet_problem.solve(quiet_problem.v_current).v)
    assert quiet.roll.d_cutoff_hz > problem.current.roll.d_cutoff_hz
    assert problem.d_noise.rows(quiet.to_vector())[0] > 1.0
    assert problem.d_noise.rows(problem.gains_of(sol.v).to_vector())[0] <= 1.0 + 1e-5


def test_recordings_with_body_rates_tune_the_d_cutoff_unless_kept():
    """The pipeline's rule: recordings with p, q, r add d_cutoff_hz to the variables and bound
    the D noise; d_filter = "keep" keeps the cutoffs, the noise limit still bounds the D gains."""
    from quadtune.app.pipeline import tune_recordings

    recs = [GENERATED / "paper_roll_fig16.csv"]
    spec = TuneSpec(de_baseline=False, multistart=0)
    auto = tune_recordings(recs, spec=spec, do_fit=False, families=False).tune
    assert "d_cutoff_hz" in auto.spec.variables and auto.d_noise is not None
    assert all("d_noise" in r.after.checks for r in auto.results)
    kept = tune_recordings(recs, spec=dataclasses.replace(spec, d_filter="keep"), do_fit=False,
                           families=False).tune
    assert "d_cutoff_hz" not in kept.spec.variables and kept.d_noise is not None
    for axis in AXES:
        assert getattr(kept.after, axis).d_cutoff_hz == getattr(kept.before, axis).d_cutoff_hz
