"""One preparation of a flight log, for the tune, the before/after pair and the batch.

:func:`prepare_log` reads the log, checks it against its firmware's log conventions
(:attr:`quadtune.firmware.base.FirmwareAdapter.log`), resamples it to at most
:data:`~quadtune.flightlog.defaults.FIT_MAX_HZ`, fits the rate loop at that one rate
(:func:`quadtune.identify.rate_loop.fit_rate_loop`, or reuses a given fit when it was made of the
same log at the same rate, :func:`reusable_fit`), judges the fit against the zero-order and ARX
baselines, and per axis measures what the log flew: the plant in controller units, the flown
gains, the measured step response (Wiener deconvolution of setpoint -> gyro) and the noise
spectra. Everything downstream reads the :class:`PreparedLog`.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from quadtune.model import InputError

from quadtune.data.recording import Recording
from quadtune.analysis.noise import Spectrum, ThrottleSpectrum, psd, psd_over_throttle
from quadtune.analysis.step_response import StepResponse, measured_step_response
from quadtune.firmware.base import log_conventions
from quadtune.firmware.log_conventions import LogConventions
from quadtune.identify.defaults import RATE_MIN_HZ
from quadtune.identify.rate_inputs import AXES, GYRO_COLUMNS, axis_commands, source_of
from quadtune.identify.rate_loop import fit_rate_loop
from quadtune.identify.rate_result import RateFitResult
from quadtune.identify.rate_validate import AxisValidation, validate_rate_fit
from quadtune.tuning.rate_tune import PidGains, RateAxisPlant
from quadtune.flightlog.defaults import FIT_MAX_HZ
from quadtune.flightlog.loop_fit import FlownLoopFit, fit_flown_loop, flown_controller_gains
from quadtune.flightlog.replay import ControllerReplay, replay_controller
from quadtune.flightlog.source import read_flight_log

__all__ = ["OpenedLog", "AxisLog", "PreparedLog", "open_log", "prepare_log", "reusable_fit",
           "at_fit_rate", "slow_log_hint", "command_per_pid_sum", "flown_pid_gains"]


@dataclass(frozen=True, kw_only=True)
class OpenedLog:
    """A flight log read and checked against its firmware's log conventions (no fit yet).

    Attributes
    ----------
    path : Path
        The log as given.
    recording : Recording
        The log as logged.
    conventions : LogConventions
        Its firmware's log conventions.
    seconds : float
        Time to read and check it [s].
    """

    path: Path
    recording: Recording = field(repr=False)
    conventions: LogConventions = field(repr=False)
    seconds: float = 0.0

    @property
    def fc(self) -> dict:
        """The log's ``[fc]``."""
        return self.recording.meta.get("fc", {})


@dataclass(frozen=True, kw_only=True)
class AxisLog:
    """What one axis of a log flew.

    Attributes
    ----------
    axis : str
    gyro : numpy.ndarray
        Gyro of the flying samples [deg/s].
    setpoint : numpy.ndarray or None
        Rate setpoint of the flying samples [deg/s] (None when the log has none).
    output_logged : bool
        Whether the controller output is logged (else the mix scales the gains).
    k_mix : float
        Axis command per ``output / 1000`` [1] (the plant's ``k``).
    plant : RateAxisPlant
        The fitted plant in controller units.
    flown : PidGains
        The gains that flew, in controller units, with their D filter.
    flown_native : dict
        The flown gains as the firmware names them.
    measured : StepResponse or None
        Measured step response (None: too few windows with setpoint movement, or no setpoint).
    gyro_psd : Spectrum
    dterm_psd : Spectrum or None
        Of the logged D term, when logged.
    gyro_psd_over_throttle : ThrottleSpectrum or None
        When the throttle is logged.
    validation : AxisValidation
        The rate model against the baselines on held-out windows.
    replay : ControllerReplay or None
        The flown gains' controller against the logged terms (None without a setpoint).
    loop : FlownLoopFit or None
        The plant fitted so that the controller as flown flies like the log
        (:mod:`quadtune.flightlog.loop_fit`); None without a setpoint, without logged
        controller terms or with too short a flight.
    """

    axis: str
    gyro: np.ndarray = field(repr=False)
    setpoint: np.ndarray | None = field(repr=False)
    output_logged: bool
    k_mix: float
    plant: RateAxisPlant
    flown: PidGains
    flown_native: dict
    measured: StepResponse | None
    gyro_psd: Spectrum
    dterm_psd: Spectrum | None
    gyro_psd_over_throttle: ThrottleSpectrum | None
    validation: AxisValidation
    replay: ControllerReplay | None = None
    loop: FlownLoopFit | None = None


@dataclass(frozen=True, kw_only=True)
class PreparedLog:
    """A flight log read, fitted and measured once (:func:`prepare_log`).

    Attributes
    ----------
    path : Path
        The log as given.
    recording : Recording
        The log at the fit's rate (resampled when it was faster than ``FIT_MAX_HZ``).
    conventions : LogConventions
        Its firmware's log conventions.
    fc : dict
        The log's ``[fc]`` (``native`` holds the header's settings).
    fit : RateFitResult
        The rate-loop fit at :attr:`rate_hz`.
    rate_hz : float
        The rate of the fit and of every analysis [Hz].
    headroom : float
        The motors' median distance from their limits while flying [1].
    axes : dict of str -> AxisLog
    stage_s : dict of str -> float
        Wall time of ``import``, ``rate_fit``, ``baselines`` and ``analysis`` [s].
    """

    path: Path
    recording: Recording = field(repr=False)
    conventions: LogConventions = field(repr=False)
    fc: dict = field(repr=False)
    fit: RateFitResult = field(repr=False)
    rate_hz: float
    headroom: float
    axes: dict
    stage_s: dict = field(default_factory=dict)

    @property
    def native(self) -> dict:
        """The log header's settings (``[fc.native]``)."""
        return self.fc.get("native", {})

    @property
    def family(self) -> str:
        """The firmware family of the log."""
        return self.conventions.family


def at_fit_rate(rec: Recording) -> Recording:
    """The log at the one rate of its fit and analysis: resampled to ``FIT_MAX_HZ`` when it was
    logged faster (the fit's cost grows with the samples), else as logged."""
    if rec.dt > 0 and 1.0 / rec.dt > FIT_MAX_HZ * (1 + 1e-6):
        return rec.resample(FIT_MAX_HZ)
    return rec


def slow_log_hint(rec: Recording) -> str | None:
    """What to do about a log too slow for the rate fit, from its firmware's log conventions
    (None when the log is fast enough or its firmware has no advice)."""
    if not (rec.dt > 0 and 1.0 / rec.dt < RATE_MIN_HZ):
        return None
    try:
        return log_conventions(rec.meta.get("fc", {}).get("firmware")).slow_log_hint()
    except InputError:
        return None


def reusable_fit(fit: RateFitResult | None, rec: Recording) -> bool:
    """The one rule for reusing a rate fit: it was made of this log (its source) at the rate the
    preparation analyses it (the log's, at most ``FIT_MAX_HZ``)."""
    if fit is None or not rec.dt > 0:
        return False
    same_source = fit.source is None or source_of(rec) is None or fit.source == source_of(rec)
    return same_source and abs(fit.log_rate_hz * rec.dt - 1.0) < 1e-6


def open_log(log) -> OpenedLog:
    """Read a flight log and check it against its firmware's log conventions.

    Parameters
    ----------
    log : path-like or Recording
        ``.bbl``/``.bfl`` blackbox log, PX4 ``.ulg``, a converted recording (table + sidecar),
        or such a recording already loaded.

    Raises
    ------
    InputError
        The log does not decode, is of a firmware quadtune does not tune from, lacks the gains
        in its header, or is too slow for the rate fit (with what to do).
    """
    t0 = time.perf_counter()
    rec = log if isinstance(log, Recording) else read_flight_log(log)
    path = Path(rec.path) if isinstance(log, Recording) and rec.path else Path(str(log))
    conventions = _conventions(rec, rec.meta.get("fc", {}), path)
    return OpenedLog(path=path, recording=rec, conventions=conventions,
                     seconds=time.perf_counter() - t0)


def prepare_log(log, *, rate_fit: RateFitResult | None = None,
                loop_fit: bool = True) -> PreparedLog:
    """Read, check, fit and measure a flight log (see the module docstring).

    Parameters
    ----------
    log : path-like, Recording or OpenedLog
        ``.bbl``/``.bfl`` blackbox log, PX4 ``.ulg``, a converted recording (table + sidecar),
        such a recording already loaded, or a log :func:`open_log` opened.
    rate_fit : RateFitResult, optional
        A rate fit of this log already made; used when :func:`reusable_fit`, else fitted again.
    loop_fit : bool
        Fit the plant that flies like the log (:mod:`quadtune.flightlog.loop_fit`) where the
        log holds the controller's terms (default); False: the prediction-error fit's plant
        alone (as for a log without logged terms).

    Returns
    -------
    PreparedLog

    Raises
    ------
    InputError
        The log does not decode, is of a firmware quadtune does not tune from, lacks the gains
        in its header, is too slow for the rate fit (with what to do), or has no flying part.
    """
    opened = log if isinstance(log, OpenedLog) else open_log(log)
    stage, clock = {}, time.perf_counter()

    def lap(name):
        nonlocal clock
        now = time.perf_counter()
        stage[name] = now - clock
        clock = now

    rec, path, conventions, fc = opened.recording, opened.path, opened.conventions, opened.fc
    rec = at_fit_rate(rec)
    lap("import")
    stage["import"] += opened.seconds
    fit = rate_fit if reusable_fit(rate_fit, rec) else fit_rate_loop(rec)
    lap("rate_fit")
    validation = validate_rate_fit(rec, fit)
    lap("baselines")
    rate = fit.log_rate_hz
    rec_u = rec.resample(rate) if fit.resampled else rec
    fly = fit.flying(rec_u.t)
    commands = axis_commands(rec_u, layout=fit.layout)
    cmd = rec_u.data[[c for c in rec_u.data.columns if c.startswith("cmd_")]].to_numpy(float)
    headroom = float(min(np.percentile(1 - cmd.max(axis=1)[fly], 50),
                         np.percentile(cmd.min(axis=1)[fly], 50)))
    throttle = rec_u.data["rc_throttle"].to_numpy(float) if "rc_throttle" in rec_u.data else None
    native = fc.get("native", {})
    axes = {axis: _axis(axis, rec_u, fit, validation[axis], conventions, native, commands, fly,
                        throttle, loop_fit) for axis in AXES}
    lap("analysis")
    return PreparedLog(path=path, recording=rec, conventions=conventions, fc=fc, fit=fit,
                       rate_hz=rate, headroom=headroom, axes=axes, stage_s=stage)


def _conventions(rec: Recording, fc: dict, path: Path) -> LogConventions:
    """The log's firmware conventions, after the checks a log must pass before the fit."""
    try:
        conventions = log_conventions(fc.get("firmware"))
    except InputError as exc:
        raise InputError(exc.message, path=path, field=exc.field) from None
    conventions.check(rec, path)
    hint = slow_log_hint(rec)
    if hint:
        raise InputError(
            f"the {conventions.name} log is at {1.0 / rec.dt:.3g} Hz; tuning the rate loop needs "
            f"{RATE_MIN_HZ:g} Hz or faster (its dynamics, motor lag and delay, are at 20-100 "
            f"Hz): {hint}", path=path, field="t")
    return conventions


def _axis(axis, rec, fit, validation, conventions, native, commands, fly, throttle,
          loop_fit) -> AxisLog:
    rate = fit.log_rate_hz
    output = conventions.output(rec, axis)
    if output is None:                       # no controller output logged: the mix's
        k_mix = conventions.command_per_output(rec, fit.layout)[axis]
    else:
        k_mix = command_per_pid_sum(commands[axis][fly], np.asarray(output)[fly])
    g = rec.data[GYRO_COLUMNS[axis]].to_numpy(float)[fly]
    sp_col = f"{GYRO_COLUMNS[axis]}_sp"
    sp = rec.data[sp_col].to_numpy(float)[fly] if sp_col in rec.data else None
    terms = conventions.terms(rec, axis)
    dterm = terms.get("d")
    flown = flown_pid_gains(conventions, native, axis)
    replay = None if sp is None else replay_controller(
        axis, gyro=g, setpoint=sp, terms={k: v[fly] for k, v in terms.items()}, flown=flown,
        native=native, rate_hz=rate, loop_hz=rec.meta.get("fc", {}).get("loop_rate_hz"))
    a = fit[axis]
    measured = measured_step_response(sp, g, rate, axis=axis) if sp is not None else None
    loop = None
    if replay is not None and loop_fit:
        controller = flown_controller_gains(flown, {t: replay.factor(t) for t in "pid"},
                                            "f" in terms)
        loop = fit_flown_loop(rec.data[GYRO_COLUMNS[axis]].to_numpy(float),
                              rec.data[sp_col].to_numpy(float), fly, controller=controller,
                              k=k_mix, rate_hz=rate, spin=axis == "yaw", b_start=abs(a.b),
                              feedforward=terms.get("f"), measured=measured)
    return AxisLog(
        axis=axis, gyro=g, setpoint=sp, output_logged=output is not None, k_mix=k_mix,
        plant=RateAxisPlant(b=a.b, tau=a.tau, d=a.d, k=k_mix,
                            b_spin=float(a.values.get("b_spin", 0.0))),
        flown=flown,
        flown_native=conventions.flown_native(native, axis),
        measured=measured,
        gyro_psd=psd(g, rate, name=f"gyro {axis}", unit="deg/s"),
        dterm_psd=None if dterm is None else psd(dterm[fly], rate, name=f"D term {axis}",
                                                 unit="PID sum"),
        gyro_psd_over_throttle=None if throttle is None else psd_over_throttle(
            g, throttle[fly], rate, name=f"gyro {axis}", unit="deg/s"),
        validation=validation, replay=replay, loop=loop)


def flown_pid_gains(conventions: LogConventions, native: dict, axis: str) -> PidGains:
    """The rate gains of ``axis`` that flew, in controller (PID-sum) units with the flown D
    low-pass stages, as the firmware's log conventions read the header (``fc.native``).

    Parameters
    ----------
    conventions : LogConventions
        The log's firmware (:func:`quadtune.firmware.base.log_conventions`).
    native : dict
        Betaflight ``p_roll`` ... or PX4 ``MC_ROLLRATE_P`` ... with their filter settings.
    axis : str
        ``"roll"``, ``"pitch"`` or ``"yaw"``.
    """
    g = conventions.flown(native, axis)
    return PidGains(kp=g.kp, ki=g.ki, kd=g.kd, kf=g.kf, d_filter=g.d_filter)


def command_per_pid_sum(command: np.ndarray, pid_sum: np.ndarray) -> float:
    """The logged axis command per ``pidSum / 1000`` [1]: least-squares slope through the
    origin, means removed (``k`` of :class:`~quadtune.identify.rate_plant.RateAxisPlant`).

    Parameters
    ----------
    command : numpy.ndarray
        Axis command (:func:`~quadtune.identify.rate_inputs.axis_commands`) [1].
    pid_sum : numpy.ndarray
        Sum of the logged P, I, D, F terms of the axis [PID-sum units], same samples.
    """
    y = np.asarray(command, float)
    x = np.asarray(pid_sum, float) / 1000.0
    x, y = x - x.mean(), y - y.mean()
    den = float(x @ x)
    return float(x @ y / den) if den > 0 and math.isfinite(den) else 1.0
