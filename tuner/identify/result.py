"""The result of a stand fit (closed or open loop): summary, table, plot, fitted vehicle file."""

from __future__ import annotations

import json
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from quadtune.model import NumericalError

from quadtune.data.atomic import save_figure, write_text
from quadtune.identify.parameters import INERTIA_ENTRIES, base_inertia_entries

__all__ = ["FitTrace", "FitResult"]


@dataclass(frozen=True, kw_only=True)
class FitTrace:
    """Recorded and modelled signals of one recording, for the plot.

    Attributes
    ----------
    t : numpy.ndarray (N,)
        Time [s].
    recorded, nominal, fitted : numpy.ndarray (channels, N)
        Angles [rad] (and thrusts [N]) recorded, of the nominal and of the fitted model.
    fit_mask : numpy.ndarray (N,) of bool
        Samples used for fitting (the others were held out).
    """

    t: np.ndarray
    recorded: np.ndarray
    nominal: np.ndarray
    fitted: np.ndarray
    fit_mask: np.ndarray


@dataclass(kw_only=True)
class FitResult:
    """What a fit found, with its uncertainty.

    Attributes
    ----------
    names : list of str
        Free parameters.
    mode : str
        ``"closed_loop"`` or ``"open_loop"``.
    values_, nominal_, stderr_ : dict of str -> float
        Fitted value, nominal value and standard error (physical units: kg m^2, m, s, N, -).
    ci95_ : dict of str -> (float, float)
        95 % intervals.
    correlation_ : numpy.ndarray
        Correlations of the free parameters.
    params_ : list of PhysicalParams
        Fitted parameters per recording (with its payload).
    residual_rms_ : dict
        Per channel RMS of the fit part [deg, N], before and after.
    validation_ : dict
        RMS angle error [deg] on the held-out part, nominal and fitted.
    warnings_ : list of str
        Identifiability and convergence warnings.
    status_ : dict
        Solver status: converged, iterations, message, wall time [s], costs (JSON-ready).
    recordings : list
        Paths of the recordings (None for recordings made in memory).
    runs_ : list of StandRun
        The recordings as the model saw them.
    traces_ : list of FitTrace
        Signals for :meth:`plot`.
    """

    names: list
    mode: str
    values_: dict
    nominal_: dict
    stderr_: dict
    ci95_: dict
    correlation_: np.ndarray
    params_: list
    residual_rms_: dict
    validation_: dict
    warnings_: list
    status_: dict
    recordings: list = field(default_factory=list)
    runs_: list = field(default_factory=list, repr=False)
    traces_: list = field(default_factory=list, repr=False)

    @property
    def converged(self) -> bool:
        """Whether the solver converged."""
        return bool(self.status_.get("converged"))

    @property
    def message(self) -> str:
        """The solver's reason for stopping."""
        return str(self.status_.get("message", ""))

    def to_dict(self) -> dict:
        """JSON-ready summary."""
        return {
            "mode": self.mode, "free": list(self.names),
            "parameters": {n: {"value": self.values_[n], "nominal": self.nominal_[n],
                               "stderr": self.stderr_[n], "ci95": list(self.ci95_[n])}
                           for n in self.names},
            "correlation": np.asarray(self.correlation_).tolist(),
            "residual_rms": self.residual_rms_, "validation": self.validation_,
            "warnings": list(self.warnings_), "solver": self.status_,
            "recordings": [str(r) for r in self.recordings],
        }

    def to_pandas(self):
        """Table of the free parameters: value, nominal, stderr, ci95_low, ci95_high."""
        import pandas as pd

        return pd.DataFrame([{"parameter": n, "value": self.values_[n], "nominal": self.nominal_[n],
                              "stderr": self.stderr_[n], "ci95_low": self.ci95_[n][0],
                              "ci95_high": self.ci95_[n][1]} for n in self.names]).set_index("parameter")

    def plot(self, path=None):
        """Fitted vs recorded angles (and thrust) of the first recording; PNG if ``path``."""
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        tr = self.traces_[0]
        t, rec, nom, fit_y, mask = tr.t, tr.recorded, tr.nominal, tr.fitted, tr.fit_mask
        rows = 4 if rec.shape[0] == 7 else 3
        fig, axes = plt.subplots(rows, 1, figsize=(9, 2.3 * rows), sharex=True)
        for i, name in enumerate(("roll", "pitch", "yaw")):
            ax = axes[i]
            ax.plot(t, np.degrees(rec[i]), color="k", lw=1, label="recorded")
            ax.plot(t, np.degrees(nom[i]), color="C3", lw=1, ls="--", label="nominal model")
            ax.plot(t, np.degrees(fit_y[i]), color="C0", lw=1, label="fitted model")
            ax.set_ylabel(f"{name} [deg]")
        if rows == 4:
            axes[3].plot(t, rec[3], color="k", lw=1, label="recorded M1")
            axes[3].plot(t, fit_y[3], color="C0", lw=1, label="fitted M1")
            axes[3].set_ylabel("thrust [N]")
        if not mask.all():
            for ax in axes:
                ax.axvspan(t[~mask][0], t[-1], color="0.9", zorder=0)
        axes[0].legend(fontsize=8, loc="best")
        axes[-1].set_xlabel("time [s] (grey: validation part)")
        fig.suptitle(f"identification ({self.mode}): {', '.join(self.names)}")
        return save_figure(fig, path)

    def vehicle_toml(self) -> str:
        """The fitted vehicle as a vehicle TOML file (the nominal file with the fitted values)."""
        import tomli_w

        run = self.runs_[0]
        vehicle = run.vehicle
        if vehicle.path is not None:
            data = tomllib.loads(Path(vehicle.path).read_text(encoding="utf-8"))
        else:
            raise NumericalError("the fitted vehicle needs the nominal vehicle's file")
        v = self.values_
        if set(self.names) & {"ixx", "iyy", "izz", "inertia_scale"}:
            base = base_inertia_entries(run)
            scale = v.get("inertia_scale", 1.0)
            inertia = {"model": "direct"}
            for k in INERTIA_ENTRIES:
                inertia[f"{k}_kg_m2"] = float(v.get(k, base[k] * scale) if k in ("ixx", "iyy", "izz")
                                              else base[k] * scale)
            inertia["cg_m"] = [float(c) for c in vehicle.mass_properties.cg]
            data["inertia"] = inertia
            data.setdefault("masses", {})["total_kg"] = float(vehicle.mass)
        motor = data.setdefault("motor", {})
        for name, key in (("c_m", "c_m_m"), ("tau_motor", "time_constant_s"), ("delay", "delay_s")):
            if name in v:
                motor[key] = float(v[name])
        data["fit"] = {"source": "quadtune fit", "mode": self.mode, "free": list(self.names),
                       "recordings": [str(r) for r in self.recordings]}
        return tomli_w.dumps(data)

    def save(self, out_dir) -> dict:
        """Write ``fitted_vehicle.toml``, ``fit.json`` and ``fit.png`` into ``out_dir``."""
        out = Path(out_dir)
        paths = {"vehicle": write_text(out / "fitted_vehicle.toml", self.vehicle_toml()),
                 "summary": write_text(out / "fit.json", json.dumps(self.to_dict(), indent=2))}
        self.plot(out / "fit.png")
        paths["plot"] = out / "fit.png"
        return paths
