"""Trust under bad data: a recording that contradicts physics or its vehicle is refused with a
named error, or loads with a warning (StandRun.warnings) that blocks FLASH (issue 14)."""

import shutil

import numpy as np
import pandas as pd
import pytest
import tomllib
import tomli_w

from conftest import ROOT
from quadtune.app.cli import main
from quadtune.data.recording import load_recording
from quadtune.data.table import Recording
from quadtune.model import InputError
from quadtune.stand.run import stand_run

SOURCE = ROOT / "datasets" / "generated" / "paper_pitch_fig16"


@pytest.fixture
def copy(tmp_path):
    """A copy of a generated recording (and the vehicles it names) to mutate: returns a function
    ``copy(edit_data=None, edit_meta=None) -> csv path``."""
    shutil.copytree(ROOT / "datasets" / "vehicles", tmp_path / "vehicles")
    (tmp_path / "generated").mkdir()

    def make(edit_data=None, edit_meta=None, name="rec"):
        frame = pd.read_csv(SOURCE.with_suffix(".csv"))
        meta = tomllib.loads(SOURCE.with_suffix(".toml").read_text())
        if edit_data is not None:
            frame = edit_data(frame)
        if edit_meta is not None:
            edit_meta(meta)
        csv = tmp_path / "generated" / f"{name}.csv"
        frame.to_csv(csv, index=False)
        csv.with_suffix(".toml").write_text(tomli_w.dumps(meta))
        return csv
    return make


def set_value(column, value, row=1000):
    def edit(frame):
        frame[column] = frame[column].astype(float)
        frame.loc[row, column] = value
        return frame
    return edit


def test_the_clean_copy_has_no_warning(copy):
    assert stand_run(load_recording(copy())).warnings == ()


@pytest.mark.parametrize("column, value", [("thrust_2", 1e300), ("thrust_3", 3000.0),
                                           ("pitch", 1e300), ("roll_sp", -1e300),
                                           ("q", 1e7), ("throttle", 1e6)])
def test_implausible_value_names_file_column_and_row(copy, column, value):
    path = copy(set_value(column, value, row=1000))
    with pytest.raises(InputError, match="implausible") as info:
        stand_run(load_recording(path))
    err = info.value
    assert err.field == column and err.row == 1002 and err.path == str(path)   # CSV line


def test_thrust_a_little_beyond_the_motor_range_is_a_warning(copy):
    def offset(frame):
        frame["thrust_1"] += 6.5                          # a tare 6.5 N off: beyond the 8 N motors
        return frame
    run = stand_run(load_recording(copy(offset)))
    assert len(run.warnings) == 1
    assert "thrust_1" in run.warnings[0] and "motor range 0..8 N" in run.warnings[0]


def test_a_spike_is_a_warning_naming_its_row(copy):
    def spike(frame):
        frame.loc[3000, "pitch"] += 25.0                                   # one sample, 25 deg
        return frame
    warnings = stand_run(load_recording(copy(spike))).warnings
    assert len(warnings) == 1 and "pitch" in warnings[0] and "row 3002" in warnings[0]


def test_noise_is_not_a_spike(copy):
    rng = np.random.default_rng(3)

    def noisy(frame):
        for c in ("roll", "pitch", "yaw"):
            frame[c] += rng.normal(0.0, 0.3, len(frame))
        return frame
    assert stand_run(load_recording(copy(noisy))).warnings == ()


def test_no_motion_is_a_warning(copy):
    def still(frame):
        for c in ("roll_sp", "pitch_sp", "yaw_sp", "roll", "pitch", "yaw", "p", "q", "r"):
            frame[c] = 0.0
        return frame
    warnings = stand_run(load_recording(copy(still))).warnings
    assert any("no motion" in w for w in warnings)


def test_ten_samples_are_refused(copy):
    with pytest.raises(InputError, match="shorter") as info:
        stand_run(load_recording(copy(lambda f: f.iloc[:10])))
    assert info.value.field == "t"


def test_missing_setpoint_column_is_an_error_not_a_zero(copy):
    with pytest.raises(InputError) as info:
        stand_run(load_recording(copy(lambda f: f.drop(columns="pitch_sp"))))
    assert info.value.field == "pitch_sp" and "pitch_sp [deg]" in str(info.value)


def test_misspelt_setpoint_column_lists_the_close_match(copy):
    with pytest.raises(InputError) as info:
        stand_run(load_recording(copy(lambda f: f.rename(columns={"roll_sp": "röll_sp"}))))
    assert info.value.field == "roll_sp" and "'röll_sp'" in str(info.value)


def test_incomplete_thrust_group_is_an_error(copy):
    with pytest.raises(InputError) as info:
        stand_run(load_recording(copy(lambda f: f.drop(columns="thrust_4"))))
    assert info.value.field == "thrust_4"


def test_layout_other_than_the_vehicles_is_an_error(copy):
    def px4(meta):
        meta["vehicle"]["layout"] = "px4_quad_x"
    with pytest.raises(InputError, match="paper") as info:
        stand_run(load_recording(copy(edit_meta=px4)))
    assert info.value.field == "vehicle.layout" and info.value.path.endswith("rec.toml")


@pytest.mark.parametrize("key, value", [("rate_max_deg_s", "fast"), ("rate_max_deg_s", [0, 220, 200]),
                                        ("rate_max_deg_s", [-1, 220, 200]),
                                        ("i_limit_nm", ["a", "b", "c"]),
                                        ("i_limit_nm", [-0.3, 0.3, 0.15])])
def test_fc_limits_of_the_sidecar_are_checked_at_load(copy, key, value):
    def bad(meta):
        meta["fc"][key] = value
    with pytest.raises(InputError) as info:
        load_recording(copy(edit_meta=bad))
    assert info.value.field == f"fc.{key}" and info.value.path.endswith("rec.toml")


def test_fc_limits_are_named_in_stand_run_for_a_recording_built_in_memory(copy):
    rec = load_recording(copy())
    meta = {**rec.meta, "fc": {**rec.meta["fc"], "rate_max_deg_s": [0.0, 220.0, 200.0]}}
    with pytest.raises(InputError) as info:
        stand_run(Recording(rec.data, meta, rec.path))
    assert info.value.field.startswith("fc.rate_max_deg_s") and info.value.path.endswith("rec.toml")


def test_d_cutoff_above_nyquist_is_an_error(copy):
    def fast(meta):
        meta["fc"]["gains"]["roll"]["d_cutoff_hz"] = 1e6
    with pytest.raises(InputError, match="Nyquist") as info:
        stand_run(load_recording(copy(edit_meta=fast)))
    assert info.value.field == "fc.gains.roll.d_cutoff_hz" and info.value.path.endswith("rec.toml")


def test_a_payload_the_motors_cannot_hold_is_a_warning(copy):
    def heavy(meta):
        meta["payload"] = {"mass_kg": 5.0, "offset_m": [0.0, 0.0, 0.0]}
    warnings = stand_run(load_recording(copy(edit_meta=heavy))).warnings
    assert any("payload" in w and "cannot hold" in w for w in warnings)


def test_implausible_payload_names_the_sidecar(copy):
    def absurd(meta):
        meta["payload"] = {"mass_kg": 1e300}
    with pytest.raises(InputError) as info:
        stand_run(load_recording(copy(edit_meta=absurd)))
    assert info.value.field == "payload.mass_kg" and info.value.path.endswith("rec.toml")


# ---- the same through the command line: one line, exit 2, before any solver runs ----------

def one_line_error(capsys):
    err = capsys.readouterr().err.strip()
    assert "Traceback" not in err and len(err.splitlines()) == 1, err
    return err


@pytest.mark.parametrize("command", ["fit", "tune"])
def test_fit_and_tune_refuse_a_thrust_of_1e300(copy, tmp_path, capsys, command):
    path = copy(set_value("thrust_1", 1e300))
    assert main([command, str(path), "--out", str(tmp_path / "out")]) == 2
    err = one_line_error(capsys)
    assert "thrust_1" in err and "row 1002" in err and str(path) in err


def test_tune_without_thrust_columns_says_what_is_missing(copy, tmp_path, capsys):
    path = copy(lambda f: f.drop(columns=[f"thrust_{i}" for i in range(1, 5)]))
    assert main(["tune", str(path), "--out", str(tmp_path / "out")]) == 2
    err = one_line_error(capsys)
    assert "thrust_1" in err and "tau_motor" in err
    assert not (tmp_path / "out").exists()


def test_fit_without_pitch_setpoint_lists_it(copy, tmp_path, capsys):
    path = copy(lambda f: f.rename(columns={"pitch_sp": "pitch_sp_deg"}))
    assert main(["fit", str(path), "--out", str(tmp_path / "out")]) == 2
    err = one_line_error(capsys)
    assert "pitch_sp [deg]" in err and "'pitch_sp_deg'" in err
