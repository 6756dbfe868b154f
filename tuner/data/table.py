"""The :class:`Recording`: a table of time series with its sidecar metadata, in memory.

The file format, its columns and units are described in :mod:`quadtune.data.recording`, which
also holds the loader; this module holds the object every reader returns and the small
operations on it (segments, resampling, the gaps of its time base).
"""

from __future__ import annotations

import dataclasses
import math
import os
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from quadtune.model.errors import InputError

from quadtune.data.columns import (ANGLE_COLUMNS, CANONICAL_UNITS, CMD_COLUMNS, RATE_COLUMNS,
                                   THRUST_COLUMNS, describe_columns)
from quadtune.data.defaults import GAP_FACTOR, GRID_ROUNDING
from quadtune.data.atomic import save_figure
from quadtune.data.files import write_recording_files
from quadtune.data.sidecar import plain, sidecar_path, vehicle_path

__all__ = ["Recording", "find_gaps", "replace_meta"]


@dataclass(frozen=True, eq=False)
class Recording:
    """A validated table of time series and its sidecar metadata.

    Build one with :func:`~quadtune.data.recording.load_recording` (which validates) or
    directly from a DataFrame; treat ``data`` as read-only, every method returns a new Recording.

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
            raise InputError("no time column 't' [s]; columns found: "
                             f"{describe_columns(self.data.columns)}", path=self.path, field="t")
        object.__setattr__(self, "meta", plain(dict(self.meta)))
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
    def name(self) -> str:
        """What the recording is called in tables and warnings: its file name, else the
        sidecar's ``[recording] name``, else ``"recording"``."""
        if self.path is not None:
            return self.path.name
        table = self.meta.get("recording")
        named = table.get("name") if isinstance(table, Mapping) else None
        return str(named) if named else "recording"

    @property
    def sidecar_path(self) -> Path | None:
        """The TOML sidecar beside :attr:`path`, or None."""
        return None if self.path is None else sidecar_path(self.path)

    def has(self, column: str) -> bool:
        """Whether the recording has ``column``.

        Parameters
        ----------
        column : str
            A column name (:data:`~quadtune.data.columns.CANONICAL_UNITS`).
        """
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
                             f"{describe_columns(self.data.columns)}", path=self.path,
                             field=",".join(missing))
        return self

    def require_meta(self, dotted: str, purpose: str = "this use") -> Any:
        """Return the sidecar value at ``dotted`` (e.g. ``"vehicle.layout"``) or raise.

        Parameters
        ----------
        dotted : str
            The key path through the sidecar's tables.
        purpose : str
            What needs the value (for the message).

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

        The rule is :func:`quadtune.data.sidecar.vehicle_path`'s (real path of an existing file).

        Raises
        ------
        InputError
            When the file is relative but the recording has no path, or does not exist.
        """
        return vehicle_path(self.meta, self.path)

    def vehicle_inline(self) -> dict | None:
        """The inline vehicle table ``[vehicle.inline]``, or None."""
        inline = self.meta.get("vehicle", {}).get("inline")
        return None if inline is None else dict(inline)

    # ---- new recordings --------------------------------------------------------------------
    def segment(self, t0: float, t1: float) -> "Recording":
        """Samples with ``t0 <= t <= t1`` [s] (times are kept, not shifted).

        Parameters
        ----------
        t0, t1 : float
            First and last time kept [s].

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

        Parameters
        ----------
        rate_hz : float
            Sample rate of the grid [Hz] (the FC loop rate for a fit).

        The grid starts at the first sample and ends at or before the last. Gaps are interpolated
        over and listed in ``meta["gaps"]``.
        """
        rate_hz = float(rate_hz)
        if not (math.isfinite(rate_hz) and rate_hz > 0):
            raise InputError(f"resample rate must be a positive number of Hz, got {rate_hz}",
                             path=self.path, field="resample_hz")
        t = self.t
        n = int(math.floor((t[-1] - t[0]) * rate_hz * (1 + GRID_ROUNDING))) + 1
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
                "meta": plain(self.meta),
                "data": {str(c): self.data[c].to_numpy().tolist() for c in self.data.columns}}

    def to_pandas(self) -> pd.DataFrame:
        """A copy of :attr:`data`."""
        return self.data.copy()

    def plot(self, path: str | os.PathLike | None = None, columns: Iterable[str] | None = None):
        """The recorded signals against time, one panel per quantity and unit.

        Panels, in this order, for the columns present: attitude (``roll, pitch, yaw`` solid,
        their setpoints ``*_sp`` dashed) [deg], body rates [deg/s], thrusts [N], motor
        commands [-]; ``columns`` draws the given ones instead, one panel per unit.

        Parameters
        ----------
        path : path-like, optional
            Write the figure there as PNG (and close it).
        columns : iterable of str, optional
            Columns to draw (default: all of the groups above that are present).

        Returns
        -------
        matplotlib.figure.Figure

        Raises
        ------
        InputError
            A requested column the recording does not have, or nothing to draw.
        """
        from matplotlib.figure import Figure
        from matplotlib.ticker import MaxNLocator

        if columns is None:
            named = zip(("angle", "rate", "thrust", "command"),
                        (ANGLE_COLUMNS, RATE_COLUMNS, THRUST_COLUMNS, CMD_COLUMNS))
            groups = [(what, [c for c in g if self.has(c)]) for what, g in named]
        else:
            columns = [columns] if isinstance(columns, str) else list(columns)
            self.require(columns, purpose="the plot")
            by_unit: dict = {}
            for c in columns:
                by_unit.setdefault(CANONICAL_UNITS.get(c, "1"), []).append(c)
            groups = [("", g) for g in by_unit.values()]
        groups = [(what, g) for what, g in groups if g]
        if not groups:
            raise InputError("nothing to plot: none of the angle, rate, thrust or command "
                             f"columns; columns found: {describe_columns(self.data.columns)}",
                             path=self.path)
        fig = Figure(figsize=(9, 2.2 * len(groups) + 0.6))
        axes = fig.subplots(len(groups), 1, sharex=True, squeeze=False)
        t = self.t
        for ax, (what, group) in zip(axes[:, 0], groups):
            for c in group:
                ax.plot(t, self.data[c].to_numpy(float), lw=1, label=c,
                        ls="--" if c.endswith("_sp") else "-")
            unit = CANONICAL_UNITS.get(group[0], "1")
            ax.set_ylabel(f"{what} [{unit}]".strip())
            ax.yaxis.set_major_locator(MaxNLocator(nbins=5, prune="both"))  # clear of neighbours
            ax.legend(fontsize=7, loc="upper right", ncol=min(len(group), 6))
            ax.grid(alpha=0.3)
        axes[-1, 0].set_xlabel("time [s]")
        fig.suptitle(self.name, fontsize=10)
        return save_figure(fig, path)

    # ---- writing ---------------------------------------------------------------------------
    def save(self, path: str | os.PathLike, *, overwrite: bool = False,
             float_format: str | None = None) -> Path:
        """Write the table and its sidecar atomically; return the data path.

        Each file is written to a temporary file in the target folder, flushed to disk and moved
        into place with :func:`os.replace`, so a reader never sees half a file
        (:func:`~quadtune.data.files.write_recording_files`).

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
        return write_recording_files(self.data, self.meta, path, source=self.path,
                                     overwrite=overwrite, float_format=float_format)


def find_gaps(t: np.ndarray) -> list[list[float]]:
    """Time steps longer than :data:`GAP_FACTOR` median periods as ``[t_before, t_after]`` [s]."""
    t = np.asarray(t, dtype=float)
    if t.size < 3:
        return []
    steps = np.diff(t)
    where = np.flatnonzero(steps > GAP_FACTOR * np.median(steps))
    return [[float(t[k]), float(t[k + 1])] for k in where]


def replace_meta(rec: Recording, **tables) -> Recording:
    """A copy of ``rec`` with sidecar tables updated: ``replace_meta(rec, recording={...})``."""
    meta = {k: (dict(v) if isinstance(v, Mapping) else v) for k, v in rec.meta.items()}
    for name, value in tables.items():
        if isinstance(value, Mapping) and isinstance(meta.get(name), Mapping):
            meta[name] = {**meta[name], **value}
        else:
            meta[name] = value
    return dataclasses.replace(rec, meta=meta)
