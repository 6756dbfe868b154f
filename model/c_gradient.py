"""A rollout reduced to a few numbers (a cost, constraint envelopes) and their Jacobian in one
input, compiled as C loops: one forward over the step, one back over its adjoint.

The C of CasADi's reverse mode through ``mapaccum`` keeps a tape of every intermediate value
(7.7 MB per call for a 750-step tuning block, which then runs at memory speed and does not
scale over 2 threads). :func:`gradient_loop_source` keeps only the states and outputs (0.8 MB)
and carries the adjoints of all outputs at once through one loop back over the step's adjoint;
it computes the same derivative to round-off (tests/test_gradient_loop.py). With ``lanes`` the
same functions also come for several input sets at once, the step and its adjoint as lane code
(:mod:`.c_lanes`). The loops' C is ``templates/gradient_loop.c.j2`` and
``templates/gradient_lanes.c.j2``, their work arrays' slots the tables of :func:`work_layouts`
(:mod:`.c_templates`).
"""

from __future__ import annotations

import casadi as ca

from .c_lanes import LANES, lane_source, prelude
from .c_rollout import dense_io
from .c_templates import WorkLayout, max_sizes, render

__all__ = ["gradient_loop_source", "work_layouts"]


def work_layouts(nx: int, nu: int, ncg: int, ncf: int, ne: int, ny: int, q: int, ng: int,
                 n: int, sub_w: int, lanes: int, lane_sub_w: int) -> dict:
    """The work arrays of :func:`gradient_loop_source`'s functions, each a table of its slots
    (sizes in casadi_real entries; the C pointers and the reported work sizes come from it).

    Parameters
    ----------
    nx, nu, ncg, ncf, ne, ny : int
        Entries of the step's state, per-step input, held values (by the gains, fixed),
        further held inputs and outputs.
    q, ng : int
        Reduced values and entries of the differentiated input.
    n : int
        Steps.
    sub_w, lane_sub_w : int
        The largest work of the called CasADi functions (of the one-set functions; of
        ``pre`` and the reductions, which the lane functions call).
    lanes : int
        Input sets of the lane functions.

    Returns
    -------
    dict of str to WorkLayout
        ``value``, ``vj`` (of ``name`` and ``name_vj``, which ``jac_name`` shares), ``held``
        (one set's output of ``pre``, which the lane functions cut from their ``tmp``),
        ``lane_value`` and ``lane_vj``.
    """
    held = WorkLayout.of(("x0", nx), ("u", nu * n), ("cg", ncg), ("cf", ncf), ("e", ne))
    L = lanes
    return {
        "held": held,
        "value": WorkLayout(held.slots + WorkLayout.of(
            ("y", ny * n), ("xa", nx), ("xb", nx), ("wk", sub_w)).slots),
        "vj": WorkLayout.of(
            ("xs", nx * (n + 1)), ("y", ny * n), ("yb", ny * q * n), ("u", nu * n), ("cg", ncg),
            ("cf", ncf), ("e", ne), ("dcg", ncg * ng), ("lam", nx * q), ("lam2", nx * q),
            ("cbar", ncg * q), ("gk", ncg * q), ("wk", sub_w)),
        "lane_value": WorkLayout.of(
            ("xa", nx * L), ("xb", nx * L), ("xc", nx * L), ("U", nu * n * L), ("CG", ncg * L),
            ("CF", ncf * L), ("E", ne * L), ("Y", ny * n * L), ("tmp", held), ("y", ny * n),
            ("wk", lane_sub_w)),
        "lane_vj": WorkLayout.of(
            ("X", nx * (n + 1) * L), ("Y", ny * n * L), ("YB", ny * q * n * L),
            ("U", nu * n * L), ("CG", ncg * L), ("CF", ncf * L), ("E", ne * L),
            ("DCG", ncg * ng * L), ("LAM", nx * q * L), ("LAM2", nx * q * L),
            ("CBAR", ncg * q * L), ("GK", ncg * q * L), ("tmp", held), ("y", ny * n),
            ("yb", ny * q * n), ("wk", lane_sub_w)),
    }


def gradient_loop_source(name: str, pre: ca.Function, core: ca.Function, core_adj: ca.Function,
                         reduce: ca.Function, reduce_adj: ca.Function, n_steps: int,
                         names_in, diff_in: int = 0, lanes: int | None = LANES) -> str:
    """C source of a rollout reduced to a few numbers, and of their Jacobian in one input by
    a backward (adjoint) loop, as CasADi external functions.

    The source defines three functions of the inputs ``ins`` (all dense, named ``names_in``):

    - ``name``: ``ins -> value``, the forward loop and the reduction;
    - ``name_vj``: ``ins -> (value, J)`` with ``J = d value / d ins[diff_in]``: the forward
      loop keeps every state, the reduction's adjoint gives each step's output weights, and
      one backward loop over ``core_adj`` carries the state's adjoints of all ``q`` values at
      once. Its working set is the rollout's states and outputs (no tape of intermediate
      values, as the C code of a CasADi reverse sweep keeps);
    - ``jac_name``: ``(ins, value) -> J`` and empty blocks for the other inputs, in the layout
      of CasADi's Jacobian of ``name`` (so differentiating the loaded ``name`` calls it).

    Parameters
    ----------
    name : str
        A C identifier.
    pre : casadi.Function
        ``ins -> (x0, U[nu x N], c_gain, c_fixed, e_1..e_j, dc_gain)``: the initial state, the
        per-step inputs, the held values (``c_gain`` those that depend on ``ins[diff_in]``,
        ``dc_gain`` their Jacobian in it) and further held inputs of ``core``.
    core : casadi.Function
        ``(x, u, c_gain, c_fixed, e_1..e_j) -> (x_next, y)``.
    core_adj : casadi.Function
        ``(x, u, c_gain, c_fixed, e_1..e_j, lam_next[nx x q], y_bar[ny x q]) -> (lam[nx x q],
        c_bar[n_gain x q])``: the transposed Jacobian of ``(x_next, y)`` in ``(x, c_gain)``
        times the adjoints.
    reduce : casadi.Function
        ``(Y[ny x N], ins) -> value[q]``.
    reduce_adj : casadi.Function
        ``(Y, ins) -> (value, Y_bar[ny q x N])``: column ``k`` of ``Y_bar`` is ``d value / d
        y_k`` transposed (``ny x q``, column by column).
    n_steps : int
    names_in : sequence of str
    diff_in : int
        The input the Jacobian is taken in.
    lanes : int or None
        Also define ``name_x<lanes>`` and ``name_vj_x<lanes>``: ``name`` and ``name_vj`` of
        ``lanes`` input sets at once, in the layout of CasADi's ``map`` (each input's sets side
        by side, the outputs alike), with the step and its adjoint as lane code
        (:func:`lane_source`) when :func:`supports_lanes` of both (None: not at all).

    Returns
    -------
    str
        The C source (CasADi's generated functions and the loops).
    """
    n = int(n_steps)
    n_in = len(names_in)
    j_extra = core.n_in() - 4
    nx, nu, ncg, ncf = (core.nnz_in(i) for i in range(4))
    ny, q = core.nnz_out(1), reduce.nnz_out(0)
    ne = sum(core.nnz_in(4 + i) for i in range(j_extra))
    ng = pre.size2_out(pre.n_out() - 1)
    checks = [  # in order: each may rely on the ones before
        (lambda: pre.n_in() == n_in and reduce.n_in() == n_in + 1 and reduce_adj.n_in() == n_in + 1
         and core.n_out() == 2 and reduce.n_out() == 1 and reduce_adj.n_out() == 2,
         "pre must take the inputs, reduce and reduce_adj Y and the inputs"),
        (lambda: pre.n_out() == 5 + j_extra and pre.nnz_out(0) == nx and pre.size_out(1) == (nu, n)
         and pre.nnz_out(2) == ncg and pre.nnz_out(3) == ncf
         and pre.size_out(pre.n_out() - 1) == (ncg, ng),
         "pre's outputs must match core's inputs and the N steps"),
        (lambda: core_adj.n_out() == 2 and core_adj.n_in() == core.n_in() + 2
         and core_adj.size_in(core.n_in()) == (nx, q)
         and core_adj.size_in(core.n_in() + 1) == (ny, q) and core_adj.size_out(0) == (nx, q)
         and core_adj.size_out(1) == (ncg, q), "core_adj must be core's adjoint for the q values"),
        (lambda: reduce.size_in(0) == (ny, n) and reduce_adj.size_out(1) == (ny * q, n)
         and reduce_adj.nnz_out(0) == q, "reduce and reduce_adj must read Y[ny x N]"),
        (lambda: pre.size_in(diff_in)[0] * pre.size_in(diff_in)[1] == ng,
         "dc_gain must have a column per entry of ins[diff_in]"),
    ]
    for ok, what in checks:
        if not ok():
            raise ValueError(f"{name}: {what}")
    for f in (pre, core, core_adj, reduce, reduce_adj):
        if not dense_io(f):
            raise ValueError(f"{name}: {f.name()} needs dense inputs and outputs")
    e_offsets = [sum(core.nnz_in(4 + m) for m in range(i)) for i in range(j_extra)]
    sub_arg, sub_res, sub_iw, sub_w = max_sizes((pre, core, core_adj, reduce, reduce_adj))
    # the lane functions call pre and the reductions; the steps' lane code needs no work
    lane_arg, lane_res, lane_iw, lane_w = max_sizes((pre, reduce, reduce_adj))
    layouts = work_layouts(nx, nu, ncg, ncf, ne, ny, q, ng, n, sub_w, lanes or LANES, lane_w)
    sizes = [pre.size_in(i) for i in range(n_in)]
    common = dict(name=name, n=n, n_in=n_in, nx=nx, nu=nu, ncg=ncg, ncf=ncf, ne=ne, ny=ny, q=q,
                  ng=ng, pre=pre.name(), reduce=reduce.name(), reduce_adj=reduce_adj.name(),
                  diff_in=diff_in, i_lam=core.n_in(), e_offsets=e_offsets, sizes_in=sizes,
                  empties=[(i, rc) for i, rc in enumerate(sizes) if i != diff_in])
    body = render("gradient_loop.c.j2", **common, **_io(name, names_in, diff_in, "s_jac"),
                  core=core.name(), core_adj=core_adj.name(), value=layouts["value"],
                  vj=layouts["vj"], arg_own=n_in + 1 + sub_arg, res_own=2 + sub_res,
                  sub_iw=sub_iw)
    cg = ca.CodeGenerator(f"{name}.c", {"with_header": False})
    for f in (pre, core, core_adj, reduce, reduce_adj):
        cg.add(f)
    if lanes is None:
        return cg.dump() + body
    try:
        kernels = (lane_source(core, f"{name}_step_lanes", lanes)
                   + lane_source(core_adj, f"{name}_step_adj_lanes", lanes))
    except ValueError:  # the step's operations have no lane code
        return cg.dump() + body
    # the Jacobian of the lane values: block diagonal, one q x ng block per input set
    cols = ng * lanes
    jac_block = ([q * lanes, cols] + [c * q for c in range(cols + 1)]
                 + [(c // ng) * q + i for c in range(cols) for i in range(q)])
    lane_body = render(
        "gradient_lanes.c.j2", **common, **_io(f"{name}_lane", names_in, diff_in, "s_jac_block"),
        L=lanes, core_lanes=f"{name}_step_lanes", adj_lanes=f"{name}_step_adj_lanes",
        nnz_in=[pre.nnz_in(i) for i in range(n_in)], jac_block=jac_block,
        held=layouts["held"], value=layouts["lane_value"], vj=layouts["lane_vj"],
        arg_own=n_in + 1 + lane_arg, res_own=2 + lane_res, sub_iw=lane_iw)
    return cg.dump() + body + prelude(lanes) + kernels + lane_body


def _io(prefix: str, names_in, diff_in: int, jac_table: str) -> dict:
    """The (sparsity array, name) pairs of the functions' inputs and outputs, from the tables
    that the templates name ``<prefix>_s_...`` (``jac_table``: the differentiated input's
    block of the Jacobian)."""
    return {"ins": [(f"{prefix}_s_in[{i}]", label) for i, label in enumerate(names_in)],
            "value_out": (f"{prefix}_s_value", "value"), "jac_out": (f"{prefix}_s_jac", "jac"),
            "jac_outs": [(f"{prefix}_{jac_table}" if i == diff_in else f"{prefix}_s_empty{i}",
                          f"jac_value_{label}") for i, label in enumerate(names_in)]}
