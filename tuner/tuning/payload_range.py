"""Payloads as an interval: the hard-model check of gains over a spec's payload interval
(``TuneSpec.payload_mass_kg``) and the largest payload a gain set still holds.

Both run on the verified check (:func:`quadtune.tuning.evaluate.evaluate`: hard-limited model,
exact margins) and on the motors' lift (:meth:`quadtune.model.Vehicle.lift_check`), never on
the NLP's smooth model. The plants differ from the solved ones only in their payload, so the
checks reuse the problem's compiled rollouts (:meth:`~quadtune.tuning.problem.Problem.for_plants`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from quadtune.model import Gains, Payload, PhysicalParams, Vehicle
from quadtune.tuning.defaults import (PAYLOAD_GRID, PAYLOAD_OBJECTIVE_RTOL, SAFE_PAYLOAD_MAX_KG,
                                      SAFE_PAYLOAD_TOL_KG)
from quadtune.tuning.evaluate import evaluate
from quadtune.tuning.problem import Problem
from quadtune.tuning.spec import Scenario, payload_scenario, scenario_params

__all__ = ["PayloadCheck", "RangeCheck", "SafePayload", "range_masses", "check_range",
           "holds_payload", "lift_limit_kg", "largest_safe_payload"]


@dataclass(frozen=True, kw_only=True)
class PayloadCheck:
    """One payload of the interval, checked with one gain set.

    Attributes
    ----------
    mass_kg : float
        Payload mass [kg].
    lift_ok : bool
        The motors hold it at hover within the spec's headroom.
    ok : bool
        The lift holds and every constraint holds on the hard model.
    failed : tuple of str
        The checks that fail (``"lift"`` for the lift check).
    objective : float
        The scenario's objective on the hard model (nan when the lift fails).
    """

    mass_kg: float
    lift_ok: bool
    ok: bool
    failed: tuple
    objective: float

    def to_dict(self) -> dict:
        """By field name (``failed`` as a list)."""
        return {"mass_kg": self.mass_kg, "lift_ok": self.lift_ok, "ok": self.ok,
                "failed": list(self.failed), "objective": self.objective}


@dataclass(frozen=True, kw_only=True)
class RangeCheck:
    """The proposal checked over the spec's payload interval.

    Attributes
    ----------
    mass_kg : tuple of 2 floats
        The interval [kg].
    offset_m : tuple of 3 floats
        Where the payload sits [m].
    checks : list of PayloadCheck
        At ``PAYLOAD_GRID`` evenly spaced masses, ends included.
    added_kg : tuple of float
        Masses [kg] the search added as scenarios (worst checked payloads), in order.
    """

    mass_kg: tuple
    offset_m: tuple
    checks: list
    added_kg: tuple = ()

    @property
    def ok(self) -> bool:
        """Every checked payload holds every constraint."""
        return all(c.ok for c in self.checks)

    @property
    def worst_objective(self) -> float:
        """The largest objective over the checked payloads (nan when none lifts)."""
        vals = [c.objective for c in self.checks if c.lift_ok]
        return float(max(vals)) if vals else float("nan")

    def worst(self, solved_objective: float) -> float | None:
        """The mass [kg] to add as a scenario: the worst violating payload (most checks
        failed, then highest objective), else the highest objective if it lies more than
        ``PAYLOAD_OBJECTIVE_RTOL`` above ``solved_objective`` (the solved worst case); None when
        neither."""
        bad = [c for c in self.checks if not c.ok and c.lift_ok]
        if bad:
            return max(bad, key=lambda c: (len(c.failed), c.objective)).mass_kg
        lifted = [c for c in self.checks if c.lift_ok]
        if lifted:
            top = max(lifted, key=lambda c: c.objective)
            if top.objective > solved_objective * (1 + PAYLOAD_OBJECTIVE_RTOL):
                return top.mass_kg
        return None

    def to_dict(self) -> dict:
        """result.json's ``payload_range``: interval, offset, checks, added masses, ok, worst
        objective."""
        return {"mass_kg": list(self.mass_kg), "offset_m": list(self.offset_m),
                "ok": self.ok, "worst_objective": self.worst_objective,
                "added_kg": list(self.added_kg), "checks": [c.to_dict() for c in self.checks]}


@dataclass(frozen=True, kw_only=True)
class SafePayload:
    """The heaviest payload at one offset for which every constraint holds.

    Attributes
    ----------
    before, after : float or None
        With the current and the proposed gains [kg], to ``tolerance_kg`` below the true
        limit; None when the gains fail even without a payload.
    offset_m : tuple of 3 floats
        Where the payload sits [m].
    tolerance_kg : float
        The bisection's resolution [kg].
    lift_limit_kg : float
        The heaviest payload the motors hold at hover within the headroom [kg] (the ceiling
        of both).
    """

    before: float | None
    after: float | None
    offset_m: tuple
    tolerance_kg: float
    lift_limit_kg: float

    def to_dict(self) -> dict:
        """result.json's ``largest_safe_payload_kg``, by field name."""
        return {"before": self.before, "after": self.after, "offset_m": list(self.offset_m),
                "tolerance_kg": self.tolerance_kg, "lift_limit_kg": self.lift_limit_kg}


def range_masses(mass_kg, n: int = PAYLOAD_GRID) -> np.ndarray:
    """``n`` evenly spaced masses [kg] over the interval ``mass_kg = (min, max)``, ends included."""
    lo, hi = mass_kg
    return np.linspace(lo, hi, n if hi > lo else 1)


def _scenario(mass: float, offset) -> Scenario:
    return payload_scenario(mass, offset) if mass > 0 else Scenario("nominal")


def _check(problem: Problem, vehicle: Vehicle, params: PhysicalParams, gains: Gains,
           mass: float, offset) -> PayloadCheck:
    sc = _scenario(mass, offset)
    if not vehicle.lift_check(sc.payload, problem.spec.headroom).ok:
        return PayloadCheck(mass_kg=float(mass), lift_ok=False, ok=False, failed=("lift",),
                            objective=float("nan"))
    ev = evaluate(problem.for_plants([scenario_params(vehicle, params, sc)]), gains, [sc.name])[0]
    failed = tuple(k for k, v in ev.checks.items() if not v)
    return PayloadCheck(mass_kg=float(mass), lift_ok=True, ok=not failed, failed=failed,
                        objective=ev.objective)


def check_range(problem: Problem, vehicle: Vehicle, params: PhysicalParams, gains: Gains,
                added_kg=(), n: int = PAYLOAD_GRID) -> RangeCheck:
    """``gains`` checked at ``n`` evenly spaced payloads of ``problem.spec.payload_mass_kg`` at
    ``payload_offset_m`` (lift and every hard-model constraint).

    Parameters
    ----------
    problem : Problem
        The solved problem (its model, references and spec; its plants are not used).
    vehicle : Vehicle
        Geometry of the payload (Steiner).
    params : PhysicalParams
        The fitted plant without payload.
    gains : Gains
    added_kg : sequence of float
        Recorded in the result (the masses the search added).
    n : int
    """
    spec = problem.spec
    offset = tuple(spec.payload_offset_m)
    checks = [_check(problem, vehicle, params, gains, float(m), offset)
              for m in range_masses(spec.payload_mass_kg, n)]
    return RangeCheck(mass_kg=tuple(spec.payload_mass_kg), offset_m=offset, checks=checks,
                      added_kg=tuple(added_kg))


def holds_payload(problem: Problem, vehicle: Vehicle, params: PhysicalParams, gains: Gains,
                  mass_kg: float, offset_m) -> bool:
    """Whether the motors lift ``mass_kg`` [kg] at ``offset_m`` [m] and ``gains`` meet every
    constraint of ``problem.spec`` with it on the hard model."""
    return _check(problem, vehicle, params, gains, float(mass_kg), tuple(offset_m)).ok


def lift_limit_kg(vehicle: Vehicle, offset_m, headroom: float,
                  tol: float = SAFE_PAYLOAD_TOL_KG) -> float:
    """The heaviest payload [kg] at ``offset_m`` [m] the motors hold at hover within
    ``headroom`` (bisection on :meth:`~quadtune.model.Vehicle.lift_check` to ``tol``; 0 when not
    even the empty vehicle hovers)."""
    def lifts(m):
        return vehicle.lift_check(Payload(m, tuple(offset_m)) if m > 0 else None, headroom).ok

    if not lifts(0.0):
        return 0.0
    lo, hi = 0.0, SAFE_PAYLOAD_MAX_KG
    if lifts(hi):
        return hi
    while hi - lo > tol:
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if lifts(mid) else (lo, mid)
    return lo


def largest_safe_payload(problem: Problem, vehicle: Vehicle, params: PhysicalParams,
                         gains: Gains, offset_m, tol: float = SAFE_PAYLOAD_TOL_KG,
                         ceiling_kg: float | None = None) -> float | None:
    """The heaviest payload [kg] at ``offset_m`` [m] for which ``gains`` meet every constraint
    (:func:`holds_payload`), by bisection to ``tol`` between no payload and ``ceiling_kg``
    (default: :func:`lift_limit_kg`); None when they fail without a payload.

    The bisection assumes one transition from safe to unsafe as the mass grows (heavier
    payloads need more thrust and slow the loops); the value is within ``tol`` below it.
    """
    offset_m = tuple(offset_m)
    cap = (lift_limit_kg(vehicle, offset_m, problem.spec.headroom, tol)
           if ceiling_kg is None else ceiling_kg)

    def holds(m):
        return holds_payload(problem, vehicle, params, gains, m, offset_m)

    if not holds(0.0):
        return None
    if holds(cap):
        return float(cap)
    lo, hi = 0.0, cap
    while hi - lo > tol:
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if holds(mid) else (lo, mid)
    return float(lo)
