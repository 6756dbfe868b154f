"""The largest safe payload: for a gain set, the heaviest payload for which the lift and every
hard-model constraint hold at the spec's offset (at every checked offset of its box,
:func:`~quadtune.tuning.payload_range.range_offsets`), by bisection on the verified check
(:func:`~quadtune.tuning.payload_range.check_point`).

The bisection's value is found with fewer checks than the plain bisection makes, and is the
same to the last bit when the checks turn once as the mass grows (the bisection's own
assumption): outcomes known from checks made already (the payload interval's grid, the tune's
own scenarios) are not checked again, and the pair of final-resolution bisection points
around the mass where a check's slack is predicted to turn is checked first.
"""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from fractions import Fraction

import numpy as np

from quadtune.model import Gains, Payload, PhysicalParams, Vehicle
from quadtune.tuning.defaults import SAFE_PAYLOAD_MAX_KG, SAFE_PAYLOAD_TOL_KG
from quadtune.tuning.payload_range import (PayloadCheck, check_point, checks_made,
                                           holds_payload, range_offsets)
from quadtune.tuning.problem import Problem

__all__ = ["SafePayload", "lift_limit_kg", "largest_safe_payload", "safe_payloads"]


@dataclass(frozen=True, kw_only=True)
class SafePayload:
    """The heaviest payload for which every constraint holds at every checked offset.

    Attributes
    ----------
    before, after : float or None
        With the current and the proposed gains [kg], to ``tolerance_kg`` below the true
        limit; None when the gains fail even without a payload.
    offset_m : tuple of 3 floats
        Where the proposed gains' limit is reached [m]: the spec's offset, or the worst
        checked offset of its box (the one whose limit is the lowest).
    offset_before_m : tuple of 3 floats
        The same for the current gains [m].
    offsets_m : tuple of 3-tuples
        The checked offsets [m] (:func:`range_offsets`).
    tolerance_kg : float
        The bisection's resolution [kg].
    lift_limit_kg : float
        The heaviest payload the motors hold at hover within the headroom at every checked
        offset [kg] (the ceiling of both).
    """

    before: float | None
    after: float | None
    offset_m: tuple
    offset_before_m: tuple = ()
    offsets_m: tuple = ()
    tolerance_kg: float
    lift_limit_kg: float

    def to_dict(self) -> dict:
        """result.json's ``largest_safe_payload_kg``, by field name, with ``meaning``: what
        the numbers are."""
        box = len(self.offsets_m) > 1
        return {"before": self.before, "after": self.after, "offset_m": list(self.offset_m),
                "offset_before_m": list(self.offset_before_m or self.offset_m),
                "offsets_m": [list(o) for o in self.offsets_m],
                "tolerance_kg": self.tolerance_kg, "lift_limit_kg": self.lift_limit_kg,
                "meaning": ("the heaviest payload [kg] for which the lift and every constraint "
                            "hold on the hard model at every checked offset of the box "
                            "(offsets_m: its corners and centre); offset_m / offset_before_m "
                            "is the offset that limits the proposed / current gains; "
                            "lift_limit_kg the least the motors hold over those offsets"
                            if box else
                            "the heaviest payload [kg] at offset_m for which the lift and every "
                            "constraint hold on the hard model; lift_limit_kg what the motors "
                            "hold there")}


def lift_limit_kg(vehicle: Vehicle, offset_m, headroom: float,
                  tol: float = SAFE_PAYLOAD_TOL_KG) -> float:
    """The heaviest payload [kg] at ``offset_m`` [m] the motors hold at hover within
    ``headroom`` (bisection on :meth:`~quadtune.model.Vehicle.lift_check` to ``tol``; 0 when not
    even the empty vehicle hovers).

    Parameters
    ----------
    vehicle : Vehicle
    offset_m : sequence of 3 floats
    headroom : float
        Fraction of the motor range kept free at each end.
    tol : float
        Resolution [kg].
    """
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


def _crossing(holds: list, fail: PayloadCheck | None, headroom: float) -> float | None:
    """The mass [kg] where the first check is predicted to turn, from the checks known to hold
    (``holds``, by mass) and the lightest known to fail: each slack interpolated linearly
    between the heaviest holding and the failing mass, or, where the failing one's commands
    are clipped at the motor range (a slack of ``-headroom`` says nothing of the distance),
    extrapolated from the lightest and the heaviest holding mass; None without a guess."""
    top, guesses = holds[-1], []
    for name, s_top in top.slack.items():
        if not np.isfinite(s_top) or s_top <= 0:
            continue
        s_fail = None if fail is None else fail.slack.get(name)
        clipped = name.startswith("command_") and s_fail is not None and s_fail <= -headroom
        if s_fail is not None and np.isfinite(s_fail) and s_fail <= 0 and not clipped:
            guesses.append(top.mass_kg + (fail.mass_kg - top.mass_kg) * s_top / (s_top - s_fail))
        elif holds[0].mass_kg < top.mass_kg and holds[0].slack.get(name, -np.inf) > s_top:
            low = holds[0]
            guesses.append(top.mass_kg + (top.mass_kg - low.mass_kg) * s_top
                           / (low.slack[name] - s_top))
    return min(guesses) if guesses else None


def largest_safe_payload(problem: Problem, vehicle: Vehicle, params: PhysicalParams,
                         gains: Gains, offset_m, tol: float = SAFE_PAYLOAD_TOL_KG,
                         ceiling_kg: float | None = None) -> float | None:
    """The heaviest payload [kg] at ``offset_m`` [m] for which ``gains`` meet every constraint
    (:func:`holds_payload`), by bisection to ``tol`` between no payload and ``ceiling_kg``
    (default: :func:`lift_limit_kg`); None when they fail without a payload.

    The bisection assumes one transition from safe to unsafe as the mass grows (heavier
    payloads need more thrust and slow the loops); the value is within ``tol`` below it.
    It is the plain bisection's value, found with fewer checks: a mass lighter than one known
    to hold holds (heavier than one known to fail fails), known being every check of these
    gains at this offset made so far (the payload interval's grid too), and before each
    bisection step whose outcome is unknown, the pair of final-resolution bisection points
    around the mass where a check's slack is predicted to turn (:func:`_crossing`) is checked;
    when the prediction is good, that pair decides every remaining step.

    Parameters
    ----------
    problem : Problem
    vehicle : Vehicle
    params : PhysicalParams
        The fitted plant without payload.
    gains : Gains
    offset_m : sequence of 3 floats
    tol : float
        Resolution [kg].
    ceiling_kg : float, optional
        Upper end of the bisection [kg].
    """
    offset_m = tuple(float(v) for v in offset_m)
    cap = float(lift_limit_kg(vehicle, offset_m, problem.spec.headroom, tol)
                if ceiling_kg is None else ceiling_kg)
    memo = checks_made(problem, vehicle, params)
    gkey = gains.to_vector().tobytes()

    def known() -> tuple:
        """(checks known to hold, by mass; the lightest known to fail) at this offset."""
        holds, fail = [], None
        for (g, m, o), c in list(memo.items()):
            if g == gkey and (o is None or o == offset_m):
                if c.ok:
                    holds.append(c)
                elif fail is None or m < fail.mass_kg:
                    fail = c
        return sorted(holds, key=lambda c: c.mass_kg), fail

    def outcome(m):
        """True / False when implied by what is known, else None."""
        holds, fail = known()
        if holds and m <= holds[-1].mass_kg:
            return True
        if fail is not None and m >= fail.mass_kg:
            return False
        return None

    def holds(m):
        out = outcome(m)
        return holds_payload(problem, vehicle, params, gains, m, offset_m) if out is None else out

    if not holds(0.0):
        return None
    # the points of the plain bisection below, by their dyadic fraction of [0, cap], with its
    # arithmetic (0.5 * (lo + hi)), so that the value is the same to the last bit
    points = {Fraction(0): 0.0, Fraction(1): cap}

    def point(f: Fraction) -> float:
        if f not in points:
            u = Fraction(1, f.denominator)
            points[f] = 0.5 * (point(f - u) + point(f + u))
        return points[f]

    if outcome(cap) is None:  # a lighter failing guess spares the check at the ceiling
        _probe(problem, vehicle, params, gains, offset_m, tol, Fraction(0), Fraction(1), point,
               known)
    if holds(cap):
        return cap
    lo, hi, probe = Fraction(0), Fraction(1), True
    while point(hi) - point(lo) > tol:
        mid = (lo + hi) / 2
        if outcome(point(mid)) is None and probe:
            _probe(problem, vehicle, params, gains, offset_m, tol, lo, hi, point, known)
            probe = False  # a bisection step before the next guess: never worse than 2x
            continue
        probe = True
        lo, hi = (mid, hi) if holds(point(mid)) else (lo, mid)
    return point(lo)


def _probe(problem, vehicle, params, gains, offset_m, tol, lo, hi, point, known) -> None:
    """Check the two final-resolution bisection points of ``[lo, hi]`` around the predicted
    crossing (nothing when there is no prediction inside)."""
    holds, fail = known()
    guess = _crossing(holds, fail, problem.spec.headroom) if holds else None
    a, b = point(lo), point(hi)
    if (guess is None or not a < guess < b or guess <= holds[-1].mass_kg
            or (fail is not None and guess >= fail.mass_kg)):
        return
    steps = 0
    while (b - a) / 2 ** steps > tol:
        steps += 1
    unit = (hi - lo) / 2 ** steps
    k = min(max(int((guess - a) / (b - a) * 2 ** steps), 0), 2 ** steps - 1)
    for f in (lo + k * unit, lo + (k + 1) * unit):
        if f not in (lo, hi):
            check_point(problem, vehicle, params, gains, point(f), offset_m)


def _worst_safe(problem, vehicle, params, gains, offsets, caps, tol) -> tuple:
    """(largest mass [kg] or None, the offset that limits it): the least of
    :func:`largest_safe_payload` over ``offsets``. An offset where the lowest limit so far
    holds cannot lower it (one check); offsets in the order of their lift limits."""
    order = sorted(range(len(offsets)), key=lambda i: caps[i])
    first = order[0]
    best = largest_safe_payload(problem, vehicle, params, gains, offsets[first], tol, caps[first])
    where = offsets[first]
    if best is None:  # fails without payload: at every offset alike
        return None, tuple(where)
    for i in order[1:]:
        if holds_payload(problem, vehicle, params, gains, best, offsets[i]):
            continue
        m = largest_safe_payload(problem, vehicle, params, gains, offsets[i], tol, caps[i])
        if m is None or m < best:
            best, where = m, offsets[i]
        if best is None:
            break
    return best, tuple(where)


def safe_payloads(problem: Problem, vehicle: Vehicle, params: PhysicalParams, before: Gains,
                  after: Gains, tol: float = SAFE_PAYLOAD_TOL_KG) -> SafePayload:
    """The largest safe payload of the current and the proposed gains at every offset of
    :func:`range_offsets` (:class:`SafePayload`; the two run side by side on two threads).

    Parameters
    ----------
    problem : Problem
        The solved problem (its spec's offset and headroom).
    vehicle : Vehicle
    params : PhysicalParams
        The fitted plant without payload.
    before, after : Gains
        The current and the proposed gains.
    tol : float
        Resolution [kg].
    """
    offsets = range_offsets(problem.spec)
    caps = [lift_limit_kg(vehicle, o, problem.spec.headroom, tol) for o in offsets]
    with ThreadPoolExecutor(2) as pool:
        b, a = (pool.submit(_worst_safe, problem, vehicle, params, g, offsets, caps, tol)
                for g in (before, after))
        (m_before, o_before), (m_after, o_after) = b.result(), a.result()
    return SafePayload(before=m_before, after=m_after, offset_m=o_after,
                       offset_before_m=o_before, offsets_m=offsets, tolerance_kg=tol,
                       lift_limit_kg=float(min(caps)))
