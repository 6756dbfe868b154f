"""Measured step response of the rate loop: Wiener deconvolution of setpoint -> gyro.

As PID-Analyzer (Plasmatree) and PIDtoolbox do: the flying part is cut into windows of
``STEP_WINDOW_S`` (Hann-tapered, overlapping by ``STEP_OVERLAP``); in each, the impulse response
is ``h = ifft(Y conj(X) / (|X|^2 + n))`` with ``X``, ``Y`` the spectra of setpoint and gyro and
``n`` a regulariser (``STEP_NOISE`` times the window's peak ``|X|^2`` below ``STEP_CUTOFF_HZ``,
prohibitive above, so the estimate is the response to a setpoint low-passed at the cutoff); the
step response is the running sum of ``h``. Windows where the setpoint moves by less than
``STEP_MIN_SETPOINT_SPAN`` are skipped. The result is the mean over windows and its standard
deviation (the spread), with rise time, overshoot and settling time (:func:`step_metrics`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from quadtune.analysis import defaults as D

__all__ = ["StepMetrics", "StepResponse", "step_metrics", "measured_step_response"]


@dataclass(frozen=True, kw_only=True)
class StepMetrics:
    """Rise time (10 -> 90 % of the final value) [s], overshoot [% of the final value], settling
    time (into +-``SETTLE_BAND`` for good) [s] and the final value [1] of a unit step response;
    NaN when not reached."""

    rise_s: float
    overshoot_percent: float
    settling_s: float
    final: float

    def to_dict(self) -> dict:
        """JSON-ready (NaN as None)."""
        return {k: _json(v) for k, v in (("rise_s", self.rise_s),
                                         ("overshoot_percent", self.overshoot_percent),
                                         ("settling_s", self.settling_s), ("final", self.final))}


def step_metrics(t: np.ndarray, y: np.ndarray, *, final: float | None = None) -> StepMetrics:
    """Metrics of a step response ``y`` [1] over ``t`` [s] (step at ``t = 0``).

    ``final`` defaults to the mean of ``y`` after ``FINAL_FROM_S``.
    """
    t, y = np.asarray(t, float), np.asarray(y, float)
    if final is None:
        tail = y[t >= D.FINAL_FROM_S]
        final = float(tail.mean()) if tail.size else float(y[-1])
    if not (math.isfinite(final) and final > 0):
        return StepMetrics(rise_s=math.nan, overshoot_percent=math.nan, settling_s=math.nan,
                           final=float(final))

    def first(level):
        k = np.flatnonzero(y >= level * final)
        return float(t[k[0]]) if k.size else math.nan

    rise = first(0.9) - first(0.1)
    overshoot = max(0.0, 100.0 * (float(y.max()) / final - 1.0))
    outside = np.flatnonzero(np.abs(y - final) > D.SETTLE_BAND * final)
    if outside.size == 0:
        settle = 0.0
    elif outside[-1] + 1 < t.size:
        settle = float(t[outside[-1] + 1])
    else:
        settle = math.nan
    return StepMetrics(rise_s=rise, overshoot_percent=overshoot, settling_s=settle, final=final)


@dataclass(frozen=True, kw_only=True)
class StepResponse:
    """Measured (or predicted) step response of one axis.

    Attributes
    ----------
    axis : str
    t : numpy.ndarray
        Time after the step [s].
    mean : numpy.ndarray
        Mean step response over the windows [1] (gyro per setpoint).
    spread : numpy.ndarray
        Standard deviation over the windows [1] (zeros for a prediction).
    windows : int
        Windows used.
    metrics : StepMetrics
        Of :attr:`mean`.
    """

    axis: str
    t: np.ndarray
    mean: np.ndarray
    spread: np.ndarray
    windows: int
    metrics: StepMetrics

    def to_dict(self, every: int = 1) -> dict:
        """JSON-ready (every ``every``-th sample of the curves)."""
        return {"axis": self.axis, "windows": self.windows, "metrics": self.metrics.to_dict(),
                "t_s": self.t[::every].tolist(), "mean": self.mean[::every].tolist(),
                "spread": self.spread[::every].tolist()}


def measured_step_response(setpoint: np.ndarray, gyro: np.ndarray, rate_hz: float, *,
                           axis: str = "", window_s: float = D.STEP_WINDOW_S,
                           length_s: float = D.STEP_LENGTH_S,
                           cutoff_hz: float = D.STEP_CUTOFF_HZ) -> StepResponse | None:
    """Step response setpoint -> gyro by Wiener deconvolution over windows.

    Parameters
    ----------
    setpoint, gyro : numpy.ndarray
        Rate setpoint and gyro [deg/s], uniformly sampled at ``rate_hz`` (the flying part).
    rate_hz : float
        Sample rate [Hz].
    axis : str
        Name stored with the result.
    window_s, length_s : float
        Window and response length [s].
    cutoff_hz : float
        Regularisation cutoff [Hz].

    Returns
    -------
    StepResponse or None
        None when fewer than ``STEP_MIN_WINDOWS`` windows have setpoint movement.
    """
    x_all, y_all = np.asarray(setpoint, float), np.asarray(gyro, float)
    n = int(round(window_s * rate_hz))
    m = int(round(length_s * rate_hz))
    hop = max(1, int(round(n * (1 - D.STEP_OVERLAP))))
    if n < 8 or m >= n or x_all.size < n:
        return None
    taper = np.hanning(n)
    nfft = 2 * n
    freq = np.fft.rfftfreq(nfft, 1.0 / rate_hz)
    steps = []
    for k0 in range(0, x_all.size - n + 1, hop):
        x, y = x_all[k0:k0 + n], y_all[k0:k0 + n]
        if not (np.all(np.isfinite(x)) and np.all(np.isfinite(y))):
            continue
        if float(np.ptp(x)) < D.STEP_MIN_SETPOINT_SPAN:
            continue
        xs = np.fft.rfft((x - x.mean()) * taper, nfft)
        ys = np.fft.rfft((y - y.mean()) * taper, nfft)
        power = np.abs(xs) ** 2
        reg = np.where(freq <= cutoff_hz, D.STEP_NOISE * float(power.max()), 1e12 * float(power.max()))
        impulse = np.fft.irfft(ys * np.conj(xs) / (power + reg), nfft)[:m]
        steps.append(np.cumsum(impulse))
    if len(steps) < D.STEP_MIN_WINDOWS:
        return None
    arr = np.array(steps)
    t = np.arange(m) / rate_hz
    mean = arr.mean(axis=0)
    return StepResponse(axis=axis, t=t, mean=mean, spread=arr.std(axis=0), windows=len(steps),
                        metrics=step_metrics(t, mean))


def _json(value: float):
    return value if math.isfinite(value) else None
