"""Low-pass stages of a flight controller: frequency response and delay.

Continuous-time forms (the loop runs at kHz, far above the stages' cutoffs): PT1
``1 / (1 + s / w)``, PT2 / PT3 two or three PT1 stages with the cutoff corrected as Betaflight
does (``filter.c``: ``w / sqrt(2^(1/n) - 1)``), biquad a Butterworth second-order low-pass
(``Q = 1/sqrt(2)``), notch a biquad band-stop ``(s^2 + w^2) / (s^2 + s w / Q + w^2)`` at its
centre frequency. A cutoff of 0 is a stage that is off.

Betaflight 4.2 (betaflight/betaflight ``src/main/common/filter.c``) gives a static notch by its
centre and lower cutoff, ``Q = f0 f1 / (f0^2 - f1^2)`` (``filterGetNotchQ``,
:func:`notch_q`); the dynamic and RPM notches take ``Q`` as the header's ``dyn_notch_q`` and
``gyro_rpm_notch_q`` over 100.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
from scipy.signal import lfilter

__all__ = ["stage_response", "chain_response", "phase_delay_s", "notch_q", "filter_chain"]


def notch_q(center_hz: float, cutoff_hz: float) -> float:
    """Quality factor of a notch given by its centre and lower cutoff [Hz] (Betaflight's
    ``filterGetNotchQ``): ``f0 f1 / (f0^2 - f1^2)``; needs ``0 < cutoff_hz < center_hz``."""
    if not 0 < cutoff_hz < center_hz:
        raise ValueError(f"a notch needs 0 < cutoff ({cutoff_hz}) < centre ({center_hz}) Hz")
    return center_hz * cutoff_hz / (center_hz ** 2 - cutoff_hz ** 2)


def stage_response(kind: str, cutoff_hz: float, f_hz, q: float = 1.0) -> np.ndarray:
    """Complex response of one stage at ``f_hz`` [Hz]; ``kind`` in pt1, pt2, pt3, biquad, notch
    (``cutoff_hz`` its centre, ``q`` its quality factor)."""
    f = np.asarray(f_hz, float)
    if not cutoff_hz or cutoff_hz <= 0:
        return np.ones_like(f, dtype=complex)
    s = 2j * math.pi * f
    w = 2 * math.pi * cutoff_hz
    if kind in ("pt2", "pt3"):
        order = 2 if kind == "pt2" else 3
        wc = w / math.sqrt(2 ** (1 / order) - 1)
        return (1 / (1 + s / wc)) ** order
    if kind == "biquad":
        return w * w / (s * s + math.sqrt(2) * w * s + w * w)
    if kind == "notch":
        return (s * s + w * w) / (s * s + s * w / q + w * w)
    return 1 / (1 + s / w)


def chain_response(stages: Sequence[tuple[str, float]], f_hz) -> np.ndarray:
    """Product of the stages' responses at ``f_hz``; ``stages`` are ``(kind, cutoff_hz)`` or,
    for a notch, ``("notch", center_hz, q)``."""
    out = np.ones_like(np.asarray(f_hz, float), dtype=complex)
    for stage in stages:
        out = out * stage_response(*stage[:2], f_hz, *stage[2:3])
    return out


def phase_delay_s(stages: Sequence[tuple[str, float]], f_hz: float) -> float:
    """Delay [s] of the chain at ``f_hz`` [Hz]: ``-phase / (2 pi f)``."""
    if f_hz <= 0:
        return 0.0
    h = chain_response(stages, np.array([f_hz]))[0]
    return float(-np.angle(h) / (2 * math.pi * f_hz))


def filter_chain(stages: Sequence[tuple[str, float]], x, rate_hz: float) -> np.ndarray:
    """``x`` sampled at ``rate_hz`` [Hz] through the low-pass stages in discrete time, as
    Betaflight runs them (``filter.c``): PT1 ``y += k (x - y)`` with
    ``k = dT / (dT + 1 / (2 pi fc))`` (PT2/PT3: two/three such stages at the corrected cutoff),
    biquad the bilinear Butterworth low-pass (``biquadFilterInitLPF``, ``Q = 1/sqrt(2)``);
    starting from the first sample (no start-up transient). Notches are not low-passes and are
    refused.

    Parameters
    ----------
    stages : sequence of (str, float)
        ``(kind, cutoff_hz)``; a cutoff of 0 is a stage that is off.
    x : array_like
    rate_hz : float
        Sample rate of ``x`` [Hz].
    """
    y = np.asarray(x, float)
    dt = 1.0 / rate_hz
    for kind, cutoff in ((s[0], s[1]) for s in stages):
        if not cutoff or cutoff <= 0:
            continue
        if kind == "notch":
            raise ValueError("filter_chain runs low-pass stages only")
        if kind == "biquad":
            w = 2 * math.pi * cutoff * dt
            alpha, cos_w = math.sin(w) / math.sqrt(2.0), math.cos(w)
            a0 = 1 + alpha
            b = np.array([(1 - cos_w) / 2, 1 - cos_w, (1 - cos_w) / 2]) / a0
            a = np.array([1.0, -2 * cos_w / a0, (1 - alpha) / a0])
            y = lfilter(b, a, y - y[0]) + y[0]
            continue
        order = {"pt2": 2, "pt3": 3}.get(kind, 1)
        fc = cutoff / math.sqrt(2 ** (1 / order) - 1) if order > 1 else cutoff
        k = dt / (dt + 1 / (2 * math.pi * fc))
        for _ in range(order):
            y = lfilter([k], [1.0, k - 1.0], y - y[0]) + y[0]
    return y
