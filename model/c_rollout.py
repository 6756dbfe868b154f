"""A rollout compiled as one C loop over the per-step function, cached on disk.

CasADi's ``mapaccum`` is a tower of nested unrolled blocks: generated as C it copies every
step's outputs once per level and stacks the held inputs once per step, which costs more than
the step's own arithmetic. :func:`loop_rollout` generates the C of a ``prep`` function (the
held inputs' work, run once) and a ``core`` step, adds a plain ``for`` loop that feeds each
step's state to the next and writes the outputs in place, compiles it and loads it with
``casadi.external``: the same arithmetic as ``core.mapaccum`` on ``prep``'s output, with no
copies. The loaded function has no derivatives (for checks and simulation; differentiate the
uncompiled rollout).

:func:`gradient_loop_source` does the same for a rollout reduced to a few numbers (a cost and
constraint envelopes), with their Jacobian in one input from a second loop that runs back over
the step's adjoint: the C of CasADi's reverse mode through ``mapaccum`` keeps a tape of every
intermediate value (7.7 MB per call for a 750-step tuning block, which ran at memory speed and
did not scale over 2 threads); this loop keeps only the states and outputs (0.8 MB) and
computes the same derivative to round-off (tests/test_gradient_loop.py).
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import casadi as ca
import numpy as np

from .compile import DEFAULT_FLAGS, compiler_available, shared_library, warn_once

__all__ = ["loop_rollout", "gradient_loop_source", "NumpyFunction", "ROLLOUT_FLAGS", "LINK_FLAGS"]

ROLLOUT_FLAGS = DEFAULT_FLAGS + ("-fno-semantic-interposition",)
"""Compile flags: the project's, and calls inside the library bound there at compile time (so
that gcc may inline the step into the loop; ~10 % faster rollouts measured on this machine)."""
LINK_FLAGS = ("-shared", "-Wl,-Bsymbolic")
"""Link flags: calls from the loop to the step bind inside the library (no interposition by a
same-named step of another loaded library)."""

_WRAPPER = """
/* {name}: {n} steps of {core} with {prep} evaluated once (written by quadtune.model.c_rollout) */
static const casadi_int {name}_s_in[{n_in}][3] = {{{sp_in}}};
static const casadi_int {name}_s_out[2][3] = {{{sp_out}}};
static const char* {name}_names_in[{n_in}] = {{{names_in}}};
static const char* {name}_names_out[2] = {{{names_out}}};

CASADI_SYMBOL_EXPORT int {name}(const casadi_real** arg, casadi_real** res, casadi_int* iw,
                                casadi_real* w, int mem) {{
  const casadi_real** a = arg + {n_in};
  casadi_real** r = res + 2;
  casadi_real *c = w, *xa = w + {nc}, *xb = xa + {nx}, *wk = xb + {nx};
  const casadi_real* xk = arg[0];
  casadi_int k;
{prep_args}
  r[0] = c;
  if ({prep}(a, r, iw, wk, 0)) return 1;
  for (k = 0; k < {n}; ++k) {{
    casadi_real* xn = res[0] ? res[0] + k * {nx} : ((k & 1) ? xb : xa);
    a[0] = xk;
    a[1] = arg[1] ? arg[1] + k * {nsp} : 0;
    a[2] = c;
{extra_args}
    r[0] = xn;
    r[1] = res[1] ? res[1] + k * {ny} : 0;
    if ({core}(a, r, iw, wk, 0)) return 1;
    xk = xn;
  }}
  return 0;
}}

CASADI_SYMBOL_EXPORT casadi_int {name}_n_in(void) {{ return {n_in}; }}
CASADI_SYMBOL_EXPORT casadi_int {name}_n_out(void) {{ return 2; }}
CASADI_SYMBOL_EXPORT const casadi_int* {name}_sparsity_in(casadi_int i) {{
  return (i >= 0 && i < {n_in}) ? {name}_s_in[i] : 0;
}}
CASADI_SYMBOL_EXPORT const casadi_int* {name}_sparsity_out(casadi_int i) {{
  return (i >= 0 && i < 2) ? {name}_s_out[i] : 0;
}}
CASADI_SYMBOL_EXPORT const char* {name}_name_in(casadi_int i) {{
  return (i >= 0 && i < {n_in}) ? {name}_names_in[i] : 0;
}}
CASADI_SYMBOL_EXPORT const char* {name}_name_out(casadi_int i) {{
  return (i >= 0 && i < 2) ? {name}_names_out[i] : 0;
}}
CASADI_SYMBOL_EXPORT int {name}_work(casadi_int* sz_arg, casadi_int* sz_res, casadi_int* sz_iw,
                                     casadi_int* sz_w) {{
  if (sz_arg) *sz_arg = {sz_arg};
  if (sz_res) *sz_res = {sz_res};
  if (sz_iw) *sz_iw = {sz_iw};
  if (sz_w) *sz_w = {sz_w};
  return 0;
}}
"""


def _dense(f: ca.Function, io: str, i: int) -> bool:
    sp = f.sparsity_in(i) if io == "in" else f.sparsity_out(i)
    return sp.is_dense()


def loop_rollout(name: str, prep: ca.Function, core: ca.Function, n_steps: int,
                 names_in, names_out=("X", "Y"), flags=ROLLOUT_FLAGS, cc: str | None = None):
    """Compile ``n_steps`` of ``core`` as a C loop; None when no compiler works.

    Parameters
    ----------
    name : str
        Name of the loaded function (a C identifier).
    prep : casadi.Function
        ``(h_1, ..., h_m) -> c``: the work on the held inputs, evaluated once.
    core : casadi.Function
        ``(x, u, c, e_1, ..., e_j) -> (x_next, y)``, all dense: ``u`` is one column of the
        per-step input, ``e_i`` are further held inputs passed to every step unchanged.
    n_steps : int
        Number of steps.
    names_in : sequence of str
        Names of the result's inputs ``(x0, U, h_1..h_m, e_1..e_j)``.
    names_out : pair of str
        Names of the result's outputs ``(X, Y)``.
    flags : sequence of str
        Compiler flags.
    cc : str, optional
        Compiler command (default ``$CC`` or ``gcc``).

    Returns
    -------
    casadi.Function or None
        ``(x0, U[nu x N], h_1..h_m, e_1..e_j) -> (X[nx x N], Y[ny x N])`` with column ``k`` of
        ``X`` the state after step ``k`` and of ``Y`` the outputs of step ``k`` (as
        ``core.mapaccum(N)`` on ``prep``'s output).
    """
    cc = cc or os.environ.get("CC", "gcc")
    if not compiler_available(cc):
        warn_once(f"no C compiler '{cc}' found; using the uncompiled CasADi function")
        return None
    n = int(n_steps)
    m, j = prep.n_in(), core.n_in() - 3
    n_in = 2 + m + j
    if len(names_in) != n_in or core.n_out() != 2 or prep.n_out() != 1:
        raise ValueError(f"{name}: expected {n_in} input names, a 2-output core, a 1-output prep")
    if not all(_dense(f, io, i) for f in (prep, core) for io in ("in", "out")
               for i in range(f.n_in() if io == "in" else f.n_out())):
        raise ValueError(f"{name}: prep and core need dense inputs and outputs")
    nx, nsp, nc, ny = core.nnz_in(0), core.nnz_in(1), core.nnz_in(2), core.nnz_out(1)
    if core.nnz_out(0) != nx or prep.nnz_out(0) != nc:
        raise ValueError(f"{name}: core's state and prep's output must match core's inputs")
    sizes = [(core.size1_in(0), 1), (nsp, n)] + [prep.size_in(i) for i in range(m)]
    sizes += [core.size_in(3 + i) for i in range(j)]
    q = lambda s: '"' + s + '"'  # noqa: E731
    prep_args = "\n".join(f"  a[{i}] = arg[{2 + i}];" for i in range(m))
    extra_args = "\n".join(f"    a[{3 + i}] = arg[{2 + m + i}];" for i in range(j))
    wrapper = _WRAPPER.format(
        name=name, n=n, core=core.name(), prep=prep.name(), n_in=n_in, nx=nx, nsp=nsp, nc=nc,
        ny=ny, prep_args=prep_args, extra_args=extra_args,
        sp_in=", ".join(f"{{{r}, {c}, 1}}" for r, c in sizes),
        sp_out=f"{{{nx}, {n}, 1}}, {{{ny}, {n}, 1}}",
        names_in=", ".join(map(q, names_in)), names_out=", ".join(map(q, names_out)),
        sz_arg=n_in + max(prep.sz_arg(), core.sz_arg()),
        sz_res=2 + max(prep.sz_res(), core.sz_res()),
        sz_iw=max(prep.sz_iw(), core.sz_iw()),
        sz_w=nc + 2 * nx + max(prep.sz_w(), core.sz_w()))
    cg = ca.CodeGenerator(f"{name}.c", {"with_header": False})
    cg.add(prep)
    cg.add(core)
    code = cg.dump() + wrapper
    lib = _library(name, code, tuple(flags), cc)
    return None if lib is None else ca.external(name, str(lib))


class NumpyFunction:
    """A CasADi function evaluated on numpy arrays through a ``FunctionBuffer``: no conversion
    to and from ``DM`` (which costs ~40 ns per number in and out, more than a compiled
    rollout's own arithmetic). Each call binds its own buffer, so threads may share it.

    Parameters
    ----------
    function : casadi.Function
        Dense inputs and outputs.

    Attributes
    ----------
    function : casadi.Function
    """

    def __init__(self, function: ca.Function):
        self.function = function
        self._in = [(function.name_in(i), function.nnz_in(i)) for i in range(function.n_in())]
        self._out = [function.size_out(i) for i in range(function.n_out())]

    def __call__(self, *args) -> tuple:
        """Outputs as float arrays of their shapes, from one array-like per input (each with
        the input's number of entries, matrices column by column as CasADi stores them)."""
        f = self.function
        if len(args) != len(self._in):
            raise TypeError(f"{f.name()} takes {len(self._in)} inputs "
                            f"{[n for n, _ in self._in]}, got {len(args)}")
        fb, evaluate = f.buffer()
        keep = []
        for i, (a, (name, nnz)) in enumerate(zip(args, self._in)):
            v = np.ascontiguousarray(np.asarray(a, dtype=float).ravel(order="F"))
            if v.size != nnz:
                raise ValueError(f"{f.name()}: input '{name}' needs {nnz} numbers, got {v.size}")
            keep.append(v)
            fb.set_arg(i, memoryview(v))
        outs = [np.empty(r * c) for r, c in self._out]
        for i, o in enumerate(outs):
            fb.set_res(i, memoryview(o))
        evaluate()
        if fb.ret() != 0:
            raise RuntimeError(f"{f.name()} failed (return code {fb.ret()})")
        return tuple(o.reshape(shape, order="F") for o, shape in zip(outs, self._out))


def _library(name: str, code: str, flags, cc: str):
    """The cached shared library of ``code`` (compiled when missing; None when that fails)."""
    with tempfile.TemporaryDirectory(prefix="quadtune_loop_") as tmp:
        src = Path(tmp) / f"{name}.c"
        src.write_text(code)
        return shared_library(name, src, flags, cc, link_flags=LINK_FLAGS)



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
   {diff_in} by one forward and one backward loop (written by quadtune.model.c_rollout) */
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
  casadi_real s;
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
    for (i = 0; i < {nx} * {q}; ++i) lam[i] = lam2[i];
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
                         names_in, diff_in: int = 0) -> str:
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
        if not all(_dense(f, io, i) for io in ("in", "out")
                   for i in range(f.n_in() if io == "in" else f.n_out())):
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
    return cg.dump() + table + empties + extras + body + tables
