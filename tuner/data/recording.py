"""The recording format: a table of time series plus a TOML sidecar, its loader and validator.

A recording is a CSV (or Parquet, when ``pyarrow`` is installed) table ``foo.csv`` and a sidecar
``foo.toml`` with the same stem. Columns use SI units except angles, which are in degrees in files:

=============================  =========  ==================================================
column                         unit       meaning
=============================  =========  ==================================================
``t``                          s          time, strictly increasing
``roll_sp pitch_sp yaw_sp``    deg        desired angles
``roll pitch yaw``             deg        measured or modelled angles
``p q r``                      deg/s      body rates
``p_sp q_sp r_sp``             deg/s      rate setpoints
``thrust_1 .. thrust_4``       N          per-motor thrust
``cmd_1 .. cmd_4``             1          motor commands, 0..1
``load_1 .. load_8``           counts     raw load-cell ADC readings (optional)
``x y z``                      m          position (optional)
``throttle``                   N          total thrust command (optional)
=============================  =========  ==================================================

A recording holds the columns it has; every user states what it needs with
:meth:`Recording.require`. Columns outside this list are kept as they are (importers add a few,
see ``datasets/README.md``); every column must be numeric.

Row numbers in error messages are line numbers of the CSV file (the header is line 1), or 1-based
data rows for Parquet files.

This module is the face of the format: :func:`load_recording` and the names a user of the format
needs. The jobs live in their own modules, each the one owner of its job:

- :mod:`quadtune.data.columns`: column names, units, allowed sidecar names, unit conversions;
- :mod:`quadtune.data.defaults`: the numerical defaults, each with its reason;
- :mod:`quadtune.data.table`: the :class:`Recording` object (segment, resample, save);
- :mod:`quadtune.data.files`: reading the CSV / Parquet table, writing table + sidecar atomically;
- :mod:`quadtune.data.sidecar`: the sidecar's path, reading, schema, vehicle file, ``[stand]``;
- :mod:`quadtune.data.validate`: :func:`validate_recording`, the value checks;
- :mod:`quadtune.data.loadcells`: thrust from load-cell counts, the TEMA filter.
"""

from __future__ import annotations

import os
from pathlib import Path

from quadtune.model.errors import ArgumentError, known_keywords

from quadtune.data.columns import (ANGLE_COLUMNS, CANONICAL_UNITS, CMD_COLUMNS, FIRMWARES,
                                   GAIN_KEYS, GRAMS_FORCE_TO_N, LOAD_COLUMNS, RATE_COLUMNS,
                                   SOURCES, THRUST_COLUMNS)
from quadtune.data.defaults import DEFAULT_CELLS, G_PER_BIT, GAP_FACTOR, THRUST_NOISE_N
from quadtune.data.files import data_path, read_table
from quadtune.data.loadcells import loads_to_thrust, tema, with_stand_thrust
from quadtune.data.sidecar import read_sidecar, sidecar_path, stand_settings, vehicle_path
from quadtune.data.table import Recording, find_gaps, replace_meta
from quadtune.data.validate import validate_recording

__all__ = [
    "ANGLE_COLUMNS", "CANONICAL_UNITS", "CMD_COLUMNS", "DEFAULT_CELLS", "FIRMWARES", "G_PER_BIT",
    "GAIN_KEYS", "GAP_FACTOR", "GRAMS_FORCE_TO_N", "LOAD_COLUMNS", "RATE_COLUMNS", "Recording",
    "SOURCES", "THRUST_COLUMNS", "find_gaps", "load_recording", "loads_to_thrust",
    "replace_meta", "sidecar_path", "stand_settings", "tema", "validate_recording",
    "vehicle_path", "with_stand_thrust",
]


@known_keywords
def load_recording(path: str | os.PathLike, *, resample_hz: float | None = None,
                   allow_gaps: bool = False, thrust_noise_n: float = THRUST_NOISE_N,
                   check_angle_units: bool = True) -> Recording:
    """Read and validate a recording (table + optional sidecar).

    Parameters
    ----------
    path : path-like
        The ``.csv`` / ``.parquet`` table, or its ``.toml`` sidecar.
    resample_hz : float, optional
        Resample onto a uniform grid of this rate [Hz] (gaps are then interpolated over).
    allow_gaps : bool
        Accept time steps longer than :data:`GAP_FACTOR` median periods; they are listed in
        ``meta["gaps"]`` as ``[t_before, t_after]`` pairs [s].
    thrust_noise_n : float
        Thrust below ``-thrust_noise_n`` [N] is an error (noise of the stand around zero).
    check_angle_units : bool
        Look for angle columns that hold radians (see :func:`validate_recording`).

    Returns
    -------
    Recording

    Raises
    ------
    InputError
        For every problem with the file, its columns, its values or its sidecar; the message
        names the file, the column or field, the row, what was expected and what was found.
        The input files are only read.
    """
    if not isinstance(path, (str, os.PathLike)):
        raise ArgumentError(f"expected the path of a recording (CSV or Parquet table, or its "
                            f"TOML sidecar), got {type(path).__name__}", field="path")
    for name, value in (("allow_gaps", allow_gaps), ("check_angle_units", check_angle_units)):
        if not isinstance(value, bool):
            raise ArgumentError(f"expected True or False, got {value!r}", field=name)
    table_path = data_path(Path(path))
    meta = read_sidecar(sidecar_path(table_path))
    frame = read_table(table_path)
    rec = Recording(frame, meta, table_path)
    rec = validate_recording(rec, allow_gaps=allow_gaps or resample_hz is not None,
                             thrust_noise_n=thrust_noise_n, check_angle_units=check_angle_units)
    if resample_hz is not None:
        rec = rec.resample(resample_hz)
    return rec
