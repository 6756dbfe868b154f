"""Payloads as an interval: the hard-model check of gains over a spec's payload interval
(``TuneSpec.payload_mass_kg``) at every checked offset of its offset box
(``TuneSpec.payload_offset_m``), and the largest payload a gain set still holds.

Both run on the verified check (:func:`quadtune.tuning.evaluate.evaluate`: hard-limited model,
exact margins) and on the motors' lift (:meth:`quadtune.model.Vehicle.lift_check`), never on
the NLP's smooth model. The plants differ from the solved ones only in their payload, so the
checks reuse the problem's compiled rollouts (:meth:`~quadtune.tuning.problem.Problem.for_plants`).

The checked offsets of a box are its corners and its centre (:func:`range_offsets`): each
motor's hover thrust is linear in the centre of gravity's offset, so the hover spread (the
torque the loops hold at hover) and the lift limit are largest at a corner, and the payload's
inertia (Steiner) grows with its distance, so the corners are the extremes; the centre is
where the spec's fixed payload scenarios sit.

Every check of a point (gains, mass, offset) is kept for the problem it was made with (the
hard-model check depends only on the problem's model, references and spec), so that the
search's acceptance check, the reported range check and the safe-payload search do not repeat
one another's evaluations.
"""

from __future__ import annotations

import weakref
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from fractions import Fraction

import numpy as np

from quadtune.model import AXES, Gains, Payload, PhysicalParams, Vehicle
from quadtune.tuning.defaults import (OVERSHOOT_TOL_PCT, PAYLOAD_GRID, PAYLOAD_OBJECTIVE_RTOL,
                                      SAFE_PAYLOAD_MAX_KG, SAFE_PAYLOAD_TOL_KG)
from quadtune.tuning.evaluate import evaluate
from quadtune.tuning.problem import Problem
from quadtune.tuning.spec import Scenario, TuneSpec, payload_scenario, scenario_params

__all__ = ["PayloadCheck", "RangeCheck", "SafePayload", "range_masses", "range_offsets",
           "check_range", "holds_payload", "lift_limit_kg", "largest_safe_payload",
           "remember", "safe_payloads"]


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


def _memo(problem: Problem, vehicle: Vehicle, params: PhysicalParams) -> dict:
    """The checks made so far with ``problem`` on this vehicle and fitted plant."""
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


def _check(problem: Problem, vehicle: Vehicle, params: PhysicalParams, gains: Gains,
           mass: float, offset) -> PayloadCheck:
    key = _key(gains, mass, offset)
    memo = _memo(problem, vehicle, params)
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
    memo = _memo(problem, vehicle, params)
    for sc, ev in zip(scenarios, evaluations):
        pl = sc.payload
        if sc.inertia_scale != 1.0 or sc.thrust_scale != 1.0 or (pl is not None and any(pl.size)):
            continue
        mass, offset = (0.0, (0.0, 0.0, 0.0)) if pl is None else (pl.mass, pl.offset)
        if pl is not None and not vehicle.lift_check(pl, problem.spec.headroom).ok:
            continue
        memo.setdefault(_key(gains, mass, offset), _from_evaluation(problem.spec, mass, offset, ev))


def check_range(problem: Problem, vehicle: Vehicle, params: PhysicalParams, gains: Gains,
                added=(), n: int = PAYLOAD_GRID) -> RangeCheck:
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
            checks.append(_check(problem, vehicle, params, gains, float(m), o))
    return RangeCheck(mass_kg=tuple(spec.payload_mass_kg), offset_m=spec.payload_offset_m,
                      offsets_m=offsets, checks=checks,
                      added=tuple((float(m), tuple(o)) for m, o in added))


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
    return _check(problem, vehicle, params, gains, float(mass_kg), tuple(offset_m)).ok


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
    memo = _memo(problem, vehicle, params)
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
            _check(problem, vehicle, params, gains, point(f), offset_m)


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
