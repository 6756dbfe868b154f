"""A payload interval in the spec, and the largest safe payload.

The interval's proposal is checked at 11 evenly spaced payloads on the hard model; the largest
safe payload is checked against a bisection with the independent numpy model
(``tests/reference_numpy.py``) on the time-domain constraints (motor headroom, overshoot).
"""

import math

import numpy as np
import pytest

from quadtune.model import AXES, FCConfig, Gains, InputError, Payload, load_vehicle
from quadtune.tuning.evaluate import evaluate
from quadtune.tuning.payload_range import PayloadCheck, RangeCheck, holds_payload, range_masses
from quadtune.tuning.safe_payload import lift_limit_kg
from quadtune.tuning.spec import Scenario, TuneSpec, scenario_params
from quadtune.tuning.search import tune

import reference_numpy
from conftest import ROOT

VEHICLE = ROOT / "datasets" / "vehicles" / "paper_x.toml"


def test_spec_payload_interval_schema():
    spec = TuneSpec(payload_mass_kg=[0.0, 0.2])
    assert spec.payload_mass_kg == (0.0, 0.2)
    assert TuneSpec.from_dict(spec.to_dict()) == spec
    masses = [s.payload.mass for s in spec.all_scenarios() if s.payload is not None]
    assert masses == pytest.approx([0.1, 0.2])  # ends (0: the nominal) and midpoint
    assert TuneSpec(payload_mass_kg=0.1).payload_mass_kg == (0.1, 0.1)
    for bad in ([0.2, 0.1], [-0.1, 0.1], [0, 0.1, 0.2], "heavy"):
        with pytest.raises(InputError) as exc:
            TuneSpec(payload_mass_kg=bad)
        assert exc.value.field == "payload_mass_kg"
    grid = range_masses((0.0, 0.2))
    assert grid.size == 11 and grid[0] == 0.0 and grid[-1] == pytest.approx(0.2)


def test_worst_payload_is_the_violating_then_the_costliest():
    def check(m, ok, obj, failed=()):
        return PayloadCheck(mass_kg=m, lift_ok=True, ok=ok, failed=failed, objective=obj)

    rc = RangeCheck(mass_kg=(0, 0.2), offset_m=(0, 0, 0), checks=[
        check(0.0, True, 1.0), check(0.1, False, 1.1, ("overshoot",)), check(0.2, True, 1.5)])
    assert not rc.ok and rc.worst(1.0) == [(0.1, (0.0, 0.0, 0.0))]
    rc = RangeCheck(mass_kg=(0, 0.2), offset_m=(0, 0, 0),
                    checks=[check(0.0, True, 1.0), check(0.1, True, 1.5)])
    assert rc.ok and rc.worst(1.0) == [(0.1, (0.0, 0.0, 0.0))]  # 50 % above the solved worst case
    assert rc.worst(1.5) == []                   # the solved worst case is the worst
    # per offset the point that misses a check by more, the worst offset first
    box = [PayloadCheck(mass_kg=m, offset_m=(x, 0.0, 0.05), lift_ok=True, ok=False,
                        failed=("overshoot",), objective=obj, violation=v)
           for m, x, obj, v in ((0.2, -0.02, 1.0, 0.3), (0.1, -0.02, 1.3, 0.2),
                                (0.2, 0.02, 1.2, 0.1))]
    rc = RangeCheck(mass_kg=(0, 0.2), offset_m=((-0.02, 0.02), 0.0, 0.05), checks=box)
    assert rc.worst(1.0) == [(0.2, (-0.02, 0.0, 0.05)), (0.2, (0.02, 0.0, 0.05))]


def test_lift_limit_is_where_the_lift_check_turns():
    vehicle = load_vehicle(VEHICLE)
    m = lift_limit_kg(vehicle, (0, 0, 0.05), 0.05)
    assert m > 0
    assert vehicle.lift_check(Payload(m, (0, 0, 0.05)), 0.05).ok
    assert not vehicle.lift_check(Payload(m + 0.01, (0, 0, 0.05)), 0.05).ok


@pytest.fixture(scope="module")
def ranged():
    vehicle = load_vehicle(VEHICLE)
    base = vehicle.physical_params()
    current = Gains.from_dict(vehicle.fc["gains"])
    # margins relaxed so that the time-domain constraints bound the payload (the reference
    # model below checks those)
    spec = TuneSpec(payload_mass_kg=(0.0, 0.2), de_baseline=False, phase_margin_deg=30.0,
                    gain_margin_db=3.0)
    return vehicle, base, current, spec, tune(vehicle, base, current, spec=spec, families=False)


@pytest.mark.slow
def test_interval_proposal_holds_on_eleven_payloads(ranged):
    vehicle, base, current, spec, res = ranged
    assert res.safe
    assert res.payload_range is not None and res.payload_range.ok
    # checked here again, independently of the search's own bookkeeping
    from quadtune.tuning.problem import Problem
    scen = [Scenario("nominal") if m == 0 else Scenario("p", Payload(float(m), spec.payload_offset_m))
            for m in np.linspace(0.0, 0.2, 11)]
    problem = Problem(spec, [base] * 3, res.fc, current)  # the tune's shape: compiled
    evals = evaluate(problem.for_plants([scenario_params(vehicle, base, s) for s in scen]),
                     res.after, [s.name for s in scen])
    for e in evals:
        assert e.ok, (e.name, e.checks)
    solved = max(r.after.objective for r in res.results)
    # the reported objective is the worst case over the interval (within the added tolerance)
    assert max(e.objective for e in evals) <= solved * 1.01 + 1e-12
    d = res.to_dict()
    assert d["payload_range"]["ok"] and len(d["payload_range"]["checks"]) == 11
    assert d["spec"]["payload_mass_kg"] == [0.0, 0.2]


def _reference_holds(vehicle, gains, fc, spec, options, mass):
    """Motor headroom and overshoot of the standard steps on the numpy model."""
    p = vehicle.physical_params(Payload(mass, spec.payload_offset_m) if mass > 0 else None)
    n = int(round(spec.duration_s / fc.dt))
    for i, axis in enumerate(AXES):
        sp = np.zeros((n, 4))
        sp[:, 3] = p.mass * p.g
        step = math.radians(spec.step_deg[axis])
        sp[:, i] = step
        y, _ = reference_numpy.closed_loop_simulate(p.to_vector(), gains.to_vector(),
                                                    fc.to_vector(), sp, options=options)
        cmd = y[:, [reference_numpy.OUTPUT_NAMES.index(f"cmd_{k}") for k in range(1, 5)]]
        ang = y[:, reference_numpy.OUTPUT_NAMES.index(axis)]
        if cmd.max() > 1 - spec.headroom + 1e-6 or cmd.min() < spec.headroom - 1e-6:
            return False
        if ang.max() / step - 1 > spec.overshoot_max + 5e-4:
            return False
    return True


@pytest.mark.slow
def test_largest_safe_payload_against_the_reference_model(ranged):
    vehicle, base, current, spec, res = ranged
    sp = res.largest_safe_payload
    assert sp is not None and res.to_dict()["largest_safe_payload_kg"]["after"] == sp.after
    assert sp.after is not None and sp.after >= 0.2 - sp.tolerance_kg  # holds the interval
    fc = FCConfig.from_vehicle(vehicle)
    from quadtune.tuning.problem import Problem
    problem = Problem(spec, [base] * 3, fc, current)
    # the loops bound the payload, not the lift: a step's differential thrust on top of the
    # heavier hover reaches the motors' headroom (about 0.61 kg) long before the hover thrust
    # alone does (the lift limit, about 1.77 kg)
    assert sp.after < sp.lift_limit_kg - 2 * sp.tolerance_kg, (sp.after, sp.lift_limit_kg)
    # so just above the answer the hard model fails on a time-domain check (not on the margins,
    # which the reference below does not see)
    above = sp.after + 2 * sp.tolerance_kg
    ev = evaluate(problem.for_plants([scenario_params(vehicle, base, Scenario("p", Payload(above, spec.payload_offset_m)))]),
                  res.after, ["p"])[0]
    failed = {k for k, v in ev.checks.items() if not v}
    assert failed and failed <= {"no_motor_saturation", "overshoot"}, failed
    assert not holds_payload(problem, vehicle, base, res.after, above, spec.payload_offset_m)
    lo, hi = 0.0, sp.lift_limit_kg
    assert _reference_holds(vehicle, res.after, fc, spec, res.model_options, lo)
    while hi - lo > sp.tolerance_kg:
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if _reference_holds(vehicle, res.after, fc, spec, res.model_options, mid) else (lo, mid)
    assert abs(lo - sp.after) <= 2 * sp.tolerance_kg, (lo, sp.after)


def test_check_margins_agree_with_python_control():
    """The checks' direct evaluation of L against python-control's state space (bode.csv's)."""
    import control

    from quadtune.tuning.defaults import DISK_MARGIN_STRIDE
    from quadtune.tuning.margins import (frequency_grid, hover_loop_margins, loop_response,
                                         loop_transfer, margins_from_response)

    vehicle = load_vehicle(VEHICLE)
    fc = FCConfig.from_vehicle(vehicle)
    current = Gains.from_dict(vehicle.fc["gains"])
    omega = frequency_grid(fc)
    for payload in (None, Payload(0.3, (0.02, 0.0, 0.05))):
        p = vehicle.physical_params(payload)
        for gains in (current, Gains.from_vector(current.to_vector() * 1.8)):
            fast = hover_loop_margins(p, gains, fc)
            for axis in AXES:
                lt = loop_transfer(p, gains, fc, axis)
                ref = margins_from_response(omega, loop_response(lt, omega))
                dm = float(np.min(control.disk_margins(lt, omega[::DISK_MARGIN_STRIDE])[0]))
                m = fast[axis]
                assert m.gain_margin_db == pytest.approx(ref.gain_margin_db, rel=1e-8, abs=1e-8)
                assert m.phase_margin_deg == pytest.approx(ref.phase_margin_deg, rel=1e-8, abs=1e-8)
                assert m.crossover_hz == pytest.approx(ref.crossover_hz, rel=1e-8, nan_ok=True)
                assert m.disk_margin == pytest.approx(dm, rel=1e-6)
