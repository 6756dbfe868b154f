"""The stand's load cells: per-motor thrust from raw ADC counts, and the TEMA filter.

The paper's stand measures each motor with two load cells (16-bit ADC); the sidecar's
``[stand]`` table gives their resolution, tare, wiring and filter
(:func:`~quadtune.data.sidecar.stand_settings`).
"""

from __future__ import annotations

import numpy as np
import pandas as pd

from quadtune.model.errors import InputError

from quadtune.data.columns import GRAMS_FORCE_TO_N, THRUST_COLUMNS, describe_columns
from quadtune.data.defaults import DEFAULT_CELLS, G_PER_BIT
from quadtune.data.sidecar import check_cells, stand_settings
from quadtune.data.table import Recording

__all__ = ["loads_to_thrust", "tema", "with_stand_thrust"]


def tema(x: np.ndarray, alpha: float) -> np.ndarray:
    """Triple exponential moving average along axis 0.

    ``TEMA = 3 E1 - 3 E2 + E3`` with ``E1 = EMA(x)``, ``E2 = EMA(E1)``, ``E3 = EMA(E2)`` and
    ``EMA: y[k] = y[k-1] + alpha (x[k] - y[k-1])``, ``y[0] = x[0]``. It follows a ramp with no
    steady-state lag.

    Parameters
    ----------
    x : numpy.ndarray
        Samples along axis 0 (any further axes are filtered independently), in any unit.
    alpha : float
        Smoothing factor, ``0 < alpha <= 1`` (1 = no smoothing).

    Returns
    -------
    numpy.ndarray
        Same shape and unit as ``x``.
    """
    x = np.asarray(x, dtype=float)
    alpha = float(alpha)
    if not (0.0 < alpha <= 1.0):
        raise InputError(f"TEMA alpha must satisfy 0 < alpha <= 1, found {alpha}",
                         field="tema_alpha")
    if x.ndim == 0:
        raise InputError("TEMA needs an array of samples, found a scalar", field="x")
    e1 = _ema(x, alpha)
    e2 = _ema(e1, alpha)
    e3 = _ema(e2, alpha)
    return 3.0 * e1 - 3.0 * e2 + e3


def _ema(x: np.ndarray, alpha: float) -> np.ndarray:
    y = np.empty_like(x)
    if x.shape[0] == 0:
        return y
    y[0] = x[0]
    for k in range(1, x.shape[0]):
        y[k] = y[k - 1] + alpha * (x[k] - y[k - 1])
    return y


def loads_to_thrust(rec_or_frame: Recording | pd.DataFrame, *, g_per_bit=G_PER_BIT, tare=None,
                    cells=DEFAULT_CELLS, tema_alpha: float | None = None) -> pd.DataFrame:
    """Per-motor thrust [N] from raw load-cell counts ``load_1 .. load_8``.

    ``thrust_i = sum over the cells of motor i of (counts - tare) * g_per_bit * 9.80665e-3``,
    then optionally the :func:`tema` filter.

    Parameters
    ----------
    rec_or_frame : Recording or pandas.DataFrame
        Holds the ``load_k`` columns [ADC counts] named in ``cells``.
    g_per_bit : float or sequence of 8 floats
        Sensor resolution [g/bit], one value for all sensors or one per sensor.
    tare : float or sequence of 8 floats, optional
        Zero reading of each sensor [counts]; default 0.
    cells : 4 sequences of int
        1-based sensor numbers summed for motors 1..4.
    tema_alpha : float, optional
        Apply :func:`tema` with this factor to each thrust column.

    Returns
    -------
    pandas.DataFrame
        Columns ``thrust_1 .. thrust_4`` [N], same index as the input.
    """
    if isinstance(rec_or_frame, Recording):
        frame, path = rec_or_frame.data, rec_or_frame.path
    else:
        frame, path = rec_or_frame, None
    resolution = _per_sensor(g_per_bit, "stand.g_per_bit", path)
    if (resolution <= 0).any():
        raise InputError(f"g_per_bit must be positive, found {g_per_bit!r}", path=path,
                         field="stand.g_per_bit")
    zero = np.zeros(8) if tare is None else _per_sensor(tare, "stand.tare", path)
    cells = check_cells(cells, path)
    needed = sorted({k for motor in cells for k in motor})
    missing = [f"load_{k}" for k in needed if f"load_{k}" not in frame.columns]
    if missing:
        raise InputError(f"load-cell thrust needs column(s) {', '.join(missing)} [ADC counts]; "
                         f"columns found: {describe_columns(frame.columns)}", path=path,
                         field=",".join(missing))
    thrust = np.zeros((len(frame), 4))
    for motor, sensors in enumerate(cells):
        for k in sensors:
            counts = frame[f"load_{k}"].to_numpy(dtype=float)
            thrust[:, motor] += (counts - zero[k - 1]) * resolution[k - 1] * GRAMS_FORCE_TO_N
    if tema_alpha is not None:
        thrust = tema(thrust, tema_alpha)
    return pd.DataFrame(thrust, columns=list(THRUST_COLUMNS), index=frame.index)


def with_stand_thrust(rec: Recording) -> Recording:
    """The recording with ``thrust_1 .. thrust_4`` [N] from its load cells and ``[stand]``."""
    thrust = loads_to_thrust(rec, **stand_settings(rec.meta))
    data = rec.data.copy()
    for name in THRUST_COLUMNS:
        data[name] = thrust[name].to_numpy()
    return Recording(data, rec.meta, rec.path)


def _per_sensor(value, name: str, path) -> np.ndarray:
    array = np.asarray(value, dtype=float).ravel()
    if array.size == 1:
        return np.full(8, float(array[0]))
    if array.size != 8:
        raise InputError(f"expected one value or 8 (one per sensor), found {array.size}",
                         path=path, field=name)
    return array
