"""PX4, Betaflight and ArduPilot parameter files through the library's firmware verbs
(``qt.write_formats``, ``qt.read_params``, :mod:`quadtune.firmware.propose`): written, read back,
converted (each firmware with its own normalisation)."""

import math

import pytest

from quadtune.model import AXES, Gains
from quadtune.firmware.betaflight import ADAPTER as BETAFLIGHT, BF_SCALES, YAW_I_FACTOR
from quadtune.firmware.propose import normalisation, read_params, write_formats


@pytest.fixture
def gains(paper_vehicle):
    g = Gains.from_dict(paper_vehicle.fc["gains"])
    return g.replace_axis("roll", rate_p=0.83, rate_i=1.37, rate_d=0.0213, rate_ff=0.05)


def _close(a: Gains, b: Gains, rel, fields=("angle_p", "rate_p", "rate_i", "rate_d")):
    for axis in AXES:
        for name in fields:
            x, y = getattr(getattr(a, axis), name), getattr(getattr(b, axis), name)
            assert y == pytest.approx(x, rel=rel, abs=1e-12), (axis, name, x, y)


def _tau(vehicle, firmware):
    return normalisation(vehicle, firmware).torque_per_command


def _gains_of(firmware, values, vehicle, fallback=None):
    from quadtune.firmware.base import parse_firmware

    adapter, version = parse_firmware(firmware)
    return adapter.gains_from(values, adapter.normalisation(vehicle, version), version,
                              fallback=fallback)


def test_effectiveness_from_geometry(paper_vehicle):
    """ArduPilot moves the most-driven motor by half its range per unit command, Betaflight's
    PID sum of 1000 by all of it: the paper's 8 N motors at the 0.2265 m arm."""
    half = _tau(paper_vehicle, "ardupilot@4.5")
    full = _tau(paper_vehicle, "betaflight@4.5")
    lever = 0.2265 * math.sqrt(0.5)
    # a unit roll command moves all four motors by +-half the 8 N range: 4 x lever x 4 N
    assert half["roll"] == pytest.approx(4 * lever * 4.0)
    assert full["pitch"] == pytest.approx(2 * half["pitch"])
    assert half["yaw"] == pytest.approx(4 * 0.016 * 4.0)


def test_px4_round_trip(tmp_path, gains, paper_vehicle):
    paths = write_formats(gains, paper_vehicle, tmp_path)
    params = read_params(paths["px4"], "px4")
    assert params["MC_ROLLRATE_K"] == 1.0
    assert (tmp_path / "px4_param_set.txt").is_file()
    back = _gains_of("px4@1.16", params, paper_vehicle)
    _close(gains, back, rel=1e-5)  # 6 significant digits in the file
    assert back.roll.rate_ff == pytest.approx(0.05, rel=1e-5)


def test_ardupilot_round_trip(tmp_path, gains, paper_vehicle):
    paths = write_formats(gains, paper_vehicle, tmp_path)
    back = _gains_of("ardupilot@4.5", read_params(paths["ardupilot"], "ardupilot"), paper_vehicle)
    _close(gains, back, rel=1e-5)


def test_betaflight_round_trip_within_integer_rounding(tmp_path, gains, paper_vehicle):
    paths = write_formats(gains, paper_vehicle, tmp_path)
    text = paths["betaflight"].read_text()
    assert "set p_roll = " in text
    assert "rate_ff not converted" in text and "DO NOT FLASH" in text
    values = read_params(paths["betaflight"], "betaflight")
    assert all(float(v).is_integer() for v in values.values())
    tau = _tau(paper_vehicle, "betaflight@4.5")
    back = _gains_of("betaflight@4.5", values, paper_vehicle, fallback=gains)
    for axis in AXES:
        per_unit = tau[axis] * 180 / math.pi / 1000
        for name, key in (("rate_p", "p"), ("rate_i", "i"), ("rate_d", "d")):
            step = BF_SCALES[key] * per_unit  # one integer step in physical units
            step *= YAW_I_FACTOR if (axis, key) == ("yaw", "i") else 1.0  # pid_init.c
            assert abs(getattr(getattr(back, axis), name)
                       - getattr(getattr(gains, axis), name)) <= step / 2 + 1e-12
    assert back.roll.angle_p == pytest.approx(gains.roll.angle_p, abs=0.05)


def test_betaflight_known_scaling():
    """P = 35 (btfl_002 roll) is 35 x 0.032029 PID-sum units per deg/s of error (pid.h)."""
    from quadtune.firmware.base import Normalisation
    import numpy as np

    unit = Normalisation(torque_per_command={"roll": 1.0, "pitch": 1.0, "yaw": 1.0},
                         motor_mix=np.zeros((0, 3)), thrust_slope=1.0, command="", source="")
    g = BETAFLIGHT.gains_from({"p_roll": 35, "i_roll": 75, "d_roll": 35, "p_pitch": 39,
                               "i_pitch": 80, "d_pitch": 40, "p_yaw": 40, "i_yaw": 60,
                               "d_yaw": 0, "angle_level_strength": 50}, unit, "4.2")
    assert g.roll.rate_p == pytest.approx(35 * 0.032029 * 180 / math.pi / 1000)
    assert g.yaw.rate_i == pytest.approx(60 * 0.244381 * 2.5 * 180 / math.pi / 1000)
    assert g.pitch.angle_p == pytest.approx(5.0)


def test_bad_parameter_file(tmp_path):
    from quadtune.model import InputError

    path = tmp_path / "x.param"
    path.write_text("ATC_RAT_RLL_P 0.1\n")      # MAVProxy's separator is accepted
    assert read_params(path, "ardupilot") == {"ATC_RAT_RLL_P": 0.1}
    path.write_text("ATC_RAT_RLL_P\n")
    with pytest.raises(InputError, match="NAME,VALUE"):
        read_params(path, "ardupilot")


def test_px4_effectiveness_is_the_allocator_not_half_range(paper_vehicle):
    """PX4's normalised mix moves each motor 0.7071 of its range per unit roll or pitch torque
    and 1 per unit yaw on a quad X: sqrt(2) above ArduPilot's half range on roll, 2x on yaw."""
    half = _tau(paper_vehicle, "ardupilot@4.5")
    px4 = _tau(paper_vehicle, "px4@1.16")
    assert px4["roll"] == pytest.approx(math.sqrt(2) * half["roll"])
    assert px4["yaw"] == pytest.approx(2 * half["yaw"])
