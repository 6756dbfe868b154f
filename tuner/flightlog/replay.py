"""The firmware's rate controller replayed from a log: how well the flown gains explain the
logged P, I, D and F terms.

The model the tuner uses for the gains that flew (:class:`~quadtune.tuning.rate_tune.PidGains`
in controller units, from the header through the firmware's log conventions) is run on the
logged gyro and setpoint at the log's rate, term by term, and set against the terms the firmware
logged (Betaflight's ``axisP/I/D/F``):

* P = ``kp (setpoint - gyro)``;
* I: its change over consecutive windows of :data:`I_WINDOW_S`, ``ki sum (setpoint - gyro) dt``
  against the logged I's change over the same window (the integral itself drifts with any
  error, its changes do not; a window of samples keeps the integer rounding of the logged I
  small against its change);
* D = ``-kd d/dt(F_D(gyro))``, the measurement through the flown D low-pass chain
  (:func:`quadtune.analysis.filters.filter_chain`, as ``filter.c`` runs it);
* F = ``kf d(setpoint)/dt``.

Per term: the logged term's rms, the replay's rms error with the flown gains as they are, the
least-squares factor that maps the replay onto the logged term (what the firmware effectively
flew: below 1 where dynamic D flies D under ``d_max``, TPA cuts P and D at high throttle, or
iterm relax holds I during stick moves) and the error left with that factor. The logged terms
are integers, so an error below ``1/sqrt(12)`` of a unit (:data:`QUANTISATION_RMS`) cannot be
told from rounding; a log taken at a fraction of the PID loop's rate aliases the D term's noise
(the replay differentiates the decimated gyro). What the replay does not model is named in
:attr:`ControllerReplay.reasons` from the header's settings.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from quadtune.analysis.filters import filter_chain

__all__ = ["TermReplay", "ControllerReplay", "replay_controller", "REPLAY_TOLERANCE_PCT",
           "QUANTISATION_RMS", "I_WINDOW_S"]

REPLAY_TOLERANCE_PCT = 3.0
"""A term counts as replayed when its rms error with the flown gains is at most 3 % of its rms
(issue 22's bar for a controller model that reproduces the log)."""
QUANTISATION_RMS = 1.0 / math.sqrt(12.0)
"""[controller units] rms of rounding to whole units: Betaflight logs its terms as integers."""
I_WINDOW_S = 0.05
"""[s] the I term is compared by its change over 50 ms windows: a stick snap's time scale, and
long enough that a change of several units outweighs the rounding of the two logged values."""


@dataclass(frozen=True, kw_only=True)
class TermReplay:
    """One term of the controller, replayed.

    Attributes
    ----------
    term : str
        ``"p"``, ``"i"`` (its change over :data:`I_WINDOW_S`), ``"d"`` or ``"f"``.
    logged_rms : float
        Rms of the logged term over the flying samples [controller units].
    error_pct : float
        Rms of replay minus logged with the flown gains, in % of ``logged_rms``.
    factor : float
        Least-squares factor from the replay to the logged term [1] (1: the flown gain).
    effective_error_pct : float
        The error left after ``factor`` [%].
    quantisation_pct : float
        The error rounding alone makes, in % of ``logged_rms`` (:data:`QUANTISATION_RMS`, or
        for the I term's change that of the difference of two rounded values).
    """

    term: str
    logged_rms: float
    error_pct: float
    factor: float
    effective_error_pct: float
    quantisation_pct: float

    @property
    def replayed(self) -> bool:
        """Within :data:`REPLAY_TOLERANCE_PCT` with the flown gains."""
        return self.error_pct <= REPLAY_TOLERANCE_PCT

    def to_dict(self) -> dict:
        """JSON-ready."""
        return {"term": self.term, "logged_rms": self.logged_rms, "error_pct": self.error_pct,
                "factor": self.factor, "effective_error_pct": self.effective_error_pct,
                "quantisation_pct": self.quantisation_pct, "replayed": self.replayed}


@dataclass(frozen=True, kw_only=True)
class ControllerReplay:
    """The controller of one axis replayed against its logged terms.

    Attributes
    ----------
    axis : str
    terms : dict of str -> TermReplay
        The terms the log holds (none for a log without per-term outputs, e.g. PX4's).
    reasons : tuple of str
        Why a term is not replayed within the tolerance: the settings the replay leaves out,
        and the limits of the log (rounding, decimation); empty when every term is replayed.
    """

    axis: str
    terms: dict
    reasons: tuple = ()

    @property
    def replayed(self) -> bool:
        """Every logged term within the tolerance (False when the log holds no terms)."""
        return bool(self.terms) and all(t.replayed for t in self.terms.values())

    def factor(self, term: str) -> float:
        """The effective factor of ``term`` (1 when it is not logged)."""
        return self.terms[term].factor if term in self.terms else 1.0

    def to_dict(self) -> dict:
        """JSON-ready."""
        return {"axis": self.axis, "replayed": self.replayed,
                "terms": {k: t.to_dict() for k, t in self.terms.items()},
                "reasons": list(self.reasons)}


def _compare(term: str, replay: np.ndarray, logged: np.ndarray,
             rounding: float = QUANTISATION_RMS) -> TermReplay | None:
    ok = np.isfinite(replay) & np.isfinite(logged)
    replay, logged = replay[ok], logged[ok]
    rms = float(np.sqrt(np.mean(logged ** 2))) if logged.size else 0.0
    if rms <= 0:
        return None
    den = float(replay @ replay)
    factor = float(replay @ logged / den) if den > 0 else 0.0
    err = float(np.sqrt(np.mean((replay - logged) ** 2)))
    eff = float(np.sqrt(np.mean((factor * replay - logged) ** 2)))
    return TermReplay(term=term, logged_rms=rms, error_pct=100 * err / rms, factor=factor,
                      effective_error_pct=100 * eff / rms,
                      quantisation_pct=100 * rounding / rms)


def _reasons(axis: str, terms: dict, native: dict, rate_hz: float, loop_hz) -> tuple:
    """What the replay leaves out, for the terms that miss the tolerance."""
    missed = {k for k, t in terms.items() if not t.replayed}
    if not missed:
        return ()
    out = []
    if "p" in missed and native.get("tpa_rate"):
        out.append(f"P: TPA lowers P above throttle {native.get('tpa_breakpoint')} by up to "
                   f"{native.get('tpa_rate')} % (not replayed)")
    if "d" in missed:
        d_min, d_max = native.get(f"d_min_{axis}", 0), native.get(f"d_{axis}", 0)
        if d_min and d_max and d_min < d_max:
            out.append(f"D: dynamic D flies between d_min {d_min} and d {d_max} "
                       f"(effective factor {terms['d'].factor:.2f}; not replayed)")
        if loop_hz and rate_hz < 0.5 * loop_hz:
            out.append(f"D: the log is at {rate_hz:.0f} Hz, the PID loop at {loop_hz:.0f} Hz: "
                       "the replay differentiates the decimated gyro, whose noise is aliased")
    if "f" in missed:
        out.append("F: the firmware's feed-forward interpolates and smooths the RC steps "
                   + ("and adds ff_boost " if native.get("ff_boost") else "")
                   + ("and fades near centre stick (feedforward_transition) "
                      if native.get("ff_transition") else "") + "(not replayed)")
    if "i" in missed:
        out.append("I: iterm relax and anti-gravity change the I gain during stick and "
                   "throttle moves (not replayed)")
    rounding = [k for k in "pidf" if k in missed
                and terms[k].quantisation_pct > REPLAY_TOLERANCE_PCT]
    if rounding:
        out.append("logged as integers, rounding alone is "
                   + ", ".join(f"{terms[k].quantisation_pct:.0f} % of {k.upper()}'s rms"
                               for k in rounding))
    return tuple(f"{axis} {r}" for r in out)


def replay_controller(axis: str, *, gyro, setpoint, terms: dict, flown, native: dict,
                      rate_hz: float, loop_hz: float | None = None) -> ControllerReplay:
    """Replay one axis' controller with the flown gains against its logged terms.

    Parameters
    ----------
    axis : str
    gyro, setpoint : numpy.ndarray
        Logged gyro and rate setpoint over consecutive flying samples [deg/s].
    terms : dict of str -> numpy.ndarray or None
        The logged ``"p"``, ``"i"``, ``"d"``, ``"f"`` terms on the same samples [controller
        units]; None for a term the log does not hold.
    flown : PidGains
        The gains that flew, in controller units, with their D filter.
    native : dict
        The header's settings (for the reasons).
    rate_hz : float
        The samples' rate [Hz].
    loop_hz : float, optional
        The PID loop's rate [Hz] (``[fc].loop_rate_hz``), for the reasons.

    Returns
    -------
    ControllerReplay
    """
    g, sp = np.asarray(gyro, float), np.asarray(setpoint, float)
    window = max(1, int(round(I_WINDOW_S * rate_hz)))
    edges = np.arange(0, g.size, window)
    replays = {"p": flown.kp * (sp - g)}
    if flown.ki:                     # the change between window edges (I includes each sample)
        replays["i"] = np.diff(np.cumsum(flown.ki * (sp - g) / rate_hz)[edges])
    if flown.kd:
        replays["d"] = -flown.kd * np.r_[0.0, np.diff(filter_chain(flown.d_filter, g, rate_hz))] \
            * rate_hz
    if flown.kf:
        replays["f"] = flown.kf * np.r_[0.0, np.diff(sp)] * rate_hz
    out = {}
    for term, replay in replays.items():
        logged = terms.get(term)
        if logged is None:
            continue
        logged = np.asarray(logged, float)
        if term == "i":                       # its changes over the windows carry no drift
            compared = _compare(term, replay, np.diff(logged[edges]),
                                rounding=math.sqrt(2.0) * QUANTISATION_RMS)
        else:
            compared = _compare(term, replay[1:], logged[1:])
        if compared is not None:
            out[term] = compared
    return ControllerReplay(axis=axis, terms=out,
                            reasons=_reasons(axis, out, native, rate_hz, loop_hz))
