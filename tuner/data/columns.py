"""The columns of the recording format: names, units, allowed sidecar names, unit conversions.

This module owns the schema of the table (see :mod:`quadtune.data.recording` for the format);
the sidecar's tables are checked in :mod:`quadtune.data.sidecar`.
"""

from __future__ import annotations

from collections.abc import Iterable

from quadtune.model.controller import GAIN_NAMES

__all__ = [
    "ANGLE_COLUMNS", "CANONICAL_UNITS", "CMD_COLUMNS", "DATA_SUFFIXES", "FIRMWARES", "GAIN_KEYS",
    "GRAMS_FORCE_TO_N", "LOAD_COLUMNS", "RATE_COLUMNS", "SOURCES", "THRUST_COLUMNS",
    "describe_columns",
]

ANGLE_COLUMNS = ("roll_sp", "pitch_sp", "yaw_sp", "roll", "pitch", "yaw")
"""Angle columns [deg]."""
RATE_COLUMNS = ("p", "q", "r", "p_sp", "q_sp", "r_sp")
"""Body-rate columns [deg/s]."""
THRUST_COLUMNS = tuple(f"thrust_{i}" for i in range(1, 5))
"""Per-motor thrust columns [N]."""
CMD_COLUMNS = tuple(f"cmd_{i}" for i in range(1, 5))
"""Per-motor command columns [0..1]."""
LOAD_COLUMNS = tuple(f"load_{i}" for i in range(1, 9))
"""Raw load-cell columns [ADC counts]."""

CANONICAL_UNITS: dict[str, str] = {
    "t": "s",
    **{c: "deg" for c in ANGLE_COLUMNS},
    **{c: "deg/s" for c in RATE_COLUMNS},
    **{c: "N" for c in THRUST_COLUMNS},
    **{c: "1" for c in CMD_COLUMNS},
    **{c: "counts" for c in LOAD_COLUMNS},
    "x": "m", "y": "m", "z": "m",
    "throttle": "N",
}
"""Unit of every column the format defines."""

DATA_SUFFIXES = (".csv", ".parquet", ".pq")
"""Suffixes of the table files of a recording (lower case)."""

SOURCES = ("generated", "stand", "px4_ulog", "betaflight_blackbox", "rcbenchmark")
"""Allowed values of ``[recording].source`` (an importer of a new log format adds its own)."""
FIRMWARES = ("px4", "betaflight", "ardupilot", "quadtune")
"""Allowed values of ``[fc].firmware``."""
GAIN_KEYS = tuple(dict.fromkeys(name.split(".", 1)[1] for name in GAIN_NAMES))
"""Allowed keys of ``[fc.gains.<axis>]`` (owned by :mod:`quadtune.model.controller`)."""

GRAMS_FORCE_TO_N = 9.80665e-3
"""One gram-force in newtons (standard gravity, exact)."""


def describe_columns(columns: Iterable) -> str:
    """Column names joined by commas for error messages, ``"(none)"`` when there are none."""
    names = [str(c) for c in columns]
    return ", ".join(names) if names else "(none)"
