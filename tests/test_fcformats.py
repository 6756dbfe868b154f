"""PX4, Betaflight and ArduPilot parameter files through the deprecated formats wrappers:
written, read back, converted (each firmware with its own normalisation)."""

import math

import numpy as np
import pytest

from quadtune.model import AXES, Gains
from quadtune.firmware import formats as f


@pytest.fixture
def gains(paper_vehicle):
    g = Gains.from_dict(paper_vehicle.fc["gains"])
    return g.replace_axis("roll", rate_p=0.83, rate_i=1.37, rate_d=0.0213, rate_ff=0.05)


def _close(a: Gains, b: Gains, rel, fields=("angle_p", "rate_p", "rate_i", "rate_d")):
    for axis in AXES:
        for name in fields:
            x, y = getattr(getattr(a, axis), name), getattr(getattr(b, axis), name)
            assert y == pytest.approx(x, rel=rel, abs=1e-12), (axis, name, x, y)


def test_effectiveness_from_geometry(paper_vehicle):
    half = f.actuator_effectiveness(paper_vehicle, half_range=True)
    full = f.actuator_effectiveness(paper_vehicle, half_range=False)
    lever = 0.2265 * math.sqrt(0.5)
    # a unit roll command moves all four motors by +-half the 8 N range: 4 x lever x 4 N
    assert half["roll"] == pytest.approx(4 * lever * 4.0)
    assert full["pitch"] == pytest.approx(2 * half["pitch"])
    assert half["yaw"] == pytest.approx(4 * 0.016 * 4.0)


def test_px4_round_trip(tmp_path, gains, paper_vehicle):
    paths = f.write_formats(gains, paper_vehicle, tmp_path)
    params = f.read_px4_params(paths["px4"])
    assert params["MC_ROLLRATE_K"] == 1.0
    assert (tmp_path / "px4_param_set.txt").is_file()
    back = f.from_px4(params, f.actuator_effectiveness(paper_vehicle, firmware="px4@1.16"))
    _close(gains, back, rel=1e-5)  # 6 significant digits in the file
    assert back.roll.rate_ff == pytest.approx(0.05, rel=1e-5)


def test_ardupilot_round_trip(tmp_path, gains, paper_vehicle):
    paths = f.write_formats(gains, paper_vehicle, tmp_path)
    params = f.read_ardupilot_params(paths["ardupilot"])
    back = f.from_ardupilot(params, f.actuator_effectiveness(paper_vehicle, firmware="ardupilot"))
    _close(gains, back, rel=1e-5)


def test_betaflight_round_trip_within_integer_rounding(tmp_path, gains, paper_vehicle):
    paths = f.write_formats(gains, paper_vehicle, tmp_path)
    text = paths["betaflight"].read_text()
    assert "set p_roll = " in text and text.rstrip().endswith("save")
    assert "rate_ff not converted" in text and "DO NOT FLASH" in text
    values = f.read_betaflight_cli(paths["betaflight"])
    assert all(float(v).is_integer() for v in values.values())
    tau = f.actuator_effectiveness(paper_vehicle, False)
    back = f.from_betaflight(values, tau, yaw_angle_p=gains.yaw.angle_p)
    for axis in AXES:
        per_unit = tau[axis] * 180 / math.pi / 1000
        for name, key in (("rate_p", "p"), ("rate_i", "i"), ("rate_d", "d")):
            step = f.BF_SCALE[key] * per_unit  # one integer step in physical units
            step *= 2.5 if (axis, key) == ("yaw", "i") else 1.0  # pid_init.c: yaw Ki x 2.5
            assert abs(getattr(getattr(back, axis), name) - getattr(getattr(gains, axis), name)) <= step / 2 + 1e-12
    assert back.roll.angle_p == pytest.approx(gains.roll.angle_p, abs=0.05)


def test_betaflight_known_scaling():
    """P = 35 (btfl_002 roll) is 35 x 0.032029 PID-sum units per deg/s of error."""
    tau = {"roll": 1.0, "pitch": 1.0, "yaw": 1.0}
    g = f.from_betaflight({"p_roll": 35, "i_roll": 75, "d_roll": 35, "p_pitch": 39, "i_pitch": 80,
                           "d_pitch": 40, "p_yaw": 40, "i_yaw": 60, "d_yaw": 0, "p_level": 50}, tau)
    assert g.roll.rate_p == pytest.approx(35 * 0.032029 * 180 / math.pi / 1000)
    assert g.pitch.angle_p == pytest.approx(5.0)
    again = f.to_betaflight(g, tau)
    assert (again["p_roll"], again["i_roll"], again["d_roll"]) == (35, 75, 35)


def test_bad_parameter_file(tmp_path):
    from quadtune.model import InputError

    path = tmp_path / "x.param"
    path.write_text("ATC_RAT_RLL_P 0.1\n")      # MAVProxy's separator is accepted
    assert f.read_ardupilot_params(path) == {"ATC_RAT_RLL_P": 0.1}
    path.write_text("ATC_RAT_RLL_P\n")
    with pytest.raises(InputError, match="NAME,VALUE"):
        f.read_ardupilot_params(path)


def test_px4_effectiveness_is_the_allocator_not_half_range(paper_vehicle):
    """The old half-range rule was sqrt(2) too low for PX4 roll/pitch and 2x for yaw."""
    half = f.actuator_effectiveness(paper_vehicle, half_range=True)
    px4 = f.actuator_effectiveness(paper_vehicle, firmware="px4")
    assert px4["roll"] == pytest.approx(math.sqrt(2) * half["roll"])
    assert px4["yaw"] == pytest.approx(2 * half["yaw"])
    assert f.actuator_effectiveness(paper_vehicle, firmware="ardupilot")["roll"] == \
        pytest.approx(half["roll"])
