"""Tune from a flight log: import -> rate model -> measured response -> tuning -> files -> report.

:func:`tune_flight_log` is the one entry point (``quadtune tune LOG`` and batch call it). A
Betaflight or PX4 log needs no stand and no vehicle file: the rate model is fitted in the log's
own units (motor commands, and the controller output: Betaflight's PID sum, PX4's torque
setpoint), the gains are tuned in the firmware's units, and the vehicle only carries the
conversion to physical units for :func:`quadtune.firmware.propose.propose` (it cancels in the
written values; a nominal 5-inch racer is used when none is given). What differs between the
firmwares (the log's gains and their units, the controller output, the D filter, the file) is
in one description per firmware, :mod:`quadtune.app.log_firmware`.

The verdict is FLASH only when the rate model beats the zero-order and ARX baselines on every
axis (:func:`quadtune.identify.rate_validate.validate_rate_fit`), every axis's checks hold
(:func:`quadtune.tuning.rate_tune.tune_rate_axis`) and the file has no problems. Otherwise no
FC file is written and the report says why and which manoeuvre to fly.
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from quadtune.model import InputError
from quadtune.model.controller import AxisGains, Gains
from quadtune.model.vehicle import load_vehicle

from quadtune.data.atomic import write_text
from quadtune.analysis.filters import phase_delay_s
from quadtune.analysis.noise import psd, psd_over_throttle
from quadtune.analysis.defaults import STEP_CUTOFF_HZ, STEP_LENGTH_S
from quadtune.analysis.step_response import (StepResponse, measured_step_response,
                                             step_difference, step_metrics)
from quadtune.firmware.propose import normalisation, physical_bounds, propose
from quadtune.identify.rate_inputs import AXES, GYRO_COLUMNS, axis_commands
from quadtune.identify.rate_loop import fit_rate_loop
from quadtune.identify.rate_validate import validate_rate_fit
from quadtune.tuning.rate_tune import (MAX_D_NOISE_GROWTH, MIN_GAIN_MARGIN_DB,
                                       MIN_PHASE_MARGIN_DEG, STEP_DEG_S, PidGains, RateAxisPlant,
                                       closed_loop_step, corners, loop_margins, tune_rate_axis)
from quadtune.app.flight_log import read_flight_log
from quadtune.app.log_firmware import LOG_FIRMWARES, log_firmware_of

__all__ = ["LogTuneResult", "tune_flight_log", "step_agreement", "STEP_AGREEMENT_SPREADS", "NOMINAL_VEHICLE", "DEFAULT_FIRMWARE",
           "FIT_MAX_HZ", "flown_pid_gains", "command_per_pid_sum"]

NOMINAL_VEHICLE = Path(__file__).resolve().parents[1] / "flightlog" / "racer_5in.toml"
"""Vehicle for the unit conversion when none is given (it cancels in the written values);
package data of :mod:`quadtune.flightlog`, also shipped as ``datasets/vehicles/racer_5in.toml``."""
DEFAULT_FIRMWARE = "betaflight@4.3"
"""The oldest Betaflight the adapter writes (scales unchanged since 4.0); a PX4 log's default is
``px4@1.15`` (:attr:`quadtune.app.log_firmware.Px4Log.default_firmware`)."""
FIT_MAX_HZ = 1000.0
"""[Hz] faster logs are resampled to this for the fit and the analysis: 20x the motor lag's
bandwidth, and the fit's time grows with the samples (spectra then end at 500 Hz)."""
_B_FLOOR = 0.3       # lowest plant gain tuned for, share of the fit's (interval beyond it)
STEP_AGREEMENT_SPREADS = 1.0
"""The model's step may differ from the measured one by the measurement's spread (rms over the
shown response) and still count as reproducing it."""
_DIVERGED = 10.0      # a unit step response beyond 10x has diverged (an unstable model loop)
_EVERY = 4            # store every 4th sample of the step curves


@dataclass(frozen=True, kw_only=True)
class LogTuneResult:
    """What :func:`tune_flight_log` did.

    Attributes
    ----------
    verdict : str
        ``"FLASH"`` or ``"DO NOT FLASH"``.
    reasons : tuple of str
        Why not (empty for FLASH), each with what to do.
    files : dict of str -> Path
        Written files (``report_json``, ``step_png``, ``report_md``, and ``fc_file`` when every
        axis was tuned: marked DO NOT FLASH with the reasons unless the verdict is FLASH).
    gains : dict
        Proposed gains per axis in the firmware's units (also when not flashable): Betaflight
        ``p``, ``i``, ``d``; PX4 ``K x P``, ``K x I``, ``K x D`` (the file splits off ``K``).
    stage_s : dict of str -> float
        Wall time per stage [s].
    """

    verdict: str
    reasons: tuple
    files: dict
    gains: dict
    stage_s: dict = field(default_factory=dict)


def _model_step(plant, pid, rate_hz, axis):
    """The model's step response for ``pid`` at the log's rate, through the measured step
    response's band limit (so that the two compare), as a StepResponse; None when it diverges."""
    t, y, _ = closed_loop_step(plant, pid, duration_s=STEP_LENGTH_S, smooth_hz=STEP_CUTOFF_HZ,
                               rate_hz=rate_hz)
    if not (np.all(np.isfinite(y)) and np.max(np.abs(y)) < _DIVERGED):
        return None
    return StepResponse(axis=axis, t=t, mean=y, spread=np.zeros_like(y), windows=0,
                        metrics=step_metrics(t, y))


def _failed_text(tune, failed) -> str:
    """The failing checks of a tuned axis with their values (worst over the interval)."""
    text = {"phase_margin": f"phase margin {tune.phase_margin_deg:.1f} deg (needs "
                            f"{MIN_PHASE_MARGIN_DEG:g})",
            "gain_margin": f"gain margin {tune.gain_margin_db:.1f} dB (needs {MIN_GAIN_MARGIN_DB:g})",
            "motor_headroom": f"peak PID sum {tune.peak_pid_sum:.0f} of a {STEP_DEG_S:g} deg/s "
                              f"step (the logged headroom allows {tune.pid_sum_limit:.0f})",
            "d_noise": f"D-term noise {tune.d_noise:.3g} (flown {tune.d_noise_flown:.3g})"}
    return "; ".join(text.get(k, k.replace("_", " ")) for k in failed)


def step_agreement(measured, predicted) -> dict | None:
    """How well the model's step for the flown gains matches the measured one (the model's
    credential): rms of their difference and of the measurement's spread over the shown
    response [1]; ``agrees`` when the difference stays within the spread
    (``STEP_AGREEMENT_SPREADS`` of it). None when either is missing.

    Parameters
    ----------
    measured, predicted : StepResponse or None
        Measured (:func:`~quadtune.analysis.step_response.measured_step_response`) and
        predicted step responses on the same time grid.

    Returns
    -------
    dict or None
        ``rms_error``, ``rms_spread`` [1], ``agrees`` (bool).
    """
    if measured is None or predicted is None:
        return None
    diff = step_difference(measured, predicted)
    return {"rms_error": diff.rms_error, "rms_spread": diff.rms_spread,
            "agrees": bool(diff.rms_error <= STEP_AGREEMENT_SPREADS * diff.rms_spread)}


def tune_flight_log(path, out_dir, firmware: str | None = None, vehicle=None, *,
                    max_d_noise_growth: float = MAX_D_NOISE_GROWTH,
                    rate_fit=None) -> LogTuneResult:
    """Tune the rate gains of a Betaflight or PX4 flight log and write files and report.

    Parameters
    ----------
    path : path-like
        ``.bbl``/``.bfl`` blackbox log, PX4 ``.ulg`` (>= 100 Hz, see the README) or a converted
        recording (CSV + sidecar).
    out_dir : path-like
        Folder written: ``report.json``, ``step_response.png``, ``report.md`` and
        ``betaflight_cli.txt`` / ``px4.params`` (its header says DO NOT FLASH and why when the
        verdict is not FLASH).
    firmware : str, optional
        ``"betaflight@4.x"`` / ``"px4@1.x"`` of the file, of the log's family; default
        :data:`DEFAULT_FIRMWARE` for Betaflight, for PX4 the log's release (``px4@1.15`` when
        the log does not say or the release is not one the adapter writes).
    vehicle : Vehicle or path-like, optional
        For the physical units of the proposal (default :data:`NOMINAL_VEHICLE`).
    max_d_noise_growth : float
        Allowed growth of the D-term noise at the motors (0.2 = +20 %).
    rate_fit : RateFitResult, optional
        The rate-loop fit of this log already made (batch identifies the log first); used
        when the log needs no resampling, else fitted again.

    Returns
    -------
    LogTuneResult

    Raises
    ------
    InputError
        The log does not decode, is neither a Betaflight nor a PX4 log, has no gains or no
        flying part, is too slow (PX4 below 100 Hz: the reason says how to log faster), or
        ``firmware`` is of another family.
    """
    stage, clock = {}, time.perf_counter()

    def lap(name):
        nonlocal clock
        now = time.perf_counter()
        stage[name] = now - clock
        clock = now

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    rec = read_flight_log(path)
    fc = rec.meta.get("fc", {})
    native = fc.get("native", {})
    desc = log_firmware_of(rec, path)
    firmware = firmware or desc.default_for(fc)
    if firmware.split("@")[0] != desc.family:
        raise InputError(f"a {desc.family} log is tuned into a {desc.family} file, not "
                         f"{firmware!r}", path=path, field="firmware")
    params = desc.params(native)
    if isinstance(vehicle, (str, Path)):
        vehicle = load_vehicle(vehicle)
    if vehicle is None:   # the nominal vehicle only converts units: the file names the craft
        craft = fc.get("craft_name") or Path(path).stem
        vehicle = replace(load_vehicle(NOMINAL_VEHICLE), name=f"{craft} (no vehicle file: "
                          f"units through the nominal {Path(NOMINAL_VEHICLE).stem})")
    lap("import")

    if rec.dt > 0 and 1.0 / rec.dt > FIT_MAX_HZ * (1 + 1e-6):
        rec = rec.resample(FIT_MAX_HZ)       # the fit's cost grows with the samples
        rate_fit = None                      # a fit of the log as logged does not apply
    fit = rate_fit if rate_fit is not None else fit_rate_loop(rec)
    lap("rate_fit")
    validation = validate_rate_fit(rec, fit)
    lap("baselines")

    rate = fit.log_rate_hz
    rec_u = rec.resample(rate) if fit.resampled else rec
    t = rec_u.t
    fly = fit.flying(t)
    commands = axis_commands(rec_u, layout=fit.layout)
    throttle = rec_u.data["rc_throttle"].to_numpy(float) if "rc_throttle" in rec_u.data else None
    cmd = rec_u.data[[c for c in rec_u.data.columns if c.startswith("cmd_")]].to_numpy(float)
    headroom = float(min(np.percentile(1 - cmd.max(axis=1)[fly], 50),
                         np.percentile(cmd.min(axis=1)[fly], 50)))
    flown_filter = desc.d_filter(native)
    proposed_filter = desc.proposed_filter(native)

    norm = normalisation(vehicle, firmware, params)
    bounds = physical_bounds(vehicle, firmware, params)
    axes_out, tunes, reasons = {}, {}, []
    for axis in AXES:
        v = validation[axis]
        a = fit[axis]
        scales = desc.scales(native, axis)
        flown = desc.flown(native, axis)
        pidsum = desc.output(rec_u, axis)
        if pidsum is None:                       # no controller output logged: the mix's
            k_mix = desc.command_per_output(rec_u, fit.layout)[axis]
        else:
            k_mix = command_per_pid_sum(commands[axis][fly], np.asarray(pidsum)[fly])
        sp_col = f"{GYRO_COLUMNS[axis]}_sp"
        g = rec_u.data[GYRO_COLUMNS[axis]].to_numpy(float)
        sp = rec_u.data[sp_col].to_numpy(float) if sp_col in rec_u.data else None
        spectrum = psd(g[fly], rate, name=f"gyro {axis}", unit="deg/s")
        entry = {"validation": v.to_dict(), "k_mix": k_mix,
                 "gyro_psd": spectrum.to_dict(),
                 "flown_native": desc.flown_native(native, axis)}
        dterm = desc.dterm(rec_u, axis)
        if dterm is not None:
            entry["dterm_psd"] = psd(dterm[fly], rate, name=f"D term {axis}",
                                     unit="PID sum").to_dict()
        if throttle is not None:
            entry["gyro_psd_over_throttle"] = psd_over_throttle(
                g[fly], throttle[fly], rate, name=f"gyro {axis}", unit="deg/s").to_dict()
        b_spin = float(a.values.get("b_spin", 0.0))
        nominal = RateAxisPlant(b=a.b, tau=a.tau, d=a.d, k=k_mix, b_spin=b_spin)
        measured = predicted = None
        if sp is not None:
            measured = measured_step_response(sp[fly], g[fly], rate, axis=axis)
        if nominal.gain > 0:
            # the model's step for the flown gains, band-limited as the measured one is
            predicted = _model_step(nominal, flown, rate, axis)
        entry["step_measured"] = measured.to_dict(_EVERY) if measured else None
        entry["step_predicted_flown"] = predicted.to_dict(_EVERY) if predicted else None
        agreement = step_agreement(measured, predicted)
        entry["step_agreement"] = agreement
        if agreement is not None and not agreement["agrees"]:
            reasons.append(
                f"{axis}: the model's step response for the flown gains differs from the measured "
                f"one by {agreement['rms_error']:.2f} rms (the measurement's spread is "
                f"{agreement['rms_spread']:.2f}): the model does not reproduce this axis, so it is not tuned from "
                f"this log. A log with stick snaps of 200-500 deg/s on {axis} (in, hold 0.5 s, "
                "out) may identify it")
        elif predicted is None and measured is not None and nominal.gain > 0:
            reasons.append(f"{axis}: the model's loop with the flown gains diverges, while the "
                           "craft flew them: the model does not reproduce this axis. To fix: fly "
                           f"stick snaps of 200-500 deg/s on {axis}")
        if nominal.gain <= 0:
            reasons.append(f"{axis}: the identified plant gain is not positive (b = {a.b:.4g}, "
                           f"command per PID sum {k_mix:.3g}): check motor order / "
                           "yaw_motors_reversed")
            axes_out[axis] = entry
            continue
        iv = v.interval
        b_iv = sorted(abs(x) for x in iv.b) if a.b < 0 else list(iv.b)
        if iv.b[0] * iv.b[1] <= 0:
            reasons.append(f"{axis}: the gain b ({a.b:.4g} deg/s^2) is not determined (its "
                           "interval includes 0). To fix: fly stick snaps on this axis")
        b_iv = (max(b_iv[0], _B_FLOOR * abs(a.b)), max(b_iv[1], abs(a.b)))
        # |b| on the corners, so k carries b's sign too: the loop gain k b is positive here
        plants = corners(b_iv, iv.tau, iv.d, iv.lag, k=k_mix * math.copysign(1.0, a.b),
                         b_spin=b_spin * math.copysign(1.0, a.b))
        box = getattr(bounds, axis)
        high = {k: box[f"rate_{k}"].high / (desc.physical_scale(axis, k, norm)
                                            * desc.tuner_unit[k]) for k in "pid"}
        fw_limit = desc.output_limit(native, axis)
        limit = min(headroom * 1000.0 / abs(k_mix) if k_mix else math.inf, fw_limit)
        tune = tune_rate_axis(axis, plants, flown, scales=scales, high=high,
                              d_filter=proposed_filter, pid_sum_limit=limit,
                              f_hz=spectrum.f_hz, gyro_psd=spectrum.psd,
                              firmware_pid_sum_limit=fw_limit,
                              max_d_noise_growth=max_d_noise_growth)
        tunes[axis] = tune
        m = loop_margins(nominal, tune.pid)
        entry["tune"] = {**tune.to_dict(), "native": desc.to_native(tune.native)}
        # the file keeps the flown feed-forward: the proposal flies with it
        proposed_step = _model_step(nominal, replace(tune.pid, kf=flown.kf), rate, axis)
        entry["step_predicted_proposed"] = proposed_step.to_dict(_EVERY) if proposed_step else None
        entry["crossover_hz"] = m.crossover_hz
        if math.isfinite(m.crossover_hz):
            entry["filter_delay_at_crossover_s"] = {
                "d_term_flown": phase_delay_s(flown_filter, m.crossover_hz),
                "d_term_proposed": phase_delay_s(proposed_filter, m.crossover_hz)}
        if not v.credible:
            reasons.append(f"{v.reason}. To fix: {v.manoeuvre}")
        failed = [k for k, ok in tune.checks.items() if not ok]
        if failed:
            reasons.append(f"{axis}: no gains within 4x of the flown ones (I at least half) "
                           f"hold every check on all plants of the identified interval: "
                           f"{_failed_text(tune, failed)}. A log with more stick snaps on {axis} "
                           "narrows the interval")
        axes_out[axis] = entry
    lap("analysis_and_tuning")

    gains = {a: desc.to_native(tu.native) for a, tu in tunes.items()}
    files = {}
    if len(tunes) == len(AXES):
        phys = Gains(*[AxisGains(angle_p=desc.angle_p(native, a),
                                 rate_p=gains[a]["p"] * desc.physical_scale(a, "p", norm),
                                 rate_i=gains[a]["i"] * desc.physical_scale(a, "i", norm),
                                 rate_d=gains[a].get("d", 0.0) * desc.physical_scale(a, "d", norm),
                                 d_cutoff_hz=proposed_filter[0][1],
                                 rate_ff=desc.rate_ff(native, a, norm)) for a in AXES])
        fw_file = propose(desc.vehicle_for_file(vehicle, native, norm), phys, firmware, params,
                          note="from flight log " + Path(path).name)
        reasons += [f"{p.parameter} = {p.value} {p.range}: {p.reason}" for p in fw_file.problems]
        problem = desc.version_problem(fc, firmware)
        if problem:
            reasons.append(problem)
        if reasons:   # written as the stand path writes it: marked, with the reasons
            fw_file = propose(desc.vehicle_for_file(vehicle, native, norm), phys, firmware,
                              params, note=f"from flight log {Path(path).name}. DO NOT FLASH: "
                              + "; ".join(reasons))
        files["fc_file"] = write_text(out / fw_file.file_name, fw_file.text)
        gains_rows = {r.name: r.written for r in fw_file.parameters}
    else:
        gains_rows = {}
    verdict = "FLASH" if not reasons else "DO NOT FLASH"
    report = {"kind": "log_tune", "schema": "quadtune-log-tune/1", "source": str(path),
              "firmware": firmware, "firmware_in_log": fc.get("firmware_version"),
              "controller_units": desc.output_name, "model_notes": desc.notes(native),
              "verdict": verdict, "reasons": reasons, "log_rate_hz": rate,
              "flying_s": fit.flying_s, "motor_headroom": headroom,
              "max_d_noise_growth": max_d_noise_growth, "rate_fit": fit.to_dict(),
              "proposed_native": gains, "file_values": gains_rows, "axes": axes_out}
    files["report_json"] = write_text(out / "report.json",
                                      json.dumps(report, indent=1, default=_json_default))
    lap("files")
    from quadtune.report.log_report import write_log_report
    files.update(write_log_report(out))
    lap("report")
    return LogTuneResult(verdict=verdict, reasons=tuple(reasons), files=files, gains=gains,
                         stage_s=stage)


def _json_default(value):
    if isinstance(value, (np.floating, np.integer)):
        return value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return str(value)


def flown_pid_gains(native: dict, axis: str) -> PidGains:
    """The rate gains of ``axis`` that flew, from a log's header (``fc.native``), in
    controller (PID-sum) units with the flown D low-pass stages, as :func:`tune_flight_log`
    reads them (:mod:`quadtune.app.log_firmware`: Betaflight ``p_roll`` ..., PX4
    ``MC_ROLLRATE_P`` ...).

    Parameters
    ----------
    native : dict
        Betaflight ``p_roll``, ``i_roll``, ``d_roll``, ``f_roll`` ... and the D-term filter
        settings, or PX4 ``MC_ROLLRATE_P/I/D/K`` ... and ``IMU_DGYRO_CUTOFF``.
    axis : str
        ``"roll"``, ``"pitch"`` or ``"yaw"``.

    Returns
    -------
    PidGains
    """
    family = "px4" if LOG_FIRMWARES["px4"].gain_key in native else "betaflight"
    return LOG_FIRMWARES[family].flown(native, axis)


def command_per_pid_sum(command: np.ndarray, pid_sum: np.ndarray) -> float:
    """The logged axis command per ``pidSum / 1000`` [1]: least-squares slope through the
    origin, means removed (``k`` of :class:`~quadtune.tuning.rate_tune.RateAxisPlant`).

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
    return float(x @ y / den) if den > 0 else 1.0
