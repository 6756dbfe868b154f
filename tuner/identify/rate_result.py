"""The result of a rate-loop fit: per axis parameters and scores, table, summary, plot."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from quadtune.data.atomic import atomic_path
from quadtune.identify.rate_model import PARAMETERS, UNITS

__all__ = ["AxisRateFit", "RateTrace", "RateFitResult"]

@dataclass(frozen=True, kw_only=True)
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
        Gauss-Newton iterations (:func:`quadtune.identify.lsq.gauss_newton`).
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

    @classmethod
    def from_dict(cls, d: dict) -> "AxisRateFit":
        """The fit of one axis as :meth:`to_dict` stored it (None read back as NaN)."""
        par = d["parameters"]
        return cls(axis=d["axis"], values={n: float(par[n]["value"]) for n in PARAMETERS},
                   stderr={n: _float(par[n]["stderr"]) for n in PARAMETERS},
                   stderr_robust={n: _float(par[n]["stderr_robust"]) for n in PARAMETERS},
                   correlation={a: {b: float(v) for b, v in row.items()}
                                for a, row in d["correlation"].items()},
                   free=tuple(d["free"]), fit_percent=_float(d["fit_percent"]),
                   zero_order_percent=_float(d["zero_order_percent"]),
                   fit_percent_train=_float(d["fit_percent_train"]),
                   zero_order_percent_train=_float(d["zero_order_percent_train"]),
                   rms=_float(d["rms_deg_s"]), rms_zero_order=_float(d["rms_zero_order_deg_s"]),
                   windows_fit=int(d["windows_fit"]),
                   windows_validation=int(d["windows_validation"]),
                   converged=bool(d["converged"]), iterations=int(d["iterations"]),
                   warnings=tuple(d["warnings"]))


@dataclass(frozen=True, kw_only=True)
class RateTrace:
    """Arrays kept for plotting one axis (crop coordinates)."""

    t: np.ndarray              # (L,) [s]
    g: np.ndarray              # (L,) measured [deg/s]
    y: np.ndarray              # (L,) model prediction (NaN where not predicted) [deg/s]
    starts: np.ndarray         # window start indices (held-out part)


@dataclass(frozen=True, kw_only=True)
class RateFitResult:
    """What :func:`quadtune.identify.rate_loop.fit_rate_loop` found, per axis.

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
    traces : dict of str -> RateTrace
        Measured and predicted gyro per axis, for :meth:`plot`.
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
    traces: dict = field(default_factory=dict, repr=False)

    def __getitem__(self, axis: str) -> AxisRateFit:
        return self.axes[axis]

    def flying(self, t) -> np.ndarray:
        """Which samples of the times ``t`` [s] lie in a flying span (:attr:`flying_s`)."""
        t = np.asarray(t, dtype=float)
        inside = np.zeros(t.size, dtype=bool)
        for t0, t1 in self.flying_s:
            inside |= (t >= t0) & (t <= t1)
        return inside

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

    @classmethod
    def from_dict(cls, d: dict) -> "RateFitResult":
        """The fit as :meth:`to_dict` stored it (``rate_fit.json``), without the plot's traces.

        Raises
        ------
        KeyError, TypeError, ValueError
            ``d`` is not such a record.
        """
        return cls(axes={axis: AxisRateFit.from_dict(a) for axis, a in d["axes"].items()},
                   source=d["source"], layout=d["layout"], log_rate_hz=float(d["log_rate_hz"]),
                   resampled=bool(d["resampled"]), horizon_s=float(d["horizon_s"]),
                   horizon_samples=int(d["horizon_samples"]),
                   fit_fraction=float(d["fit_fraction"]),
                   flying_s=[tuple(map(float, s)) for s in d["flying_s"]],
                   split_s=float(d["split_s"]), settings=dict(d["settings"]),
                   wall_time_s=float(d["wall_time_s"]))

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
        from matplotlib.figure import Figure

        names = list(self.axes)
        fig = Figure(figsize=(9, 2.4 * len(names)))
        panels = fig.subplots(len(names), 1, squeeze=False)
        h = self.horizon_samples
        for panel, axis in zip(panels[:, 0], names):
            tr, fit = self.traces[axis], self.axes[axis]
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
        return fig


def _busiest(tr: RateTrace, length: float, h: int) -> tuple[int, int]:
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


def _float(value) -> float:
    return math.nan if value is None else float(value)

