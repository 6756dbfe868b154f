"""Tuning from a PX4 log: the Betaflight path on a high-rate ULog built from a Betaflight log.

No permissively licensed PX4 log at >= 250 Hz is shipped (``../shared/data/PROVENANCE.md``: the
PX4 logs there are 10-83 Hz), so the test writes a real ULog file (the format of PX4-Autopilot's
``docs/en/dev_log/ulog_file_format.md``, read back by pyulog through quadtune's importer) from the
signals of the shipped Betaflight log ``bf_gecko_flips`` at its own rate (500 Hz):

* ``vehicle_angular_velocity.xyz`` = the gyro [rad/s], ``vehicle_rates_setpoint`` = the setpoint;
* ``actuator_motors.control`` = the motor commands renumbered to PX4's quad X;
* ``vehicle_torque_setpoint.xyz`` = the PID sum in PX4's normalised torque: Betaflight's quad X
  mix moves each motor by ``pidSum / 1000`` (``mixer.c``, coefficients +-1), PX4's by
  ``m_axis x torque`` (0.7071 roll/pitch, 1 yaw: the normalised mix of
  ``ControlAllocationPseudoInverse.cpp``), so ``torque = pidSum / 1000 / m_axis``;
* the parameters: ``MC_*RATE_P/I/D`` the Betaflight gains in PX4's units (``K = 1``),
  ``IMU_DGYRO_CUTOFF`` the D-term low-pass, ``CA_ROTOR*`` the quad X geometry.

The PX4 path must then find the plant of the Betaflight path (same motors, same gyro) with the
controller gain converted by ``m_axis``, and write every PX4 parameter inside PX4's range.
"""

import json
import math
import struct
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from quadtune.model import InputError

ROOT = Path(__file__).resolve().parents[1]
BF_LOG = ROOT / "datasets" / "real" / "bf_gecko_flips" / "bf_gecko_flips.csv"
AXES = ("roll", "pitch", "yaw")
MIX_PX4 = {"roll": math.sqrt(0.5), "pitch": math.sqrt(0.5), "yaw": 1.0}   # motor per unit torque
RELEASE_1_15 = (1 << 24) | (15 << 16) | 255                              # ver_sw_release v1.15.0


# ---- a minimal ULog writer (header, flags, formats, info, parameters, subscriptions, data) ---

def _msg(kind: bytes, payload: bytes) -> bytes:
    return struct.pack("<HB", len(payload), kind[0]) + payload


def _key_value(type_name: str, name: str, value) -> bytes:
    key = f"{type_name} {name}".encode()
    fmt = {"float": "<f", "int32_t": "<i", "uint32_t": "<I"}[type_name]
    return struct.pack("<B", len(key)) + key + struct.pack(fmt, value)


def write_ulog(path: Path, topics: dict, params: dict, release: int = RELEASE_1_15) -> Path:
    """``topics``: name -> (list of (float field, size), timestamps [us], {field: (n, size)})."""
    out = bytearray(b"ULog\x01\x12\x35" + bytes([1]) + struct.pack("<Q", 0))
    out += _msg(b"B", bytes(16) + bytes(24))
    for name, (fields, _, _) in topics.items():
        spec = "uint64_t timestamp;" + "".join(
            f"float[{n}] {f};" if n > 1 else f"float {f};" for f, n in fields)
        out += _msg(b"F", f"{name}:{spec}".encode())
    out += _msg(b"I", _key_value("uint32_t", "ver_sw_release", release))
    for key, value in params.items():
        kind = "int32_t" if isinstance(value, int) else "float"
        out += _msg(b"P", _key_value(kind, key, value))
    items = []
    for msg_id, (name, (fields, t_us, data)) in enumerate(topics.items()):
        out += _msg(b"A", struct.pack("<BH", 0, msg_id) + name.encode())
        fmt = "<HQ" + "".join("f" * n for _, n in fields)
        columns = np.column_stack([np.asarray(data[f], float).reshape(len(t_us), -1)
                                   for f, _ in fields])
        for t, row in zip(t_us, columns):
            items.append((int(t), msg_id, _msg(b"D", struct.pack(fmt, msg_id, int(t), *row))))
    items.sort(key=lambda x: (x[0], x[1]))
    out += b"".join(m for _, _, m in items)
    path.write_bytes(bytes(out))
    return path


# ---- the ULog-equivalent of a Betaflight log ---------------------------------------------

def _attitude(t, rates_rad):
    """Quaternions [w, x, y, z] integrating the body rates (first order, renormalised)."""
    q = np.zeros((t.size, 4))
    q[0] = (1.0, 0.0, 0.0, 0.0)
    for k in range(1, t.size):
        w = rates_rad[k - 1] * (t[k] - t[k - 1]) / 2.0
        a = q[k - 1]
        dq = np.array([-a[1:] @ w, *(a[0] * w + np.cross(a[1:], w))])
        q[k] = (a + dq) / np.linalg.norm(a + dq)
    return q


def _px4_order():
    """PX4 motor i -> Betaflight motor j with the same corner and spin."""
    from quadtune.model.geometry import get_layout

    bf, px4 = get_layout("betaflight_quad_x"), get_layout("px4_quad_x")
    return [next(j for j, (dd, s) in enumerate(zip(bf.directions, bf.spins))
                 if np.allclose(dd, d) and s == spin)
            for d, spin in zip(px4.directions, px4.spins)]


def bf_as_px4_limits(tmp_path: Path) -> Path:
    """``BF_LOG`` with the limits PX4 has: the output limit of a unit torque setpoint
    (``pidsum_limit`` 1000 x m_axis) and a PT1 D-term filter (PX4's ``AlphaFilter``), so that
    the two tunings are one problem in two sets of units."""
    text = BF_LOG.with_suffix(".toml").read_text()
    for old, new in (("pidsum_limit = 500", f"pidsum_limit = {1000 * MIX_PX4['roll']:.0f}"),
                     ("pidsum_limit_yaw = 400", "pidsum_limit_yaw = 1000"),
                     ("dterm_filter_type = 1", "dterm_filter_type = 0")):
        assert old in text
        text = text.replace(old, new)
    (tmp_path / "bf.toml").write_text(text)
    (tmp_path / "bf.csv").write_bytes(BF_LOG.read_bytes())
    return tmp_path / "bf.csv"


def px4_twin(tmp_path: Path, rate_scale: int = 1, source: Path = BF_LOG,
             dropout_s: tuple | None = None, extra: dict | None = None,
             omit: tuple = (), motors_more: int = 0) -> Path:
    """A PX4 v1.15 ULog with the signals and gains of ``source`` (every ``rate_scale``-th row,
    none inside ``dropout_s``; ``motors_more`` commanded motors besides the four)."""
    from quadtune.data.recording import load_recording
    from quadtune.firmware.betaflight import BF_SCALES
    from quadtune.model.geometry import get_layout

    rec = load_recording(source)
    df = rec.data.iloc[::rate_scale]
    if dropout_s is not None:
        df = df[(df["t"] < dropout_s[0]) | (df["t"] > dropout_s[1])]
    df = df.reset_index(drop=True)
    native = rec.meta["fc"]["native"]
    t_us = np.round(df["t"].to_numpy() * 1e6).astype(np.int64) + 1_000_000
    rad = np.pi / 180.0
    gyro = df[["p", "q", "r"]].to_numpy(float) * rad
    sp = df[["p_sp", "q_sp", "r_sp"]].to_numpy(float) * rad
    pidsum = np.column_stack([sum(df[c] for c in (f"term_{x}_{a}" for x in "pidf") if c in df)
                              for a in AXES])
    torque = pidsum / 1000.0 / np.array([MIX_PX4[a] for a in AXES])
    order = _px4_order()
    motors = df[[f"cmd_{j + 1}" for j in order]].to_numpy(float)
    motors = np.column_stack([motors] + [motors[:, :1]] * motors_more)
    topics = {
        "vehicle_attitude": ([("q", 4)], t_us, {"q": _attitude(df["t"].to_numpy(), gyro)}),
        "vehicle_angular_velocity": ([("xyz", 3)], t_us, {"xyz": gyro}),
        "vehicle_rates_setpoint": ([("roll", 1), ("pitch", 1), ("yaw", 1)], t_us,
                                   {"roll": sp[:, 0], "pitch": sp[:, 1], "yaw": sp[:, 2]}),
        "vehicle_torque_setpoint": ([("xyz", 3)], t_us, {"xyz": torque}),
        "actuator_motors": ([("control", 4 + motors_more)], t_us, {"control": motors}),
    }
    # torque setpoint per rad/s = PID sum per deg/s / 1000 / m_axis x 180 / pi
    params = {"IMU_DGYRO_CUTOFF": float(native["dterm_lowpass_hz"]),
              "IMU_GYRO_CUTOFF": float(native["gyro_lowpass_hz"]), "IMU_GYRO_RATEMAX": 1000,
              "CA_ROTOR_COUNT": 4, "SDLOG_PROFILE": 1 + 16}
    for axis, name in zip(AXES, ("MC_ROLLRATE", "MC_PITCHRATE", "MC_YAWRATE")):
        per = 1.0 / (1000.0 * MIX_PX4[axis] * rad)
        i_bf = BF_SCALES["i"] * (2.5 if axis == "yaw" else 1.0)
        params.update({f"{name}_P": native[f"p_{axis}"] * BF_SCALES["p"] * per,
                       f"{name}_I": native[f"i_{axis}"] * i_bf * per,
                       f"{name}_D": native[f"d_{axis}"] * BF_SCALES["d"] * per,
                       f"{name}_K": 1.0, f"{name}_FF": 0.0})
    params.update({"MC_ROLL_P": 6.5, "MC_PITCH_P": 6.5, "MC_YAW_P": 2.8, "MC_RR_INT_LIM": 0.3,
                   "MC_PR_INT_LIM": 0.3, "MC_YR_INT_LIM": 0.25})
    lay = get_layout("px4_quad_x")
    for i, ((x, y), spin) in enumerate(zip(lay.directions, lay.spins)):
        params.update({f"CA_ROTOR{i}_PX": 0.1 * x, f"CA_ROTOR{i}_PY": 0.1 * y,
                       f"CA_ROTOR{i}_KM": 0.05 * spin})
    params.update(extra or {})
    topics = {k: v for k, v in topics.items() if k not in omit}
    return write_ulog(tmp_path / f"px4_twin_{rate_scale}.ulg", topics, params)


# ---- tests ----------------------------------------------------------------------------------

def test_the_twin_ulog_imports_at_its_rate_with_the_torque_setpoint(tmp_path):
    pytest.importorskip("pyulog")
    from quadtune.flightlog.source import read_flight_log

    rec = read_flight_log(px4_twin(tmp_path))
    bf = pd.read_csv(BF_LOG)
    assert 1.0 / rec.dt == pytest.approx(500.0, rel=1e-3)       # the gyro's rate, >= 250 Hz
    fc = rec.meta["fc"]
    assert fc["firmware"] == "px4" and fc["firmware_version"] == "1.15.0"
    assert fc["native"]["CA_ROTOR0_KM"] == pytest.approx(0.05)
    t = rec.t + (rec.meta["recording"]["log_t0_us"] - 1_000_000) / 1e6   # on the log's clock
    assert np.allclose(rec.data["p"], np.interp(t, bf["t"], bf["p"]), atol=1e-3)
    pidsum = bf["term_p_roll"] + bf["term_i_roll"] + bf["term_d_roll"] + bf["term_f_roll"]
    assert np.allclose(rec.data["torque_roll"] * 1000 * MIX_PX4["roll"],
                       np.interp(t, bf["t"], pidsum), atol=1e-2)
    assert rec.meta["recording"]["topics"]["torque_setpoint"] == "vehicle_torque_setpoint.xyz"


def test_a_logging_dropout_is_a_gap_the_rate_fit_leaves_out(tmp_path):
    pytest.importorskip("pyulog")
    from quadtune.flightlog.source import read_flight_log
    from quadtune.identify.rate_inputs import flying_spans

    # longer than the rate fit's join_s (1 s): shorter silences are bridged like throttle cuts
    rec = read_flight_log(px4_twin(tmp_path, dropout_s=(2.0, 3.2)))
    t0 = (rec.meta["recording"]["log_t0_us"] - 1_000_000) / 1e6
    (before, after), = rec.meta["gaps"]                   # the gyro's and the motors' as one
    assert before + t0 == pytest.approx(2.0, abs=0.003)
    assert after + t0 == pytest.approx(3.2, abs=0.003)
    spans = [(rec.t[i0], rec.t[i1 - 1]) for i0, i1 in flying_spans(rec)]
    assert spans and not any(a < before + 0.01 and b > after - 0.01 for a, b in spans)


def test_px4_mix_moves_each_motor_as_the_adapter_documents():
    """u_axis per unit torque through the geometry of px4_quad_x: 0.7071 roll/pitch, 1 yaw."""
    from quadtune.firmware.px4 import ADAPTER

    px4 = ADAPTER.log
    assert [px4.motor_share({})[a] for a in AXES] == pytest.approx([MIX_PX4[a] for a in AXES])
    # the same from CA_ROTOR* of a quad X with 0.2 m arms (the mix normalises the size away)
    ca = {}
    for i, (x, y, km) in enumerate([(1, 1, 1), (-1, -1, 1), (1, -1, -1), (-1, 1, -1)]):
        ca.update({f"CA_ROTOR{i}_PX": 0.2 * x, f"CA_ROTOR{i}_PY": 0.2 * y,
                   f"CA_ROTOR{i}_KM": 0.05 * km})
    assert [px4.motor_share(ca)[a] for a in AXES] == pytest.approx([MIX_PX4[a] for a in AXES])


def test_a_slow_px4_log_is_refused_with_how_to_log_fast(tmp_path):
    pytest.importorskip("pyulog")
    from quadtune.flightlog.tune import tune_flight_log

    slow = px4_twin(tmp_path, rate_scale=10)                     # 50 Hz, PX4's default profile
    with pytest.raises(InputError, match="SDLOG_PROFILE") as err:
        tune_flight_log(slow, tmp_path / "out")
    assert err.value.field == "t" and "50 Hz" in str(err.value)


@pytest.mark.parametrize("extra, field, words", [
    ({"CA_ROTOR_COUNT": 6}, "CA_ROTOR_COUNT", "4-rotor"),
    ({"CA_ROTOR0_KM": -0.05}, "CA_ROTOR0_PX", "spinning CCW"),       # the props the other way
    ({"CA_ROTOR2_PX": -0.1}, "CA_ROTOR2_PX", "front-left"),
])
def test_a_px4_log_of_another_geometry_is_refused(tmp_path, extra, field, words):
    pytest.importorskip("pyulog")
    from quadtune.flightlog.tune import tune_flight_log

    with pytest.raises(InputError, match=words) as err:
        tune_flight_log(px4_twin(tmp_path, rate_scale=10, extra=extra), tmp_path / "out")
    assert err.value.field == field


def test_a_px4_log_is_not_written_as_a_betaflight_file(tmp_path):
    pytest.importorskip("pyulog")
    from quadtune.flightlog.tune import tune_flight_log

    with pytest.raises(InputError, match="px4 log") as err:
        tune_flight_log(px4_twin(tmp_path), tmp_path / "out", firmware="betaflight@4.5")
    assert err.value.field == "firmware"


@pytest.fixture(scope="module")
def twin_tune(tmp_path_factory):
    """``BF_LOG`` with PX4's limits and its PX4 twin (with the torque setpoint), each tuned
    from the log: (folder, Betaflight result, PX4 result) in ``folder / "bf"``, ``"px4"``."""
    pytest.importorskip("pyulog")
    from quadtune.flightlog.tune import tune_flight_log

    from quadtune.flightlog.prepare import prepare_log

    folder = tmp_path_factory.mktemp("twin")
    source = bf_as_px4_limits(folder)
    # one problem in two sets of units: both on the prediction-error fit's plant (the loop
    # fit's controller differs by design: Betaflight's as its logged terms flew it, PX4's as
    # its parameters say, no terms being logged)
    bf = tune_flight_log(source, folder / "bf", prepared=prepare_log(source, loop_fit=False))
    twin = px4_twin(folder, source=source)
    px4 = tune_flight_log(twin, folder / "px4", prepared=prepare_log(twin, loop_fit=False))
    return folder, bf, px4


@pytest.mark.slow
def test_px4_twin_finds_the_betaflight_plant_and_writes_px4_params_in_range(twin_tune):
    from quadtune.firmware.betaflight import ADAPTER as BETAFLIGHT
    from quadtune.firmware.px4 import ADAPTER

    folder, bf, px4 = twin_tune
    rb = json.loads((folder / "bf" / "report.json").read_text())
    rp = json.loads((folder / "px4" / "report.json").read_text())
    assert rp["firmware"] == "px4@1.15" and rp["log_rate_hz"] == pytest.approx(500, rel=1e-3)
    for axis in AXES:
        fb, fp = rb["rate_fit"]["axes"][axis], rp["rate_fit"]["axes"][axis]
        # the same motors and gyro (float32 in the ULog): the same plant per unit axis command
        # (up to the yaw command's sign: the Betaflight fit may read the props' direction from
        # the yaw PID terms, then its k_mix changes sign with it)
        sign = math.copysign(1.0, rp["axes"][axis]["k_mix"] * rb["axes"][axis]["k_mix"])
        assert sign == 1.0 or axis == "yaw"
        for name, s in (("b", sign), ("tau", 1.0), ("d", 1.0)):
            assert s * fp["parameters"][name]["value"] == pytest.approx(
                fb["parameters"][name]["value"], rel=1e-4, abs=1e-6), (axis, name)
        # the controller units are the same motor differential (PID sum; 1000 m_axis torque
        # setpoint), so the same mixer ratio is measured through the converted torque setpoint
        assert sign * rp["axes"][axis]["k_mix"] == pytest.approx(rb["axes"][axis]["k_mix"],
                                                                 rel=1e-4)
        assert rp["axes"][axis]["validation"]["credible"] == rb["axes"][axis]["validation"][
            "credible"]
    # the same tuning problem in other units: the flown gains, read from MC_*RATE_*, make the
    # same loop (its ITAE over the same corners); what the Betaflight tuning achieves the PX4
    # one does too (its units are finer than Betaflight's whole ones, whose rounding can cost
    # the last fraction of a degree of margin); the optimum is as good and its P the same up
    # to the rounding and the optimiser's path (over a flat optimum on yaw)
    tuned = [axis for axis in AXES if "tune" in rb["axes"][axis]]
    assert {"roll", "pitch"} <= set(tuned)        # the twin's plant is positive on both
    for axis in AXES:
        assert ("tune" in rb["axes"][axis]) == ("tune" in rp["axes"][axis]), axis
        if axis not in tuned:
            continue                              # a plant gain not positive on both: refused
        tb, tp = rb["axes"][axis]["tune"], rp["axes"][axis]["tune"]
        assert tp["itae_flown"] == pytest.approx(tb["itae_flown"], rel=1e-3), axis
        assert all(tp["checks"][k] for k, ok in tb["checks"].items() if ok), axis
        assert tp["itae_worst"] == pytest.approx(tb["itae_worst"], rel=0.15), axis
        per = 1000.0 * MIX_PX4[axis] * math.pi / 180.0       # PID sum per deg/s / PX4 per rad/s
        k = rp["file_values"][f"MC_{axis.upper()}RATE_K"]
        p_px4 = k * rp["file_values"][f"MC_{axis.upper()}RATE_P"]
        p_bf = rb["proposed_native"][axis]["p"] * BETAFLIGHT.log.scales(
            {}, axis)["p"] / per
        assert p_px4 == pytest.approx(p_bf, rel=0.2), axis
    # every written value is a PX4 parameter of v1.14/v1.15's metadata, inside its range
    specs = {s.name: s for a in AXES for s in ADAPTER.specs(a).values()}
    values = rp["file_values"]
    assert values and {f"{r}_{t}" for r in ("MC_ROLLRATE", "MC_PITCHRATE", "MC_YAWRATE")
                       for t in ("P", "I", "D", "K")} <= set(values)
    # what the log cannot identify is kept from the log: angle P, integrator limits
    for name, flown in (("MC_ROLL_P", 6.5), ("MC_YAW_P", 2.8), ("MC_RR_INT_LIM", 0.3),
                        ("MC_YR_INT_LIM", 0.25)):
        assert values[name] == pytest.approx(flown, rel=1e-5), name
    # the D cutoff is tuned against the same gyro noise: PX4's one IMU_DGYRO_CUTOFF is the
    # cutoff of every axis' proposal, as Betaflight's one dterm_lpf1 is the twin's
    cut = {a: rp["axes"][a]["tune"]["d_filter"][0][1] for a in tuned}
    assert len(set(cut.values())) == 1 and values["IMU_DGYRO_CUTOFF"] == cut["roll"]
    assert cut["roll"] == pytest.approx(rb["axes"]["roll"]["tune"]["d_filter"][0][1], rel=0.02)
    for name, value in values.items():
        spec = specs.get(name)
        if spec is None:
            # imu_gyro_parameters: both cutoffs 0..1000 Hz; the gyro cutoff pins the one flown
            assert name in ("IMU_DGYRO_CUTOFF", "IMU_GYRO_CUTOFF") and 0 < value <= 1000
            continue
        assert spec.minimum is None or value >= spec.minimum - 1e-9, name
        assert spec.maximum is None or value <= spec.maximum + 1e-9, name
    # the same verdict rules: a refused Betaflight fit is a refused PX4 fit
    assert _marked(px4)
    if bf.verdict == "DO NOT FLASH" and any("does not beat" in r for r in bf.reasons):
        assert px4.verdict == "DO NOT FLASH"
    if px4.verdict == "FLASH":
        text = px4.files["fc_file"].read_text()
        assert px4.files["fc_file"].name == "px4.params" and "MC_ROLLRATE_P" in text


@pytest.mark.slow
def test_without_a_torque_setpoint_the_mix_scales_the_gains(twin_tune, tmp_path):
    """Motor outputs only: the controller units come from PX4's mix (axis command 1 per unit);
    the twin with the torque setpoint is the one tuned above (``twin_tune``)."""
    from quadtune.flightlog.tune import tune_flight_log

    folder, _, with_torque = twin_tune
    ulg = px4_twin(tmp_path, source=folder / "bf.csv", omit=("vehicle_torque_setpoint",))
    without = tune_flight_log(ulg, tmp_path / "b")
    ra = json.loads((folder / "px4" / "report.json").read_text())
    rb = json.loads((tmp_path / "b" / "report.json").read_text())
    for axis in AXES:
        assert rb["axes"][axis]["k_mix"] == 1.0
        # the logged mixer passes ~98 % of the output (Betaflight's airmode and clipping)
        assert abs(ra["axes"][axis]["k_mix"]) == pytest.approx(1.0, abs=0.05)
    assert _marked(without)
    assert with_torque.verdict in ("FLASH", "DO NOT FLASH")


def _marked(result) -> bool:
    """The FC file (written when every axis was tuned) says DO NOT FLASH exactly when the
    verdict does; without every axis tuned there is no file and no FLASH."""
    if "fc_file" not in result.files:
        return result.verdict == "DO NOT FLASH"
    return ("DO NOT FLASH" in result.files["fc_file"].read_text()) == (result.verdict != "FLASH")
