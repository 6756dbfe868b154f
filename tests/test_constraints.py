"""The one table of constraints: every check the hard model makes has a requirement, a unit and
a smooth counterpart in the NLP; the NLP's bounds and the verdict's rows come from it."""

import dataclasses
import math

import numpy as np
import pytest

from conftest import ROOT, good_result
from quadtune.model import AXES, FCConfig, Gains, load_vehicle
from quadtune.report.values import fmt
from quadtune.tuning.blocks import ENVELOPES, LIMIT_NAMES
from quadtune.tuning.constraints import (CONSTRAINTS, D_NOISE, ENVELOPE, SENSITIVITY, constraint,
                                         envelope_bounds, hard_checks, peak_sensitivity_bound)
from quadtune.tuning.defaults import CMD_TOL, OVERSHOOT_TOL_PCT
from quadtune.tuning.evaluate import evaluate
from quadtune.tuning.problem import Problem
from quadtune.tuning.spec import TuneSpec

VEHICLE = ROOT / "datasets" / "vehicles" / "paper_x.toml"


@pytest.fixture(scope="module")
def problem():
    vehicle = load_vehicle(VEHICLE)
    spec = TuneSpec(settling_time_s=0.8, overshoot_max=0.08, phase_margin_deg=40.0,
                    gain_margin_db=5.0, headroom=0.07, de_baseline=False)
    current = Gains.from_dict(vehicle.fc["gains"])
    return Problem(spec, [vehicle.physical_params()], FCConfig.from_vehicle(vehicle), current)


def test_every_check_evaluate_makes_is_a_row_of_the_table(problem):
    ev = evaluate(problem, problem.current, ["nominal"])[0]
    # settling asked for: all of them but the D noise, which needs a measured gyro spectrum
    assert list(ev.checks) == [c.name for c in CONSTRAINTS if c.smooth.kind != D_NOISE]
    without = dataclasses.replace(problem.spec, settling_time_s=None)
    assert "settling_time" not in hard_checks(without, ev.axes, (0.5, 0.5))


@pytest.mark.parametrize("c", CONSTRAINTS, ids=[c.name for c in CONSTRAINTS])
def test_each_constraint_has_a_requirement_and_a_smooth_counterpart(c):
    spec = TuneSpec(settling_time_s=0.8)
    text = c.requirement_text(spec, fmt)
    assert text and "{" not in text
    for value in c.limits(spec):
        assert fmt(value) in text
    assert c.smooth.kind in (ENVELOPE, SENSITIVITY, D_NOISE)
    if c.smooth.kind == ENVELOPE:   # one envelope group of the rollout blocks, bounded here
        assert c.smooth.limits in {tuple(g) for g in ENVELOPES}
        bounds = c.smooth.bounds(spec, {"headroom": 0.0, "overshoot": 0.0})
        assert set(bounds) == set(c.smooth.limits)
    else:
        assert c.smooth.limits == ()
    assert constraint(c.name) is c


def test_the_envelopes_and_their_bounds_are_the_tables():
    """Every envelope of the blocks and every bound of LIMIT_NAMES belongs to exactly one row."""
    owners = [c for c in CONSTRAINTS if c.smooth.kind == ENVELOPE]
    assert sorted(c.smooth.limits for c in owners) == sorted(tuple(g) for g in ENVELOPES)
    assert sorted(k for c in owners for k in c.smooth.limits) == sorted(LIMIT_NAMES)


def test_the_problem_reads_its_bounds_from_the_table(problem):
    spec = problem.spec
    want = {"overshoot": 1.08, "command_max": 0.93, "command_min": 0.07, "settle_band": 0.02}
    assert dict(zip(LIMIT_NAMES, problem.limits)) == pytest.approx(want, abs=1e-15)
    # |S| <= Ms: PM >= 2 asin(1 / (2 Ms)) and GM >= Ms / (Ms - 1), the tighter of the two
    ms = peak_sensitivity_bound(spec)
    gm = 10 ** (5.0 / 20)
    assert ms == pytest.approx(min(1 / (2 * math.sin(math.radians(20.0))), gm / (gm - 1)))
    assert 2 * math.degrees(math.asin(1 / (2 * ms))) >= 40.0 - 1e-9
    assert 20 * math.log10(ms / (ms - 1)) >= 5.0 - 1e-9
    assert problem.ms_max == ms
    problem.tighten({"headroom": 0.01, "overshoot": 0.02})
    try:
        assert dict(zip(LIMIT_NAMES, problem.limits)) == pytest.approx(
            {**want, "overshoot": 1.06, "command_max": 0.92, "command_min": 0.08}, abs=1e-15)
        assert envelope_bounds(spec, {"headroom": 0.01, "overshoot": 0.02}) == dict(
            zip(LIMIT_NAMES, problem.limits))
    finally:
        problem.tighten(None)


def test_hard_checks_at_their_limits():
    """Each check turns at the spec's value (with the tolerances of tuning/defaults.py)."""
    g0 = Gains.from_dict(load_vehicle(VEHICLE).fc["gains"])
    axes = good_result(g0, g0).results[0].after.axes
    spec = TuneSpec(settling_time_s=0.2, overshoot_max=0.02, phase_margin_deg=50.0,
                    gain_margin_db=10.0, headroom=0.05)

    def with_axis(field, **values):
        a = axes["pitch"]
        return {**axes, "pitch": dataclasses.replace(a, **{field: dataclasses.replace(
            getattr(a, field), **values)})}

    inside = (0.05 - CMD_TOL, 0.95 + CMD_TOL)
    assert all(hard_checks(spec, axes, inside).values())
    assert not hard_checks(spec, axes, (0.05 - 2 * CMD_TOL, 0.5))["no_motor_saturation"]
    assert not hard_checks(spec, axes, (0.5, 0.95 + 2 * CMD_TOL))["no_motor_saturation"]
    over = with_axis("metrics", overshoot_pct=2.0 + OVERSHOOT_TOL_PCT)
    assert hard_checks(spec, over, inside)["overshoot"]
    over = with_axis("metrics", overshoot_pct=2.0 + 2 * OVERSHOOT_TOL_PCT)
    assert not hard_checks(spec, over, inside)["overshoot"]
    for field, values, name in (("margins", {"phase_margin_deg": 49.9}, "phase_margin"),
                                ("margins", {"gain_margin_db": 9.9}, "gain_margin"),
                                ("margins", {"stable": False}, "stable"),
                                ("metrics", {"settling_time_s": math.nan}, "settling_time"),
                                ("metrics", {"settling_time_s": 0.21}, "settling_time")):
        checks = hard_checks(spec, with_axis(field, **values), inside)
        assert not checks[name] and sum(not ok for ok in checks.values()) == 1, name


def test_the_verdict_rows_come_from_the_table():
    from quadtune.app.verdict import constraint_checks

    g0 = Gains.from_dict(load_vehicle(VEHICLE).fc["gains"])
    tune = good_result(g0, g0, TuneSpec(settling_time_s=0.5))
    rows = constraint_checks(tune)   # no gyro spectrum: no D-noise row
    assert [r.constraint for r in rows] == [c.name for c in CONSTRAINTS if c.smooth.kind != D_NOISE]
    by = {r.constraint: r for r in rows}
    assert by["phase_margin"].requirement == "phase margin >= 45 deg on every loop"
    assert by["phase_margin"].unit == "deg" and by["phase_margin"].after_value == 50.0
    assert by["settling_time"].requirement == "within 2 % after 0.5 s"
    assert by["no_motor_saturation"].after_value == "0.5 .. 0.5"
    assert by["stable"].after_value is None and by["stable"].after_ok is True
    assert by["overshoot"].after_value == max(tune.results[0].after.axes[a].metrics.overshoot_pct
                                              for a in AXES)
    assert np.isfinite([by[k].after_value for k in ("gain_margin", "settling_time")]).all()
