"""The command line: outputs, and bad input as a one-line error with a non-zero exit."""

import json
import subprocess
import sys

import numpy as np
import pandas as pd
import pytest

from conftest import PAPER_X
from quadtune.app.cli import main


def run(*args):
    return subprocess.run([sys.executable, "-m", "quadtune.app.cli", *map(str, args)],
                          capture_output=True, text=True)


def test_vehicle_json(capsys):
    assert main(["vehicle", str(PAPER_X), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["mass"] == pytest.approx(1.325)
    assert np.allclose(np.diag(out["inertia"]), [0.0528311594, 0.0528311594, 0.0981417022])
    a, m = np.array(out["allocation"]), np.array(out["mixer"])
    assert a.shape == m.shape == (4, 4) and np.allclose(a @ m, np.eye(4))
    assert np.allclose(out["hover_thrust"], 1.325 * 9.80665 / 4)


def test_vehicle_json_with_payload(capsys):
    assert main(["vehicle", str(PAPER_X), "--payload-mass", "0.1", "--payload-offset",
                 "0,0,0.05", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["mass"] == pytest.approx(1.425)
    assert sum(out["hover_thrust"]) == pytest.approx(1.425 * 9.80665)
    assert out["inertia"][0][0] > 0.0528311594


@pytest.mark.parametrize("manoeuvre", ["hover", "roll-left", "pitch-back", "yaw-right"])
def test_simulate_open_loop_csv(tmp_path, manoeuvre):
    out = tmp_path / "sim.csv"
    assert main(["simulate", "--vehicle", str(PAPER_X), "--manoeuvre", manoeuvre,
                 "--duration", "0.5", "--out", str(out)]) == 0
    df = pd.read_csv(out)
    for col in ["t", "roll", "pitch", "yaw", "p", "q", "r", "x", "y", "z"] + [
            f"thrust_{i}" for i in range(1, 5)]:
        assert col in df.columns
    assert len(df) == 250 and df["t"].diff().iloc[1:].round(12).eq(0.002).all()
    assert out.with_suffix(".png").stat().st_size > 1000


def test_simulate_closed_loop_csv(tmp_path):
    out = tmp_path / "step.csv"
    assert main(["simulate", "--vehicle", str(PAPER_X), "--setpoint", "pitch=12",
                 "--duration", "4", "--out", str(out)]) == 0
    df = pd.read_csv(out)
    assert {"roll_sp", "pitch_sp", "yaw_sp"} <= set(df.columns)
    assert df["pitch_sp"].iloc[-1] == 12.0
    assert df["pitch"].iloc[-1] == pytest.approx(12.0, abs=0.05)


@pytest.mark.parametrize("args, needle", [
    (["vehicle", "missing.toml"], "missing.toml"),
    (["simulate", "--vehicle", str(PAPER_X), "--manoeuvre", "loop", "--out", "x.csv"],
     "unknown manoeuvre 'loop'"),
    (["simulate", "--vehicle", str(PAPER_X), "--setpoint", "pich=12", "--out", "x.csv"],
     "--setpoint"),
    (["simulate", "--vehicle", str(PAPER_X), "--duration", "-1", "--out", "x.csv"], "--duration"),
    (["vehicle", str(PAPER_X), "--payload-mass", "0.1", "--payload-offset", "1,2"],
     "--payload-offset"),
])
def test_bad_input_one_line_no_traceback(tmp_path, args, needle):
    proc = subprocess.run([sys.executable, "-m", "quadtune.app.cli", *args], capture_output=True,
                          text=True, cwd=tmp_path)
    assert proc.returncode == 2
    assert needle in proc.stderr
    assert "Traceback" not in proc.stderr
    assert not (tmp_path / "x.csv").exists()


def test_a_converted_flight_log_takes_the_log_path_and_a_stand_recording_does_not():
    from pathlib import Path

    from quadtune.app.commands import is_flight_log

    root = Path(__file__).resolve().parents[1] / "datasets"
    assert is_flight_log([root / "real" / "bf_gecko_flips" / "bf_gecko_flips.csv"])
    assert is_flight_log([root / "real" / "px4_sitl_hover" / "px4_sitl_hover.csv"])
    assert not is_flight_log([root / "generated" / "paper_pitch_fig16.csv"])
