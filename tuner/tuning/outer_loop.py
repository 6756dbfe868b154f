"""The verified outer loop around IPOPT's candidates, shared by every tune (the physical optimum's
and each firmware family's inside its box): :func:`tighten_rounds` checks the best candidate on
the hard model and re-solves with tightened bounds where the smooth model was optimistic;
:func:`pull_back` moves candidates towards an anchor until one passes every check (and, for a
firmware, is what its parameter file flies)."""

from __future__ import annotations

import numpy as np

from quadtune.tuning.defaults import (IMPROVEMENT_TOL, MS_TIGHTEN, PULL_BACK_STEPS,
                                     TIGHTEN_ROUNDS, TIGHTEN_STEP)
from quadtune.tuning.evaluate import aggregate, evaluate, shortfalls
from quadtune.tuning.problem import Problem
from quadtune.tuning.result import StartRecord

__all__ = ["FEASIBILITY_START", "tighten_rounds", "pull_back"]

FEASIBILITY_START = "feasibility search"
"""The start record of phase one's gains (the constraint violation minimised)."""


def tighten_rounds(problem: Problem, runs: list, solver_stats: list, names, snap=None) -> tuple:
    """Check the best candidate on the hard model and the exact margins; where the smooth
    model was optimistic, tighten those bounds and solve again from it (up to TIGHTEN_ROUNDS).
    Appends the re-solves to ``runs``/``solver_stats``; returns (best index, {index: evaluation}).
    ``snap`` (optional, a firmware's :func:`~quadtune.tuning.firmware_check.snapper`): the
    gains its file flies are what is checked (a family's re-solve, whose optimum sits on a
    constraint that the file's rounding may cross)."""
    spec = problem.spec
    best = int(np.argmin([s.objective_smooth for s in solver_stats]))
    tighten = {"headroom": 0.0, "overshoot": 0.0, "ms": 1.0}
    checked = {}  # candidate index -> its evaluation at full step
    for round_ in range(1, TIGHTEN_ROUNDS + 1):
        gains = problem.gains_of(runs[best])
        checked[best] = evaluate(problem, (snap(gains) or gains) if snap else gains, names)
        short = shortfalls(spec, checked[best])
        if all(e.ok for e in checked[best]) or not short.any:
            break
        tighten["headroom"] += short.headroom + TIGHTEN_STEP * bool(short.headroom)
        tighten["overshoot"] += short.overshoot + TIGHTEN_STEP * bool(short.overshoot)
        tighten["ms"] *= MS_TIGHTEN if short.margins else 1.0
        problem.tighten(tighten)
        sol = problem.solve(runs[best])
        runs.append(sol.v)
        solver_stats.append(StartRecord(
            start=solver_stats[best].start, status=sol.status, success=sol.success,
            iterations=sol.iterations, objective_smooth=problem.smooth_objective(sol.v),
            threads=problem.parallel, tightened_rounds=round_, tightened=dict(tighten)))
        best = len(runs) - 1
    problem.tighten(None)
    return best, checked


def pull_back(problem: Problem, runs, solver_stats, best, checked, names, obj_before,
               snap=None, accept=None, anchor=None, screen=None, snapped_checked=False):
    """Every candidate, best first, pulled back towards ``anchor`` (the current gains, or the
    feasible point when they are unsafe) until it passes every check and beats
    ``obj_before``: (gains, evaluation, how) or (None, None, "").

    ``snap`` (a target firmware's :func:`~quadtune.tuning.firmware_check.snapper`) turns each
    candidate into the gains its parameter file flies (None: the file cannot hold it); those
    are what is checked and proposed. ``accept(gains) -> bool`` (optional) is one more check a
    candidate must pass (the payload interval's). ``screen(gains) -> bool`` (optional) is a
    cheap test before the hard-model check: False skips the candidate (a family's re-solve
    screens by the smooth objective, which costs one evaluation where the check's margins
    cost 0.15 s a scenario). ``snapped_checked``: ``checked`` holds the checks of the snapped
    candidates (:func:`tighten_rounds` with ``snap``), reused at the full step."""
    spec = problem.spec
    anchor = problem.v_current if anchor is None else anchor
    order = np.argsort([s.objective_smooth for s in solver_stats])
    order = [best] + [k for k in order if k != best]
    for k in order:
        for alpha in PULL_BACK_STEPS:
            g = problem.gains_of(anchor + alpha * (runs[k] - anchor))
            if snap is not None:
                g = snap(g)
                if g is None or (screen is not None and not screen(g)):
                    continue
                ev = (checked[k] if snapped_checked and alpha == 1.0 and k in checked
                      else evaluate(problem, g, names))
            else:
                ev = checked[k] if alpha == 1.0 and k in checked else evaluate(problem, g, names)
            if (all(e.ok for e in ev) and aggregate(spec, ev) < obj_before * (1 - IMPROVEMENT_TOL)
                    and (accept is None or accept(g))):
                rounds = solver_stats[k].tightened_rounds
                how = ("the feasibility search's gains (the constraint violation minimised)"
                       if solver_stats[k].start == FEASIBILITY_START else
                       f"IPOPT from the {solver_stats[k].start} start")
                how = (how
                       + (f", re-solved {rounds}x with the bounds tightened to the hard-model check"
                          if rounds else "")
                       + ("" if alpha == 1.0 else f", pulled back to {alpha:.0%} of its step to "
                          "meet every constraint"))
                return g, ev, how
    return None, None, ""


