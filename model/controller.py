"""The flight controller's cascaded attitude loop, in physical units.

Per axis (roll, pitch, yaw), at the FC loop rate ``dt``:

0. the measured rates through the firmware's gyro filter chain, when the model has one
   (:mod:`model.filters`; P, I and D see the filtered rate, the angles are the estimator's);
1. angle P: ``w_sp = clip(K_angle * e_angle, -w_max, w_max)`` (yaw error wrapped to +-pi);
2. rate PID with D on the measurement through a first-order low-pass (cutoff ``f_c``, the
   discrete PT1 ``y += a (x - y)`` with ``a = w / (w + 1)``, ``w = 2 pi f_c dt``, as Betaflight):
   ``tau = K_p (w_sp - w) + I + K_ff w_sp - K_d * d/dt LPF(w)``, with the integrator
   ``I <- clip(I + K_i (w_sp - w) dt, -I_max, I_max)`` (clamped against windup, updated after
   the output is formed);
3. mixer: motor thrust setpoints from the total-thrust command and the torques, saturated with
   attitude first, then collective thrust (see :func:`mix`);
4. motor commands ``cmd = (T_sp - T_min) / (T_max - T_min)`` in ``[0, 1]``.

Gains in physical units: angle P [1/s], rate P [N m s/rad], rate I [N m/rad],
rate D [N m s^2/rad], D cutoff [Hz], rate feed-forward [N m s/rad].
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields, replace

import casadi as ca
import numpy as np

from .dynamics import clip, smooth_max, smooth_min
from .errors import InputError
from .filters import apply_sections, chain_sections, n_section_states

__all__ = ["AxisGains", "Gains", "FCConfig", "GAIN_NAMES", "AXES", "CONTROLLER_STATES",
           "D_TERMS", "FC_NAMES", "YAW_TORQUE_STATE", "fc_update", "mix", "filter_state_names"]

AXES = ("roll", "pitch", "yaw")
_AXIS_FIELDS = ("angle_p", "rate_p", "rate_i", "rate_d", "d_cutoff_hz", "rate_ff")
GAIN_NAMES = tuple(f"{a}.{f}" for a in AXES for f in _AXIS_FIELDS)
"""Names of the entries of the gain vector, in order."""

CONTROLLER_STATES = ("int_roll", "int_pitch", "int_yaw", "lpf_p", "lpf_q", "lpf_r")
"""Controller states: rate integrators [N m] and low-passed rates for the D term [rad/s]."""


@dataclass(frozen=True)
class AxisGains:
    """Gains of one axis, physical units.

    Attributes
    ----------
    angle_p : float
        Rate setpoint per angle error [1/s].
    rate_p : float
        Torque per rate error [N m s/rad].
    rate_i : float
        Torque per integrated rate error [N m/rad].
    rate_d : float
        Torque per rate derivative [N m s^2/rad] (on the measurement).
    d_cutoff_hz : float
        Cutoff of the first-order low-pass before the derivative [Hz].
    rate_ff : float
        Torque per rate setpoint [N m s/rad].
    """

    angle_p: float
    rate_p: float
    rate_i: float = 0.0
    rate_d: float = 0.0
    d_cutoff_hz: float = 50.0
    rate_ff: float = 0.0

    def __post_init__(self):
        for f in fields(self):
            v = getattr(self, f.name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v < 0:
                raise InputError(f"expected a finite number >= 0, got {v!r}", field=f.name)
        if self.d_cutoff_hz <= 0:
            raise InputError(f"expected a cutoff > 0 Hz, got {self.d_cutoff_hz}", field="d_cutoff_hz")


@dataclass(frozen=True)
class Gains:
    """Gains of the three axes; flattens to the CasADi gain vector (:data:`GAIN_NAMES`).

    Attributes
    ----------
    roll, pitch, yaw : AxisGains
        Each axis' gains in physical units (:class:`AxisGains`).
    """

    roll: AxisGains
    pitch: AxisGains
    yaw: AxisGains

    def to_vector(self) -> np.ndarray:
        """Flat vector ordered as :data:`GAIN_NAMES`."""
        return np.array([getattr(getattr(self, a), f) for a in AXES for f in _AXIS_FIELDS], float)

    @classmethod
    def from_vector(cls, v) -> "Gains":
        """Inverse of :meth:`to_vector`.

        Parameters
        ----------
        v : array_like of 18 floats
            Ordered as :data:`GAIN_NAMES` (physical units).
        """
        v = np.asarray(v, dtype=float).ravel()
        if v.size != len(GAIN_NAMES):
            raise InputError(f"expected {len(GAIN_NAMES)} gains, got {v.size}", field="gains")
        n = len(_AXIS_FIELDS)
        return cls(*[AxisGains(*map(float, v[i * n:(i + 1) * n])) for i in range(3)])

    def to_dict(self) -> dict:
        """``{"roll": {"angle_p": ..., ...}, "pitch": ..., "yaw": ...}``."""
        return {a: {f: float(getattr(getattr(self, a), f)) for f in _AXIS_FIELDS} for a in AXES}

    @classmethod
    def from_dict(cls, data: dict, path=None, prefix: str = "gains") -> "Gains":
        """Read ``{"roll": {...}, "pitch": {...}, "yaw": {...}}`` (e.g. a TOML ``[fc.gains]`` table).

        Parameters
        ----------
        data : dict
            Per axis a table of :class:`AxisGains` fields (physical units).
        path : str or path, optional
            The file the table came from (for error messages).
        prefix : str
            Dotted name of the table in that file (for error messages).
        """
        axes = []
        for a in AXES:
            if a not in data or not isinstance(data[a], dict):
                raise InputError(f"missing table for the {a} axis", path=path, field=f"{prefix}.{a}")
            unknown = set(data[a]) - set(_AXIS_FIELDS)
            if unknown:
                raise InputError(f"unknown gain(s) {sorted(unknown)}, expected {list(_AXIS_FIELDS)}",
                                 path=path, field=f"{prefix}.{a}")
            try:
                axes.append(AxisGains(**data[a]))
            except TypeError as exc:
                raise InputError(str(exc), path=path, field=f"{prefix}.{a}") from None
            except InputError as exc:
                raise InputError(exc.message, path=path, field=f"{prefix}.{a}.{exc.field}") from None
        return cls(*axes)

    def replace_axis(self, axis: str, **changes) -> "Gains":
        """A copy with some gains of one axis changed.

        Parameters
        ----------
        axis : {"roll", "pitch", "yaw"}
        **changes
            :class:`AxisGains` fields and their new values (physical units).
        """
        return replace(self, **{axis: replace(getattr(self, axis), **changes)})


@dataclass(frozen=True)
class FCConfig:
    """Flight-controller settings other than the gains.

    Attributes
    ----------
    loop_rate_hz : float
        Attitude/rate loop rate [Hz].
    mixer : numpy.ndarray, shape (4, 4)
        Motor thrusts [N] per (total thrust [N], roll, pitch, yaw torque [N m]), as the FC is
        configured (the nominal vehicle's mixer).
    thrust_min, thrust_max : float
        Motor thrust that the FC's command range 0..1 maps to [N].
    rate_max : tuple of 3 floats
        Rate setpoint limits (roll, pitch, yaw) [rad/s].
    i_limit : tuple of 3 floats
        Integrator clamps (roll, pitch, yaw) [N m].
    """

    loop_rate_hz: float
    mixer: np.ndarray
    thrust_min: float
    thrust_max: float
    rate_max: tuple = (math.radians(220.0), math.radians(220.0), math.radians(200.0))
    i_limit: tuple = (0.3, 0.3, 0.15)

    def __post_init__(self):
        object.__setattr__(self, "mixer", np.asarray(self.mixer, dtype=float).reshape(4, 4))
        if not (self.loop_rate_hz > 0 and math.isfinite(self.loop_rate_hz)):
            raise InputError(f"expected a loop rate > 0 Hz, got {self.loop_rate_hz}",
                             field="fc.loop_rate_hz")
        if not self.thrust_max > self.thrust_min:
            raise InputError("thrust_max must exceed thrust_min", field="fc.thrust_max")

    @property
    def dt(self) -> float:
        """Loop period [s]."""
        return 1.0 / self.loop_rate_hz

    def to_vector(self) -> np.ndarray:
        """Flat vector ordered as :data:`FC_NAMES`."""
        return np.concatenate([self.mixer.ravel(), [self.thrust_min, self.thrust_max],
                               self.rate_max, self.i_limit])

    @classmethod
    def from_vehicle(cls, vehicle, settings: dict | None = None, payload=None) -> "FCConfig":
        """FC settings for ``vehicle``: its mixer and motor range, ``settings`` from a TOML ``[fc]``.

        Parameters
        ----------
        vehicle : Vehicle
        settings : dict, optional
            Default: the vehicle file's ``[fc]``. Recognised keys: ``loop_rate_hz`` [Hz],
            ``rate_max_deg_s`` (3 numbers, deg/s), ``i_limit_nm`` (3 numbers, N m); each is
            checked for type, sign and range (InputError naming the field).
        payload : Payload, optional
            The mixer is computed from the vehicle without payload unless one is given (an FC
            knows its configured geometry, not the payload).
        """
        from .geometry import mixer_matrix

        s = dict(vehicle.fc if settings is None else settings)
        path = getattr(vehicle, "path", None) if settings is None else None
        params = vehicle.physical_params(payload)
        rate = _setting_number(s.get("loop_rate_hz", 500.0), "fc.loop_rate_hz", path,
                               low=MIN_LOOP_RATE_HZ, high=MAX_LOOP_RATE_HZ, unit="Hz")
        rate_max = tuple(math.radians(v) for v in _setting_triple(
            s.get("rate_max_deg_s", (220.0, 220.0, 200.0)), "fc.rate_max_deg_s", path,
            low=0.0, high=MAX_RATE_DEG_S, unit="deg/s", open_low=True))
        i_limit = _setting_triple(s.get("i_limit_nm", (0.3, 0.3, 0.15)), "fc.i_limit_nm", path,
                                  low=0.0, high=None, unit="N m")
        return cls(float(rate), mixer_matrix(params.allocation()), params.thrust_min,
                   params.thrust_max, rate_max, i_limit)


# Bounds of the [fc] settings: beyond them a value is a typing or unit error.
MIN_LOOP_RATE_HZ = 20.0      # below this no attitude loop holds a quadcopter
MAX_LOOP_RATE_HZ = 32000.0   # the fastest FC loops (Betaflight 32 kHz gyro/PID)
MAX_RATE_DEG_S = 3600.0      # ten turns per second: far above any firmware's rate limit (2000 deg/s)


def _setting_number(v, field, path, *, low, high, unit, open_low=False):
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise InputError(f"expected a finite number [{unit}], got {v!r}", path=path, field=field)
    if (v <= low if open_low else v < low) or (high is not None and v > high):
        rng = f"({low:g}" if open_low else f"[{low:g}"
        rng += f", {high:g}]" if high is not None else ", inf)"
        raise InputError(f"expected a value in {rng} {unit}, got {v:g}", path=path, field=field)
    return float(v)


def _setting_triple(v, field, path, **bounds):
    if not isinstance(v, (list, tuple)) or len(v) != 3:
        raise InputError(f"expected 3 numbers (roll, pitch, yaw) [{bounds['unit']}], got {v!r}",
                         path=path, field=field)
    return tuple(_setting_number(x, f"{field}[{k}]", path, **bounds) for k, x in enumerate(v))


FC_NAMES = (tuple(f"mixer_{i}{j}" for i in range(1, 5) for j in range(1, 5))
            + ("fc_thrust_min", "fc_thrust_max", "rate_max_roll", "rate_max_pitch", "rate_max_yaw",
               "i_limit_roll", "i_limit_pitch", "i_limit_yaw"))
"""Names of the entries of the FC settings vector, in order."""


def _max(v, w):
    out = v[0]
    for i in range(1, v.numel()):
        out = ca.fmax(out, v[i]) if w is None else smooth_max(out, v[i], w)
    return out


def _min(v, w):
    out = v[0]
    for i in range(1, v.numel()):
        out = ca.fmin(out, v[i]) if w is None else smooth_min(out, v[i], w)
    return out


def mix(mixer, throttle, torque, t_min, t_max, smooth_width=None, reciprocal=None):
    """Motor thrust setpoints with attitude authority first, then collective thrust.

    The attitude part ``d = M[:, 1:] tau`` is scaled down uniformly when its spread exceeds the
    motors' range ``t_max - t_min``; then the collective ``M[:, 0] * throttle`` is shifted (the
    throttle clipped) so that every motor lies within ``[t_min, t_max]``. A last per-motor clip
    to ``[t_min, t_max]`` guards the case where no throttle fits (an uneven thrust column of the
    mixer, e.g. a CG offset).

    Parameters
    ----------
    mixer : casadi matrix (4, 4)
    throttle : scalar
        Total thrust command [N].
    torque : 3-vector
        Roll, pitch, yaw torque commands [N m].
    t_min, t_max : scalar
        Motor thrust range [N].
    smooth_width : float or None
        None for exact ``min``/``max``; a width [N] for smooth versions (for optimisation).
    reciprocal : callable, optional
        ``v -> 1 / v`` for the mixer's thrust column (see :class:`model.dynamics.ParamView`);
        default: divide by it.
    """
    d = mixer[:, 1:] @ torque
    m0 = mixer[:, 0]
    span = _max(d, smooth_width) - _min(d, smooth_width)
    room = t_max - t_min
    if smooth_width is None:
        scale = ca.fmin(1, room / ca.fmax(span, 1e-12))
    else:
        scale = room / smooth_max(span, room, smooth_width)
    d = scale * d
    if reciprocal is None:
        lo = _max((t_min - d) / m0, smooth_width)
        hi = _min((t_max - d) / m0, smooth_width)
    else:
        inv_m0 = reciprocal(m0)
        lo = _max((t_min - d) * inv_m0, smooth_width)
        hi = _min((t_max - d) * inv_m0, smooth_width)
    collective = clip(throttle, lo, hi, smooth_width)
    return clip(d + m0 * collective, t_min, t_max, smooth_width)


def filter_state_names(gyro_filters=(), d_filters=(), dt: float = 0.002) -> tuple:
    """Names of the controller's filter states [rad/s]: per axis the gyro chain's, then the D
    chain's sections (:func:`model.filters.chain_sections` at ``dt`` [s])."""
    out = []
    for tag, chain in (("gyro", gyro_filters), ("dflt", d_filters)):
        n = n_section_states(chain_sections(chain, dt))
        out += [f"{tag}{k}_{a}" for a in ("p", "q", "r") for k in range(1, n + 1)]
    return tuple(out)


def _filtered_rates(xf, rates, dt, gyro_filters, d_filters):
    """``(rates P and I see, rates D sees, next filter states)``: each axis through the gyro
    chain, then the D chain (states ordered as :func:`filter_state_names`)."""
    g_secs, d_secs = chain_sections(gyro_filters, dt), chain_sections(d_filters, dt)
    ng, nd = n_section_states(g_secs), n_section_states(d_secs)
    if not ng + nd:
        return rates, rates, ca.SX(0, 1)
    seen, d_seen, g_next, d_next = [], [], [], []
    for i in range(3):
        y, sg = apply_sections(g_secs, [xf[i * ng + k] for k in range(ng)], rates[i])
        yd, sd = apply_sections(d_secs, [xf[3 * ng + i * nd + k] for k in range(nd)], y)
        seen.append(y)
        d_seen.append(yd)
        g_next += sg
        d_next += sd
    return ca.vertcat(*seen), ca.vertcat(*d_seen), ca.vertcat(*(g_next + d_next))


D_TERMS = ("measurement", "error")
"""Where the rate D term acts: on the measured rate (PX4, Betaflight) or on the rate error
(ArduPilot's ``AC_PID``)."""

YAW_TORQUE_STATE = "lpf_torque_yaw"
"""Controller state of the optional yaw torque low-pass [N m] (PX4 ``MC_YAW_TQ_CUTOFF``)."""


def fc_update(state, angles, rates, setpoint, gains, fc, dt, smooth_width=None,
              torque_offset=None, d_term="measurement", yaw_torque_cutoff_hz=0.0,
              reciprocal=None, gyro_filters=(), d_filters=()):
    """One FC period of the cascaded loop (symbolic).

    Parameters
    ----------
    state : vector
        :data:`CONTROLLER_STATES`, then :data:`YAW_TORQUE_STATE` when
        ``yaw_torque_cutoff_hz > 0``, then the filter states (:func:`filter_state_names`).
    angles : 3-vector
        Measured roll, pitch, yaw [rad].
    rates : 3-vector
        Measured rates [rad/s].
    setpoint : 4-vector
        Desired roll, pitch, yaw [rad] and total thrust [N].
    gains : 18-vector
        :data:`GAIN_NAMES`.
    fc : vector
        :data:`FC_NAMES`.
    dt : float
        Loop period [s].
    smooth_width : float or None
        Smooth saturations for optimisation (width in N, scaled for the other limits).
    torque_offset : 3-vector, optional
        Added to the torque commands before the mixer (the loop opened for margins); the
        returned ``torque`` is the FC's own.
    d_term : {"measurement", "error"}
        The D term differentiates the low-passed measured rate (``-K_d d/dt LPF(w)``), or the
        low-passed rate error (``K_d d/dt LPF(w_sp - w)``, ArduPilot's ``AC_PID``).
    yaw_torque_cutoff_hz : float
        Cutoff [Hz] of a first-order low-pass on the yaw torque output (PX4's
        ``MC_YAW_TQ_CUTOFF``: ``y += a (tau - y)``, ``a = w / (w + 1)``, the filtered value is
        the output); 0 for none.
    reciprocal : callable, optional
        Passed to :func:`mix`.
    gyro_filters : tuple of stages
        The firmware's gyro chain ``(kind, cutoff_hz[, q])`` (:mod:`model.filters`) on the
        measured rates that P, I and D see (not the angles: those come from the estimator).
    d_filters : tuple of stages
        Stages on the D path after the gyro chain, besides the gains' own PT1 at ``d_cutoff_hz``.

    Returns
    -------
    state_next, thrust_sp (4), rate_sp (3), torque (3)
    """
    g = ca.reshape(gains, len(_AXIS_FIELDS), 3)  # column per axis
    k_ang, k_p, k_i, k_d, f_c, k_ff = (g[i, :].T for i in range(len(_AXIS_FIELDS)))
    mixer = ca.reshape(fc[:16], 4, 4).T
    t_min, t_max = fc[16], fc[17]
    rate_max, i_lim = fc[18:21], fc[21:24]
    w_rate = None if smooth_width is None else 0.02 * smooth_width
    w_torque = None if smooth_width is None else 0.01 * smooth_width

    err = setpoint[:3] - angles
    yaw_err = err[2] - 2 * ca.pi * ca.floor((err[2] + ca.pi) / (2 * ca.pi))
    err = ca.vertcat(err[0], err[1], yaw_err)
    rate_sp = clip(k_ang * err, -rate_max, rate_max, w_rate)

    if d_term not in D_TERMS:
        raise InputError(f"expected one of {D_TERMS}, got {d_term!r}", field="d_term")
    integ, lpf = state[:3], state[3:6]
    n_fixed = 7 if yaw_torque_cutoff_hz > 0 else 6
    rates, d_rates, filt_next = _filtered_rates(state[n_fixed:], rates, dt, gyro_filters, d_filters)
    omega = 2 * ca.pi * f_c * dt
    alpha = omega / (omega + 1)
    d_input = d_rates if d_term == "measurement" else d_rates - rate_sp
    lpf_next = lpf + alpha * (d_input - lpf)
    d_rate = (lpf_next - lpf) * (1.0 / dt)
    rate_err = rate_sp - rates
    torque = k_p * rate_err + integ + k_ff * rate_sp - k_d * d_rate
    integ_next = clip(integ + k_i * rate_err * dt, -i_lim, i_lim, w_torque)
    state_next = ca.vertcat(integ_next, lpf_next)
    if yaw_torque_cutoff_hz > 0:
        w_y = 2 * math.pi * float(yaw_torque_cutoff_hz) * dt
        yaw = state[6] + (w_y / (w_y + 1)) * (torque[2] - state[6])
        torque = ca.vertcat(torque[0], torque[1], yaw)
        state_next = ca.vertcat(state_next, yaw)
    state_next = ca.vertcat(state_next, filt_next)
    applied = torque if torque_offset is None else torque + torque_offset
    thrust_sp = mix(mixer, setpoint[3], applied, t_min, t_max, smooth_width, reciprocal)
    return state_next, thrust_sp, rate_sp, torque
