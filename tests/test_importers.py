"""Importers on the real logs in shared/data (skipped when that folder is absent).

Logs are only read from shared/data (it may be read-only); everything written goes to tmp_path.
"""

from __future__ import annotations

import importlib
import os
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from quadtune.model.errors import InputError
from quadtune.data.importers import (BlackboxImport, MotorCurveTable, detect_kind, import_log,
                             read_blackbox, read_rcbench, read_ulog, thrust_curve_fit)
from quadtune.data.importers.px4 import quaternion_to_euler_deg
from quadtune.data.recording import load_recording

SHARED_DATA = Path(os.environ.get("QUADTUNE_SHARED_DATA",
                                  Path(__file__).resolve().parents[2] / "shared" / "data"))
PTERM_SCALE = 0.032029       # Betaflight 4.x: P term = PTERM_SCALE * P * rate error [deg/s]


def shared(*parts: str) -> Path:
    """A file in shared/data, or skip the test when it is not there."""
    path = SHARED_DATA.joinpath(*parts)
    if not path.is_file():
        pytest.skip(f"shared data not available: {path}")
    return path


def needs_orangebox():
    try:
        importlib.import_module("orangebox")
    except ImportError:
        pytest.skip("orangebox is needed for Betaflight blackbox logs (optional dependency)")


@pytest.fixture(scope="module")
def btfl_002():
    needs_orangebox()
    return read_blackbox(shared("betaflight_blackbox", "btfl_002.bbl"))


@pytest.fixture(scope="module")
def btfl_all():
    needs_orangebox()
    return read_blackbox(shared("betaflight_blackbox", "btfl_all.bbl"))


# ---- PX4 ULog --------------------------------------------------------------------------------

def test_px4_sample_gains_angles_and_old_topics():
    rec = read_ulog(shared("px4_ulog", "sample.ulg"))
    native = rec.meta["fc"]["native"]
    assert native["MC_ROLLRATE_P"] == 0.14 and native["MC_ROLL_P"] == 6.5
    assert native["MC_ROLLRATE_I"] == 0.1 and native["MC_ROLLRATE_D"] == 0.004
    assert native["MC_PITCHRATE_P"] == 0.14 and native["MC_PITCH_P"] == 6.0
    assert rec.meta["fc"]["firmware"] == "px4" and rec.layout == "px4_quad_x"
    assert "loop_rate_hz" not in rec.meta["fc"]              # no IMU_GYRO_RATEMAX in old logs
    # old log: no vehicle_angular_velocity / actuator_motors, rates from vehicle_attitude
    missing = rec.meta["recording"]["missing_topics"]
    assert "vehicle_angular_velocity" in missing and "actuator_motors" in missing
    assert rec.meta["recording"]["topics"]["rates"] == "vehicle_attitude.rollspeed"
    # moved by hand +-22 deg in roll: the angles are degrees, not radians
    assert 18.0 < rec.data["roll"].abs().max() < 30.0
    assert np.allclose(np.diff(rec.t), rec.dt) and rec.t[0] == 0.0
    assert rec.duration == pytest.approx(69.0, abs=1.5)
    # never armed: every motor command at zero
    assert rec.data[["cmd_1", "cmd_2", "cmd_3", "cmd_4"]].abs().max().max() == 0.0


def test_px4_sitl_log_motors_follow_arming():
    rec = read_ulog(shared("px4_ulog", "sample_px4_events.ulg"), rate_hz=50.0)
    fc = rec.meta["fc"]
    assert fc["native"]["MC_ROLLRATE_P"] == 0.15 and fc["native"]["MC_ROLLRATE_K"] == 1.05
    assert fc["loop_rate_hz"] == 800.0 and fc["native"]["IMU_DGYRO_CUTOFF"] == 30.0
    assert rec.dt == pytest.approx(0.02)
    assert rec.meta["recording"]["topics"]["motors"] == "actuator_motors.control"
    cmd = rec.data[["cmd_1", "cmd_2", "cmd_3", "cmd_4"]].mean(axis=1).to_numpy()
    t_log = rec.t + (rec.meta["recording"]["log_t0_us"] - 1710773350346000) / 1e6
    armed = (t_log > 17.0) & (t_log < 28.0)                   # armed 14.9..29.7 s, hovering
    before = t_log < 14.0
    print(f"SITL hover command {cmd[armed].mean():.3f}, before arming {cmd[before].max():.3f}")
    assert cmd[armed].mean() > 0.3 and cmd[before].max() < 0.05
    # hovering: attitude stays level
    assert rec.data.loc[armed, ["roll", "pitch"]].abs().max().max() < 5.0


def test_px4_log_without_optional_topics_loads_what_exists(tmp_path):
    pyulog = pytest.importorskip("pyulog")
    source = shared("px4_ulog", "sample.ulg")
    only_attitude = tmp_path / "attitude_only.ulg"
    pyulog.ULog(str(source), ["vehicle_attitude"]).write_ulog(str(only_attitude))
    rec = read_ulog(only_attitude)
    assert set(rec.columns) == {"t", "roll", "pitch", "yaw", "p", "q", "r"}
    assert {"vehicle_attitude_setpoint", "vehicle_rates_setpoint", "actuator_outputs"} <= set(
        rec.meta["recording"]["missing_topics"])


def test_px4_log_without_attitude_is_an_error(tmp_path):
    pyulog = pytest.importorskip("pyulog")
    source = shared("px4_ulog", "sample_appended_multiple.ulg")
    no_attitude = tmp_path / "no_attitude.ulg"
    pyulog.ULog(str(source), ["sensor_combined"]).write_ulog(str(no_attitude))
    with pytest.raises(InputError) as info:
        read_ulog(no_attitude)
    assert "no_attitude.ulg" in str(info.value) and "vehicle_attitude" in str(info.value)
    assert "sensor_combined" in str(info.value)                  # lists what was found


def test_truncated_ulog_loads_as_far_as_it_goes(tmp_path):
    cut = tmp_path / "cut.ulg"
    cut.write_bytes(shared("px4_ulog", "sample.ulg").read_bytes()[:1_000_000])
    rec = read_ulog(cut)
    assert 5.0 < rec.duration < 60.0 and rec.meta["fc"]["native"]["MC_ROLL_P"] == 6.5


def test_not_a_ulog(tmp_path):
    fake = tmp_path / "fake.ulg"
    fake.write_bytes(b"not a log at all")
    with pytest.raises(InputError, match="not a ULog"):
        read_ulog(fake)
    with pytest.raises(InputError, match="extension says a ULog"):
        detect_kind(fake)


def test_quaternion_to_euler_matches_known_rotations():
    half = np.deg2rad(30.0) / 2
    q = np.array([[1, 0, 0, 0],
                  [np.cos(half), np.sin(half), 0, 0],                # roll 30
                  [np.cos(half), 0, np.sin(half), 0],                # pitch 30 (nose up)
                  [np.cos(half), 0, 0, np.sin(half)]])               # yaw 30 (nose right)
    assert np.allclose(quaternion_to_euler_deg(q),
                       [[0, 0, 0], [30, 0, 0], [0, 30, 0], [0, 0, 30]])


def test_import_px4_writes_loadable_files(tmp_path):
    source = shared("px4_ulog", "f450_robologs.ulg")
    before = (source.read_bytes(), source.stat().st_mtime_ns)
    [path] = import_log(source, tmp_path / "out")
    assert path == tmp_path / "out" / "f450_robologs.csv"
    rec = load_recording(path)
    assert rec.meta["fc"]["native"]["MC_ROLLRATE_P"] == 0.15
    assert rec.meta["recording"]["motor_pwm_range_us"][0] == [1230.0, 1950.0]  # PWM_MAIN_MIN/MAX
    assert 0.0 <= rec.data["cmd_1"].min() and rec.data["cmd_1"].max() <= 1.0
    assert (source.read_bytes(), source.stat().st_mtime_ns) == before
    with pytest.raises(InputError, match="exists"):
        import_log(source, tmp_path / "out")
    assert import_log(source, tmp_path / "out", overwrite=True) == [path]


# ---- Betaflight blackbox ---------------------------------------------------------------------

@pytest.mark.slow
def test_btfl_002_gains_rates_and_time(btfl_002):
    assert isinstance(btfl_002, BlackboxImport) and len(btfl_002) == 1 and not btfl_002.skipped
    rec = btfl_002[0]
    native = rec.meta["fc"]["native"]
    assert [native[f"{t}_roll"] for t in "pid"] == [35, 75, 35]
    assert [native[f"{t}_pitch"] for t in "pid"] == [39, 80, 40]
    assert [native[f"{t}_yaw"] for t in "pid"] == [40, 60, 0]
    assert native["f_roll"] == 140 and native["dterm_lowpass_hz"] == 100
    assert rec.meta["fc"]["firmware"] == "betaflight" and rec.layout == "betaflight_quad_x"
    assert rec.meta["fc"]["loop_rate_hz"] == 8000.0                 # looptime 125 us, denom 1
    assert rec.meta["recording"]["log_rate_hz"] == pytest.approx(500.0)
    t = rec.t
    assert t[0] == 0.0 and np.all(np.diff(t) > 0) and rec.dt == pytest.approx(0.002, rel=0.01)
    assert 120.0 < rec.duration < 152.0
    cmd = rec.data[["cmd_1", "cmd_2", "cmd_3", "cmd_4"]].to_numpy()
    assert cmd.min() >= 0.0 and cmd.max() <= 1.0 and cmd.max() > 0.5
    # flips and rolls: roll rate reaches hundreds of deg/s
    assert rec.data["p"].abs().max() > 400.0


def test_btfl_002_p_term_matches_gain_times_rate_error(btfl_002):
    """The decoded P term is P * 0.032029 * (setpoint - gyro): values, units and signs agree."""
    rec = btfl_002[0]
    native = rec.meta["fc"]["native"]
    for axis, (rate, setpoint) in {"roll": ("p", "p_sp"), "pitch": ("q", "q_sp"),
                                   "yaw": ("r", "r_sp")}.items():
        error = (rec.data[setpoint] - rec.data[rate]).to_numpy()
        term = rec.data[f"term_p_{axis}"].to_numpy()
        big = np.abs(error) > 20.0
        gain = np.dot(term[big], error[big]) / np.dot(error[big], error[big])
        expected = PTERM_SCALE * native[f"p_{axis}"]
        print(f"{axis}: P term / rate error = {gain:.4f}, P x {PTERM_SCALE} = {expected:.4f}")
        assert gain == pytest.approx(expected, rel=0.03)


def test_log00037_gains():
    needs_orangebox()
    result = read_blackbox(shared("betaflight_blackbox", "LOG00037.BFL"))
    assert len(result) == 1
    native = result[0].meta["fc"]["native"]
    assert [native[f"{t}_roll"] for t in "pid"] == [77, 119, 83]
    assert [native[f"{t}_pitch"] for t in "pid"] == [84, 126, 90]
    assert [native[f"f_{a}"] for a in ("roll", "pitch", "yaw")] == [139, 147, 139]
    assert result[0].meta["recording"]["log_rate_hz"] == pytest.approx(1000.0)
    assert result[0].duration == pytest.approx(17.0, abs=0.2)


@pytest.mark.slow
def test_btfl_all_loads_good_sessions_and_reports_the_damaged(btfl_all):
    print(btfl_all.report())
    assert btfl_all.session_count == 44
    assert len(btfl_all) + len(btfl_all.skipped) == 44
    assert len(btfl_all) >= 5 and len(btfl_all.skipped) >= 30
    decoded = {rec.meta["recording"]["session"] for rec in btfl_all}
    skipped = {s.index for s in btfl_all.skipped}
    assert decoded.isdisjoint(skipped) and decoded | skipped == set(range(1, 45))
    assert all(s.reason for s in btfl_all.skipped)
    for rec in btfl_all:
        assert len(rec.data) >= 50 and np.all(np.diff(rec.t) > 0)
        assert rec.meta["fc"]["native"]["p_roll"] == 35
        assert rec.meta["recording"]["skipped_sessions"] == sorted(skipped)
    longest = max(btfl_all, key=lambda r: r.duration)
    assert longest.duration > 100.0


def test_blackbox_artefacts_are_dropped_and_counted(btfl_002):
    info = btfl_002[0].meta["recording"]
    # orangebox decodes 14 frames with desynchronised time (and negative motors) at the start
    assert info["frames_decoded"] - info["frames_kept"] == info["frames_irregular_time"] > 0
    assert info["frames_negative_motor"] == 0                       # none left after that


def test_unsigned_wraps_read_back_as_the_value(btfl_002, monkeypatch):
    """Betaflight logs ``rcCommand[3]`` and the motors unsigned against a predictor; a value
    below it is written as its 32-bit wrap, which orangebox decodes as 2**32 + value (as on
    3.1.5 logs at low stick). Here the wrap is put on the real btfl_002 frames the way the
    firmware's encoding gives it (every motor value below a predictor of 600), and the import
    must equal the plain one."""
    import orangebox

    from quadtune.data.importers import betaflight

    predictor, seen = 600, {"wrapped": 0}

    class Frame:
        def __init__(self, data):
            self.data = data

    class WrappingParser:
        def __init__(self, inner):
            self._inner = inner
            self._motors = [k for k, n in enumerate(inner.field_names) if n.startswith("motor[")]

        def __getattr__(self, name):
            return getattr(self._inner, name)

        def frames(self):
            for frame in self._inner.frames():
                data = list(frame.data)
                for k in self._motors:
                    if data[k] is not None and 0 <= data[k] < predictor:
                        data[k] += 2 ** 32
                        seen["wrapped"] += 1
                yield Frame(data)

    class Loader:
        @staticmethod
        def load(path, *args):
            return WrappingParser(orangebox.Parser.load(path, *args))

    monkeypatch.setattr(betaflight, "_orangebox_parser", lambda: Loader)
    wrapped = read_blackbox(shared("betaflight_blackbox", "btfl_002.bbl"))
    plain, got = btfl_002.recordings[0], wrapped.recordings[0]
    assert seen["wrapped"] > 1000
    assert got.meta["recording"]["values_unsigned_wrap"] == seen["wrapped"]
    assert plain.meta["recording"]["values_unsigned_wrap"] == 0
    pd.testing.assert_frame_equal(got.data, plain.data)
    assert got.data[[f"cmd_{k}" for k in range(1, 5)]].to_numpy().max() < 1.0   # not full throttle


@pytest.mark.slow
def test_import_blackbox_writes_one_file_per_session(tmp_path, caplog):
    needs_orangebox()
    source = shared("betaflight_blackbox", "btfl_all.bbl")
    paths = import_log(source, tmp_path)
    assert [p.name for p in paths] == [f"btfl_all_s{k:02d}.csv" for k in (1, 4, 12, 16, 28, 33,
                                                                          35)]
    assert "37 of 44 session(s) skipped" in caplog.text
    small = load_recording(paths[0])
    assert small.meta["recording"]["session"] == 1 and small.layout == "betaflight_quad_x"


def test_truncated_blackbox_keeps_what_decodes(tmp_path):
    needs_orangebox()
    cut = tmp_path / "cut.bbl"
    cut.write_bytes(shared("betaflight_blackbox", "btfl_002.bbl").read_bytes()[:600_000])
    [rec] = read_blackbox(cut)
    assert "decoding stopped" in rec.meta["recording"]["truncated"]
    assert 30.0 < rec.duration < 60.0 and rec.meta["fc"]["native"]["p_roll"] == 35


def test_blackbox_without_any_frames_is_reported_and_import_fails(tmp_path):
    needs_orangebox()
    data = shared("betaflight_blackbox", "btfl_all.bbl").read_bytes()
    magic = b"H Product:Blackbox flight data recorder"
    second = data.find(magic, 1)
    empty = tmp_path / "empty.bbl"                 # session 2 of btfl_all: header, then disarm
    empty.write_bytes(data[second:data.find(magic, second + 1)])
    result = read_blackbox(empty)
    assert len(result) == 0 and [s.index for s in result.skipped] == [1]
    with pytest.raises(InputError, match="no session decodes"):
        import_log(empty, tmp_path / "out")


def test_not_a_blackbox(tmp_path):
    needs_orangebox()
    fake = tmp_path / "fake.bbl"
    fake.write_bytes(b"H Product:Something else\n")
    with pytest.raises(InputError, match="not a blackbox"):
        read_blackbox(fake)


# ---- RCbenchmark stand -----------------------------------------------------------------------

STAND_2020 = ["StepsTest_2020-05-23_154840.csv", "StepsTest_2020-06-16_213055.csv",
              "StepsTest_2020-06-16_214944.csv", "StepsTest_2020-06-16_220513.csv"]


def test_rcbench_units_are_si():
    source = shared("thrust_stand_single_motor", "StepsTest_2020-06-16_220513.csv")
    table = read_rcbench(source)
    raw = pd.read_csv(source, encoding="utf-8-sig")
    assert isinstance(table, MotorCurveTable)
    assert np.allclose(table.data["thrust"], raw["Thrust (gf)"] * 9.80665e-3)
    assert np.allclose(table.data["torque"], raw["Torque (N·m)"])
    assert np.allclose(table.data["cmd"], (raw["ESC signal (µs)"] - 1000.0) / 1000.0)
    assert table.data["thrust"].max() == pytest.approx(146.047 * 9.80665e-3, rel=1e-4)


@pytest.mark.parametrize("name", STAND_2020)
def test_rcbench_thrust_curve_is_physical(name):
    fit = thrust_curve_fit(read_rcbench(shared("thrust_stand_single_motor", name)))
    print(f"{name}: T = {fit.coefficients[0]:.3f} + {fit.coefficients[1]:.3f} u + "
          f"{fit.coefficients[2]:.3f} u^2 N, k = {fit.k_thrust_n:.3f} N, "
          f"C_M = {fit.c_m_m:.4f} m (+-{fit.c_m_spread:.4f}), c_t = {fit.c_t:.3g} N s^2, "
          f"c_q = {fit.c_q:.3g} N m s^2, rmse {fit.rmse_n:.3f} N")
    assert fit.monotonic and fit.n_points >= 15
    assert fit.rmse_n < 0.05 * fit.thrust_max_n
    table = read_rcbench(shared("thrust_stand_single_motor", name))
    used = table.data["thrust"] > 0.03 * table.data["thrust"].max()
    rank = table.data.loc[used, ["cmd", "thrust"]].rank().corr().iloc[0, 1]
    assert rank > 0.95                                              # thrust rises with command
    assert fit.torque_resolved and 0.005 < fit.c_m_m < 0.05
    # C_M = c_q / c_t: the rpm-based and the direct estimates agree
    assert fit.c_q / fit.c_t == pytest.approx(fit.c_m_m, rel=0.15)


def test_rcbench_torque_in_the_noise_is_flagged():
    fit = thrust_curve_fit(read_rcbench(shared("thrust_stand_single_motor",
                                               "StepsTest20230615_2023-06-15_174003.csv")))
    print(f"2023 ramp: C_M = {fit.c_m_m:.5f} m, torque resolved: {fit.torque_resolved}")
    assert not fit.torque_resolved and fit.c_t is None             # RPM not logged (all 0)


def test_rcbench_unknown_unit_and_missing_columns(tmp_path):
    bad_unit = tmp_path / "unit.csv"
    bad_unit.write_text("Time (s),ESC signal (µs),Thrust (stone)\n0,1000,1\n1,1500,2\n")
    with pytest.raises(InputError) as info:
        read_rcbench(bad_unit)
    assert info.value.field == "Thrust (stone)" and "stone" in str(info.value)
    no_thrust = tmp_path / "nothrust.csv"
    no_thrust.write_text("Time (s),ESC signal (µs)\n0,1000\n")
    with pytest.raises(InputError, match="Thrust"):
        read_rcbench(no_thrust)
    text = tmp_path / "text.csv"
    text.write_text("ESC signal (µs),Thrust (N)\n1000,0\n1500,x\n")
    with pytest.raises(InputError) as info:
        read_rcbench(text)
    assert info.value.row == 3 and "'x'" in str(info.value)


def test_import_rcbench_writes_a_motor_curve_table(tmp_path):
    source = shared("thrust_stand_single_motor", "StepsTest_2020-06-16_220513.csv")
    assert detect_kind(source) == "rcbench"
    [path] = import_log(source, tmp_path)
    back = read_rcbench(path)
    original = read_rcbench(source)
    pd.testing.assert_frame_equal(back.data, original.data, check_exact=False, rtol=1e-14)
    assert back.meta["recording"]["source"] == "rcbenchmark"
    assert 0.005 < back.meta["motor_curve"]["c_m_m"] < 0.05
    with pytest.raises(InputError, match="motor-curve table"):
        load_recording(path)                                      # not a time series


def test_detect_kind_rejects_other_files(tmp_path):
    other = tmp_path / "notes.csv"
    other.write_text("a,b\n1,2\n")
    with pytest.raises(InputError, match="unknown log kind"):
        detect_kind(other)
    with pytest.raises(InputError, match="unknown log kind"):
        import_log(other, tmp_path, kind="ardupilot")


# ---- the converted logs shipped in datasets/real ---------------------------------------------

REAL = Path(__file__).resolve().parents[1] / "datasets" / "real"
PERMISSIVE = ("BSD-3-Clause", "MIT OR Apache-2.0", "MPL-2.0")


@pytest.mark.parametrize("folder", sorted(p.name for p in REAL.iterdir() if p.is_dir())
                         if REAL.is_dir() else [])
def test_shipped_real_recordings_load_with_licence_and_origin(folder):
    [table] = sorted((REAL / folder).glob("*.csv"))
    rec = load_recording(table)
    info = rec.meta["recording"]
    assert info["licence"] in PERMISSIVE and info["origin"]
    assert (REAL / folder / "ORIGIN.md").is_file()
    assert list((REAL / folder).glob("LICENSE*")), "licence text beside the data"
    assert "GPL" not in info["licence"]
    assert rec.layout in ("px4_quad_x", "betaflight_quad_x") and rec.meta["fc"]["native"]
    assert table.stat().st_size < 1_000_000


def test_shipped_real_recordings_stay_small():
    if not REAL.is_dir():
        pytest.skip("no datasets/real")
    total = sum(p.stat().st_size for p in REAL.rglob("*") if p.is_file())
    assert total < 3_000_000
