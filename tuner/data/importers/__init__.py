"""Importers of real logs into the recording format (see ``datasets/README.md``).

:func:`import_log` converts one file of any supported kind into canonical CSV + TOML files; the
readers behind it return objects for use in scripts:

- :func:`read_ulog` (PX4 ``.ulg``, via pyulog) -> :class:`~quadtune.data.recording.Recording`
- :func:`read_blackbox` (Betaflight ``.bbl`` / ``.bfl``, via orangebox) -> :class:`BlackboxImport`
- :func:`read_rcbench` (RCbenchmark / Tyto stand ``.csv``) -> :class:`MotorCurveTable`, and
  :func:`thrust_curve_fit` on it.
"""

from __future__ import annotations

import logging
import os
from pathlib import Path

from quadtune.model.errors import InputError
from quadtune.data.importers.betaflight import (BLACKBOX_MAGIC, BlackboxImport, SkippedSession,
                                        read_blackbox)
from quadtune.data.importers.px4 import ULOG_MAGIC, read_ulog
from quadtune.data.importers.rcbench import (MotorCurveTable, ThrustCurveFit, is_rcbench_csv,
                                     read_rcbench, thrust_curve_fit)

__all__ = ["KINDS", "BlackboxImport", "MotorCurveTable", "SkippedSession", "ThrustCurveFit",
           "detect_kind", "import_log", "read_blackbox", "read_rcbench", "read_ulog",
           "thrust_curve_fit"]

KINDS = ("px4", "betaflight", "rcbench")
"""Log kinds :func:`import_log` understands."""

_log = logging.getLogger(__name__)


def detect_kind(path: str | os.PathLike) -> str:
    """The kind of a log file, from its first bytes and then its extension.

    ``.ulg`` / ULog magic -> ``"px4"``; ``.bbl``, ``.bfl`` (any case) / blackbox header ->
    ``"betaflight"``; ``.csv`` with RCbenchmark headers -> ``"rcbench"``.

    Raises
    ------
    InputError
        If the file is missing or of none of these kinds.
    """
    path = Path(path)
    if not path.is_file():
        raise InputError("file not found", path=path)
    with open(path, "rb") as handle:
        head = handle.read(len(BLACKBOX_MAGIC))
    if head.startswith(ULOG_MAGIC):
        return "px4"
    if head.startswith(BLACKBOX_MAGIC):
        return "betaflight"
    suffix = path.suffix.lower()
    if suffix == ".csv" and is_rcbench_csv(path):
        return "rcbench"
    expected = {".ulg": "a ULog file", ".bbl": "a blackbox log", ".bfl": "a blackbox log"}
    if suffix in expected:
        raise InputError(f"the extension says {expected[suffix]} but the content does not "
                         f"(first bytes {head[:16]!r})", path=path)
    raise InputError("unknown log kind: expected a PX4 ULog (.ulg), a Betaflight blackbox log "
                     "(.bbl/.bfl) or an RCbenchmark CSV export (header with 'ESC signal' and "
                     "'Thrust')", path=path)


def import_log(path: str | os.PathLike, out_dir: str | os.PathLike, *, kind: str | None = None,
               overwrite: bool = False) -> list[Path]:
    """Convert a log into canonical CSV + TOML sidecar files in ``out_dir``.

    Parameters
    ----------
    path : path-like
        The log: PX4 ``.ulg``, Betaflight ``.bbl`` / ``.bfl``, RCbenchmark ``.csv``.
    out_dir : path-like
        Folder for the output (created if missing). Output names: ``<stem>.csv`` for PX4 and
        RCbenchmark, ``<stem>_s<NN>.csv`` per Betaflight session.
    kind : {"px4", "betaflight", "rcbench"}, optional
        Skip detection (:func:`detect_kind`).
    overwrite : bool
        Replace existing output files.

    Returns
    -------
    list of pathlib.Path
        The CSV files written (each with its ``.toml`` sidecar). Betaflight sessions that do not
        decode are logged as warnings and listed in every sidecar's
        ``recording.skipped_sessions``.

    Raises
    ------
    InputError
        Unknown kind, unreadable log, existing outputs without ``overwrite``, or a Betaflight file
        in which no session decodes.
    """
    path = Path(path)
    out_dir = Path(out_dir)
    if kind is None:
        kind = detect_kind(path)
    elif kind not in KINDS:
        raise InputError(f"unknown log kind {kind!r}, expected one of {', '.join(KINDS)}",
                         field="kind")
    out_dir.mkdir(parents=True, exist_ok=True)
    if kind == "px4":
        return [read_ulog(path).save(out_dir / f"{path.stem}.csv", overwrite=overwrite)]
    if kind == "betaflight":
        result = read_blackbox(path)
        if result.skipped:
            by_reason: dict[str, list[int]] = {}
            for skip in result.skipped:
                by_reason.setdefault(skip.reason, []).append(skip.index)
            _log.warning("%s: %d of %d session(s) skipped: %s", path.name, len(result.skipped),
                         result.session_count, "; ".join(
                             f"session(s) {', '.join(map(str, idx))}: {reason}"
                             for reason, idx in by_reason.items()))
        if not result.recordings:
            raise InputError(f"no session decodes ({result.session_count} found; "
                             f"{'; '.join(f'{s.index}: {s.reason}' for s in result.skipped)})",
                             path=path)
        width = max(2, len(str(result.session_count)))
        return [rec.save(out_dir / f"{path.stem}_s{rec.meta['recording']['session']:0{width}d}.csv",
                         overwrite=overwrite) for rec in result.recordings]
    table = read_rcbench(path)
    fit = None
    try:
        fit = thrust_curve_fit(table)
    except InputError as exc:
        _log.warning("%s: no thrust curve fitted: %s", path.name, exc.message)
    return [table.save(out_dir / f"{path.stem}.csv", overwrite=overwrite, fit=fit)]
