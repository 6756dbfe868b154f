"""The outcome of a whole batch: ``summary.csv``, ``summary.json``, the printed table.

The summary accounts for every file under the input folder (:meth:`BatchSummary.files`): each
recording (table and sidecar) used, left out or failed with its group's reason, each vehicle
file used, and every other file ignored with the reason.
"""

from __future__ import annotations

import csv
import dataclasses
import io
from dataclasses import dataclass, field
from pathlib import Path

from quadtune import __version__
from quadtune.data.atomic import write_text
from quadtune.data.jsonio import write_json

from quadtune.app.defaults import IGNORED_SHOWN, NOTE_MAX_CHARS, TIME_DECIMALS
from quadtune.app.index_page import index_html
from quadtune.app.outcome import BatchFailure, GroupOutcome, join_notes, yes_no

__all__ = ["SummaryRow", "FileEntry", "BatchSummary", "CSV_COLUMNS"]


@dataclass(frozen=True, kw_only=True)
class SummaryRow:
    """One group's row of ``summary.csv`` (and of :meth:`BatchSummary.to_pandas`).

    Attributes
    ----------
    group, status : str
    skipped : bool
    n_recordings : int
    recordings : str
        The recordings used, ``;``-separated.
    n_dropped : int
    objective_before, objective_after : float or None
    ratio : float or None
        ``objective_after / objective_before`` (None when not defined).
    safe, improved : bool or None
    tune_status, reason : str or None
    wall_time_s, cpu_time_s : float
        [s], to the millisecond.
    run_dir, report : str or None
        Relative to the output folder.
    """

    group: str
    status: str
    skipped: bool
    n_recordings: int
    recordings: str
    n_dropped: int
    objective_before: float | None
    objective_after: float | None
    ratio: float | None
    safe: bool | None
    improved: bool | None
    tune_status: str | None
    reason: str | None
    wall_time_s: float
    cpu_time_s: float
    run_dir: str | None
    report: str | None

    @classmethod
    def of(cls, g: GroupOutcome, out_dir: Path) -> "SummaryRow":
        """The row of outcome ``g`` of a batch into ``out_dir``."""
        ratio = (g.objective_after / g.objective_before
                 if g.objective_before and g.objective_after is not None else None)
        return cls(group=g.name, status=g.status, skipped=g.skipped,
                   n_recordings=len(g.recordings), recordings=";".join(g.recordings),
                   n_dropped=len(g.dropped), objective_before=g.objective_before,
                   objective_after=g.objective_after, ratio=ratio, safe=g.safe,
                   improved=g.improved, tune_status=g.tune_status, reason=g.reason,
                   wall_time_s=round(g.wall_time_s, TIME_DECIMALS),
                   cpu_time_s=round(g.cpu_time_s, TIME_DECIMALS),
                   run_dir=_rel(g.run_dir, out_dir), report=_rel(g.report, out_dir))

    def to_dict(self) -> dict:
        """Column name -> value, in the order of :data:`CSV_COLUMNS`."""
        return dataclasses.asdict(self)


CSV_COLUMNS = [f.name for f in dataclasses.fields(SummaryRow)]
"""The columns of ``summary.csv``."""


@dataclass(frozen=True, kw_only=True)
class FileEntry:
    """What the batch did with one file under the input folder (``summary.json``'s ``files``).

    Attributes
    ----------
    path : str
        Relative to the input folder (a folder not searched ends in ``/``).
    status : {"used", "dropped", "refused", "failed", "ignored"}
        ``"used"``: a recording (table or sidecar) of a tuned or identified group, or a vehicle
        file; ``"dropped"``: a recording left out of its group; ``"refused"``: a recording whose
        data cannot give a result (the group's reason says what to record); ``"failed"``: a
        recording of a group without a result; ``"ignored"``: not a recording.
    group : str or None
        The group (``;``-separated for a vehicle file of several).
    reason : str or None
        Why it was dropped, refused, failed or ignored; ``"vehicle file"`` for a vehicle file.
    """

    path: str
    status: str
    group: str | None = None
    reason: str | None = None

    def to_dict(self) -> dict:
        """``{"path", "status", "group", "reason"}``."""
        return dataclasses.asdict(self)


@dataclass(kw_only=True)
class BatchSummary:
    """The outcome of :func:`quadtune.app.batch.batch`.

    Attributes
    ----------
    groups : list of GroupOutcome
        In name order.
    ignored : list of quadtune.app.groups.IgnoredFile
        Data files that are not recordings.
    in_dir, out_dir : pathlib.Path
    strict : bool
        Whether any failure makes :attr:`exit_status` non-zero.
    wall_time_s : float
        [s]
    workers : str
        ``"local, N process(es)"`` or the Dask scheduler's address.
    vehicle_files : dict
        Vehicle file (relative to ``in_dir``; those outside it are not listed) -> the names of
        the groups that use it.
    paths : dict
        ``summary_csv``, ``summary_json``, ``index`` -> written files (set by :meth:`write`).
    pairs : list of quadtune.app.pair_batch.PairOutcome
        Before/after pairs of one craft's flight logs (``pairs/``).
    """

    groups: list
    ignored: list
    in_dir: Path
    out_dir: Path
    strict: bool = False
    wall_time_s: float = 0.0
    workers: str = ""
    vehicle_files: dict = field(default_factory=dict)
    paths: dict = field(default_factory=dict)
    pairs: list = field(default_factory=list)

    @property
    def failures(self) -> list[BatchFailure]:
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

    def files(self) -> list[FileEntry]:
        """Every file under the input folder and what became of it, sorted by path."""
        out = [FileEntry(path=p, status="used", group=";".join(names), reason="vehicle file")
               for p, names in self.vehicle_files.items()]
        for g in self.groups:
            status = g.status if g.status in ("failed", "refused") else "used"
            reason = g.reason if status != "used" else None
            dropped = {d.recording for d in g.dropped}   # listed once, as dropped, with why
            for rec in g.recordings:
                if rec not in dropped:
                    out += [FileEntry(path=p, status=status, group=g.name, reason=reason)
                            for p in _with_sidecar(rec)]
            for d in g.dropped:
                out += [FileEntry(path=p, status="dropped", group=g.name, reason=d.reason)
                        for p in _with_sidecar(d.recording)]
        out += [FileEntry(path=i.path, status="ignored", reason=i.reason) for i in self.ignored]
        return sorted(out, key=lambda e: e.path)

    def rows(self) -> list[SummaryRow]:
        """One :class:`SummaryRow` per group."""
        return [SummaryRow.of(g, self.out_dir) for g in self.groups]

    def to_dict(self) -> dict:
        """``summary.json``."""
        counts = {}
        for g in self.groups:
            counts[g.status] = counts.get(g.status, 0) + 1
        return {"quadtune": __version__, "in_dir": str(self.in_dir), "out_dir": str(self.out_dir),
                "workers": self.workers, "wall_time_s": self.wall_time_s, "strict": self.strict,
                "counts": dict(counts, skipped=self.n_skipped, failures=len(self.failures)),
                "groups": [g.to_dict() for g in self.groups],
                "failures": [f.to_dict() for f in self.failures],
                "ignored": [i.to_dict() for i in self.ignored],
                "pairs": [p.to_dict() for p in self.pairs],
                "files": [e.to_dict() for e in self.files()]}

    def to_pandas(self):
        """One row per group (the columns of ``summary.csv``)."""
        import pandas as pd

        return pd.DataFrame([r.to_dict() for r in self.rows()], columns=CSV_COLUMNS)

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
                note = join_notes(note, f"{len(g.dropped)} recording(s) left out")
            if g.failed or g.status in ("identified", "refused"):
                note = join_notes(note, _first_line(g.reason or ""))
            lines.append((g.name, g.status, str(len(g.recordings)), obj, yes_no(g.safe),
                          yes_no(g.improved), note))
        widths = [max(len(r[k]) for r in [head] + lines) for k in range(len(head) - 1)]
        fmt = "  ".join(f"{{:{w}}}" for w in widths) + "  {}"
        out = [fmt.format(*head), fmt.format(*("-" * w for w in widths), "-" * 4)]
        out += [fmt.format(*r) for r in lines]
        fails = self.failures
        out.append(f"{len(self.groups)} group(s): "
                   + ", ".join(f"{sum(g.status == s for g in self.groups)} {s}"
                               for s in ("tuned", "identified", "refused", "failed"))
                   + f"; {self.n_skipped} kept from an earlier run; {len(fails)} failure(s)"
                   + f"; {self.wall_time_s:.1f} s")
        for f in fails:
            out.append(f"FAILED {f.group}" + (f" [{f.recording}]" if f.recording else "")
                       + f": {f.reason}")
        for p in self.pairs:
            out.append(f"pair {p.name}: {p.status}"
                       + (f", the model ranks the gains as the logs do: {yes_no(p.agree)}"
                          if p.status != "failed" else "") + f" ({_first_line(p.reason)})")
        out += _ignored_lines(self.ignored)
        return "\n".join(out)

    def write(self) -> dict:
        """``summary.csv``, ``summary.json`` and ``index.html`` into ``out_dir`` (atomically)."""
        out = self.out_dir
        buf = io.StringIO()
        writer = csv.DictWriter(buf, fieldnames=CSV_COLUMNS, lineterminator="\n")
        writer.writeheader()
        for row in self.rows():
            writer.writerow({k: ("" if v is None else v) for k, v in row.to_dict().items()})
        self.paths = {"summary_csv": write_text(out / "summary.csv", buf.getvalue()),
                      "summary_json": write_json(out / "summary.json", self.to_dict()),
                      "index": write_text(out / "index.html", index_html(self))}
        return self.paths


def _rel(path, root) -> str | None:
    if path is None:
        return None
    try:
        return Path(path).relative_to(root).as_posix()
    except ValueError:
        return str(path)


def _with_sidecar(rel: str) -> list[str]:
    """A recording's table and its sidecar (relative paths)."""
    stem, dot, _ = rel.rpartition(".")
    return [rel, f"{stem}.toml"] if dot else [rel]


def _ignored_lines(ignored) -> list[str]:
    """One line per reason: ``ignored (reason): a, b, c and 4 more``."""
    by_reason = {}
    for i in ignored:
        by_reason.setdefault(i.reason, []).append(i.path)
    lines = []
    for reason, paths in by_reason.items():
        shown = ", ".join(paths[:IGNORED_SHOWN])
        more = f" and {len(paths) - IGNORED_SHOWN} more" if len(paths) > IGNORED_SHOWN else ""
        lines.append(f"ignored ({reason}): {shown}{more}")
    return lines


def _first_line(text: str) -> str:
    line = text.splitlines()[0] if text else ""
    return line if len(line) <= NOTE_MAX_CHARS else line[:NOTE_MAX_CHARS - 3] + "..."
