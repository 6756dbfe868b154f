"""Is a rate-loop fit credible enough to tune on? Per axis against both baselines.

An axis is credible when the physical model predicts the held-out windows better than both the
zero-order prediction (the gyro held) and the ARX baseline (:mod:`quadtune.identify.rate_arx`)
with a held-out error (``100 - fit %``) at least
:data:`~quadtune.identify.rate_defaults.MIN_ERROR_REDUCTION` smaller. Otherwise the log is not
good enough for that axis and the verdict names the manoeuvre to fly. The identification
interval per axis (``b``, ``tau``, ``d`` +- ``INTERVAL_SIGMAS`` robust standard errors, and the
total lag ``tau + d``) is kept for robust tuning; when ``tau`` and ``d`` correlate below
``RATE_TRADE_OFF`` only their sum is determined, and the interval says so.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from quadtune.data.recording import Recording
from quadtune.identify import defaults as D
from quadtune.identify import rate_defaults as RD
from quadtune.identify.rate_arx import ArxAxis, fit_arx_baseline
from quadtune.identify.rate_inputs import GYRO_COLUMNS, StickSnaps, stick_snaps
from quadtune.identify.rate_result import AxisRateFit, RateFitResult

__all__ = ["RateInterval", "AxisValidation", "validate_rate_fit", "interval_of", "snap_advice"]


@dataclass(frozen=True, kw_only=True)
class RateInterval:
    """The identification interval of one axis (for robust tuning).

    Attributes
    ----------
    b : (float, float)
        Angular acceleration per unit axis command [deg/s^2].
    tau, d, lag : (float, float)
        Motor lag, delay and their sum [s].
    separable : bool
        False when ``tau`` and ``d`` trade off (only ``lag`` is determined).
    tau_d_correlation : float
        Their correlation (NaN when one is fixed).
    """

    b: tuple
    tau: tuple
    d: tuple
    lag: tuple
    separable: bool
    tau_d_correlation: float

    def to_dict(self) -> dict:
        """JSON-ready summary."""
        return {"b": list(self.b), "tau_s": list(self.tau), "d_s": list(self.d),
                "lag_s": list(self.lag), "separable": self.separable,
                "tau_d_correlation": _json(self.tau_d_correlation)}


@dataclass(frozen=True, kw_only=True)
class AxisValidation:
    """Held-out scores of one axis and whether it can be tuned on.

    Attributes
    ----------
    axis : str
    model_percent, zero_order_percent, arx_percent : float
        Held-out ``1 .. H``-step-ahead fit [%] of the rate model, the zero-order prediction and
        the ARX baseline (same samples).
    arx : ArxAxis
    span_deg_s : float
        5 .. 95 % spread of the gyro while flying [deg/s] (the excitation).
    credible : bool
        The model beats both baselines.
    reason : str
        Why not (empty when credible).
    manoeuvre : str
        What to fly for a better log (empty when credible): counted from what the log holds.
    interval : RateInterval
    snaps : StickSnaps or None
        The log's stick snaps on this axis (None: no setpoint logged).
    """

    axis: str
    model_percent: float
    zero_order_percent: float
    arx_percent: float
    arx: ArxAxis
    span_deg_s: float
    credible: bool
    reason: str
    manoeuvre: str
    interval: RateInterval
    snaps: StickSnaps | None = None

    def to_dict(self) -> dict:
        """JSON-ready summary."""
        return {"axis": self.axis, "model_percent": _json(self.model_percent),
                "zero_order_percent": _json(self.zero_order_percent),
                "arx_percent": _json(self.arx_percent), "arx": self.arx.to_dict(),
                "span_deg_s": self.span_deg_s, "credible": self.credible,
                "reason": self.reason, "manoeuvre": self.manoeuvre,
                "interval": self.interval.to_dict(),
                "snaps": None if self.snaps is None else self.snaps.to_dict()}


def validate_rate_fit(rec: Recording, fit: RateFitResult) -> dict[str, AxisValidation]:
    """Judge each axis of ``fit`` against the zero-order and ARX baselines.

    Parameters
    ----------
    rec : Recording
        The log ``fit`` was fitted to.
    fit : RateFitResult

    Returns
    -------
    dict of str -> AxisValidation
    """
    arx = fit_arx_baseline(rec, fit)
    out = {}
    for axis, a in fit.axes.items():
        g = fit.traces[axis].g if axis in fit.traces else rec.data[GYRO_COLUMNS[axis]].to_numpy()
        span = float(np.subtract(*np.nanpercentile(g, [95, 5])))
        m, z, x = a.fit_percent, a.zero_order_percent, arx[axis].fit_percent
        losses = []
        if not _beats(m, z):
            losses.append(f"zero-order prediction ({_pct(z)} vs the model's {_pct(m)})")
        if math.isfinite(x) and not _beats(m, x):
            losses.append(f"ARX({arx[axis].na},{arx[axis].nb},{arx[axis].nk}) baseline "
                          f"({_pct(x)} vs the model's {_pct(m)})")
        if a.b <= 0 and axis != "yaw":
            losses.append("the fitted gain b <= 0 (motor order or layout)")
        credible = not losses
        reason = "" if credible else (
            f"{axis}: the rate model does not beat (by {100 * RD.MIN_ERROR_REDUCTION:g} % of "
            "the error) the " + " nor the ".join(losses) + " on held-out windows")
        snaps = _snaps(rec, fit, axis)
        manoeuvre = "" if credible else snap_advice(axis, snaps, _setpoint_peak(rec, fit, axis))
        out[axis] = AxisValidation(axis=axis, model_percent=m, zero_order_percent=z,
                                   arx_percent=x, arx=arx[axis], span_deg_s=span,
                                   credible=credible, reason=reason, manoeuvre=manoeuvre,
                                   interval=interval_of(a), snaps=snaps)
    return out


_DIRECTIONS = {"roll": ("right", "left"), "pitch": ("nose up", "nose down"),
               "yaw": ("right", "left")}


def snap_advice(axis: str, snaps: StickSnaps | None, peak_deg_s: float = math.nan) -> str:
    """What to fly for a better model of ``axis``, from what the log holds: stick snaps where it
    lacks them (counted per direction), else not more of what it has.

    Parameters
    ----------
    axis : str
    snaps : StickSnaps or None
        The log's snaps on ``axis`` (None: no setpoint logged to count them).
    peak_deg_s : float
        The largest ``|setpoint|`` while flying [deg/s] (NaN: unknown).
    """
    lo, hi = RD.SNAP_RANGE_DEG_S
    fly = (f"fly stick snaps of {lo}-{hi} deg/s on {axis} (sharp stick in, hold ~0.3 s, back "
           f"to centre), at least {RD.SNAPS_WANTED} per direction, away from prop wash")
    if snaps is None:
        return fly + " (the log has no rate setpoint to count them in)"
    pos, neg = _DIRECTIONS.get(axis, ("+", "-"))
    if snaps.enough():
        return (f"the log already holds {snaps.positive} {pos} and {snaps.negative} {neg} stick "
                f"snaps beyond {snaps.threshold_deg_s:.0f} deg/s on {axis}: more of them will not "
                "help; what is missing is a response the model can separate from the "
                "disturbances: fly them in calm air, at a steady throttle, away from prop wash")
    text = (f"{fly}: the log holds {snaps.positive} {pos} and {snaps.negative} {neg} beyond "
            f"{snaps.threshold_deg_s:.0f} deg/s")
    if math.isfinite(peak_deg_s) and peak_deg_s < lo:
        text += f"; its {axis} setpoint never exceeds {peak_deg_s:.0f} deg/s while flying"
    return text


def _snaps(rec: Recording, fit: RateFitResult, axis: str) -> StickSnaps | None:
    column = f"{GYRO_COLUMNS[axis]}_sp"
    if column not in rec.data.columns:
        return None
    return stick_snaps(rec.data[column].to_numpy(dtype=float)[fit.flying(rec.t)],
                       fit.log_rate_hz)


def interval_of(a: AxisRateFit, sigmas: float = RD.INTERVAL_SIGMAS) -> RateInterval:
    """``value +- sigmas`` robust standard errors of ``b``, ``tau``, ``d`` and the lag."""
    def band(name, floor):
        v, s = a.values[name], a.stderr_robust[name]
        if not math.isfinite(s):
            # a free parameter without a standard error (singular Jacobian: it sits on a bound
            # or trades with another) is not determined: 100 % per sigma, not a point
            typical = {"b": 0.0, "tau": D.RATE_TAU_SCALE, "d": D.RATE_D_SCALE}[name]
            s = max(abs(v), typical) if name in a.free else 0.0
        return (max(v - sigmas * s, floor), v + sigmas * s)

    corr = a.correlation.get("tau", {}).get("d", float("nan"))
    lag_free = any(n in a.free for n in ("tau", "d"))
    lag_se = (a.lag_stderr if math.isfinite(a.lag_stderr)
              else max(a.lag, D.RATE_TAU_SCALE) if lag_free else 0.0)
    # the robust lag error: scale the white one by the robust/white ratio of tau and d
    ratios = [a.stderr_robust[n] / a.stderr[n] for n in ("tau", "d")
              if n in a.free and a.stderr[n] > 0 and math.isfinite(a.stderr_robust[n])]
    lag_se *= max(ratios) if ratios else 1.0
    b_lo, b_hi = band("b", 0.0) if a.b > 0 else band("b", -math.inf)
    return RateInterval(b=(b_lo, b_hi), tau=band("tau", D.RATE_TAU_MIN), d=band("d", 0.0),
                        lag=(max(a.lag - sigmas * lag_se, D.RATE_TAU_MIN), a.lag + sigmas * lag_se),
                        separable=not (math.isfinite(corr) and corr < D.RATE_TRADE_OFF),
                        tau_d_correlation=float(corr))


def _setpoint_peak(rec: Recording, fit: RateFitResult, axis: str) -> float:
    """Largest |setpoint| [deg/s] of ``axis`` inside the fit's flying spans (NaN if not logged)."""
    column = f"{GYRO_COLUMNS[axis]}_sp"
    if column not in rec.data.columns:
        return float("nan")
    sp = rec.data[column].to_numpy(dtype=float)
    inside = fit.flying(rec.t)
    values = np.abs(sp[inside & np.isfinite(sp)])
    return float(values.max()) if values.size else float("nan")


def _beats(model: float, baseline: float) -> bool:
    """The model's held-out error (100 - fit %) is ``MIN_ERROR_REDUCTION`` below the baseline's."""
    if not math.isfinite(model):
        return False
    if not math.isfinite(baseline):
        return True
    return 100.0 - model < (1.0 - RD.MIN_ERROR_REDUCTION) * (100.0 - baseline)


def _pct(v: float) -> str:
    return f"{v:.1f} %" if math.isfinite(v) else "n/a"


def _json(value: float):
    return value if math.isfinite(value) else None
