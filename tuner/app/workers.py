"""Where the batch's group tasks run: local worker processes or a Dask cluster.

A worker builds a group's folder in its staging folder and returns the outcome; the batch, which
holds the output folder's lock, moves the folder into place (:func:`quadtune.app.runners.
commit_group`) and hands a tuned group's report to a worker as a second task. Local workers
die with the batch, whatever killed it (also ``SIGKILL``): on Linux the kernel sends them
``SIGKILL`` when their parent (the forkserver, which exits with the batch) dies
(``prctl(PR_SET_PDEATHSIG)``), and on every system a watchdog thread ends a worker whose batch
process is gone (:data:`~quadtune.app.defaults.WATCHDOG_PERIOD_S`).
"""

from __future__ import annotations

import os
import signal
import sys
import threading
import time

from quadtune.model import InputError

from quadtune.app.defaults import DASK_KEY_HASH_CHARS, ORPHAN_EXIT_STATUS, WATCHDOG_PERIOD_S
from quadtune.app.outcome import GroupOutcome
from quadtune.app.runners import commit_group, discard_staged, run_group
from quadtune.app.tasks import GroupTask

__all__ = ["run_local", "run_dask", "worker_pool", "process_alive"]

_PR_SET_PDEATHSIG = 1          # linux/prctl.h


def _progress_bar(total: int, progress: bool):
    enabled = progress and total > 0 and sys.stderr.isatty()
    if not enabled:
        return None
    from tqdm import tqdm

    return tqdm(total=total, unit="group", desc="quadtune batch", file=sys.stderr)


def run_local(tasks: list[GroupTask], n_workers: int, outcomes: dict, progress: bool) -> None:
    """Run ``tasks`` in ``n_workers`` fresh processes (forkserver, else spawn).

    Each finished group's :class:`GroupOutcome` goes into ``outcomes[name]`` as it arrives and
    its folder is put in place, so that what finished is kept when the batch is interrupted.
    The workers end when this process dies.
    """
    if not tasks:
        return
    from concurrent.futures import FIRST_COMPLETED, wait

    from quadtune.tuning.tune import available_cores

    bar = _progress_bar(len(tasks), progress)
    pool = worker_pool(n_workers, max(1, available_cores() // n_workers))
    try:
        pending = {pool.submit(run_group, task): task for task in tasks}
        while pending:
            done, _ = wait(pending, return_when=FIRST_COMPLETED)
            for fut in done:
                task = pending.pop(fut)
                outcome, follow = _settle(fut, task)
                outcomes[task.name] = outcome
                if follow is not None:
                    pending[pool.submit(run_group, follow)] = follow
                elif bar is not None:
                    bar.set_postfix_str(task.name, refresh=False)
                    bar.update()
    except BaseException:
        pool.shutdown(wait=False, cancel_futures=True)
        raise
    else:
        pool.shutdown(wait=True)
    finally:
        if bar is not None:
            bar.close()


def worker_pool(n_workers: int, n_threads: int):
    """A process pool (forkserver, else spawn) whose workers die with this process.

    Parameters
    ----------
    n_workers : int
        Worker processes.
    n_threads : int
        ``QUADTUNE_THREADS`` of each worker (its share of the cores).

    Returns
    -------
    concurrent.futures.ProcessPoolExecutor
    """
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor

    methods = mp.get_all_start_methods()
    ctx = mp.get_context("forkserver" if "forkserver" in methods else "spawn")
    me = os.getpid()
    return ProcessPoolExecutor(max_workers=n_workers, mp_context=ctx, initializer=_start_worker,
                               initargs=(n_threads, me, _start_ticks(me)))


def _start_worker(n_threads: int, batch_pid: int, batch_ticks: int | None) -> None:
    """Worker start-up: share the cores, and die with the batch process ``batch_pid``."""
    os.environ.setdefault("QUADTUNE_THREADS", str(n_threads))
    if sys.platform.startswith("linux"):
        try:
            import ctypes

            libc = ctypes.CDLL(None, use_errno=True)
            libc.prctl(_PR_SET_PDEATHSIG, int(signal.SIGKILL), 0, 0, 0)
        except (OSError, AttributeError):
            pass                               # the watchdog still ends the worker
    if not process_alive(batch_pid, batch_ticks):
        os._exit(ORPHAN_EXIT_STATUS)           # the batch died before this worker started

    def watch():
        while process_alive(batch_pid, batch_ticks):
            time.sleep(WATCHDOG_PERIOD_S)
        os._exit(ORPHAN_EXIT_STATUS)

    threading.Thread(target=watch, name="quadtune-batch-watchdog", daemon=True).start()


def _proc_stat(pid: int) -> list[bytes] | None:
    """The fields of ``/proc/<pid>/stat`` after the command name (state first), or None."""
    try:
        with open(f"/proc/{pid}/stat", "rb") as fh:
            return fh.read().rsplit(b")", 1)[1].split()
    except (OSError, IndexError):
        return None


def _start_ticks(pid: int) -> int | None:
    """Start time of process ``pid`` in clock ticks since boot (``/proc``), or None."""
    fields = _proc_stat(pid)
    return int(fields[19]) if fields is not None and len(fields) > 19 else None


def process_alive(pid: int, start_ticks: int | None = None) -> bool:
    """Whether process ``pid`` runs (not a zombie; the same process when ``start_ticks`` given).

    Parameters
    ----------
    pid : int
    start_ticks : int, optional
        Its start time from ``/proc/<pid>/stat`` [clock ticks since boot]: a new process that
        got the number after it died is not it.
    """
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        pass                                   # another user's: the number is taken
    except OSError:
        return False
    fields = _proc_stat(pid)
    if fields is None:
        return not os.path.isdir("/proc/self")  # no /proc: os.kill's answer
    if fields[0] in (b"Z", b"X"):
        return False                           # dead, not yet reaped
    return start_ticks is None or _start_ticks(pid) == start_ticks


def run_dask(tasks: list[GroupTask], scheduler, outcomes: dict, progress: bool) -> str:
    """Run ``tasks`` on a Dask cluster (outcomes as :func:`run_local`); returns its description.

    Raises
    ------
    InputError
        ``dask.distributed`` is not installed.
    """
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
        by_key, live = {}, []

        def submit(task):
            fut = client.submit(run_group, task, pure=False, key=(
                f"quadtune-{task.name}-{task.input_hash[:DASK_KEY_HASH_CHARS]}-"
                f"{os.getpid()}-{time.time_ns()}"))
            by_key[fut.key] = task
            live.append(fut)
            return fut

        futures = as_completed([submit(t) for t in tasks])
        try:
            for fut in futures:
                task = by_key.pop(fut.key)
                outcome, follow = _settle(fut, task)
                outcomes[task.name] = outcome
                if follow is not None:
                    futures.add(submit(follow))
                elif bar is not None:
                    bar.update()
        except BaseException:
            client.cancel(live)
            raise
        finally:
            if bar is not None:
                bar.close()
        return where
    finally:
        if own:
            client.close()


def _settle(fut, task: GroupTask) -> tuple[GroupOutcome, GroupTask | None]:
    """A finished future's outcome, its folder put in place, and the report task it needs.

    A worker that died is a failure to retry next time; what it left is removed.
    """
    try:
        outcome = fut.result()
    except Exception as exc:  # noqa: BLE001 - a crashed worker (BrokenProcessPool, KilledWorker)
        discard_staged(task)
        return task.failed(f"the worker failed: {type(exc).__name__}: {exc}", retry=True,
                           input_hash=task.input_hash), None
    return commit_group(task, outcome)
