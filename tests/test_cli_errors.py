"""Every command-line error is one line on stderr naming the file (and the flag), exit status 2,
no traceback: unreadable, missing, folder and FIFO inputs; outputs that are files, in read-only or
unwritable folders, or on a full disk (issue 14).

The tests run as root in CI, and root ignores file permissions: unreadable inputs and read-only
folders are produced by mocking ``open`` / ``Path.read_bytes`` / ``Path.mkdir`` to raise the
error the operating system raises, or by a path below a file (ENOTDIR), never by chmod.
"""

import builtins
import errno
import os
import pathlib
import shutil
from types import SimpleNamespace

import pytest

from conftest import PAPER_X, ROOT
from quadtune.app import commands
from quadtune.app.cli import main

GENERATED = ROOT / "datasets" / "generated" / "paper_pitch_fig16"


@pytest.fixture
def stand_csv(tmp_path):
    """A small RCbenchmark export (ESC ramp, quadratic thrust)."""
    rows = ["Time (s),ESC signal (µs),Thrust (gf)"]
    rows += [f"{i * 0.1:.1f},{1000 + 50 * i},{800 * (i / 20) ** 2:.3f}" for i in range(21)]
    path = tmp_path / "stand.csv"
    path.write_text("\n".join(rows) + "\n", encoding="utf-8")
    return path


@pytest.fixture
def recording(tmp_path):
    """A copy of a generated recording with the vehicles its sidecar names (../vehicles)."""
    shutil.copytree(ROOT / "datasets" / "vehicles", tmp_path / "vehicles")
    (tmp_path / "generated").mkdir()
    for suffix in (".csv", ".toml"):
        shutil.copy(GENERATED.with_suffix(suffix), tmp_path / "generated" / f"rec{suffix}")
    return tmp_path / "generated" / "rec.csv"


def error_line(capsys) -> str:
    err = capsys.readouterr().err.strip()
    assert "Traceback" not in err and len(err.splitlines()) == 1, err
    return err


def deny(monkeypatch, target, exc_type=PermissionError, code=errno.EACCES):
    """Make reading ``target`` fail as the operating system fails it."""
    target = os.path.abspath(target)
    real_open, real_read = builtins.open, pathlib.Path.read_bytes

    def fail(name):
        raise exc_type(code, os.strerror(code), str(name))

    def fake_open(file, *args, **kwargs):
        if isinstance(file, (str, os.PathLike)) and os.path.abspath(file) == target:
            fail(file)
        return real_open(file, *args, **kwargs)

    def fake_read(self):
        if os.path.abspath(self) == target:
            fail(self)
        return real_read(self)
    monkeypatch.setattr(builtins, "open", fake_open)
    monkeypatch.setattr(pathlib.Path, "read_bytes", fake_read)


# ---- inputs -------------------------------------------------------------------------------

@pytest.mark.parametrize("kind", [None, "px4", "betaflight", "rcbench"])
def test_unreadable_log_for_every_importer(tmp_path, stand_csv, capsys, monkeypatch, kind):
    deny(monkeypatch, stand_csv)
    argv = ["import", str(stand_csv), "--out", str(tmp_path / "out")]
    assert main(argv + (["--kind", kind] if kind else [])) == 2
    err = error_line(capsys)
    assert str(stand_csv) in err and "Permission denied" in err


def test_unreadable_recording_and_vehicle(recording, capsys, monkeypatch):
    deny(monkeypatch, recording)
    assert main(["fit", str(recording), "--out", str(recording.parent / "out")]) == 2
    assert str(recording) in error_line(capsys)
    deny(monkeypatch, PAPER_X)
    assert main(["vehicle", str(PAPER_X)]) == 2
    assert str(PAPER_X) in error_line(capsys)


@pytest.mark.parametrize("what", ["missing", "folder", "fifo"])
@pytest.mark.parametrize("command", ["import", "fit", "replay", "vehicle"])
def test_input_missing_folder_or_fifo(tmp_path, capsys, what, command):
    path = tmp_path / "log.csv"
    if what == "folder":
        path.mkdir()
    elif what == "fifo":
        os.mkfifo(path)                                  # reading it would block forever
    argv = [command, str(path)] + ([] if command == "vehicle" else ["--out", str(tmp_path / "o")])
    assert main(argv) == 2
    err = error_line(capsys)
    assert str(path) in err
    expected = {"missing": ("not found", "No such file"), "folder": ("folder", "directory"),
                "fifo": ("FIFO", "not a regular file")}[what]
    assert any(e in err for e in expected), err


# ---- outputs ------------------------------------------------------------------------------

@pytest.mark.parametrize("command", ["import", "fit", "tune", "replay", "fit-rate"])
def test_out_that_is_an_existing_file(tmp_path, stand_csv, recording, capsys, command):
    out = tmp_path / "taken"
    out.write_text("not a folder")
    source = stand_csv if command == "import" else recording
    assert main([command, str(source), "--out", str(out)]) == 2
    err = error_line(capsys)
    assert str(out) in err and "--out" in err
    assert out.read_text() == "not a folder"


def test_out_below_a_file_is_unwritable(tmp_path, stand_csv, capsys):
    blocker = tmp_path / "file"
    blocker.write_text("x")
    out = blocker / "sub"                                 # ENOTDIR, as root ignores chmod
    assert main(["import", str(stand_csv), "--out", str(out)]) == 2
    err = error_line(capsys)
    assert str(out) in err and "--out" in err


def test_read_only_output_folder(tmp_path, stand_csv, capsys, monkeypatch):
    def read_only(self, *args, **kwargs):
        raise OSError(errno.EROFS, os.strerror(errno.EROFS), str(self))
    monkeypatch.setattr(pathlib.Path, "mkdir", read_only)
    out = tmp_path / "ro" / "out"
    assert main(["import", str(stand_csv), "--out", str(out)]) == 2
    err = error_line(capsys)
    assert str(out) in err and "--out" in err and "Read-only" in err


@pytest.mark.parametrize("command", ["import", "simulate"])
def test_disk_full_while_writing(tmp_path, stand_csv, capsys, monkeypatch, command):
    def full(self, *args, **kwargs):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))   # no file name, as write() raises
    monkeypatch.setattr(pathlib.Path, "write_bytes", full)
    monkeypatch.setattr(pathlib.Path, "write_text", full)
    real_open = builtins.open

    def open_full(file, mode="r", *args, **kwargs):
        if any(m in mode for m in "wax"):
            full(file)
        return real_open(file, mode, *args, **kwargs)
    monkeypatch.setattr(builtins, "open", open_full)
    if command == "import":
        out = tmp_path / "out"
        argv = ["import", str(stand_csv), "--out", str(out)]
    else:
        out = tmp_path / "hover.csv"
        argv = ["simulate", "--vehicle", str(PAPER_X), "--duration", "0.1", "--out", str(out)]
    assert main(argv) == 2
    err = error_line(capsys)
    assert "No space left on device" in err and str(out) in err and "--out" in err
    assert not out.exists() or not any(out.iterdir())


def test_existing_output_says_force_not_overwrite(tmp_path, stand_csv, capsys):
    out = tmp_path / "out"
    assert main(["import", str(stand_csv), "--out", str(out)]) == 0
    capsys.readouterr()
    assert main(["import", str(stand_csv), "--out", str(out)]) == 2
    err = error_line(capsys)
    assert "--force" in err and "overwrite=True" not in err and str(out / "stand.csv") in err
    assert main(["import", str(stand_csv), "--out", str(out), "--force"]) == 0


def test_tune_no_report_prints_no_report_path(tmp_path, recording, capsys, monkeypatch):
    """The CLI prints the report's path only when the report was written."""
    written = {}

    def fake_tune(datasets, out_dir, *, report, **kwargs):
        tune = SimpleNamespace(scenarios=[], objective_before=2.0, objective_after=1.0,
                               status="tuned", safe=True, improved=True, largest_safe_payload=None)
        paths = {"run": pathlib.Path(out_dir) / "run.json"}
        if report:
            paths["html"] = pathlib.Path(out_dir) / "report" / "report.html"
        written["report"] = report
        return commands.Saved(result=SimpleNamespace(tune=tune), paths=paths)
    monkeypatch.setattr(commands, "tune_to_folder", fake_tune)
    out = tmp_path / "run"
    assert main(["tune", str(recording), "--out", str(out), "--no-report"]) == 0
    printed = capsys.readouterr().out
    assert written["report"] is False and "report.html" not in printed and "no report" in printed
    assert main(["tune", str(recording), "--out", str(out)]) == 0
    assert str(out / "report" / "report.html") in capsys.readouterr().out


def test_a_bug_keeps_its_traceback(monkeypatch, recording, tmp_path):
    """Only errors of the file system (OSError with an errno) become one line."""
    def bug(*args, **kwargs):
        raise OSError("not a file-system error")
    monkeypatch.setattr(commands, "fit_to_folder", bug)
    with pytest.raises(OSError, match="not a file-system"):
        main(["fit", str(recording), "--out", str(tmp_path / "o")])


def test_simulate_out_below_a_file_names_the_flag(tmp_path, capsys):
    blocker = tmp_path / "file"
    blocker.write_text("x")
    assert main(["simulate", "--vehicle", str(PAPER_X), "--duration", "0.1",
                 "--out", str(blocker / "hover.csv")]) == 2
    err = error_line(capsys)
    assert str(blocker) in err and "--out" in err and "folder" in err


def test_spec_that_is_a_fifo_does_not_hang(tmp_path, recording, capsys):
    fifo = tmp_path / "spec.toml"
    os.mkfifo(fifo)
    assert main(["tune", str(recording), "--spec", str(fifo), "--out", str(tmp_path / "o")]) == 2
    assert str(fifo) in error_line(capsys)
