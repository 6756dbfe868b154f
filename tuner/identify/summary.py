"""From a solved stand fit to what it reports: values, intervals, correlations, warnings, RMS."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from quadtune.identify import defaults as D
from quadtune.identify.lsq import LsqResult, correlation, scaled_condition
from quadtune.identify.parameters import Directions

__all__ = ["ParameterSummary", "summarise", "identifiability_warning", "rms"]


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
    warnings = []
    for n in names:
        if D.Z95 * stderr[n] > abs(values[n]) and abs(values[n]) > 0:
            warnings.append(f"{n}: the 95 % interval is wider than the value")
    at_bound = [n for j, n in enumerate(names) if solution.at_bound[j]]
    if at_bound:
        warnings.append(f"at a bound, not determined by these data: {', '.join(at_bound)}")
    if not solution.converged:
        warnings.append(f"solver did not converge: {solution.message}")
    return ParameterSummary(values=values, nominal=nominal, stderr=stderr, ci95=ci,
                            correlation=correlation(cov), warnings=warnings)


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
