"""The FC loop closed around the plant: step response, saturation, derivatives, compilation."""


import casadi as ca
import numpy as np
import pytest

from quadtune.model import FCConfig, Gains, ModelOptions, ClosedLoop, OUTPUT_NAMES, Payload
from quadtune.stand.simulate import simulate_setpoints


def _setup(vehicle, n=2000, pitch=12.0, roll=0.0, yaw=0.0, start=250):
    p = vehicle.physical_params()
    g = Gains.from_dict(vehicle.fc["gains"])
    fc = FCConfig.from_vehicle(vehicle)
    sp = np.zeros((n, 4))
    sp[:, 3] = p.mass * p.g
    sp[start:, :3] = np.radians([roll, pitch, yaw])
    return p, g, fc, sp


def _col(res, name):
    return res["y"][:, OUTPUT_NAMES.index(name)]


def test_pitch_step_settles_at_12_deg_with_default_gains(paper_vehicle):
    res = simulate_setpoints(paper_vehicle, {"pitch": 12.0}, 4.0)
    pitch = res["pitch"]
    assert pitch[-1] == pytest.approx(12.0, abs=0.05)
    assert pitch.max() < 12.0 * 1.15  # bounded overshoot
    t = res["t"]
    outside = np.abs(pitch - 12.0) > 0.02 * 12.0
    settle = t[np.nonzero(outside)[0][-1]] - 0.5
    assert settle < 2.0
    assert np.abs(res["roll"]).max() < 1e-9 and np.abs(res["yaw"]).max() < 1e-9
    # motors within their limits, commands in 0..1
    for i in range(1, 5):
        assert 0 < res[f"thrust_{i}"].min() and res[f"thrust_{i}"].max() < 8
        assert 0 <= res[f"cmd_{i}"].min() and res[f"cmd_{i}"].max() <= 1


def test_all_axes_track(paper_vehicle):
    res = simulate_setpoints(paper_vehicle, {"roll": -8.0, "pitch": 5.0, "yaw": 2.0}, 6.0)
    assert res["roll"][-1] == pytest.approx(-8.0, abs=0.05)
    assert res["pitch"][-1] == pytest.approx(5.0, abs=0.05)
    assert res["yaw"][-1] == pytest.approx(2.0, abs=0.05)


def test_heavier_payload_slows_the_response(paper_vehicle):
    nominal = simulate_setpoints(paper_vehicle, {"pitch": 12.0}, 1.5)
    heavy = simulate_setpoints(paper_vehicle, {"pitch": 12.0}, 1.5,
                               payload=Payload(0.4, (0.0, 0.0, 0.0), (0.2, 0.2, 0.05)))
    k = np.searchsorted(nominal["t"], 0.7)
    assert heavy["pitch"][k] < nominal["pitch"][k]


def test_saturation_keeps_motors_in_range_attitude_first(paper_vehicle):
    from quadtune.model.controller import mix
    from quadtune.model.geometry import mixer_matrix

    p = paper_vehicle.physical_params()
    m = ca.DM(mixer_matrix(p.allocation()))
    # a torque demand beyond authority: thrusts stay in range and the torque direction is kept
    torque = ca.DM([3.0, 0.0, 0.0])
    t = np.asarray(ca.evalf(mix(m, p.mass * p.g, torque, 0.0, 8.0))).ravel()
    assert t.min() >= 0 and t.max() <= 8
    w = p.allocation() @ t
    assert w[1] > 1.0 and abs(w[2]) < 1e-9 and abs(w[3]) < 1e-9
    # collective gives way before attitude: at full throttle the roll torque is still delivered
    small = ca.DM([0.3, 0.0, 0.0])
    t = np.asarray(ca.evalf(mix(m, 40.0, small, 0.0, 8.0))).ravel()
    assert t.max() == pytest.approx(8.0)
    assert (p.allocation() @ t)[1] == pytest.approx(0.3, rel=1e-9)


def test_integrator_clamp_limits_windup(paper_vehicle):
    # hold the vehicle off its setpoint with a motor gain error: the integrator saturates
    p, g, fc, sp = _setup(paper_vehicle, n=3000, pitch=0.0)
    p = p.with_values(gain_1=0.7)
    loop = ClosedLoop()
    x = loop.simulate(p, g, fc, sp)["x"]
    integ = x[:, loop.state_names.index("int_roll")]
    assert np.abs(integ).max() <= fc.i_limit[0] + 1e-12


def test_gradients_match_finite_differences(paper_vehicle):
    p, g, fc, sp = _setup(paper_vehicle, n=400, start=50)
    loop = ClosedLoop()
    f = loop.rollout(400)
    x0 = loop.initial_state(p)
    gs, ps = ca.MX.sym("g", 18), ca.MX.sym("p", len(p.to_vector()))
    _, y = f(x0, sp.T, ps, gs, fc.to_vector())
    cost = ca.sumsqr(y[1, :] - sp[:, 1].reshape(1, -1))
    grad = ca.Function("grad", [ps, gs], [ca.gradient(cost, gs), ca.gradient(cost, ps)])
    cost_f = ca.Function("cost", [ps, gs], [cost])
    gv, pv = g.to_vector(), p.to_vector()
    dg, dp = (np.asarray(v).ravel() for v in grad(pv, gv))
    for i in (1, 2, 3, 7):  # pitch angle_p, rate_p, rate_i, rate_d
        i += 6
        h = 1e-6 * max(1.0, abs(gv[i]))
        e = np.zeros(18)
        e[i] = h
        fd = (float(cost_f(pv, gv + e)) - float(cost_f(pv, gv - e))) / (2 * h)
        assert dg[i] == pytest.approx(fd, rel=1e-4, abs=1e-10)
    from quadtune.model import PARAM_NAMES

    k = PARAM_NAMES.index("iyy")
    h = 1e-7
    e = np.zeros(len(pv))
    e[k] = h
    fd = (float(cost_f(pv + e, gv)) - float(cost_f(pv - e, gv))) / (2 * h)
    assert dp[k] == pytest.approx(fd, rel=1e-4)


def test_compiled_equals_plain_and_falls_back(paper_vehicle, monkeypatch):
    p, g, fc, sp = _setup(paper_vehicle, n=500, roll=4.0, yaw=2.0, start=50)
    loop = ClosedLoop()
    plain = loop.simulate(p, g, fc, sp)
    comp = loop.simulate(p, g, fc, sp, compiled=True)
    assert np.abs(plain["y"] - comp["y"]).max() < 1e-9
    # loading the library must not switch the process to flush-to-zero (subnormals survive)
    tiny = float(np.float64(5e-324)) * 2.0
    assert tiny != 0.0
    monkeypatch.setenv("CC", "no-such-compiler-quadtune")
    fallback = ClosedLoop()
    with pytest.warns(RuntimeWarning, match="no C compiler"):
        res = fallback.simulate(p, g, fc, sp, compiled=True)
    assert np.array_equal(res["y"], plain["y"])


def test_smooth_saturation_close_to_hard(paper_vehicle):
    p, g, fc, sp = _setup(paper_vehicle, n=1000, pitch=10.0, start=50)
    hard = ClosedLoop().simulate(p, g, fc, sp)
    smooth = ClosedLoop(ModelOptions(saturation="smooth")).simulate(p, g, fc, sp)
    assert np.degrees(np.abs(_col(hard, "pitch") - _col(smooth, "pitch")).max()) < 0.05


def test_delay_slows_response(paper_vehicle):
    p, g, fc, sp = _setup(paper_vehicle, n=600, start=50)
    loop = ClosedLoop(ModelOptions(delay_steps=10))
    fast = loop.simulate(p, g, fc, sp)
    slow = loop.simulate(p.with_values(delay=0.015), g, fc, sp)
    # the first motor response comes 0.015 s = 7.5 periods later
    t1 = np.abs(_col(fast, "thrust_1") - _col(fast, "thrust_1")[0])
    t2 = np.abs(_col(slow, "thrust_1") - _col(slow, "thrust_1")[0])
    first = lambda d: np.argmax(d > 1e-6)  # noqa: E731
    assert first(t2) - first(t1) in (7, 8)


def test_fc_rate_mismatch_is_an_error(paper_vehicle):
    from quadtune.model import InputError

    p, g, fc, sp = _setup(paper_vehicle, n=10)
    with pytest.raises(InputError, match="loop rate"):
        ClosedLoop(ModelOptions(loop_rate_hz=1000.0)).simulate(p, g, fc, sp)
