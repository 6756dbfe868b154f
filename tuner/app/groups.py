"""Finding the recordings under a folder and grouping those of one vehicle.

A recording is a table (``.csv``, ``.parquet``, ``.pq``) with a TOML sidecar of the same name.
Recordings with the same vehicle (file or inline table) and the same FC gains form one group,
fitted and tuned together; any other recording is a group of its own. Every other file under
the folder is an :class:`IgnoredFile` with the reason, so that the batch's summary accounts for
each file.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import re
import tomllib
from dataclasses import dataclass
from pathlib import Path

from quadtune.model import InputError

from quadtune.data.sidecar import vehicle_path

from quadtune.app.defaults import MAX_NAME_CHARS, SHORT_HASH_CHARS

__all__ = ["DATA_SUFFIXES", "NOT_A_RECORDING", "RecordingGroup", "IgnoredFile", "discover",
           "canonical_json", "short_hash"]

DATA_SUFFIXES = (".csv", ".parquet", ".pq")
"""File name endings of recording tables."""

NOT_A_RECORDING = "not a recording"
"""The reason of documentation, licence and other files that are not data (one reason for all,
so that the summary lists them together)."""

_NOT_DATA = re.compile(r"^(readme|licen[cs]e|copying|origin|notice|authors)([-_.].*)?$", re.I)


@dataclass(frozen=True, kw_only=True)
class RecordingGroup:
    """Recordings that are fitted and tuned together.

    Attributes
    ----------
    name : str
        Folder name of the group's results: the vehicle file's stem and a hash of the FC gains
        (``paper_x-1a2b3c4d``), or the recording's name for a group of one.
    kind : {"tune", "single"}
        ``"tune"``: recordings with one vehicle and physical FC gains. ``"single"``: one
        recording that cannot be grouped (no vehicle, no physical gains, unreadable sidecar);
        it gets a rate-loop identification when it is a fast flight log, else it fails.
    recordings : tuple of pathlib.Path
        The data files, sorted by their path relative to the input folder.
    vehicle_file : pathlib.Path or None
        The resolved ``[vehicle].file`` (absolute), or None (inline table or none).
    note : str
        For ``"single"``: why the recording is not tuned (empty for ``"tune"``).
    """

    name: str
    kind: str
    recordings: tuple
    vehicle_file: Path | None = None
    note: str = ""


@dataclass(frozen=True, kw_only=True)
class IgnoredFile:
    """A data file under the input folder that is not a recording.

    Attributes
    ----------
    path : str
        Relative to the input folder.
    reason : str
        Why it is not a recording.
    """

    path: str
    reason: str

    def to_dict(self) -> dict:
        """``{"path", "reason"}``."""
        return dataclasses.asdict(self)


@dataclass(frozen=True, kw_only=True)
class _Found:
    """A recording before its group is named."""

    path: Path
    rel: str
    vehicle_file: Path | None = None
    note: str = ""


def discover(in_dir, out_dir=None) -> tuple[list[RecordingGroup], list[IgnoredFile]]:
    """Find and group the recordings under ``in_dir`` (recursively).

    A recording is a table ``NAME.csv``, ``NAME.parquet`` or ``NAME.pq`` with a sidecar
    ``NAME.toml`` beside it. Not recordings: README, licence, ORIGIN and similar files, tables
    without a sidecar, motor-curve tables (sidecar ``kind = "motor_curve"``), hidden folders,
    ``out_dir`` when it lies inside ``in_dir``, and run folders of earlier batches (folders with
    a ``batch.json``).

    Parameters
    ----------
    in_dir : path-like
    out_dir : path-like, optional
        Skipped when inside ``in_dir``.

    Returns
    -------
    groups : list of RecordingGroup
        Sorted by name.
    ignored : list of IgnoredFile
        Every other file under ``in_dir``, except the vehicle files the recordings name;
        hidden folders and earlier run folders as one entry each (``path`` ending in ``/``).

    Raises
    ------
    InputError
        ``in_dir`` does not exist or is not a folder, or holds no recording.
    """
    root = Path(in_dir)
    if not root.exists():
        raise InputError("input folder not found", path=root)
    if not root.is_dir():
        raise InputError("expected a folder of recordings, found a file", path=root)
    root_real = Path(os.path.realpath(root))
    found, ignored, others = _walk(root_real, out_dir)
    if not found:
        raise InputError("no recordings found: expected tables (.csv, .parquet) with a TOML "
                         "sidecar of the same name", path=root)
    keyed, singles = {}, []
    for path in found:
        rel = path.relative_to(root_real).as_posix()
        try:
            meta = tomllib.loads(path.with_suffix(".toml").read_text(encoding="utf-8"))
        except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError):
            # the loader gives the exact message (line, column) when the worker reads it
            singles.append(_Found(path=path, rel=rel, note="the sidecar cannot be read"))
            continue
        if meta.get("recording", {}).get("kind") == "motor_curve":
            ignored.append(IgnoredFile(path=rel, reason="motor-curve table (read it with "
                                                        "quadtune.data.importers.read_rcbench)"))
            ignored.append(IgnoredFile(path=Path(rel).with_suffix(".toml").as_posix(),
                                       reason="sidecar of a motor-curve table"))
            continue
        vehicle_key, vehicle_file, vehicle_gains, stem = _vehicle_identity(path, meta)
        fc = meta.get("fc", {})
        gains = (fc.get("gains") if isinstance(fc, dict) else None) or vehicle_gains
        missing = []
        if vehicle_key is None:
            missing.append("no vehicle ([vehicle].file or [vehicle.inline])")
        if not gains:
            missing.append("no physical FC gains ([fc.gains] in the sidecar or the vehicle)")
        if missing:
            singles.append(_Found(path=path, rel=rel, vehicle_file=vehicle_file,
                                  note=" and ".join(missing)))
        else:
            key = (vehicle_key, canonical_json(gains))
            entry = keyed.setdefault(key, {"stem": stem, "file": vehicle_file, "paths": []})
            entry["paths"].append((rel, path))
    named = []
    for (vkey, gkey), entry in keyed.items():
        paths = tuple(p for _, p in sorted(entry["paths"]))
        base = f"{entry['stem']}-{short_hash(gkey)}"
        named.append((base, short_hash(vkey + gkey), RecordingGroup(
            name=base, kind="tune", recordings=paths, vehicle_file=entry["file"])))
    for one in singles:
        named.append((one.path.stem, short_hash(one.rel), RecordingGroup(
            name=one.path.stem, kind="single", recordings=(one.path,),
            vehicle_file=one.vehicle_file, note=one.note)))
    groups = _unique_names(named)
    used = {Path(os.path.realpath(g.vehicle_file)) for g in groups if g.vehicle_file is not None}
    ignored += [IgnoredFile(path=p.relative_to(root_real).as_posix(), reason=_why_not(p))
                for p in others if Path(os.path.realpath(p)) not in used]
    return groups, sorted(ignored, key=lambda i: i.path)


def _why_not(path: Path) -> str:
    """Why a file that is neither a table nor a sidecar is not a recording."""
    from quadtune.data.importers import importers

    suffix = path.suffix.lower()
    if suffix == ".toml":
        return "TOML file without a table of the same name and not a recording's vehicle file"
    for imp in importers():
        if suffix in imp.suffixes and suffix not in DATA_SUFFIXES:
            return f"{imp.description}, not a recording: convert it with quadtune import first"
    return NOT_A_RECORDING


def _walk(root_real: Path, out_dir):
    """What is under ``root_real`` (sorted walk).

    Returns the tables with a sidecar, the files and folders ignored so far, and the other
    files (not tables, not sidecars of tables; :func:`discover` sorts out the vehicle files).
    """
    skip_real = Path(os.path.realpath(out_dir)) if out_dir is not None else None
    found, ignored, others = [], [], []
    for folder, dirs, files in os.walk(root_real):
        here = Path(folder)
        keep = []
        for d in sorted(dirs):
            rel = (here / d).relative_to(root_real).as_posix() + "/"
            if skip_real is not None and Path(os.path.realpath(here / d)) == skip_real:
                continue                                  # the batch's own output
            if d.startswith(".") or d == "__pycache__":
                ignored.append(IgnoredFile(path=rel, reason="hidden folder, not searched"))
            elif (here / d / "batch.json").is_file():
                ignored.append(IgnoredFile(path=rel, reason="run folder of an earlier batch, "
                                                            "not searched"))
            else:
                keep.append(d)
        dirs[:] = keep
        tables = {Path(n).stem for n in files if Path(n).suffix.lower() in DATA_SUFFIXES
                  and not _NOT_DATA.match(Path(n).stem)}
        for name in sorted(files):
            path = here / name
            rel = path.relative_to(root_real).as_posix()
            if name.startswith("."):
                ignored.append(IgnoredFile(path=rel, reason="hidden file"))
                continue
            if path.suffix.lower() not in DATA_SUFFIXES:
                if not (path.suffix.lower() == ".toml" and path.stem in tables):
                    others.append(path)
                continue
            if _NOT_DATA.match(path.stem):
                ignored.append(IgnoredFile(path=rel, reason=NOT_A_RECORDING))
                continue
            sidecar = path.with_suffix(".toml")
            if not sidecar.is_file():
                ignored.append(IgnoredFile(path=rel, reason=f"no sidecar {sidecar.name}"))
                continue
            found.append(path)
    return found, ignored, others


def _vehicle_identity(data_path: Path, meta: dict):
    """(key, resolved file, its gains, name stem) of a sidecar's vehicle; key None if none."""
    table = meta.get("vehicle", {})
    if not isinstance(table, dict):
        return None, None, None, None
    if table.get("file"):
        try:
            where = vehicle_path(meta, data_path)
        except InputError:   # not found: a group of its own, whose worker says why
            return None, None, None, None
        try:
            vmeta = tomllib.loads(where.read_text(encoding="utf-8"))
        except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError):
            vmeta = {}  # the worker's loader reports it
        return "file:" + str(where), where, vmeta.get("fc", {}).get("gains"), where.stem
    if isinstance(table.get("inline"), dict):
        inline = table["inline"]
        stem = _safe_name(str(inline.get("name") or data_path.stem))
        return "inline:" + canonical_json(inline), None, inline.get("fc", {}).get("gains"), stem
    return None, None, None, None


def canonical_json(value) -> str:
    """JSON with sorted keys and integers as floats: equal TOML contents give equal text."""
    def norm(v):
        if isinstance(v, dict):
            return {str(k): norm(x) for k, x in v.items()}
        if isinstance(v, (list, tuple)):
            return [norm(x) for x in v]
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            return v if isinstance(v, (bool, str, type(None))) else str(v)
        return float(v)
    return json.dumps(norm(value), sort_keys=True, separators=(",", ":"))


def short_hash(text: str) -> str:
    """The first :data:`~quadtune.app.defaults.SHORT_HASH_CHARS` hex digits of ``text``'s SHA-256."""
    return hashlib.sha256(text.encode()).hexdigest()[:SHORT_HASH_CHARS]


def _safe_name(name: str) -> str:
    name = re.sub(r"[^A-Za-z0-9._-]+", "_", name).strip("._") or "group"
    return name[:MAX_NAME_CHARS]


def _unique_names(entries) -> list[RecordingGroup]:
    """Group names made unique (a name taken twice gets the key's hash appended)."""
    count = {}
    for base, _, _ in entries:
        count[_safe_name(base)] = count.get(_safe_name(base), 0) + 1
    out = []
    for base, key_hash, group in entries:
        name = _safe_name(base)
        if count[name] > 1:
            name = f"{name}-{key_hash}"
        out.append(dataclasses.replace(group, name=name))
    return sorted(out, key=lambda g: g.name)
