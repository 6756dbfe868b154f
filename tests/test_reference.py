"""The CasADi model against the independent numpy reference (``tests/reference_numpy.py``)."""

from __future__ import annotations

import math
from pathlib import Path

import casadi as ca
import numpy as np
import pytest

import quadtune.model as model
from quadtune.model import controller as ctl
from quadtune.model import dynamics as dyn
from quadtune.model.closed_loop import OUTPUT_NAMES, ClosedLoop, ModelOptions
from quadtune.model.compile import compiler_available
from quadtune.model.dynamics import RIGID_BODY_STATES
from quadtune.model.params import PARAM_NAMES

from tests import reference_numpy as ref

ROOT = Path(__file__).resolve().parents[1]
VEHICLE = ROOT / "datasets" / "vehicles" / "paper_x.toml"

TOL_SIM = 1e-9  # absolute, rad / rad/s / N
ANGLES = [OUTPUT_NAMES.index(n) for n in ("roll", "pitch", "yaw")]
RATES = [OUTPUT_NAMES.index(n) for n in ("p", "q", "r")]
THRUSTS = [OUTPUT_NAMES.index(f"thrust_{i}") for i in range(1, 5)]
CMDS = [OUTPUT_NAMES.index(f"cmd_{i}") for i in range(1, 5)]

N_STEPS = 2000  # 4 s at 500 Hz


# ------------------------------------------------------------------------------------------
# fixtures
# ------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def vehicle():
    return model.load_vehicle(VEHICLE)


@pytest.fixture(scope="module")
def params(vehicle):
    return vehicle.physical_params()


@pytest.fixture(scope="module")
def gains(vehicle):
    return model.Gains.from_dict(vehicle.fc["gains"])


@pytest.fixture(scope="module")
def fc(vehicle):
    return model.FCConfig.from_vehicle(vehicle)


def _pitch_step_setpoints(params, n=N_STEPS, dt=0.002):
    """12 deg pitch step at 0.5 s, back to 0 at 3 s; 2 deg roll at 1 s; 5 deg yaw at 1.5 s."""
    t = np.arange(n) * dt
    sp = np.zeros((n, 4))
    sp[:, 3] = params.mass * params.g
    sp[(t >= 0.5) & (t < 3.0), 1] = math.radians(12.0)
    sp[t >= 1.0, 0] = math.radians(2.0)
    sp[t >= 1.5, 2] = math.radians(5.0)
    return sp


@pytest.fixture(scope="module")
def setpoints(params):
    return _pitch_step_setpoints(params)


@pytest.fixture(scope="module")
def reference_default(params, gains, fc, setpoints):
    return ref.closed_loop_simulate(params.to_vector(), gains.to_vector(), fc.to_vector(),
                                    setpoints, None, ModelOptions())


def _compare(res, Y, X, label):
    """Max abs differences of angles, rates, thrusts; assert all within TOL_SIM."""
    y = res["y"]
    assert y.shape == Y.shape, label
    d_ang = float(np.max(np.abs(y[:, ANGLES] - Y[:, ANGLES])))
    d_rate = float(np.max(np.abs(y[:, RATES] - Y[:, RATES])))
    d_thr = float(np.max(np.abs(y[:, THRUSTS] - Y[:, THRUSTS])))
    d_all = float(np.max(np.abs(y - Y)))
    d_x = float(np.max(np.abs(res["x"] - X)))
    print(f"{label}: angles {d_ang:.2e} rad, rates {d_rate:.2e} rad/s, thrusts {d_thr:.2e} N, "
          f"all outputs {d_all:.2e}, states {d_x:.2e}")
    assert d_ang < TOL_SIM, (label, d_ang)
    assert d_rate < TOL_SIM, (label, d_rate)
    assert d_thr < TOL_SIM, (label, d_thr)
    assert d_all < TOL_SIM, (label, d_all)
    assert d_x < TOL_SIM, (label, d_x)


def _run_both(params, gains, fc, setpoints, options, compiled=False, x0=None):
    res = ClosedLoop(options).simulate(params, gains, fc, setpoints, x0=x0, compiled=compiled)
    Y, X = ref.closed_loop_simulate(params.to_vector(), gains.to_vector(), fc.to_vector(),
                                    setpoints, x0, options)
    return res, Y, X


# ------------------------------------------------------------------------------------------
# (1) rigid-body derivative
# ------------------------------------------------------------------------------------------
def _random_params(params, rng, full_inertia):
    changes = dict(
        mass=rng.uniform(0.8, 2.5),
        ixx=rng.uniform(0.01, 0.06), iyy=rng.uniform(0.01, 0.06), izz=rng.uniform(0.02, 0.1),
        c_m=rng.uniform(0.005, 0.03), k_thrust=rng.uniform(5e-6, 3e-5),
        j_rotor=rng.uniform(1e-5, 5e-4), drag=rng.uniform(0.0, 0.5), g=rng.uniform(9.7, 9.9),
    )
    for i in range(1, 5):  # rotors moved off the symmetric X (cg offset, unequal arms)
        changes[f"rx_{i}"] = params.to_dict()[f"rx_{i}"] * rng.uniform(0.8, 1.2)
        changes[f"ry_{i}"] = params.to_dict()[f"ry_{i}"] * rng.uniform(0.8, 1.2)
    if full_inertia:
        changes.update(ixy=rng.uniform(-2e-3, 2e-3), ixz=rng.uniform(-2e-3, 2e-3),
                       iyz=rng.uniform(-2e-3, 2e-3))
    return params.with_values(**changes).to_vector()


@pytest.mark.parametrize("translation", [True, False])
@pytest.mark.parametrize("rotational", ["paper", "newton_euler"])
def test_rigid_body_rhs_matches_reference(params, rotational, translation):
    xs = ca.SX.sym("x", len(RIGID_BODY_STATES))
    ts = ca.SX.sym("t", 4)
    ps = ca.SX.sym("p", len(PARAM_NAMES))
    f = ca.Function("f", [xs, ts, ps],
                    [dyn.rigid_body_rhs(xs, ts, dyn.ParamView(ps), rotational=rotational,
                                        translation=translation)])
    rng = np.random.default_rng(12345)
    worst = 0.0
    for _ in range(300):
        pv = _random_params(params, rng, full_inertia=(rotational == "newton_euler"))
        x = np.concatenate([
            rng.normal(0.0, 5.0, 3),          # position
            rng.normal(0.0, 3.0, 3),          # velocity
            rng.uniform(-1.2, 1.2, 2),        # roll, pitch (away from gimbal lock)
            rng.uniform(-math.pi, math.pi, 1),  # yaw
            rng.normal(0.0, 3.0, 3),          # rates
        ])
        thrust = rng.uniform(0.0, 8.0, 4)
        got = np.array(f(x, thrust, pv)).ravel()
        want = ref.rigid_body_rhs(x, thrust, pv, rotational, translation)
        # relative to the size of the derivative vector (components can cancel to ~0)
        err = float(np.max(np.abs(got - want)) / max(np.max(np.abs(want)), 1e-300))
        worst = max(worst, err)
        assert err < 1e-12, (rotational, translation, x, thrust, got, want)
        if not translation:
            assert np.all(got[:6] == 0.0)
    print(f"rigid_body_rhs {rotational} translation={translation}: max rel diff {worst:.2e}")


def test_torque_free_body_conserves_momentum_and_energy(params):
    """Physics check independent of both codes: with no thrust (no torque, no rotor momentum)
    the newton_euler body keeps its world-frame angular momentum ``R I w`` and its kinetic
    energy; this exercises the full-inertia Euler equation and the Euler kinematics together."""
    pv = params.with_values(ixx=0.02, iyy=0.035, izz=0.05, ixy=1.5e-3, ixz=-2e-3,
                            iyz=1e-3).to_vector()
    xs = ca.SX.sym("x", len(RIGID_BODY_STATES))
    ps = ca.SX.sym("p", len(PARAM_NAMES))
    rhs = dyn.rigid_body_rhs(xs, ca.DM.zeros(4), dyn.ParamView(ps), rotational="newton_euler",
                             translation=False)
    f = ca.Function("f", [xs, ps], [rhs])
    step = ca.Function("step", [xs, ps], [dyn.rk4(lambda x, _: f(x, ps), xs, 0, 1e-3, 1)])
    I = ref.Params(pv).inertia()
    ang = [RIGID_BODY_STATES.index(n) for n in ("roll", "pitch", "yaw")]
    rat = [RIGID_BODY_STATES.index(n) for n in ("p", "q", "r")]

    def invariants(x):
        R = ref.rotation_matrix(*x[ang])
        w = x[rat]
        return R @ (I @ w), 0.5 * w @ I @ w

    x = np.zeros(len(RIGID_BODY_STATES))
    x[ang] = [0.2, -0.3, 0.5]
    x[rat] = [2.0, -0.6, 1.5]  # tumbling about no principal axis
    L0, E0 = invariants(x)
    max_pitch = 0.0
    for _ in range(1500):  # 1.5 s; pitch stays away from +-90 deg for this start
        x = np.array(step(x, pv)).ravel()
        max_pitch = max(max_pitch, abs(x[ang[1]]))
        L, E = invariants(x)
        assert np.max(np.abs(L - L0)) < 1e-8 * np.max(np.abs(L0))
        assert abs(E - E0) < 1e-8 * E0
    assert max_pitch < 1.3


def test_rotation_matrix_matches_eq4():
    """Our Z-Y-X product equals the paper's eq. (4) and ``model.dynamics.rotation_matrix``."""
    a = ca.SX.sym("a", 3)
    f = ca.Function("R", [a], [dyn.rotation_matrix(a[0], a[1], a[2])])
    rng = np.random.default_rng(7)
    for _ in range(50):
        phi, th, psi = rng.uniform(-math.pi, math.pi, 3)
        cf, sf, ct, st, cp, sp = (math.cos(phi), math.sin(phi), math.cos(th), math.sin(th),
                                  math.cos(psi), math.sin(psi))
        eq4 = np.array([
            [cp * ct, cp * st * sf - sp * cf, cp * st * cf + sp * sf],
            [sp * ct, sp * st * sf + cp * cf, sp * st * cf - sf * cp],
            [-st, ct * sf, ct * cf],
        ])
        R = ref.rotation_matrix(phi, th, psi)
        assert np.allclose(R, eq4, atol=1e-14, rtol=0)
        assert np.allclose(np.array(f([phi, th, psi])), R, atol=1e-14, rtol=0)


# ------------------------------------------------------------------------------------------
# mixer
# ------------------------------------------------------------------------------------------
def test_mix_matches_reference(fc):
    M = ca.SX.sym("M", 4, 4)
    thr = ca.SX.sym("thr")
    tq = ca.SX.sym("tq", 3)
    lo = ca.SX.sym("lo")
    hi = ca.SX.sym("hi")
    f = ca.Function("mix", [M, thr, tq, lo, hi], [ctl.mix(M, thr, tq, lo, hi)])
    rng = np.random.default_rng(3)
    n_scaled = n_clipped = 0
    for k in range(2000):
        mixer = fc.mixer.copy()
        if k % 2:  # a mixer with unequal collective column (e.g. a shifted cg)
            mixer = mixer * (1.0 + 0.3 * rng.uniform(-1.0, 1.0, (4, 4)))
        throttle = rng.uniform(-5.0, 40.0)
        torque = rng.normal(0.0, 1.0, 3) * rng.choice([0.01, 0.1, 1.0, 3.0])
        t_min, t_max = rng.uniform(0.0, 1.0), rng.uniform(5.0, 10.0)
        got = np.array(f(mixer, throttle, torque, t_min, t_max)).ravel()
        want = ref.mix(mixer, throttle, torque, t_min, t_max)
        assert np.max(np.abs(got - want)) < 1e-12, (mixer, throttle, torque, t_min, t_max)
        assert np.all(got >= t_min - 1e-12) and np.all(got <= t_max + 1e-12)
        d = mixer[:, 1:] @ torque
        n_scaled += int(d.max() - d.min() > t_max - t_min)
        n_clipped += int(np.any(np.isclose(got, t_min)) or np.any(np.isclose(got, t_max)))
    assert n_scaled > 100 and n_clipped > 500  # the saturation branches were exercised


# ------------------------------------------------------------------------------------------
# (2) closed loop
# ------------------------------------------------------------------------------------------
def test_closed_loop_default(params, gains, fc, setpoints, reference_default):
    res = ClosedLoop(ModelOptions()).simulate(params, gains, fc, setpoints)
    Y, X = reference_default
    _compare(res, Y, X, "default")
    # sanity: the step was followed (the loop is not trivially at rest)
    t = res["t"]
    pitch = res["y"][:, ANGLES[1]]
    assert abs(math.degrees(pitch[np.searchsorted(t, 2.9)]) - 12.0) < 0.5
    assert abs(math.degrees(res["y"][-1, ANGLES[2]]) - 5.0) < 0.5


@pytest.mark.slow
def test_closed_loop_newton_euler(params, gains, fc, setpoints):
    _compare(*_run_both(params, gains, fc, setpoints, ModelOptions(rotational="newton_euler")),
             "newton_euler")


@pytest.mark.slow
def test_closed_loop_substeps(params, gains, fc, setpoints):
    _compare(*_run_both(params, gains, fc, setpoints, ModelOptions(n_substeps=3)), "n_substeps=3")


def test_closed_loop_delay(params, gains, fc, setpoints, reference_default):
    p = params.with_values(delay=0.005)  # 2.5 FC periods: interpolated between buf_2 and buf_3
    res, Y, X = _run_both(p, gains, fc, setpoints, ModelOptions(delay_steps=3))
    _compare(res, Y, X, "delay_steps=3, delay=5 ms")
    # the delay changes the response (so the buffer is really in the loop)
    assert np.max(np.abs(Y[:, ANGLES] - reference_default[0][:, ANGLES])) > 1e-3


def _flip_d_state(X, loop):
    """The model stores PT1(w - w_sp) for D on error, the reference PT1(w_sp - w)."""
    X = X.copy()
    for n in ("lpf_p", "lpf_q", "lpf_r"):
        X[:, loop.state_names.index(n)] *= -1
    return X


def test_closed_loop_d_on_error(params, gains, fc, setpoints, reference_default):
    opts = ModelOptions(d_term="error")
    res, Y, X = _run_both(params, gains, fc, setpoints, opts)
    _compare(res, Y, _flip_d_state(X, ClosedLoop(opts)), "D on error")
    # D on the error kicks at a setpoint step: the torque right after the pitch step differs
    k = int(np.searchsorted(res["t"], 0.5)) + 1
    torque_pitch = OUTPUT_NAMES.index("torque_pitch")
    assert abs(Y[k, torque_pitch] - reference_default[0][k, torque_pitch]) > 1e-3


def test_closed_loop_yaw_torque_filter(params, gains, fc, setpoints, reference_default):
    opts = ModelOptions(yaw_torque_cutoff_hz=2.0)
    res, Y, X = _run_both(params, gains, fc, setpoints, opts)
    _compare(res, Y, X, "yaw torque low-pass 2 Hz")
    assert ClosedLoop(opts).state_names[-1] == "lpf_torque_yaw"
    # the 2 Hz filter slows the yaw response, and leaves roll and pitch alone until yaw couples
    yaw = OUTPUT_NAMES.index("torque_yaw")
    k = int(np.searchsorted(res["t"], 1.5)) + 2
    assert abs(Y[k, yaw]) < 0.2 * abs(reference_default[0][k, yaw])


def test_closed_loop_saturation(vehicle, params, gains, setpoints):
    fc_fast = model.FCConfig.from_vehicle(
        vehicle, dict(vehicle.fc, rate_max_deg_s=[2000.0, 2000.0, 2000.0]))
    n = 1000
    t = np.arange(n) * 0.002
    sp = setpoints[:n].copy()
    sp[:, 0] = np.where(t >= 0.3, math.radians(40.0), 0.0)
    sp[t >= 1.2, 0] = math.radians(-40.0)
    res, Y, X = _run_both(params, gains, fc_fast, sp, ModelOptions())
    _compare(res, Y, X, "saturating roll steps")
    cmd = res["y"][:, CMDS]
    n_low = int(np.sum(np.any(cmd <= 1e-12, axis=1)))
    n_high = int(np.sum(np.any(cmd >= 1.0 - 1e-12, axis=1)))
    print(f"saturation: {n_low} steps with a motor at thrust_min, {n_high} at thrust_max")
    assert n_low >= 10 and n_high >= 10


def test_closed_loop_perturbed_plant(vehicle, params, gains):
    """Short run through the less-used paths: motor gain/offset, a plant thrust range unlike the
    FC's, drag, full inertia (newton_euler), 2 substeps, fractional delay, yaw wrap, FF and D."""
    fc = model.FCConfig.from_vehicle(vehicle)
    p = params.with_values(gain_1=1.05, gain_2=0.96, offset_3=0.08, offset_4=-0.05,
                           thrust_min=0.1, thrust_max=7.5, drag=0.3, ixy=1e-3, ixz=-2e-3,
                           iyz=5e-4, delay=0.0031)
    g = gains.replace_axis("yaw", rate_d=0.002, rate_ff=0.05).replace_axis("roll", rate_ff=0.1)
    opts = ModelOptions(rotational="newton_euler", n_substeps=2, delay_steps=2)
    n = 500
    sp = np.zeros((n, 4))
    sp[:, 3] = params.mass * params.g
    sp[50:, 0] = math.radians(30.0)
    sp[:, 2] = 3.0  # yaw set point across the +-pi seam from the start value
    loop = ClosedLoop(opts)
    x0 = loop.initial_state(p)
    x0[loop.state_names.index("yaw")] = -3.0
    res, Y, X = _run_both(p, g, fc, sp, opts, x0=x0)
    _compare(res, Y, X, "perturbed plant")
    # yaw went the short way round (through +-pi), not 6 rad the long way
    assert res["y"][1, OUTPUT_NAMES.index("r_sp")] < 0.0


@pytest.mark.skipif(not compiler_available(), reason="no C compiler")
def test_closed_loop_compiled(params, gains, fc, setpoints, reference_default, tmp_path,
                              monkeypatch):
    monkeypatch.setenv("QUADTUNE_CACHE", str(tmp_path))  # a fresh compile, not a cached library
    loop = ClosedLoop(ModelOptions())
    assert loop.rollout(len(setpoints), compiled=True).class_name() == "External"
    res = loop.simulate(params, gains, fc, setpoints, compiled=True)
    _compare(res, *reference_default, "compiled")


# ------------------------------------------------------------------------------------------
# (3) smooth saturation
# ------------------------------------------------------------------------------------------
def test_smooth_saturation_close_to_hard(params, gains, fc, setpoints, reference_default):
    Y = reference_default[0]
    cmd = Y[:, CMDS]
    # nothing saturates in this scenario: motors well inside the range, rates inside the limits
    assert cmd.min() > 0.05 and cmd.max() < 0.95
    rate_sp = Y[:, [OUTPUT_NAMES.index(n) for n in ("p_sp", "q_sp", "r_sp")]]
    assert np.all(np.abs(rate_sp) < 0.8 * np.array(fc.rate_max))
    hard = ClosedLoop(ModelOptions()).simulate(params, gains, fc, setpoints)
    smooth = ClosedLoop(ModelOptions(saturation="smooth")).simulate(params, gains, fc, setpoints)
    d = math.degrees(float(np.max(np.abs(smooth["y"][:, ANGLES] - hard["y"][:, ANGLES]))))
    print(f"smooth vs hard: max angle difference {d:.2e} deg")
    assert d < 0.05


# ------------------------------------------------------------------------------------------
# (4) TEMA
# ------------------------------------------------------------------------------------------
def test_tema_matches_reference():
    n_ch = 4
    f = dyn.tema_function(n_ch)
    rng = np.random.default_rng(11)
    n = 400
    t = np.arange(n) * 0.002
    x = (3.0 + np.sin(2 * math.pi * 3.0 * t)[:, None] * np.array([1.0, 0.5, -0.7, 0.2])
         + 0.2 * rng.normal(size=(n, n_ch)))
    x[150:, 1] += 1.0  # a step
    for alpha in (0.05, 0.3, 1.0):
        want = ref.tema(x, alpha)
        state = np.tile(x[0], 3)
        got = np.zeros_like(x)
        for k in range(n):
            state, y = f(state, x[k], alpha)
            got[k] = np.array(y).ravel()
        assert np.max(np.abs(got - want)) < 1e-12, alpha
    # alpha = 1 passes the signal through; a constant stays constant
    assert np.allclose(ref.tema(x, 1.0), x, atol=1e-14)
    const = np.full((50, n_ch), 2.5)
    assert np.allclose(ref.tema(const, 0.2), const, atol=1e-14)
