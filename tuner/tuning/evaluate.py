"""Verification on the hard-limited model: step metrics
(:func:`quadtune.analysis.step_response.step_metrics` in the 2 % band), the objective with exact
absolute values, the margins at hover (:mod:`quadtune.tuning.margins`) and the spec's checks
(:data:`quadtune.tuning.constraints.CONSTRAINTS`)."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from quadtune.model import AXES, Gains, PhysicalParams
from quadtune.analysis.step_response import StepMetrics, step_metrics
from quadtune.tuning.constraints import hard_checks
from quadtune.tuning.defaults import HEADROOM_SHORTFALL_MIN, OVERSHOOT_SHORTFALL_MIN, SETTLE_BAND
from quadtune.tuning.margins import LoopMargins, hover_loop_margins
from quadtune.tuning.problem import (ROWS_ANGLE, ROWS_CMD, ROWS_RATE, ROWS_RATE_SP, ROWS_THRUST,
                                     Problem)
from quadtune.tuning.reference import Trajectory
from quadtune.tuning.spec import TuneSpec

__all__ = ["AxisEvaluation", "ReferenceEvaluation", "ScenarioEvaluation", "Shortfalls",
           "tracking_errors", "trajectory_cost", "evaluate", "shortfalls", "aggregate"]


def tracking_errors(t, y, r) -> tuple[float, float]:
    """ITAE [s^2] and ISE [s] of the response ``y`` to a step of size ``r`` at ``t[0]``, the
    error normalised by the step.

    Parameters
    ----------
    t : numpy.ndarray
        Uniform times [s].
    y : numpy.ndarray
        The response (the unit of ``r``).
    r : float
        The step.
    """
    e = (r - y) / r
    dt = t[1] - t[0]
    return float(np.sum(t * np.abs(e)) * dt), float(np.sum(e ** 2) * dt)


@dataclass(frozen=True, kw_only=True)
class AxisEvaluation:
    """The standard step of one axis on the hard model, and that loop's margins at hover.

    Attributes
    ----------
    metrics : StepMetrics
        Rise, overshoot and settling (2 % band) of the step, relative to the step.
    itae : float
        Integral of time times the absolute error, error normalised by the step [s^2].
    ise : float
        Integral of the squared normalised error [s].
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
    d_noise_pct, d_noise_limit_pct : float or None
        The D term's noise at the motors from the recordings' gyro noise, and its limit [% of
        the command range, rms] (:mod:`quadtune.tuning.d_noise`); None without a spectrum or a
        D term on the axis.
    """

    metrics: StepMetrics
    itae: float
    ise: float
    margins: LoopMargins
    t: np.ndarray = field(repr=False)
    desired_deg: float
    angle_deg: np.ndarray = field(repr=False)
    thrust_n: np.ndarray = field(repr=False)
    cmd: np.ndarray = field(repr=False)
    d_noise_pct: float | None = None
    d_noise_limit_pct: float | None = None

    def to_dict(self) -> dict:
        """result.json's entry: step metrics, thrust and command extremes, margins (and the D
        noise, when measured)."""
        m, s = self.margins, self.metrics
        noise = ({} if self.d_noise_pct is None else
                 {"d_noise_pct": self.d_noise_pct, "d_noise_limit_pct": self.d_noise_limit_pct})
        return {**noise, "itae": self.itae, "ise": self.ise, "overshoot_pct": s.overshoot_pct,
                "rise_time_s": s.rise_time_s, "settling_time_s": s.settling_time_s,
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
        cmd_low, cmd_high, objective = np.inf, -np.inf, 0.0
        for tr in problem.trajectories:
            loop, roll = problem.hard_rollout(tr.n, tr.disturbance is not None)
            sp = np.vstack([tr.angles, np.full((1, tr.n), p.mass * p.g)])
            args = [loop.initial_state(p), sp, p.to_vector(), gains.to_vector(), problem.fc.to_vector()]
            _, y = roll(*args, *([] if tr.disturbance is None else [tr.disturbance]))
            cmd, thrust = y[ROWS_CMD], y[ROWS_THRUST]
            peak, low = max(peak, float(thrust.max())), min(low, float(thrust.min()))
            cmd_low, cmd_high = min(cmd_low, float(cmd.min())), max(cmd_high, float(cmd.max()))
            if tr.is_cost:
                objective += trajectory_cost(problem, tr, y)
            if tr.step_axis is not None:
                axis = AXES[tr.step_axis]
                ang, r = y[ROWS_ANGLE[tr.step_axis]], tr.angles[tr.step_axis, 0]
                steps[axis] = (step_metrics(problem.t, ang / r, final=1.0, settle_band=SETTLE_BAND),
                               tracking_errors(problem.t, ang, r), np.degrees(ang), thrust, cmd)
            else:
                refs[tr.name] = ReferenceEvaluation(
                    t=np.arange(tr.n) * problem.fc.dt, desired_deg=np.degrees(tr.angles),
                    angle_deg=np.degrees(y[ROWS_ANGLE]), max_cmd=float(cmd.max()),
                    min_cmd=float(cmd.min()))
        margins = hover_loop_margins(p, gains, problem.fc, problem.hard_opts)
        noise = problem.d_noise.rms(gains) if problem.d_noise is not None else {}
        axes = {axis: AxisEvaluation(
                    metrics=m, itae=itae, ise=ise, margins=margins[axis], t=problem.t,
                    desired_deg=spec.step_deg[axis], angle_deg=ang, thrust_n=thrust, cmd=cmd,
                    d_noise_pct=None if noise.get(axis) is None else 100 * noise[axis],
                    d_noise_limit_pct=None if noise.get(axis) is None
                    else 100 * problem.d_noise.limit[AXES.index(axis)])
                for axis, (m, (itae, ise), ang, thrust, cmd) in steps.items()}
        checks = hard_checks(spec, axes, (cmd_low, cmd_high))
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
