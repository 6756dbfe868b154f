"""RCbenchmark / Tyto Robotics thrust-stand CSV exports -> motor-curve tables and fits.

A stand export has one row per sample or per averaged step, with units in the column names:
``Time (s)``, ``ESC signal (µs)``, ``Thrust (gf)``, ``Torque (N·m)``, ``Voltage (V)``,
``Current (A)``, ``Motor Electrical Speed (RPM)``, ... Steady-state rows do not form a time
series (their times may repeat or go back), so the result is a :class:`MotorCurveTable`, not a
:class:`~quadtune.data.recording.Recording`. :func:`thrust_curve_fit` turns it into the thrust curve
``T(cmd)``, the thrust and torque coefficients and ``C_M = torque / thrust`` [m].
"""

from __future__ import annotations

import io
import logging
import math
import os
import re
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd
import tomli_w

from quadtune.model.errors import InputError

from quadtune.data.atomic import write_bytes
from quadtune.data.columns import GRAMS_FORCE_TO_N
from quadtune.data.defaults import (ESC_RANGE_US, MIN_THRUST_FRACTION, MIN_THRUST_N,
                                    SLOPE_GRID_POINTS, TORQUE_CORRELATION_MIN)
from quadtune.data.importers.registry import Importer, check_input_file, register
from quadtune.data.sidecar import sidecar_path

__all__ = ["IMPORTER", "MOTOR_CURVE_COLUMNS", "MotorCurveTable", "ThrustCurveFit",
           "import_rcbench", "is_rcbench_csv", "read_rcbench", "thrust_curve_fit"]

_log = logging.getLogger(__name__)

MOTOR_CURVE_COLUMNS = {
    "cmd": "1", "esc_us": "us", "thrust": "N", "torque": "N m", "voltage": "V",
    "current": "A", "rpm": "1/min", "t_logged": "s",
}
"""Columns of a motor-curve table and their units (``cmd`` and ``thrust`` always present)."""

_THRUST_TO_N = {"gf": GRAMS_FORCE_TO_N, "g": GRAMS_FORCE_TO_N, "kgf": 9.80665, "kg": 9.80665,
                "n": 1.0, "lbf": 4.4482216152605, "ozf": 0.27801385095378125}
_TORQUE_TO_NM = {"n·m": 1.0, "n.m": 1.0, "nm": 1.0, "n m": 1.0, "n*m": 1.0,
                 "kgf·m": 9.80665, "kgf.m": 9.80665, "lbf·ft": 1.3558179483314004,
                 "lbf.ft": 1.3558179483314004, "lbf·in": 0.1129848290276167,
                 "ozf·in": 0.007061551814226, "ozf.in": 0.007061551814226}
_HEADER = re.compile(r"^\s*(?P<name>[^()]+?)\s*\((?P<unit>[^()]*)\)\s*$")
_OPTIONAL = {"voltage": ("Voltage", {"v": 1.0}), "current": ("Current", {"a": 1.0}),
             "t_logged": ("Time", {"s": 1.0}),
             "rpm": ("Motor Electrical Speed", {"rpm": 1.0})}


@dataclass(frozen=True, eq=False)
class MotorCurveTable:
    """Steady-state motor measurements from a single-motor thrust stand.

    Attributes
    ----------
    data : pandas.DataFrame
        Columns of :data:`MOTOR_CURVE_COLUMNS` that the export had: ``cmd`` [0..1] (ESC pulse
        normalised with ``esc_range_us``), ``esc_us`` [us], ``thrust`` [N], ``torque`` [N m]
        (sign as logged: it follows the spin direction), ``voltage`` [V], ``current`` [A],
        ``rpm`` [1/min] (the export's "Motor Electrical Speed", which the stand software already
        divides by the pole pairs), ``t_logged`` [s] (as exported, not monotonic).
    meta : dict
        ``[recording]`` (source ``rcbenchmark``, kind ``motor_curve``, origin, rows dropped) and,
        once fitted and saved, ``[motor_curve]``.
    path : pathlib.Path or None
        The file read.
    """

    data: pd.DataFrame
    meta: dict = field(default_factory=dict)
    path: Path | None = None

    @property
    def columns(self) -> tuple[str, ...]:
        """Column names."""
        return tuple(self.data.columns)

    def save(self, path: str | os.PathLike, *, overwrite: bool = False,
             fit: "ThrustCurveFit | None" = None) -> Path:
        """Write the table as CSV and a TOML sidecar (``[motor_curve]`` = ``fit``) atomically.

        Raises
        ------
        InputError
            If a target exists and ``overwrite`` is false, or is the file that was read.
        """
        target = Path(path)
        side = sidecar_path(target)
        for out in (target, side):
            if self.path is not None and out.resolve() == self.path.resolve():
                raise InputError("refusing to overwrite the input file", path=out)
            if out.exists() and not overwrite:
                raise InputError("file exists; pass overwrite=True to replace it", path=out,
                                 field="overwrite")
        meta = {k: (dict(v) if isinstance(v, dict) else v) for k, v in self.meta.items()}
        if fit is not None:
            meta["motor_curve"] = {k: v for k, v in fit.to_dict().items() if v is not None}
        target.parent.mkdir(parents=True, exist_ok=True)
        write_bytes(target, self.data.to_csv(index=False, lineterminator="\n").encode("utf-8"))
        write_bytes(side, tomli_w.dumps(meta).encode("utf-8"))
        return target


@dataclass(frozen=True, kw_only=True)
class ThrustCurveFit:
    """Thrust and torque of one motor against its command, fitted by least squares.

    Attributes
    ----------
    coefficients : tuple of float
        ``(c0, c1, c2)`` [N] of ``T = c0 + c1 cmd + c2 cmd^2``, fitted where the motor produces
        thrust (``cmd >= cmd_start``).
    k_thrust_n : float
        ``k`` [N] of the pure quadratic ``T = k cmd^2`` (the thrust at ``cmd = 1`` under it).
    thrust_max_n : float
        Quadratic fit evaluated at ``cmd = 1`` [N].
    cmd_start : float
        Lowest command with thrust above ``min_thrust_n`` [0..1].
    rmse_n : float
        Root-mean-square residual of the quadratic fit [N].
    monotonic : bool
        Whether the quadratic fit increases over the measured command range.
    c_m_m : float or None
        ``C_M`` [m] with ``|torque| = C_M T`` (least squares through the origin); None without a
        torque column.
    c_m_spread : float or None
        Standard deviation of ``|torque| / T`` over the fitted rows [m].
    torque_resolved : bool
        Whether ``|torque|`` tracks thrust (correlation >= 0.9); if not, ``c_m_m`` is noise.
    c_t : float or None
        ``T = c_t w^2`` [N s^2/rad^2] with the rotor speed ``w`` [rad/s], when the RPM was logged.
    c_q : float or None
        ``|torque| = c_q w^2`` [N m s^2/rad^2], when RPM and torque were logged.
    n_points : int
        Rows used.
    cmd_range : tuple of float
        Lowest and highest command used.
    """

    coefficients: tuple[float, float, float]
    k_thrust_n: float
    thrust_max_n: float
    cmd_start: float
    rmse_n: float
    monotonic: bool
    c_m_m: float | None
    c_m_spread: float | None
    torque_resolved: bool
    c_t: float | None
    c_q: float | None
    n_points: int
    cmd_range: tuple[float, float]

    def thrust(self, cmd) -> np.ndarray:
        """Quadratic-fit thrust [N] at ``cmd`` [0..1] (zero below ``cmd_start``)."""
        u = np.asarray(cmd, dtype=float)
        c0, c1, c2 = self.coefficients
        return np.where(u >= self.cmd_start, np.maximum(c0 + c1 * u + c2 * u * u, 0.0), 0.0)

    def to_dict(self) -> dict:
        """Plain dict of every attribute (tuples as lists)."""
        return {
            "coefficients_n": list(self.coefficients), "k_thrust_n": self.k_thrust_n,
            "thrust_max_n": self.thrust_max_n, "cmd_start": self.cmd_start,
            "rmse_n": self.rmse_n, "monotonic": self.monotonic, "c_m_m": self.c_m_m,
            "c_m_spread": self.c_m_spread, "torque_resolved": self.torque_resolved,
            "c_t": self.c_t, "c_q": self.c_q, "n_points": self.n_points,
            "cmd_range": list(self.cmd_range),
        }


def is_rcbench_csv(path: str | os.PathLike) -> bool:
    """Whether the file's first line looks like an RCbenchmark export (ESC signal and thrust)."""
    try:
        with open(path, "rb") as handle:
            first = handle.readline(4096).decode("utf-8-sig", errors="replace")
    except OSError:
        return False
    return "ESC signal" in first and "Thrust (" in first


def read_rcbench(path: str | os.PathLike, *,
                 esc_range_us: tuple[float, float] = ESC_RANGE_US) -> MotorCurveTable:
    """Read an RCbenchmark / Tyto stand export (or a motor-curve table written by quadtune).

    Parameters
    ----------
    path : path-like
        The CSV file.
    esc_range_us : (float, float)
        ESC pulse widths [us] that map to ``cmd = 0`` and ``cmd = 1``.

    Returns
    -------
    MotorCurveTable
        SI units (thrust gf -> N etc.); rows without an ESC signal or thrust are dropped and
        counted in ``meta["recording"]["rows_dropped"]``.

    Raises
    ------
    InputError
        Missing file or columns, unknown units, non-numeric values.
    """
    path = Path(path)
    low_us, high_us = (float(v) for v in esc_range_us)
    if not high_us > low_us:
        raise InputError(f"esc_range_us must be (low, high) with high > low, got {esc_range_us}",
                         field="esc_range_us")
    check_input_file(path)
    try:
        text = path.read_bytes().decode("utf-8-sig")
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(f"cannot read the file as UTF-8 text ({exc})", path=path) from None
    try:
        raw = pd.read_csv(io.StringIO(text), index_col=False)
    except (pd.errors.ParserError, pd.errors.EmptyDataError, ValueError) as exc:
        raise InputError(f"not a readable CSV table ({str(exc).strip()})", path=path) from None
    raw.columns = [str(c).strip() for c in raw.columns]
    if {"cmd", "thrust"} <= set(raw.columns):
        return _read_motor_curve(raw, path)

    units = {}
    for name in raw.columns:
        match = _HEADER.match(name)
        if match:
            units[match["name"].strip().lower()] = (name, match["unit"].strip())
    found = ", ".join(raw.columns)
    if "esc signal" not in units:
        raise InputError(f"no 'ESC signal (µs)' column; columns found: {found}", path=path,
                         field="ESC signal (µs)")
    if "thrust" not in units:
        raise InputError(f"no 'Thrust (<unit>)' column; columns found: {found}", path=path,
                         field="Thrust")
    columns = {}
    esc_name, esc_unit = units["esc signal"]
    if esc_unit.lower() not in ("µs", "us", "μs"):
        raise InputError(f"expected the ESC signal in µs, found '{esc_unit}'", path=path,
                         field=esc_name)
    columns["esc_us"] = _numeric(raw, esc_name, path)
    columns["cmd"] = (columns["esc_us"] - low_us) / (high_us - low_us)
    columns["thrust"] = _numeric(raw, units["thrust"][0], path) * _factor(
        units["thrust"], _THRUST_TO_N, path)
    if "torque" in units:
        columns["torque"] = _numeric(raw, units["torque"][0], path) * _factor(
            units["torque"], _TORQUE_TO_NM, path)
    for key, (label, table) in _OPTIONAL.items():
        if label.lower() in units:
            columns[key] = _numeric(raw, units[label.lower()][0], path) * _factor(
                units[label.lower()], table, path)
    frame = pd.DataFrame(columns)
    complete = frame["esc_us"].notna() & frame["thrust"].notna()
    dropped = int((~complete).sum())
    frame = frame.loc[complete].reset_index(drop=True)
    if frame.empty:
        raise InputError("no row has both an ESC signal and a thrust value", path=path)
    meta = {"recording": {
        "source": "rcbenchmark", "kind": "motor_curve",
        "origin": f"{path.name}, RCbenchmark/Tyto stand export",
        "licence": "unknown: the terms of the source file apply",
        "description": (f"single-motor stand data; cmd = (ESC us - {low_us:g}) / "
                        f"{high_us - low_us:g}"),
        "esc_range_us": [low_us, high_us], "rows_dropped": dropped,
        "units_found": {k: v[1] for k, v in units.items()},
    }}
    return MotorCurveTable(data=frame, meta=meta, path=path)


def import_rcbench(path: Path, out_dir: Path, *, overwrite: bool = False) -> list[Path]:
    """Convert a stand export into ``out_dir/<stem>.csv`` + ``.toml`` (the registry's ``convert``).

    The sidecar holds the thrust-curve fit as ``[motor_curve]`` when it succeeds; a failed fit is
    logged as a warning and the table is written without it.

    Returns
    -------
    list of pathlib.Path
        The one CSV file written.
    """
    table = read_rcbench(path)
    fit = None
    try:
        fit = thrust_curve_fit(table)
    except InputError as exc:
        _log.warning("%s: no thrust curve fitted: %s", path.name, exc.message)
    return [table.save(out_dir / f"{path.stem}.csv", overwrite=overwrite, fit=fit)]


def thrust_curve_fit(table: MotorCurveTable | pd.DataFrame, *,
                     min_thrust_n: float | None = None) -> ThrustCurveFit:
    """Fit thrust and torque against the motor command.

    Parameters
    ----------
    table : MotorCurveTable or pandas.DataFrame
        Columns ``cmd`` [0..1] and ``thrust`` [N]; optional ``torque`` [N m] and ``rpm`` [1/min].
    min_thrust_n : float, optional
        Rows with less thrust are below the motor's start or in the sensor noise and are not
        fitted; default ``max(0.01 N, 3 % of the largest thrust)``.

    Returns
    -------
    ThrustCurveFit

    Raises
    ------
    InputError
        Fewer than three rows above ``min_thrust_n`` or fewer than three distinct commands.
    """
    frame = table.data if isinstance(table, MotorCurveTable) else table
    path = table.path if isinstance(table, MotorCurveTable) else None
    for name in ("cmd", "thrust"):
        if name not in frame.columns:
            raise InputError(f"thrust-curve fit needs column '{name}'; columns found: "
                             f"{', '.join(map(str, frame.columns))}", path=path, field=name)
    u = frame["cmd"].to_numpy(dtype=float)
    thrust = frame["thrust"].to_numpy(dtype=float)
    finite = np.isfinite(u) & np.isfinite(thrust)
    threshold = (max(MIN_THRUST_N, MIN_THRUST_FRACTION * float(np.nanmax(thrust)))
                 if min_thrust_n is None else float(min_thrust_n))
    use = finite & (thrust > threshold)
    if use.sum() < 3 or np.unique(u[use]).size < 3:
        raise InputError(f"thrust-curve fit needs 3 distinct commands with thrust above "
                         f"{threshold:.3g} N, found {int(use.sum())} row(s)", path=path,
                         field="thrust")
    uu, tt = u[use], thrust[use]
    design = np.column_stack([np.ones_like(uu), uu, uu * uu])
    coefficients, *_ = np.linalg.lstsq(design, tt, rcond=None)
    residual = tt - design @ coefficients
    k_thrust = float(np.dot(uu * uu, tt) / np.dot(uu * uu, uu * uu))
    grid = np.linspace(uu.min(), uu.max(), SLOPE_GRID_POINTS)
    slope = coefficients[1] + 2 * coefficients[2] * grid
    c_m = c_m_spread = c_t = c_q = None
    torque_resolved = False
    if "torque" in frame.columns:
        torque = frame["torque"].to_numpy(dtype=float)[use]
        ok = np.isfinite(torque)
        if ok.sum() >= 3:
            sign = np.sign(np.median(torque[ok])) or 1.0
            torque_abs = sign * torque[ok]
            c_m = float(np.dot(tt[ok], torque_abs) / np.dot(tt[ok], tt[ok]))
            c_m_spread = float(np.std(torque_abs / tt[ok]))
            torque_resolved = bool(np.corrcoef(torque_abs, tt[ok])[0, 1] >= TORQUE_CORRELATION_MIN)
    if "rpm" in frame.columns:
        omega = frame["rpm"].to_numpy(dtype=float)[use] * 2 * math.pi / 60.0
        ok = np.isfinite(omega) & (omega > 0)
        if ok.sum() >= 3:
            w2 = omega[ok] ** 2
            c_t = float(np.dot(w2, tt[ok]) / np.dot(w2, w2))
            if "torque" in frame.columns:
                torque = frame["torque"].to_numpy(dtype=float)[use][ok]
                sign = np.sign(np.median(torque)) or 1.0
                c_q = float(np.dot(w2, sign * torque) / np.dot(w2, w2))
    return ThrustCurveFit(
        coefficients=tuple(float(c) for c in coefficients), k_thrust_n=k_thrust,
        thrust_max_n=float(np.sum(coefficients)), cmd_start=float(uu.min()),
        rmse_n=float(np.sqrt(np.mean(residual ** 2))), monotonic=bool(np.all(slope > 0)),
        c_m_m=c_m, c_m_spread=c_m_spread, torque_resolved=torque_resolved, c_t=c_t, c_q=c_q,
        n_points=int(use.sum()), cmd_range=(float(uu.min()), float(uu.max())))


# --------------------------------------------------------------------------------------------

def _numeric(raw: pd.DataFrame, name: str, path: Path) -> pd.Series:
    column = raw[name]
    converted = pd.to_numeric(column, errors="coerce")
    bad = converted.isna() & column.notna() & (column.astype(str).str.strip() != "")
    if bad.any():
        k = int(np.argmax(bad.to_numpy()))
        raise InputError(f"expected a number, found {column.iloc[k]!r}", path=path, field=name,
                         row=k + 2)
    return converted.astype(float)


def _factor(name_unit: tuple[str, str], table: dict, path: Path) -> float:
    name, unit = name_unit
    key = unit.strip().lower().replace("⋅", "·")
    if key not in table:
        raise InputError(f"unknown unit '{unit}', expected one of {', '.join(sorted(table))}",
                         path=path, field=name)
    return table[key]


def _read_motor_curve(raw: pd.DataFrame, path: Path) -> MotorCurveTable:
    unknown = [c for c in raw.columns if c not in MOTOR_CURVE_COLUMNS]
    if unknown:
        raise InputError(f"unknown motor-curve column(s) {', '.join(unknown)}; expected "
                         f"{', '.join(MOTOR_CURVE_COLUMNS)}", path=path, field=",".join(unknown))
    frame = pd.DataFrame({c: _numeric(raw, c, path) for c in raw.columns})
    meta = {}
    side = sidecar_path(path)
    if side.exists():
        try:
            meta = tomllib.loads(side.read_text(encoding="utf-8"))
        except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as exc:
            raise InputError(f"sidecar is not valid TOML: {exc}", path=side) from None
    return MotorCurveTable(data=frame, meta=meta, path=path)


IMPORTER = register(Importer(
    kind="rcbench",
    description="an RCbenchmark CSV export (header with 'ESC signal' and 'Thrust')",
    suffixes=(".csv",), sniff=is_rcbench_csv, read=read_rcbench, convert=import_rcbench))
"""RCbenchmark / Tyto stand exports in the importer registry."""
