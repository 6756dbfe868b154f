"""One proposal per firmware family when the run names no firmware.

The physical optimum is tuned unbounded; its file for a family is kept when that firmware can
hold it (every value in range, no term lost to rounding, the rounded values pass every check).
Otherwise the same solver runs again inside the family's box, as ``--firmware`` tunes
(:func:`quadtune.tuning.firmware_check.gain_limits`, ``structure_options``, ``tied_gains``,
the outer loop of :mod:`quadtune.tuning.outer_loop` with the family's ``snapper``), from the
physical optimum moved into the box (:func:`quadtune.firmware.propose.in_box`) and with the
current gains as moved into the box as the anchor of the pull-back. Each family then has its
own proposal and what its box costs against the unbounded optimum, or the physical reason no
gains in the box pass. The re-solves run side by side; one gives up once IPOPT's objective has
stayed above what the file must beat outside the smooth constraints (``FAMILY_GIVE_UP_ITER``),
and one that ends outside them gets no re-solves with tightened bounds.
"""

from __future__ import annotations

import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, replace

import numpy as np

from quadtune.model import AXES, Gains

from quadtune.firmware.propose import in_box, normalisation, physical_bounds, propose
from quadtune.tuning.defaults import (FAMILY_INFEASIBLE_TOL, FAMILY_MAX_ITER,
                                      FAMILY_SCREEN_RTOL)
from quadtune.tuning.evaluate import aggregate, evaluate
from quadtune.tuning.firmware_check import (FirmwareCheck, gain_limits, snapper,
                                            structure_options, thrust_curve_of, tied_axes,
                                            tied_gains)
from quadtune.tuning.outer_loop import pull_back, tighten_rounds
from quadtune.tuning.payload_range import holds_payload_range
from quadtune.tuning.problem import GAVE_UP, Problem
from quadtune.tuning.result import GAIN_UNITS, StartRecord
from quadtune.tuning.spec import scenario_params

__all__ = ["FamilyRun", "family_checks", "needs_own_box"]

_START = "physical optimum in the box"
"""The start record of a family's re-solve."""

_INFEASIBLE = "Infeasible_Problem_Detected"
"""IPOPT's status when no point of the box meets the constraints (ArduPilot's box on paper_x)."""


@dataclass(frozen=True, kw_only=True)
class FamilyRun:
    """What the family re-solves cost (``SolverRecord.families``).

    Attributes
    ----------
    firmware : str
        ``"family@version"``.
    resolved : bool
        The physical optimum did not fit the box, so the NLP was solved inside it.
    iterations : int
        IPOPT iterations of the re-solve (with its tightened re-solves).
    wall_time_s : float
        Build, solve, checks and file of this family [s].
    """

    firmware: str
    resolved: bool
    iterations: int
    wall_time_s: float

    def to_dict(self) -> dict:
        """JSON-ready."""
        return {"firmware": self.firmware, "resolved": self.resolved,
                "iterations": self.iterations, "wall_time_s": self.wall_time_s}


def needs_own_box(check: FirmwareCheck) -> bool:
    """The physical optimum's file ``check`` cannot be flashed for what it holds: a value out
    of range or lost to rounding, values that stand for no gains, or rounded values that fail
    a check."""
    return bool(check.error) or not check.file.representable or check.checks_hold is False


def family_checks(vehicle, params, current: Gains, fc, spec, scenarios, references, threads,
                  optimum, range_accept: bool, gyro_noise=None) -> tuple:
    """Each default firmware family's file: the physical optimum's where it fits, else the
    proposal re-solved inside the family's box.

    Parameters
    ----------
    vehicle : Vehicle
        The nominal vehicle (the FC's configuration).
    params : PhysicalParams
        The fitted plant without payload.
    current : Gains
        The FC's current gains.
    fc : FCConfig
    spec : TuneSpec
        The run's spec (no target firmware).
    scenarios : list of Scenario
        The scenarios the optimum was solved for (with the payload rounds' points).
    references : sequence of Reference
    threads : int
        Threads the re-solves share: as many side by side as there are threads (each
        evaluation of one on its share of them).
    optimum : TuneResult
        The physical optimum's tune, ``firmware`` its files per family.
    range_accept : bool
        A family's proposal must also hold the payload interval's checks.
    gyro_noise : GyroNoise, optional
        The recordings' gyro noise: the D-term noise limit holds in each box too.

    Returns
    -------
    (list of FirmwareCheck, list of FamilyRun)
    """
    boxes = [check for check in optimum.firmware if needs_own_box(check)]
    side_by_side = max(1, min(threads, len(boxes)))
    per_family = max(1, threads // side_by_side)

    def one(check):
        t0 = time.perf_counter()
        if not needs_own_box(check):
            cost = check.objective / optimum.objective_after
            return (replace(check, box_cost=float(cost) if np.isfinite(cost) else 1.0),
                    FamilyRun(firmware=check.label, resolved=False, iterations=0,
                              wall_time_s=time.perf_counter() - t0))
        family, iterations = _in_box(vehicle, params, current, fc, spec, scenarios, references,
                                     per_family, optimum, check.label, range_accept, gyro_noise)
        return family, FamilyRun(firmware=check.label, resolved=True, iterations=iterations,
                                 wall_time_s=time.perf_counter() - t0)

    # the re-solves side by side, each evaluation on its share of the threads: one IPOPT
    # iteration of a family's NLP costs about as much on one thread as on two (15 against
    # 18 ms on 2 cores), so two at once took 0.77 s where one after the other took 1.01 s
    # (the benchmark's Betaflight and ArduPilot, medians of 5, single-threaded BLAS)
    with ThreadPoolExecutor(side_by_side) as pool:
        done = list(pool.map(one, optimum.firmware))
    return [d[0] for d in done], [d[1] for d in done]


def _in_box(vehicle, params, current, fc, spec, scenarios, references, threads, optimum,
            firmware: str, range_accept: bool, gyro_noise=None) -> tuple:
    """The tune inside ``firmware``'s box: ``(FirmwareCheck, IPOPT iterations)``."""
    curve = thrust_curve_of(vehicle)
    names = [s.name for s in scenarios]
    start = in_box(vehicle, current, firmware, thrust_curve=curve)
    problem = Problem(replace(spec, max_iter=min(spec.max_iter, FAMILY_MAX_ITER)),
                      [scenario_params(vehicle, params, s) for s in scenarios], fc, start,
                      references if spec.reference == "recorded" else (),
                      limits=gain_limits(vehicle, firmware),
                      structure=structure_options(firmware, vehicle),
                      tied_roll_pitch=tied_gains(firmware), tied_axes=tied_axes(firmware),
                      gyro_noise=gyro_noise, parallel=threads)
    # the current gains as this firmware stores and flies them: what its proposal must beat
    # (the smooth objective: within 0.02 % of the hard model's, without the margins' 0.3 s)
    obj_before = problem.smooth_objective(problem.v_current)
    v0 = np.clip(problem.v_of(in_box(vehicle, optimum.after, firmware, thrust_curve=curve)),
                 problem.lo, problem.hi)
    # what the file must beat, as its screen asks: beyond it, a solve still outside the
    # constraints gives up (FAMILY_GIVE_UP_ITER)
    give_up_above = obj_before * (1 + FAMILY_SCREEN_RTOL)
    sol = problem.solve(v0, give_up_above=give_up_above)
    runs = [sol.v]
    stats = [StartRecord(start=_START, status=sol.status, success=sol.success,
                         iterations=sol.iterations,
                         objective_smooth=problem.smooth_objective(sol.v),
                         threads=problem.parallel)]
    snap = snapper(vehicle, firmware)
    if (sol.status in (_INFEASIBLE, GAVE_UP)
            or problem.constraint_violation(sol.v) > FAMILY_INFEASIBLE_TOL):
        # IPOPT found no point of the box that meets the smooth constraints (it says so, it
        # gave up above what the file must beat, or it stopped at FAMILY_MAX_ITER outside
        # them): the tightening rounds answer a hard-model check that a met smooth model does
        # not, and tighter bounds only move this one's target further away; check where it
        # stopped
        g = problem.gains_of(sol.v)
        best, checked = 0, {0: evaluate(problem, snap(g) or g, names)}
    else:
        best, checked = tighten_rounds(problem, runs, stats, names, snap)
    accept = ((lambda g: holds_payload_range(problem, vehicle, params, g)) if range_accept
              else None)

    def screen(g):   # the smooth objective of what the file flies, before the hard model
        return (problem.smooth_objective(problem.v_of(g))
                < obj_before * (1 + FAMILY_SCREEN_RTOL))

    # towards the current gains as the firmware stores them, else (when IPOPT found a solution
    # in the box) towards the optimum's start
    for anchor in (problem.v_current, v0) if stats[best].success else (problem.v_current,):
        chosen, chosen_eval, how = pull_back(problem, runs, stats, best, checked, names,
                                             obj_before, snap, accept, anchor=anchor,
                                             screen=screen, snapped_checked=True)
        if chosen is not None:
            break
    iterations = sum(s.iterations for s in stats)
    if chosen is not None:
        objective = aggregate(spec, chosen_eval)
        cost = objective / optimum.objective_after
        note = (f"status: tuned inside the {firmware} ranges from the physical optimum ({how}, as "
                f"{firmware} stores it): objective {objective:.4g}, {cost:.3f} x the unbounded "
                f"optimum's, {objective / obj_before:.3f} x the current gains'")
        file = propose(vehicle, chosen, firmware, note=note, thrust_curve=curve, flashable=False)
        return FirmwareCheck(file=file, flown=chosen, rounded=True, evaluations=chosen_eval,
                             objective=float(objective), target=False, source="family box",
                             box_cost=float(cost), how=how), iterations
    # no gains in the box pass: the file holds the box's best candidate, with the reason
    candidate = problem.gains_of(runs[best])
    evaluations = checked.get(best) or evaluate(problem, candidate, names)
    reason = box_reason(vehicle, firmware, spec.variables, optimum.after, evaluations,
                        aggregate(spec, evaluations), obj_before)
    if sol.status == GAVE_UP:
        reason += (f" (IPOPT stopped after {sol.iterations} iterations: outside the constraints,"
                   f" its objective had stayed above the current gains' {obj_before:.4g})")
    file = propose(vehicle, candidate, firmware, thrust_curve=curve, flashable=False,
                   note=f"status: no gains inside the {firmware} ranges pass: {reason}")
    return FirmwareCheck(file=file, flown=candidate, rounded=True, evaluations=evaluations,
                         objective=float("nan"), target=False, source="family box",
                         reason=reason), iterations


def box_reason(vehicle, firmware: str, variables, optimum: Gains, evaluations,
               objective: float, objective_before: float) -> str:
    """Why no gains inside ``firmware``'s box pass, in physical terms: each tuned gain of the
    unbounded optimum the box cannot hold (with the parameter that limits it and the torque a
    unit command makes on that axis of this vehicle), and what the box's best gains fail.

    Parameters
    ----------
    vehicle : Vehicle
    firmware : str
        ``"family@version"``.
    variables : sequence of str
        The tuned gain fields.
    optimum : Gains
        The unbounded optimum (physical units).
    evaluations : list of ScenarioEvaluation
        The hard-model checks of the box's best candidate.
    objective, objective_before : float
        The candidate's objective and the current gains' (in this firmware's structure).
    """
    curve = thrust_curve_of(vehicle)
    bounds = physical_bounds(vehicle, firmware, thrust_curve=curve)
    tau = normalisation(vehicle, firmware, thrust_curve=curve).torque_per_command
    parts = []
    for axis in AXES:
        box = bounds.axis(axis)
        for f in variables:
            if f not in box:
                continue
            value, r = getattr(getattr(optimum, axis), f), box[f]
            side = "above the most" if value > r.high else "below the least" if value < r.low else ""
            if side:
                unit = GAIN_UNITS.get(f, "")
                parts.append(f"{axis} needs {f} {value:.4g} {unit}, {side} {r.parameter} holds "
                             f"({(r.high if value > r.high else r.low):.4g} {unit}; its {axis} "
                             f"torque per unit command is {tau[axis]:.3g} N m)")
    failing = [(e.name, k) for e in evaluations for k, ok in e.checks.items() if not ok]
    if failing:
        parts.append("the best gains inside the box fail " + ", ".join(
            f"{k.replace('_', ' ')} in scenario '{s}'" for s, k in failing[:4]))
    elif not objective < objective_before:
        parts.append(f"the best gains inside the box do not beat the current gains (objective "
                     f"{objective:.4g} against {objective_before:.4g})")
    else:
        parts.append("the box's gains that pass every check are lost in the file's rounding")
    return "; ".join(parts)
