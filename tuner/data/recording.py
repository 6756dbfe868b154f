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
"""

from __future__ import annotations

import csv
import dataclasses
import io
import math
import os
import tempfile
import tomllib
import warnings
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import tomli_w

from quadtune.model.controller import AXES, GAIN_NAMES
from quadtune.model.errors import InputError
from quadtune.model.geometry import LAYOUTS

__all__ = [
    "ANGLE_COLUMNS", "CANONICAL_UNITS", "CMD_COLUMNS", "FIRMWARES", "G_PER_BIT", "GAP_FACTOR",
    "GRAMS_FORCE_TO_N", "LOAD_COLUMNS", "RATE_COLUMNS", "Recording", "SOURCES", "THRUST_COLUMNS",
    "find_gaps", "load_recording", "loads_to_thrust", "replace_meta", "sidecar_path",
    "stand_settings", "tema", "validate_recording", "with_stand_thrust",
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

SOURCES = ("generated", "stand", "px4_ulog", "betaflight_blackbox", "rcbenchmark")
"""Allowed values of ``[recording].source``."""
FIRMWARES = ("px4", "betaflight", "ardupilot", "quadtune")
"""Allowed values of ``[fc].firmware``."""
GAIN_KEYS = tuple(dict.fromkeys(name.split(".", 1)[1] for name in GAIN_NAMES))
"""Allowed keys of ``[fc.gains.<axis>]`` (owned by :mod:`model.controller`)."""

G_PER_BIT = 0.0579625
"""Resolution of one stand load cell [g/bit] (paper, 16-bit ADC)."""
GRAMS_FORCE_TO_N = 9.80665e-3
"""One gram-force in newtons."""
GAP_FACTOR = 3.0
"""A time step longer than this many median sample periods is a gap."""
DEFAULT_CELLS = ((1, 2), (3, 4), (5, 6), (7, 8))
"""Load cells summed per motor (1-based sensor numbers)."""

_DEG_PER_RAD = 180.0 / math.pi
_RAD_MAX = 3.2                   # |angle| of any angle in radians stays below pi
_RAD_COMPANION_MAX = 0.2         # angle "below 0.2" while its companion exceeds ...
_DEG_COMPANION_MIN = 5.0         # ... 5 deg: radians
_RATIO_TOLERANCE = 2.5           # accepted factor around 1/57.3 (or 57.3) for the rate test
_MIN_CORRELATION = 0.7           # angle derivative and rate must agree this well to judge units
_RATE_PARTNER = {"roll": "p", "pitch": "q", "yaw": "r"}
_COMPANION = {"roll": "roll_sp", "pitch": "pitch_sp", "yaw": "yaw_sp",
              "roll_sp": "roll", "pitch_sp": "pitch", "yaw_sp": "yaw"}
_CMD_TOLERANCE = 1e-3
# pandas < 3 parses floats fast but up to 1 ulp off unless asked; pandas 3 is exact by default
_PRECISE_FLOATS = ({"float_precision": "round_trip"} if int(pd.__version__.split(".")[0]) < 3
                   else {})
_DATA_SUFFIXES = (".csv", ".parquet", ".pq")


# --------------------------------------------------------------------------------------------
# The Recording
# --------------------------------------------------------------------------------------------

@dataclass(frozen=True, eq=False)
class Recording:
    """A validated table of time series and its sidecar metadata.

    Build one with :func:`load_recording` (which validates) or directly from a DataFrame;
    treat ``data`` as read-only, every method returns a new Recording.

    Attributes
    ----------
    data : pandas.DataFrame
        One row per sample, column ``t`` [s] first; units as in :data:`CANONICAL_UNITS`.
    meta : dict
        The sidecar as a nested dict (``meta["fc"]["loop_rate_hz"]``); keys added by quadtune
        (``gaps``, ``resample_hz``, ``segment_s``) are documented in ``datasets/README.md``.
    path : pathlib.Path or None
        The data file this recording was read from, or None.
    """

    data: pd.DataFrame
    meta: dict = field(default_factory=dict)
    path: Path | None = None

    def __post_init__(self):
        if not isinstance(self.data, pd.DataFrame):
            raise TypeError(f"Recording.data must be a pandas DataFrame, got {type(self.data)}")
        if "t" not in self.data.columns:
            raise InputError(f"no time column 't' [s]; columns found: {_names(self.data.columns)}",
                             path=self.path, field="t")
        object.__setattr__(self, "meta", _plain(dict(self.meta)))
        if self.path is not None:
            object.__setattr__(self, "path", Path(self.path))

    # ---- columns ---------------------------------------------------------------------------
    @property
    def t(self) -> np.ndarray:
        """Sample times [s] as a float array."""
        return self.data["t"].to_numpy(dtype=float)

    @property
    def dt(self) -> float:
        """Median sample period [s] (NaN for fewer than two samples)."""
        t = self.t
        return float(np.median(np.diff(t))) if t.size > 1 else float("nan")

    @property
    def duration(self) -> float:
        """Time from the first to the last sample [s]."""
        t = self.t
        return float(t[-1] - t[0]) if t.size else 0.0

    @property
    def columns(self) -> tuple[str, ...]:
        """Column names (``t`` first once validated)."""
        return tuple(str(c) for c in self.data.columns)

    @property
    def sidecar_path(self) -> Path | None:
        """The TOML sidecar beside :attr:`path`, or None."""
        return None if self.path is None else sidecar_path(self.path)

    def has(self, column: str) -> bool:
        """Whether the recording has ``column``."""
        return column in self.data.columns

    def require(self, columns: Iterable[str] | str, purpose: str = "this use") -> "Recording":
        """Check that the recording has ``columns``; return ``self`` for chaining.

        Parameters
        ----------
        columns : iterable of str or str
            Column names needed.
        purpose : str
            What they are needed for, quoted in the error message.

        Raises
        ------
        InputError
            Listing the missing columns and the columns found.
        """
        wanted = [columns] if isinstance(columns, str) else list(columns)
        missing = [c for c in wanted if c not in self.data.columns]
        if missing:
            with_units = ", ".join(f"{c} [{CANONICAL_UNITS.get(c, '?')}]" for c in missing)
            raise InputError(f"{purpose} needs column(s) {with_units}; columns found: "
                             f"{_names(self.data.columns)}", path=self.path,
                             field=",".join(missing))
        return self

    def require_meta(self, dotted: str, purpose: str = "this use") -> Any:
        """Return the sidecar value at ``dotted`` (e.g. ``"vehicle.layout"``) or raise.

        Raises
        ------
        InputError
            With ``field=dotted`` when the sidecar has no such value.
        """
        node: Any = self.meta
        for part in dotted.split("."):
            if not isinstance(node, Mapping) or part not in node:
                raise InputError(f"{purpose} needs '{dotted}' in the sidecar, which lacks it",
                                 path=self.sidecar_path or self.path, field=dotted)
            node = node[part]
        return node

    # ---- sidecar helpers -------------------------------------------------------------------
    @property
    def layout(self) -> str | None:
        """Motor numbering from ``[vehicle].layout``, or None."""
        return self.meta.get("vehicle", {}).get("layout")

    def vehicle_path(self) -> Path | None:
        """Resolve ``[vehicle].file`` relative to the sidecar; None when it is not given.

        Raises
        ------
        InputError
            When the file is relative but the recording has no path, or does not exist.
        """
        name = self.meta.get("vehicle", {}).get("file")
        if name is None:
            return None
        where = Path(name).expanduser()
        if not where.is_absolute():
            if self.path is None:
                raise InputError(f"cannot resolve the relative vehicle file '{name}': the "
                                 "recording has no path", field="vehicle.file")
            where = self.path.parent / where
        where = Path(os.path.normpath(os.path.abspath(where)))
        if not where.is_file():
            raise InputError(f"vehicle file '{name}' not found (looked for {where})",
                             path=self.sidecar_path, field="vehicle.file")
        return where

    def vehicle_inline(self) -> dict | None:
        """The inline vehicle table ``[vehicle.inline]``, or None."""
        inline = self.meta.get("vehicle", {}).get("inline")
        return None if inline is None else dict(inline)

    # ---- new recordings --------------------------------------------------------------------
    def segment(self, t0: float, t1: float) -> "Recording":
        """Samples with ``t0 <= t <= t1`` [s] (times are kept, not shifted).

        Raises
        ------
        InputError
            If ``t0 >= t1`` or no sample falls inside.
        """
        if not t0 < t1:
            raise InputError(f"segment needs t0 < t1, got {t0} and {t1}", path=self.path,
                             field="t")
        t = self.t
        keep = (t >= t0) & (t <= t1)
        if not keep.any():
            raise InputError(f"no samples between {t0} s and {t1} s; the recording spans "
                             f"{t[0]:.6g}..{t[-1]:.6g} s", path=self.path, field="t")
        meta = dict(self.meta)
        meta["segment_s"] = [float(t0), float(t1)]
        return Recording(self.data.loc[keep].reset_index(drop=True), meta, self.path)

    def resample(self, rate_hz: float) -> "Recording":
        """Linear interpolation of every column onto a uniform grid of ``rate_hz`` [Hz].

        The grid starts at the first sample and ends at or before the last. Gaps are interpolated
        over and listed in ``meta["gaps"]``.
        """
        rate_hz = float(rate_hz)
        if not (math.isfinite(rate_hz) and rate_hz > 0):
            raise InputError(f"resample rate must be a positive number of Hz, got {rate_hz}",
                             path=self.path, field="resample_hz")
        t = self.t
        n = int(math.floor((t[-1] - t[0]) * rate_hz * (1 + 1e-12))) + 1
        if n < 2:
            raise InputError(f"resampling {t[-1] - t[0]:.6g} s at {rate_hz:g} Hz leaves fewer "
                             "than 2 samples; choose a higher rate", path=self.path,
                             field="resample_hz")
        grid = t[0] + np.arange(n) / rate_hz
        columns = {"t": grid}
        for name in self.data.columns:
            if name == "t":
                continue
            values = self.data[name].to_numpy(dtype=float)
            wraps = name in ANGLE_COLUMNS and np.any(np.abs(np.diff(values)) > 180.0)
            if wraps:                                  # interpolate +-180 deg wraps the short way
                values = np.unwrap(values, period=360.0)
            resampled = np.interp(grid, t, values)
            if wraps:
                resampled = (resampled + 180.0) % 360.0 - 180.0
            columns[name] = resampled
        meta = dict(self.meta)
        known = [list(map(float, g)) for g in meta.get("gaps", [])]
        gaps = known + [g for g in find_gaps(t) if g not in known]
        if gaps:
            meta["gaps"] = sorted(gaps)
        meta["resample_hz"] = rate_hz
        return Recording(pd.DataFrame(columns), meta, self.path)

    def to_dict(self) -> dict:
        """``{"path": str or None, "meta": dict, "data": {column: list}}``, JSON-ready."""
        return {"path": None if self.path is None else str(self.path),
                "meta": _plain(self.meta),
                "data": {str(c): self.data[c].to_numpy().tolist() for c in self.data.columns}}

    def to_pandas(self) -> pd.DataFrame:
        """A copy of :attr:`data`."""
        return self.data.copy()

    # ---- writing ---------------------------------------------------------------------------
    def save(self, path: str | os.PathLike, *, overwrite: bool = False,
             float_format: str | None = None) -> Path:
        """Write the table and its sidecar atomically; return the data path.

        Each file is written to a temporary file in the target folder and moved into place with
        :func:`os.replace`, so a reader never sees half a file.

        Parameters
        ----------
        path : path-like
            ``*.csv`` or ``*.parquet``; the sidecar goes beside it as ``*.toml``.
        overwrite : bool
            Replace existing files. The file this recording was read from (and its sidecar) is
            never replaced.
        float_format : str, optional
            printf-style format for CSV floats (e.g. ``"%.7g"``); default: shortest exact repr.

        Raises
        ------
        InputError
            Unsupported suffix, a target that is the input, or existing files without
            ``overwrite``.
        """
        target = Path(path)
        suffix = target.suffix.lower()
        if suffix not in _DATA_SUFFIXES:
            raise InputError(f"cannot save as '{target.suffix}', expected one of "
                             f"{', '.join(_DATA_SUFFIXES)}", path=target)
        side = sidecar_path(target)
        if self.path is not None:
            sources = {_same_file_key(self.path), _same_file_key(sidecar_path(self.path))}
            for out in (target, side):
                if _same_file_key(out) in sources:
                    raise InputError("refusing to overwrite the recording's own input file; "
                                     "save under another name", path=out)
        if not overwrite:
            for out in (target, side):
                if out.exists():
                    raise InputError("file exists; pass overwrite=True to replace it", path=out)
        target.parent.mkdir(parents=True, exist_ok=True)
        frame = self.data[["t"] + [c for c in self.data.columns if c != "t"]]
        if suffix == ".csv":
            text = frame.to_csv(index=False, lineterminator="\n", float_format=float_format)
            data_tmp = _write_temp(target, text.encode("utf-8"))
        else:
            buffer = io.BytesIO()
            try:
                frame.to_parquet(buffer, index=False)
            except ImportError as exc:
                raise InputError(f"writing Parquet needs pyarrow ({exc}); save as .csv or "
                                 "`pip install pyarrow`", path=target) from None
            data_tmp = _write_temp(target, buffer.getvalue())
        try:
            side_tmp = _write_temp(side, tomli_w.dumps(_toml_ready(self.meta)).encode("utf-8"))
        except BaseException:
            data_tmp.unlink(missing_ok=True)
            raise
        os.replace(data_tmp, target)
        os.replace(side_tmp, side)
        return target


# --------------------------------------------------------------------------------------------
# Loading and validation
# --------------------------------------------------------------------------------------------

def sidecar_path(data_path: str | os.PathLike) -> Path:
    """The sidecar of a data file: same folder and stem, suffix ``.toml``."""
    return Path(data_path).with_suffix(".toml")


def load_recording(path: str | os.PathLike, *, resample_hz: float | None = None,
                   allow_gaps: bool = False, thrust_noise_n: float = 0.02,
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
    data_path = _data_path(Path(path))
    meta = _read_sidecar(sidecar_path(data_path))
    frame = _read_table(data_path)
    rec = Recording(frame, meta, data_path)
    rec = validate_recording(rec, allow_gaps=allow_gaps or resample_hz is not None,
                             thrust_noise_n=thrust_noise_n, check_angle_units=check_angle_units)
    if resample_hz is not None:
        rec = rec.resample(resample_hz)
    return rec


def validate_recording(rec: Recording, *, allow_gaps: bool = False, thrust_noise_n: float = 0.02,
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

    Raises
    ------
    InputError
    """
    data, path = rec.data, rec.path
    _check_sidecar(rec.meta, rec.sidecar_path or path, rec.path)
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
            bad = (values[name] < -_CMD_TOLERANCE) | (values[name] > 1 + _CMD_TOLERANCE)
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
        _check_angle_units(values, path)
    frame = pd.DataFrame(values)
    frame = frame[["t"] + [c for c in frame.columns if c != "t"]]
    return Recording(frame, meta, rec.path)


def find_gaps(t: np.ndarray) -> list[list[float]]:
    """Time steps longer than :data:`GAP_FACTOR` median periods as ``[t_before, t_after]`` [s]."""
    t = np.asarray(t, dtype=float)
    if t.size < 3:
        return []
    steps = np.diff(t)
    where = np.flatnonzero(steps > GAP_FACTOR * np.median(steps))
    return [[float(t[k]), float(t[k + 1])] for k in where]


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
        near_rad = 1 / (_DEG_PER_RAD * _RATIO_TOLERANCE) <= ratio <= _RATIO_TOLERANCE / _DEG_PER_RAD
        if near_rad and peak <= _RAD_MAX:
            raise InputError(
                f"angle looks like radians: max |{angle}| = {peak:.3g} while its rate '{rate}' "
                f"[deg/s] implies {1.0 / ratio:.3g}x larger motion (57.3x for radians);"
                f" expected degrees, multiply by {_DEG_PER_RAD:.4f}", path=path, field=angle)
        if _DEG_PER_RAD / _RATIO_TOLERANCE <= ratio <= _DEG_PER_RAD * _RATIO_TOLERANCE:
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
        if (np.max(np.abs(x)) < _RAD_COMPANION_MAX and np.max(np.abs(c)) > _DEG_COMPANION_MIN
                and _DEG_PER_RAD / _RATIO_TOLERANCE <= scale <= _DEG_PER_RAD * _RATIO_TOLERANCE):
            raise InputError(
                f"angle looks like radians: max |{angle}| = {np.max(np.abs(x)):.3g} while "
                f"'{companion}' reaches {np.max(np.abs(c)):.3g} deg; expected degrees, multiply "
                f"by {_DEG_PER_RAD:.4f}", path=path, field=angle)


def _derivative_ratio(t: np.ndarray, angle: np.ndarray, rate: np.ndarray) -> float | None:
    """Least-squares ratio d(angle)/dt : rate, or None when the two do not correlate."""
    if t.size < 5 or np.std(angle) == 0 or np.std(rate) == 0:
        return None
    angle = np.unwrap(angle, period=360.0)            # yaw may wrap at +-180 deg
    width = max(1, int(round(0.02 / float(np.median(np.diff(t))))))
    width = min(width, max(1, t.size // 5))
    kernel = np.ones(width) / width
    smooth_angle = np.convolve(angle, kernel, mode="same")
    smooth_rate = np.convolve(rate, kernel, mode="same")
    inner = slice(width, t.size - width) if t.size > 4 * width else slice(None)
    slope = np.gradient(smooth_angle, t)[inner]
    rate_in = smooth_rate[inner]
    if slope.size < 3 or np.std(slope) == 0 or np.std(rate_in) == 0:
        return None
    if np.corrcoef(slope, rate_in)[0, 1] < _MIN_CORRELATION:
        return None
    return float(np.dot(slope, rate_in) / np.dot(rate_in, rate_in))


def _row(rec: Recording, index: int) -> int:
    """User-facing row number of data row ``index`` (0-based)."""
    if rec.path is not None and rec.path.suffix.lower() == ".csv":
        return index + 2                               # header is line 1
    return index + 1


def _data_path(path: Path) -> Path:
    if path.suffix.lower() == ".toml":
        for suffix in _DATA_SUFFIXES:
            if path.with_suffix(suffix).is_file():
                return path.with_suffix(suffix)
        raise InputError("no data table beside this sidecar (looked for "
                         f"{', '.join(path.with_suffix(s).name for s in _DATA_SUFFIXES)})",
                         path=path)
    if not path.exists():
        raise InputError("file not found", path=path)
    if not path.is_file():
        raise InputError("not a file", path=path)
    return path


def _read_table(path: Path) -> pd.DataFrame:
    suffix = path.suffix.lower()
    if suffix in (".parquet", ".pq"):
        try:
            frame = pd.read_parquet(path)
        except ImportError as exc:
            raise InputError(f"reading Parquet needs pyarrow ({exc}); `pip install pyarrow` "
                             "or convert to CSV", path=path) from None
        except Exception as exc:                         # pyarrow raises many types
            raise InputError(f"not a readable Parquet file ({exc})", path=path) from None
        frame.columns = [str(c).strip() for c in frame.columns]
        return frame
    try:
        raw = path.read_bytes()
    except OSError as exc:
        raise InputError(f"cannot read the file ({exc.strerror or exc})", path=path) from None
    try:
        text = raw.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        raise InputError(f"not UTF-8 text (byte {exc.start}); expected a CSV table",
                         path=path) from None
    if "\x00" in text:
        raise InputError("contains NUL bytes; expected a CSV text table", path=path)
    if not text.strip():
        raise InputError("file is empty; expected a header line with the column names "
                         "(at least 't') and data rows", path=path)
    text = text.rstrip() + "\n"                       # trailing blank lines are no rows
    header = _read_header(text, path)
    if "t" not in header:
        hint = ""
        if {"cmd", "thrust"} <= set(header):
            hint = (" (this looks like a motor-curve table: read it with "
                    "quadtune.data.importers.read_rcbench)")
        raise InputError(f"no time column 't' [s]; columns found: {_names(header)}{hint}",
                         path=path, field="t")
    try:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always", pd.errors.ParserWarning)
            frame = pd.read_csv(io.StringIO(text), skip_blank_lines=False, index_col=False,
                                skipinitialspace=True, **_PRECISE_FLOATS)
    except (pd.errors.ParserError, ValueError) as exc:
        _check_field_counts(text, len(header), path)
        raise InputError(f"not a well-formed CSV table ({str(exc).strip()})", path=path) from None
    if caught or frame.shape[1] != len(header) or frame.isna().to_numpy().any():
        _check_field_counts(text, len(header), path)   # only files with a problem pay for this
    frame.columns = header
    return frame


def _check_field_counts(text: str, expected: int, path: Path) -> None:
    """Raise for the first line whose number of fields differs from the header's."""
    for line, fields in enumerate(csv.reader(io.StringIO(text)), start=1):
        if len(fields) != expected:
            found = "an empty line" if not fields else f"{len(fields)} field(s)"
            raise InputError(f"expected {expected} comma-separated fields as in the header, "
                             f"found {found}", path=path, row=line)


def _read_header(text: str, path: Path) -> list[str]:
    first_line = text.splitlines()[0] if text.splitlines() else ""
    try:
        header = next(csv.reader([first_line]))
    except (csv.Error, StopIteration) as exc:
        raise InputError(f"cannot read the header line ({exc})", path=path, row=1) from None
    header = [h.strip() for h in header]
    for k, name in enumerate(header, start=1):
        if not name:
            raise InputError(f"column {k} of the header has no name", path=path, row=1)
    seen = set()
    for name in header:
        if name in seen:
            raise InputError(f"column name '{name}' appears twice in the header", path=path,
                             field=name, row=1)
        seen.add(name)
    return header


def _read_sidecar(path: Path) -> dict:
    if not path.exists():
        return {}
    try:
        text = path.read_bytes().decode("utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(f"cannot read the sidecar as UTF-8 text ({exc})", path=path) from None
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise InputError(f"sidecar is not valid TOML: {exc}", path=path) from None


# --------------------------------------------------------------------------------------------
# Sidecar schema
# --------------------------------------------------------------------------------------------

def _check_sidecar(meta: dict, path, data_path) -> None:
    """Check the types and names of the tables the format defines; others pass through."""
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
            Recording(pd.DataFrame({"t": []}), meta, data_path).vehicle_path()
    if "inline" in vehicle and not isinstance(vehicle["inline"], Mapping):
        fail("vehicle.inline", f"expected a table, found {vehicle['inline']!r}")

    fc = table("fc")
    if "firmware" in fc and fc["firmware"] not in FIRMWARES:
        fail("fc.firmware", f"unknown firmware {fc['firmware']!r}, expected one of "
             f"{', '.join(FIRMWARES)}")
    if "loop_rate_hz" in fc:
        number("fc.loop_rate_hz", fc["loop_rate_hz"], positive=True)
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
        _check_cells(stand["cells"], path)
    if "tema_alpha" in stand:
        number("stand.tema_alpha", stand["tema_alpha"], positive=True)
        if stand["tema_alpha"] > 1:
            fail("stand.tema_alpha", f"expected 0 < alpha <= 1, found {stand['tema_alpha']!r}")

    if "gaps" in meta:
        gaps = meta["gaps"]
        if not isinstance(gaps, list) or not all(isinstance(g, list) and len(g) == 2
                                                 for g in gaps):
            fail("gaps", f"expected a list of [t_before, t_after] pairs, found {gaps!r}")


def _check_cells(cells, path) -> tuple[tuple[int, ...], ...]:
    ok = (isinstance(cells, (list, tuple)) and len(cells) == 4
          and all(isinstance(c, (list, tuple)) and len(c) >= 1
                  and all(isinstance(k, (int, np.integer)) and not isinstance(k, bool)
                          and 1 <= k <= 8 for k in c) for c in cells))
    if not ok:
        raise InputError(f"expected 4 lists of load-cell numbers 1..8 (one list per motor), "
                         f"found {cells!r}", path=path, field="stand.cells")
    return tuple(tuple(int(k) for k in c) for c in cells)


# --------------------------------------------------------------------------------------------
# Stand channels
# --------------------------------------------------------------------------------------------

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
    cells = _check_cells(cells, path)
    needed = sorted({k for motor in cells for k in motor})
    missing = [f"load_{k}" for k in needed if f"load_{k}" not in frame.columns]
    if missing:
        raise InputError(f"load-cell thrust needs column(s) {', '.join(missing)} [ADC counts]; "
                         f"columns found: {_names(frame.columns)}", path=path,
                         field=",".join(missing))
    thrust = np.zeros((len(frame), 4))
    for motor, sensors in enumerate(cells):
        for k in sensors:
            counts = frame[f"load_{k}"].to_numpy(dtype=float)
            thrust[:, motor] += (counts - zero[k - 1]) * resolution[k - 1] * GRAMS_FORCE_TO_N
    if tema_alpha is not None:
        thrust = tema(thrust, tema_alpha)
    return pd.DataFrame(thrust, columns=list(THRUST_COLUMNS), index=frame.index)


def stand_settings(meta: Mapping) -> dict:
    """Keyword arguments of :func:`loads_to_thrust` from a sidecar's ``[stand]`` table."""
    stand = meta.get("stand", {})
    settings = {}
    for key in ("g_per_bit", "tare", "cells", "tema_alpha"):
        if key in stand:
            settings[key] = stand[key]
    return settings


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


# --------------------------------------------------------------------------------------------
# Small helpers
# --------------------------------------------------------------------------------------------

def _names(columns: Iterable) -> str:
    names = [str(c) for c in columns]
    return ", ".join(names) if names else "(none)"


def _plain(value):
    """Numpy scalars and tuples to plain Python, recursively."""
    if isinstance(value, Mapping):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    if isinstance(value, np.ndarray):
        return [_plain(v) for v in value.tolist()]
    if isinstance(value, np.bool_):
        return bool(value)
    if isinstance(value, np.integer):
        return int(value)
    if isinstance(value, np.floating):
        return float(value)
    if isinstance(value, Path):
        return str(value)
    return value


def _toml_ready(value):
    """Drop None values (TOML has no null) after :func:`_plain`."""
    value = _plain(value)
    if isinstance(value, dict):
        return {k: _toml_ready(v) for k, v in value.items() if v is not None}
    if isinstance(value, list):
        return [_toml_ready(v) for v in value if v is not None]
    return value


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def _same_file_key(path: Path):
    return os.path.normcase(os.path.abspath(os.path.realpath(path)))


def _write_temp(final: Path, payload: bytes) -> Path:
    """Write ``payload`` to a new temporary file beside ``final``; return its path."""
    final.parent.mkdir(parents=True, exist_ok=True)
    handle, name = tempfile.mkstemp(prefix=f".{final.name}.", suffix=".tmp", dir=final.parent)
    try:
        os.chmod(name, 0o666 & ~_umask())            # mkstemp makes 0600; use the usual mode
        with os.fdopen(handle, "wb") as out:
            out.write(payload)
            out.flush()
            os.fsync(out.fileno())
    except BaseException:
        Path(name).unlink(missing_ok=True)
        raise
    return Path(name)


def replace_meta(rec: Recording, **tables) -> Recording:
    """A copy of ``rec`` with sidecar tables updated: ``replace_meta(rec, recording={...})``."""
    meta = {k: (dict(v) if isinstance(v, Mapping) else v) for k, v in rec.meta.items()}
    for name, value in tables.items():
        if isinstance(value, Mapping) and isinstance(meta.get(name), Mapping):
            meta[name] = {**meta[name], **value}
        else:
            meta[name] = value
    return dataclasses.replace(rec, meta=meta)
