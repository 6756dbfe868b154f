"""Payloads as an interval: the hard-model check of gains over a spec's payload interval
(``TuneSpec.payload_mass_kg``) at every checked offset of its offset box
(``TuneSpec.payload_offset_m``), one point (mass, offset) at a time.

The checks run on the verified check (:func:`quadtune.tuning.evaluate.evaluate`: hard-limited
model, exact margins) and on the motors' lift (:meth:`quadtune.model.Vehicle.lift_check`), never
on the NLP's smooth model. The plants differ from the solved ones only in their payload, so the
checks reuse the problem's compiled rollouts
(:meth:`~quadtune.tuning.problem.Problem.for_plants`).

The checked offsets of a box are its corners and its centre (:func:`range_offsets`): each
motor's hover thrust is linear in the centre of gravity's offset, so the hover spread (the
torque the loops hold at hover) and the lift limit are largest at a corner, and the payload's
inertia (Steiner) grows with its distance, so the corners are the extremes; the centre is
where the spec's fixed payload scenarios sit.

Every check of a point is kept for the problem it was made with (:func:`checks_made`; the
hard-model check depends only on the problem's model, references and spec), so that the
search's acceptance check, the reported range check and the largest-safe-payload search
(:mod:`quadtune.tuning.safe_payload`) do not repeat one another's evaluations.
"""

from __future__ import annotations

import weakref
from dataclasses import dataclass, field

import numpy as np

from quadtune.model import AXES, Gains, PhysicalParams, Vehicle
from quadtune.tuning.defaults import OVERSHOOT_TOL_PCT, PAYLOAD_GRID, PAYLOAD_OBJECTIVE_RTOL
from quadtune.tuning.evaluate import evaluate
from quadtune.tuning.problem import Problem
from quadtune.tuning.spec import Scenario, TuneSpec, payload_scenario, scenario_params

__all__ = ["PayloadCheck", "RangeCheck", "range_masses", "range_offsets", "checks_made",
           "check_point", "remember", "check_payload_range", "holds_payload_range",
           "holds_payload"]


@dataclass(frozen=True, kw_only=True)
class PayloadCheck:
    """One payload of the interval, checked with one gain set.

    Attributes
    ----------
    mass_kg : float
        Payload mass [kg].
    offset_m : tuple of 3 floats
        Where it sits [m].
    lift_ok : bool
        The motors hold it at hover within the spec's headroom.
    ok : bool
        The lift holds and every constraint holds on the hard model.
    failed : tuple of str
        The checks that fail (``"lift"`` for the lift check).
    objective : float
        The scenario's objective on the hard model (nan when the lift fails).
    violation : float
        The largest shortfall of a failed check, as a fraction of what the spec asks (the
        headroom, the overshoot, the margin, the settling time); 0 when every check holds, inf
        when a check without a measure of its distance fails (stability, lift).
    slack : dict
        By how much each continuous check holds (negative: fails), in its own unit: the motor
        commands' distance to the headroom at the top and the bottom (``command_high``,
        ``command_low``, fractions of the command range), overshoot [% of the step], margins
        [deg, dB], settling [s]; used to guess where a check turns as the mass grows, not
        stored in result.json.
    """

    mass_kg: float
    offset_m: tuple = (0.0, 0.0, 0.0)
    lift_ok: bool
    ok: bool
    failed: tuple
    objective: float
    violation: float = 0.0
    slack: dict = field(default_factory=dict, repr=False, compare=False)

    def to_dict(self) -> dict:
        """By field name (``failed`` as a list; without ``slack``)."""
        return {"mass_kg": self.mass_kg, "offset_m": list(self.offset_m),
                "lift_ok": self.lift_ok, "ok": self.ok, "failed": list(self.failed),
                "violation": self.violation, "objective": self.objective}


@dataclass(frozen=True, kw_only=True)
class RangeCheck:
    """The proposal checked over the spec's payload interval and offset box.

    Attributes
    ----------
    mass_kg : tuple of 2 floats
        The interval [kg].
    offset_m : tuple of 3 entries
        Where the payload sits [m], per coordinate a number or an interval ``(min, max)``
        (``TuneSpec.payload_offset_m``).
    offsets_m : tuple of 3-tuples
        The checked offsets [m] (:func:`range_offsets`: the box's centre and corners).
    checks : list of PayloadCheck
        At ``PAYLOAD_GRID`` evenly spaced masses, ends included, each at every checked offset
        (no payload only once: the offset of nothing does not matter).
    added : tuple of (mass [kg], offset [m])
        The points the search added as scenarios (worst checked payloads), in order.
    """

    mass_kg: tuple
    offset_m: tuple
    offsets_m: tuple = ()
    checks: list
    added: tuple = ()

    @property
    def ok(self) -> bool:
        """Every checked payload holds every constraint."""
        return all(c.ok for c in self.checks)

    @property
    def worst_objective(self) -> float:
        """The largest objective over the checked payloads (nan when none lifts)."""
        vals = [c.objective for c in self.checks if c.lift_ok]
        return float(max(vals)) if vals else float("nan")

    def worst(self, solved_objective: float) -> list:
        """The points ``(mass [kg], offset [m])`` to add as scenarios: at each checked offset
        where a payload violates a constraint, the worst one there (most checks failed, then
        the largest violation, then the highest objective), worst first; with no violation,
        the payload of the highest objective if it lies more than ``PAYLOAD_OBJECTIVE_RTOL``
        above ``solved_objective`` (the solved worst case); else none.

        Parameters
        ----------
        solved_objective : float
            The solved problem's worst-case objective.
        """
        def badness(c):
            return len(c.failed), c.violation, c.objective

        bad = {}
        for c in self.checks:
            if not c.ok and c.lift_ok and (c.offset_m not in bad
                                           or badness(c) > badness(bad[c.offset_m])):
                bad[c.offset_m] = c
        if bad:
            return [(c.mass_kg, c.offset_m) for c in sorted(bad.values(), key=badness,
                                                             reverse=True)]
        lifted = [c for c in self.checks if c.lift_ok]
        if lifted:
            top = max(lifted, key=lambda c: c.objective)
            if top.objective > solved_objective * (1 + PAYLOAD_OBJECTIVE_RTOL):
                return [(top.mass_kg, top.offset_m)]
        return []

    def to_dict(self) -> dict:
        """result.json's ``payload_range``: interval, offset (box), checked offsets, checks,
        added points, ok, worst objective."""
        return {"mass_kg": list(self.mass_kg), "offset_m": _listed(self.offset_m),
                "offsets_m": [list(o) for o in self.offsets_m],
                "ok": self.ok, "worst_objective": self.worst_objective,
                "added": [{"mass_kg": m, "offset_m": list(o)} for m, o in self.added],
                "checks": [c.to_dict() for c in self.checks]}


def _listed(box) -> list:
    return [list(c) if isinstance(c, tuple) else c for c in box]


def range_masses(mass_kg, n: int = PAYLOAD_GRID) -> np.ndarray:
    """``n`` evenly spaced masses [kg] over the interval ``mass_kg = (min, max)``, ends included.

    Parameters
    ----------
    mass_kg : tuple of 2 floats
        The interval [kg].
    n : int
        Number of masses.
    """
    lo, hi = mass_kg
    return np.linspace(lo, hi, n if hi > lo else 1)


def range_offsets(spec: TuneSpec) -> tuple:
    """The checked offsets [m] of ``spec.payload_offset_m``: its centre, then the corners of
    its box (``2**d`` for ``d`` coordinates given as intervals); the offset itself when it is
    a point.

    Parameters
    ----------
    spec : TuneSpec
    """
    corners = [()]
    for lo, hi in spec.payload_offset_box_m:
        corners = [c + (v,) for c in corners for v in dict.fromkeys((lo, hi))]
    centre = spec.payload_offset_centre_m
    return (centre,) + tuple(c for c in corners if c != centre)


# problem -> {(id(vehicle), id(params)): (vehicle, params, {(gains, mass, offset): PayloadCheck})},
# dropped with the problem; the plant objects are held, so that their ids stay theirs
_CHECKS: "weakref.WeakKeyDictionary" = weakref.WeakKeyDictionary()


def checks_made(problem: Problem, vehicle: Vehicle, params: PhysicalParams) -> dict:
    """The checks made so far with ``problem`` on this vehicle and fitted plant:
    ``{(gains vector bytes, mass [kg], offset [m] or None without payload): PayloadCheck}``
    (the searches read it; :func:`check_point` and :func:`remember` add to it).

    Parameters
    ----------
    problem : Problem
    vehicle : Vehicle
    params : PhysicalParams
        The fitted plant without payload.
    """
    plants = _CHECKS.setdefault(problem, {})
    return plants.setdefault((id(vehicle), id(params)), (vehicle, params, {}))[2]


def _key(gains: Gains, mass: float, offset) -> tuple:
    return (gains.to_vector().tobytes(), float(mass),
            None if mass == 0 else tuple(float(v) for v in offset))


def _scenario(mass: float, offset) -> Scenario:
    return payload_scenario(mass, offset) if mass > 0 else Scenario("nominal")


def _slack(spec: TuneSpec, ev) -> dict:
    """By how much each continuous check of one scenario holds (:class:`PayloadCheck.slack`)."""
    cmd_hi = max([float(m.cmd.max()) for m in ev.axes.values()]
                 + [r.max_cmd for r in ev.references.values()])
    cmd_lo = min([float(m.cmd.min()) for m in ev.axes.values()]
                 + [r.min_cmd for r in ev.references.values()])
    out = {"command_high": 1 - spec.headroom - cmd_hi, "command_low": cmd_lo - spec.headroom,
           "overshoot": min(100 * spec.overshoot_max + OVERSHOOT_TOL_PCT
                            - ev.axes[a].metrics.overshoot_pct for a in AXES),
           "phase_margin": min(ev.axes[a].margins.phase_margin_deg for a in AXES)
           - spec.phase_margin_deg,
           "gain_margin": min(ev.axes[a].margins.gain_margin_db for a in AXES)
           - spec.gain_margin_db}
    if spec.settling_time_s is not None:
        settle = max(ev.axes[a].metrics.settling_time_s for a in AXES)
        out["settling_time"] = spec.settling_time_s - settle if np.isfinite(settle) else -np.inf
    return out


def _violation(spec: TuneSpec, failed, slack: dict) -> float:
    """:attr:`PayloadCheck.violation` of the failed checks ``failed`` with ``slack``."""
    scale = {"command_high": spec.headroom, "command_low": spec.headroom,
             "overshoot": 100 * spec.overshoot_max, "phase_margin": spec.phase_margin_deg,
             "gain_margin": spec.gain_margin_db, "settling_time": spec.settling_time_s}
    measured = {"no_motor_saturation": ("command_high", "command_low")}
    worst = 0.0
    for name in failed:
        parts = [slack.get(k) for k in measured.get(name, (name,))]
        parts = [(-v / (scale[k] or 1.0)) for k, v in zip(measured.get(name, (name,)), parts)
                 if v is not None and np.isfinite(v)]
        worst = max(worst, max(parts) if parts else np.inf)
    return float(worst)


def check_point(problem: Problem, vehicle: Vehicle, params: PhysicalParams, gains: Gains,
                mass: float, offset) -> PayloadCheck:
    """``gains`` with a point payload of ``mass`` [kg] at ``offset`` [m] (none when 0): the lift,
    then every hard-model constraint; made once per problem, vehicle, plant and point.

    Parameters
    ----------
    problem : Problem
    vehicle : Vehicle
    params : PhysicalParams
        The fitted plant without payload.
    gains : Gains
    mass : float
    offset : sequence of 3 floats
    """
    key = _key(gains, mass, offset)
    memo = checks_made(problem, vehicle, params)
    if key in memo:
        return memo[key]
    offset = tuple(float(v) for v in offset)
    sc = _scenario(mass, offset)
    if not vehicle.lift_check(sc.payload, problem.spec.headroom).ok:
        out = PayloadCheck(mass_kg=float(mass), offset_m=offset, lift_ok=False, ok=False,
                           failed=("lift",), objective=float("nan"), violation=float("inf"))
    else:
        ev = evaluate(problem.for_plants([scenario_params(vehicle, params, sc)]), gains,
                      [sc.name])[0]
        out = _from_evaluation(problem.spec, mass, offset, ev)
    memo[key] = out
    return out


def _from_evaluation(spec: TuneSpec, mass: float, offset, ev) -> PayloadCheck:
    failed = tuple(k for k, v in ev.checks.items() if not v)
    slack = _slack(spec, ev)
    return PayloadCheck(mass_kg=float(mass), offset_m=tuple(float(v) for v in offset),
                        lift_ok=True, ok=not failed, failed=failed, objective=ev.objective,
                        violation=_violation(spec, failed, slack), slack=slack)


def remember(problem: Problem, vehicle: Vehicle, params: PhysicalParams, gains: Gains,
             scenarios, evaluations) -> None:
    """Keep the hard-model evaluations of ``gains`` in ``scenarios`` that are payload checks
    (no payload, or a point payload, with unscaled inertia and thrust) as checks made, so that
    the payload searches do not repeat them.

    Parameters
    ----------
    problem : Problem
        The problem they were evaluated with.
    vehicle : Vehicle
    params : PhysicalParams
        The fitted plant without payload.
    gains : Gains
    scenarios : sequence of Scenario
    evaluations : sequence of ScenarioEvaluation
        Of ``gains`` in each scenario, in order.
    """
    memo = checks_made(problem, vehicle, params)
    for sc, ev in zip(scenarios, evaluations):
        pl = sc.payload
        if sc.inertia_scale != 1.0 or sc.thrust_scale != 1.0 or (pl is not None and any(pl.size)):
            continue
        mass, offset = (0.0, (0.0, 0.0, 0.0)) if pl is None else (pl.mass, pl.offset)
        if pl is not None and not vehicle.lift_check(pl, problem.spec.headroom).ok:
            continue
        memo.setdefault(_key(gains, mass, offset), _from_evaluation(problem.spec, mass, offset, ev))


def check_payload_range(problem: Problem, vehicle: Vehicle, params: PhysicalParams,
                        gains: Gains, added=(), n: int = PAYLOAD_GRID) -> RangeCheck:
    """``gains`` checked at ``n`` evenly spaced payloads of ``problem.spec.payload_mass_kg``,
    each at every offset of :func:`range_offsets` (lift and every hard-model constraint).

    Parameters
    ----------
    problem : Problem
        The solved problem (its model, references and spec; its plants are not used).
    vehicle : Vehicle
        Geometry of the payload (Steiner).
    params : PhysicalParams
        The fitted plant without payload.
    gains : Gains
    added : sequence of (mass [kg], offset [m])
        Recorded in the result (the points the search added).
    n : int
        Masses of the grid.
    """
    spec = problem.spec
    offsets = range_offsets(spec)
    checks = []
    for m in range_masses(spec.payload_mass_kg, n):
        for o in (offsets[:1] if m == 0 else offsets):
            checks.append(check_point(problem, vehicle, params, gains, float(m), o))
    return RangeCheck(mass_kg=tuple(spec.payload_mass_kg), offset_m=spec.payload_offset_m,
                      offsets_m=offsets, checks=checks,
                      added=tuple((float(m), tuple(o)) for m, o in added))


def holds_payload_range(problem: Problem, vehicle: Vehicle, params: PhysicalParams,
                        gains: Gains, n: int = PAYLOAD_GRID) -> bool:
    """``check_payload_range(...).ok``, stopping at the first point that fails: the points of
    the range check, the checked offsets' failures so far first, then the heaviest masses and
    the box's corners (where the hover spread is largest) first. Every point is checked
    when it holds, so that the range check of an accepted proposal costs nothing more.

    Parameters
    ----------
    problem : Problem
    vehicle : Vehicle
    params : PhysicalParams
        The fitted plant without payload.
    gains : Gains
    n : int
        Masses of the grid.
    """
    offsets = range_offsets(problem.spec)
    masses = range_masses(problem.spec.payload_mass_kg, n)
    points = [(float(m), o) for m in masses[::-1] for o in (offsets[1:] + offsets[:1])
              if m > 0] + ([(0.0, offsets[0])] if masses[0] == 0 else [])
    failed_before = {(c.mass_kg, c.offset_m) for c in checks_made(problem, vehicle, params).values()
                     if not c.ok}
    points.sort(key=lambda p: p not in failed_before)  # stable: the order above otherwise
    return all(check_point(problem, vehicle, params, gains, m, o).ok for m, o in points)


def holds_payload(problem: Problem, vehicle: Vehicle, params: PhysicalParams, gains: Gains,
                  mass_kg: float, offset_m) -> bool:
    """Whether the motors lift ``mass_kg`` [kg] at ``offset_m`` [m] and ``gains`` meet every
    constraint of ``problem.spec`` with it on the hard model.

    Parameters
    ----------
    problem : Problem
    vehicle : Vehicle
    params : PhysicalParams
        The fitted plant without payload.
    gains : Gains
    mass_kg : float
    offset_m : sequence of 3 floats
    """
    return check_point(problem, vehicle, params, gains, float(mass_kg), tuple(offset_m)).ok
