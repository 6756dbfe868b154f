"""Validation at the boundary (issue 25, item 2): every input kind (CLI option, spec file,
vehicle file, library argument) is checked before any work, and every failure is a
``qt.InputError`` (CLI: one line, exit 2, no traceback) naming the file or parameter, the value
and what is allowed."""

import time

import pytest

import quadtune as qt
from conftest import PAPER_X, ROOT
from quadtune.app.cli import main
from quadtune.firmware.base import known_firmwares

REC = ROOT / "datasets" / "generated" / "paper_pitch_fig16.csv"
LOG = ROOT / "datasets" / "real" / "bf_gecko_flips" / "bf_gecko_flips.csv"


def one_line(capsys) -> str:
    err = capsys.readouterr().err.strip()
    assert "Traceback" not in err and len(err.splitlines()) == 1, err
    return err


# ---- --firmware: refused before any import or fit ------------------------------------------

@pytest.mark.parametrize("firmware", ["betaflight@", "betaflight@3.1", "betaflight@4.5x", "px4@99",
                                      "inav@7"])
@pytest.mark.parametrize("data", [REC, LOG], ids=["stand", "log"])
def test_an_unknown_firmware_is_refused_at_once(tmp_path, capsys, firmware, data):
    t0 = time.monotonic()
    assert main(["tune", str(data), "--firmware", firmware, "--out", str(tmp_path / "o")]) == 2
    assert time.monotonic() - t0 < 3.0                       # no import, no fit
    err = one_line(capsys)
    assert "--firmware" in err and f"'{firmware}'" in err
    assert all(name in err for name in known_firmwares())    # the list of what is allowed
    assert not (tmp_path / "o").exists()


def test_batch_checks_firmware_first(tmp_path, capsys):
    assert main(["batch", str(tmp_path), "--firmware", "px4@99", "--out", str(tmp_path / "o")]) == 2
    assert "px4@99" in one_line(capsys)


def test_a_firmware_without_version_is_not_the_newest():
    with pytest.raises(qt.InputError, match="names no version") as err:
        qt.TuneSpec(firmware="betaflight@")
    assert err.value.field == "firmware"
    assert qt.TuneSpec(firmware="betaflight").firmware == "betaflight@2025.12"   # documented


# ---- spec files ------------------------------------------------------------------------------

@pytest.mark.parametrize("text, field, words", [
    (b"headroom = 0.1\n# \xff\xfe latin-1 \xe9\n", None, "not UTF-8"),
    (b"payload_range_kg = [0.2, 0.0, -3]\n", "payload_range_kg", "0 <= min < max"),
    (b"payload_range_kg = [nan, 0.2, 3]\n", "payload_range_kg", "finite"),
    (b"payload_range_kg = [0, 0.2, 0]\n", "payload_range_kg", "n a whole number in [2,"),
    (b"payload_range_kg = [0, 0.2, 2.5]\n", "payload_range_kg", "n a whole number"),
    (b"payload_mass_kg = 1e9\n", "payload_mass_kg", "<= 200"),
    (b"de_baseline = \"no\"\n", "de_baseline", "true or false"),
    (b"multistart = 1000000000000\n", "multistart", "whole number in [0, 32]"),
    (b"max_iter = 0\n", "max_iter", "whole number in [1,"),
    (b"variables = []\n", "variables", "at least one"),
    (b"variables = [\"rate_p\", \"rate_p\"]\n", "variables", "at most once"),
    (b"[axis_weights]\nroll = -1.0\n", "axis_weights.roll", "[0, 1000]"),
    (b"[axis_weights]\nroll = 0.0\npitch = 0.0\nyaw = 0.0\n", "axis_weights", "at least one"),
    (b"[disturbance_nm]\nroll = -0.1\n", "disturbance_nm.roll", "N m"),
    (b"unknown_setting = 1\n", "unknown_setting", "expected one of"),
    (b"d_filter = \"tuned\"\n", "d_filter", "expected one of ['auto', 'keep']"),
    (b"d_noise_floor_pct = 150\n", "d_noise_floor_pct", "[0, 100] % of the motor command range"),
])
def test_a_bad_spec_file_is_one_line_before_any_fit(tmp_path, capsys, text, field, words):
    spec = tmp_path / "spec.toml"
    spec.write_bytes(text)
    t0 = time.monotonic()
    assert main(["tune", str(REC), "--spec", str(spec), "--out", str(tmp_path / "o")]) == 2
    assert time.monotonic() - t0 < 10.0                      # the spec is read first
    err = one_line(capsys)
    assert str(spec) in err and words in err, err
    if field:
        assert f"field '{field}'" in err
    assert not (tmp_path / "o").exists()


# ---- library arguments ----------------------------------------------------------------------

@pytest.mark.parametrize("kwargs, field", [
    ({"unknown_kw": 1}, "unknown_kw"), ({"axis_weights": {"roll": -1.0}}, "axis_weights.roll"),
    ({"axis_weights": {"roll": 0, "pitch": 0, "yaw": 0}}, "axis_weights"),
    ({"disturbance_nm": {"roll": -1.0}}, "disturbance_nm.roll"), ({"variables": ()}, "variables"),
    ({"variables": ("rate_p", "rate_p")}, "variables"), ({"multistart": 0.5}, "multistart"),
    ({"multistart": 10 ** 12}, "multistart"), ({"max_iter": 0}, "max_iter"),
    ({"de_maxiter": 0}, "de_maxiter"), ({"de_maxiter": 10 ** 12}, "de_maxiter"),
    ({"seed": -1}, "seed"), ({"payload_mass_kg": 1e9}, "payload_mass_kg"),
    ({"payload_range_kg": (float("nan"), 0.2, 3)}, "payload_range_kg"),
    ({"payload_range_kg": (0.0, 0.2, 0)}, "payload_range_kg"),
    ({"payload_range_kg": (0.2, 0.0, -3)}, "payload_range_kg"),
    ({"payload_range_kg": (0.0, 0.2, 2.5)}, "payload_range_kg"),
    ({"payload_range_kg": (0.0, 0.2, 10 ** 7)}, "payload_range_kg"),
    ({"payload_range_kg": (0.2, 0.1, 3)}, "payload_range_kg"),
    ({"de_baseline": "no"}, "de_baseline"), ({"tie_roll_pitch": 1}, "tie_roll_pitch"),
    ({"d_filter": "tuned"}, "d_filter"), ({"d_noise_growth_max": -0.1}, "d_noise_growth_max"),
    ({"d_noise_floor_pct": 120.0}, "d_noise_floor_pct"),
    ({"d_noise_floor_pct": float("nan")}, "d_noise_floor_pct"),
])
def test_tunespec_refuses_and_names_the_setting(kwargs, field):
    with pytest.raises(qt.InputError) as err:
        qt.TuneSpec(**kwargs)
    assert err.value.field == field, err.value


def test_an_unknown_keyword_lists_the_valid_ones():
    with pytest.raises(qt.InputError) as err:
        qt.TuneSpec(unknown_kw=1)
    assert isinstance(err.value, TypeError)              # Python's error for a wrong argument
    assert "unknown_kw" in str(err.value) and "headroom" in str(err.value)
    with pytest.raises(qt.InputError, match="takes \\['recordings'"):
        qt.fit(REC, vehicle_file="x.toml")
    with pytest.raises(qt.InputError, match="inertia_scale"):
        qt.Scenario("heavy", mass=0.2)


@pytest.mark.parametrize("call, field", [
    (lambda: qt.fit(None), "recordings"), (lambda: qt.fit(42), "recordings"),
    (lambda: qt.fit([REC, 42]), "recordings"), (lambda: qt.tune(42), "data"),
    (lambda: qt.load_recording(42), "path"),
    (lambda: qt.fit(REC, vehicle=3), "vehicle"), (lambda: qt.tune(REC, vehicle=3), "vehicle"),
    (lambda: qt.tune(REC, do_fit="no"), "do_fit"), (lambda: qt.tune(REC, spec={}), "spec"),
    (lambda: qt.load_recording(REC, allow_gaps="yes"), "allow_gaps"),
    (lambda: qt.propose(3, None, "px4"), "vehicle"),
])
def test_library_misuse_names_the_parameter(call, field):
    with pytest.raises(qt.InputError) as err:
        call()
    assert err.value.field == field and isinstance(err.value, TypeError), err.value


def test_a_vehicle_may_be_given_as_a_path(tmp_path):
    missing = tmp_path / "no_such_vehicle.toml"
    with pytest.raises(qt.InputError) as err:                # read as a path: named
        qt.fit(REC, vehicle=str(missing))
    assert str(missing) in str(err.value)
    axis = qt.AxisGains(angle_p=5.0, rate_p=0.2, rate_i=0.3, rate_d=0.003, d_cutoff_hz=60.0)
    gains = qt.Gains(axis, axis, axis)
    a = qt.propose(PAPER_X, gains, "px4@1.15")
    assert a.text == qt.propose(qt.load_vehicle(PAPER_X), gains, "px4@1.15").text


def test_a_vehicle_file_that_is_not_a_regular_file_or_utf8(tmp_path):
    folder = tmp_path / "v.toml"
    folder.mkdir()
    with pytest.raises(qt.InputError, match="not a regular file"):
        qt.load_vehicle(folder)
    bad = tmp_path / "bad.toml"
    bad.write_bytes(b"name = \"\xff\"\n")
    with pytest.raises(qt.InputError, match="UTF-8"):
        qt.load_vehicle(bad)
