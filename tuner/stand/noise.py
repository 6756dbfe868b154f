"""The stand's thrust noise: how much the load cells' noise moves each measured thrust.

On the paper's stand each motor's thrust is the sum of two load cells read by a 16-bit ADC; each
reading carries its cell's noise and the ADC's rounding. That noise is the data's randomness: it
enters the measured thrust before the TEMA filter, and the modelled angles integrate it. Its
standard deviation per motor and FC period is what the covariance of a fit scales with
(:mod:`quadtune.identify.information`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from quadtune.model import InputError

from quadtune.data.columns import GRAMS_FORCE_TO_N
from quadtune.data.defaults import DEFAULT_CELLS, G_PER_BIT
from quadtune.data.recording import Recording
from quadtune.stand.defaults import EMULATOR_NOISE_COUNTS, QUANTISATION_VARIANCE_COUNTS2

__all__ = ["StandNoise", "noise_from_counts", "stand_noise", "DEFAULT_NOISE"]


@dataclass(frozen=True, kw_only=True)
class StandNoise:
    """White noise of each motor's measured thrust, per FC period.

    Attributes
    ----------
    sd_n : float
        Standard deviation [N] of one motor's measured thrust (before any filter).
    source : str
        Where the value comes from (the sidecar's ``[stand]``, the load-cell columns, or the
        default stand), for the reports.
    """

    sd_n: float
    source: str

    def __post_init__(self):
        if not (math.isfinite(self.sd_n) and self.sd_n > 0):
            raise InputError(f"expected a thrust noise > 0 N, got {self.sd_n!r}",
                             field="stand.noise_counts")


def noise_from_counts(noise_counts: float, g_per_bit: float = G_PER_BIT,
                      cells_per_motor: int = 2, source: str = "") -> StandNoise:
    """The thrust noise of a motor read by ``cells_per_motor`` cells with ``noise_counts``
    [ADC counts] of noise each, rounded to whole counts, at ``g_per_bit`` [g/bit].

    Parameters
    ----------
    noise_counts : float
        Standard deviation of each cell's reading [counts], before rounding.
    g_per_bit : float
        Resolution of a cell [g/bit].
    cells_per_motor : int
        Cells summed for one motor (the paper's stand: 2).
    source : str
        Where the figures come from.

    Returns
    -------
    StandNoise
    """
    if not (noise_counts >= 0 and g_per_bit > 0 and cells_per_motor >= 1):
        raise InputError(f"expected noise_counts >= 0, g_per_bit > 0 and >= 1 cell, got "
                         f"{noise_counts!r}, {g_per_bit!r}, {cells_per_motor!r}",
                         field="stand.noise_counts")
    var_counts = cells_per_motor * (noise_counts ** 2 + QUANTISATION_VARIANCE_COUNTS2)
    return StandNoise(sd_n=math.sqrt(var_counts) * g_per_bit * GRAMS_FORCE_TO_N,
                      source=source or f"{noise_counts:g} counts per cell, {cells_per_motor} "
                                       f"cells per motor, {g_per_bit:g} g/bit")


DEFAULT_NOISE = noise_from_counts(EMULATOR_NOISE_COUNTS,
                                  source=f"the default stand: {EMULATOR_NOISE_COUNTS:g} counts "
                                         f"per cell, 2 cells per motor, {G_PER_BIT:g} g/bit")
"""The thrust noise of the paper's stand as the emulator has it (``quadtune generate``)."""


def _g_per_bit(stand: dict) -> float:
    g = stand.get("g_per_bit", G_PER_BIT)
    return float(np.mean(g)) if isinstance(g, (list, tuple)) else float(g)


def stand_noise(rec: Recording) -> StandNoise:
    """The thrust noise of the stand a recording was made on.

    In this order: the sidecar's ``[stand] noise_counts`` (with its ``g_per_bit`` and
    ``cells``); the raw load-cell columns ``load_1..8`` (each cell's noise from its second
    differences, robustly: the thrust itself changes far more slowly than the FC period); else
    :data:`DEFAULT_NOISE`.

    Parameters
    ----------
    rec : Recording

    Returns
    -------
    StandNoise
    """
    stand = rec.meta.get("stand") or {}
    cells = stand.get("cells", DEFAULT_CELLS)
    per_motor = max(1, round(sum(len(c) for c in cells) / max(len(cells), 1)))
    where = rec.sidecar_path or rec.path or "recording"
    if "noise_counts" in stand:
        return noise_from_counts(float(stand["noise_counts"]), _g_per_bit(stand), per_motor,
                                 source=f"{where}: [stand] noise_counts = "
                                        f"{float(stand['noise_counts']):g}")
    loads = [f"load_{i}" for i in range(1, 9)]
    if all(rec.has(c) for c in loads) and len(rec.data) > 16:
        d2 = np.diff(rec.data[loads].to_numpy(float), n=2, axis=0)
        # white noise of variance s^2 gives second differences of variance 6 s^2; the MAD of a
        # normal variable is 0.6745 of its standard deviation
        mad = np.median(np.abs(d2 - np.median(d2, axis=0)), axis=0) / 0.6745
        counts = float(np.sqrt(np.mean(mad ** 2) / 6.0))
        rounding = math.sqrt(QUANTISATION_VARIANCE_COUNTS2)
        return noise_from_counts(math.sqrt(max(counts ** 2 - rounding ** 2, 0.0)),
                                 _g_per_bit(stand), per_motor,
                                 source=f"{where}: estimated from load_1..8 "
                                        f"({counts:.3g} counts per cell)")
    return DEFAULT_NOISE
