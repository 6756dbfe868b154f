"""Betaflight: the adapter's scales, yaw I factor, D sign/filters/dynamic-D bounds, F and mixer
scale against the shipped blackbox logs (both Betaflight 4.2: LOG00037 4.2.0, btfl_002 4.2.8;
pid.h scales and mixer.c are the same code in 4.3 .. 2025.12), and the written CLI file against
a rate loop re-implemented here from pid.c / mixer.c.

Tolerances are what the logs support (logged at 1 kHz / 500 Hz from an 8 kHz loop, so terms are
decimated and slightly attenuated): P within 7 % (measured 0.94 .. 0.99), yaw P through
yaw_lowpass_hz within 12 %, yaw I with the 2.5 factor within 5 % on btfl_002 (1.02; 2.55
without the factor), roll/pitch I 1.0 .. 1.3 (anti-gravity and iterm_relax add to it), D between
d_min/d - 5 % and 1 (dynamic D), F within 15 % where |setpoint| > 160 deg/s (0.89, 0.91), mixer
mean |slope| per axis within 3 % of the adapter's (btfl_002) and 6 % (LOG00037: airmode
compression and yaw saturation)."""

import functools
import logging

import numpy as np
import pytest

from conftest import ROOT, betaflight_pt1, shared_data
from quadtune.model import AXES, Gains, InputError, load_vehicle
from quadtune.data.importers.betaflight import native_gains
from quadtune.firmware.betaflight import ADAPTER, BF_SCALES, PID_MIXER_SCALING, YAW_I_FACTOR
from quadtune.firmware.propose import physical_gains_of, propose

FOLDER = shared_data() / "betaflight_blackbox"
LOGS = {"LOG00037.BFL": 0.06, "btfl_002.bbl": 0.03}   # file -> mixer tolerance


def _num(v):
    try:
        return float(v)
    except (TypeError, ValueError):
        return np.nan


def _load(path):
    orangebox = pytest.importorskip("orangebox")
    logging.getLogger("orangebox").setLevel(logging.CRITICAL)
    p = orangebox.Parser.load(str(path))
    p.set_log_index(1)
    names, rows = p.field_names, []
    try:
        for fr in p.frames():
            rows.append(fr.data)
    except Exception:   # a damaged tail: keep what was decoded
        pass
    rows = [r for r in rows if len(r) == len(names)]
    a = np.array([[_num(v) for v in r] for r in rows])
    d = {k: a[:, i] for i, k in enumerate(names)}
    dt = np.diff(d["time"])
    med = np.median(dt[dt > 0])
    good = np.r_[True, (dt > 0.5 * med) & (dt < 1.5 * med)]
    good &= np.all(np.column_stack([d[f"motor[{k}]"] for k in range(4)]) > 0, 1)
    b = np.r_[0, np.flatnonzero(~good) + 1, len(good)]
    k = np.argmax(np.diff(b))
    return p.headers, {key: v[b[k]:b[k + 1]] for key, v in d.items()}, med * 1e-6


@functools.cache
def _log(name):
    """(name, headers, fields, dt) of a shipped log, decoded once per process."""
    path = FOLDER / name
    if not path.is_file():
        pytest.skip("needs ../shared/data/betaflight_blackbox")
    return (name, *_load(path))


@pytest.fixture(scope="module", params=sorted(LOGS))
def log(request):
    return _log(request.param)


@pytest.fixture(scope="module")
def log_with_f():
    """btfl_002 flies F (LOG00037's feedforward_transition keeps its F near 0)."""
    return _log("btfl_002.bbl")


def _biquad(x, fc, dt):
    w = 2 * np.pi * fc * dt
    al, cs = np.sin(w) / (2 * 0.7071), np.cos(w)
    a0 = 1 + al
    b0, b1, a1, a2 = (1 - cs) / 2 / a0, (1 - cs) / a0, -2 * cs / a0, (1 - al) / a0
    y, x1, x2, y1, y2 = np.empty_like(x), x[0], x[0], x[0], x[0]
    for i, v in enumerate(x):
        o = b0 * v + b1 * x1 + b0 * x2 - a1 * y1 - a2 * y2
        x2, x1, y2, y1 = x1, v, y1, o
        y[i] = o
    return y


def _slope(y, x):
    return float(np.linalg.lstsq(np.column_stack([x]), y, rcond=None)[0][0])


def _tpa(h, d):
    thr = d["rcCommand[3]"]
    bp, rate = h.get("tpa_breakpoint", 1350), h.get("tpa_rate", 0) / 100
    return np.where(thr > bp, 1 - rate * (thr - bp) / (2000 - bp), 1.0)


def _active(h, d):
    lo = h["motorOutput"][0]
    return np.any(np.column_stack([d[f"motor[{k}]"] for k in range(4)]) > lo + 5, 1)


@pytest.mark.slow
def test_p_term_scale(log):
    name, h, d, dt = log
    m, tpa = _active(h, d), _tpa(h, d)
    values = native_gains(h)
    for k, axis in enumerate(AXES):
        e = d[f"setpoint[{k}]"] - d[f"gyroADC[{k}]"]
        if axis == "yaw":
            e = betaflight_pt1(e, values.get("yaw_lowpass_hz", 0.0), dt)
        kp = BF_SCALES["p"] * values[f"p_{axis}"]
        ratio = _slope(d[f"axisP[{k}]"][m], (e * tpa)[m]) / kp
        assert ratio == pytest.approx(1.0, abs=0.12 if axis == "yaw" else 0.07), (name, axis)


def test_yaw_i_has_the_2_5_factor(log):
    name, h, d, dt = log
    m = _active(h, d)
    values = native_gains(h)
    for k, axis in enumerate(AXES):
        sp, e = d[f"setpoint[{k}]"], d[f"setpoint[{k}]"] - d[f"gyroADC[{k}]"]
        ai = d[f"axisI[{k}]"]
        quiet = m[1:] & (abs(np.diff(sp)) < 2) & (abs(sp[1:]) < 30) & (abs(ai[1:]) < 0.95 * abs(ai).max())
        ki = BF_SCALES["i"] * values[f"i_{axis}"] * (YAW_I_FACTOR if axis == "yaw" else 1.0)
        ratio = _slope(np.diff(ai)[quiet], (0.5 * (e[1:] + e[:-1]) * dt)[quiet]) / ki
        if axis == "yaw" and name == "btfl_002.bbl":
            assert ratio == pytest.approx(1.0, abs=0.05)
        else:
            assert 1.0 <= ratio <= 1.3, (name, axis, ratio)


def test_d_on_measurement_with_its_filters_and_dynamic_d(log):
    name, h, d, dt = log
    m, tpa = _active(h, d), _tpa(h, d)
    values = native_gains(h)
    # the header's D-term chain, as the log conventions read it (a dynamic LPF at its low end)
    (kind1, fc1), (_, fc2) = (ADAPTER.log.d_filter(values) + (("pt1", 0.0),))[:2]
    for k, axis in enumerate(AXES[:2]):
        g = d[f"gyroADC[{k}]"]
        g = _biquad(g, fc1, dt) if kind1 == "biquad" else betaflight_pt1(g, fc1, dt)
        deriv = -np.gradient(betaflight_pt1(g, fc2, dt), dt)
        kd = BF_SCALES["d"] * values[f"d_{axis}"]
        ratio = _slope(d[f"axisD[{k}]"][m], (deriv * tpa)[m]) / kd
        low = values[f"d_min_{axis}"] / values[f"d_{axis}"]
        assert low - 0.05 <= ratio <= 1.0, (name, axis, ratio, low)
        assert np.corrcoef(d[f"axisD[{k}]"][m], deriv[m])[0, 1] > 0.8   # sign: opposes gyro motion


def test_f_is_a_setpoint_derivative_feed_forward(log_with_f):
    name, h, d, dt = log_with_f
    values = native_gains(h)
    m = _active(h, d)
    w = max(1, int(round(h.get("rc_interpolation_interval", 20) * 1e-3 / dt)))
    for k, axis in enumerate(AXES[:2]):
        sp = np.convolve(d[f"setpoint[{k}]"], np.ones(w) / w, mode="same")
        big = m & (abs(d[f"setpoint[{k}]"]) > 160)
        kf = BF_SCALES["f"] * values[f"f_{axis}"] / 100
        ratio = _slope(d[f"axisF[{k}]"][big], np.gradient(sp, dt)[big]) / kf
        assert ratio == pytest.approx(1.0, abs=0.15), (axis, ratio)


def test_motor_outputs_follow_pid_sum_with_the_adapter_scale(log):
    name, h, d, dt = log
    lo, hi = h["motorOutput"]
    u = (np.column_stack([d[f"motor[{k}]"] for k in range(4)]) - lo) / (hi - lo)
    sums = [sum(d[f"axis{t}[{k}]"] for t in "PIDF" if f"axis{t}[{k}]" in d) for k in range(3)]
    lim = [h.get("pidsum_limit", 500)] * 2 + [h.get("pidsum_limit_yaw", 400)]
    x = [np.clip(s, -a, a) / PID_MIXER_SCALING for s, a in zip(sums, lim)]
    ok = _active(h, d) & np.all((u > 0.02) & (u < 0.98), 1)
    a = np.column_stack([*[xi[ok] for xi in x], (d["rcCommand[3]"][ok] - 1000) / 1000,
                         np.ones(ok.sum())])
    coef = np.linalg.lstsq(a, u[ok], rcond=None)[0][:3].T      # motors x axes
    vehicle = load_vehicle(ROOT / "datasets" / "vehicles" / "racer_5in.toml")  # BF numbering
    mix = ADAPTER.normalisation(vehicle, "4.5").motor_mix
    for k in range(3):
        sign = np.sign(coef[:, k] @ mix[:, k])     # blackbox axis signs may differ from FRD
        assert np.all(np.sign(coef[:, k]) == sign * np.sign(mix[:, k])), (name, k)
        assert np.mean(abs(coef[:, k])) == pytest.approx(np.mean(abs(mix[:, k])), rel=LOGS[name])


def _bf_torque(cli, axis, vehicle, e_rad, integ_s, accel):
    """pid.c + mixer.c re-implemented: P, I (after ``integ_s`` of constant error) and D (for a
    measured angular acceleration) in PID-sum units, through the +-1 quad X table to torque."""
    deg = np.degrees
    k = {"roll": 0, "pitch": 1, "yaw": 2}[axis]
    p_sum = 0.032029 * cli[f"p_{axis}"] * deg(e_rad)
    i_sum = 0.244381 * cli[f"i_{axis}"] * (2.5 if axis == "yaw" else 1.0) * deg(e_rad) * integ_s
    d_sum = -0.000529 * cli[f"d_{axis}"] * deg(accel)
    p = vehicle.physical_params()
    lever = np.vstack([-p.rotor_xy[:, 1], p.rotor_xy[:, 0], p.c_m * p.spins])[k]
    table = np.sign(lever)                       # mixerQuadX: +-1 by quadrant / spin
    span = vehicle.motor.thrust_max - vehicle.motor.thrust_min
    per_sum = float(lever @ table) * span / 1000.0
    return p_sum * per_sum, i_sum * per_sum, d_sum * per_sum


def _cli(text):
    out = {}
    for line in text.splitlines():
        if line.startswith("set "):
            name, _, value = line[4:].partition(" = ")
            out[name] = int(value) if value.lstrip("-").isdigit() else value
    return out


@pytest.mark.parametrize("name", ["paper_x", "racer_5in"])
@pytest.mark.parametrize("version", ["4.2", "4.3", "4.4", "4.5", "2025.12"])
def test_cli_file_torque_per_error(name, version):
    """The file flies its physical_gains_of within 1 %; the racer's proposal within 2 % (P)."""
    v = load_vehicle(ROOT / "datasets" / "vehicles" / f"{name}.toml")
    g = Gains.from_dict(v.fc["gains"])
    if name == "paper_x":   # keep yaw P representable (paper gains ask for p_yaw = 639)
        g = g.replace_axis("yaw", rate_p=0.18 if version == "4.2" else 0.2)   # 4.2: max 200
    f = propose(v, g, f"betaflight@{version}")
    assert f.problems == ()
    text = f.text.splitlines()
    assert text[-1] == "save" and "profile 0" in text
    assert ("set simplified_pids_mode = OFF" in text) == (version != "4.2")
    cli = _cli(f.text)
    dyn_lpf = "dyn_lpf_dterm_min_hz" if version == "4.2" else "dterm_lpf1_dyn_min_hz"
    assert cli[dyn_lpf] == 0 and cli["f_roll"] == 0
    angle = "angle_level_strength" if version in ("4.2", "4.3", "4.4") else "angle_p_gain"
    dyn = "d_max" if version == "2025.12" else "d_min"
    assert angle in cli and f"{dyn}_roll" in cli and cli[f"{dyn}_roll"] == 0
    flown = physical_gains_of(f)
    for axis in AXES:
        tp, ti, td = _bf_torque(cli, axis, v, 0.2, 0.5, 3.0)
        fa, ga = getattr(flown, axis), getattr(g, axis)
        assert tp / 0.2 == pytest.approx(fa.rate_p, rel=0.01)
        assert ti / (0.2 * 0.5) == pytest.approx(fa.rate_i, rel=0.01)
        assert -td / 3.0 == pytest.approx(fa.rate_d, rel=0.01, abs=1e-12)
        if name == "racer_5in":
            assert tp / 0.2 == pytest.approx(ga.rate_p, rel=0.02)


def test_unrepresentable_proposal_is_reported(paper_vehicle):
    """The paper's shipped gains need p_yaw = 639 (max 250); a rate FF cannot be written."""
    g = Gains.from_dict(paper_vehicle.fc["gains"]).replace_axis("roll", rate_ff=0.05)
    f = propose(paper_vehicle, g, "betaflight@4.5")
    bad = {p.parameter: p for p in f.problems}
    assert bad["p_yaw"].value == 639 and bad["p_yaw"].range == "[0, 250]"
    assert "f_roll" in bad and "DO NOT FLASH" in f.text
    tiny = Gains.from_dict(paper_vehicle.fc["gains"]).replace_axis("yaw", rate_p=0.2,
                                                                   rate_i=0.002)
    lost = {p.parameter: p.reason for p in propose(paper_vehicle, tiny, "betaflight@4.5").problems}
    assert "rounded to 0" in lost["i_yaw"]


# ---- Betaflight 4.2: its own names and ranges ------------------------------------------------

# Every name of the 4.2 CLI this adapter may write, with its range, from the settings table
# (src/main/cli/settings.c) of the Betaflight 4.2 development line as stored for
# IllusionFpv/betaflight at 0a3230630d865618013db010a09db1bb551ceb38 (valueTable, PG_PID_PROFILE;
# lookups lookupTableDtermLowpassType = PT1, BIQUAD). None: a lookup, not a range.
SETTINGS_42 = {
    **{f"{t}_{a}": (0, 200) for t in "pid" for a in AXES},
    **{f"f_{a}": (0, 2000) for a in AXES},
    **{f"d_min_{a}": (0, 100) for a in AXES},
    "angle_level_strength": (0, 200), "horizon_level_strength": (0, 200),
    "dterm_lowpass_type": None, "dterm_lowpass2_type": None,
    "dterm_lowpass_hz": (0, 4000), "dterm_lowpass2_hz": (0, 4000),
    "dyn_lpf_dterm_min_hz": (0, 1000), "dyn_lpf_dterm_max_hz": (0, 1000),
    "thrust_linear": (0, 100), "iterm_limit": (0, 500), "yaw_lowpass_hz": (0, 500),
    # PG_GYRO_CONFIG (master values): the gyro low-passes and the dynamic gyro LPF
    "gyro_lowpass_type": None, "gyro_lowpass2_type": None,
    "gyro_lowpass_hz": (0, 4000), "gyro_lowpass2_hz": (0, 4000),
    "dyn_lpf_gyro_min_hz": (0, 1000), "dyn_lpf_gyro_max_hz": (0, 1000),
}
LOOKUP_42 = {k: ("PT1", "BIQUAD") for k in ("dterm_lowpass_type", "dterm_lowpass2_type",
                                            "gyro_lowpass_type", "gyro_lowpass2_type")}


@pytest.mark.parametrize("name", ["paper_x", "racer_5in"])
def test_a_4_2_file_writes_only_names_the_4_2_firmware_has(name):
    v = load_vehicle(ROOT / "datasets" / "vehicles" / f"{name}.toml")
    g = Gains.from_dict(v.fc["gains"])
    if name == "paper_x":
        g = g.replace_axis("yaw", rate_p=0.18)      # p_yaw 192 of 200
    f = propose(v, g, "betaflight@4.2")
    cli = _cli(f.text)
    assert set(cli) <= set(SETTINGS_42), set(cli) - set(SETTINGS_42)
    for key, value in cli.items():
        if SETTINGS_42[key] is None:
            assert value in LOOKUP_42[key], (key, value)
        else:
            lo, hi = SETTINGS_42[key]
            assert lo <= value <= hi, (key, value)
    assert not any(k.startswith("simplified_") or "lpf1" in k for k in cli)
    for row in f.parameters:                        # the ranges the file checks against
        if row.name in SETTINGS_42 and SETTINGS_42[row.name] is not None:
            lo, hi = SETTINGS_42[row.name]
            assert lo <= row.minimum and row.maximum <= hi, row.name


def test_4_2_ranges_differ_from_4_3():
    v = load_vehicle(ROOT / "datasets" / "vehicles" / "racer_5in.toml")
    g = Gains.from_dict(v.fc["gains"])
    p_roll = _cli(propose(v, g, "betaflight@4.3").text)["p_roll"]
    high = g.replace_axis("roll", rate_p=g.roll.rate_p * 225 / p_roll)   # p_roll 225
    p42 = {p.parameter for p in propose(v, high, "betaflight@4.2").problems}
    p43 = {p.parameter for p in propose(v, high, "betaflight@4.3").problems}
    assert "p_roll" in p42 and "p_roll" not in p43


def test_the_log_header_version_picks_the_adapter_version():
    assert ADAPTER.version_of_log("Betaflight 4.2.8 (101738d8e) STM32F7X2") == "4.2"
    assert ADAPTER.version_of_log("Betaflight 4.4.3 (738127e7e) STM32F405") == "4.4"
    assert ADAPTER.version_of_log("Betaflight 2025.12.1 (abc) STM32H743") == "2025.12"
    with pytest.raises(InputError, match="4.1"):
        ADAPTER.version_of_log("Betaflight 4.1.6 (ee4e7d8fd) STM32F405")
    with pytest.raises(InputError, match="not a Betaflight"):
        ADAPTER.version_of_log("INAV 7.1.0 (abc) MATEKF405")
    for log_name in sorted(LOGS):
        headers = _log(log_name)[1]
        assert ADAPTER.version_of_log(headers["Firmware revision"]) == "4.2"


def test_a_4_2_file_reads_back_to_the_gains_and_structure():
    v = load_vehicle(ROOT / "datasets" / "vehicles" / "racer_5in.toml")
    g = Gains.from_dict(v.fc["gains"])
    f = propose(v, g, "betaflight@4.2")
    values = {k: float(x) for k, x in _cli(f.text).items() if not isinstance(x, str)}
    norm = ADAPTER.normalisation(v, "4.2")
    back = ADAPTER.gains_from(values, norm, "4.2", fallback=g)
    flown = physical_gains_of(f)
    for axis in AXES:
        assert getattr(back, axis).rate_p == pytest.approx(getattr(flown, axis).rate_p)
        assert getattr(back, axis).d_cutoff_hz == pytest.approx(values["dterm_lowpass_hz"])
    st = ADAPTER.structure("4.2", values, norm)
    assert st.d_filters[0].cutoff_hz == values["dterm_lowpass_hz"] and not st.dynamic_d
    assert st.d_filters[0].dynamic_hz is None
