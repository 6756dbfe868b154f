"""ARX baseline of the rate loop: least squares on the rate fit's own windows.

Per axis, with ``u`` the axis command of :func:`~quadtune.identify.rate_inputs.axis_commands`
and ``y`` the gyro [deg/s]:

    y[k] = sum_{i=1..na} a_i y[k-i] + sum_{j=0..nb-1} b_j u[k-nk-j] + c

fitted by linear least squares on the one-step-ahead errors of the samples inside the rate fit's
training windows (:func:`~quadtune.identify.rate_loop.fit_rate_loop` tiles every flying span
with windows of ``horizon_samples``; the first ``fit_fraction`` trains). The orders
``(na, nb, nk)`` are chosen on the training windows by the same ``1 .. H``-step-ahead fit
percentage the rate model is judged by; the held-out score uses the held-out windows of the
rate fit, each prediction started from the measured gyro before the window (the ARX model may
look back ``na`` samples; the physical model may not: the baseline is the stronger of the two).

The input delay is at least one sample (``ARX_MIN_DELAY``): a logged command ``u[k]`` is what the
FC computed from the gyro sample ``y[k]`` of the same loop iteration (Betaflight's blackbox logs
both from one PID loop pass), so a predictor of ``y[k]`` from ``u[k]`` reads the measurement it
predicts through the controller, noise included. Measured by helper runs on the shipped logs:
with ``nk = 0`` allowed the ARX gained 1-6 points over ``nk >= 1`` (btfl_002 pitch 86.9 % against
81.2 %), all of it from that same-sample feedback.

A black-box ARX model with as many parameters as the data allow is the usual baseline of system
identification (Ljung, *System Identification*, ch. 4): a physical model that does not predict
better than it has not earned the right to be tuned on.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from quadtune.data.recording import Recording
from quadtune.identify import defaults as D
from quadtune.identify import rate_defaults as RD
from quadtune.identify.rate_inputs import GYRO_COLUMNS, axis_commands
from quadtune.identify.rate_result import RateFitResult

__all__ = ["ArxAxis", "fit_arx_baseline", "rate_windows"]


@dataclass(frozen=True, kw_only=True)
class ArxAxis:
    """The ARX baseline of one axis.

    Attributes
    ----------
    axis : str
    na, nb, nk : int
        Output order, input order, input delay [samples].
    coefficients : tuple of float
        ``a_1 .. a_na, b_0 .. b_{nb-1}, c``.
    fit_percent : float
        Held-out ``1 .. H``-step-ahead fit [%] (same samples as the rate model's).
    fit_percent_train : float
        The same on the training windows [%] (the order choice).
    """

    axis: str
    na: int
    nb: int
    nk: int
    coefficients: tuple
    fit_percent: float
    fit_percent_train: float

    def to_dict(self) -> dict:
        """JSON-ready summary."""
        return {"axis": self.axis, "na": self.na, "nb": self.nb, "nk": self.nk,
                "coefficients": list(self.coefficients), "fit_percent": _json(self.fit_percent),
                "fit_percent_train": _json(self.fit_percent_train)}


def rate_windows(fit: RateFitResult, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Training and held-out window starts of ``fit`` as indices into ``t`` (the fitted log's
    time [s]), tiled as :func:`~quadtune.identify.rate_loop.fit_rate_loop` tiles them."""
    h = fit.horizon_samples
    split = int(np.searchsorted(t, fit.split_s - 0.5 / fit.log_rate_hz))
    train, held = [], []
    for t0, t1 in fit.flying_s:
        i0 = int(np.searchsorted(t, t0 - 0.5 / fit.log_rate_hz))
        i1 = int(np.searchsorted(t, t1 - 0.5 / fit.log_rate_hz)) + 1
        for k0 in range(i0, i1 - h, h):
            if k0 + h <= split:
                train.append(k0)
            elif k0 >= split:
                held.append(k0)
    return np.array(train, dtype=int), np.array(held, dtype=int)


def fit_arx_baseline(rec: Recording, fit: RateFitResult, *, max_na: int = RD.ARX_MAX_NA,
                     nb_choices=RD.ARX_NB_CHOICES) -> dict[str, ArxAxis]:
    """ARX baseline per axis of ``fit`` on the same windows and horizon.

    Parameters
    ----------
    rec : Recording
        The log ``fit`` was fitted to (resampled here as the fit did when its time was jittery).
    fit : RateFitResult
    max_na : int
        Largest output order tried.
    nb_choices : sequence of int
        Input orders tried.

    Returns
    -------
    dict of str -> ArxAxis
    """
    if fit.resampled:
        rec = rec.resample(fit.log_rate_hz)
    t = rec.t
    train, held = rate_windows(fit, t)
    commands = axis_commands(rec, layout=fit.layout)
    h = fit.horizon_samples
    nk_max = int(math.floor(fit.settings.get("max_delay_s", D.RATE_MAX_DELAY_S) * fit.log_rate_hz))
    nk_grid = range(RD.ARX_MIN_DELAY, max(nk_max, RD.ARX_MIN_DELAY) + 1,
                    max(1, nk_max // RD.ARX_DELAY_STEPS))
    out = {}
    orders = [(na, nb, nk) for na in range(1, max_na + 1) for nb in nb_choices for nk in nk_grid]
    for axis in fit.axes:
        y = rec.data[GYRO_COLUMNS[axis]].to_numpy(dtype=float)
        u = commands[axis]
        ranked = _one_step_ranking(y, u, train, h, orders)
        best = None
        for na, nb, nk in _candidates(ranked, list(nk_grid)):
            theta = _least_squares(y, u, train, h, na, nb, nk)
            if theta is None:
                continue
            score = _score(y, u, train, h, na, nb, nk, theta)
            if best is None or score > best[0]:
                best = (score, na, nb, nk, theta)
        if best is None:
            out[axis] = ArxAxis(axis=axis, na=0, nb=0, nk=0, coefficients=(),
                                fit_percent=float("nan"), fit_percent_train=float("nan"))
            continue
        score, na, nb, nk, theta = best
        out[axis] = ArxAxis(axis=axis, na=na, nb=nb, nk=nk,
                            coefficients=tuple(float(v) for v in theta),
                            fit_percent=_score(y, u, held, h, na, nb, nk, theta),
                            fit_percent_train=score)
    return out


def _candidates(ranked: list, delays: list) -> list:
    """The best one-step orders, and the best one per spread-out delay (the one-step error
    favours short delays; the multi-step fit judges them)."""
    out = list(ranked[:RD.ARX_MULTI_STEP_CANDIDATES])
    for nk in delays[::max(1, len(delays) // RD.ARX_DELAY_CANDIDATES)]:
        best = next((o for o in ranked if o[2] == nk), None)
        if best is not None and best not in out:
            out.append(best)
    return out


def _one_step_ranking(y, u, starts, h, orders) -> list:
    """``orders`` sorted by their one-step residual on the training samples (one Gram matrix of
    all lags; each order solves its sub-system), penalised as Akaike's criterion."""
    na_max = max(o[0] for o in orders)
    nu_max = max(o[1] + o[2] for o in orders)
    k = (starts[:, None] + np.arange(1, h + 1)[None, :]).ravel()
    k = k[(k - max(na_max, nu_max) >= 0) & (k < y.size)]
    if k.size < 4 * (na_max + nu_max + 1):
        return orders
    x = np.column_stack([_lags(y, k, range(1, na_max + 1)), _lags(u, k, range(0, nu_max)),
                         np.ones(k.size)])
    gram, rhs, yy = x.T @ x, x.T @ y[k], float(y[k] @ y[k])
    scored = []
    for na, nb, nk in orders:
        cols = list(range(na)) + [na_max + j for j in range(nk, nk + nb)] + [x.shape[1] - 1]
        g, r = gram[np.ix_(cols, cols)], rhs[cols]
        try:
            theta = np.linalg.solve(g, r)
        except np.linalg.LinAlgError:
            continue
        sse = max(yy - float(r @ theta), 1e-300)
        scored.append((k.size * np.log(sse / k.size) + 2 * len(cols), (na, nb, nk)))
    return [o for _, o in sorted(scored)]


def _lags(x: np.ndarray, k: np.ndarray, lags) -> np.ndarray:
    idx = k[:, None] - np.asarray(list(lags))[None, :]
    return x[np.clip(idx, 0, x.size - 1)]


def _least_squares(y, u, starts, h, na, nb, nk):
    """One-step least squares over the samples 1 .. h after each start."""
    k = (starts[:, None] + np.arange(1, h + 1)[None, :]).ravel()
    k = k[(k - max(na, nk + nb) >= 0) & (k < y.size)]
    if k.size < 4 * (na + nb + 1):
        return None
    x = np.column_stack([_lags(y, k, range(1, na + 1)), _lags(u, k, range(nk, nk + nb)),
                         np.ones(k.size)])
    theta, *_ = np.linalg.lstsq(x, y[k], rcond=None)
    return theta if np.all(np.isfinite(theta)) else None


def _predict(y, u, starts, h, na, nb, nk, theta) -> np.ndarray:
    """``(windows, h)`` predictions 1 .. h steps after each start from the measured past."""
    a, b, c = theta[:na], theta[na:na + nb], theta[-1]
    past = _lags(y, starts, range(0, na))            # y[k0], y[k0-1], ...: newest first
    pred = np.empty((starts.size, h))
    for s in range(1, h + 1):
        uk = _lags(u, starts + s, range(nk, nk + nb))
        nxt = past @ a + uk @ b + c
        pred[:, s - 1] = nxt
        past = np.column_stack([nxt, past[:, :-1]]) if na > 1 else nxt[:, None]
    return pred


def _score(y, u, starts, h, na, nb, nk, theta) -> float:
    """Fit percentage ``100 (1 - ||y - y_hat|| / ||y - mean(y)||)`` over the windows."""
    starts = starts[starts + h < y.size]
    if starts.size == 0:
        return float("nan")
    pred = _predict(y, u, starts, h, na, nb, nk, theta)
    meas = y[starts[:, None] + np.arange(1, h + 1)[None, :]]
    spread = float(np.linalg.norm(meas - meas.mean()))
    if spread == 0.0 or not np.all(np.isfinite(pred)):
        return float("nan")
    return 100.0 * (1.0 - float(np.linalg.norm(meas - pred)) / spread)


def _json(value: float):
    return value if math.isfinite(value) else None
