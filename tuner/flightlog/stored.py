"""The flight-log room's stored folders read back as typed views: what the report renders.

:func:`read_log_tune` reads a log tuning's ``report.json``
(:class:`quadtune.flightlog.outcome.LogTuneResult`), :func:`read_pair` a before/after pair's
``pair.json`` (:func:`quadtune.flightlog.pair.compare_flight_logs`). The report
(:mod:`quadtune.report.log_report`) renders these and computes nothing.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path

from quadtune.model import InputError

from quadtune.data.jsonio import read_json
from quadtune.flightlog.outcome import REPORT_JSON, SCHEMA
from quadtune.flightlog.pair import PAIR_JSON, PAIR_SCHEMA

__all__ = ["StepCurve", "SpectrumCurve", "AxisReport", "LogTuneReport", "read_log_tune",
           "PairScore", "PairRanking", "PairAgreement", "PairAxisReport", "PairReport",
           "read_pair"]


@dataclass(frozen=True, kw_only=True)
class StepCurve:
    """A stored step response: time [s], mean and spread [1], windows, rise time [s] and
    overshoot [%] (:class:`~quadtune.analysis.step_response.StepMetrics`)."""

    t_s: tuple
    mean: tuple
    spread: tuple
    windows: int
    rise_time_s: float | None
    overshoot_pct: float | None


@dataclass(frozen=True, kw_only=True)
class SpectrumCurve:
    """A stored PSD: frequencies [Hz] and density [unit^2/Hz]."""

    f_hz: tuple
    psd: tuple


@dataclass(frozen=True, kw_only=True)
class AxisReport:
    """One axis of a stored log tuning, as the report shows it."""

    axis: str
    model_percent: float | None
    zero_order_percent: float | None
    arx_percent: float | None
    credible: bool
    separable: bool
    measured: StepCurve | None
    predicted_flown: StepCurve | None
    predicted_proposed: StepCurve | None
    gyro_psd: SpectrumCurve | None
    dterm_psd: SpectrumCurve | None
    flown_native: dict
    proposed_native: dict
    replay_error_pct: dict
    replay_factor: dict
    d_filter_flown: tuple = ()
    d_filter_proposed: tuple = ()
    d_noise_ratio: float | None = None
    gyro_change: tuple = ()
    loop_fit: dict | None = None
    kept_as_flown: bool = False


@dataclass(frozen=True, kw_only=True)
class LogTuneReport:
    """A stored log tuning (``report.json``), as the report shows it."""

    source: str
    verdict: str
    reasons: tuple
    axes: dict
    notes: tuple = ()


def read_log_tune(folder) -> LogTuneReport:
    """The log tuning stored in ``folder/report.json``.

    Raises
    ------
    InputError
        No ``report.json``, or not one of a log tuning (its ``kind`` and ``schema``).
    """
    doc, src = _document(folder, REPORT_JSON, "log_tune", SCHEMA)
    try:
        kept = set(doc.get("kept_as_flown") or ())
        axes = {axis: replace(_axis_report(axis, a), kept_as_flown=axis in kept)
                for axis, a in doc["axes"].items()}
        return LogTuneReport(source=str(doc["source"]), verdict=str(doc["verdict"]),
                             reasons=tuple(doc["reasons"]), axes=axes,
                             notes=tuple(doc.get("notes") or ()))
    except (KeyError, TypeError, ValueError) as exc:
        raise InputError(f"report.json is damaged ({type(exc).__name__}: {exc})",
                         path=src) from None


def _axis_report(axis: str, a: dict) -> AxisReport:
    v = a["validation"]
    replay = (a.get("controller_replay") or {}).get("terms") or {}
    tune = a.get("tune") or {}
    noise, noise_flown = tune.get("d_noise"), tune.get("d_noise_flown")
    return AxisReport(axis=axis, model_percent=v["model_percent"],
                      zero_order_percent=v["zero_order_percent"], arx_percent=v["arx_percent"],
                      credible=bool(v["credible"]), separable=bool(v["interval"]["separable"]),
                      measured=_step_curve(a.get("step_measured")),
                      predicted_flown=_step_curve(a.get("step_predicted_flown")),
                      predicted_proposed=_step_curve(a.get("step_predicted_proposed")),
                      gyro_psd=_spectrum(a.get("gyro_psd")),
                      dterm_psd=_spectrum(a.get("dterm_psd")),
                      flown_native=dict(a.get("flown_native") or {}),
                      proposed_native=dict(tune.get("native") or {}),
                      replay_error_pct={k: t["error_pct"] for k, t in replay.items()},
                      replay_factor={k: t["factor"] for k, t in replay.items()},
                      d_filter_flown=_stages(tune.get("d_filter_flown")),
                      d_filter_proposed=_stages(tune.get("d_filter")),
                      d_noise_ratio=(noise / noise_flown if noise is not None and noise_flown
                                     else None),
                      gyro_change=tuple((str(a), float(b), str(c), float(d))
                                        for a, b, c, d in tune.get("gyro_change") or ()),
                      loop_fit=a.get("loop_fit"))


def _stages(d) -> tuple:
    """``((kind, cutoff_hz), ...)`` of a stored filter chain."""
    return tuple((str(kind), float(cutoff)) for kind, cutoff in (d or ()))


def _step_curve(d) -> StepCurve | None:
    if not d:
        return None
    m = d.get("metrics") or {}
    return StepCurve(t_s=tuple(d["t_s"]), mean=tuple(d["mean"]), spread=tuple(d["spread"]),
                     windows=int(d["windows"]), rise_time_s=m.get("rise_time_s"),
                     overshoot_pct=m.get("overshoot_pct"))


def _spectrum(d) -> SpectrumCurve | None:
    return SpectrumCurve(f_hz=tuple(d["f_hz"]), psd=tuple(d["psd"])) if d else None



def _document(folder, name: str, kind: str, schema: str) -> tuple[dict, Path]:
    src = Path(folder) / name
    if not src.is_file():
        raise InputError(f"missing {name}: not a {kind.replace('_', ' ')} folder", path=folder)
    doc = read_json(src)
    if not isinstance(doc, dict) or doc.get("kind") != kind or doc.get("schema") != schema:
        raise InputError(f"not a {name} of quadtune (expected kind {kind!r}, schema "
                         f"{schema!r})", path=src, field="schema")
    return doc, src


@dataclass(frozen=True, kw_only=True)
class PairScore:
    """How a pair scores a step response: its name, horizon [s], blocks and sigmas."""

    name: str
    horizon_s: float
    blocks: int
    sigmas: float


@dataclass(frozen=True, kw_only=True)
class PairRanking:
    """One source's ranking of the pair (scores [s^2])."""

    by: str
    score_a_s2: float | None
    score_b_s2: float | None
    better: str | None
    beyond_spread: bool


@dataclass(frozen=True, kw_only=True)
class PairAgreement:
    """A prediction against the measured response it predicts ([1], scores [s^2])."""

    prediction: str
    rms_error: float | None
    rms_spread: float | None
    inside_share: float | None
    within_spread: bool
    score_error_s2: float | None
    score_within_spread: bool


@dataclass(frozen=True, kw_only=True)
class PairAxisReport:
    """One axis of a stored pair."""

    axis: str
    agree: bool | None
    reason: str
    gains_native: dict
    measured: dict
    predicted: dict
    rankings: tuple
    agreements: tuple


@dataclass(frozen=True, kw_only=True)
class PairReport:
    """A stored before/after pair (``pair.json``)."""

    sources: dict
    score: PairScore
    agree: bool | None
    notes: tuple
    axes: dict


def read_pair(folder) -> PairReport:
    """The before/after pair stored in ``folder/pair.json``.

    Raises
    ------
    InputError
        No ``pair.json``, or not one of a pair (its ``kind`` and ``schema``), or damaged.
    """
    doc, src = _document(folder, PAIR_JSON, "log_pair", PAIR_SCHEMA)
    try:
        sc = doc["score"]
        return PairReport(
            sources={k: str(v["source"]) for k, v in doc["logs"].items()},
            score=PairScore(name=str(sc["name"]), horizon_s=float(sc["horizon_s"]),
                            blocks=int(sc["blocks"]), sigmas=float(sc["sigmas"])),
            agree=doc["agree"], notes=tuple(doc.get("notes") or ()),
            axes={axis: _pair_axis(axis, a) for axis, a in doc["axes"].items()})
    except (KeyError, TypeError, ValueError) as exc:
        raise InputError(f"{PAIR_JSON} is damaged ({type(exc).__name__}: {exc})",
                         path=src) from None


def _pair_axis(axis: str, a: dict) -> PairAxisReport:
    return PairAxisReport(
        axis=axis, agree=a["agree"], reason=str(a["reason"]),
        gains_native={k: dict(v) for k, v in a["gains_native"].items()},
        measured={k: _step_curve(v) for k, v in a["measured"].items()},
        predicted={k: _step_curve(v) for k, v in a["predicted"].items()},
        rankings=tuple(PairRanking(by=r["by"], score_a_s2=r["score_a_s2"],
                                   score_b_s2=r["score_b_s2"], better=r["better"],
                                   beyond_spread=bool(r["beyond_spread"]))
                       for r in a["rankings"]),
        agreements=tuple(PairAgreement(prediction=g["prediction"], rms_error=g["rms_error"],
                                       rms_spread=g["rms_spread"],
                                       inside_share=g["inside_share"],
                                       within_spread=bool(g["within_spread"]),
                                       score_error_s2=g["score_error_s2"],
                                       score_within_spread=bool(g["score_within_spread"]))
                         for g in a["agreements"]))
