"""Noise spectra: gyro and D-term PSD over frequency and over throttle, and over quiet spans.

Welch's method (``scipy.signal.welch``, Hann segments of ``WELCH_SEGMENT_S``, half overlap) on
the flying part of a log; over throttle, the spectrogram's columns are averaged per throttle
class (``THROTTLE_BINS`` quantile classes of the throttle signal), as PIDtoolbox's throttle heat
map. On a stand recording the gyro noise is measured where the setpoints have held still for
``QUIET_AFTER_S`` (:func:`quiet_spans`, :func:`spans_psd`): a step's edge is broadband and would
read as noise.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.signal import spectrogram, welch

from quadtune.analysis import defaults as D

__all__ = ["Spectrum", "ThrottleSpectrum", "GyroNoise", "psd", "psd_over_throttle", "band_rms",
           "quiet_spans", "spans_psd", "gyro_noise"]


@dataclass(frozen=True, kw_only=True)
class Spectrum:
    """One-sided power spectral density.

    Attributes
    ----------
    name : str
        Signal (e.g. ``"gyro roll"``).
    f_hz : numpy.ndarray
        Frequencies [Hz].
    psd : numpy.ndarray
        PSD [unit^2/Hz] of the signal's unit.
    unit : str
    """

    name: str
    f_hz: np.ndarray
    psd: np.ndarray
    unit: str

    def rms(self, lo_hz: float = 0.0, hi_hz: float = np.inf) -> float:
        """RMS [unit] of the band ``lo_hz .. hi_hz``."""
        return band_rms(self.f_hz, self.psd, lo_hz, hi_hz)

    def to_dict(self) -> dict:
        """JSON-ready."""
        keep = self.f_hz <= D.SPECTRUM_MAX_HZ
        return {"name": self.name, "unit": f"{self.unit}^2/Hz", "f_hz": self.f_hz[keep].tolist(),
                "psd": self.psd[keep].tolist()}


@dataclass(frozen=True, kw_only=True)
class GyroNoise:
    """The gyro noise of a set of recordings, per axis: what the D term turns into torque noise.

    Attributes
    ----------
    spectra : tuple of Spectrum
        Roll, pitch, yaw rate noise PSD [(rad/s)^2/Hz] (or None for an axis never quiet).
    quiet_s : tuple of float
        Seconds of quiet data each axis' spectrum averages [s].
    source : str
        Where it was measured, for the reports.
    """

    spectra: tuple
    quiet_s: tuple
    source: str


@dataclass(frozen=True, kw_only=True)
class ThrottleSpectrum:
    """PSD per throttle class: ``psd[i]`` over ``f_hz`` for throttle in ``edges[i] .. edges[i+1]``."""

    name: str
    f_hz: np.ndarray
    edges: np.ndarray
    psd: np.ndarray
    unit: str

    def to_dict(self) -> dict:
        """JSON-ready."""
        keep = self.f_hz <= D.SPECTRUM_MAX_HZ
        return {"name": self.name, "unit": f"{self.unit}^2/Hz", "f_hz": self.f_hz[keep].tolist(),
                "throttle_edges": self.edges.tolist(), "psd": self.psd[:, keep].tolist()}


def band_rms(f_hz: np.ndarray, density: np.ndarray, lo_hz: float = 0.0,
             hi_hz: float = np.inf) -> float:
    """RMS of a PSD over ``lo_hz .. hi_hz`` (trapezoid rule)."""
    keep = (f_hz >= lo_hz) & (f_hz <= hi_hz)
    if keep.sum() < 2:
        return 0.0
    return float(np.sqrt(np.trapezoid(density[keep], f_hz[keep])))


def psd(x: np.ndarray, rate_hz: float, *, name: str = "", unit: str = "",
        segment_s: float = D.WELCH_SEGMENT_S) -> Spectrum:
    """Welch PSD of ``x`` sampled at ``rate_hz`` [Hz] (mean removed)."""
    x = np.asarray(x, float)
    x = x[np.isfinite(x)]
    nper = max(8, min(x.size, int(round(segment_s * rate_hz))))
    f, p = welch(x - x.mean(), fs=rate_hz, nperseg=nper)
    return Spectrum(name=name, f_hz=f, psd=p, unit=unit)


def psd_over_throttle(x: np.ndarray, throttle: np.ndarray, rate_hz: float, *, name: str = "",
                      unit: str = "", bins: int = D.THROTTLE_BINS,
                      segment_s: float = D.WELCH_SEGMENT_S) -> ThrottleSpectrum:
    """PSD of ``x`` per throttle class (quantile classes of ``throttle`` [0..1])."""
    x, throttle = np.asarray(x, float), np.asarray(throttle, float)
    nper = max(8, min(x.size, int(round(segment_s * rate_hz))))
    f, t, s = spectrogram(x - np.nanmean(x), fs=rate_hz, nperseg=nper, noverlap=nper // 2)
    centre = np.clip((t * rate_hz).astype(int), 0, throttle.size - 1)
    level = throttle[centre]
    edges = np.unique(np.quantile(throttle, np.linspace(0, 1, bins + 1)))
    rows = []
    for lo, hi in zip(edges[:-1], edges[1:]):
        pick = (level >= lo) & (level <= hi)
        rows.append(s[:, pick].mean(axis=1) if pick.any() else np.zeros(f.size))
    return ThrottleSpectrum(name=name, f_hz=f, edges=edges, psd=np.array(rows), unit=unit)


def quiet_spans(setpoints: np.ndarray, rate_hz: float,
                after_s: float = D.QUIET_AFTER_S) -> list:
    """The sample spans ``(start, stop)`` where no column of ``setpoints`` (N, k) has changed for
    at least ``after_s`` [s]: the loop has settled there, and what the gyro shows is noise."""
    sp = np.asarray(setpoints, float).reshape(len(setpoints), -1)
    n, wait = sp.shape[0], int(round(after_s * rate_hz))
    moved = np.flatnonzero(np.any(np.abs(np.diff(sp, axis=0)) > 0, axis=1)) + 1
    quiet = np.ones(n, bool)
    quiet[:min(wait, n)] = False     # the start too: the recording may begin mid-response
    for k in moved:
        quiet[k:k + wait] = False
    edges = np.flatnonzero(np.diff(np.r_[0, quiet.astype(np.int8), 0]))
    return [(int(a), int(b)) for a, b in zip(edges[::2], edges[1::2])]


def spans_psd(x: np.ndarray, rate_hz: float, spans, *, name: str = "", unit: str = "",
              segment_s: float = D.WELCH_SEGMENT_S) -> tuple:
    """Welch PSD of ``x`` over the ``spans`` at least one segment long, averaged by their
    length: ``(Spectrum or None, seconds used)``."""
    x = np.asarray(x, float)
    nper = max(8, int(round(segment_s * rate_hz)))
    total, used = None, 0
    for a, b in spans:
        seg = x[a:b]
        if seg.size < nper or not np.all(np.isfinite(seg)):
            continue
        f, p = welch(seg - seg.mean(), fs=rate_hz, nperseg=nper)
        total = p * seg.size if total is None else total + p * seg.size
        used += seg.size
    if total is None:
        return None, 0.0
    return Spectrum(name=name, f_hz=f, psd=total / used, unit=unit), used / rate_hz


_RATE_COLUMNS = ("p", "q", "r")


def gyro_noise(runs) -> GyroNoise | None:
    """The body-rate noise of stand recordings, per axis: Welch PSD of ``p, q, r`` over the
    spans where every setpoint has held still for :data:`~quadtune.analysis.defaults.QUIET_AFTER_S`
    (:func:`quiet_spans`), averaged over the recordings by their quiet time.

    On the paper's stand the rates are the model's, driven by the measured thrust (its noise is
    the load cells'); on a gimbal, the FC's gyro. The stand tune's D-noise limit reads them
    (:mod:`quadtune.tuning.d_noise`).

    Parameters
    ----------
    runs : sequence of StandRun
        :func:`quadtune.stand.run.stand_run` of each recording.

    Returns
    -------
    GyroNoise or None
        None when no recording holds ``p, q, r`` with a quiet span of one Welch segment.
    """
    sums, quiet, names, grid = [None] * 3, [0.0] * 3, [], None
    for run in runs:
        rec = run.recording
        if not all(rec.has(c) for c in _RATE_COLUMNS):
            continue
        rate_hz = 1.0 / float(np.median(np.diff(run.t)))
        spans = quiet_spans(run.setpoints, rate_hz)
        found = False
        for i, col in enumerate(_RATE_COLUMNS):
            spec, used = spans_psd(np.radians(rec.data[col].to_numpy(float)), rate_hz, spans)
            if spec is None or (grid is not None and not np.array_equal(grid, spec.f_hz)):
                continue    # nothing quiet, or another sample rate than the first recording's
            grid, found = spec.f_hz, True
            sums[i] = spec.psd * used + (0.0 if sums[i] is None else sums[i])
            quiet[i] += used
        if found:
            names.append(rec.path.name if rec.path else "recording")
    if not names:
        return None
    spectra = tuple(None if s is None else Spectrum(name=f"gyro {c}", f_hz=grid, psd=s / q,
                                                    unit="rad/s")
                    for s, q, c in zip(sums, quiet, _RATE_COLUMNS))
    return GyroNoise(spectra=spectra, quiet_s=tuple(quiet),
                     source=f"p, q, r of {', '.join(names)} where the setpoints held still")
