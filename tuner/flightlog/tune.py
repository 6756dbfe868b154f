"""Tune from a flight log: prepared log -> per-axis analysis and tuning -> FC file -> report.json.

:func:`tune_flight_log` runs the stages: :func:`~quadtune.flightlog.prepare.open_log` and
:func:`~quadtune.flightlog.prepare.prepare_log` (or a :class:`PreparedLog` given), then
:func:`tune_prepared` (per axis :func:`tune_axis` with the D and gyro low-pass cutoffs in
:func:`d_cutoff_range` and :func:`gyro_cutoff_range`, then one setting of each filter the
firmware stores once, then :func:`proposed_file`), then :func:`write_log_tune`. A Betaflight or PX4 log needs no stand and no vehicle file: the rate model
is fitted in the log's own units (motor commands, and the controller output: Betaflight's PID
sum, PX4's torque setpoint), the gains are tuned in the firmware's units, and the vehicle only
carries the conversion to physical units for :func:`quadtune.firmware.propose.propose` (it
cancels in the written values; :data:`NOMINAL_VEHICLE` when none is given). What differs
between the firmwares is in each firmware's log conventions
(:mod:`quadtune.firmware.log_conventions`).

An axis is tuned when the rate model beats the zero-order and ARX baselines on it
(:func:`quadtune.identify.rate_validate.validate_rate_fit`), the model flies like the log (the
loop fit's credential, :mod:`quadtune.flightlog.loop_fit`, or without logged terms the model
step's), and the proposal's checks hold (:func:`quadtune.tuning.rate_tune.tune_rate_axis`).
The verdict is FLASH when at least one axis is tuned and the file has no problems: the other
axes are kept as flown (their gains and every filter), each with its reason and what to fly
(:attr:`LogTuneResult.notes`). Otherwise the file (written when every axis was tuned) is marked
DO NOT FLASH with the reasons, which say what to fly.
"""

from __future__ import annotations

import math
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from quadtune.model import InputError
from quadtune.model.controller import AxisGains, Gains
from quadtune.model.vehicle import load_vehicle

from quadtune.data.atomic import write_text
from quadtune.data.jsonio import write_json
from quadtune.analysis.filters import phase_delay_s
from quadtune.analysis.defaults import SETTLE_BAND, STEP_CUTOFF_HZ, STEP_LENGTH_S
from quadtune.analysis.step_response import StepResponse, step_difference, step_metrics
from quadtune.firmware.base import parse_firmware
from quadtune.firmware.propose import normalisation, physical_bounds, propose
from quadtune.identify.rate_inputs import AXES
from quadtune.identify.rate_validate import snap_advice
from quadtune.tuning.rate_tune import (MAX_D_NOISE_GROWTH, MIN_GAIN_MARGIN_DB,
                                       MIN_PHASE_MARGIN_DEG, STEP_DEG_S, closed_loop_step,
                                       corners, rate_loop_margins, tune_rate_axis)
from quadtune.flightlog.defaults import (B_FLOOR, D_CUTOFF_BAND_SHARE, D_CUTOFF_FLOOR_HZ,
                                        DIVERGED, LOOP_MIN_FLYING_S, LOOP_PEAK_TOLERANCE,
                                        LOOP_TIME_TOLERANCE,
                                        STEP_AGREEMENT_SPREADS)
from quadtune.firmware.propose import controller_structure
from quadtune.firmware.log_conventions import with_fc_params
from quadtune.tuning.defaults import TRUST_FACTOR
from quadtune.flightlog.outcome import REPORT_JSON, AxisOutcome, LogTuneResult, StepAgreement
from quadtune.flightlog.prepare import OpenedLog, PreparedLog, open_log, prepare_log

__all__ = ["NOMINAL_VEHICLE", "tune_flight_log", "tune_prepared", "tune_axis", "proposed_file",
           "write_log_tune", "step_agreement", "file_firmware"]

NOMINAL_VEHICLE = Path(__file__).with_name("racer_5in.toml")
"""Vehicle for the unit conversion when none is given (it cancels in the written values);
package data of this room, also shipped as ``datasets/vehicles/racer_5in.toml``."""


def file_firmware(firmware: str | None, opened: OpenedLog) -> str:
    """The ``"family@version"`` of the file for a log: ``firmware`` checked against the log's
    family, else the log conventions' choice for the log's version.

    Raises
    ------
    InputError
        ``firmware`` is unknown, or of another family than the log.
    """
    family = opened.conventions.family
    if firmware is None:
        return opened.conventions.default_for(opened.fc)
    adapter, version = parse_firmware(firmware)
    if adapter.family != family:
        raise InputError(f"a {family} log is tuned into a {family} file, not {firmware!r}",
                         path=opened.path, field="firmware")
    return f"{adapter.family}@{version}"


def tune_flight_log(log, out_dir, firmware: str | None = None, vehicle=None, *,
                    max_d_noise_growth: float = MAX_D_NOISE_GROWTH,
                    tune_filters: bool = True,
                    prepared: PreparedLog | None = None) -> LogTuneResult:
    """Tune the rate gains of a Betaflight or PX4 flight log; write ``report.json`` and the FC
    file into ``out_dir`` (the report is rendered from them by
    :func:`quadtune.report.log_report.write_log_report`).

    Parameters
    ----------
    log : path-like or Recording
        ``.bbl``/``.bfl`` blackbox log, PX4 ``.ulg`` (>= 100 Hz, see the README) or a converted
        recording (CSV + sidecar).
    out_dir : path-like
        Folder written: ``report.json`` and ``betaflight_cli.txt`` / ``px4.params`` when every
        axis was tuned (its header says DO NOT FLASH and why when the verdict is not FLASH).
    firmware : str, optional
        ``"betaflight@4.x"`` / ``"px4@1.x"`` of the file, of the log's family; default: the
        log's own version when the adapter writes it (Betaflight: else ``betaflight@4.3``;
        PX4: else ``px4@1.15``).
    vehicle : Vehicle or path-like, optional
        For the physical units of the proposal (default :data:`NOMINAL_VEHICLE`).
    max_d_noise_growth : float
        Allowed growth of the D-term noise at the motors (0.2 = +20 %).
    tune_filters : bool
        Whether the D-term and gyro low-pass cutoffs are tuned against the log's gyro noise
        (default) or kept as flown (:func:`tune_prepared`).
    prepared : PreparedLog, optional
        The log already prepared (the batch prepares it once).

    Returns
    -------
    LogTuneResult

    Raises
    ------
    InputError
        The log does not decode, is neither a Betaflight nor a PX4 log, has no gains or no
        flying part, is too slow (PX4 below 100 Hz: the reason says how to log faster), or
        ``firmware`` is unknown or of another family (before any fit).
    """
    if firmware is not None:
        parse_firmware(firmware)                      # an unknown name fails before any work
    if prepared is None:
        opened = open_log(log)
        firmware = file_firmware(firmware, opened)
        prepared = prepare_log(opened)
    else:
        firmware = file_firmware(firmware, OpenedLog(path=prepared.path,
                                                     recording=prepared.recording,
                                                     conventions=prepared.conventions))
    result = tune_prepared(prepared, firmware, vehicle, max_d_noise_growth=max_d_noise_growth,
                           tune_filters=tune_filters)
    return write_log_tune(result, out_dir)


def step_agreement(measured: StepResponse | None,
                   predicted: StepResponse | None) -> StepAgreement | None:
    """How well the model's step for the flown gains matches the measured one (the model's
    credential): ``agrees`` when the rms difference stays within ``STEP_AGREEMENT_SPREADS`` of
    the measurement's spread over the shown response. None when either is missing.

    Parameters
    ----------
    measured, predicted : StepResponse or None
        Measured (:func:`~quadtune.analysis.step_response.measured_step_response`) and
        predicted step responses on the same time grid.
    """
    if measured is None or predicted is None:
        return None
    diff = step_difference(measured, predicted)
    return StepAgreement(rms_error=diff.rms_error, rms_spread=diff.rms_spread,
                         agrees=bool(diff.rms_error <= STEP_AGREEMENT_SPREADS * diff.rms_spread))


def _model_step(plant, pid, rate_hz, axis) -> StepResponse | None:
    """The model's step response for ``pid`` at the log's rate, through the measured step
    response's band limit (so that the two compare); None when it diverges."""
    t, y, _ = closed_loop_step(plant, pid, duration_s=STEP_LENGTH_S, smooth_hz=STEP_CUTOFF_HZ,
                               rate_hz=rate_hz)
    if not (np.all(np.isfinite(y)) and np.max(np.abs(y)) < DIVERGED):
        return None
    return StepResponse(axis=axis, t=t, mean=y, spread=np.zeros_like(y), windows=0,
                        metrics=step_metrics(t, y, settle_band=SETTLE_BAND))


def _failed_text(tune, failed) -> str:
    """The failing checks of a tuned axis with their values (worst over the interval)."""
    text = {"phase_margin": f"phase margin {tune.phase_margin_deg:.1f} deg (needs "
                            f"{MIN_PHASE_MARGIN_DEG:g})",
            "gain_margin": f"gain margin {tune.gain_margin_db:.1f} dB (needs "
                           f"{MIN_GAIN_MARGIN_DB:g})",
            "motor_headroom": f"peak PID sum {tune.peak_pid_sum:.0f} of a {STEP_DEG_S:g} deg/s "
                              f"step (the logged headroom allows {tune.pid_sum_limit:.0f})",
            "d_noise": f"D-term noise {tune.d_noise:.3g} (flown {tune.d_noise_flown:.3g})"}
    return "; ".join(text.get(k, k.replace("_", " ")) for k in failed)


def _advice(axis, log) -> str:
    """What to fly for this axis, counted from the snaps the log holds."""
    return snap_advice(axis, log.validation.snaps)


def _agreement_reasons(axis, log, predicted, agreement) -> list:
    if agreement is not None and not agreement.agrees:
        return [f"{axis}: the model's step response for the flown gains differs from the "
                f"measured one by {agreement.rms_error:.2f} rms (the measurement's spread is "
                f"{agreement.rms_spread:.2f}): the model does not reproduce this axis, so it is "
                f"not tuned from this log. To fix: {_advice(axis, log)}"]
    if predicted is None and log.measured is not None and log.plant.gain > 0:
        return [f"{axis}: the model's loop with the flown gains diverges, while the craft flew "
                f"them: the model does not reproduce this axis. To fix: {_advice(axis, log)}"]
    return []


def _ratio(effective: float, flown: float) -> float:
    """Effective over flown gain (1 where the flown one is 0)."""
    return effective / flown if flown else 1.0


def _loop_agreement(measured: StepResponse | None, loop) -> StepAgreement | None:
    """The credential of the loop fit: its flight's step against the log's, by issue 22's bar
    (:class:`~quadtune.flightlog.loop_fit.LoopAgreement`), with their rms difference."""
    if measured is None or loop.flown_step is None or loop.agreement is None:
        return None
    diff = step_difference(measured, loop.flown_step)
    return StepAgreement(rms_error=diff.rms_error, rms_spread=diff.rms_spread,
                         agrees=loop.agreement.agrees, flown_loop=loop.agreement)


def _loop_reasons(axis, log, loop) -> list:
    if len(loop.halves) != 2:
        return [f"{axis}: the flight is too short for the loop fit's two halves of "
                f"{LOOP_MIN_FLYING_S:g} s each, so the spread of the plant is not measured and "
                f"there is no interval to tune over robustly. To fix: a longer log; "
                f"{_advice(axis, log)}"]
    if loop.on_bound:
        return [f"{axis}: the loop fit leaves {', '.join(loop.on_bound)} on the bound of its "
                f"range (in the whole flight or a half: b {loop.plant.b:.4g} deg/s^2, tau "
                f"{1e3 * loop.plant.tau:.1f} ms, damping {loop.plant.damping:.2f} /s): the log "
                f"does not determine the plant, so this axis is not tuned from it. To fix: "
                f"{_advice(axis, log)}"]
    if loop.agreement is not None and not loop.agreement.agrees:
        return [f"{axis}: the model, flown with the controller as flown on the log's own "
                f"setpoint, does not fly like the log: its step response (measured as the "
                f"log's) has {'; '.join(loop.agreement.misses())} (the bar: t50 and t90 within "
                f"{100 * LOOP_TIME_TOLERANCE:.0f} %, the peak within {LOOP_PEAK_TOLERANCE:g}), "
                f"so this axis is not tuned from this log. To fix: {_advice(axis, log)}"]
    if log.measured is not None and loop.flown_step is None:
        return [f"{axis}: the model's loop with the flown gains diverges on the log's "
                f"setpoint, while the craft flew them: the model does not reproduce this axis. "
                f"To fix: {_advice(axis, log)}"]
    return []


def d_cutoff_range(prep: PreparedLog, bounds, axis: str) -> tuple:
    """``(low, high)`` [Hz] of the D-term cutoff the log tune may propose on ``axis``: the
    file firmware's range (``bounds``), within ``TRUST_FACTOR`` of the flown cutoff, at least
    :data:`~quadtune.flightlog.defaults.D_CUTOFF_FLOOR_HZ` and at most
    :data:`~quadtune.flightlog.defaults.D_CUTOFF_BAND_SHARE` of the log's rate (where its gyro
    spectrum holds the noise the cutoff lets through); whole hertz."""
    flown = prep.conventions.proposed_filter(prep.native)[0][1]
    box = bounds.axis(axis).get("d_cutoff_hz")
    low, high = (box.low, box.high) if box is not None else (0.0, math.inf)
    return _cutoff_range(flown, low, high, prep.rate_hz)


def gyro_cutoff_range(prep: PreparedLog) -> tuple | None:
    """``(low, high)`` [Hz] of the gyro low-pass cutoff the log tune may propose (one for
    every axis), by the rule of :func:`d_cutoff_range` (the firmware's range from its log
    conventions, :meth:`~quadtune.firmware.log_conventions.LogConventions.gyro_lowpass`);
    None when the log's firmware flew none."""
    flown = prep.conventions.gyro_lowpass(prep.native)
    return None if flown is None else _cutoff_range(flown[1], 0.0, flown[3], prep.rate_hz)


def _cutoff_range(flown: float, low: float, high: float, rate_hz: float) -> tuple:
    """Within the firmware's ``[low, high]``, ``TRUST_FACTOR`` of ``flown``, the floor and the
    log's band; never without the flown value itself; whole hertz."""
    lo = math.ceil(max(low, flown / TRUST_FACTOR, D_CUTOFF_FLOOR_HZ))
    hi = math.floor(min(high, flown * TRUST_FACTOR, D_CUTOFF_BAND_SHARE * rate_hz))
    return (float(min(lo, round(flown))), float(max(hi, lo, round(flown))))


def tune_axis(prep: PreparedLog, axis: str, *, norm, bounds,
              max_d_noise_growth: float = MAX_D_NOISE_GROWTH,
              d_cutoff_hz: tuple | None = None,
              gyro_cutoff_hz: tuple | None = None,
              warm_native: dict | None = None) -> AxisOutcome:
    """Check the model of one axis against the log and tune it robustly over the plants of
    its identified interval.

    Parameters
    ----------
    prep : PreparedLog
    axis : str
    norm : Normalisation
        Of the file's firmware for the vehicle (:func:`~quadtune.firmware.propose.normalisation`).
    bounds : PhysicalBounds
        The firmware's ranges in physical units.
    max_d_noise_growth : float
        Allowed growth of the D-term noise at the motors.
    d_cutoff_hz : (float, float), optional
        Range of the D-term cutoff the tune chooses (:func:`d_cutoff_range`; equal bounds fix
        it); None: the flown cutoff.
    gyro_cutoff_hz : (float, float), optional
        The same for the gyro low-pass (:func:`gyro_cutoff_range`); None: as flown.
    warm_native : dict, optional
        Start of the gain search (another tune of this axis), in the tuner's units.
    """
    log, conv, native, rate = prep.axes[axis], prep.conventions, prep.native, prep.rate_hz
    loop, a, v = log.loop, prep.fit[axis], log.validation
    scales = conv.scales(native, axis)
    if loop is not None:                  # the plant that flies like the log, and its loop
        nominal, flown = loop.plant, replace(loop.controller, kf=log.flown.kf)
        scales = {t: scales[t] * _ratio(getattr(flown, "k" + t), getattr(log.flown, "k" + t))
                  for t in scales}
        predicted = loop.flown_step
        agreement = _loop_agreement(log.measured, loop)
        reasons = _loop_reasons(axis, log, loop)
    else:
        nominal, flown = log.plant, log.flown
        predicted = _model_step(nominal, flown, rate, axis) if nominal.gain > 0 else None
        agreement = step_agreement(log.measured, predicted)
        reasons = _agreement_reasons(axis, log, predicted, agreement)
    if nominal.gain <= 0:
        reasons.append(f"{axis}: the identified plant gain is not positive (b = {a.b:.4g}, "
                       f"command per PID sum {log.k_mix:.3g}): check motor order / "
                       "yaw_motors_reversed")
        return AxisOutcome(log=log, predicted_flown=predicted, agreement=agreement,
                           reasons=tuple(reasons))
    if loop is not None:
        iv = loop.interval
        plants = corners(iv.b, iv.tau, iv.d, iv.lag, k=log.k_mix, b_spin=nominal.b_spin,
                         damping=nominal.damping)
    else:
        iv = v.interval
        b_iv = sorted(abs(x) for x in iv.b) if a.b < 0 else list(iv.b)
        if iv.b[0] * iv.b[1] <= 0:
            advice = "the same snaps (above)" if reasons else _advice(axis, log)
            reasons.append(f"{axis}: the gain b ({a.b:.4g} deg/s^2) is not determined (its "
                           f"interval includes 0). To fix: {advice}")
        b_iv = (max(b_iv[0], B_FLOOR * abs(a.b)), max(b_iv[1], abs(a.b)))
        # |b| on the corners, so k carries b's sign too: the loop gain k b is positive here
        plants = corners(b_iv, iv.tau, iv.d, iv.lag, k=log.k_mix * math.copysign(1.0, a.b),
                         b_spin=nominal.b_spin * math.copysign(1.0, a.b))
    box = getattr(bounds, axis)
    high = {k: box[f"rate_{k}"].high / (conv.physical_scale(axis, k, norm) * conv.tuner_unit[k])
            for k in "pid"}
    fw_limit = conv.output_limit(native, axis)
    limit = min(prep.headroom * 1000.0 / abs(log.k_mix) if log.k_mix else math.inf, fw_limit)
    proposed_filter = conv.proposed_filter(native)
    tune = tune_rate_axis(axis, plants, flown, scales=scales, high=high,
                          d_filter=proposed_filter, pid_sum_limit=limit,
                          f_hz=log.gyro_psd.f_hz, gyro_psd=log.gyro_psd.psd,
                          firmware_pid_sum_limit=fw_limit,
                          max_d_noise_growth=max_d_noise_growth, d_cutoff_hz=d_cutoff_hz,
                          gyro_filter=conv.gyro_lowpass(native)[:3] if gyro_cutoff_hz else (),
                          gyro_cutoff_hz=gyro_cutoff_hz, warm_native=warm_native)
    m = rate_loop_margins(nominal, tune.pid)
    # the file keeps the flown feed-forward: the proposal flies with it
    if loop is not None:
        proposed = loop.fly(replace(tune.pid, kf=loop.controller.kf))
    else:
        proposed = _model_step(nominal, replace(tune.pid, kf=log.flown.kf), rate, axis)
    delay = None
    if math.isfinite(m.crossover_hz):
        delay = {"d_term_flown": phase_delay_s(conv.d_filter(native), m.crossover_hz),
                 "d_term_proposed": phase_delay_s(tune.pid.d_filter, m.crossover_hz)}
    if not v.credible:
        reasons.append(f"{v.reason}. To fix: {v.manoeuvre}")
    failed = [k for k, ok in tune.checks.items() if not ok]
    if failed:
        narrower = (f"the log's {v.snaps.positive} + {v.snaps.negative} stick snaps on {axis} "
                    "leave the interval this wide" if v.snaps is not None and v.snaps.enough()
                    else f"a log with more stick snaps on {axis} narrows the interval"
                    + (" (see above)" if reasons else ": " + _advice(axis, log)))
        reasons.append(f"{axis}: no gains within 4x of the flown ones (I at least half) "
                       f"hold every check on all plants of the identified interval: "
                       f"{_failed_text(tune, failed)}. {narrower[0].upper()}{narrower[1:]}")
    return AxisOutcome(log=log, predicted_flown=predicted, agreement=agreement, tune=tune,
                       tuned_native=conv.to_native(tune.native), predicted_proposed=proposed,
                       crossover_hz=m.crossover_hz, filter_delay_s=delay,
                       reasons=tuple(reasons))


def proposed_file(prep: PreparedLog, gains: dict, firmware: str, vehicle, norm, reasons: list,
                  cutoffs: dict | None = None, gyro_hz: float | None = None,
                  kept: tuple = ()):
    """The FC file of the tuned gains (``gains``: per axis in the firmware's units; ``cutoffs``:
    per axis the D-term cutoff [Hz], default the flown one; ``gyro_hz``: the gyro low-pass,
    default as flown; ``kept``: the axes whose ``gains`` are the flown ones, named in the
    file's note); marked DO NOT FLASH with the reasons when there are any (its own
    problems and a firmware version mismatch are added to ``reasons``)."""
    conv, native = prep.conventions, prep.native
    params = conv.params(native)
    flown_cutoff = conv.proposed_filter(native)[0][1]
    cutoffs = cutoffs or {}
    phys = Gains(*[AxisGains(angle_p=conv.angle_p(native, a),
                             rate_p=gains[a]["p"] * conv.physical_scale(a, "p", norm),
                             rate_i=gains[a]["i"] * conv.physical_scale(a, "i", norm),
                             rate_d=gains[a].get("d", 0.0) * conv.physical_scale(a, "d", norm),
                             d_cutoff_hz=cutoffs.get(a, flown_cutoff),
                             rate_ff=conv.rate_ff(native, a, norm))
                   for a in AXES])
    for_file = conv.vehicle_for_file(vehicle, native, norm)
    flown_settings, kept_problem = conv.as_flown(native, gains, firmware)
    if flown_settings:
        for_file = with_fc_params(for_file, flown_settings)
    if kept_problem:
        reasons.append(kept_problem)
    if gyro_hz is not None:
        for_file = conv.with_gyro_lowpass(for_file, gyro_hz)
    name = prep.path.name
    note = "from flight log " + name + (f"; {', '.join(kept)} kept as flown (the log does not "
                                        "support tuning them, see report.md)" if kept else "")
    fw_file = propose(for_file, phys, firmware, params, note=note)
    reasons += [f"{p.parameter} = {p.value} {p.range}: {p.reason}" for p in fw_file.problems]
    problem = conv.version_problem(prep.fc, firmware)
    if problem:
        reasons.append(problem)
    if reasons:   # written as the stand path writes it: marked, with the reasons
        fw_file = propose(for_file, phys, firmware, params, flashable=False,
                          note=f"from flight log {name}. DO NOT FLASH: " + "; ".join(reasons))
    return fw_file


def _one_filter_setting(axes: dict, firmware: str, tune_filters: bool, ranges: dict,
                        gyro_range, tune) -> tuple:
    """One gyro low-pass for every axis, and one D cutoff where the firmware has one: the
    lowest the axes asked for (it lowers every axis' noise), the axes that asked for another
    tuned again at it (``tune(axis, d_range, gyro_range)``). Returns ``(axes, D cutoff per
    axis, gyro cutoff or None)``."""
    tuned = {a: o.tune for a, o in axes.items() if o.tune is not None}
    cutoffs = {a: t.pid.d_filter[0][1] for a, t in tuned.items() if t.pid.d_filter}
    if not tune_filters:
        return axes, cutoffs, None
    with_d = {a: cutoffs[a] for a, t in tuned.items() if a in cutoffs and t.pid.kd > 0}
    shared_d = (min(with_d.values()) if with_d and controller_structure(firmware).shared_d_cutoff
                else None)
    gyros = [t.pid.gyro_change[0][3] for t in tuned.values() if t.pid.gyro_change]
    gyro = min(gyros) if gyro_range is not None and gyros else None
    for a, t in tuned.items():
        d_to = shared_d if a in with_d and shared_d is not None else None
        moved_d = d_to is not None and with_d[a] != d_to
        moved_g = gyro is not None and t.pid.gyro_change and t.pid.gyro_change[0][3] != gyro
        if moved_d or moved_g:
            d_range = (d_to, d_to) if d_to is not None else (
                (cutoffs[a], cutoffs[a]) if a in with_d else ranges[a])
            axes[a] = tune(a, d_range, (gyro, gyro) if gyro is not None else gyro_range,
                           t.native)
        t = axes[a].tune
        if a not in with_d and shared_d is not None and t.pid.d_filter:
            # no D on this axis: the filter it would carry is the shared one
            stages = ((t.pid.d_filter[0][0], shared_d),) + t.pid.d_filter[1:]
            axes[a] = replace(axes[a], tune=replace(t, pid=replace(t.pid, d_filter=stages)))
    if shared_d is not None:
        cutoffs = dict.fromkeys(AXES, shared_d)
    else:
        cutoffs = {a: o.tune.pid.d_filter[0][1] for a, o in axes.items()
                   if o.tune is not None and o.tune.pid.d_filter}
    return axes, cutoffs, gyro


def _vehicle_for(vehicle, prep: PreparedLog):
    if isinstance(vehicle, (str, Path)):
        return load_vehicle(vehicle)
    if vehicle is not None:
        return vehicle
    craft = prep.fc.get("craft_name") or prep.path.stem   # the file names the craft
    return replace(load_vehicle(NOMINAL_VEHICLE), name=f"{craft} (no vehicle file: units "
                   f"through the nominal {NOMINAL_VEHICLE.stem})")


def tune_prepared(prep: PreparedLog, firmware: str, vehicle=None, *,
                  max_d_noise_growth: float = MAX_D_NOISE_GROWTH,
                  tune_filters: bool = True) -> LogTuneResult:
    """Tune every axis of a prepared log and make its FC file (nothing written).

    Parameters
    ----------
    prep : PreparedLog
    firmware : str
        ``"family@version"`` of the file (:func:`file_firmware`).
    vehicle : Vehicle or path-like, optional
        For the physical units (default :data:`NOMINAL_VEHICLE`, named after the craft).
    max_d_noise_growth : float
        Allowed growth of the D-term noise at the motors.
    tune_filters : bool
        Whether the D-term cutoff (in :func:`d_cutoff_range`, one for every axis where the
        file's firmware has one) and the gyro low-pass (:func:`gyro_cutoff_range`, one for
        every axis) are tuned against the log's gyro noise; False: as flown.
    """
    t0 = time.perf_counter()
    vehicle = _vehicle_for(vehicle, prep)
    params = prep.conventions.params(prep.native)
    norm = normalisation(vehicle, firmware, params)
    bounds = physical_bounds(vehicle, firmware, params)
    ranges = ({axis: d_cutoff_range(prep, bounds, axis) for axis in AXES} if tune_filters
              else dict.fromkeys(AXES))
    gyro_range = gyro_cutoff_range(prep) if tune_filters else None

    def tune(axis, d_range, g_range, warm=None):
        return tune_axis(prep, axis, norm=norm, bounds=bounds,
                         max_d_noise_growth=max_d_noise_growth, d_cutoff_hz=d_range,
                         gyro_cutoff_hz=g_range, warm_native=warm)

    axes = {axis: tune(axis, ranges[axis], gyro_range) for axis in AXES}
    kept = tuple(a for a in AXES if axes[a].reasons)
    if kept and len(kept) < len(AXES) and tune_filters:
        # an axis kept as flown keeps its filters: so does every shared one, and the tuned
        # axes are tuned again at the flown cutoffs
        cut = _flown_d_cutoff(prep)
        axes = {a: o if a in kept else tune(a, (cut, cut), _flown_gyro(prep),
                                            o.tune.native if o.tune is not None else None)
                for a, o in axes.items()}
        kept = tuple(a for a in AXES if axes[a].reasons)
        cutoffs, gyro_hz = dict.fromkeys(AXES, cut), None
    else:
        axes, cutoffs, gyro_hz = _one_filter_setting(axes, firmware, tune_filters, ranges,
                                                     gyro_range, tune)
    tuned = [a for a in AXES if a not in kept]
    reasons = [r for a in axes.values() for r in a.reasons]
    notes = ()
    if tuned and kept:                     # the axes the model flies like the log are tuned
        d_chain = _kept_d_chain_problem(prep, kept)
        if d_chain:
            reasons.append(d_chain)
        else:
            notes = tuple(f"{a} kept as flown: " + " ".join(axes[a].reasons) for a in kept)
            reasons = []
    gains = {axis: a.tuned_native for axis, a in axes.items() if a.tune is not None}
    file_gains = {**gains, **{a: _flown_native_gains(prep, a) for a in kept}} if notes else gains
    t1 = time.perf_counter()
    fw_file = None
    if len(file_gains) == len(AXES):
        fw_file = proposed_file(prep, file_gains, firmware, vehicle, norm, reasons, cutoffs,
                                gyro_hz, kept=kept if notes else ())
    stage = {**prep.stage_s, "tuning": t1 - t0, "files": time.perf_counter() - t1}
    return LogTuneResult(verdict="FLASH" if not reasons else "DO NOT FLASH",
                         reasons=tuple(reasons), gains=gains, stage_s=stage, firmware=firmware,
                         prepared=prep, axes=axes, fc_file=fw_file,
                         max_d_noise_growth=max_d_noise_growth,
                         kept_as_flown=kept if notes else (), notes=notes)


def _kept_d_chain_problem(prep: PreparedLog, kept: tuple) -> str | None:
    """Why the axes ``kept`` cannot be kept as flown beside tuned ones (None when they can):
    the file writes one D-term filter for every axis, the proposal's first stage as a static
    PT1, so a kept axis with D would fly another D filter than the log's."""
    conv, native = prep.conventions, prep.native
    flown, written = conv.d_filter(native), conv.proposed_filter(native)
    with_d = [a for a in kept if prep.axes[a].flown.kd > 0]
    if not with_d or tuple(flown) == tuple(written):
        return None
    return (f"{', '.join(with_d)} cannot be kept as flown beside the tuned axes: the file's one "
            f"D-term filter ({' + '.join(f'{k.upper()} {c:g} Hz' for k, c in written)}) is not "
            f"the flown one ({' + '.join(f'{k.upper()} {c:g} Hz' for k, c in flown)})")


def _flown_d_cutoff(prep: PreparedLog) -> float:
    """The flown D-term cutoff [Hz] of the proposal's first stage (whole hertz)."""
    return float(round(prep.conventions.proposed_filter(prep.native)[0][1]))


def _flown_gyro(prep: PreparedLog):
    """The gyro low-pass range that holds it as flown (None when the log flew none)."""
    flown = prep.conventions.gyro_lowpass(prep.native)
    return None if flown is None else (float(round(flown[1])),) * 2


def _flown_native_gains(prep: PreparedLog, axis: str) -> dict:
    """The flown gains of ``axis`` in the units of :attr:`LogTuneResult.gains`."""
    conv, log = prep.conventions, prep.axes[axis]
    scales = conv.scales(prep.native, axis)
    return conv.to_native({"p": log.flown.kp / scales["p"], "i": log.flown.ki / scales["i"],
                           "d": log.flown.kd / scales["d"] if scales["d"] else 0.0})


def write_log_tune(result: LogTuneResult, out_dir) -> LogTuneResult:
    """Write ``report.json`` and the FC file (when made) into ``out_dir``; the result with
    ``files`` set."""
    t0 = time.perf_counter()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    files = {}
    if result.fc_file is not None:
        files["fc_file"] = write_text(out / result.fc_file.file_name, result.fc_file.text)
    files["report_json"] = write_json(out / REPORT_JSON, result.to_dict(), indent=1)
    stage = {**result.stage_s, "files": result.stage_s.get("files", 0.0)
             + time.perf_counter() - t0}
    return replace(result.with_files(**files), stage_s=stage)
