"""Noise spectra of a flight log: gyro and D-term PSD over frequency and over throttle.

Welch's method (``scipy.signal.welch``, Hann segments of ``WELCH_SEGMENT_S``, half overlap) on
the flying part; over throttle, the spectrogram's columns are averaged per throttle class
(``THROTTLE_BINS`` quantile classes of the throttle signal), as PIDtoolbox's throttle heat map.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.signal import spectrogram, welch

from quadtune.analysis import defaults as D

__all__ = ["Spectrum", "ThrottleSpectrum", "psd", "psd_over_throttle", "band_rms"]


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
