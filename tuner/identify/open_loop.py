"""Open-loop fit: recorded thrusts drive the rigid body, in windows with their own initial states.

A double integrator driven by noisy measured thrust drifts over a long recording, so the
recording is cut into windows (default 1 s); each window starts from its own unknown attitude
and rates, estimated together with the physical parameters. The windows are independent
clusters of the window-robust (sandwich) covariance, floored by the white-noise one.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import casadi as ca
import numpy as np

from quadtune.model import PARAM_NAMES, InputError, NumericalError, Plant
from quadtune.model.cache import StructureCache

from quadtune.identify import defaults as D
from quadtune.identify.lsq import bread, gauss_newton, sandwich, white_covariance
from quadtune.identify.parameters import (Directions, check_samples, directions, stand_runs,
                                         with_fixed)
from quadtune.identify.result import FitResult, FitTrace
from quadtune.identify.summary import identifiability_warning, summarise
from quadtune.stand.run import StandRun

__all__ = ["fit_open_loop"]

_Z_SCALE = np.array(D.OPEN_LOOP_STATE_SCALE)  # rad, rad/s


class _WindowProblem:
    """Angles of ``n_windows`` windows of ``window`` samples and their Jacobian (built once)."""

    _cache: StructureCache = StructureCache("open-loop fit windows")

    @classmethod
    def get(cls, options, window, n_windows, n_free) -> "_WindowProblem":
        return cls._cache.get((options, window, n_windows, n_free),
                              lambda: cls(options, window, n_windows, n_free))

    def __init__(self, options, window, n_windows, n_free):
        plant = Plant(options)
        x0 = ca.MX.sym("x0", 12)
        thrust = ca.MX.sym("thrust", 4, window - 1)
        p = ca.MX.sym("p", len(PARAM_NAMES))
        xs = plant.replay_step.mapaccum(window - 1)(x0, thrust, p)
        one = ca.Function("window", [x0, thrust, p], [ca.horzcat(x0[6:9], xs[6:9, :])])
        many = one.map(n_windows)
        theta = ca.MX.sym("theta", n_free)
        theta_nom = ca.MX.sym("theta_nom", n_free)
        z = ca.MX.sym("z", 6, n_windows)
        p_nom = ca.MX.sym("p_nom", len(PARAM_NAMES))
        dmat = ca.MX.sym("D", len(PARAM_NAMES), n_free)
        thrust_all = ca.MX.sym("thrust_all", 4, (window - 1) * n_windows)
        meas = ca.MX.sym("meas", 3, window * n_windows)
        weight = ca.MX.sym("weight", 1, 1)
        pp = p_nom + ca.mtimes(dmat, theta - theta_nom)
        zs = z * ca.DM(_Z_SCALE)
        x0s = ca.vertcat(ca.MX.zeros(6, n_windows), zs)
        y = many(x0s, thrust_all, ca.repmat(pp, 1, n_windows))
        r = ca.vec(weight * (y - meas))
        w = ca.vertcat(theta, ca.vec(z))
        ins = [w, theta_nom, p_nom, dmat, thrust_all, meas, weight]
        self.rj = ca.Function("open_loop_rj", ins, [r, ca.jacobian(r, w)])
        self.y = ca.Function("open_loop_y", ins, [y])
        self.n_free = n_free


@dataclass(frozen=True, kw_only=True)
class _Block:
    """One recording's windows of the fit part."""

    run: StandRun
    problem: _WindowProblem
    windows: list              # (start, stop) sample ranges
    window: int                # samples per window
    dirs: Directions
    thrust: np.ndarray         # (4, (window - 1) * n_windows) [N]
    meas: np.ndarray           # (3, window * n_windows) [rad]
    z0: np.ndarray             # (6, n_windows) scaled start states
    n_fit: int                 # samples of the fit part

    def angles(self, w, weight):
        """Modelled angles [rad] for ``w = [theta, vec(z)]``."""
        return np.asarray(self.problem.y(w, self.dirs.nominal, self.run.params.to_vector(),
                                         self.dirs.matrix, self.thrust, self.meas, weight))


def _windows(n_samples, window):
    n_windows = n_samples // window
    return [(k * window, (k + 1) * window) for k in range(n_windows)]


def _initial_z(angles, t, i0):
    rates = (angles[i0 + 1] - angles[i0]) / (t[i0 + 1] - t[i0])
    return np.concatenate([angles[i0], rates]) / _Z_SCALE


def _block(run: StandRun, names, window_s, validation_fraction) -> _Block:
    run.recording.require([f"thrust_{i}" for i in range(1, 5)] + ["roll", "pitch", "yaw"],
                          purpose="an open-loop fit")
    window = max(D.OPEN_LOOP_MIN_WINDOW, int(round(window_s / run.options.dt)))
    n_fit = run.n - int(round(validation_fraction * run.n))
    wins = _windows(n_fit, window)
    if not wins:
        raise InputError(f"recording shorter than one {window_s} s window",
                         path=run.recording.path, field="t")
    return _Block(run=run, problem=_WindowProblem.get(run.options, window, len(wins), len(names)),
                  windows=wins, window=window, dirs=directions(run, names),
                  thrust=np.hstack([run.thrust[a:b - 1].T for a, b in wins]),
                  meas=np.hstack([run.angles[a:b].T for a, b in wins]),
                  z0=np.column_stack([_initial_z(run.angles, run.t, a) for a, _ in wins]),
                  n_fit=n_fit)


def fit_open_loop(recordings, vehicle=None, free=D.OPEN_LOOP_FREE, *,
                  window_s: float = D.OPEN_LOOP_WINDOW_S,
                  validation_fraction: float = D.VALIDATION_FRACTION,
                  sigma_deg: float = D.SIGMA_DEG, rotational: str = D.ROTATIONAL,
                  max_iter: int = D.MAX_ITER, fixed=None) -> FitResult:
    """Fit rigid-body parameters from recorded thrusts and angles (see module docstring).

    Parameters
    ----------
    recordings : StandRun, Recording, path, or a sequence of them
        With ``thrust_1..4`` [N] and ``roll, pitch, yaw`` [deg] (see
        :func:`quadtune.identify.fit.fit`).
    vehicle : Vehicle, optional
        Nominal vehicle (default: the sidecar's).
    free : sequence of str
        Among ``ixx, iyy, izz, inertia_scale, c_m`` (the motors are not in this model; from
        thrust and yaw alone only ``C_M / I_zz`` is identifiable).
    window_s : float
        Window length [s].
    validation_fraction : float
        Final fraction of each recording held out and used to validate the fit.
    sigma_deg : float
        Residual scale of the angles [deg].
    rotational : str
        Form of the rotational dynamics.
    max_iter : int
        Most Gauss-Newton iterations.
    fixed : dict, optional
        Values [SI] replacing nominal ones of parameters that are not free.

    Returns
    -------
    FitResult
        ``mode = "open_loop"``; validation: windowed prediction error on the held-out part, each
        window started from the recorded angle and finite-difference rate.
    """
    names = list(free)
    bad = [n for n in names if n not in D.OPEN_LOOP_RIGID]
    if bad:
        raise InputError(f"the open-loop fit identifies {sorted(D.OPEN_LOOP_RIGID)}, not {bad}",
                         field="free")
    t_start = time.perf_counter()
    runs = [with_fixed(run, dict(fixed or {}))
            for run in stand_runs(recordings, vehicle, rotational=rotational)]
    check_samples(runs)
    blocks = [_block(run, names, window_s, validation_fraction) for run in runs]
    weight = 1.0 / np.radians(sigma_deg)
    nf = len(names)
    first = blocks[0].dirs
    sizes = [b.z0.size for b in blocks]
    w0 = np.concatenate([first.nominal] + [b.z0.ravel(order="F") for b in blocks])
    lo = np.concatenate([first.lower] + [np.full(s, -np.inf) for s in sizes])
    hi = np.concatenate([first.upper] + [np.full(s, np.inf) for s in sizes])

    def split(w):
        out, k = [], nf
        for s in sizes:
            out.append(w[k:k + s])
            k += s
        return w[:nf], out

    def rj(w):
        theta, zs = split(w)
        rs, js = [], []
        total = w.size
        k = nf
        for b, z in zip(blocks, zs):
            r, jac = b.problem.rj(np.concatenate([theta, z]), b.dirs.nominal,
                                  b.run.params.to_vector(), b.dirs.matrix, b.thrust, b.meas,
                                  weight)
            jac = np.asarray(ca.DM(jac))
            full = np.zeros((jac.shape[0], total))
            full[:, :nf] = jac[:, :nf]
            full[:, k:k + z.size] = jac[:, nf:]
            k += z.size
            rs.append(np.asarray(r).ravel())
            js.append(full)
        return np.concatenate(rs), np.vstack(js)

    sol = gauss_newton(rj, w0, lo, hi, max_iter=max_iter)
    w, r, jac = sol.x, sol.residuals, sol.jacobian
    if not np.all(np.isfinite(r)):
        raise NumericalError("the open-loop fit diverged (non-finite residuals)")
    theta = w[:nf]
    # covariance of theta with the window states profiled out; windows are independent blocks
    inverse = bread(jac)
    k_all = w.size
    meat = np.zeros((k_all, k_all))
    row = 0
    for b in blocks:
        per_window = 3 * b.window
        for _ in b.windows:
            g = jac[row:row + per_window].T @ r[row:row + per_window]
            meat += np.outer(g, g)
            row += per_window
    n_blocks = sum(len(b.windows) for b in blocks)
    cov_hac = sandwich(inverse, meat) * n_blocks / max(n_blocks - 1, 1)
    cov_white = white_covariance(jac, r, r.size, inverse=inverse)
    cov = cov_hac[:nf, :nf]
    se = np.sqrt(np.maximum(np.diag(cov), np.diag(cov_white[:nf, :nf])))
    warnings_ = []
    cond, warning = identifiability_warning(jac[:, :nf], names, name_involved=False)
    if warning:
        warnings_.append(warning)
    summary = summarise(first, sol, theta, se, cov)
    warnings_ += summary.warnings

    params, traces, before, after, valid = [], [], [], [], []
    _, zs = split(w)
    for b, z in zip(blocks, zs):
        run = b.run
        params.append(b.dirs.params(run, theta))
        y_fit = b.angles(np.concatenate([theta, z]), weight)
        y_nom = b.angles(np.concatenate([b.dirs.nominal, z]), weight)
        t = np.concatenate([run.t[a:e] for a, e in b.windows])
        traces.append(FitTrace(t=t, recorded=b.meas, nominal=y_nom, fitted=y_fit,
                               fit_mask=np.ones(t.size, bool)))
        before.append({"angle_deg": float(np.degrees(np.sqrt(np.mean((y_nom - b.meas) ** 2))))})
        after.append({"angle_deg": float(np.degrees(np.sqrt(np.mean((y_fit - b.meas) ** 2))))})
        valid.append(_validate(b, theta))
    status = dict(sol.status(), wall_time_s=time.perf_counter() - t_start, condition_number=cond)
    return FitResult(names=names, mode="open_loop", values_=summary.values,
                     nominal_=summary.nominal, stderr_=summary.stderr, ci95_=summary.ci95,
                     correlation_=summary.correlation, params_=params,
                     residual_rms_={"before": before, "after": after},
                     validation_={"fraction": validation_fraction,
                                  "per_recording": [v for v in valid if v]},
                     warnings_=warnings_, status_=status,
                     recordings=[run.recording.path for run in runs], runs_=runs,
                     traces_=traces)


def _validate(b: _Block, theta):
    """Windowed prediction error [deg] on the held-out part (nominal and fitted)."""
    run = b.run
    start = b.n_fit
    wins = [(a + start, e + start) for a, e in _windows(run.n - start, b.window)]
    if not wins:
        return None
    prob = _WindowProblem.get(run.options, b.window, len(wins), len(theta))
    thrust = np.hstack([run.thrust[a:e - 1].T for a, e in wins])
    meas = np.hstack([run.angles[a:e].T for a, e in wins])
    z0 = np.column_stack([_initial_z(run.angles, run.t, a) for a, _ in wins]).ravel(order="F")
    out = {}
    for label, th in (("nominal_deg", b.dirs.nominal), ("fitted_deg", theta)):
        y = np.asarray(prob.y(np.concatenate([th, z0]), b.dirs.nominal, run.params.to_vector(),
                              b.dirs.matrix, thrust, meas, 1.0))
        out[label] = float(np.degrees(np.sqrt(np.mean((y - meas) ** 2))))
    return out
