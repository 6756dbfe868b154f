"""Numbers of a run folder as JSON stores them (:mod:`quadtune.data.jsonio`), and as the
report shows them."""

from __future__ import annotations

import math
import re

import numpy as np

__all__ = ["num", "fmt", "slug"]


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


def slug(name) -> str:
    """A scenario name as a file-name part: ``"payload +100 g"`` -> ``"payload_100_g"``."""
    return re.sub(r"[^a-z0-9]+", "_", str(name).lower()).strip("_") or "scenario"
