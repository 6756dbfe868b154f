"""Before/after pair: two flight logs of one craft flown with different gains, measured and
predicted step responses side by side, and whether the model ranks the gains as the logs do.

:func:`compare_flight_logs` is the one entry point (``quadtune compare LOG_A LOG_B`` and the
batch call it). Each log is prepared once (:func:`quadtune.flightlog.prepare.prepare_log`: the
rate fit, the plant of each axis, the flown gains from the header and the measured step
response by Wiener deconvolution of setpoint -> gyro), as for tuning from it.

Predictions run a log's own setpoint through the closed loop of a plant and a set of gains
(:func:`quadtune.tuning.rate_tune.closed_loop_filter`) and pass the result through the same
estimator, so prediction and measurement see the same windows and regularisation. Four per axis:
A by fit A and B by fit B (each log's own fit), and the cross-predictions B by fit A (the plant
fitted to log A alone, flown with B's gains on B's setpoints) and A by fit B. The cross-prediction
is the credential that matters: it is what a pilot does with one log and new gains.

The score of a step response is its ITAE against the ideal response, the unit step, after
normalising by its final value: ``integral_0^H t |1 - y(t) / y_final| dt`` [s^2] over
``H = PAIR_SCORE_HORIZON_S`` (lower is better; slow rise, overshoot and ringing all cost).
Its standard error comes from ``PAIR_BLOCKS`` consecutive blocks of the flying part, each
deconvolved on its own and normalised by the whole log's final value (a block's own final value
swings with its few windows). Two scores are ranked *beyond the spread* when their difference
exceeds ``PAIR_SIGMAS`` standard errors of the difference.

The model agrees when the measurement ranks the pair beyond its spread and the model's three
rankings (own fits; fit A for both; fit B for both) order the gains the same way; it disagrees
when any of them orders them the other way; the axis is undetermined when the measured
difference is within its spread, a response could not be measured, or the gains on that axis
are the same. A prediction agrees with a measured response *within the spread* when the RMS of
their difference over the score's horizon is at most the RMS of the measured spread (the
standard deviation over windows), and its score agrees *within the spread* when it lies within
``PAIR_SIGMAS`` standard errors of the measured score.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy.signal import lfilter

from quadtune.model import InputError

from quadtune.data.jsonio import jsonable, write_json
from quadtune.analysis.step_response import StepResponse, measured_step_response, step_difference
from quadtune.identify.rate_inputs import AXES
from quadtune.tuning.rate_tune import PidGains, RateAxisPlant, closed_loop_filter
from quadtune.flightlog.defaults import (PAIR_BLOCKS, PAIR_CURVE_EVERY, PAIR_SCORE_HORIZON_S,
                                         PAIR_SIGMAS)
from quadtune.flightlog.prepare import (OpenedLog, PreparedLog, flown_pid_gains, open_log,
                                        prepare_log)
from quadtune.flightlog.source import read_flight_log

__all__ = ["Craft", "ScoredStep", "Ranking", "Agreement", "AxisPair", "LogPairResult",
           "craft_of", "compare_flight_logs", "compare_prepared", "step_score", "PREDICTIONS",
           "PAIR_JSON", "PAIR_SCHEMA"]

PAIR_JSON = "pair.json"
"""The file of a pair folder that holds everything its report shows."""
PAIR_SCHEMA = "quadtune-log-pair/1"
"""Schema of ``pair.json``."""

PREDICTIONS = {"A_by_A": ("A", "A"), "B_by_B": ("B", "B"), "B_by_A": ("B", "A"),
               "A_by_B": ("A", "B")}
"""Prediction key -> (log whose gains and setpoints fly, log whose fitted plant predicts)."""
_GAIN_KEYS = "pidf"


@dataclass(frozen=True, kw_only=True)
class Craft:
    """What identifies the craft of a Betaflight log.

    Attributes
    ----------
    name : str or None
        The header's ``Craft name`` (as the importer notes it in ``[recording].origin``, or
        ``[fc].craft_name``); None when the log does not say.
    board : str or None
        The MCU target, last word of ``Firmware revision`` (``STM32F7X2``).
    firmware_version : str or None
        ``Firmware revision`` as logged.
    layout : str or None
        Motor numbering of the recording.
    """

    name: str | None
    board: str | None
    firmware_version: str | None
    layout: str | None

    def to_dict(self) -> dict:
        """JSON-ready."""
        return {"name": self.name, "board": self.board,
                "firmware_version": self.firmware_version, "layout": self.layout}


def craft_of(meta: dict) -> Craft:
    """The craft of a recording's metadata (its sidecar as a dict).

    Parameters
    ----------
    meta : dict
        ``Recording.meta``: ``[recording].origin``, ``[fc]`` and ``[vehicle].layout``.
    """
    fc = meta.get("fc") or {}
    name = fc.get("craft_name")
    if not name:
        found = re.search(r"craft '([^']+)'|craft ([^'),;]+)",
                          str((meta.get("recording") or {}).get("origin", "")))
        name = (found.group(1) or found.group(2)).strip() if found else None
    version = fc.get("firmware_version")
    words = str(version).split() if version else []
    board = words[-1] if len(words) >= 3 and not words[-1].startswith("(") else None
    return Craft(name=name or None, board=board, firmware_version=version,
                 layout=(meta.get("vehicle") or {}).get("layout"))


@dataclass(frozen=True, kw_only=True)
class ScoredStep:
    """A step response (measured or predicted) and its score.

    Attributes
    ----------
    response : StepResponse
        Mean over all windows and its spread (standard deviation over windows) [1].
    score : float
        ITAE of the normalised response against the unit step over the horizon [s^2].
    score_se : float
        Standard error of :attr:`score` from the blocks [s^2] (NaN with fewer than 2 blocks).
    block_scores : tuple of float
        The score of each block [s^2].
    """

    response: StepResponse
    score: float
    score_se: float
    block_scores: tuple

    def to_dict(self) -> dict:
        """JSON-ready (NaN as None)."""
        return {**self.response.to_dict(PAIR_CURVE_EVERY), "score_itae_s2": _finite(self.score),
                "score_se_s2": _finite(self.score_se),
                "block_scores_s2": [_finite(v) for v in self.block_scores]}


@dataclass(frozen=True, kw_only=True)
class Ranking:
    """Which of the two logs' gains scores better by one source (measured or a model).

    Attributes
    ----------
    by : str
        ``"measured"``, ``"model_own_fits"``, ``"model_fit_A"`` or ``"model_fit_B"``.
    better : str or None
        ``"A"`` or ``"B"`` (lower score), None when a score is missing or they are equal.
    score_a, score_b : float
        The scores compared [s^2].
    difference_se : float
        Standard error of ``score_b - score_a`` [s^2].
    beyond_spread : bool
        ``|score_b - score_a| > PAIR_SIGMAS * difference_se``.
    """

    by: str
    better: str | None
    score_a: float
    score_b: float
    difference_se: float
    beyond_spread: bool

    def to_dict(self) -> dict:
        """JSON-ready (NaN as None)."""
        return {"by": self.by, "better": self.better, "score_a_s2": _finite(self.score_a),
                "score_b_s2": _finite(self.score_b),
                "difference_s2": _finite(self.score_b - self.score_a),
                "difference_se_s2": _finite(self.difference_se),
                "beyond_spread": self.beyond_spread}


@dataclass(frozen=True, kw_only=True)
class Agreement:
    """How a prediction matches the measured response of the same log.

    Attributes
    ----------
    prediction : str
        Key of :data:`PREDICTIONS`.
    rms_error : float
        RMS of predicted minus measured mean over the horizon [1].
    rms_spread : float
        RMS of the measured spread over the horizon [1].
    inside_share : float
        Share of the horizon's samples where the prediction lies within measured +-1 sd.
    within_spread : bool
        ``rms_error <= rms_spread``.
    score_error : float
        Predicted minus measured score [s^2].
    score_within_spread : bool
        ``|score_error| <= PAIR_SIGMAS`` standard errors of the measured score (a sharper
        test than the curve's: the windows' spread is wide).
    """

    prediction: str
    rms_error: float
    rms_spread: float
    inside_share: float
    within_spread: bool
    score_error: float = math.nan
    score_within_spread: bool = False

    def to_dict(self) -> dict:
        """JSON-ready (NaN as None)."""
        return {"prediction": self.prediction, "rms_error": _finite(self.rms_error),
                "rms_spread": _finite(self.rms_spread),
                "inside_share": _finite(self.inside_share),
                "within_spread": self.within_spread,
                "score_error_s2": _finite(self.score_error),
                "score_within_spread": self.score_within_spread}


@dataclass(frozen=True, kw_only=True)
class AxisPair:
    """The comparison of one axis.

    Attributes
    ----------
    axis : str
    gains : dict of str -> dict
        ``"A"``, ``"B"`` -> flown native gains ``p``, ``i``, ``d``, ``f``.
    gains_differ : bool
    plants : dict of str -> RateAxisPlant
        ``"A"``, ``"B"`` -> the plant fitted to each log.
    measured : dict of str -> ScoredStep or None
        ``"A"``, ``"B"``.
    predicted : dict of str -> ScoredStep or None
        Keys of :data:`PREDICTIONS`.
    rankings : tuple of Ranking
        Measured first, then the model's.
    agreements : tuple of Agreement
        Each prediction against the measured response of the log it predicts.
    agree : bool or None
        The model ranks the gains as the measurement (None: undetermined).
    reason : str
        Why ``agree`` is what it is.
    """

    axis: str
    gains: dict
    gains_differ: bool
    plants: dict
    measured: dict
    predicted: dict
    rankings: tuple
    agreements: tuple
    agree: bool | None
    reason: str

    def to_dict(self) -> dict:
        """JSON-ready."""
        return {"axis": self.axis, "gains_native": self.gains, "gains_differ": self.gains_differ,
                "plants": {k: {"b_deg_s2": p.b, "tau_s": p.tau, "d_s": p.d, "k": p.k}
                           for k, p in self.plants.items()},
                "measured": {k: v.to_dict() if v else None for k, v in self.measured.items()},
                "predicted": {k: v.to_dict() if v else None for k, v in self.predicted.items()},
                "rankings": [r.to_dict() for r in self.rankings],
                "agreements": [a.to_dict() for a in self.agreements],
                "agree": self.agree, "reason": self.reason}


@dataclass(frozen=True, kw_only=True)
class LogPairResult:
    """What :func:`compare_flight_logs` found and wrote.

    Attributes
    ----------
    axes : dict of str -> AxisPair
    agree : bool or None
        True when every determined axis agrees and at least one is determined; False when any
        disagrees; None when no axis is determined.
    notes : tuple of str
        What the pilot should know (e.g. a firmware change between the logs).
    files : dict of str -> Path
        ``pair_json`` and the report's files.
    """

    axes: dict
    agree: bool | None
    notes: tuple = ()
    files: dict = field(default_factory=dict)


def compare_flight_logs(log_a, log_b, out_dir, *, prepared=(None, None),
                        rate_fits=(None, None)) -> LogPairResult:
    """Compare two Betaflight logs of one craft flown with different gains; write ``pair.json``
    into ``out_dir`` (its report is rendered from it by
    :func:`quadtune.report.log_report.write_pair_report`).

    Parameters
    ----------
    log_a, log_b : path-like
        ``.bbl``/``.bfl`` blackbox logs or converted recordings (CSV + sidecar); A is the
        "before", B the "after".
    out_dir : path-like
        Folder written: ``pair.json``.
    prepared : pair of PreparedLog or None
        The logs already prepared (:func:`~quadtune.flightlog.prepare.prepare_log`).
    rate_fits : pair of RateFitResult or None
        Rate fits of the logs already made (used by the preparation when
        :func:`~quadtune.flightlog.prepare.reusable_fit`).

    Returns
    -------
    LogPairResult

    Raises
    ------
    InputError
        A log is not a Betaflight log with its PID header, the logs are of different crafts,
        or they flew the same gains on every axis (each naming the file and the field).
    """
    opened = [_opened(log, prep) for log, prep in zip((log_a, log_b), prepared)]
    notes = _check_pair(*opened)
    # the pair predicts with the prediction-error plant: no loop fit for it to wait on
    preps = [prep if prep is not None else prepare_log(o, rate_fit=fit, loop_fit=False)
             for o, prep, fit in zip(opened, prepared, rate_fits)]
    return compare_prepared(*preps, out_dir, notes=notes)


def compare_prepared(log_a: PreparedLog, log_b: PreparedLog, out_dir, *,
                     notes=None) -> LogPairResult:
    """:func:`compare_flight_logs` of two prepared logs (checked as a pair unless ``notes``,
    the pair check's notes, are given); writes ``pair.json``."""
    if notes is None:
        notes = _check_pair(*(_opened(p.path, p) for p in (log_a, log_b)))
    logs = {"A": log_a, "B": log_b}
    for key, log in logs.items():
        _require_terms(log)
    axes = {axis: _compare_axis(axis, logs) for axis in AXES}
    verdicts = [a.agree for a in axes.values() if a.agree is not None]
    agree = None if not verdicts else all(verdicts)
    doc = {"kind": "log_pair", "schema": PAIR_SCHEMA,
           "score": {"name": "ITAE of the step response normalised by its final value, "
                             "against the unit step", "unit": "s^2",
                     "horizon_s": PAIR_SCORE_HORIZON_S, "blocks": PAIR_BLOCKS,
                     "sigmas": PAIR_SIGMAS, "lower_is_better": True},
           "logs": {k: {"source": str(v.path), "craft": craft_of(v.recording.meta).to_dict(),
                        "log_rate_hz": v.rate_hz, "flown_native": {
                            axis: {g: v.native.get(f"{g}_{axis}", 0) for g in _GAIN_KEYS}
                            for axis in AXES},
                        "rate_fit": {axis: {"b": f.b, "tau_s": f.tau, "d_s": f.d,
                                            "fit_percent": _finite(f.fit_percent),
                                            "zero_order_percent": _finite(f.zero_order_percent)}
                                     for axis, f in v.fit.axes.items()}}
                    for k, v in logs.items()},
           "predictions": {k: {"gains_and_setpoint_of": g, "plant_of": p}
                           for k, (g, p) in PREDICTIONS.items()},
           "agree": agree, "notes": list(notes),
           "axes": {axis: a.to_dict() for axis, a in axes.items()}}
    files = {"pair_json": write_json(Path(out_dir) / PAIR_JSON, jsonable(doc), indent=1)}
    return LogPairResult(axes=axes, agree=agree, notes=tuple(notes), files=files)


def step_score(t: np.ndarray, y: np.ndarray, final: float,
               horizon_s: float = PAIR_SCORE_HORIZON_S) -> float:
    """ITAE of a step response normalised by its final value, against the unit step [s^2]:
    ``integral_0^H t |1 - y / final| dt``; NaN when ``final`` is not positive.

    Parameters
    ----------
    t : numpy.ndarray
        Time after the step [s].
    y : numpy.ndarray
        Response [1].
    final : float
        Its final value [1].
    horizon_s : float
        Upper end of the integral [s].
    """
    if not (math.isfinite(final) and final > 0):
        return math.nan
    t, y = np.asarray(t, float), np.asarray(y, float)
    keep = t <= horizon_s + 1e-12
    return float(np.trapezoid(t[keep] * np.abs(1.0 - y[keep] / final), t[keep]))


def _opened(path, prepared: PreparedLog | None) -> OpenedLog:
    """The log opened (or the prepared one's), refused unless a Betaflight log with its PIDs."""
    if prepared is not None:
        _require_betaflight(prepared.fc, path)
        return OpenedLog(path=prepared.path, recording=prepared.recording,
                         conventions=prepared.conventions)
    rec = read_flight_log(path)
    _require_betaflight(rec.meta.get("fc") or {}, path)
    return open_log(rec)


def _require_betaflight(fc: dict, path) -> None:
    if fc.get("firmware") != "betaflight" or "p_roll" not in (fc.get("native") or {}):
        raise InputError(f"a before/after pair needs Betaflight logs with their PID header; "
                         f"this log's firmware is {fc.get('firmware') or 'not recorded'}",
                         path=path, field="fc.native")


def _require_terms(log: PreparedLog) -> None:
    for axis, a in log.axes.items():
        if not a.output_logged:
            raise InputError(f"the log has no PID terms of {axis} (axisP/I/D/F): the mixer's "
                             "command per PID sum is not known", path=log.path,
                             field=f"term_p_{axis}")
        if a.setpoint is None:
            raise InputError(f"the log has no rate setpoint of {axis}: the step response "
                             "needs setpoint[]", path=log.path, field=f"{axis}_sp")


def _check_pair(log_a: OpenedLog, log_b: OpenedLog) -> list[str]:
    """Refuse logs of different crafts or with the same gains; notes on what else differs."""
    path_a, path_b = log_a.path, log_b.path
    ca, cb = craft_of(log_a.recording.meta), craft_of(log_b.recording.meta)
    for what, va, vb in (("craft name", ca.name, cb.name), ("board", ca.board, cb.board),
                         ("motor layout", ca.layout, cb.layout)):
        if va is not None and vb is not None and va != vb:
            raise InputError(f"the logs are of different crafts: {what} '{va}' in {path_a}, "
                             f"'{vb}' in this log; a before/after pair compares one craft",
                             path=path_b, field="craft")
    na, nb = log_a.fc["native"], log_b.fc["native"]
    conv = log_a.conventions
    if all(flown_pid_gains(conv, na, axis) == flown_pid_gains(conv, nb, axis) for axis in AXES):
        raise InputError(f"both logs flew the same gains (P/I/D/F and D-term filters on every "
                         f"axis as in {path_a}): nothing to compare", path=path_b,
                         field="fc.native")
    notes = []
    if ca.name is None or cb.name is None:
        notes.append("a log has no craft name: the craft is assumed the same (board and "
                     "layout agree)")
    if ca.firmware_version != cb.firmware_version:
        notes.append(f"the firmware differs ({ca.firmware_version} -> {cb.firmware_version}): "
                     "the comparison includes the firmware change")
    return notes


def _scored(setpoint, response, rate_hz, axis, whole=None) -> ScoredStep | None:
    """The step response over all windows (``whole``, when already measured), its score and
    the score's spread over blocks."""
    if whole is None:
        whole = measured_step_response(setpoint, response, rate_hz, axis=axis)
    if whole is None:
        return None
    edges = np.linspace(0, setpoint.size, PAIR_BLOCKS + 1).astype(int)
    blocks = []
    for i0, i1 in zip(edges[:-1], edges[1:]):
        part = measured_step_response(setpoint[i0:i1], response[i0:i1], rate_hz, axis=axis)
        if part is not None:
            blocks.append(step_score(part.t, part.mean, whole.metrics.final))
    blocks = [b for b in blocks if math.isfinite(b)]
    se = float(np.std(blocks, ddof=1) / math.sqrt(len(blocks))) if len(blocks) >= 2 else math.nan
    return ScoredStep(response=whole, score=step_score(whole.t, whole.mean, whole.metrics.final),
                      score_se=se, block_scores=tuple(blocks))


def _predict(plant: RateAxisPlant, gains: PidGains, setpoint, rate_hz, axis):
    if plant.gain <= 0:
        return None
    num, den = closed_loop_filter(plant, gains, rate_hz)
    sim = lfilter(num, den, setpoint - setpoint[0]) + setpoint[0]
    if not np.all(np.isfinite(sim)) or np.max(np.abs(sim)) > 1e3 * (np.max(np.abs(setpoint)) + 1):
        return None                        # an unstable loop: no prediction to compare
    return _scored(setpoint, sim, rate_hz, axis)


def _rank(by: str, a: ScoredStep | None, b: ScoredStep | None) -> Ranking:
    sa = a.score if a else math.nan
    sb = b.score if b else math.nan
    se = math.hypot(a.score_se, b.score_se) if a and b else math.nan
    better = None
    if math.isfinite(sa) and math.isfinite(sb) and sa != sb:
        better = "A" if sa < sb else "B"
    beyond = bool(better and math.isfinite(se) and abs(sb - sa) > PAIR_SIGMAS * se)
    return Ranking(by=by, better=better, score_a=sa, score_b=sb, difference_se=se,
                   beyond_spread=beyond)


def _agreement(key: str, pred: ScoredStep | None, meas: ScoredStep | None) -> Agreement | None:
    if pred is None or meas is None:
        return None
    diff = step_difference(meas.response, pred.response, PAIR_SCORE_HORIZON_S)
    score_error = pred.score - meas.score
    return Agreement(prediction=key, rms_error=diff.rms_error, rms_spread=diff.rms_spread,
                     inside_share=diff.inside_share, within_spread=diff.within_spread,
                     score_error=score_error,
                     score_within_spread=bool(abs(score_error) <= PAIR_SIGMAS * meas.score_se))


def _compare_axis(axis: str, logs: dict) -> AxisPair:
    la, lb = logs["A"].axes[axis], logs["B"].axes[axis]
    native = {k: {g: v.native.get(f"{g}_{axis}", 0) for g in _GAIN_KEYS} for k, v in logs.items()}
    differ = la.flown != lb.flown
    measured = {k: _scored(v.axes[axis].setpoint, v.axes[axis].gyro, v.rate_hz, axis,
                           whole=v.axes[axis].measured) if v.axes[axis].measured else None
                for k, v in logs.items()}
    predicted = {key: _predict(logs[plant].axes[axis].plant, logs[flown].axes[axis].flown,
                               logs[flown].axes[axis].setpoint, logs[flown].rate_hz, axis)
                 for key, (flown, plant) in PREDICTIONS.items()}
    rankings = (_rank("measured", measured["A"], measured["B"]),
                _rank("model_own_fits", predicted["A_by_A"], predicted["B_by_B"]),
                _rank("model_fit_A", predicted["A_by_A"], predicted["B_by_A"]),
                _rank("model_fit_B", predicted["A_by_B"], predicted["B_by_B"]))
    agreements = tuple(a for a in (_agreement(key, predicted[key], measured[flown])
                                   for key, (flown, _) in PREDICTIONS.items()) if a is not None)
    agree, reason = _verdict(differ, measured, rankings)
    return AxisPair(axis=axis, gains=native, gains_differ=differ,
                    plants={k: v.axes[axis].plant for k, v in logs.items()}, measured=measured,
                    predicted=predicted, rankings=rankings, agreements=agreements, agree=agree,
                    reason=reason)


def _verdict(differ: bool, measured: dict, rankings: tuple) -> tuple[bool | None, str]:
    if not differ:
        return None, "the same gains flew on this axis in both logs"
    missing = [k for k, v in measured.items() if v is None]
    if missing:
        return None, (f"no measured step response in log {' and '.join(missing)} (too few "
                      "windows with setpoint movement): fly stick snaps of 200-500 deg/s "
                      "on this axis")
    meas, models = rankings[0], rankings[1:]
    if not meas.beyond_spread:
        return None, (f"the measured scores differ by {_fmt(meas.score_b - meas.score_a)} s^2, "
                      f"within {PAIR_SIGMAS:g} standard errors "
                      f"({_fmt(PAIR_SIGMAS * meas.difference_se)} s^2): the logs do not rank "
                      "the gains")
    unranked = [r.by for r in models if r.better is None]
    if unranked:
        return None, (f"measured: {meas.better} better beyond the spread, but "
                      f"{', '.join(unranked)} give(s) no score (a predicted loop is unstable or "
                      "has no final value)")
    wrong = [r.by for r in models if r.better != meas.better]
    if wrong:
        return False, (f"measured: {meas.better} better by {_fmt(abs(meas.score_b - meas.score_a))}"
                       f" s^2 (beyond the spread); {', '.join(wrong)} rank(s) otherwise")
    return True, (f"measured and every model ranking: {meas.better} better (measured difference "
                  f"{_fmt(abs(meas.score_b - meas.score_a))} s^2, beyond "
                  f"{PAIR_SIGMAS:g} standard errors {_fmt(PAIR_SIGMAS * meas.difference_se)} s^2)")


def _fmt(v: float) -> str:
    return f"{v:.3g}" if math.isfinite(v) else "n/a"


def _finite(v):
    return float(v) if v is not None and math.isfinite(v) else None
