"""A rollout compiled as one C loop over the per-step function, cached on disk.

CasADi's ``mapaccum`` is a tower of nested unrolled blocks: generated as C it copies every
step's outputs once per level and stacks the held inputs once per step, which costs more than
the step's own arithmetic. :func:`loop_rollout` generates the C of a ``prep`` function (the
held inputs' work, run once) and a ``core`` step, adds a plain ``for`` loop that feeds each
step's state to the next and writes the outputs in place, compiles it and loads it with
``casadi.external``: the same arithmetic as ``core.mapaccum`` on ``prep``'s output, with no
copies. The loaded function has no derivatives (for checks and simulation; differentiate the
uncompiled rollout). The loop's C is ``templates/rollout_loop.c.j2`` (:mod:`.c_templates`).

Reduced rollouts with their gradient in the same style: :mod:`.c_gradient`.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import casadi as ca
import numpy as np

from .c_templates import WorkLayout, max_sizes, render
from .compile import (DEFAULT_FLAGS, LINK_FLAGS, QUICK_FLAGS, compiler_available, shared_library,
                      warn_once)

__all__ = ["loop_rollout", "loop_rollout_source", "dense_io", "NumpyFunction", "ROLLOUT_FLAGS", "ROLLOUT_QUICK_FLAGS"]

ROLLOUT_FLAGS = DEFAULT_FLAGS + ("-fno-semantic-interposition",)
"""Compile flags: the project's, and calls inside the library bound there at compile time (so
that gcc may inline the step into the loop; ~10 % faster rollouts measured on this machine)."""
ROLLOUT_QUICK_FLAGS = QUICK_FLAGS[:1] + ROLLOUT_FLAGS[1:]
"""The quick first build of a library of loops (:func:`~.compile.progressive_source`): -O1
and the loops' other flags."""
# LINK_FLAGS (imported above, owned by .compile) stays importable from here for older callers


def dense_io(f: ca.Function) -> bool:
    """Whether every input and output of ``f`` is dense (what the generated loops assume)."""
    return (all(f.sparsity_in(i).is_dense() for i in range(f.n_in()))
            and all(f.sparsity_out(i).is_dense() for i in range(f.n_out())))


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
    code = loop_rollout_source(name, prep, core, n_steps, names_in, names_out)
    lib = _library(name, code, tuple(flags), cc)
    return None if lib is None else ca.external(name, str(lib))


def loop_rollout_source(name: str, prep: ca.Function, core: ca.Function, n_steps: int,
                        names_in, names_out=("X", "Y")) -> str:
    """The C source that :func:`loop_rollout` compiles (CasADi's generated ``prep`` and
    ``core``, and the loop of ``templates/rollout_loop.c.j2``); arguments as there."""
    n = int(n_steps)
    m, j = prep.n_in(), core.n_in() - 3
    n_in = 2 + m + j
    if len(names_in) != n_in or core.n_out() != 2 or prep.n_out() != 1:
        raise ValueError(f"{name}: expected {n_in} input names, a 2-output core, a 1-output prep")
    if not (dense_io(prep) and dense_io(core)):
        raise ValueError(f"{name}: prep and core need dense inputs and outputs")
    nx, nsp, nc, ny = core.nnz_in(0), core.nnz_in(1), core.nnz_in(2), core.nnz_out(1)
    if core.nnz_out(0) != nx or prep.nnz_out(0) != nc:
        raise ValueError(f"{name}: core's state and prep's output must match core's inputs")
    sizes = [(core.size1_in(0), 1), (nsp, n)] + [prep.size_in(i) for i in range(m)]
    sizes += [core.size_in(3 + i) for i in range(j)]
    sub_arg, sub_res, sub_iw, sub_w = max_sizes((prep, core))
    layout = WorkLayout.of(("c", nc), ("xa", nx), ("xb", nx), ("wk", sub_w))
    wrapper = render(
        "rollout_loop.c.j2", name=name, n=n, core=core.name(), prep=prep.name(), n_in=n_in,
        n_prep=m, n_extra=j, nx=nx, nsp=nsp, ny=ny, layout=layout, sizes_in=sizes,
        sizes_out=[(nx, n), (ny, n)],
        ins=[(f"{name}_s_in[{i}]", s) for i, s in enumerate(names_in)],
        outs=[(f"{name}_s_out[{i}]", s) for i, s in enumerate(names_out)],
        work_sizes=(n_in + sub_arg, 2 + sub_res, sub_iw))
    cg = ca.CodeGenerator(f"{name}.c", {"with_header": False})
    cg.add(prep)
    cg.add(core)
    return cg.dump() + wrapper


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
