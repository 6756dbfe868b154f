"""Tuning: an NLP over the PID gains, worst case over scenarios, with hard constraints.

The model is the closed loop of :mod:`model` with smooth saturations (exact derivatives, IPOPT
with a limited-memory Hessian); every candidate is then checked on the hard-limited model and on
the stability margins of each loop linearised at hover (:mod:`quadtune.tuning.margins`), a verified outer
loop: a proposal that violates anything is pulled back towards the current gains, and if nothing
safe is better the current gains are proposed and the result says so.
"""

from __future__ import annotations

import functools
import hashlib
import json
import math
import os
import threading
import time
from concurrent.futures import ThreadPoolExecutor
import tomllib
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import casadi as ca
import numpy as np

from quadtune.model import (AXES, GAIN_NAMES, OUTPUT_NAMES, ClosedLoop, FCConfig, Gains, InputError,
                   ModelOptions, PARAM_NAMES, Payload, PhysicalParams, Vehicle)
from quadtune.model.compile import compiled

from quadtune.data.atomic import write_text
from quadtune.tuning.margins import loop_margins

__all__ = ["Scenario", "Reference", "TuneSpec", "TuneResult", "tune", "simc_gains", "step_metrics"]

_FIELDS = ("angle_p", "rate_p", "rate_i", "rate_d", "d_cutoff_hz", "rate_ff")
_ROWS_ANGLE = [OUTPUT_NAMES.index(a) for a in AXES]
_ROWS_RATE = [OUTPUT_NAMES.index(a) for a in ("p", "q", "r")]
_ROWS_RATE_SP = [OUTPUT_NAMES.index(a) for a in ("p_sp", "q_sp", "r_sp")]
_ROWS_CMD = [OUTPUT_NAMES.index(f"cmd_{k}") for k in range(1, 5)]
_ROWS_THRUST = [OUTPUT_NAMES.index(f"thrust_{k}") for k in range(1, 5)]


@dataclass(frozen=True)
class Scenario:
    """A vehicle variant the gains must work for.

    Attributes
    ----------
    name : str
    payload : Payload or None
        Added to the (fitted) vehicle.
    inertia_scale : float
        Factor on the inertia (uncertainty).
    thrust_scale : float
        Factor on every motor's thrust gain (uncertainty).
    """

    name: str
    payload: Payload | None = None
    inertia_scale: float = 1.0
    thrust_scale: float = 1.0


_FLOAT_FIELDS = ("duration_s", "doublet_s", "reference_window_s", "rate_weight", "effort_weight",
                 "disturbance_weight", "headroom", "overshoot_max", "settling_time_s",
                 "phase_margin_deg", "gain_margin_db", "trust_factor", "rate_i_min_fraction")


def _number(value, name: str) -> float:
    """``value`` as a finite float, or an InputError naming the setting."""
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise InputError(f"expected a finite number, got {value!r}", field=name)
    return float(value)


@dataclass(frozen=True)
class TuneSpec:
    """What to tune for (TOML file or Python object). Units: degrees, seconds, fractions.

    Attributes
    ----------
    scenarios : tuple of Scenario
        Empty: nominal only (the CLI adds the payload scenario).
    payload_range_kg : tuple or None
        ``(min, max, n)``: n payload masses sampled at ``payload_offset_m``.
    payload_offset_m : tuple of 3 floats
    step_deg : dict
        Standard step per axis [deg]: the reference of the constraints (overshoot, settling,
        saturation) and of the reported step metrics.
    duration_s : float
        Length of each step response [s].
    reference : {"steps", "doublets", "recorded"}
        What the objective tracks: the standard steps; a doublet per axis (``+step`` for
        ``doublet_s``, ``-step`` for ``doublet_s``, then zero); or the recordings' desired
        angles over ``reference_window_s`` (errors normalised by each axis' largest desired
        angle, at least 1 deg). Saturation is constrained on every reference.
    doublet_s : float
        Length of each half of a doublet [s].
    reference_window_s : float
        Length of each recording's reference [s], from just before its desired angles move.
    objective : {"itae", "ise"}
        Angle tracking error measure, normalised by the step size.
    rate_weight : float
        Weight of the rate loop's error (setpoint minus gyro) in the objective, normalised by
        the reference's rate demand under the current angle P (0: angles only).
    disturbance_weight : float
        Weight of disturbance rejection in the objective: per axis, the ITAE of the angle's
        deviation (normalised by that axis' step) after a torque step ``disturbance_nm`` at the
        plant input, attitude held at zero. Steps alone do not measure integral action; with
        this term the rate I gains are tuned for it (0: off).
    disturbance_nm : dict
        Torque disturbance per axis [N m].
    axis_weights : dict
    effort_weight : float
        Weight on the squared motor command changes.
    aggregate : {"worst", "mean"}
        Over scenarios: worst case (epigraph) or mean.
    headroom : float
        Motor commands must stay within ``[headroom, 1 - headroom]``.
    overshoot_max : float
        Largest overshoot (fraction of the step).
    settling_time_s : float or None
        Within 2 % of the step after this time [s].
    phase_margin_deg, gain_margin_db : float
        Required margins of every loop (checked on each scenario).
    trust_factor : float
        Each gain stays within ``[current / f, current * f]``.
    rate_i_min_fraction : float
        The rate I gains stay at or above this fraction of the current ones: step responses
        without disturbances do not measure disturbance rejection, which needs integral action.
    variables : tuple of str
        Tuned gains per axis (of ``angle_p, rate_p, rate_i, rate_d, d_cutoff_hz, rate_ff``).
    tie_roll_pitch : bool
        Roll and pitch share their gains.
    multistart : int
        Random starts besides the current gains and the classical rule.
    de_baseline : bool
        Run scipy's differential evolution on the same objective as a baseline.
    de_maxiter : int
    max_iter : int
        IPOPT iterations per start.
    seed : int
    """

    scenarios: tuple = ()
    payload_range_kg: tuple | None = None
    payload_offset_m: tuple = (0.0, 0.0, 0.05)
    step_deg: dict = field(default_factory=lambda: {"roll": 10.0, "pitch": 10.0, "yaw": 5.0})
    duration_s: float = 1.5
    reference: str = "steps"
    doublet_s: float = 0.3
    reference_window_s: float = 4.0
    objective: str = "itae"
    rate_weight: float = 0.0
    disturbance_weight: float = 0.0
    disturbance_nm: dict = field(default_factory=lambda: {"roll": 0.1, "pitch": 0.1, "yaw": 0.02})
    axis_weights: dict = field(default_factory=lambda: {"roll": 1.0, "pitch": 1.0, "yaw": 1.0})
    effort_weight: float = 0.0
    aggregate: str = "worst"
    headroom: float = 0.05
    overshoot_max: float = 0.05
    settling_time_s: float | None = None
    phase_margin_deg: float = 45.0
    gain_margin_db: float = 6.0
    trust_factor: float = 4.0
    rate_i_min_fraction: float = 0.5
    variables: tuple = ("angle_p", "rate_p", "rate_i", "rate_d")
    tie_roll_pitch: bool = False
    multistart: int = 1
    de_baseline: bool = True
    de_maxiter: int = 12
    max_iter: int = 150
    seed: int = 0

    def __post_init__(self):
        for name in _FLOAT_FIELDS:
            value = getattr(self, name)
            if value is None and name == "settling_time_s":
                continue
            object.__setattr__(self, name, _number(value, name))
        for name in ("multistart", "de_maxiter", "max_iter", "seed"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 0:
                raise InputError(f"expected a whole number >= 0, got {value!r}", field=name)
        for name in ("step_deg", "axis_weights", "disturbance_nm"):
            table = getattr(self, name)
            if not isinstance(table, dict) or set(table) - set(AXES):
                raise InputError(f"expected a table with some of the keys {list(AXES)}, got {table!r}",
                                 field=name)
            object.__setattr__(self, name, {k: _number(v, f"{name}.{k}") for k, v in table.items()})
        missing = [a for a in AXES if not self.step_deg.get(a, 0) > 0]
        if missing:
            raise InputError(f"expected a positive step for every axis, missing or <= 0: {missing}",
                             field="step_deg")
        bad = [v for v in self.variables if v not in _FIELDS]
        if bad:
            raise InputError(f"unknown gain(s) {bad}, expected some of {list(_FIELDS)}",
                             field="tune.variables")
        if self.objective not in ("itae", "ise"):
            raise InputError(f"expected 'itae' or 'ise', got '{self.objective}'", field="objective")
        if self.reference not in ("steps", "doublets", "recorded"):
            raise InputError(f"expected 'steps', 'doublets' or 'recorded', got '{self.reference}'",
                             field="reference")
        if self.reference == "doublets" and not 0 < 2 * self.doublet_s < self.duration_s:
            raise InputError(f"a doublet of 2 x {self.doublet_s} s does not fit in duration_s = "
                             f"{self.duration_s} s", field="doublet_s")
        if self.reference_window_s <= 0 or self.duration_s <= 0:
            raise InputError("expected positive durations", field="reference_window_s"
                             if self.reference_window_s <= 0 else "duration_s")
        for name in ("rate_weight", "effort_weight", "disturbance_weight"):
            if getattr(self, name) < 0:
                raise InputError(f"expected a weight >= 0, got {getattr(self, name)}", field=name)
        if self.aggregate not in ("worst", "mean"):
            raise InputError(f"expected 'worst' or 'mean', got '{self.aggregate}'", field="aggregate")
        if not 0 <= self.headroom < 0.5:
            raise InputError(f"expected 0 <= headroom < 0.5, got {self.headroom}", field="headroom")
        if self.trust_factor <= 1:
            raise InputError(f"expected a trust factor > 1, got {self.trust_factor}", field="trust_factor")

    @classmethod
    def from_toml(cls, path) -> "TuneSpec":
        """Read a tuning specification (see ``datasets/tune_spec.toml``)."""
        path = Path(path)
        try:
            data = tomllib.loads(path.read_text(encoding="utf-8"))
        except OSError as exc:
            raise InputError(f"cannot read: {exc.strerror}", path=path) from None
        except tomllib.TOMLDecodeError as exc:
            raise InputError(f"not valid TOML: {exc}", path=path) from None
        kwargs = {}
        known = {f for f in cls.__dataclass_fields__}
        for key, value in data.items():
            if key == "scenarios":
                sc = []
                for k, item in enumerate(value):
                    p = item.get("payload_mass_kg")
                    payload = (Payload(float(p), tuple(item.get("payload_offset_m", (0, 0, 0))))
                               if p else None)
                    sc.append(Scenario(item.get("name", f"scenario {k + 1}"), payload,
                                       float(item.get("inertia_scale", 1.0)),
                                       float(item.get("thrust_scale", 1.0))))
                kwargs["scenarios"] = tuple(sc)
            elif key in known:
                kwargs[key] = tuple(value) if isinstance(value, list) else value
            else:
                raise InputError(f"unknown setting, expected one of {sorted(known)}", path=path,
                                 field=key)
        try:
            return cls(**kwargs)
        except InputError as exc:
            raise InputError(exc.message, path=path, field=exc.field) from None

    def with_payload(self, payload: Payload | None) -> "TuneSpec":
        """The spec with a payload scenario added (the CLI's ``--payload-mass``)."""
        if payload is None:
            return self
        name = f"payload +{payload.mass * 1000:g} g"
        return replace(self, scenarios=tuple(self.scenarios) + (Scenario(name, payload),))

    def all_scenarios(self) -> list:
        """Nominal first, then the given scenarios and the sampled payload range."""
        out = [Scenario("nominal")]
        out += [s for s in self.scenarios if s.name != "nominal"]
        if self.payload_range_kg:
            lo, hi, n = self.payload_range_kg
            for m in np.linspace(lo, hi, int(n)):
                if m > 0:
                    out.append(Scenario(f"payload {m * 1000:g} g", Payload(float(m), tuple(self.payload_offset_m))))
        return out


def scenario_params(vehicle: Vehicle, base: PhysicalParams, scenario: Scenario) -> PhysicalParams:
    """The plant of a scenario: the fitted parameters with the payload (Steiner) and factors."""
    p = base
    if scenario.payload is not None and scenario.payload.mass > 0:
        nominal = vehicle.physical_params()
        with_payload = vehicle.physical_params(scenario.payload)
        # the payload's changes on top of the fitted parameters
        p = p.replace(mass=p.mass + scenario.payload.mass,
                      inertia=p.inertia + (with_payload.inertia - nominal.inertia),
                      rotor_xy=p.rotor_xy + (with_payload.rotor_xy - nominal.rotor_xy))
    if scenario.inertia_scale != 1.0:
        p = p.replace(inertia=p.inertia * scenario.inertia_scale)
    if scenario.thrust_scale != 1.0:
        p = p.replace(motor_gain=p.motor_gain * scenario.thrust_scale)
    return p


def simc_gains(params: PhysicalParams, fc: FCConfig, current: Gains) -> Gains:
    """A classical rule on the fitted model: SIMC for an integrating process with lag and delay.

    Rate loop per axis: ``G = (1/I) e^{-theta s} / (s (tau_m s + 1))`` with ``theta`` the
    transport delay plus 1.5 FC periods; SIMC series PID ``Kc = I / (tau_c + theta)``,
    ``tau_I = 4 (tau_c + theta)``, ``tau_D = tau_m``, with ``tau_c = 1.5 max(theta, tau_m)``
    (``4 x`` on yaw, whose authority is small); angle loop ``angle_p = 1 / (3 (tau_c + theta))``.
    """
    theta = params.delay + 1.5 * fc.dt
    tau_m = params.tau_motor
    axes = []
    for i, axis in enumerate(AXES):
        inertia = params.inertia[i, i]
        tau_c = 1.5 * max(theta, tau_m) * (4.0 if axis == "yaw" else 1.0)
        kc = inertia / (tau_c + theta)
        tau_i = 4 * (tau_c + theta)
        tau_d = tau_m
        cur = getattr(current, axis)
        axes.append(replace(cur, angle_p=1.0 / (3 * (tau_c + theta)), rate_p=kc * (1 + tau_d / tau_i),
                            rate_i=kc / tau_i, rate_d=kc * tau_d if axis != "yaw" else 0.0))
    return Gains(*axes)


def step_metrics(t, y, r, settle_band=0.02) -> dict:
    """ITAE, ISE (normalised by the step), overshoot [%], rise time 10-90 % and settling time [s]."""
    e = (r - y) / r
    dt = t[1] - t[0]
    yn = y / r
    over = max(0.0, float(yn.max() - 1.0)) * 100
    rise = float("nan")
    try:
        t10 = t[np.nonzero(yn >= 0.1)[0][0]]
        t90 = t[np.nonzero(yn >= 0.9)[0][0]]
        rise = float(t90 - t10)
    except IndexError:
        pass
    outside = np.nonzero(np.abs(yn - 1) > settle_band)[0]
    settle = float(t[outside[-1] + 1]) if outside.size and outside[-1] + 1 < t.size else (
        0.0 if not outside.size else float("nan"))
    return {"itae": float(np.sum(t * np.abs(e)) * dt), "ise": float(np.sum(e ** 2) * dt),
            "overshoot_pct": over, "rise_time_s": rise, "settling_time_s": settle}


def _c(re, im=0):
    return (re, im)


def _cmul(a, b):
    return (a[0] * b[0] - a[1] * b[1], a[0] * b[1] + a[1] * b[0])


def _cdiv(a, b):
    d = b[0] ** 2 + b[1] ** 2
    return ((a[0] * b[0] + a[1] * b[1]) / d, (a[1] * b[0] - a[0] * b[1]) / d)


def _cadd(*terms):
    re, im = terms[0]
    for t in terms[1:]:
        re, im = re + t[0], im + t[1]
    return (re, im)


def _cscale(k, a):
    return (k * a[0], k * a[1])


def torque_effectiveness(params: PhysicalParams, fc: FCConfig) -> np.ndarray:
    """Torque delivered per unit of commanded torque on each axis (true allocation x FC mixer)."""
    return np.diag(params.allocation() @ fc.mixer)[1:]


def axis_sensitivity(p, gains, kappa, zc, zs, dt):
    """``|1 + L_i(e^{j w dt})|^2`` of each axis on a frequency grid (symbolic, per-axis model).

    A per-axis approximation of the loop opened at the plant input, for the NLP: the motor's
    discrete first-order lag behind the interpolated command delay, trapezoidal integration of
    torque to rate and of rate to angle, and the FC's discrete angle P, rate PID (integrator
    ``K_i dt / (z - 1)``, D on the PT1-filtered rate) and feed-forward. The verified margins are
    computed on the exact linearisation afterwards (:mod:`quadtune.tuning.margins`).
    """

    pv = {n: p[PARAM_NAMES.index(n)] for n in ("ixx", "iyy", "izz", "tau_motor", "delay")}
    a = ca.exp(-dt / pv["tau_motor"])
    s = pv["delay"] / dt
    k0 = ca.floor(s)
    w = s - k0
    out = []
    for i, axis in enumerate(AXES):
        base = 6 * i
        k_ang, k_p, k_i, k_d, f_c, k_ff = (gains[base + j] for j in range(6))
        omega_c = 2 * ca.pi * f_c * dt
        alpha = omega_c / (omega_c + 1)
        inertia = pv[("ixx", "iyy", "izz")[i]]
        z = _c(zc, zs)  # the whole frequency grid at once (element-wise)
        phase = ca.atan2(zs, zc)
        zd0 = _c(ca.cos(k0 * phase), -ca.sin(k0 * phase))  # z^-k0
        zd1 = _cdiv(zd0, z)
        delay = _cadd(_cscale(1 - w, zd0), _cscale(w, zd1))
        motor = _cmul(_cdiv(_c(1 - a), _cadd(z, _c(-a))), delay)
        trap = _cdiv(_cscale(dt / 2, _cadd(z, _c(1))), _cadd(z, _c(-1)))
        p_rate = _cmul(_cscale(kappa[i] / inertia, trap), motor)
        p_angle = _cmul(trap, p_rate)
        rate_sp = _cscale(-k_ang, p_angle)
        err = _cadd(rate_sp, _cscale(-1, p_rate))
        pi_gain = _cadd(_c(k_p), _cdiv(_c(k_i * dt), _cadd(z, _c(-1))))
        d_term = _cmul(_cdiv(_cscale(k_d * alpha / dt, _cadd(z, _c(-1))), _cadd(z, _c(alpha - 1))),
                       p_rate)
        torque = _cadd(_cmul(pi_gain, err), _cscale(k_ff, rate_sp), _cscale(-1, d_term))
        one_plus_l = _cadd(_c(1), _cscale(-1, torque))
        vals = one_plus_l[0] ** 2 + one_plus_l[1] ** 2
        out.append(vals)
    return ca.vertcat(*out)


def _smooth_max(x, beta):
    """Log-sum-exp maximum of the entries of ``x``: above the true maximum by at most
    ``log(n) / beta``, so constraints on it are conservative."""
    m = ca.mmax(x)
    return m + ca.log(ca.sum1(ca.exp(beta * (ca.vec(x) - m)))) / beta


@dataclass(frozen=True)
class Reference:
    """A recorded reference for the objective: desired angles at the FC rate.

    Attributes
    ----------
    name : str
        Where it comes from (a recording's file name).
    angles : numpy.ndarray (N, 3)
        Desired roll, pitch, yaw [rad] relative to the first sample (yaw unwrapped), sample
        ``k`` at ``k / loop_rate``.
    """

    name: str
    angles: np.ndarray

    @classmethod
    def from_run(cls, run, window_s: float, lead_s: float = 0.25) -> "Reference | None":
        """The recording's desired angles over ``window_s`` from just before they first move.

        Parameters
        ----------
        run : quadtune.stand.run.StandRun
        window_s : float
            Length [s].
        lead_s : float
            Time kept before the first change [s].

        Returns
        -------
        Reference or None
            None when the desired angles never move.
        """
        sp = np.asarray(run.setpoints[:, :3], float).copy()
        sp[:, 2] = np.unwrap(sp[:, 2])
        moving = np.nonzero(np.any(np.abs(sp - sp[0]) > math.radians(0.05), axis=1))[0]
        if not moving.size:
            return None
        dt = 1.0 / run.fc.loop_rate_hz
        k0 = max(int(moving[0] - round(lead_s / dt)), 0)
        n = min(int(round(window_s / dt)), sp.shape[0] - k0)
        if n < 2:
            return None
        # relative to the window's start: the model starts level at rest (heading and trim are
        # not part of the manoeuvre)
        return cls(Path(str(run.recording.path)).name, sp[k0:k0 + n] - sp[k0])


@dataclass(frozen=True)
class _Trajectory:
    """One rollout of the problem per scenario: a reference and what it is used for.

    ``weights`` are the axis weights of the cost (zeros: constraints only), ``scale`` the
    normalisation of each axis' error [rad]; ``step_axis`` is the axis whose overshoot and
    settling are constrained (standard steps), None for other references; ``disturbance`` a
    torque step at the plant input (disturbance rejection), None for tracking.
    """

    name: str
    angles: np.ndarray      # (3, n) desired [rad]
    weights: np.ndarray     # (3,)
    scale: np.ndarray       # (3,) [rad]
    step_axis: int | None
    disturbance: np.ndarray | None = None  # (3,) torque at the plant input [N m]

    @property
    def n(self) -> int:
        return self.angles.shape[1]

    @property
    def is_cost(self) -> bool:
        return bool(np.any(self.weights > 0))

    def time_weights(self, objective: str, dt: float) -> np.ndarray:
        """Weights of the error samples [s^2 for ITAE, s for ISE].

        ITAE weighs each sample by the time since the current manoeuvre started: where the
        reference (zero before the start) changes after holding still for ``HOLD_S``. A step or
        each half of a doublet counts like a step response, a ramp from its first sample, and a
        reference that keeps moving (a chirp, stick inputs) from its start.
        """
        if objective != "itae":
            return np.full(self.n, dt)
        prev = np.concatenate([np.zeros((3, 1)), self.angles[:, :-1]], axis=1)
        changed = np.any(np.abs(self.angles - prev) > math.radians(0.01), axis=0)
        k = np.arange(self.n)
        hold = max(int(round(HOLD_S / dt)), 1)
        # a manoeuvre starts where the reference changes after holding still for HOLD_S
        count = np.concatenate([[0], np.cumsum(changed)])  # changes before each sample
        starts = changed & (count[k] - count[np.maximum(k - hold, 0)] == 0)
        last = np.maximum.accumulate(np.where(starts, k, 0))
        return (k - last) * dt * dt


def _trajectories(spec: "TuneSpec", dt: float, references=()) -> list:
    """The standard steps (constraints, and the cost for ``reference="steps"``) and the
    objective's doublets or recorded references."""
    n = int(round(spec.duration_s / dt))
    steps = np.radians([spec.step_deg[a] for a in AXES])
    aw = np.array([spec.axis_weights.get(a, 1.0) for a in AXES], float)
    out = []
    for i, axis in enumerate(AXES):
        ang = np.zeros((3, n))
        ang[i] = steps[i]
        w = np.where(np.arange(3) == i, aw, 0.0) if spec.reference == "steps" else np.zeros(3)
        out.append(_Trajectory(f"{axis} step", ang, w, np.full(3, steps[i]), i))
    if spec.reference == "doublets":
        nd = int(round(spec.doublet_s / dt))
        for i, axis in enumerate(AXES):
            ang = np.zeros((3, n))
            ang[i, :nd] = steps[i]
            ang[i, nd:2 * nd] = -steps[i]
            out.append(_Trajectory(f"{axis} doublet", ang, np.where(np.arange(3) == i, aw, 0.0),
                                   np.full(3, steps[i]), None))
    elif spec.reference == "recorded":
        for ref in references:
            ang = np.asarray(ref.angles, float).T
            scale = np.maximum(np.max(np.abs(ang), axis=1), math.radians(1.0))
            out.append(_Trajectory(f"recorded: {ref.name}", ang, aw, scale, None))
    if spec.disturbance_weight > 0:
        for i, axis in enumerate(AXES):
            d = np.zeros(3)
            d[i] = spec.disturbance_nm.get(axis, 0.0)
            if d[i]:
                out.append(_Trajectory(f"{axis} disturbance", np.zeros((3, n)),
                                       np.where(np.arange(3) == i, spec.disturbance_weight * aw, 0.0),
                                       np.full(3, steps[i]), None, d))
    return out


def _smooth_abs(x):
    return ca.sqrt(x ** 2 + 1e-6)


class _Built:
    """The symbolic problem of one structure, compiled once per process: the evaluator
    ``(v, data...) -> [costs; constraints]`` with its Jacobian, and IPOPT solvers on it (one
    per thread: a CasADi solver is not re-entrant)."""

    _cache: dict = {}
    _lock = threading.Lock()

    def __init__(self, key, build):
        self.key = key
        self.evaluator, self.shapes = build()
        self._free: list = []

    @classmethod
    def get(cls, key, build) -> "_Built":
        with cls._lock:
            if key not in cls._cache:
                cls._cache[key] = cls(key, build)
            return cls._cache[key]

    def nlp(self, ns: int, nv: int, aggregate: str, max_iter: int):
        """An IPOPT solver ``(x0, p, bounds) -> x`` (reused when free)."""
        with self._lock:
            for k, (tag, s) in enumerate(self._free):
                if tag == (aggregate, max_iter):
                    return self._free.pop(k)
        vx = ca.MX.sym("v", nv)
        p = ca.MX.sym("p", sum(r * c for r, c in self.shapes))
        pieces, o = [], 0
        for r, c in self.shapes:
            pieces.append(ca.reshape(p[o:o + r * c], r, c))
            o += r * c
        out = self.evaluator(vx, *pieces)
        cost, g = out[:ns], out[ns:]
        if aggregate == "worst":
            z = ca.MX.sym("z")
            x, f, g = ca.vertcat(vx, z), z, ca.vertcat(cost - z, g)
        else:
            x, f = vx, ca.sum1(cost) / ns
        solver = ca.nlpsol("tune", "ipopt", {"x": x, "f": f, "g": g, "p": p}, {
            "ipopt.hessian_approximation": "limited-memory", "ipopt.max_iter": max_iter,
            "ipopt.tol": 1e-5, "ipopt.acceptable_tol": 1e-4, "ipopt.acceptable_iter": 3,
            "ipopt.print_level": 0, "print_time": False, "ipopt.sb": "yes"})
        return ((aggregate, max_iter), solver)

    def release(self, item) -> None:
        with self._lock:
            self._free.append(item)


class _Problem:
    """The NLP for a set of scenarios: reference-tracking costs, time-domain constraints on the
    standard steps and a sensitivity bound on every loop at hover, one compiled function with
    its Jacobian (built once per problem structure and process)."""

    N_FREQ = 40
    SUBSAMPLE = 10

    def __init__(self, spec: TuneSpec, scen_params: list, fc: FCConfig, current: Gains,
                 references=()):
        self.spec, self.fc, self.current = spec, fc, current
        self.scen_params = scen_params
        dt = fc.dt
        self.trajectories = _trajectories(spec, dt, references)
        self.n = self.trajectories[0].n
        nd = max(int(math.ceil(max(p.delay for p in scen_params) / dt - 1e-9)), 0)
        self.smooth_opts = ModelOptions(loop_rate_hz=fc.loop_rate_hz, translation=False,
                                        saturation="smooth", delay_steps=nd)
        self.hard_opts = replace(self.smooth_opts, saturation="hard")
        self.t = np.arange(self.n) * dt
        # decision variables
        g0 = current.to_vector()
        self.var_index = []  # list of lists of gain-vector indices per variable
        self.var_names = []
        axes = ("roll", "yaw") if spec.tie_roll_pitch else AXES
        for axis in axes:
            for f in spec.variables:
                idx = [GAIN_NAMES.index(f"{axis}.{f}")]
                if spec.tie_roll_pitch and axis == "roll":
                    idx.append(GAIN_NAMES.index(f"pitch.{f}"))
                self.var_index.append(idx)
                self.var_names.append(f"{'roll+pitch' if len(idx) > 1 else axis}.{f}")
        nv = len(self.var_index)
        typical = {"angle_p": 4.0, "d_cutoff_hz": 50.0}
        self.scale = np.empty(nv)
        self.lo, self.hi = np.empty(nv), np.empty(nv)
        for j, idx in enumerate(self.var_index):
            cur = float(np.mean(g0[idx]))
            field_name = self.var_names[j].split(".")[1]
            axis = self.var_names[j].split(".")[0].split("+")[0]
            rate_p = g0[GAIN_NAMES.index(f"{axis}.rate_p")]
            guess = {"rate_i": rate_p, "rate_d": 0.02 * rate_p, "rate_ff": 0.1 * rate_p,
                     "rate_p": 0.5}.get(field_name, typical.get(field_name, 1.0))
            self.scale[j] = cur if cur > 0 else guess
            lo_f = 1.0 / spec.trust_factor if cur > 0 else 0.0
            if field_name == "rate_i" and cur > 0:
                lo_f = max(lo_f, spec.rate_i_min_fraction)
            self.lo[j], self.hi[j] = lo_f, spec.trust_factor
        self.v_current = np.array([np.mean(g0[idx]) for idx in self.var_index]) / self.scale
        self.g0 = g0
        # |S| = |1 + T| <= Ms at the plant input guarantees PM >= 2 asin(1/(2 Ms)) and
        # GM >= Ms / (Ms - 1); take the Ms that gives both required margins
        gm = 10 ** (spec.gain_margin_db / 20)
        self.ms_max = min(1 / (2 * math.sin(math.radians(spec.phase_margin_deg) / 2)),
                          gm / (gm - 1) if gm > 1 else np.inf)
        self.settle_k = (None if spec.settling_time_s is None
                         else int(round(spec.settling_time_s / dt)))
        structure = (len(scen_params), nv, tuple((tr.n, tr.step_axis, tr.is_cost,
                                                        tr.disturbance is not None)
                                                 for tr in self.trajectories),
                     spec.objective, spec.effort_weight > 0, spec.rate_weight > 0, self.settle_k,
                     self.smooth_opts, self.N_FREQ, self.SUBSAMPLE)
        self.built = _Built.get(structure, lambda: self._build(structure))
        self.evaluator = self.built.evaluator
        self.n_costs = len(scen_params)
        self._bounds()
        self.data = self._data()
        self.p_value = np.concatenate([np.asarray(d, float).ravel(order="F") for d in self.data])

    def gains_of(self, v) -> Gains:
        g = self.g0.copy()
        for j, idx in enumerate(self.var_index):
            g[idx] = v[j] * self.scale[j]
        return Gains.from_vector(g)

    def _build(self, structure):
        """The symbolic problem: ``(v, data...) -> [cost per scenario; constraints]``."""
        spec = self.spec
        loop = ClosedLoop(self.smooth_opts)
        nx, ns, nv = loop.n_states, len(self.scen_params), len(self.var_index)
        n_freq = self.N_FREQ
        sym = {}

        def arg(name, rows, cols=1):
            sym[name] = ca.MX.sym(name, rows, cols)
            return sym[name]

        v = ca.MX.sym("v", nv)
        g_fixed, emap, scale = arg("g_fixed", len(GAIN_NAMES)), arg("E", len(GAIN_NAMES), nv), arg("scale", nv)
        fcv, x0s = arg("fc", self.fc.to_vector().size), arg("x0s", nx, ns)
        ps = arg("ps", len(self.scen_params[0].to_vector()), ns)
        zc, zs, kappa = arg("zc", n_freq), arg("zs", n_freq), arg("kappa", 3, ns)
        effort, rate_weight, rate_norm = arg("effort_weight", 1), arg("rate_weight", 1), arg("rate_norm", 3)
        traj = [(arg(f"ref{j}", 3, tr.n), arg(f"tw{j}", 1, tr.n), arg(f"w{j}", 3), arg(f"s{j}", 3),
                 arg(f"d{j}", 3) if tr.disturbance is not None else None)
                for j, tr in enumerate(self.trajectories)]
        gains = g_fixed + ca.mtimes(emap, scale * v)
        rows_angle, rows_cmd = _ROWS_ANGLE, _ROWS_CMD
        costs, cons, ms = [], [], []
        measure = _smooth_abs if spec.objective == "itae" else (lambda x: x ** 2)
        for k in range(ns):
            p, x0 = ps[:, k], x0s[:, k]
            thrust = p[PARAM_NAMES.index("mass")] * p[PARAM_NAMES.index("g")]  # hover
            total = 0
            for tr, (ref, tw, w, s, dist) in zip(self.trajectories, traj):
                sp = ca.vertcat(ref, ca.repmat(thrust, 1, tr.n))
                if dist is None:
                    _, y = loop.rollout(tr.n)(x0, sp, p, gains, fcv)
                else:
                    _, y = loop.rollout(tr.n, disturbance=True)(x0, sp, p, gains, fcv, dist)
                if tr.is_cost:
                    err = measure((ref - y[rows_angle, :]) / ca.repmat(s, 1, tr.n))
                    if spec.rate_weight > 0:
                        er = (y[_ROWS_RATE_SP, :] - y[_ROWS_RATE, :]) / ca.repmat(s * rate_norm, 1, tr.n)
                        err = err + rate_weight * measure(er)
                    total += ca.dot(w, ca.mtimes(err, tw.T))
                    if spec.effort_weight > 0:
                        total += effort * ca.sumsqr(ca.diff(y[rows_cmd, :], 1, 1))
                sub = slice(0, tr.n, self.SUBSAMPLE)
                cmd = ca.vec(y[rows_cmd, sub])
                if tr.step_axis is not None:
                    i = tr.step_axis
                    cons.append(_smooth_max(y[rows_angle[i], sub] / s[i], 500.0))  # overshoot
                cons.append(_smooth_max(cmd, 500.0))         # highest motor command
                cons.append(_smooth_max(-cmd, 500.0))        # minus the lowest
                if tr.step_axis is not None and self.settle_k is not None:
                    d = y[rows_angle[tr.step_axis], self.settle_k::self.SUBSAMPLE] / s[tr.step_axis] - 1
                    cons.append(_smooth_max(ca.sqrt(d ** 2 + 1e-8), 500.0))
            costs.append(total)
            sens = axis_sensitivity(p, gains, kappa[:, k], zc, zs, self.fc.dt)
            for i in range(3):  # smallest |1 + L|^2 of each loop (a smooth minimum)
                ms.append(-_smooth_max(-sens[i * n_freq:(i + 1) * n_freq], 200.0))
        out = ca.vertcat(*costs, *cons, *ms)
        names = list(sym)
        data = [sym[n] for n in names]
        tag = hashlib.sha256(repr(structure).encode()).hexdigest()[:10]
        fun = ca.Function(f"tune_problem_{ns}_{nv}_{tag}", [v] + data, [out], ["v"] + names, ["out"],
                          {"is_diff_in": [True] + [False] * len(data), "ad_weight": 1})
        return compiled(fun, with_jacobian=True), [d.shape for d in data]

    def _bounds(self, tighten: dict | None = None):
        """Bounds of the outputs after the costs (smooth maxima are conservative), tightened by
        ``tighten`` (``headroom``, ``overshoot``: fractions; ``ms``: factor on the allowed peak
        sensitivity) where the hard-model check found the smooth model optimistic."""
        spec = self.spec
        t = {"headroom": 0.0, "overshoot": 0.0, "ms": 1.0, **(tighten or {})}
        ns = len(self.scen_params)
        lb, ub = [], []
        for _ in self.scen_params:
            for tr in self.trajectories:
                if tr.step_axis is not None:
                    lb.append(-np.inf)
                    ub.append(1 + spec.overshoot_max - t["overshoot"])
                lb += [-np.inf, -np.inf]
                ub += [1 - spec.headroom - t["headroom"], -spec.headroom - t["headroom"]]
                if tr.step_axis is not None and self.settle_k is not None:
                    lb.append(-np.inf)
                    ub.append(0.02)
        lb += [1.0 / (self.ms_max * t["ms"]) ** 2] * (3 * ns)  # |1 + L|^2 >= 1 / Ms^2
        ub += [np.inf] * (3 * ns)
        self.lbg, self.ubg = np.array(lb), np.array(ub)
        if spec.aggregate == "worst":
            self.lbg_nlp = np.concatenate([np.full(ns, -np.inf), self.lbg])
            self.ubg_nlp = np.concatenate([np.zeros(ns), self.ubg])
        else:
            self.lbg_nlp, self.ubg_nlp = self.lbg, self.ubg

    def _data(self) -> list:
        """The numeric inputs after ``v``, in the order of :meth:`_build`."""
        spec, dt = self.spec, self.fc.dt
        loop = ClosedLoop(self.smooth_opts)
        nv = len(self.var_index)
        g_fix = self.g0.copy()
        e = np.zeros((len(GAIN_NAMES), nv))
        for j, idx in enumerate(self.var_index):
            g_fix[idx] = 0.0
            e[idx, j] = 1.0
        omega = np.logspace(math.log10(2 * math.pi * 0.3), math.log10(0.95 * math.pi / dt), self.N_FREQ)
        # rate errors are normalised by the rate demand of the reference under the current gains
        self.rate_norm = np.maximum([getattr(self.current, a).angle_p for a in AXES], 1e-6)
        data = [g_fix, e, self.scale, self.fc.to_vector(),
                np.column_stack([loop.initial_state(p) for p in self.scen_params]),
                np.column_stack([p.to_vector() for p in self.scen_params]),
                np.cos(omega * dt), np.sin(omega * dt),
                np.column_stack([torque_effectiveness(p, self.fc) for p in self.scen_params]),
                np.array([spec.effort_weight]), np.array([spec.rate_weight]), self.rate_norm]
        for tr in self.trajectories:
            data += [tr.angles, tr.time_weights(spec.objective, dt).reshape(1, -1), tr.weights,
                     tr.scale]
            if tr.disturbance is not None:
                data.append(tr.disturbance)
        return data

    def tighten(self, tighten: dict | None) -> None:
        """Tighten the NLP's bounds (see :meth:`_bounds`); None: back to the spec's."""
        self._bounds(tighten)

    def numeric(self, v):
        """(costs per scenario, constraint values) for gains ``v``."""
        out = np.asarray(self.evaluator(v, *self.data)).ravel()
        return out[:self.n_costs], out[self.n_costs:]

    def hard_rollout(self, n: int | None = None, disturbance: bool = False):
        """The hard-limited model and its compiled rollout over ``n`` steps (built on first use)."""
        loop = _hard_loop(self.hard_opts)
        return loop, loop.rollout(n or self.n, compiled=True, disturbance=disturbance)

    def aggregate(self, costs) -> float:
        costs = np.asarray(costs, float).ravel()
        return float(costs.max() if self.spec.aggregate == "worst" else costs.mean())

    def solve(self, v0):
        """IPOPT from ``v0``; returns (v, stats). Safe to call from several threads."""
        costs0 = self.numeric(v0)[0]
        if self.spec.aggregate == "worst":
            x0 = np.concatenate([v0, [costs0.max()]])
            lbx = np.concatenate([self.lo, [-np.inf]])
            ubx = np.concatenate([self.hi, [np.inf]])
        else:
            x0, lbx, ubx = v0, self.lo, self.hi
        item = self.built.nlp(self.n_costs, len(self.var_index), self.spec.aggregate,
                              self.spec.max_iter)
        try:
            solver = item[1]
            sol = solver(x0=x0, p=self.p_value, lbx=lbx, ubx=ubx, lbg=self.lbg_nlp, ubg=self.ubg_nlp)
            st = solver.stats()
        finally:
            self.built.release(item)
        v = np.asarray(sol["x"]).ravel()[:len(self.var_index)]
        return np.clip(v, self.lo, self.hi), {"status": st["return_status"],
                                               "success": bool(st["success"]),
                                               "iterations": int(st["iter_count"])}

    def penalised(self, v) -> float:
        """Objective plus a penalty on constraint violation (the derivative-free baseline's)."""
        costs, g = self.numeric(v)
        viol = np.maximum(g - self.ubg, 0).sum() + np.maximum(self.lbg - g, 0).sum()
        return self.aggregate(costs) + 100.0 * viol


@functools.lru_cache(maxsize=8)
def _hard_loop(options: ModelOptions) -> ClosedLoop:
    """One hard-limited closed loop per model structure (its compiled rollouts are kept)."""
    return ClosedLoop(options)


@dataclass
class TuneResult:
    """A tuning run: proposal, baselines, per-scenario checks.

    Attributes
    ----------
    before, after : Gains
        Current and proposed gains (physical units).
    improved : bool
        The proposal differs from the current gains and is better.
    safe : bool
        Every constraint holds in every scenario for the proposal.
    status : str
        What happened, in words (also when the current gains are proposed).
    scenarios : list of dict
        Per scenario: metrics before and after and the constraint checks.
    baselines : dict
        Objective and feasibility of the current gains, the classical rule and the
        derivative-free search.
    solver : dict
        IPOPT status, iterations, starts, wall time.
    """

    before: Gains
    after: Gains
    improved: bool
    safe: bool
    status: str
    objective_before: float
    objective_after: float
    scenarios: list
    baselines: dict
    solver: dict
    spec: TuneSpec
    loop_rate_hz: float
    vehicle: Vehicle | None = None
    traces: dict = field(default_factory=dict, repr=False)
    reference_traces: dict = field(default_factory=dict, repr=False)

    def gains_dict(self) -> dict:
        """``gains.json``: ``{"before": G, "after": G, "loop_rate_hz": ...}``."""
        return {"before": self.before.to_dict(), "after": self.after.to_dict(),
                "loop_rate_hz": self.loop_rate_hz,
                "units": {"angle_p": "1/s", "rate_p": "N m s/rad", "rate_i": "N m/rad",
                          "rate_d": "N m s^2/rad", "d_cutoff_hz": "Hz", "rate_ff": "N m s/rad"}}

    def to_dict(self) -> dict:
        """``result.json``."""
        return {"status": self.status, "improved": self.improved, "safe": self.safe,
                "objective": {"measure": self.spec.objective, "aggregate": self.spec.aggregate,
                              "reference": self.spec.reference,
                              "before": self.objective_before, "after": self.objective_after,
                              "ratio": self.objective_after / self.objective_before
                              if self.objective_before else None},
                "scenarios": self.scenarios, "baselines": self.baselines, "solver": self.solver,
                "spec": _spec_dict(self.spec)}

    def to_pandas(self):
        """Per scenario and axis: metrics before and after."""
        import pandas as pd

        rows = []
        for sc in self.scenarios:
            for axis in AXES:
                for when in ("before", "after"):
                    rows.append(dict(scenario=sc["name"], axis=axis, gains=when,
                                     **sc[when]["axes"][axis]))
        return pd.DataFrame(rows)

    def plot(self, path=None):
        """Step responses before/after per scenario and axis; PNG if ``path``."""
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        from quadtune.data.atomic import save_figure

        names = list(self.traces)
        fig, ax = plt.subplots(len(names), 3, figsize=(11, 2.6 * len(names)), squeeze=False,
                               sharex=True)
        for i, name in enumerate(names):
            for j, axis in enumerate(AXES):
                t, r, yb, ya = self.traces[name][axis]
                a = ax[i, j]
                a.plot(t, np.full_like(t, r), "k--", lw=1, label="desired")
                a.plot(t, yb, color="C3", lw=1.2, label="before")
                a.plot(t, ya, color="C0", lw=1.2, label="after")
                a.set_title(f"{name}: {axis}", fontsize=9)
                a.set_ylabel("deg")
        ax[0, 0].legend(fontsize=8)
        for a in ax[-1]:
            a.set_xlabel("time [s]")
        return save_figure(fig, path)

    def save(self, out_dir) -> dict:
        """``gains.json``, ``result.json``, FC parameter files and ``steps.png`` into ``out_dir``."""
        from quadtune.firmware.formats import write_formats

        out = Path(out_dir)
        paths = {"gains": write_text(out / "gains.json", json.dumps(self.gains_dict(), indent=2)),
                 "result": write_text(out / "result.json", json.dumps(self.to_dict(), indent=2,
                                                                      default=_json_default))}
        if self.vehicle is not None:
            paths.update(write_formats(self.after, self.vehicle, out,
                                       note=f"status: {self.status}"))
        self.plot(out / "steps.png")
        paths["plot"] = out / "steps.png"
        paths["steps"] = self._write_traces(out / "steps.csv")
        if any(self.reference_traces.values()):
            paths["reference"] = self._write_reference(out / "reference.csv")
            self.plot_reference(out / "reference.png")
            paths["reference_plot"] = out / "reference.png"
        return paths

    def plot_reference(self, path=None):
        """The objective's references (doublets, recorded) before/after: a row per scenario
        and reference, a column per axis; PNG if ``path``."""
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        from quadtune.data.atomic import save_figure

        rows = [(sc, name) for sc, refs in self.reference_traces.items() for name in refs]
        fig, ax = plt.subplots(len(rows), 3, figsize=(11, 2.6 * len(rows)), squeeze=False)
        for i, (sc, name) in enumerate(rows):
            t, r, yb, ya = self.reference_traces[sc][name]
            for j, axis in enumerate(AXES):
                a = ax[i, j]
                a.plot(t, r[j], "k--", lw=1, label="desired")
                a.plot(t, yb[j], color="C3", lw=1.1, label="before")
                a.plot(t, ya[j], color="C0", lw=1.1, label="after")
                a.set_title(f"{sc}, {name}: {axis}", fontsize=8)
                a.set_ylabel("deg")
                lo, hi = a.get_ylim()
                if hi - lo < 1.0:  # an axis that does not move: rounding noise, not a response
                    mid = 0.5 * (lo + hi)
                    a.set_ylim(mid - 0.5, mid + 0.5)
        ax[0, 0].legend(fontsize=8)
        for a in ax[-1]:
            a.set_xlabel("time [s]")
        return save_figure(fig, path)

    def _write_reference(self, path) -> Path:
        """The references as a long table: scenario, reference, axis, t, desired, before, after [deg]."""
        import pandas as pd

        from quadtune.data.atomic import atomic_path

        frames = []
        for sc, refs in self.reference_traces.items():
            for name, (t, r, yb, ya) in refs.items():
                for j, axis in enumerate(AXES):
                    frames.append(pd.DataFrame({"scenario": sc, "reference": name, "axis": axis,
                                                "t": t, "desired": r[j], "before": yb[j],
                                                "after": ya[j]}))
        with atomic_path(path) as tmp:
            pd.concat(frames).to_csv(tmp, index=False, float_format="%.6g")
        return Path(path)

    def _write_traces(self, path) -> Path:
        """Step responses before/after as a long table: scenario, axis, t, desired, before, after [deg]."""
        import pandas as pd

        from quadtune.data.atomic import atomic_path

        frames = []
        for name, axes in self.traces.items():
            for axis, (t, r, yb, ya) in axes.items():
                frames.append(pd.DataFrame({"scenario": name, "axis": axis, "t": t,
                                            "desired": r, "before": yb, "after": ya}))
        with atomic_path(path) as tmp:
            pd.concat(frames).to_csv(tmp, index=False, float_format="%.6g")
        return Path(path)


def _json_default(o):
    if isinstance(o, (np.floating, np.integer)):
        return o.item()
    if isinstance(o, Payload):
        return asdict(o)
    return str(o)


def _spec_dict(spec: TuneSpec) -> dict:
    d = asdict(spec)
    d["scenarios"] = [asdict(s) for s in spec.scenarios]
    return d




def _trajectory_cost(problem: _Problem, tr: _Trajectory, y: np.ndarray) -> float:
    """The NLP's cost of one rollout, with exact absolute values (hard-model verification)."""
    spec, dt = problem.spec, problem.fc.dt
    tw = tr.time_weights(spec.objective, dt)
    measure = np.abs if spec.objective == "itae" else np.square
    err = measure((tr.angles - y[_ROWS_ANGLE]) / tr.scale[:, None])
    if spec.rate_weight > 0:
        er = (y[_ROWS_RATE_SP] - y[_ROWS_RATE]) / (tr.scale * problem.rate_norm)[:, None]
        err = err + spec.rate_weight * measure(er)
    cost = float(tr.weights @ (err @ tw))
    if spec.effort_weight > 0:
        cost += spec.effort_weight * float(np.sum(np.diff(y[_ROWS_CMD], axis=1) ** 2))
    return cost


def _evaluate(problem: _Problem, gains: Gains, scen_names) -> list:
    """Hard-model metrics and constraint checks of ``gains`` in every scenario."""
    spec = problem.spec
    out = []
    for name, p in zip(scen_names, problem.scen_params):
        axes, traces, refs, peak, low = {}, {}, {}, -np.inf, np.inf
        sat, objective = False, 0.0
        for tr in problem.trajectories:
            loop, roll = problem.hard_rollout(tr.n, tr.disturbance is not None)
            sp = np.vstack([tr.angles, np.full((1, tr.n), p.mass * p.g)])
            args = [loop.initial_state(p), sp, p.to_vector(), gains.to_vector(), problem.fc.to_vector()]
            _, y = roll(*args, *([] if tr.disturbance is None else [tr.disturbance]))
            y = np.asarray(y)
            cmd, thrust = y[_ROWS_CMD], y[_ROWS_THRUST]
            peak, low = max(peak, float(thrust.max())), min(low, float(thrust.min()))
            sat = sat or cmd.max() > 1 - spec.headroom + 1e-6 or cmd.min() < spec.headroom - 1e-6
            if tr.is_cost:
                objective += _trajectory_cost(problem, tr, y)
            if tr.step_axis is not None:
                axis = AXES[tr.step_axis]
                r = tr.angles[tr.step_axis, 0]
                ang = y[_ROWS_ANGLE[tr.step_axis]]
                m = step_metrics(problem.t, ang, r)
                m["peak_thrust_n"], m["min_thrust_n"] = float(thrust.max()), float(thrust.min())
                m["max_cmd"], m["min_cmd"] = float(cmd.max()), float(cmd.min())
                axes[axis] = m
                traces[axis] = (problem.t, spec.step_deg[axis], np.degrees(ang))
            else:
                refs[tr.name] = (np.arange(tr.n) * problem.fc.dt, np.degrees(tr.angles),
                                 np.degrees(y[_ROWS_ANGLE]), float(cmd.max()), float(cmd.min()))
        margins = loop_margins(p, gains, problem.fc, problem.hard_opts)
        for axis in AXES:
            axes[axis].update({"gain_margin_db": margins[axis].gain_margin_db,
                               "phase_margin_deg": margins[axis].phase_margin_deg,
                               "crossover_hz": margins[axis].crossover_hz,
                               "disk_margin": margins[axis].disk_margin})
        checks = {
            "no_motor_saturation": not sat,
            "overshoot": all(axes[a]["overshoot_pct"] <= 100 * spec.overshoot_max + 0.05 for a in AXES),
            "phase_margin": all(margins[a].phase_margin_deg >= spec.phase_margin_deg for a in AXES),
            "gain_margin": all(margins[a].gain_margin_db >= spec.gain_margin_db for a in AXES),
            "stable": all(margins[a].stable for a in AXES),
        }
        if spec.settling_time_s is not None:
            checks["settling_time"] = all(
                np.isfinite(axes[a]["settling_time_s"]) and axes[a]["settling_time_s"] <= spec.settling_time_s
                for a in AXES)
        out.append({"name": name, "axes": axes, "checks": checks, "ok": all(checks.values()),
                    "objective": objective, "peak_thrust_n": peak, "min_thrust_n": low,
                    "traces": traces, "references": refs})
    return out


TIGHTEN_ROUNDS = 3
"""Re-solves with tightened bounds when the hard-model check of the best candidate fails."""


def _shortfalls(spec: TuneSpec, evals) -> dict:
    """By how much the hard-model check misses the spec: motor headroom and overshoot
    (fractions, 0 when met) and whether any margin or stability check fails."""
    head = over = 0.0
    margins = False
    for e in evals:
        for m in e["axes"].values():
            head = max(head, m["max_cmd"] - (1 - spec.headroom), spec.headroom - m["min_cmd"])
            over = max(over, m["overshoot_pct"] / 100 - spec.overshoot_max)
        for r in e.get("references", {}).values():
            head = max(head, r[3] - (1 - spec.headroom), spec.headroom - r[4])
        margins = margins or not (e["checks"]["phase_margin"] and e["checks"]["gain_margin"]
                                  and e["checks"]["stable"])
    # the tolerances of the checks in _evaluate
    return {"headroom": head if head > 1e-6 else 0.0, "overshoot": over if over > 5e-4 else 0.0,
            "margins": margins}


def _aggregate(spec, evals) -> float:
    vals = [e["objective"] for e in evals]
    return float(max(vals) if spec.aggregate == "worst" else np.mean(vals))


def _in_bounds(problem: _Problem, gains: Gains) -> Gains:
    """``gains`` with the tuned entries clipped into the problem's bounds."""
    g = gains.to_vector()
    v = np.array([np.mean(g[idx]) for idx in problem.var_index]) / problem.scale
    return problem.gains_of(np.clip(v, problem.lo, problem.hi))


def tune(vehicle: Vehicle, params: PhysicalParams, current: Gains, fc: FCConfig | None = None,
         spec: TuneSpec = TuneSpec(), references=(), threads: int | None = None) -> TuneResult:
    """Propose PID gains for ``params`` (a fitted vehicle) and the spec's scenarios.

    Parameters
    ----------
    vehicle : Vehicle
        Nominal vehicle (geometry for payloads, mixer, FC formats).
    params : PhysicalParams
        The fitted plant (without payload).
    current : Gains
        The FC's current gains (the warm start and the fallback).
    fc : FCConfig, optional
        Default: from the vehicle.
    spec : TuneSpec
    references : sequence of Reference
        The recorded references of ``spec.reference = "recorded"``.
    threads : int, optional
        IPOPT starts run side by side on this many threads (default: the processor cores
        this process may use, ``$QUADTUNE_THREADS`` if set).

    Returns
    -------
    TuneResult
        ``safe`` and ``improved`` say whether the proposal satisfies every constraint in every
        scenario and beats the current gains; otherwise ``after`` is the current gains.
    """
    t_start = time.perf_counter()
    fc = fc or FCConfig.from_vehicle(vehicle)
    scenarios = spec.all_scenarios()
    scen_params = [scenario_params(vehicle, params, s) for s in scenarios]
    names = [s.name for s in scenarios]
    if spec.reference == "recorded" and not references:
        raise InputError("reference = 'recorded' needs recordings whose desired angles move",
                         field="reference")
    problem = _Problem(spec, scen_params, fc, current,
                       references if spec.reference == "recorded" else ())
    build_s = time.perf_counter() - t_start

    rng = np.random.default_rng(spec.seed)
    simc = _in_bounds(problem, simc_gains(params, fc, current))
    g_simc = simc.to_vector()
    v_simc = np.array([np.mean(g_simc[idx]) for idx in problem.var_index]) / problem.scale
    t_nlp = time.perf_counter()
    # random starts: the best of SCREEN log-uniform samples each (the penalised objective), run
    # first so that the longer solves from far away overlap the two informed starts
    starts = []
    for k in range(spec.multistart):
        cands = np.exp(rng.uniform(np.log(np.maximum(problem.lo, 0.25)),
                                   np.log(np.minimum(problem.hi, 3.0)), size=(SCREEN, problem.lo.size)))
        starts.append((f"random {k + 1}", cands[int(np.argmin([problem.penalised(c) for c in cands]))]))
    starts += [("current", problem.v_current), ("classical rule", v_simc)]

    def run_start(start):
        label, v0 = start
        t0 = time.perf_counter()
        v, st = problem.solve(np.clip(v0, problem.lo, problem.hi))
        st.update(start=label, objective_smooth=problem.aggregate(problem.numeric(v)[0]),
                  wall_time_s=time.perf_counter() - t0)
        return v, st

    for tr in problem.trajectories:  # compiled before the threads start
        problem.hard_rollout(tr.n, tr.disturbance is not None)
    # the starts and the checks of the current gains and the classical rule share the threads
    n_threads = max(1, min(len(starts), threads or _default_threads()))
    with ThreadPoolExecutor(n_threads) as pool:
        futures = [pool.submit(run_start, s) for s in starts]
        before_future = pool.submit(_evaluate, problem, current, names)
        simc_future = pool.submit(_evaluate, problem, simc, names)
        done = [f.result() for f in futures]
        before_eval, simc_eval = before_future.result(), simc_future.result()
    runs, solver_stats = [d[0] for d in done], [d[1] for d in done]
    nlp_s = time.perf_counter() - t_nlp
    obj_before = _aggregate(spec, before_eval)

    # verified outer loop: check the best candidate on the hard model and the exact margins; where
    # the smooth model was optimistic, tighten those bounds and solve again from it (a few rounds)
    best = int(np.argmin([s["objective_smooth"] for s in solver_stats]))
    tighten = {"headroom": 0.0, "overshoot": 0.0, "ms": 1.0}
    checked = {}  # candidate index -> its evaluation at full step
    for round_ in range(1, TIGHTEN_ROUNDS + 1):
        checked[best] = _evaluate(problem, problem.gains_of(runs[best]), names)
        short = _shortfalls(spec, checked[best])
        if all(e["ok"] for e in checked[best]) or not any(short.values()):
            break
        tighten["headroom"] += short["headroom"] + 0.002 * bool(short["headroom"])
        tighten["overshoot"] += short["overshoot"] + 0.002 * bool(short["overshoot"])
        tighten["ms"] *= 0.97 if short["margins"] else 1.0
        problem.tighten(tighten)
        v, st = problem.solve(runs[best])
        st.update(start=solver_stats[best]["start"], tightened_rounds=round_,
                  objective_smooth=problem.aggregate(problem.numeric(v)[0]), tightened=dict(tighten))
        runs.append(v)
        solver_stats.append(st)
        best = len(runs) - 1
    problem.tighten(None)
    # then every candidate, best first, pulled back towards the current gains until it passes
    order = np.argsort([s["objective_smooth"] for s in solver_stats])
    order = [best] + [k for k in order if k != best]
    chosen, chosen_eval, how = None, None, ""
    for k in order:
        for alpha in (1.0, 0.8, 0.6, 0.4, 0.2):
            g = problem.gains_of(problem.v_current + alpha * (runs[k] - problem.v_current))
            ev = checked[k] if alpha == 1.0 and k in checked else _evaluate(problem, g, names)
            if all(e["ok"] for e in ev) and _aggregate(spec, ev) < obj_before * (1 - 1e-3):
                chosen, chosen_eval = g, ev
                rounds = solver_stats[k].get("tightened_rounds", 0)
                how = (f"IPOPT from the {solver_stats[k]['start']} start"
                       + (f", re-solved {rounds}x with the bounds tightened to the hard-model check"
                          if rounds else "")
                       + ("" if alpha == 1.0 else f", pulled back to {alpha:.0%} of its step to "
                          "meet every constraint"))
                break
        if chosen is not None:
            break
    if chosen is None:
        chosen, chosen_eval = current, before_eval
        current_ok = all(e["ok"] for e in before_eval)
        status = ("no safe improvement found: the current gains are proposed"
                  + ("" if current_ok else " (they violate constraints too, see scenarios)"))
        improved, safe = False, current_ok
    else:
        status = f"improved and every constraint holds in every scenario ({how})"
        improved, safe = True, True
    obj_after = _aggregate(spec, chosen_eval)

    baselines = {"current": _baseline_entry(spec, before_eval),
                 "classical_rule": _baseline_entry(spec, simc_eval, simc)}
    if spec.de_baseline:
        from scipy.optimize import differential_evolution

        t_de = time.perf_counter()
        with ThreadPoolExecutor(n_threads) as pool:  # the same cores as the IPOPT starts
            de = differential_evolution(problem.penalised, list(zip(problem.lo, problem.hi)),
                                        maxiter=spec.de_maxiter, popsize=10, seed=spec.seed,
                                        tol=1e-8, polish=False,
                                        updating="deferred" if n_threads > 1 else "immediate",
                                        workers=pool.map if n_threads > 1 else 1)
        g_de = problem.gains_of(de.x)
        entry = _baseline_entry(spec, _evaluate(problem, g_de, names), g_de)
        entry.update({"wall_time_s": time.perf_counter() - t_de, "evaluations": int(de.nfev)})
        baselines["differential_evolution"] = entry
    traces = {e["name"]: {a: (e["traces"][a][0], e["traces"][a][1], e["traces"][a][2],
                              c["traces"][a][2]) for a in AXES}
              for e, c in zip(before_eval, chosen_eval)}
    ref_traces = {e["name"]: {k: (tb[0], tb[1], tb[2], c["references"][k][2])
                              for k, tb in e["references"].items()}
                  for e, c in zip(before_eval, chosen_eval)}
    scen_out = [{"name": b["name"], "before": _strip(b), "after": _strip(a)}
                for b, a in zip(before_eval, chosen_eval)]
    solver = {"starts": solver_stats, "threads": n_threads, "build_s": build_s, "nlp_s": nlp_s,
              "wall_time_s": time.perf_counter() - t_start, "variables": problem.var_names}
    return TuneResult(current, chosen, improved, safe, status, obj_before, obj_after, scen_out,
                      baselines, solver, spec, fc.loop_rate_hz, vehicle, traces, ref_traces)


SCREEN = 32
"""Random samples screened for each random start."""
HOLD_S = 0.05
"""A reference that holds still this long [s] restarts the ITAE clock when it moves again."""


def _default_threads() -> int:
    env = os.environ.get("QUADTUNE_THREADS")
    if env:
        return max(1, int(env))
    return available_cores()


def available_cores() -> int:
    """Processor cores this process may run on."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


def _strip(ev) -> dict:
    out = {k: v for k, v in ev.items() if k not in ("traces", "name", "references")}
    if ev.get("references"):
        out["references"] = {k: {"max_cmd": r[3], "min_cmd": r[4]} for k, r in ev["references"].items()}
    return out


def _baseline_entry(spec, evals, gains: Gains | None = None) -> dict:
    out = {"objective": _aggregate(spec, evals), "safe": all(e["ok"] for e in evals),
           "failed_checks": sorted({k for e in evals for k, ok in e["checks"].items() if not ok})}
    if gains is not None:
        out["gains"] = gains.to_dict()
    return out
