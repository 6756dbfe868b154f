"""Lane code: C of a CasADi SX function that evaluates several independent input sets at once.

CasADi's C for an SX function is one scalar statement per operation. :func:`lane_source` writes
the same operations, in the same order, on a vector of ``lanes`` doubles per work register
(a GCC/Clang vector type): arithmetic, comparisons and selections run in SIMD registers at
every optimisation level, square roots, rounding and transcendental functions lane by lane
(which gcc -O3 vectorises where it can). Each lane computes what CasADi's own code computes, to
the bit (without FMA contraction, as the project's flags compile; tests/test_gradient_loop.py),
and the lanes share the instructions: the tuning NLP's rollout blocks run 4 (scenario, step
axis) pairs per call (:mod:`.c_gradient`), about half the time of 4 calls of the scalar loop.
The C is ``templates/lane_prelude.h.j2`` and ``templates/lane_kernel.c.j2``
(:mod:`.c_templates`).
"""

from __future__ import annotations

import casadi as ca
import numpy as np

from .c_templates import render

__all__ = ["lane_source", "supports_lanes", "prelude", "LANES"]

LANES = 4
"""Independent evaluations a lane function computes at once (4 doubles: one AVX2 register)."""


def prelude(lanes: int = LANES) -> str:
    """The lane type and helpers :func:`lane_source`'s code needs (``templates/lane_prelude.h.j2``;
    guarded, so a file may hold it more than once)."""
    return render("lane_prelude.h.j2", lanes=lanes)


def _c_constant(c: float) -> str:
    if np.isnan(c):
        return "NAN"
    if np.isinf(c):
        return "INFINITY" if c > 0 else "-INFINITY"
    return repr(float(c))


def _format_string(pattern: str) -> str:
    """A ``$x``/``$y`` pattern as a str.format string, the C's braces escaped (3x faster to fill
    than string.Template: a block's steps have ~4000 operations)."""
    return pattern.replace("{", "{{").replace("}", "}}").replace("$x", "{x}").replace("$y", "{y}")


# each operation on the lane vectors $x, $y (as CasADi's scalar C: casadi_math<double>::print, C99)
_LANE_VECTOR = {op: _format_string(text) for op, text in {
    ca.OP_ADD: "$x + $y", ca.OP_SUB: "$x - $y", ca.OP_MUL: "$x * $y", ca.OP_DIV: "$x / $y",
    ca.OP_NEG: "-$x", ca.OP_SQ: "$x * $x", ca.OP_TWICE: "2. * $x", ca.OP_ASSIGN: "$x",
    ca.OP_INV: "1. / $x", ca.OP_FMAX: "qt_fmax($x, $y)", ca.OP_FMIN: "qt_fmin($x, $y)",
    ca.OP_LT: "qt_bool((qt_m) ($x < $y))", ca.OP_LE: "qt_bool((qt_m) ($x <= $y))",
    ca.OP_EQ: "qt_bool((qt_m) ($x == $y))", ca.OP_NE: "qt_bool((qt_m) ($x != $y))",
    ca.OP_NOT: "qt_bool((qt_m) ($x == 0.))",
    ca.OP_AND: "qt_bool((qt_m) ($x != 0.) & (qt_m) ($y != 0.))",
    ca.OP_OR: "qt_bool((qt_m) ($x != 0.) | (qt_m) ($y != 0.))",
    ca.OP_IF_ELSE_ZERO: "qt_sel((qt_m) ($x != 0.), $y, (qt_v) {0.})",
    ca.OP_FABS: "qt_fabs($x)",
}.items()}
# lane by lane, on the scalars x, y
_LANE_EACH = {
    ca.OP_SQRT: "sqrt(x)", ca.OP_FLOOR: "floor(x)", ca.OP_CEIL: "ceil(x)", ca.OP_SIN: "sin(x)",
    ca.OP_COS: "cos(x)", ca.OP_TAN: "tan(x)", ca.OP_ATAN: "atan(x)", ca.OP_ATAN2: "atan2(x, y)",
    ca.OP_EXP: "exp(x)", ca.OP_LOG: "log(x)", ca.OP_TANH: "tanh(x)", ca.OP_POW: "pow(x, y)",
    ca.OP_CONSTPOW: "pow(x, y)", ca.OP_SIGN: "(x < 0 ? -1. : x > 0 ? 1. : x)",
}


def lane_source(f: ca.Function, name: str, lanes: int = LANES) -> str:
    """C of an SX function evaluated ``lanes`` times at once, instruction by instruction.

    ``static void name(const casadi_real** arg, casadi_real** res)``: entry ``j`` of input ``i``
    of evaluation ``l`` is ``arg[i][j * lanes + l]`` (outputs alike). Each evaluation computes
    what CasADi's own C of ``f`` computes, the same operations in the same order (compile
    without FMA contraction, as the project's flags do); the lanes share the instructions.

    Raises
    ------
    ValueError
        When ``f`` is not an SX function or uses an operation this generator does not know.
    """
    if not f.is_a("SXFunction"):
        raise ValueError(f"{f.name()}: lane code needs an SX function")
    ops = []  # (kind, out, a, b, expr) as templates/lane_kernel.c.j2 reads them
    for k in range(f.n_instructions()):
        op, ins, outs = f.instruction_id(k), f.instruction_input(k), f.instruction_output(k)
        if op == ca.OP_INPUT:
            ops.append(("input", outs[0], ins[0], ins[1] * lanes, ""))
        elif op == ca.OP_OUTPUT:
            ops.append(("output", outs[0], ins[0], outs[1] * lanes, ""))
        elif op == ca.OP_CONST:
            ops.append(("const", outs[0], 0, 0, _c_constant(f.instruction_constant(k))))
        elif op in _LANE_VECTOR:
            y = f"w{ins[1]}" if len(ins) > 1 else ""
            ops.append(("vector", outs[0], 0, 0, _LANE_VECTOR[op].format(x=f"w{ins[0]}", y=y)))
        elif op in _LANE_EACH:
            y = f"w{ins[1]}[l]" if len(ins) > 1 else "0"
            ops.append(("each", outs[0], ins[0], y, _LANE_EACH[op]))
        else:
            raise ValueError(f"{f.name()}: operation {op} has no lane code")
    # the work registers as locals: kept in SIMD registers, no aliasing with res
    return render("lane_kernel.c.j2", name=name, function=f.name(), lanes=lanes, ops=ops,
                  n_w=f.sz_w(), each=any(o[0] == "each" for o in ops))


def supports_lanes(*functions: ca.Function) -> bool:
    """Whether :func:`lane_source` has code for every operation of these SX functions."""
    known = _LANE_VECTOR.keys() | _LANE_EACH.keys() | {ca.OP_INPUT, ca.OP_OUTPUT, ca.OP_CONST}
    return all(f.is_a("SXFunction")
               and all(f.instruction_id(k) in known for k in range(f.n_instructions()))
               for f in functions)
