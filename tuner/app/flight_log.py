"""Rate-loop identification of a flight log, read and saved in one place (CLI and batch)."""

from __future__ import annotations

import json
from pathlib import Path

from quadtune.model import InputError

from quadtune.data.atomic import atomic_path, write_text
from quadtune.data.recording import Recording

__all__ = ["read_flight_log", "save_rate_fit"]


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
        logs = list(read_blackbox(path))
        if not logs:
            raise InputError("no decodable flight session", path=path)
        return max(logs, key=lambda r: len(r.data))
    if suffix == ".ulg":
        return read_ulog(path)
    return load_recording(path)


def save_rate_fit(result, folder) -> dict[str, Path]:
    """Write a rate-loop fit into ``folder``: ``rate_fit.json``, ``rate_fit.csv``, ``rate_fit.png``.

    Parameters
    ----------
    result : quadtune.identify.rate_loop.RateFitResult
    folder : path-like

    Returns
    -------
    dict
        ``"json"``, ``"csv"``, ``"png"`` -> the written files (each written atomically).
    """
    import matplotlib.pyplot as plt

    out = Path(folder)
    paths = {"json": write_text(out / "rate_fit.json",
                                json.dumps(result.to_dict(), indent=2, default=str))}
    with atomic_path(out / "rate_fit.csv") as tmp:
        result.to_pandas().to_csv(tmp)
    paths["csv"] = out / "rate_fit.csv"
    result.plot(out / "rate_fit.png")
    paths["png"] = out / "rate_fit.png"
    plt.close("all")
    return paths
