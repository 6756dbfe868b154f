"""Identify the rate loop (body rate per axis command) from flight logs.

Per body axis, the plant seen by the rate controller is fitted as

    m'(t) = (u_axis(t - d) - m(t)) / tau          first-order motor lag behind a transport delay
    w'(t) = b m(t) - a w(t) + c                  body rate w [deg/s]

with ``b`` [deg/s^2 per unit command] the angular acceleration per unit of axis command (torque
per unit command over inertia), ``tau`` [s] the motor time constant, ``d`` [s] the delay (it also
takes in the gyro filters' lag and the logging offset), ``a`` [1/s] an optional aerodynamic
damping and ``c`` [deg/s^2] an optional bias (trim torque: centre-of-gravity offset, motor
mismatch).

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
:func:`flying_spans`) is cut into multiple-shooting windows of ``horizon_s``; every window starts
from the measured gyro and the residuals are the ``1 .. H``-step-ahead prediction errors (``H``
= ``horizon_s`` in samples). The motor-lag state is not measured: it is the filtered, delayed
command, run over the whole crop (its own start value is forgotten within the ``edge_s`` trimmed
from each flying span). The model is sampled exactly at the log rate, with the command linear
between the logged samples and a fractional delay (:func:`_discretise_function`). It is one
CasADi SX step function and a ``mapaccum`` over the whole crop, built once per crop length with
the data as inputs; window starts enter as a 0/1 ``reset`` input that replaces the predicted rate
by the measured one.

The parameters, scaled by nominal values, are fitted by a bounded Levenberg-Marquardt
(Gauss-Newton) method from a start found by linear least squares on a small grid of ``tau`` and
``d``. The first ``fit_fraction`` of the flying samples is fitted; the rest is held out. Logs
with jittery time stamps are first put on a uniform grid at their median rate.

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
prediction-error fit is biased. On a synthetic closed loop with strong coloured disturbance
torques the fit returns ``b`` about half the truth and moves lag from ``tau`` into ``d``;
without such disturbances it recovers ``b``, ``tau`` and ``d`` (``tests/test_rate_fit.py``). On
real logs the total lag ``tau + d`` is well determined but its split is not (``tau`` and ``d``
correlate near -1; fix ``tau`` from a thrust stand with ``fixed={"tau": ...}`` when it is known).
"""

from __future__ import annotations

import math
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import casadi as ca
import numpy as np
from scipy.signal import lfilter

from quadtune.model.errors import InputError, NumericalError
from quadtune.model.geometry import allocation_matrix, get_layout, rotor_positions

from quadtune.data.atomic import atomic_path
from quadtune.data.recording import Recording

__all__ = ["AXES", "GYRO_COLUMNS", "PARAMETERS", "UNITS", "AxisRateFit", "RateFitResult",
           "axis_commands", "flying_spans", "fit_rate_loop"]

AXES = ("roll", "pitch", "yaw")
"""Body axes, in the order of the allocation matrix rows 1..3."""
GYRO_COLUMNS = {"roll": "p", "pitch": "q", "yaw": "r"}
"""Gyro column [deg/s] of each axis."""
PARAMETERS = ("b", "tau", "d", "a", "c")
"""Rate-loop parameters, in the order of the CasADi parameter vector."""
UNITS = {"b": "deg/s^2 per unit command", "tau": "s", "d": "s", "a": "1/s", "c": "deg/s^2"}
"""Unit of each parameter."""

_MIN_RATE_HZ = 100.0                    # below this the motor lag is not visible
_TAU_GRID = (0.01, 0.02, 0.04)          # start grid [s]
_DELAY_GRID = (0.0, 0.004, 0.008, 0.015)
_TAU_MIN = 0.001                        # [s]; also >= dt / 2 (accuracy of the series)
_TAU_MAX = 0.25                         # [s]
_A_BOUNDS = (0.0, 200.0)                # [1/s]
_A_SCALE = 10.0                         # [1/s]
_TAU_SCALE = 0.02                       # [s]
_D_SCALE = 0.005                        # [s]
_GAP = 1.5                              # a step longer than this many periods breaks a span


# --------------------------------------------------------------------------------------------
# Inputs: axis commands and the flying part
# --------------------------------------------------------------------------------------------

def _where(rec: Recording) -> str | None:
    """The file a recording came from, for error messages (its path, else the importer's note)."""
    if rec.path is not None:
        return str(rec.path)
    origin = rec.meta.get("recording", {}).get("origin")
    return str(origin) if origin else None


def _layout(rec: Recording, layout):
    name = layout if layout is not None else rec.layout
    if name is None:
        raise InputError("the rate fit needs the motor numbering: no [vehicle].layout in the "
                         "sidecar and no layout= argument", path=_where(rec),
                         field="vehicle.layout")
    try:
        return get_layout(name)
    except InputError as exc:
        raise InputError(exc.message, path=_where(rec), field="vehicle.layout") from None


def _require(rec: Recording, columns: Sequence[str], purpose: str) -> None:
    missing = [c for c in columns if c not in rec.data.columns]
    if missing:
        raise InputError(f"{purpose} needs column(s) {', '.join(missing)}; columns found: "
                         f"{', '.join(map(str, rec.data.columns))}", path=_where(rec),
                         field=",".join(missing))


def axis_commands(rec: Recording, *, layout: str | None = None) -> dict[str, np.ndarray]:
    """Roll, pitch and yaw commands [1] from the motor commands through the layout's geometry.

    ``u_axis = sum_i a_i cmd_i / sum_i |a_i|`` with ``a`` the axis row of the allocation matrix
    of unit-distance rotors and ``C_M = 1`` (see the module docstring).

    Parameters
    ----------
    rec : Recording
        With ``cmd_1 .. cmd_n`` [0..1] in the layout's motor numbering.
    layout : str, optional
        Layout name (:data:`model.geometry.LAYOUTS`); default the sidecar's ``[vehicle].layout``.

    Returns
    -------
    dict of str -> numpy.ndarray
        ``{"roll": u_roll, "pitch": u_pitch, "yaw": u_yaw}``, one value per sample.

    Raises
    ------
    InputError
        No layout, or a motor command column missing.
    """
    lay = _layout(rec, layout)
    columns = [f"cmd_{i}" for i in range(1, lay.n_motors + 1)]
    _require(rec, columns, f"the axis commands of layout '{lay.name}'")
    cmd = rec.data[columns].to_numpy(dtype=float)
    alloc = allocation_matrix(rotor_positions(lay, 1.0), lay.spins, 1.0)
    out = {}
    for row, axis in enumerate(AXES, start=1):
        a = alloc[row]
        out[axis] = cmd @ (a / np.abs(a).sum())
    return out


def flying_spans(rec: Recording, *, min_command: float = 0.05, join_s: float = 1.0,
                 edge_s: float = 0.5, layout: str | None = None) -> list[tuple[int, int]]:
    """Index ranges ``[i0, i1)`` of the flying part of a recording.

    A sample is *active* when the mean motor command exceeds ``min_command``; active runs closer
    than ``join_s`` are joined (throttle cuts in flips and dives keep flying); spans break at time
    gaps (a step longer than 1.5 median periods); ``edge_s`` is trimmed from both ends of every
    span (take-off and landing touch the ground, a crash ends a log). Samples inside the
    sidecar's ``gaps`` (listed by :meth:`~quadtune.data.recording.Recording.resample`) are not active.

    Parameters
    ----------
    rec : Recording
        With ``cmd_1 .. cmd_n`` [0..1].
    min_command : float
        Mean motor command [0..1] above which the motors count as active.
    join_s : float
        Inactive stretches shorter than this [s] inside a flight are kept.
    edge_s : float
        Trimmed from each end of a span [s].
    layout : str, optional
        Layout name; default the sidecar's.

    Returns
    -------
    list of (int, int)
        Possibly empty, in time order.
    """
    lay = _layout(rec, layout)
    columns = [f"cmd_{i}" for i in range(1, lay.n_motors + 1)]
    _require(rec, columns, "finding the flying part")
    cmd = rec.data[columns].to_numpy(dtype=float)
    t = rec.t
    if t.size < 2:
        return []
    dt = float(np.median(np.diff(t)))
    with np.errstate(invalid="ignore"):
        active = np.nan_to_num(cmd.mean(axis=1), nan=-1.0) > min_command
    for t_before, t_after in rec.meta.get("gaps", []):          # interpolated by a resample
        active[(t > t_before) & (t < t_after)] = False
    breaks = np.flatnonzero(np.diff(t) > _GAP * dt) + 1       # first sample after a gap
    pieces = np.split(np.arange(t.size), breaks)
    spans: list[tuple[int, int]] = []
    for piece in pieces:
        runs = _runs(active[piece])
        merged: list[list[int]] = []
        for i0, i1 in runs:
            if merged and (t[piece[i0]] - t[piece[merged[-1][1] - 1]]) < join_s:
                merged[-1][1] = i1
            else:
                merged.append([i0, i1])
        for i0, i1 in merged:
            start = piece[0] + i0
            stop = piece[0] + i1
            trim = int(round(edge_s / dt))
            start, stop = start + trim, stop - trim
            if stop - start >= 2:
                spans.append((int(start), int(stop)))
    return spans


def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """Runs of True as [i0, i1) pairs."""
    edges = np.diff(np.r_[0, mask.astype(np.int8), 0])
    return list(zip(np.flatnonzero(edges == 1).tolist(), np.flatnonzero(edges == -1).tolist()))


# --------------------------------------------------------------------------------------------
# The CasADi model, built once per crop length
# --------------------------------------------------------------------------------------------

_TAYLOR_ORDER = 16   # exp(M h) series: |M h| <= 2 + a dt on the diagonal (tau >= dt / 2)
_BLOCK = 32          # samples per call of the step function (fewer calls, same arithmetic)


def _expm_ramp(p, h):
    """Response of the axis over ``h`` to a command ramp: ``(Phi, G0, G1, E)``.

    For ``u(t) = u0 + s t`` on ``0 <= t <= h`` and a constant extra acceleration ``q``:
    ``x(h) = Phi x(0) + G0 u0 + G1 s + E q`` with ``x = [w, m]``; the top rows of ``exp(M h)``
    for ``z = [w, m, u, s, 1]`` (Taylor series).
    """
    b, tau, _, a, _ = (p[i] for i in range(len(PARAMETERS)))
    m = ca.SX.zeros(5, 5)
    m[0, 0], m[0, 1], m[0, 4] = -a, b, 1
    m[1, 1], m[1, 2] = -1 / tau, 1 / tau
    m[2, 3] = 1
    m = m * h
    term = ca.SX.eye(5)
    total = ca.SX.eye(5)
    for k in range(1, _TAYLOR_ORDER + 1):
        term = ca.mtimes(term, m) / k
        total = total + term
    return total[:2, :2], total[:2, 2], total[:2, 3], total[:2, 4]


def _discretise_function(n_buf: int) -> ca.Function:
    """``(p, dt) -> (Phi, W, E)``: the axis model sampled at the log period, exactly.

    The motor command is taken as linear between the logged samples (the FC updates it much
    faster than it logs) and reaches the motors ``d`` later. With ``d = (n + f) dt`` (``n`` whole
    periods, ``0 <= f < 1``) the period from sample ``k`` to ``k + 1`` sees, for its first
    ``f dt``, the ramp from ``u[k-n-1]`` to ``u[k-n]`` (from its point ``1 - f``) and then the ramp
    from ``u[k-n]`` to ``u[k-n+1]``. Exactly (ramp-input sampling):

        x[k+1] = Phi x[k] + sum_j W[:, j] u[k - j] + E c,   x = [w, m],  j = -1 .. n_buf - 1

    with ``c`` the bias [deg/s^2]. Column 0 of ``W`` is ``j = -1``, the next sample, which only a
    delay below one period reaches. Unlike a held command, the ramp makes the prediction, and the
    cost, continuously differentiable in ``d`` also where ``d`` crosses a whole number of
    periods (a held command puts kinks there that stall Gauss-Newton).
    """
    p = ca.SX.sym("p", len(PARAMETERS))
    dt = ca.SX.sym("dt")
    s = p[2] / dt
    n = ca.floor(s)
    f = s - n
    phi, _, _, e = _expm_ramp(p, dt)
    phi_l, g0_l, g1_l, _ = _expm_ramp(p, (1 - f) * dt)       # last (1 - f) dt of the period
    _, g0_e, g1_e, _ = _expm_ramp(p, f * dt)                 # first f dt
    older = ca.mtimes(phi_l, f * g0_e - g1_e / dt)           # u[k - n - 1]
    middle = ca.mtimes(phi_l, (1 - f) * g0_e + g1_e / dt) + g0_l - g1_l / dt   # u[k - n]
    newer = g1_l / dt                                         # u[k - n + 1]
    zero = ca.SX.zeros(2, 1)
    columns = [ca.if_else(n == j + 1, newer, zero) + ca.if_else(n == j, middle, zero)
               + ca.if_else(n == j - 1, older, zero) for j in range(-1, n_buf)]
    return ca.Function("rate_discretise", [p, dt], [phi, ca.hcat(columns), e], ["p", "dt"],
                       ["Phi", "W", "E"])


def _step_function(block: int = _BLOCK) -> ca.Function:
    """``block`` log periods of the axis predictor: ``(x, v, g, reset, phi, e, c) -> (x_next, y)``.

    ``x = [w, m]`` (predicted rate [deg/s], motor-lag state [1]); per period (columns of
    ``block``): ``v`` (2) the response to the delayed commands (``W`` times the command history),
    ``g`` the measured rate at the period's start [deg/s], ``reset`` 1 at a window start (the
    prediction restarts from ``g``) else 0; ``phi`` (2x2) and ``e`` (2) from
    :func:`_discretise_function`, ``c`` the bias [deg/s^2]. ``y`` holds the predicted rate at
    the end of each period [deg/s].
    """
    x = ca.SX.sym("x", 2)
    v = ca.SX.sym("v", 2, block)
    g = ca.SX.sym("g", 1, block)
    reset = ca.SX.sym("reset", 1, block)
    phi = ca.SX.sym("phi", 2, 2)
    e = ca.SX.sym("e", 2)
    c = ca.SX.sym("c")
    w, m = x[0], x[1]
    ys = []
    for k in range(block):
        w = reset[k] * g[k] + (1 - reset[k]) * w
        w, m = (phi[0, 0] * w + phi[0, 1] * m + v[0, k] + e[0] * c,
                phi[1, 0] * w + phi[1, 1] * m + v[1, k] + e[1] * c)
        ys.append(w)
    return ca.Function("rate_step", [x, v, g, reset, phi, e, c], [ca.vertcat(w, m), ca.hcat(ys)],
                       ["x", "v", "g", "reset", "phi", "e", "c"], ["x_next", "y"])


class _Problem:
    """Predictions, residuals and their Jacobian over a crop of ``n`` steps (built once).

    The crop is padded to a multiple of the step function's block; padded periods have zero
    weight and their predictions are dropped.
    """

    _cache: dict = {}

    @classmethod
    def get(cls, n: int, n_buf: int) -> "_Problem":
        key = (n, n_buf)
        if key not in cls._cache:
            if len(cls._cache) > 8:
                cls._cache.clear()
            cls._cache[key] = cls(n, n_buf)
        return cls._cache[key]

    def __init__(self, n: int, n_buf: int):
        self.n = n
        blocks = -(-n // _BLOCK)
        self.padded = blocks * _BLOCK
        discretise = _discretise_function(n_buf)
        rollout = _step_function().mapaccum("rate_rollout", blocks)
        theta = ca.MX.sym("theta", len(PARAMETERS))
        scale = ca.MX.sym("scale", len(PARAMETERS))
        x0 = ca.MX.sym("x0", 2)
        u_hist = ca.MX.sym("u_hist", n_buf + 1, self.padded)
        g = ca.MX.sym("g", 1, self.padded + 1)
        reset = ca.MX.sym("reset", 1, self.padded)
        weight = ca.MX.sym("weight", 1, self.padded)
        dt = ca.MX.sym("dt")
        p = theta * scale
        phi, w_in, e = discretise(p, dt)
        v = ca.mtimes(w_in, u_hist)
        _, y = rollout(x0, v, g[:, :self.padded], reset, phi, e, p[PARAMETERS.index("c")])
        r = ca.vec(weight * (y - g[:, 1:]))
        ins = [theta, scale, x0, u_hist, g, reset, weight, dt]
        names = ["theta", "scale", "x0", "u_hist", "g", "reset", "weight", "dt"]
        self.predict = ca.Function("rate_predict", ins, [y], names, ["y"])
        self.residual = ca.Function("rate_residual", ins, [r], names, ["r"])
        self.residual_jacobian = ca.Function("rate_residual_jacobian", ins,
                                             [r, ca.jacobian(r, theta)], names, ["r", "J"])

    def data(self, u_hist, g, reset, weight, dt) -> list:
        """The data inputs after ``theta, scale, x0`` as CasADi matrices, padded to the block.

        ``u_hist`` (``n_buf + 1`` by ``n``, :func:`_history`), ``reset`` and ``weight``
        (``n``) per period, ``g`` (``n + 1``) per sample. Convert once: converting numpy
        arrays costs more than a rollout.
        """
        extra = self.padded - self.n
        return [ca.DM(np.pad(u_hist, ((0, 0), (0, extra)))),
                ca.DM(np.pad(g, (0, extra))[None, :]),
                ca.DM(np.pad(reset, (0, extra))[None, :]),
                ca.DM(np.pad(weight, (0, extra))[None, :]), ca.DM(dt)]


# --------------------------------------------------------------------------------------------
# Results
# --------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class AxisRateFit:
    """The identified rate loop of one axis.

    Attributes
    ----------
    axis : str
        ``"roll"``, ``"pitch"`` or ``"yaw"``.
    values : dict of str -> float
        ``b`` [deg/s^2 per unit command], ``tau`` [s], ``d`` [s], ``a`` [1/s], ``c`` [deg/s^2];
        parameters that were not free hold 0 or their ``fixed`` value.
    stderr : dict of str -> float
        Standard errors from the Gauss-Newton Jacobian, ``s^2 (J^T J)^-1`` (white residuals;
        optimistic, since prediction errors inside a window are correlated); NaN when not free.
    stderr_robust : dict of str -> float
        Window-clustered sandwich standard errors (same units); NaN when not free.
    correlation : dict of str -> dict of str -> float
        Correlations of the free parameters (Gauss-Newton covariance).
    free : tuple of str
        The fitted parameters.
    fit_percent : float
        Held-out fit [%] of the ``horizon_s``-ahead model predictions.
    zero_order_percent : float
        Held-out fit [%] of the zero-order prediction (gyro at the window start held).
    fit_percent_train, zero_order_percent_train : float
        The same on the fitted part [%].
    rms : float
        Held-out RMS prediction error of the model [deg/s].
    rms_zero_order : float
        Held-out RMS error of the zero-order prediction [deg/s].
    windows_fit, windows_validation : int
        Number of windows in each part.
    converged : bool
        Whether the solver met its stopping test.
    iterations : int
        Levenberg-Marquardt iterations.
    warnings : tuple of str
        Physics and identifiability warnings.
    """

    axis: str
    values: dict
    stderr: dict
    stderr_robust: dict
    correlation: dict
    free: tuple
    fit_percent: float
    zero_order_percent: float
    fit_percent_train: float
    zero_order_percent_train: float
    rms: float
    rms_zero_order: float
    windows_fit: int
    windows_validation: int
    converged: bool
    iterations: int
    warnings: tuple = ()

    @property
    def b(self) -> float:
        """Angular acceleration per unit axis command [deg/s^2]."""
        return self.values["b"]

    @property
    def tau(self) -> float:
        """Motor time constant [s]."""
        return self.values["tau"]

    @property
    def d(self) -> float:
        """Transport delay [s]."""
        return self.values["d"]

    @property
    def a(self) -> float:
        """Damping [1/s] (0 when not free)."""
        return self.values["a"]

    @property
    def c(self) -> float:
        """Bias [deg/s^2] (0 when not free)."""
        return self.values["c"]

    @property
    def lag(self) -> float:
        """Total lag ``tau + d`` [s]: what the data determine best of the two."""
        return self.values["tau"] + self.values["d"]

    @property
    def lag_stderr(self) -> float:
        """Gauss-Newton standard error of :attr:`lag` [s] (NaN unless tau or d is free)."""
        parts = [n for n in ("tau", "d") if n in self.free]
        if not parts:
            return float("nan")
        var = sum(self.stderr[n] ** 2 for n in parts)
        if len(parts) == 2:
            var += 2 * self.correlation["tau"]["d"] * self.stderr["tau"] * self.stderr["d"]
        return math.sqrt(max(var, 0.0))

    @property
    def beats_zero_order(self) -> bool:
        """Whether the model predicts the held-out gyro better than holding its start value."""
        return self.fit_percent > self.zero_order_percent

    def to_dict(self) -> dict:
        """JSON-ready summary (NaN as None)."""
        return {"axis": self.axis, "free": list(self.free),
                "parameters": {n: {"value": self.values[n], "stderr": _json(self.stderr[n]),
                                   "stderr_robust": _json(self.stderr_robust[n]),
                                   "unit": UNITS[n]} for n in PARAMETERS},
                "lag": {"value": self.lag, "stderr": _json(self.lag_stderr), "unit": "s"},
                "correlation": {a: dict(row) for a, row in self.correlation.items()},
                "fit_percent": _json(self.fit_percent),
                "zero_order_percent": _json(self.zero_order_percent),
                "fit_percent_train": _json(self.fit_percent_train),
                "zero_order_percent_train": _json(self.zero_order_percent_train),
                "rms_deg_s": self.rms, "rms_zero_order_deg_s": self.rms_zero_order,
                "windows_fit": self.windows_fit, "windows_validation": self.windows_validation,
                "converged": self.converged, "iterations": self.iterations,
                "warnings": list(self.warnings)}


@dataclass
class _Trace:
    """Arrays kept for plotting one axis (crop coordinates)."""

    t: np.ndarray              # (L,) [s]
    g: np.ndarray              # (L,) measured [deg/s]
    y: np.ndarray              # (L,) model prediction (NaN where not predicted) [deg/s]
    starts: np.ndarray         # window start indices (held-out part)


@dataclass(frozen=True)
class RateFitResult:
    """What :func:`fit_rate_loop` found, per axis.

    Attributes
    ----------
    axes : dict of str -> AxisRateFit
        In the order fitted; ``result["roll"]`` is ``result.axes["roll"]``.
    source : str or None
        The recording's file (or the importer's origin note).
    layout : str
        Motor numbering used for the axis commands.
    log_rate_hz : float
        Sample rate of the recording [Hz].
    resampled : bool
        Whether jittery time stamps were first put on a uniform grid.
    horizon_s : float
        Window length [s] (``horizon_samples`` / ``log_rate_hz``).
    horizon_samples : int
        Prediction steps per window.
    fit_fraction : float
        Share of the flying samples fitted.
    flying_s : list of (float, float)
        Flying spans used [s].
    split_s : float
        Time [s] where the held-out part starts.
    settings : dict
        The other settings of the fit (``damping``, ``bias``, ``fixed``, ``max_delay_s``,
        ``min_command``, ``edge_s``).
    wall_time_s : float
        Time taken [s].
    """

    axes: dict
    source: str | None
    layout: str
    log_rate_hz: float
    resampled: bool
    horizon_s: float
    horizon_samples: int
    fit_fraction: float
    flying_s: list
    split_s: float
    settings: dict
    wall_time_s: float
    _traces: dict = field(default_factory=dict, repr=False)

    def __getitem__(self, axis: str) -> AxisRateFit:
        return self.axes[axis]

    @property
    def warnings(self) -> list[str]:
        """All axes' warnings, prefixed with the axis."""
        return [f"{axis}: {w}" for axis, fit in self.axes.items() for w in fit.warnings]

    def to_dict(self) -> dict:
        """JSON-ready summary."""
        return {"source": self.source, "layout": self.layout, "log_rate_hz": self.log_rate_hz,
                "resampled": self.resampled, "horizon_s": self.horizon_s,
                "horizon_samples": self.horizon_samples, "fit_fraction": self.fit_fraction,
                "flying_s": [list(s) for s in self.flying_s], "split_s": self.split_s,
                "settings": dict(self.settings), "wall_time_s": self.wall_time_s,
                "axes": {axis: fit.to_dict() for axis, fit in self.axes.items()}}

    def to_pandas(self):
        """One row per axis: parameters, their standard errors, the lag, fit percentages."""
        import pandas as pd

        rows = []
        for axis, fit in self.axes.items():
            row = {"axis": axis}
            for name in PARAMETERS:
                row[name] = fit.values[name]
                row[f"{name}_stderr"] = fit.stderr[name]
                row[f"{name}_stderr_robust"] = fit.stderr_robust[name]
            row.update(lag=fit.lag, lag_stderr=fit.lag_stderr, fit_percent=fit.fit_percent,
                       zero_order_percent=fit.zero_order_percent,
                       fit_percent_train=fit.fit_percent_train,
                       zero_order_percent_train=fit.zero_order_percent_train,
                       rms_deg_s=fit.rms, rms_zero_order_deg_s=fit.rms_zero_order,
                       windows_fit=fit.windows_fit, windows_validation=fit.windows_validation,
                       converged=fit.converged)
            rows.append(row)
        return pd.DataFrame(rows).set_index("axis")

    def plot(self, path=None, *, duration_s: float = 1.0):
        """Measured vs predicted gyro on a held-out stretch; PNG at ``path`` if given.

        The stretch is the ``duration_s`` [s] of the held-out part where the gyro varies most.
        Each window's prediction starts from the measured gyro (dots); the zero-order prediction
        is drawn dashed.

        Returns
        -------
        matplotlib.figure.Figure
        """
        import matplotlib

        if path is not None:
            matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        names = list(self.axes)
        fig, panels = plt.subplots(len(names), 1, figsize=(9, 2.4 * len(names)), squeeze=False)
        h = self.horizon_samples
        for panel, axis in zip(panels[:, 0], names):
            tr, fit = self._traces[axis], self.axes[axis]
            lo, hi = _busiest(tr, duration_s * self.log_rate_hz, h)
            panel.plot(tr.t[lo:hi + 1], tr.g[lo:hi + 1], color="k", lw=1, label="gyro")
            first = True
            for k0 in tr.starts[(tr.starts >= lo) & (tr.starts + h <= hi)]:
                seg = slice(k0, k0 + h + 1)
                panel.plot(tr.t[seg], np.r_[tr.g[k0], tr.y[k0 + 1:k0 + h + 1]], color="C0",
                           lw=1.2, label=f"model, 1..{h} steps ahead" if first else None)
                panel.plot(tr.t[seg], np.full(h + 1, tr.g[k0]), color="C3", lw=0.8, ls="--",
                           label="zero-order" if first else None)
                panel.plot(tr.t[k0], tr.g[k0], "o", color="C0", ms=2.5)
                first = False
            panel.set_ylabel(f"{axis} rate [deg/s]")
            panel.set_title(f"{axis}: fit {fit.fit_percent:.1f} % (zero-order "
                            f"{fit.zero_order_percent:.1f} %), b = {fit.b:.4g} deg/s^2, "
                            f"tau = {1e3 * fit.tau:.1f} ms, d = {1e3 * fit.d:.1f} ms",
                            fontsize=9)
            panel.legend(fontsize=7, loc="best")
        panels[-1, 0].set_xlabel("time [s] (held-out part)")
        fig.tight_layout()
        if path is not None:
            with atomic_path(path, suffix=".png") as tmp:
                fig.savefig(tmp, dpi=110, format="png")
            plt.close(fig)
        return fig


def _busiest(tr: _Trace, length: float, h: int) -> tuple[int, int]:
    """The held-out stretch of ``length`` samples where the gyro varies most."""
    n = max(int(length), 2 * h)
    if tr.starts.size == 0:
        return 0, min(n, tr.t.size - 1)
    first, last = int(tr.starts[0]), int(tr.starts[-1] + h)
    if last - first <= n:
        return first, last
    best, where = -1.0, first
    for lo in range(first, last - n + 1, max(h, n // 4)):
        spread = float(np.var(tr.g[lo:lo + n]))
        if spread > best:
            best, where = spread, lo
    return where, where + n


def _json(value: float):
    return value if math.isfinite(value) else None


# --------------------------------------------------------------------------------------------
# The fit
# --------------------------------------------------------------------------------------------

def fit_rate_loop(rec: Recording, *, axes: Sequence[str] = AXES, fit_fraction: float = 0.6,
                  horizon_s: float = 0.05, max_delay_s: float = 0.03, damping: bool = False,
                  bias: bool = True, fixed: Mapping[str, float] | None = None,
                  layout: str | None = None, min_command: float = 0.05, edge_s: float = 0.5,
                  max_iter: int = 50) -> RateFitResult:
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
        Also fit the bias ``c`` [deg/s^2] (else 0).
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
        Levenberg-Marquardt iterations per axis.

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
    where = _where(rec)
    lay = _layout(rec, layout)
    _require(rec, [GYRO_COLUMNS[a] for a in axes], "the rate fit (gyro)")
    _require(rec, [f"cmd_{i}" for i in range(1, lay.n_motors + 1)],
             f"the rate fit (motor commands of layout '{lay.name}')")
    t = rec.t
    if t.size < 3 or not np.all(np.diff(t) > 0):
        raise InputError(f"the rate fit needs a flight log with strictly increasing time, found "
                         f"{t.size} sample(s)", path=where, field="t")
    steps = np.diff(t)
    dt = float(np.median(steps))
    if 1.0 / dt < _MIN_RATE_HZ:
        raise InputError(f"the rate fit needs gyro and motor commands logged at "
                         f"{_MIN_RATE_HZ:g} Hz or faster (the motor lag is tens of ms), found "
                         f"{1.0 / dt:.3g} Hz", path=where, field="t")
    resampled = bool(np.any((np.abs(steps - dt) > 0.01 * dt) & (steps < _GAP * dt)))
    if resampled:                        # logging jitter: put the samples on a uniform grid
        rec = rec.resample(1.0 / dt)
        t = rec.t
    h = int(round(horizon_s / dt))
    if h < 2:
        raise InputError(f"horizon_s = {horizon_s} s is shorter than two log periods "
                         f"({2e3 * dt:.3g} ms)", field="horizon_s")
    bounds = {"b": (-np.inf, np.inf), "tau": (max(0.5 * dt, _TAU_MIN), _TAU_MAX),
              "d": (0.0, max_delay_s), "a": _A_BOUNDS, "c": (-np.inf, np.inf)}
    for name, value in fixed.items():
        lo_b, hi_b = bounds[name]
        if not lo_b - 1e-12 <= value <= hi_b + 1e-12:
            raise InputError(f"fixed {name} = {value} {UNITS[name]} is outside its range "
                             f"[{lo_b:.4g}, {hi_b:.4g}]", field=f"fixed.{name}")
    free = tuple(n for n in ("b", "tau", "d") + (("a",) if damping else ())
                 + (("c",) if bias else ()) if n not in fixed)

    spans = [(i0, i1) for i0, i1 in flying_spans(rec, min_command=min_command, edge_s=edge_s,
                                                 layout=lay.name) if i1 - i0 > h]
    motors = ",".join(f"cmd_{i}" for i in range(1, lay.n_motors + 1))
    if not spans:
        cmd = rec.data[motors.split(",")].to_numpy(dtype=float)
        peak = float(np.nanmax(cmd.mean(axis=1)))
        raise InputError(f"no flying part: expected the mean motor command above {min_command} "
                         f"for more than {2 * edge_s + horizon_s:.3g} s, its highest value is "
                         f"{peak:.3g}", path=where, field=motors)
    fit_starts, val_starts, split = _windows(spans, h, fit_fraction)
    if fit_starts.size < 3 or val_starts.size < 1:
        raise InputError(f"too little flight: {fit_starts.size} window(s) of {h} samples to fit "
                         f"and {val_starts.size} to validate (need 3 and 1); flying for "
                         f"{sum(i1 - i0 for i0, i1 in spans) * dt:.3g} s", path=where,
                         field=motors)

    # the crop: from a warm-up of the motor-lag state before the first span to the last span
    n_buf = int(math.floor(max_delay_s / dt)) + 2
    lo = max(0, spans[0][0] - int(round(_WARM_UP_S / dt)))
    hi = spans[-1][1]
    n = hi - lo - 1
    reset, w_fit, w_val = np.zeros(n), np.zeros(n), np.zeros(n)
    for starts, weight in ((fit_starts, w_fit), (val_starts, w_val)):
        for k0 in starts - lo:
            reset[k0] = 1.0
            weight[k0:k0 + h] = 1.0
    problem = _Problem.get(n, n_buf)
    commands = axis_commands(rec, layout=lay.name)
    fits, traces = {}, {}
    for axis in axes:
        g = rec.data[GYRO_COLUMNS[axis]].to_numpy(dtype=float)[lo:hi]
        u = commands[axis]
        bad = ~np.isfinite(g) | ~np.isfinite(u[lo:hi])
        if bad.any():
            raise InputError(f"{np.count_nonzero(bad)} non-finite value(s) in the flying part of "
                             f"{GYRO_COLUMNS[axis]} or of {motors}", path=where,
                             field=GYRO_COLUMNS[axis])
        axis_data = _AxisData(g=g, u_hist=_history(u, lo, hi - 1, n_buf), u0=float(u[lo]),
                              reset=reset, w_fit=w_fit, w_val=w_val, dt=dt, h=h)
        fits[axis], y = _fit_axis(axis, problem, axis_data, bounds, free, fixed, max_iter)
        traces[axis] = _Trace(t=t[lo:hi], g=g, y=y, starts=val_starts - lo)
    return RateFitResult(
        axes=fits, source=where, layout=lay.name, log_rate_hz=1.0 / dt, resampled=resampled,
        horizon_s=h * dt, horizon_samples=h, fit_fraction=float(fit_fraction),
        flying_s=[(float(t[i0]), float(t[i1 - 1])) for i0, i1 in spans],
        split_s=float(t[min(split, t.size - 1)]),
        settings={"damping": bool(damping), "bias": bool(bias), "fixed": dict(fixed),
                  "max_delay_s": float(max_delay_s), "min_command": float(min_command),
                  "edge_s": float(edge_s)},
        wall_time_s=time.perf_counter() - t_start, _traces=traces)


_WARM_UP_S = 0.3                # motor-lag state run-in before the first flying span [s]


def _check_settings(axes, fit_fraction, horizon_s, max_delay_s, fixed, min_command, edge_s,
                    max_iter) -> None:
    unknown = [a for a in axes if a not in AXES]
    if unknown or not axes or len(set(axes)) != len(axes):
        raise InputError(f"axes must be distinct names from {list(AXES)}, got {list(axes)}",
                         field="axes")
    checks = [
        ("fit_fraction", fit_fraction, 0.0 < fit_fraction < 1.0, "0 < fit_fraction < 1"),
        ("horizon_s", horizon_s, horizon_s > 0, "a positive number of seconds"),
        ("max_delay_s", max_delay_s, 0 <= max_delay_s <= 1.0, "between 0 and 1 s"),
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


def _history(u: np.ndarray, lo: int, hi: int, n_buf: int) -> np.ndarray:
    """``U[j + 1, k] = u[lo + k - j]`` for ``j = -1 .. n_buf - 1``, ``k < hi - lo`` (clamped to
    the recording)."""
    k = np.arange(lo, hi)[None, :] - np.arange(-1, n_buf)[:, None]
    return u[np.clip(k, 0, u.size - 1)]


@dataclass
class _AxisData:
    """One axis's data over the crop (``n`` periods, ``n + 1`` samples)."""

    g: np.ndarray              # (n + 1,) measured rate [deg/s]
    u_hist: np.ndarray         # (n_buf + 1, n) command history, see _history
    u0: float                  # command at the crop start (motor-lag start value)
    reset: np.ndarray          # (n,) 1 at window starts
    w_fit: np.ndarray          # (n,) 1 on periods of fitted windows
    w_val: np.ndarray          # (n,) 1 on periods of held-out windows
    dt: float                  # log period [s]
    h: int                     # periods per window


def _start(data: _AxisData, bounds, use_bias: bool, fixed) -> tuple[float, float, float, float]:
    """Start ``(b, tau, d, c)``: linear least squares for ``b, c`` on a ``(tau, d)`` grid, with
    ``a = 0``, a held delayed command and Euler-integrated rate."""
    g, dt, h = data.g, data.dt, data.h
    starts = np.flatnonzero(data.reset * (data.w_fit > 0))
    offsets = np.arange(1, h + 1)
    target = (g[starts[:, None] + offsets[None, :]] - g[starts][:, None]).ravel()
    best = None
    for tau in ([fixed["tau"]] if "tau" in fixed else _TAU_GRID):
        tau = float(np.clip(tau, *bounds["tau"]))
        e = math.exp(-dt / tau)
        for d in ([fixed["d"]] if "d" in fixed else _DELAY_GRID):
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


def _fit_axis(axis: str, problem: _Problem, data: _AxisData, bounds, free, fixed, max_iter):
    """Fit one axis; return its :class:`AxisRateFit` and the predictions (NaN at sample 0)."""
    b0, tau0, d0, c0 = _start(data, bounds, "c" in free, fixed)
    nominal = {"b": b0 if b0 != 0 else 1.0, "tau": tau0, "d": d0, "a": 0.0, "c": c0}
    nominal.update(fixed)
    scale = np.array([abs(nominal["b"]), _TAU_SCALE, _D_SCALE, _A_SCALE,
                      max(abs(nominal["c"]), 0.01 * abs(nominal["b"]), 1.0)])
    theta_all = np.array([nominal[n] for n in PARAMETERS]) / scale
    idx = [PARAMETERS.index(n) for n in free]
    lo = np.array([bounds[n][0] for n in free]) / scale[idx]
    hi = np.array([bounds[n][1] for n in free]) / scale[idx]
    x0 = ca.DM([data.g[0], data.u0])
    inputs = problem.data(data.u_hist, data.g, data.reset, data.w_fit, data.dt)
    scale_dm = ca.DM(scale)
    n = problem.n

    def full(theta_free) -> ca.DM:
        theta = theta_all.copy()
        theta[idx] = theta_free
        return ca.DM(theta)

    def residual(theta_free):
        return problem.residual(full(theta_free), scale_dm, x0, *inputs).full().ravel()[:n]

    def residual_jacobian(theta_free):
        r, jac = problem.residual_jacobian(full(theta_free), scale_dm, x0, *inputs)
        return r.full().ravel()[:n], jac.full()[:n, idx]

    theta_free, r, jac, info = _levenberg_marquardt(residual, residual_jacobian, theta_all[idx],
                                                    lo, hi, max_iter)
    theta = full(theta_free)
    y = problem.predict(theta, scale_dm, x0, *inputs).full().ravel()[:n]
    if not np.all(np.isfinite(y)):
        raise NumericalError(f"{axis}: the fitted rate model diverged (non-finite predictions)")
    values = {name: float(v) for name, v in zip(PARAMETERS, np.asarray(theta).ravel() * scale)}
    values.update({name: float(v) for name, v in fixed.items()})
    se, se_robust, corr = _uncertainty(r, jac / scale[idx][None, :], data)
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
        converged=bool(info["converged"]), iterations=int(info["iterations"]),
        warnings=tuple(_warnings(axis, values, bounds, free, correlation, fit_val, zero_val,
                                 info)))
    return fit, pred


def _uncertainty(r, jac, data: _AxisData):
    """Gauss-Newton and window-clustered standard errors, and correlations (physical units)."""
    used = np.flatnonzero(data.w_fit > 0)
    n_res, k = used.size, jac.shape[1]
    jtj_inv = np.linalg.pinv(jac.T @ jac)
    cov = jtj_inv * float(r @ r) / max(n_res - k, 1)
    window = np.cumsum(data.reset)[used]
    scores = r[used, None] * jac[used]
    _, first = np.unique(window, return_index=True)
    sums = np.add.reduceat(scores, first, axis=0)            # per window: sum of J^T r
    clusters = sums.shape[0]
    meat = sums.T @ sums * clusters / max(clusters - 1, 1) * (n_res - 1) / max(n_res - k, 1)
    cov_robust = jtj_inv @ meat @ jtj_inv
    se = np.sqrt(np.maximum(np.diag(cov), 0.0))
    se_robust = np.sqrt(np.maximum(np.diag(cov_robust), 0.0))
    corr = cov / np.outer(np.maximum(se, 1e-300), np.maximum(se, 1e-300))
    return se, se_robust, corr


def _warnings(axis, values, bounds, free, correlation, fit_val, zero_val, info) -> list[str]:
    out = []
    for name in ("tau", "d"):
        lo_b, hi_b = bounds[name]
        v = values[name]
        at_low = lo_b > 0 and v - lo_b < 1e-6 * lo_b
        at_high = hi_b - v < 1e-6 * max(hi_b, 1e-3)
        if name in free and (at_low or at_high):
            out.append(f"{name} = {1e3 * v:.3g} ms is at its bound [{1e3 * lo_b:.3g}, "
                       f"{1e3 * hi_b:.3g}] ms: not determined by these data")
    if "tau" in free and "d" in free and correlation["tau"]["d"] < -0.95:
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
    if not fit_val > zero_val:
        out.append(f"the model ({fit_val:.1f} %) does not beat the zero-order prediction "
                   f"({zero_val:.1f} %) on the held-out part")
    if not info["converged"]:
        out.append(f"solver did not converge: {info['message']}")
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


def _levenberg_marquardt(residual, residual_jacobian, x0, lo, hi, max_iter: int,
                         tol: float = 1e-6):
    """Bounded Levenberg-Marquardt with Marquardt's diagonal scaling and Nielsen's damping rule.

    A variable at a bound whose gradient points outwards is held there for the iteration (active
    set); the others take the damped Gauss-Newton step, projected on the bounds. The damping
    follows the ratio of actual to predicted cost decrease (H. B. Nielsen, *Damping parameter in
    Marquardt's method*, IMM-REP-1999-05), which stops the zig-zag of pure Gauss-Newton steps in
    curved valleys. It stops when an accepted step lowers the cost by less than ``tol``
    (relative) and moves no scaled variable by 0.01 or more. ``residual(x) -> r`` is used for
    trial steps, ``residual_jacobian(x) -> (r, J)`` once a step is accepted. Returns
    ``x, r, J, info`` with ``info = {"iterations", "converged", "message"}``.
    """
    x = np.clip(np.asarray(x0, dtype=float), lo, hi)
    r, jac = residual_jacobian(x)
    cost = 0.5 * float(r @ r)
    lam, nu = 1e-3, 2.0
    info = {"iterations": 0, "converged": False, "message": f"stopped after {max_iter} iterations"}
    for it in range(1, max_iter + 1):
        info["iterations"] = it
        grad = jac.T @ r
        held = ((x <= lo) & (grad > 0)) | ((x >= hi) & (grad < 0))
        move = ~held
        if not move.any():
            info["converged"] = True
            info["message"] = "converged: every parameter held at a bound"
            break
        jm = jac[:, move]
        jtj = jm.T @ jm
        diag = np.maximum(np.diag(jtj), 1e-12 * max(float(np.max(np.diag(jtj))), 1e-300))
        while True:
            step = np.zeros_like(x)
            step[move] = np.linalg.solve(jtj + lam * np.diag(diag), -grad[move])
            x_new = np.clip(x + step, lo, hi)
            taken = x_new - x
            r_new = residual(x_new)
            cost_new = 0.5 * float(r_new @ r_new)
            predicted = -(grad @ taken) - 0.5 * float(np.sum((jac @ taken) ** 2))
            if np.isfinite(cost_new) and cost_new < cost and predicted > 0:
                rho = (cost - cost_new) / predicted
                lam *= max(1.0 / 3.0, 1.0 - (2.0 * rho - 1.0) ** 3)
                nu = 2.0
                break
            if not np.max(np.abs(taken)) > 1e-12:
                info["converged"] = True
                info["message"] = "converged: no step lowers the cost"
                return x, r, jac, info
            lam *= nu
            nu *= 2.0
            if lam > 1e12:
                info["converged"] = True
                info["message"] = "converged: no step lowers the cost"
                return x, r, jac, info
        decrease = cost - cost_new
        moved = float(np.max(np.abs(taken)))
        x, cost = x_new, cost_new
        r, jac = residual_jacobian(x)
        if (decrease <= tol * max(cost, 1e-300) and moved < 1e-2) or moved < 1e-9:
            info["converged"] = True
            info["message"] = "converged: cost and step stalled"
            break
    return x, r, jac, info
