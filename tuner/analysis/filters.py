"""Low-pass stages of a flight controller: frequency response and delay.

Continuous-time forms (the loop runs at kHz, far above the stages' cutoffs): PT1
``1 / (1 + s / w)``, PT2 / PT3 two or three PT1 stages with the cutoff corrected as Betaflight
does (``filter.c``: ``w / sqrt(2^(1/n) - 1)``), biquad a Butterworth second-order low-pass
(``Q = 1/sqrt(2)``). A cutoff of 0 is a stage that is off.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

__all__ = ["stage_response", "chain_response", "phase_delay_s"]


def stage_response(kind: str, cutoff_hz: float, f_hz) -> np.ndarray:
    """Complex response of one stage at ``f_hz`` [Hz]; ``kind`` in pt1, pt2, pt3, biquad."""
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
    return 1 / (1 + s / w)


def chain_response(stages: Sequence[tuple[str, float]], f_hz) -> np.ndarray:
    """Product of the stages' responses at ``f_hz``; ``stages`` are ``(kind, cutoff_hz)``."""
    out = np.ones_like(np.asarray(f_hz, float), dtype=complex)
    for kind, cutoff in stages:
        out = out * stage_response(kind, cutoff, f_hz)
    return out


def phase_delay_s(stages: Sequence[tuple[str, float]], f_hz: float) -> float:
    """Delay [s] of the chain at ``f_hz`` [Hz]: ``-phase / (2 pi f)``."""
    if f_hz <= 0:
        return 0.0
    h = chain_response(stages, np.array([f_hz]))[0]
    return float(-np.angle(h) / (2 * math.pi * f_hz))
