"""Log plausibility (issue 25, item 3): a flight log whose header cannot be the gains that flew
(values that are not numbers, outside the firmware version's ranges, a gain scale of 0), that
commands another number of motors than its layout, or that concatenates sessions of different
craft is refused before it becomes the reference of a tune (one line, exit 2, the file, the
field, the value and what is allowed); a multi-session log says which session it tuned and why.
"""

import re
import shutil

import pandas as pd
import pytest

from conftest import ROOT, shared_data
from quadtune.app.cli import main
from quadtune.model import InputError

LOG = ROOT / "datasets" / "real" / "bf_gecko_flips" / "bf_gecko_flips"     # Betaflight 4.2.8
BBL = shared_data() / "betaflight_blackbox"


def one_line(capsys) -> str:
    err = capsys.readouterr().err.strip()
    assert "Traceback" not in err and len(err.splitlines()) == 1, err
    return err


def edited_log(tmp_path, toml_edit=None, csv_edit=None):
    """A copy of the converted Betaflight log with its sidecar or table edited."""
    toml = LOG.with_suffix(".toml").read_text()
    if toml_edit:
        toml = toml_edit(toml)
    (tmp_path / "log.toml").write_text(toml)
    if csv_edit:
        csv_edit(pd.read_csv(LOG.with_suffix(".csv"))).to_csv(tmp_path / "log.csv", index=False)
    else:
        shutil.copy(LOG.with_suffix(".csv"), tmp_path / "log.csv")
    return tmp_path / "log.csv"


def native(key, value):
    def edit(toml):
        new, n = re.subn(rf"^{key} = .*$", f"{key} = {value}", toml, flags=re.M)
        assert n == 1, key
        return new
    return edit


@pytest.mark.parametrize("key, value, words", [
    ("p_roll", "-5", ["p_roll = -5", "Betaflight 4.2's range [0, 200]"]),
    ("p_roll", "255", ["p_roll = 255", "[0, 200]"]),                         # 4.2: 0-200
    ("d_pitch", "1e9", ["d_pitch = 1000000000", "[0, 200]"]),
    ("i_yaw", '"a"', ["i_yaw = 'a'"]),
    ("pidsum_limit", "0", ["pidsum_limit = 0", "[100, 1000]"]),
    ("dterm_lowpass_hz", "-20", ["dterm_lowpass_hz = -20", "[0, 1000]"]),
])
def test_impossible_betaflight_gains_are_refused(tmp_path, capsys, key, value, words):
    log = edited_log(tmp_path, native(key, value))
    assert main(["tune", str(log), "--out", str(tmp_path / "out")]) == 2
    err = one_line(capsys)
    assert str(log) in err and f"fc.native.{key}" in err, err
    for w in words:
        assert w in err, (w, err)
    assert not (tmp_path / "out").exists()


def test_header_values_that_are_not_numbers_are_named(tmp_path, capsys):
    def problem(toml):
        return toml.replace("[fc]\n", '[fc]\nheader_problems = ["header rollPID = \'a,b,c\': '
                                      'expected 3 finite number(s)"]\n', 1)
    log = edited_log(tmp_path, problem)
    assert main(["tune", str(log), "--out", str(tmp_path / "out")]) == 2
    err = one_line(capsys)
    assert "rollPID = 'a,b,c'" in err and "which gains flew" in err


def test_a_raw_blackbox_header_rollpid_a_b_c_is_refused_without_traceback(tmp_path, capsys):
    """The issue's TypeError: the header's gains are text."""
    src = BBL / "LOG00037.BFL"
    if not src.is_file():
        pytest.skip("needs ../shared/data")
    raw = src.read_bytes()
    found = re.search(rb"H rollPID:[^\n]*\n", raw)
    bad = tmp_path / "bad.bfl"
    bad.write_bytes(raw[:found.start()] + b"H rollPID:a,b,c\n" + raw[found.end():])
    assert main(["tune", str(bad), "--out", str(tmp_path / "out")]) == 2
    err = one_line(capsys)
    assert str(bad) in err and "rollPID = 'a,b,c'" in err


def test_a_log_with_eight_motors_is_not_tuned_as_a_quad(tmp_path, capsys):
    def eight(frame):
        for k in range(5, 9):
            frame[f"cmd_{k}"] = frame["cmd_1"]
        return frame
    log = edited_log(tmp_path, lambda t: t.replace("[fc]\n", "[fc]\nmotor_count = 8\n", 1),
                     eight)
    assert main(["tune", str(log), "--out", str(tmp_path / "out")]) == 2
    err = one_line(capsys)
    assert "commands 8 motors" in err and "4-motor layout 'betaflight_quad_x'" in err


def test_the_importer_counts_the_motor_fields():
    src = BBL / "LOG00037.BFL"
    if not src.is_file():
        pytest.skip("needs ../shared/data")
    from quadtune.data.importers import read_blackbox

    fc = read_blackbox(src).flight_session().meta["fc"]
    assert fc["motor_count"] == 4 and fc["craft_name"] == "AR8" and fc["board"] == "HBRO KAKUTEF7"


def test_logs_of_two_craft_concatenated_are_refused(tmp_path, capsys):
    a, b = BBL / "LOG00037.BFL", BBL / "btfl_002.bbl"
    if not (a.is_file() and b.is_file()):
        pytest.skip("needs ../shared/data")
    both = tmp_path / "both.bbl"
    both.write_bytes(a.read_bytes() + b.read_bytes())
    assert main(["tune", str(both), "--out", str(tmp_path / "out")]) == 2
    err = one_line(capsys)
    assert "2 different craft" in err and "'AR8'" in err and "'Gecko'" in err
    assert "quadtune import" in err                       # what to do


def test_a_multi_session_log_says_which_session_and_why():
    src = BBL / "btfl_all.bbl"
    if not src.is_file():
        pytest.skip("needs ../shared/data")
    from quadtune.flightlog.source import read_flight_log

    rec = read_flight_log(src)
    choice = rec.meta["recording"]["session_choice"]
    assert choice.startswith("session 4 of 44: the longest of 7 decoded sessions (145.5 s;")


def test_the_cli_prints_the_session_it_tuned(tmp_path, capsys, monkeypatch):
    from types import SimpleNamespace

    from quadtune.app import commands

    meta = {"recording": {"session_choice": "session 4 of 44: the longest of 7 decoded "
                                            "sessions (145.5 s; the others 0.4 s)"}}
    result = SimpleNamespace(verdict="DO NOT FLASH", reasons=("x",), notes=(),
                             prepared=SimpleNamespace(recording=SimpleNamespace(meta=meta)))
    monkeypatch.setattr(commands, "tune_log_to_folder",
                        lambda *a, **k: commands.Saved(result=result, paths={}))
    log = tmp_path / "all.bbl"
    log.write_bytes(b"H Product:Blackbox flight data recorder")
    assert main(["tune", str(log), "--out", str(tmp_path / "out")]) == 3
    assert "tuned session 4 of 44: the longest of 7" in capsys.readouterr().out


# ---- PX4 -----------------------------------------------------------------------------------

@pytest.mark.parametrize("extra, field, words", [
    ({"MC_ROLLRATE_K": 0.0}, "MC_ROLLRATE_K", ["MC_ROLLRATE_K = 0", "[0.01, 5]"]),
    ({"MC_ROLLRATE_K": 0.0, "MC_ROLLRATE_P": -0.1}, "MC_ROLLRATE_P",
     ["MC_ROLLRATE_P = -0.1", "[0.01, 0.5]"]),
    ({"MC_PITCHRATE_D": -0.001}, "MC_PITCHRATE_D", ["MC_PITCHRATE_D = -0.001"]),
    ({"MC_YAWRATE_P": 3.0}, "MC_YAWRATE_P", ["[0, 0.6]"]),
])
def test_impossible_px4_gains_are_refused(tmp_path, capsys, extra, field, words):
    pytest.importorskip("pyulog")
    from test_log_tune_px4 import px4_twin

    ulg = px4_twin(tmp_path, extra=extra)
    assert main(["tune", str(ulg), "--out", str(tmp_path / "out")]) == 2
    err = one_line(capsys)
    assert str(ulg) in err and f"fc.native.{field}" in err
    for w in words:
        assert w in err, (w, err)


def test_a_px4_log_with_eight_motors_is_refused(tmp_path):
    pytest.importorskip("pyulog")
    from quadtune.flightlog.prepare import open_log
    from test_log_tune_px4 import px4_twin

    ulg = px4_twin(tmp_path, motors_more=4)
    with pytest.raises(InputError, match="commands 8 motors") as err:
        open_log(ulg)
    assert err.value.field == "fc.motor_count" and err.value.path == str(ulg)
    assert open_log(px4_twin(tmp_path)).fc["motor_count"] == 4


def test_a_nan_gyro_in_a_ulog_names_the_log(tmp_path):
    pytest.importorskip("pyulog")
    import numpy as np

    from quadtune.data.importers import read_ulog
    import test_log_tune_px4 as twin

    real = twin.write_ulog

    def with_nan(path, topics, params, **kw):
        fields, t, data = topics["vehicle_angular_velocity"]
        xyz = np.array(data["xyz"], float)
        xyz[len(xyz) // 2, 0] = np.nan
        topics["vehicle_angular_velocity"] = (fields, t, {"xyz": xyz})
        return real(path, topics, params, **kw)

    twin.write_ulog = with_nan
    try:
        ulg = twin.px4_twin(tmp_path)
    finally:
        twin.write_ulog = real
    with pytest.raises(InputError, match="NaN") as err:
        read_ulog(ulg)
    assert err.value.path == str(ulg) and "vehicle_angular_velocity" in str(err.value)
