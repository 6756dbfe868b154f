"""The PX4 and ArduPilot files load in the ground stations that load them, parsed as those tools
parse them (issue 23, item 4), with each parameter's type as the firmware declares it.

- QGroundControl (``src/FactSystem/ParameterManager.cc`` ``readParametersFromStream``, master at
  commit e7680e08; the same rule in ``ParameterEditorController::buildDiffFromFile``): a line
  starting with ``#`` is skipped; any other is split at tabs and loaded only when it has
  exactly 5 fields ``Vehicle-Id Component-Id Name Value Type`` (the vehicle id must be the
  vehicle's), other lines are dropped silently; ``Type`` is the MAVLink ``MAV_PARAM_TYPE``
  (6 INT32, 9 REAL32) and must match the parameter's type on the vehicle.
- MAVProxy (``MAVProxy/modules/lib/mavparm.py`` ``MAVParmDict.load``): a stripped line that is
  empty or starts with ``#`` is skipped; commas become spaces; a line must split into exactly 2
  words ``NAME VALUE`` (else "Invalid line"). Mission Planner reads the same ``NAME,VALUE``.

Declared types, from the firmware's own source: PX4 ``PARAM_DEFINE_FLOAT`` in
``src/modules/mc_rate_control/mc_rate_control_params.c`` (``MC_*RATE_P/I/D/K/FF``,
``MC_*R_INT_LIM``, ``MC_YAW_TQ_CUTOFF`` in its ``module.yaml`` from v1.16),
``mc_att_control_params.c`` (``MC_*_P``), ``src/modules/sensors/vehicle_angular_velocity/
imu_gyro_parameters.c`` (``IMU_DGYRO_CUTOFF``, ``@min 0 @max 1000``), ``THR_MDL_FAC``: all
REAL32. ArduPilot: ``AC_PID``'s ``_kp _ki _kd _kff _kimax _filt_T_hz _filt_E_hz _filt_D_hz``
and ``AC_P``'s ``_kp`` are ``AP_Float`` (``libraries/AC_PID/AC_PID.h``, ``AC_P.h``), as is
``MOT_THST_EXPO`` (``AP_MotorsMulticopter.h`` ``_thrust_curve_expo``). The gyro filters the
model assumed: PX4 ``IMU_GYRO_CUTOFF`` and the static notches ``IMU_GYRO_NF0/1_FRQ/BW``
(``imu_gyro_parameters.c``, ``PARAM_DEFINE_FLOAT``, REAL32; ``@reboot_required true``);
ArduPilot ``INS_GYRO_FILTER`` is ``AP_Int16 _gyro_filter_cutoff`` (``AP_InertialSensor.h``):
a whole number of Hz.
"""

import math

import pytest

from conftest import ROOT
from quadtune.firmware.propose import propose, with_verdict
from quadtune.model import Gains, load_vehicle
from quadtune.firmware.thrust import ThrustCurve

MAV_PARAM_TYPE_INT32, MAV_PARAM_TYPE_REAL32 = 6, 9
VEHICLES = ("paper_x", "racer_5in")

# the types PX4 declares for what px4.params writes (see the module docstring)
PX4_REAL32 = {f"MC_{a}RATE_{t}" for a in ("ROLL", "PITCH", "YAW") for t in ("P", "I", "D", "K", "FF")}
PX4_REAL32 |= {"MC_RR_INT_LIM", "MC_PR_INT_LIM", "MC_YR_INT_LIM", "MC_ROLL_P", "MC_PITCH_P",
               "MC_YAW_P", "IMU_DGYRO_CUTOFF", "MC_YAW_TQ_CUTOFF", "THR_MDL_FAC",
               "IMU_GYRO_CUTOFF", "IMU_GYRO_NF_FREQ", "IMU_GYRO_NF_BW"}
PX4_REAL32 |= {f"IMU_GYRO_NF{i}_{t}" for i in (0, 1) for t in ("FRQ", "BW")}
AP_FLOAT = {f"ATC_RAT_{c}_{t}" for c in ("RLL", "PIT", "YAW")
            for t in ("P", "I", "D", "FF", "IMAX", "FLTT", "FLTE", "FLTD")}
AP_FLOAT |= {"ATC_ANG_RLL_P", "ATC_ANG_PIT_P", "ATC_ANG_YAW_P", "MOT_THST_EXPO"}
AP_INT16 = {"INS_GYRO_FILTER"}


def qgc_load(text: str, vehicle_id: int = 1) -> dict:
    """``{name: (value, type)}`` as QGroundControl's parameter file loader takes them."""
    out = {}
    for line in text.splitlines():
        if line.startswith("#"):
            continue
        fields = line.split("\t")
        if len(fields) != 5:
            continue                       # QGC drops the line without a word
        assert int(fields[0]) == vehicle_id, line
        int(fields[1])
        kind = int(fields[4])
        value = int(fields[3]) if kind == MAV_PARAM_TYPE_INT32 else float(fields[3])
        out[fields[2]] = (value, kind)
    return out


def mavproxy_load(text: str) -> dict:
    """``{name: value}`` as MAVProxy's ``param load`` takes them; an invalid line fails."""
    out = {}
    for line in text.splitlines():
        line = line.strip()
        if not line or line[0] == "#":
            continue
        words = line.replace(",", " ").split()
        assert len(words) == 2, f"MAVProxy: Invalid line: {line}"
        out[words[0]] = float(words[1])
    return out


def _files(name, firmware, curve=None):
    vehicle = load_vehicle(ROOT / "datasets" / "vehicles" / f"{name}.toml")
    file = propose(vehicle, Gains.from_dict(vehicle.fc["gains"]), firmware, thrust_curve=curve)
    return file, with_verdict(file, file.representable)


CURVE = ThrustCurve(output=[0.0, 0.25, 0.5, 0.75, 1.0], thrust=[0.0, 1.2, 3.6, 7.0, 11.5])


@pytest.mark.parametrize("name", VEHICLES)
@pytest.mark.parametrize("curve", [None, CURVE])
def test_px4_params_load_in_qgroundcontrol_with_declared_types(name, curve):
    file, _ = _files(name, "px4@1.16", curve)
    loaded = qgc_load(_flashable_text(file))
    rows = {r.name: r for r in file.parameters}
    assert set(loaded) == set(rows)        # every row loads; none is dropped as malformed
    for pname, (value, kind) in loaded.items():
        assert pname in PX4_REAL32, f"{pname}: no declared type in the test's table"
        assert kind == MAV_PARAM_TYPE_REAL32, (pname, kind)
        assert math.isclose(value, float(rows[pname].written), rel_tol=1e-6, abs_tol=1e-9)
    assert ("THR_MDL_FAC" in loaded) == (curve is not None)
    if "IMU_GYRO_CUTOFF" in loaded:       # read at boot only: the file says to reboot
        assert any(ln.startswith("# reboot after loading") and "IMU_GYRO_CUTOFF" in ln
                   for ln in _flashable_text(file).splitlines())
    # lines QGC would drop silently: none but comments and blanks
    for line in _flashable_text(file).splitlines():
        assert not line or line.startswith("#") or len(line.split("\t")) == 5, line


def _flashable_text(file):
    """The file rendered as a FLASH verdict would write it (a file with problems never is;
    its rows are still rendered by the same code, to test the format)."""
    from quadtune.firmware.base import parse_firmware

    adapter, version = parse_firmware(file.label)
    text, _ = adapter.render(version, file.parameters, list(file.header), flashable=True)
    return text


@pytest.mark.parametrize("name", VEHICLES)
def test_ardupilot_param_loads_in_mavproxy_with_declared_types(name):
    file, _ = _files(name, "ardupilot@4.5", CURVE)
    text = _flashable_text(file)
    loaded = mavproxy_load(text)
    rows = {r.name: r for r in file.parameters}
    assert set(loaded) == set(rows)
    for pname, value in loaded.items():
        assert pname in AP_FLOAT | AP_INT16, f"{pname}: no declared type in the test's table"
        if pname in AP_INT16:              # AP_Int16: a whole number in its range
            assert value == int(value) and -2 ** 15 <= value < 2 ** 15, (pname, value)
        assert math.isclose(value, float(rows[pname].written), rel_tol=1e-6, abs_tol=1e-9)
    # Mission Planner's NAME,VALUE: two fields per setting line
    for line in text.splitlines():
        if line and not line.startswith("#"):
            assert len(line.split(",")) == 2, line


@pytest.mark.parametrize("firmware, load", [("px4@1.16", qgc_load),
                                            ("ardupilot@4.5", mavproxy_load)])
def test_do_not_flash_files_load_nothing_in_the_ground_station(firmware, load):
    file, _ = _files("paper_x", firmware)
    assert load(with_verdict(file, False, ["test"]).text) == {}


def test_the_qgc_parser_refuses_a_wrong_type_column():
    """The parser is the test's instrument: a REAL32 parameter written as INT32 is caught."""
    text = "1\t1\tMC_ROLLRATE_P\t0.15\t6\n"
    with pytest.raises(ValueError):
        qgc_load(text)
    assert qgc_load("1\t1\tMC_ROLLRATE_P 0.15 9\n") == {}    # spaces: QGC drops the line
