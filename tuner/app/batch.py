"""Batch tuning: every recording under a folder, grouped by vehicle, in parallel workers.

:func:`batch` finds the recordings under a folder (a ``.csv``/``.parquet`` table with a TOML
sidecar of the same name), groups the recordings of one vehicle (same vehicle file and same FC
gains), and fits and tunes each group with :func:`quadtune.app.pipeline.tune_recordings`, in local worker
processes or on a Dask cluster. Each group gets its run folder ``out_dir/<group>/``, built in a
hidden temporary folder and renamed into place when complete, with a ``batch.json`` that records
a content hash of the group's inputs and the spec: a second run skips the groups whose hash is
unchanged, so a batch that was interrupted resumes where it stopped. One bad recording is listed
as a failure with its reason and does not stop the others.

A recording without physical FC gains (a PX4 or Betaflight import) cannot be tuned; a flight
log of 100 Hz or faster gets a rate-loop identification (:func:`quadtune.identify.rate_loop.fit_rate_loop`)
instead, any other is a failure that says why.
"""

from __future__ import annotations

import csv
import dataclasses
import hashlib
import html
import io
import json
import os
import re
import shutil
import sys
import threading
import time
import tomllib
import traceback
from dataclasses import dataclass, field
from pathlib import Path

from quadtune.model import InputError, QuadtuneError

from quadtune import __version__
from quadtune.data.atomic import atomic_path, write_text

__all__ = ["batch", "discover", "RecordingGroup", "GroupOutcome", "BatchFailure", "BatchSummary"]

BATCH_FORMAT = 1
"""Version of ``batch.json``; part of the content hash, so a new format redoes every group."""

DATA_SUFFIXES = (".csv", ".parquet", ".pq")
_NOT_DATA = re.compile(r"^(readme|licen[cs]e|copying|origin|notice|authors)([-_.].*)?$", re.I)
_FLIGHT_LOG_SOURCES = ("betaflight_blackbox", "px4_ulog")
_STALE = re.compile(r"^\..+\.(tmp|old)-\d+$")
_STALE_FILES = re.compile(r"^\.(summary\.csv|summary\.json|index\.html)\..+")
_LOCK_NAME = ".quadtune-batch.lock"
_PROCESS_LOCK = threading.Lock()   # one group at a time per process (see _run_group)
_START_PPID: int | None = None


# --------------------------------------------------------------------------------------------
# Discovery
# --------------------------------------------------------------------------------------------

@dataclass(frozen=True)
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


def discover(in_dir, out_dir=None) -> tuple[list[RecordingGroup], list[dict]]:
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
    ignored : list of dict
        ``{"path", "reason"}`` for the data files that are not recordings.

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
    skip_real = Path(os.path.realpath(out_dir)) if out_dir is not None else None
    found, ignored = [], []
    for folder, dirs, files in os.walk(root_real):
        here = Path(folder)
        dirs[:] = sorted(d for d in dirs if not d.startswith(".") and d != "__pycache__"
                         and (skip_real is None or Path(os.path.realpath(here / d)) != skip_real)
                         and not (here / d / "batch.json").is_file())
        for name in sorted(files):
            path = here / name
            if name.startswith(".") or path.suffix.lower() not in DATA_SUFFIXES:
                continue
            rel = path.relative_to(root_real).as_posix()
            if _NOT_DATA.match(path.stem):
                ignored.append({"path": rel, "reason": "documentation or licence file"})
                continue
            sidecar = path.with_suffix(".toml")
            if not sidecar.is_file():
                ignored.append({"path": rel, "reason": f"no sidecar {sidecar.name}"})
                continue
            found.append(path)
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
            singles.append((path, rel, None, "the sidecar cannot be read"))
            continue
        if meta.get("recording", {}).get("kind") == "motor_curve":
            ignored.append({"path": rel, "reason": "motor-curve table (read it with "
                                                   "quadtune.data.importers.read_rcbench)"})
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
            singles.append((path, rel, vehicle_file, " and ".join(missing)))
        else:
            key = (vehicle_key, _canonical(gains))
            entry = keyed.setdefault(key, {"stem": stem, "file": vehicle_file, "paths": []})
            entry["paths"].append((rel, path))
    groups = []
    for (vkey, gkey), entry in keyed.items():
        paths = tuple(p for _, p in sorted(entry["paths"]))
        base = f"{entry['stem']}-{_short_hash(gkey)}"
        groups.append((base, _short_hash(vkey + gkey), RecordingGroup(
            base, "tune", paths, entry["file"])))
    for path, rel, vehicle_file, note in singles:
        groups.append((path.stem, _short_hash(rel), RecordingGroup(
            path.stem, "single", (path,), vehicle_file, note)))
    return _unique_names(groups), ignored


def _vehicle_identity(data_path: Path, meta: dict):
    """(key, resolved file, its gains, name stem) of a sidecar's vehicle; key None if none."""
    table = meta.get("vehicle", {})
    if not isinstance(table, dict):
        return None, None, None, None
    if table.get("file"):
        where = Path(str(table["file"])).expanduser()
        if not where.is_absolute():
            where = data_path.parent / where
        where = Path(os.path.realpath(where))
        if not where.is_file():
            return None, None, None, None
        try:
            vmeta = tomllib.loads(where.read_text(encoding="utf-8"))
        except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError):
            vmeta = {}  # the worker's loader reports it
        return "file:" + str(where), where, vmeta.get("fc", {}).get("gains"), where.stem
    if isinstance(table.get("inline"), dict):
        inline = table["inline"]
        stem = _safe_name(str(inline.get("name") or data_path.stem))
        return "inline:" + _canonical(inline), None, inline.get("fc", {}).get("gains"), stem
    return None, None, None, None


def _canonical(value) -> str:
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


def _short_hash(text: str) -> str:
    return hashlib.sha256(text.encode()).hexdigest()[:8]


def _safe_name(name: str) -> str:
    name = re.sub(r"[^A-Za-z0-9._-]+", "_", name).strip("._") or "group"
    return name[:80]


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


# --------------------------------------------------------------------------------------------
# Results
# --------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class BatchFailure:
    """A recording or a group that produced no result.

    Attributes
    ----------
    group : str
    recording : str or None
        Path relative to the input folder; None when the whole group failed (fit or tuning).
    reason : str
        The error message (file, field, row, what was expected and found).
    """

    group: str
    recording: str | None
    reason: str

    def to_dict(self) -> dict:
        """``{"group", "recording", "reason"}``."""
        return dataclasses.asdict(self)


@dataclass
class GroupOutcome:
    """What one group's run gave.

    Attributes
    ----------
    name : str
    status : {"tuned", "identified", "failed"}
        ``"tuned"``: fitted and tuned (see ``safe`` and ``improved``); ``"identified"``:
        rate-loop identification only (no physical gains to tune); ``"failed"``: no result.
    recordings : list of str
        The recordings used (paths relative to the input folder).
    dropped : list of dict
        ``{"recording", "reason"}`` of the group's recordings that failed their checks and were
        left out.
    reason : str or None
        Why the group failed, or why it was only identified.
    objective_before, objective_after : float or None
        The tuning objective (spec's measure and aggregate) of the current and proposed gains.
    safe, improved : bool or None
        :class:`quadtune.tuning.tune.TuneResult`'s flags.
    tune_status : str or None
        :attr:`quadtune.tuning.tune.TuneResult.status`.
    notes : list of str
        Fit warnings, report problems.
    wall_time_s : float
        Time the group took in its worker [s] (of the run that made it when skipped).
    cpu_time_s : float
        CPU time of the worker for the group [s]; well below ``wall_time_s`` when the worker
        waited for a processor (more workers than free cores).
    skipped : bool
        True when the result of an earlier run with the same inputs and spec was kept.
    retry : bool
        The failure was unexpected (not an input or numerical error): the next run tries again.
    input_hash : str
        Content hash of the inputs and the spec (``batch.json``).
    run_dir : pathlib.Path or None
        The group's folder.
    report : pathlib.Path or None
        Its ``report/report.html`` when written.
    """

    name: str
    status: str
    recordings: list = field(default_factory=list)
    dropped: list = field(default_factory=list)
    reason: str | None = None
    objective_before: float | None = None
    objective_after: float | None = None
    safe: bool | None = None
    improved: bool | None = None
    tune_status: str | None = None
    notes: list = field(default_factory=list)
    wall_time_s: float = 0.0
    cpu_time_s: float = 0.0
    skipped: bool = False
    retry: bool = False
    input_hash: str = ""
    run_dir: Path | None = None
    report: Path | None = None

    @property
    def failed(self) -> bool:
        """Whether the group gave no result."""
        return self.status == "failed"

    @property
    def failures(self) -> list:
        """The group's :class:`BatchFailure` entries (dropped recordings and its own failure)."""
        out = [BatchFailure(self.name, d["recording"], d["reason"]) for d in self.dropped]
        if self.failed and not (self.dropped and self.reason == _ALL_DROPPED):
            rec = self.recordings[0] if len(self.recordings) == 1 else None
            out.append(BatchFailure(self.name, rec, self.reason or "failed"))
        return out

    def to_dict(self) -> dict:
        """JSON-ready (paths as strings)."""
        d = dataclasses.asdict(self)
        d["run_dir"] = None if self.run_dir is None else str(self.run_dir)
        d["report"] = None if self.report is None else str(self.report)
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "GroupOutcome":
        """Inverse of :meth:`to_dict` (unknown keys ignored)."""
        known = {f.name for f in dataclasses.fields(cls)}
        out = cls(**{k: v for k, v in d.items() if k in known})
        out.run_dir = None if out.run_dir is None else Path(out.run_dir)
        out.report = None if out.report is None else Path(out.report)
        return out


_ALL_DROPPED = "no usable recording: every recording of the group failed its checks"


@dataclass
class BatchSummary:
    """The outcome of :func:`batch`.

    Attributes
    ----------
    groups : list of GroupOutcome
        In name order.
    ignored : list of dict
        Data files that are not recordings (``{"path", "reason"}``).
    in_dir, out_dir : pathlib.Path
    strict : bool
        Whether any failure makes :attr:`exit_status` non-zero.
    wall_time_s : float
    workers : str
        ``"local, N processes"`` or the Dask scheduler's address.
    paths : dict
        ``summary_csv``, ``summary_json``, ``index`` -> written files.
    """

    groups: list
    ignored: list
    in_dir: Path
    out_dir: Path
    strict: bool = False
    wall_time_s: float = 0.0
    workers: str = ""
    paths: dict = field(default_factory=dict)

    @property
    def failures(self) -> list:
        """Every :class:`BatchFailure`: recordings left out and groups without a result."""
        return [f for g in self.groups for f in g.failures]

    @property
    def ok(self) -> bool:
        """No failure."""
        return not self.failures

    @property
    def exit_status(self) -> int:
        """0, or 1 when ``strict`` and anything failed (the CLI's exit status)."""
        return 1 if self.strict and self.failures else 0

    @property
    def n_skipped(self) -> int:
        """Groups whose earlier result was kept."""
        return sum(g.skipped for g in self.groups)

    def to_dict(self) -> dict:
        """``summary.json``."""
        counts = {}
        for g in self.groups:
            counts[g.status] = counts.get(g.status, 0) + 1
        return {"quadtune": __version__, "in_dir": str(self.in_dir), "out_dir": str(self.out_dir),
                "workers": self.workers, "wall_time_s": self.wall_time_s, "strict": self.strict,
                "counts": dict(counts, skipped=self.n_skipped, failures=len(self.failures)),
                "groups": [g.to_dict() for g in self.groups],
                "failures": [f.to_dict() for f in self.failures], "ignored": self.ignored}

    def to_pandas(self):
        """One row per group (the columns of ``summary.csv``)."""
        import pandas as pd

        return pd.DataFrame(self._rows(), columns=_CSV_COLUMNS)

    def _rows(self) -> list:
        rows = []
        for g in self.groups:
            ratio = (g.objective_after / g.objective_before
                     if g.objective_before and g.objective_after is not None else None)
            rows.append({"group": g.name, "status": g.status, "skipped": g.skipped,
                         "n_recordings": len(g.recordings), "recordings": ";".join(g.recordings),
                         "n_dropped": len(g.dropped), "objective_before": g.objective_before,
                         "objective_after": g.objective_after, "ratio": ratio, "safe": g.safe,
                         "improved": g.improved, "tune_status": g.tune_status,
                         "reason": g.reason, "wall_time_s": round(g.wall_time_s, 3),
                         "cpu_time_s": round(g.cpu_time_s, 3),
                         "run_dir": _rel(g.run_dir, self.out_dir),
                         "report": _rel(g.report, self.out_dir)})
        return rows

    def table(self) -> str:
        """The summary as a plain-text table (what the CLI prints)."""
        head = ("group", "status", "recs", "objective before -> after", "safe", "improved", "note")
        lines = []
        for g in self.groups:
            if g.objective_before is not None and g.objective_after is not None:
                obj = f"{g.objective_before:.4g} -> {g.objective_after:.4g}"
                if g.objective_before:
                    obj += f" ({g.objective_after / g.objective_before:.2f}x)"
            else:
                obj = "-"
            note = "unchanged, kept" if g.skipped else ""
            if g.dropped:
                note = _join(note, f"{len(g.dropped)} recording(s) left out")
            if g.failed or g.status == "identified":
                note = _join(note, _first_line(g.reason or ""))
            lines.append((g.name, g.status, str(len(g.recordings)), obj, _yes(g.safe),
                          _yes(g.improved), note))
        widths = [max(len(r[k]) for r in [head] + lines) for k in range(len(head) - 1)]
        fmt = "  ".join(f"{{:{w}}}" for w in widths) + "  {}"
        out = [fmt.format(*head), fmt.format(*("-" * w for w in widths), "-" * 4)]
        out += [fmt.format(*r) for r in lines]
        fails = self.failures
        out.append(f"{len(self.groups)} group(s): "
                   + ", ".join(f"{sum(g.status == s for g in self.groups)} {s}"
                               for s in ("tuned", "identified", "failed"))
                   + f"; {self.n_skipped} kept from an earlier run; {len(fails)} failure(s)"
                   + f"; {self.wall_time_s:.1f} s")
        for f in fails:
            out.append(f"FAILED {f.group}" + (f" [{f.recording}]" if f.recording else "")
                       + f": {f.reason}")
        return "\n".join(out)

    def write(self) -> dict:
        """``summary.csv``, ``summary.json`` and ``index.html`` into ``out_dir`` (atomically)."""
        out = self.out_dir
        buf = io.StringIO()
        writer = csv.DictWriter(buf, fieldnames=_CSV_COLUMNS, lineterminator="\n")
        writer.writeheader()
        for row in self._rows():
            writer.writerow({k: ("" if v is None else v) for k, v in row.items()})
        self.paths = {"summary_csv": write_text(out / "summary.csv", buf.getvalue()),
                      "summary_json": write_text(out / "summary.json",
                                                 json.dumps(self.to_dict(), indent=2)),
                      "index": write_text(out / "index.html", self._html())}
        return self.paths

    def _html(self) -> str:
        e = html.escape
        rows = []
        for g, r in zip(self.groups, self._rows()):
            link = e(g.name)
            if r["report"]:
                link = f'<a href="{e(r["report"])}">{e(g.name)}</a>'
            elif r["run_dir"] and g.status == "identified":
                link = f'<a href="{e(r["run_dir"])}/rate_fit.png">{e(g.name)}</a>'
            elif r["run_dir"]:
                link = f'<a href="{e(r["run_dir"])}/">{e(g.name)}</a>'
            obj = "-"
            if g.objective_before is not None and g.objective_after is not None:
                obj = f"{g.objective_before:.4g} &rarr; {g.objective_after:.4g}"
                if r["ratio"] is not None:
                    obj += f" ({r['ratio']:.2f}&times;)"
            note = g.tune_status or g.reason or ""
            if g.skipped:
                note = _join("kept from an earlier run (inputs and spec unchanged)", note)
            if g.dropped:
                note = _join(note, f"{len(g.dropped)} recording(s) left out, see below")
            rows.append(f'<tr class="{e(g.status)}"><td>{link}</td><td>{e(g.status)}</td>'
                        f'<td>{len(g.recordings)}</td><td class="num">{obj}</td>'
                        f'<td>{_yes(g.safe)}</td>'
                        f'<td>{_yes(g.improved)}</td><td>{e(note)}</td></tr>')
        fails = "".join(f"<tr><td>{e(f.group)}</td><td>{e(f.recording or '(group)')}</td>"
                        f"<td>{e(f.reason)}</td></tr>" for f in self.failures)
        ignored = "".join(f"<li>{e(i['path'])}: {e(i['reason'])}</li>" for i in self.ignored)
        return f"""<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8"><title>quadtune batch: {e(str(self.in_dir))}</title>
<style>
body {{ font-family: sans-serif; margin: 2em; }}
table {{ border-collapse: collapse; }} td, th {{ border: 1px solid #ccc; padding: 4px 8px; }}
th {{ background: #eee; text-align: left; }} tr.failed td {{ background: #fdd; }}
td.num {{ white-space: nowrap; }}
tr.identified td {{ background: #ffd; }}
</style></head><body>
<h1>quadtune batch</h1>
<p>Input <code>{e(str(self.in_dir))}</code>, {len(self.groups)} group(s), {self.n_skipped} kept
from an earlier run, {len(self.failures)} failure(s), {self.wall_time_s:.1f} s
({e(self.workers)}), quadtune {e(__version__)}.</p>
<table><tr><th>group</th><th>status</th><th>recordings</th><th>objective before &rarr; after</th>
<th>safe</th><th>improved</th><th>note</th></tr>
{chr(10).join(rows)}
</table>
<h2>Failures</h2>
{"<table><tr><th>group</th><th>recording</th><th>reason</th></tr>" + fails + "</table>"
 if fails else "<p>None.</p>"}
{"<h2>Not recordings</h2><ul>" + ignored + "</ul>" if ignored else ""}
</body></html>
"""


_CSV_COLUMNS = ["group", "status", "skipped", "n_recordings", "recordings", "n_dropped",
                "objective_before", "objective_after", "ratio", "safe", "improved",
                "tune_status", "reason", "wall_time_s", "cpu_time_s", "run_dir", "report"]


def _rel(path, root) -> str | None:
    if path is None:
        return None
    try:
        return Path(path).relative_to(root).as_posix()
    except ValueError:
        return str(path)


def _yes(flag) -> str:
    return "-" if flag is None else ("yes" if flag else "no")


def _join(a: str, b: str) -> str:
    return "; ".join(s for s in (a, b) if s)


def _first_line(text: str) -> str:
    line = text.splitlines()[0] if text else ""
    return line if len(line) <= 120 else line[:117] + "..."


# --------------------------------------------------------------------------------------------
# The batch
# --------------------------------------------------------------------------------------------

def batch(in_dir, out_dir, *, jobs: int | None = None, scheduler=None, strict: bool = False,
          spec=None, spec_path=None, payload=None, progress: bool = True,
          force: bool = False, report: bool = True, report_pdf: bool = True) -> BatchSummary:
    """Fit and tune every vehicle's recordings under ``in_dir``; results into ``out_dir``.

    Parameters
    ----------
    in_dir : path-like
        Folder searched recursively for recordings (see :func:`discover`); only read.
    out_dir : path-like
        ``<group>/`` run folders (:meth:`quadtune.app.pipeline.RunResult.save`, ``report/`` and
        ``batch.json``), ``summary.csv``, ``summary.json`` and ``index.html``. May lie inside
        ``in_dir`` (it is then not searched); one batch at a time per folder.
    jobs : int, optional
        Local worker processes (default ``os.cpu_count()``); ignored with ``scheduler``.
    scheduler : str or dask.distributed.Client or cluster, optional
        Run the groups on this Dask cluster instead (``dask.distributed.Client(scheduler)``);
        its workers must import quadtune and see ``in_dir`` and ``out_dir`` at the same paths.
    strict : bool
        Any failure makes :attr:`BatchSummary.exit_status` 1 (the groups still all run).
    spec : quadtune.tuning.tune.TuneSpec, optional
        Default ``TuneSpec()``.
    spec_path : path-like, optional
        Read the spec from this TOML file instead (not with ``spec``).
    payload : model.Payload, optional
        An extra payload scenario for every group (default: each group's recordings' payload).
    progress : bool
        A progress bar (tqdm) on stderr when it is a terminal.
    force : bool
        Redo every group, also those whose inputs and spec are unchanged.
    report : bool
        Write each tuned group's report (:func:`quadtune.report.report.write_report`, when that module
        exists) into ``<group>/report/``, after the run folder is in place (the report names its
        folder). A batch killed while writing a report writes only the report the next time.
    report_pdf : bool
        Also the report's PDF.

    Returns
    -------
    BatchSummary
        Also written as ``out_dir/summary.csv``, ``summary.json`` and ``index.html``.

    Raises
    ------
    InputError
        ``in_dir`` missing, not a folder or without recordings; ``out_dir`` equal to ``in_dir``
        or used by another batch; bad ``jobs``; both ``spec`` and ``spec_path``; Dask missing.
    """
    from quadtune.tuning.tune import TuneSpec

    t_start = time.perf_counter()
    if spec is not None and spec_path is not None:
        raise InputError("give either spec or spec_path, not both", field="spec_path")
    if spec_path is not None:
        spec = TuneSpec.from_toml(spec_path)
    spec = spec if spec is not None else TuneSpec()
    if not isinstance(spec, TuneSpec):
        raise TypeError(f"spec must be a TuneSpec, got {type(spec).__name__}")
    if jobs is not None and (isinstance(jobs, bool) or not isinstance(jobs, int) or jobs < 1):
        raise InputError(f"expected a number of worker processes >= 1, got {jobs!r}", field="jobs")
    in_root = Path(os.path.realpath(in_dir)) if Path(in_dir).exists() else Path(in_dir)
    out = Path(os.path.abspath(out_dir))
    if Path(os.path.realpath(out)) == in_root:
        raise InputError("the output folder must differ from the input folder", path=out,
                         field="out_dir")
    groups, ignored = discover(in_root, out)
    out.mkdir(parents=True, exist_ok=True)
    with _batch_lock(out):
        _clean_stale(out)
        spec_text = _canonical(dataclasses.asdict(spec))
        payload_text = _canonical(dataclasses.asdict(payload)) if payload is not None else "null"
        outcomes, tasks = {}, []
        for group in groups:
            digest, inputs = _group_hash(group, in_root, spec_text, payload_text)
            task = {"name": group.name, "kind": group.kind, "note": group.note,
                    "recordings": [str(p) for p in group.recordings],
                    "relative": [p.relative_to(in_root).as_posix() for p in group.recordings],
                    "out_dir": str(out), "spec": spec, "payload": payload, "hash": digest,
                    "inputs": inputs, "size": sum(_size(p) for p in group.recordings),
                    "report": bool(report), "report_pdf": bool(report_pdf)}
            kept, record = (None, None) if force else _kept(out / group.name, digest)
            if (kept is not None and report and kept.status == "tuned"
                    and record.get("report") not in ("done", "failed")):
                # killed while writing the report, or none was asked for: only the report
                tasks.append(dict(task, kind="report", outcome=kept.to_dict(), size=0))
            elif kept is not None:
                outcomes[group.name] = kept
            else:
                tasks.append(task)
        tasks.sort(key=lambda t: (-t["size"], t["name"]))  # longest first: better balance
        if not tasks:
            workers = "none (every group kept)"
        elif scheduler is not None:
            workers = _run_dask(tasks, scheduler, outcomes, progress)
        else:
            n = min(jobs or os.cpu_count() or 1, max(len(tasks), 1))
            workers = f"local, {n} process(es)"
            _run_local(tasks, n, outcomes, progress)
        results = []
        for group in groups:
            o = outcomes[group.name]
            o.run_dir = out / group.name if (out / group.name / "batch.json").is_file() else None
            page = out / group.name / "report" / "report.html"
            o.report = page if o.run_dir is not None and page.is_file() else None
            results.append(o)
        summary = BatchSummary(results, ignored, in_root, out, strict, 0.0, workers)
        summary.wall_time_s = time.perf_counter() - t_start
        summary.write()
    return summary


def _group_hash(group: RecordingGroup, in_root: Path, spec_text: str, payload_text: str):
    """Content hash of a group's inputs (tables, sidecars, vehicle file) and the settings."""
    h = hashlib.sha256()
    inputs = []
    h.update(f"quadtune-batch {BATCH_FORMAT} {__version__} {group.kind}\n".encode())
    files = []
    for p in group.recordings:
        files += [p, p.with_suffix(".toml")]
    if group.vehicle_file is not None:
        files.append(group.vehicle_file)
    for p in files:
        digest = _file_sha(p)
        try:
            name = p.relative_to(in_root).as_posix()
        except ValueError:
            name = str(p)
        inputs.append({"path": name, "sha256": digest})
        h.update(f"{name}\0{digest}\n".encode())
    h.update(spec_text.encode() + b"\n" + payload_text.encode())
    return h.hexdigest(), inputs


def _file_sha(path: Path) -> str:
    h = hashlib.sha256()
    try:
        with open(path, "rb") as fh:
            for chunk in iter(lambda: fh.read(1 << 20), b""):
                h.update(chunk)
    except OSError as exc:
        return f"unreadable: {exc.strerror or exc}"
    return h.hexdigest()


def _size(path: Path) -> int:
    try:
        return path.stat().st_size
    except OSError:
        return 0


def _kept(folder: Path, digest: str):
    """(earlier outcome, ``batch.json``) when ``folder`` holds a final result for ``digest``,
    else ``(None, None)``."""
    try:
        record = json.loads((folder / "batch.json").read_text(encoding="utf-8"))
        if record.get("format") != BATCH_FORMAT or record.get("hash") != digest:
            return None, None
        outcome = GroupOutcome.from_dict(record["outcome"])
    except (OSError, ValueError, KeyError, TypeError):
        return None, None
    if outcome.retry:
        return None, None
    outcome.skipped = True
    return outcome, record


class _batch_lock:
    """An exclusive lock on ``out_dir`` for the batch's duration (POSIX ``flock``)."""

    def __init__(self, out: Path):
        self.path = out / _LOCK_NAME
        self.fh = None

    def __enter__(self):
        try:
            import fcntl
        except ImportError:           # not POSIX: no lock
            return self
        self.fh = open(self.path, "a")
        try:
            fcntl.flock(self.fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            self.fh.close()
            raise InputError("another quadtune batch is writing to this folder",
                             path=self.path.parent, field="out_dir") from None
        return self

    def __exit__(self, *exc):
        if self.fh is not None:
            self.fh.close()           # releases the lock
        return False


def _clean_stale(out: Path) -> None:
    """Remove what killed runs left: temporary group folders and half-written summaries."""
    for entry in out.iterdir():
        if entry.is_dir() and _STALE.match(entry.name):
            shutil.rmtree(entry, ignore_errors=True)
        elif entry.is_file() and _STALE_FILES.match(entry.name):
            entry.unlink(missing_ok=True)


def _progress_bar(total: int, progress: bool):
    enabled = progress and total > 0 and sys.stderr.isatty()
    if not enabled:
        return None
    try:
        from tqdm import tqdm
    except ImportError:
        return None
    return tqdm(total=total, unit="group", desc="quadtune batch", file=sys.stderr)


def _run_local(tasks, n_workers: int, outcomes: dict, progress: bool) -> None:
    """Run ``tasks`` in ``n_workers`` fresh processes (forkserver, else spawn)."""
    if not tasks:
        return
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor, as_completed

    methods = mp.get_all_start_methods()
    ctx = mp.get_context("forkserver" if "forkserver" in methods else "spawn")
    bar = _progress_bar(len(tasks), progress)
    from quadtune.tuning.tune import available_cores

    cores = available_cores()
    pool = ProcessPoolExecutor(max_workers=n_workers, mp_context=ctx, initializer=_set_threads,
                               initargs=(max(1, cores // n_workers),))
    try:
        futures = {pool.submit(_run_group, task): task for task in tasks}
        for fut in as_completed(futures):
            task = futures[fut]
            outcomes[task["name"]] = _collect(fut, task)
            if bar is not None:
                bar.set_postfix_str(task["name"], refresh=False)
                bar.update()
    except BaseException:
        pool.shutdown(wait=False, cancel_futures=True)
        raise
    else:
        pool.shutdown(wait=True)
    finally:
        if bar is not None:
            bar.close()


def _set_threads(n: int) -> None:
    """Worker start-up: the tuner's IPOPT starts share the cores with the other workers."""
    os.environ.setdefault("QUADTUNE_THREADS", str(n))


def _run_dask(tasks, scheduler, outcomes: dict, progress: bool) -> str:
    """Run ``tasks`` on a Dask cluster; returns its description."""
    try:
        from dask.distributed import Client, as_completed
    except ImportError:
        raise InputError("a Dask scheduler needs dask.distributed: pip install "
                         "'dask[distributed]'", field="scheduler") from None
    own = not isinstance(scheduler, Client)
    client = Client(scheduler) if own else scheduler
    try:
        where = f"dask, {client.scheduler.address}"
        if not tasks:
            return where
        bar = _progress_bar(len(tasks), progress)
        futures = [client.submit(_run_group, task, pure=False, key=f"quadtune-{task['name']}-"
                                 f"{task['hash'][:12]}-{os.getpid()}-{time.time_ns()}")
                   for task in tasks]
        by_key = {f.key: t for f, t in zip(futures, tasks)}
        try:
            for fut in as_completed(futures):
                task = by_key[fut.key]
                outcomes[task["name"]] = _collect(fut, task)
                if bar is not None:
                    bar.update()
        except BaseException:
            client.cancel(futures)
            raise
        finally:
            if bar is not None:
                bar.close()
        return where
    finally:
        if own:
            client.close()


def _collect(fut, task) -> GroupOutcome:
    """A finished future's outcome; a worker that died is a failure to retry next time."""
    try:
        return GroupOutcome.from_dict(fut.result())
    except Exception as exc:  # noqa: BLE001 - a crashed worker (BrokenProcessPool, KilledWorker)
        return GroupOutcome(task["name"], "failed", list(task["relative"]),
                            reason=f"the worker failed: {type(exc).__name__}: {exc}",
                            retry=True, input_hash=task["hash"])


# --------------------------------------------------------------------------------------------
# The worker
# --------------------------------------------------------------------------------------------

def _run_group(task: dict) -> dict:
    """Run one group into ``out_dir/.<name>.tmp-<pid>``, then rename it to ``out_dir/<name>``.

    Runs in a worker process. Input and numerical errors become a failed outcome (written, so
    that the next run skips it while the inputs are unchanged); any other exception too, marked
    to be retried. A worker whose parent died (the batch was killed) commits nothing.
    """
    global _START_PPID
    with _PROCESS_LOCK:  # compiled code, cwd changes and matplotlib: one group per process
        if _START_PPID is None:
            _START_PPID = os.getppid()
        out = Path(task["out_dir"])
        final = out / task["name"]
        if task["kind"] == "report":
            outcome = GroupOutcome.from_dict(task["outcome"])
            outcome.skipped = False
            return _finish_report(task, final, outcome).to_dict()
        tmp = out / f".{task['name']}.tmp-{os.getpid()}"
        if tmp.exists():
            shutil.rmtree(tmp)
        tmp.mkdir(parents=True)
        t0, c0 = time.perf_counter(), time.process_time()
        try:
            if final.exists() and not (final / "batch.json").is_file():
                raise InputError("exists and is not a quadtune batch folder; not replaced",
                                 path=final, field="out_dir")
            outcome = _compute(task, tmp)
            outcome.wall_time_s = time.perf_counter() - t0
            outcome.cpu_time_s = time.process_time() - c0
            outcome.input_hash = task["hash"]
            pending = outcome.status == "tuned" and task["report"]
            _write_record(tmp, task, outcome, "pending" if pending else "none")
            _check_parent()
            _commit(tmp, final)
        except InputError as exc:    # the folder name is taken by something else
            shutil.rmtree(tmp, ignore_errors=True)
            return GroupOutcome(task["name"], "failed", list(task["relative"]), reason=str(exc),
                                retry=True, input_hash=task["hash"],
                                wall_time_s=time.perf_counter() - t0).to_dict()
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise
        if pending:
            outcome = _finish_report(task, final, outcome)
        return outcome.to_dict()


def _write_record(folder: Path, task: dict, outcome: GroupOutcome, report: str) -> None:
    """``batch.json``: the inputs' hash, the outcome and the report's state."""
    record = {"format": BATCH_FORMAT, "hash": task["hash"], "quadtune": __version__,
              "inputs": task["inputs"], "finished": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
              "report": report, "outcome": outcome.to_dict()}
    write_text(folder / "batch.json", json.dumps(record, indent=2, default=str))


def _check_parent() -> None:
    """Stop a worker whose batch was killed (it was handed to another parent)."""
    if os.getppid() != _START_PPID:
        raise SystemExit("the batch that started this worker is gone")


def _finish_report(task: dict, final: Path, outcome: GroupOutcome) -> GroupOutcome:
    """Write the report of the run folder in place, then mark ``batch.json`` final."""
    _check_parent()
    t0, c0 = time.perf_counter(), time.process_time()
    state, notes = _report(final, task["report_pdf"])
    outcome.notes = [n for n in outcome.notes if not n.startswith("report ")] + notes
    outcome.wall_time_s += time.perf_counter() - t0
    outcome.cpu_time_s += time.process_time() - c0
    _write_record(final, task, outcome, state)
    return outcome


def _commit(tmp: Path, final: Path) -> None:
    """Put the finished ``tmp`` folder in place of ``final`` (two renames when it exists)."""
    if not final.exists():
        os.replace(tmp, final)
        return
    old = final.parent / f".{final.name}.old-{os.getpid()}"
    if old.exists():
        shutil.rmtree(old)
    os.replace(final, old)
    os.replace(tmp, final)
    shutil.rmtree(old, ignore_errors=True)


def _compute(task: dict, folder: Path) -> GroupOutcome:
    """The group's results into ``folder``; every error becomes a failed outcome."""
    name, rel = task["name"], list(task["relative"])
    try:
        if task["kind"] == "tune":
            return _tune_group(task, folder)
        return _single(task, folder)
    except QuadtuneError as exc:
        _write_error(folder, exc)
        try:
            from quadtune.report.report import write_failure_report

            write_failure_report(folder, task["recordings"], str(exc), title=name)
        except Exception as report_exc:  # noqa: BLE001 - the failure itself is what matters
            _write_error(folder / "report", report_exc)
        return GroupOutcome(name, "failed", rel, reason=str(exc))
    except Exception as exc:  # noqa: BLE001 - a bug or a crash of a library: report, retry later
        _write_error(folder, exc)
        return GroupOutcome(name, "failed", rel, reason=f"{type(exc).__name__}: {exc}",
                            retry=True)


def _write_error(folder: Path, exc: BaseException) -> None:
    text = "".join(traceback.format_exception(type(exc), exc, exc.__traceback__))
    write_text(folder / "error.txt", text)


def _tune_group(task: dict, folder: Path) -> GroupOutcome:
    """Check each recording, fit and tune the rest together, save the run and its report."""
    from quadtune.app.pipeline import tune_recordings
    from quadtune.data.recording import load_recording
    from quadtune.stand.run import stand_run

    recs, used, dropped = [], [], []
    for path, rel in zip(task["recordings"], task["relative"]):
        try:
            rec = load_recording(path)
            run = stand_run(rec)
            run.require_gains("tuning")
            if run.angles is None:
                rec.require(["roll", "pitch", "yaw"], purpose="the closed-loop fit")
            recs.append(rec)
            used.append(rel)
        except InputError as exc:
            dropped.append({"recording": rel, "reason": str(exc)})
    outcome = GroupOutcome(task["name"], "failed", used, dropped)
    while True:
        if not recs:
            outcome.reason = _ALL_DROPPED
            outcome.recordings = list(task["relative"])
            write_text(folder / "error.txt", "\n".join(
                f"{d['recording']}: {d['reason']}" for d in dropped) + "\n")
            return outcome
        try:
            run = tune_recordings(recs, spec=task["spec"], payload=task["payload"])
            break
        except QuadtuneError as exc:
            k = _culprit(exc, recs) if isinstance(exc, InputError) else None
            if k is None or len(recs) == 1:
                _write_error(folder, exc)
                outcome.reason = str(exc)
                return outcome
            # a recording the checks above let through: leave it out, go on with the others
            dropped.append({"recording": used.pop(k), "reason": str(exc)})
            recs.pop(k)
    run.save(folder)
    res = run.tune
    outcome.status = "tuned"
    outcome.objective_before = float(res.objective_before)
    outcome.objective_after = float(res.objective_after)
    outcome.safe, outcome.improved = bool(res.safe), bool(res.improved)
    outcome.tune_status = res.status
    if run.fit is not None:
        outcome.notes += [f"fit: {w}" for w in run.fit.warnings_]
    return outcome


def _culprit(exc: InputError, recs) -> int | None:
    """Index of the recording an error names (its table or sidecar), or None."""
    if not exc.path:
        return None
    named = os.path.realpath(exc.path)
    for k, rec in enumerate(recs):
        if rec.path is not None and named in (os.path.realpath(rec.path),
                                              os.path.realpath(rec.path.with_suffix(".toml"))):
            return k
    return None


def _report(folder: Path, pdf: bool) -> tuple[str, list]:
    """Write the run's report when :mod:`quadtune.report.report` exists: (state, notes)."""
    try:
        from quadtune.report.report import write_report
    except ImportError:
        return "unavailable", ["report skipped: quadtune.report.report is not available"]
    try:
        write_report(folder, pdf=pdf)
    except Exception as exc:  # noqa: BLE001 - a report problem must not lose the run
        _write_error(folder / "report", exc)
        return "failed", [f"report failed: {type(exc).__name__}: {exc}"]
    return "done", []


def _single(task: dict, folder: Path) -> GroupOutcome:
    """A recording that cannot be tuned: rate-loop identification of a fast flight log."""
    from quadtune.data.recording import load_recording

    rel = list(task["relative"])
    rec = load_recording(task["recordings"][0])   # raises the loader's message when broken
    cannot = f"cannot tune: {task['note']}"
    source = rec.meta.get("recording", {}).get("source")
    gyro = all(rec.has(c) for c in ("p", "q", "r")) and rec.has("cmd_1")
    if source not in _FLIGHT_LOG_SOURCES or not gyro:
        raise InputError(cannot, path=rec.sidecar_path or rec.path)
    from quadtune.identify.rate_loop import fit_rate_loop

    try:
        result = fit_rate_loop(rec)
    except InputError as exc:
        where = f" (field '{exc.field}')" if exc.field else ""
        raise InputError(f"{cannot}; rate-loop identification not possible either{where}: "
                         f"{exc.message}", path=rec.path) from None
    write_text(folder / "rate_fit.json", json.dumps(result.to_dict(), indent=2, default=str))
    with atomic_path(folder / "rate_fit.csv") as tmp:
        result.to_pandas().to_csv(tmp)
    result.plot(folder / "rate_fit.png")
    import matplotlib.pyplot as plt

    plt.close("all")
    try:
        from quadtune.report.report import write_identification_report

        write_identification_report(folder, title=task["name"],
                                    reason=f"{cannot}; rate-loop identification only")
    except ImportError:
        pass
    return GroupOutcome(task["name"], "identified", rel,
                        reason=f"rate-loop identification only ({cannot})",
                        notes=[f"rate fit: {w}" for w in result.warnings])
