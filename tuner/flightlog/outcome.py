"""What tuning from a flight log found: the typed result and its folder's ``report.json``.

:class:`LogTuneResult` is the typed result of :func:`quadtune.flightlog.tune.tune_flight_log`
(per axis an :class:`AxisOutcome`). Its :meth:`LogTuneResult.to_dict` is ``report.json``
(schema :data:`SCHEMA`); :func:`quadtune.flightlog.stored.read_log_tune` reads it back for the
report.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

from quadtune.data.jsonio import jsonable
from quadtune.analysis.step_response import StepResponse
from quadtune.tuning.rate_tune import RateAxisTune
from quadtune.flightlog.defaults import CURVE_EVERY
from quadtune.flightlog.loop_fit import LoopAgreement
from quadtune.flightlog.prepare import AxisLog, PreparedLog

__all__ = ["SCHEMA", "REPORT_JSON", "StepAgreement", "AxisOutcome", "LogTuneResult"]

SCHEMA = "quadtune-log-tune/1"
"""Schema of a log-tuning folder's ``report.json``."""
REPORT_JSON = "report.json"
"""The file of a log-tuning folder that holds everything its report shows."""


@dataclass(frozen=True, kw_only=True)
class StepAgreement:
    """How well the model's step for the flown gains matches the measured one (the model's
    credential).

    Attributes
    ----------
    rms_error : float
        RMS of predicted minus measured over the shown response [1].
    rms_spread : float
        RMS of the measurement's spread there [1].
    agrees : bool
        The credential holds: with ``flown_loop``, its bar (t50, t90, peak); else the
        difference stays within the spread (times ``STEP_AGREEMENT_SPREADS``).
    flown_loop : LoopAgreement or None
        The loop fit's flight against the log (:mod:`quadtune.flightlog.loop_fit`), when the
        model is that fit.
    """

    rms_error: float
    rms_spread: float
    agrees: bool
    flown_loop: LoopAgreement | None = None

    def to_dict(self) -> dict:
        """JSON-ready."""
        return {"rms_error": self.rms_error, "rms_spread": self.rms_spread, "agrees": self.agrees,
                "method": "flown loop" if self.flown_loop is not None else "model step",
                "flown_loop": None if self.flown_loop is None else self.flown_loop.to_dict()}


@dataclass(frozen=True, kw_only=True)
class AxisOutcome:
    """One axis of a log tuning.

    Attributes
    ----------
    log : AxisLog
        What the axis flew (validation, spectra, measured step, flown gains).
    predicted_flown : StepResponse or None
        The model's step for the flown gains: of the loop fit's flight on the log's setpoint,
        measured as the log's (else of the model loop, band-limited as the measured one);
        None: no positive plant gain, or the model loop diverges.
    agreement : StepAgreement or None
        Of the predicted and the measured step (None when either is missing).
    tune : RateAxisTune or None
        The tuning (None when the axis could not be tuned: no positive plant gain).
    tuned_native : dict or None
        The proposal in the firmware's units.
    predicted_proposed : StepResponse or None
        The model's step for the proposal (with the flown feed-forward), the same way.
    crossover_hz : float or None
        Of the nominal plant's loop with the proposal [Hz].
    filter_delay_s : dict or None
        Delay of the flown and the proposed D-term filters at the crossover [s].
    reasons : tuple of str
        Why this axis is not flashable (empty when it is).
    """

    log: AxisLog
    predicted_flown: StepResponse | None = None
    agreement: StepAgreement | None = None
    tune: RateAxisTune | None = None
    tuned_native: dict | None = None
    predicted_proposed: StepResponse | None = None
    crossover_hz: float | None = None
    filter_delay_s: dict | None = None
    reasons: tuple = ()

    def to_dict(self) -> dict:
        """The axis's entry of ``report.json``."""
        a = self.log
        out = {"validation": a.validation.to_dict(), "k_mix": a.k_mix,
               "gyro_psd": a.gyro_psd.to_dict(), "flown_native": a.flown_native}
        if a.dterm_psd is not None:
            out["dterm_psd"] = a.dterm_psd.to_dict()
        if a.gyro_psd_over_throttle is not None:
            out["gyro_psd_over_throttle"] = a.gyro_psd_over_throttle.to_dict()
        out["controller_replay"] = None if a.replay is None else a.replay.to_dict()
        out["loop_fit"] = None if a.loop is None else a.loop.to_dict()
        out["step_measured"] = _curve(a.measured)
        out["step_predicted_flown"] = _curve(self.predicted_flown)
        out["step_agreement"] = None if self.agreement is None else self.agreement.to_dict()
        if self.tune is not None:
            out["tune"] = {**self.tune.to_dict(), "native": self.tuned_native,
                           "d_filter_flown": [[kind, cutoff] for kind, cutoff
                                              in self.log.flown.d_filter]}
            out["step_predicted_proposed"] = _curve(self.predicted_proposed)
            out["crossover_hz"] = self.crossover_hz
            if self.filter_delay_s is not None:
                out["filter_delay_at_crossover_s"] = self.filter_delay_s
        return out


def _curve(step: StepResponse | None):
    return None if step is None else step.to_dict(CURVE_EVERY)


@dataclass(frozen=True, kw_only=True)
class LogTuneResult:
    """What :func:`~quadtune.flightlog.tune.tune_flight_log` did.

    Attributes
    ----------
    verdict : str
        ``"FLASH"`` or ``"DO NOT FLASH"``.
    reasons : tuple of str
        Why not (empty for FLASH), each with what to do.
    files : dict of str -> Path
        Written files (``report_json``, ``fc_file`` when every axis was tuned: marked DO NOT
        FLASH with the reasons unless the verdict is FLASH; the report's files when it was
        rendered).
    gains : dict
        Proposed gains per axis in the firmware's units (also when not flashable; an axis in
        ``kept_as_flown`` has its own tune's here, the file its flown gains): Betaflight
        ``p``, ``i``, ``d``; PX4 ``K x P``, ``K x I``, ``K x D`` (the file splits off ``K``).
    stage_s : dict of str -> float
        Wall time per stage [s].
    firmware : str
        ``"family@version"`` of the file.
    prepared : PreparedLog
        The log as prepared.
    axes : dict of str -> AxisOutcome
    fc_file : FirmwareFile or None
        The parameter file (None unless every axis was tuned).
    max_d_noise_growth : float
        The allowed growth of the D-term noise at the motors.
    kept_as_flown : tuple of str
        Axes the FLASH file keeps as flown (the log does not support tuning them, ``notes``
        say why and what to fly) while the others are tuned.
    notes : tuple of str
        Per kept axis, why and what to fly.
    """

    verdict: str
    reasons: tuple
    files: dict = field(default_factory=dict)
    gains: dict = field(default_factory=dict)
    stage_s: dict = field(default_factory=dict)
    firmware: str = ""
    prepared: PreparedLog | None = field(default=None, repr=False)
    axes: dict = field(default_factory=dict, repr=False)
    fc_file: object = field(default=None, repr=False)
    max_d_noise_growth: float = math.nan
    kept_as_flown: tuple = ()
    notes: tuple = ()

    def with_files(self, **files) -> "LogTuneResult":
        """This result with more written files (and the stage times it was given)."""
        return replace(self, files={**self.files, **files})

    def to_dict(self) -> dict:
        """``report.json``."""
        prep = self.prepared
        rows = {} if self.fc_file is None else {r.name: r.written for r in self.fc_file.parameters}
        return jsonable({
            "kind": "log_tune", "schema": SCHEMA, "source": str(prep.path),
            "firmware": self.firmware, "firmware_in_log": prep.fc.get("firmware_version"),
            "controller_units": prep.conventions.output_name,
            "model_notes": prep.conventions.notes(prep.native), "verdict": self.verdict,
            "reasons": list(self.reasons), "kept_as_flown": list(self.kept_as_flown),
            "notes": list(self.notes), "log_rate_hz": prep.rate_hz,
            "flying_s": prep.fit.flying_s, "motor_headroom": prep.headroom,
            "max_d_noise_growth": self.max_d_noise_growth, "rate_fit": prep.fit.to_dict(),
            "proposed_native": self.gains, "file_values": rows,
            "axes": {axis: a.to_dict() for axis, a in self.axes.items()}})
