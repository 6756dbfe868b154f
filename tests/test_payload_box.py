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

from quadtune.model import GAIN_NAMES, FCConfig, Gains, InputError, Payload, load_vehicle
from quadtune.tuning import payload_range
from quadtune.tuning.evaluate import evaluate
from quadtune.tuning.payload_range import holds_payload, range_masses, range_offsets
from quadtune.tuning.safe_payload import largest_safe_payload, lift_limit_kg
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
    # the example documented (commented out) in datasets/tune_spec.toml
    doc = (ROOT / "datasets" / "tune_spec.toml").read_text(encoding="utf-8")
    path.write_text(doc.replace("# payload_mass_kg =", "payload_mass_kg =")
                    .replace("# payload_offset_m =", "payload_offset_m ="), encoding="utf-8")
    assert TuneSpec.from_toml(path).payload_offset_m == ((-0.02, 0.02), 0.0, 0.05)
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
def test_safe_payload_search_is_the_plain_bisection_with_fewer_checks(monkeypatch):
    vehicle = load_vehicle(VEHICLE)
    base = vehicle.physical_params()
    current = Gains.from_dict(vehicle.fc["gains"])
    spec = TuneSpec(payload_mass_kg=(0.0, 0.2), payload_offset_m=BOX, de_baseline=False,
                    phase_margin_deg=30.0, gain_margin_db=3.0)
    problem = Problem(spec, [base] * 3, FCConfig.from_vehicle(vehicle), current)
    tol = 0.005
    calls = []

    def counted(*args):
        calls.append(1)
        return evaluate(*args)

    monkeypatch.setattr(payload_range, "evaluate", counted)
    def scaled(**factors):  # gain name ending -> factor on every axis
        v = current.to_vector().copy()
        for i, name in enumerate(GAIN_NAMES):
            v[i] *= factors.get(name.split(".")[1], 1.0)
        return Gains.from_vector(v)

    # the current gains overshoot (None); slower angle loops hold
    gain_sets = [current, scaled(angle_p=0.7), scaled(angle_p=0.5),
                 scaled(angle_p=0.6, rate_p=1.3)]
    found = 0
    for gains in gain_sets:
        for offset in range_offsets(spec):
            cap = lift_limit_kg(vehicle, offset, spec.headroom, tol)
            want = _plain_bisection(problem, vehicle, base, gains, offset, tol, cap)
            before = len(calls)
            got = largest_safe_payload(problem, vehicle, base, gains, offset, tol, cap)
            made = len(calls) - before
            assert got == want, (gains, offset, got, want)  # the same value, to the last bit
            if want is not None:
                found += 1
                assert holds_payload(problem, vehicle, base, gains, want, offset)
                assert made <= 9  # the plain bisection makes ceil(log2(cap / tol)) + 2 = 11
    assert found >= 6


@pytest.fixture(scope="module")
def boxed():
    vehicle = load_vehicle(VEHICLE)
    base = vehicle.physical_params()
    current = Gains.from_dict(vehicle.fc["gains"])
    spec = TuneSpec(payload_mass_kg=(0.0, 0.2), payload_offset_m=BOX, de_baseline=False)
    return vehicle, base, current, spec, tune(vehicle, base, current, spec=spec, families=False)


@pytest.mark.slow
def test_box_proposal_holds_every_mass_at_every_checked_offset(boxed):
    vehicle, base, current, spec, res = boxed
    assert res.safe and res.improved, res.status
    rc = res.payload_range
    assert rc.ok and len(rc.checks) == 1 + 10 * 3  # no payload once, 10 masses x 3 offsets
    # checked again here, independently of the search's bookkeeping
    scen = [Scenario("nominal")] + [
        Scenario(f"p{k}", Payload(float(m), o)) for k, (m, o) in enumerate(
            itertools.product(range_masses((0.0, 0.2))[1:], [(x, 0.0, 0.05) for x in (-0.02, 0.0, 0.02)]))]
    problem = Problem(spec, [base] * 3, res.fc, current)
    evals = evaluate(problem.for_plants([scenario_params(vehicle, base, s) for s in scen]),
                     res.after, [s.name for s in scen])
    for s, e in zip(scen, evals):
        assert e.ok, (s.payload, e.checks)
    solved = max(r.after.objective for r in res.results)
    assert max(e.objective for e in evals) <= solved * 1.01 + 1e-12
    # the added scenarios sit where the check found the worst, off the centre
    assert rc.added and all(o != (0.0, 0.0, 0.05) for _, o in rc.added)
    assert len({r.name for r in res.results}) == len(res.results)
    d = res.to_dict()
    assert d["spec"]["payload_offset_m"] == BOX
    assert {tuple(c["offset_m"]) for c in d["payload_range"]["checks"]} == set(range_offsets(spec))


@pytest.mark.slow
def test_box_safe_payload_is_limited_at_a_corner(boxed):
    vehicle, base, current, spec, res = boxed
    sp = res.largest_safe_payload
    corners = set(range_offsets(spec)[1:])
    assert sp.offsets_m == range_offsets(spec) and sp.after >= 0.2 - sp.tolerance_kg
    assert sp.offset_m in corners  # the hover spread is largest there (see above)
    assert sp.lift_limit_kg == pytest.approx(
        min(lift_limit_kg(vehicle, o, spec.headroom) for o in sp.offsets_m))
    problem = Problem(spec, [base] * 3, res.fc, current)
    for o in sp.offsets_m:  # it holds everywhere; just above, it fails where it is limited
        assert holds_payload(problem, vehicle, base, res.after, sp.after, o)
    assert not holds_payload(problem, vehicle, base, res.after, sp.after + 2 * sp.tolerance_kg,
                             sp.offset_m)
    d = res.to_dict()["largest_safe_payload_kg"]
    assert d["offset_m"] == list(sp.offset_m) and len(d["offsets_m"]) == 3
    assert "every checked offset" in d["meaning"]
    from quadtune.app.verdict import verdict
    from quadtune.identify.summary import FitQuality
    v = verdict(res, [], {}, FitQuality(passed=True, tunable=True))
    assert any("every checked offset of the box" in c and str(list(sp.offset_m)) in c
               for c in v.caveats)


def test_holds_payload_range_is_the_range_check_stopping_early(monkeypatch):
    vehicle = load_vehicle(VEHICLE)
    base = vehicle.physical_params()
    current = Gains.from_dict(vehicle.fc["gains"])
    spec = TuneSpec(payload_mass_kg=(0.0, 0.2), payload_offset_m=BOX, de_baseline=False)
    problem = Problem(spec, [base] * 3, FCConfig.from_vehicle(vehicle), current)
    calls = []

    def counted(*args):
        calls.append(1)
        return evaluate(*args)

    monkeypatch.setattr(payload_range, "evaluate", counted)
    slow = Gains.from_vector(current.to_vector() * np.where(
        [n.endswith(".angle_p") for n in GAIN_NAMES], 0.5, 1.0))
    seen = set()
    for gains, n in ((current, 3), (slow, 3)):
        start = len(calls)
        ok = payload_range.holds_payload_range(problem, vehicle, base, gains, n)
        seen.add(ok)
        made = len(calls) - start
        rc = payload_range.check_payload_range(problem, vehicle, base, gains, n=n)
        assert ok == rc.ok
        assert len(calls) - start == len(rc.checks)  # the range check reuses every point made
        if not ok:
            assert made < len(rc.checks)  # stopped at the first failure
    assert seen == {True, False}  # the current gains overshoot, slower angle loops hold
