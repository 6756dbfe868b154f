"""Running one batch group in a worker: tune a stand group, identify a flight log, or fail.

:func:`run_group` is the worker's entry point. It builds the group's results in the hidden
folder :attr:`GroupTask.staging_dir`; the batch, which holds the output folder's lock, renames
it into place (:func:`commit_group`) and then has a worker write the report of a tuned group
in place (the report names its folder; only while the batch still holds the lock) and mark
``batch.json`` final. A worker never moves anything into the output folder.
"""

from __future__ import annotations

import ctypes
import dataclasses
import os
import shutil
import threading
import time
import traceback
from contextlib import contextmanager
from pathlib import Path

from quadtune.model import InputError, QuadtuneError

from quadtune.data.atomic import write_text
from quadtune.flightlog.defaults import FLIGHT_LOG_SOURCES, RATE_FIT_MIN_COLUMNS

from quadtune.app.defaults import LOCK_CHECK_PERIOD_S, LOG_TUNE_DIR
from quadtune.app.outcome import ALL_DROPPED, DroppedRecording, GroupOutcome
from quadtune.app.tasks import GroupTask, write_record

__all__ = ["run_group", "commit_group", "discard_staged", "tune_group", "identify_flight_log",
           "DataLimit", "BatchGone", "stops_with_its_batch"]

_PROCESS_LOCK = threading.Lock()   # one group at a time per process (see run_group)


class DataLimit(InputError):
    """A recording that reads fine but cannot give what was asked (a log too slow or too short
    for the rate fit): the group is refused with the reason, not failed."""

_NO_LOCK = "the batch that started this task no longer holds the output folder's lock"


class BatchGone(BaseException):
    """Raised inside a running group task once its batch no longer holds the output folder's
    lock (:func:`stops_with_its_batch`): a BaseException, so that no ``except Exception`` of the
    computation swallows it; the task removes its staging folder and ends."""


@contextmanager
def stops_with_its_batch(task: GroupTask):
    """Stop the work inside this block when the batch that made ``task`` dies.

    A watchdog thread checks the batch's lock every :data:`~quadtune.app.defaults.
    LOCK_CHECK_PERIOD_S`; once it is lost, :class:`BatchGone` is raised in the thread running
    the block (at its next Python instruction: a compiled solve in progress finishes first).
    For a Dask worker, whose process outlives the batch, this is what stops it; a local worker
    is also ended with its batch process (:mod:`quadtune.app.workers`). Without an owner (no
    batch) the block runs unwatched.
    """
    if not task.owner:
        yield
        return
    target, done, guard = threading.get_ident(), threading.Event(), threading.Lock()
    state = {"active": True}

    def watch():
        while not done.wait(LOCK_CHECK_PERIOD_S):
            if task.owner_holds_lock():
                continue
            with guard:
                if state["active"]:          # raised once, only while the block runs
                    ctypes.pythonapi.PyThreadState_SetAsyncExc(ctypes.c_ulong(target),
                                                               ctypes.py_object(BatchGone))
                    state["active"] = False
            return

    watcher = threading.Thread(target=watch, name="quadtune-batch-lock-watch", daemon=True)
    watcher.start()
    try:
        yield
    finally:
        done.set()
        with guard:
            if state["active"]:
                state["active"] = False
            else:                            # raised after the block ended: not delivered
                ctypes.pythonapi.PyThreadState_SetAsyncExc(ctypes.c_ulong(target), None)


def run_group(task: GroupTask) -> GroupOutcome:
    """Run one group into :attr:`GroupTask.staging_dir` (or, for a report task, its report).

    Runs in a worker process. Input and numerical errors become a failed outcome (written, so
    that the next run skips it while the inputs are unchanged); any other exception too, marked
    to be retried. The batch moves the folder into place (:func:`commit_group`).
    """
    with _PROCESS_LOCK:  # compiled code, cwd changes and matplotlib: one group per process
        final = task.final_dir
        if task.report_of is not None:
            return _finish_report(task, final, dataclasses.replace(task.report_of, skipped=False))
        if task.owner and not task.owner_holds_lock():   # e.g. a Dask task of a dead batch
            return task.failed(_NO_LOCK, retry=True, input_hash=task.input_hash)
        tmp = task.staging_dir
        if tmp.exists():
            shutil.rmtree(tmp)
        tmp.mkdir(parents=True)
        t0, c0 = time.perf_counter(), time.process_time()
        try:
            if final.exists() and not (final / "batch.json").is_file():
                raise InputError("exists and is not a quadtune batch folder; not replaced",
                                 path=final, field="out_dir")
            with stops_with_its_batch(task):
                computed = _compute(task, tmp)
            outcome = dataclasses.replace(computed, wall_time_s=time.perf_counter() - t0,
                                          cpu_time_s=time.process_time() - c0,
                                          input_hash=task.input_hash)
            pending = outcome.status == "tuned" and task.report
            if task.owner and not task.owner_holds_lock():   # the batch died meanwhile
                shutil.rmtree(tmp, ignore_errors=True)
                return task.failed(_NO_LOCK, retry=True, input_hash=task.input_hash)
            write_record(tmp, task, outcome, "pending" if pending else "none")
        except InputError as exc:    # the folder name is taken by something else
            shutil.rmtree(tmp, ignore_errors=True)
            return task.failed(str(exc), retry=True, input_hash=task.input_hash,
                               wall_time_s=time.perf_counter() - t0)
        except BatchGone:            # stopped where it was: its batch died
            shutil.rmtree(tmp, ignore_errors=True)
            return task.failed(_NO_LOCK, retry=True, input_hash=task.input_hash,
                               wall_time_s=time.perf_counter() - t0)
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise
        return outcome


def commit_group(task: GroupTask, outcome: GroupOutcome) -> tuple[GroupOutcome, GroupTask | None]:
    """In the batch, holding the lock: move a worker's finished folder into place.

    Returns
    -------
    outcome : GroupOutcome
        ``outcome``, or a failure to retry when the folder cannot be put in place.
    report_task : GroupTask or None
        The task that writes the report in place, when one is pending.
    """
    tmp = task.staging_dir
    if task.report_of is not None or not (tmp / "batch.json").is_file():
        shutil.rmtree(tmp, ignore_errors=True)   # a report task, or nothing was made
        return outcome, None
    final = task.final_dir
    try:
        if final.exists() and not (final / "batch.json").is_file():
            raise InputError("exists and is not a quadtune batch folder; not replaced",
                             path=final, field="out_dir")
        _commit(tmp, final)
    except (InputError, OSError) as exc:
        shutil.rmtree(tmp, ignore_errors=True)
        return task.failed(str(exc), retry=True, input_hash=task.input_hash), None
    if outcome.status == "tuned" and task.report:
        return outcome, dataclasses.replace(task, report_of=outcome, size=0)
    return outcome, None


def discard_staged(task: GroupTask) -> None:
    """In the batch: remove what a worker that crashed left of its folder."""
    shutil.rmtree(task.staging_dir, ignore_errors=True)


def _finish_report(task: GroupTask, final: Path, outcome: GroupOutcome) -> GroupOutcome:
    """Write the report of the run folder in place, then mark ``batch.json`` final.

    Only while the batch that made ``task`` holds the lock: else a failure to retry.
    """
    if not task.owner_holds_lock():
        return task.failed(_NO_LOCK, retry=True, input_hash=task.input_hash)
    t0, c0 = time.perf_counter(), time.process_time()
    try:
        with stops_with_its_batch(task):
            state, notes = _report(final, task.report_pdf)
    except BatchGone:
        return task.failed(_NO_LOCK, retry=True, input_hash=task.input_hash)
    outcome = dataclasses.replace(
        outcome, notes=[n for n in outcome.notes if not n.startswith("report ")] + notes,
        wall_time_s=outcome.wall_time_s + time.perf_counter() - t0,
        cpu_time_s=outcome.cpu_time_s + time.process_time() - c0)
    if not task.owner_holds_lock():   # the batch died while the report was written
        return task.failed(_NO_LOCK, retry=True, input_hash=task.input_hash)
    write_record(final, task, outcome, state)
    return outcome


def _commit(tmp: Path, final: Path) -> None:
    """Put the finished ``tmp`` folder in place of ``final`` (two renames when it exists)."""
    if not final.exists():
        os.replace(tmp, final)
        return
    old = final.parent / f".{final.name}.old-{os.getpid()}"   # the batch's pid
    if old.exists():
        shutil.rmtree(old)
    os.replace(final, old)
    os.replace(tmp, final)
    shutil.rmtree(old, ignore_errors=True)


def _compute(task: GroupTask, folder: Path) -> GroupOutcome:
    """The group's results into ``folder``; every error becomes a failed outcome."""
    try:
        if task.kind == "tune":
            return tune_group(task, folder)
        return identify_flight_log(task, folder)
    except QuadtuneError as exc:
        _write_error(folder, exc)
        try:
            from quadtune.report.report import write_failure_report

            write_failure_report(folder, [str(p) for p in task.recordings], str(exc),
                                 title=task.name)
        except Exception as report_exc:  # noqa: BLE001 - the failure itself is what matters
            _write_error(folder / "report", report_exc)
        if isinstance(exc, DataLimit):   # one recording: its name is the group's
            return task.refused(exc.message)
        return task.failed(str(exc))
    except Exception as exc:  # noqa: BLE001 - a bug or a crash of a library: report, retry later
        _write_error(folder, exc)
        return task.failed(f"{type(exc).__name__}: {exc}", retry=True)


def _write_error(folder: Path, exc: BaseException) -> None:
    text = "".join(traceback.format_exception(type(exc), exc, exc.__traceback__))
    write_text(folder / "error.txt", text)


def _checked_recordings(task: GroupTask):
    """Each recording loaded and interpreted once; those that fail a check are dropped.

    A vehicle file named by several recordings is loaded once.

    Returns
    -------
    runs : list of quadtune.stand.run.StandRun
        The recordings that pass, interpreted with their vehicle.
    used : list of str
        Their paths relative to the input folder.
    dropped : list of DroppedRecording
    """
    from quadtune.data.recording import load_recording
    from quadtune.stand.run import stand_run, vehicle_of

    runs, used, dropped, vehicles = [], [], [], {}
    for path, rel in zip(task.recordings, task.relative):
        try:
            rec = load_recording(path)
            key = rec.vehicle_path() or ("inline", rec.sidecar_path)
            if key not in vehicles:
                vehicles[key] = vehicle_of(rec)
            run = stand_run(rec, vehicles[key])
            run.require_gains("tuning")
            if run.angles is None:
                rec.require(["roll", "pitch", "yaw"], purpose="the closed-loop fit")
            runs.append(run)
            used.append(rel)
        except InputError as exc:
            dropped.append(DroppedRecording(recording=rel, reason=str(exc)))
    return runs, used, dropped


def tune_group(task: GroupTask, folder: Path) -> GroupOutcome:
    """Check each recording, fit and tune the rest together, save the run into ``folder``.

    A recording that fails its checks, or that the fit names in an input error, is left out
    and listed in :attr:`GroupOutcome.dropped`; the others go on. The recordings are passed
    down loaded, with the first one's vehicle.
    """
    from quadtune.app.pipeline import tune_recordings

    runs, used, dropped = _checked_recordings(task)
    while True:
        if not runs:
            write_text(folder / "error.txt", "\n".join(
                f"{d.recording}: {d.reason}" for d in dropped) + "\n")
            return task.failed(ALL_DROPPED, dropped=dropped)
        recs = [r.recording for r in runs]
        try:
            result = tune_recordings(runs, spec=task.spec, payload=task.payload)
            break
        except QuadtuneError as exc:
            k = _culprit(exc, recs) if isinstance(exc, InputError) else None
            if k is None or len(recs) == 1:
                _write_error(folder, exc)
                if getattr(exc, "fit", None) is not None:  # not tuned: keep what the fit found
                    exc.fit.save(folder / "fit")
                return GroupOutcome(name=task.name, status="failed", recordings=used,
                                    dropped=dropped, reason=str(exc))
            # a recording the checks above let through: leave it out, go on with the others
            dropped.append(DroppedRecording(recording=used.pop(k), reason=str(exc)))
            runs.pop(k)
    result.save(folder)
    res = result.tune
    notes = [f"fit: {w}" for w in result.fit.warnings_] if result.fit is not None else []
    return GroupOutcome(name=task.name, status="tuned", recordings=used, dropped=dropped,
                        objective_before=float(res.objective_before),
                        objective_after=float(res.objective_after), safe=bool(res.safe),
                        improved=bool(res.improved), tune_status=res.status, notes=notes)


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
    """Write the run's report: (state, notes)."""
    from quadtune.report.report import write_report

    try:
        write_report(folder, pdf=pdf)
    except Exception as exc:  # noqa: BLE001 - a report problem must not lose the run
        _write_error(folder / "report", exc)
        return "failed", [f"report failed: {type(exc).__name__}: {exc}"]
    return "done", []


def identify_flight_log(task: GroupTask, folder: Path) -> GroupOutcome:
    """A recording that cannot be tuned on the stand: a flight log's rate-loop identification,
    and its tuning from the log when the log allows (``log_tune/``).

    The log is fitted once, at its analysis rate
    (:func:`quadtune.flightlog.prepare.at_fit_rate`); ``rate_fit.json`` and the tuning's
    ``report.json`` hold that one fit.

    Raises
    ------
    InputError
        Not a flight log with body rates and motor commands, or the identification is not
        possible (the message says why it cannot be tuned and why it cannot be identified).
    """
    from quadtune.data.recording import load_recording
    from quadtune.identify.rate_loop import fit_rate_loop
    from quadtune.flightlog.prepare import at_fit_rate, slow_log_hint
    from quadtune.flightlog.source import save_rate_fit

    rec = load_recording(task.recordings[0])   # raises the loader's message when broken
    cannot = f"cannot tune: {task.note}"
    source = rec.meta.get("recording", {}).get("source")
    if source not in FLIGHT_LOG_SOURCES or not all(rec.has(c) for c in RATE_FIT_MIN_COLUMNS):
        raise InputError(cannot, path=rec.sidecar_path or rec.path)
    try:
        result = fit_rate_loop(at_fit_rate(rec))
    except InputError as exc:
        hint = slow_log_hint(rec)
        hint = f". To fix: {hint}" if hint else ""
        raise DataLimit(f"{exc.message}{hint} (no rate-loop identification is possible; the "
                        f"stand path {cannot})", path=rec.path, field=exc.field) from None
    save_rate_fit(result, folder)
    tuned, not_tunable = _tune_log(rec, folder / LOG_TUNE_DIR, result)
    if tuned is not None and tuned.verdict == "FLASH":
        why = f"tuned from the log: FLASH ({LOG_TUNE_DIR}/)"
    elif tuned is not None:
        why = "refused to tune from the log: " + "; ".join(tuned.reasons[:3])
    else:
        why = f"rate-loop identification only (not tuned from the log: {not_tunable})"
    from quadtune.report.report import write_identification_report

    write_identification_report(folder, title=task.name, reason=f"{cannot}; {why}")
    status = "tuned" if tuned is not None and tuned.verdict == "FLASH" else "identified"
    return GroupOutcome(name=task.name, status=status, recordings=list(task.relative),
                        reason=why, notes=[f"rate fit: {w}" for w in result.warnings])


def _tune_log(rec, out_dir, rate_fit):
    """The flight log tuned on its own, reusing its rate fit
    (:func:`quadtune.app.commands.tune_log_to_folder`): (result, "") or (None, why it cannot
    be tuned from the log)."""
    from quadtune.flightlog.prepare import prepare_log

    from quadtune.app.commands import tune_log_to_folder

    try:
        prepared = prepare_log(rec, rate_fit=rate_fit)
        return tune_log_to_folder(rec.path, out_dir, prepared=prepared).result, ""
    except InputError as exc:
        return None, exc.message
