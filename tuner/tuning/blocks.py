"""The tuning NLP's rollout blocks: the closed loop rolled out over one reference trajectory,
reduced to its cost and time-domain constraints, compiled once per shape and shared by every
scenario, step axis and problem of that shape."""

from __future__ import annotations

import hashlib

import casadi as ca
import numpy as np

from quadtune.model import AXES, GAIN_NAMES, OUTPUT_NAMES, PARAM_NAMES, ClosedLoop, ModelOptions
from quadtune.model.cache import StructureCache
from quadtune.model.c_gradient import gradient_loop_source
from quadtune.model.c_lanes import LANES, supports_lanes
from quadtune.model.c_rollout import ROLLOUT_FLAGS, ROLLOUT_QUICK_FLAGS
from quadtune.model.compile import Progressive, progressive_source
from quadtune.tuning.defaults import SETTLE_EPS, SMOOTH_ABS_EPS, SMOOTH_MAX_BETA

__all__ = ["block", "block_source", "loop_of", "clear_blocks", "gain_rollout", "smooth_max", "smooth_abs",
           "n_envelopes", "ROWS_ANGLE", "ROWS_RATE", "ROWS_RATE_SP", "ROWS_CMD", "ROWS_THRUST",
           "LIMIT_NAMES", "ENVELOPES"]

ROWS_ANGLE = [OUTPUT_NAMES.index(a) for a in AXES]
"""Rows of the model's outputs: roll, pitch, yaw [rad]."""
ROWS_RATE = [OUTPUT_NAMES.index(a) for a in ("p", "q", "r")]
"""Body rates [rad/s]."""
ROWS_RATE_SP = [OUTPUT_NAMES.index(a) for a in ("p_sp", "q_sp", "r_sp")]
"""The FC's rate setpoints [rad/s]."""
ROWS_CMD = [OUTPUT_NAMES.index(f"cmd_{k}") for k in range(1, 5)]
"""Motor commands (0..1)."""
ROWS_THRUST = [OUTPUT_NAMES.index(f"thrust_{k}") for k in range(1, 5)]
"""Motor thrusts [N]."""

LIMIT_NAMES = ("overshoot", "command_max", "command_min", "settle_band")
"""The bounds of the time-domain constraints a rollout block's envelope measures against: the
step axis' peak / step, the highest and the lowest motor command (0..1), the settling band."""

ENVELOPES = (("overshoot",), ("command_max", "command_min"), ("settle_band",))
"""The time-domain constraints of a rollout block, grouped: each group is one constraint, the
smooth maximum of its members' excess over their bounds (<= 0 when all hold)."""

_LOOPS = StructureCache("closed loops of the tuning NLP and its checks")
_KERNELS = StructureCache("the tuning loops' steps split by their dependence on the gains")
_BLOCKS = StructureCache("compiled rollout blocks of the tuning NLP")


def clear_blocks() -> None:
    """Forget this process' closed loops and rollout blocks (compiled code stays on disk)."""
    _LOOPS.clear()
    _KERNELS.clear()
    _BLOCKS.clear()


def loop_of(options: ModelOptions) -> ClosedLoop:
    """One closed loop per model structure and process (its symbolic step and compiled
    rollouts are kept)."""
    return _LOOPS.get(options, lambda: ClosedLoop(options))


def _gain_kernel(loop: ClosedLoop, disturbance: bool):
    """The step with its held values split by whether they depend on the gains: ``(prep, kernel,
    i_gain, i_fixed)`` with ``kernel(x, sp, c_gain, c_fixed[, delta]) -> (x_next, y)`` and
    ``c_gain``, ``c_fixed`` the entries ``i_gain``, ``i_fixed`` of ``prep(p, gains, fc)``
    (built once per loop structure)."""
    return _KERNELS.get((loop.options, bool(disturbance)),
                        lambda: _split_kernel(loop, bool(disturbance)))


def _split_kernel(loop: ClosedLoop, disturbance: bool):
    prep, core = loop.held_split(disturbance)
    held = [ca.SX.sym(name, prep.sparsity_in(i)) for i, name in enumerate(prep.name_in())]
    c = prep(*held)
    by_gains = np.asarray(ca.DM(ca.jacobian(c, held[1]).sparsity(), 1)).any(axis=1)
    i_gain, i_fixed = np.flatnonzero(by_gains).tolist(), np.flatnonzero(~by_gains).tolist()
    x, sp = ca.SX.sym("x", core.sparsity_in(0)), ca.SX.sym("sp", core.sparsity_in(1))
    c_gain, c_fixed = ca.SX.sym("c_gain", len(i_gain)), ca.SX.sym("c_fixed", len(i_fixed))
    extra = [ca.SX.sym(name, core.sparsity_in(3 + i)) for i, name in enumerate(core.name_in()[3:])]
    c_all = ca.SX.zeros(c.numel())
    c_all[i_gain], c_all[i_fixed] = c_gain, c_fixed
    kernel = ca.Function(f"{core.name()}_gains", [x, sp, c_gain, c_fixed] + extra,
                         core(x, sp, c_all, *extra),
                         ["x", "sp", "c_gain", "c_fixed"] + core.name_in()[3:], core.name_out(),
                         {"is_diff_in": [True, False, True, False] + [False] * len(extra),
                          "cse": True})
    return prep, kernel, i_gain, i_fixed


def _kernel_adjoint(kernel: ca.Function, q: int, name: str) -> ca.Function:
    """``(x, sp, c_gain, c_fixed[, delta], lam_next[nx x q], y_bar[ny x q]) -> (lam, c_bar)``:
    the transposed Jacobian of the kernel's ``(x_next, y)`` in ``(x, c_gain)`` times ``q``
    adjoints at once (one recomputation of the step, ``q`` reverse sweeps)."""
    ins = [ca.SX.sym(kernel.name_in(i), kernel.sparsity_in(i)) for i in range(kernel.n_in())]
    x_next, y = kernel(*ins)
    lam_next = ca.SX.sym("lam_next", x_next.numel(), q)
    y_bar = ca.SX.sym("y_bar", y.numel(), q)
    adj = ca.jtimes(ca.vertcat(x_next, y), ca.vertcat(ins[0], ins[2]),
                    ca.vertcat(lam_next, y_bar), True)
    nx = x_next.numel()
    return ca.Function(name, ins + [lam_next, y_bar], [adj[:nx, :], adj[nx:, :]],
                       kernel.name_in() + ["lam_next", "y_bar"], ["lam", "c_bar"], {"cse": True})


def gain_rollout(loop: ClosedLoop, n: int, disturbance: bool = False) -> ca.Function:
    """The closed loop's rollout ``(x0, sp, p, gains, fc[, d]) -> (X, Y)`` over ``n`` periods
    (as :meth:`quadtune.model.ClosedLoop.rollout`), differentiable in the gains only.

    The held inputs' share of the step (:meth:`~quadtune.model.ClosedLoop.held_split`) is
    computed once; of its values only those that depend on the gains are differentiated, so
    the reverse sweep of every step carries the adjoints of the state and of those few values
    (not of the setpoints, plant parameters and FC settings), and multiplies where the step
    would divide."""
    prep, kernel, i_gain, i_fixed = _gain_kernel(loop, disturbance)
    step = loop.step
    ins = [ca.MX.sym("x0", loop.n_states), ca.MX.sym("sp", step.size1_in(1), n)]
    ins += [ca.MX.sym(name, step.size1_in(name)) for name in ("p", "gains", "fc")]
    ins += [ca.MX.sym("d", 3)] if disturbance else []
    c_mx = prep(*ins[2:5])
    xs_n, ys_n = kernel.mapaccum(n)(ins[0], ins[1], c_mx[i_gain], c_mx[i_fixed], *ins[5:])
    tag = "_disturbed" if disturbance else ""
    return ca.Function(f"{step.name()}{tag}_gains_rollout_{n}", ins, [xs_n, ys_n],
                       [str(i.name()) for i in ins], ["X", "Y"])


def smooth_max(x, beta):
    """Log-sum-exp maximum of the entries of ``x``: above the true maximum by at most
    ``log(n) / beta``, so constraints on it are conservative."""
    m = ca.mmax(x)
    return m + ca.log(ca.sum1(ca.exp(beta * (ca.vec(x) - m)))) / beta


def smooth_abs(x):
    return ca.sqrt(x ** 2 + SMOOTH_ABS_EPS)


def n_envelopes(step: bool, settle: bool) -> int:
    """The constraint rows of a block: the groups of :data:`ENVELOPES` with a member present
    (``step``: a step trajectory; ``settle``: a settling time is asked for)."""
    present = {"command_max", "command_min"} | ({"overshoot"} if step else set())
    present |= {"settle_band"} if step and settle else set()
    return sum(bool(present & set(group)) for group in ENVELOPES)


def block(key, n_fc: int) -> Progressive:
    """The compiled rollout block of ``key = (n, step, is_cost, disturbance, objective,
    effort_on, rate_on, settle_k, smooth_opts, subsample)``, built on first use in a process
    (``n_fc``: the length of the FC settings vector)."""
    return _BLOCKS.get(key, lambda: _build_block(key, n_fc))


def block_source(key, n_fc: int) -> str:
    """The C source of the rollout block of ``key`` (as :func:`block` compiles it)."""
    return _block_parts(key, n_fc)[2]()


def _build_block(key, n_fc: int) -> Progressive:
    """The compiled rollout block of ``key`` (:func:`_block_parts`)."""
    fun, companions, source = _block_parts(key, n_fc)

    def write(folder):
        path = folder / f"{fun.name()}.c"
        path.write_text(source())
        return path

    return progressive_source(fun, write, companions=companions, flags=ROLLOUT_FLAGS,
                              quick_flags=ROLLOUT_QUICK_FLAGS)


def _block_parts(key, n_fc: int):
    """The rollout block of one (scenario, trajectory) pair: ``(gains, x0, p, fc,
    ref, tw, w, s, axis, effort, rate_weight, rate_norm, limits[, d]) -> [cost; envelopes]``,
    and its companion ``..._vj`` that returns the value with its Jacobian in the gains in one
    pass.

    Each envelope is the smooth maximum of its constraints' excess over their bounds
    (:data:`ENVELOPES`; ``limits``: the step's overshoot bound, the highest and the lowest
    motor command allowed, the settling band), <= 0 when they hold: both motor-command bounds
    share one. (One envelope of every constraint is cheaper still, but IPOPT then needs 3-4x
    the iterations where the overshoot and a command bound are active together.)
    One block serves every scenario and every step axis (``axis`` is one-hot), so its C code
    does not grow with the number of scenarios and is shared by every problem of that shape.

    The compiled block is one C loop over the step forward and, for the Jacobian, one loop
    back over its adjoint with every output's adjoint at once
    (:func:`quadtune.model.c_gradient.gradient_loop_source`); CasADi's reverse mode through the
    rollout (:func:`gain_rollout`) is the same block uncompiled, used without a compiler.

    Returns ``(fun, companions, source)``: the uncompiled block, its companions (``_vj``, the
    Jacobian ``jac_``, the lane versions) and ``source() -> str``, the C of all of them."""
    (n, step, is_cost, disturbance, objective, effort_on, rate_on, settle_k, smooth_opts,
     subsample) = key
    loop = loop_of(smooth_opts)
    gains, x0 = ca.MX.sym("gains", len(GAIN_NAMES)), ca.MX.sym("x0", loop.n_states)
    p, fcv = ca.MX.sym("p", len(PARAM_NAMES)), ca.MX.sym("fc", n_fc)
    ref, tw = ca.MX.sym("ref", 3, n), ca.MX.sym("tw", 1, n)
    w, s, axis = ca.MX.sym("w", 3), ca.MX.sym("s", 3), ca.MX.sym("axis", 3)
    effort, rate_weight, rate_norm = ca.MX.sym("effort", 1), ca.MX.sym("rate_weight", 1), ca.MX.sym("rate_norm", 3)
    limits = ca.MX.sym("limits", len(LIMIT_NAMES))
    ins = [gains, x0, p, fcv, ref, tw, w, s, axis, effort, rate_weight, rate_norm, limits]
    if disturbance:
        ins.append(ca.MX.sym("d", 3))
    names = [str(i.name()) for i in ins]
    thrust = p[PARAM_NAMES.index("mass")] * p[PARAM_NAMES.index("g")]  # hover
    sp = ca.vertcat(ref, ca.repmat(thrust, 1, n))
    tag = hashlib.sha256(repr(key).encode()).hexdigest()[:10]
    name = f"tune_block_{n}_{tag}"

    # the reduction of the outputs the cost and the envelopes read (rows ``used`` of the
    # model's outputs, in that order: the compiled loops keep only those)
    used = sorted(set(ROWS_ANGLE + ROWS_CMD + (ROWS_RATE + ROWS_RATE_SP if rate_on else [])))
    y_used = ca.MX.sym("Y", len(used), n)
    y = ca.MX(len(OUTPUT_NAMES), n)
    y[used, :] = y_used
    measure = smooth_abs if objective == "itae" else (lambda x: x ** 2)
    out = []
    if is_cost:
        err = measure((ref - y[ROWS_ANGLE, :]) / ca.repmat(s, 1, n))
        if rate_on:
            er = (y[ROWS_RATE_SP, :] - y[ROWS_RATE, :]) / ca.repmat(s * rate_norm, 1, n)
            err = err + rate_weight * measure(er)
        total = ca.dot(w, ca.mtimes(err, tw.T))
        if effort_on:
            total += effort * ca.sumsqr(ca.diff(y[ROWS_CMD, :], 1, 1))
        out.append(total)
    sub = slice(0, n, subsample)
    cmd = ca.vec(y[ROWS_CMD, sub])
    ang = ca.mtimes(axis.T, y[ROWS_ANGLE, :]) / ca.dot(axis, s)  # the step axis' angle / step
    lim = dict(zip(LIMIT_NAMES, ca.vertsplit(limits)))
    excess = {"command_max": cmd - lim["command_max"], "command_min": lim["command_min"] - cmd}
    if step:
        excess["overshoot"] = ang[:, sub].T - lim["overshoot"]
    if step and settle_k is not None:
        dev = ang[:, settle_k::subsample] - 1
        excess["settle_band"] = ca.sqrt(dev ** 2 + SETTLE_EPS).T - lim["settle_band"]
    for group in ENVELOPES:
        parts = [excess[k] for k in group if k in excess]
        if parts:
            out.append(smooth_max(ca.vertcat(*parts), SMOOTH_MAX_BETA))
    value = ca.vertcat(*out)
    q = value.numel()
    reduce = ca.Function(f"{name}_reduce", [y_used] + ins, [value], ["Y"] + names, ["value"])
    jac_y = ca.jacobian(value, y_used)  # q x (rows n), row i: d value_i / d vec(Y)
    y_bar = ca.vertcat(*[ca.reshape(jac_y[i, :], len(used), n) for i in range(q)])
    reduce_adj = ca.Function(f"{name}_reduce_adj", [y_used] + ins, [value, ca.densify(y_bar)],
                             ["Y"] + names, ["value", "Y_bar"])

    # uncompiled: CasADi's rollout and its reverse mode
    rollout = gain_rollout(loop, n, disturbance=disturbance)
    _, y_roll = rollout(x0, sp, p, gains, fcv, *ins[13:])
    value_roll = reduce(y_roll[used, :], *ins)
    fun = ca.Function(name, ins, [value_roll])
    vj = ca.Function(f"{name}_vj", ins, [value_roll, ca.jacobian(value_roll, gains)])
    # the block's own Jacobian (CasADi's layout: one per input, after the nominal output)
    # is the companion's, so that anything differentiating the block gets it
    nominal = ca.MX.sym("out", value_roll.sparsity())
    jac = ca.Function(f"jac_{name}", ins + [nominal],
                      [vj(*ins)[1]] + [ca.MX(q, i.numel()) for i in ins[1:]])

    # compiled: the loops over the step and its adjoint
    prep, kernel, i_gain, i_fixed = _gain_kernel(loop, disturbance)
    c = prep(p, gains, fcv)
    pre = ca.Function(f"{name}_pre", ins,
                      [x0, sp, ca.densify(c[i_gain]), ca.densify(c[i_fixed])] + ins[13:]
                      + [ca.densify(ca.jacobian(c[i_gain], gains))], names,
                      ["x_start", "U", "c_gain", "c_fixed"] + [f"{k}_held" for k in names[13:]]
                      + ["dc_gain"])
    k_in = kernel.sx_in()
    x_next, y_step = kernel(*k_in)
    kernel = ca.Function(f"{name}_step", k_in, [x_next, y_step[used]], kernel.name_in(),
                         kernel.name_out(), {"cse": True})
    kernel_adj = _kernel_adjoint(kernel, q, f"{name}_step_adj")

    # and LANES pairs at once (CasADi's map layout), the step and its adjoint as lane code
    lanes = LANES if supports_lanes(kernel, kernel_adj) else None
    batched = [] if lanes is None else [
        fun.map(f"{name}_x{lanes}", "serial", lanes, [], []),
        vj.map(f"{name}_vj_x{lanes}", "serial", lanes, [], [])]

    def source() -> str:
        return gradient_loop_source(name, pre, kernel, kernel_adj, reduce, reduce_adj, n, names,
                                    lanes=lanes)

    return fun, [vj, jac] + batched, source
