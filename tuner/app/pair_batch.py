"""The batch's before/after pairs: flight logs of one craft that flew different gains.

After the groups ran, :func:`compare_craft_pairs` looks at the Betaflight flight logs among the
batch's recordings (tables with a sidecar, ``[recording].source = "betaflight_blackbox"`` and a
PID header), groups them per craft (:func:`quadtune.flightlog.pair.craft_of`: craft name, board,
motor layout), orders each craft's logs by path and compares every two consecutive logs whose
gains differ (:func:`quadtune.app.commands.compare_logs_to_folder`) into
``out_dir/pairs/<A>__<B>/``, reusing the rate fit each log's group stored (``rate_fit.json``).
``pairs/pairs.json`` lists every pair with its outcome. A pair whose
two logs and sidecars are unchanged since the last batch (content hash in ``inputs.json``) is
kept; a pair that cannot be compared is listed with the reason and stops nothing.
"""

from __future__ import annotations

import hashlib
import os
import shutil
from dataclasses import dataclass
from pathlib import Path

from quadtune.model import QuadtuneError

from quadtune.data.jsonio import read_json, write_json
from quadtune.firmware.betaflight import ADAPTER as BETAFLIGHT
from quadtune.identify.rate_inputs import AXES
from quadtune.flightlog.pair import craft_of
from quadtune.flightlog.prepare import flown_pid_gains
from quadtune.flightlog.source import flight_log_source, load_rate_fit, sidecar_of

from quadtune.app.defaults import HASH_CHUNK_BYTES, PAIR_DIR

__all__ = ["PairOutcome", "compare_craft_pairs"]


@dataclass(frozen=True, kw_only=True)
class PairOutcome:
    """One before/after pair of the batch.

    Attributes
    ----------
    name : str
        Folder under ``out_dir/pairs``.
    logs : tuple of str
        The two tables (A, B).
    status : str
        ``"compared"``, ``"kept"`` (unchanged since the last batch) or ``"failed"``.
    agree : bool or None
        The model ranks the gains as measured (None: undetermined or failed).
    reason : str
        Per axis verdicts, or why the pair could not be compared.
    """

    name: str
    logs: tuple
    status: str
    agree: bool | None
    reason: str

    def to_dict(self) -> dict:
        """JSON-ready."""
        return {"name": self.name, "logs": list(self.logs), "status": self.status,
                "agree": self.agree, "reason": self.reason}


def compare_craft_pairs(recordings, out_dir, *, force: bool = False) -> list[PairOutcome]:
    """Compare consecutive Betaflight logs of one craft with different gains.

    Parameters
    ----------
    recordings : iterable of path-like, or dict of path-like -> path-like
        Recording tables (each with its TOML sidecar); others are passed over. As a dict, each
        table's batch group folder: its stored rate fit is reused.
    out_dir : path-like
        The batch's output folder: ``pairs/`` is written into it when a pair exists.
    force : bool
        Compare again also the pairs whose inputs are unchanged.

    Returns
    -------
    list of PairOutcome
        Empty when no craft has logs with different gains (nothing is written then).
    """
    folders = ({Path(k): Path(v) for k, v in recordings.items()} if isinstance(recordings, dict)
               else {Path(p): None for p in recordings})
    crafts = {}
    for path in sorted(folders):
        meta = _betaflight_meta(path)
        if meta is None:
            continue
        c = craft_of(meta)
        native = meta["fc"]["native"]
        gains = tuple(flown_pid_gains(BETAFLIGHT.log, native, axis) for axis in AXES)
        crafts.setdefault((c.name, c.board, c.layout), []).append((path, gains))
    pairs = [(a, b) for logs in crafts.values() for (a, ga), (b, gb) in zip(logs, logs[1:])
             if ga != gb]
    if not pairs:
        return []
    root = Path(out_dir) / PAIR_DIR
    root.mkdir(parents=True, exist_ok=True)
    outcomes = [_one_pair(a, b, root, force, (folders[a], folders[b])) for a, b in pairs]
    write_json(root / "pairs.json", {"pairs": [o.to_dict() for o in outcomes]}, indent=1)
    return outcomes


def _betaflight_meta(path: Path) -> dict | None:
    """The sidecar of a converted Betaflight log with its PID header, else None."""
    if flight_log_source(path) != "betaflight_blackbox":
        return None
    meta = sidecar_of(path)
    fc = (meta or {}).get("fc")
    if not isinstance(fc, dict) or fc.get("firmware") != "betaflight" \
            or not isinstance(fc.get("native"), dict) \
            or BETAFLIGHT.log.gain_key not in fc["native"]:
        return None
    return meta


def _one_pair(a: Path, b: Path, root: Path, force: bool, folders=(None, None)) -> PairOutcome:
    name = f"{a.stem}__{b.stem}"
    folder = root / name
    digest = _digest(a, b)
    logs = (str(a), str(b))
    kept = folder / "inputs.json"
    if not force and kept.is_file() and (folder / "pair.json").is_file():
        try:
            record = read_json(kept)
        except QuadtuneError:
            record = {}
        if record.get("sha256") == digest:
            return PairOutcome(name=name, logs=logs, status="kept", agree=record.get("agree"),
                               reason=record.get("reason", ""))
    staging = root / f".{name}.tmp-{os.getpid()}"
    shutil.rmtree(staging, ignore_errors=True)
    from quadtune.app.commands import compare_logs_to_folder

    fits = tuple(None if f is None else load_rate_fit(f) for f in folders)
    try:
        result = compare_logs_to_folder(a, b, staging, rate_fits=fits).result
    except QuadtuneError as exc:
        shutil.rmtree(staging, ignore_errors=True)
        return PairOutcome(name=name, logs=logs, status="failed", agree=None, reason=str(exc))
    except Exception as exc:  # noqa: BLE001 - one pair's bug must not lose the batch
        shutil.rmtree(staging, ignore_errors=True)
        return PairOutcome(name=name, logs=logs, status="failed", agree=None,
                           reason=f"bug: {type(exc).__name__}: {exc}")
    reason = "; ".join(f"{axis}: {p.reason}" for axis, p in result.axes.items())
    write_json(staging / "inputs.json", {"sha256": digest, "agree": result.agree,
                                         "reason": reason, "logs": list(logs)}, indent=1)
    shutil.rmtree(folder, ignore_errors=True)
    os.replace(staging, folder)
    return PairOutcome(name=name, logs=logs, status="compared", agree=result.agree,
                       reason=reason)


def _digest(*tables: Path) -> str:
    """SHA-256 over the tables and their sidecars."""
    h = hashlib.sha256()
    for table in tables:
        for path in (table, table.with_suffix(".toml")):
            h.update(path.name.encode())
            with open(path, "rb") as f:
                while chunk := f.read(HASH_CHUNK_BYTES):
                    h.update(chunk)
    return h.hexdigest()
