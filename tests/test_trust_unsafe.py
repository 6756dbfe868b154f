"""Unsafe starts (issue 25, item 5): when the current gains violate the constraints, the tuner
first searches for gains that meet them (the constraint violation minimised), then the
objective; it proposes safe gains, or says which constraint no gains in the box meet and why.

The plant is the issue's case: the shipped racer (``racer_5in.toml``, its current gains) as
``quadtune tune`` fitted it from ``quadtune generate --vehicle racer_5in.toml`` recordings
(inertia, motor lag and delay of that fit), tuned for ``px4@1.16`` with a 100 g payload
scenario. Its current gains have 16 deg phase margin and saturate the motors."""

import dataclasses

import numpy as np
import pytest

import quadtune as qt
from conftest import ROOT, good_result
from quadtune.app.verdict import constraint_checks, verdict
from quadtune.identify.summary import FitQuality
from quadtune.model import FCConfig
from quadtune.tuning.feasible import Feasibility
from quadtune.tuning.tune import tune

RACER = ROOT / "datasets" / "vehicles" / "racer_5in.toml"
FITTED = {"inertia": np.diag([0.0011033, 0.0017061, 0.0020808]), "tau_motor": 0.0348956,
          "delay": 0.0054202}      # quadtune fit of the generated racer recordings (issue 25)


def racer_tune(**spec_settings):
    # IMU_GYRO_CUTOFF = 0 (PX4: filter off): the loop of the issue's case. With PX4's 40 Hz
    # default in the loop the racer's 25 Hz rate loop has no phase margin at all
    # (tests/test_filters.py, README "The firmware's filters in the loop")
    vehicle = qt.load_vehicle(RACER)
    vehicle = dataclasses.replace(vehicle, fc={**vehicle.fc, "params": {"IMU_GYRO_CUTOFF": 0.0}})
    params = vehicle.physical_params().replace(**FITTED)
    spec = qt.TuneSpec(firmware="px4@1.16", de_baseline=False, multistart=0, max_iter=40,
                       **spec_settings).with_payload(qt.Payload(0.1, (0.0, 0.0, 0.05)))
    current = qt.Gains.from_dict(vehicle.fc["gains"])
    return tune(vehicle, params, current, FCConfig.from_vehicle(vehicle), spec, safe_payload=False)


@pytest.mark.slow
def test_no_gains_in_the_box_is_said_with_the_constraint_and_the_reason():
    res = racer_tune()
    assert not res.safe and not res.improved
    f = res.feasibility
    assert f is not None and not f.found
    assert any("phase margin" in v for v in f.violated_before)
    assert f.unmet and all("in scenario" in u and "required" in u for u in f.unmet)
    assert any("motor lag" in r and "delay" in r and "crossover" in r for r in f.reasons)
    assert any("trust_factor" in b or "rate_i_min_fraction" in b for b in f.at_bounds)
    assert res.status.startswith("no safe gains found: the current gains violate")
    assert "no gains in the box meet" in res.status and "do not flash" in res.status
    assert res.to_dict()["feasibility"]["summary"] == f.summary()


@pytest.mark.slow
def test_safe_gains_are_found_from_unsafe_ones_when_the_box_allows():
    res = racer_tune(trust_factor=8.0, rate_i_min_fraction=0.1)
    assert res.safe and res.improved
    assert not all(r.before.ok for r in res.results)           # the current gains are unsafe
    assert all(r.after.ok for r in res.results)                # the proposal is not
    assert res.feasibility is not None and res.feasibility.found
    assert res.status.startswith("safe gains found: the current gains violate")


def _unsafe_before(spec=None):
    """A TuneResult whose current gains fail the phase margin and whose proposal holds every
    check at a higher objective."""
    base = good_result(qt.Gains(*[qt.AxisGains(angle_p=5.0, rate_p=0.1, rate_i=0.1)] * 3),
                       qt.Gains(*[qt.AxisGains(angle_p=4.0, rate_p=0.08, rate_i=0.1)] * 3), spec)
    before = dataclasses.replace(base.results[0].before,
                                 checks={**base.results[0].before.checks, "phase_margin": False})
    result = dataclasses.replace(base.results[0], before=before)
    return dataclasses.replace(base, results=[result], objective_before=0.5, objective_after=0.6)


def test_safe_gains_for_unsafe_ones_may_be_flashed_at_a_higher_objective():
    from quadtune.report.runfolder import FirmwareRounding

    tune_result = _unsafe_before()
    files = {"px4": FirmwareRounding(format="px4", file="px4.params", sha256=None,
                                     tau_unit_nm=None, firmware="px4@1.16")}
    v = verdict(tune_result, constraint_checks(tune_result), files,
                FitQuality(passed=True, tunable=True, reasons=[]))
    assert v.flash, v.reasons
    assert "the current gains violate phase margin" in v.headline and "1.200 x" in v.headline


def test_no_feasible_gains_is_a_reason_not_to_flash():
    from quadtune.report.runfolder import FirmwareRounding

    tune_result = _unsafe_before()
    none = Feasibility(found=False, gains=tune_result.before, v=np.zeros(1),
                       violated_before=("phase margin in scenario 'nominal'",),
                       unmet=("phase margin in scenario 'nominal' (roll 40.0 deg, 45 deg "
                              "required)",), at_bounds=(), reasons=("a reason",),
                       status="Solve_Succeeded", iterations=10, violation=0.3, seconds=1.0)
    tune_result = dataclasses.replace(tune_result, after=tune_result.before, improved=False,
                                      safe=False, feasibility=none, objective_after=0.5)
    files = {"px4": FirmwareRounding(format="px4", file="px4.params", sha256=None,
                                     tau_unit_nm=None, firmware="px4@1.16")}
    v = verdict(tune_result, constraint_checks(tune_result), files,
                FitQuality(passed=True, tunable=True, reasons=[]))
    assert not v.flash and "No gains in the tuning's box" in v.headline
    assert none.summary() in v.reasons
