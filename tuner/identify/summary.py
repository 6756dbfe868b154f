"""From a solved stand fit to what it reports: values, intervals, correlations, warnings, RMS,
and whether the fit is good enough to tune from (:func:`fit_quality`)."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from quadtune.identify import defaults as D
from quadtune.identify.lsq import LsqResult, correlation, scaled_condition
from quadtune.identify.parameters import Directions, directions
from quadtune.identify.result import FitResult

__all__ = ["ParameterSummary", "summarise", "interval_warnings", "identifiability_warning",
           "rms", "FitQuality", "fit_quality", "NO_FIT"]


@dataclass(frozen=True, kw_only=True)
class ParameterSummary:
    """The free parameters of a fit in physical units [SI].

    Attributes
    ----------
    values, nominal, stderr : dict of str -> float
        Fitted value, nominal value and (reported) standard error.
    ci95 : dict of str -> (float, float)
        95 % intervals, value -/+ 1.96 standard errors.
    correlation : numpy.ndarray
        Correlations of the free parameters.
    warnings : list of str
        Wide intervals, parameters at a bound, no convergence.
    """

    values: dict
    nominal: dict
    stderr: dict
    ci95: dict
    correlation: np.ndarray
    warnings: list


def summarise(dirs: Directions, solution: LsqResult, theta, se, cov) -> ParameterSummary:
    """Values, intervals and warnings of the free parameters.

    Parameters
    ----------
    dirs : Directions
        Names, scales and nominal ``theta`` of the free parameters.
    solution : LsqResult
        The solver's result (bounds reached, convergence).
    theta : numpy.ndarray
        The fitted free parameters (scaled; the first ``k`` entries of ``solution.x``).
    se : numpy.ndarray
        Reported standard errors of ``theta`` (scaled).
    cov : numpy.ndarray
        Covariance of ``theta`` (scaled) for the correlations.
    """
    names = dirs.names
    scales = dirs.scales
    values = dirs.physical(theta)
    nominal = dirs.physical(dirs.nominal)
    stderr = {n: float(se[j] * scales[j]) for j, n in enumerate(names)}
    ci = {n: (values[n] - D.Z95 * stderr[n], values[n] + D.Z95 * stderr[n]) for n in names}
    warnings = interval_warnings(values, stderr)
    at_bound = [n for j, n in enumerate(names) if solution.at_bound[j]]
    if at_bound:
        warnings.append(f"at a bound, not determined by these data: {', '.join(at_bound)}")
    if not solution.converged:
        warnings.append(f"solver did not converge: {solution.message}")
    return ParameterSummary(values=values, nominal=nominal, stderr=stderr, ci95=ci,
                            correlation=correlation(cov), warnings=warnings)


def interval_warnings(values: dict, stderr: dict) -> list:
    """One warning per parameter whose 95 % interval is wider than its value.

    Parameters
    ----------
    values, stderr : dict of str -> float
        Values and standard errors [SI] by name.

    Returns
    -------
    list of str
        E.g. ``"izz: the 95 % interval is wider than the value"``.
    """
    return [f"{n}: the 95 % interval is wider than the value" for n in values
            if D.Z95 * stderr[n] > abs(values[n]) and abs(values[n]) > 0]


def identifiability_warning(jac: np.ndarray, names, *, name_involved: bool = True
                            ) -> tuple[float, str | None]:
    """Condition number of the column-scaled Jacobian, and a warning when it is too large.

    ``name_involved``: name only the parameters of the weakest direction (else all of them).
    """
    cond, null = scaled_condition(jac)
    if cond <= D.CONDITION_LIMIT:
        return cond, None
    if name_involved:
        involved = [names[j] for j in np.argsort(-np.abs(null)) if abs(null[j]) > D.NULL_INVOLVEMENT]
        return cond, (f"not identifiable from these data: {', '.join(involved)} "
                      f"(Jacobian condition number {cond:.2g}); fix one of them")
    return cond, (f"not identifiable from these data: {', '.join(names)} "
                  f"(condition number {cond:.2g})")


def rms(y: np.ndarray, meas: np.ndarray, mask: np.ndarray, channels: int) -> dict:
    """RMS errors of modelled ``y`` against ``meas`` (rows: angles [rad], then thrusts [N])
    on the samples of ``mask``: ``angle_deg`` [deg] and, with 7 channels, ``thrust_n`` [N]."""
    out = {"angle_deg": float(np.degrees(np.sqrt(np.mean((y[:3, mask] - meas[:3, mask]) ** 2))))}
    if channels == 7:
        out["thrust_n"] = float(np.sqrt(np.mean((y[3:7, mask] - meas[3:7, mask]) ** 2)))
    return out


@dataclass(frozen=True, kw_only=True)
class FitQuality:
    """Whether a fit may stand behind flashed gains, and why not.

    Attributes
    ----------
    passed : bool
        The fit converged, its residuals and held-out validation pass the thresholds of
        :mod:`quadtune.identify.defaults` (``QUALITY_*``), no parameter sits at a bound that is
        not physical, and its recordings passed their plausibility checks without a warning.
    tunable : bool
        The fit converged to finite residuals on recordings that move: a model to tune at all
        (False: the tuning would rest on nothing).
    reasons : list of str
        Each failing condition, in words.
    """

    passed: bool
    tunable: bool
    reasons: list = field(default_factory=list)


NO_FIT = FitQuality(passed=False, tunable=True, reasons=[
    "no model fit: the gains were tuned for the nominal vehicle file, never checked against a "
    "recording"])
"""The fit quality of a run tuned without a fit (``--no-fit``)."""


def _spread_deg(recorded: np.ndarray) -> float:
    """RMS of the recorded angles (rows 0-2, rad) about their means [deg], over all three axes."""
    a = np.asarray(recorded, float)[:3]
    with np.errstate(all="ignore"):
        return float(np.degrees(np.sqrt(np.mean((a - a.mean(axis=1, keepdims=True)) ** 2))))


def _at_bound(result: FitResult) -> list[str]:
    """Free parameters at a bound that is not physical (the 0.1x / 10x range, thrust offsets);
    a delay of 0 or a TEMA factor of 1 is a value, not a failure."""
    if not result.runs_:
        return []
    dirs = directions(result.runs_[0], result.names)
    out = []
    for j, n in enumerate(dirs.names):
        theta = result.values_[n] / dirs.scales[j]
        near = D.BOUND_TOL * max(1.0, abs(theta))
        physical = D.PARAMETER_BOUNDS.get(n, (None, None))
        if (theta - dirs.lower[j] < near and physical[0] is None) or \
                (dirs.upper[j] - theta < near and physical[1] is None):
            out.append(n)
    return out


def fit_quality(result: FitResult) -> FitQuality:
    """Check a fit against the thresholds of :mod:`quadtune.identify.defaults` before its model
    is used for flashed gains.

    Per recording: angle error RMS of the fitted model on the fitted part and on the held-out
    part at most ``QUALITY_MAX_ANGLE_RMS_DEG`` [deg] and at most ``QUALITY_MAX_RELATIVE_RMS``
    of the recording's angle spread; the spread at least ``QUALITY_MIN_SPREAD_DEG`` [deg];
    thrust error RMS at most ``QUALITY_MAX_THRUST_RMS_SHARE`` of the motor's maximum thrust.
    Also: the solver converged, no parameter is at a non-physical bound, and each recording's
    plausibility warnings (``StandRun.warnings``) are empty.

    Parameters
    ----------
    result : FitResult

    Returns
    -------
    FitQuality
    """
    reasons = []
    converged = bool(result.status_.get("converged"))
    if not converged:
        reasons.append(f"the model fit did not converge ({result.status_.get('message', '')})")
    runs = list(result.runs_)
    names = [Path(p).name if p is not None else f"recording {k + 1}"
             for k, p in enumerate(result.recordings)]
    after = list(result.residual_rms_.get("after") or [])
    valid = list(result.validation_.get("per_recording") or [])
    finite, moves = True, True
    for k, label in enumerate(names):
        trace = result.traces_[k] if k < len(result.traces_) else None
        spread = _spread_deg(trace.recorded) if trace is not None else math.nan
        res = after[k] if k < len(after) else {}
        angle = float(res.get("angle_deg", math.nan))
        held = float(valid[k]["fitted_deg"]) if len(valid) == len(names) else math.nan
        if not math.isfinite(angle) or not math.isfinite(spread):
            finite = False
            reasons.append(f"{label}: the fitted model's angles are not finite against the "
                           "recording (a sample out of range?)")
            continue
        if spread < D.QUALITY_MIN_SPREAD_DEG:
            moves = False
            reasons.append(f"{label}: the angles hardly move ({spread:.3g} deg RMS < "
                           f"{D.QUALITY_MIN_SPREAD_DEG:g} deg): nothing to identify")
            continue
        for part, err in (("fitted part", angle), ("held-out part", held)):
            if math.isnan(err):
                continue
            if not math.isfinite(err) or err > D.QUALITY_MAX_ANGLE_RMS_DEG:
                reasons.append(f"{label}: angle error RMS {err:.3g} deg on the {part} > "
                               f"{D.QUALITY_MAX_ANGLE_RMS_DEG:g} deg")
            elif err > D.QUALITY_MAX_RELATIVE_RMS * spread:
                reasons.append(f"{label}: angle error RMS {err:.3g} deg on the {part} is "
                               f"{100 * err / spread:.0f} % of the recording's spread "
                               f"{spread:.3g} deg (> {100 * D.QUALITY_MAX_RELATIVE_RMS:.0f} %)")
        if "thrust_n" in res:
            thrust, limit = float(res["thrust_n"]), math.nan
            if k < len(runs):
                limit = D.QUALITY_MAX_THRUST_RMS_SHARE * float(runs[k].params.thrust_max)
            if not math.isfinite(thrust):
                finite = False
                reasons.append(f"{label}: the thrust error is not finite (a sample out of range?)")
            elif thrust > limit:
                reasons.append(f"{label}: thrust error RMS {thrust:.3g} N > {limit:.3g} N "
                               f"({100 * D.QUALITY_MAX_THRUST_RMS_SHARE:.0f} % of the maximum "
                               "thrust)")
    at_bound = _at_bound(result) if converged else []
    if at_bound:
        reasons.append("at a bound, not determined by these data: " + ", ".join(at_bound))
    for k, run in enumerate(runs):
        label = names[k] if k < len(names) else f"recording {k + 1}"
        for w in getattr(run, "warnings", ()) or ():
            reasons.append(str(w) if label in str(w) else f"{label}: {w}")
    return FitQuality(passed=not reasons, tunable=converged and finite and moves,
                      reasons=reasons)
