"""Stability margins of each attitude loop, linearised at hover.

The loop of one axis is opened at the plant input: a torque ``delta`` is added to that axis'
command before the mixer, the other axes stay closed. Linearising the discrete closed-loop step
gives ``T(z)`` from ``delta`` to the FC's own torque; with ``u_c = -L (delta + u_c)`` the loop
transfer is ``L = -T / (1 + T)``. The gain and phase margins are read off its frequency response
by :func:`margins_from_response`.

:func:`margins_from_response` is the one margin core: gain crossover, phase and gain margin of a
loop's frequency response, however the response was computed. Its entry points are
:func:`hover_loop_margins` (the stand's cascaded attitude loops linearised at hover, with disk
margin and stability: the checks) and :func:`quadtune.tuning.rate_tune.rate_loop_margins` (a
flight log's rate axis, from its discrete transfer polynomials). :func:`hover_loop_margins`
evaluates ``L`` straight from the linearisation's state space (a Schur form and one triangular
solve for all frequencies); ``bode.csv`` goes through python-control's state space
(:func:`loop_transfer`); both agree to round-off (tests/test_payload_range.py).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import casadi as ca
import control
import numpy as np
import scipy.linalg

from quadtune.model import (AXES, GAIN_NAMES, OUTPUT_NAMES, PARAM_NAMES, ClosedLoop, FCConfig, Gains,
                            ModelOptions, PhysicalParams)
from quadtune.model import known_keywords
from quadtune.model.cache import StructureCache
from quadtune.model.controller import FC_NAMES
from quadtune.tuning.defaults import (DISK_MARGIN_STRIDE, MARGIN_FREQUENCIES, NYQUIST_FRACTION,
                                      OMEGA_MIN_RAD_S, STABLE_TOL)

__all__ = ["LoopMargins", "ResponseMargins", "frequency_grid", "loop_transfer", "loop_response",
           "margins_from_response", "hover_loop_margins", "margin_options"]


@dataclass(frozen=True, kw_only=True)
class ResponseMargins:
    """Gain and phase margin read off a frequency response ``L(j w)``.

    Attributes
    ----------
    gain_margin_db : float
        Smallest gain increase [dB] at a -180 deg crossing where ``|L| < 1``; ``inf`` when there
        is none.
    phase_margin_deg : float
        Distance of ``L`` from -180 deg [deg] at the main (highest-frequency) gain crossover;
        ``inf`` when ``|L|`` never crosses 1.
    crossover_hz : float
        That gain crossover frequency [Hz] (nan when there is none).
    phase_crossover_hz : float
        The -180 deg crossing where the gain margin is read [Hz] (nan when there is none).
    """

    gain_margin_db: float
    phase_margin_deg: float
    crossover_hz: float
    phase_crossover_hz: float


@dataclass(frozen=True, kw_only=True)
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
    phase_crossover_hz : float
        Frequency [Hz] of the -180 deg crossing the gain margin is read at (nan when none).
    disk_margin : float
        Symmetric disk margin alpha (a skew-0 disk).
    stable : bool
        Closed loop stable (all eigenvalues of the linearisation inside the unit circle).
    """

    axis: str
    gain_margin_db: float
    phase_margin_deg: float
    crossover_hz: float
    phase_crossover_hz: float
    disk_margin: float
    stable: bool

    def to_dict(self) -> dict:
        """JSON-ready (inf as a string)."""
        return {k: (v if not (isinstance(v, float) and math.isinf(v)) else "inf")
                for k, v in self.__dict__.items()}


def frequency_grid(fc: FCConfig, n: int = MARGIN_FREQUENCIES) -> np.ndarray:
    """Log grid [rad/s] from ``OMEGA_MIN_RAD_S`` to ``NYQUIST_FRACTION`` of the FC's Nyquist."""
    return np.logspace(math.log10(OMEGA_MIN_RAD_S), math.log10(NYQUIST_FRACTION * math.pi / fc.dt), n)


def margins_from_response(omega, lv) -> ResponseMargins:
    """Gain and phase margin of the frequency response ``lv = L(j omega)``.

    The attitude loops are conditionally stable (an integrator in the plant and one in the
    controller give phases above -180 deg at low frequency), so the phase margin is read at the
    main, highest-frequency gain crossover, and the gain margin is the smallest gain *increase*
    at a -180 deg crossing where ``|L| < 1``. Crossings are interpolated linearly between grid
    points (``|L|`` in log).

    Parameters
    ----------
    omega : array (n,)
        Increasing frequencies [rad/s].
    lv : complex array (n,)
        ``L`` at those frequencies.
    """
    omega = np.asarray(omega, float)
    lv = np.asarray(lv).ravel()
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
    increases, where = [], []
    for k in flips:
        w = lv.imag[k] / (lv.imag[k] - lv.imag[k + 1])
        m = abs(lv[k] + w * (lv[k + 1] - lv[k]))
        if m < 1:
            increases.append(1 / m)
            where.append(omega[k] + w * (omega[k + 1] - omega[k]))
    if increases:
        j = int(np.argmin(increases))
        gm_db, wpc = float(20 * np.log10(min(increases))), float(where[j])
    else:
        gm_db, wpc = float("inf"), float("nan")
    return ResponseMargins(
        gain_margin_db=gm_db, phase_margin_deg=float(pm),
        crossover_hz=float(wgc / (2 * math.pi)) if np.isfinite(wgc) else float("nan"),
        phase_crossover_hz=wpc / (2 * math.pi) if np.isfinite(wpc) else float("nan"))


def _hover_state(loop: ClosedLoop, params: PhysicalParams):
    x0 = loop.initial_state(params)
    sp = np.array([0.0, 0.0, 0.0, params.mass * params.g])
    return x0, sp


_LINEARISATIONS = StructureCache("hover linearisations")


def _build_linearisation(options: ModelOptions):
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


def _linearisation(options: ModelOptions):
    """Built once per model structure: ``(x, sp, p, gains, fc) -> (A, B[3], C[3], D[3])``
    at a given state with the loop opened at each axis' plant input."""
    return _LINEARISATIONS.get(options, lambda: _build_linearisation(options))


def margin_options(params: PhysicalParams, fc: FCConfig) -> ModelOptions:
    """The model options of a plant's linearisation when none are given (its delay in FC steps)."""
    return ModelOptions(loop_rate_hz=fc.loop_rate_hz, translation=False,
                        delay_steps=int(math.ceil(params.delay * fc.loop_rate_hz - 1e-9)))


def loop_transfer(params: PhysicalParams, gains: Gains, fc: FCConfig, axis: str,
                  options: ModelOptions | None = None) -> control.StateSpace:
    """Discrete loop transfer ``L(z)`` of ``axis`` at hover (opened at the plant input)."""
    options = options or margin_options(params, fc)
    loop, lin = _linearisation(options)
    i = AXES.index(axis)
    x0, sp = _hover_state(loop, params)
    a, b, c, dd = lin(x0, sp, params.to_vector(), gains.to_vector(), fc.to_vector())
    a, b, c = _drop_frozen(a, b[:, i:i + 1], c[i:i + 1, :])
    t = control.ss(a, b, c, dd[i:i + 1, i:i + 1], fc.dt)
    return control.feedback(-t, -1)


def loop_response(lt: control.StateSpace, omega) -> np.ndarray:
    """``L(j omega)`` of a loop transfer (:func:`loop_transfer`) as a complex array."""
    return np.asarray(control.frequency_response(lt, omega).complex).ravel()


def _drop_frozen(a, b, c):
    """Remove states that neither move nor act (e.g. position on the stand): unit rows and
    columns of ``a`` with no input and no output (of any column of ``b``, row of ``c``)."""
    eye = np.eye(a.shape[0])
    unit = np.abs(a - eye) <= 1e-8 + 1e-5 * eye  # np.allclose's tolerances, all entries at once
    frozen = (unit.all(axis=1) & unit.all(axis=0) & (np.abs(b) <= 1e-8).all(axis=1)
              & (np.abs(c) <= 1e-8).all(axis=0))
    keep = np.flatnonzero(~frozen)
    return a[np.ix_(keep, keep)], b[keep], c[:, keep]


def _discrete_responses(a, b, c, d, z) -> np.ndarray:
    """``c_i (z I - a)^-1 b_i + d_i`` of each input ``b[:, i]`` paired with its output ``c[i]``
    of a discrete system, at the points ``z``, as an array (pairs x points): ``a`` in complex
    Schur form ``U T U^H`` once, then one back substitution through the triangular ``z I - T``
    for every pair and every ``z`` at once (backward stable, as python-control's Hessenberg
    solves one frequency at a time). Column by column: each solved row's part is taken off the
    rows above it elementwise, so no BLAS call sees the 3 x 1200 right-hand sides (a threaded
    matrix-vector product per row took 43-300 ms for a firmware's 34 states where this takes
    9-14 ms when another job holds one of the cores; 11 against 8 ms on a quiet machine)."""
    t, u = scipy.linalg.schur(a.astype(complex), output="complex")
    y = np.repeat((u.conj().T @ b.astype(complex))[:, :, None], z.size, axis=2)  # n x pairs x z
    cu = c.astype(complex) @ u                                                   # pairs x n
    for i in range(y.shape[0] - 1, -1, -1):
        y[i] /= z - t[i, i]
        if i:
            y[:i] += t[:i, i, None, None] * y[i]
    return np.einsum("mn,nmz->mz", cu, y) + np.asarray(d)[:, None]


@known_keywords
def hover_loop_margins(params: PhysicalParams, gains: Gains, fc: FCConfig,
                       options: ModelOptions | None = None,
                       n_freq: int = MARGIN_FREQUENCIES) -> dict:
    """:class:`LoopMargins` of the roll, pitch and yaw loops at hover, by axis name.

    The margins are read by :func:`margins_from_response` on :func:`frequency_grid` with
    ``n_freq`` points, from the discrete linearisation's response ``L = -T / (1 + T)`` (the
    loop of :func:`loop_transfer`, evaluated directly); the disk margin (skew 0) is
    ``1 / max |S - 1/2|`` with ``S = 1 / (1 + L)``, on every ``DISK_MARGIN_STRIDE``-th
    frequency; stability is decided from the eigenvalues of the linearised closed loop.

    Parameters
    ----------
    params : PhysicalParams
        The plant (SI units).
    gains : Gains
        Physical gains.
    fc : FCConfig
    options : ModelOptions, optional
        The model structure (default :func:`margin_options`: attitude only, the delay buffer).
    n_freq : int
        Points of the log frequency grid.

    Returns
    -------
    dict of str -> LoopMargins
    """
    out = {}
    omega = frequency_grid(fc, n_freq)
    z = np.exp(1j * omega * fc.dt)
    options = options or margin_options(params, fc)
    loop, lin = _linearisation(options)
    x0, sp = _hover_state(loop, params)
    a_full, b_full, c_full, d_full = lin(x0, sp, params.to_vector(), gains.to_vector(),
                                         fc.to_vector())
    a_cl, _, _ = _drop_frozen(a_full, np.zeros((a_full.shape[0], 1)), np.zeros((1, a_full.shape[0])))
    stable = bool(np.max(np.abs(np.linalg.eigvals(a_cl))) < 1 - STABLE_TOL)
    # the three loops share the closed loop's A: one Schur form, one back substitution
    a, b, c = _drop_frozen(a_full, b_full, c_full)
    with np.errstate(all="ignore"):
        t = _discrete_responses(a, b, c, np.diag(d_full), z)
        lv = -t / (1 + t)
        sens = 1 / (1 + lv[:, ::DISK_MARGIN_STRIDE])
        peaks = np.max(np.abs(sens - 0.5), axis=1)
    for i, axis in enumerate(AXES):
        m = margins_from_response(omega, lv[i])
        dm = float(1 / peaks[i]) if np.isfinite(peaks[i]) and peaks[i] > 0 else float("nan")
        out[axis] = LoopMargins(axis=axis, gain_margin_db=m.gain_margin_db,
                                phase_margin_deg=m.phase_margin_deg, crossover_hz=m.crossover_hz,
                                phase_crossover_hz=m.phase_crossover_hz, disk_margin=dm,
                                stable=stable)
    return out

