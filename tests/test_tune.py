"""Tuning: the acceptance case of the paper's vehicle with +100 g, safe fallbacks, the spec."""

import json
from dataclasses import replace
import math

import numpy as np
import pandas as pd
import pytest

from quadtune.model import (AXES, OUTPUT_NAMES, ClosedLoop, FCConfig, Gains, InputError, ModelOptions,
                   Payload)
from quadtune.app.cli import main
from quadtune.tuning.margins import hover_loop_margins, margins_from_response
from quadtune.tuning.tune import TuneSpec, scenario_params, simc_gains, tune

from conftest import ROOT

GEN = ROOT / "datasets" / "generated"
PAYLOAD = Payload(0.1, (0.0, 0.0, 0.05))


@pytest.fixture(scope="module")
def run(paper_run):
    """The fig16 and chirp recordings fitted and tuned for :data:`PAYLOAD` (conftest)."""
    return paper_run


@pytest.mark.slow
def test_acceptance_worst_case_itae_and_constraints(run):
    res = run.tune
    assert res.improved and res.safe
    assert [s["name"] for s in res.scenarios] == ["nominal", "payload +100 g"]
    worst_before = max(s["before"]["objective"] for s in res.scenarios)
    worst_after = max(s["after"]["objective"] for s in res.scenarios)
    assert worst_after <= 0.7 * worst_before
    for sc in res.scenarios:
        assert all(sc["after"]["checks"].values()), sc["after"]["checks"]
        for axis in AXES:
            m = sc["after"]["axes"][axis]
            assert m["overshoot_pct"] <= 5.0 + 0.05
            assert m["phase_margin_deg"] >= 45.0 and m["gain_margin_db"] >= 6.0
            assert 0.0 < m["min_thrust_n"] and m["peak_thrust_n"] < 8.0


@pytest.mark.slow
def test_proposal_checked_independently_on_the_truth(run):
    """Simulate the proposal on the emulator's true vehicle (+100 g) with the hard model."""
    from quadtune.model import PhysicalParams
    from quadtune.data.recording import load_recording

    rec = load_recording(GEN / "paper_pitch_fig17_payload100g.csv")
    truth = PhysicalParams.from_vector(list(rec.meta["truth"]["params"].values())).replace(tema_alpha=1.0)
    fc = FCConfig.from_vehicle(run.vehicle)
    loop = ClosedLoop(ModelOptions(translation=False, delay_steps=3))
    for gains, label in ((run.tune.before, "before"), (run.tune.after, "after")):
        sp = np.zeros((1000, 4))
        sp[:, 3] = truth.mass * truth.g
        sp[50:, 1] = math.radians(12.0)
        y = loop.simulate(truth, gains, fc, sp)["y"]
        pitch = np.degrees(y[:, OUTPUT_NAMES.index("pitch")])
        if label == "before":
            over_before = pitch.max() / 12 - 1
        else:
            assert pitch.max() / 12 - 1 < 0.05 < over_before
            assert abs(pitch[-1] - 12) < 0.1
    margins = hover_loop_margins(truth, run.tune.after, fc)
    assert all(m.stable and m.phase_margin_deg >= 45 for m in margins.values())


@pytest.mark.slow
def test_outputs_written(run, tmp_path):
    paths = run.save(tmp_path)
    gains = json.loads((tmp_path / "gains.json").read_text())
    assert set(gains) >= {"before", "after", "loop_rate_hz"}
    assert set(gains["after"]["roll"]) == {"angle_p", "rate_p", "rate_i", "rate_d", "d_cutoff_hz", "rate_ff"}
    result = json.loads((tmp_path / "result.json").read_text())
    sc = result["scenarios"][1]
    for key in ("itae", "ise", "overshoot_pct", "rise_time_s", "settling_time_s", "peak_thrust_n",
                "min_thrust_n", "gain_margin_db", "phase_margin_deg"):
        assert key in sc["after"]["axes"]["pitch"]
    assert result["baselines"]["differential_evolution"]["evaluations"] > 0
    assert "classical_rule" in result["baselines"] and result["solver"]["starts"]
    for name in ("px4*.params", "betaflight_cli*.txt", "ardupilot*.param", "steps.png",
                 "fit/fitted_vehicle.toml"):   # FC files FLASH or DO_NOT_FLASH, as the verdict says
        assert next(tmp_path.glob(name)).stat().st_size > 0
    # what the report shows is stored: the spec (round trip), plants, thrusts, Bode data
    assert TuneSpec.from_dict(result["spec"]) == run.tune.spec
    assert result["loop_rate_hz"] == 500.0 and result["delay_steps"] == run.tune.delay_steps
    assert sc["params"]["mass"] == pytest.approx(run.params.mass + 0.1)
    assert sc["thrust_limits_n"] == [run.params.thrust_min, run.params.thrust_max]
    pitch = sc["after"]["axes"]["pitch"]
    assert pitch["crossover_hz"] < pitch["phase_crossover_hz"]
    steps = pd.read_csv(tmp_path / "steps.csv")
    rows = steps[(steps.scenario == "payload +100 g") & (steps.axis == "pitch")]
    thrust = rows[[f"thrust_after_{k}" for k in range(1, 5)]].to_numpy()
    assert thrust.max() == pytest.approx(pitch["peak_thrust_n"], rel=1e-5)
    cmd = rows[[f"cmd_after_{k}" for k in range(1, 5)]].to_numpy()
    assert cmd.max() == pytest.approx(pitch["max_cmd"], rel=1e-5)
    bode = pd.read_csv(tmp_path / "bode.csv")
    assert len(bode) == 2 * 3 * 2 * 3000
    b = bode[(bode.scenario == "payload +100 g") & (bode.axis == "pitch") & (bode["when"] == "after")]
    m = margins_from_response(b.omega_rad_s.to_numpy(), b.re.to_numpy() + 1j * b.im.to_numpy())
    assert m.phase_margin_deg == pytest.approx(pitch["phase_margin_deg"], abs=0.05)
    assert m.gain_margin_db == pytest.approx(pitch["gain_margin_db"], abs=0.05)


@pytest.mark.slow
def test_impossible_spec_proposes_current_gains(run):
    spec = TuneSpec(overshoot_max=0.0, phase_margin_deg=88.0, de_baseline=False, multistart=0)
    res = tune(run.vehicle, run.params, run.tune.before, FCConfig.from_vehicle(run.vehicle), spec)
    assert not res.improved
    assert res.after == res.before
    assert "current gains are proposed" in res.status
    assert res.objective_after == res.objective_before


def test_classical_rule_formula(paper_vehicle):
    p = paper_vehicle.physical_params().with_values(tau_motor=0.03, delay=0.004)
    fc = FCConfig.from_vehicle(paper_vehicle)
    g = simc_gains(p, fc, Gains.from_dict(paper_vehicle.fc["gains"]))
    theta = 0.004 + 1.5 * 0.002
    tau_c = 1.5 * 0.03
    kc = p.inertia[0, 0] / (tau_c + theta)
    assert g.roll.rate_i == pytest.approx(kc / (4 * (tau_c + theta)))
    assert g.roll.rate_d == pytest.approx(kc * 0.03)
    assert g.yaw.rate_p < p.inertia[2, 2] / (tau_c + theta)  # yaw detuned for its small authority


def test_payload_scenario_adds_steiner_terms(paper_vehicle):
    base = paper_vehicle.physical_params().with_values(ixx=0.02)
    from quadtune.tuning.tune import Scenario

    p = scenario_params(paper_vehicle, base, Scenario("x", PAYLOAD))
    assert p.mass == pytest.approx(base.mass + 0.1)
    added = paper_vehicle.physical_params(PAYLOAD).inertia - paper_vehicle.physical_params().inertia
    assert np.allclose(p.inertia, base.inertia + added)


def test_spec_file(tmp_path):
    spec = TuneSpec.from_toml(ROOT / "datasets" / "tune_spec.toml")
    assert spec.scenarios[0].payload.mass == 0.1
    assert [s.name for s in spec.all_scenarios()] == ["nominal", "payload +100 g"]
    bad = tmp_path / "s.toml"
    bad.write_text("overshoot = 0.1\n")
    with pytest.raises(InputError, match="unknown setting") as err:
        TuneSpec.from_toml(bad)
    assert err.value.field == "overshoot"
    bad.write_text('objective = "iae"\n')
    with pytest.raises(InputError, match="itae"):
        TuneSpec.from_toml(bad)
    bad.write_text('variables = ["kp"]\n')
    with pytest.raises(InputError, match="unknown gain"):
        TuneSpec.from_toml(bad)


def test_cli_tune_bad_input(tmp_path, capsys):
    assert main(["tune", str(tmp_path / "none.csv"), "--out", str(tmp_path / "o")]) == 2
    assert "none.csv" in capsys.readouterr().err
    assert main(["tune", str(GEN / "paper_yaw_steps.csv"), "--spec", str(tmp_path / "no.toml"),
                 "--out", str(tmp_path / "o")]) == 2


def test_informed_starts_agreement_rule():
    from quadtune.tuning.result import StartRecord
    from quadtune.tuning.search import informed_starts_agree

    def run(label, obj, success=True):
        return StartRecord(start=label, status="x", success=success, iterations=20,
                           objective_smooth=obj)

    ok = [run("current", 0.1037), run("classical rule", 0.1039)]
    assert informed_starts_agree(ok)
    assert not informed_starts_agree([ok[0], run("classical rule", 0.110)])
    assert not informed_starts_agree([ok[0], run("classical rule", 0.1037, success=False)])
    # result.json's entries: a start has no tightening fields, a re-solve has them
    assert "tightened_rounds" not in ok[0].to_dict() and ok[0].to_dict()["start"] == "current"
    again = StartRecord(start="current", status="x", success=True, iterations=3,
                        objective_smooth=0.1, tightened_rounds=1, tightened={"ms": 0.9})
    assert again.to_dict()["tightened"] == {"ms": 0.9}


def _paper_x_tune(spec, params=None, current=None):
    """A tune of paper_x (its own plant and gains unless given), on one thread."""
    from quadtune.model import load_vehicle

    vehicle = load_vehicle(ROOT / "datasets" / "vehicles" / "paper_x.toml")
    return tune(vehicle, params or vehicle.physical_params(),
                current or Gains.from_dict(vehicle.fc["gains"]), FCConfig.from_vehicle(vehicle),
                spec, threads=1, safe_payload=False, families=False)   # the starts are the subject


@pytest.mark.slow
def test_random_starts_run_only_when_the_informed_ones_disagree():
    from quadtune.tuning.search import informed_starts_agree

    spec = TuneSpec(de_baseline=False, starts="informed").with_payload(PAYLOAD)
    solver = _paper_x_tune(spec).solver
    informed = [s for s in solver.starts if s.start in ("current", "classical rule")
                and not s.tightened_rounds]
    randoms = [s for s in solver.starts if s.start.startswith("random")]
    assert len(informed) == 2
    assert bool(randoms) != informed_starts_agree(informed), solver.start_rule
    assert ("not run" in solver.start_rule) == (not randoms)


@pytest.mark.slow
def test_screened_start_runs_alone_unless_it_fails(run):
    from quadtune.tuning.problem import Problem

    # the default: one IPOPT start, the informed one with the lower penalised objective
    res = run.tune
    first = [s for s in res.solver.starts if not s.tightened_rounds]
    assert len(first) == 1 and first[0].success, res.solver.start_rule
    assert "not run" in res.solver.start_rule
    spec, vehicle = res.spec, res.vehicle
    scen = [scenario_params(vehicle, run.params, s) for s in spec.all_scenarios()]
    pr = Problem(spec, scen, res.fc, res.before)
    screen = {"current": pr.penalised(np.clip(pr.v_current, pr.lo, pr.hi)),
              "classical rule": pr.penalised(pr.v_of(pr.in_bounds(simc_gains(run.params, res.fc,
                                                                               res.before))))}
    assert first[0].start == min(screen, key=screen.get)
    # it reaches the optimum both informed starts reach
    both = _paper_x_tune(replace(spec, starts="informed", multistart=0), run.params, res.before)
    objs = [s.objective_smooth for s in both.solver.starts if not s.tightened_rounds]
    assert first[0].objective_smooth <= min(objs) * (1 + 1e-4)
    # a start that does not converge (an iteration cap) brings in the other informed start
    capped = _paper_x_tune(replace(spec, max_iter=2, multistart=0), run.params, res.before)
    labels = [s.start for s in capped.solver.starts if not s.tightened_rounds]
    assert sorted(labels) == ["classical rule", "current"], capped.solver.start_rule
    assert "did not converge" in capped.solver.start_rule
