"""The TOML sidecar of a recording: where it is, reading and writing it, its schema, its vehicle.

A recording ``foo.csv`` has its metadata in ``foo.toml`` (tables ``[recording]``, ``[vehicle]``,
``[fc]``, ``[payload]``, ``[stand]``, documented in ``datasets/README.md``). This module is the
one owner of

- the sidecar's path (:func:`sidecar_path`) and of the path of its vehicle file
  (:func:`vehicle_path`, one rule for every caller);
- reading it (:func:`read_sidecar`) and turning metadata into TOML text (:func:`sidecar_text`);
- the schema check of the tables the format defines (:func:`check_sidecar`);
- the load-cell settings of ``[stand]`` (:func:`stand_settings`, :func:`check_cells`).
"""

from __future__ import annotations

import math
import os
import tomllib
from collections.abc import Mapping
from pathlib import Path

import numpy as np
import tomli_w

from quadtune.model.controller import AXES
from quadtune.model.errors import InputError
from quadtune.model.geometry import LAYOUTS

from quadtune.data.columns import FIRMWARES, GAIN_KEYS, SOURCES
from quadtune.data.inputs import read_text

__all__ = ["check_cells", "check_sidecar", "plain", "read_sidecar", "sidecar_path",
           "sidecar_text", "stand_settings", "toml_ready", "vehicle_path"]


def sidecar_path(data_path: str | os.PathLike) -> Path:
    """The sidecar of a data file: same folder and stem, suffix ``.toml``."""
    return Path(data_path).with_suffix(".toml")


def vehicle_path(meta: Mapping, sidecar: str | os.PathLike | None) -> Path | None:
    """The vehicle file named by a sidecar's ``[vehicle].file``, or None when it names none.

    The one rule for every caller: ``~`` is expanded; a relative name is taken from the sidecar's
    folder; the result is the real path (symbolic links and ``..`` resolved as the operating
    system resolves them when the file is opened), so that two names of one file are equal.

    Parameters
    ----------
    meta : mapping
        The sidecar as a nested dict (``meta["vehicle"]["file"]``).
    sidecar : path-like or None
        The sidecar, or its data file (only the folder is used); None for a recording that has
        no file.

    Returns
    -------
    pathlib.Path or None
        The absolute path of an existing file, or None without ``[vehicle].file``.

    Raises
    ------
    InputError
        With ``field="vehicle.file"`` when the name is not a string, is relative while
        ``sidecar`` is None, or names no existing file.
    """
    table = meta.get("vehicle", {})
    name = table.get("file") if isinstance(table, Mapping) else None
    if name is None:
        return None
    where_from = None if sidecar is None else sidecar_path(sidecar)
    if not isinstance(name, str):
        raise InputError(f"expected a string, found {name!r}", path=where_from,
                         field="vehicle.file")
    where = Path(name).expanduser()
    if not where.is_absolute():
        if sidecar is None:
            raise InputError(f"cannot resolve the relative vehicle file '{name}': the "
                             "recording has no path", field="vehicle.file")
        where = Path(sidecar).parent / where
    where = Path(os.path.realpath(where))
    if not where.is_file():
        raise InputError(f"vehicle file '{name}' not found (looked for {where})",
                         path=where_from, field="vehicle.file")
    return where


def read_sidecar(path: Path) -> dict:
    """The sidecar at ``path`` as a nested dict; ``{}`` when there is none.

    Raises
    ------
    InputError
        If it is not a regular file, larger than
        :data:`~quadtune.data.defaults.MAX_TEXT_BYTES`, not UTF-8 text or not valid TOML.
    """
    if not path.exists():
        return {}
    # a folder, or a FIFO whose read would block, a huge file, bytes that are not UTF-8
    text = read_text(path, "a TOML sidecar")
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise InputError(f"sidecar is not valid TOML: {exc}", path=path) from None


def sidecar_text(meta: Mapping) -> str:
    """``meta`` as TOML text (numpy values as plain Python, None values left out)."""
    return tomli_w.dumps(toml_ready(meta))


def plain(value):
    """Numpy scalars and arrays, tuples and paths to plain Python, recursively."""
    if isinstance(value, Mapping):
        return {str(k): plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [plain(v) for v in value]
    if isinstance(value, np.ndarray):
        return [plain(v) for v in value.tolist()]
    if isinstance(value, np.bool_):
        return bool(value)
    if isinstance(value, np.integer):
        return int(value)
    if isinstance(value, np.floating):
        return float(value)
    if isinstance(value, Path):
        return str(value)
    return value


def toml_ready(value):
    """:func:`plain`, then None values dropped (TOML has no null)."""
    value = plain(value)
    if isinstance(value, dict):
        return {k: toml_ready(v) for k, v in value.items() if v is not None}
    if isinstance(value, list):
        return [toml_ready(v) for v in value if v is not None]
    return value


def stand_settings(meta: Mapping) -> dict:
    """Keyword arguments of :func:`~quadtune.data.loadcells.loads_to_thrust` from ``[stand]``."""
    stand = meta.get("stand", {})
    settings = {}
    for key in ("g_per_bit", "tare", "cells", "tema_alpha"):
        if key in stand:
            settings[key] = stand[key]
    return settings


def check_cells(cells, path) -> tuple[tuple[int, ...], ...]:
    """``[stand].cells`` as 4 tuples of 1-based load-cell numbers (1..8), one per motor.

    Raises
    ------
    InputError
        With ``field="stand.cells"`` for anything else.
    """
    ok = (isinstance(cells, (list, tuple)) and len(cells) == 4
          and all(isinstance(c, (list, tuple)) and len(c) >= 1
                  and all(isinstance(k, (int, np.integer)) and not isinstance(k, bool)
                          and 1 <= k <= 8 for k in c) for c in cells))
    if not ok:
        raise InputError(f"expected 4 lists of load-cell numbers 1..8 (one list per motor), "
                         f"found {cells!r}", path=path, field="stand.cells")
    return tuple(tuple(int(k) for k in c) for c in cells)


def check_sidecar(meta: dict, path, data_path) -> None:
    """Check the types and names of the tables the format defines; others pass through.

    Parameters
    ----------
    meta : dict
        The sidecar.
    path : path-like or None
        Named in error messages (the sidecar, or the data file).
    data_path : path-like or None
        The data file, to find a relative ``[vehicle].file`` from (None: not checked).

    Raises
    ------
    InputError
        Naming the field, what was expected and what was found.
    """
    def fail(field_name, message):
        raise InputError(message, path=path, field=field_name)

    def table(name):
        value = meta.get(name, {})
        if not isinstance(value, Mapping):
            fail(name, f"expected a table [{name}], found {type(value).__name__}")
        return value

    def number(field_name, value, *, positive=False, non_negative=False):
        if (isinstance(value, bool) or not isinstance(value, (int, float))
                or not math.isfinite(value)):
            fail(field_name, f"expected a finite number, found {value!r}")
        if positive and value <= 0:
            fail(field_name, f"expected a positive number, found {value!r}")
        if non_negative and value < 0:
            fail(field_name, f"expected a number >= 0, found {value!r}")

    def text(field_name, value):
        if not isinstance(value, str):
            fail(field_name, f"expected a string, found {value!r}")

    def numbers(field_name, value, length, **kw):
        if not isinstance(value, list) or len(value) != length:
            fail(field_name, f"expected a list of {length} numbers, found {value!r}")
        for v in value:
            number(field_name, v, **kw)

    recording = table("recording")
    for key in ("origin", "licence", "description", "kind"):
        if key in recording:
            text(f"recording.{key}", recording[key])
    if "source" in recording and recording["source"] not in SOURCES:
        fail("recording.source", f"unknown source {recording['source']!r}, expected one of "
             f"{', '.join(SOURCES)}")

    vehicle = table("vehicle")
    if "layout" in vehicle and vehicle["layout"] not in LAYOUTS:
        fail("vehicle.layout", f"unknown layout {vehicle['layout']!r}, expected one of "
             f"{', '.join(LAYOUTS)}")
    if "file" in vehicle:
        text("vehicle.file", vehicle["file"])
        if "inline" in vehicle:
            fail("vehicle", "give either vehicle.file or [vehicle.inline], not both")
        if data_path is not None or Path(vehicle["file"]).is_absolute():
            vehicle_path(meta, data_path)
    if "inline" in vehicle and not isinstance(vehicle["inline"], Mapping):
        fail("vehicle.inline", f"expected a table, found {vehicle['inline']!r}")

    fc = table("fc")
    if "firmware" in fc and fc["firmware"] not in FIRMWARES:
        fail("fc.firmware", f"unknown firmware {fc['firmware']!r}, expected one of "
             f"{', '.join(FIRMWARES)}")
    if "loop_rate_hz" in fc:
        number("fc.loop_rate_hz", fc["loop_rate_hz"], positive=True)
    if "rate_max_deg_s" in fc:                   # roll, pitch, yaw [deg/s]
        numbers("fc.rate_max_deg_s", fc["rate_max_deg_s"], 3, positive=True)
    if "i_limit_nm" in fc:                       # roll, pitch, yaw [N m]
        numbers("fc.i_limit_nm", fc["i_limit_nm"], 3, non_negative=True)
    gains = fc.get("gains", {})
    if not isinstance(gains, Mapping):
        fail("fc.gains", f"expected a table, found {gains!r}")
    for axis, axis_gains in gains.items():
        if axis not in AXES:
            fail(f"fc.gains.{axis}", f"unknown axis {axis!r}, expected one of {', '.join(AXES)}")
        if not isinstance(axis_gains, Mapping):
            fail(f"fc.gains.{axis}", f"expected a table, found {axis_gains!r}")
        for key, value in axis_gains.items():
            if key not in GAIN_KEYS:
                fail(f"fc.gains.{axis}.{key}", f"unknown gain {key!r}, expected one of "
                     f"{', '.join(GAIN_KEYS)}")
            number(f"fc.gains.{axis}.{key}", value, non_negative=True)
    native = fc.get("native", {})
    if not isinstance(native, Mapping):
        fail("fc.native", f"expected a table of key = value, found {native!r}")
    for key, value in native.items():
        if isinstance(value, (Mapping, list)):
            fail(f"fc.native.{key}", f"expected a single value, found {value!r}")

    payload = table("payload")
    if "mass_kg" in payload:
        number("payload.mass_kg", payload["mass_kg"], non_negative=True)
    if "offset_m" in payload:
        numbers("payload.offset_m", payload["offset_m"], 3)

    stand = table("stand")
    if "g_per_bit" in stand:
        value = stand["g_per_bit"]
        if isinstance(value, list):
            numbers("stand.g_per_bit", value, 8, positive=True)
        else:
            number("stand.g_per_bit", value, positive=True)
    if "tare" in stand:
        numbers("stand.tare", stand["tare"], 8)
    if "cells" in stand:
        check_cells(stand["cells"], path)
    if "tema_alpha" in stand:
        number("stand.tema_alpha", stand["tema_alpha"], positive=True)
        if stand["tema_alpha"] > 1:
            fail("stand.tema_alpha", f"expected 0 < alpha <= 1, found {stand['tema_alpha']!r}")

    if "gaps" in meta:
        gaps = meta["gaps"]
        if not isinstance(gaps, list) or not all(isinstance(g, list) and len(g) == 2
                                                 for g in gaps):
            fail("gaps", f"expected a list of [t_before, t_after] pairs, found {gaps!r}")
