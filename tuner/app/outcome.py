"""What a batch group gave: its outcome, the recordings it left out and its failures.

:class:`GroupOutcome` crosses process boundaries (worker -> batch) and is stored in each group's
``batch.json`` (:meth:`GroupOutcome.to_dict` / :meth:`GroupOutcome.from_dict`).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path

__all__ = ["ALL_DROPPED", "BatchFailure", "DroppedRecording", "GroupOutcome", "yes_no",
           "join_notes"]

ALL_DROPPED = "no usable recording: every recording of the group failed its checks"
"""The reason of a group whose every recording was left out."""


@dataclass(frozen=True, kw_only=True)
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


@dataclass(frozen=True, kw_only=True)
class DroppedRecording:
    """A recording of a group that failed its checks and was left out.

    Attributes
    ----------
    recording : str
        Path relative to the input folder.
    reason : str
        The error message.
    """

    recording: str
    reason: str

    def to_dict(self) -> dict:
        """``{"recording", "reason"}``."""
        return dataclasses.asdict(self)


@dataclass(frozen=True, kw_only=True)
class GroupOutcome:
    """What one group's run gave.

    Attributes
    ----------
    name : str
    status : {"tuned", "identified", "refused", "failed"}
        ``"tuned"``: fitted and tuned (see ``safe`` and ``improved``); ``"identified"``:
        rate-loop identification only (no physical gains to tune); ``"refused"``: a limit of
        the data (a log too slow or too short for the rate fit), with what to record instead;
        ``"failed"``: what the tool could not do (unreadable input, a numerical failure).
    recordings : list of str
        The recordings used (paths relative to the input folder).
    dropped : list of DroppedRecording
        The group's recordings that failed their checks and were left out.
    reason : str or None
        Why the group failed or was refused, or why it was only identified.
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
    def failures(self) -> list[BatchFailure]:
        """The group's :class:`BatchFailure` entries (dropped recordings and its own failure)."""
        out = [BatchFailure(group=self.name, recording=d.recording, reason=d.reason)
               for d in self.dropped]
        if self.failed and not (self.dropped and self.reason == ALL_DROPPED):
            rec = self.recordings[0] if len(self.recordings) == 1 else None
            out.append(BatchFailure(group=self.name, recording=rec,
                                    reason=self.reason or "failed"))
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
        values = {k: v for k, v in d.items() if k in known}
        values["dropped"] = [DroppedRecording(recording=x["recording"], reason=x["reason"])
                             for x in values.get("dropped", ())]
        for key in ("run_dir", "report"):
            if values.get(key) is not None:
                values[key] = Path(values[key])
        return cls(**values)


def yes_no(flag) -> str:
    """``"yes"``, ``"no"``, or ``"-"`` for None."""
    return "-" if flag is None else ("yes" if flag else "no")


def join_notes(a: str, b: str) -> str:
    """``a; b`` without empty parts."""
    return "; ".join(s for s in (a, b) if s)
