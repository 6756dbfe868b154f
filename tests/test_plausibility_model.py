"""Physical plausibility of vehicle files, payloads and FC settings: each bad value is refused with
an error naming the file and the field (issue: trust under bad data)."""

import math
import tomllib

import numpy as np
import pytest

from conftest import PAPER_X
from quadtune.model import FCConfig, InputError, Payload, load_vehicle, vehicle_from_dict


def _paper():
    return tomllib.loads(PAPER_X.read_text())


def _set(data, dotted, value):
    *head, last = dotted.split(".")
    d = data
    for k in head:
        d = d.setdefault(k, {})
    d[last] = value
    return data


@pytest.mark.parametrize("field, value, expected_field", [
    ("body.size_m", [-0.095, 0.095, 0.115], "body.size_m"),
    ("frame.arm_outer_m", 1e300, "frame.arm_outer_m"),
    ("masses.battery", 1e300, "masses.battery"),
    ("motor.delay_s", 10.0, "motor.delay_s"),
    ("motor.time_constant_s", 50.0, "motor.time_constant_s"),
    ("motor.thrust_max_n", 1e300, "motor.thrust_max_n"),
])
def test_implausible_vehicle_values_are_named(field, value, expected_field):
    with pytest.raises(InputError) as exc:
        vehicle_from_dict(_set(_paper(), field, value), path=PAPER_X)
    assert exc.value.field == expected_field
    assert "paper_x.toml" in str(exc.value)


def test_inertia_triangle_inequality():
    data = _paper()
    data["inertia"] = {"model": "direct", "ixx_kg_m2": 0.01, "iyy_kg_m2": 0.01, "izz_kg_m2": 0.05}
    data["masses"]["total_kg"] = 1.3
    with pytest.raises(InputError, match="triangle inequality"):
        vehicle_from_dict(data, path=PAPER_X)
    # a flat plate (Izz = Ixx + Iyy) is physical
    data["inertia"]["izz_kg_m2"] = 0.02
    v = vehicle_from_dict(data, path=PAPER_X)
    assert np.isclose(v.inertia[2, 2], 0.02)


def test_lift_check_with_payload():
    v = load_vehicle(PAPER_X)
    ok = v.lift_check()
    # 1.325 kg on four 0..8 N motors: 3.25 N each
    assert ok.ok and np.allclose(ok.hover_thrust_n, 1.325 * 9.80665 / 4)
    assert ok.lift_margin == pytest.approx(4 * 8.0 / (1.325 * 9.80665))
    heavy = v.lift_check(Payload(5.0))
    assert not heavy.ok and heavy.margin_n < 0
    assert "cannot hold" in heavy.message
    # 0.5 kg one metre forward: the rear motors would need negative thrust
    forward = v.lift_check(Payload(0.5, (1.0, 0.0, 0.0)))
    assert not forward.ok and min(forward.hover_thrust_n) < 0
    # headroom narrows the usable range at both ends
    tight = v.lift_check(None, headroom=0.4)
    assert tight.usable_min_n == pytest.approx(3.2) and tight.usable_max_n == pytest.approx(4.8)
    summary = v.summary(Payload(5.0))
    assert summary["warnings"] and not summary["lift"]["ok"]


@pytest.mark.parametrize("mass", [1e300, -1.0, math.nan, "5"])
def test_payload_mass_refused(mass):
    with pytest.raises(InputError) as exc:
        Payload(mass)
    assert exc.value.field == "payload.mass_kg"


@pytest.mark.parametrize("key, value", [
    ("rate_max_deg_s", [0.0, 220.0, 200.0]),
    ("rate_max_deg_s", [-10.0, 220.0, 200.0]),
    ("rate_max_deg_s", "fast"),
    ("rate_max_deg_s", ["fast", 1, 2]),
    ("i_limit_nm", [-0.3, 0.3, 0.15]),
    ("i_limit_nm", ["a", "b", "c"]),
    ("loop_rate_hz", 0.0),
    ("loop_rate_hz", "500"),
])
def test_fc_settings_refused(key, value):
    v = load_vehicle(PAPER_X)
    settings = dict(v.fc)
    settings[key] = value
    with pytest.raises(InputError) as exc:
        FCConfig.from_vehicle(v, settings)
    assert exc.value.field.startswith(f"fc.{key}")


def test_fc_settings_of_the_vehicle_file_name_the_file(tmp_path):
    text = PAPER_X.read_text().replace("i_limit_nm = [0.3, 0.3, 0.15]", "i_limit_nm = [0.3, -1, 0.15]")
    path = tmp_path / "bad.toml"
    path.write_text(text)
    v = load_vehicle(path)
    with pytest.raises(InputError) as exc:
        FCConfig.from_vehicle(v)
    assert "bad.toml" in str(exc.value) and exc.value.field == "fc.i_limit_nm[1]"


def test_vehicle_command_warns_when_the_motors_cannot_hold_the_payload(capsys):
    """`quadtune vehicle --payload-mass 5` (15.5 N a motor against 8 N) and 0.5 kg at 1 m
    forward (negative thrust behind) warn on stderr; the paper quad alone does not."""
    from quadtune.app.cli import main

    assert main(["vehicle", str(PAPER_X)]) == 0
    assert "warning" not in capsys.readouterr().err
    assert main(["vehicle", str(PAPER_X), "--payload-mass", "5"]) == 0
    err = capsys.readouterr().err
    assert "warning" in err and "cannot hold" in err
    assert main(["vehicle", str(PAPER_X), "--payload-mass", "0.5", "--payload-offset", "1,0,0"]) == 0
    assert "cannot hold" in capsys.readouterr().err
