"""From the information of a set of recordings to what a lab reads: predicted intervals, the
fit's warnings before the fit, and what the stand cannot separate.

:func:`predict` turns an :class:`~quadtune.identify.information.Information` into predicted
95 % intervals and correlations, and runs the fit's own tests on them (the same functions and
thresholds as :mod:`quadtune.identify.summary` and :func:`quadtune.identify.fit.
correlation_warnings`), so that a warning predicted here reads as the fit will write it.

:func:`inseparable` is a property of the stand, not of one programme: given the information of
every manoeuvre of the family together (any programme is a non-negative combination of them,
so its information can see no direction that theirs sum cannot), a parameter whose variance
inflation ``cov_jj F_jj`` (``1 / (1 - R^2)`` on the others) still exceeds
:data:`~quadtune.identify.design_defaults.SEPARABILITY_VIF` is one that no programme separates.
The parameters of that near-null direction of the normalised information are named together,
with the measurement from :data:`~quadtune.identify.design_defaults.MEASUREMENTS` that
separates them best (its accuracy added as prior information).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from quadtune.model import PARAM_UNITS

from quadtune.identify import defaults as D
from quadtune.identify import design_defaults as DD
from quadtune.identify.fit import correlation_warnings
from quadtune.identify.information import Information
from quadtune.identify.summary import identifiability_warning, interval_warnings

__all__ = ["ParameterPrediction", "Prediction", "predict", "covariance", "MeasurementOption",
           "Inseparable", "inseparable", "parameter_unit"]

_UNSEEN = 1e-12
"""Eigenvalue of the column-normalised ``J^T J`` (largest 1) below which a direction is not seen
at all (round-off of a zero column)."""
_UNSEEN_COLUMN = 1e-8
"""Sensitivity norm, relative to the largest parameter's (all scaled to their nominal values),
below which a parameter is not seen at all: the round-off of a zero column."""


def parameter_unit(name: str) -> str:
    """The unit of a free parameter (``-`` for factors)."""
    return PARAM_UNITS.get(name, "-")


def covariance(info: Information) -> np.ndarray:
    """The covariance of the estimates (scaled), ``inf`` on the diagonal for a parameter the data
    do not see at all (no sensitivity, or a combination without information: the fit would
    leave it where it started).

    The sandwich ``B M B`` is formed on the column-normalised information (each parameter's
    sensitivity scaled to 1), so that a parameter seen only a little gets the wide interval it
    has, not the zero of a pseudo-inverse's cut-off.
    """
    a, m = info.jtj, info.meat
    k = a.shape[0]
    d = np.sqrt(np.maximum(np.diag(a), 0.0))
    cov = np.full((k, k), np.nan)
    np.fill_diagonal(cov, np.inf)
    seen = d > _UNSEEN_COLUMN * max(float(d.max()), D.TINY)
    idx = np.nonzero(seen)[0]
    if idx.size:
        an = a[np.ix_(idx, idx)] / np.outer(d[idx], d[idx])
        ev, vec = np.linalg.eigh(an)
        for e, v in zip(ev, vec.T):
            if e < _UNSEEN * ev[-1]:
                seen[idx[np.abs(v) > D.NULL_INVOLVEMENT]] = False
    keep = np.nonzero(seen)[0]
    if keep.size:
        dk = d[keep]
        an = a[np.ix_(keep, keep)] / np.outer(dk, dk)
        mn = m[np.ix_(keep, keep)] / np.outer(dk, dk)
        inv = np.linalg.inv(an)
        cov[np.ix_(keep, keep)] = (inv @ mn @ inv) / np.outer(dk, dk)
    return cov


@dataclass(frozen=True, kw_only=True)
class ParameterPrediction:
    """One free parameter's predicted uncertainty.

    Attributes
    ----------
    name, unit : str
    nominal : float
        Where it was predicted [SI].
    stderr : float
        Predicted standard deviation of the fit's estimate [SI] (``inf``: not seen).
    ci95 : (float, float)
        ``nominal -/+ 1.96 stderr`` [SI].
    relative_pct : float
        Half-width of the interval as a share of the nominal value (of the parameter's typical
        value when the nominal is zero, e.g. 5 ms for a delay) [%].
    """

    name: str
    unit: str
    nominal: float
    stderr: float
    ci95: tuple
    relative_pct: float

    def to_dict(self) -> dict:
        """JSON-ready."""
        return {"unit": self.unit, "nominal": self.nominal, "stderr": self.stderr,
                "ci95": list(self.ci95), "relative_pct": self.relative_pct}


@dataclass(frozen=True, kw_only=True)
class Prediction:
    """What a closed-loop fit of these data will report, predicted before the fit.

    Attributes
    ----------
    names : tuple of str
        Free parameters.
    parameters : tuple of ParameterPrediction
        In the order of ``names``.
    correlation : numpy.ndarray (k, k)
        Predicted correlations of the estimates (NaN for a parameter not seen).
    warnings : list of str
        The fit's warnings, predicted: strongly correlated pairs (the fit's threshold),
        intervals wider than the value, an ill-conditioned Jacobian, parameters not seen.
    weak : tuple of str
        Parameters of the warnings and of pairs correlated beyond
        :data:`~quadtune.identify.design_defaults.CHECK_CORRELATION`.
    weak_pairs : list of str
        Those pairs, ``"tau_motor/delay -0.90"``.
    condition_number : float
        Of the column-scaled Jacobian (the fit's identifiability test).
    duration_s : float
        Length of the data [s].
    """

    names: tuple
    parameters: tuple
    correlation: np.ndarray
    warnings: list
    weak: tuple
    weak_pairs: list
    condition_number: float
    duration_s: float

    def parameter(self, name: str) -> ParameterPrediction:
        """The prediction of one parameter."""
        return self.parameters[self.names.index(name)]

    @property
    def stderr(self) -> dict:
        """Predicted standard deviations [SI] by name."""
        return {p.name: p.stderr for p in self.parameters}

    def to_dict(self) -> dict:
        """JSON-ready."""
        return {"free": list(self.names),
                "parameters": {p.name: p.to_dict() for p in self.parameters},
                "correlation": np.asarray(self.correlation).tolist(),
                "warnings": list(self.warnings), "weak": list(self.weak),
                "weak_pairs": list(self.weak_pairs),
                "condition_number": self.condition_number, "duration_s": self.duration_s}

    def to_pandas(self):
        """Table: nominal, stderr, ci95_low, ci95_high, relative_pct [%] by parameter."""
        import pandas as pd

        return pd.DataFrame([{"parameter": p.name, "unit": p.unit, "nominal": p.nominal,
                              "stderr": p.stderr, "ci95_low": p.ci95[0], "ci95_high": p.ci95[1],
                              "relative_pct": p.relative_pct}
                             for p in self.parameters]).set_index("parameter")


def predict(info: Information, centre: dict | None = None) -> Prediction:
    """Predicted intervals, correlations and warnings of a fit with this information.

    Parameters
    ----------
    info : Information
    centre : dict of str -> float, optional
        Where the intervals are centred [SI] (e.g. a fit's values; default the nominal ones).

    Returns
    -------
    Prediction
    """
    names = tuple(info.names)
    cov = covariance(info)
    sd_scaled = np.sqrt(np.maximum(np.diag(cov), 0.0))
    values = info.nominal * info.scales
    if centre:
        values = np.array([float(centre.get(n, v)) for n, v in zip(names, values)])
    sd = sd_scaled * info.scales
    typical = np.where(np.abs(values) > 0, np.abs(values), info.scales)
    params = []
    for j, n in enumerate(names):
        half = D.Z95 * sd[j]
        rel = 100.0 * half / typical[j]
        params.append(ParameterPrediction(name=n, unit=parameter_unit(n), nominal=float(values[j]),
                                          stderr=float(sd[j]),
                                          ci95=(float(values[j] - half), float(values[j] + half)),
                                          relative_pct=float(rel)))
    with np.errstate(invalid="ignore", divide="ignore"):
        corr = cov / np.sqrt(np.outer(np.diag(cov), np.diag(cov)))
    corr[~np.isfinite(corr)] = np.nan
    np.fill_diagonal(corr, 1.0)
    blind = [n for j, n in enumerate(names) if not math.isfinite(sd[j])]
    warnings = []
    if blind:
        warnings.append("not identifiable from these data: " + ", ".join(blind)
                        + " (no information: the manoeuvres never move them)")
    cond, warning = identifiability_warning(info.jacobian_root(), list(names))
    if warning and not blind:
        warnings.append(warning)
    finite = np.nan_to_num(corr, nan=0.0)
    warnings += correlation_warnings(list(names), finite)
    warnings += interval_warnings({n: float(values[j]) for j, n in enumerate(names)},
                                  {n: float(sd[j]) for j, n in enumerate(names)})
    pairs = [(names[i], names[j], finite[i, j]) for i in range(len(names))
             for j in range(i + 1, len(names)) if abs(finite[i, j]) >= DD.CHECK_CORRELATION]
    weak = set(blind)
    for w in warnings:
        weak |= {n for n in names if _names_in(w, n)}
    for a, b, _ in pairs:
        weak |= {a, b}
    return Prediction(names=names, parameters=tuple(params), correlation=corr,
                      warnings=warnings, weak=tuple(n for n in names if n in weak),
                      weak_pairs=[f"{a}/{b} {c:+.2f}" for a, b, c in pairs],
                      condition_number=float(cond), duration_s=float(info.duration_s))


def _names_in(text: str, name: str) -> bool:
    """Whether ``name`` appears in ``text`` as a whole word of a parameter list."""
    import re

    return re.search(rf"(?<![a-z_0-9]){re.escape(name)}(?![a-z_0-9])", text) is not None


@dataclass(frozen=True, kw_only=True)
class MeasurementOption:
    """A measurement besides the stand and what it would leave of a group's uncertainty.

    Attributes
    ----------
    parameter : str
        What it measures directly (one of the group).
    what : str
        How (:data:`~quadtune.identify.design_defaults.MEASUREMENTS`).
    accuracy : float
        Its relative standard deviation (share of the parameter's nominal value, or of its
        typical value when that is zero).
    stderr_after : dict of str -> float
        The group's predicted standard deviations [SI] with it, on the data given.
    """

    parameter: str
    what: str
    accuracy: float
    stderr_after: dict

    def to_dict(self) -> dict:
        """JSON-ready."""
        return {"parameter": self.parameter, "what": self.what, "accuracy": self.accuracy,
                "stderr_after": dict(self.stderr_after)}


@dataclass(frozen=True, kw_only=True)
class Inseparable:
    """Parameters that no programme on the stand can tell apart.

    Attributes
    ----------
    parameters : tuple of str
        The group (components of the near-null direction above
        :data:`~quadtune.identify.defaults.NULL_INVOLVEMENT`).
    direction : dict of str -> float
        That direction as relative changes (a unit vector): the combination the stand does not
        see, e.g. ``izz +0.71, c_m +0.71`` (Izz and C_M changed by the same share: the stand
        sees only C_M / Izz).
    inflation : dict of str -> float
        Variance inflation of each on every manoeuvre of the family together.
    stderr_stand : dict of str -> float
        Their predicted standard deviations [SI] on the data given, without a measurement.
    measurements : tuple of MeasurementOption
        The measurements of a member of the group, best first (smallest largest relative
        standard deviation left in the group).
    """

    parameters: tuple
    direction: dict
    inflation: dict
    stderr_stand: dict
    measurements: tuple

    @property
    def best(self) -> MeasurementOption | None:
        """The measurement that separates the group best (None: none is known)."""
        return self.measurements[0] if self.measurements else None

    def sentence(self) -> str:
        """One line for a report."""
        combo = " and ".join(self.parameters)
        best = self.best
        tail = (f"; measure {best.parameter} by {best.what}" if best is not None else
                "; no measurement of the list measures one of them")
        return (f"{combo}: no programme on this stand separates them (variance inflation "
                f"{max(self.inflation.values()):.3g} with every manoeuvre together){tail}")

    def to_dict(self) -> dict:
        """JSON-ready."""
        return {"parameters": list(self.parameters), "direction": dict(self.direction),
                "inflation": dict(self.inflation), "stderr_stand": dict(self.stderr_stand),
                "measurements": [m.to_dict() for m in self.measurements],
                "sentence": self.sentence()}


def inseparable(union: Information, data: Information | None = None,
                measurements=None) -> list:
    """The groups of parameters that no programme separates (see the module docstring).

    Parameters
    ----------
    union : Information
        Every manoeuvre of the family together.
    data : Information, optional
        The data the measurements' effect is predicted on (a programme, recordings; default
        ``union``), of the same parameters.
    measurements : dict, optional
        Parameter -> (what, relative accuracy); default
        :data:`~quadtune.identify.design_defaults.MEASUREMENTS`.

    Returns
    -------
    list of Inseparable
    """
    measurements = DD.MEASUREMENTS if measurements is None else measurements
    data = union if data is None else data
    names = list(union.names)
    fisher = union.fisher()
    vif = np.diag(np.linalg.pinv(fisher)) * np.diag(fisher)
    bad = vif > DD.SEPARABILITY_VIF
    if not bad.any():
        return []
    d = np.sqrt(np.maximum(np.diag(fisher), D.TINY))
    ev, vec = np.linalg.eigh(fisher / np.outer(d, d))
    scale = np.maximum(np.abs(union.nominal), 1.0)     # theta of a typical value
    f_data = data.fisher()
    cov_data = np.linalg.pinv(f_data)
    groups, seen = [], set()
    for v in vec.T:                                    # weakest direction first
        members = [int(j) for j in np.nonzero(np.abs(v) > D.NULL_INVOLVEMENT)[0] if bad[j]]
        if not members or seen & set(members):
            continue
        seen |= set(members)
        u = (v / d) / scale                            # F u ~ 0, as relative changes
        u = u / np.linalg.norm(u[members])
        u = u if u[members[0]] >= 0 else -u
        options = []
        for j in members:
            if names[j] not in measurements:
                continue
            what, accuracy = measurements[names[j]]
            prior = np.zeros_like(f_data)
            prior[j, j] = 1.0 / (accuracy * scale[j]) ** 2
            cov2 = np.linalg.pinv(f_data + prior)
            options.append(MeasurementOption(
                parameter=names[j], what=what, accuracy=float(accuracy),
                stderr_after={names[i]: float(math.sqrt(max(cov2[i, i], 0.0)) * union.scales[i])
                              for i in members}))

        def worst(m):   # equal to 3 digits: the order of the measurements' table decides
            left = max(m.stderr_after[names[i]] / (scale[i] * union.scales[i]) for i in members)
            return float(f"{left:.3g}"), list(measurements).index(m.parameter)

        groups.append(Inseparable(
            parameters=tuple(names[j] for j in members),
            direction={names[j]: float(u[j]) for j in members},
            inflation={names[j]: float(vif[j]) for j in members},
            stderr_stand={names[j]: float(math.sqrt(max(cov_data[j, j], 0.0)) * union.scales[j])
                          for j in members},
            measurements=tuple(sorted(options, key=worst))))
    return groups
