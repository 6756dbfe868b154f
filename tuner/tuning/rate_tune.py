"""Rate-loop gains from an identified rate model: robust ITAE with margins, headroom and D noise.

Per axis the plant from the PID sum (Betaflight's units: the mixer moves the motors by
``pidSum / 1000``) to the gyro [deg/s] is

    G(s) = k (b + b_spin tau s) exp(-d s) / ((s + damping) (tau s + 1))

with ``b``, ``tau``, ``d``, ``b_spin``, ``damping`` from the rate fit (:mod:`quadtune.identify.rate_loop`) and ``k`` the
logged ratio of the axis command to ``pidSum / 1000`` (:class:`RateAxisPlant`). The controller is
the firmware's: ``P = kp e``, ``I = ki int e``, ``D = -kd F(s) s gyro`` on the measurement through
the D low-pass ``F``, and, for the gains that flew, the feed-forward ``kf s setpoint``. Loop,
closed-loop and control-effort transfer functions are built as discrete polynomials at
``SIM_HZ`` (zero-order-hold plant, whole-sample delay, backward-difference D and FF, PT1 stages),
so a step is one ``lfilter`` call.

The tuning per axis (axes are decoupled in the rate model): minimise the worst ITAE over the
corners of the identification interval (:func:`corners`) of the response to a step smoothed at
``STEP_SMOOTH_HZ``, over P, I, D in the firmware's units inside its parameter ranges, subject on
every corner to phase margin >= ``MIN_PHASE_MARGIN_DEG``, gain margin >= ``MIN_GAIN_MARGIN_DB``
(of the discrete loop broken at the plant input), the peak PID sum of a ``STEP_DEG_S`` step
inside the logged motor headroom, and the D-term noise at the motors (the measured gyro PSD
through ``kd s F``) at most ``1 + max_d_noise_growth`` times that of the gains that flew.
Nelder-Mead on the log of the gains with exact penalties, from the flown gains; the result is
re-checked without penalties (:attr:`RateAxisTune.checks`). Given their ranges, the D low-pass
cutoff and the gyro low-pass cutoff are searched too, by octaves from the flown ones with the
gains re-tuned at each (:func:`tune_rate_axis`): the phase they cost against the D noise they
let through. The identified plant holds the flown gyro filter, so a proposed gyro low-pass
enters the loop as the ratio of the proposed to the flown stage (:attr:`PidGains.gyro_change`). The stand path's trust region holds
here too: each gain stays within ``TRUST_FACTOR`` of the flown one, and I keeps at least
``RATE_I_MIN_FRACTION`` of it (a step measures little of the disturbance rejection I is for).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import minimize
from scipy.signal import lfilter

from quadtune.analysis.filters import chain_response
from quadtune.analysis.defaults import STEP_CUTOFF_HZ
from quadtune.analysis.noise import band_rms
from quadtune.analysis.step_response import band_limit_coefficients
from quadtune.identify.rate_plant import RateAxisPlant
from quadtune.tuning.defaults import MAX_D_NOISE_GROWTH, RATE_I_MIN_FRACTION, TRUST_FACTOR
from quadtune.tuning.margins import ResponseMargins, margins_from_response

__all__ = ["RateAxisPlant", "PidGains", "RateAxisTune", "LoopFilters", "corners",
           "closed_loop_step", "closed_loop_filter", "loop_filters", "disturbance_step", "rate_loop_margins", "d_noise",
           "tune_rate_axis", "SIM_HZ", "MAX_D_NOISE_GROWTH"]

# named defaults (one reason each); to move to tuning/defaults.py
SIM_HZ = 2000.0                 # [Hz] discrete loop: 10x any rate-loop crossover, as logs (1-2 kHz)
STEP_S = 0.3                    # [s] ITAE horizon: a rate loop settles within 0.1-0.2 s
STEP_SMOOTH_HZ = STEP_CUTOFF_HZ  # [Hz] step band-limited as the measured one (its cutoff, PT2)
STEP_DEG_S = 300.0              # [deg/s] design step for the motor headroom (a stick snap)
DIST_PID_SUM = 100.0            # [PID sum] step torque disturbance (prop wash, trim): I's job
MIN_PHASE_MARGIN_DEG = 45.0     # spec default: robust to unmodelled lag
MIN_GAIN_MARGIN_DB = 6.0        # spec default: robust to a doubled gain
GAIN_FLOOR = 1.0                # [firmware units] P and I below 1 are not a working loop
MARGIN_POINTS = 200             # log-spaced frequencies of the margin reading
NM_MAX_ITER = 120               # Nelder-Mead iterations per axis (3 variables)
NM_WARM_ITER = 60               # from a neighbouring cutoff's gains: half as many
NM_WARM_STEP = 0.15             # and a simplex of +-15 % around them
CUTOFF_GAIN = 0.01              # a cutoff octave is taken when it lowers the cost by 1 %
SOFTER_STARTS = (1.0, 0.5, 0.25)  # start scales of the flown gains tried while infeasible
PM_CUSHION_DEG = 1.0            # the optimiser aims this far inside: rounding keeps the margin
PEAK_CUSHION = 0.02             # and this share below the PID-sum limit
GM_CUSHION_DB = 0.3             # the same for the gain margin
NOISE_CUSHION = 0.03            # and this share below the D-noise cap (whole units move D ~1 %)
MIN_REACH = 0.9                 # the step must reach 90 % within STEP_S on every corner
PENALTY = 1e3                   # ITAE units per unit of constraint violation
DAMPING_NEGLIGIBLE = 1e-7       # damping x sample time below which the plant is an integrator


@dataclass(frozen=True, kw_only=True)
class PidGains:
    """Rate gains of one axis in PID-sum units.

    Attributes
    ----------
    kp : float
        Per rate error [1 per deg/s].
    ki : float
        Per integrated rate error [1 per deg].
    kd : float
        Per rate derivative [1 per deg/s^2], on the measurement.
    kf : float
        Per setpoint derivative [1 per deg/s^2].
    d_filter : tuple of (str, float)
        D low-pass stages ``(kind, cutoff_hz)``.
    gyro_change : tuple of (str, float, str, float)
        Gyro low-pass stages ``(flown kind, flown_hz, proposed kind, proposed_hz)`` changed
        from the flown ones: the identified plant holds the flown gyro chain (the log's gyro
        is recorded after it), so the loop's feedback passes the ratio of the proposed to the
        flown stage.
    """

    kp: float
    ki: float
    kd: float
    kf: float = 0.0
    d_filter: tuple = ()
    gyro_change: tuple = ()


def corners(b: tuple, tau: tuple, d: tuple, lag: tuple, k: float = 1.0,
            b_spin: float = 0.0, damping: float = 0.0) -> list[RateAxisPlant]:
    """Corners of an identification interval: ``b`` low/high times the total lag ``tau + d``
    low/high, each split as far towards ``tau`` and as far towards ``d`` as their intervals
    allow. The lag is what a log determines best; the ``tau``/``d`` box corners (a long lag
    and a long delay at once) are outside what the data allow when the two trade off, and the
    split's extremes bracket its effect (``d`` costs phase at all frequencies, ``tau`` gain)."""
    out = []
    splits = []
    for total in lag:
        t_hi = max(min(tau[1], total), 1e-4)
        t_lo = max(min(tau[0], total), total - d[1], 1e-4)
        splits += [(t_hi, max(total - t_hi, 0.0)), (t_lo, max(total - t_lo, 0.0))]
    for bb in b:
        for t, dd in splits:
            out.append(RateAxisPlant(b=bb, tau=t, d=dd, k=k, b_spin=b_spin, damping=damping))
    return out


def _pt1(cutoff_hz: float, ts: float):
    a = ts / (ts + 1 / (2 * math.pi * cutoff_hz))
    return np.array([a]), np.array([1.0, a - 1.0])


def _filter_poly(stages, ts):
    num, den = np.array([1.0]), np.array([1.0])
    for kind, cutoff in stages:
        if not cutoff or cutoff <= 0:
            continue
        n_stage = {"pt2": 2, "biquad": 2, "butterworth2": 2, "pt3": 3}.get(kind, 1)
        wc = cutoff / math.sqrt(2 ** (1 / n_stage) - 1) if n_stage > 1 else cutoff
        for _ in range(n_stage):
            b, a = _pt1(wc, ts)
            num, den = np.convolve(num, b), np.convolve(den, a)
    return num, den


def _gyro_ratio(pid: PidGains, ts: float):
    """``(num, den)`` in z^-1 of the proposed over the flown gyro stages (1 without a
    change)."""
    if not pid.gyro_change:
        return np.array([1.0]), np.array([1.0])
    nn, nd = _filter_poly([(k, c) for _, _, k, c in pid.gyro_change], ts)
    fn, fd = _filter_poly([(k, c) for k, c, _, _ in pid.gyro_change], ts)
    return np.convolve(nn, fd), np.convolve(nd, fn)


def _gyro_ratio_gain(pid: PidGains, f_hz: np.ndarray) -> np.ndarray:
    """``|proposed / flown|`` of the gyro stages at ``f_hz``."""
    if not pid.gyro_change:
        return np.ones_like(f_hz, dtype=float)
    new = chain_response([(k, c) for _, _, k, c in pid.gyro_change], f_hz)
    old = chain_response([(k, c) for k, c, _, _ in pid.gyro_change], f_hz)
    return np.abs(new) / np.abs(old)


def _damped_plant(plant: RateAxisPlant, ts: float):
    """Zero-order hold of the damped plant (without its delay), ``(num, den)`` in z^-1, from
    its states over one sample: the lagged command ``m' = p (u - m)`` (``p = 1 / tau``) and the
    rate ``w' = c m + k/1000 b_spin u - damping w`` (``c = k/1000 (b - b_spin)``); ``num[0]`` is
    0 (the hold's one sample)."""
    kk, p, a = plant.k / 1000.0, 1.0 / plant.tau, plant.damping
    if abs(p - a) < 1e-4 * p:            # (near) a double pole: 1e-4 off it, against round-off
        a = p * (1 - 1e-4)
    c = kk * (plant.b - plant.b_spin)
    ep, ea = math.exp(-p * ts), math.exp(-a * ts)
    int_p, int_a = -math.expm1(-p * ts) / p, -math.expm1(-a * ts) / a   # integrals of ep, ea
    phi = c * (ep - ea) / (a - p)                    # m -> w over a sample
    gamma_m = 1.0 - ep                               # u -> m
    gamma_w = p * c * (int_p - int_a) / (a - p) + kk * plant.b_spin * int_a   # u -> w
    return (np.array([0.0, gamma_w, phi * gamma_m - gamma_w * ep]),
            np.array([1.0, -(ea + ep), ea * ep]))


def _polys(plant: RateAxisPlant, pid: PidGains, ts: float):
    """Discrete polynomials (in z^-1) of plant, PI, D branch and FF."""
    nd = int(round(plant.d / ts))
    if plant.damping * ts > DAMPING_NEGLIGIBLE:
        num, ap = _damped_plant(plant, ts)
        bp = np.r_[np.zeros(nd), num]               # num[0] = 0: the hold's one sample
    else:
        # zero-order hold of g / (s (tau s + 1)), then the delay in whole samples
        e = math.exp(-ts / plant.tau)
        g = plant.gain
        bp = np.r_[np.zeros(nd + 1), g * (ts - plant.tau * (1 - e)),
                   g * (plant.tau * (1 - e) - ts * e)]
        if plant.b_spin:
            # zero-order hold of k b_spin tau / (tau s + 1) over the same denominator
            c = plant.k * plant.b_spin / 1000.0 * plant.tau * (1 - e)
            bp = _add(bp, np.r_[np.zeros(nd + 1), c, -c])
        ap = np.array([1.0, -(1.0 + e), e])
    bc = np.array([pid.kp + pid.ki * ts, -pid.kp])
    ac = np.array([1.0, -1.0])
    fn, fd = _filter_poly(pid.d_filter, ts)
    bd = pid.kd / ts * np.convolve(fn, [1.0, -1.0])
    ad = fd
    bf = pid.kf / ts * np.array([1.0, -1.0])
    return bp, ap, bc, ac, bd, ad, bf


def _add(*polys):
    out = np.zeros(max(p.size for p in polys))
    for p in polys:
        out[:p.size] += p
    return out


def _closed_loop(plant: RateAxisPlant, pid: PidGains, ts: float):
    """``(gyro num, effort num, disturbance num, den)`` in z^-1: setpoint -> gyro, setpoint ->
    PID sum, plant-input disturbance -> gyro, over the one characteristic polynomial."""
    return _closed_from(_polys(plant, pid, ts), _gyro_ratio(pid, ts))


def _closed_from(polys, ratio):
    """:func:`_closed_loop` of :func:`_polys` and :func:`_gyro_ratio`."""
    bp, ap, bc, ac, bd, ad, bf = polys
    rn, rd = ratio                                                # on the feedback only
    ref_num = _add(bc, np.convolve(bf, ac))                       # (C_pi + C_f) Ac
    den = _add(np.convolve(np.convolve(np.convolve(ap, ac), ad), rd),
               np.convolve(np.convolve(np.convolve(bp, bc), ad), rn),
               np.convolve(np.convolve(np.convolve(bp, bd), ac), rn))
    return (np.convolve(np.convolve(np.convolve(bp, ref_num), ad), rd),
            np.convolve(np.convolve(np.convolve(ref_num, ad), ap), rd),
            np.convolve(np.convolve(np.convolve(bp, ac), ad), rd), den)


def closed_loop_step(plant: RateAxisPlant, pid: PidGains, *, duration_s: float = STEP_S,
                     smooth_hz: float | None = None, amplitude: float = 1.0,
                     rate_hz: float = SIM_HZ):
    """Response to a setpoint step of ``amplitude`` [deg/s] (band-limited at ``smooth_hz`` when
    given, by the measured step response's own band limit, so that the two compare):
    ``(t [s], gyro [deg/s], pid_sum [1])``."""
    ts = 1.0 / rate_hz
    num, effort, _, den = _closed_loop(plant, pid, ts)
    n = int(round(duration_s * rate_hz))
    r = np.full(n, float(amplitude))
    if smooth_hz:
        b, a = band_limit_coefficients(smooth_hz, rate_hz)
        r = lfilter(b, a, r)
    return np.arange(n) * ts, lfilter(num, den, r), lfilter(effort, den, r)


def disturbance_step(plant: RateAxisPlant, pid: PidGains, *, duration_s: float = STEP_S,
                     amplitude: float = DIST_PID_SUM, rate_hz: float = SIM_HZ):
    """Gyro [deg/s] after a step disturbance of ``amplitude`` [PID sum] at the plant input:
    ``(t [s], gyro [deg/s])``."""
    _, _, num, den = _closed_loop(plant, pid, 1.0 / rate_hz)
    n = int(round(duration_s * rate_hz))
    return np.arange(n) / rate_hz, lfilter(num, den, np.full(n, float(amplitude)))


def closed_loop_filter(plant: RateAxisPlant, pid: PidGains, rate_hz: float):
    """``(num, den)`` in z^-1 of setpoint -> gyro at ``rate_hz`` (to run a logged setpoint
    through the model)."""
    num, _, _, den = _closed_loop(plant, pid, 1.0 / rate_hz)
    return num, den


@dataclass(frozen=True)
class LoopFilters:
    """The closed rate loop as discrete filters (``lfilter(num, den, x)``), in z^-1.

    Attributes
    ----------
    setpoint : numpy.ndarray
        Numerator of setpoint [deg/s] -> gyro [deg/s] (with ``pid.kf``'s feed-forward).
    plant_input : numpy.ndarray
        Numerator of a signal added to the PID sum [PID-sum units] -> gyro [deg/s] (a logged
        feed-forward, a disturbance torque).
    den : numpy.ndarray
        Their one denominator.
    """

    setpoint: np.ndarray
    plant_input: np.ndarray
    den: np.ndarray


def loop_filters(plant: RateAxisPlant, pid: PidGains, rate_hz: float) -> LoopFilters:
    """The loop of ``plant`` and ``pid`` at ``rate_hz`` [Hz] as :class:`LoopFilters`."""
    num, _, dist, den = _closed_loop(plant, pid, 1.0 / rate_hz)
    return LoopFilters(setpoint=num, plant_input=dist, den=den)


def rate_loop_margins(plant: RateAxisPlant, pid: PidGains,
                      rate_hz: float = SIM_HZ) -> ResponseMargins:
    """Margins of one rate axis' discrete loop broken at the plant input, read by the one
    margin core (:func:`quadtune.tuning.margins.margins_from_response`) on ``MARGIN_POINTS``
    log-spaced frequencies from 1 rad/s to 0.99 of Nyquist.

    Parameters
    ----------
    plant : RateAxisPlant
        One corner of the axis' rate plant.
    pid : PidGains
        The axis' gains (PID-sum units, with their D filter).
    rate_hz : float
        Rate of the discrete loop [Hz].

    Returns
    -------
    ResponseMargins
    """
    ts = 1.0 / rate_hz
    return _margins_from(_polys(plant, pid, ts), _gyro_ratio(pid, ts), rate_hz)


def _margins_from(polys, ratio, rate_hz: float) -> ResponseMargins:
    """:func:`rate_loop_margins` of :func:`_polys` and :func:`_gyro_ratio`."""
    ts = 1.0 / rate_hz
    bp, ap, bc, ac, bd, ad, _ = polys
    rn, rd = ratio
    omega = np.logspace(0, math.log10(math.pi * rate_hz * 0.99), MARGIN_POINTS)
    zi = np.exp(-1j * omega * ts)

    def ev(p):
        return np.polyval(p[::-1], zi)

    loop = (ev(bp) * (ev(bc) * ev(ad) + ev(bd) * ev(ac)) * ev(rn)
            / (ev(ap) * ev(ac) * ev(ad) * ev(rd)))
    return margins_from_response(omega, loop)



def d_noise(kd: float, stages, f_hz: np.ndarray, gyro_psd: np.ndarray,
            gyro_gain: np.ndarray | float = 1.0) -> float:
    """RMS D term [PID-sum units] from a gyro PSD [(deg/s)^2/Hz] through ``kd s F(s)``
    (``gyro_gain``: the gain of a gyro filter change on the logged gyro, per frequency)."""
    h = kd * 2 * math.pi * f_hz * np.abs(chain_response(stages, f_hz)) * gyro_gain
    return band_rms(f_hz, h ** 2 * gyro_psd)


@dataclass(frozen=True, kw_only=True)
class RateAxisTune:
    """Tuned gains of one axis and the checks of the result.

    Attributes
    ----------
    axis : str
    native : dict of str -> float
        ``{"p", "i", "d"}`` in the firmware's units.
    pid : PidGains
        The same in PID-sum units (with the proposed D filter).
    itae_worst : float
        Worst ITAE over the corners [s^2] (unit step).
    itae_flown : float
        Worst ITAE of the flown gains without feed-forward [s^2].
        (ITAE here: of the unit setpoint step plus of the ``DIST_PID_SUM`` disturbance step
        per ``STEP_DEG_S``.)
    phase_margin_deg, gain_margin_db : float
        Worst over the corners.
    peak_pid_sum : float
        Worst peak |PID sum| of a ``STEP_DEG_S`` step; ``pid_sum_limit`` its limit.
    pid_sum_limit : float
    d_noise, d_noise_flown : float
        RMS D term at the motors [PID-sum units], proposed and flown.
    checks : dict of str -> bool
        Margins, headroom, D noise, bounds, and ``responds``: the step reaches ``MIN_REACH``
        within ``STEP_S`` on every corner (a loop with no gain has endless margins).
    """

    axis: str
    native: dict
    pid: PidGains
    itae_worst: float
    itae_flown: float
    phase_margin_deg: float
    gain_margin_db: float
    peak_pid_sum: float
    pid_sum_limit: float
    d_noise: float
    d_noise_flown: float
    checks: dict = field(default_factory=dict)

    @property
    def ok(self) -> bool:
        """All checks hold."""
        return all(self.checks.values())

    def to_dict(self) -> dict:
        """JSON-ready."""
        return {"axis": self.axis, "native": dict(self.native), "itae_worst": self.itae_worst,
                "itae_flown": self.itae_flown, "phase_margin_deg": self.phase_margin_deg,
                "gain_margin_db": self.gain_margin_db, "peak_pid_sum": self.peak_pid_sum,
                "pid_sum_limit": self.pid_sum_limit, "d_noise": self.d_noise,
                "d_noise_flown": self.d_noise_flown,
                "d_filter": [[kind, cutoff] for kind, cutoff in self.pid.d_filter],
                "gyro_change": [list(c) for c in self.pid.gyro_change],
                "checks": dict(self.checks), "ok": self.ok}


def _simplex(x: np.ndarray, step: float) -> np.ndarray:
    """A Nelder-Mead start simplex: ``x`` and ``x`` moved by ``step`` (log units) along each
    coordinate."""
    return np.vstack([x, x + step * np.eye(x.size)])


def _with_cutoff(stages: tuple, cutoff_hz: float) -> tuple:
    """``stages`` with the first one's cutoff replaced."""
    return ((stages[0][0], cutoff_hz),) + tuple(stages[1:])


def _itae(t, y):
    return float(np.trapezoid(t * np.abs(1.0 - y), t))


def tune_rate_axis(axis: str, plants: list[RateAxisPlant], flown: PidGains, *,
                   scales: dict, high: dict, d_filter: tuple, pid_sum_limit: float,
                   f_hz: np.ndarray, gyro_psd: np.ndarray,
                   firmware_pid_sum_limit: float = 1000.0,
                   max_d_noise_growth: float = MAX_D_NOISE_GROWTH,
                   min_phase_margin_deg: float = MIN_PHASE_MARGIN_DEG,
                   min_gain_margin_db: float = MIN_GAIN_MARGIN_DB,
                   d_cutoff_hz: tuple | None = None, gyro_filter: tuple = (),
                   gyro_cutoff_hz: tuple | None = None,
                   warm_native: dict | None = None) -> RateAxisTune:
    """Tune P, I, D of one axis robustly over ``plants`` (and the D and gyro low-pass
    cutoffs, when ``d_cutoff_hz`` and ``gyro_cutoff_hz`` give their ranges).

    Parameters
    ----------
    axis : str
    plants : list of RateAxisPlant
        Corners of the identification interval (:func:`corners`).
    flown : PidGains
        The gains that flew (PID-sum units, their D filter, their FF).
    scales : dict
        PID-sum units per firmware unit of ``"p"``, ``"i"``, ``"d"``.
    high : dict
        Upper bounds of ``"p"``, ``"i"``, ``"d"`` in firmware units (their ranges).
    d_filter : tuple
        The proposed D low-pass stages.
    pid_sum_limit : float
        Largest PID sum the logged motor headroom allows [PID-sum units]; the flown gains'
        demand for the same step is allowed too, up to ``firmware_pid_sum_limit``.
    f_hz, gyro_psd : numpy.ndarray
        The measured gyro PSD [(deg/s)^2/Hz] of this axis.
    firmware_pid_sum_limit : float
        The firmware's ``pidsum_limit`` [PID-sum units].
    max_d_noise_growth, min_phase_margin_deg, min_gain_margin_db : float
        Spec limits.
    d_cutoff_hz : (float, float), optional
        ``(low, high)`` [Hz]: the cutoff of ``d_filter``'s first stage is a variable in this
        range (the same bounds give a fixed cutoff), traded by the search between the phase
        it costs the loop and the D-term noise it lets through (the ``d_noise`` limit). None:
        ``d_filter`` as given.
    gyro_filter : (str, float, str)
        The flown gyro low-pass ``(kind, cutoff_hz)`` (its lag is inside ``plants``) and the
        kind the proposal writes.
    gyro_cutoff_hz : (float, float), optional
        ``(low, high)`` [Hz]: the gyro low-pass cutoff is a variable in this range, traded the
        same way (the loop sees the ratio of the proposed to the flown stage,
        :attr:`PidGains.gyro_change`, and so does the gyro noise); None: as flown.
    warm_native : dict, optional
        Gains (firmware units) a neighbouring tune of this axis found: the search starts there
        (a short one) instead of from the flown gains.

    Returns
    -------
    RateAxisTune
    """
    noise_flown = d_noise(flown.kd, flown.d_filter, f_hz, gyro_psd)
    use_d = flown.kd > 0 and high["d"] > 0
    names = ("p", "i", "d") if use_d else ("p", "i")
    cut_lo, cut_hi = d_cutoff_hz if d_cutoff_hz and d_filter else (None, None)
    free_cut = use_d and cut_lo is not None and cut_hi > cut_lo
    if cut_lo is not None:
        start_cut = float(min(max(round(d_filter[0][1]), cut_lo), cut_hi))   # whole hertz
    gyro_lo, gyro_hi = gyro_cutoff_hz if gyro_cutoff_hz and gyro_filter else (None, None)
    free_gyro = gyro_lo is not None and gyro_hi > gyro_lo
    if gyro_lo is not None:
        start_gyro = float(min(max(round(gyro_filter[1]), gyro_lo), gyro_hi))
    start_native = {"p": flown.kp / scales["p"], "i": flown.ki / scales["i"],
                    "d": flown.kd / scales["d"] if scales["d"] else 0.0}
    # the trust region of the stand path: the identification is trusted within TRUST_FACTOR
    # of the flown gains, and I keeps RATE_I_MIN_FRACTION of its integral action
    firmware_high = dict(high)
    lo = {n: max(GAIN_FLOOR, start_native[n] / TRUST_FACTOR) for n in names}
    lo["i"] = max(lo["i"], RATE_I_MIN_FRACTION * start_native["i"])
    high = {n: (min(high[n], start_native[n] * TRUST_FACTOR) if start_native.get(n, 0) > 0
                else high[n]) for n in high}
    high = {n: max(high[n], lo.get(n, 0.0)) for n in high}

    def pid_of(x, setting):
        g = {n: float(np.clip(math.exp(v), lo[n], high[n])) for n, v in zip(names, x)}
        g.setdefault("d", 0.0)
        cutoff, gyro = setting
        stages = _with_cutoff(d_filter, cutoff) if cutoff is not None else d_filter
        change = ((*gyro_filter[:2], gyro_filter[2], gyro),) if gyro is not None else ()
        return g, PidGains(kp=g["p"] * scales["p"], ki=g["i"] * scales["i"],
                           kd=g["d"] * scales["d"], d_filter=stages, gyro_change=change)

    ts = 1.0 / SIM_HZ
    t = np.arange(int(round(STEP_S * SIM_HZ))) * ts
    step = lfilter(*band_limit_coefficients(STEP_SMOOTH_HZ, SIM_HZ), np.ones(t.size))
    push = np.full(t.size, DIST_PID_SUM)

    def evaluate(pid):
        # per corner, as closed_loop_step, disturbance_step and rate_loop_margins (one build)
        worst = dict(itae=0.0, pm=math.inf, gm=math.inf, peak=0.0, reach=math.inf)
        ratio = _gyro_ratio(pid, ts)
        for plant in plants:
            polys = _polys(plant, pid, ts)
            num, effort, dist, den = _closed_from(polys, ratio)
            y, u, yd = lfilter(num, den, step), lfilter(effort, den, step), lfilter(dist, den, push)
            itae = (_itae(t, y) + _itae(t, 1.0 - yd / STEP_DEG_S)
                    if np.all(np.isfinite(y)) and np.all(np.isfinite(yd)) else math.inf)
            m = _margins_from(polys, ratio, SIM_HZ)
            worst["itae"] = max(worst["itae"], itae)
            worst["reach"] = min(worst["reach"], float(np.max(y)) if y.size else 0.0)
            worst["pm"] = min(worst["pm"], m.phase_margin_deg)
            worst["gm"] = min(worst["gm"], m.gain_margin_db)
            peak = float(np.max(np.abs(u))) * STEP_DEG_S if np.all(np.isfinite(u)) else math.inf
            worst["peak"] = max(worst["peak"], peak)
        worst["noise"] = d_noise(pid.kd, pid.d_filter, f_hz, gyro_psd,
                                 _gyro_ratio_gain(pid, f_hz))
        return worst

    noise_cap = (1 + max_d_noise_growth) * noise_flown
    flown_nff = PidGains(kp=flown.kp, ki=flown.ki, kd=flown.kd, d_filter=flown.d_filter)
    flown_eval = evaluate(flown_nff)
    # the motors may be asked for what the flown gains ask, or the headroom if that is more
    pid_sum_limit = max(pid_sum_limit, min(flown_eval["peak"], firmware_pid_sum_limit))

    def cost(x, setting):
        _, pid = pid_of(x, setting)
        w = evaluate(pid)
        if not math.isfinite(w["itae"]):
            return 1e9
        viol = (max(0.0, min_phase_margin_deg + PM_CUSHION_DEG - w["pm"]) / 10.0
                + max(0.0, min_gain_margin_db + GM_CUSHION_DB - w["gm"]) / 2.0
                + max(0.0, w["peak"] / (pid_sum_limit * (1 - PEAK_CUSHION)) - 1.0)
                + (max(0.0, w["noise"] / (noise_cap * (1 - NOISE_CUSHION)) - 1.0)
                   if noise_cap > 0 else 0.0))
        return w["itae"] + PENALTY * viol

    def search(setting, x_start=None):
        """The best gains at one filter setting ``(D cutoff, gyro cutoff)``: from the flown
        gains (softer while infeasible), or from ``x_start`` (a neighbouring setting's best)."""
        if x_start is not None:
            return minimize(cost, x_start, args=(setting,), method="Nelder-Mead",
                            options={"maxiter": NM_WARM_ITER, "xatol": 1e-3, "fatol": 1e-6,
                                     "initial_simplex": _simplex(x_start, NM_WARM_STEP)})
        x0 = np.log([max(start_native[n], lo[n]) for n in names])
        best = None
        for scale in SOFTER_STARTS:
            res = minimize(cost, x0 + math.log(scale), args=(setting,), method="Nelder-Mead",
                           options={"maxiter": NM_MAX_ITER, "xatol": 1e-3, "fatol": 1e-6})
            if best is None or res.fun < best.fun:
                best = res
            if best.fun < 1.0:          # no penalty paid (the ITAE alone stays far below 1)
                break
        return best

    setting = (start_cut if cut_lo is not None else None,
               start_gyro if gyro_lo is not None else None)
    if warm_native is not None:
        best = search(setting, np.log([min(max(warm_native.get(n, lo[n]), lo[n]), high[n])
                                       for n in names]))
    else:
        best = search(setting)
    # each free cutoff by octaves from the flown one, up (phase) then down (noise), the gains
    # re-tuned at each from the best so far, while the cost falls: the D cutoff, then the gyro's
    for k, free, low, top in ((0, free_cut, cut_lo, cut_hi), (1, free_gyro, gyro_lo, gyro_hi)):
        if not free:
            continue
        for factor in (2.0, 0.5):
            moved = False
            while True:
                nxt = float(min(max(round(setting[k] * factor), low), top))
                if nxt == setting[k]:
                    break
                trial = (nxt, setting[1]) if k == 0 else (setting[0], nxt)
                res = search(trial, best.x)
                if res.fun >= best.fun * (1 - CUTOFF_GAIN):
                    break
                best, setting, moved = res, trial, True
            if moved:
                break
    native, pid = pid_of(best.x, setting)
    native = {n: float(round(v)) for n, v in native.items()}   # what the file will hold
    pid = PidGains(kp=native["p"] * scales["p"], ki=native["i"] * scales["i"],
                   kd=native["d"] * scales["d"], d_filter=pid.d_filter,
                   gyro_change=pid.gyro_change)
    w = evaluate(pid)
    itae_flown = flown_eval["itae"]
    checks = {"phase_margin": w["pm"] >= min_phase_margin_deg - 1e-6,
              "gain_margin": w["gm"] >= min_gain_margin_db - 1e-6,
              "motor_headroom": w["peak"] <= pid_sum_limit * (1 + 1e-6),
              "d_noise": w["noise"] <= noise_cap * (1 + 1e-6) or noise_flown == 0 == w["noise"],
              "in_range": all(0 <= native[n] <= firmware_high[n] for n in native),
              "responds": w["reach"] >= MIN_REACH}
    return RateAxisTune(axis=axis, native=native, pid=pid, itae_worst=w["itae"],
                        itae_flown=itae_flown, phase_margin_deg=w["pm"], gain_margin_db=w["gm"],
                        peak_pid_sum=w["peak"], pid_sum_limit=pid_sum_limit, d_noise=w["noise"],
                        d_noise_flown=noise_flown, checks=checks)
