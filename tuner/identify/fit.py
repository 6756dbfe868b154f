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
    Identifies inertia and ``C_M / I_zz`` (:mod:`quadtune.identify.open_loop`).

Free parameters are scaled by their nominal values (``theta = value / nominal``,
:mod:`quadtune.identify.parameters`) and solved by the bounded Gauss-Newton method with
Levenberg-Marquardt damping of :mod:`quadtune.identify.lsq`. Standard errors come from the
Gauss-Newton Jacobian with a heteroskedasticity- and autocorrelation-consistent (Newey-West)
covariance, since the residuals of a filtered, fed-back signal are strongly autocorrelated,
floored by the white-noise covariance, and for closed-loop fits scaled by the calibration
factor :data:`CLOSED_LOOP_SE_FACTOR` measured on emulated data.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import casadi as ca
import numpy as np

from quadtune.model import (OUTPUT_NAMES, PARAM_NAMES, ClosedLoop, InputError, ModelOptions,
                            NumericalError)
from quadtune.model.cache import StructureCache

from quadtune.identify import defaults as D
from quadtune.identify.defaults import CLOSED_LOOP_SE_FACTOR, DEFAULT_FREE, FREE_PARAMETERS
from quadtune.identify.lsq import (LsqResult, bread, correlation_length, gauss_newton,
                                   newey_west, sandwich, white_covariance)
from quadtune.identify.parameters import (Directions, check_samples, directions, stand_runs,
                                         with_fixed)
from quadtune.identify.result import FitResult, FitTrace, start_state
from quadtune.identify.summary import identifiability_warning, rms, summarise
from quadtune.stand.run import StandRun

__all__ = ["FREE_PARAMETERS", "DEFAULT_FREE", "CLOSED_LOOP_SE_FACTOR", "CORRELATION_WARNING",
           "EXCITATION_SPAN_DEG", "FitResult", "fit", "check_fixed", "check_free", "start_theta",
           "correlation_warnings", "fit_outputs", "FitData", "ClosedLoopProblem",
           "closed_loop_data"]

CORRELATION_WARNING = 0.9
"""|correlation| of two estimates above which the fit warns: their data barely tell them apart."""

EXCITATION_SPAN_DEG = 1.0
"""A held-out block whose setpoints move less than this [deg] tests settling only, not the
dynamics (a step of the Fig. 16 sequence is 5-15 deg)."""

_ANGLE_ROWS = [OUTPUT_NAMES.index(n) for n in ("roll", "pitch", "yaw")]
_THRUST_ROWS = [OUTPUT_NAMES.index(f"thrust_{i}") for i in range(1, 5)]


def fit_outputs(y):
    """The rows of the closed loop's outputs ``y`` (:data:`~quadtune.model.OUTPUT_NAMES`, one
    column per step) that a closed-loop fit compares with the recording: roll, pitch, yaw
    [rad], then thrust_1..4 [N] (the rows of ``FitData.meas``)."""
    return ca.vertcat(y[_ANGLE_ROWS, :], y[_THRUST_ROWS, :])


@dataclass(frozen=True, kw_only=True)
class FitData:
    """One recording's inputs of the closed-loop chunk function (after ``theta``)."""

    run: StandRun
    theta_nom: np.ndarray      # (k,) nominal theta
    x0: np.ndarray             # initial state of the closed loop
    setpoints: np.ndarray      # (4, N) roll, pitch, yaw [rad], throttle [N]
    p_nom: np.ndarray          # nominal parameter vector
    dmat: np.ndarray           # parameter directions D
    gains: np.ndarray          # FC gain vector
    fc: np.ndarray             # FC configuration vector
    meas: np.ndarray           # (7, N) recorded angles [rad] and thrusts [N]
    weight: np.ndarray         # (7, N) residual weights, zero on held-out samples
    fit_mask: np.ndarray       # (N,) True where the sample is used for fitting
    channels: int              # 7 with thrusts, else 3

    @property
    def n(self) -> int:
        """Number of samples."""
        return self.setpoints.shape[1]


class ClosedLoopProblem:
    """Residuals and Jacobian of the closed-loop fit, by chunks of a fixed length.

    One chunk function (``chunk`` FC periods) is built, and compiled when a C compiler is
    there, once per model structure and number of free parameters; a recording of any length is
    evaluated chunk after chunk, carrying the state and its sensitivity to the parameters
    forward (a padded last chunk has zero weights). Building therefore costs the same for a 4 s
    and a 10 min recording, and the compiled code is reused across recordings and runs.
    """

    CHUNK = D.CHUNK
    _cache: StructureCache = StructureCache("closed-loop fit chunk")

    @classmethod
    def get(cls, options: ModelOptions, n_free: int) -> "ClosedLoopProblem":
        return cls._cache.get((options, n_free), lambda: cls(options, n_free))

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
        sel = fit_outputs(y)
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

    def chunks(self, data: FitData):
        """Split the per-sample data (sp, meas, weight) into padded chunks."""
        n = data.n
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
            yield k1 - k0, cut(data.setpoints, True), cut(data.meas), cut(data.weight)

    def sweep(self, theta, data: FitData):
        """Chunk by chunk: ``(used, x_start, r, J, y)`` of each chunk (``x_start``: the state at
        its start; ``r``, ``J``, ``y`` padded to the chunk length)."""
        x = np.asarray(data.x0, float)
        sens = np.zeros((x.size, self.n_free))
        for used, sp, meas, weight in self.chunks(data):
            x_start = x
            r, jac, x, sens, y = self.chunk_rj(theta, data.theta_nom, x, sens, sp, data.p_nom,
                                               data.dmat, data.gains, data.fc, meas, weight)
            yield used, x_start, r, jac, y
            x, sens = np.asarray(x).ravel(), np.asarray(sens)

    def jacobian(self, theta, data: FitData):
        """Residuals (7 N) and their Jacobian (7 N x n_free) over the whole recording."""
        rs, js = [], []
        for used, _, r, jac, _ in self.sweep(theta, data):
            rs.append(np.asarray(r).ravel()[:7 * used])
            js.append(np.asarray(jac)[:7 * used])
        return np.concatenate(rs), np.vstack(js)

    def outputs(self, theta, data: FitData):
        """Modelled angles [rad] and thrusts [N], (7, N)."""
        return np.hstack([np.asarray(y)[:, :used] for used, _, _, _, y in self.sweep(theta, data)])


def closed_loop_data(run: StandRun, dirs: Directions, theta_nom, sigma_deg, sigma_n,
                      validation_fraction) -> tuple[ClosedLoopProblem, FitData]:
    gains = run.require_gains("a closed-loop fit")
    if run.angles is None:
        run.recording.require(["roll", "pitch", "yaw"], purpose="a closed-loop fit")
    n = run.n
    problem = ClosedLoopProblem.get(run.options, len(dirs.names))
    meas = np.zeros((7, n))
    weight = np.zeros((7, n))
    meas[:3] = run.angles.T
    weight[:3] = 1.0 / math.radians(sigma_deg)
    if run.thrust is not None:
        meas[3:] = run.thrust.T
        weight[3:] = 1.0 / sigma_n
    mask = _fit_mask(run, validation_fraction)
    x0 = start_state(problem.loop, run, run.params)
    data = FitData(run=run, theta_nom=theta_nom, x0=x0, setpoints=run.setpoints.T,
                 p_nom=run.params.to_vector(), dmat=dirs.matrix, gains=gains.to_vector(),
                 fc=run.fc.to_vector(), meas=meas, weight=weight * mask[None, :], fit_mask=mask,
                 channels=7 if run.thrust is not None else 3)
    return problem, data


def fit(recordings, vehicle=None, free=DEFAULT_FREE, *, mode: str = "closed_loop",
        validation_fraction: float = D.VALIDATION_FRACTION, sigma_deg: float = D.SIGMA_DEG,
        sigma_n: float = D.SIGMA_N, rotational: str = D.ROTATIONAL, max_iter: int = D.MAX_ITER,
        fixed: dict | None = None, validate=None) -> FitResult:
    """Fit physical parameters to one or more recordings of one vehicle.

    Parameters
    ----------
    recordings : StandRun, Recording, path, or a sequence of them
        Uniformly sampled at the FC loop rate; with ``roll, pitch, yaw`` and, for the closed-loop
        fit, setpoints (``*_sp``) and the FC gains in the sidecar. A
        :class:`~quadtune.stand.run.StandRun` (a recording already interpreted by
        :func:`~quadtune.stand.run.stand_run`) is used as it is: ``vehicle`` and ``rotational``
        apply to recordings and paths only.
    vehicle : Vehicle, optional
        Nominal vehicle (default: the sidecar's).
    free : sequence of str
        Parameters to fit (:data:`FREE_PARAMETERS`); shared by all recordings.
    mode : {"closed_loop", "open_loop"}
    validation_fraction : float
        Fraction of each recording held out of the fit and used to validate it (0..0.9): its
        end, or, where the setpoints do not move there, the block of that length that moves
        most (after the first quarter).
        ``validation_["per_recording"]`` names each recording, the held-out block [s] and
        whether its setpoints move there (``excited``); a block without excitation tests
        settling only and is flagged in ``warnings_``.
    sigma_deg, sigma_n : float
        Residual scales of angles [deg] and thrusts [N] (relative weights).
    rotational : str
        Form of the rotational dynamics.
    max_iter : int
        Most Gauss-Newton iterations.
    fixed : dict, optional
        Values [SI] that replace the nominal ones of parameters that are not free, e.g.
        ``{"c_m": 0.0145}`` from a thrust-stand measurement (inertia names: the vehicle
        without payload).
    validate : path, Recording, StandRun, or a sequence of them, optional
        Whole recordings held out of the fit: the fitted and the nominal model are simulated on
        each (:meth:`FitResult.validate`), and the RMS errors land in
        ``validation_["held_out_recordings"]``. They do not change the estimates.

    Returns
    -------
    FitResult

    Raises
    ------
    InputError
        Missing columns or sidecar fields, unknown free parameters.
    NumericalError
        The fitted model diverged.
    """
    if mode not in ("closed_loop", "open_loop"):
        raise InputError(f"expected mode 'closed_loop' or 'open_loop', got '{mode}'", field="mode")
    check_fixed(fixed, check_free(free))
    if mode == "open_loop":
        from quadtune.identify.open_loop import fit_open_loop

        result = fit_open_loop(recordings, vehicle, free, validation_fraction=validation_fraction,
                               rotational=rotational, max_iter=max_iter, fixed=fixed)
        result.warnings_ += correlation_warnings(result.names, result.correlation_)
        if validate is not None:
            result.validation_["held_out_recordings"] = result.validate(validate)
        return result
    if not 0 <= validation_fraction < D.VALIDATION_FRACTION_MAX:
        raise InputError(f"expected 0 <= validation_fraction < {D.VALIDATION_FRACTION_MAX}, "
                         f"got {validation_fraction}", field="validation_fraction")
    names = check_free(free)
    t_start = time.perf_counter()
    fixed = check_fixed(fixed, names)
    runs = [with_fixed(run, fixed)
            for run in stand_runs(recordings, vehicle, rotational=rotational)]
    check_samples(runs)
    dirs = [directions(run, names) for run in runs]
    scales, theta0 = dirs[0].scales, dirs[0].nominal
    theta_start = start_theta(dirs[0], runs[0].options.dt)
    problems = [closed_loop_data(run, d, theta0, sigma_deg, sigma_n, validation_fraction)
                for run, d in zip(runs, dirs)]

    def rj(theta):
        rs, js = [], []
        for problem, data in problems:
            r, jac = problem.jacobian(theta, data)
            rs.append(np.asarray(r).ravel())
            js.append(np.asarray(jac))
        return np.concatenate(rs), np.vstack(js)

    sol = gauss_newton(rj, theta_start, dirs[0].lower, dirs[0].upper, max_iter=max_iter)
    theta, r, jac = sol.x, sol.residuals, sol.jacobian
    if not np.all(np.isfinite(r)):
        raise NumericalError("the fitted model diverged (non-finite residuals)")

    # uncertainty: sandwich covariance with autocorrelated residuals
    warnings_ = []
    cond, warning = identifiability_warning(jac, names)
    if warning:
        warnings_.append(warning)
    cov = _covariance([data for _, data in problems], sol)
    # white-noise covariance as a floor: a parameter the data barely see gets a wide interval
    n_used = int(sum(np.count_nonzero(data.weight) for _, data in problems))
    cov_white = white_covariance(jac, r, n_used)
    se_raw = np.sqrt(np.maximum(np.maximum(np.diag(cov), np.diag(cov_white)), 0))
    se = CLOSED_LOOP_SE_FACTOR * se_raw
    summary = summarise(dirs[0], sol, theta, se, cov)
    warnings_ += summary.warnings
    warnings_ += correlation_warnings(names, summary.correlation)

    params, traces, rms_before, rms_after, valid = [], [], [], [], []
    for (problem, data), d in zip(problems, dirs):
        params.append(d.params(data.run, theta, theta0))
        y_fit = np.asarray(problem.outputs(theta, data))
        y_nom = np.asarray(problem.outputs(theta0, data))
        meas, mask, ch = data.meas, data.fit_mask, data.channels
        traces.append(FitTrace(t=data.run.t, recorded=meas[:ch], nominal=y_nom[:ch],
                               fitted=y_fit[:ch], fit_mask=mask))
        rms_before.append(rms(y_nom, meas, mask, ch))
        rms_after.append(rms(y_fit, meas, mask, ch))
        if (~mask).any():
            held = _held_out_block(data.run, mask)
            valid.append({**held, "nominal_deg": rms(y_nom, meas, ~mask, 3)["angle_deg"],
                          "fitted_deg": rms(y_fit, meas, ~mask, 3)["angle_deg"]})
            if not held["excited"]:
                warnings_.append(f"{held['recording']}: the held-out block {held['t_start_s']:.3g}"
                                 f"-{held['t_end_s']:.3g} s has no excitation (setpoints move "
                                 f"< {EXCITATION_SPAN_DEG:g} deg), it validates settling only; "
                                 "pass whole recordings as validate=")
    status = dict(sol.status(), wall_time_s=time.perf_counter() - t_start,
                  condition_number=float(cond), se_factor=CLOSED_LOOP_SE_FACTOR,
                  stderr_uncalibrated={n: float(se_raw[j] * scales[j]) for j, n in enumerate(names)})
    result = FitResult(names=names, mode="closed_loop", values_=summary.values,
                     nominal_=summary.nominal, stderr_=summary.stderr, ci95_=summary.ci95,
                     correlation_=summary.correlation, params_=params,
                     residual_rms_={"before": rms_before, "after": rms_after},
                     validation_={"fraction": validation_fraction, "per_recording": valid},
                     warnings_=warnings_, status_=status,
                     recordings=[run.recording.path for run in runs], runs_=runs,
                     traces_=traces, fixed_=fixed)
    if validate is not None:
        result.validation_["held_out_recordings"] = result.validate(validate)
    return result


def start_theta(dirs: Directions, dt: float) -> np.ndarray:
    """Where a fit starts, and where sensitivities are taken: the nominal ``theta``, with a
    delay that sits exactly on a sample moved :data:`~quadtune.identify.defaults.DELAY_START_OFFSET`
    periods off it (the delay's interpolation has no slope on a sample).

    Parameters
    ----------
    dirs : Directions
        The free parameters.
    dt : float
        FC period [s].

    Returns
    -------
    numpy.ndarray
        Scaled ``theta``.
    """
    theta = np.array(dirs.nominal, float)
    if "delay" in dirs.names:
        j = dirs.names.index("delay")
        periods = theta[j] * dirs.scales[j] / dt
        if abs(periods - round(periods)) < D.ON_SAMPLE_TOL:
            theta[j] += D.DELAY_START_OFFSET * dt / dirs.scales[j]
    return theta


def check_free(free) -> list:
    """The names of ``free`` as a list, or an InputError naming the parameter ``free``.

    Parameters
    ----------
    free : sequence of str
        Free parameters, of :data:`FREE_PARAMETERS`.

    Returns
    -------
    list of str

    Raises
    ------
    InputError
        Not a sequence of names, empty, an unknown name, or ``inertia_scale`` with
        ``ixx/iyy/izz``.
    """
    if isinstance(free, str) or not all(isinstance(n, str) for n in free):
        raise InputError(f"expected a sequence of parameter names (of {list(FREE_PARAMETERS)}), "
                         f"got {free!r}", field="free")
    names = list(free)
    if not names:
        raise InputError("nothing to fit: give at least one free parameter, of "
                         f"{list(FREE_PARAMETERS)}", field="free")
    unknown = [n for n in names if n not in FREE_PARAMETERS]
    if unknown:
        hint = [n for n in unknown if n.lower() in FREE_PARAMETERS]
        raise InputError(f"cannot free unknown parameter(s) {unknown}; free parameters are "
                         f"{list(FREE_PARAMETERS)}" + (" (names are lower case)" if hint else ""),
                         field="free")
    if "inertia_scale" in names and set(names) & {"ixx", "iyy", "izz"}:
        raise InputError("free either inertia_scale or ixx/iyy/izz, not both", field="free")
    return names


def check_fixed(fixed, names) -> dict:
    """``fixed`` as a dict of finite floats [SI], each a parameter the fit knows, none of them
    also free (``names``).

    Raises
    ------
    InputError
        Not a dict, an unknown or free name, a value that is not a finite number.
    """
    if fixed is None:
        return {}
    if not isinstance(fixed, dict):
        raise InputError(f"expected a dict of name -> value [SI], got {type(fixed).__name__}",
                         field="fixed")
    unknown = [n for n in fixed if n not in FREE_PARAMETERS]
    if unknown:
        raise InputError(f"unknown parameter(s) {unknown}; parameters that can be fixed are "
                         f"{list(FREE_PARAMETERS)}", field="fixed")
    clash = set(fixed) & set(names)
    if clash:
        raise InputError(f"{sorted(clash)} cannot be both free and fixed", field="fixed")
    out = {}
    for n, v in fixed.items():
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise InputError(f"expected a finite number [SI], got {v!r}", field=f"fixed.{n}")
        out[n] = float(v)
    return out


def correlation_warnings(names, corr, threshold: float = CORRELATION_WARNING) -> list:
    """One warning per pair of estimates correlated beyond ``threshold``.

    Parameters
    ----------
    names : sequence of str
        Free parameters, in the order of ``corr``.
    corr : array_like (k, k)
        Correlation matrix of the estimates.
    threshold : float
        |correlation| from which a pair is named (default :data:`CORRELATION_WARNING`).

    Returns
    -------
    list of str
        E.g. ``"strongly correlated estimates: tau_motor/delay -0.91"``.
    """
    corr = np.asarray(corr, float)
    if corr.shape != (len(names), len(names)):
        return []
    pairs = [f"{names[i]}/{names[j]} {corr[i, j]:+.2f}" for i in range(len(names))
             for j in range(i + 1, len(names)) if abs(corr[i, j]) >= threshold]
    return [f"strongly correlated estimates: {', '.join(pairs)}"] if pairs else []


def _fit_mask(run: StandRun, validation_fraction: float) -> np.ndarray:
    """Samples the fit uses (True); the rest is one held-out block of ``validation_fraction``.

    The block is the recording's end when its setpoints move there (at least
    :data:`EXCITATION_SPAN_DEG`); otherwise the block of the same length, away from the first
    quarter (where the start state settles), whose setpoints move most: a validation of the
    dynamics, not of settling.
    """
    n = run.n
    n_val = int(round(validation_fraction * n))
    mask = np.ones(n, bool)
    if n_val == 0:
        return mask
    sp = np.degrees(run.setpoints[:, :3])

    def span(k):
        block = sp[k:k + n_val]
        return float(np.max(block.max(axis=0) - block.min(axis=0)))

    start = n - n_val
    if span(start) < EXCITATION_SPAN_DEG:
        step = max(n_val // 8, 1)
        candidates = range(max(n // 4, 1), n - n_val + 1, step)
        best = max(candidates, key=span, default=start)
        if span(best) >= EXCITATION_SPAN_DEG:
            start = best
    mask[start:start + n_val] = False
    return mask


def _held_out_block(run: StandRun, mask) -> dict:
    """The held-out block of one recording: its name, times [s] and whether it is excited."""
    t = run.t[~mask]
    sp = np.degrees(run.setpoints[~mask, :3])
    span = float(np.max(sp.max(axis=0) - sp.min(axis=0)))
    return {"recording": run.recording.name, "t_start_s": float(t[0]),
            "t_end_s": float(t[-1]), "setpoint_span_deg": span,
            "excited": bool(span >= EXCITATION_SPAN_DEG)}


def _covariance(data: list[FitData], sol: LsqResult) -> np.ndarray:
    """Newey-West sandwich covariance over all recordings' samples."""
    r, jac = sol.residuals, sol.jacobian
    k = jac.shape[1]
    meat = np.zeros((k, k))
    dof_n, offset = 0, 0
    for dd in data:
        rows = dd.weight.shape[0] * dd.n  # 7 channels x N, stacked column-major by ca.vec
        rr = r[offset:offset + rows].reshape(dd.n, -1)
        jj = jac[offset:offset + rows].reshape(dd.n, -1, k)
        offset += rows
        used = dd.fit_mask
        rr, jj = rr[used], jj[used]
        scores = np.einsum("tc,tck->tk", rr, jj)
        lag = correlation_length(scores / np.maximum(scores.std(axis=0), D.TINY),
                                 max(1, rr.shape[0] // D.MAX_LAG_FRACTION))
        meat += newey_west(scores, lag)
        dof_n += rr.size
    return sandwich(bread(jac), meat) * dof_n / max(dof_n - k, 1)
