"""The columns of the recording format: names, units, allowed sidecar names, unit conversions.

This module owns the schema of the table (see :mod:`quadtune.data.recording` for the format);
the sidecar's tables are checked in :mod:`quadtune.data.sidecar`.
"""

from __future__ import annotations

import difflib
from collections.abc import Iterable

from quadtune.model.controller import GAIN_NAMES
from quadtune.model.errors import InputError

__all__ = [
    "ANGLE_COLUMNS", "CANONICAL_UNITS", "CMD_COLUMNS", "DATA_SUFFIXES", "FIRMWARES", "GAIN_KEYS",
    "GRAMS_FORCE_TO_N", "LOAD_COLUMNS", "RATE_COLUMNS", "SETPOINT_COLUMNS", "SOURCES",
    "THRUST_COLUMNS", "TORQUE_SETPOINT_COLUMNS", "describe_columns", "require_columns",
]

ANGLE_COLUMNS = ("roll_sp", "pitch_sp", "yaw_sp", "roll", "pitch", "yaw")
"""Angle columns [deg]."""
SETPOINT_COLUMNS = ("roll_sp", "pitch_sp", "yaw_sp")
"""Desired-angle columns [deg]: the closed loop's inputs."""
RATE_COLUMNS = ("p", "q", "r", "p_sp", "q_sp", "r_sp")
"""Body-rate columns [deg/s]."""
THRUST_COLUMNS = tuple(f"thrust_{i}" for i in range(1, 5))
"""Per-motor thrust columns [N]."""
CMD_COLUMNS = tuple(f"cmd_{i}" for i in range(1, 5))
"""Per-motor command columns [0..1]."""
TORQUE_SETPOINT_COLUMNS = ("torque_roll", "torque_pitch", "torque_yaw")
"""PX4's ``vehicle_torque_setpoint.xyz`` per axis [normalised torque setpoint, -1..1]."""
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


def require_columns(columns: Iterable, wanted: Iterable[str], *, purpose: str, path=None) -> None:
    """Raise unless every name of ``wanted`` is among ``columns``; list close matches.

    Parameters
    ----------
    columns : iterable
        The column names found.
    wanted : iterable of str
        The names needed.
    purpose : str
        What they are needed for, quoted in the message ("the closed-loop fit").
    path : path-like, optional
        The data file, named in the message.

    Raises
    ------
    InputError
        With ``field`` the missing names; the message gives each one's unit and the found
        columns that look like a misspelling of it (:func:`difflib.get_close_matches`).
    """
    found = [str(c) for c in columns]
    missing = [c for c in wanted if c not in found]
    if not missing:
        return
    unknown = [c for c in found if c not in CANONICAL_UNITS]
    parts = []
    for name in missing:
        close = difflib.get_close_matches(name, unknown, n=3, cutoff=0.6)
        hint = f" (close match: {', '.join(repr(c) for c in close)}; rename it)" if close else ""
        parts.append(f"{name} [{CANONICAL_UNITS.get(name, '?')}]{hint}")
    raise InputError(f"{purpose} needs column(s) {'; '.join(parts)}; columns found: "
                     f"{describe_columns(found)}", path=path, field=",".join(missing))
