"""The rate plant that flies like the log: fitted in closed loop, by output error.

The loop of one axis is flown again in simulation on the log's own setpoint: the controller as
the log flew it (the flown gains times the factors the controller replay finds against the
logged terms, :mod:`quadtune.flightlog.replay`: TPA, dynamic D, iterm relax on average) around
the plant :class:`~quadtune.identify.rate_plant.RateAxisPlant` with rate damping; the logged
feed-forward term, a function of the setpoint alone (its smoothing, interpolation and boost as
the firmware computed them), enters as logged. Each flying span starts where the logged gyro
is. The plant ``(b, tau, damping[, b_spin])`` at each whole-sample delay ``d`` up to
:data:`~quadtune.flightlog.defaults.LOOP_DELAY_MAX_S` is the least-squares fit of the
simulated to the logged gyro over the whole flight (output error: the setpoint is the only
input, so neither a disturbance observer nor the pilot's corrections can stand in for the
plant's dynamics); the best delay wins.

The model's credential (:class:`LoopAgreement`): the simulated flight's step response, measured
by the same deconvolution as the log's (:func:`~quadtune.analysis.step_response.measured_step_response`
on the same samples), agrees with the log's on t50 and t90 within
:data:`~quadtune.flightlog.defaults.LOOP_TIME_TOLERANCE` and on the peak within
:data:`~quadtune.flightlog.defaults.LOOP_PEAK_TOLERANCE` (issue 22's bar). Through the one
estimator, the windows, tapers and Wiener shrinkage weigh model and log alike. The two halves
of the flight are fitted too (:attr:`FlownLoopFit.halves`): their spread is the
identification interval the tune is robust over, and "one craft, one plant" is checked on them
(:class:`OnePlant`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np
from scipy.optimize import least_squares
from scipy.signal import lfilter

from quadtune.analysis.step_response import (StepResponse, StepTimes, measured_step_response,
                                             step_times)
from quadtune.identify.rate_validate import RateInterval
from quadtune.tuning.rate_tune import PidGains, RateAxisPlant, loop_filters
from quadtune.flightlog import defaults as D

__all__ = ["FlownLoopFit", "LoopAgreement", "OnePlant", "flown_controller_gains",
           "fit_flown_loop", "simulate_flight", "flying_runs"]


@dataclass(frozen=True, kw_only=True)
class LoopAgreement:
    """The simulated flight's step response against the log's, both by deconvolution.

    Attributes
    ----------
    measured, simulated : StepTimes
        Of the logged and of the simulated gyro, same setpoint and samples.
    agrees : bool
        t50 and t90 within ``LOOP_TIME_TOLERANCE`` (relative) and the peak within
        ``LOOP_PEAK_TOLERANCE``.
    """

    measured: StepTimes
    simulated: StepTimes
    agrees: bool

    def misses(self) -> list[str]:
        """What is off, as ``"t90 31.4 ms against 17.7 ms measured"``."""
        out = []
        for name, m, s in (("t50", self.measured.t50_s, self.simulated.t50_s),
                           ("t90", self.measured.t90_s, self.simulated.t90_s)):
            if not (math.isfinite(m) and math.isfinite(s) and m > 0
                    and abs(s / m - 1) <= D.LOOP_TIME_TOLERANCE):
                out.append(f"{name} {1e3 * s:.1f} ms against {1e3 * m:.1f} ms measured")
        if not abs(self.simulated.peak - self.measured.peak) <= D.LOOP_PEAK_TOLERANCE:
            out.append(f"peak {self.simulated.peak:.2f} against {self.measured.peak:.2f} measured")
        return out

    def to_dict(self) -> dict:
        """JSON-ready."""
        return {"measured": self.measured.to_dict(), "simulated": self.simulated.to_dict(),
                "agrees": self.agrees, "t_tolerance": D.LOOP_TIME_TOLERANCE,
                "peak_tolerance": D.LOOP_PEAK_TOLERANCE}


@dataclass(frozen=True, kw_only=True)
class OnePlant:
    """Whether the two halves of the flight give one plant.

    Attributes
    ----------
    b_difference, lag_difference : float
        ``|x1 / x2 - 1|`` of ``b`` and of the lag ``tau + d`` [1].
    holds : bool
        ``b`` within ``ONE_PLANT_B`` and the lag within ``ONE_PLANT_LAG``.
    """

    b_difference: float
    lag_difference: float
    holds: bool

    def to_dict(self) -> dict:
        """JSON-ready."""
        return {"b_difference": self.b_difference, "lag_difference": self.lag_difference,
                "holds": self.holds, "b_tolerance": D.ONE_PLANT_B,
                "lag_tolerance": D.ONE_PLANT_LAG}


@dataclass(frozen=True, kw_only=True)
class FlownLoopFit:
    """The plant fitted so that the flown controller's loop flies like the log.

    Attributes
    ----------
    plant : RateAxisPlant
        Of the whole flight.
    controller : PidGains
        The controller flown in the simulation (effective gains; ``kf`` 0 when the logged
        feed-forward is the input).
    fit_pct : float
        Share of the logged gyro's variance the simulated flight explains [%].
    rms_error : float
        Rms of simulated minus logged gyro [deg/s].
    halves : tuple of RateAxisPlant
        The plants of the first and of the second half of the flight (empty when a half is
        too short).
    agreement : LoopAgreement or None
        None when either step response cannot be measured.
    flown_step : StepResponse or None
        The simulated flight's step response, measured as the log's.
    rate_hz : float
        The log's rate [Hz].
    runs : tuple of (int, int)
        The flying runs, as index ranges of the flying samples.
    setpoint, gyro, feedforward : numpy.ndarray
        The flying samples' setpoint and gyro [deg/s] and logged feed-forward (None when not
        logged) [controller units].
    simulated : numpy.ndarray
        The simulated gyro on the flying samples [deg/s].
    """

    plant: RateAxisPlant
    controller: PidGains
    fit_pct: float
    rms_error: float
    halves: tuple = ()
    agreement: LoopAgreement | None = None
    flown_step: StepResponse | None = field(default=None, repr=False)
    rate_hz: float = math.nan
    runs: tuple = field(default=(), repr=False)
    setpoint: np.ndarray = field(default=None, repr=False)
    gyro: np.ndarray = field(default=None, repr=False)
    feedforward: np.ndarray | None = field(default=None, repr=False)
    simulated: np.ndarray = field(default=None, repr=False)

    def fly(self, controller: PidGains) -> StepResponse | None:
        """The step response, measured as the log's, of this plant flown with ``controller``
        (gains as flown, e.g. a proposal scaled by the replay's factors; ``kf`` 0 when the
        logged feed-forward is kept) on the log's setpoint; None when it diverges or cannot
        be measured."""
        y = simulate_flight(self.plant, controller, self.setpoint, self.gyro, self.runs,
                            self.rate_hz, self.feedforward)
        if not (np.all(np.isfinite(y)) and np.max(np.abs(y)) < D.LOOP_DIVERGED):
            return None
        return measured_step_response(self.setpoint, y, self.rate_hz)

    @property
    def one_plant(self) -> OnePlant | None:
        """The halves compared (None without both)."""
        if len(self.halves) != 2:
            return None
        p, q = self.halves
        db = abs(p.b / q.b - 1) if q.b else math.inf
        dl = abs((p.tau + p.d) / (q.tau + q.d) - 1) if q.tau + q.d > 0 else math.inf
        return OnePlant(b_difference=db, lag_difference=dl,
                        holds=bool(db <= D.ONE_PLANT_B and dl <= D.ONE_PLANT_LAG))

    @property
    def on_bound(self) -> tuple:
        """The parameters at a bound of the fit in the whole flight's plant or a half's
        (``"tau"``, ``"b"``, ``"damping"``): not determined by the log."""
        out = []
        for p in (self.plant,) + tuple(self.halves):
            for name, value, (lo, hi) in (("tau", p.tau, D.LOOP_TAU_BOUNDS),
                                          ("b", p.b, D.LOOP_B_BOUNDS),
                                          ("damping", p.damping, (-math.inf, D.LOOP_DAMPING_MAX))):
                if name not in out and not lo * (1 + D.LOOP_BOUND_SHARE) < value < hi * (
                        1 - D.LOOP_BOUND_SHARE):
                    out.append(name)
        return tuple(out)

    @property
    def interval(self) -> RateInterval:
        """The identification interval: the span of the whole flight's and its halves' plants
        (the tune is robust over its corners)."""
        plants = (self.plant,) + tuple(self.halves)

        def span(values):
            return (float(min(values)), float(max(values)))

        return RateInterval(b=span([p.b for p in plants]), tau=span([p.tau for p in plants]),
                            d=span([p.d for p in plants]),
                            lag=span([p.tau + p.d for p in plants]), separable=True,
                            tau_d_correlation=math.nan)

    def to_dict(self) -> dict:
        """JSON-ready (without the simulated samples)."""
        def plant(p):
            return {"b": p.b, "tau_s": p.tau, "d_s": p.d, "damping_per_s": p.damping,
                    "b_spin": p.b_spin}

        c = self.controller
        one = self.one_plant
        return {"plant": plant(self.plant), "halves": [plant(p) for p in self.halves],
                "controller": {"kp": c.kp, "ki": c.ki, "kd": c.kd, "kf": c.kf},
                "fit_pct": self.fit_pct, "rms_error_deg_s": self.rms_error,
                "interval": self.interval.to_dict(),
                "one_plant": None if one is None else one.to_dict(),
                "on_bound": list(self.on_bound),
                "agreement": None if self.agreement is None else self.agreement.to_dict()}


def flown_controller_gains(flown: PidGains, factors: dict, feedforward_logged: bool) -> PidGains:
    """The controller as the log flew it: ``flown`` with P, I and D times their effective
    ``factors`` (``{"p", "i", "d"}``, 1 for a term not given or not positive), and no
    feed-forward when the logged one enters the loop as an input."""
    def f(term):
        v = factors.get(term)
        return float(v) if v is not None and math.isfinite(v) and v > 0 else 1.0

    return replace(flown, kp=flown.kp * f("p"), ki=flown.ki * f("i"), kd=flown.kd * f("d"),
                   kf=0.0 if feedforward_logged else flown.kf)


def flying_runs(flying: np.ndarray) -> list[tuple[int, int]]:
    """Index ranges ``[i0, i1)`` of the runs of True in ``flying``."""
    x = np.r_[False, np.asarray(flying, bool), False].astype(np.int8)
    edges = np.flatnonzero(np.diff(x))
    return [(int(a), int(b)) for a, b in zip(edges[::2], edges[1::2])]


def simulate_flight(plant: RateAxisPlant, controller: PidGains, setpoint: np.ndarray,
                    gyro: np.ndarray, runs, rate_hz: float,
                    feedforward: np.ndarray | None = None) -> np.ndarray:
    """The gyro [deg/s] of the loop flown on ``setpoint`` over ``runs`` (NaN elsewhere), each
    run from the logged ``gyro`` at its start, ``feedforward`` [controller units] added to the
    controller output when given."""
    lf = loop_filters(plant, controller, rate_hz)
    out = np.full(np.asarray(gyro).size, np.nan)
    for a, b in runs:
        y = lfilter(lf.setpoint, lf.den, setpoint[a:b] - setpoint[a]) + gyro[a]
        if feedforward is not None:
            y = y + lfilter(lf.plant_input, lf.den, feedforward[a:b])
        out[a:b] = y
    return out


def _plant(x, d, k, spin) -> RateAxisPlant:
    return RateAxisPlant(b=float(x[0]), tau=float(x[1]), d=float(d), k=k,
                         damping=float(x[2]), b_spin=float(x[3]) if spin else 0.0)


def _fit(setpoint, gyro, feedforward, runs, controller, k, rate_hz, spin, starts,
         delays, n_start) -> tuple:
    """``(plant, x)``: the best fit over the whole-sample ``delays``, searched from ``n_start``
    (each start of ``starts`` there) towards the neighbour that lowers the cost, warm-started
    from the last fit, until neither does."""
    target = np.concatenate([gyro[a:b] for a, b in runs])
    b_scale = abs(starts[0][0])
    scale = [b_scale, 0.01, 1.0] + ([b_scale] if spin else [])
    lo = [D.LOOP_B_BOUNDS[0], D.LOOP_TAU_BOUNDS[0], 0.0] + ([0.0] if spin else [])
    hi = [D.LOOP_B_BOUNDS[1], D.LOOP_TAU_BOUNDS[1], D.LOOP_DAMPING_MAX] + (
        [D.LOOP_B_BOUNDS[1]] if spin else [])
    done = {}

    def at(n, x_starts):
        d = n / rate_hz

        def residual(x):
            y = simulate_flight(_plant(x, d, k, spin), controller, setpoint, gyro, runs,
                                rate_hz, feedforward)
            e = np.concatenate([y[a:b] for a, b in runs]) - target
            return e if np.all(np.isfinite(e)) and np.max(np.abs(e)) < D.LOOP_DIVERGED else (
                np.full(e.size, D.LOOP_DIVERGED))

        best = None
        for x0 in x_starts:
            res = least_squares(residual, np.clip(x0, lo, hi), bounds=(lo, hi), x_scale=scale,
                                ftol=D.LOOP_TOLERANCE, xtol=D.LOOP_TOLERANCE)
            if best is None or res.cost < best.cost:
                best = res
        done[n] = best
        return best

    n = min(max(n_start, delays[0]), delays[-1])
    best = at(n, starts)
    for step in (1, -1):
        while delays[0] <= n + step <= delays[-1] and n + step not in done:
            trial = at(n + step, [best.x])
            if trial.cost >= best.cost:
                break
            n, best = n + step, trial
    return _plant(best.x, n / rate_hz, k, spin), best.x


def fit_flown_loop(gyro, setpoint, flying, *, controller: PidGains, k: float, rate_hz: float,
                   spin: bool = False, b_start: float = 5e4,
                   feedforward=None, measured: StepResponse | None = None
                   ) -> FlownLoopFit | None:
    """Fit the plant whose closed loop with ``controller`` flies like the log (module
    docstring), with its halves and its credential.

    Parameters
    ----------
    gyro, setpoint : numpy.ndarray
        The log's gyro and rate setpoint [deg/s], every sample.
    flying : numpy.ndarray of bool
        The samples flown (simulated, fitted and measured; each run of them from its first
        logged gyro).
    controller : PidGains
        The controller as flown (:func:`flown_controller_gains`).
    k : float
        Axis command per ``output / 1000`` [1] (the plant's ``k``).
    rate_hz : float
        The log's rate [Hz].
    spin : bool
        Fit ``b_spin`` too (yaw).
    b_start : float
        Scale of the starts of ``b`` [deg/s^2] (another fit's).
    feedforward : numpy.ndarray, optional
        The logged feed-forward term [controller units], every sample.
    measured : StepResponse, optional
        The log's step response on the flying samples, when already measured (else measured
        here).

    Returns
    -------
    FlownLoopFit or None
        None when the log has less than ``LOOP_MIN_FLYING_S`` of flight.
    """
    fly = np.asarray(flying, bool)
    g, sp = np.asarray(gyro, float)[fly], np.asarray(setpoint, float)[fly]
    ff = None if feedforward is None else np.asarray(feedforward, float)[fly]
    lengths = [b - a for a, b in flying_runs(fly)]
    ends = np.cumsum(lengths)
    runs = tuple((int(e - n), int(e)) for e, n in zip(ends, lengths))
    if g.size < D.LOOP_MIN_FLYING_S * rate_hz or not np.all(np.isfinite(sp)):
        return None
    delays = range(0, int(round(D.LOOP_DELAY_MAX_S * rate_hz)) + 1)
    b0 = abs(b_start) if b_start else 5e4
    starts = [[b0 * m, D.LOOP_TAU_START, 1.0] + ([0.2 * b0 * m] if spin else [])
              for m in D.LOOP_B_STARTS]
    n0 = int(round(D.LOOP_DELAY_START_S * rate_hz))
    plant, x = _fit(sp, g, ff, runs, controller, k, rate_hz, spin, starts, delays, n0)
    halves = []
    for part in _halves(runs):
        if sum(b - a for a, b in part) < D.LOOP_MIN_FLYING_S * rate_hz:
            halves = []
            break
        halves.append(_fit(sp, g, ff, part, controller, k, rate_hz, spin, [x], delays,
                           int(round(plant.d * rate_hz)))[0])
    y = simulate_flight(plant, controller, sp, g, runs, rate_hz, ff)
    rms = float(np.sqrt(np.mean((y - g) ** 2)))
    fit_pct = float(100.0 * (1.0 - rms / np.std(g))) if np.std(g) > 0 else math.nan
    fit = FlownLoopFit(plant=plant, controller=controller, fit_pct=fit_pct, rms_error=rms,
                       halves=tuple(halves), rate_hz=float(rate_hz), runs=runs, setpoint=sp,
                       gyro=g, feedforward=ff, simulated=y)
    if measured is None:
        measured = measured_step_response(sp, g, rate_hz)
    flown = fit.fly(controller)
    if measured is None or flown is None:
        return fit
    m, s = step_times(measured.t, measured.mean), step_times(flown.t, flown.mean)
    return replace(fit, flown_step=flown,
                   agreement=LoopAgreement(measured=m, simulated=s, agrees=_agrees(m, s)))


def _agrees(m: StepTimes, s: StepTimes) -> bool:
    ok = [math.isfinite(x) and math.isfinite(y) and x > 0 and abs(y / x - 1) <= D.LOOP_TIME_TOLERANCE
          for x, y in ((m.t50_s, s.t50_s), (m.t90_s, s.t90_s))]
    return bool(all(ok) and abs(s.peak - m.peak) <= D.LOOP_PEAK_TOLERANCE)


def _halves(runs) -> tuple:
    """The runs cut into the first and the second half of their samples."""
    total = sum(b - a for a, b in runs)
    first, second, seen = [], [], 0
    for a, b in runs:
        cut = a + max(0, min(b - a, total // 2 - seen))
        if cut > a:
            first.append((a, cut))
        if b > cut:
            second.append((cut, b))
        seen += b - a
    return first, second
