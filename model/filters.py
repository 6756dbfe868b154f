"""The flight controller's gyro and D-term filters as discrete sections of the model's loop.

A filter chain is a tuple of stages ``(kind, cutoff_hz)`` (``("notch", center_hz, q)`` for a
notch); each stage becomes first- or second-order sections ``(b, a)`` in ``z^-1`` at the model's
period ``dt``, run in the controller state (transposed direct form II, one state per order):

* ``"pt1"``: ``y += k (x - y)`` with ``k = dt / (dt + 1 / (2 pi f_c))``, the first-order
  low-pass of Betaflight (``pt1FilterGain``, ``src/main/common/filter.c``, 4.2 .. 2025.12), PX4
  (``AlphaFilter::setCutoffFreq``, ``src/lib/mathlib/math/filter/AlphaFilter.hpp``, v1.14) and
  ArduPilot (``calc_lowpass_alpha_dt``, ``libraries/Filter/LowPassFilter.cpp``, 4.x): the same
  gain. Its low-frequency delay is exactly ``1 / (2 pi f_c)`` at any ``dt``.
* ``"pt2"``, ``"pt3"``: two or three PT1 at the cutoff raised by ``1 / sqrt(2^(1/n) - 1)``
  (Betaflight ``pt2FilterGain``/``pt3FilterGain``).
* ``"biquad"`` (``"butterworth2"`` is the same): the second-order Butterworth low-pass by the
  bilinear transform prewarped at the cutoff, ``K = tan(pi f_c dt)``, ``b0 = K^2 / c``,
  ``a1 = 2 (K^2 - 1) / c``, ``a2 = (1 - sqrt(2) K + K^2) / c``, ``c = 1 + sqrt(2) K + K^2``: PX4's
  and ArduPilot's ``LowPassFilter2p`` (``src/lib/mathlib/math/filter/LowPassFilter2p.cpp``;
  ``libraries/Filter/LowPassFilter2p.cpp``) and Betaflight's ``biquadFilterInitLPF`` (the audio
  cookbook's low-pass with ``Q = 1/sqrt(2)``, algebraically the same filter).
* ``"notch"``: a notch far above the crossover only delays it: ``H = (s^2 + w0^2) / (s^2 + s w0 / Q
  + w0^2)`` has the phase ``-w / (Q w0)`` for ``w << w0``, that of a PT1 at ``Q f0``; the model
  runs it as that PT1 (Betaflight's dynamic notch at its lowest centre, PX4's static notches).

The firmware runs its gyro filters at the gyro rate (1-8 kHz), the model at its loop rate. A
second-order stage the model's rate cannot hold (cutoff above ``MAX_CUTOFF_FRACTION`` of the
model's sample rate) runs as the PT1 with the same low-frequency delay (biquad ``sqrt(2) / w_c``, PT-n
``n / w_n``): at a crossover far below the cutoff the two differ by a fraction of a degree
(tests/test_filters.py measures it against the firmwares' formulas at their own rates).
"""

from __future__ import annotations

import math

import numpy as np

from .errors import InputError

__all__ = ["STAGE_KINDS", "MAX_CUTOFF_FRACTION", "check_chain", "sections", "chain_sections",
           "n_section_states", "sections_response", "apply_sections", "phase_at"]

STAGE_KINDS = ("pt1", "pt2", "pt3", "biquad", "butterworth2", "notch")
"""Stage kinds of a filter chain."""

MAX_CUTOFF_FRACTION = 0.1
"""Largest cutoff [share of the model's sample rate] a second-order stage runs at in its own form:
above it the bilinear transform at the model's rate bends the low-frequency phase (a 100 Hz
biquad at 500 Hz lags 2.1 deg at 3 Hz where the firmware's at 8 kHz lags 2.4), and the
equal-delay PT1 (2.4 deg) stands in."""


def check_chain(chain, field: str) -> tuple:
    """``chain`` as a tuple of stages ``(kind, cutoff_hz[, q])`` with float numbers; InputError
    naming ``field`` otherwise. Stages with a cutoff of 0 are off and dropped."""
    out = []
    for k, stage in enumerate(tuple(chain or ())):
        if not isinstance(stage, (tuple, list)) or len(stage) not in (2, 3):
            raise InputError(f"expected (kind, cutoff_hz[, q]), got {stage!r}", field=f"{field}[{k}]")
        kind, cutoff = stage[0], stage[1]
        if kind not in STAGE_KINDS:
            raise InputError(f"expected one of {STAGE_KINDS}, got {kind!r}", field=f"{field}[{k}]")
        if (isinstance(cutoff, bool) or not isinstance(cutoff, (int, float))
                or not math.isfinite(cutoff) or cutoff < 0):
            raise InputError(f"expected a cutoff >= 0 Hz, got {cutoff!r}", field=f"{field}[{k}]")
        q = float(stage[2]) if len(stage) == 3 else None
        if kind == "notch" and not (q and q > 0):
            raise InputError(f"a notch needs a quality factor > 0, got {stage!r}",
                             field=f"{field}[{k}]")
        if cutoff > 0:
            out.append((kind, float(cutoff)) + ((q,) if kind == "notch" else ()))
    return tuple(out)


def _pt1(cutoff_hz: float, dt: float):
    k = dt / (dt + 1.0 / (2 * math.pi * cutoff_hz))
    return (k, 0.0), (1.0, k - 1.0)


def sections(stage, dt: float) -> list:
    """First- and second-order sections ``((b0, b1[, b2]), (1, a1[, a2]))`` of one stage at the
    model period ``dt`` [s] (see the module docstring)."""
    kind, cutoff = stage[0], float(stage[1])
    if cutoff <= 0:
        return []
    if kind == "notch":
        return [_pt1(float(stage[2]) * cutoff, dt)]
    order = {"pt2": 2, "pt3": 3}.get(kind, 1)
    if kind in ("biquad", "butterworth2"):
        if cutoff * dt > MAX_CUTOFF_FRACTION:
            return [_pt1(cutoff / math.sqrt(2.0), dt)]   # delay sqrt(2) / w_c
        kk = math.tan(math.pi * cutoff * dt)
        c = 1.0 + math.sqrt(2.0) * kk + kk * kk
        b0 = kk * kk / c
        return [((b0, 2 * b0, b0), (1.0, 2 * (kk * kk - 1) / c, (1 - math.sqrt(2.0) * kk + kk * kk) / c))]
    f_n = cutoff / math.sqrt(2 ** (1 / order) - 1) if order > 1 else cutoff
    if order > 1 and f_n * dt > MAX_CUTOFF_FRACTION:
        return [_pt1(f_n / order, dt)]                  # delay n / w_n
    return [_pt1(f_n, dt)] * order


def chain_sections(chain, dt: float) -> tuple:
    """The sections of every stage of ``chain``, in order."""
    return tuple(s for stage in check_chain(chain, "filters") for s in sections(stage, dt))


def n_section_states(secs) -> int:
    """Controller states the sections take (their orders)."""
    return sum(len(a) - 1 for _, a in secs)


def sections_response(secs, z) -> np.ndarray:
    """The product of the sections' responses at the points ``z`` (complex array)."""
    z = np.asarray(z, complex)
    out = np.ones_like(z)
    for b, a in secs:
        zi = 1 / z
        out = out * (np.polyval(b[::-1], zi) / np.polyval(a[::-1], zi))
    return out


def phase_at(chain, f_hz: float, dt: float) -> float:
    """Phase [deg] of ``chain`` as the model runs it at ``dt`` [s], at ``f_hz`` [Hz] (negative:
    a lag)."""
    h = sections_response(chain_sections(chain, dt), np.exp(2j * math.pi * f_hz * dt))
    return float(np.degrees(np.angle(h)))


def apply_sections(secs, state, x):
    """One sample through the sections (symbolic, element-wise on vectors).

    Parameters
    ----------
    secs : tuple
        :func:`chain_sections`.
    state : list of casadi expressions
        The sections' states, :func:`n_section_states` of them, in order.
    x : casadi expression
        The input sample.

    Returns
    -------
    y, next_state
        The output and the states after the sample.
    """
    nxt, k = [], 0
    for b, a in secs:
        if len(a) == 2:      # y = b0 x + s1; s1 <- b1 x - a1 y
            y = b[0] * x + state[k]
            nxt.append(b[1] * x - a[1] * y)
            k += 1
        else:                # y = b0 x + s1; s1 <- b1 x - a1 y + s2; s2 <- b2 x - a2 y
            y = b[0] * x + state[k]
            nxt += [b[1] * x - a[1] * y + state[k + 1], b[2] * x - a[2] * y]
            k += 2
        x = y
    return x, nxt
