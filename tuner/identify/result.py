"""The result of a stand fit (closed or open loop): summary, table, plot, fitted vehicle file."""

from __future__ import annotations

import tomllib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

import math

import pandas as pd

from quadtune.model import OUTPUT_NAMES, ClosedLoop, InputError, NumericalError, PhysicalParams

from quadtune.data.atomic import save_figure, write_text
from quadtune.data.table import Recording
from quadtune.data.jsonio import write_json
from quadtune.identify import defaults as D
from quadtune.identify.parameters import (INERTIA_ENTRIES, base_inertia_entries, directions,
                                          stand_runs, with_fixed)
from quadtune.stand.run import StandRun

__all__ = ["FitTrace", "FitResult", "start_state"]

# modelled outputs in a recording's columns and units: name -> (output, factor from SI)
_RECORDING_UNITS = {**{a: (a, math.degrees(1.0)) for a in ("roll", "pitch", "yaw")},
                    **{r: (r, math.degrees(1.0)) for r in ("p", "q", "r")},
                    **{f"thrust_{i}": (f"thrust_{i}", 1.0) for i in range(1, 5)},
                    **{f"cmd_{i}": (f"cmd_{i}", 1.0) for i in range(1, 5)}}


def start_state(loop: ClosedLoop, run: StandRun, params: PhysicalParams) -> np.ndarray:
    """The closed loop's state at the start of a recording on the stand.

    Parameters
    ----------
    loop : ClosedLoop
        The model of the run's options.
    run : StandRun
        The recording; it starts at rest, at its first recorded angles [rad] and, when it has
        thrusts, at the mean of its first :data:`~quadtune.identify.defaults.THRUST_START_SAMPLES`
        thrusts [N] (averaging out their noise).
    params : PhysicalParams
        The plant whose motor calibration sets the commands that hold those thrusts.

    Returns
    -------
    numpy.ndarray
        The state vector (:attr:`ClosedLoop.state_names`).
    """
    if run.angles is None:
        run.recording.require(["roll", "pitch", "yaw"], purpose="a closed-loop simulation")
    thrust = None if run.thrust is None else run.thrust[:D.THRUST_START_SAMPLES].mean(axis=0)
    x0 = loop.initial_state(params, thrust=thrust)
    x0[6:9] = run.angles[0]
    return x0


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
    fixed_ : dict of str -> float
        Parameters held at given values [SI] (the fit's ``fixed``), applied again by
        :meth:`simulate` to other recordings.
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
    fixed_: dict = field(default_factory=dict)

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
        """Fitted vs recorded angles (and thrust) of the first recording.

        Parameters
        ----------
        path : path-like, optional
            Write the figure there as PNG (and close it).

        Returns
        -------
        matplotlib.figure.Figure
        """
        from matplotlib.figure import Figure

        tr = self.traces_[0]
        t, rec, nom, fit_y, mask = tr.t, tr.recorded, tr.nominal, tr.fitted, tr.fit_mask
        rows = 4 if rec.shape[0] == 7 else 3
        fig = Figure(figsize=(9, 2.3 * rows))
        axes = fig.subplots(rows, 1, sharex=True)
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
                ax.axvspan(t[~mask][0], t[~mask][-1], color="0.9", zorder=0)
        axes[0].legend(fontsize=8, loc="best")
        axes[-1].set_xlabel("time [s] (grey: validation part)")
        fig.suptitle(f"identification ({self.mode}): {', '.join(self.names)}")
        return save_figure(fig, path)

    def params_for(self, recording, *, fitted: bool = True) -> tuple:
        """A recording as the fit's model sees it, and its plant with the fitted values.

        Parameters
        ----------
        recording : path, Recording or StandRun
            Interpreted with the fit's vehicle (its own payload, FC gains and settings from its
            sidecar).
        fitted : bool
            False: the nominal plant (the vehicle file, with the fit's ``fixed`` values).

        Returns
        -------
        (StandRun, PhysicalParams)
        """
        if not self.runs_:
            raise InputError("this FitResult holds no recordings (was it read from fit.json?), "
                             "so not the vehicle to simulate", field="recording")
        for k, run in enumerate(self.runs_):
            if recording is run or recording is run.recording:
                return run, (self.params_[k] if fitted else run.params)
        run = with_fixed(stand_runs(recording, self.runs_[0].vehicle)[0], self.fixed_)
        if not fitted:
            return run, run.params
        dirs = directions(run, self.names)
        theta = np.array([self.values_[n] / dirs.scales[j] for j, n in enumerate(self.names)])
        return run, dirs.params(run, theta)

    def simulate(self, recording, *, fitted: bool = True) -> Recording:
        """The model's response to a recording's setpoints, in the recording's columns and units.

        The closed loop (the recording's FC gains and settings) starts as the fit's does: at
        rest, at the first recorded angles and thrusts.

        Parameters
        ----------
        recording : path, Recording or StandRun
            Any recording of this vehicle with setpoints (``*_sp``) and FC gains in its sidecar,
            one of the fitted ones or a held-out one.
        fitted : bool
            True: the fitted model; False: the nominal one.

        Returns
        -------
        Recording
            Columns ``t`` [s], ``roll, pitch, yaw`` [deg], ``p, q, r`` [deg/s], ``thrust_1..4``
            [N] (as the stand measures them), ``cmd_1..4`` [0..1]; ``.plot()`` and
            ``.to_pandas()`` as for a recorded one.
        """
        run, params = self.params_for(recording, fitted=fitted)
        gains = run.require_gains("a closed-loop simulation")
        loop = ClosedLoop(run.options)
        out = loop.simulate(params, gains, run.fc, run.setpoints,
                            x0=start_state(loop, run, run.params))
        y = out["y"]
        columns = {"t": run.t}
        for column, (name, factor) in _RECORDING_UNITS.items():
            columns[column] = factor * y[:, OUTPUT_NAMES.index(name)]
        label = f"{run.recording.name} ({'fitted' if fitted else 'nominal'} model)"
        meta = {**run.recording.meta, "recording": {**(run.recording.meta.get("recording") or {}),
                                                    "name": label}}
        return Recording(pd.DataFrame(columns), meta, None)

    def predict(self, recording, *, fitted: bool = True) -> np.ndarray:
        """Modelled angles of a recording [deg], as recorded (estimator style: ``predict(X)``).

        Parameters
        ----------
        recording : path, Recording or StandRun
            As for :meth:`simulate`.
        fitted : bool
            True: the fitted model; False: the nominal one.

        Returns
        -------
        numpy.ndarray (N, 3)
            Roll, pitch, yaw [deg] at the recording's samples.
        """
        return self.simulate(recording, fitted=fitted).data[["roll", "pitch", "yaw"]].to_numpy()

    def validate(self, recordings) -> list:
        """RMS angle errors of the nominal and the fitted model on whole recordings [deg].

        Parameters
        ----------
        recordings : path, Recording, StandRun, or a sequence of them
            Recordings held out of the fit (of this vehicle, with setpoints and FC gains).

        Returns
        -------
        list of dict
            Per recording: ``recording`` (its name), ``nominal_deg``, ``fitted_deg``.
        """
        if isinstance(recordings, (str, Path, Recording, StandRun)):
            recordings = [recordings]
        out = []
        for item in recordings:
            run, _ = self.params_for(item, fitted=False)
            recorded = np.degrees(run.angles)
            err = {when: float(np.sqrt(np.mean((self.predict(run, fitted=when == "fitted")
                                                 - recorded) ** 2)))
                   for when in ("nominal", "fitted")}
            out.append({"recording": run.recording.name, "nominal_deg": err["nominal"],
                        "fitted_deg": err["fitted"]})
        return out

    def vehicle_toml(self) -> str:
        """The fitted vehicle as a vehicle TOML file: the nominal file with the fitted values and,
        in ``[fc]``, the FC gains and settings the recordings flew (not the vehicle file's); a
        file without recorded gains has no ``[fc.gains]`` and says so in ``[fit]``."""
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
                       "recordings": [str(r) for r in self.recordings],
                       "fc": self._recorded_fc(data)}
        return tomli_w.dumps(data)

    def _recorded_fc(self, data: dict) -> str:
        """Put the recorded FC gains and settings into ``data["fc"]``; say where they come from."""
        fc = dict(data.get("fc") or {})
        flown = [r for r in self.runs_ if r.gains is not None]
        if not flown:
            fc.pop("gains", None)
            data["fc"] = fc
            return "none: the recordings hold no FC gains, so this file holds none"
        run = flown[0]
        fc["gains"] = run.gains.to_dict()
        fc["loop_rate_hz"] = float(run.fc.loop_rate_hz)
        fc["rate_max_deg_s"] = [math.degrees(v) for v in run.fc.rate_max]
        fc["i_limit_nm"] = [float(v) for v in run.fc.i_limit]
        data["fc"] = fc
        same = all(np.allclose(r.gains.to_vector(), run.gains.to_vector()) for r in flown)
        return (f"gains and settings recorded with {run.recording.name}"
                + ("" if same else " (the first recording; the others flew other gains)"))

    def save(self, out_dir) -> dict:
        """Write ``fitted_vehicle.toml``, ``fit.json`` and ``fit.png`` into ``out_dir``.

        Parameters
        ----------
        out_dir : path-like
            The folder (created if needed).

        Returns
        -------
        dict
            ``vehicle``, ``summary``, ``plot``: the paths written.
        """
        out = Path(out_dir)
        paths = {"vehicle": write_text(out / "fitted_vehicle.toml", self.vehicle_toml()),
                 "summary": write_json(out / "fit.json", self.to_dict())}
        self.plot(out / "fit.png")
        paths["plot"] = out / "fit.png"
        return paths
