"""Where the batch's group tasks run: local worker processes or a Dask cluster."""

from __future__ import annotations

import os
import sys
import time

from quadtune.model import InputError

from quadtune.app.defaults import DASK_KEY_HASH_CHARS
from quadtune.app.outcome import GroupOutcome
from quadtune.app.runners import run_group
from quadtune.app.tasks import GroupTask

__all__ = ["run_local", "run_dask"]


def _progress_bar(total: int, progress: bool):
    enabled = progress and total > 0 and sys.stderr.isatty()
    if not enabled:
        return None
    try:
        from tqdm import tqdm
    except ImportError:
        return None
    return tqdm(total=total, unit="group", desc="quadtune batch", file=sys.stderr)


def run_local(tasks: list[GroupTask], n_workers: int, outcomes: dict, progress: bool) -> None:
    """Run ``tasks`` in ``n_workers`` fresh processes (forkserver, else spawn).

    Each finished group's :class:`GroupOutcome` goes into ``outcomes[name]`` as it arrives, so
    that what finished is kept when the batch is interrupted.
    """
    if not tasks:
        return
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor, as_completed

    from quadtune.tuning.tune import available_cores

    methods = mp.get_all_start_methods()
    ctx = mp.get_context("forkserver" if "forkserver" in methods else "spawn")
    bar = _progress_bar(len(tasks), progress)
    cores = available_cores()
    pool = ProcessPoolExecutor(max_workers=n_workers, mp_context=ctx, initializer=_set_threads,
                               initargs=(max(1, cores // n_workers),))
    try:
        futures = {pool.submit(run_group, task): task for task in tasks}
        for fut in as_completed(futures):
            task = futures[fut]
            outcomes[task.name] = _collect(fut, task)
            if bar is not None:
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


def _set_threads(n: int) -> None:
    """Worker start-up: the tuner's IPOPT starts share the cores with the other workers."""
    os.environ.setdefault("QUADTUNE_THREADS", str(n))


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
        futures = [client.submit(run_group, task, pure=False, key=(
            f"quadtune-{task.name}-{task.input_hash[:DASK_KEY_HASH_CHARS]}-"
            f"{os.getpid()}-{time.time_ns()}")) for task in tasks]
        by_key = {f.key: t for f, t in zip(futures, tasks)}
        try:
            for fut in as_completed(futures):
                task = by_key[fut.key]
                outcomes[task.name] = _collect(fut, task)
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


def _collect(fut, task: GroupTask) -> GroupOutcome:
    """A finished future's outcome; a worker that died is a failure to retry next time."""
    try:
        return fut.result()
    except Exception as exc:  # noqa: BLE001 - a crashed worker (BrokenProcessPool, KilledWorker)
        return task.failed(f"the worker failed: {type(exc).__name__}: {exc}", retry=True,
                           input_hash=task.input_hash)
