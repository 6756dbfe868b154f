"""A batch that dies cleanly: ``kill -9`` of the batch process alone ends its workers, nothing is
moved into the output folder without the lock, and a re-run finds a consistent folder and gives
the results of a clean run. Also the lock itself and the batch-side commit."""

import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from quadtune.model import InputError
from quadtune.app.batch import batch
from quadtune.app.groups import discover
from quadtune.app.runners import commit_group, run_group
from quadtune.app.tasks import BatchLock, lock_owner, make_task, settings_text
from quadtune.app.workers import process_alive
from quadtune.tuning.tune import TuneSpec

from conftest import ROOT
from test_batch import FAST, _copy_recording, _tweak_roll_cutoff

ORPHAN_LIMIT_S = 10.0                     # the acceptance
TIME_KEYS = ("wall_time_s", "cpu_time_s", "finished", "created")   # clock readings


def _process_group(pgid: int) -> list[int]:
    """Live (not zombie) processes of process group ``pgid``, from /proc."""
    out = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            fields = (entry / "stat").read_bytes().rsplit(b")", 1)[1].split()
        except OSError:
            continue
        if int(fields[2]) == pgid and fields[0] not in (b"Z", b"X"):
            out.append(int(entry.name))
    return out


def _numbers(value, path=""):
    """Flat {path: value} of a JSON document without its clock readings (the solver's timings)."""
    if isinstance(value, dict):
        out = {}
        for k, v in value.items():
            timing = path.startswith("/solver") and k.endswith("_s")
            if k not in TIME_KEYS and not timing:
                out.update(_numbers(v, f"{path}/{k}"))
        return out
    if isinstance(value, list):
        out = {}
        for k, v in enumerate(value):
            out.update(_numbers(v, f"{path}/{k}"))
        return out
    return {path: value}


def _same_results(a: Path, b: Path, name: str) -> None:
    for file in ("gains.json", "result.json"):
        x = _numbers(json.loads((a / name / file).read_text()))
        y = _numbers(json.loads((b / name / file).read_text()))
        assert set(x) == set(y), (name, file, set(x) ^ set(y))
        for key in x:
            if isinstance(x[key], float) and isinstance(y[key], float):
                assert x[key] == pytest.approx(y[key], rel=1e-9, abs=1e-12) or (
                    math.isnan(x[key]) and math.isnan(y[key])), (name, file, key)
            elif not isinstance(x[key], str) or "/" not in x[key]:   # paths differ
                assert x[key] == y[key], (name, file, key)


@pytest.fixture(scope="module")
def two_groups(tmp_path_factory):
    d = tmp_path_factory.mktemp("kill_in")
    _copy_recording("paper_pitch_fig16", d / "a" / "pitch", rows=2000)
    _copy_recording("paper_roll_fig16", d / "a" / "roll", rows=2000)
    _copy_recording("paper_pitch_fig16", d / "b" / "pitch_tweak", rows=2000,
                    edit_toml=_tweak_roll_cutoff)
    return d


# ---- the lock and the batch-side commit (fast) ---------------------------------------------

def test_lock_is_exclusive_and_names_its_owner(tmp_path):
    with BatchLock(tmp_path) as lock:
        assert lock_owner(tmp_path) == lock.token and str(os.getpid()) in lock.token
        with pytest.raises(InputError, match=f"process {os.getpid()}"):
            with BatchLock(tmp_path):
                pass
    assert lock_owner(tmp_path) is None           # released: nobody holds it


def test_lock_of_a_killed_batch_is_taken_over(tmp_path):
    code = ("import sys, time; from quadtune.app.tasks import BatchLock\n"
            "with BatchLock(sys.argv[1]):\n    print('held', flush=True); time.sleep(60)\n")
    proc = subprocess.Popen([sys.executable, "-c", code, str(tmp_path)], stdout=subprocess.PIPE,
                            env=dict(os.environ, PYTHONPATH=str(ROOT)))
    try:
        assert proc.stdout.readline().strip() == b"held"
        assert str(proc.pid) in lock_owner(tmp_path)
        with pytest.raises(InputError, match="another quadtune batch"):
            with BatchLock(tmp_path):
                pass
    finally:
        proc.kill()
        proc.wait()
        proc.stdout.close()
    assert not process_alive(proc.pid)
    assert lock_owner(tmp_path) is None           # the stale file holds a dead owner's token
    with BatchLock(tmp_path) as lock:
        assert lock_owner(tmp_path) == lock.token


def test_worker_stages_and_only_the_batch_commits(tmp_path):
    src = tmp_path / "in"
    _copy_recording("paper_pitch_fig16", src / "broken", rows=50,
                    edit_toml=lambda t: t.replace("[vehicle]", "[vehicle", 1))
    out = tmp_path / "out"
    out.mkdir()
    (group,), _ = discover(src)
    with BatchLock(out) as lock:
        task = make_task(group, in_root=src, out_dir=out, spec=TuneSpec(), payload=None,
                         settings=settings_text(TuneSpec(), None), report=False,
                         report_pdf=False, owner=lock.token)
        outcome = run_group(task)
        assert outcome.status == "failed" and "TOML" in outcome.reason
        assert not task.final_dir.exists()               # the worker moved nothing into place
        assert (task.staging_dir / "batch.json").is_file()
        assert str(os.getpid()) in task.staging_dir.name  # named by the batch, not the worker
        committed, follow = commit_group(task, outcome)
        assert committed == outcome and follow is None
    assert (task.final_dir / "batch.json").is_file() and not task.staging_dir.exists()


def test_a_task_without_the_lock_writes_nothing(tmp_path):
    import dataclasses

    from quadtune.app.outcome import GroupOutcome

    src = tmp_path / "in"
    _copy_recording("paper_pitch_fig16", src / "p", rows=50)
    (group,), _ = discover(src)
    out = tmp_path / "out"
    (out / group.name).mkdir(parents=True)
    task = make_task(group, in_root=src, out_dir=out, spec=TuneSpec(), payload=None,
                     settings=settings_text(TuneSpec(), None), report=True, report_pdf=False,
                     owner="host 1 2")                    # a batch that is gone
    outcome = run_group(task)                             # e.g. a Dask task of a dead batch
    assert outcome.failed and outcome.retry and "lock" in outcome.reason
    assert not task.staging_dir.exists()
    task = dataclasses.replace(task, report_of=GroupOutcome(name=group.name, status="tuned"))
    outcome = run_group(task)
    assert outcome.failed and outcome.retry and "lock" in outcome.reason
    assert list((out / group.name).iterdir()) == []


def test_process_alive_sees_zombies_as_dead():
    proc = subprocess.Popen([sys.executable, "-c", "pass"])
    deadline = time.monotonic() + 10
    while process_alive(proc.pid) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert not process_alive(proc.pid)              # exited, not yet reaped
    proc.wait()
    assert process_alive(os.getpid())


_POOL_SCRIPT = """
import os, sys, time
from quadtune.app.workers import worker_pool
if __name__ == "__main__":
    pool = worker_pool(2, 1)
    print(*sorted({pool.submit(os.getpid).result() for _ in range(8)}), flush=True)
    for _ in range(2):
        pool.submit(time.sleep, 120)      # busy workers, as in a long fit
    time.sleep(120)
"""


@pytest.mark.slow
def test_pool_workers_die_with_their_parent():
    proc = subprocess.Popen([sys.executable, "-c", _POOL_SCRIPT], stdout=subprocess.PIPE,
                            env=dict(os.environ, PYTHONPATH=str(ROOT)), start_new_session=True)
    try:
        workers = [int(p) for p in proc.stdout.readline().split()]
        assert workers and all(process_alive(p) for p in workers)
        time.sleep(0.5)                              # the sleeps are running
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
        deadline = time.monotonic() + ORPHAN_LIMIT_S
        while _process_group(proc.pid) and time.monotonic() < deadline:
            time.sleep(0.05)
        assert _process_group(proc.pid) == []        # workers, forkserver, resource tracker
    finally:
        for pid in _process_group(proc.pid):
            os.kill(pid, signal.SIGKILL)
        proc.stdout.close()


# ---- kill -9 of the batch process alone ----------------------------------------------------

@pytest.mark.slow
def test_kill_9_of_the_batch_alone(two_groups, tmp_path):
    out = tmp_path / "out"
    code = ("import sys; from quadtune.app.batch import batch; "
            "from quadtune.tuning.tune import TuneSpec; "
            "batch(sys.argv[1], sys.argv[2], jobs=1, progress=False, report=False, "
            "spec=TuneSpec(de_baseline=False, multistart=0))")
    proc = subprocess.Popen([sys.executable, "-c", code, str(two_groups), str(out)],
                            env=dict(os.environ, PYTHONPATH=str(ROOT)), start_new_session=True,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        deadline = time.monotonic() + 240
        while True:          # one group in place, the other one being built
            assert proc.poll() is None, proc.stderr.read().decode()
            assert time.monotonic() < deadline, "no group finished in time"
            if list(out.glob("*/batch.json")) and list(out.glob(".*.tmp-*")):
                break
            time.sleep(0.05)
        first_run = _process_group(proc.pid)
        assert len(first_run) >= 2                       # the batch and its worker(s)
        os.kill(proc.pid, signal.SIGKILL)                # the batch process only
        killed_at = time.monotonic()
        proc.wait()
        done = {p.parent.name: p.stat().st_mtime_ns for p in out.glob("*/batch.json")}
        while _process_group(proc.pid) and time.monotonic() - killed_at < ORPHAN_LIMIT_S:
            time.sleep(0.1)
        left = _process_group(proc.pid)
    finally:
        for pid in _process_group(proc.pid):
            os.kill(pid, signal.SIGKILL)
        proc.stderr.close()
    assert left == [], f"processes of the killed batch still running: {left}"
    # nothing was moved into place after the batch died
    assert {p.parent.name: p.stat().st_mtime_ns for p in out.glob("*/batch.json")} == done
    assert len(done) == 1

    again = batch(two_groups, out, jobs=1, spec=FAST, progress=False, report=False)
    assert [g.skipped for g in again.groups] == [g.name in done for g in again.groups]
    assert all(g.status == "tuned" for g in again.groups)
    assert [p.name for p in out.iterdir() if ".tmp-" in p.name or ".old-" in p.name] == []

    clean = batch(two_groups, tmp_path / "clean", jobs=1, spec=FAST, progress=False,
                  report=False)
    assert [g.name for g in clean.groups] == [g.name for g in again.groups]
    for g in clean.groups:
        assert g.objective_after == pytest.approx(
            next(x for x in again.groups if x.name == g.name).objective_after, rel=1e-9)
        _same_results(out, tmp_path / "clean", g.name)


@pytest.mark.slow
def test_a_running_dask_task_stops_when_its_batch_dies(tmp_path):
    """Issue 25: a Dask worker (whose process outlives the batch) stops the group it computes
    once the batch that submitted it no longer holds the output folder's lock, within seconds,
    not after the minutes the group's work would take; it leaves nothing behind."""
    distributed = pytest.importorskip("dask.distributed")
    from quadtune.app.defaults import LOCK_CHECK_PERIOD_S

    src = tmp_path / "in"
    _copy_recording("paper_pitch_fig16", src / "p", rows=3000)
    (group,), _ = discover(src)
    out = tmp_path / "out"
    out.mkdir()
    slow = TuneSpec(de_baseline=True, de_maxiter=1000, multistart=0)   # minutes of DE
    with distributed.LocalCluster(n_workers=1, threads_per_worker=1, processes=True,
                                  dashboard_address=None) as cluster, \
            distributed.Client(cluster) as client:
        lock = BatchLock(out)
        lock.__enter__()
        task = make_task(group, in_root=src, out_dir=out, spec=slow, payload=None,
                         settings=settings_text(slow, None), report=False, report_pdf=False,
                         owner=lock.token)
        future = client.submit(run_group, task, pure=False)
        deadline = time.monotonic() + 120
        while not task.staging_dir.exists() and time.monotonic() < deadline:
            time.sleep(0.1)
        assert task.staging_dir.exists(), "the worker never started the group"
        time.sleep(4.0)                                  # well inside the fit and tune
        assert not future.done()
        t0 = time.monotonic()
        lock.__exit__(None, None, None)                  # the batch is gone: its lock is free
        outcome = future.result(timeout=120)
        stopped_s = time.monotonic() - t0
    assert outcome.failed and outcome.retry and "lock" in outcome.reason
    assert stopped_s < 10 * LOCK_CHECK_PERIOD_S + 5, stopped_s   # a solve in progress ends first
    assert not task.staging_dir.exists() and not task.final_dir.exists()
