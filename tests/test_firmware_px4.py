"""PX4: the adapter's normalisation against a real v1.15 SITL log, and the written file against a
rate loop re-implemented here from PX4's source (rate_control.cpp, ControlAllocationPseudoInverse)."""

import numpy as np
import pytest

from conftest import shared_data
from quadtune.model import AXES, Gains
from quadtune.firmware.propose import physical_gains_of, propose

LOG = shared_data() / "px4_ulog" / "sample_px4_events.ulg"


def _px4_mix(pos_xy, km):
    """Independent copy of PX4's allocator: pinv of the effectiveness, normalise_rpy."""
    n = len(km)
    b = np.zeros((6, n))
    for i, ((x, y), k) in enumerate(zip(pos_xy, km)):
        r, a = np.array([x, y, 0.0]), np.array([0.0, 0.0, -1.0])
        b[0:3, i] = np.cross(r, a) - k * a
        b[3:6, i] = a
    m = np.linalg.pinv(b)
    s = np.sqrt(max(m[:, 0] @ m[:, 0], m[:, 1] @ m[:, 1]) / (n / 2))
    return np.column_stack([m[:, 0] / s, m[:, 1] / s, m[:, 2] / m[:, 2].max()])


@pytest.mark.skipif(not LOG.is_file(), reason="needs ../shared/data/px4_ulog")
def test_allocation_slopes_match_the_log_within_2_percent(paper_vehicle):
    """actuator_motors regressed on vehicle_torque_setpoint (armed, 0.05 < u < 0.95): every
    slope equals the adapter's mix from the log's CA_ROTOR* (the research run found 1e-8)."""
    pyulog = pytest.importorskip("pyulog")
    from quadtune.firmware.px4 import ADAPTER

    u = pyulog.ULog(str(LOG))
    params = u.initial_parameters
    norm = ADAPTER.normalisation(paper_vehicle, "1.15", params=params)
    topics = {d.name: d.data for d in u.data_list if d.multi_id == 0}
    mot, tq, th = topics["actuator_motors"], topics["vehicle_torque_setpoint"], \
        topics["vehicle_thrust_setpoint"]
    armed = topics["actuator_armed"]
    t = mot["timestamp"].astype(float)
    x = np.column_stack([np.interp(t, tq["timestamp"], tq[f"xyz[{k}]"]) for k in range(3)]
                        + [np.interp(t, th["timestamp"], th["xyz[2]"]), np.ones_like(t)])
    n = int(params["CA_ROTOR_COUNT"])
    y = np.column_stack([mot[f"control[{i}]"] for i in range(n)])
    ok = (np.interp(t, armed["timestamp"], armed["armed"].astype(float)) > 0.5)
    ok &= np.all(np.isfinite(y), 1) & np.all((y > 0.05) & (y < 0.95), 1) & (x[:, 3] < -0.05)
    idx = np.searchsorted(tq["timestamp"], t).clip(1, len(tq["timestamp"]) - 1)
    ok &= np.minimum(abs(tq["timestamp"][idx] - t), abs(tq["timestamp"][idx - 1] - t)) < 5000
    assert ok.sum() > 50
    coef, *_ = np.linalg.lstsq(x[ok], y[ok], rcond=None)
    slopes = coef[:3].T                     # motors x (roll, pitch, yaw)
    assert np.allclose(slopes, norm.motor_mix, rtol=0.02, atol=0.02 * 0.5)
    # and the mix matches an independent copy of the allocator
    pos = [(params[f"CA_ROTOR{i}_PX"], params[f"CA_ROTOR{i}_PY"]) for i in range(n)]
    km = [params[f"CA_ROTOR{i}_KM"] for i in range(n)]
    assert np.allclose(_px4_mix(pos, km), norm.motor_mix, atol=1e-3)


def _read_qgc(text):
    out = {}
    for line in text.splitlines():
        if line and not line.startswith("#"):
            _, _, name, value, kind = line.split("\t")
            out[name] = float(value)
    return out


def _px4_rate_loop(p, axis, error, meas_rate_slope, dt=0.0025, steps=400):
    """rate_control.cpp: torque = K (P e + int K I e - D omega_dot) + FF sp, returning
    (first-step P output, integrator after ``steps``, D output for a measured ramp)."""
    r = {"roll": "MC_ROLLRATE", "pitch": "MC_PITCHRATE", "yaw": "MC_YAWRATE"}[axis]
    k = p[f"{r}_K"]
    integ = 0.0
    for _ in range(steps):
        integ += k * p[f"{r}_I"] * error * dt
    return k * p[f"{r}_P"] * error, integ, -k * p[f"{r}_D"] * meas_rate_slope


@pytest.mark.parametrize("name", ["paper_x", "racer_5in"])
def test_file_torque_per_error_matches_the_gains_within_1_percent(name, paper_vehicle):
    from conftest import ROOT
    from quadtune.model import load_vehicle

    v = load_vehicle(ROOT / "datasets" / "vehicles" / f"{name}.toml")
    g = Gains.from_dict(v.fc["gains"])
    f = propose(v, g, "px4@1.15")
    p = _read_qgc(f.text)
    p_xy = v.physical_params().rotor_xy
    spins = v.physical_params().spins
    mix = _px4_mix(p_xy, v.motor.c_m * spins)
    d_t = v.motor.thrust_max - v.motor.thrust_min
    lever = np.vstack([-p_xy[:, 1], p_xy[:, 0], v.motor.c_m * spins]) * d_t
    flown = physical_gains_of(f)
    e, a, t_int = 0.3, 2.0, 400 * 0.0025
    for k, axis in enumerate(AXES):
        tau = (lever @ mix)[k, k]   # N m per unit torque setpoint
        p_out, i_out, d_out = _px4_rate_loop(p, axis, e, a)
        ga = getattr(g, axis)
        assert p_out * tau / e == pytest.approx(ga.rate_p, rel=0.01)
        assert i_out * tau / (e * t_int) == pytest.approx(ga.rate_i, rel=0.01)
        assert -d_out * tau / a == pytest.approx(ga.rate_d, rel=0.01, abs=1e-12)
        assert getattr(flown, axis).rate_p == pytest.approx(ga.rate_p, rel=1e-5)


def test_k_brings_p_into_range(paper_vehicle):
    """Yaw P = 0.6 N m s/rad needs 1.17 per unit setpoint (max 0.6): K takes the excess."""
    g = Gains.from_dict(paper_vehicle.fc["gains"])
    f = propose(paper_vehicle, g, "px4@1.15")
    v = f.values()
    assert f.problems == ()
    assert v["MC_YAWRATE_K"] > 1 and v["MC_YAWRATE_P"] <= 0.6
    assert v["MC_ROLLRATE_K"] == 1.0
    assert "MC_YAW_TQ_CUTOFF" not in v
    assert propose(paper_vehicle, g, "px4@1.16").values()["MC_YAW_TQ_CUTOFF"] == 0.0
    assert "param set MC_ROLLRATE_P" in f.extra_files["px4_param_set.txt"]


def test_quad_x_normalisation_is_not_half_range(paper_vehicle):
    """PX4 moves each quad-X motor 0.7071 per unit roll/pitch and 1 per unit yaw."""
    from quadtune.firmware.propose import normalisation

    n = normalisation(paper_vehicle, "px4@1.15")
    assert np.allclose(abs(n.motor_mix[:, :2]), np.sqrt(0.5), atol=1e-9)
    assert np.allclose(abs(n.motor_mix[:, 2]), 1.0)
    d, span = paper_vehicle.arm_length, 8.0
    assert n.torque_per_command["roll"] == pytest.approx(2 * d * span)
    assert n.torque_per_command["yaw"] == pytest.approx(4 * 0.016 * span)
