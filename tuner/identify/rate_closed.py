"""The rate plant that closes the log's loop: fitted through the controller as it flew.

The firmware's controller is read from its own logged terms (Betaflight's ``axisP/I/D/F``), in
the frequency domain, each against the signal it acts on (``e = r - y`` the rate error, ``y``
the gyro, ``r`` the setpoint; Welch cross spectra over the flying spans):

    H_P = S_eP / S_ee,    H_D = S_yD / S_yy,    H_F = S_rF / S_rr,

and I as ``ki / s`` (the header's ``ki`` times the factor the controller replay finds,
:mod:`quadtune.flightlog.replay`). What the firmware adds to its gains (TPA, dynamic D, the
feed-forward's RC interpolation, smoothing and boost, the D-term filters, the loop's decimation
in the log) is in these responses as flown, averaged over the flight. The loop is then

    u = C_ref r - C_fb y,    C_ref = H_P + ki/s + H_F,    C_fb = H_P + ki/s - H_D,

and the plant ``G`` of :class:`~quadtune.identify.rate_plant.RateAxisPlant` is fitted so that
the closed loop ``C_ref G / (1 + C_fb G)`` matches the measured ``T = S_ry / S_rr``: log-magnitude and phase
residuals, coherence-weighted, over :data:`BAND_HZ`. The setpoint is the loop's input, so a
disturbance the pilot does not answer does not bias ``T``; the plant cannot absorb what the
controller did (the controller is the log's, not a model of it). ``benchmarks/rate_plant.py``
compares this plant with the others on the real logs (README, issue 22).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.optimize import least_squares
from scipy.signal import csd, freqz

from quadtune.identify.rate_plant import RateAxisPlant

__all__ = ["FlownController", "ClosedLoopFit", "flown_controller", "fit_closed_loop_plant",
           "measured_closed_loop", "closed_loop_response", "step_from_response",
           "cross_spectrum", "fit_plant", "BAND_HZ", "SEGMENT_S", "PLANT_BOUNDS"]

BAND_HZ = (1.5, 30.0)
"""[Hz] the band of the fit: above the pilot's own corrections (< 1 Hz) and the 1 Hz resolution
of the spectra, below where the shipped logs' coherence falls (measured on the real logs:
2-40 and 3-60 Hz agreed with the measured step on 6 and 4 of 20 axes, 1.5-30 Hz on 6, with no
plant on a bound)."""
SEGMENT_S = 1.0
"""[s] Welch segments: 1 Hz resolution (a stick snap and its return fit in one)."""
PLANT_BOUNDS = ((1.0, 1e-3, 0.0), (1e7, 0.2, 0.05))
"""``(lower, upper)`` of ``(b [deg/s^2], tau [s], d [s])`` in a plant fit (``b_spin``: 0 .. 1e7)."""
_TAU_STARTS = (0.008, 0.02, 0.04)
_D_STARTS = (0.001, 0.005)
_B_SCALES = (0.3, 1.0, 3.0)


@dataclass(frozen=True, kw_only=True)
class FlownController:
    """The controller of one axis as the log flew it (module docstring).

    Attributes
    ----------
    f_hz : numpy.ndarray
        Frequencies [Hz], uniform from 0 to the log's Nyquist frequency.
    h_p, h_d, h_f : numpy.ndarray
        Responses of the logged P (per rate error), D (per gyro) and F (per setpoint) terms
        [controller units per deg/s] (zeros for a term the log does not hold).
    ki : float
        Integral gain flown [controller units per deg].
    rate_hz : float
        The log's rate [Hz].
    """

    f_hz: np.ndarray
    h_p: np.ndarray
    h_d: np.ndarray
    h_f: np.ndarray
    ki: float
    rate_hz: float

    def _s(self):
        return 2j * np.pi * np.where(self.f_hz > 0, self.f_hz, 1e-9)

    @property
    def c_ref(self) -> np.ndarray:
        """Setpoint -> controller output."""
        return self.h_p + self.ki / self._s() + self.h_f

    @property
    def c_fb(self) -> np.ndarray:
        """Gyro -> minus the controller output."""
        return self.h_p + self.ki / self._s() - self.h_d


@dataclass(frozen=True, kw_only=True)
class ClosedLoopFit:
    """A rate plant fitted through the flown controller.

    Attributes
    ----------
    plant : RateAxisPlant
        The plant (``k`` the one given to the fit).
    rms_residual : float
        Rms of the weighted log residuals over the band [1].
    """

    plant: RateAxisPlant
    rms_residual: float


def cross_spectrum(x, y, spans, rate_hz: float, segment_s: float = SEGMENT_S) -> tuple:
    """``(f_hz, S_xy)``: the Welch cross spectrum of ``x`` and ``y`` (segments of ``segment_s``
    [s], linear detrend) averaged over the index ranges ``spans``, weighted by their length;
    ``(f, None)`` when no span holds a segment."""
    acc, n, f = 0.0, 0, None
    nper = int(round(segment_s * rate_hz))
    for a, b in spans:
        if b - a >= nper:
            f, p = csd(x[a:b], y[a:b], fs=rate_hz, nperseg=nper, detrend="linear")
            acc, n = acc + p * (b - a), n + (b - a)
    return f, (acc / n if n else None)


def flown_controller(gyro, setpoint, terms: dict, spans, rate_hz: float,
                     ki: float) -> FlownController | None:
    """The controller of one axis from its logged terms.

    Parameters
    ----------
    gyro, setpoint : numpy.ndarray
        The whole log's gyro and rate setpoint [deg/s].
    terms : dict of str -> numpy.ndarray
        Logged ``"p"`` (required), ``"d"``, ``"f"`` [controller units], same samples.
    spans : list of (int, int)
        Flying index ranges (:func:`~quadtune.identify.rate_inputs.flying_spans`).
    rate_hz : float
    ki : float
        Integral gain flown [controller units per deg].

    Returns
    -------
    FlownController or None
        None when the log holds no P term or no span is one segment long.
    """
    y, r = np.asarray(gyro, float), np.asarray(setpoint, float)
    if terms.get("p") is None:
        return None
    e = r - y
    f, s_ee = cross_spectrum(e, e, spans, rate_hz)
    if s_ee is None:
        return None

    def term(name, x):
        t = terms.get(name)
        if t is None:
            return np.zeros(f.size, complex)
        return (cross_spectrum(x, np.asarray(t, float), spans, rate_hz)[1]
                / cross_spectrum(x, x, spans, rate_hz)[1])

    return FlownController(f_hz=f, h_p=term("p", e), h_d=term("d", y), h_f=term("f", r),
                           ki=float(ki), rate_hz=float(rate_hz))


def closed_loop_response(ctl: FlownController, plant: RateAxisPlant) -> np.ndarray:
    """Setpoint -> gyro of the flown controller around ``plant``, on ``ctl.f_hz`` (1 at 0 Hz:
    the integrator leaves no error)."""
    g = plant.response(ctl.f_hz)
    with np.errstate(divide="ignore", invalid="ignore"):
        out = ctl.c_ref * g / (1 + ctl.c_fb * g)
    out[ctl.f_hz == 0] = 1.0
    return out


def measured_closed_loop(gyro, setpoint, spans, rate_hz: float) -> tuple:
    """``(f_hz, T, coherence)``: the log's setpoint -> gyro response ``T = S_ry / S_rr`` and
    its coherence on the grid of :class:`FlownController` (``T`` = 1 at 0 Hz)."""
    y, r = np.asarray(gyro, float), np.asarray(setpoint, float)
    f, s_ry = cross_spectrum(r, y, spans, rate_hz)
    s_rr, s_yy = cross_spectrum(r, r, spans, rate_hz)[1], cross_spectrum(y, y, spans, rate_hz)[1]
    with np.errstate(divide="ignore", invalid="ignore"):
        t_meas, coherence = s_ry / s_rr, np.abs(s_ry) ** 2 / np.abs(s_rr * s_yy)
    t_meas[f == 0] = 1.0
    return f, t_meas, np.nan_to_num(coherence)


def fit_closed_loop_plant(ctl: FlownController, gyro, setpoint, spans, *, k: float,
                          spin: bool = False, b_start: float = 5e4) -> ClosedLoopFit:
    """The plant whose closed loop with ``ctl`` matches the log's ``T = S_ry / S_rr``.

    Parameters
    ----------
    ctl : FlownController
    gyro, setpoint : numpy.ndarray
        As for :func:`flown_controller`.
    spans : list of (int, int)
    k : float
        Axis command per ``output / 1000`` [1] (its sign included).
    spin : bool
        Fit ``b_spin`` too (yaw).
    b_start : float
        Scale of the starts of ``b`` [deg/s^2] (another fit's, or a typical value).

    Returns
    -------
    ClosedLoopFit
    """
    fs = ctl.rate_hz
    f, t_meas, coherence = measured_closed_loop(gyro, setpoint, spans, fs)
    weight = np.sqrt(np.clip(coherence, 0.0, 1.0))
    m = (f >= BAND_HZ[0]) & (f <= min(BAND_HZ[1], fs / 4))
    c_ref, c_fb = ctl.c_ref[m], ctl.c_fb[m]

    def residual(x):
        g = RateAxisPlant(b=x[0], tau=x[1], d=x[2], k=k, b_spin=x[3] if spin else 0.0
                          ).response(f[m])
        e = np.log(c_ref * g / (1 + c_fb * g) / t_meas[m]) * weight[m]
        return np.r_[e.real, e.imag]

    b_starts = [float(np.clip(abs(b_start) * scale, PLANT_BOUNDS[0][0], PLANT_BOUNDS[1][0]))
                for scale in _B_SCALES]
    res = fit_plant(residual, b_starts, _TAU_STARTS, _D_STARTS, spin)
    x = res.x
    return ClosedLoopFit(plant=RateAxisPlant(b=float(x[0]), tau=float(x[1]), d=float(x[2]),
                                             k=float(k), b_spin=float(x[3]) if spin else 0.0),
                         rms_residual=math.sqrt(2 * res.cost / max(res.fun.size, 1)))


def fit_plant(residual, b_starts, tau_starts, d_starts, spin: bool):
    """The best bounded least-squares fit (:data:`PLANT_BOUNDS`) of a plant's ``(b, tau, d[,
    b_spin])`` over the grid of starts (``b_spin`` from ``0.2 b``, only when ``spin``), as
    :func:`scipy.optimize.least_squares` returns it; ``residual(x)`` the residual vector."""
    lo = list(PLANT_BOUNDS[0]) + ([0.0] if spin else [])
    hi = list(PLANT_BOUNDS[1]) + ([1e7] if spin else [])
    best = None
    for b0 in b_starts:
        for tau0 in tau_starts:
            for d0 in d_starts:
                res = least_squares(residual, [b0, tau0, d0] + ([0.2 * b0] if spin else []),
                                    bounds=(lo, hi))
                if best is None or res.cost < best.cost:
                    best = res
    return best


def step_from_response(f_hz: np.ndarray, response: np.ndarray, rate_hz: float,
                       t_s: np.ndarray, band: tuple | None = None) -> np.ndarray:
    """The unit step response of a loop given on a uniform grid ``f_hz`` (0 to Nyquist), read
    at ``t_s`` [s]: the inverse FFT of ``response`` (through the discrete filter ``band =
    (b, a)`` when given, e.g. the measured step's band limit), summed."""
    resp = np.array(response, dtype=complex)
    if band is not None:
        resp = resp * freqz(*band, worN=f_hz, fs=rate_hz)[1]
    y = np.cumsum(np.fft.irfft(resp, n=2 * (f_hz.size - 1)))
    return np.interp(t_s, np.arange(y.size) / rate_hz, y)
