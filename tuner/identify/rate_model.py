"""The rate-loop model of one axis in CasADi: sampled exactly at the log rate, built once per crop.

See :mod:`quadtune.identify.rate_loop` for the model and the fit.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass

import casadi as ca
import numpy as np

from quadtune.model.cache import StructureCache

from quadtune.identify import defaults as D

__all__ = ["PARAMETERS", "UNITS", "discretise_function", "step_function", "RateData",
           "RateProblem", "command_history"]

PARAMETERS = ("b", "tau", "d", "a", "c", "t_obs", "b_spin")
"""Rate-loop parameters, in the order of the CasADi parameter vector (``t_obs``: time constant of
the disturbance observer, see :func:`step_function`; ``b_spin``: the share of ``b`` that acts
without the motor lag, see :func:`discretise_function`)."""
UNITS = {"b": "deg/s^2 per unit command", "tau": "s", "d": "s", "a": "1/s", "c": "deg/s^2",
         "t_obs": "s", "b_spin": "deg/s^2 per unit command"}
"""Unit of each parameter."""


def _expm_ramp(p, h):
    """Response of the axis over ``h`` to a command ramp: ``(Phi, G0, G1, E)``.

    For ``u(t) = u0 + s t`` on ``0 <= t <= h`` and a constant extra acceleration ``q``:
    ``x(h) = Phi x(0) + G0 u0 + G1 s + E q`` with ``x = [w, m]``; the top rows of ``exp(M h)``
    for ``z = [w, m, u, s, 1]`` (Taylor series).
    """
    b, tau, a, k = p[0], p[1], p[3], p[6]
    m = ca.SX.zeros(5, 5)
    m[0, 0], m[0, 1], m[0, 2], m[0, 4] = -a, b - k, k, 1
    m[1, 1], m[1, 2] = -1 / tau, 1 / tau
    m[2, 3] = 1
    m = m * h
    term = ca.SX.eye(5)
    total = ca.SX.eye(5)
    for k in range(1, D.RATE_TAYLOR_ORDER + 1):
        term = ca.mtimes(term, m) / k
        total = total + term
    return total[:2, :2], total[:2, 2], total[:2, 3], total[:2, 4]


def discretise_function(n_buf: int) -> ca.Function:
    """``(p, dt) -> (Phi, W, E)``: the axis model sampled at the log period, exactly.

    The motor command is taken as linear between the logged samples (the FC updates it much
    faster than it logs) and reaches the motors ``d`` later. With ``d = (n + f) dt`` (``n`` whole
    periods, ``0 <= f < 1``) the period from sample ``k`` to ``k + 1`` sees, for its first
    ``f dt``, the ramp from ``u[k-n-1]`` to ``u[k-n]`` (from its point ``1 - f``) and then the ramp
    from ``u[k-n]`` to ``u[k-n+1]``. Exactly (ramp-input sampling):

        x[k+1] = Phi x[k] + sum_j W[:, j] u[k - j] + E c,   x = [w, m],  j = -1 .. n_buf - 1

    with ``c`` the bias [deg/s^2]. The rate sees ``(b - b_spin) m + b_spin u(t - d)``: ``b_spin``
    is the torque that follows the delayed command without the lag (on yaw the reaction torque
    of the rotors' spin-up, ``J_rotor dOmega/dt``, which is proportional to ``u - m``; 0 on roll
    and pitch, where the torque is thrust and thrust follows the lagged speed). Column 0 of ``W`` is ``j = -1``, the next sample, which only a
    delay below one period reaches. Unlike a held command, the ramp makes the prediction, and the
    cost, continuously differentiable in ``d`` also where ``d`` crosses a whole number of
    periods (a held command puts kinks there that stall Gauss-Newton).
    """
    p = ca.SX.sym("p", len(PARAMETERS))
    dt = ca.SX.sym("dt")
    s = p[2] / dt
    n = ca.floor(s)
    f = s - n
    phi, _, _, e = _expm_ramp(p, dt)
    phi_l, g0_l, g1_l, _ = _expm_ramp(p, (1 - f) * dt)       # last (1 - f) dt of the period
    _, g0_e, g1_e, _ = _expm_ramp(p, f * dt)                 # first f dt
    older = ca.mtimes(phi_l, f * g0_e - g1_e / dt)           # u[k - n - 1]
    middle = ca.mtimes(phi_l, (1 - f) * g0_e + g1_e / dt) + g0_l - g1_l / dt   # u[k - n]
    newer = g1_l / dt                                         # u[k - n + 1]
    zero = ca.SX.zeros(2, 1)
    columns = [ca.if_else(n == j + 1, newer, zero) + ca.if_else(n == j, middle, zero)
               + ca.if_else(n == j - 1, older, zero) for j in range(-1, n_buf)]
    return ca.Function("rate_discretise", [p, dt], [phi, ca.hcat(columns), e], ["p", "dt"],
                       ["Phi", "W", "E"])


def step_function(block: int = D.RATE_BLOCK) -> ca.Function:
    """``block`` log periods of the axis predictor with its disturbance observer.

    ``(x, v, g, gn, reset, phi, e, c, k_obs, obs) -> (x_next, y)`` with the state
    ``x = [w, m, rho, delta]``: predicted rate [deg/s], motor-lag state [1], the observer's
    low-passed one-step residual [deg/s] and the disturbance held over the current window
    [deg/s^2]. Per period (columns of ``block``): ``v`` (2) the response to the delayed commands
    (``W`` times the command history), ``g`` and ``gn`` the measured rate at the period's start
    and end [deg/s], ``reset`` 1 at a window start else 0; ``phi`` (2x2) and ``e`` (2) from
    :func:`discretise_function`, ``c`` the bias [deg/s^2], ``k_obs = exp(-dt / t_obs)`` the
    observer's pole and ``obs`` 1 to use the observer (0: ``delta = 0``).

    The observer runs over the whole crop on the measured gyro only: each period's one-step
    prediction from the measured ``g`` misses ``gn`` by the unmodelled acceleration times
    ``e[0]``; ``rho`` low-passes that miss with time constant ``t_obs``. At a window start the
    disturbance ``delta = rho / e[0]`` (from samples up to the start, none after it) is frozen
    and acts over the window like the bias: a constant disturbance torque per window (prop
    wash, gusts, a throttle-dependent trim torque). ``y`` holds the predicted rate at the end of
    each period [deg/s].
    """
    x = ca.SX.sym("x", 4)
    v = ca.SX.sym("v", 2, block)
    g = ca.SX.sym("g", 1, block)
    gn = ca.SX.sym("gn", 1, block)
    reset = ca.SX.sym("reset", 1, block)
    phi = ca.SX.sym("phi", 2, 2)
    e = ca.SX.sym("e", 2)
    c = ca.SX.sym("c")
    k_obs = ca.SX.sym("k_obs")
    obs = ca.SX.sym("obs")
    w, m, rho, delta = x[0], x[1], x[2], x[3]
    ys = []
    for k in range(block):
        w = reset[k] * g[k] + (1 - reset[k]) * w
        delta = reset[k] * obs * rho / e[0] + (1 - reset[k]) * delta
        one_step = phi[0, 0] * g[k] + phi[0, 1] * m + v[0, k] + e[0] * c
        rho = k_obs * rho + (1 - k_obs) * (gn[k] - one_step)
        w, m = (phi[0, 0] * w + phi[0, 1] * m + v[0, k] + e[0] * (c + delta),
                phi[1, 0] * w + phi[1, 1] * m + v[1, k] + e[1] * (c + delta))
        ys.append(w)
    return ca.Function("rate_step", [x, v, g, gn, reset, phi, e, c, k_obs, obs],
                       [ca.vertcat(w, m, rho, delta), ca.hcat(ys)],
                       ["x", "v", "g", "gn", "reset", "phi", "e", "c", "k_obs", "obs"],
                       ["x_next", "y"])


class RateProblem:
    """Predictions, residuals and their Jacobian over a crop of ``n`` steps (built once).

    The crop is padded to a multiple of the step function's block; padded periods have zero
    weight and their predictions are dropped.
    """

    _cache: StructureCache = StructureCache("rate-fit crop", D.RATE_CACHE_CAPACITY)

    @classmethod
    def get(cls, n: int, n_buf: int) -> "RateProblem":
        """The problem of a crop of ``n`` periods with ``n_buf`` delayed commands (cached)."""
        return cls._cache.get((n, n_buf), lambda: cls(n, n_buf))

    def __init__(self, n: int, n_buf: int):
        self.n = n
        blocks = -(-n // D.RATE_BLOCK)
        self.padded = blocks * D.RATE_BLOCK
        discretise = discretise_function(n_buf)
        rollout = step_function().mapaccum("rate_rollout", blocks)
        theta = ca.MX.sym("theta", len(PARAMETERS))
        scale = ca.MX.sym("scale", len(PARAMETERS))
        x0 = ca.MX.sym("x0", 4)
        u_hist = ca.MX.sym("u_hist", n_buf + 1, self.padded)
        g = ca.MX.sym("g", 1, self.padded + 1)
        reset = ca.MX.sym("reset", 1, self.padded)
        weight = ca.MX.sym("weight", 1, self.padded)
        dt = ca.MX.sym("dt")
        obs = ca.MX.sym("obs")
        p = theta * scale
        phi, w_in, e = discretise(p, dt)
        v = ca.mtimes(w_in, u_hist)
        k_obs = ca.exp(-dt / p[PARAMETERS.index("t_obs")])
        _, y = rollout(x0, v, g[:, :self.padded], g[:, 1:], reset, phi, e,
                       p[PARAMETERS.index("c")], k_obs, obs)
        r = ca.vec(weight * (y - g[:, 1:]))
        ins = [theta, scale, x0, u_hist, g, reset, weight, dt, obs]
        names = ["theta", "scale", "x0", "u_hist", "g", "reset", "weight", "dt", "obs"]
        self.predict_fn = ca.Function("rate_predict", ins, [y], names, ["y"])
        self.residual_fn = ca.Function("rate_residual", ins, [r], names, ["r"])
        self._graph = (ins, names, r, theta)
        self._selected: dict = {}
        self._lock = threading.Lock()

    def _selected_jacobian(self, k: int) -> ca.Function:
        """``(inputs..., sel) -> (r, J sel)`` for a ``len(PARAMETERS)`` x ``k`` selection:
        forward mode in ``k`` directions only (the fitted parameters)."""
        with self._lock:
            if k not in self._selected:
                ins, names, r, theta = self._graph
                sel = ca.MX.sym("sel", len(PARAMETERS), k)
                self._selected[k] = ca.Function(f"rate_residual_jacobian_{k}", ins + [sel],
                                                [r, ca.jtimes(r, theta, sel)], names + ["sel"],
                                                ["r", "J"])
            return self._selected[k]

    def data(self, u_hist, g, reset, weight, dt, obs: bool = True) -> "RateData":
        """The data inputs as CasADi matrices, padded to the block.

        ``u_hist`` (``n_buf + 1`` by ``n``, :func:`command_history`), ``reset`` and ``weight``
        (``n``) per period, ``g`` (``n + 1``) per sample, ``dt`` [s], ``obs`` whether the
        disturbance observer acts (:func:`step_function`). Convert once: converting numpy arrays
        costs more than a rollout.
        """
        extra = self.padded - self.n
        return RateData(u_hist=ca.DM(np.pad(u_hist, ((0, 0), (0, extra)))),
                        g=ca.DM(np.pad(g, (0, extra))[None, :]),
                        reset=ca.DM(np.pad(reset, (0, extra))[None, :]),
                        weight=ca.DM(np.pad(weight, (0, extra))[None, :]), dt=ca.DM(dt),
                        obs=ca.DM(1.0 if obs else 0.0))

    def predict(self, theta, scale, x0, data: "RateData") -> np.ndarray:
        """Predicted rate [deg/s] at the end of each of the ``n`` periods.

        ``theta * scale`` are the parameters (:data:`PARAMETERS`, units of :data:`UNITS`),
        ``x0 = [w, m, rho, delta]`` the start state (:func:`step_function`).
        """
        return self.predict_fn(theta, scale, x0, *data.inputs()).full().ravel()[:self.n]

    def residual(self, theta, scale, x0, data: "RateData") -> np.ndarray:
        """Weighted prediction errors [deg/s] of the ``n`` periods."""
        return self.residual_fn(theta, scale, x0, *data.inputs()).full().ravel()[:self.n]

    def residual_jacobian(self, theta, scale, x0, data: "RateData", columns=None):
        """Residuals (n,) and their Jacobian (n, len(PARAMETERS)) with respect to ``theta``;
        with ``columns`` (indices into :data:`PARAMETERS`) only those columns, in that order,
        at the cost of as many forward directions (the same numbers up to round-off)."""
        columns = range(len(PARAMETERS)) if columns is None else columns
        sel = np.zeros((len(PARAMETERS), len(columns)))
        sel[list(columns), np.arange(len(columns))] = 1.0
        r, jac = self._selected_jacobian(len(columns))(theta, scale, x0, *data.inputs(), sel)
        return r.full().ravel()[:self.n], jac.full()[:self.n]


@dataclass(frozen=True, kw_only=True)
class RateData:
    """One axis's data over a crop, as CasADi matrices padded to the block (see
    :meth:`RateProblem.data`)."""

    u_hist: ca.DM
    g: ca.DM
    reset: ca.DM
    weight: ca.DM
    dt: ca.DM
    obs: ca.DM

    def inputs(self) -> list:
        """The data inputs of the problem's functions, in their order (after theta, scale, x0)."""
        return [self.u_hist, self.g, self.reset, self.weight, self.dt, self.obs]


def command_history(u: np.ndarray, lo: int, hi: int, n_buf: int) -> np.ndarray:
    """``U[j + 1, k] = u[lo + k - j]`` for ``j = -1 .. n_buf - 1``, ``k < hi - lo`` (clamped to
    the recording)."""
    k = np.arange(lo, hi)[None, :] - np.arange(-1, n_buf)[:, None]
    return u[np.clip(k, 0, u.size - 1)]

