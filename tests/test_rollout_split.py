"""The rollout's split of the step (held inputs' work once, the rest per step) and its C loop
compute what the step computes."""

import casadi as ca
import numpy as np
import pytest

from quadtune.model import ClosedLoop, FCConfig, Gains, ModelOptions
from quadtune.model.compile import compiler_available

OPTIONS = [ModelOptions(), ModelOptions(rotational="newton_euler"),
           ModelOptions(saturation="smooth", translation=False),
           ModelOptions(delay_steps=3, thrust_filter="tema"),
           ModelOptions(d_term="error", yaw_torque_cutoff_hz=20.0)]


def _inputs(vehicle, loop, n, rng):
    p = vehicle.physical_params().with_values(delay=0.003)
    g = Gains.from_dict(vehicle.fc["gains"])
    fc = FCConfig.from_vehicle(vehicle)
    sp = np.zeros((n, 4))
    sp[:, 3] = p.mass * p.g
    sp[n // 5:, :3] = np.radians([6.0, -9.0, 4.0])
    x0 = loop.initial_state(p)
    x0[6:12] += rng.normal(0, 0.05, 6)  # off level and turning: every term active
    return x0, sp, p.to_vector(), g.to_vector(), fc.to_vector()


def _ops(f):
    return sum(1 for k in range(f.n_instructions())
               if f.instruction_id(k) not in (ca.OP_INPUT, ca.OP_OUTPUT, ca.OP_CONST))


@pytest.mark.parametrize("options", OPTIONS, ids=lambda o: f"{o.rotational}-{o.saturation}-"
                         f"d{o.delay_steps}-{o.thrust_filter}-{o.d_term}")
@pytest.mark.parametrize("disturbance", [False, True])
def test_core_of_prep_is_the_step(paper_vehicle, options, disturbance):
    loop = ClosedLoop(options)
    prep, core = loop.held_split(disturbance)
    step = loop.loop_break_step() if disturbance else loop.step
    rng = np.random.default_rng(1)
    x0, sp, p, g, fc = _inputs(paper_vehicle, loop, 5, rng)
    extra = [np.array([0.02, -0.03, 0.01])] if disturbance else []
    c = prep(p, g, fc)
    for k in range(sp.shape[0]):
        want = step(x0, sp[k], p, g, fc, *extra)
        got = core(x0, sp[k], c, *extra)
        for w, v in zip(want, got):
            w, v = np.asarray(w).ravel(), np.asarray(v).ravel()
            assert np.allclose(v, w, rtol=1e-12, atol=1e-12)
        x0 = np.asarray(want[0]).ravel()
    # the per-step part is smaller than the step (the held inputs' work moved out)
    assert _ops(core) < _ops(step)


def test_rollouts_equal_the_stepped_loop(paper_vehicle):
    loop = ClosedLoop()
    rng = np.random.default_rng(2)
    x0, sp, p, g, fc = _inputs(paper_vehicle, loop, 60, rng)
    xs, ys = (np.asarray(v) for v in loop.rollout(60)(x0, sp.T, p, g, fc))
    x = x0
    for k in range(60):
        xn, y = (np.asarray(v).ravel() for v in loop.step(x, sp[k], p, g, fc))
        assert np.allclose(ys[:, k], y, rtol=1e-11, atol=1e-12)
        assert np.allclose(xs[:, k], xn, rtol=1e-11, atol=1e-12)
        x = xn


@pytest.mark.skipif(not compiler_available(), reason="no C compiler")
@pytest.mark.parametrize("disturbance", [False, True])
def test_compiled_loop_equals_plain_rollout(paper_vehicle, disturbance):
    loop = ClosedLoop(ModelOptions(delay_steps=2))
    rng = np.random.default_rng(3)
    x0, sp, p, g, fc = _inputs(paper_vehicle, loop, 300, rng)
    extra = [np.array([0.05, 0.0, -0.01])] if disturbance else []
    plain = loop.rollout(300, disturbance=disturbance)
    comp = loop.rollout(300, compiled=True, disturbance=disturbance)
    assert comp.class_name() == "External"
    assert comp.name_in() == plain.name_in() and comp.name_out() == ["X", "Y"]
    want = [np.asarray(v) for v in plain(x0, sp.T, p, g, fc, *extra)]
    got = [np.asarray(v) for v in comp(x0, sp.T, p, g, fc, *extra)]
    for w, v in zip(want, got):
        assert w.shape == v.shape
        assert np.abs(w - v).max() < 1e-9
    # the outputs alone (no state output bound): the loop keeps its state internally
    fb, evaluate = comp.buffer()
    args = [np.ascontiguousarray(np.asarray(a, float).ravel(order="F"))
            for a in (x0, sp.T, p, g, fc, *extra)]
    for i, a in enumerate(args):
        fb.set_arg(i, memoryview(a))
    y = np.zeros(comp.nnz_out(1))
    fb.set_res(1, memoryview(y))
    evaluate()
    assert fb.ret() == 0
    assert np.abs(y.reshape(want[1].shape, order="F") - want[1]).max() < 1e-9


def test_numpy_rollout_equals_the_rollout_and_checks_sizes(paper_vehicle):
    loop = ClosedLoop()
    rng = np.random.default_rng(4)
    x0, sp, p, g, fc = _inputs(paper_vehicle, loop, 80, rng)
    want = [np.asarray(v) for v in loop.rollout(80)(x0, sp.T, p, g, fc)]
    f = loop.rollout_numpy(80)
    got = f(x0, sp.T, p, g, fc)
    for w, v in zip(want, got):
        assert v.shape == w.shape and np.abs(v - w).max() < 1e-9
    with pytest.raises(ValueError, match="'sp' needs 320 numbers, got 316"):
        f(x0, sp[:-1].T, p, g, fc)
    with pytest.raises(TypeError, match="takes 5 inputs"):
        f(x0, sp.T, p, g)
