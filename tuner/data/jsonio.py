"""JSON as quadtune writes it: the one writer of every ``.json`` file the package produces.

Numbers are finite or ``null`` (NaN) or the strings ``"inf"`` / ``"-inf"``: always valid JSON
(``allow_nan=False``), which Python's ``json`` module does not ensure on its own (it writes
``NaN`` and ``Infinity``, which other JSON readers refuse). numpy scalars and arrays become
Python numbers and lists, paths strings. Files are written atomically
(:func:`quadtune.data.atomic.write_text`).
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from quadtune.model import InputError

from quadtune.data.atomic import write_text

__all__ = ["jsonable", "dumps_json", "write_json", "read_json"]


def jsonable(o):
    """``o`` with JSON-safe values: numpy scalars and arrays as Python numbers and lists, inf as
    ``"inf"``/``"-inf"``, NaN as None, paths and other objects as strings."""
    if isinstance(o, dict):
        return {str(k): jsonable(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [jsonable(v) for v in o]
    if isinstance(o, np.ndarray):
        return [jsonable(v) for v in o.tolist()]
    if o is None or isinstance(o, str):
        return o
    if isinstance(o, (bool, np.bool_)):
        return bool(o)
    if isinstance(o, (int, np.integer)):
        return int(o)
    if isinstance(o, (float, np.floating)):
        x = float(o)
        return x if math.isfinite(x) else (None if math.isnan(x) else ("inf" if x > 0 else "-inf"))
    return str(o)


def dumps_json(doc, indent: int | None = 2) -> str:
    """``doc`` (:func:`jsonable` first) as JSON text; raises ValueError rather than write NaN."""
    return json.dumps(jsonable(doc), indent=indent, allow_nan=False)


def write_json(path, doc, indent: int | None = 2) -> Path:
    """Write ``doc`` as JSON to ``path`` atomically (:func:`dumps_json`); returns ``path``."""
    return write_text(path, dumps_json(doc, indent))


def read_json(path):
    """The JSON document in ``path``.

    Raises
    ------
    InputError
        The file cannot be read or is not JSON (naming the file).
    """
    try:
        return json.loads(Path(path).read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, ValueError) as exc:
        raise InputError(f"cannot read JSON ({type(exc).__name__}: {exc})", path=path) from None
