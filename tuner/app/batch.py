"""Batch tuning: every recording under a folder, grouped by vehicle, in parallel workers.

:func:`batch` finds the recordings under a folder (a ``.csv``/``.parquet`` table with a TOML
sidecar of the same name, :func:`~quadtune.app.groups.discover`), groups the recordings of one
vehicle (same vehicle file and same FC gains), and fits and tunes each group with
:func:`quadtune.app.pipeline.tune_recordings`, in local worker processes or on a Dask cluster
(:mod:`quadtune.app.workers`). Each group gets its run folder ``out_dir/<group>/``, built in a
hidden temporary folder and renamed into place when complete (:mod:`quadtune.app.runners`), with
a ``batch.json`` that records a content hash of the group's inputs and the spec
(:mod:`quadtune.app.tasks`): a second run skips the groups whose hash is unchanged, so a batch
that was interrupted resumes where it stopped. Only the batch moves a finished folder into
place, while it holds the output folder's lock (:class:`~quadtune.app.tasks.BatchLock`); its
local workers die with it, also when it is killed with ``SIGKILL`` (:mod:`quadtune.app.workers`),
and the next run removes the staging folders they left. One bad recording is listed as a
failure with its reason and does not stop the others; every file under the input folder is in
the summary: used, left out or ignored, each with its reason (:mod:`quadtune.app.summary`).

Betaflight logs of one craft that flew different gains are compared pairwise after the groups
ran (:func:`quadtune.app.pair_batch.compare_craft_pairs`, into ``out_dir/pairs/``).

A recording without physical FC gains (a PX4 or Betaflight import) cannot be tuned; a flight
log of 100 Hz or faster gets a rate-loop identification
(:func:`quadtune.identify.rate_loop.fit_rate_loop`) instead, any other is a failure that says why.
"""

from __future__ import annotations

import dataclasses
import os
import re
import shutil
import time
from pathlib import Path

from quadtune.model import InputError, known_keywords

from quadtune.app.defaults import PAIR_DIR
from quadtune.app.groups import IgnoredFile, RecordingGroup, discover
from quadtune.app.outcome import BatchFailure, DroppedRecording, GroupOutcome
from quadtune.app.summary import BatchSummary
from quadtune.app.tasks import BatchLock, GroupTask, kept_outcome, make_task, settings_text
from quadtune.app.workers import run_dask, run_local

__all__ = ["batch", "discover", "RecordingGroup", "IgnoredFile", "GroupOutcome",
           "DroppedRecording", "BatchFailure", "BatchSummary", "GroupTask"]

_STALE = re.compile(r"^\.(?P<name>.+)\.(?P<kind>tmp|old)-\d+$")
_STALE_FILES = re.compile(r"^\.(summary\.csv|summary\.json|index\.html)\..+")


@known_keywords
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
        Write each tuned group's report (:func:`quadtune.report.report.write_report`, when that
        module exists) into ``<group>/report/``, after the run folder is in place (the report
        names its folder). A batch killed while writing a report writes only the report the
        next time.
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
    with BatchLock(out) as lock:
        _clean_stale(out)
        settings = settings_text(spec, payload)
        outcomes, tasks = {}, []
        for group in groups:
            task = make_task(group, in_root=in_root, out_dir=out, spec=spec, payload=payload,
                             settings=settings, report=report, report_pdf=report_pdf,
                             owner=lock.token)
            kept = None if force else kept_outcome(out / group.name, task.input_hash)
            if (kept is not None and report and kept.outcome.status == "tuned"
                    and kept.report not in ("done", "failed")):
                # killed while writing the report, or none was asked for: only the report
                tasks.append(dataclasses.replace(task, report_of=kept.outcome, size=0))
            elif kept is not None:
                outcomes[group.name] = kept.outcome
            else:
                tasks.append(task)
        tasks.sort(key=lambda t: (-t.size, t.name))  # longest first: better balance
        workers = _run(tasks, jobs, scheduler, outcomes, progress)
        results = [_located(outcomes[group.name], out / group.name) for group in groups]
        from quadtune.app.pair_batch import compare_craft_pairs   # before/after pairs

        pairs = compare_craft_pairs({g.recordings[0]: out / g.name for g in groups
                                     if g.kind == "single"}, out, force=force)
        summary = BatchSummary(groups=results, ignored=ignored, in_dir=in_root, out_dir=out,
                               strict=strict, workers=workers,
                               vehicle_files=_vehicle_files(groups, in_root), pairs=pairs)
        summary.wall_time_s = time.perf_counter() - t_start
        summary.write()
        if pairs:
            summary.paths["pairs"] = out / PAIR_DIR / "pairs.json"
    return summary


def _run(tasks: list[GroupTask], jobs, scheduler, outcomes: dict, progress: bool) -> str:
    """Run the tasks where asked; returns the workers' description."""
    if not tasks:
        return "none (every group kept)"
    if scheduler is not None:
        return run_dask(tasks, scheduler, outcomes, progress)
    n = min(jobs or os.cpu_count() or 1, max(len(tasks), 1))
    run_local(tasks, n, outcomes, progress)
    return f"local, {n} process(es)"


def _vehicle_files(groups: list[RecordingGroup], in_root: Path) -> dict:
    """Vehicle file under ``in_root`` (relative) -> the groups that use it."""
    out = {}
    for g in groups:
        if g.vehicle_file is None:
            continue
        try:
            rel = Path(os.path.realpath(g.vehicle_file)).relative_to(in_root).as_posix()
        except ValueError:
            continue
        out.setdefault(rel, []).append(g.name)
    return out


def _located(outcome: GroupOutcome, folder: Path) -> GroupOutcome:
    """The outcome with its run folder and report page, where they exist."""
    run_dir = folder if (folder / "batch.json").is_file() else None
    page = folder / "report" / "report.html"
    return dataclasses.replace(outcome, run_dir=run_dir,
                               report=page if run_dir is not None and page.is_file() else None)


def _clean_stale(out: Path) -> None:
    """Remove what killed runs left: staging folders and half-written summaries.

    A group folder moved aside (``.<name>.old-<pid>``) by a batch killed before the new one was
    in place is put back.
    """
    for entry in sorted(out.iterdir()):
        stale = _STALE.match(entry.name) if entry.is_dir() else None
        if stale and stale["kind"] == "old" and not (out / stale["name"]).exists():
            os.replace(entry, out / stale["name"])
        elif stale:
            shutil.rmtree(entry, ignore_errors=True)
        elif entry.is_file() and _STALE_FILES.match(entry.name):
            entry.unlink(missing_ok=True)
