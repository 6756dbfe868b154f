"""The product as users get it: the wheel built from the tracked files, installed into a fresh
venv, run from a folder outside the repository.

The wheel goes into the fresh venv without its dependencies; the venv reads them from the test
environment's site-packages (a ``.pth`` line after its own), which saves installing ~300 MB
again, and ``pip check`` confirms the wheel's declared requirements are what that provides. The
venv has no pip of its own (ensurepip took 9 s): the test environment's pip installs into it
and checks it (``pip --python``).
An import the wheel does not declare is caught by
``tests/test_architecture.py::test_every_third_party_import_is_a_declared_dependency``."""

import os
import shutil
import subprocess
import sys
import sysconfig
import venv
import zipfile
from pathlib import Path

import pytest

from conftest import ROOT, shared_data

pytestmark = pytest.mark.slow


def _run(cmd, cwd, env=None, check=True):
    proc = subprocess.run(cmd, cwd=cwd, env=env, capture_output=True, text=True, timeout=900)
    if check and proc.returncode != 0:
        raise AssertionError(f"{cmd} exited {proc.returncode}\n{proc.stdout[-3000:]}\n"
                             f"{proc.stderr[-3000:]}")
    return proc


@pytest.fixture(scope="module")
def installed(tmp_path_factory):
    """(python of a fresh venv with the wheel installed, the wheel, a folder outside the repo)."""
    if shutil.which("git") is None or not (ROOT / ".git").exists():
        pytest.skip("needs the git checkout to know the tracked files")
    root = tmp_path_factory.mktemp("wheel")
    src = root / "src"
    files = _run(["git", "ls-files", "-z"], ROOT).stdout.split("\0")
    for name in filter(None, files):
        source = ROOT / name
        if source.is_symlink() or not source.exists():
            continue
        target = src / name
        target.parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(source, target)
    dist = root / "dist"
    _run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--quiet", "-w", str(dist),
          str(src)], root)
    (wheel,) = dist.glob("quadtune-*.whl")
    env_dir = root / "venv"
    venv.EnvBuilder(with_pip=False).create(env_dir)   # this pip installs into it (--python)
    python = env_dir / "bin" / "python"
    pip = [sys.executable, "-m", "pip", "--python", str(python)]
    site = _run([str(python), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                root).stdout.strip()
    # the dependencies from the test environment; its editable quadtune is not on that path
    # (a .pth line adds a folder without running the .pth files inside it)
    (Path(site) / "quadtune_test_dependencies.pth").write_text(
        sysconfig.get_paths()["purelib"] + "\n")
    _run([*pip, "install", "--quiet", "--no-deps", str(wheel)], root)
    check = _run([*pip, "check"], root, check=False)
    problems = [ln for ln in check.stdout.splitlines() if ln.startswith("quadtune ")]
    assert not problems, problems          # every declared requirement is there
    work = root / "lab"
    work.mkdir()
    return python, wheel, work


def _env(python):
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV")}
    env["PATH"] = f"{python.parent}{os.pathsep}{env.get('PATH', '')}"
    env["MPLBACKEND"] = "Agg"
    return env


def test_wheel_holds_every_package_and_the_files_the_code_opens(installed):
    _, wheel, _ = installed
    names = set(zipfile.ZipFile(wheel).namelist())
    for folder, package in (("tuner", "quadtune"), ("model", "quadtune/model")):
        for init in (ROOT / folder).rglob("__init__.py"):
            rel = init.parent.relative_to(ROOT / folder)
            if folder == "tuner" and rel.parts[:1] == ("model",):
                continue
            assert f"{package}/{rel.as_posix()}/__init__.py".replace("/./", "/") in names
    assert any(n.startswith("quadtune/report/templates/") for n in names)
    assert "quadtune/model/templates/gradient_loop.c.j2" in names  # the C templates
    assert "quadtune/flightlog/racer_5in.toml" in names
    assert not any(n.startswith(("tests/", "datasets/", "benchmarks/")) for n in names)
    meta = next(n for n in names if n.endswith(".dist-info/METADATA"))
    text = zipfile.ZipFile(wheel).read(meta).decode()
    assert "License-Expression: MIT" in text


def test_installed_package_imports_outside_the_repo(installed):
    python, _, work = installed
    out = _run([str(python), "-c", "import quadtune, quadtune.model, quadtune.flightlog, "
                "quadtune.analysis; print(quadtune.__file__); print(quadtune.model.__file__)"],
               work, env=_env(python)).stdout
    assert str(ROOT) not in out and out.count(str(python.parents[1])) == 2
    help_text = _run([str(python), "-m", "quadtune", "--help"], work, env=_env(python)).stdout
    assert help_text.startswith("usage: quadtune")


def test_stand_tune_from_the_wheel(installed):
    """The stand path from the wheel: fit, tune, FC files and the report (its templates are
    package data). Without the DE baseline (6 s), which opens no file the wheel could miss
    and is checked in the repository (tests/test_tune.py)."""
    python, _, work = installed
    out = work / "stand"
    proc = _run([str(python), "-m", "quadtune", "tune",
                 str(ROOT / "datasets" / "generated" / "paper_pitch_fig16.csv"), "--no-de",
                 "--out", str(out)], work, env=_env(python), check=False)
    assert proc.returncode in (0, 3), proc.stderr[-3000:]
    assert "Traceback" not in proc.stderr
    for name in ("gains.json", "result.json", "px4*.params", "report/report.html"):
        assert any(out.glob(name)), name


def test_flight_log_tune_from_the_wheel(installed):
    python, _, work = installed
    raw = shared_data() / "betaflight_blackbox" / "LOG00037.BFL"
    # the raw blackbox (orangebox, the importer and the analysis) when ../shared is here, else
    # the shipped converted log
    logs = [raw if raw.is_file() else
            ROOT / "datasets" / "real" / "bf_gecko_flips" / "bf_gecko_flips.csv"]
    for log in logs:
        out = work / log.stem
        proc = _run([str(python), "-m", "quadtune", "tune", str(log), "--out", str(out)], work,
                    env=_env(python), check=False)
        # 0: FLASH, 3: refused with reasons; 1 would be a crash
        assert proc.returncode in (0, 3), proc.stderr[-3000:]
        assert "Traceback" not in proc.stderr
        assert (out / "report.json").is_file() and (out / "report.html").is_file()
