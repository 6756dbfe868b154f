"""Experiment design on the stand: the fit's covariance before the fit, the programme, what the
stand cannot separate, and the check of existing recordings.

The predicted covariance is checked against an independent computation (the score's scatter
over noise draws pushed through the closed loop forward, not by the adjoint sweep), the
design's claims against the model (information grows with the amplitude squared, the largest
amplitude sits on a limit), and the check against the fit's own warnings.
"""

import glob
import json

import casadi as ca
import numpy as np
import pytest

from quadtune.model import ClosedLoop, ModelOptions, load_vehicle
from quadtune.app.cli import main
from quadtune.data.recording import load_recording
from quadtune.identify.check import check
from quadtune.identify.design import (Manoeuvre, Stand, StandLimits, d_optimal,
                                      largest_amplitude, log_det)
from quadtune.identify.library import candidates
from quadtune.identify.fit import ClosedLoopProblem, closed_loop_data, fit, start_theta
from quadtune.identify.identifiability import inseparable, predict
from quadtune.identify.information import run_information
from quadtune.identify.parameters import directions
from quadtune.identify.plan import analysis_names, plan
from quadtune.stand.emulator import emulate, table_profile
from quadtune.stand.noise import noise_from_counts

from conftest import PAPER_X, ROOT

GEN = ROOT / "datasets" / "generated"
FREE = ["ixx", "iyy", "izz", "tau_motor", "delay"]


@pytest.fixture(scope="module")
def vehicle():
    return load_vehicle(PAPER_X)


@pytest.fixture(scope="module")
def stand(vehicle):
    return Stand(vehicle)


@pytest.fixture(scope="module")
def library(stand):
    return candidates(stand, analysis_names(FREE), StandLimits())


def test_noise_step_is_the_step_without_noise():
    loop = ClosedLoop(ModelOptions(thrust_filter="tema", delay_steps=3))
    rng = np.random.default_rng(0)
    x = rng.normal(0, 0.1, loop.n_states) + loop.initial_state(
        load_vehicle(PAPER_X).physical_params().replace(tema_alpha=0.35))
    args = [x, [0.1, -0.1, 0.05, 13.0],
            load_vehicle(PAPER_X).physical_params().replace(tema_alpha=0.35).to_vector(),
            rng.uniform(0.01, 1, 18), rng.uniform(0.01, 1, loop.step.size1_in(4))]
    a = loop.step(*args)
    b = loop.noise_step()(*args, np.zeros(4))
    for u, v in zip(a, b):
        assert np.array_equal(np.asarray(u), np.asarray(v))
    # the noise reaches the rigid body through the filter, as the load cells' noise does
    c = loop.noise_step()(*args, [0.01, 0, 0, 0])
    assert not np.allclose(np.asarray(c[0])[9:12], np.asarray(a[0])[9:12])


@pytest.mark.slow
def test_predicted_meat_matches_the_scores_scatter(stand):
    """M = sigma^2 U^T U by the adjoint sweep equals the covariance of the score J^T r of noise
    draws simulated forward through the closed loop (1.5 chunks: the sweep's carry across a
    chunk boundary counts)."""
    n = int(1.5 * ClosedLoopProblem.CHUNK)
    t = np.arange(n) * stand.dt
    sp = Manoeuvre(kind="doublet", axes=("pitch",), hold_s=0.3).with_amplitude(8.0).setpoints(t)
    sp += Manoeuvre(kind="doublet", axes=("yaw",), hold_s=0.15).with_amplitude(2.0).setpoints(
        t - 1.2)
    run = stand.run(sp)
    names = ["iyy", "tau_motor", "delay"]
    noise = noise_from_counts(20.0)   # a loud stand: the response stays linear all the same
    info = run_information(run, names, noise, validation_fraction=0.0)
    # forward: residuals of noise draws through the noise step's rollout
    dirs = directions(run, names)
    problem, data = closed_loop_data(run, dirs, dirs.nominal, 0.1, 0.02, 0.0)
    theta = start_theta(dirs, stand.dt)
    jac = np.vstack([np.asarray(j)[:7 * used] for used, _, _, j, _ in problem.sweep(theta, data)])
    loop = ClosedLoop(run.options)
    step = loop.noise_step()
    w = ca.MX.sym("w", 4, n)
    p_at = data.p_nom + data.dmat @ (theta - data.theta_nom)
    _, y = step.mapaccum(n)(data.x0, data.setpoints, p_at, data.gains, data.fc, w)
    rows = [0, 1, 2, 9, 10, 11, 12]
    roll = ca.Function("roll", [w], [y[rows, :]])
    y0 = np.asarray(roll(np.zeros((4, n))))
    rng = np.random.default_rng(3)
    scores = []
    for _ in range(60):
        y_w = np.asarray(roll(rng.normal(0, noise.sd_n, (4, n))))
        r = (data.weight * (y_w - y0)).ravel(order="F")
        scores.append(jac.T @ r)
    scores = np.array(scores)
    empirical = scores.T @ scores / len(scores)
    # 60 draws: the diagonal of a sample covariance scatters by sqrt(2 / 60) = 18 %
    ratio = np.diag(empirical) / np.diag(info.meat)
    assert np.all((ratio > 0.55) & (ratio < 1.6)), ratio
    corr_e = empirical / np.sqrt(np.outer(np.diag(empirical), np.diag(empirical)))
    corr_p = info.meat / np.sqrt(np.outer(np.diag(info.meat), np.diag(info.meat)))
    assert np.abs(corr_e - corr_p).max() < 0.3


def test_information_grows_with_the_amplitude_squared(stand):
    """The design's premise: in the closed loop's linear range the information of a manoeuvre
    scales with the square of its amplitude, so the largest amplitude inside the limits is the
    best one."""
    t = np.arange(int(round(2.0 / stand.dt))) * stand.dt
    man = Manoeuvre(kind="doublet", axes=("roll",), hold_s=0.15)
    small, double = (run_information(stand.run(man.with_amplitude(a).setpoints(t)),
                                     ["ixx", "tau_motor"], stand.noise, validation_fraction=0.0)
                     for a in (1.0, 2.0))
    ratio = np.diag(double.fisher()) / np.diag(small.fisher())
    assert ratio == pytest.approx([4.0, 4.0], rel=0.05)


def test_largest_amplitude_sits_on_a_limit(stand):
    limits = StandLimits(cmd_range=(0.1, 0.9), angle_range_deg=(20.0, 20.0, 20.0))
    man = largest_amplitude(Manoeuvre(kind="pulse", axes=("yaw",), hold_s=0.3), stand, limits)
    t = np.arange(int(round(man.duration_s / stand.dt))) * stand.dt
    top = man.amplitude_deg[0] / 0.8          # AMPLITUDE_MARGIN
    assert stand.within(stand.simulate(man.setpoints(t)), limits)
    assert stand.within(stand.simulate(man.with_amplitude(0.99 * top).setpoints(t)), limits)
    assert not stand.within(stand.simulate(man.with_amplitude(1.02 * top).setpoints(t)), limits)


def test_exchange_design_is_at_least_as_good_as_its_rounding_and_uniform(library):
    cands = [c for c in library]
    sub = [type(c)(manoeuvre=c.manoeuvre, information=c.information.restrict(FREE),
                   peaks=c.peaks) for c in cands]
    sol = d_optimal(sub, 6)
    assert sol.counts.sum() == 6 and sol.efficiency <= 1.0 + 1e-9
    assert sol.efficiency > 0.8

    def ld(counts):
        info = None
        for c, k in zip(sub, counts):
            if k:
                part = c.information.scaled(k)
                info = part if info is None else info + part
        return log_det(info)

    assert sol.log_det == pytest.approx(ld(sol.counts), abs=1e-6)
    for j in range(len(sub)):      # any one manoeuvre six times is worse
        single = np.zeros(len(sub), int)
        single[j] = 6
        assert ld(single) < sol.log_det


def test_the_stand_cannot_separate_izz_from_c_m(library):
    """Found from the information of every manoeuvre together (not a list): the yaw axis sees
    only C_M / Izz, so the weak direction changes both by the same share; a torque cell or a
    pendulum separates them, and the motor lag and delay stay separable."""
    union = library[0].information
    for c in library[1:]:
        union = union + c.information
    groups = inseparable(union)
    assert [set(g.parameters) for g in groups] == [{"izz", "c_m"}]
    g = groups[0]
    assert g.direction["izz"] == pytest.approx(g.direction["c_m"], abs=0.02)
    assert g.best.parameter in ("c_m", "izz")
    assert all(v < 2 * g.inflation["izz"] for v in g.inflation.values())
    # with C_M measured, nothing is left
    assert inseparable(union.restrict(FREE)) == []


@pytest.fixture(scope="module")
def planned(vehicle):
    return plan(vehicle, 17.0)


def test_plan_stays_inside_the_limits_and_beats_the_papers_steps(planned):
    assert planned.within_limits
    lo, hi = planned.limits.cmd_range
    assert lo <= planned.commands.min() and planned.commands.max() <= hi
    assert np.all(np.abs(planned.predicted_deg).max(axis=0) <= planned.limits.angle_range_deg)
    assert planned.t[-1] == pytest.approx(17.0 - planned.dt)
    for name, ratio in planned.improvement.items():
        assert ratio >= 2.0, name
    parts = [s["part"] for s in planned.segments]
    assert parts.count("validation") >= 1 and parts[0] == "fit"
    assert not planned.prediction.warnings
    assert [set(g.parameters) for g in planned.inseparable] == [{"izz", "c_m"}]


def test_plan_files(planned, tmp_path):
    paths = planned.save(tmp_path)
    table = load_recording(paths["csv"], check_angle_units=False)
    assert list(table.columns) == ["t", "roll_sp", "pitch_sp", "yaw_sp"]
    assert np.allclose(table.data[["roll_sp", "pitch_sp", "yaw_sp"]].to_numpy(),
                       planned.setpoints_deg, atol=1e-4)
    summary = json.loads(paths["summary"].read_text())
    assert set(summary["prediction"]["parameters"]) == set(FREE)
    assert "c_m" in paths["md"].read_text() and paths["plot"].stat().st_size > 10000


@pytest.mark.slow
def test_emulated_plan_stays_inside_the_limits_on_the_truth(planned, vehicle):
    """The emulated vehicle differs from the file (inertia 0.92-1.06, lag 35 ms, delay 4.7 ms):
    the plan's margin keeps its motors and angles inside the limits all the same."""
    rec = emulate(vehicle, table_profile(planned.recording()), seed=4)
    cmd = rec.data[[f"cmd_{i}" for i in range(1, 5)]].to_numpy()
    lo, hi = planned.limits.cmd_range
    assert lo <= cmd.min() and cmd.max() <= hi
    angles = rec.data[["roll", "pitch", "yaw"]].abs().max().to_numpy()
    assert np.all(angles <= planned.limits.angle_range_deg)


@pytest.mark.slow
def test_check_names_the_weak_parameters_of_the_fit():
    paths = sorted(glob.glob(str(GEN / "*.csv")))
    result = check(paths)
    fitted = fit(paths)
    flagged = {n for w in fitted.warnings_ for n in FREE if n in w}
    assert set(result.weak) == flagged and flagged
    best = result.suggestions[0]
    assert not best.weak_pairs_after
    assert all(best.narrower[n] > 1.0 for n in result.weak)
    assert [set(g.parameters) for g in result.inseparable] == [{"izz", "c_m"}]


def test_check_predicts_an_unseen_axis():
    """A pitch-only recording cannot see Ixx: the check says so before any fit."""
    result = check(GEN / "paper_pitch_fig16.csv", free=["ixx", "iyy"])
    assert result.weak == ("ixx",)
    assert result.prediction.parameter("ixx").relative_pct > 100     # wider than the value
    assert result.prediction.parameter("iyy").relative_pct < 1
    assert "roll" in result.suggestions[0].manoeuvre["axes"]


def test_cli_plan_and_check(tmp_path, capsys):
    out = tmp_path / "plan"
    assert main(["plan", str(PAPER_X), "--duration", "9", "--out", str(out)]) == 0
    assert {p.name for p in out.iterdir()} == {"plan.csv", "plan.png", "plan.json", "plan.md"}
    assert main(["plan", str(PAPER_X), "--duration", "3", "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "duration_s" in err and len(err.strip().splitlines()) == 1
    assert main(["plan", str(PAPER_X), "--duration", "9", "--cmd-range", "0.9,0.1",
                 "--out", str(out)]) == 2
    assert main(["check", str(GEN / "paper_yaw_steps.csv"), "--free", "izz",
                 "--out", str(tmp_path / "c")]) == 0
    assert "weak:" in capsys.readouterr().out
    assert (tmp_path / "c" / "check.json").is_file()
    assert main(["check", str(tmp_path / "missing.csv")]) == 2


@pytest.mark.slow
def test_the_report_of_a_fit_links_the_plan_that_tightens_it(tmp_path):
    import dataclasses

    from quadtune.app.pipeline import tune_recordings
    from quadtune.report.report import write_report
    from quadtune.tuning.tune import TuneSpec

    spec = dataclasses.replace(TuneSpec(), de_baseline=False, multistart=0)
    run = tune_recordings([GEN / "paper_pitch_fig16.csv", GEN / "paper_ident_chirp.csv"],
                          spec=spec, plan_s=9.0)
    # designed with the fit's recordings as prior: the plan only narrows their intervals
    for p in run.plan.prediction.parameters:
        assert p.stderr <= run.plan.current.parameter(p.name).stderr * (1 + 1e-9)
    run.save(tmp_path)
    paths = write_report(tmp_path)
    md, html = paths["md"].read_text(), paths["html"].read_text()
    tables = json.loads(paths["json"].read_text())["tables"]
    assert set(r[0] for r in tables["fit_plan"]["rows"]) == set(run.fit.names)
    for target in ("fit/plan/plan.md", "fit/plan/plan.csv"):
        assert (tmp_path / target).is_file()
        assert f"](../{target})" in md and f'href="../{target}"' in html
    assert "fit_inseparable" in tables
