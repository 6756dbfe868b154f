"""Symbolic (CasADi) rigid-body, motor and filter dynamics.

Conventions: body axes x forward, y right, z down; world axes north, east, down (NED). Euler
angles roll ``phi``, pitch ``theta``, yaw ``psi`` (Z-Y-X), rotation matrix ``R`` of the
paper's eq. (4) maps body to world. Thrust acts along body -z.

Two forms of the rotational dynamics, chosen by ``rotational=``:

``"paper"``
    Eqs (14)-(16): Euler-angle accelerations from the torques with the small-angle coupling
    terms and the rotor gyroscopic term ``J Omega``; the rate states are the Euler-angle rates
    and only the diagonal of the inertia is used.
``"newton_euler"``
    Eq. (3) in body axes with the full inertia tensor, ``I w' = tau - w x (I w) - w x h_r``
    (``h_r`` the rotors' angular momentum), and the Euler kinematics ``eta' = W^-1 w``
    (eqs 5-6); the rate states are the body rates ``p, q, r``.

Translational dynamics follow eq. (2)/(4) directly, ``m v' = m g e_z + R (0, 0, -u) - c v``
(eq. 8 of the paper has a typo).
"""

from __future__ import annotations

import casadi as ca

from .params import N_MOTORS, PARAM_NAMES

__all__ = ["ParamView", "RIGID_BODY_STATES", "PLANT_STATES", "rigid_body_rhs", "motor_rhs",
           "wrench", "rotor_momentum", "rk4", "rotation_matrix", "ROTATIONAL_FORMS",
           "tema_function", "smooth_max", "smooth_min", "clip"]

ROTATIONAL_FORMS = ("paper", "newton_euler")

RIGID_BODY_STATES = ("x", "y", "z", "vx", "vy", "vz", "roll", "pitch", "yaw", "p", "q", "r")
"""Rigid-body state names: position [m], velocity [m/s], Euler angles [rad], rates [rad/s]."""

PLANT_STATES = RIGID_BODY_STATES + tuple(f"thrust_{i}" for i in range(1, N_MOTORS + 1))
"""Plant state names: the rigid body and the motor thrusts [N]."""


class ParamView:
    """Named access to the entries of a (symbolic or numeric) physical parameter vector.

    Parameters
    ----------
    p : casadi.SX, MX or DM
        The parameter vector (:data:`model.params.PARAM_NAMES`).
    reciprocal : callable, optional
        ``v -> 1 / v`` for :meth:`inv` and :meth:`solve_inertia` (default: the expression
        ``1 / v``). A rollout passes one that returns a held symbol, so that products with it
        stay products (CasADi turns ``x * (1 / v)`` back into ``x / v``).
    """

    def __init__(self, p, reciprocal=None):
        self._p = p
        self._inv = {}
        self._reciprocal = reciprocal

    def __getattr__(self, name):
        if name.startswith("_"):
            raise AttributeError(name)
        return self._p[PARAM_NAMES.index(name)]

    def inv(self, name):
        """``1 / name``, built once so that every use shares one expression node."""
        if name not in self._inv:
            v = getattr(self, name)
            self._inv[name] = 1 / v if self._reciprocal is None else self._reciprocal(v)
        return self._inv[name]

    def motor(self, prefix):
        """The four per-motor entries ``prefix_1..prefix_4`` as a column."""
        return ca.vertcat(*[self._p[PARAM_NAMES.index(f"{prefix}_{i}")]
                            for i in range(1, N_MOTORS + 1)])

    def inertia(self):
        """The inertia tensor as a 3x3 matrix."""
        return ca.vertcat(ca.horzcat(self.ixx, self.ixy, self.ixz),
                          ca.horzcat(self.ixy, self.iyy, self.iyz),
                          ca.horzcat(self.ixz, self.iyz, self.izz))

    def solve_inertia(self, rhs):
        """``I^-1 rhs``: solved with the inertia tensor, or with its inverse made once by the
        ``reciprocal`` of the constructor (given a matrix, it returns the inverse)."""
        if self._reciprocal is None:
            return ca.solve(self.inertia(), rhs)
        if "inertia" not in self._inv:
            self._inv["inertia"] = self._reciprocal(self.inertia())
        return self._inv["inertia"] @ rhs


def smooth_max(a, b, width):
    """Smooth ``max(a, b)``: ``(a + b + sqrt((a - b)^2 + width^2)) / 2``."""
    return 0.5 * (a + b + ca.sqrt((a - b) ** 2 + width ** 2))


def smooth_min(a, b, width):
    """Smooth ``min(a, b)``."""
    return 0.5 * (a + b - ca.sqrt((a - b) ** 2 + width ** 2))


def clip(x, lo, hi, smooth_width=None):
    """``x`` limited to ``[lo, hi]``, hard (``fmin``/``fmax``) or smooth when a width is given."""
    if smooth_width is None:
        return ca.fmin(ca.fmax(x, lo), hi)
    return smooth_min(smooth_max(x, lo, smooth_width), hi, smooth_width)


def rotation_matrix(phi, theta, psi):
    """Body-to-world rotation ``R`` of the paper's eq. (4) (Z-Y-X Euler angles)."""
    cf, sf, ct, st, cp, sp = ca.cos(phi), ca.sin(phi), ca.cos(theta), ca.sin(theta), ca.cos(psi), ca.sin(psi)
    return ca.vertcat(
        ca.horzcat(cp * ct, cp * st * sf - sp * cf, cp * st * cf + sp * sf),
        ca.horzcat(sp * ct, sp * st * sf + cp * cf, sp * st * cf - sf * cp),
        ca.horzcat(-st, ct * sf, ct * cf))


def wrench(thrust, p: ParamView):
    """Total thrust [N] and body torques (roll, pitch, yaw) [N m] from the motor thrusts.

    The allocation of :func:`model.geometry.allocation_matrix`, written with the (possibly
    symbolic) rotor positions, spins and ``C_M`` of the parameter vector.
    """
    rx, ry, spin = p.motor("rx"), p.motor("ry"), p.motor("spin")
    u = ca.sum1(thrust)
    tau = ca.vertcat(-ca.dot(ry, thrust), ca.dot(rx, thrust), p.c_m * ca.dot(spin, thrust))
    return u, tau


def rotor_momentum(thrust, p: ParamView):
    """Body-z angular momentum of the rotors ``h_z = J Omega`` [kg m^2/s].

    ``Omega = -sum(spin_i w_i)`` with ``w_i = sqrt(T_i / C + 1e-9)``: a counter-clockwise rotor
    (seen from above) spins about body -z. The 1e-9 rad^2/s^2 keeps the derivative finite at
    zero thrust (slope ~3e4 there: scale gradients accordingly when a motor sits at 0 N).
    """
    w = ca.sqrt(ca.fmax(thrust, 0) * p.inv("k_thrust") + 1e-9)
    return -p.j_rotor * ca.dot(p.motor("spin"), w)


def rigid_body_rhs(x, thrust, p: ParamView, rotational: str = "paper", translation: bool = True):
    """Time derivative of the rigid-body state (:data:`RIGID_BODY_STATES`).

    Parameters
    ----------
    x : casadi.SX or MX, 12 entries
        Rigid-body state.
    thrust : casadi.SX or MX, 4 entries
        Motor thrusts [N].
    p : ParamView
        Physical parameters.
    rotational : {"paper", "newton_euler"}
        Form of the rotational dynamics (see the module docstring).
    translation : bool
        Integrate position and velocity; when False their derivatives are zero (the stand).
    """
    if rotational not in ROTATIONAL_FORMS:
        raise ValueError(f"rotational must be one of {ROTATIONAL_FORMS}, got {rotational!r}")
    vel, eta, rates = x[3:6], x[6:9], x[9:12]
    phi, theta, psi = eta[0], eta[1], eta[2]
    u, tau = wrench(thrust, p)
    hz = rotor_momentum(thrust, p)

    if translation:
        r3 = ca.vertcat(ca.cos(psi) * ca.sin(theta) * ca.cos(phi) + ca.sin(psi) * ca.sin(phi),
                        ca.sin(psi) * ca.sin(theta) * ca.cos(phi) - ca.cos(psi) * ca.sin(phi),
                        ca.cos(theta) * ca.cos(phi))
        inv_m = p.inv("mass")
        acc = ca.vertcat(0, 0, p.g) - (u * inv_m) * r3 - (p.drag * inv_m) * vel
        pos_dot = vel
    else:
        acc = ca.DM.zeros(3)
        pos_dot = ca.DM.zeros(3)

    if rotational == "paper":
        # eqs (14)-(16): the rates are the Euler-angle rates (phi', theta', psi')
        fd, td, sd = rates[0], rates[1], rates[2]
        ixx, iyy, izz = p.ixx, p.iyy, p.izz
        jx, jy, jz = p.inv("ixx"), p.inv("iyy"), p.inv("izz")
        rates_dot = ca.vertcat(
            (td * sd * (iyy - izz) - td * hz + tau[0]) * jx,
            (fd * sd * (izz - ixx) + fd * hz + tau[1]) * jy,
            (td * fd * (ixx - iyy) + tau[2]) * jz)
        eta_dot = rates
    else:
        inertia = p.inertia()
        h = ca.vertcat(0, 0, hz)
        rates_dot = p.solve_inertia(tau - ca.cross(rates, inertia @ rates) - ca.cross(rates, h))
        pr, qr, rr = rates[0], rates[1], rates[2]
        sf, cf = ca.sin(phi), ca.cos(phi)
        a = qr * sf + rr * cf
        eta_dot = ca.vertcat(pr + a * ca.tan(theta), qr * cf - rr * sf, a / ca.cos(theta))
    return ca.vertcat(pos_dot, acc, eta_dot, rates_dot)


def motor_rhs(thrust, target, p: ParamView):
    """First-order motor lag: ``T' = (T_target - T) / tau_motor`` [N/s]."""
    return (target - thrust) * p.inv("tau_motor")


def rk4(f, x, u, dt, n_substeps: int = 1):
    """``n_substeps`` classical Runge-Kutta steps of ``x' = f(x, u)`` over ``dt`` with ``u`` held."""
    h = dt / n_substeps
    for _ in range(n_substeps):
        k1 = f(x, u)
        k2 = f(x + h / 2 * k1, u)
        k3 = f(x + h / 2 * k2, u)
        k4 = f(x + h * k3, u)
        x = x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    return x


def tema_function(n_channels: int = 4, name: str = "tema_step") -> ca.Function:
    """One step of a triple exponential moving average (TEMA) on ``n_channels`` signals.

    ``E1 = EMA(x)``, ``E2 = EMA(E1)``, ``E3 = EMA(E2)``, output ``3 E1 - 3 E2 + E3``, with
    ``EMA: y[k] = y[k-1] + alpha (x[k] - y[k-1])``. State: the three EMAs stacked.

    Returns
    -------
    casadi.Function
        ``(state[3n], x[n], alpha) -> (state_next[3n], y[n])``; start the state at ``x[0]``
        repeated three times to match the plain filter.
    """
    s = ca.SX.sym("state", 3 * n_channels)
    x = ca.SX.sym("x", n_channels)
    alpha = ca.SX.sym("alpha")
    e1, e2, e3 = s[:n_channels], s[n_channels:2 * n_channels], s[2 * n_channels:]
    e1 = e1 + alpha * (x - e1)
    e2 = e2 + alpha * (e1 - e2)
    e3 = e3 + alpha * (e2 - e3)
    y = 3 * e1 - 3 * e2 + e3
    return ca.Function(name, [s, x, alpha], [ca.vertcat(e1, e2, e3), y],
                       ["state", "x", "alpha"], ["state_next", "y"])
