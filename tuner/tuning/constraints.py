"""The constraints of a tune, in one table: what each asks (from the spec), in which unit, its
exact check on the hard-limited model (:func:`quadtune.tuning.evaluate.evaluate`), the worst
axis value the verdict shows, and its smooth counterpart in the NLP
(:mod:`quadtune.tuning.problem`).

A new constraint is one row of :data:`CONSTRAINTS`: the checks, the NLP's bounds and the
verdict's rows (:mod:`quadtune.app.verdict`) read it from here.

The hard checks read one scenario's evaluation: ``axes`` (axis name ->
:class:`quadtune.tuning.evaluate.AxisEvaluation`, the standard step of each axis with its
:class:`~quadtune.analysis.step_response.StepMetrics` and its loop's
:class:`~quadtune.tuning.margins.LoopMargins`) and ``commands``, the lowest and the highest
motor command (0..1) over every rollout of the scenario (steps and references).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from quadtune.model import AXES
from quadtune.tuning.defaults import CMD_TOL, D_NOISE_TOL, OVERSHOOT_TOL_PCT, SETTLE_BAND
from quadtune.tuning.spec import TuneSpec

__all__ = ["Smooth", "Constraint", "CONSTRAINTS", "constraint", "hard_checks", "max_violation",
           "envelope_bounds", "peak_sensitivity_bound", "ENVELOPE", "SENSITIVITY", "D_NOISE"]

ENVELOPE = "envelope"
"""A smooth counterpart that is a rollout block's time-domain envelope
(:data:`quadtune.tuning.blocks.ENVELOPES`): the smooth maximum of the excess over its bounds."""
SENSITIVITY = "sensitivity"
"""A smooth counterpart that is the NLP's sensitivity bound ``|1 + L|^2 >= 1 / Ms^2`` on every
loop at hover (:func:`quadtune.tuning.sensitivity.axis_sensitivity`)."""
D_NOISE = "d_noise"
"""A smooth counterpart that is the D-term noise at the motors per axis, the same sum as its
check (:class:`quadtune.tuning.d_noise.DNoise`): each axis' variance over its limit's <= 1."""


@dataclass(frozen=True, kw_only=True)
class Smooth:
    """The NLP constraint a hard check is the exact version of.

    Attributes
    ----------
    kind : str
        :data:`ENVELOPE`, :data:`SENSITIVITY` or :data:`D_NOISE`.
    limits : tuple of str
        The entries of :data:`quadtune.tuning.blocks.LIMIT_NAMES` an envelope is bounded by
        (one group of :data:`~quadtune.tuning.blocks.ENVELOPES`); empty for the sensitivity
        bound.
    bounds : callable
        ``(spec, tighten) -> dict``: an envelope's bound of each of its ``limits`` (fractions;
        ``tighten``: the search's ``headroom``, ``overshoot`` shortfalls, see
        :meth:`quadtune.tuning.problem.Problem.tighten`); for the sensitivity bound ``{"ms":
        the largest peak sensitivity that guarantees the requirement}`` (``{}``: none of its own);
        for the D noise ``{}`` (its limits are the problem's, :class:`~quadtune.tuning.d_noise.DNoise`).
    """

    kind: str
    limits: tuple = ()
    bounds: Callable


@dataclass(frozen=True, kw_only=True)
class Constraint:
    """One constraint of a tune.

    Attributes
    ----------
    name : str
        Its key in the checks (``ScenarioEvaluation.checks``, ``result.json``, ``verdict.json``).
    requirement : str
        What it asks, a template with one ``{}`` per value of ``limits``.
    unit : str
        Unit of its worst value (``"-"``: a range of motor commands, ``""``: no value).
    limits : callable
        ``spec -> tuple`` of the values the requirement states.
    holds : callable
        ``(spec, axes, commands) -> bool``: the hard-model check (module docstring).
    worst : callable or None
        ``axes -> value``: the worst axis in ``unit`` (the motor commands: ``(lowest,
        highest)``); None without a value.
    smooth : Smooth
        Its counterpart in the NLP.
    applies : callable
        ``(spec, axes) -> bool``: whether the spec (and the evaluation: a measured noise) asks
        for it.
    """

    name: str
    requirement: str
    unit: str
    limits: Callable
    holds: Callable
    worst: Callable | None
    smooth: Smooth
    applies: Callable = lambda spec, axes: True

    def requirement_text(self, spec: TuneSpec, fmt: Callable = str) -> str:
        """The requirement with the spec's values.

        Parameters
        ----------
        spec : TuneSpec
        fmt : callable
            Display form of a number (the report's :func:`quadtune.report.values.fmt`).
        """
        return self.requirement.format(*(fmt(v) for v in self.limits(spec)))


def _per_axis(axes, value) -> list:
    return [value(axes[a]) for a in AXES]


def _saturation_holds(spec: TuneSpec, axes, commands) -> bool:
    low, high = commands
    return not (high > 1 - spec.headroom + CMD_TOL or low < spec.headroom - CMD_TOL)


def _command_range(axes) -> tuple:
    return (float(np.nanmin(_per_axis(axes, lambda m: float(m.cmd.min())))),
            float(np.nanmax(_per_axis(axes, lambda m: float(m.cmd.max())))))


def _ms_of_phase_margin(spec: TuneSpec, tighten) -> dict:
    # |S| <= Ms guarantees PM >= 2 asin(1 / (2 Ms))
    return {"ms": 1 / (2 * math.sin(math.radians(spec.phase_margin_deg) / 2))}


def _ms_of_gain_margin(spec: TuneSpec, tighten) -> dict:
    # |S| <= Ms guarantees GM >= Ms / (Ms - 1)
    gm = 10 ** (spec.gain_margin_db / 20)
    return {"ms": gm / (gm - 1) if gm > 1 else np.inf}


def _margin(name: str, label: str, unit: str, field: str, bounds) -> Constraint:
    """A margin of every loop at least the spec's: ``field`` names both the spec's requirement
    and the :class:`~quadtune.tuning.margins.LoopMargins` value."""
    def value(m):
        return getattr(m.margins, field)

    return Constraint(
        name=name, requirement=f"{label} >= {{}} {unit} on every loop", unit=unit,
        limits=lambda spec: (getattr(spec, field),),
        holds=lambda spec, axes, commands: all(value(axes[a]) >= getattr(spec, field)
                                               for a in AXES),
        worst=lambda axes: float(np.nanmin(_per_axis(axes, value))),
        smooth=Smooth(kind=SENSITIVITY, bounds=bounds))


def _settles(spec: TuneSpec, axes, commands) -> bool:
    return all(np.isfinite(axes[a].metrics.settling_time_s)
               and axes[a].metrics.settling_time_s <= spec.settling_time_s for a in AXES)


CONSTRAINTS = (
    Constraint(
        name="no_motor_saturation", requirement="motor commands within [{}, {}]", unit="-",
        limits=lambda spec: (spec.headroom, 1 - spec.headroom),
        holds=_saturation_holds, worst=_command_range,
        smooth=Smooth(kind=ENVELOPE, limits=("command_max", "command_min"),
                      bounds=lambda spec, t: {"command_max": 1 - spec.headroom - t["headroom"],
                                              "command_min": spec.headroom + t["headroom"]})),
    Constraint(
        name="overshoot", requirement="overshoot <= {} % on every axis", unit="%",
        limits=lambda spec: (100 * spec.overshoot_max,),
        holds=lambda spec, axes, commands: all(
            axes[a].metrics.overshoot_pct <= 100 * spec.overshoot_max + OVERSHOOT_TOL_PCT
            for a in AXES),
        worst=lambda axes: float(np.nanmax(_per_axis(axes, lambda m: m.metrics.overshoot_pct))),
        smooth=Smooth(kind=ENVELOPE, limits=("overshoot",), bounds=lambda spec, t: {
            "overshoot": 1 + spec.overshoot_max - t["overshoot"]})),
    _margin("phase_margin", "phase margin", "deg", "phase_margin_deg", _ms_of_phase_margin),
    _margin("gain_margin", "gain margin", "dB", "gain_margin_db", _ms_of_gain_margin),
    Constraint(
        # the sensitivity bound keeps every loop's Nyquist curve away from -1 as the NLP moves
        # from stable current gains; stability itself is decided on the hard model only
        name="stable", requirement="every loop stable at hover (linearised)", unit="",
        limits=lambda spec: (),
        holds=lambda spec, axes, commands: all(axes[a].margins.stable for a in AXES),
        worst=None, smooth=Smooth(kind=SENSITIVITY, bounds=lambda spec, t: {})),
    Constraint(
        name="settling_time", requirement="within {} % after {} s", unit="s",
        limits=lambda spec: (100 * SETTLE_BAND, spec.settling_time_s),
        holds=_settles,
        worst=lambda axes: float(np.nanmax(_per_axis(axes, lambda m: m.metrics.settling_time_s))),
        smooth=Smooth(kind=ENVELOPE, limits=("settle_band",),
                      bounds=lambda spec, t: {"settle_band": SETTLE_BAND}),
        applies=lambda spec, axes: spec.settling_time_s is not None),
    Constraint(
        name="d_noise",
        requirement="D-term noise at the motors <= {} x the current gains' or {} % (rms) on "
                    "every axis",
        unit="%", limits=lambda spec: (1 + spec.d_noise_growth_max, spec.d_noise_floor_pct),
        holds=lambda spec, axes, commands: all(
            m.d_noise_pct <= m.d_noise_limit_pct * (1 + D_NOISE_TOL) for m in axes.values()
            if m.d_noise_pct is not None),
        worst=lambda axes: max((m.d_noise_pct for m in axes.values() if m.d_noise_pct is not None),
                               default=float("nan")),
        smooth=Smooth(kind=D_NOISE, bounds=lambda spec, t: {}),
        applies=lambda spec, axes: any(m.d_noise_pct is not None for m in axes.values())),
)
"""Every constraint, in the order of the checks and of the verdict's rows."""

_BY_NAME = {c.name: c for c in CONSTRAINTS}


def constraint(name: str) -> Constraint:
    """The constraint named ``name`` (a key of the checks).

    Parameters
    ----------
    name : str
    """
    return _BY_NAME[name]


def hard_checks(spec: TuneSpec, axes, commands) -> dict:
    """Each constraint the spec asks for, checked on one scenario's hard-model evaluation.

    Parameters
    ----------
    spec : TuneSpec
    axes : dict
        Axis name -> :class:`quadtune.tuning.evaluate.AxisEvaluation`.
    commands : tuple of float
        The lowest and the highest motor command over every rollout (0..1).

    Returns
    -------
    dict of str -> bool
        Constraint name -> whether it holds, in the order of :data:`CONSTRAINTS`.
    """
    return {c.name: bool(c.holds(spec, axes, commands)) for c in CONSTRAINTS
            if c.applies(spec, axes)}


def envelope_bounds(spec: TuneSpec, tighten: dict) -> dict:
    """The bound of every entry of :data:`~quadtune.tuning.blocks.LIMIT_NAMES` (the rollout
    blocks' envelopes), from the constraints whose smooth counterpart they are.

    Parameters
    ----------
    spec : TuneSpec
    tighten : dict
        ``headroom``, ``overshoot``: fractions taken off the bounds (the search's tightening).
    """
    out = {}
    for c in CONSTRAINTS:
        if c.smooth.kind == ENVELOPE:
            out.update(c.smooth.bounds(spec, tighten))
    return out


def peak_sensitivity_bound(spec: TuneSpec) -> float:
    """The largest peak sensitivity ``Ms`` of a loop at hover that guarantees every margin the
    spec asks for (``|1 + L| >= 1 / Ms`` gives ``PM >= 2 asin(1 / (2 Ms))`` and ``GM >= Ms /
    (Ms - 1)``): the smallest of the sensitivity counterparts' bounds.

    Parameters
    ----------
    spec : TuneSpec
    """
    bounds = [c.smooth.bounds(spec, {}) for c in CONSTRAINTS if c.smooth.kind == SENSITIVITY]
    return min(b["ms"] for b in bounds if "ms" in b)


def max_violation(g, lbg, ubg) -> float:
    """The largest violation of constraint rows ``g`` against their bounds ``lbg <= g <= ubg``
    (0: every row met): IPOPT's max-norm of a point's infeasibility, in each row's unit."""
    g = np.asarray(g, float)
    return float(np.max(np.maximum(np.maximum(g - ubg, lbg - g), 0.0), initial=0.0))
