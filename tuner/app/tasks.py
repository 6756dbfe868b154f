"""The typed task of one batch group, its content hash and its ``batch.json`` record.

A :class:`GroupTask` is what a worker needs to run one group (it is pickled to local processes
and Dask workers). The content hash of a group's inputs and settings decides whether an earlier
result in the output folder is kept (:func:`kept_outcome`).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import socket
import time
from dataclasses import dataclass
from pathlib import Path

from quadtune import __version__
from quadtune.model import InputError
from quadtune.data.jsonio import write_json

from quadtune.app.defaults import BATCH_FORMAT, HASH_CHUNK_BYTES, LOCK_NAME
from quadtune.app.groups import RecordingGroup, canonical_json
from quadtune.app.outcome import GroupOutcome

__all__ = ["InputFile", "GroupTask", "KeptResult", "BatchLock", "make_task", "kept_outcome",
           "write_record", "settings_text", "lock_owner"]


@dataclass(frozen=True, kw_only=True)
class InputFile:
    """One input file of a group and its content hash (``batch.json``'s ``inputs``).

    Attributes
    ----------
    path : str
        Relative to the input folder (absolute when outside it, e.g. a shared vehicle file).
    sha256 : str
        Hex digest, or ``"unreadable: <why>"``.
    """

    path: str
    sha256: str

    def to_dict(self) -> dict:
        """``{"path", "sha256"}``."""
        return dataclasses.asdict(self)


@dataclass(frozen=True, kw_only=True)
class GroupTask:
    """Everything a worker needs to run one group.

    Attributes
    ----------
    name : str
        The group's folder name in ``out_dir``.
    kind : {"tune", "single"}
        See :attr:`quadtune.app.groups.RecordingGroup.kind`.
    note : str
        For ``"single"``: why the recording is not tuned.
    recordings : tuple of pathlib.Path
        The data files (absolute).
    relative : tuple of str
        The same, relative to the input folder (what the outcome lists).
    out_dir : pathlib.Path
    spec : quadtune.tuning.tune.TuneSpec
    payload : model.Payload or None
        The batch's extra payload scenario.
    input_hash : str
        Content hash of the inputs and settings.
    inputs : tuple of InputFile
    size : int
        Bytes of the recordings [B] (the larger tasks are started first).
    report : bool
        Write the report of a tuned group.
    report_pdf : bool
        Also its PDF.
    report_of : GroupOutcome or None
        Set when only the report of this outcome is to be written, in the group's folder in
        place (after the batch committed it, or because the batch was killed while writing it).
    owner : str
        The token the batch wrote into its lock file (:class:`BatchLock`): a worker writes into
        the group's folder in place only while the lock file still holds it.
    """

    name: str
    kind: str
    note: str
    recordings: tuple
    relative: tuple
    out_dir: Path
    spec: object
    payload: object
    input_hash: str
    inputs: tuple
    size: int
    report: bool
    report_pdf: bool
    report_of: GroupOutcome | None = None
    owner: str = ""

    @property
    def final_dir(self) -> Path:
        """The group's run folder ``out_dir/<name>``."""
        return self.out_dir / self.name

    @property
    def staging_dir(self) -> Path:
        """The hidden folder the worker builds the run in: ``out_dir/.<name>.tmp-<batch pid>``.

        The batch (not the worker) renames it into place while it holds the lock.
        """
        pid = self.owner.split()[1] if len(self.owner.split()) > 1 else "0"
        return self.out_dir / f".{self.name}.tmp-{pid}"

    def owner_holds_lock(self) -> bool:
        """Whether the batch that made this task still holds the output folder's lock."""
        return bool(self.owner) and lock_owner(self.out_dir) == self.owner

    def failed(self, reason: str, **extra) -> GroupOutcome:
        """A failed outcome of this task's recordings."""
        return GroupOutcome(name=self.name, status="failed", recordings=list(self.relative),
                            reason=reason, **extra)

    def refused(self, reason: str) -> GroupOutcome:
        """A refused outcome of this task's recordings: a limit of the data, with the advice."""
        return GroupOutcome(name=self.name, status="refused", recordings=list(self.relative),
                            reason=reason)


def settings_text(spec, payload) -> str:
    """Canonical text of the spec and payload: part of every group's hash."""
    spec_text = canonical_json(dataclasses.asdict(spec))
    payload_text = canonical_json(dataclasses.asdict(payload)) if payload is not None else "null"
    return spec_text + "\n" + payload_text


def make_task(group: RecordingGroup, *, in_root: Path, out_dir: Path, spec, payload,
              settings: str, report: bool, report_pdf: bool, owner: str = "") -> GroupTask:
    """The task of ``group``, with the content hash of its files and ``settings``.

    ``owner`` is the batch's lock token (:attr:`BatchLock.token`).
    """
    digest, inputs = _group_hash(group, in_root, settings)
    return GroupTask(name=group.name, kind=group.kind, note=group.note,
                     recordings=tuple(group.recordings),
                     relative=tuple(p.relative_to(in_root).as_posix() for p in group.recordings),
                     out_dir=out_dir, spec=spec, payload=payload, input_hash=digest,
                     inputs=inputs, size=sum(_size(p) for p in group.recordings),
                     report=bool(report), report_pdf=bool(report_pdf), owner=owner)


def _group_hash(group: RecordingGroup, in_root: Path, settings: str):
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
        inputs.append(InputFile(path=name, sha256=digest))
        h.update(f"{name}\0{digest}\n".encode())
    h.update(settings.encode())
    return h.hexdigest(), tuple(inputs)


def _file_sha(path: Path) -> str:
    h = hashlib.sha256()
    try:
        with open(path, "rb") as fh:
            for chunk in iter(lambda: fh.read(HASH_CHUNK_BYTES), b""):
                h.update(chunk)
    except OSError as exc:
        return f"unreadable: {exc.strerror or exc}"
    return h.hexdigest()


def _size(path: Path) -> int:
    try:
        return path.stat().st_size
    except OSError:
        return 0


def write_record(folder: Path, task: GroupTask, outcome: GroupOutcome, report: str) -> None:
    """``batch.json``: the inputs' hash, the outcome and the report's state.

    ``report`` is ``"pending"`` (to be written), ``"done"``, ``"failed"``, ``"unavailable"``
    or ``"none"`` (not asked for, or not a tuned group).
    """
    record = {"format": BATCH_FORMAT, "hash": task.input_hash, "quadtune": __version__,
              "inputs": [i.to_dict() for i in task.inputs],
              "finished": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
              "report": report, "outcome": outcome.to_dict()}
    write_json(folder / "batch.json", record)


@dataclass(frozen=True, kw_only=True)
class KeptResult:
    """A final result of an earlier run with the same inputs and settings.

    Attributes
    ----------
    outcome : GroupOutcome
        Marked ``skipped``.
    report : str
        The report's state in ``batch.json`` (see :func:`write_record`).
    """

    outcome: GroupOutcome
    report: str | None


def kept_outcome(folder: Path, digest: str) -> KeptResult | None:
    """The earlier result in ``folder`` when its ``batch.json`` is final for ``digest``."""
    try:
        record = json.loads((folder / "batch.json").read_text(encoding="utf-8"))
        if record.get("format") != BATCH_FORMAT or record.get("hash") != digest:
            return None
        outcome = GroupOutcome.from_dict(record["outcome"])
    except (OSError, ValueError, KeyError, TypeError):
        return None
    if outcome.retry:
        return None
    return KeptResult(outcome=dataclasses.replace(outcome, skipped=True),
                      report=record.get("report"))


class BatchLock:
    """An exclusive lock on an output folder for a batch's duration.

    POSIX ``flock`` on ``out_dir/.quadtune-batch.lock`` (released by the kernel when the batch
    dies, by any signal: a stale lock is taken over by the next batch), which also holds the
    owner's token ``"<host> <pid> <start ns>"`` (:func:`lock_owner`). Without ``flock`` the token
    alone: a token of a dead process on this host is stale and taken over.

    Attributes
    ----------
    path : pathlib.Path
    token : str
        This batch's token, set on entering.
    """

    def __init__(self, out: Path):
        self.path = Path(out) / LOCK_NAME
        self.fh = None
        self.token = ""

    def __enter__(self):
        token = f"{socket.gethostname()} {os.getpid()} {time.time_ns()}"
        try:
            import fcntl
        except ImportError:           # not POSIX: the token alone
            fcntl = None
        if fcntl is None:
            held = lock_owner(self.path.parent)
            if held and _alive_here(held):
                raise self._busy(held)
        else:
            self.fh = open(self.path, "a+", encoding="utf-8")
            try:
                fcntl.flock(self.fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError:
                self.fh.seek(0)
                held = self.fh.read().strip()
                self.fh.close()
                raise self._busy(held) from None
        if self.fh is not None:
            self.fh.seek(0)
            self.fh.truncate()
            self.fh.write(token + "\n")
            self.fh.flush()
        else:
            self.path.write_text(token + "\n", encoding="utf-8")
        self.token = token
        return self

    def _busy(self, held: str) -> InputError:
        who = f" (process {held.split()[1]} on {held.split()[0]})" if len(held.split()) > 2 else ""
        return InputError(f"another quadtune batch is writing to this folder{who}",
                          path=self.path.parent, field="out_dir")

    def __exit__(self, *exc):
        if self.fh is not None:
            self.fh.close()           # releases the lock (the file stays: no unlink race)
        elif lock_owner(self.path.parent) == self.token:
            self.path.unlink(missing_ok=True)
        return False


def lock_owner(out_dir: Path) -> str | None:
    """The token in ``out_dir``'s lock file while a live batch holds it, else None.

    With ``flock``: None when no process holds the lock (its batch died), whatever the file
    says.
    """
    path = Path(out_dir) / LOCK_NAME
    try:
        with open(path, encoding="utf-8") as fh:
            token = fh.read().strip()
            try:
                import fcntl
            except ImportError:
                return token or None
            try:
                fcntl.flock(fh, fcntl.LOCK_SH | fcntl.LOCK_NB)
            except BlockingIOError:
                return token or None              # held by the batch
            except OSError:
                return token or None              # no locks on this file system: the token
            fcntl.flock(fh, fcntl.LOCK_UN)
            return None                           # nobody holds it
    except OSError:
        return None


def _alive_here(token: str) -> bool:
    """Whether a lock token names a live process on this host (a foreign host: assumed)."""
    parts = token.split()
    if len(parts) < 2 or parts[0] != socket.gethostname():
        return True
    try:
        os.kill(int(parts[1]), 0)
    except (ValueError, ProcessLookupError):
        return False
    except PermissionError:
        return True
    return True
