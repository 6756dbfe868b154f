"""The compiled forward/backward loop of a reduced rollout (model.c_rollout.gradient_loop_source)
against CasADi's own rollout (mapaccum) and reverse mode, on a small nonlinear system."""

import casadi as ca
import numpy as np
import pytest

from quadtune.model.c_rollout import LINK_FLAGS, ROLLOUT_FLAGS, gradient_loop_source
from quadtune.model.compile import compiler_available, progressive_source

needs_cc = pytest.mark.skipif(not compiler_available(), reason="no C compiler")
N = 40


def _toy():
    """A damped pendulum driven through a gain-dependent controller, with an extra held input
    (a torque bias), reduced to a cost and a smooth maximum: pieces and CasADi's reference."""
    k, x0, u_ref, bias = ca.MX.sym("k", 3), ca.MX.sym("x0", 2), ca.MX.sym("u_ref", 1, N), ca.MX.sym("bias", 1)
    ins, names = [k, x0, u_ref, bias], ["k", "x0", "u_ref", "bias"]
    # held values: two depend on the gains, one does not
    xs, us = ca.SX.sym("x", 2), ca.SX.sym("u", 1)
    cg, cf, e = ca.SX.sym("c_gain", 2), ca.SX.sym("c_fixed", 1), ca.SX.sym("e", 1)
    torque = cg[0] * (us - xs[0]) - cg[1] * xs[1] + e
    x_next = ca.vertcat(xs[0] + 0.02 * xs[1],
                        xs[1] + 0.02 * (torque - cf * ca.sin(xs[0]) - 0.3 * xs[1] * ca.fabs(xs[1])))
    core = ca.Function("toy_step", [xs, us, cg, cf, e], [x_next, ca.vertcat(xs[0], torque, xs[1] ** 2)])
    c_gain = ca.vertcat(k[0] * k[2], ca.exp(k[1]))
    pre = ca.Function("toy_pre", ins, [x0, u_ref, c_gain, ca.DM(9.81), bias,
                                       ca.densify(ca.jacobian(c_gain, k))])
    y = ca.MX.sym("Y", 3, N)
    err = u_ref - y[0, :]
    value = ca.vertcat(ca.sumsqr(err) + 0.1 * ca.sum2(y[2, :]),
                       ca.log(ca.sum2(ca.exp(5 * y[1, :]))) / 5)
    reduce = ca.Function("toy_reduce", [y] + ins, [value])
    jy = ca.jacobian(value, y)
    y_bar = ca.vertcat(*[ca.reshape(jy[i, :], 3, N) for i in range(2)])
    reduce_adj = ca.Function("toy_reduce_adj", [y] + ins, [value, ca.densify(y_bar)])
    lam, yb = ca.SX.sym("lam", 2, 2), ca.SX.sym("yb", 3, 2)
    out = ca.vertcat(*core(xs, us, cg, cf, e))
    adj = ca.jtimes(out, ca.vertcat(xs, cg), ca.vertcat(lam, yb), True)
    core_adj = ca.Function("toy_step_adj", [xs, us, cg, cf, e, lam, yb], [adj[:2, :], adj[2:, :]])
    # the reference: CasADi's rollout and its reverse mode
    _, ys = core.mapaccum(N)(x0, u_ref, c_gain, 9.81, bias)
    v_ref = reduce(ys, *ins)
    ref = ca.Function("toy_ref", ins, [v_ref, ca.jacobian(v_ref, k)])
    return (pre, core, core_adj, reduce, reduce_adj), ref, names


@needs_cc
def test_gradient_loop_matches_casadi_reverse_mode(tmp_path, monkeypatch):
    monkeypatch.setenv("QUADTUNE_CACHE", str(tmp_path))
    pieces, ref, names = _toy()
    fun = ca.Function("toy_block", [ca.MX.sym(n, ref.sparsity_in(i)) for i, n in enumerate(names)],
                      [ca.MX.zeros(2)])  # the uncompiled stand-in is not used here
    vj = ca.Function("toy_block_vj", fun.mx_in(), [ca.MX.zeros(2), ca.MX.zeros(2, 3)])

    def write(folder):
        path = folder / "toy_block.c"
        path.write_text(gradient_loop_source("toy_block", *pieces, N, names))
        return path

    blk = progressive_source(fun, write, companions=[vj], flags=ROLLOUT_FLAGS,
                             quick_flags=None, link_flags=LINK_FLAGS)
    blk.wait()
    assert blk.optimised and blk.function.name() == "toy_block"
    rng = np.random.default_rng(3)
    for _ in range(3):
        args = [np.array([2.0, 0.5, 1.5]) * rng.uniform(0.7, 1.3, 3), rng.normal(0, 0.2, 2),
                np.sin(np.linspace(0, 3, N))[None, :] * rng.uniform(0.5, 1.0), rng.normal(0, 0.1, 1)]
        v_ref, j_ref = (np.asarray(a) for a in ref(*args))
        value = np.asarray(blk.function(*args))
        v_vj, j_vj = (np.asarray(a) for a in blk.companions["toy_block_vj"](*args))
        np.testing.assert_allclose(value, v_ref, rtol=1e-12)
        np.testing.assert_allclose(v_vj, v_ref, rtol=1e-12)
        np.testing.assert_allclose(j_vj, j_ref, rtol=1e-10, atol=1e-12 * np.abs(j_ref).max())
        # CasADi's derivative of the loaded function is the library's jac_ function
        j_casadi = np.asarray(blk.function.jacobian()(*args, value)[0])
        np.testing.assert_allclose(j_casadi, j_vj, rtol=0, atol=0)
        assert np.abs(j_ref).max() > 0.1  # the gains act


def test_gradient_loop_refuses_mismatched_pieces():
    (pre, core, core_adj, reduce, reduce_adj), _, names = _toy()
    with pytest.raises(ValueError, match="core_adj"):
        gradient_loop_source("toy", pre, core, reduce, reduce, reduce_adj, N, names)
    with pytest.raises(ValueError, match="N steps"):
        gradient_loop_source("toy", pre, core, core_adj, reduce, reduce_adj, N + 1, names)
    with pytest.raises(ValueError, match="reduce and reduce_adj"):
        gradient_loop_source("toy", pre, core, core_adj, reduce_adj, reduce, N, names)
