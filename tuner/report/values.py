"""Numbers of a run folder as JSON stores them, and as the report shows them."""

from __future__ import annotations

import math
import re
from pathlib import Path

import numpy as np

__all__ = ["num", "fmt", "jsonable", "slug"]


def num(v) -> float:
    """A float from a JSON value ("inf" strings, None -> nan)."""
    if v is None:
        return float("nan")
    if isinstance(v, str):
        try:
            return float(v.replace("Infinity", "inf"))
        except ValueError:
            return float("nan")
    try:
        return float(v)
    except (TypeError, ValueError):
        return float("nan")


def fmt(v, digits: int = 4) -> str:
    """Display form: 4 significant digits, integers as they are, None/nan as a dash."""
    if v is None:
        return "-"
    if isinstance(v, (bool, np.bool_)):
        return "yes" if v else "no"
    if isinstance(v, (int, np.integer)):
        return str(int(v))
    if isinstance(v, str):
        return v
    x = float(v)
    if math.isnan(x):
        return "-"
    if math.isinf(x):
        return "inf" if x > 0 else "-inf"
    if abs(x) < 1e-12:  # round-off of a zero
        return "0"
    return f"{x:.{digits}g}"


def jsonable(o):
    """``o`` with JSON-safe values: numpy scalars as Python numbers, inf as "inf"/"-inf",
    nan as None, paths as strings."""
    if isinstance(o, dict):
        return {str(k): jsonable(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [jsonable(v) for v in o]
    if isinstance(o, (bool, np.bool_)):
        return bool(o)
    if isinstance(o, (int, np.integer)):
        return int(o)
    if isinstance(o, (float, np.floating)):
        x = float(o)
        return x if math.isfinite(x) else (None if math.isnan(x) else ("inf" if x > 0 else "-inf"))
    if isinstance(o, Path):
        return str(o)
    return o


def slug(name) -> str:
    """A scenario name as a file-name part: ``"payload +100 g"`` -> ``"payload_100_g"``."""
    return re.sub(r"[^a-z0-9]+", "_", str(name).lower()).strip("_") or "scenario"
