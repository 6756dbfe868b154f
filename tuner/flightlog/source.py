"""A flight log's files: the one decision of what is a flight log, its reading, and its rate
fit's files (``rate_fit.json``, ``.csv``, ``.png``)."""

from __future__ import annotations

import tomllib
from pathlib import Path

from quadtune.model import InputError

from quadtune.data.atomic import atomic_path
from quadtune.data.jsonio import read_json, write_json
from quadtune.data.recording import Recording
from quadtune.identify.rate_result import RateFitResult
from quadtune.flightlog.defaults import FLIGHT_LOG_SOURCES

__all__ = ["flight_log_source", "is_flight_log", "read_flight_log", "sidecar_of",
           "save_rate_fit", "load_rate_fit", "RATE_FIT_JSON"]

RATE_FIT_JSON = "rate_fit.json"
"""The rate fit of a log as :meth:`~quadtune.identify.rate_result.RateFitResult.to_dict`."""


def sidecar_of(path) -> dict | None:
    """The TOML sidecar of a recording table as a dict, or None when it has none or it does not
    parse (the loader then says why)."""
    side = Path(path).with_suffix(".toml")
    try:
        return tomllib.loads(side.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError):
        return None


def flight_log_source(path) -> str | None:
    """What kind of flight log ``path`` is, without reading its data: ``"betaflight_blackbox"``
    or ``"px4_ulog"`` for a raw log (by suffix) or a converted recording (its sidecar's
    ``[recording].source``), None for anything else (a stand recording, a vehicle file ...).

    Parameters
    ----------
    path : path-like
    """
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix in (".bbl", ".bfl"):
        return "betaflight_blackbox"
    if suffix == ".ulg":
        return "px4_ulog"
    source = ((sidecar_of(path) or {}).get("recording") or {}).get("source")
    return source if source in FLIGHT_LOG_SOURCES else None


def is_flight_log(path) -> bool:
    """Whether ``path`` is a flight log (:func:`flight_log_source`)."""
    return flight_log_source(path) is not None


def read_flight_log(path) -> Recording:
    """A flight log as a recording: Betaflight ``.bbl``/``.bfl`` (its longest session), PX4
    ``.ulg``, or a recording table with its sidecar.

    Raises
    ------
    InputError
        The log does not decode, or a blackbox holds no flight session.
    """
    from quadtune.data.importers import read_blackbox, read_ulog
    from quadtune.data.recording import load_recording

    path = Path(path)
    suffix = path.suffix.lower()
    if suffix in (".bbl", ".bfl"):
        return read_blackbox(path).flight_session()
    if suffix == ".ulg":
        return read_ulog(path)
    return load_recording(path)


def save_rate_fit(result: RateFitResult, folder) -> dict[str, Path]:
    """Write a rate-loop fit into ``folder``: ``rate_fit.json``, ``rate_fit.csv``,
    ``rate_fit.png`` (each atomically).

    Returns
    -------
    dict
        ``"json"``, ``"csv"``, ``"png"`` -> the written files.
    """
    out = Path(folder)
    paths = {"json": write_json(out / RATE_FIT_JSON, result.to_dict())}
    with atomic_path(out / "rate_fit.csv") as tmp:
        result.to_pandas().to_csv(tmp)
    paths["csv"] = out / "rate_fit.csv"
    result.plot(out / "rate_fit.png")
    paths["png"] = out / "rate_fit.png"
    return paths


def load_rate_fit(folder) -> RateFitResult | None:
    """The rate fit :func:`save_rate_fit` stored in ``folder`` (without the plot's traces), or
    None when there is none or it does not read back."""
    path = Path(folder) / RATE_FIT_JSON
    if not path.is_file():
        return None
    try:
        return RateFitResult.from_dict(read_json(path))
    except (InputError, KeyError, TypeError, ValueError):
        return None
