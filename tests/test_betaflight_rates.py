"""The setpoint of Betaflight logs without ``setpoint[]`` fields, derived from ``rcCommand`` and
the header's rate settings (quadtune.data.importers.betaflight_rates).

Against the firmware: the shipped Betaflight 4.2 logs record both ``rcCommand`` and the
``setpoint`` the PID controller used (LOG00037 4.2.0, Betaflight rates; btfl_002 4.2.8, Actual
rates with deadband 1). Both fields are logged as rounded integers (blackbox.c ``loadMainState``,
``lrintf``), so the derived setpoint must be within ``0.5 + 0.5 |d setpoint / d rcCommand|``
deg/s of the logged one (half a unit of each); measured: every frame of LOG00037, all but 3 of
66638 frames of btfl_002 (the first 14 frames of the log, before the RC data settles), max 0.66
and 3.0 deg/s, rms 0.24 .. 0.32 deg/s.

Independent checks of the curves: the full-stick and centre rates the configurator documents
for each curve (rc rate, super rate, expo), odd symmetry (the sign of rcCommand is the sign of
the setpoint), the rc rate > 2 boost, the 4.2 deadband divider and the rate limit.
"""

from __future__ import annotations

import functools
import logging

import numpy as np
import pytest

from conftest import shared_data
from quadtune.model.errors import InputError
from quadtune.data.importers import import_log, read_blackbox
from quadtune.data.importers.betaflight_rates import (RC_RATE_INCREMENTAL, RateSettings,
                                                      apply_rates, firmware_version,
                                                      rate_settings, setpoint_from_rc)

FOLDER = shared_data() / "betaflight_blackbox"
LOGS = {"LOG00037.BFL": ("BETAFLIGHT", 0), "btfl_002.bbl": ("ACTUAL", 3)}
NAMES = tuple([f"rcCommand[{k}]" for k in range(3)] + [f"setpoint[{k}]" for k in range(3)])
STARTUP_FRAMES = 20          # RC data not settled yet at the very start of a log


def _log(name):
    path = FOLDER / name
    if not path.is_file():
        pytest.skip("needs ../shared/data/betaflight_blackbox")
    pytest.importorskip("orangebox")
    return path


@functools.lru_cache(maxsize=4)
def _fields(path, names):
    """Header and the named fields of session 1 (frames with all fields numeric)."""
    import orangebox
    logging.getLogger("orangebox").setLevel(logging.CRITICAL)
    parser = orangebox.Parser.load(str(path))
    parser.set_log_index(1)
    idx = [parser.field_names.index(n) for n in names]
    rows = []
    try:
        for frame in parser.frames():
            try:
                rows.append([float(frame.data[i]) for i in idx])
            except (TypeError, ValueError):
                continue
    except Exception:   # a damaged tail
        pass
    return parser.headers, np.array(rows)


def _settings(**kw):
    base = dict(rates_type=0, rc_rate=(100.0,) * 3, rc_expo=(0.0,) * 3, super_rate=(0.0,) * 3,
                rate_limit=(1998.0,) * 3, divider=(500.0,) * 3, quick_rates_rc_expo=False,
                version=(4, 2), fields=(), assumptions=())
    base.update(kw)
    return RateSettings(**base)


def _rewrite_header(path, out, replace: dict, *, field_names=()):
    """Copy of a log with header lines changed (frames untouched): ``replace`` maps a whole
    header line to its replacement (b"" drops it); ``field_names`` renames in ``Field I name``."""
    data = path.read_bytes()
    pos = 0
    while data.startswith(b"H ", pos):            # header lines, then the binary frames
        pos = data.index(b"\n", pos) + 1
    lines = []
    for line in data[:pos - 1].split(b"\n"):
        if line.startswith(b"H Field I name:"):
            for old, repl in field_names:
                line = line.replace(old, repl)
        line = replace.get(line, line)
        if line:
            lines.append(line)
    out.write_bytes(b"\n".join(lines) + b"\n" + data[pos:])
    return out


# ---- against the firmware: logs with both fields -------------------------------------------

@pytest.mark.parametrize("name", ["LOG00037.BFL",
                                  pytest.param("btfl_002.bbl", marks=pytest.mark.slow)])
def test_derived_setpoint_matches_the_logged_one(name):
    path = _log(name)
    headers, a = _fields(path, NAMES)
    settings = rate_settings(headers, path=path)
    assert (settings.curve, settings.rates_type) == LOGS[name] and not settings.assumptions
    rc, logged = a[:, :3], a[:, 3:]
    derived = setpoint_from_rc(rc, settings)
    half_unit = 0.5 * np.abs(setpoint_from_rc(rc + 0.5, settings)
                             - setpoint_from_rc(rc - 0.5, settings))
    err = np.abs(derived - logged)
    outside = err > 0.5 + half_unit + 1e-6
    print(name, "max", err.max(0), "rms", np.sqrt((err ** 2).mean(0)), "outside",
          outside.sum(0), "of", len(err))
    assert not outside[STARTUP_FRAMES:].any()
    assert np.sqrt((err ** 2).mean(0)).max() < 0.4
    assert np.abs(logged).max() > 25.0              # sticks moved: the test can fail


@pytest.mark.slow
def test_btfl_002_full_stick_needs_the_deadband_divider():
    """btfl_002 has deadband 1: rcCommand tops at 499 and the logged setpoint at 700 deg/s
    (rates 70), which only rcCommand / (500 - deadband) reaches (PR #9579, Betaflight 4.2);
    / 500 would give 694.5."""
    path = _log("btfl_002.bbl")
    headers, a = _fields(path, NAMES)
    full = a[:, 0] == 499
    # 700 up to the rounding of rcCommand (biquad RC smoothing overshoots 499 a little)
    assert full.sum() > 10 and np.median(a[full, 3]) == 700
    assert np.abs(a[full, 3] - 700).max() <= 3
    s = rate_settings(headers)
    assert s.divider == (499.0, 499.0, 499.0)
    as_3x = _settings(rates_type=3, rc_rate=s.rc_rate, rc_expo=s.rc_expo,
                      super_rate=s.super_rate)
    assert setpoint_from_rc([[499, 0, 0]], s)[0, 0] == pytest.approx(700.0)
    assert setpoint_from_rc([[499, 0, 0]], as_3x)[0, 0] < 695.0


# ---- the importer ---------------------------------------------------------------------------

def test_log_without_setpoint_fields_imports_and_says_it_was_derived(tmp_path):
    path = _log("LOG00037.BFL")
    [logged] = read_blackbox(path)
    assert logged.meta["recording"]["setpoint_source"] == "logged"
    cut = _rewrite_header(path, tmp_path / "no_setpoint.bfl", {},
                          field_names=[(b"setpoint[", b"xetpoint[")])
    [derived] = read_blackbox(cut)
    info = derived.meta["recording"]
    assert info["setpoint_source"] == "derived"
    assert "BETAFLIGHT rates" in info["setpoint_derivation"]
    assert "rc_rates [100, 100, 100]" in info["setpoint_derivation"]
    assert "rc_throttle_source" in info
    assert len(derived.data) == len(logged.data)
    for col in ("p_sp", "q_sp", "r_sp"):          # same FRD signs as the logged setpoint
        d, g = derived.data[col].to_numpy(), logged.data[col].to_numpy()
        assert np.abs(d - g).max() < 1.5 and np.corrcoef(d, g)[0, 1] > 0.999
    # and it goes through the converter to files that load
    assert import_log(cut, tmp_path / "out")


def test_betaflight_3x_header_names_give_the_same_setpoint(tmp_path):
    """A 3.1/3.2-style header (rcRate/rcYawRate, scalar rcExpo/rcYawExpo, no rates_type, no
    rate_limits) on the LOG00037 frames: roll/pitch share the rate, the 500 divider applies."""
    path = _log("LOG00037.BFL")
    old = {b"H Firmware revision:Betaflight 4.2.0 (8f2d21460) STM32F745":
           b"H Firmware revision:Betaflight 3.2.0 (8f2d21460) STM32F745",
           b"H rc_rates:100,100,100": b"H rcRate:100\nH rcYawRate:100",
           b"H rc_expo:30,30,20": b"H rcExpo:30\nH rcYawExpo:20",
           b"H rates_type:0": b"", b"H rate_limits:1998,1998,1998": b""}
    cut = _rewrite_header(path, tmp_path / "bf32.bfl", old,
                          field_names=[(b"setpoint[", b"xetpoint[")])
    [rec] = read_blackbox(cut)
    [logged] = read_blackbox(path)
    info = rec.meta["recording"]
    assert "fc_rc.c" in info["setpoint_derivation"]
    assert "rates_type is not in the header" in info["setpoint_derivation"]
    for col in ("p_sp", "q_sp", "r_sp"):
        assert np.abs(rec.data[col].to_numpy() - logged.data[col].to_numpy()).max() < 1.5


def test_no_setpoint_and_no_rc_command_is_a_clear_error(tmp_path):
    path = _log("LOG00037.BFL")
    cut = _rewrite_header(path, tmp_path / "bare.bfl", {}, field_names=[
        (b"setpoint[", b"xetpoint["), (b"rcCommand[", b"xcCommand[")])
    result = read_blackbox(cut)
    assert len(result) == 0
    reason = result.skipped[0].reason
    assert "setpoint[0..2]" in reason and "rcCommand[0]" in reason
    with pytest.raises(InputError) as err:
        import_log(cut, tmp_path / "out")
    assert "bare.bfl" in str(err.value) and "rcCommand" in str(err.value)


def test_rc_command_without_rate_settings_is_a_clear_error(tmp_path):
    path = _log("LOG00037.BFL")
    cut = _rewrite_header(path, tmp_path / "norates.bfl", {b"H rc_rates:100,100,100": b""},
                          field_names=[(b"setpoint[", b"xetpoint[")])
    reason = read_blackbox(cut).skipped[0].reason
    assert "no setpoint[0..2] fields" in reason and "rc_rates" in reason and "rcRate" in reason


# ---- the curves (no log needed) -------------------------------------------------------------

def test_full_stick_and_centre_rates_per_curve():
    # Betaflight: 200 x rc rate at full stick, divided by (1 - super rate)
    bf = _settings(rc_rate=(100.0,) * 3, super_rate=(70.0,) * 3, rc_expo=(50.0,) * 3)
    assert apply_rates(0, 1.0, bf) == pytest.approx(200.0 / 0.3)
    slope = (apply_rates(0, 1e-4, bf) - apply_rates(0, -1e-4, bf)) / 2e-4
    assert slope == pytest.approx(200.0 * 0.5, rel=1e-3)          # expo halves the centre
    boosted = _settings(rc_rate=(250.0,) * 3)                      # rc rate 2.5
    assert apply_rates(0, 1.0, boosted) == pytest.approx(200.0 * (2.5 + RC_RATE_INCREMENTAL
                                                                  * 0.5))
    # Actual: centre sensitivity rc_rates x 10, max rate rates x 10
    act = _settings(rates_type=3, rc_rate=(7.0,) * 3, super_rate=(67.0,) * 3,
                    rc_expo=(54.0,) * 3)
    assert apply_rates(1, 1.0, act) == pytest.approx(670.0)
    assert (apply_rates(1, 1e-5, act) / 1e-5) == pytest.approx(70.0, rel=1e-3)
    # Quick: centre rc_rates x 2 (x (1 - expo)), max rates x 10
    quick = _settings(rates_type=4, rc_rate=(100.0,) * 3, super_rate=(80.0,) * 3)
    assert apply_rates(2, 1.0, quick) == pytest.approx(800.0)
    assert (apply_rates(2, 1e-5, quick) / 1e-5) == pytest.approx(200.0, rel=1e-3)
    # RaceFlight: 10 x rate x (1 + acro/100) at full stick; KISS: 2000 x rc/1000 / (1 - rate)
    rf = _settings(rates_type=1, rc_rate=(37.0,) * 3, super_rate=(80.0,) * 3)
    assert apply_rates(0, 1.0, rf) == pytest.approx(370.0 * 1.8)
    kiss = _settings(rates_type=2, rc_rate=(100.0,) * 3, super_rate=(60.0,) * 3)
    assert apply_rates(0, 1.0, kiss) == pytest.approx(200.0 / 0.4)


@pytest.mark.parametrize("rates_type", [0, 1, 2, 3, 4])
def test_curves_are_odd_monotonic_and_limited(rates_type):
    s = _settings(rates_type=rates_type, rc_rate=(120.0, 120.0, 90.0), rc_expo=(30.0,) * 3,
                  super_rate=(70.0, 70.0, 60.0), rate_limit=(600.0, 1998.0, 1998.0))
    if rates_type in (3, 4):
        s = _settings(rates_type=rates_type, rc_rate=(20.0,) * 3, rc_expo=(30.0,) * 3,
                      super_rate=(90.0, 70.0, 60.0), rate_limit=(600.0, 1998.0, 1998.0))
    rc = np.linspace(-500, 500, 1001)
    sp = setpoint_from_rc(np.column_stack([rc, rc, -rc]), s)
    np.testing.assert_allclose(sp, -sp[::-1], atol=1e-9)
    assert np.all(np.diff(sp[:, 1]) >= -1e-9) and np.all(np.diff(sp[:, 2]) <= 1e-9)
    assert sp[:, 0].max() <= 600.0 and sp[500] == pytest.approx([0, 0, 0])


def test_header_parsing_versions_and_errors():
    h42 = {"Firmware revision": "Betaflight 4.2.8 (101738d8e) STM32F7X2", "rates_type": 3,
           "rc_rates": [10, 10, 10], "rc_expo": [60, 60, 60], "rates": [70, 70, 70],
           "rate_limits": [1998, 1998, 1998], "deadband": 5, "yaw_deadband": 10}
    assert rate_settings(h42).divider == (495.0, 495.0, 490.0)
    h41 = {k: v for k, v in h42.items() if k not in ("rates_type", "rate_limits")}
    h41["Firmware revision"] = "Betaflight 4.1.6 (ee4e7d8fd) STM32F405"
    s41 = rate_settings(h41)                      # before PR #9579: deadband not rescaled
    assert s41.divider == (500.0,) * 3 and s41.rates_type == 0 and s41.assumptions
    assert firmware_version("Betaflight 3.5.7 (x) OMNIBUS") == (3, 5)
    assert firmware_version("Cleanflight 2.1") is None
    with pytest.raises(InputError, match="rates_type 9"):
        rate_settings({**h42, "rates_type": 9})
    with pytest.raises(InputError, match="3.1 or later"):
        rate_settings({**h42, "Firmware revision": "Betaflight 3.0.1 (abc) NAZE"})
    with pytest.raises(InputError, match="rates.*roll, pitch and yaw"):
        rate_settings({**h42, "rates": [70, 70]})
    with pytest.raises(InputError, match="rc expo"):
        rate_settings({k: v for k, v in h42.items() if k != "rc_expo"})
