"""Open-loop fit: recorded thrusts drive the rigid body, in windows with their own initial states.

A double integrator driven by noisy measured thrust drifts over a long recording, so the
recording is cut into windows (default 1 s); each window starts from its own unknown attitude
and rates, estimated together with the physical parameters.
"""

from __future__ import annotations

import time

import casadi as ca
import numpy as np

from quadtune.model import PARAM_NAMES, InputError, NumericalError, PhysicalParams, Plant

from quadtune.identify.fit import (FitResult, _directions, _gauss_newton, _nominal_theta, _summarise,
                  _with_fixed)
from quadtune.data.recording import Recording
from quadtune.stand.run import stand_run

__all__ = ["fit_open_loop"]

_RIGID = {"ixx", "iyy", "izz", "inertia_scale", "c_m"}
_Z_SCALE = np.array([0.05, 0.05, 0.05, 0.2, 0.2, 0.2])  # rad, rad/s


class _WindowProblem:
    _cache: dict = {}

    @classmethod
    def get(cls, options, window, n_windows, n_free):
        key = (options, window, n_windows, n_free)
        if key not in cls._cache:
            cls._cache[key] = cls(options, window, n_windows, n_free)
        return cls._cache[key]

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


def _windows(n_samples, window):
    n_windows = n_samples // window
    return [(k * window, (k + 1) * window) for k in range(n_windows)]


def _initial_z(angles, t, i0):
    rates = (angles[i0 + 1] - angles[i0]) / (t[i0 + 1] - t[i0])
    return np.concatenate([angles[i0], rates]) / _Z_SCALE


def fit_open_loop(recordings, vehicle=None, free=("ixx", "iyy", "izz"), *, window_s: float = 1.0,
                  validation_fraction: float = 0.25, sigma_deg: float = 0.1,
                  rotational: str = "paper", max_iter: int = 40, fixed=None) -> FitResult:
    """Fit rigid-body parameters from recorded thrusts and angles (see module docstring).

    Parameters
    ----------
    recordings : Recording or sequence of Recording
        With ``thrust_1..4`` [N] and ``roll, pitch, yaw`` [deg].
    free : sequence of str
        Among ``ixx, iyy, izz, inertia_scale, c_m`` (the motors are not in this model; from
        thrust and yaw alone only ``C_M / I_zz`` is identifiable).
    window_s : float
        Window length [s].

    Returns
    -------
    FitResult
        ``mode = "open_loop"``; validation: windowed prediction error on the held-out part, each
        window started from the recorded angle and finite-difference rate.
    """
    if isinstance(recordings, Recording):
        recordings = [recordings]
    names = list(free)
    bad = [n for n in names if n not in _RIGID]
    if bad:
        raise InputError(f"the open-loop fit identifies {sorted(_RIGID)}, not {bad}", field="--free")
    t_start = time.perf_counter()
    runs = [_with_fixed(stand_run(rec, vehicle, rotational=rotational), dict(fixed or {}))
            for rec in recordings]
    blocks = []
    for run in runs:
        run.recording.require([f"thrust_{i}" for i in range(1, 5)] + ["roll", "pitch", "yaw"],
                              purpose="an open-loop fit")
        window = max(3, int(round(window_s / run.options.dt)))
        n_fit = run.n - int(round(validation_fraction * run.n))
        wins = _windows(n_fit, window)
        if not wins:
            raise InputError(f"recording shorter than one {window_s} s window",
                             path=run.recording.path, field="t")
        d, scales, lo, hi = _directions(run, names)
        theta0 = _nominal_theta(run, names, d, scales)
        prob = _WindowProblem.get(run.options, window, len(wins), len(names))
        thrust = np.hstack([run.thrust[a:b - 1].T for a, b in wins])
        meas = np.hstack([run.angles[a:b].T for a, b in wins])
        z0 = np.column_stack([_initial_z(run.angles, run.t, a) for a, _ in wins])
        blocks.append(dict(run=run, prob=prob, wins=wins, window=window, d=d, scales=scales,
                           lo=lo, hi=hi, theta0=theta0, thrust=thrust, meas=meas, z0=z0,
                           n_fit=n_fit))
    weight = 1.0 / np.radians(sigma_deg)
    nf = len(names)
    sizes = [b["z0"].size for b in blocks]
    w0 = np.concatenate([blocks[0]["theta0"]] + [b["z0"].ravel(order="F") for b in blocks])
    lo = np.concatenate([blocks[0]["lo"]] + [np.full(s, -np.inf) for s in sizes])
    hi = np.concatenate([blocks[0]["hi"]] + [np.full(s, np.inf) for s in sizes])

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
            r, jac = b["prob"].rj(np.concatenate([theta, z]), b["theta0"], b["run"].params.to_vector(),
                                  b["d"], b["thrust"], b["meas"], weight)
            jac = np.asarray(ca.DM(jac))
            full = np.zeros((jac.shape[0], total))
            full[:, :nf] = jac[:, :nf]
            full[:, k:k + z.size] = jac[:, nf:]
            k += z.size
            rs.append(np.asarray(r).ravel())
            js.append(full)
        return np.concatenate(rs), np.vstack(js)

    w, r, jac, info = _gauss_newton(rj, w0, lo, hi, max_iter=max_iter)
    if not np.all(np.isfinite(r)):
        raise NumericalError("the open-loop fit diverged (non-finite residuals)")
    theta = w[:nf]
    # covariance of theta with the window states profiled out; windows are independent blocks
    jtj_inv = np.linalg.pinv(jac.T @ jac)
    k_all = w.size
    meat = np.zeros((k_all, k_all))
    row = 0
    for b in blocks:
        per_window = 3 * b["window"]
        for _ in b["wins"]:
            g = jac[row:row + per_window].T @ r[row:row + per_window]
            meat += np.outer(g, g)
            row += per_window
    n_blocks = sum(len(b["wins"]) for b in blocks)
    cov_hac = jtj_inv @ meat @ jtj_inv * n_blocks / max(n_blocks - 1, 1)
    cov_white = jtj_inv * float(r @ r) / max(r.size - k_all, 1)
    cov = cov_hac[:nf, :nf]
    se = np.sqrt(np.maximum(np.diag(cov), np.diag(cov_white[:nf, :nf])))
    scales = blocks[0]["scales"]
    theta0 = blocks[0]["theta0"]
    warnings_ = []
    cols = jac[:, :nf] / np.maximum(np.linalg.norm(jac[:, :nf], axis=0), 1e-300)
    sv = np.linalg.svd(cols, compute_uv=False)
    cond = float(sv[0] / max(sv[-1], 1e-300))
    if cond > 1e6:
        warnings_.append(f"not identifiable from these data: {', '.join(names)} "
                         f"(condition number {cond:.2g})")
    values, nominal, stderr, ci, corr = _summarise(names, theta, theta0, scales, se, cov,
                                                    lo[:nf], hi[:nf], info, warnings_)

    params, traces, before, after, valid = [], [], [], [], []
    _, zs = split(w)
    for b, z in zip(blocks, zs):
        run = b["run"]
        p_fit = run.params.to_vector() + b["d"] @ (theta - b["theta0"])
        params.append(PhysicalParams.from_vector(p_fit))
        y_fit = np.asarray(b["prob"].y(np.concatenate([theta, z]), b["theta0"], run.params.to_vector(),
                                       b["d"], b["thrust"], b["meas"], weight))
        y_nom = np.asarray(b["prob"].y(np.concatenate([b["theta0"], z]), b["theta0"],
                                       run.params.to_vector(), b["d"], b["thrust"], b["meas"], weight))
        t = np.concatenate([run.t[a:e] for a, e in b["wins"]])
        mask = np.ones(t.size, bool)
        traces.append((t, b["meas"], y_nom, y_fit, mask))
        before.append({"angle_deg": float(np.degrees(np.sqrt(np.mean((y_nom - b["meas"]) ** 2))))})
        after.append({"angle_deg": float(np.degrees(np.sqrt(np.mean((y_fit - b["meas"]) ** 2))))})
        valid.append(_validate(run, b, theta, p_fit))
    status = dict(info, wall_time_s=time.perf_counter() - t_start, condition_number=cond)
    return FitResult(names, "open_loop", values, nominal, stderr, ci, corr, params,
                     {"before": before, "after": after},
                     {"fraction": validation_fraction, "per_recording": [v for v in valid if v]},
                     warnings_, status, [rec.path for rec in recordings], runs, traces)


def _validate(run, b, theta, p_fit):
    """Windowed prediction error [deg] on the held-out part (nominal and fitted)."""
    window = b["window"]
    start = b["n_fit"]
    wins = [(a + start, e + start) for a, e in _windows(run.n - start, window)]
    if not wins:
        return None
    prob = _WindowProblem.get(run.options, window, len(wins), len(theta))
    thrust = np.hstack([run.thrust[a:e - 1].T for a, e in wins])
    meas = np.hstack([run.angles[a:e].T for a, e in wins])
    z0 = np.column_stack([_initial_z(run.angles, run.t, a) for a, _ in wins]).ravel(order="F")
    out = {}
    for label, th in (("nominal_deg", b["theta0"]), ("fitted_deg", theta)):
        y = np.asarray(prob.y(np.concatenate([th, z0]), b["theta0"], run.params.to_vector(), b["d"],
                              thrust, meas, 1.0))
        out[label] = float(np.degrees(np.sqrt(np.mean((y - meas) ** 2))))
    return out
