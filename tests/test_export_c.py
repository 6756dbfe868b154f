"""The fitted model as embedded C (``quadtune export-c``): it compiles warning-free as C99, calls
no libm beyond sin/cos/sqrt and no malloc, and its 10 s closed-loop rollout (the harness closing
the loop in C) reproduces the Python model (float: 1e-4 deg, double: 1e-9 deg)."""

import re
import shutil
import subprocess

import numpy as np
import pytest

from quadtune.model import OUTPUT_NAMES, ClosedLoop
from quadtune.model.c_export import ALLOWED_LIBM, STAND_STATES, libm_calls
from quadtune.app.cli import main
from quadtune.app.commands import read_fit_folder
from quadtune.stand.export import HARNESS_FLAGS
from quadtune.stand.run import stand_options

from conftest import ROOT

GEN = ROOT / "datasets" / "generated"
needs_cc = pytest.mark.skipif(shutil.which("gcc") is None, reason="no C compiler")
TOLERANCE_DEG = {"float": 1e-4, "double": 1e-9}


@pytest.fixture(scope="module")
def fit_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("fit")
    assert main(["fit", str(GEN / "paper_roll_fig16.csv"), "--free", "ixx,tau_motor",
                 "--fix", "delay=0.0047", "--out", str(out)]) == 0
    return out


def _setpoints(n, dt):
    """10 s of roll, pitch and yaw moves [deg] (steps, a sine, a yaw step)."""
    t = np.arange(n) * dt
    sp = np.zeros((n, 3))
    sp[:, 0] = 6.0 * np.sin(2 * np.pi * 0.8 * t) * (t > 1.0)
    sp[:, 1] = np.where((t > 2.0) & (t < 5.0), 10.0, 0.0) - np.where(t > 7.0, 8.0, 0.0)
    sp[:, 2] = np.where(t > 4.0, 2.0, 0.0)
    return sp


@needs_cc
@pytest.mark.parametrize("precision", ["float", "double"])
def test_exported_c_reproduces_the_closed_loop(fit_dir, tmp_path, precision):
    out = tmp_path / precision
    assert main(["export-c", str(fit_dir), "--precision", precision, "--out", str(out)]) == 0
    model = (out / "qt_stand_model.c").read_text()
    header = (out / "qt_stand_model.h").read_text()
    assert libm_calls(model) <= ALLOWED_LIBM
    assert not re.search(r"\b(malloc|calloc|realloc|free)\s*\(", model)
    assert f"typedef {precision} qt_real;" in header
    for k, (name, unit) in enumerate(STAND_STATES):
        assert f"#define QT_STAND_{name.upper()} {k}   /* {name} [{unit}] */" in header
    exe = out / "qt_harness"
    build = subprocess.run(["gcc", *HARNESS_FLAGS, "-o", str(exe), str(out / "qt_harness.c"),
                            str(out / "qt_stand_model.c"), str(out / "qt_bench.c"), "-lm"],
                           capture_output=True, text=True)
    assert build.returncode == 0, build.stderr          # -std=c99 -Wall -Werror: no warning
    # the Python model of the fitted vehicle, independently of the C
    params, gains, fc, _ = read_fit_folder(fit_dir)
    loop = ClosedLoop(stand_options(fc))
    n = int(round(10.0 * fc.loop_rate_hz))
    sp = _setpoints(n, 1.0 / fc.loop_rate_hz)
    ref = loop.simulate(params, gains, fc, np.column_stack([np.radians(sp),
                                                            np.full(n, params.mass * params.g)]))
    rows = [OUTPUT_NAMES.index(a) for a in ("roll", "pitch", "yaw", "p", "q", "r")]
    expected = np.degrees(ref["y"][:, rows])
    run = subprocess.run([str(exe)], input="\n".join(" ".join(f"{v:.17g}" for v in row)
                                                     for row in sp),
                         capture_output=True, text=True, check=True)
    got = np.array([[float(v) for v in line.split()] for line in run.stdout.splitlines()])
    assert got.shape == (n, 10)
    assert np.abs(expected).max() > 5.0                  # the rollout moves
    assert np.abs(got[:, :3] - expected[:, :3]).max() < TOLERANCE_DEG[precision]
    timing = subprocess.run([str(exe), "--time", "1000"], capture_output=True, text=True,
                            check=True)
    assert "us per step" in timing.stdout


def test_export_needs_a_fit_folder(tmp_path, capsys):
    assert main(["export-c", str(tmp_path), "--out", str(tmp_path / "c")]) == 2
    err = capsys.readouterr().err
    assert "fitted_vehicle.toml" in err and len(err.strip().splitlines()) == 1
