"""The NLP's per-axis loop model: ``|1 + L_i|^2`` on a frequency grid, symbolic (CasADi)."""

from __future__ import annotations

import casadi as ca
import numpy as np

from quadtune.model import AXES, PARAM_NAMES, FCConfig, PhysicalParams
from quadtune.model.filters import chain_sections

__all__ = ["torque_effectiveness", "axis_sensitivity"]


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


def _sections_response(secs, zc, zs):
    """The sections' response (:func:`quadtune.model.filters.chain_sections`) at ``z = zc + j zs``
    on the unit circle (``z^-1`` its conjugate), as a (re, im) pair."""
    zi = [(1.0, 0.0), (zc, -zs), (zc * zc - zs * zs, -2 * zc * zs)]   # z^0, z^-1, z^-2
    out = _c(1.0)
    for b, a in secs:
        num = _cadd(*[_cscale(bk, zi[k]) for k, bk in enumerate(b)])
        den = _cadd(*[_cscale(ak, zi[k]) for k, ak in enumerate(a)])
        out = _cmul(out, _cdiv(num, den))
    return out


def axis_sensitivity(p, gains, kappa, zc, zs, dt, gyro_filters=(), d_filters=()):
    """``|1 + L_i(e^{j w dt})|^2`` of each axis on a frequency grid (symbolic, per-axis model).

    A per-axis approximation of the loop opened at the plant input, for the NLP: the motor's
    discrete first-order lag behind the interpolated command delay, trapezoidal integration of
    torque to rate and of rate to angle, and the FC's discrete angle P, rate PID (integrator
    ``K_i dt / (z - 1)``, D on the PT1-filtered rate) and feed-forward, the rate measured
    through the firmware's filter chains. The verified margins are
    computed on the exact linearisation afterwards (:mod:`quadtune.tuning.margins`).

    Parameters
    ----------
    p : casadi vector
        Physical parameters (:data:`quadtune.model.PARAM_NAMES`).
    gains : casadi vector
        Gains (:data:`quadtune.model.GAIN_NAMES`).
    kappa : casadi vector (3,)
        :func:`torque_effectiveness`.
    zc, zs : casadi vectors (n,)
        ``cos(w dt)``, ``sin(w dt)`` of the grid.
    dt : float
        FC period [s].
    gyro_filters, d_filters : tuple of stages
        The model's gyro chain and further D-path stages
        (:attr:`quadtune.model.ModelOptions.gyro_filters`): the rate P and I see is the gyro
        chain's output, D's goes on through the D stages.

    Returns
    -------
    casadi vector (3 n,)
        Roll's n values, then pitch's, then yaw's.
    """
    pv = {n: p[PARAM_NAMES.index(n)] for n in ("ixx", "iyy", "izz", "tau_motor", "delay")}
    a = ca.exp(-dt / pv["tau_motor"])
    s = pv["delay"] / dt
    k0 = ca.floor(s)
    w = s - k0
    f_gyro = _sections_response(chain_sections(gyro_filters, dt), zc, zs)
    f_d = _cmul(f_gyro, _sections_response(chain_sections(d_filters, dt), zc, zs))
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
        err = _cadd(rate_sp, _cscale(-1, _cmul(f_gyro, p_rate)))
        pi_gain = _cadd(_c(k_p), _cdiv(_c(k_i * dt), _cadd(z, _c(-1))))
        d_term = _cmul(_cdiv(_cscale(k_d * alpha / dt, _cadd(z, _c(-1))), _cadd(z, _c(alpha - 1))),
                       _cmul(f_d, p_rate))
        torque = _cadd(_cmul(pi_gain, err), _cscale(k_ff, rate_sp), _cscale(-1, d_term))
        one_plus_l = _cadd(_c(1), _cscale(-1, torque))
        vals = one_plus_l[0] ** 2 + one_plus_l[1] ** 2
        out.append(vals)
    return ca.vertcat(*out)
