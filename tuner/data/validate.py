"""The checks of a recording's values and sidecar (:func:`validate_recording`), and of its
plausibility against physics and its vehicle's motors (:func:`check_plausible`, called by
:func:`quadtune.stand.run.stand_run`, which knows the vehicle).

Every problem is an :class:`~quadtune.model.errors.InputError` that names the file, the column or
field, the row (CSV line numbers, header = line 1), what was expected and what was found.
"""

from __future__ import annotations

import math

import numpy as np
import pandas as pd

from quadtune.model.errors import InputError

from quadtune.data.columns import ANGLE_COLUMNS, CMD_COLUMNS, RATE_COLUMNS, THRUST_COLUMNS
from quadtune.data.defaults import (ANGLE_LIMIT_DEG, CMD_TOLERANCE, DEG_COMPANION_MIN,
                                    DERIVATIVE_SMOOTHING_S, GAP_FACTOR, MIN_CORRELATION,
                                    MIN_DURATION_S, MIN_MOTION_DEG, RAD_COMPANION_MAX, RAD_MAX,
                                    RATE_LIMIT_DEG_S, RATIO_TOLERANCE, SPIKE_FLOOR,
                                    SPIKE_MAD_FACTOR, SPIKE_WINDOW, THRUST_LIMIT_FACTOR,
                                    THRUST_NOISE_N, THRUST_WARN_FRACTION)
from quadtune.data.sidecar import check_sidecar
from quadtune.data.table import Recording, find_gaps

__all__ = ["check_plausible", "validate_recording"]

_DEG_PER_RAD = 180.0 / math.pi
_RATE_PARTNER = {"roll": "p", "pitch": "q", "yaw": "r"}
_COMPANION = {"roll": "roll_sp", "pitch": "pitch_sp", "yaw": "yaw_sp",
              "roll_sp": "roll", "pitch_sp": "pitch", "yaw_sp": "yaw"}


def validate_recording(rec: Recording, *, allow_gaps: bool = False,
                       thrust_noise_n: float = THRUST_NOISE_N,
                       check_angle_units: bool = True) -> Recording:
    """Check a recording's values and sidecar; return it (with ``meta["gaps"]`` if any).

    The checks: at least two rows; every value numeric and finite; ``t`` strictly increasing;
    no step longer than :data:`GAP_FACTOR` median periods unless ``allow_gaps``; commands in
    0..1; thrust not below ``-thrust_noise_n``; angles in degrees; a well-formed sidecar with
    known source, layout and firmware names.

    Angles in radians are recognised by two rules (documented in ``datasets/README.md``):

    1. Angle ``roll``/``pitch``/``yaw`` with its rate column ``p``/``q``/``r``: the least-squares
       ratio of the angle's time derivative to the rate (both lightly smoothed) is computed when
       they correlate (r >= 0.7). A ratio within a factor 2.5 of 1/57.3, with ``max|angle| <= 3.2``,
       means the angle is in radians; a ratio near 57.3 means the rate is in rad/s.
    2. Otherwise (no rate column; always for setpoints), an angle column whose ``max|x| < 0.2``
       while its companion (``roll`` <-> ``roll_sp``) exceeds 5 deg, and whose peak-to-peak
       range is 57.3 times (within a factor 2.5) smaller than the companion's, is in radians.
       A setpoint held at zero while the vehicle is moved by hand is not flagged.

    A genuine recording of small angles in degrees passes both rules: its derivative still
    matches its rate, and without a rate column only a companion of more than 5 deg can flag it.

    Parameters
    ----------
    rec : Recording
        The table as read (any column may still hold text).
    allow_gaps : bool
        Accept time steps longer than :data:`GAP_FACTOR` median periods (listed in
        ``meta["gaps"]`` as ``[t_before, t_after]`` pairs [s]).
    thrust_noise_n : float
        Thrust below ``-thrust_noise_n`` [N] is an error.
    check_angle_units : bool
        Apply the radians rules above.

    Returns
    -------
    Recording
        All columns as floats, ``t`` first.

    Raises
    ------
    InputError
    """
    data, path = rec.data, rec.path
    check_sidecar(rec.meta, rec.sidecar_path or path, rec.path)
    if len(data) < 2:
        raise InputError(f"needs at least 2 data rows, found {len(data)}", path=path)
    if data.columns.has_duplicates:
        dup = sorted({str(c) for c in data.columns[data.columns.duplicated()]})
        raise InputError(f"duplicated column name(s) {', '.join(dup)}", path=path,
                         field=",".join(dup))
    values = {}
    for name in data.columns:
        column = data[name]
        if pd.api.types.is_bool_dtype(column):
            raise InputError(f"expected a number, found {column.iloc[0]!r}", path=path,
                             field=str(name), row=_row(rec, 0))
        if not pd.api.types.is_numeric_dtype(column):
            converted = pd.to_numeric(column, errors="coerce")
            bad = converted.isna() & column.notna()
            first = int(np.argmax(bad.to_numpy())) if bad.any() else None
            if first is not None:
                raise InputError(f"expected a number, found {column.iloc[first]!r}", path=path,
                                 field=str(name), row=_row(rec, first))
            column = converted
        array = column.to_numpy(dtype=float)
        finite = np.isfinite(array)
        if not finite.all():
            first = int(np.argmin(finite))
            found = ("NaN (an empty cell or 'nan')" if np.isnan(array[first])
                     else repr(float(array[first])))
            raise InputError(f"expected a finite number, found {found}", path=path,
                             field=str(name), row=_row(rec, first))
        values[str(name)] = array
    t = values["t"]
    steps = np.diff(t)
    if (steps <= 0).any():
        k = int(np.argmax(steps <= 0)) + 1
        how = "repeats" if steps[k - 1] == 0 else "goes back"
        raise InputError(f"time must be strictly increasing; t {how} from {t[k - 1]!r} s to "
                         f"{t[k]!r} s", path=path, field="t", row=_row(rec, k))
    meta = dict(rec.meta)
    gaps = find_gaps(t)
    if gaps:
        if not allow_gaps:
            k = int(np.argmax(steps > GAP_FACTOR * np.median(steps))) + 1
            raise InputError(
                f"gap in time: t jumps from {t[k - 1]:.6g} s to {t[k]:.6g} s, more than "
                f"{GAP_FACTOR:g} x the median sample period {np.median(steps):.6g} s; pass "
                "allow_gaps=True to keep it (listed in meta['gaps']) or resample_hz to "
                "interpolate over it", path=path, field="t", row=_row(rec, k))
        known = [list(map(float, g)) for g in meta.get("gaps", [])]
        meta["gaps"] = sorted(known + [g for g in gaps if g not in known])
    for name in CMD_COLUMNS:
        if name in values:
            bad = (values[name] < -CMD_TOLERANCE) | (values[name] > 1 + CMD_TOLERANCE)
            if bad.any():
                k = int(np.argmax(bad))
                raise InputError(f"motor command must be in 0..1, found {values[name][k]:.6g}"
                                 " (PWM in microseconds? normalise it)", path=path, field=name,
                                 row=_row(rec, k))
    for name in THRUST_COLUMNS:
        if name in values:
            bad = values[name] < -abs(thrust_noise_n)
            if bad.any():
                k = int(np.argmax(bad))
                raise InputError(
                    f"negative thrust {values[name][k]:.6g} N, below the stand noise "
                    f"-{abs(thrust_noise_n):g} N (thrust_noise_n); check the tare and the sign "
                    "of the load cells", path=path, field=name, row=_row(rec, k))
    if check_angle_units:
        with np.errstate(over="ignore", invalid="ignore"):   # 1e300 is refused later, by name
            _check_angle_units(values, path)
    frame = pd.DataFrame({"t": values["t"], **values})   # t first, one copy of the table
    return Recording(frame, meta, rec.path)


def check_plausible(rec: Recording, *, thrust_range: tuple[float, float],
                    min_duration_s: float = MIN_DURATION_S) -> tuple[str, ...]:
    """Check a validated recording against physics and its vehicle's motors.

    Errors (the data cannot be used): thrust above :data:`THRUST_LIMIT_FACTOR` x the motors'
    maximum, angles beyond :data:`ANGLE_LIMIT_DEG`, rates beyond :data:`RATE_LIMIT_DEG_S`, a
    recording shorter than ``min_duration_s``. Warnings (it may still be usable, but no gains
    should be flashed from it unseen): thrust outside the motor range by more than
    :data:`THRUST_WARN_FRACTION` of it, no motion on any axis (:data:`MIN_MOTION_DEG`), spikes
    (samples more than :data:`SPIKE_MAD_FACTOR` robust standard deviations off the running
    median of :data:`SPIKE_WINDOW` samples).

    Parameters
    ----------
    rec : Recording
        Validated (:func:`validate_recording`): float columns, ``t`` increasing.
    thrust_range : (float, float)
        The vehicle's motor range ``thrust_min, thrust_max`` [N].
    min_duration_s : float
        Shortest usable recording [s].

    Returns
    -------
    tuple of str
        One line per warning, naming the file and the column.

    Raises
    ------
    InputError
        Naming the file, column and row of the first implausible value.
    """
    data, path = rec.data, rec.path
    lo, hi = (float(v) for v in thrust_range)
    name_of = path.name if path is not None else "recording"
    if rec.duration < min_duration_s:
        raise InputError(f"recording of {len(data)} samples spans {rec.duration:.3g} s, shorter "
                         f"than the {min_duration_s:g} s one attitude step and its settling need",
                         path=path, field="t")
    limits = [(c, ANGLE_LIMIT_DEG, "deg") for c in ANGLE_COLUMNS]
    limits += [(c, RATE_LIMIT_DEG_S, "deg/s") for c in RATE_COLUMNS]
    limits += [(c, THRUST_LIMIT_FACTOR * hi, "N") for c in THRUST_COLUMNS]
    limits.append(("throttle", 4 * THRUST_LIMIT_FACTOR * hi, "N"))
    for name, limit, unit in limits:
        if name not in data:
            continue
        x = data[name].to_numpy(float)
        bad = np.abs(x) > limit
        if bad.any():
            k = int(np.argmax(bad))
            what = (f"{THRUST_LIMIT_FACTOR:g} x the motors' maximum {hi:g} N" if unit == "N"
                    else "the physical bound")
            raise InputError(f"implausible value {x[k]:.6g} {unit}: beyond {limit:.6g} {unit} "
                             f"({what}); a unit error or a corrupt sample", path=path,
                             field=name, row=_row(rec, k))
    warnings = []
    slack = THRUST_WARN_FRACTION * (hi - lo)
    for name in THRUST_COLUMNS:
        if name in data:
            x = data[name].to_numpy(float)
            if x.max() > hi + slack or x.min() < lo - slack:
                warnings.append(f"{name_of}: column {name} spans {x.min():.4g}..{x.max():.4g} N, "
                                f"outside the motor range {lo:g}..{hi:g} N of the vehicle file")
    moving = [c for c in ANGLE_COLUMNS if c in data
              and np.ptp(np.unwrap(data[c].to_numpy(float), period=360.0)) >= MIN_MOTION_DEG]
    if any(c in data for c in ANGLE_COLUMNS) and not moving:
        warnings.append(f"{name_of}: no motion: every angle and setpoint column stays within "
                        f"{MIN_MOTION_DEG:g} deg; nothing to identify")
    spiky = [(c, "angle") for c in ANGLE_COLUMNS if c in data and not c.endswith("_sp")]
    spiky += [(c, "rate") for c in ("p", "q", "r") if c in data]
    spiky += [(c, "thrust") for c in THRUST_COLUMNS if c in data]
    for name, kind in spiky:
        x = data[name].to_numpy(float)
        if kind == "angle":
            x = np.unwrap(x, period=360.0)
        floor = SPIKE_FLOOR[kind] * ((hi - lo) if kind == "thrust" else 1.0)
        rows = _spikes(x, floor)
        if rows.size:
            warnings.append(f"{name_of}: column {name} has {rows.size} spike(s) (first at row "
                            f"{_row(rec, int(rows[0]))}, {x[rows[0]]:.4g}) that the fit would "
                            "chase; check the sensor or cut them out")
    return tuple(warnings)


def _spikes(x: np.ndarray, floor: float) -> np.ndarray:
    """Indices of samples far from the running median (robust MAD test)."""
    half = SPIKE_WINDOW // 2
    if x.size < SPIKE_WINDOW:
        return np.array([], dtype=int)
    padded = np.pad(x, half, mode="edge")
    median = np.median(np.lib.stride_tricks.sliding_window_view(padded, SPIKE_WINDOW), axis=1)
    residual = x - median
    sigma = 1.4826 * float(np.median(np.abs(residual - np.median(residual))))
    return np.flatnonzero(np.abs(residual) > max(SPIKE_MAD_FACTOR * sigma, floor))


def _check_angle_units(values: dict[str, np.ndarray], path) -> None:
    t = values["t"]
    decided = set()
    for angle, rate in _RATE_PARTNER.items():
        if angle not in values or rate not in values:
            continue
        decided.add(angle)
        ratio = _derivative_ratio(t, values[angle], values[rate])
        if ratio is None:
            continue
        peak = float(np.max(np.abs(values[angle])))
        near_rad = 1 / (_DEG_PER_RAD * RATIO_TOLERANCE) <= ratio <= RATIO_TOLERANCE / _DEG_PER_RAD
        if near_rad and peak <= RAD_MAX:
            raise InputError(
                f"angle looks like radians: max |{angle}| = {peak:.3g} while its rate '{rate}' "
                f"[deg/s] implies {1.0 / ratio:.3g}x larger motion (57.3x for radians);"
                f" expected degrees, multiply by {_DEG_PER_RAD:.4f}", path=path, field=angle)
        if _DEG_PER_RAD / RATIO_TOLERANCE <= ratio <= _DEG_PER_RAD * RATIO_TOLERANCE:
            raise InputError(
                f"rate looks like rad/s: '{angle}' [deg] changes {ratio:.3g}x faster than "
                f"'{rate}' says (57.3x for rad/s); expected deg/s, multiply by "
                f"{_DEG_PER_RAD:.4f}", path=path, field=rate)
    for angle, companion in _COMPANION.items():
        if angle in decided or angle not in values or companion not in values:
            continue
        x, c = values[angle], values[companion]
        span_x, span_c = float(np.ptp(x)), float(np.ptp(c))
        scale = span_c / span_x if span_x > 0 else math.inf
        if (np.max(np.abs(x)) < RAD_COMPANION_MAX and np.max(np.abs(c)) > DEG_COMPANION_MIN
                and _DEG_PER_RAD / RATIO_TOLERANCE <= scale <= _DEG_PER_RAD * RATIO_TOLERANCE):
            raise InputError(
                f"angle looks like radians: max |{angle}| = {np.max(np.abs(x)):.3g} while "
                f"'{companion}' reaches {np.max(np.abs(c)):.3g} deg; expected degrees, multiply "
                f"by {_DEG_PER_RAD:.4f}", path=path, field=angle)


def _derivative_ratio(t: np.ndarray, angle: np.ndarray, rate: np.ndarray) -> float | None:
    """Least-squares ratio d(angle)/dt : rate, or None when the two do not correlate."""
    if t.size < 5 or np.std(angle) == 0 or np.std(rate) == 0:
        return None
    angle = np.unwrap(angle, period=360.0)            # yaw may wrap at +-180 deg
    width = max(1, int(round(DERIVATIVE_SMOOTHING_S / float(np.median(np.diff(t))))))
    width = min(width, max(1, t.size // 5))
    kernel = np.ones(width) / width
    smooth_angle = np.convolve(angle, kernel, mode="same")
    smooth_rate = np.convolve(rate, kernel, mode="same")
    inner = slice(width, t.size - width) if t.size > 4 * width else slice(None)
    slope = np.gradient(smooth_angle, t)[inner]
    rate_in = smooth_rate[inner]
    if slope.size < 3 or np.std(slope) == 0 or np.std(rate_in) == 0:
        return None
    if np.corrcoef(slope, rate_in)[0, 1] < MIN_CORRELATION:
        return None
    return float(np.dot(slope, rate_in) / np.dot(rate_in, rate_in))


def _row(rec: Recording, index: int) -> int:
    """User-facing row number of data row ``index`` (0-based)."""
    if rec.path is not None and rec.path.suffix.lower() == ".csv":
        return index + 2                               # header is line 1
    return index + 1
