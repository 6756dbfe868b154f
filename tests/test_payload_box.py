"""A payload offset box in the spec (mass interval x offset box), its physics, and the
safe-payload search against a plain bisection.

Physics: a payload at a horizontal offset ``r`` from the centre of gravity adds the torque
``m g r`` the motors must hold at hover, so on an X quad (rotors at ``(+-a, +-a)``) the hover
thrusts spread by ``m g (|x| + |y|) / (2 a)``: zero at the centre, linear in the offset, largest
at the box's corners (and the lift limit lowest there).
"""

import itertools
import json

import numpy as np
import pytest

from quadtune.model import FCConfig, Gains, InputError, Payload, load_vehicle
from quadtune.tuning import payload_range
from quadtune.tuning.evaluate import evaluate
from quadtune.tuning.payload_range import (holds_payload, largest_safe_payload, lift_limit_kg,
                                           range_masses, range_offsets)
from quadtune.tuning.problem import Problem
from quadtune.tuning.search import tune
from quadtune.tuning.spec import Scenario, TuneSpec, payload_scenario, scenario_params

from conftest import ROOT

VEHICLE = ROOT / "datasets" / "vehicles" / "paper_x.toml"
BOX = [[-0.02, 0.02], 0.0, 0.05]


def test_offset_box_schema(tmp_path):
    spec = TuneSpec(payload_mass_kg=[0.0, 0.2], payload_offset_m=BOX)
    assert spec.payload_offset_m == ((-0.02, 0.02), 0.0, 0.05)
    assert spec.payload_offset_is_range and spec.payload_offset_centre_m == (0.0, 0.0, 0.05)
    d = spec.to_dict()
    assert d["payload_offset_m"] == BOX
    assert TuneSpec.from_dict(json.loads(json.dumps(d))) == spec
    # the TOML spelling of datasets/tune_spec.toml
    path = tmp_path / "spec.toml"
    path.write_text("payload_mass_kg = [0.0, 0.2]\npayload_offset_m = [[-0.02, 0.02], [0, 0], 0.05]\n")
    assert TuneSpec.from_toml(path) == spec        # [0, 0] is the point 0
    # the fixed scenarios sit at the centre; the check covers the centre and both ends
    assert {s.payload.offset for s in spec.all_scenarios() if s.payload} == {(0.0, 0.0, 0.05)}
    assert range_offsets(spec) == ((0.0, 0.0, 0.05), (-0.02, 0.0, 0.05), (0.02, 0.0, 0.05))
    box2 = TuneSpec(payload_offset_m=[[-0.02, 0.02], [-0.01, 0.03], 0.05])
    offsets = range_offsets(box2)
    assert offsets[0] == pytest.approx((0.0, 0.01, 0.05)) and len(offsets) == 5
    assert set(offsets[1:]) == set(itertools.product((-0.02, 0.02), (-0.01, 0.03), (0.05,)))
    assert range_offsets(TuneSpec()) == ((0.0, 0.0, 0.05),)
    # scenario names tell offsets apart
    assert payload_scenario(0.2, (0.02, 0, 0.05), True).name != payload_scenario(0.2, (-0.02, 0, 0.05), True).name


@pytest.mark.parametrize("bad, field, words", [
    ([0.0, 0.05], "payload_offset_m", ("[m]", "[min, max]")),
    ([[0.02, -0.02], 0.0, 0.05], "payload_offset_m.x", ("[m]", "min <= max")),
    ([0.0, [0.0, 0.01, 0.02], 0.05], "payload_offset_m.y", ("[m]", "[min, max]")),
    ([0.0, 0.0, "low"], "payload_offset_m.z", ("[m]",)),
    ([[0.0, 9.0], 0.0, 0.0], "payload_offset_m", ("5 m",)),
])
def test_offset_box_refused_naming_field_unit_and_form(bad, field, words):
    with pytest.raises(InputError) as exc:
        TuneSpec(payload_offset_m=bad)
    assert exc.value.field == field
    for w in words:
        assert w in str(exc.value)


def test_offset_payload_torque_spreads_the_hover_thrusts():
    vehicle = load_vehicle(VEHICLE)
    a = float(np.mean(np.abs(vehicle.physical_params().rotor_xy)))  # rotors at (+-a, +-a)
    m, g, z = 0.2, vehicle.physical_params().g, 0.05

    def spread(x, y):
        return float(np.ptp(vehicle.physical_params(Payload(m, (x, y, z))).hover_thrust()))

    assert spread(0.0, 0.0) == pytest.approx(0.0, abs=1e-12)
    for x, y in ((0.01, 0.0), (0.02, 0.0), (0.0, -0.02), (0.02, 0.02), (-0.015, 0.005)):
        assert spread(x, y) == pytest.approx(m * g * (abs(x) + abs(y)) / (2 * a), rel=1e-9)
    # over a box the spread and the lift limit are extreme at a corner
    xs, ys = np.linspace(-0.02, 0.02, 5), np.linspace(-0.01, 0.03, 5)
    grid = [(x, y) for x in xs for y in ys]
    corners = set(itertools.product((xs[0], xs[-1]), (ys[0], ys[-1])))
    spreads = [spread(x, y) for x, y in grid]
    assert grid[int(np.argmax(spreads))] in corners
    lifts = {(x, y): lift_limit_kg(vehicle, (x, y, z), 0.05) for x, y in [(0.0, 0.01)] + sorted(corners)}
    assert min(lifts, key=lifts.get) in corners
    assert lifts[(0.02, 0.03)] < lifts[(0.0, 0.01)]


def _plain_bisection(problem, vehicle, base, gains, offset, tol, cap):
    """The bisection as it was: one hard-model check per step, nothing reused."""
    def holds(mass):
        sc = payload_scenario(mass, offset) if mass > 0 else Scenario("nominal")
        if not vehicle.lift_check(sc.payload, problem.spec.headroom).ok:
            return False
        return evaluate(problem.for_plants([scenario_params(vehicle, base, sc)]), gains,
                        [sc.name])[0].ok

    if not holds(0.0):
        return None
    if holds(cap):
        return cap
    lo, hi = 0.0, cap
    while hi - lo > tol:
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if holds(mid) else (lo, mid)
    return lo


@pytest.mark.slow
def test_safe_payload_search_is_the_plain_bisection_with_fewer_checks():
    vehicle = load_vehicle(VEHICLE)
    base = vehicle.physical_params()
    current = Gains.from_dict(vehicle.fc["gains"])
    spec = TuneSpec(payload_mass_kg=(0.0, 0.2), payload_offset_m=BOX, de_baseline=False,
                    phase_margin_deg=30.0, gain_margin_db=3.0)
    problem = Problem(spec, [base] * 3, FCConfig.from_vehicle(vehicle), current)
    tol = 0.005
    gain_sets = [current, Gains.from_vector(current.to_vector() * 0.8),
                 Gains.from_vector(current.to_vector() * 1.2)]
    found = 0
    for gains in gain_sets:
        for offset in range_offsets(spec):
            cap = lift_limit_kg(vehicle, offset, spec.headroom, tol)
            want = _plain_bisection(problem, vehicle, base, gains, offset, tol, cap)
            before = len(payload_range._CHECKS.get(problem, {}))
            got = largest_safe_payload(problem, vehicle, base, gains, offset, tol, cap)
            made = len(payload_range._CHECKS.get(problem, {})) - before
            assert got == want, (gains, offset, got, want)  # the same value, to the last bit
            if want is not None:
                found += 1
                assert holds_payload(problem, vehicle, base, gains, want, offset)
                assert made <= 9  # the plain bisection makes ceil(log2(cap / tol)) + 2 = 11
    assert found >= 3
