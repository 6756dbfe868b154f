"""Tuning for a firmware: the NLP stays inside the firmware's parameter ranges, the model runs its
controller structure, the rounded file values are what the final checks simulate, and FLASH
never stands beside a value the firmware would refuse."""

from dataclasses import replace

import numpy as np
import pytest

from conftest import ROOT, good_result
from quadtune.firmware.base import parse_firmware
from quadtune.firmware.propose import physical_gains_of, propose
from quadtune.model import FCConfig, Gains, InputError, Payload, load_vehicle
from quadtune.tuning.defaults import FAMILY_MAX_ITER
from quadtune.tuning.firmware_check import gain_limits, structure_options
from quadtune.tuning.tune import TuneSpec, tune

RACER = ROOT / "datasets" / "vehicles" / "racer_5in.toml"
FAST = TuneSpec(de_baseline=False, multistart=0, duration_s=1.0)


@pytest.fixture(scope="module")
def racer():
    return load_vehicle(RACER)


def _tune(vehicle, spec):
    return tune(vehicle, vehicle.physical_params(), Gains.from_dict(vehicle.fc["gains"]),
                FCConfig.from_vehicle(vehicle), spec)


def test_spec_names_a_known_firmware():
    assert TuneSpec(firmware="Betaflight@4.5").firmware == "betaflight@4.5"
    with pytest.raises(InputError, match="unknown firmware"):
        TuneSpec(firmware="inav@7")
    with pytest.raises(InputError):
        TuneSpec(firmware=4.5)
    # the schema carries it through result.json
    assert TuneSpec.from_dict(TuneSpec(firmware="px4@1.15").to_dict()).firmware == "px4@1.15"


def test_structure_of_each_firmware(racer):
    assert structure_options(None) == {}
    assert structure_options("ardupilot@4.5", racer)["d_term"] == "error"
    assert structure_options("betaflight@4.5", racer)["d_term"] == "measurement"


@pytest.mark.slow
@pytest.mark.parametrize("firmware", ["betaflight@4.5", "px4@1.15", "ardupilot@4.5"])
def test_racer_tuned_for_its_firmware_is_flashable(racer, firmware):
    spec = replace(FAST, firmware=firmware,
                   scenarios=(FAST.with_payload(Payload(0.05, (0, 0, 0.02))).scenarios))
    res = _tune(racer, spec)
    assert len(res.firmware) == 1 and res.firmware[0].target
    check = res.firmware[0]
    # every written value inside the firmware's range (its own definitions)
    off = ("_FLTT", "_FLTE")   # ArduPilot: 0 turns these filters off (AC_PID::get_filt_alpha)
    for row in check.file.parameters:
        if not isinstance(row.written, (int, float)) or (row.name.endswith(off) and row.written == 0):
            continue
        assert row.minimum is None or row.written >= row.minimum - 1e-9, row
        assert row.maximum is None or row.written <= row.maximum + 1e-9, row
    # the NLP respected the ranges: the proposal lies in the representable box
    for (axis, field), (low, high) in gain_limits(racer, firmware).items():
        if field in spec.variables:
            v = getattr(getattr(res.after, axis), field)
            assert low * (1 - 1e-6) <= v <= high * (1 + 1e-6), (axis, field, v, low, high)
    # what the file flies is what was checked
    flown = physical_gains_of(check.file)
    assert np.allclose(flown.to_vector(), check.flown.to_vector())
    if res.safe and res.improved:
        assert check.file.representable, check.file.problems
        assert check.checks_hold in (None, True)
    # the checked model ran the firmware's structure
    assert res.model_options.d_term == structure_options(firmware, racer)["d_term"]


def test_rounding_to_zero_is_a_problem(racer):
    g = Gains.from_dict(racer.fc["gains"])
    tiny = g.replace_axis("roll", rate_i=1e-6)   # Betaflight's integer i_roll rounds this to 0
    file = propose(racer, tiny, "betaflight@4.5")
    assert not file.representable
    assert any(p.parameter == "i_roll" for p in file.problems)
    flown = physical_gains_of(file)
    assert flown.roll.rate_i == 0.0   # the term the quad no longer has


def test_no_flash_beside_a_refused_value():
    """The main job's vehicle: its yaw needs p_yaw far above Betaflight's 250, so the verdict
    may flash PX4's file but never Betaflight's."""
    from quadtune.app.verdict import verdict
    from quadtune.report.runfolder import FirmwareRounding

    good = FirmwareRounding(format="px4", file="px4.params", sha256=None, tau_unit_nm=None,
                            firmware="px4@1.16")
    bad = FirmwareRounding(format="betaflight", file="betaflight_cli.txt", sha256=None,
                           tau_unit_nm=None, matches_proposal=False, mismatched=["p_yaw"],
                           problems=["p_yaw = 796 [0, 250]: above the maximum"],
                           firmware="betaflight@4.5")
    from quadtune.identify.summary import FitQuality

    g0 = Gains.from_dict(load_vehicle(RACER).fc["gains"])
    result = good_result(g0, g0.replace_axis("roll", rate_p=0.31))
    fitted = FitQuality(passed=True, tunable=True)
    v = verdict(result, [], {"px4": good, "betaflight": bad}, fitted)
    assert v.flash and "px4.params" in v.headline and "betaflight_cli.txt" in v.headline
    assert any("DO NOT FLASH betaflight_cli.txt" in r and "p_yaw" in r for r in v.reasons)
    # a target firmware whose file cannot hold the proposal: no FLASH at all
    v = verdict(result, [], {"betaflight": replace(bad, target=True), "px4": good}, fitted)
    assert not v.flash
    # rounded values that fail a check: no FLASH for that file
    failing = replace(good, rounded=True, flown_checks_hold=False,
                      flown_failing=["overshoot in scenario 'nominal'"])
    v = verdict(result, [], {"px4": failing}, fitted)
    assert not v.flash and any("rounded values fail" in r for r in v.reasons)


def test_parse_firmware_lists_known_versions():
    with pytest.raises(InputError) as exc:
        parse_firmware("betaflight@9.9")
    assert "betaflight@4.5" in str(exc.value)


def test_motor_curve_sets_the_slope_at_hover(tmp_path):
    """A measured curve T = T_max x^2 (props: thrust ~ command^2) has slope 2 sqrt(T_h T_max)
    at the hover thrust T_h, not the linear span: the files carry the gains for that slope."""
    from quadtune.tuning.firmware_check import thrust_curve_of

    text = RACER.read_text()
    x = np.linspace(0, 1, 11)
    curve = ", ".join(f"[{v:.3f}, {12.0 * v * v:.5f}]" for v in x)
    curved = tmp_path / "racer_curve.toml"
    curved.write_text(text.replace("[motor]\n", f"[motor]\nthrust_curve = [{curve}]\n", 1))
    v_lin, v_curve = load_vehicle(RACER), load_vehicle(curved)
    assert thrust_curve_of(v_lin) is None and thrust_curve_of(v_curve) is not None
    g = Gains.from_dict(v_lin.fc["gains"])
    lin = propose(v_lin, g, "betaflight@4.5")
    cur = propose(v_curve, g, "betaflight@4.5", thrust_curve=thrust_curve_of(v_curve))
    hover = v_lin.physical_params().hover_thrust().mean()
    expected = 2 * np.sqrt(hover * 12.0) / 12.0          # slope at hover / linear span
    ratio = (cur.normalisation.torque_per_command["roll"]
             / lin.normalisation.torque_per_command["roll"])
    assert ratio == pytest.approx(expected, rel=0.03)
    # more torque per command: smaller firmware numbers for the same physical gains
    p_lin = {r.name: r.exact for r in lin.parameters}["p_roll"]
    p_cur = {r.name: r.exact for r in cur.parameters}["p_roll"]
    assert p_cur == pytest.approx(p_lin / ratio, rel=1e-6)
    with pytest.raises(InputError, match="thrust_curve"):
        bad = tmp_path / "bad.toml"
        bad.write_text(text.replace("[motor]\n", "[motor]\nthrust_curve = [[0, 1], [0.5, 0.5], [1, 2]]\n", 1))
        load_vehicle(bad)


def test_default_run_gives_each_family_its_own_proposal(racer):
    """Without --firmware (issue 23): the racer's physical optimum fits no file (angle P above
    PX4's and ArduPilot's 12 1/s, roll and pitch angle P apart where Betaflight stores one), so
    each family is re-solved inside its box; the file Betaflight then holds is in range, passes
    every check and beats the current gains, and a file that does not says why."""
    spec = replace(FAST, scenarios=(FAST.with_payload(Payload(0.05, (0, 0, 0.02))).scenarios))
    res = _tune(racer, spec)
    assert res.improved and res.safe
    by_family = {c.file.firmware: c for c in res.firmware}
    assert set(by_family) == {"px4", "betaflight", "ardupilot"}
    unbounded = [propose(racer, res.after, c.label) for c in res.firmware]
    assert all(not f.representable for f in unbounded)    # the case the issue describes
    flashable = []
    for c in res.firmware:
        assert c.source == "family box"
        if c.reason:       # no gains in the box pass: the file says why, in physical terms
            assert "torque per unit command" in c.reason or "fail" in c.reason, c.reason
            assert any(c.reason in line for line in c.file.header)
            continue
        assert c.file.representable and c.checks_hold is True, (c.label, c.file.problems)
        assert c.objective < res.objective_before and c.box_cost >= 1 - 1e-6
        for (axis, field), (low, high) in gain_limits(racer, c.label).items():
            v = getattr(getattr(c.file.proposal, axis), field)
            assert low * (1 - 1e-6) <= v <= high * (1 + 1e-6), (c.label, axis, field, v)
        assert np.allclose(physical_gains_of(c.file).to_vector(), c.flown.to_vector())
        flashable.append(c.file.firmware)
    # --firmware betaflight finds gains on this vehicle: so does this. PX4's default 40 Hz
    # IMU_GYRO_CUTOFF leaves this 28 Hz rate loop no phase margin: --firmware px4 finds no safe
    # gains either (issue 23 item 2), and the family's file says why
    assert "betaflight" in flashable
    assert "px4" not in flashable and by_family["px4"].reason
    # a capped re-solve that ends outside the smooth constraints gets no tightened re-solves
    # (they cannot reach what it did not): one solve, and the file holds where it stopped
    runs = {r.firmware: r for r in res.solver.families}
    for label in ("px4@1.16", "ardupilot@4.5"):
        assert runs[label].resolved and runs[label].iterations <= FAMILY_MAX_ITER, runs[label]
    # gains.json shows each family's proposal and what its box costs
    fam = res.gains_dict()["families"]
    assert fam["betaflight"]["source"] == "family box"
    assert fam["betaflight"]["box_cost"] >= 1 - 1e-6
    # families=False: every file holds the optimum, as before
    plain = tune(racer, racer.physical_params(), Gains.from_dict(racer.fc["gains"]),
                 FCConfig.from_vehicle(racer), spec, families=False)
    assert all(c.source == "proposal" and not c.file.representable for c in plain.firmware)


@pytest.mark.parametrize("firmware", ["px4@1.16", "betaflight@4.5", "ardupilot@4.5"])
def test_in_box_moves_gains_into_what_the_firmware_stores(racer, firmware):
    """The start of a family's re-solve: every gain in its range, shared gains equal, one D
    cutoff where the firmware has one; then the file holds it (rounding aside)."""
    from quadtune.firmware.propose import controller_structure, in_box, physical_bounds

    g = Gains.from_dict(racer.fc["gains"])
    wild = (g.replace_axis("roll", angle_p=30.0, d_cutoff_hz=250.0)
             .replace_axis("pitch", angle_p=7.0, d_cutoff_hz=80.0)
             .replace_axis("yaw", rate_p=5.0, d_cutoff_hz=300.0))
    assert not propose(racer, wild, firmware).representable
    boxed = in_box(racer, wild, firmware)
    bounds = physical_bounds(racer, firmware)
    for axis in ("roll", "pitch", "yaw"):
        for field, r in bounds.axis(axis).items():
            v = getattr(getattr(boxed, axis), field)
            assert r.low - 1e-12 <= v <= r.high + 1e-12, (axis, field, v)
    structure = controller_structure(firmware)
    for field in structure.shared_roll_pitch:
        assert getattr(boxed.roll, field) == getattr(boxed.pitch, field)
    cutoffs = {getattr(boxed, a).d_cutoff_hz for a in ("roll", "pitch", "yaw")}
    if structure.shared_d_cutoff:      # PX4 IMU_DGYRO_CUTOFF, Betaflight dterm_lpf1_static_hz
        assert len(cutoffs) == 1, cutoffs
    assert propose(racer, boxed, firmware).representable, propose(racer, boxed, firmware).problems


def test_a_family_re_solve_gives_up_only_by_stopping(racer):
    """A family's re-solve gives up once IPOPT's objective stays above what its file must beat
    while the iterate is outside the smooth constraints: the callback stops IPOPT there (the
    racer's current gains, with ArduPilot's D on the error, saturate the motors), and without a
    threshold it changes nothing: the same iterates, the same answer."""
    from quadtune.tuning.defaults import FAMILY_GIVE_UP_ITER, FAMILY_INFEASIBLE_TOL
    from quadtune.tuning.problem import GAVE_UP, Problem
    from quadtune.tuning.spec import scenario_params

    fw = "ardupilot@4.5"
    spec = replace(FAST, max_iter=FAMILY_MAX_ITER,
                   scenarios=(FAST.with_payload(Payload(0.05, (0, 0, 0.02))).scenarios))
    problem = Problem(spec, [scenario_params(racer, racer.physical_params(), s)
                             for s in spec.all_scenarios()], FCConfig.from_vehicle(racer),
                      Gains.from_dict(racer.fc["gains"]), limits=gain_limits(racer, fw),
                      structure=structure_options(fw, racer), parallel=1)
    v0 = problem.v_current
    assert problem.constraint_violation(v0) > FAMILY_INFEASIBLE_TOL
    stopped = problem.solve(v0, give_up_above=0.0)     # every objective is above 0
    assert stopped.status == GAVE_UP and not stopped.success
    assert stopped.iterations < FAMILY_GIVE_UP_ITER <= FAMILY_MAX_ITER
    assert problem.constraint_violation(stopped.v) > FAMILY_INFEASIBLE_TOL
    plain, never = problem.solve(v0), problem.solve(v0, give_up_above=np.inf)
    assert never.status == plain.status != GAVE_UP
    assert never.iterations == plain.iterations and np.array_equal(never.v, plain.v)
