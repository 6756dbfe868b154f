"""Verification on the hard-limited model: step metrics, the objective with exact absolute
values, the margins at hover (:mod:`quadtune.tuning.margins`) and the spec's checks."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from quadtune.model import AXES, Gains, PhysicalParams
from quadtune.tuning.defaults import (CMD_TOL, HEADROOM_SHORTFALL_MIN, OVERSHOOT_SHORTFALL_MIN,
                                      OVERSHOOT_TOL_PCT, SETTLE_BAND)
from quadtune.tuning.margins import LoopMargins, loop_margins
from quadtune.tuning.problem import (ROWS_ANGLE, ROWS_CMD, ROWS_RATE, ROWS_RATE_SP, ROWS_THRUST,
                                     Problem)
from quadtune.tuning.reference import Trajectory
from quadtune.tuning.spec import TuneSpec

__all__ = ["StepMetrics", "AxisEvaluation", "ReferenceEvaluation", "ScenarioEvaluation",
           "Shortfalls", "step_metrics", "trajectory_cost", "evaluate", "shortfalls", "aggregate"]


@dataclass(frozen=True, kw_only=True)
class StepMetrics:
    """Metrics of one step response.

    Attributes
    ----------
    itae : float
        Integral of time times the absolute error, error normalised by the step [s^2].
    ise : float
        Integral of the squared normalised error [s].
    overshoot_pct : float
        Overshoot [% of the step].
    rise_time_s : float
        10-90 % rise time [s] (nan when the response never gets there).
    settling_time_s : float
        Time after which the response stays within the settling band [s] (nan: never).
    """

    itae: float
    ise: float
    overshoot_pct: float
    rise_time_s: float
    settling_time_s: float

    def to_dict(self) -> dict:
        """By field name."""
        return {"itae": self.itae, "ise": self.ise, "overshoot_pct": self.overshoot_pct,
                "rise_time_s": self.rise_time_s, "settling_time_s": self.settling_time_s}


def step_metrics(t, y, r, settle_band=SETTLE_BAND) -> StepMetrics:
    """ITAE, ISE (normalised by the step), overshoot [%], rise time 10-90 % and settling time [s]
    of the response ``y`` to a step of size ``r`` at ``t[0]`` (times [s])."""
    e = (r - y) / r
    dt = t[1] - t[0]
    yn = y / r
    over = max(0.0, float(yn.max() - 1.0)) * 100
    rise = float("nan")
    try:
        t10 = t[np.nonzero(yn >= 0.1)[0][0]]
        t90 = t[np.nonzero(yn >= 0.9)[0][0]]
        rise = float(t90 - t10)
    except IndexError:
        pass
    outside = np.nonzero(np.abs(yn - 1) > settle_band)[0]
    settle = float(t[outside[-1] + 1]) if outside.size and outside[-1] + 1 < t.size else (
        0.0 if not outside.size else float("nan"))
    return StepMetrics(itae=float(np.sum(t * np.abs(e)) * dt), ise=float(np.sum(e ** 2) * dt),
                       overshoot_pct=over, rise_time_s=rise, settling_time_s=settle)


@dataclass(frozen=True, kw_only=True)
class AxisEvaluation:
    """The standard step of one axis on the hard model, and that loop's margins at hover.

    Attributes
    ----------
    metrics : StepMetrics
    margins : LoopMargins
    t : numpy.ndarray (n,)
        Time [s].
    desired_deg : float
        The step [deg].
    angle_deg : numpy.ndarray (n,)
        The axis' angle [deg].
    thrust_n : numpy.ndarray (4, n)
        Motor thrusts [N].
    cmd : numpy.ndarray (4, n)
        Motor commands (0..1).
    """

    metrics: StepMetrics
    margins: LoopMargins
    t: np.ndarray = field(repr=False)
    desired_deg: float
    angle_deg: np.ndarray = field(repr=False)
    thrust_n: np.ndarray = field(repr=False)
    cmd: np.ndarray = field(repr=False)

    def to_dict(self) -> dict:
        """result.json's entry: step metrics, thrust and command extremes, margins."""
        m = self.margins
        return {**self.metrics.to_dict(),
                "peak_thrust_n": float(self.thrust_n.max()), "min_thrust_n": float(self.thrust_n.min()),
                "max_cmd": float(self.cmd.max()), "min_cmd": float(self.cmd.min()),
                "gain_margin_db": m.gain_margin_db, "phase_margin_deg": m.phase_margin_deg,
                "crossover_hz": m.crossover_hz, "phase_crossover_hz": m.phase_crossover_hz,
                "disk_margin": m.disk_margin}


@dataclass(frozen=True, kw_only=True)
class ReferenceEvaluation:
    """One objective reference (doublet, recording, disturbance) on the hard model.

    Attributes
    ----------
    t : numpy.ndarray (n,)
        Time [s].
    desired_deg, angle_deg : numpy.ndarray (3, n)
        Desired and flown roll, pitch, yaw [deg].
    max_cmd, min_cmd : float
        Extremes of the motor commands (0..1).
    """

    t: np.ndarray = field(repr=False)
    desired_deg: np.ndarray = field(repr=False)
    angle_deg: np.ndarray = field(repr=False)
    max_cmd: float
    min_cmd: float


@dataclass(frozen=True, kw_only=True)
class ScenarioEvaluation:
    """Hard-model metrics and constraint checks of one gain set in one scenario.

    Attributes
    ----------
    name : str
        The scenario.
    params : PhysicalParams
        Its plant.
    axes : dict
        Axis name -> :class:`AxisEvaluation` of its standard step.
    references : dict
        Reference name -> :class:`ReferenceEvaluation` (the objective's other references).
    checks : dict
        Check name -> whether it holds.
    objective : float
        The objective of this scenario (exact absolute values).
    peak_thrust_n, min_thrust_n : float
        Extremes of the motor thrusts over every rollout [N].
    """

    name: str
    params: PhysicalParams = field(repr=False)
    axes: dict
    references: dict
    checks: dict
    objective: float
    peak_thrust_n: float
    min_thrust_n: float

    @property
    def ok(self) -> bool:
        """Every check holds."""
        return all(self.checks.values())

    def to_dict(self) -> dict:
        """result.json's ``before``/``after`` entry of a scenario."""
        out = {"axes": {a: m.to_dict() for a, m in self.axes.items()}, "checks": dict(self.checks),
               "ok": self.ok, "objective": self.objective, "peak_thrust_n": self.peak_thrust_n,
               "min_thrust_n": self.min_thrust_n}
        if self.references:
            out["references"] = {k: {"max_cmd": r.max_cmd, "min_cmd": r.min_cmd}
                                 for k, r in self.references.items()}
        return out


def trajectory_cost(problem: Problem, tr: Trajectory, y: np.ndarray) -> float:
    """The NLP's cost of one rollout ``y`` (outputs x samples), with exact absolute values."""
    spec, dt = problem.spec, problem.fc.dt
    tw = tr.time_weights(spec.objective, dt)
    measure = np.abs if spec.objective == "itae" else np.square
    err = measure((tr.angles - y[ROWS_ANGLE]) / tr.scale[:, None])
    if spec.rate_weight > 0:
        er = (y[ROWS_RATE_SP] - y[ROWS_RATE]) / (tr.scale * problem.rate_norm)[:, None]
        err = err + spec.rate_weight * measure(er)
    cost = float(tr.weights @ (err @ tw))
    if spec.effort_weight > 0:
        cost += spec.effort_weight * float(np.sum(np.diff(y[ROWS_CMD], axis=1) ** 2))
    return cost


def evaluate(problem: Problem, gains: Gains, scen_names) -> list:
    """Hard-model metrics and constraint checks of ``gains`` in every scenario.

    Returns
    -------
    list of ScenarioEvaluation
        In the order of ``problem.scen_params`` (named by ``scen_names``).
    """
    spec = problem.spec
    out = []
    for name, p in zip(scen_names, problem.scen_params):
        steps, refs, peak, low = {}, {}, -np.inf, np.inf
        sat, objective = False, 0.0
        for tr in problem.trajectories:
            loop, roll = problem.hard_rollout(tr.n, tr.disturbance is not None)
            sp = np.vstack([tr.angles, np.full((1, tr.n), p.mass * p.g)])
            args = [loop.initial_state(p), sp, p.to_vector(), gains.to_vector(), problem.fc.to_vector()]
            _, y = roll(*args, *([] if tr.disturbance is None else [tr.disturbance]))
            cmd, thrust = y[ROWS_CMD], y[ROWS_THRUST]
            peak, low = max(peak, float(thrust.max())), min(low, float(thrust.min()))
            sat = (sat or cmd.max() > 1 - spec.headroom + CMD_TOL
                   or cmd.min() < spec.headroom - CMD_TOL)
            if tr.is_cost:
                objective += trajectory_cost(problem, tr, y)
            if tr.step_axis is not None:
                axis = AXES[tr.step_axis]
                ang = y[ROWS_ANGLE[tr.step_axis]]
                steps[axis] = (step_metrics(problem.t, ang, tr.angles[tr.step_axis, 0]),
                               np.degrees(ang), thrust, cmd)
            else:
                refs[tr.name] = ReferenceEvaluation(
                    t=np.arange(tr.n) * problem.fc.dt, desired_deg=np.degrees(tr.angles),
                    angle_deg=np.degrees(y[ROWS_ANGLE]), max_cmd=float(cmd.max()),
                    min_cmd=float(cmd.min()))
        margins = loop_margins(p, gains, problem.fc, problem.hard_opts)
        axes = {axis: AxisEvaluation(metrics=m, margins=margins[axis], t=problem.t,
                                     desired_deg=spec.step_deg[axis], angle_deg=ang,
                                     thrust_n=thrust, cmd=cmd)
                for axis, (m, ang, thrust, cmd) in steps.items()}
        checks = {
            "no_motor_saturation": not sat,
            "overshoot": all(axes[a].metrics.overshoot_pct <= 100 * spec.overshoot_max + OVERSHOOT_TOL_PCT
                             for a in AXES),
            "phase_margin": all(margins[a].phase_margin_deg >= spec.phase_margin_deg for a in AXES),
            "gain_margin": all(margins[a].gain_margin_db >= spec.gain_margin_db for a in AXES),
            "stable": all(margins[a].stable for a in AXES),
        }
        if spec.settling_time_s is not None:
            checks["settling_time"] = all(
                np.isfinite(axes[a].metrics.settling_time_s)
                and axes[a].metrics.settling_time_s <= spec.settling_time_s for a in AXES)
        out.append(ScenarioEvaluation(name=name, params=p, axes=axes, references=refs,
                                      checks=checks, objective=objective, peak_thrust_n=peak,
                                      min_thrust_n=low))
    return out


@dataclass(frozen=True, kw_only=True)
class Shortfalls:
    """By how much a hard-model check misses the spec.

    Attributes
    ----------
    headroom : float
        Largest excursion of a motor command beyond the headroom (fraction, 0 when met).
    overshoot : float
        Largest overshoot beyond the spec (fraction of the step, 0 when met).
    margins : bool
        Whether a margin or stability check fails.
    """

    headroom: float
    overshoot: float
    margins: bool

    @property
    def any(self) -> bool:
        """Something to tighten."""
        return bool(self.headroom or self.overshoot or self.margins)


def shortfalls(spec: TuneSpec, evals) -> Shortfalls:
    """The :class:`Shortfalls` of the evaluations ``evals`` (within the checks' tolerances: 0)."""
    head = over = 0.0
    margins = False
    for e in evals:
        for m in e.axes.values():
            max_cmd, min_cmd = float(m.cmd.max()), float(m.cmd.min())
            head = max(head, max_cmd - (1 - spec.headroom), spec.headroom - min_cmd)
            over = max(over, m.metrics.overshoot_pct / 100 - spec.overshoot_max)
        for r in e.references.values():
            head = max(head, r.max_cmd - (1 - spec.headroom), spec.headroom - r.min_cmd)
        margins = margins or not (e.checks["phase_margin"] and e.checks["gain_margin"]
                                  and e.checks["stable"])
    return Shortfalls(headroom=head if head > HEADROOM_SHORTFALL_MIN else 0.0,
                      overshoot=over if over > OVERSHOOT_SHORTFALL_MIN else 0.0, margins=margins)


def aggregate(spec: TuneSpec, evals) -> float:
    """The spec's aggregate (worst or mean) of the scenarios' objectives."""
    vals = [e.objective for e in evals]
    return float(max(vals) if spec.aggregate == "worst" else np.mean(vals))
