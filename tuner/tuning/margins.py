"""Stability margins of each attitude loop, linearised at hover (python-control).

The loop of one axis is opened at the plant input: a torque ``delta`` is added to that axis'
command before the mixer, the other axes stay closed. Linearising the discrete closed-loop step
gives ``T(z)`` from ``delta`` to the FC's own torque; with ``u_c = -L (delta + u_c)`` the loop
transfer is ``L = -T / (1 + T)``. Gain and phase margins come from
:func:`control.stability_margins`, the disk margin from :func:`control.disk_margins`.
"""

from __future__ import annotations

import functools
import math
import warnings
from dataclasses import dataclass

import casadi as ca
import control
import numpy as np

from quadtune.model import (AXES, GAIN_NAMES, PARAM_NAMES, ClosedLoop, FCConfig, Gains, ModelOptions,
                   PhysicalParams)
from quadtune.model.controller import FC_NAMES

__all__ = ["LoopMargins", "loop_transfer", "loop_margins"]


@dataclass(frozen=True)
class LoopMargins:
    """Margins of one loop.

    Attributes
    ----------
    axis : str
    gain_margin_db : float
        ``inf`` when the phase never crosses -180 deg.
    phase_margin_deg : float
    crossover_hz : float
        Gain crossover frequency [Hz] (nan when |L| < 1 everywhere).
    disk_margin : float
        Symmetric disk margin alpha (a skew-0 disk).
    stable : bool
        Closed loop stable (all eigenvalues of the linearisation inside the unit circle).
    """

    axis: str
    gain_margin_db: float
    phase_margin_deg: float
    crossover_hz: float
    disk_margin: float
    stable: bool

    def to_dict(self) -> dict:
        """JSON-ready (inf as a string)."""
        return {k: (v if not (isinstance(v, float) and math.isinf(v)) else "inf")
                for k, v in self.__dict__.items()}


def _hover_state(loop: ClosedLoop, params: PhysicalParams, fc: FCConfig):
    x0 = loop.initial_state(params)
    sp = np.array([0.0, 0.0, 0.0, params.mass * params.g])
    return x0, sp


@functools.lru_cache(maxsize=16)
def _linearisation(options: ModelOptions):
    """Built once per model structure: ``(x, sp, p, gains, fc) -> (A, B[3], C[3], A_closed)``
    at a given state with the loop opened at each axis' plant input."""
    from quadtune.model import OUTPUT_NAMES

    loop = ClosedLoop(options)
    step = loop.loop_break_step()
    x = ca.SX.sym("x", loop.n_states)
    d = ca.SX.sym("d", 3)
    sp = ca.SX.sym("sp", 4)
    p = ca.SX.sym("p", len(PARAM_NAMES))
    g = ca.SX.sym("g", len(GAIN_NAMES))
    f = ca.SX.sym("fc", len(FC_NAMES))
    x_next, y = step(x, sp, p, g, f, d)
    taus = ca.vertcat(*[y[OUTPUT_NAMES.index(f"torque_{a}")] for a in AXES])
    zero = ca.DM.zeros(3)
    outs = [ca.jacobian(x_next, x), ca.jacobian(x_next, d), ca.jacobian(taus, x), ca.jacobian(taus, d)]
    fun = ca.Function("hover_linearisation", [x, sp, p, g, f, d], outs)
    return loop, lambda *args: [np.asarray(m) for m in fun(*args, zero)]


def loop_transfer(params: PhysicalParams, gains: Gains, fc: FCConfig, axis: str,
                  options: ModelOptions | None = None) -> control.StateSpace:
    """Discrete loop transfer ``L(z)`` of ``axis`` at hover (opened at the plant input)."""
    options = options or _options(params, fc)
    loop, lin = _linearisation(options)
    i = AXES.index(axis)
    x0, sp = _hover_state(loop, params, fc)
    a, b, c, dd = lin(x0, sp, params.to_vector(), gains.to_vector(), fc.to_vector())
    a, b, c = _drop_frozen(a, b[:, i:i + 1], c[i:i + 1, :])
    t = control.ss(a, b, c, dd[i:i + 1, i:i + 1], fc.dt)
    return control.feedback(-t, -1)


def _drop_frozen(a, b, c):
    """Remove states that neither move nor act (e.g. position on the stand): unit rows and
    columns of ``a`` with no input and no output."""
    n = a.shape[0]
    eye = np.eye(n)
    frozen = [i for i in range(n)
              if np.allclose(a[i], eye[i]) and np.allclose(a[:, i], eye[:, i])
              and np.allclose(b[i], 0) and np.allclose(c[:, i], 0)]
    keep = np.setdiff1d(np.arange(n), frozen)
    return a[np.ix_(keep, keep)], b[keep], c[:, keep]


def loop_margins(params: PhysicalParams, gains: Gains, fc: FCConfig,
                 options: ModelOptions | None = None, n_freq: int = 1200) -> dict:
    """:class:`LoopMargins` of the roll, pitch and yaw loops at hover.

    The attitude loops are conditionally stable (an integrator in the plant and one in the
    controller give phases above -180 deg at low frequency), so the margins are read off the
    frequency response (:func:`control.frequency_response`) at the main, highest-frequency gain
    crossover: the phase margin is the angular distance of ``L`` from -180 deg there, and the
    gain margin the smallest gain *increase* at a -180 deg crossing where ``|L| < 1``.
    Stability is decided from the eigenvalues of the linearised closed loop.
    """
    out = {}
    omega = np.logspace(-1, math.log10(0.999 * math.pi / fc.dt), n_freq)
    stable = bool(np.max(np.abs(np.linalg.eigvals(_closed_loop_a(params, gains, fc, options))))
                  < 1 - 1e-9)
    for axis in AXES:
        lt = loop_transfer(params, gains, fc, axis, options)
        resp = control.frequency_response(lt, omega)
        lv = np.asarray(resp.complex).ravel()
        mag = np.abs(lv)
        above = mag >= 1
        cross = np.nonzero(above[:-1] != above[1:])[0]
        if cross.size:
            k = cross[-1]
            w = np.log(mag[k]) / (np.log(mag[k]) - np.log(mag[k + 1]))
            lc = lv[k] + w * (lv[k + 1] - lv[k])
            phase = math.degrees(math.atan2(lc.imag, lc.real))
            pm = 180.0 - abs(phase)
            wgc = omega[k] + w * (omega[k + 1] - omega[k])
        else:
            pm, wgc = float("inf"), float("nan")
        flips = np.nonzero((np.sign(lv.imag[:-1]) != np.sign(lv.imag[1:])) & (lv.real[:-1] < 0))[0]
        increases = []
        for k in flips:
            w = lv.imag[k] / (lv.imag[k] - lv.imag[k + 1])
            m = abs(lv[k] + w * (lv[k + 1] - lv[k]))
            if m < 1:
                increases.append(1 / m)
        gm_db = float(20 * np.log10(min(increases))) if increases else float("inf")
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                dm = float(np.min(control.disk_margins(lt, omega[::10])[0]))
        except Exception:  # noqa: BLE001 (python-control raises several types for degenerate loops)
            dm = float("nan")
        out[axis] = LoopMargins(axis, gm_db, float(pm), float(wgc / (2 * math.pi)) if np.isfinite(wgc) else float("nan"),
                                dm, stable)
    return out


def _closed_loop_a(params, gains, fc, options=None) -> np.ndarray:
    """State matrix of the linearised closed loop at hover (frozen states removed)."""
    options = options or _options(params, fc)
    loop, lin = _linearisation(options)
    x0, sp = _hover_state(loop, params, fc)
    a = lin(x0, sp, params.to_vector(), gains.to_vector(), fc.to_vector())[0]
    a, _, _ = _drop_frozen(a, np.zeros((a.shape[0], 1)), np.zeros((1, a.shape[0])))
    return a


def _options(params, fc) -> ModelOptions:
    return ModelOptions(loop_rate_hz=fc.loop_rate_hz, translation=False,
                        delay_steps=int(math.ceil(params.delay * fc.loop_rate_hz - 1e-9)))
