"""The checks of a tuning spec's settings, each refusing a bad value with an
:class:`~quadtune.model.errors.InputError` that names the setting, the value and what is
allowed: numbers in their ranges (:func:`setting`), whole counts (:func:`whole_number`), strict
booleans (:func:`flag`), per-axis tables (:func:`axis_table`), gain names (:func:`gain_names`),
and payloads (:func:`payload_masses`, :func:`payload_range`, :func:`offset_box`).
"""

from __future__ import annotations

import math

import numpy as np

from quadtune.model import AXES, InputError, Payload
from quadtune.model.vehicle import PLAUSIBLE

from quadtune.tuning.defaults import PAYLOAD_RANGE_MAX_N

__all__ = ["validate_setting", "number", "setting", "whole_number", "flag", "axis_table",
           "gain_names", "payload_masses", "payload_range", "offset_box", "corners"]

# setting -> (lowest, highest, unit, whether the ends are allowed): what a spec may ask for.
# Outside these a value is a unit mistake (a percent for a fraction, radians for degrees) or
# asks for what no multirotor loop can give.
_RANGES = {
    "overshoot_max": (0.0, 1.0, "(a fraction of the step: 0.05 = 5 %)", True),
    "headroom": (0.0, 0.5, "(a fraction of the motor command range)", (True, False)),
    "phase_margin_deg": (20.0, 90.0, "deg", True),   # below 20 deg a loop rings; 90 is the most
    "gain_margin_db": (0.0, 40.0, "dB", True),        # 40 dB: a factor 100, beyond any loop
    "trust_factor": (1.0, 1000.0, "(a factor)", (False, True)),
    "rate_i_min_fraction": (0.0, 1.0, "(a fraction of the current rate I gains)", True),
    "duration_s": (0.0, 60.0, "s", (False, True)),
    "doublet_s": (0.0, 30.0, "s", (False, True)),
    "reference_window_s": (0.0, 600.0, "s", (False, True)),
    "settling_time_s": (0.0, 60.0, "s", (False, True)),
    "d_noise_growth_max": (0.0, 10.0, "(a fraction of the current D noise: 0.2 = 20 %)", True),
    "d_noise_floor_pct": (0.0, 100.0, "% of the motor command range (rms)", True),
}


def validate_setting(value: float, name: str) -> float:
    """``value`` if it lies in the allowed range of the setting ``name`` (:data:`_RANGES`).

    Parameters
    ----------
    value : float
        The setting's value, in the unit of the setting.
    name : str
        The setting's field name.

    Returns
    -------
    float
        ``value``.

    Raises
    ------
    InputError
        Outside the range; the message names the unit and the allowed range.
    """
    lo, hi, unit, closed = _RANGES[name]
    lo_ok, hi_ok = (closed, closed) if isinstance(closed, bool) else closed
    inside = (value >= lo if lo_ok else value > lo) and (value <= hi if hi_ok else value < hi)
    if not inside:
        left, right = "[" if lo_ok else "(", "]" if hi_ok else ")"
        raise InputError(f"expected a value in {left}{lo:g}, {hi:g}{right} {unit}, got {value:g}",
                         field=name)
    return value


def number(value, name: str) -> float:
    """``value`` as a finite float, or an InputError naming the setting ``name``."""
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, float, np.number)) \
            or not math.isfinite(value):
        raise InputError(f"expected a finite number, got {value!r}", field=name)
    return float(value)


def setting(value, name: str) -> float:
    """``value`` as a finite float (:func:`number`), inside its allowed range when the setting
    has one (:func:`validate_setting`)."""
    value = number(value, name)
    return validate_setting(value, name) if name in _RANGES else value


def whole_number(value, name: str, lo: int, hi: int) -> int:
    """``value`` as an int in ``[lo, hi]``: a whole number, not a bool, a float or a string.

    Raises
    ------
    InputError
        Naming the setting, the value and the allowed range.
    """
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, np.integer)) \
            or not lo <= value <= hi:
        raise InputError(f"expected a whole number in [{lo}, {hi}], got {value!r}", field=name)
    return int(value)


def flag(value, name: str) -> bool:
    """``value`` if it is True or False: a string such as ``"no"`` is not a boolean."""
    if not isinstance(value, (bool, np.bool_)):
        raise InputError(f"expected true or false, got {value!r}", field=name)
    return bool(value)


def axis_table(table, name: str, *, lo: float, hi: float, unit: str,
               some_positive: bool = False) -> dict:
    """A per-axis table (keys of ``roll, pitch, yaw``) of finite numbers in ``[lo, hi]``
    [``unit``]; with ``some_positive`` at least one of them above 0."""
    if not isinstance(table, dict) or set(table) - set(AXES):
        raise InputError(f"expected a table with some of the keys {list(AXES)}, got {table!r}",
                         field=name)
    out = {k: number(v, f"{name}.{k}") for k, v in table.items()}
    for k, v in out.items():
        if not lo <= v <= hi:
            raise InputError(f"expected a value in [{lo:g}, {hi:g}] {unit}, got {v:g}",
                             field=f"{name}.{k}")
    if some_positive and not any(v > 0 for v in out.values()):
        raise InputError(f"expected at least one axis above 0, got {table!r}: all zero leaves "
                         "nothing to tune for", field=name)
    return out


def gain_names(variables, allowed) -> tuple:
    """``variables`` as a tuple of distinct names of ``allowed``, at least one."""
    if isinstance(variables, str) or not isinstance(variables, (tuple, list)):
        raise InputError(f"expected a list of gain names (of {list(allowed)}), got "
                         f"{variables!r}", field="variables")
    bad = [v for v in variables if v not in allowed]
    if bad:
        raise InputError(f"unknown gain(s) {bad}, expected some of {list(allowed)}",
                         field="variables")
    twice = sorted({v for v in variables if list(variables).count(v) > 1})
    if twice or not variables:
        raise InputError(f"expected each gain at most once and at least one, got "
                         f"{list(variables)!r}", field="variables")
    return tuple(variables)


def payload_masses(value) -> tuple | None:
    """``payload_mass_kg``: None, one mass or ``[min, max]`` [kg], as ``(min, max)`` with
    ``0 <= min <= max <=`` the heaviest payload a vehicle file may carry."""
    if value is None:
        return None
    masses = list(value) if isinstance(value, (tuple, list)) else [value]
    masses = [number(m, "payload_mass_kg") for m in masses]
    if len(masses) == 1:
        masses = masses * 2
    if len(masses) != 2 or not 0 <= masses[0] <= masses[1] <= PLAUSIBLE.mass_kg:
        raise InputError(f"expected [min, max] with 0 <= min <= max <= {PLAUSIBLE.mass_kg:g} "
                         f"[kg], got {value!r}", field="payload_mass_kg")
    return tuple(masses)


def payload_range(value) -> tuple | None:
    """``payload_range_kg``: None or ``[min, max, n]``: masses [kg] with
    ``0 <= min < max <=`` the heaviest payload, and ``n`` whole in
    ``[2, PAYLOAD_RANGE_MAX_N]`` (each sample is one scenario)."""
    if value is None:
        return None
    form = (f"expected [min, max, n]: 0 <= min < max <= {PLAUSIBLE.mass_kg:g} kg and n a whole "
            f"number in [2, {PAYLOAD_RANGE_MAX_N}]")
    if not isinstance(value, (tuple, list)) or len(value) != 3:
        raise InputError(f"{form}, got {value!r}", field="payload_range_kg")
    lo, hi = (number(v, "payload_range_kg") for v in value[:2])
    if not 0 <= lo < hi <= PLAUSIBLE.mass_kg:
        raise InputError(f"{form}, got {list(value)!r}", field="payload_range_kg")
    try:
        n = whole_number(value[2], "payload_range_kg", 2, PAYLOAD_RANGE_MAX_N)
    except InputError:
        raise InputError(f"{form}, got {list(value)!r}", field="payload_range_kg") from None
    return (lo, hi, n)


def offset_box(offset) -> tuple:
    """``payload_offset_m`` normalised: per coordinate a float, or ``(min, max)`` with
    min < max (an interval of equal ends is its number); InputError naming the field."""
    form = ("expected 3 entries x, y, z [m], each a number or an interval [min, max] with "
            "min <= max (e.g. [[-0.02, 0.02], 0.0, 0.05])")
    if not isinstance(offset, (tuple, list)) or len(offset) != 3:
        raise InputError(f"{form}, got {offset!r}", field="payload_offset_m")
    out = []
    for axis, c in zip("xyz", offset):
        name = f"payload_offset_m.{axis}"
        what = (f"expected the {axis} coordinate [m] as a number or an interval [min, max] "
                f"with min <= max, got {list(c) if isinstance(c, tuple) else c!r}")
        ends = list(c) if isinstance(c, (tuple, list)) else [c]
        if len(ends) != (2 if isinstance(c, (tuple, list)) else 1) or not all(
                isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)
                for v in ends) or ends[0] > ends[-1]:
            raise InputError(what, field=name)
        lo, hi = float(ends[0]), float(ends[-1])
        c = lo if lo == hi or not isinstance(c, (tuple, list)) else (lo, hi)
        out.append(c)
    for corner in corners(out):  # the model's own plausibility bound on where a payload sits
        try:
            Payload(0.0, corner)
        except InputError as exc:
            raise InputError(exc.message, field="payload_offset_m") from None
    return tuple(out)


def corners(box) -> list:
    """Every corner of a box given per coordinate as a number or ``(min, max)``."""
    out = [()]
    for c in box:
        out = [p + (v,) for p in out for v in (c if isinstance(c, tuple) else (c,))]
    return out
