"""Measured step response of the rate loop: Wiener deconvolution of setpoint -> gyro.

As PID-Analyzer (Plasmatree, ``Trace.stack_response`` / ``wiener_deconvolution``) and PIDtoolbox
(``PTstepcalc.m``) do, the flying part is cut into Hann-tapered windows of ``STEP_WINDOW_S``
(overlapping by ``STEP_OVERLAP``), the impulse response is found per frequency from the setpoint
and gyro spectra ``X``, ``Y`` and the step response is its running sum. Where those tools bias the
result, this estimator differs:

* **Causal band limit.** The estimate is ``L(f) H(f)``, ``L`` a critically damped PT2 low-pass
  with -3 dB at ``STEP_CUTOFF_HZ`` (Betaflight's PT2: two PT1 stages at ``cutoff / sqrt(2^(1/2) -
  1)``, :func:`band_limit_coefficients`): the result is the loop's response to a setpoint step
  smoothed by that PT2, and a model's step is compared by running it through the same filter. A
  real (zero-phase) cut, as a regulariser switched on above the cutoff, makes a kernel symmetric
  about ``t = 0`` whose negative-time half a running sum from 0 never sees: a perfect loop then
  reads a final value near 0.5. A PT1 would leave ``|L|`` at 0.14 at 180 Hz, where the setpoint
  has no power left and the estimate cannot follow it.
* **Prewhitened windows.** Both signals are first-differenced before the taper (the loop's
  response is unchanged by it): a pilot's setpoint (snaps and holds) has a spectrum falling as
  ``1/f^2``, and the taper's leakage would then average ``H`` towards its values at the lowest
  frequencies (a 4 % low final value for a 20 ms lag with 1 s windows). Differencing also removes
  constant offsets (gyro bias), so no mean is subtracted and the DC gain stays in the data.
* **Regulariser = the measured noise (Wiener with a unit prior).** Per frequency: the pooled
  least-squares response ``H_ls = sum Y conj(X) / sum |X|^2`` over the windows, the noise power
  ``S_n`` as the mean residual ``|Y - H_ls X|^2`` per window (smoothed over
  ``STEP_NOISE_SMOOTH_HZ``), the variance ``S_n / sum |X|^2`` of ``H_ls`` and the
  minimum-mean-square shrink ``share = P / (P + var)``, ``P = STEP_PRIOR_GAIN ** 2`` (a rate loop's
  ``|H|`` is about 1 in its band). ``share`` is near 1 where the setpoint excites the loop and falls
  to 0 only where the data say nothing; no constant floor dominates at low frequency.
* **Windows weighted by excitation.** A window is used when its setpoint spans at least
  ``STEP_MIN_SETPOINT_SPAN`` and all its samples are finite. In the pooled sums each window counts,
  per frequency, by its setpoint power ``|X|^2`` there (a window of long zero holds counts little,
  noise on the setpoint matters least where the setpoint is largest).
* **Lead kept.** The impulse response at negative lags down to ``-STEP_LEAD_S`` (a gyro moving
  before the logged setpoint, e.g. a setpoint logged behind the loop's input) is added at ``t =
  0`` and reported as :attr:`StepResponse.before_step`; PID-Analyzer drops it, and the final value
  with it.

The step response is **not normalised**: :attr:`StepResponse.mean` is gyro per unit setpoint and
``metrics.final`` the steady-state gain (rise, overshoot and settling are relative to it). The
spread is the standard deviation of the windows' own responses (each window deconvolved alone
with the same regulariser) about the mean, weighted by each window's in-band setpoint energy
``sum |L X|^2``. None is returned when fewer than ``STEP_MIN_WINDOWS`` windows qualify or when
the data share at low frequency (mean ``share`` up to ``STEP_GAIN_BAND_HZ``) is below
``STEP_MIN_DATA_SHARE``: the log does not set the gain.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.ndimage import gaussian_filter1d

from quadtune.analysis import defaults as D

__all__ = ["StepMetrics", "StepResponse", "StepDifference", "StepTimes", "step_metrics",
           "step_times", "measured_step_response", "step_difference", "band_limit_coefficients",
           "band_limit_response"]


@dataclass(frozen=True, kw_only=True)
class StepMetrics:
    """Rise, overshoot and settling of a step response, relative to its final value: the one
    definition of the three (the stand's tuning checks and a log's measured step use it).

    Attributes
    ----------
    rise_time_s : float
        10 -> 90 % of the final value [s]; NaN when not reached.
    overshoot_pct : float
        Peak above the final value [% of the final value]; 0 without one.
    settling_time_s : float
        Time after which the response stays within ``settle_band`` of the final value [s]
        (0 when it never leaves it, NaN when it is outside at the last sample).
    final : float
        The final value the metrics are relative to [1] (the steady-state gain of a
        measured step; 1 for a response normalised by its step).
    """

    rise_time_s: float
    overshoot_pct: float
    settling_time_s: float
    final: float

    def to_dict(self) -> dict:
        """By field name, JSON-ready (NaN as None)."""
        return {"rise_time_s": _json(self.rise_time_s), "overshoot_pct": _json(self.overshoot_pct),
                "settling_time_s": _json(self.settling_time_s), "final": _json(self.final)}


def step_metrics(t: np.ndarray, y: np.ndarray, *, settle_band: float,
                 final: float | None = None) -> StepMetrics:
    """Rise time (10 -> 90 %), overshoot and settling time of a step response ``y`` over ``t``
    [s] (step at ``t[0]``), relative to its final value.

    Parameters
    ----------
    t : numpy.ndarray
        Time after the step [s].
    y : numpy.ndarray
        Response per unit step [1].
    final : float, optional
        Final value [1]; defaults to the mean of ``y`` after ``FINAL_FROM_S`` (a measured step;
        pass ``final=1.0`` for a response already divided by its step).
    settle_band : float
        Half-width of the settling band, a fraction of the final value: name it at the call
        (the stand's checks: :data:`quadtune.tuning.defaults.SETTLE_BAND`, 2 %; a log's
        measured step: :data:`quadtune.analysis.defaults.SETTLE_BAND`, 5 %, the default).

    Returns
    -------
    StepMetrics
        NaN rise, overshoot and settling when the final value is not above ``STEP_MIN_FINAL``
        (no step to measure them on).
    """
    t, y = np.asarray(t, float), np.asarray(y, float)
    if final is None:
        tail = y[t >= D.FINAL_FROM_S]
        final = float(tail.mean()) if tail.size else float(y[-1])
    if not (math.isfinite(final) and final > D.STEP_MIN_FINAL):
        return StepMetrics(rise_time_s=math.nan, overshoot_pct=math.nan,
                           settling_time_s=math.nan, final=float(final))

    def first(level):
        k = np.flatnonzero(y >= level * final)
        return float(t[k[0]]) if k.size else math.nan

    rise = first(0.9) - first(0.1)
    overshoot = max(0.0, 100.0 * (float(y.max()) / final - 1.0))
    outside = np.flatnonzero(np.abs(y - final) > settle_band * final)
    if outside.size == 0:
        settle = 0.0
    elif outside[-1] + 1 < t.size:
        settle = float(t[outside[-1] + 1])
    else:
        settle = math.nan
    return StepMetrics(rise_time_s=rise, overshoot_pct=overshoot, settling_time_s=settle,
                       final=final)


@dataclass(frozen=True, kw_only=True)
class StepResponse:
    """Measured (or predicted) step response of one axis.

    Attributes
    ----------
    axis : str
    t : numpy.ndarray
        Time after the step [s].
    mean : numpy.ndarray
        Step response [1] (gyro per unit setpoint, not normalised), band-limited by the PT2 of
        :func:`band_limit_coefficients` at the estimator's cutoff (see the module docstring).
    spread : numpy.ndarray
        Weighted standard deviation of the windows' responses about :attr:`mean` [1].
    windows : int
        Windows used.
    metrics : StepMetrics
        Of :attr:`mean`; ``final`` is the steady-state gain.
    data_share : float
        Mean minimum-mean-square shrink of the estimate up to ``STEP_GAIN_BAND_HZ`` [1]: 1 when
        the log alone sets the low-frequency response, 0 when it says nothing (NaN if unknown).
    before_step : float
        Step response accumulated at negative lags (``-STEP_LEAD_S`` .. 0) [1], included in
        :attr:`mean`: the gyro moving before the logged setpoint; about 0 for a causal log.
    """

    axis: str
    t: np.ndarray
    mean: np.ndarray
    spread: np.ndarray
    windows: int
    metrics: StepMetrics
    data_share: float = math.nan
    before_step: float = 0.0

    def to_dict(self, every: int = 1) -> dict:
        """JSON-ready (every ``every``-th sample of the curves)."""
        return {"axis": self.axis, "windows": self.windows,
                "metrics": self.metrics.to_dict(),
                "data_share": _json(self.data_share), "before_step": _json(self.before_step),
                "t_s": self.t[::every].tolist(), "mean": self.mean[::every].tolist(),
                "spread": self.spread[::every].tolist()}


def band_limit_coefficients(cutoff_hz: float, rate_hz: float) -> tuple[np.ndarray, np.ndarray]:
    """``(b, a)`` in ``z^-1`` of the estimator's band limit: Betaflight's PT2, two PT1 stages
    ``y += k (x - y)``, ``k = ts / (ts + 1 / (2 pi fc))``, ``fc = cutoff / sqrt(2^(1/2) - 1)`` so
    that the pair is -3 dB at ``cutoff_hz`` (betaflight/betaflight ``src/main/common/filter.c``
    ``pt2FilterGain`` / ``pt2FilterApply``, commit e74b5e9).

    Parameters
    ----------
    cutoff_hz : float
        -3 dB frequency [Hz].
    rate_hz : float
        Sample rate [Hz].

    Returns
    -------
    tuple of numpy.ndarray
        Numerator and denominator for :func:`scipy.signal.lfilter`.
    """
    ts = 1.0 / rate_hz
    fc = cutoff_hz / math.sqrt(2.0 ** 0.5 - 1.0)
    k = ts / (ts + 1.0 / (2.0 * math.pi * fc))
    return np.array([k * k]), np.convolve([1.0, k - 1.0], [1.0, k - 1.0])


def band_limit_response(f_hz: np.ndarray, cutoff_hz: float, rate_hz: float) -> np.ndarray:
    """Frequency response [1] of :func:`band_limit_coefficients` at ``f_hz`` [Hz].

    Parameters
    ----------
    f_hz : numpy.ndarray
        Frequencies [Hz].
    cutoff_hz : float
        -3 dB frequency [Hz].
    rate_hz : float
        Sample rate [Hz].

    Returns
    -------
    numpy.ndarray
        Complex response.
    """
    num, den = band_limit_coefficients(cutoff_hz, rate_hz)
    zi = np.exp(-2j * math.pi * np.asarray(f_hz, float) / rate_hz)
    return np.polyval(num[::-1], zi) / np.polyval(den[::-1], zi)


@dataclass(frozen=True, kw_only=True)
class StepTimes:
    """When a step response reaches half and 90 % of its final value, and its peak.

    Attributes
    ----------
    t50_s, t90_s : float
        First crossing of 50 % and 90 % of the final value, interpolated between samples [s]
        (NaN when not reached).
    peak : float
        Largest value over the final value [1].
    """

    t50_s: float
    t90_s: float
    peak: float

    def to_dict(self) -> dict:
        """By field name, JSON-ready (NaN as None)."""
        return {"t50_s": _json(self.t50_s), "t90_s": _json(self.t90_s), "peak": _json(self.peak)}


def step_times(t: np.ndarray, y: np.ndarray, final: float | None = None) -> StepTimes:
    """:class:`StepTimes` of ``y`` over ``t`` [s], relative to ``final`` (default: as
    :func:`step_metrics`, the mean after ``FINAL_FROM_S``); NaN when the final value is not
    above ``STEP_MIN_FINAL``."""
    t, y = np.asarray(t, float), np.asarray(y, float)
    if final is None:
        tail = y[t >= D.FINAL_FROM_S]
        final = float(tail.mean()) if tail.size else float(y[-1])
    if not (math.isfinite(final) and final > D.STEP_MIN_FINAL):
        return StepTimes(t50_s=math.nan, t90_s=math.nan, peak=math.nan)

    def crossing(level):
        k = np.flatnonzero(y >= level * final)
        if not k.size:
            return math.nan
        j = int(k[0])
        if j == 0:
            return float(t[0])
        return float(t[j - 1] + (level * final - y[j - 1]) / (y[j] - y[j - 1]) * (t[j] - t[j - 1]))

    return StepTimes(t50_s=crossing(0.5), t90_s=crossing(0.9), peak=float(y.max() / final))


@dataclass(frozen=True, kw_only=True)
class StepDifference:
    """How a predicted step response departs from a measured one over a horizon.

    Attributes
    ----------
    rms_error : float
        RMS of predicted minus measured mean [1].
    rms_spread : float
        RMS of the measured spread over the same samples [1].
    inside_share : float
        Share of the samples where the prediction lies within measured +-1 sd.
    """

    rms_error: float
    rms_spread: float
    inside_share: float

    @property
    def within_spread(self) -> bool:
        """``rms_error <= rms_spread``: the prediction stays within the measurement's spread."""
        return self.rms_error <= self.rms_spread


def step_difference(measured: StepResponse, predicted: StepResponse,
                    horizon_s: float = math.inf) -> StepDifference:
    """Compare ``predicted`` with ``measured`` (same time grid) up to ``horizon_s`` [s].

    Parameters
    ----------
    measured, predicted : StepResponse
    horizon_s : float
        Last time compared [s] (default: the shorter of the two).

    Returns
    -------
    StepDifference
    """
    n = min(measured.mean.size, predicted.mean.size)
    keep = measured.t[:n] <= horizon_s + 1e-12
    err = predicted.mean[:n][keep] - measured.mean[:n][keep]
    spread = measured.spread[:n][keep]
    return StepDifference(rms_error=float(np.sqrt(np.mean(err ** 2))),
                          rms_spread=float(np.sqrt(np.mean(spread ** 2))),
                          inside_share=float(np.mean(np.abs(err) <= spread)))


def measured_step_response(setpoint: np.ndarray, gyro: np.ndarray, rate_hz: float, *,
                           axis: str = "", window_s: float = D.STEP_WINDOW_S,
                           length_s: float = D.STEP_LENGTH_S,
                           cutoff_hz: float = D.STEP_CUTOFF_HZ) -> StepResponse | None:
    """Step response setpoint -> gyro by Wiener deconvolution over windows (module docstring).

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
        -3 dB frequency of the PT2 band limit [Hz].

    Returns
    -------
    StepResponse or None
        None when fewer than ``STEP_MIN_WINDOWS`` windows have setpoint movement or the log does
        not set the low-frequency gain (``data_share < STEP_MIN_DATA_SHARE``).
    """
    x_all, y_all = np.asarray(setpoint, float), np.asarray(gyro, float)
    if not (math.isfinite(rate_hz) and rate_hz > 0 and cutoff_hz > 0):
        return None
    n = int(round(window_s * rate_hz))
    m = int(round(length_s * rate_hz))
    if n < 8 or m >= n or x_all.size < n or y_all.size != x_all.size:
        return None
    starts = _usable_windows(x_all, y_all, n, max(1, int(round(n * (1 - D.STEP_OVERLAP)))))
    if starts.size < D.STEP_MIN_WINDOWS:
        return None
    nfft = 2 * n                                  # room for the response without wrap-around
    taper = np.hanning(n - 1)                     # over the n - 1 differences of a window
    idx = starts[:, None] + np.arange(n)
    xs = np.fft.rfft(np.diff(x_all[idx], axis=1) * taper, nfft, axis=1)
    ys = np.fft.rfft(np.diff(y_all[idx], axis=1) * taper, nfft, axis=1)
    f = np.fft.rfftfreq(nfft, 1.0 / rate_hz)
    band = band_limit_response(f, cutoff_hz, rate_hz)
    pxx = np.abs(xs) ** 2
    sxx = pxx.sum(axis=0)
    floor = D.STEP_POWER_FLOOR * float(sxx.max())
    h_ls = np.sum(ys * np.conj(xs), axis=0) / (sxx + floor)
    noise = np.sum(np.abs(ys - h_ls * xs) ** 2, axis=0) / (starts.size - 1)
    noise = gaussian_filter1d(noise, D.STEP_NOISE_SMOOTH_HZ / f[1], mode="nearest")
    prior = D.STEP_PRIOR_GAIN ** 2
    var = noise / (sxx + floor)
    share = prior / (prior + var)
    gain_band = f <= D.STEP_GAIN_BAND_HZ
    data_share = float(np.mean(share[gain_band]))
    if not data_share >= D.STEP_MIN_DATA_SHARE:
        return None
    lead = int(round(D.STEP_LEAD_S * rate_hz))
    impulse = np.fft.irfft(band * h_ls * share, nfft)
    mean = _step(impulse, m, lead)
    own = band * ys * np.conj(xs) / (pxx + noise / prior + floor)
    steps = _step(np.fft.irfft(own, nfft, axis=1), m, lead)
    w = np.sum(pxx * np.abs(band) ** 2, axis=1)
    spread = np.sqrt((w @ (steps - mean) ** 2) / w.sum())
    t = np.arange(m) / rate_hz
    before = float(np.sum(impulse[-lead:])) if lead else 0.0
    return StepResponse(axis=axis, t=t, mean=mean, spread=spread, windows=int(starts.size),
                        metrics=step_metrics(t, mean, settle_band=D.SETTLE_BAND),
                        data_share=data_share,
                        before_step=before)


def _step(impulse: np.ndarray, m: int, lead: int) -> np.ndarray:
    """Running sum of ``impulse`` (last axis, circular) over ``0 .. m - 1``, the ``lead`` samples
    before 0 (the gyro moving before the logged setpoint) added to the first."""
    out = np.cumsum(impulse[..., :m], axis=-1)
    if lead:
        out = out + np.sum(impulse[..., -lead:], axis=-1, keepdims=True)
    return out


def _usable_windows(x: np.ndarray, y: np.ndarray, n: int, hop: int) -> np.ndarray:
    """Start indices of the windows of ``n`` samples that are finite and whose setpoint spans
    at least ``STEP_MIN_SETPOINT_SPAN``."""
    bad = np.cumsum(np.r_[0, ~(np.isfinite(x) & np.isfinite(y))])
    out = []
    for k0 in range(0, x.size - n + 1, hop):
        if bad[k0 + n] - bad[k0]:
            continue
        if float(np.ptp(x[k0:k0 + n])) >= D.STEP_MIN_SETPOINT_SPAN:
            out.append(k0)
    return np.asarray(out, dtype=int)


def _json(value: float):
    return value if math.isfinite(value) else None
