"""Identify the rate loop (body rate per axis command) from flight logs.

Per body axis, the plant seen by the rate controller is fitted as

    m'(t) = (u_axis(t - d) - m(t)) / tau          first-order motor lag behind a transport delay
    w'(t) = b m(t) - a w(t) + c                  body rate w [deg/s]

with ``b`` [deg/s^2 per unit command] the angular acceleration per unit of axis command (torque
per unit command over inertia), ``tau`` [s] the motor time constant, ``d`` [s] the delay (it also
absorbs the gyro filters' lag and the logging offset), ``a`` [1/s] an optional aerodynamic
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
of the left motors minus that of the right ones). With the model's FRD body frame a positive
``u_roll`` (left motors harder) rolls right, a positive ``u_pitch`` (front motors harder) pitches
the nose up and a positive ``u_yaw`` (counter-clockwise rotors harder) yaws the nose right, so a
vehicle that matches its layout has ``b > 0`` on every axis. Using the commands actually sent to
the motors covers the mixer's saturation handling (airmode, clipping); the thrust curve is not
modelled, so ``b`` is an average over the throttle range flown.

The fit
-------
The rate integrates the command, so a long open-loop simulation drifts. The flying part is cut
into multiple-shooting windows of ``horizon_s``; every window starts from the measured gyro and
the residuals are the ``1 .. H``-step-ahead prediction errors (``H = horizon_s`` in samples).
The motor-lag state is not measured; it is the filtered, delayed command, run over the whole
crop (its own initial value is forgotten within the ``edge_s`` trimmed from each flying span).
The discrete model at the log rate: the command is held over each sample period, the delay is
fractional (linear interpolation between the logged commands), one RK4 step per period. It is one
CasADi SX step function and a ``mapaccum`` over the whole crop, built once per crop length with
the data as inputs; window starts enter as a 0/1 ``reset`` input that replaces the predicted rate
by the measured one.

The parameters, scaled by nominal values, are fitted by a bounded Levenberg-Marquardt
(Gauss-Newton) method from a start found by linear least squares on a small grid of ``tau`` and
``d``. The first ``fit_fraction`` of the flying samples is fitted; the rest is held out.

What is reported per axis (:class:`AxisRateFit`): the parameters with standard errors from the
Gauss-Newton Jacobian (``s^2 (J^T J)^-1``, white residuals; the prediction errors inside a window
are correlated, so a window-clustered sandwich estimate is given beside it), and on the held-out
windows the fit percentage ``100 (1 - ||y - y_hat|| / ||y - mean(y)||)`` of the model's
predictions and of the zero-order prediction (the gyro at the window start held over the window),
``y`` being the gyro samples 1 .. H steps after each window start.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import dataclass, field

import casadi as ca
import numpy as np
from scipy.signal import lfilter

from model.errors import InputError, NumericalError
from model.geometry import allocation_matrix, get_layout, rotor_positions

from .atomic import atomic_path
from .recording import Recording

__all__ = ["AXES", "GYRO_COLUMNS", "PARAMETERS", "AxisRateFit", "RateFitResult", "axis_commands",
           "flying_spans", "fit_rate_loop"]

AXES = ("roll", "pitch", "yaw")
"""Body axes, in the order of the allocation matrix rows 1..3."""
GYRO_COLUMNS = {"roll": "p", "pitch": "q", "yaw": "r"}
"""Gyro column [deg/s] of each axis."""
PARAMETERS = ("b", "tau", "d", "a", "c")
"""Rate-loop parameters, in the order of the CasADi parameter vector."""
UNITS = {"b": "deg/s^2 per unit command", "tau": "s", "d": "s", "a": "1/s", "c": "deg/s^2"}
"""Unit of each parameter."""

_TAU_GRID = (0.01, 0.02, 0.04)          # start grid [s]
_DELAY_GRID = (0.0, 0.004, 0.008, 0.015)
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
    return get_layout(name)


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
    span (take-off and landing touch the ground, a crash ends a log).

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

def _step_function(n_buf: int) -> ca.Function:
    """One log period of the axis model: ``(x, u_hist, g, reset, p, dt) -> (x_next, y)``.

    ``x = [w, m]`` (predicted rate [deg/s], motor-lag state [1]); ``u_hist`` the axis command at
    this sample and the ``n_buf - 1`` before it; ``g`` the measured rate [deg/s] at this sample;
    ``reset`` 1 at a window start (the prediction restarts from ``g``), else 0;
    ``p = [b, tau, d, a, c]``; ``dt`` the log period [s]. ``y`` is the predicted rate at the next
    sample.
    """
    x = ca.SX.sym("x", 2)
    u_hist = ca.SX.sym("u_hist", n_buf)
    g = ca.SX.sym("g")
    reset = ca.SX.sym("reset")
    p = ca.SX.sym("p", len(PARAMETERS))
    dt = ca.SX.sym("dt")
    b, tau, d, a, c = (p[i] for i in range(len(PARAMETERS)))
    lag = d / dt                                        # delay in samples, fractional
    weights = ca.vertcat(*[ca.fmax(0, 1 - ca.fabs(j - lag)) for j in range(n_buf)])
    u_delayed = ca.dot(weights, u_hist)
    w0 = reset * g + (1 - reset) * x[0]

    def rhs(s):
        return ca.vertcat(b * s[1] - a * s[0] + c, (u_delayed - s[1]) / tau)

    s0 = ca.vertcat(w0, x[1])
    k1 = rhs(s0)
    k2 = rhs(s0 + dt / 2 * k1)
    k3 = rhs(s0 + dt / 2 * k2)
    k4 = rhs(s0 + dt * k3)
    s1 = s0 + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    return ca.Function("rate_step", [x, u_hist, g, reset, p, dt], [s1, s1[0]],
                       ["x", "u_hist", "g", "reset", "p", "dt"], ["x_next", "y"])


class _Problem:
    """Predictions, residuals and their Jacobian over a crop of ``n`` steps (built once)."""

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
        rollout = _step_function(n_buf).mapaccum("rate_rollout", n)
        theta = ca.MX.sym("theta", len(PARAMETERS))
        scale = ca.MX.sym("scale", len(PARAMETERS))
        x0 = ca.MX.sym("x0", 2)
        u_hist = ca.MX.sym("u_hist", n_buf, n)
        g = ca.MX.sym("g", 1, n + 1)
        reset = ca.MX.sym("reset", 1, n)
        weight = ca.MX.sym("weight", 1, n)
        dt = ca.MX.sym("dt")
        _, y = rollout(x0, u_hist, g[:, :n], reset, theta * scale, dt)
        r = ca.vec(weight * (y - g[:, 1:]))
        ins = [theta, scale, x0, u_hist, g, reset, weight, dt]
        names = ["theta", "scale", "x0", "u_hist", "g", "reset", "weight", "dt"]
        self.predict = ca.Function("rate_predict", ins, [y], names, ["y"])
        self.residual_jacobian = ca.Function("rate_residual_jacobian", ins,
                                             [r, ca.jacobian(r, theta)], names, ["r", "J"])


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
        parameters that were not free hold 0.
    stderr : dict of str -> float
        Standard errors from the Gauss-Newton Jacobian, ``s^2 (J^T J)^-1`` (white residuals;
        optimistic, since prediction errors inside a window are correlated); NaN when not free.
    stderr_robust : dict of str -> float
        Window-clustered sandwich standard errors (same units); NaN when not free.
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
    def beats_zero_order(self) -> bool:
        """Whether the model predicts the held-out gyro better than holding its start value."""
        return self.fit_percent > self.zero_order_percent

    def to_dict(self) -> dict:
        """JSON-ready summary."""
        return {"axis": self.axis, "free": list(self.free),
                "parameters": {n: {"value": self.values[n], "stderr": _json(self.stderr[n]),
                                   "stderr_robust": _json(self.stderr_robust[n]),
                                   "unit": UNITS[n]} for n in PARAMETERS},
                "fit_percent": self.fit_percent, "zero_order_percent": self.zero_order_percent,
                "fit_percent_train": self.fit_percent_train,
                "zero_order_percent_train": self.zero_order_percent_train,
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
    zero: np.ndarray           # (L,) zero-order prediction [deg/s]
    starts: np.ndarray         # window start indices (validation part)


@dataclass(frozen=True)
class RateFitResult:
    """What :func:`fit_rate_loop` found, per axis.

    Attributes
    ----------
    axes : dict of str -> AxisRateFit
        In the order fitted.
    source : str or None
        The recording's file (or the importer's origin note).
    layout : str
        Motor numbering used for the axis commands.
    log_rate_hz : float
        Sample rate of the recording [Hz].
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
    wall_time_s : float
        Time taken [s].
    """

    axes: dict
    source: str | None
    layout: str
    log_rate_hz: float
    horizon_s: float
    horizon_samples: int
    fit_fraction: float
    flying_s: list
    split_s: float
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
                "horizon_s": self.horizon_s, "horizon_samples": self.horizon_samples,
                "fit_fraction": self.fit_fraction,
                "flying_s": [list(s) for s in self.flying_s], "split_s": self.split_s,
                "wall_time_s": self.wall_time_s,
                "axes": {axis: fit.to_dict() for axis, fit in self.axes.items()}}

    def to_pandas(self):
        """One row per axis: parameters, their standard errors, fit percentages."""
        import pandas as pd

        rows = []
        for axis, fit in self.axes.items():
            row = {"axis": axis}
            for name in PARAMETERS:
                row[name] = fit.values[name]
                row[f"{name}_stderr"] = fit.stderr[name]
                row[f"{name}_stderr_robust"] = fit.stderr_robust[name]
            row.update(fit_percent=fit.fit_percent, zero_order_percent=fit.zero_order_percent,
                       fit_percent_train=fit.fit_percent_train,
                       zero_order_percent_train=fit.zero_order_percent_train,
                       rms_deg_s=fit.rms, rms_zero_order_deg_s=fit.rms_zero_order,
                       windows_fit=fit.windows_fit, windows_validation=fit.windows_validation,
                       converged=fit.converged)
            rows.append(row)
        return pd.DataFrame(rows).set_index("axis")

    def plot(self, path=None, *, duration_s: float = 1.0):
        """Measured vs predicted gyro on a held-out stretch; PNG at ``path`` if given.

        The stretch is the ``duration_s`` of the held-out part where the gyro moves most. Each
        window's prediction starts from the measured gyro (dots); the zero-order prediction is
        drawn dashed.

        Returns
        -------
        matplotlib.figure.Figure
        """
        import matplotlib

        if path is not None:
            matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        axes_fitted = list(self.axes)
        fig, panels = plt.subplots(len(axes_fitted), 1, figsize=(9, 2.4 * len(axes_fitted)),
                                   sharex=False, squeeze=False)
        for panel, axis in zip(panels[:, 0], axes_fitted):
            tr, fit = self._traces[axis], self.axes[axis]
            lo, hi = _busiest(tr, duration_s * self.log_rate_hz, self.horizon_samples)
            sel = slice(lo, hi + 1)
            panel.plot(tr.t[sel], tr.g[sel], color="k", lw=1, label="gyro")
            h = self.horizon_samples
            first = True
            for k0 in tr.starts[(tr.starts >= lo) & (tr.starts + h <= hi)]:
                seg = slice(k0, k0 + h + 1)
                yy = np.r_[tr.g[k0], tr.y[k0 + 1:k0 + h + 1]]
                panel.plot(tr.t[seg], yy, color="C0", lw=1.2,
                           label=f"model, {h}-step ahead" if first else None)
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
    """The held-out stretch of ``length`` samples with the largest gyro variance."""
    n = max(int(length), 2 * h)
    if tr.starts.size == 0:
        return 0, min(n, tr.t.size - 1)
    first, last = int(tr.starts[0]), int(tr.starts[-1] + h)
    if last - first <= n:
        return first, last
    best, where = -1.0, first
    step = max(h, n // 4)
    for lo in range(first, last - n + 1, step):
        v = float(np.var(tr.g[lo:lo + n]))
        if v > best:
            best, where = v, lo
    return where, where + n


def _json(value: float):
    return None if not math.isfinite(value) else value


# --------------------------------------------------------------------------------------------
# The fit
# --------------------------------------------------------------------------------------------

def fit_rate_loop(rec: Recording, *, axes: Sequence[str] = AXES, fit_fraction: float = 0.6,
                  horizon_s: float = 0.05, max_delay_s: float = 0.03, damping: bool = False,
                  bias: bool = True, layout: str | None = None, min_command: float = 0.05,
                  edge_s: float = 0.5, max_iter: int = 50) -> RateFitResult:
    """Fit gain, motor lag and delay of each rate axis to a flight log.

    Parameters
    ----------
    rec : Recording
        Uniformly sampled flight log with the gyro ``p, q, r`` [deg/s] of the axes fitted and the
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
    layout : str, optional
        Motor numbering; default the sidecar's ``[vehicle].layout``.
    min_command, edge_s : float
        Flying-part detection, see :func:`flying_spans` (``join_s`` = 1 s).
    max_iter : int
        Levenberg-Marquardt iterations per axis.

    Returns
    -------
    RateFitResult

    Raises
    ------
    InputError
        Missing gyro or motor columns, no layout, irregular sampling, no flying part, too little
        flight for both parts, or bad settings.
    NumericalError
        The fitted model's predictions are not finite.
    """
    t_start = time.perf_counter()
    axes = tuple(axes)
    unknown = [a for a in axes if a not in AXES]
    if unknown or not axes or len(set(axes)) != len(axes):
        raise InputError(f"axes must be distinct names from {list(AXES)}, got {list(axes)}",
                         field="axes")
    if not 0.0 < fit_fraction < 1.0:
        raise InputError(f"fit_fraction must satisfy 0 < fit_fraction < 1, got {fit_fraction}",
                         field="fit_fraction")
    if not (math.isfinite(horizon_s) and horizon_s > 0):
        raise InputError(f"horizon_s must be a positive number of seconds, got {horizon_s}",
                         field="horizon_s")
    if not (math.isfinite(max_delay_s) and max_delay_s >= 0):
        raise InputError(f"max_delay_s must be >= 0 s, got {max_delay_s}", field="max_delay_s")
    where = _where(rec)
    lay = _layout(rec, layout)
    _require(rec, [GYRO_COLUMNS[a] for a in axes], "the rate fit (gyro)")
    commands = axis_commands(rec, layout=lay.name)
    t = rec.t
    if t.size < 3:
        raise InputError(f"the rate fit needs a flight log, found {t.size} sample(s)",
                         path=where, field="t")
    steps = np.diff(t)
    dt = float(np.median(steps))
    if not dt > 0 or np.any(steps <= 0):
        raise InputError("time must increase strictly", path=where, field="t")
    irregular = np.abs(steps - dt) > 0.1 * dt
    if np.count_nonzero(irregular & (steps < _GAP * dt)) > 0.01 * steps.size:
        raise InputError(f"the rate fit needs uniform sampling; {np.count_nonzero(irregular)} of "
                         f"{steps.size} steps differ from the median {1e3 * dt:.4g} ms by more "
                         "than 10 % (resample the recording first)", path=where, field="t")
    h = max(1, int(round(horizon_s / dt)))
    spans = flying_spans(rec, min_command=min_command, edge_s=edge_s, layout=lay.name)
    spans = [(i0, i1) for i0, i1 in spans if i1 - i0 > h]
    if not spans:
        cmd = rec.data[[f"cmd_{i}" for i in range(1, lay.n_motors + 1)]].to_numpy(dtype=float)
        peak = float(np.nanmax(cmd.mean(axis=1))) if cmd.size else float("nan")
        raise InputError(f"no flying part: expected motors active (mean command above "
                         f"{min_command}) for more than {2 * edge_s + horizon_s:.3g} s, the "
                         f"highest mean command is {peak:.3g}", path=where,
                         field=",".join(f"cmd_{i}" for i in range(1, lay.n_motors + 1)))
    fit_starts, val_starts, split_index = _windows(spans, h, fit_fraction)
    if fit_starts.size < 3 or val_starts.size < 1:
        raise InputError(f"too little flight: {fit_starts.size} window(s) of {h} samples to fit "
                         f"and {val_starts.size} to validate (need 3 and 1); flying for "
                         f"{sum(i1 - i0 for i0, i1 in spans) * dt:.3g} s", path=where, field="t")

    # the crop: from a warm-up before the first span to the end of the last one
    n_buf = int(math.floor(max_delay_s / dt)) + 2
    lo = max(0, spans[0][0] - int(round(0.3 / dt)))
    hi = spans[-1][1]
    n = hi - lo - 1
    problem = _Problem.get(n, n_buf)
    reset = np.zeros(n)
    w_fit, w_val = np.zeros(n), np.zeros(n)
    for starts, weight in ((fit_starts, w_fit), (val_starts, w_val)):
        for k0 in starts - lo:
            reset[k0] = 1.0
            weight[k0:k0 + h] = 1.0
    bounds = {"b": (-np.inf, np.inf), "tau": (max(dt, 0.002), _TAU_MAX), "d": (0.0, max_delay_s),
              "a": _A_BOUNDS, "c": (-np.inf, np.inf)}
    free = ("b", "tau", "d") + (("a",) if damping else ()) + (("c",) if bias else ())
    fits, traces = {}, {}
    for axis in axes:
        g_full = rec.data[GYRO_COLUMNS[axis]].to_numpy(dtype=float)
        u_full = commands[axis]
        bad = ~np.isfinite(g_full[lo:hi]) | ~np.isfinite(u_full[lo:hi])
        if bad.any():
            raise InputError(f"{np.count_nonzero(bad)} non-finite value(s) in the flying part of "
                             f"{GYRO_COLUMNS[axis]} or the motor commands", path=where,
                             field=GYRO_COLUMNS[axis])
        fits[axis], traces[axis] = _fit_axis(
            axis, problem, g_full[lo:hi], _history(u_full, lo, hi - 1, n_buf), u_full[lo],
            reset, w_fit, w_val, dt, h, bounds, free, t[lo:hi], val_starts - lo, max_iter)
    return RateFitResult(
        axes=fits, source=where, layout=lay.name, log_rate_hz=1.0 / dt, horizon_s=h * dt,
        horizon_samples=h, fit_fraction=float(fit_fraction),
        flying_s=[(float(t[i0]), float(t[i1 - 1])) for i0, i1 in spans],
        split_s=float(t[min(split_index, t.size - 1)]),
        wall_time_s=time.perf_counter() - t_start, _traces=traces)


def _windows(spans, h: int, fit_fraction: float):
    """Window start indices of the fit and held-out parts, and the first held-out sample."""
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
    """``U[j, k] = u[lo + k - j]`` for ``k < hi - lo`` (before sample 0: ``u[0]``)."""
    k = np.arange(lo, hi)[None, :] - np.arange(n_buf)[:, None]
    return u[np.clip(k, 0, None)]


def _start(g, u_hist, reset, weight, dt, h, bounds, use_bias):
    """Linear least-squares start for (b, c) on a (tau, d) grid, with a = 0 and Euler steps."""
    starts = np.flatnonzero(reset * (weight > 0))
    if starts.size == 0:
        return None
    offsets = np.arange(1, h + 1)
    target = (g[starts[:, None] + offsets[None, :]] - g[starts][:, None]).ravel()
    best = None
    for tau in _TAU_GRID:
        tau = float(np.clip(tau, *bounds["tau"]))
        e = math.exp(-dt / tau)
        for d in _DELAY_GRID:
            d = float(np.clip(d, *bounds["d"]))
            s = d / dt
            j = int(math.floor(s))
            f = s - j
            ud = (1 - f) * u_hist[j] + (f * u_hist[j + 1] if f > 0 else 0.0)
            m = lfilter([1 - e], [1, -e], ud, zi=[e * ud[0]])[0]
            csum = np.cumsum(np.r_[0.0, m]) * dt                 # integral of m up to sample k
            xb = (csum[starts[:, None] + offsets[None, :]] - csum[starts][:, None]).ravel()
            cols = [xb] + ([np.tile(offsets * dt, starts.size)] if use_bias else [])
            x = np.column_stack(cols)
            coef, *_ = np.linalg.lstsq(x, target, rcond=None)
            sse = float(np.sum((x @ coef - target) ** 2))
            if best is None or sse < best[0]:
                best = (sse, float(coef[0]), tau, d, float(coef[1]) if use_bias else 0.0)
    return best


def _fit_axis(axis, problem, g, u_hist, u0, reset, w_fit, w_val, dt, h, bounds, free, t,
              val_starts, max_iter):
    start = _start(g, u_hist, reset, w_fit, dt, h, bounds, "c" in free)
    _, b0, tau0, d0, c0 = start
    if b0 == 0.0:
        b0 = 1.0
    nominal = {"b": b0, "tau": tau0, "d": d0, "a": 0.0, "c": c0 if "c" in free else 0.0}
    scale = np.array([abs(b0), _TAU_SCALE, _D_SCALE, _A_SCALE,
                      max(abs(c0), 0.01 * abs(b0), 1.0)])
    theta_all = np.array([nominal[n] for n in PARAMETERS]) / scale
    idx = [PARAMETERS.index(n) for n in free]
    lo = np.array([bounds[n][0] for n in free]) / scale[idx]
    hi = np.array([bounds[n][1] for n in free]) / scale[idx]
    x0 = np.array([g[0], u0])
    g_row = g[None, :]

    def rj(theta_free):
        theta = theta_all.copy()
        theta[idx] = theta_free
        r, jac = problem.residual_jacobian(theta, scale, x0, u_hist, g_row, reset, w_fit, dt)
        return np.asarray(r).ravel(), np.asarray(jac)[:, idx]

    theta_free, r, jac, info = _levenberg_marquardt(rj, theta_all[idx], lo, hi, max_iter)
    theta = theta_all.copy()
    theta[idx] = theta_free
    y = np.asarray(problem.predict(theta, scale, x0, u_hist, g_row, reset, w_fit, dt)).ravel()
    if not np.all(np.isfinite(y)):
        raise NumericalError(f"{axis}: the fitted rate model diverged (non-finite predictions)")
    values = {n: float(theta[k] * scale[k]) for k, n in enumerate(PARAMETERS)}

    # standard errors in physical units
    jac_phys = jac / scale[idx][None, :]
    used = np.flatnonzero(w_fit > 0)
    n_res, k = used.size, len(idx)
    jtj_inv = np.linalg.pinv(jac_phys.T @ jac_phys)
    s2 = float(r @ r) / max(n_res - k, 1)
    se_white = np.sqrt(np.maximum(np.diag(jtj_inv) * s2, 0.0))
    window_id = np.cumsum(reset)[used]
    scores = r[used, None] * jac_phys[used]
    meat = np.zeros((k, k))
    clusters = np.unique(window_id)
    for wid in clusters:
        sc = scores[window_id == wid].sum(axis=0)
        meat += np.outer(sc, sc)
    nc = clusters.size
    cov_rob = jtj_inv @ meat @ jtj_inv * (nc / max(nc - 1, 1)) * (n_res - 1) / max(n_res - k, 1)
    se_rob = np.sqrt(np.maximum(np.diag(cov_rob), 0.0))
    stderr = {n: float("nan") for n in PARAMETERS}
    stderr_rob = dict(stderr)
    for j, name in enumerate(free):
        stderr[name] = float(se_white[j])
        stderr_rob[name] = float(se_rob[j])

    # predictions and fit percentages
    pred = np.full(g.size, np.nan)
    pred[1:] = y
    zero = np.full(g.size, np.nan)
    for k0 in np.flatnonzero(reset):
        zero[k0 + 1:k0 + h + 1] = g[k0]
    fit_val, zero_val, rms, rms_zero = _scores(g, pred, zero, w_val)
    fit_train, zero_train, _, _ = _scores(g, pred, zero, w_fit)

    warnings = []
    for name in ("tau", "d"):
        lo_b, hi_b = bounds[name]
        v = values[name]
        if name in free and (v - lo_b < 1e-6 * max(1.0, abs(lo_b)) and lo_b > 0
                             or hi_b - v < 1e-6 * max(hi_b, 1e-3)):
            warnings.append(f"{name} = {v:.4g} s is at its bound [{lo_b:.4g}, {hi_b:.4g}] s: "
                            "not determined by these data")
    if values["b"] <= 0:
        if axis == "yaw":
            warnings.append("b <= 0: the rotors spin opposite to the layout's directions "
                            "(props out / Betaflight yaw_motors_reversed?)")
        else:
            warnings.append("b <= 0: a positive command does not accelerate the axis positive; "
                            "check the layout and the motor order")
    if not fit_val > zero_val:
        warnings.append(f"the model ({fit_val:.1f} %) does not beat the zero-order prediction "
                        f"({zero_val:.1f} %) on the held-out part")
    if not info["converged"]:
        warnings.append(f"solver did not converge: {info['message']}")
    fit = AxisRateFit(axis=axis, values=values, stderr=stderr, stderr_robust=stderr_rob,
                      free=tuple(free), fit_percent=fit_val, zero_order_percent=zero_val,
                      fit_percent_train=fit_train, zero_order_percent_train=zero_train,
                      rms=rms, rms_zero_order=rms_zero, windows_fit=int((reset * w_fit).sum()),
                      windows_validation=int((reset * w_val).sum()),
                      converged=bool(info["converged"]), iterations=int(info["iterations"]),
                      warnings=tuple(warnings))
    return fit, _Trace(t=t, g=g, y=pred, zero=zero, starts=np.asarray(val_starts, dtype=int))


def _scores(g, pred, zero, weight):
    """Fit percentages of the model and zero-order predictions and their RMS errors."""
    k = np.flatnonzero(weight > 0) + 1               # predicted samples
    y = g[k]
    spread = float(np.linalg.norm(y - y.mean()))
    err, err0 = float(np.linalg.norm(y - pred[k])), float(np.linalg.norm(y - zero[k]))
    if spread == 0.0:
        return float("nan"), float("nan"), err / math.sqrt(k.size), err0 / math.sqrt(k.size)
    return (100.0 * (1.0 - err / spread), 100.0 * (1.0 - err0 / spread),
            err / math.sqrt(k.size), err0 / math.sqrt(k.size))


def _levenberg_marquardt(rj, x0, lo, hi, max_iter: int, tol: float = 1e-10):
    """Bounded Levenberg-Marquardt (Marquardt's diagonal scaling, projected steps).

    Returns ``x, r, J, info`` with ``info = {"iterations", "converged", "message"}``.
    """
    x = np.clip(np.asarray(x0, dtype=float), lo, hi)
    r, jac = rj(x)
    cost = 0.5 * float(r @ r)
    lam = 1e-3
    info = {"iterations": 0, "converged": False, "message": f"stopped after {max_iter} iterations"}
    for it in range(1, max_iter + 1):
        info["iterations"] = it
        jtj = jac.T @ jac
        grad = jac.T @ r
        diag = np.maximum(np.diag(jtj), 1e-12 * max(float(np.max(np.diag(jtj))), 1e-300))
        while True:
            step = np.linalg.solve(jtj + lam * np.diag(diag), -grad)
            x_new = np.clip(x + step, lo, hi)
            r_new, jac_new = rj(x_new)
            cost_new = 0.5 * float(r_new @ r_new)
            if np.isfinite(cost_new) and cost_new <= cost:
                break
            lam *= 10.0
            if lam > 1e12:
                info["converged"] = True
                info["message"] = "converged: no step lowers the cost"
                return x, r, jac, info
        decrease = cost - cost_new
        moved = float(np.max(np.abs(x_new - x)))
        x, r, jac, cost = x_new, r_new, jac_new, cost_new
        lam = max(lam / 10.0, 1e-9)
        if decrease <= tol * max(cost, 1e-300) or moved < 1e-9:
            info["converged"] = True
            info["message"] = "converged: cost and step stalled"
            break
    return x, r, jac, info
