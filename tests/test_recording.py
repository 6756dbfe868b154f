"""The recording format: round trip, every validation error, stand channels and TEMA."""

from __future__ import annotations

import importlib.util
import math
import os
import tempfile
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from quadtune.model.errors import InputError, QuadtuneError
from quadtune.data.recording import (CANONICAL_UNITS, G_PER_BIT, GRAMS_FORCE_TO_N, Recording,
                             load_recording, loads_to_thrust, replace_meta, tema,
                             validate_recording, with_stand_thrust)

RATE_HZ = 100.0


def flight_frame(n: int = 400, amplitude_deg: float = 20.0) -> pd.DataFrame:
    """A consistent recording: roll follows a sine, p is its derivative [deg/s]."""
    t = np.arange(n) / RATE_HZ
    roll = amplitude_deg * np.sin(2 * np.pi * 0.5 * t)
    return pd.DataFrame({
        "t": t,
        "roll_sp": amplitude_deg * np.sign(np.sin(2 * np.pi * 0.5 * t)),
        "roll": roll,
        "p": amplitude_deg * 2 * np.pi * 0.5 * np.cos(2 * np.pi * 0.5 * t),
        "thrust_1": 3.0 + 0.1 * np.sin(t), "thrust_2": 3.1 + 0 * t,
        "thrust_3": 2.9 + 0 * t, "thrust_4": 3.0 + 0 * t,
        "cmd_1": 0.4 + 0.01 * np.cos(t),
    })


FULL_META = {
    "recording": {"source": "generated", "origin": "tests", "licence": "MIT",
                  "description": "round trip"},
    "vehicle": {"layout": "paper", "inline": {"mass_kg": 1.325}},
    "fc": {"firmware": "quadtune", "loop_rate_hz": 500.0,
           "gains": {"roll": {"angle_p": 6.5, "rate_p": 0.02}},
           "native": {"MC_ROLLRATE_P": 0.15, "p_roll": 35, "mode": "acro"}},
    "payload": {"mass_kg": 0.1, "offset_m": [0.0, 0.0, 0.05]},
    "stand": {"g_per_bit": 0.0579625, "tare": [0, 1, 2, 3, 4, 5, 6, 7],
              "cells": [[1, 2], [3, 4], [5, 6], [7, 8]], "tema_alpha": 0.2},
    "truth": {"I_xx": 0.0528311594},
}


def write_text(folder: Path, name: str, text: str) -> Path:
    path = folder / name
    path.write_text(text, encoding="utf-8")
    return path


def csv_of(frame: pd.DataFrame) -> str:
    return frame.to_csv(index=False, lineterminator="\n")


def error_of(path, **kwargs) -> InputError:
    with pytest.raises(InputError) as info:
        load_recording(path, **kwargs)
    return info.value


# ---- round trip ------------------------------------------------------------------------------

def test_round_trip_csv_keeps_frame_and_sidecar(tmp_path):
    rng = np.random.default_rng(1)
    frame = flight_frame()
    frame["load_1"] = rng.integers(0, 65535, len(frame))
    frame["x"] = rng.normal(size=len(frame)) * 1e-7          # tiny values survive the CSV
    rec = validate_recording(Recording(frame, FULL_META))
    written = rec.save(tmp_path / "run.csv")
    assert written == tmp_path / "run.csv" and (tmp_path / "run.toml").is_file()
    back = load_recording(written)
    pd.testing.assert_frame_equal(back.data, rec.data, check_exact=False, rtol=1e-14,
                                  check_dtype=False)
    assert back.meta == FULL_META
    assert back.path == written
    assert back.columns[0] == "t"
    assert not [p for p in tmp_path.iterdir() if p.name.endswith(".tmp")]


def test_round_trip_parquet(tmp_path):
    pytest.importorskip("pyarrow")
    rec = validate_recording(Recording(flight_frame(), FULL_META))
    back = load_recording(rec.save(tmp_path / "run.parquet"))
    pd.testing.assert_frame_equal(back.data, rec.data, check_dtype=False)
    assert back.meta == FULL_META


def test_parquet_without_pyarrow_is_an_input_error(tmp_path):
    if importlib.util.find_spec("pyarrow") is not None:
        pytest.skip("pyarrow is installed")
    rec = Recording(flight_frame(), FULL_META)
    with pytest.raises(InputError, match="pyarrow"):
        rec.save(tmp_path / "run.parquet")
    assert not list(tmp_path.iterdir())
    (tmp_path / "other.parquet").write_bytes(b"PAR1")
    with pytest.raises(InputError, match="pyarrow"):
        load_recording(tmp_path / "other.parquet")


def test_load_accepts_the_sidecar_path(tmp_path):
    Recording(flight_frame(), FULL_META).save(tmp_path / "run.csv")
    assert load_recording(tmp_path / "run.toml").path == tmp_path / "run.csv"


def test_save_refuses_to_overwrite_its_input_and_existing_files(tmp_path):
    path = Recording(flight_frame(), FULL_META).save(tmp_path / "run.csv")
    rec = load_recording(path)
    with pytest.raises(InputError, match="own input"):
        rec.save(path, overwrite=True)
    with pytest.raises(InputError, match="own input"):
        rec.save(tmp_path / "run.parquet", overwrite=True)   # its sidecar is run.toml
    other = rec.segment(0.0, 1.0).save(tmp_path / "copy.csv")
    with pytest.raises(InputError, match="exists"):
        rec.save(other)
    rec.save(other, overwrite=True)
    assert len(load_recording(other).data) == len(rec.data)


def test_sidecar_is_optional(tmp_path):
    path = write_text(tmp_path, "bare.csv", csv_of(flight_frame()))
    rec = load_recording(path)
    assert rec.meta == {} and rec.layout is None and rec.vehicle_path() is None


def test_to_dict_is_plain_data():
    rec = Recording(flight_frame(10), FULL_META)
    out = rec.to_dict()
    assert out["path"] is None and out["meta"] == FULL_META
    assert out["data"]["t"][:2] == [0.0, 0.01] and isinstance(out["data"]["roll"][0], float)


# ---- every validation error ------------------------------------------------------------------

def test_missing_file(tmp_path):
    err = error_of(tmp_path / "nowhere.csv")
    assert "nowhere.csv" in str(err) and "not found" in str(err)


def test_garbage_bytes(tmp_path):
    path = tmp_path / "junk.csv"
    path.write_bytes(b"\x89PNG\r\n\x1a\n\xff\xfe\x00")
    err = error_of(path)
    assert "junk.csv" in str(err) and "UTF-8" in str(err)


def test_empty_file(tmp_path):
    err = error_of(write_text(tmp_path, "empty.csv", ""))
    assert "empty.csv" in str(err) and "empty" in str(err) and "'t'" in str(err)


def test_header_only(tmp_path):
    err = error_of(write_text(tmp_path, "head.csv", "t,roll\n"))
    assert "head.csv" in str(err) and "at least 2" in str(err) and "found 0" in str(err)


def test_missing_time_column_lists_the_columns_found(tmp_path):
    err = error_of(write_text(tmp_path, "not.csv", "time,roll\n0,1\n1,2\n"))
    assert err.field == "t" and "'t'" in str(err) and "time, roll" in str(err)


def test_duplicate_column_name(tmp_path):
    err = error_of(write_text(tmp_path, "dup.csv", "t,roll,roll\n0,1,1\n1,2,2\n"))
    assert err.field == "roll" and "twice" in str(err)


@pytest.mark.parametrize("text, row, found", [
    ("t,roll\n0,1\n1,2,3,4\n2,3\n", 3, "4 field(s)"),
    ("t,roll\n0,1,7\n1,2\n2,3\n", 2, "3 field(s)"),
    ("t,roll,p\n0,1,2\n1,2\n2,3,4\n", 3, "2 field(s)"),
])
def test_ragged_rows(tmp_path, text, row, found):
    err = error_of(write_text(tmp_path, "ragged.csv", text))
    assert "ragged.csv" in str(err) and err.row == row and found in str(err)
    assert "as in the header" in str(err)


def test_non_numeric_value_names_column_and_row(tmp_path):
    frame = flight_frame(20).astype(object)
    frame.loc[5, "roll"] = "abc"
    err = error_of(write_text(tmp_path, "text.csv", csv_of(frame)))
    assert err.field == "roll" and err.row == 7                  # header is line 1
    assert "text.csv" in str(err) and "row 7" in str(err) and "'abc'" in str(err)
    assert "expected a number" in str(err)


@pytest.mark.parametrize("bad, found", [("nan", "NaN"), ("", "NaN"), ("inf", "inf"),
                                        ("-inf", "inf")])
def test_nan_and_inf_name_column_and_row(tmp_path, bad, found):
    lines = csv_of(flight_frame(20)).splitlines()
    cells = lines[4].split(",")
    cells[2] = bad                                                 # column 'roll'
    lines[4] = ",".join(cells)
    err = error_of(write_text(tmp_path, "nan.csv", "\n".join(lines) + "\n"))
    assert err.field == "roll" and err.row == 5
    assert "finite" in str(err) and found in str(err) and "nan.csv" in str(err)


def test_blank_line_inside_the_table(tmp_path):
    lines = csv_of(flight_frame(10)).splitlines()
    lines.insert(3, "")
    err = error_of(write_text(tmp_path, "blank.csv", "\n".join(lines) + "\n\n\n"))
    assert err.row == 4 and "empty line" in str(err)


@pytest.mark.parametrize("t, row, how", [([0.0, 0.1, 0.1, 0.2], 4, "repeats"),
                                         ([0.0, 0.1, 0.05, 0.2], 4, "goes back")])
def test_time_must_increase(tmp_path, t, row, how):
    frame = pd.DataFrame({"t": t, "roll": [0.0, 1.0, 2.0, 3.0]})
    err = error_of(write_text(tmp_path, "time.csv", csv_of(frame)))
    assert err.field == "t" and err.row == row and how in str(err)
    assert "strictly increasing" in str(err)


def gap_frame() -> pd.DataFrame:
    t = np.r_[np.arange(0, 1, 0.01), np.arange(2.0, 3.0, 0.01)]
    return pd.DataFrame({"t": t, "thrust_1": 1.0 + t})


def test_gap_is_an_error_naming_time_and_row(tmp_path):
    err = error_of(write_text(tmp_path, "gap.csv", csv_of(gap_frame())))
    assert err.field == "t" and err.row == 102
    assert "0.99 s" in str(err) and "2 s" in str(err) and "allow_gaps" in str(err)


def test_gap_allowed_is_flagged(tmp_path):
    rec = load_recording(write_text(tmp_path, "gap.csv", csv_of(gap_frame())), allow_gaps=True)
    assert rec.meta["gaps"] == [[pytest.approx(0.99), pytest.approx(2.0)]]
    assert len(rec.data) == 200


def test_gap_resampled_onto_uniform_grid(tmp_path):
    rec = load_recording(write_text(tmp_path, "gap.csv", csv_of(gap_frame())),
                         resample_hz=50.0)
    steps = np.diff(rec.t)
    assert np.allclose(steps, 0.02) and rec.t[0] == 0.0 and rec.t[-1] <= 2.99 + 1e-9
    # linear data is reproduced exactly by linear interpolation, across the gap too
    assert np.allclose(rec.data["thrust_1"], 1.0 + rec.t)
    assert rec.meta["gaps"] and rec.meta["resample_hz"] == 50.0


def test_angle_in_radians_is_caught_by_its_rate(tmp_path):
    frame = flight_frame()
    frame["roll"] = np.deg2rad(frame["roll"])
    err = error_of(write_text(tmp_path, "rad.csv", csv_of(frame)))
    assert err.field == "roll" and "radians" in str(err) and "57.3" in str(err)
    assert "rad.csv" in str(err) and "degrees" in str(err)


def test_rate_in_rad_per_s_is_caught(tmp_path):
    frame = flight_frame()
    frame["p"] = np.deg2rad(frame["p"])
    err = error_of(write_text(tmp_path, "radps.csv", csv_of(frame)))
    assert err.field == "p" and "rad/s" in str(err) and "deg/s" in str(err)


def test_angle_in_radians_without_rate_column_uses_the_setpoint(tmp_path):
    frame = flight_frame(amplitude_deg=8.0).drop(columns="p")      # 0.14 rad < 0.2
    frame["roll"] = np.deg2rad(frame["roll"])
    err = error_of(write_text(tmp_path, "rad.csv", csv_of(frame)))
    assert err.field == "roll" and "roll_sp" in str(err) and "radians" in str(err)


def test_setpoint_in_radians(tmp_path):
    frame = flight_frame(amplitude_deg=8.0)
    frame["roll_sp"] = np.deg2rad(frame["roll_sp"])
    err = error_of(write_text(tmp_path, "radsp.csv", csv_of(frame)))
    assert err.field == "roll_sp" and "radians" in str(err)


@pytest.mark.parametrize("with_rate", [True, False])
def test_genuine_small_angles_in_degrees_pass(tmp_path, with_rate):
    frame = flight_frame(amplitude_deg=0.15)                   # below 0.2 deg everywhere
    noise = np.random.default_rng(3).normal(0.0, 0.05, len(frame))
    frame["p"] = frame["p"] + noise
    if not with_rate:
        frame = frame.drop(columns="p")
    rec = load_recording(write_text(tmp_path, "small.csv", csv_of(frame)))
    assert rec.data["roll"].abs().max() < 0.2


def test_setpoint_held_at_zero_while_moved_by_hand_passes(tmp_path):
    frame = flight_frame().drop(columns="p")
    frame["roll_sp"] = 1e-7 * np.sin(frame["t"])                # float noise around zero
    assert load_recording(write_text(tmp_path, "hand.csv", csv_of(frame))).has("roll_sp")


def test_angle_check_can_be_switched_off(tmp_path):
    frame = flight_frame()
    frame["roll"] = np.deg2rad(frame["roll"])
    path = write_text(tmp_path, "rad.csv", csv_of(frame))
    assert load_recording(path, check_angle_units=False).has("roll")


def test_negative_thrust_beyond_the_noise(tmp_path):
    frame = flight_frame(50)
    frame.loc[10, "thrust_3"] = -0.5
    err = error_of(write_text(tmp_path, "neg.csv", csv_of(frame)))
    assert err.field == "thrust_3" and err.row == 12 and "-0.5 N" in str(err)
    assert "thrust_noise_n" in str(err)
    assert load_recording(tmp_path / "neg.csv", thrust_noise_n=1.0).has("thrust_3")


def test_thrust_within_the_noise_passes(tmp_path):
    frame = flight_frame(50)
    frame.loc[10, "thrust_3"] = -0.01
    assert load_recording(write_text(tmp_path, "ok.csv", csv_of(frame))).has("thrust_3")


def test_motor_command_outside_0_1(tmp_path):
    frame = flight_frame(50)
    frame.loc[3, "cmd_1"] = 1500.0
    err = error_of(write_text(tmp_path, "pwm.csv", csv_of(frame)))
    assert err.field == "cmd_1" and err.row == 5 and "0..1" in str(err)


def write_with_sidecar(folder: Path, sidecar: str, name: str = "rec") -> Path:
    path = write_text(folder, f"{name}.csv", csv_of(flight_frame(50)))
    write_text(folder, f"{name}.toml", sidecar)
    return path


def test_sidecar_that_does_not_parse_names_the_line(tmp_path):
    path = write_with_sidecar(tmp_path, '[recording]\nsource = "stand"\n\n[fc\nloop = 1\n')
    err = error_of(path)
    assert "rec.toml" in str(err) and "TOML" in str(err) and "line 4" in str(err)


@pytest.mark.parametrize("sidecar, field, words", [
    ('[vehicle]\nlayout = "hexa"\n', "vehicle.layout", ["hexa", "px4_quad_x", "paper"]),
    ('[recording]\nsource = "tape"\n', "recording.source", ["tape", "px4_ulog"]),
    ('[fc]\nfirmware = "inav"\n', "fc.firmware", ["inav", "betaflight"]),
    ('[fc]\nloop_rate_hz = -5\n', "fc.loop_rate_hz", ["positive", "-5"]),
    ('[fc.gains.roll]\nrate_q = 1.0\n', "fc.gains.roll.rate_q", ["rate_q", "rate_p"]),
    ('[fc.gains.roll]\nrate_p = "high"\n', "fc.gains.roll.rate_p", ["number", "high"]),
    ('[fc.gains.tilt]\nrate_p = 1.0\n', "fc.gains.tilt", ["tilt", "roll"]),
    ('[payload]\noffset_m = [0, 0]\n', "payload.offset_m", ["3 numbers"]),
    ('[stand]\ncells = [[1, 2], [3, 9]]\n', "stand.cells", ["4 lists", "1..8"]),
    ('[stand]\ntema_alpha = 2.0\n', "stand.tema_alpha", ["alpha <= 1"]),
    ('[vehicle]\nfile = "missing_vehicle.toml"\n', "vehicle.file", ["not found"]),
])
def test_sidecar_field_errors(tmp_path, sidecar, field, words):
    err = error_of(write_with_sidecar(tmp_path, sidecar))
    assert err.field == field and "rec.toml" in str(err)
    for word in words:
        assert word in str(err)


def test_require_meta_names_the_missing_field(tmp_path):
    rec = load_recording(write_with_sidecar(tmp_path, '[recording]\nsource = "stand"\n'))
    with pytest.raises(InputError) as info:
        rec.require_meta("vehicle.layout", purpose="identification")
    assert info.value.field == "vehicle.layout" and "identification" in str(info.value)
    assert "rec.toml" in str(info.value)
    assert rec.require_meta("recording.source") == "stand"


def test_vehicle_path_resolves_relative_to_the_sidecar(tmp_path):
    (tmp_path / "vehicles").mkdir()
    (tmp_path / "vehicles" / "x.toml").write_text("name = 'x'\n")
    (tmp_path / "runs").mkdir()
    path = write_with_sidecar(tmp_path / "runs", '[vehicle]\nfile = "../vehicles/x.toml"\n')
    assert load_recording(path).vehicle_path() == tmp_path / "vehicles" / "x.toml"


def test_require_lists_missing_and_found_columns():
    rec = Recording(flight_frame(10))
    assert rec.require(["t", "roll"], purpose="fit") is rec
    with pytest.raises(InputError) as info:
        rec.require(["q", "thrust_1", "cmd_2"], purpose="fit")
    text = str(info.value)
    assert "fit" in text and "q [deg/s]" in text and "cmd_2 [1]" in text
    assert "thrust_1 [" not in text and "found: t, roll_sp, roll, p" in text


def test_errors_are_value_errors_and_quadtune_errors(tmp_path):
    err = error_of(tmp_path / "x.csv")
    assert isinstance(err, ValueError) and isinstance(err, QuadtuneError)


# ---- the input is only read ------------------------------------------------------------------

@pytest.mark.parametrize("valid", [True, False])
def test_input_files_are_never_modified(tmp_path, valid):
    frame = flight_frame(100)
    if not valid:
        frame.loc[7, "thrust_2"] = -3.0
    path = write_with_sidecar(tmp_path, '[vehicle]\nlayout = "paper"\n')
    path.write_text(csv_of(frame))
    sidecar = tmp_path / "rec.toml"
    old = 1_500_000_000_000_000_000
    for p in (path, sidecar):
        os.utime(p, ns=(old, old))
    before = {p: (p.read_bytes(), p.stat().st_mtime_ns) for p in (path, sidecar)}
    try:
        rec = load_recording(path, resample_hz=40.0)
        rec.save(tmp_path / "out.csv")
    except InputError:
        assert not valid
    after = {p: (p.read_bytes(), p.stat().st_mtime_ns) for p in (path, sidecar)}
    assert before == after
    assert sorted(p.name for p in tmp_path.iterdir()) == (
        ["out.csv", "out.toml", "rec.csv", "rec.toml"] if valid else ["rec.csv", "rec.toml"])


# ---- segment and resample --------------------------------------------------------------------

def test_segment_keeps_times_and_rejects_empty_windows():
    rec = Recording(flight_frame())
    part = rec.segment(1.0, 2.0)
    assert part.t[0] == pytest.approx(1.0) and part.t[-1] == pytest.approx(2.0)
    assert len(part.data) == 101 and part.meta["segment_s"] == [1.0, 2.0]
    with pytest.raises(InputError, match="no samples"):
        rec.segment(10.0, 11.0)
    with pytest.raises(InputError, match="t0 < t1"):
        rec.segment(2.0, 1.0)


def test_resample_interpolates_linearly_and_wraps_yaw_the_short_way():
    t = np.array([0.0, 0.1, 0.3, 0.4])
    rec = Recording(pd.DataFrame({"t": t, "yaw": [170.0, 179.0, -179.0, -170.0],
                                  "x": [0.0, 1.0, 3.0, 4.0]}))
    out = rec.resample(10.0)
    assert np.allclose(out.t, [0.0, 0.1, 0.2, 0.3, 0.4])
    assert np.allclose(out.data["x"], [0, 1, 2, 3, 4])
    assert out.data["yaw"][2] == pytest.approx(180.0) or out.data["yaw"][2] == pytest.approx(-180.0)
    assert out.dt == pytest.approx(0.1)


def test_replace_meta_merges_tables():
    rec = Recording(flight_frame(5), FULL_META)
    new = replace_meta(rec, recording={"licence": "BSD-3-Clause"})
    assert new.meta["recording"]["licence"] == "BSD-3-Clause"
    assert new.meta["recording"]["source"] == "generated"
    assert rec.meta["recording"]["licence"] == "MIT"


# ---- stand channels --------------------------------------------------------------------------

def test_loads_to_thrust_known_counts():
    counts = {f"load_{k}": [1000.0 * k, 0.0] for k in range(1, 9)}
    frame = pd.DataFrame({"t": [0.0, 0.1], **counts})
    thrust = loads_to_thrust(frame)
    grams = [(1000 + 2000), (3000 + 4000), (5000 + 6000), (7000 + 8000)]
    expected = [g * G_PER_BIT * 9.80665e-3 for g in grams]
    assert list(thrust.columns) == ["thrust_1", "thrust_2", "thrust_3", "thrust_4"]
    assert np.allclose(thrust.iloc[0], expected, rtol=1e-12)
    assert np.allclose(thrust.iloc[1], 0.0)
    # 3000 counts x 0.0579625 g/bit = 173.8875 g on motor 1
    assert thrust.iloc[0, 0] == pytest.approx(173.8875 * GRAMS_FORCE_TO_N)


def test_loads_to_thrust_tare_resolution_and_cells():
    frame = pd.DataFrame({f"load_{k}": [100.0 + k] for k in range(1, 9)})
    tare = [100.0 + k for k in range(1, 9)]
    assert np.allclose(loads_to_thrust(frame, tare=tare), 0.0)
    per_sensor = [0.1] * 4 + [0.2] * 4
    thrust = loads_to_thrust(frame, g_per_bit=per_sensor, tare=[100.0] * 8,
                             cells=((1,), (2, 3), (4, 5), (8, 7)))
    assert np.allclose(thrust.iloc[0], np.array([1 * 0.1, (2 + 3) * 0.1, 4 * 0.1 + 5 * 0.2,
                                                 (8 + 7) * 0.2]) * 9.80665e-3)


def test_loads_to_thrust_needs_its_columns():
    frame = pd.DataFrame({f"load_{k}": [0.0] for k in range(1, 7)})
    with pytest.raises(InputError) as info:
        loads_to_thrust(frame)
    assert "load_7" in str(info.value) and "load_8" in str(info.value)
    with pytest.raises(InputError, match="8"):
        loads_to_thrust(frame, g_per_bit=[1.0, 2.0], cells=((1,), (2,), (3,), (4,)))


def test_with_stand_thrust_uses_the_sidecar():
    frame = pd.DataFrame({"t": [0.0, 0.1], **{f"load_{k}": [10.0, 20.0] for k in range(1, 9)}})
    rec = Recording(frame, {"stand": {"g_per_bit": 1.0, "tare": [10.0] * 8,
                                      "cells": [[1, 2], [3, 4], [5, 6], [7, 8]]}})
    out = with_stand_thrust(rec)
    assert np.allclose(out.data["thrust_4"], [0.0, 20.0 * 9.80665e-3])


def test_tema_of_a_constant_is_the_constant():
    x = np.full(200, 4.2)
    assert np.allclose(tema(x, 0.2), 4.2)


def test_tema_follows_a_ramp_without_steady_lag():
    t = np.arange(600) * 0.01
    ramp = 3.0 * t + 1.0
    for alpha in (0.05, 0.2, 0.7):
        filtered = tema(ramp, alpha)
        assert filtered.shape == ramp.shape
        assert abs(filtered[-1] - ramp[-1]) < 1e-6          # TEMA: zero steady-state lag
    # a single EMA lags a ramp by slope * dt * (1 - alpha) / alpha: TEMA really differs
    ema = ramp.copy()
    for k in range(1, len(ema)):
        ema[k] = ema[k - 1] + 0.2 * (ramp[k] - ema[k - 1])
    assert ramp[-1] - ema[-1] == pytest.approx(3.0 * 0.01 * 0.8 / 0.2, rel=1e-6)


def test_tema_works_along_axis_0_and_alpha_1_is_identity():
    rng = np.random.default_rng(0)
    x = rng.normal(size=(50, 4))
    both = tema(x, 0.3)
    assert both.shape == (50, 4)
    assert np.allclose(both[:, 2], tema(x[:, 2], 0.3))
    assert np.allclose(tema(x, 1.0), x)
    assert tema(np.zeros(0), 0.5).shape == (0,)
    with pytest.raises(InputError, match="alpha"):
        tema(x, 0.0)


def test_tema_first_sample_is_the_input():
    x = np.array([5.0, 0.0, 0.0])
    y = tema(x, 0.5)
    assert y[0] == 5.0
    # hand-computed: E1 = [5, 2.5, 1.25], E2 = [5, 3.75, 2.5], E3 = [5, 4.375, 3.4375]
    assert y[1] == pytest.approx(3 * 2.5 - 3 * 3.75 + 4.375)
    assert y[2] == pytest.approx(3 * 1.25 - 3 * 2.5 + 3.4375)


# ---- property test: anything malformed is an InputError --------------------------------------

_NAMES = sorted(CANONICAL_UNITS) + ["extra", "T", " t", "roll "]
_CELLS = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True, width=32, allow_subnormal=False).map(repr),
    st.integers(-10**6, 10**6).map(str),
    st.sampled_from(["", "nan", "inf", "-inf", "abc", "1e400", "True", "0x10", "1,5", '"2"',
                     " 3 ", "1e-3", "—", "NULL"]),
)


@st.composite
def malformed_tables(draw):
    kind = draw(st.sampled_from(["table", "table", "table", "empty", "bytes"]))
    if kind == "empty":
        return draw(st.sampled_from([b"", b"\n", b"   \n\n", b"t\n", b"t,t\n1,2\n"]))
    if kind == "bytes":
        return draw(st.binary(max_size=200))
    columns = draw(st.lists(st.sampled_from(_NAMES), min_size=1, max_size=6))
    if draw(st.booleans()):
        columns = ["t"] + columns
    n_rows = draw(st.integers(0, 12))
    times = draw(st.lists(st.floats(-5, 5, allow_nan=False, allow_subnormal=False),
                          min_size=n_rows, max_size=n_rows))
    if draw(st.booleans()):
        times = sorted(times)
    rows = []
    for k in range(n_rows):
        cells = [draw(_CELLS) if draw(st.integers(0, 4)) == 0 else repr(draw(
            st.floats(-50, 50, allow_nan=False, allow_subnormal=False))) for _ in columns]
        if columns and columns[0] == "t" and cells:
            cells[0] = repr(times[k])
        if draw(st.integers(0, 10)) == 0:
            cells = cells[:-1] if draw(st.booleans()) else cells + ["9"]
        rows.append(",".join(cells))
    text = ",".join(columns) + "\n" + "\n".join(rows)
    return text.encode("utf-8")


_SIDECARS = st.one_of(
    st.none(), st.just(b""), st.binary(max_size=60),
    st.sampled_from([b'[vehicle]\nlayout = "plus"\n', b'[vehicle]\nlayout = 3\n',
                     b"[fc]\nloop_rate_hz = 'fast'\n", b"[stand]\ntare = [1, 2]\n",
                     b"gaps = 5\n", b"[payload]\nmass_kg = -1\n", b"[[recording]]\n",
                     b'vehicle = "paper"\n', b"[fc]\ngains = 3\n", b"[fc.native]\nx = [1]\n"]),
)


@settings(max_examples=250, deadline=None, derandomize=True,
          suppress_health_check=[HealthCheck.too_slow])
@given(table=malformed_tables(), sidecar=_SIDECARS, suffix=st.sampled_from([".csv", ".CSV"]),
       resample=st.sampled_from([None, 37.0]), gaps=st.booleans())
def test_malformed_input_raises_only_input_error(table, sidecar, suffix, resample, gaps):
    with tempfile.TemporaryDirectory() as folder:
        path = Path(folder) / f"case{suffix}"
        path.write_bytes(table)
        if sidecar is not None:
            path.with_suffix(".toml").write_bytes(sidecar)
        try:
            rec = load_recording(path, resample_hz=resample, allow_gaps=gaps)
        except InputError as err:
            assert str(err)                                    # always says something
            return
        # whatever loads is a valid recording
        t = rec.t
        assert len(t) >= 1 and np.all(np.diff(t) > 0)
        assert all(np.isfinite(rec.data[c].to_numpy(dtype=float)).all() for c in rec.columns)
        assert rec.columns[0] == "t"
        assert math.isfinite(rec.dt) or len(t) == 1
