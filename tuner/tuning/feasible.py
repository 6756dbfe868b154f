"""Phase one of a tune from unsafe gains: the gains closest to meeting every constraint.

When the current gains violate a constraint, pulling a candidate back towards them cannot make
it safe, and a start from them is outside the feasible set. :func:`feasible_point` first
minimises the constraint violation alone (IPOPT on the elastic feasibility problem,
:meth:`quadtune.tuning.problem.Problem.least_violation`, with the bounds tightened a little so
that an answer lies inside them), then checks the answer on the hard model and the exact
margins. A feasible answer is a start and the anchor of the pull-back for the objective's
search (phase two, :mod:`quadtune.tuning.search`); otherwise :class:`Feasibility` says which
constraint no gains in the box meet, where the search stopped (the gains at the box's edges
and what puts the edge there) and the physical reason (the motor command left between hover and
the headroom for a differential; the phase the motor lag and delay take at the crossover).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np

from quadtune.model import Gains

from quadtune.tuning.defaults import FEASIBILITY_TIGHTEN
from quadtune.tuning.evaluate import evaluate

__all__ = ["Feasibility", "feasible_point"]


@dataclass(frozen=True, kw_only=True)
class Feasibility:
    """The search for gains that meet every constraint, run when the current gains do not.

    Attributes
    ----------
    found : bool
        Gains in the box meet every constraint on the hard model and the exact margins.
    gains : Gains
        The gains closest to meeting them (physical units).
    v : numpy.ndarray
        The same as the problem's scaled variables.
    violated_before : tuple of str
        ``"check in scenario"`` the current gains violate.
    unmet : tuple of str
        What no gains in the box meet: ``"check in scenario (value, required)"``; empty when
        ``found``.
    at_bounds : tuple of str
        The tuned gains at an edge of the box at that point, with what puts the edge there.
    reasons : tuple of str
        The physical reason of each unmet constraint.
    status : str
        IPOPT's return status of the feasibility problem.
    iterations : int
    violation : float
        The remaining violation of the smooth constraints (0: met on the smooth model).
    seconds : float
        Wall time [s].
    evaluations : list of ScenarioEvaluation
        The hard-model checks of :attr:`gains`.
    """

    found: bool
    gains: Gains
    v: np.ndarray = field(repr=False)
    violated_before: tuple
    unmet: tuple
    at_bounds: tuple
    reasons: tuple
    status: str
    iterations: int
    violation: float
    seconds: float
    evaluations: list = field(default_factory=list, repr=False)

    def summary(self) -> str:
        """One sentence: what the current gains violate and what the search found."""
        head = "the current gains violate " + ", ".join(self.violated_before)
        if self.found:
            return (f"{head}; gains that meet every constraint were searched for first "
                    "(the constraint violation minimised), then the objective")
        text = f"{head}, and no gains in the box meet " + "; ".join(self.unmet)
        if self.reasons:
            text += ": " + "; ".join(self.reasons)
        if self.at_bounds:
            text += ". Closest gains: " + ", ".join(self.at_bounds)
            if any("trust_factor" in b or "rate_i_min_fraction" in b for b in self.at_bounds):
                text += " (a spec with a larger trust_factor or a smaller rate_i_min_fraction "\
                        "widens the box)"
        return text

    def to_dict(self) -> dict:
        """JSON-ready (``result.json``'s ``feasibility``)."""
        return {"found": self.found, "gains": self.gains.to_dict(),
                "violated_before": list(self.violated_before), "unmet": list(self.unmet),
                "at_bounds": list(self.at_bounds), "reasons": list(self.reasons),
                "status": self.status, "iterations": self.iterations,
                "violation": self.violation, "seconds": self.seconds,
                "summary": self.summary()}


def _failing(evaluations) -> list:
    return [f"{k.replace('_', ' ')} in scenario '{e.name}'" for e in evaluations
            for k, ok in e.checks.items() if not ok]


def feasible_point(problem, names, before, starts=()) -> Feasibility:
    """Minimise the constraint violation from the current gains (and ``starts``), and judge
    the answer.

    The violation is not convex: from several starts in turn (the current gains, then
    ``starts``, then half the current gains: lower gains are what usually restores margins and
    motor headroom) until one gives gains that pass every check; without one, the answer with
    the least violation is judged.

    Parameters
    ----------
    problem : Problem
    names : list of str
        The scenarios' names.
    before : list of ScenarioEvaluation
        The hard-model checks of the current gains (some failing).
    starts : sequence of numpy.ndarray
        More scaled starts (the classical rule's).

    Returns
    -------
    Feasibility
    """
    t0 = time.perf_counter()
    v0s = [problem.v_current, *starts, np.clip(0.5 * problem.v_current, problem.lo, problem.hi)]
    best = None
    for v0 in v0s:
        sol, violation = problem.least_violation(np.clip(v0, problem.lo, problem.hi),
                                                 FEASIBILITY_TIGHTEN)
        evaluations = evaluate(problem, problem.gains_of(sol.v), names)
        found = all(e.ok for e in evaluations)
        if best is None or found or violation < best[1]:
            best = (sol, violation, evaluations, found)
        if found:
            break
    sol, violation, evaluations, found = best
    gains = problem.gains_of(sol.v)
    unmet, reasons = [], []
    if not found:
        for e in evaluations:
            for check, ok in e.checks.items():
                if not ok:
                    value, why = _shortfall(problem, e, check)
                    unmet.append(f"{check.replace('_', ' ')} in scenario '{e.name}'{value}")
                    if why and why not in reasons:
                        reasons.append(why)
    return Feasibility(found=found, gains=gains, v=sol.v, violated_before=tuple(_failing(before)),
                       unmet=tuple(unmet), at_bounds=() if found else _at_bounds(problem, sol.v),
                       reasons=tuple(reasons), status=sol.status, iterations=sol.iterations,
                       violation=violation, seconds=time.perf_counter() - t0,
                       evaluations=evaluations)


def _shortfall(problem, evaluation, check) -> tuple:
    """``(" (value, required)", physical reason)`` of one failing check at the closest gains."""
    spec, p = problem.spec, evaluation.params
    axes = evaluation.axes
    if check in ("phase_margin", "gain_margin"):
        key, req, unit = (("phase_margin_deg", spec.phase_margin_deg, "deg")
                          if check == "phase_margin" else
                          ("gain_margin_db", spec.gain_margin_db, "dB"))
        axis = min(axes, key=lambda a: getattr(axes[a].margins, key))
        m = axes[axis].margins
        value = f" ({axis} {getattr(m, key):.1f} {unit}, {req:g} {unit} required)"
        fc_hz = m.crossover_hz
        if not math.isfinite(fc_hz):
            return value, ""
        w = 2 * math.pi * fc_hz
        lag = math.degrees(math.atan(w * p.tau_motor) + w * p.delay)
        return value, (f"on {axis} the motor lag {1e3 * p.tau_motor:.0f} ms and the delay "
                       f"{1e3 * p.delay:.1f} ms of this plant take {lag:.0f} deg of phase at "
                       f"the loop's crossover {fc_hz:.1f} Hz, which the lowest gains of the "
                       "box do not bring down far enough")
    if check == "no_motor_saturation":
        span = p.thrust_max - p.thrust_min
        hover = float(np.mean((p.hover_thrust() - p.thrust_min) / span))
        low = min(float(a.cmd.min()) for a in axes.values())
        high = max(float(a.cmd.max()) for a in axes.values())
        h = spec.headroom
        below, above = hover - h, 1 - h - hover
        side = ("below", below) if h - low >= high - (1 - h) else ("above", above)
        step = max(spec.step_deg.values())
        return (f" (motor commands {low:.3f}..{high:.3f}, {h:g}..{1 - h:g} allowed)",
                f"the hover command {hover:.0%} leaves {side[1]:.0%} of command {side[0]} it "
                f"(headroom {h:.0%}) for the motor differential of a {step:g} deg step, which "
                "even the lowest gains of the box need more of")
    if check == "overshoot":
        worst = max(a.metrics.overshoot_pct for a in axes.values())
        return (f" ({worst:.1f} %, {100 * spec.overshoot_max:g} % allowed)",
                "the angle and rate loops the box allows overshoot the step")
    return "", ""


def _at_bounds(problem, v) -> tuple:
    """The tuned gains at an edge of the box, with what puts the edge there."""
    spec, out = problem.spec, []
    for j, name in enumerate(problem.var_names):
        lo, hi, scale = problem.lo[j], problem.hi[j], problem.scale[j]
        field_name = name.split(".")[1]
        if v[j] <= lo + 1e-3 * max(abs(lo), 1e-9):
            if field_name == "rate_i" and math.isclose(lo, spec.rate_i_min_fraction):
                why = f"rate_i_min_fraction {spec.rate_i_min_fraction:g} of the current"
            elif math.isclose(lo, 1.0 / spec.trust_factor):
                why = f"1/{spec.trust_factor:g} of the current: trust_factor"
            else:
                why = "the firmware's or the box's lowest"
            out.append(f"{name} at its lowest, {lo * scale:.4g} ({why})")
        elif v[j] >= hi - 1e-3 * max(abs(hi), 1e-9):
            why = (f"{spec.trust_factor:g} x the current: trust_factor"
                   if math.isclose(hi, spec.trust_factor) else "the firmware's highest")
            out.append(f"{name} at its highest, {hi * scale:.4g} ({why})")
    return tuple(out)
