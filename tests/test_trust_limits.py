"""Bounded resources (issue 25, item 1): every input has a size (and a row and duration) limit
of the data room's defaults, checked before the file is parsed; past it the command refuses in
one line naming the file, its size and the limit, within seconds of CPU, in bounded memory (each
command runs in a subprocess whose peak resident memory, the kernel's high-water mark
``VmHWM`` of its own address space, is measured; ``ru_maxrss`` would count the test process's
memory that the child shared before its exec)."""

import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pytest

from conftest import ROOT, shared_data
from quadtune.data.defaults import (MAX_LOG_BYTES, MAX_RECORDING_S, MAX_TABLE_BYTES,
                                    MAX_TABLE_ROWS, MAX_TEXT_BYTES)
from quadtune.data.importers.betaflight import BLACKBOX_MAGIC
from quadtune.data.importers.px4 import ULOG_MAGIC
from quadtune.model import InputError

PEAK_LIMIT_MB = 1024          # the acceptance: peak memory of any command <= 1 GB
REFUSAL_S = 10.0              # "within seconds": CPU seconds of the command
HEADER = ("t,roll_sp,pitch_sp,yaw_sp,roll,pitch,yaw,p,q,r,thrust_1,thrust_2,thrust_3,thrust_4,"
          "cmd_1,cmd_2,cmd_3,cmd_4\n")


def peak_mb(pid: int) -> float | None:
    """The high-water resident memory [MB] of process ``pid``'s address space (``VmHWM``: it
    starts afresh at exec, unlike ``ru_maxrss``), or None once the process is gone."""
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024.0
    except (OSError, ValueError):
        return None
    return None


def run_measured(*argv) -> tuple:
    """``quadtune ARGV`` in a subprocess: (exit status, stderr, CPU seconds, peak resident
    memory [MB]). The CPU time (user + system, of ``os.wait4``) is the command's own work, which
    a busy machine does not stretch; the peak is the last ``VmHWM`` read while it ran."""
    with tempfile.TemporaryFile() as err:
        proc = subprocess.Popen([sys.executable, "-m", "quadtune", *map(str, argv)],
                                stdout=subprocess.DEVNULL, stderr=err, cwd=ROOT)
        peak = 0.0
        while True:
            seen = peak_mb(proc.pid)
            pid, status, usage = os.wait4(proc.pid, os.WNOHANG)
            if pid:
                break
            peak = seen if seen is not None else peak
            time.sleep(0.02)
        proc.returncode = os.waitstatus_to_exitcode(status)
        err.seek(0)
        text = err.read().decode(errors="replace")
    return proc.returncode, text, usage.ru_utime + usage.ru_stime, peak


def sparse(path: Path, head: bytes, size: int) -> Path:
    """A file of ``size`` bytes that starts with ``head`` (the rest a hole: no disk, no time)."""
    with open(path, "wb") as fh:
        fh.write(head)
        fh.truncate(size)
    return path


def assert_refused(status, err, seconds, peak_mb, *words):
    assert status == 2, err
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1, err
    for w in words:
        assert w in err, (w, err)
    assert seconds < REFUSAL_S, seconds
    assert peak_mb < PEAK_LIMIT_MB, peak_mb


def test_a_10_gib_stand_csv_is_refused_by_its_size(tmp_path):
    huge = sparse(tmp_path / "huge.csv", HEADER.encode(), 10 * 2 ** 30)
    status, err, seconds, peak = run_measured("fit", huge, "--out", tmp_path / "out")
    assert_refused(status, err, seconds, peak, str(huge), "10 GiB", "256 MiB limit")
    assert not (tmp_path / "out").exists()


def test_more_rows_than_the_limit_are_refused_before_parsing(tmp_path):
    """The issue's 10-million-row recording, scaled to what the suite writes quickly: the rows
    are counted from the line breaks, and the table is never parsed (bounded memory)."""
    n = MAX_TABLE_ROWS + 1
    rows = tmp_path / "rows.csv"
    t = np.arange(n) * 0.002
    rows.write_text("t,roll\n" + "\n".join(f"{v:.3f},0" for v in t) + "\n")
    status, err, seconds, peak = run_measured("fit", rows, "--out", tmp_path / "out")
    assert_refused(status, err, seconds, peak, str(rows), f"{n} rows", f"{MAX_TABLE_ROWS} rows")
    assert peak < 200, peak                   # the scan holds one block, not the table


def test_a_recording_longer_than_an_hour_is_refused_before_parsing(tmp_path):
    long = tmp_path / "long.csv"
    long.write_text("t,roll\n0,0\n10000,0\n20000,0\n")
    status, err, seconds, peak = run_measured("fit", long, "--out", tmp_path / "out")
    assert_refused(status, err, seconds, peak, str(long), "20000 s",
                   f"{MAX_RECORDING_S:g} s a recording may last")


def test_a_table_at_the_row_limit_loads_in_bounded_memory(tmp_path):
    """One row below the limit loads; the loader's peak stays far below 1 GB."""
    n = MAX_TABLE_ROWS - 1
    ok = tmp_path / "ok.csv"
    t = np.arange(n) * 0.002
    ok.write_text("t,roll,pitch,yaw\n" + "\n".join(f"{v:.3f},1,2,3" for v in t) + "\n")
    code = ("import sys; from pathlib import Path; import quadtune as qt; "
            "rec = qt.load_recording(sys.argv[1]); "
            "hwm = [l for l in Path('/proc/self/status').read_text().splitlines() "
            "if l.startswith('VmHWM:')][0].split()[1]; print(len(rec.data), hwm)")
    out = subprocess.run([sys.executable, "-c", code, str(ok)], capture_output=True, text=True,
                         check=True, timeout=300).stdout.split()
    assert int(out[0]) == n
    assert int(out[1]) / 1024 < PEAK_LIMIT_MB / 2, out


@pytest.mark.parametrize("suffix, magic, command", [(".bbl", BLACKBOX_MAGIC, "tune"),
                                                    (".ulg", ULOG_MAGIC, "import"),
                                                    (".ulg", ULOG_MAGIC, "fit-rate")])
def test_a_huge_log_is_refused_by_its_size(tmp_path, suffix, magic, command):
    huge = sparse(tmp_path / f"huge{suffix}", magic, 4 * 2 ** 30)
    status, err, seconds, peak = run_measured(command, huge, "--out", tmp_path / "out")
    assert_refused(status, err, seconds, peak, str(huge), "4.0 GiB",
                   f"{MAX_LOG_BYTES // 2 ** 20} MiB limit")


@pytest.mark.parametrize("what", ["sidecar", "spec", "vehicle"])
def test_a_huge_toml_is_refused_by_its_size(tmp_path, what):
    rec = tmp_path / "rec.csv"
    rec.write_text("t,roll\n0,0\n1,0\n")
    big = MAX_TEXT_BYTES + 1
    if what == "sidecar":
        toml = sparse(tmp_path / "rec.toml", b"# x\n", big)
        argv = ["fit", rec, "--out", tmp_path / "out"]
    elif what == "spec":
        toml = sparse(tmp_path / "spec.toml", b"# x\n", big)
        argv = ["tune", rec, "--spec", toml, "--out", tmp_path / "out"]
    else:
        toml = sparse(tmp_path / "vehicle.toml", b"# x\n", big)
        argv = ["vehicle", toml]
    status, err, seconds, peak = run_measured(*argv)
    assert_refused(status, err, seconds, peak, str(toml))
    assert "limit" in err or "larger than" in err


def test_the_blackbox_frame_limit_refuses_a_session_while_decoding(monkeypatch):
    """A session with more frames than the limit is refused while it decodes (the frames are
    decoded into float blocks, so memory stays bounded up to the limit)."""
    log = shared_data() / "betaflight_blackbox" / "LOG00037.BFL"
    if not log.is_file():
        pytest.skip("needs ../shared/data")
    import quadtune.data.importers.betaflight as bf

    monkeypatch.setattr(bf, "MAX_LOG_FRAMES", 1000)
    with pytest.raises(InputError, match="holds more than 1000 frames") as err:
        bf.read_blackbox(log)
    assert err.value.path == str(log)


def test_a_fit_of_more_samples_than_its_memory_allows_is_refused(tmp_path):
    """A table within the data room's limits can still hold more samples than one closed-loop
    fit holds in memory (its residual Jacobian grows with them): the fit refuses before
    building it, naming the recording and its samples."""
    from quadtune.identify.defaults import FIT_MAX_SAMPLES
    source = ROOT / "datasets" / "generated" / "paper_pitch_fig16"
    frame = np.loadtxt(source.with_suffix(".csv"), delimiter=",", skiprows=1)
    header = source.with_suffix(".csv").read_text().split("\n", 1)[0]
    dt = frame[1, 0] - frame[0, 0]
    reps = FIT_MAX_SAMPLES // len(frame) + 1
    tiled = np.tile(frame, (reps, 1))
    tiled[:, 0] = np.arange(len(tiled)) * dt
    big = tmp_path / "long_session.csv"
    np.savetxt(big, tiled, delimiter=",", header=header, comments="", fmt="%.7g")
    big.with_suffix(".toml").write_text(
        source.with_suffix(".toml").read_text().replace('"../vehicles/',
                                                        f'"{ROOT}/datasets/vehicles/'))
    status, err, seconds, peak = run_measured("fit", big, "--out", tmp_path / "out")
    assert_refused(status, err, seconds, peak, str(big), f"{len(tiled)} samples",
                   f"{FIT_MAX_SAMPLES}")
