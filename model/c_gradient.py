"""A rollout reduced to a few numbers (a cost, constraint envelopes) and their Jacobian in one
input, compiled as C loops: one forward over the step, one back over its adjoint.

The C of CasADi's reverse mode through ``mapaccum`` keeps a tape of every intermediate value
(7.7 MB per call for a 750-step tuning block, which then runs at memory speed and does not
scale over 2 threads). :func:`gradient_loop_source` keeps only the states and outputs (0.8 MB)
and carries the adjoints of all outputs at once through one loop back over the step's adjoint;
it computes the same derivative to round-off (tests/test_gradient_loop.py). With ``lanes`` the
same functions also come for several input sets at once, the step and its adjoint as lane code
(:mod:`.c_lanes`).
"""

from __future__ import annotations

import casadi as ca

from .c_lanes import LANES, lane_source, prelude
from .c_rollout import dense_io

__all__ = ["gradient_loop_source"]


_SPARSITY = """static const casadi_int {name}_s_in[{n_in}][3] = {{{sp_in}}};
static const char* {name}_names_in[{n_in}] = {{{names_in}}};
"""

_ACCESSORS = """
CASADI_SYMBOL_EXPORT casadi_int {fn}_n_in(void) {{ return {n_in}; }}
CASADI_SYMBOL_EXPORT casadi_int {fn}_n_out(void) {{ return {n_out}; }}
CASADI_SYMBOL_EXPORT const casadi_int* {fn}_sparsity_in(casadi_int i) {{
  return (i >= 0 && i < {n_in_own}) ? {name}_s_in[i] : {sp_in_more};
}}
CASADI_SYMBOL_EXPORT const casadi_int* {fn}_sparsity_out(casadi_int i) {{
{sp_out}
}}
CASADI_SYMBOL_EXPORT const char* {fn}_name_in(casadi_int i) {{
  return (i >= 0 && i < {n_in_own}) ? {name}_names_in[i] : {name_in_more};
}}
CASADI_SYMBOL_EXPORT const char* {fn}_name_out(casadi_int i) {{
{name_out}
}}
"""

_GRADIENT = """
/* {name}: a rollout of {n} steps of {core} reduced by {reduce}, and its Jacobian in input
   {diff_in} by one forward and one backward loop (written by quadtune.model.c_gradient) */
static int {name}_run_pre(const casadi_real** arg, casadi_real** res, casadi_int* iw,
                      casadi_real* w, casadi_real* x0, casadi_real* u, casadi_real* cg,
                      casadi_real* cf, casadi_real* e, casadi_real* dcg) {{
  const casadi_real** a = arg + {n_in};
  casadi_real** r = res + {n_res_own};
  casadi_int i;
  for (i = 0; i < {n_in}; ++i) a[i] = arg[i];
  r[0] = x0; r[1] = u; r[2] = cg; r[3] = cf;
{pre_extra}
  r[{i_dcg}] = dcg;
  return {pre}(a, r, iw, w, 0);
}}

static void {name}_core_args(const casadi_real** a, const casadi_real* u, casadi_int k,
                             const casadi_real* cg, const casadi_real* cf, const casadi_real* e) {{
  a[1] = u + k * {nu}; a[2] = cg; a[3] = cf;
{core_extra}
}}

CASADI_SYMBOL_EXPORT int {name}(const casadi_real** arg, casadi_real** res, casadi_int* iw,
                                casadi_real* w, int mem) {{
  const casadi_real** a = arg + {n_in};
  casadi_real** r = res + {n_res_own};
  casadi_real *x0 = w, *u = x0 + {nx}, *cg = u + {nu} * {n}, *cf = cg + {ncg}, *e = cf + {ncf};
  casadi_real *y = e + {ne}, *xa = y + {ny} * {n}, *xb = xa + {nx}, *wk = xb + {nx};
  const casadi_real* xk = x0;
  casadi_int k, i;
  if ({name}_run_pre(arg, res, iw, wk, x0, u, cg, cf, e, 0)) return 1;
  for (k = 0; k < {n}; ++k) {{
    casadi_real* xn = (k & 1) ? xb : xa;
    a[0] = xk;
    {name}_core_args(a, u, k, cg, cf, e);
    r[0] = xn; r[1] = y + k * {ny};
    if ({core}(a, r, iw, wk, 0)) return 1;
    xk = xn;
  }}
  a[0] = y;
  for (i = 0; i < {n_in}; ++i) a[1 + i] = arg[i];
  r[0] = res[0];
  return {reduce}(a, r, iw, wk, 0);
}}

CASADI_SYMBOL_EXPORT int {name}_vj(const casadi_real** arg, casadi_real** res, casadi_int* iw,
                                   casadi_real* w, int mem) {{
  const casadi_real** a = arg + {n_in};
  casadi_real** r = res + {n_res_own};
  casadi_real *xs = w, *y = xs + {nx} * ({n} + 1), *yb = y + {ny} * {n}, *u = yb + {ny} * {q} * {n};
  casadi_real *cg = u + {nu} * {n}, *cf = cg + {ncg}, *e = cf + {ncf}, *dcg = e + {ne};
  casadi_real *lam = dcg + {ncg} * {ng}, *lam2 = lam + {nx} * {q}, *cbar = lam2 + {nx} * {q};
  casadi_real *gk = cbar + {ncg} * {q}, *wk = gk + {ncg} * {q};
  casadi_int k, i, j, m;
  casadi_real s, *swap;
  if ({name}_run_pre(arg, res, iw, wk, xs, u, cg, cf, e, dcg)) return 1;
  for (k = 0; k < {n}; ++k) {{
    a[0] = xs + k * {nx};
    {name}_core_args(a, u, k, cg, cf, e);
    r[0] = xs + (k + 1) * {nx}; r[1] = y + k * {ny};
    if ({core}(a, r, iw, wk, 0)) return 1;
  }}
  a[0] = y;
  for (i = 0; i < {n_in}; ++i) a[1 + i] = arg[i];
  r[0] = res[0]; r[1] = yb;
  if ({reduce_adj}(a, r, iw, wk, 0)) return 1;
  for (i = 0; i < {nx} * {q}; ++i) lam[i] = 0;
  for (i = 0; i < {ncg} * {q}; ++i) cbar[i] = 0;
  for (k = {n} - 1; k >= 0; --k) {{
    a[0] = xs + k * {nx};
    {name}_core_args(a, u, k, cg, cf, e);
    a[{i_lam}] = lam; a[{i_lam} + 1] = yb + k * {ny} * {q};
    r[0] = lam2; r[1] = gk;
    if ({core_adj}(a, r, iw, wk, 0)) return 1;
    swap = lam; lam = lam2; lam2 = swap;
    for (i = 0; i < {ncg} * {q}; ++i) cbar[i] += gk[i];
  }}
  if (res[1]) {{
    for (j = 0; j < {ng}; ++j) {{
      for (i = 0; i < {q}; ++i) {{
        s = 0;
        for (m = 0; m < {ncg}; ++m) s += cbar[m + {ncg} * i] * dcg[m + {ncg} * j];
        res[1][i + {q} * j] = s;
      }}
    }}
  }}
  return 0;
}}

CASADI_SYMBOL_EXPORT int jac_{name}(const casadi_real** arg, casadi_real** res, casadi_int* iw,
                                    casadi_real* w, int mem) {{
  const casadi_real** a = arg + {n_in} + 1;
  casadi_real** r = res + {n_in};
  casadi_int i;
  for (i = 0; i < {n_in}; ++i) a[i] = arg[i];
  r[0] = 0; r[1] = res[{diff_in}];
  return {name}_vj(a, r, iw, w, 0);
}}
"""


def _function_table(name: str, fn: str, n_in_own: int, n_out: int, outs, more_in=None) -> str:
    """The accessors CasADi's ``external`` reads of function ``fn`` but its work sizes: inputs
    from the table of ``name`` (``more_in``: one more input's (sparsity array, name)), outputs
    ``outs`` as (sparsity array, name) pairs."""
    sp_out = "\n".join(f"  if (i == {i}) return {sp};" for i, (sp, _) in enumerate(outs))
    name_out = "\n".join(f'  if (i == {i}) return "{nm}";' for i, (_, nm) in enumerate(outs))
    text = _ACCESSORS.format(
        fn=fn, name=name, n_in=n_in_own + (more_in is not None), n_out=n_out, n_in_own=n_in_own,
        sp_in_more=(f"(i == {n_in_own} ? {more_in[0]} : 0)" if more_in else "0"),
        name_in_more=(f'(i == {n_in_own} ? "{more_in[1]}" : 0)' if more_in else "0"),
        sp_out=sp_out + "\n  return 0;", name_out=name_out + "\n  return 0;")
    return text


def _work(fn: str, sz_arg: int, sz_res: int, sz_iw: int, sz_w: int) -> str:
    return (f"CASADI_SYMBOL_EXPORT int {fn}_work(casadi_int* sz_arg, casadi_int* sz_res, "
            f"casadi_int* sz_iw, casadi_int* sz_w) {{\n"
            f"  if (sz_arg) *sz_arg = {sz_arg};\n  if (sz_res) *sz_res = {sz_res};\n"
            f"  if (sz_iw) *sz_iw = {sz_iw};\n  if (sz_w) *sz_w = {sz_w};\n  return 0;\n}}\n")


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
    pre_extra = "\n".join(f"  r[{4 + i}] = e + {sum(core.nnz_in(4 + m) for m in range(i))};"
                          for i in range(j_extra))
    core_extra = "\n".join(f"  a[{4 + i}] = e + {sum(core.nnz_in(4 + m) for m in range(i))};"
                           for i in range(j_extra))
    subs = (pre, core, core_adj, reduce, reduce_adj)
    n_res_own = 2
    body = _GRADIENT.format(
        name=name, n=n, core=core.name(), core_adj=core_adj.name(), pre=pre.name(),
        reduce=reduce.name(), reduce_adj=reduce_adj.name(), diff_in=diff_in, n_in=n_in,
        n_res_own=n_res_own, nx=nx, nu=nu, ncg=ncg, ncf=ncf, ne=ne, ny=ny, q=q, ng=ng,
        pre_extra=pre_extra, core_extra=core_extra, i_dcg=4 + j_extra, i_lam=core.n_in())
    sizes = [pre.size_in(i) for i in range(n_in)]
    q_str = lambda s: '"' + s + '"'  # noqa: E731
    table = _SPARSITY.format(name=name, n_in=n_in,
                             sp_in=", ".join(f"{{{r}, {c}, 1}}" for r, c in sizes),
                             names_in=", ".join(map(q_str, names_in)))
    # CasADi's Jacobian layout: one block per input, empty except the differentiated one
    empties = ""
    for i, (r, c) in enumerate(sizes):
        if i != diff_in:
            empties += (f"static const casadi_int {name}_s_empty{i}[{r * c + 3}] = "
                        f"{{{q}, {r * c}, {', '.join(['0'] * (r * c + 1))}}};\n")
    # the nominal value input of jac_ and the outputs
    extras = (f"static const casadi_int {name}_s_value[3] = {{{q}, 1, 1}};\n"
              f"static const casadi_int {name}_s_jac[3] = {{{q}, {ng}, 1}};\n")
    value = (f"{name}_s_value", "value")
    jac = (f"{name}_s_jac", "jac")
    jac_outs = [(f"{name}_s_jac" if i == diff_in else f"{name}_s_empty{i}",
                 f"jac_value_{names_in[i]}") for i in range(n_in)]
    sub_arg = max(f.sz_arg() for f in subs)
    sub_res = max(f.sz_res() for f in subs)
    sub_iw = max(f.sz_iw() for f in subs)
    sub_w = max(f.sz_w() for f in subs)
    w_value = nx + nu * n + ncg + ncf + ne + ny * n + 2 * nx + sub_w
    w_vj = (nx * (n + 1) + ny * n + ny * q * n + nu * n + ncg + ncf + ne + ncg * ng
            + 2 * nx * q + 2 * ncg * q + sub_w)
    arg_own, res_own = n_in + 1 + sub_arg, n_res_own + sub_res
    tables = (_function_table(name, name, n_in, 1, [value])
              + _work(name, arg_own, res_own, sub_iw, w_value)
              + _function_table(name, f"{name}_vj", n_in, 2, [value, jac])
              + _work(f"{name}_vj", arg_own, res_own, sub_iw, w_vj)
              + _function_table(name, f"jac_{name}", n_in, n_in, jac_outs,
                                more_in=(f"{name}_s_value", "value"))
              + _work(f"jac_{name}", n_in + 1 + arg_own, n_in + res_own, sub_iw, w_vj))
    cg = ca.CodeGenerator(f"{name}.c", {"with_header": False})
    for f in subs:
        cg.add(f)
    lane_block = ("" if lanes is None else
                  _lane_block_source(name, pre, core, core_adj, reduce, reduce_adj, n, names_in,
                                     lanes, (nx, nu, ncg, ncf, ne, ny, q, ng, j_extra), diff_in))
    return cg.dump() + table + empties + extras + body + tables + lane_block


_LANE_BLOCK = """
/* {name}_x{L}, {name}_vj_x{L}: {name} and {name}_vj of {L} input sets at once (CasADi's map
   layout: input set l at entries l * nnz of each input), the step and its adjoint as lane code */
static const casadi_int {name}_lane_nnz[{n_in}] = {{{nnz_in}}};

static int {name}_lanes_pre(const casadi_real** arg, casadi_real** res, casadi_int* iw,
                            casadi_real* w, casadi_real* X0, casadi_real* U, casadi_real* CG,
                            casadi_real* CF, casadi_real* E, casadi_real* DCG, casadi_real* tmp) {{
  const casadi_real** a = arg + {n_in};
  casadi_real** r = res + 2;
  casadi_real *x0 = tmp, *u = x0 + {nx}, *cg = u + {nu} * {n}, *cf = cg + {ncg}, *e = cf + {ncf};
  casadi_int l, j;
  for (l = 0; l < {L}; ++l) {{
    for (j = 0; j < {n_in}; ++j) a[j] = arg[j] + l * {name}_lane_nnz[j];
    r[0] = x0; r[1] = u; r[2] = cg; r[3] = cf;
{pre_extra}
    r[{i_dcg}] = DCG ? DCG + l * {ncg} * {ng} : 0;
    if ({pre}(a, r, iw, w, 0)) return 1;
    for (j = 0; j < {nx}; ++j) X0[j * {L} + l] = x0[j];
    for (j = 0; j < {nu} * {n}; ++j) U[j * {L} + l] = u[j];
    for (j = 0; j < {ncg}; ++j) CG[j * {L} + l] = cg[j];
    for (j = 0; j < {ncf}; ++j) CF[j * {L} + l] = cf[j];
    for (j = 0; j < {ne}; ++j) E[j * {L} + l] = e[j];
  }}
  return 0;
}}

static void {name}_lanes_args(const casadi_real** a, const casadi_real* U, casadi_int k,
                              const casadi_real* CG, const casadi_real* CF, const casadi_real* E) {{
  a[1] = U + k * {nu} * {L}; a[2] = CG; a[3] = CF;
{lane_extra}
}}

/* reduce (or with Y_bar the reduction's adjoint) of each input set, from the lanes' outputs */
static int {name}_lanes_reduce(const casadi_real** arg, casadi_real** res, casadi_int* iw,
                               casadi_real* w, const casadi_real* Y, casadi_real* YB,
                               casadi_real* y, casadi_real* yb) {{
  const casadi_real** a = arg + {n_in};
  casadi_real** r = res + 2;
  casadi_int l, j;
  for (l = 0; l < {L}; ++l) {{
    for (j = 0; j < {ny} * {n}; ++j) y[j] = Y[j * {L} + l];
    a[0] = y;
    for (j = 0; j < {n_in}; ++j) a[1 + j] = arg[j] + l * {name}_lane_nnz[j];
    r[0] = res[0] ? res[0] + l * {q} : 0;
    if (YB) {{
      r[1] = yb;
      if ({reduce_adj}(a, r, iw, w, 0)) return 1;
      for (j = 0; j < {ny} * {q} * {n}; ++j) YB[j * {L} + l] = yb[j];
    }} else if ({reduce}(a, r, iw, w, 0)) return 1;
  }}
  return 0;
}}

CASADI_SYMBOL_EXPORT int {name}_x{L}(const casadi_real** arg, casadi_real** res, casadi_int* iw,
                                     casadi_real* w, int mem) {{
  const casadi_real** a = arg + {n_in};
  casadi_real** r = res + 2;
  casadi_real *xa = w, *xb = xa + {nx} * {L}, *xc = xb + {nx} * {L}, *U = xc + {nx} * {L};
  casadi_real *CG = U + {nu} * {n} * {L}, *CF = CG + {ncg} * {L}, *E = CF + {ncf} * {L};
  casadi_real *Y = E + {ne} * {L}, *tmp = Y + {ny} * {n} * {L};
  casadi_real *y = tmp + {n_tmp}, *wk = y + {ny} * {n};
  casadi_real* xk = xa;
  casadi_int k;
  if ({name}_lanes_pre(arg, res, iw, wk, xa, U, CG, CF, E, 0, tmp)) return 1;
  for (k = 0; k < {n}; ++k) {{
    casadi_real* xn = (k & 1) ? xc : xb;
    a[0] = xk;
    {name}_lanes_args(a, U, k, CG, CF, E);
    r[0] = xn; r[1] = Y + k * {ny} * {L};
    {core_lanes}(a, r);
    xk = xn;
  }}
  return {name}_lanes_reduce(arg, res, iw, wk, Y, 0, y, 0);
}}

CASADI_SYMBOL_EXPORT int {name}_vj_x{L}(const casadi_real** arg, casadi_real** res,
                                        casadi_int* iw, casadi_real* w, int mem) {{
  const casadi_real** a = arg + {n_in};
  casadi_real** r = res + 2;
  casadi_real *X = w, *Y = X + {nx} * ({n} + 1) * {L}, *YB = Y + {ny} * {n} * {L};
  casadi_real *U = YB + {ny} * {q} * {n} * {L}, *CG = U + {nu} * {n} * {L}, *CF = CG + {ncg} * {L};
  casadi_real *E = CF + {ncf} * {L}, *DCG = E + {ne} * {L}, *LAM = DCG + {ncg} * {ng} * {L};
  casadi_real *LAM2 = LAM + {nx} * {q} * {L}, *CBAR = LAM2 + {nx} * {q} * {L};
  casadi_real *GK = CBAR + {ncg} * {q} * {L}, *tmp = GK + {ncg} * {q} * {L};
  casadi_real *y = tmp + {n_tmp}, *yb = y + {ny} * {n}, *wk = yb + {ny} * {q} * {n};
  casadi_int k, i, j, m, l;
  casadi_real s, *swap;
  if ({name}_lanes_pre(arg, res, iw, wk, X, U, CG, CF, E, DCG, tmp)) return 1;
  for (k = 0; k < {n}; ++k) {{
    a[0] = X + k * {nx} * {L};
    {name}_lanes_args(a, U, k, CG, CF, E);
    r[0] = X + (k + 1) * {nx} * {L}; r[1] = Y + k * {ny} * {L};
    {core_lanes}(a, r);
  }}
  if ({name}_lanes_reduce(arg, res, iw, wk, Y, YB, y, yb)) return 1;
  for (i = 0; i < {nx} * {q} * {L}; ++i) LAM[i] = 0;
  for (i = 0; i < {ncg} * {q} * {L}; ++i) CBAR[i] = 0;
  for (k = {n} - 1; k >= 0; --k) {{
    a[0] = X + k * {nx} * {L};
    {name}_lanes_args(a, U, k, CG, CF, E);
    a[{i_lam}] = LAM; a[{i_lam} + 1] = YB + k * {ny} * {q} * {L};
    r[0] = LAM2; r[1] = GK;
    {adj_lanes}(a, r);
    swap = LAM; LAM = LAM2; LAM2 = swap;
    for (i = 0; i < {ncg} * {q} * {L}; ++i) CBAR[i] += GK[i];
  }}
  if (res[1]) {{
    for (l = 0; l < {L}; ++l) {{
      for (j = 0; j < {ng}; ++j) {{
        for (i = 0; i < {q}; ++i) {{
          s = 0;
          for (m = 0; m < {ncg}; ++m)
            s += CBAR[(m + {ncg} * i) * {L} + l] * DCG[l * {ncg} * {ng} + m + {ncg} * j];
          res[1][l * {q} * {ng} + i + {q} * j] = s;
        }}
      }}
    }}
  }}
  return 0;
}}

CASADI_SYMBOL_EXPORT int jac_{name}_x{L}(const casadi_real** arg, casadi_real** res,
                                         casadi_int* iw, casadi_real* w, int mem) {{
  const casadi_real** a = arg + {n_in} + 1;
  casadi_real** r = res + {n_in};
  casadi_int i;
  for (i = 0; i < {n_in}; ++i) a[i] = arg[i];
  r[0] = 0; r[1] = res[{diff_in}];
  return {name}_vj_x{L}(a, r, iw, w, 0);
}}
"""


def _lane_block_source(name, pre, core, core_adj, reduce, reduce_adj, n, names_in, lanes,
                       dims, diff_in) -> str:
    """The lane versions of :func:`gradient_loop_source`'s functions (its ``dims``), or "" when
    the step's operations have no lane code."""
    try:
        kernels = (lane_source(core, f"{name}_step_lanes", lanes)
                   + lane_source(core_adj, f"{name}_step_adj_lanes", lanes))
    except ValueError:
        return ""
    nx, nu, ncg, ncf, ne, ny, q, ng, j_extra = dims
    n_in = len(names_in)
    offsets = [sum(core.nnz_in(4 + m) for m in range(i)) for i in range(j_extra)]
    body = _LANE_BLOCK.format(
        name=name, L=lanes, n=n, n_in=n_in, nx=nx, nu=nu, ncg=ncg, ncf=ncf, ne=ne, ny=ny, q=q,
        ng=ng, pre=pre.name(), reduce=reduce.name(), reduce_adj=reduce_adj.name(),
        core_lanes=f"{name}_step_lanes", adj_lanes=f"{name}_step_adj_lanes",
        nnz_in=", ".join(str(pre.nnz_in(i)) for i in range(n_in)),
        pre_extra="\n".join(f"    r[{4 + i}] = e + {o};" for i, o in enumerate(offsets)),
        lane_extra="\n".join(f"  a[{4 + i}] = E + {o} * {lanes};" for i, o in enumerate(offsets)),
        i_dcg=4 + j_extra, i_lam=core.n_in(), n_tmp=nx + nu * n + ncg + ncf + ne, diff_in=diff_in)
    sizes = [pre.size_in(i) for i in range(n_in)]
    table = (f"static const casadi_int {name}_lane_s_in[{n_in}][3] = {{"
             + ", ".join(f"{{{r}, {c * lanes}, 1}}" for r, c in sizes) + "};\n"
             f"static const casadi_int {name}_lane_s_value[3] = {{{q}, {lanes}, 1}};\n"
             f"static const casadi_int {name}_lane_s_jac[3] = {{{q}, {ng * lanes}, 1}};\n")
    subs = (pre, reduce, reduce_adj)
    sub_arg, sub_res = max(f.sz_arg() for f in subs), max(f.sz_res() for f in subs)
    sub_iw, sub_w = max(f.sz_iw() for f in subs), max(f.sz_w() for f in subs)
    n_tmp = nx + nu * n + ncg + ncf + ne
    w_value = (3 * nx + nu * n + ncg + ncf + ne + ny * n) * lanes + n_tmp + ny * n + sub_w
    w_vj = ((nx * (n + 1) + ny * n + ny * q * n + nu * n + ncg + ncf + ne + ncg * ng
             + 2 * nx * q + 2 * ncg * q) * lanes + n_tmp + ny * n + ny * q * n + sub_w)
    arg_own, res_own = n_in + 1 + sub_arg, 2 + sub_res
    accessors = ""
    for fn, outs, w_size in ((f"{name}_x{lanes}", [(f"{name}_lane_s_value", "value")], w_value),
                             (f"{name}_vj_x{lanes}", [(f"{name}_lane_s_value", "value"),
                                                       (f"{name}_lane_s_jac", "jac")], w_vj)):
        accessors += (_function_table(f"{name}_lane", fn, n_in, len(outs), outs)
                      + _work(fn, arg_own, res_own, sub_iw, w_size))
    # the Jacobian of the lane values in CasADi's layout: block diagonal in the differentiated
    # input (one q x ng block per input set), empty in the others
    cols = ng * lanes
    colind = ", ".join(str(c * q) for c in range(cols + 1))
    rows = ", ".join(str((c // ng) * q + i) for c in range(cols) for i in range(q))
    table += (f"static const casadi_int {name}_lane_s_jac_block[{3 + cols + cols * q}] = "
              f"{{{q * lanes}, {cols}, {colind}, {rows}}};\n")
    jac_outs = []
    for i, (r, c) in enumerate(sizes):
        if i == diff_in:
            jac_outs.append((f"{name}_lane_s_jac_block", f"jac_value_{names_in[i]}"))
        else:
            k = r * c * lanes
            table += (f"static const casadi_int {name}_lane_s_empty{i}[{k + 3}] = "
                      f"{{{q * lanes}, {k}, {', '.join(['0'] * (k + 1))}}};\n")
            jac_outs.append((f"{name}_lane_s_empty{i}", f"jac_value_{names_in[i]}"))
    fn = f"jac_{name}_x{lanes}"
    accessors += (_function_table(f"{name}_lane", fn, n_in, n_in, jac_outs,
                                  more_in=(f"{name}_lane_s_value", "value"))
                  + _work(fn, n_in + 1 + arg_own, n_in + res_own, sub_iw, w_vj))
    names = (f"static const char* {name}_lane_names_in[{n_in}] = {{"
             + ", ".join(f'"{s}"' for s in names_in) + "};\n")
    return prelude(lanes) + kernels + table + names + body + accessors
