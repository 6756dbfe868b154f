"""The compiled forward/backward loop of a reduced rollout (model.c_gradient.gradient_loop_source)
against CasADi's own rollout (mapaccum) and reverse mode, on a small nonlinear system."""

import casadi as ca
import numpy as np
import pytest

from quadtune.model.c_gradient import gradient_loop_source
from quadtune.model.c_lanes import LANES, lane_source, prelude, supports_lanes
from quadtune.model.c_rollout import LINK_FLAGS, ROLLOUT_FLAGS
from quadtune.model.compile import compiler_available, progressive_source, shared_library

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
    monkeypatch.delenv("QUADTUNE_BUILD", raising=False)  # the optimised build is the subject
    pieces, ref, names = _toy()
    fun = ca.Function("toy_block", [ca.MX.sym(n, ref.sparsity_in(i)) for i, n in enumerate(names)],
                      [ca.MX.zeros(2)])  # the uncompiled stand-in is not used here
    vj = ca.Function("toy_block_vj", fun.mx_in(), [ca.MX.zeros(2), ca.MX.zeros(2, 3)])
    lanes = [fun.map(f"toy_block_x{LANES}", "serial", LANES, [], []),
             vj.map(f"toy_block_vj_x{LANES}", "serial", LANES, [], [])]

    def write(folder):
        path = folder / "toy_block.c"
        path.write_text(gradient_loop_source("toy_block", *pieces, N, names))
        return path

    blk = progressive_source(fun, write, companions=[vj] + lanes, flags=ROLLOUT_FLAGS,
                             quick_flags=None, link_flags=LINK_FLAGS)
    blk.wait()
    assert blk.optimised and blk.function.name() == "toy_block"
    rng = np.random.default_rng(3)
    sets = []
    for _ in range(LANES):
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
        sets.append(args)
    # LANES input sets at once (CasADi's map layout): each set as the one-set functions give it
    batch = [np.hstack([np.reshape(s[i], ref.size_in(i), order="F") for s in sets])
             for i in range(len(names))]
    v_x, (v_vx, j_vx) = (np.asarray(blk.companions[f"toy_block_x{LANES}"](*batch)),
                         [np.asarray(a) for a in blk.companions[f"toy_block_vj_x{LANES}"](*batch)])
    j_lanes = np.asarray(blk.companions[f"toy_block_x{LANES}"].jacobian()(*batch, v_x)[0])
    for lane, args in enumerate(sets):
        v_one, j_one = (np.asarray(a) for a in blk.companions["toy_block_vj"](*args))
        np.testing.assert_array_equal(v_x[:, lane:lane + 1], v_one)
        np.testing.assert_array_equal(v_vx[:, lane:lane + 1], v_one)
        np.testing.assert_array_equal(j_vx[:, 3 * lane:3 * lane + 3], j_one)
        np.testing.assert_array_equal(j_lanes[2 * lane:2 * lane + 2, 3 * lane:3 * lane + 3], j_one)
    assert np.count_nonzero(j_lanes) == np.count_nonzero(j_vx)  # block diagonal


def test_gradient_loop_refuses_mismatched_pieces():
    (pre, core, core_adj, reduce, reduce_adj), _, names = _toy()
    with pytest.raises(ValueError, match="core_adj"):
        gradient_loop_source("toy", pre, core, reduce, reduce, reduce_adj, N, names)
    with pytest.raises(ValueError, match="N steps"):
        gradient_loop_source("toy", pre, core, core_adj, reduce, reduce_adj, N + 1, names)
    with pytest.raises(ValueError, match="reduce and reduce_adj"):
        gradient_loop_source("toy", pre, core, core_adj, reduce_adj, reduce, N, names)


def _lane_probe():
    """An SX function with every operation the lane code knows, and its lane C wrapped as a
    CasADi external (input sets side by side, entry-major: entry j of set l at j * LANES + l)."""
    x, y = ca.SX.sym("x", 2), ca.SX.sym("y")
    ops = [ca.sqrt(x[0]) * y + 2.5, ca.fmax(x[1], y), ca.fmin(x[1], y), x[0] <= y, x[1] < y,
           x[1] == y, x[1] != y, -x[1] / y, ca.floor(x[0] * 3), ca.ceil(x[1]),
           ca.if_else(x[0] < y, ca.exp(x[1]), 0), ca.sign(x[1]), ca.atan2(x[0], y), 1 / x[1],
           ca.fabs(x[1]), ca.logic_and(x[1], y), ca.logic_or(x[1], y), ca.logic_not(x[1]),
           ca.sin(x[1]), ca.cos(y), ca.tan(y), ca.tanh(x[1]), ca.log(x[0] + 1), x[1] ** 3,
           x[0] ** y, ca.atan(y), 2 * y * y, float("inf") * 0 + y, -0.0 * y]
    f = ca.Function("probe", [x, y], [ca.vertcat(*ops)], {"cse": True})
    n = len(ops)
    wrap = f"""
CASADI_SYMBOL_EXPORT int lanes_probe(const casadi_real** arg, casadi_real** res, casadi_int* iw,
                                     casadi_real* w, int mem) {{ probe_lanes(arg, res); return 0; }}
CASADI_SYMBOL_EXPORT casadi_int lanes_probe_n_in(void) {{ return 2; }}
CASADI_SYMBOL_EXPORT casadi_int lanes_probe_n_out(void) {{ return 1; }}
static const casadi_int lp_in[2][3] = {{{{{2 * LANES}, 1, 1}}, {{{LANES}, 1, 1}}}};
static const casadi_int lp_out[3] = {{{n * LANES}, 1, 1}};
CASADI_SYMBOL_EXPORT const casadi_int* lanes_probe_sparsity_in(casadi_int i) {{ return lp_in[i]; }}
CASADI_SYMBOL_EXPORT const casadi_int* lanes_probe_sparsity_out(casadi_int i) {{ return lp_out; }}
CASADI_SYMBOL_EXPORT int lanes_probe_work(casadi_int* a, casadi_int* r, casadi_int* i, casadi_int* w) {{
  if (a) *a = 2; if (r) *r = 1; if (i) *i = 0; if (w) *w = 0; return 0; }}
"""
    cg = ca.CodeGenerator("lanes_probe.c", {"with_header": False})
    cg.add(f)
    return f, n, cg.dump() + prelude(LANES) + lane_source(f, "probe_lanes") + wrap


@needs_cc
@pytest.mark.parametrize("level", ["-O1", "-O3"])
def test_lane_code_is_bit_identical_to_casadi(tmp_path, monkeypatch, level):
    monkeypatch.setenv("QUADTUNE_CACHE", str(tmp_path))
    f, n, code = _lane_probe()
    src = tmp_path / "lanes_probe.c"
    src.write_text(code)
    g = ca.external("lanes_probe", str(shared_library("lanes_probe", src, (level,) + ROLLOUT_FLAGS[1:],
                                                      "gcc", link_flags=LINK_FLAGS)))
    rng = np.random.default_rng(5)
    for rep in range(20):
        xs = rng.uniform(-2, 2, (2, LANES))
        xs[0] = np.abs(xs[0])
        ys = rng.uniform(-2, 2, LANES)
        if rep % 4 == 0:  # signed zeros and exact ties
            xs[1, 0], ys[1], xs[1, 2], ys[2] = 0.0, -0.0, -0.0, xs[1, 2]
        out = np.asarray(g(xs.ravel(), ys)).reshape(n, LANES)
        for lane in range(LANES):
            expect = np.asarray(f(xs[:, lane], ys[lane])).ravel()
            got = out[:, lane]
            same = (expect.view(np.int64) == got.view(np.int64)) | (np.isnan(expect) & np.isnan(got))
            assert same.all(), (level, lane, np.flatnonzero(~same), expect[~same], got[~same])


def test_lane_code_refuses_unknown_operations():
    x = ca.SX.sym("x")
    assert not supports_lanes(ca.Function("g", [x], [ca.erf(x)]))
    with pytest.raises(ValueError, match="no lane code"):
        lane_source(ca.Function("g", [x], [ca.erf(x)]), "g_lanes")
    assert supports_lanes(ca.Function("h", [x], [ca.sqrt(x) * 2]))
