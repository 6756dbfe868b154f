"""The batch's before/after pairs: flight logs of one craft that flew different gains.

After the groups ran, :func:`compare_craft_pairs` looks at the Betaflight flight logs among the
batch's recordings (tables with a sidecar, ``[recording].source = "betaflight_blackbox"`` and a
PID header), groups them per craft (:func:`quadtune.app.log_pair.craft_of`: craft name, board,
motor layout), orders each craft's logs by path and compares every two consecutive logs whose
gains differ (:func:`quadtune.app.log_pair.compare_flight_logs`) into
``out_dir/pairs/<A>__<B>/``. ``pairs/pairs.json`` lists every pair with its outcome. A pair whose
two logs and sidecars are unchanged since the last batch (content hash in ``inputs.json``) is
kept; a pair that cannot be compared is listed with the reason and stops nothing.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import tomllib
from dataclasses import dataclass
from pathlib import Path

from quadtune.model import QuadtuneError

from quadtune.data.atomic import write_text
from quadtune.identify.rate_inputs import AXES

from quadtune.app.defaults import HASH_CHUNK_BYTES, PAIR_DIR
from quadtune.app.log_pair import compare_flight_logs, craft_of
from quadtune.app.log_tune import flown_pid_gains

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
    recordings : iterable of path-like
        Recording tables (each with its TOML sidecar); others are passed over.
    out_dir : path-like
        The batch's output folder: ``pairs/`` is written into it when a pair exists.
    force : bool
        Compare again also the pairs whose inputs are unchanged.

    Returns
    -------
    list of PairOutcome
        Empty when no craft has logs with different gains (nothing is written then).
    """
    crafts = {}
    for path in sorted(Path(p) for p in recordings):
        meta = _betaflight_meta(path)
        if meta is None:
            continue
        c = craft_of(meta)
        native = meta["fc"]["native"]
        gains = tuple(flown_pid_gains(native, axis) for axis in AXES)
        crafts.setdefault((c.name, c.board, c.layout), []).append((path, gains))
    pairs = [(a, b) for logs in crafts.values() for (a, ga), (b, gb) in zip(logs, logs[1:])
             if ga != gb]
    if not pairs:
        return []
    root = Path(out_dir) / PAIR_DIR
    root.mkdir(parents=True, exist_ok=True)
    outcomes = [_one_pair(a, b, root, force) for a, b in pairs]
    write_text(root / "pairs.json", json.dumps({"pairs": [o.to_dict() for o in outcomes]},
                                               indent=1))
    return outcomes


def _betaflight_meta(path: Path) -> dict | None:
    try:
        meta = tomllib.loads(path.with_suffix(".toml").read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError):
        return None
    fc = meta.get("fc")
    if (meta.get("recording") or {}).get("source") != "betaflight_blackbox" \
            or not isinstance(fc, dict) or fc.get("firmware") != "betaflight" \
            or not isinstance(fc.get("native"), dict) or "p_roll" not in fc["native"]:
        return None
    return meta


def _one_pair(a: Path, b: Path, root: Path, force: bool) -> PairOutcome:
    name = f"{a.stem}__{b.stem}"
    folder = root / name
    digest = _digest(a, b)
    logs = (str(a), str(b))
    kept = folder / "inputs.json"
    if not force and kept.is_file() and (folder / "pair.json").is_file():
        try:
            record = json.loads(kept.read_text(encoding="utf-8"))
        except (OSError, ValueError):
            record = {}
        if record.get("sha256") == digest:
            return PairOutcome(name=name, logs=logs, status="kept", agree=record.get("agree"),
                               reason=record.get("reason", ""))
    staging = root / f".{name}.tmp-{os.getpid()}"
    shutil.rmtree(staging, ignore_errors=True)
    try:
        result = compare_flight_logs(a, b, staging)
    except QuadtuneError as exc:
        shutil.rmtree(staging, ignore_errors=True)
        return PairOutcome(name=name, logs=logs, status="failed", agree=None, reason=str(exc))
    except Exception as exc:  # noqa: BLE001 - one pair's bug must not lose the batch
        shutil.rmtree(staging, ignore_errors=True)
        return PairOutcome(name=name, logs=logs, status="failed", agree=None,
                           reason=f"bug: {type(exc).__name__}: {exc}")
    reason = "; ".join(f"{axis}: {p.reason}" for axis, p in result.axes.items())
    write_text(staging / "inputs.json", json.dumps({"sha256": digest, "agree": result.agree,
                                                    "reason": reason, "logs": list(logs)},
                                                   indent=1))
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
