"""Identification: fit the model's physical parameters to stand recordings.

Two transcriptions, both single shooting over CasADi ``mapaccum`` rollouts with the data as
parameters of functions built once:

``"closed_loop"``
    The recorded setpoints drive the FC loop with the recorded gains; residuals are the
    recorded angles and (when present) thrusts. Identifies inertia, motor lag, delay, per-motor
    thrust gain/offset, the thrust filter.
``"open_loop"``
    The recorded thrusts drive the rigid body alone, in windows (default 1 s) that each start
    from their own unknown state, since a double integrator drifts on noisy thrusts.
    Identifies inertia and ``C_M / I_zz``.

Free parameters are scaled by their nominal values (``theta = value / nominal``) and solved by
a bounded Gauss-Newton method with Levenberg-Marquardt damping. Standard errors come from the
Gauss-Newton Jacobian with a heteroskedasticity- and autocorrelation-consistent (Newey-West)
covariance, since the residuals of a filtered, fed-back signal are strongly autocorrelated,
floored by the white-noise covariance, and for closed-loop fits scaled by the calibration
factor :data:`CLOSED_LOOP_SE_FACTOR` measured on emulated data.
"""

from __future__ import annotations

import json
import math
import time
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

import casadi as ca
import numpy as np
from scipy.optimize import lsq_linear

from quadtune.model import (OUTPUT_NAMES, PARAM_NAMES, ClosedLoop, InputError, ModelOptions,
                   NumericalError, PhysicalParams)

from quadtune.data.atomic import write_text
from quadtune.data.recording import Recording
from quadtune.stand.run import StandRun, stand_run

__all__ = ["FREE_PARAMETERS", "FitResult", "fit", "DEFAULT_FREE"]

FREE_PARAMETERS = ("ixx", "iyy", "izz", "inertia_scale", "c_m", "tau_motor", "delay",
                   "tema_alpha", "gain_1", "gain_2", "gain_3", "gain_4",
                   "offset_1", "offset_2", "offset_3", "offset_4")
"""Parameters a fit can free. ``ixx, iyy, izz`` and ``inertia_scale`` act on the vehicle
without payload (the payload's Steiner terms stay as computed)."""

DEFAULT_FREE = ("ixx", "iyy", "izz", "tau_motor", "delay")

CLOSED_LOOP_SE_FACTOR = 2.0
"""Calibration of the closed-loop standard errors. On emulated stand recordings (12 noise
seeds, ``benchmarks/fit_coverage.py``) the estimates scattered about 1.5-1.7 times more than the
Newey-West standard errors say (the noise enters the loop and its response is long-correlated);
the reported standard errors and intervals are this factor times the sandwich estimate."""

_TYPICAL = {"delay": 0.005, "offset_1": 0.1, "offset_2": 0.1, "offset_3": 0.1, "offset_4": 0.1}
_BOUNDS = {"delay": (0.0, None), "tema_alpha": (0.02, 1.0)}
_INERTIA = ("ixx", "iyy", "izz", "ixy", "ixz", "iyz")
_ANGLE_ROWS = [OUTPUT_NAMES.index(n) for n in ("roll", "pitch", "yaw")]
_THRUST_ROWS = [OUTPUT_NAMES.index(f"thrust_{i}") for i in range(1, 5)]


def _base_inertia_entries(run: StandRun) -> dict:
    i = run.vehicle.inertia
    return dict(zip(_INERTIA, (i[0, 0], i[1, 1], i[2, 2], i[0, 1], i[0, 2], i[1, 2])))


def _directions(run: StandRun, names) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """``p(theta) = p_nominal + D (theta - theta_nominal)``; returns D, scales and theta bounds."""
    names = list(names)
    unknown = [n for n in names if n not in FREE_PARAMETERS]
    if unknown:
        raise InputError(f"cannot free {unknown}; free parameters are {list(FREE_PARAMETERS)}",
                         field="--free")
    if "inertia_scale" in names and set(names) & {"ixx", "iyy", "izz"}:
        raise InputError("free either inertia_scale or ixx/iyy/izz, not both", field="--free")
    base = _base_inertia_entries(run)
    p = run.params.to_vector()
    d = np.zeros((len(PARAM_NAMES), len(names)))
    scales, lo, hi = np.ones(len(names)), np.zeros(len(names)), np.zeros(len(names))
    for j, name in enumerate(names):
        if name == "inertia_scale":
            for k in _INERTIA:
                d[PARAM_NAMES.index(k), j] = base[k]
            scales[j] = 1.0
        else:
            k = PARAM_NAMES.index(name)
            nominal = base[name] if name in base else p[k]
            scales[j] = nominal if abs(nominal) > 1e-12 else _TYPICAL.get(name, 1.0)
            d[k, j] = scales[j]
        b_lo, b_hi = _BOUNDS.get(name, (None, None))
        if name.startswith("offset_"):
            b_lo, b_hi = -2.0, 2.0
        lo[j] = 0.1 if b_lo is None else b_lo / scales[j]
        hi[j] = 10.0 if b_hi is None else b_hi / scales[j]
    return d, scales, lo, hi


def _nominal_theta(run: StandRun, names, d, scales) -> np.ndarray:
    """theta of the nominal parameters (1, except for parameters whose nominal is 0)."""
    p = run.params.to_vector()
    theta = np.ones(len(names))
    for j, name in enumerate(names):
        if name != "inertia_scale" and name not in _INERTIA:
            theta[j] = p[PARAM_NAMES.index(name)] / scales[j]
    return theta


class _ClosedLoopProblem:
    """Residuals and Jacobian of the closed-loop fit, by chunks of a fixed length.

    One chunk function (``chunk`` FC periods) is built, and compiled when a C compiler is
    there, once per model structure and number of free parameters; a recording of any length is
    evaluated chunk after chunk, carrying the state and its sensitivity to the parameters
    forward (a padded last chunk has zero weights). Building therefore costs the same for a 4 s
    and a 10 min recording, and the compiled code is reused across recordings and runs.
    """

    _cache: dict = {}
    CHUNK = 1000

    @classmethod
    def get(cls, n: int, options: ModelOptions, n_free: int):
        key = (options, n_free)
        if key not in cls._cache:
            cls._cache[key] = cls(options, n_free)
        return cls._cache[key]

    def __init__(self, options, n_free):
        from quadtune.model.compile import compiled

        self.loop = ClosedLoop(options)
        L = self.CHUNK
        f = self.loop.rollout(L)
        nx = self.loop.n_states
        theta = ca.MX.sym("theta", n_free)
        theta_nom = ca.MX.sym("theta_nom", n_free)
        x0 = ca.MX.sym("x0", nx)
        s0 = ca.MX.sym("S0", nx, n_free)
        sp = ca.MX.sym("sp", 4, L)
        p_nom = ca.MX.sym("p_nom", len(PARAM_NAMES))
        dmat = ca.MX.sym("D", len(PARAM_NAMES), n_free)
        gains = ca.MX.sym("gains", 18)
        fc = ca.MX.sym("fc", f.size1_in(4))
        meas = ca.MX.sym("meas", 7, L)
        weight = ca.MX.sym("weight", 7, L)
        p = p_nom + ca.mtimes(dmat, theta - theta_nom)
        xs, y = f(x0, sp, p, gains, fc)
        sel = ca.vertcat(y[_ANGLE_ROWS, :], y[_THRUST_ROWS, :])
        r = ca.vec(weight * (sel - meas))
        x_end = xs[:, -1]
        z = ca.vertcat(theta, x0)
        seed = ca.vertcat(ca.MX.eye(n_free), s0)
        jac = ca.jtimes(r, z, seed)
        s_end = ca.jtimes(x_end, z, seed)
        ins = [theta, theta_nom, x0, s0, sp, p_nom, dmat, gains, fc, meas, weight]
        names = ["theta", "theta_nom", "x0", "S0", "sp", "p_nom", "D", "gains", "fc", "meas",
                 "weight"]
        self.n_free = n_free
        self.chunk_rj = compiled(ca.Function(f"fit_chunk_{n_free}", ins, [r, jac, x_end, s_end, sel],
                                             names, ["r", "J", "x_end", "S_end", "y"]))

    def _chunks(self, args):
        """Split the per-sample data (sp, meas, weight) into padded chunks."""
        theta_nom, x0, sp, p_nom, dmat, gains, fc, meas, weight = args
        n = sp.shape[1]
        L = self.CHUNK
        for k0 in range(0, n, L):
            k1 = min(n, k0 + L)
            pad = L - (k1 - k0)
            def cut(a, fill_last=False):
                piece = a[:, k0:k1]
                if pad:
                    tail = np.repeat(piece[:, -1:], pad, axis=1) if fill_last else np.zeros((a.shape[0], pad))
                    piece = np.hstack([piece, tail])
                return piece
            yield k1 - k0, cut(sp, True), cut(meas), cut(weight)

    def jacobian(self, theta, *args):
        """Residuals (7 N) and their Jacobian (7 N x n_free) over the whole recording."""
        theta_nom, x0, _, p_nom, dmat, gains, fc, _, _ = args
        x = np.asarray(x0, float)
        sens = np.zeros((x.size, self.n_free))
        rs, js = [], []
        for used, sp, meas, weight in self._chunks(args):
            r, jac, x, sens, _ = self.chunk_rj(theta, theta_nom, x, sens, sp, p_nom, dmat, gains,
                                               fc, meas, weight)
            rs.append(np.asarray(r).ravel()[:7 * used])
            js.append(np.asarray(jac)[:7 * used])
            x, sens = np.asarray(x).ravel(), np.asarray(sens)
        return np.concatenate(rs), np.vstack(js)

    def outputs(self, theta, *args):
        """Modelled angles [rad] and thrusts [N], (7, N)."""
        theta_nom, x0, _, p_nom, dmat, gains, fc, _, _ = args
        x = np.asarray(x0, float)
        sens = np.zeros((x.size, self.n_free))
        ys = []
        for used, sp, meas, weight in self._chunks(args):
            _, _, x, sens, y = self.chunk_rj(theta, theta_nom, x, sens, sp, p_nom, dmat, gains,
                                             fc, meas, weight)
            ys.append(np.asarray(y)[:, :used])
            x, sens = np.asarray(x).ravel(), np.asarray(sens)
        return np.hstack(ys)


@dataclass
class _Data:
    run: StandRun
    args: list  # data arguments after theta
    problem: object
    n: int
    fit_mask: np.ndarray  # (N,) True where the sample is used for fitting
    channels: int


def _closed_loop_data(run: StandRun, names, d, theta_nom, sigma_deg, sigma_n, validation_fraction):
    gains = run.require_gains("a closed-loop fit")
    if run.angles is None:
        run.recording.require(["roll", "pitch", "yaw"], purpose="a closed-loop fit")
    n = run.n
    problem = _ClosedLoopProblem.get(n, run.options, len(names))
    meas = np.zeros((7, n))
    weight = np.zeros((7, n))
    meas[:3] = run.angles.T
    weight[:3] = 1.0 / math.radians(sigma_deg)
    x0_thrust = None
    if run.thrust is not None:
        meas[3:] = run.thrust.T
        weight[3:] = 1.0 / sigma_n
        x0_thrust = run.thrust[0]
    n_fit = n - int(round(validation_fraction * n))
    mask = np.zeros(n, bool)
    mask[:n_fit] = True
    if x0_thrust is not None:  # the stand starts at rest: average out the first samples' noise
        x0_thrust = run.thrust[:10].mean(axis=0)
    x0 = problem.loop.initial_state(run.params, thrust=x0_thrust)
    x0[6:9] = run.angles[0]
    args = [theta_nom, x0, run.setpoints.T, run.params.to_vector(), d, gains.to_vector(),
            run.fc.to_vector(), meas, weight * mask[None, :]]
    return _Data(run, args, problem, n, mask, 7 if run.thrust is not None else 3)


def _gauss_newton(rj, x0, lo, hi, max_iter=40, tol=1e-10):
    """Bounded Gauss-Newton with Levenberg-Marquardt damping; returns x, r, J, info."""
    x = np.clip(np.asarray(x0, float), lo, hi)
    r, jac = rj(x)
    cost = 0.5 * float(r @ r)
    lam = 1e-3
    info = {"iterations": 0, "converged": False, "message": "", "cost_start": cost}
    for it in range(1, max_iter + 1):
        info["iterations"] = it
        jtj_diag = np.maximum(np.einsum("ij,ij->j", jac, jac), 1e-12)
        while True:
            a = np.vstack([jac, np.diag(np.sqrt(lam * jtj_diag))])
            b = -np.concatenate([r, np.zeros(x.size)])
            step = lsq_linear(a, b, bounds=(lo - x, hi - x), method="bvls").x
            x_new = np.clip(x + step, lo, hi)
            r_new, jac_new = rj(x_new)
            cost_new = 0.5 * float(r_new @ r_new)
            if np.isfinite(cost_new) and cost_new <= cost:
                break
            lam *= 10
            if lam > 1e10:
                info["message"] = "no step lowers the cost"
                info["converged"] = bool(np.max(np.abs(step)) < 1e-8)
                info["cost_end"] = cost
                return x, r, jac, info
        decrease = cost - cost_new
        x, r, jac, cost = x_new, r_new, jac_new, cost_new
        lam = max(lam / 10, 1e-9)
        if decrease <= tol * max(cost, 1e-300) and np.max(np.abs(step)) < 1e-7 + 1e-5 * np.max(np.abs(x)):
            info["converged"] = True
            info["message"] = "converged: cost and step stalled"
            break
        if np.max(np.abs(step)) < 1e-9:
            info["converged"] = True
            info["message"] = "converged: step below 1e-9"
            break
    else:
        info["message"] = f"stopped after {max_iter} iterations"
    info["cost_end"] = cost
    return x, r, jac, info


def _newey_west(scores: np.ndarray, max_lag: int) -> np.ndarray:
    """Long-run covariance of per-sample score vectors (N, k), Bartlett weights."""
    s = scores.T @ scores
    for lag in range(1, max_lag + 1):
        w = 1.0 - lag / (max_lag + 1.0)
        g = scores[lag:].T @ scores[:-lag]
        s += w * (g + g.T)
    return s


def _correlation_length(series: np.ndarray, limit: int) -> int:
    """Lag after which every column's autocorrelation stays below 0.05 (capped at ``limit``)."""
    x = series - series.mean(axis=0)
    n = x.shape[0]
    size = 1 << int(math.ceil(math.log2(2 * n)))
    spec = np.fft.rfft(x, size, axis=0)
    acf = np.fft.irfft(np.abs(spec) ** 2, size, axis=0)[:n]
    acf = np.abs(acf / np.maximum(acf[0], 1e-300)).max(axis=1)
    above = np.nonzero(acf[:limit] >= 0.05)[0]
    return int(min(above[-1] + 1 if above.size else 1, limit))


@dataclass
class FitResult:
    """What a fit found, with its uncertainty.

    Attributes
    ----------
    names : list of str
        Free parameters.
    values_, nominal_, stderr_ : dict of str -> float
        Fitted value, nominal value and standard error (physical units: kg m^2, m, s, N, -).
    ci95_ : dict of str -> (float, float)
        95 % intervals.
    params_ : list of PhysicalParams
        Fitted parameters per recording (with its payload).
    residual_rms_ : dict
        Per channel RMS of the fit part [deg, N], before and after.
    validation_ : dict
        RMS angle error [deg] on the held-out part, nominal and fitted.
    warnings_ : list of str
        Identifiability and convergence warnings.
    status_ : dict
        Solver status: converged, iterations, message, wall time [s], costs.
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
    _runs: list = field(default_factory=list, repr=False)
    _traces: list = field(default_factory=list, repr=False)

    @property
    def converged(self) -> bool:
        """Whether the solver converged."""
        return bool(self.status_.get("converged"))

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

        from quadtune.data.atomic import save_figure

        t, rec, nom, fit_y, mask = self._traces[0]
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

        run = self._runs[0]
        vehicle = run.vehicle
        if vehicle.path is not None:
            data = tomllib.loads(Path(vehicle.path).read_text(encoding="utf-8"))
        else:
            raise NumericalError("the fitted vehicle needs the nominal vehicle's file")
        v = self.values_
        if set(self.names) & {"ixx", "iyy", "izz", "inertia_scale"}:
            base = _base_inertia_entries(run)
            scale = v.get("inertia_scale", 1.0)
            inertia = {"model": "direct"}
            for k in _INERTIA:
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


def _with_fixed(run: StandRun, fixed: dict) -> StandRun:
    """``run`` with some nominal values replaced (e.g. C_M measured on a thrust stand)."""
    if not fixed:
        return run
    from dataclasses import replace as dc_replace

    names = list(fixed)
    d, scales, _, _ = _directions(run, names)
    theta0 = _nominal_theta(run, names, d, scales)
    target = np.array([float(fixed[n]) for n in names]) / scales
    p = run.params.to_vector() + d @ (target - theta0)
    return dc_replace(run, params=PhysicalParams.from_vector(p))


def fit(recordings, vehicle=None, free=DEFAULT_FREE, *, mode: str = "closed_loop",
        validation_fraction: float = 0.25, sigma_deg: float = 0.1, sigma_n: float = 0.02,
        rotational: str = "paper", max_iter: int = 40, fixed: dict | None = None) -> FitResult:
    """Fit physical parameters to one or more recordings of one vehicle.

    Parameters
    ----------
    recordings : Recording or sequence of Recording
        Uniformly sampled at the FC loop rate; with ``roll, pitch, yaw`` and, for the closed-loop
        fit, setpoints (``*_sp``) and the FC gains in the sidecar.
    vehicle : Vehicle, optional
        Nominal vehicle (default: the sidecar's).
    free : sequence of str
        Parameters to fit (:data:`FREE_PARAMETERS`); shared by all recordings.
    mode : {"closed_loop", "open_loop"}
    validation_fraction : float
        Final fraction of each recording held out of the fit and used to validate it.
    sigma_deg, sigma_n : float
        Residual scales of angles [deg] and thrusts [N] (relative weights).
    rotational : str
        Form of the rotational dynamics.
    max_iter : int
    fixed : dict, optional
        Values [SI] that replace the nominal ones of parameters that are not free, e.g.
        ``{"c_m": 0.0145}`` from a thrust-stand measurement (inertia names: the vehicle
        without payload).

    Returns
    -------
    FitResult

    Raises
    ------
    InputError
        Missing columns or sidecar fields, unknown free parameters.
    """
    if mode == "open_loop":
        from quadtune.identify.open_loop import fit_open_loop

        return fit_open_loop(recordings, vehicle, free, validation_fraction=validation_fraction,
                             rotational=rotational, max_iter=max_iter, fixed=fixed)
    if mode != "closed_loop":
        raise InputError(f"expected mode 'closed_loop' or 'open_loop', got '{mode}'", field="mode")
    if isinstance(recordings, Recording):
        recordings = [recordings]
    if not recordings:
        raise InputError("no recordings to fit", field="recordings")
    if not 0 <= validation_fraction < 0.9:
        raise InputError(f"expected 0 <= validation_fraction < 0.9, got {validation_fraction}",
                         field="validation_fraction")
    names = list(free)
    if not names:
        raise InputError("nothing to fit: give at least one free parameter", field="--free")
    t_start = time.perf_counter()
    fixed = dict(fixed or {})
    clash = set(fixed) & set(names)
    if clash:
        raise InputError(f"{sorted(clash)} cannot be both free and fixed", field="--fix")
    runs = [_with_fixed(stand_run(rec, vehicle, rotational=rotational), fixed)
            for rec in recordings]
    dirs = [_directions(run, names) for run in runs]
    _, scales, lo, hi = dirs[0]
    theta0 = _nominal_theta(runs[0], names, dirs[0][0], scales)
    theta_start = theta0.copy()
    if "delay" in names:  # the delay interpolation has no slope exactly on a sample: start off it
        j = names.index("delay")
        dt = runs[0].options.dt
        if abs(theta0[j] * scales[j] / dt - round(theta0[j] * scales[j] / dt)) < 1e-9:
            theta_start[j] += 0.5 * dt / scales[j]
    data = [_closed_loop_data(run, names, d[0], theta0, sigma_deg, sigma_n, validation_fraction)
            for run, d in zip(runs, dirs)]

    def rj(theta):
        rs, js = [], []
        for dd in data:
            r, jac = dd.problem.jacobian(theta, *dd.args)
            rs.append(np.asarray(r).ravel())
            js.append(np.asarray(jac))
        return np.concatenate(rs), np.vstack(js)

    theta, r, jac, info = _gauss_newton(rj, theta_start, lo, hi, max_iter=max_iter)
    if not np.all(np.isfinite(r)):
        raise NumericalError("the fitted model diverged (non-finite residuals)")

    # uncertainty: sandwich covariance with autocorrelated residuals
    warnings_ = []
    jtj = jac.T @ jac
    u, sv, vt = np.linalg.svd(jac / np.maximum(np.linalg.norm(jac, axis=0), 1e-300), full_matrices=False)
    cond = sv[0] / max(sv[-1], 1e-300)
    if cond > 1e6:
        null = vt[-1]
        involved = [names[j] for j in np.argsort(-np.abs(null)) if abs(null[j]) > 0.3]
        warnings_.append(f"not identifiable from these data: {', '.join(involved)} "
                         f"(Jacobian condition number {cond:.2g}); fix one of them")
    cov = _covariance(data, r, jac, jtj)
    # white-noise covariance as a floor: a parameter the data barely see gets a wide interval
    n_used = int(sum(np.count_nonzero(dd.args[8]) for dd in data))
    cov_white = np.linalg.pinv(jtj) * float(r @ r) / max(n_used - len(names), 1)
    se_raw = np.sqrt(np.maximum(np.maximum(np.diag(cov), np.diag(cov_white)), 0))
    se = CLOSED_LOOP_SE_FACTOR * se_raw
    values, nominal, stderr, ci, corr = _summarise(names, theta, theta0, scales, se, cov, lo, hi,
                                                    info, warnings_)

    params, traces, rms_before, rms_after, valid = [], [], [], [], []
    for dd, (dmat, *_rest) in zip(data, dirs):
        p_fit = dd.run.params.to_vector() + dmat @ (theta - theta0)
        params.append(PhysicalParams.from_vector(p_fit))
        y_fit = np.asarray(dd.problem.outputs(theta, *dd.args))
        y_nom = np.asarray(dd.problem.outputs(theta0, *dd.args))
        meas = dd.args[7]
        traces.append((dd.run.t, meas[:dd.channels], y_nom[:dd.channels], y_fit[:dd.channels], dd.fit_mask))
        rms_before.append(_rms(y_nom, meas, dd.fit_mask, dd.channels))
        rms_after.append(_rms(y_fit, meas, dd.fit_mask, dd.channels))
        if (~dd.fit_mask).any():
            valid.append({"nominal_deg": _rms(y_nom, meas, ~dd.fit_mask, 3)["angle_deg"],
                          "fitted_deg": _rms(y_fit, meas, ~dd.fit_mask, 3)["angle_deg"]})
    status = dict(info, wall_time_s=time.perf_counter() - t_start, condition_number=float(cond),
                  se_factor=CLOSED_LOOP_SE_FACTOR,
                  stderr_uncalibrated={n: float(se_raw[j] * scales[j]) for j, n in enumerate(names)})
    return FitResult(names, "closed_loop", values, nominal, stderr, ci, corr, params,
                     {"before": rms_before, "after": rms_after},
                     {"fraction": validation_fraction, "per_recording": valid}, warnings_, status,
                     [rec.path for rec in recordings], runs, traces)


def _summarise(names, theta, theta0, scales, se, cov, lo, hi, info, warnings_):
    """Values, nominal values, standard errors and 95 % intervals in physical units, the
    correlation matrix; appends the warnings (wide intervals, bounds, convergence)."""
    values = {n: float(theta[j] * scales[j]) for j, n in enumerate(names)}
    nominal = {n: float(theta0[j] * scales[j]) for j, n in enumerate(names)}
    stderr = {n: float(se[j] * scales[j]) for j, n in enumerate(names)}
    ci = {n: (values[n] - 1.96 * stderr[n], values[n] + 1.96 * stderr[n]) for n in names}
    for n in names:
        if 1.96 * stderr[n] > abs(values[n]) and abs(values[n]) > 0:
            warnings_.append(f"{n}: the 95 % interval is wider than the value")
    at_bound = [n for j, n in enumerate(names)
                if min(theta[j] - lo[j], hi[j] - theta[j]) < 1e-6 * max(1.0, abs(theta[j]))]
    if at_bound:
        warnings_.append(f"at a bound, not determined by these data: {', '.join(at_bound)}")
    if not info["converged"]:
        warnings_.append(f"solver did not converge: {info['message']}")
    sd = np.sqrt(np.maximum(np.diag(cov), 1e-300))
    return values, nominal, stderr, ci, cov / np.outer(sd, sd)


def _rms(y, meas, mask, channels) -> dict:
    out = {"angle_deg": float(np.degrees(np.sqrt(np.mean((y[:3, mask] - meas[:3, mask]) ** 2))))}
    if channels == 7:
        out["thrust_n"] = float(np.sqrt(np.mean((y[3:7, mask] - meas[3:7, mask]) ** 2)))
    return out


def _covariance(data, r, jac, jtj) -> np.ndarray:
    """Newey-West sandwich covariance over all recordings' samples."""
    k = jac.shape[1]
    meat = np.zeros((k, k))
    dof_n, offset = 0, 0
    for dd in data:
        rows = dd.args[8].shape[0] * dd.n  # 7 channels x N, stacked column-major by ca.vec
        rr = r[offset:offset + rows].reshape(dd.n, -1)
        jj = jac[offset:offset + rows].reshape(dd.n, -1, k)
        offset += rows
        used = dd.fit_mask
        rr, jj = rr[used], jj[used]
        scores = np.einsum("tc,tck->tk", rr, jj)
        lag = _correlation_length(scores / np.maximum(scores.std(axis=0), 1e-300),
                                  max(1, rr.shape[0] // 4))
        meat += _newey_west(scores, lag)
        dof_n += rr.size
    bread = np.linalg.pinv(jtj)
    return bread @ meat @ bread * dof_n / max(dof_n - k, 1)
