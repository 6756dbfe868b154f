"""Independent plain-numpy reference of the quadtune model (no CasADi).

Written from the paper's equations (eqs 2-6, 13-16) and the conventions stated in the module
docstrings of ``model.dynamics``, ``model.geometry``, ``model.controller``, ``model.closed_loop``
and ``model.params``; only the *name tuples* are imported from the model so that every vector is
indexed by name. Everything here is ordinary float arithmetic so that it can serve as a check of
the symbolic model.

Conventions (restated so the derivations below can be read on their own):

* body axes x forward, y right, z down; world NED; Z-Y-X Euler angles roll ``phi``, pitch
  ``theta``, yaw ``psi``; ``R`` maps body to world; thrust along body -z.
* a rotor at ``(x_i, y_i)`` with thrust ``T_i``: roll torque ``-y_i T_i``, pitch torque
  ``+x_i T_i``, yaw torque ``C_M spin_i T_i`` (``spin = +1`` counter-clockwise seen from above).
* a counter-clockwise rotor (seen from above) has its angular velocity along body -z, so the
  rotors' body-z angular momentum is ``h_z = -J sum(spin_i w_i)``, ``w_i = sqrt(T_i / C)``.
"""

from __future__ import annotations

import math

import numpy as np

from quadtune.model.closed_loop import OUTPUT_NAMES
from quadtune.model.controller import AXES, CONTROLLER_STATES, FC_NAMES, GAIN_NAMES
from quadtune.model.dynamics import PLANT_STATES, RIGID_BODY_STATES
from quadtune.model.params import PARAM_NAMES

N_MOTORS = 4
MOTORS = tuple(range(1, N_MOTORS + 1))

_PI = {n: i for i, n in enumerate(PARAM_NAMES)}
_GI = {n: i for i, n in enumerate(GAIN_NAMES)}
_FI = {n: i for i, n in enumerate(FC_NAMES)}
_XI = {n: i for i, n in enumerate(RIGID_BODY_STATES)}
_PLI = {n: i for i, n in enumerate(PLANT_STATES)}
_OI = {n: i for i, n in enumerate(OUTPUT_NAMES)}
_CI = {n: i for i, n in enumerate(CONTROLLER_STATES)}

POS = [_XI[n] for n in ("x", "y", "z")]
VEL = [_XI[n] for n in ("vx", "vy", "vz")]
ANG = [_XI[n] for n in ("roll", "pitch", "yaw")]
RATE = [_XI[n] for n in ("p", "q", "r")]
THRUST_STATES = [_PLI[f"thrust_{i}"] for i in MOTORS]


# --------------------------------------------------------------------------------------------
# parameter access
# --------------------------------------------------------------------------------------------
class Params:
    """Named view of a flat physical parameter vector (ordered as ``PARAM_NAMES``)."""

    def __init__(self, v):
        v = np.asarray(v, dtype=float).ravel()
        if v.size != len(PARAM_NAMES):
            raise ValueError(f"expected {len(PARAM_NAMES)} parameters, got {v.size}")
        self.v = v

    def __getattr__(self, name):
        try:
            return float(self.v[_PI[name]])
        except KeyError:
            raise AttributeError(name) from None

    def motor(self, prefix):
        return np.array([self.v[_PI[f"{prefix}_{i}"]] for i in MOTORS], dtype=float)

    def inertia(self):
        """Symmetric inertia tensor; the vector's ``ixy`` etc. are the tensor entries."""
        ixx, iyy, izz = self.ixx, self.iyy, self.izz
        ixy, ixz, iyz = self.ixy, self.ixz, self.iyz
        return np.array([[ixx, ixy, ixz], [ixy, iyy, iyz], [ixz, iyz, izz]])


def hover_thrust(params_vector):
    """Per-motor thrusts giving total thrust ``m g`` and zero body torque."""
    p = _as_params(params_vector)
    A = np.zeros((4, N_MOTORS))
    for i in range(N_MOTORS):
        e = np.zeros(N_MOTORS)
        e[i] = 1.0
        u, tau = wrench(e, p)
        A[:, i] = [u, *tau]
    return np.linalg.lstsq(A, np.array([p.mass * p.g, 0.0, 0.0, 0.0]), rcond=None)[0]


def _as_params(params_vector):
    return params_vector if isinstance(params_vector, Params) else Params(params_vector)


# --------------------------------------------------------------------------------------------
# kinematics
# --------------------------------------------------------------------------------------------
def rot_x(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def rot_y(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def rot_z(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def rotation_matrix(phi, theta, psi):
    """Body-to-world rotation for Z-Y-X Euler angles: yaw, then pitch, then roll."""
    return rot_z(psi) @ rot_y(theta) @ rot_x(phi)


def euler_rates_from_body_rates(phi, theta, w):
    """``(phi', theta', psi')`` from body rates ``w = (p, q, r)``.

    From ``w = phi' e_x + Rx(phi)^T theta' e_y + Rx(phi)^T Ry(theta)^T psi' e_z`` (the angular
    velocity of the Z-Y-X sequence expressed in body axes), solved for the Euler rates.
    """
    p, q, r = w
    # body-axis images of the intermediate axes
    ey_b = rot_x(phi).T @ np.array([0.0, 1.0, 0.0])
    ez_b = rot_x(phi).T @ rot_y(theta).T @ np.array([0.0, 0.0, 1.0])
    E = np.column_stack([np.array([1.0, 0.0, 0.0]), ey_b, ez_b])  # w = E (phi', theta', psi')
    return np.linalg.solve(E, np.array([p, q, r], dtype=float))


# --------------------------------------------------------------------------------------------
# forces and torques
# --------------------------------------------------------------------------------------------
def _cross(a, b) -> np.ndarray:
    """The cross product a x b of two 3-vectors: ``np.cross``'s arithmetic in the same order
    (the same bits), without its axis handling, which took 60 % of a simulation."""
    return np.array([a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2],
                     a[0] * b[1] - a[1] * b[0]], dtype=float)


def wrench(thrust, params_vector):
    """Total thrust [N] and body torques (roll, pitch, yaw) [N m] from the four motor thrusts."""
    p = _as_params(params_vector)
    t = np.asarray(thrust, dtype=float).ravel()
    rx, ry, spin = p.motor("rx"), p.motor("ry"), p.motor("spin")
    u = float(np.sum(t))
    tau = np.zeros(3)
    for i in range(N_MOTORS):
        # force (0, 0, -T) applied at (rx, ry, 0): r x F = (-ry T, rx T, 0)
        tau += _cross([rx[i], ry[i], 0.0], [0.0, 0.0, -t[i]])
        tau[2] += p.c_m * spin[i] * t[i]
    return u, tau


def rotor_momentum_z(thrust, params_vector):
    """Body-z angular momentum of the rotors [kg m^2/s] (CCW rotor spins about -z)."""
    p = _as_params(params_vector)
    t = np.asarray(thrust, dtype=float).ravel()
    speeds = np.sqrt(t / p.k_thrust)
    return -p.j_rotor * float(np.dot(p.motor("spin"), speeds))


# --------------------------------------------------------------------------------------------
# rigid body and plant
# --------------------------------------------------------------------------------------------
def rigid_body_rhs(x, thrust, params_vector, rotational="paper", translation=True):
    """Derivative of the 12 rigid-body states (ordered as ``RIGID_BODY_STATES``)."""
    p = _as_params(params_vector)
    x = np.asarray(x, dtype=float).ravel()
    dx = np.zeros(len(RIGID_BODY_STATES))
    phi, theta, psi = x[ANG]
    rates = x[RATE]
    u, tau = wrench(thrust, p)
    hz = rotor_momentum_z(thrust, p)

    if translation:
        v = x[VEL]
        R = rotation_matrix(phi, theta, psi)
        force = p.mass * p.g * np.array([0.0, 0.0, 1.0]) + R @ np.array([0.0, 0.0, -u]) - p.drag * v
        dx[POS] = v
        dx[VEL] = force / p.mass

    if rotational == "paper":
        # eqs (14)-(16); the rate states are the Euler-angle rates, J Omega = h_z
        dphi, dtheta, dpsi = rates
        ixx, iyy, izz = p.ixx, p.iyy, p.izz
        ddphi = dtheta * dpsi * (iyy - izz) / ixx - dtheta * hz / ixx + tau[0] / ixx
        ddtheta = dphi * dpsi * (izz - ixx) / iyy + dphi * hz / iyy + tau[1] / iyy
        ddpsi = dtheta * dphi * (ixx - iyy) / izz + tau[2] / izz
        dx[ANG] = rates
        dx[RATE] = [ddphi, ddtheta, ddpsi]
    elif rotational == "newton_euler":
        # eq (3) in body axes with rotor momentum: I w' = tau - w x (I w) - w x h_r
        I = p.inertia()
        w = rates
        h_r = np.array([0.0, 0.0, hz])
        dw = np.linalg.solve(I, tau - _cross(w, I @ w) - _cross(w, h_r))
        dx[ANG] = euler_rates_from_body_rates(phi, theta, w)
        dx[RATE] = dw
    else:
        raise ValueError(f"unknown rotational form {rotational!r}")
    return dx


def plant_rhs(x, target, params_vector, rotational="paper", translation=True):
    """Derivative of the 16 plant states: rigid body driven by the thrust states + motor lag."""
    p = _as_params(params_vector)
    x = np.asarray(x, dtype=float).ravel()
    n_rb = len(RIGID_BODY_STATES)
    thrust = x[THRUST_STATES]
    dx = np.zeros(len(PLANT_STATES))
    dx[:n_rb] = rigid_body_rhs(x[:n_rb], thrust, p, rotational, translation)
    dx[THRUST_STATES] = (np.asarray(target, dtype=float) - thrust) / p.tau_motor
    return dx


def rk4(f, x, u, dt, n_substeps=1):
    """Classical Runge-Kutta, ``n_substeps`` steps of ``x' = f(x, u)`` over ``dt``, ``u`` held."""
    x = np.asarray(x, dtype=float).copy()
    h = dt / n_substeps
    for _ in range(n_substeps):
        k1 = f(x, u)
        k2 = f(x + 0.5 * h * k1, u)
        k3 = f(x + 0.5 * h * k2, u)
        k4 = f(x + h * k3, u)
        x = x + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
    return x


# --------------------------------------------------------------------------------------------
# flight controller
# --------------------------------------------------------------------------------------------
def _clip(v, lo, hi):
    return min(max(v, lo), hi)


def wrap_pi(a):
    """Angle wrapped to (-pi, pi]."""
    return math.atan2(math.sin(a), math.cos(a))


def mixer_from_fc(fc_vector):
    fc = np.asarray(fc_vector, dtype=float).ravel()
    return np.array([[fc[_FI[f"mixer_{i}{j}"]] for j in range(1, 5)] for i in range(1, 5)])


def mix(mixer, throttle, torque, t_min, t_max):
    """Attitude first, then collective (hard limits), as ``model.controller.mix`` documents.

    ``d = M[:, 1:] tau`` is scaled uniformly when its spread ``max d - min d`` exceeds
    ``t_max - t_min``; then the throttle is clipped to the interval where every motor
    ``M[i, 0] throttle + d_i`` lies in ``[t_min, t_max]`` (``M[i, 0] > 0`` assumed).
    """
    M = np.asarray(mixer, dtype=float)
    d = M[:, 1:] @ np.asarray(torque, dtype=float)
    spread = float(np.max(d) - np.min(d))
    span = t_max - t_min
    if spread > span:
        d = d * (span / spread)
    col = M[:, 0]
    lo = max((t_min - d[i]) / col[i] for i in range(len(d)))
    hi = min((t_max - d[i]) / col[i] for i in range(len(d)))
    thr = min(max(throttle, lo), hi)
    # With equal entries in M[:, 0] (any symmetric X or + mixer) the interval [lo, hi] is never
    # empty after the scaling, so this final limit changes nothing; with unequal entries it can
    # be empty and the motors are then limited individually.
    return np.clip(col * thr + d, t_min, t_max)


def fc_update(state, angles, rates, setpoint, gains_vector, fc_vector, dt, d_on_error=False,
              yaw_tq_cutoff_hz=0.0):
    """One FC period (hard limits). Returns ``state_next, thrust_sp, rate_sp, torque``.

    ``state`` ordered as ``CONTROLLER_STATES`` (integrators roll/pitch/yaw, filtered p/q/r),
    then the filtered yaw torque when ``yaw_tq_cutoff_hz > 0``.

    ``d_on_error``: ArduPilot's AC_PID differentiates the (filtered) error instead of the
    measurement: ``D = K_d * d/dt PT1(w_sp - w)``. ``yaw_tq_cutoff_hz``: PX4's
    ``MC_YAW_TQ_CUTOFF``, an AlphaFilter (first order, ``alpha = w dt / (w dt + 1)``) on the yaw
    torque, whose new value is the output.
    """
    g = np.asarray(gains_vector, dtype=float).ravel()
    fc = np.asarray(fc_vector, dtype=float).ravel()
    s = np.asarray(state, dtype=float).ravel()
    s_next = s.copy()
    rate_sp = np.zeros(3)
    torque = np.zeros(3)
    integ_names = ("int_roll", "int_pitch", "int_yaw")
    lpf_names = ("lpf_p", "lpf_q", "lpf_r")
    for k, axis in enumerate(AXES):
        gk = {f: g[_GI[f"{axis}.{f}"]] for f in
              ("angle_p", "rate_p", "rate_i", "rate_d", "d_cutoff_hz", "rate_ff")}
        err = setpoint[k] - angles[k]
        if axis == "yaw":
            err = wrap_pi(err)
        wmax = fc[_FI[f"rate_max_{axis}"]]
        w_sp = _clip(gk["angle_p"] * err, -wmax, wmax)
        rate_sp[k] = w_sp
        e_rate = w_sp - rates[k]
        # PT1 on the measured rate, derivative of its output
        wc = 2.0 * math.pi * gk["d_cutoff_hz"] * dt
        a = wc / (wc + 1.0)
        lpf_old = s[_CI[lpf_names[k]]]
        if d_on_error:   # PT1 on the error, D term = + K_d * its derivative
            lpf_new = lpf_old + a * (e_rate - lpf_old)
            d_term = gk["rate_d"] * (lpf_new - lpf_old) / dt
        else:            # PT1 on the measurement, D term = - K_d * its derivative
            lpf_new = lpf_old + a * (rates[k] - lpf_old)
            d_term = -gk["rate_d"] * (lpf_new - lpf_old) / dt
        # with D on error the model stores the filtered (w - w_sp); this mirror stores the filtered
        # error: same magnitude, opposite sign
        integ = s[_CI[integ_names[k]]]
        torque[k] = gk["rate_p"] * e_rate + integ + gk["rate_ff"] * w_sp + d_term
        ilim = fc[_FI[f"i_limit_{axis}"]]
        s_next[_CI[integ_names[k]]] = _clip(integ + gk["rate_i"] * e_rate * dt, -ilim, ilim)
        s_next[_CI[lpf_names[k]]] = lpf_new
    if yaw_tq_cutoff_hz > 0:
        wy = 2.0 * math.pi * yaw_tq_cutoff_hz * dt
        filtered = s[len(CONTROLLER_STATES)] + wy / (wy + 1.0) * (torque[2] - s[len(CONTROLLER_STATES)])
        torque[2] = filtered
        s_next[len(CONTROLLER_STATES)] = filtered
    t_min, t_max = fc[_FI["fc_thrust_min"]], fc[_FI["fc_thrust_max"]]
    thrust_sp = mix(mixer_from_fc(fc), setpoint[3], torque, t_min, t_max)
    return s_next, thrust_sp, rate_sp, torque


# --------------------------------------------------------------------------------------------
# closed loop
# --------------------------------------------------------------------------------------------
def _opt(options, name, default):
    if options is None:
        return default
    if isinstance(options, dict):
        return options.get(name, default)
    return getattr(options, name, default)


def delay_weights(delay, dt, n_buf):
    """Linear-interpolation weights over ``(current, buf_1, ..., buf_n)`` for ``delay`` [s]."""
    s = min(max(delay / dt, 0.0), float(n_buf))
    return np.array([max(0.0, 1.0 - abs(s - j)) for j in range(n_buf + 1)])


def closed_loop_simulate(params_vector, gains_vector, fc_vector, setpoints, x0=None, options=None):
    """Closed-loop simulation mirroring ``model.closed_loop.ClosedLoop.simulate``.

    Per FC period ``k``: the FC reads the plant's angles and rates, forms thrust setpoints and
    motor commands ``cmd = (T_sp - T_min)/(T_max - T_min)``; the outputs of step ``k`` are taken
    at its start. The command reaching the motors is delayed through a buffer of
    ``delay_steps`` past commands (linear interpolation of ``delay`` [s]), turned back into
    thrust, corrected by the motor gain/offset, limited to the motor range and held while the
    plant (rigid body + motor lag) is integrated over the period by RK4 substeps.

    ``x0`` (optional) is ordered as the model's state: plant (16), buffer (``delay_steps`` x 4,
    newest first), controller (6). By default: level, at rest, motors at the hover thrust, the
    buffer holding the commands that keep the motors there, controller at zero. ``options`` is
    a ``ModelOptions`` or a dict of its fields.

    Returns ``(Y, X)``: ``Y`` (N, len(OUTPUT_NAMES)), ``X`` (N + 1, nx).
    """
    p = _as_params(params_vector)
    fc = np.asarray(fc_vector, dtype=float).ravel()
    rotational = _opt(options, "rotational", "paper")
    rate_hz = _opt(options, "loop_rate_hz", 500.0)
    n_sub = int(_opt(options, "n_substeps", 1))
    n_buf = int(_opt(options, "delay_steps", 0))
    translation = bool(_opt(options, "translation", True))
    d_on_error = _opt(options, "d_term", "measurement") == "error"
    yaw_tq = float(_opt(options, "yaw_torque_cutoff_hz", 0.0))
    dt = 1.0 / rate_hz
    sp = np.asarray(setpoints, dtype=float)
    n_steps = sp.shape[0]

    n_pl = len(PLANT_STATES)
    n_ctl = len(CONTROLLER_STATES) + (1 if yaw_tq > 0 else 0)
    nx = n_pl + N_MOTORS * n_buf + n_ctl

    fc_tmin, fc_tmax = fc[_FI["fc_thrust_min"]], fc[_FI["fc_thrust_max"]]
    if x0 is None:
        hover = hover_thrust(p)
        x0 = np.zeros(nx)
        x0[THRUST_STATES] = hover
        # the buffered (past) commands are those under which the motors produce the hover
        # thrust: the inverse of the motor map below (plant range, gain, offset)
        t_cmd = (hover - p.motor("offset")) / p.motor("gain")
        cmd_hover = (t_cmd - p.thrust_min) / (p.thrust_max - p.thrust_min)
        x0[n_pl:n_pl + N_MOTORS * n_buf] = np.tile(cmd_hover, n_buf)
    x = np.asarray(x0, dtype=float).ravel().copy()
    if x.size != nx:
        raise ValueError(f"x0 has {x.size} entries, expected {nx}")

    gain, offset = p.motor("gain"), p.motor("offset")
    weights = delay_weights(p.delay, dt, n_buf) if n_buf else np.array([1.0])

    def f(xp, target):
        return plant_rhs(xp, target, p, rotational, translation)

    X = np.zeros((n_steps + 1, nx))
    Y = np.zeros((n_steps, len(OUTPUT_NAMES)))
    X[0] = x
    for k in range(n_steps):
        plant = x[:n_pl]
        buf = x[n_pl:n_pl + N_MOTORS * n_buf].reshape(n_buf, N_MOTORS)
        ctl = x[n_pl + N_MOTORS * n_buf:]
        angles = plant[[_PLI[n] for n in ("roll", "pitch", "yaw")]]
        rates = plant[[_PLI[n] for n in ("p", "q", "r")]]
        ctl_next, thrust_sp, rate_sp, torque = fc_update(ctl, angles, rates, sp[k], gains_vector,
                                                         fc, dt, d_on_error, yaw_tq)
        cmd = (thrust_sp - fc_tmin) / (fc_tmax - fc_tmin)

        # delayed command: hat-function interpolation over (current, buf_1..buf_n)
        history = np.vstack([cmd[None, :], buf]) if n_buf else cmd[None, :]
        cmd_applied = weights @ history
        # command -> thrust through the motor's range, calibration error, motor limits
        t_cmd = p.thrust_min + cmd_applied * (p.thrust_max - p.thrust_min)
        target = np.clip(gain * t_cmd + offset, p.thrust_min, p.thrust_max)

        y = np.zeros(len(OUTPUT_NAMES))
        for n in ("roll", "pitch", "yaw", "p", "q", "r", "x", "y", "z"):
            y[_OI[n]] = plant[_PLI[n]]
        for i, n in enumerate(("p_sp", "q_sp", "r_sp")):
            y[_OI[n]] = rate_sp[i]
        for i in range(N_MOTORS):
            y[_OI[f"thrust_{i + 1}"]] = plant[THRUST_STATES[i]]
            y[_OI[f"cmd_{i + 1}"]] = cmd[i]
        for i, n in enumerate(("torque_roll", "torque_pitch", "torque_yaw")):
            y[_OI[n]] = torque[i]
        Y[k] = y

        plant_next = rk4(f, plant, target, dt, n_sub)
        buf_next = np.vstack([cmd[None, :], buf[:-1]]) if n_buf else buf
        x = np.concatenate([plant_next, buf_next.ravel(), ctl_next])
        X[k + 1] = x
    return Y, X


# --------------------------------------------------------------------------------------------
# TEMA
# --------------------------------------------------------------------------------------------
def tema(signal, alpha):
    """Triple EMA ``3 E1 - 3 E2 + E3`` of a (N, n) signal, EMAs started at the first sample."""
    x = np.asarray(signal, dtype=float)
    if x.ndim == 1:
        x = x[:, None]
    e1 = x[0].copy()
    e2 = x[0].copy()
    e3 = x[0].copy()
    out = np.zeros_like(x)
    for k in range(x.shape[0]):
        e1 = e1 + alpha * (x[k] - e1)
        e2 = e2 + alpha * (e1 - e2)
        e3 = e3 + alpha * (e2 - e3)
        out[k] = 3.0 * e1 - 3.0 * e2 + e3
    return out
