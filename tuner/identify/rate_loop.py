"""Identify the rate loop (body rate per axis command) from flight logs.

Per body axis, the plant seen by the rate controller is fitted as

    m'(t) = (u_axis(t - d) - m(t)) / tau          first-order motor lag behind a transport delay
    w'(t) = (b - b_spin) m(t) + b_spin u_axis(t - d) - a w(t) + c + delta_j     body rate [deg/s]

with ``b`` [deg/s^2 per unit command] the angular acceleration per unit of axis command (torque
per unit command over inertia), ``tau`` [s] the motor time constant, ``d`` [s] the delay (it also
takes in the gyro filters' lag and the logging offset), ``a`` [1/s] an optional aerodynamic
damping and ``c`` [deg/s^2] an optional bias (trim torque: centre-of-gravity offset, motor
mismatch). ``b_spin`` (yaw only) is the torque that acts without the motor lag: the reaction
torque of the rotors' spin-up (``J_rotor dOmega/dt``, proportional to ``u - m``) adds to the
drag torque that follows the lagged speed; on roll and pitch the torque is thrust and
``b_spin = 0``.

The disturbance
---------------
``delta_j`` [deg/s^2] is a disturbance torque, constant over prediction window ``j`` and
estimated from the gyro *before* the window only (as the ARX baseline uses the gyro before its
window): a first-order observer with time constant ``t_obs`` (fitted) low-passes the model's
one-step prediction errors from the measured gyro over the whole crop; at the window start
their value over the one-step gain is frozen as ``delta_j``
(:func:`quadtune.identify.rate_model.step_function`). Prop wash, gusts and a trim torque that
changes with throttle and airspeed (a centre-of-gravity offset times the thrust) are what a
constant ``c`` cannot follow; in closed loop the controller answers them with commands, so a
model without them attributes the commanded acceleration to the disturbance and fits ``b`` low.
The observer nests the old model: ``t_obs`` at its upper bound is a constant bias, and with it
the constant ``c`` cancels, so ``c`` is not fitted when the observer is on.

The axis command
----------------
``u_axis`` comes from the logged motor commands through the geometry of the recording's layout
(:mod:`model.geometry`): with the allocation matrix ``A`` of unit-distance rotors and ``C_M = 1``,
the roll, pitch and yaw rows ``a`` (``-y_i``, ``x_i``, ``spin_i``) give

    u_axis = sum_i a_i cmd_i / sum_i |a_i|

that is the differential command ``delta`` of a mixer that adds ``+delta`` to the motors pushing
the axis positive and ``-delta`` to the others (for a quad X: ``u_roll`` = half the mean command
of the left motors minus that of the right ones). In the model's FRD body frame a positive
``u_roll`` (left motors harder) rolls right, a positive ``u_pitch`` (front motors harder) pitches
the nose up and a positive ``u_yaw`` (counter-clockwise rotors harder) yaws the nose right, so a
vehicle that matches its layout has ``b > 0`` on every axis. Using the commands actually sent to
the motors covers the mixer's saturation handling (airmode, clipping); the thrust curve is not
modelled, so ``b`` is an average over the throttle range flown.

The fit
-------
The rate integrates the command, so a long open-loop simulation drifts. The flying part (see
:func:`~quadtune.identify.rate_inputs.flying_spans`) is cut into multiple-shooting windows of
``horizon_s``; every window starts from the measured gyro and the residuals are the ``1 .. H``-
step-ahead prediction errors (``H`` = ``horizon_s`` in samples). The motor-lag state is not
measured: it is the filtered, delayed command, run over the whole crop (its own start value is
forgotten within the ``edge_s`` trimmed from each flying span). The model is sampled exactly at
the log rate, with the command linear between the logged samples and a fractional delay
(:func:`quadtune.identify.rate_model.discretise_function`). It is one CasADi SX step function
and a ``mapaccum`` over the whole crop, built once per crop length with the data as inputs;
window starts enter as a 0/1 ``reset`` input that replaces the predicted rate by the measured
one.

The parameters, scaled by nominal values, are fitted by the bounded Gauss-Newton method with
Levenberg-Marquardt damping of :mod:`quadtune.identify.lsq` (the one solver of the stand fits,
with the rate fit's looser stopping test) from a start found by linear least squares on a small
grid of ``tau`` and ``d``. The first ``fit_fraction`` of the flying samples is fitted; the rest
is held out. Logs with jittery time stamps are first put on a uniform grid at their median rate.

What is reported per axis (:class:`AxisRateFit`): the parameters with standard errors from the
Gauss-Newton Jacobian (``s^2 (J^T J)^-1``, white residuals; the prediction errors inside a window
are correlated, so a window-clustered sandwich estimate is given beside it) and their
correlations, and on the held-out windows the fit percentage
``100 (1 - ||y - y_hat|| / ||y - mean(y)||)`` of the model's predictions and of the zero-order
prediction (the gyro at the window start held over the window), ``y`` being the gyro samples
1 .. H steps after each window start.

Limits
------
Flight logs are recorded in closed loop: the controller answers every disturbance (prop wash,
gusts) with a command, so commands and unmodelled accelerations are correlated and the
prediction-error fit is biased. On a synthetic closed loop with strong drifting disturbance
torques (1500 deg/s^2 rms) the model without the observer returns ``b`` at 30-40 % of the truth,
``tau`` on its lower bound and the lag in ``d`` (the symptom of the real logs before the
observer); with the observer ``b`` is at 65-80 % of the truth and ``tau`` off its bound
(``tests/test_rate_fit.py``); without disturbances both recover ``b``, ``tau`` and ``d``, and
with open-loop commands the observer recovers them under disturbance torques
(``tests/test_rate_observer.py``). So ``b`` from a flight log is, if anything, low. When ``tau``
and ``d`` correlate below ``RATE_TRADE_OFF`` only their sum is determined and the result says so
(fix ``tau`` from a thrust stand with ``fixed={"tau": ...}`` when it is known). The gyro filters
of a Betaflight 4.2 header (PT1/biquad low-passes, static, dynamic and RPM notches) delay the
logged gyro by 2.2-2.6 ms, flat from 10 to 40 Hz on the shipped logs
(:mod:`quadtune.analysis.filters`): in the band the fit sees they are a pure delay, part of ``d``.
"""

from __future__ import annotations

import math
import time
from collections.abc import Mapping, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import casadi as ca
import numpy as np
from scipy.signal import lfilter

from quadtune.model.errors import InputError, NumericalError, known_keywords
from quadtune.model.threads import default_threads

from quadtune.data.recording import Recording
from quadtune.identify import defaults as D
from quadtune.identify import lsq
from quadtune.identify import rate_defaults as RD
from quadtune.identify.lsq import LsqResult, gauss_newton
from quadtune.identify.rate_inputs import (AXES, GYRO_COLUMNS, axis_commands, flying_spans,
                                           layout_of, require_columns, source_of)
from quadtune.identify.rate_model import PARAMETERS, UNITS, RateProblem, command_history
from quadtune.identify.rate_result import AxisRateFit, RateFitResult, RateTrace

__all__ = ["AXES", "GYRO_COLUMNS", "PARAMETERS", "UNITS", "AxisRateFit", "RateFitResult",
           "axis_commands", "flying_spans", "fit_rate_loop"]


# --------------------------------------------------------------------------------------------
# The fit
# --------------------------------------------------------------------------------------------

@known_keywords
def fit_rate_loop(rec: Recording, *, axes: Sequence[str] = AXES,
                  fit_fraction: float = D.RATE_FIT_FRACTION, horizon_s: float = D.RATE_HORIZON_S,
                  max_delay_s: float = D.RATE_MAX_DELAY_S, damping: bool = False,
                  bias: bool = True, observer: bool = True, spin_up: bool = True,
                  fixed: Mapping[str, float] | None = None,
                  layout: str | None = None, min_command: float = D.RATE_MIN_COMMAND,
                  edge_s: float = D.RATE_EDGE_S, max_iter: int = D.RATE_MAX_ITER) -> RateFitResult:
    """Fit gain, motor lag and delay of each rate axis to a flight log.

    Parameters
    ----------
    rec : Recording
        Flight log (at least 100 Hz) with the gyro ``p, q, r`` [deg/s] of the axes fitted and the
        motor commands ``cmd_1 .. cmd_n`` [0..1] in the numbering of ``[vehicle].layout``.
    axes : sequence of str
        Axes to fit, from ``("roll", "pitch", "yaw")``.
    fit_fraction : float
        Share of the flying samples (in time order) fitted; the rest is held out. ``0 < f < 1``.
    horizon_s : float
        Length of the multiple-shooting windows [s]: the prediction horizon.
    max_delay_s : float
        Upper bound of the delay ``d`` [s].
    damping : bool
        Also fit the damping ``a`` [1/s] (else 0).
    bias : bool
        Also fit the bias ``c`` [deg/s^2] (else 0). With the observer, the observer's disturbance
        carries the bias (a constant ``c`` would cancel in it) and ``c`` stays 0.
    observer : bool
        Estimate a disturbance torque per window from the gyro before it and fit the observer's
        time constant ``t_obs`` [s] (else no disturbance beyond the bias ``c``); see
        :func:`quadtune.identify.rate_model.step_function`.
    spin_up : bool
        On yaw, also fit ``b_spin`` [deg/s^2 per unit command], the torque that acts without the
        motor lag (the rotors' spin-up reaction, >= 0); 0 on roll and pitch and when False.
    fixed : mapping of str -> float, optional
        Parameters held at given values (units of :data:`UNITS`), e.g. ``{"tau": 0.02}`` from a
        thrust stand; they are not fitted.
    layout : str, optional
        Motor numbering; default the sidecar's ``[vehicle].layout``.
    min_command : float
        Mean motor command [0..1] above which the motors count as active (:func:`flying_spans`).
    edge_s : float
        Trimmed from both ends of every flying span [s] (:func:`flying_spans`).
    max_iter : int
        Gauss-Newton iterations per axis.

    Returns
    -------
    RateFitResult

    Raises
    ------
    InputError
        Bad settings; missing gyro or motor columns, no layout, a log slower than 100 Hz, no
        flying part, or too little flight for both parts (naming the file and the columns).
    NumericalError
        The fitted model's predictions are not finite.
    """
    t_start = time.perf_counter()
    axes = tuple(axes)
    fixed = {str(k): v for k, v in (fixed or {}).items()}
    _check_settings(axes, fit_fraction, horizon_s, max_delay_s, fixed, min_command, edge_s,
                    max_iter)
    where = source_of(rec)
    lay = layout_of(rec, layout)
    require_columns(rec, [GYRO_COLUMNS[a] for a in axes], "the rate fit (gyro)")
    require_columns(rec, [f"cmd_{i}" for i in range(1, lay.n_motors + 1)],
             f"the rate fit (motor commands of layout '{lay.name}')")
    t = rec.t
    if t.size < 3 or not np.all(np.diff(t) > 0):
        raise InputError(f"the rate fit needs a flight log with strictly increasing time, found "
                         f"{t.size} sample(s)", path=where, field="t")
    steps = np.diff(t)
    dt = float(np.median(steps))
    if 1.0 / dt < D.RATE_MIN_HZ:
        raise InputError(f"the rate fit needs gyro and motor commands logged at "
                         f"{D.RATE_MIN_HZ:g} Hz or faster (the motor lag is tens of ms), found "
                         f"{1.0 / dt:.3g} Hz", path=where, field="t")
    resampled = bool(np.any((np.abs(steps - dt) > D.RATE_JITTER * dt) & (steps < D.RATE_GAP * dt)))
    if resampled:                        # logging jitter: put the samples on a uniform grid
        rec = rec.resample(1.0 / dt)
        t = rec.t
    h = int(round(horizon_s / dt))
    if h < 2:
        raise InputError(f"horizon_s = {horizon_s} s is shorter than two log periods "
                         f"({2e3 * dt:.3g} ms)", field="horizon_s")
    bounds = {"b": (-np.inf, np.inf), "tau": (max(0.5 * dt, D.RATE_TAU_MIN), D.RATE_TAU_MAX),
              "d": (0.0, max_delay_s), "a": D.RATE_A_BOUNDS, "c": (-np.inf, np.inf),
              "t_obs": (RD.OBSERVER_T_MIN_PERIODS * dt, RD.OBSERVER_T_MAX_S),
              "b_spin": (0.0, np.inf)}       # spin-up reaction and drag turn the same way
    for name, value in fixed.items():
        lo_b, hi_b = bounds[name]
        if not lo_b - D.RATE_FIXED_TOL <= value <= hi_b + D.RATE_FIXED_TOL:
            raise InputError(f"fixed {name} = {value} {UNITS[name]} is outside its range "
                             f"[{lo_b:.4g}, {hi_b:.4g}]", field=f"fixed.{name}")
    free = tuple(n for n in ("b", "tau", "d") + (("a",) if damping else ())
                 + (("c",) if bias and not observer else ()) + (("t_obs",) if observer else ())
                 if n not in fixed)

    spans = [(i0, i1) for i0, i1 in flying_spans(rec, min_command=min_command, edge_s=edge_s,
                                                 layout=lay.name) if i1 - i0 > h]
    motors = ",".join(f"cmd_{i}" for i in range(1, lay.n_motors + 1))
    if not spans:
        cmd = rec.data[motors.split(",")].to_numpy(dtype=float)
        peak = float(np.nanmax(cmd.mean(axis=1)))
        need = f"{2 * edge_s + horizon_s:.3g} s"
        if not peak > min_command:
            raise InputError(f"no flying part: the mean motor command never exceeds "
                             f"{min_command} (its highest value is {peak:.3g}): the motors do "
                             "not run in this log", path=where, field=motors)
        runs = flying_spans(rec, min_command=min_command, edge_s=0.0, layout=lay.name)
        longest = max(((i1 - i0) * dt for i0, i1 in runs), default=0.0)
        raise InputError(f"no flying part long enough: the mean motor command stays above "
                         f"{min_command} for at most {longest:.3g} s at a stretch, the fit needs "
                         f"more than {need} ({edge_s:g} s trimmed at each end for take-off and "
                         f"landing, and one {horizon_s:g} s window); a truncated log? Log a "
                         "longer flight", path=where, field=motors)
    fit_starts, val_starts, split = _windows(spans, h, fit_fraction)
    if fit_starts.size < 3 or val_starts.size < 1:
        raise InputError(f"too little flight: {fit_starts.size} window(s) of {h} samples to fit "
                         f"and {val_starts.size} to validate (need 3 and 1); flying for "
                         f"{sum(i1 - i0 for i0, i1 in spans) * dt:.3g} s", path=where,
                         field=motors)

    # the crop: from a warm-up of the motor-lag state before the first span to the last span
    n_buf = int(math.floor(max_delay_s / dt)) + 2
    lo = max(0, spans[0][0] - int(round(D.RATE_WARM_UP_S / dt)))
    hi = spans[-1][1]
    n = hi - lo - 1
    reset, w_fit, w_val = np.zeros(n), np.zeros(n), np.zeros(n)
    for starts, weight in ((fit_starts, w_fit), (val_starts, w_val)):
        for k0 in starts - lo:
            reset[k0] = 1.0
            weight[k0:k0 + h] = 1.0
    problem = RateProblem.get(n, n_buf)
    commands = axis_commands(rec, layout=lay.name)
    data = {}
    for axis in axes:
        g = rec.data[GYRO_COLUMNS[axis]].to_numpy(dtype=float)[lo:hi]
        u = commands[axis]
        bad = ~np.isfinite(g) | ~np.isfinite(u[lo:hi])
        if bad.any():
            raise InputError(f"{np.count_nonzero(bad)} non-finite value(s) in the flying part of "
                             f"{GYRO_COLUMNS[axis]} or of {motors}", path=where,
                             field=GYRO_COLUMNS[axis])
        data[axis] = _AxisData(g=g, u_hist=command_history(u, lo, hi - 1, n_buf), u0=float(u[lo]),
                               reset=reset, w_fit=w_fit, w_val=w_val, dt=dt, h=h,
                               observer=bool(observer))

    def fit_one(axis):
        free_axis = free + (("b_spin",) if spin_up and axis == "yaw" and "b_spin" not in fixed
                            else ())
        return _fit_axis(axis, problem, data[axis], bounds, free_axis, fixed, max_iter)

    # the axes side by side (each fit is its own; CasADi's calls leave the GIL: 1.8x on 2 cores)
    with ThreadPoolExecutor(max(1, min(len(axes), default_threads()))) as pool:
        done = dict(zip(axes, pool.map(fit_one, axes)))
    fits = {axis: done[axis][0] for axis in axes}
    traces = {axis: RateTrace(t=t[lo:hi], g=data[axis].g, y=done[axis][1],
                              starts=val_starts - lo) for axis in axes}
    return RateFitResult(
        axes=fits, source=where, layout=lay.name, log_rate_hz=1.0 / dt, resampled=resampled,
        horizon_s=h * dt, horizon_samples=h, fit_fraction=float(fit_fraction),
        flying_s=[(float(t[i0]), float(t[i1 - 1])) for i0, i1 in spans],
        split_s=float(t[min(split, t.size - 1)]),
        settings={"damping": bool(damping), "bias": bool(bias), "observer": bool(observer),
                  "spin_up": bool(spin_up),
                  "fixed": dict(fixed),
                  "max_delay_s": float(max_delay_s), "min_command": float(min_command),
                  "edge_s": float(edge_s)},
        wall_time_s=time.perf_counter() - t_start, traces=traces)


def _check_settings(axes, fit_fraction, horizon_s, max_delay_s, fixed, min_command, edge_s,
                    max_iter) -> None:
    unknown = [a for a in axes if a not in AXES]
    if unknown or not axes or len(set(axes)) != len(axes):
        raise InputError(f"axes must be distinct names from {list(AXES)}, got {list(axes)}",
                         field="axes")
    checks = [
        ("fit_fraction", fit_fraction, 0.0 < fit_fraction < 1.0, "0 < fit_fraction < 1"),
        ("horizon_s", horizon_s, horizon_s > 0, "a positive number of seconds"),
        ("max_delay_s", max_delay_s, 0 <= max_delay_s <= D.RATE_MAX_DELAY_LIMIT_S,
         f"between 0 and {D.RATE_MAX_DELAY_LIMIT_S:g} s"),
        ("min_command", min_command, 0 <= min_command < 1, "0 <= min_command < 1"),
        ("edge_s", edge_s, edge_s >= 0, ">= 0 s"),
    ]
    for name, value, ok, expected in checks:
        if not (isinstance(value, (int, float)) and math.isfinite(value) and ok):
            raise InputError(f"{name} must be {expected}, got {value!r}", field=name)
    if not (isinstance(max_iter, int) and max_iter >= 1):
        raise InputError(f"max_iter must be a positive integer, got {max_iter!r}",
                         field="max_iter")
    unknown = [k for k in fixed if k not in PARAMETERS]
    if unknown:
        raise InputError(f"cannot fix {unknown}: the parameters are {list(PARAMETERS)}",
                         field="fixed")
    for name, value in fixed.items():
        if not (isinstance(value, (int, float)) and math.isfinite(value)):
            raise InputError(f"fixed {name} must be a finite number, got {value!r}",
                             field=f"fixed.{name}")
    if "b" in fixed and fixed["b"] == 0:
        raise InputError("fixed b = 0 leaves the rate independent of the commands",
                         field="fixed.b")
    if {"b", "tau", "d"} <= set(fixed):
        raise InputError("nothing to identify: b, tau and d are all fixed", field="fixed")


def _windows(spans, h: int, fit_fraction: float):
    """Window start indices of the fit and held-out parts, and the first held-out sample.

    Windows of ``h`` periods tile each span from its start; those that straddle the split are
    dropped.
    """
    lengths = np.array([i1 - i0 for i0, i1 in spans])
    target = fit_fraction * lengths.sum()
    cumulative = np.cumsum(lengths)
    j = int(np.searchsorted(cumulative, target))
    before = cumulative[j - 1] if j > 0 else 0
    split = spans[j][0] + int(round(target - before))
    fit_starts, val_starts = [], []
    for i0, i1 in spans:
        for k0 in range(i0, i1 - h, h):      # window k0 .. k0 + h, all inside the span
            if k0 + h <= split:
                fit_starts.append(k0)
            elif k0 >= split:
                val_starts.append(k0)
    return np.array(fit_starts, dtype=int), np.array(val_starts, dtype=int), int(split)


@dataclass(frozen=True, kw_only=True)
class _AxisData:
    """One axis's data over the crop (``n`` periods, ``n + 1`` samples)."""

    g: np.ndarray              # (n + 1,) measured rate [deg/s]
    u_hist: np.ndarray         # (n_buf + 1, n) command history, see command_history
    u0: float                  # command at the crop start (motor-lag start value)
    reset: np.ndarray          # (n,) 1 at window starts
    w_fit: np.ndarray          # (n,) 1 on periods of fitted windows
    w_val: np.ndarray          # (n,) 1 on periods of held-out windows
    dt: float                  # log period [s]
    h: int                     # periods per window
    observer: bool = True      # the disturbance observer acts


def _start(data: _AxisData, bounds, use_bias: bool, fixed) -> tuple[float, float, float, float]:
    """Start ``(b, tau, d, c)``: linear least squares for ``b, c`` on a ``(tau, d)`` grid, with
    ``a = 0``, a held delayed command and Euler-integrated rate."""
    g, dt, h = data.g, data.dt, data.h
    starts = np.flatnonzero(data.reset * (data.w_fit > 0))
    offsets = np.arange(1, h + 1)
    target = (g[starts[:, None] + offsets[None, :]] - g[starts][:, None]).ravel()
    best = None
    for tau in ([fixed["tau"]] if "tau" in fixed else D.RATE_TAU_GRID):
        tau = float(np.clip(tau, *bounds["tau"]))
        e = math.exp(-dt / tau)
        for d in ([fixed["d"]] if "d" in fixed else D.RATE_DELAY_GRID):
            d = float(np.clip(d, *bounds["d"]))
            j = int(math.floor(d / dt))
            f = d / dt - j
            ud = (1 - f) * data.u_hist[j + 1] + f * data.u_hist[j + 2]
            m = lfilter([1 - e], [1, -e], ud, zi=[e * ud[0]])[0]
            csum = np.cumsum(np.r_[0.0, m]) * dt              # integral of m up to sample k
            xb = (csum[starts[:, None] + offsets[None, :]] - csum[starts][:, None]).ravel()
            cols = [xb] + ([np.tile(offsets * dt, starts.size)] if use_bias else [])
            x = np.column_stack(cols)
            coef, *_ = np.linalg.lstsq(x, target, rcond=None)
            sse = float(np.sum((x @ coef - target) ** 2))
            if best is None or sse < best[0]:
                best = (sse, float(coef[0]), tau, d, float(coef[1]) if use_bias else 0.0)
    return best[1:]


def _fit_axis(axis: str, problem: RateProblem, data: _AxisData, bounds, free, fixed, max_iter):
    """Fit one axis; return its :class:`AxisRateFit` and the predictions (NaN at sample 0)."""
    b0, tau0, d0, c0 = _start(data, bounds, "c" in free, fixed)
    if "b_spin" in free and "tau" in free:
        # the start's grid has no instant torque: it puts tau on its smallest value to mimic
        # one, where b_spin has no effect (u - m vanishes); start from a typical motor lag
        tau0 = max(tau0, RD.SPIN_UP_TAU_START_S)
    nominal = {"b": b0 if b0 != 0 else 1.0, "tau": tau0, "d": d0, "a": 0.0, "c": c0,
               "t_obs": RD.OBSERVER_T_START_S if data.observer else RD.OBSERVER_T_MAX_S,
               "b_spin": 0.0}
    nominal.update(fixed)
    scale = np.array([abs(nominal["b"]), D.RATE_TAU_SCALE, D.RATE_D_SCALE, D.RATE_A_SCALE,
                      max(abs(nominal["c"]), D.RATE_C_SCALE_B_SHARE * abs(nominal["b"]),
                          D.RATE_C_SCALE_MIN), RD.OBSERVER_T_START_S, abs(nominal["b"])])
    theta_all = np.array([nominal[n] for n in PARAMETERS]) / scale
    idx = [PARAMETERS.index(n) for n in free]
    lo = np.array([bounds[n][0] for n in free]) / scale[idx]
    hi = np.array([bounds[n][1] for n in free]) / scale[idx]
    x0 = ca.DM([data.g[0], data.u0, 0.0, 0.0])
    inputs = problem.data(data.u_hist, data.g, data.reset, data.w_fit, data.dt, data.observer)
    scale_dm = ca.DM(scale)

    def full(theta_free) -> ca.DM:
        theta = theta_all.copy()
        theta[idx] = theta_free
        return ca.DM(theta)

    def residual(theta_free):
        return problem.residual(full(theta_free), scale_dm, x0, inputs)

    def residual_jacobian(theta_free):
        return problem.residual_jacobian(full(theta_free), scale_dm, x0, inputs, columns=idx)

    if "t_obs" in free:
        theta_all = _observer_start(theta_all, scale, bounds, residual_of=lambda th: (
            problem.residual(ca.DM(th), scale_dm, x0, inputs)),
            linear=[n for n in ("b", "b_spin") if n in free])
    sol = gauss_newton(residual_jacobian, theta_all[idx], lo, hi, max_iter=max_iter,
                       tol=D.RATE_COST_TOL, step_atol=D.RATE_STEP_ATOL, step_rtol=0.0,
                       residual=residual, damping="nielsen", normal_equations=True)
    theta = full(sol.x)
    y = problem.predict(theta, scale_dm, x0, inputs)
    if not np.all(np.isfinite(y)):
        raise NumericalError(f"{axis}: the fitted rate model diverged (non-finite predictions)")
    values = {name: float(v) for name, v in zip(PARAMETERS, np.asarray(theta).ravel() * scale)}
    values.update({name: float(v) for name, v in fixed.items()})
    se, se_robust, corr = _uncertainty(sol.residuals, sol.jacobian / scale[idx][None, :], data)
    stderr = {name: float("nan") for name in PARAMETERS}
    stderr_robust = dict(stderr)
    for j, name in enumerate(free):
        stderr[name], stderr_robust[name] = float(se[j]), float(se_robust[j])
    correlation = {a: {b: float(corr[i, j]) for j, b in enumerate(free)}
                   for i, a in enumerate(free)}

    pred = np.r_[np.nan, y]
    zero = np.full(data.g.size, np.nan)
    for k0 in np.flatnonzero(data.reset):
        zero[k0 + 1:k0 + data.h + 1] = data.g[k0]
    fit_val, zero_val, rms, rms_zero = _scores(data.g, pred, zero, data.w_val)
    fit_train, zero_train, _, _ = _scores(data.g, pred, zero, data.w_fit)
    fit = AxisRateFit(
        axis=axis, values=values, stderr=stderr, stderr_robust=stderr_robust,
        correlation=correlation, free=tuple(free), fit_percent=fit_val,
        zero_order_percent=zero_val, fit_percent_train=fit_train,
        zero_order_percent_train=zero_train, rms=rms, rms_zero_order=rms_zero,
        windows_fit=int(np.sum(data.reset * data.w_fit)),
        windows_validation=int(np.sum(data.reset * data.w_val)),
        converged=sol.converged, iterations=sol.iterations,
        warnings=tuple(_warnings(axis, values, bounds, free, correlation, fit_val, zero_val,
                                 sol)))
    return fit, pred


def _observer_start(theta, scale, bounds, residual_of, linear) -> np.ndarray:
    """The start of ``t_obs`` (with the best ``b``, ``b_spin``) from a grid of ``t_obs``.

    Given the other parameters, the prediction is affine in ``b`` and ``b_spin`` (``linear``:
    those of them that are free): one residual evaluation per grid point and linear parameter
    more gives the best of them there by least squares (the observer changes the best ``b``
    several-fold, so the start without it is a poor one; from it Gauss-Newton can stall at a
    bound of ``t_obs``).
    """
    i_t = PARAMETERS.index("t_obs")
    cols = [PARAMETERS.index(n) for n in linear]
    lo, hi = bounds["t_obs"]
    best = None
    for t_obs in RD.OBSERVER_T_GRID_S:
        th = theta.copy()
        th[i_t] = float(np.clip(t_obs, lo, hi)) / scale[i_t]
        th[cols] = 0.0
        r0 = residual_of(th)
        basis = []
        for j, col in enumerate(cols):
            unit = th.copy()
            unit[col] = theta[col] if theta[col] != 0 else 1.0
            basis.append(residual_of(unit) - r0)
        coef = np.zeros(len(cols))
        if basis:
            coef, *_ = np.linalg.lstsq(np.column_stack(basis), -r0, rcond=None)
        r = r0 + (np.column_stack(basis) @ coef if basis else 0.0)
        cost = float(r @ r)
        if np.isfinite(cost) and (best is None or cost < best[0]):
            for j, col in enumerate(cols):
                th[col] = (theta[col] if theta[col] != 0 else 1.0) * coef[j]
            if "b" not in linear:
                th[PARAMETERS.index("b")] = theta[PARAMETERS.index("b")]
            best = (cost, th)
    return theta if best is None else best[1]


def _uncertainty(r, jac, data: _AxisData):
    """Gauss-Newton and window-clustered standard errors, and correlations (physical units)."""
    used = np.flatnonzero(data.w_fit > 0)
    n_res, k = used.size, jac.shape[1]
    inverse = lsq.bread(jac)
    cov = lsq.white_covariance(jac, r, n_res, inverse=inverse)
    window = np.cumsum(data.reset)[used]
    scores = r[used, None] * jac[used]
    _, first = np.unique(window, return_index=True)
    sums = lsq.cluster_sums(scores, first)                       # per window: sum of J^T r
    clusters = sums.shape[0]
    meat = sums.T @ sums * clusters / max(clusters - 1, 1) * (n_res - 1) / max(n_res - k, 1)
    return lsq.stderr(cov), lsq.stderr(lsq.sandwich(inverse, meat)), lsq.correlation(cov)


def _warnings(axis, values, bounds, free, correlation, fit_val, zero_val,
              solution: LsqResult) -> list[str]:
    out = []
    for name in ("tau", "d"):
        lo_b, hi_b = bounds[name]
        v = values[name]
        at_low = lo_b > 0 and v - lo_b < D.BOUND_TOL * lo_b
        at_high = hi_b - v < D.BOUND_TOL * max(hi_b, D.RATE_BOUND_FLOOR_S)
        if name in free and (at_low or at_high):
            out.append(f"{name} = {1e3 * v:.3g} ms is at its bound [{1e3 * lo_b:.3g}, "
                       f"{1e3 * hi_b:.3g}] ms: not determined by these data")
    if "tau" in free and "d" in free and correlation["tau"]["d"] < D.RATE_TRADE_OFF:
        out.append(f"tau and d trade off (correlation {correlation['tau']['d']:.2f}): their sum "
                   f"{1e3 * (values['tau'] + values['d']):.3g} ms is determined, the split is "
                   "not")
    if values["b"] <= 0:
        if axis == "yaw":
            out.append("b <= 0: the rotors spin opposite to the layout's directions (props out, "
                       "Betaflight yaw_motors_reversed?)")
        else:
            out.append("b <= 0: a positive command does not accelerate the axis positive; check "
                       "the layout and the motor order")
    if "b_spin" in free and values["b"] != 0:
        out.append(f"b_spin = {values['b_spin']:.4g} deg/s^2 ({values['b_spin'] / values['b']:.2g} x "
                   "b): this share of the torque follows the command without the motor lag (the "
                   "rotors' spin-up reaction); a plant of b, tau and d alone responds slower than "
                   "the one identified")
    if not fit_val > zero_val:
        out.append(f"the model ({fit_val:.1f} %) does not beat the zero-order prediction "
                   f"({zero_val:.1f} %) on the held-out part")
    if not solution.converged:
        out.append(f"solver did not converge: {solution.message}")
    return out


def _scores(g, pred, zero, weight):
    """Fit percentages of the model and zero-order predictions, and their RMS errors [deg/s]."""
    k = np.flatnonzero(weight > 0) + 1               # predicted samples
    y = g[k]
    spread = float(np.linalg.norm(y - y.mean()))
    err, err0 = float(np.linalg.norm(y - pred[k])), float(np.linalg.norm(y - zero[k]))
    rms, rms0 = err / math.sqrt(k.size), err0 / math.sqrt(k.size)
    if spread == 0.0:
        return float("nan"), float("nan"), rms, rms0
    return 100.0 * (1.0 - err / spread), 100.0 * (1.0 - err0 / spread), rms, rms0


