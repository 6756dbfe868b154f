"""Lane code: C of a CasADi SX function that evaluates several independent input sets at once.

CasADi's C for an SX function is one scalar statement per operation. :func:`lane_source` writes
the same operations, in the same order, on a vector of ``lanes`` doubles per work register
(a GCC/Clang vector type): arithmetic, comparisons and selections run in SIMD registers at
every optimisation level, square roots, rounding and transcendental functions lane by lane
(which gcc -O3 vectorises where it can). Each lane computes what CasADi's own code computes, to
the bit (without FMA contraction, as the project's flags compile; tests/test_gradient_loop.py),
and the lanes share the instructions: the tuning NLP's rollout blocks run 4 (scenario, step
axis) pairs per call (:mod:`.c_gradient`), about half the time of 4 calls of the scalar loop.
"""

from __future__ import annotations

import casadi as ca
import numpy as np

__all__ = ["lane_source", "supports_lanes", "prelude", "LANES"]

LANES = 4
"""Independent evaluations a lane function computes at once (4 doubles: one AVX2 register)."""

LANE_PRELUDE = """
/* {lanes} evaluations at once: a GCC/Clang vector type, arithmetic, comparisons and selections
   in SIMD registers at every optimisation level; sqrt, floor and the transcendental functions
   lane by lane (vectorised by the compiler where it can); CasADi's scalar semantics */
typedef casadi_real qt_v __attribute__((vector_size({lanes} * sizeof(casadi_real)),
                                         aligned(sizeof(casadi_real))));
typedef long long qt_m __attribute__((vector_size({lanes} * sizeof(long long)),
                                      aligned(sizeof(long long))));
static inline qt_v qt_sel(qt_m m, qt_v a, qt_v b) {{
  return (qt_v) (((qt_m) a & m) | ((qt_m) b & ~m));
}}
static inline qt_v qt_bool(qt_m m) {{ const qt_v one = {{{ones}}}; return (qt_v) ((qt_m) one & m); }}
static inline qt_v qt_fmax(qt_v x, qt_v y) {{ return qt_sel((qt_m) (x >= y) | (qt_m) (y != y), x, y); }}
static inline qt_v qt_fabs(qt_v x) {{ const qt_m m = {{{abs_mask}}}; return (qt_v) ((qt_m) x & m); }}
static inline qt_v qt_fmin(qt_v x, qt_v y) {{ return qt_sel((qt_m) (x <= y) | (qt_m) (y != y), x, y); }}
"""


def prelude(lanes: int = LANES) -> str:
    """The lane type and helpers :func:`lane_source`'s code needs (once per C file)."""
    return LANE_PRELUDE.format(lanes=lanes, ones=", ".join(["1."] * lanes),
                               abs_mask=", ".join(["0x7fffffffffffffffLL"] * lanes))


def _c_constant(c: float) -> str:
    if np.isnan(c):
        return "NAN"
    if np.isinf(c):
        return "INFINITY" if c > 0 else "-INFINITY"
    return repr(float(c))


# each operation on the lane vectors x, y (as CasADi's scalar C: casadi_math<double>::print, C99)
_LANE_VECTOR = {
    ca.OP_ADD: "{x} + {y}", ca.OP_SUB: "{x} - {y}", ca.OP_MUL: "{x} * {y}", ca.OP_DIV: "{x} / {y}",
    ca.OP_NEG: "-{x}", ca.OP_SQ: "{x} * {x}", ca.OP_TWICE: "2. * {x}", ca.OP_ASSIGN: "{x}",
    ca.OP_INV: "1. / {x}", ca.OP_FMAX: "qt_fmax({x}, {y})", ca.OP_FMIN: "qt_fmin({x}, {y})",
    ca.OP_LT: "qt_bool((qt_m) ({x} < {y}))", ca.OP_LE: "qt_bool((qt_m) ({x} <= {y}))",
    ca.OP_EQ: "qt_bool((qt_m) ({x} == {y}))", ca.OP_NE: "qt_bool((qt_m) ({x} != {y}))",
    ca.OP_NOT: "qt_bool((qt_m) ({x} == 0.))",
    ca.OP_AND: "qt_bool((qt_m) ({x} != 0.) & (qt_m) ({y} != 0.))",
    ca.OP_OR: "qt_bool((qt_m) ({x} != 0.) | (qt_m) ({y} != 0.))",
    ca.OP_IF_ELSE_ZERO: "qt_sel((qt_m) ({x} != 0.), {y}, (qt_v) {{0.}})",
    ca.OP_FABS: "qt_fabs({x})",
}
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
    lines = [f"static void {name}(const casadi_real** arg, casadi_real** res) {{",
             "  casadi_int l;"]
    if f.sz_w():  # the work registers as locals: kept in SIMD registers, no aliasing with res
        lines.append("  qt_v " + ", ".join(f"w{i}" for i in range(f.sz_w())) + ";")
    for k in range(f.n_instructions()):
        op, ins, outs = f.instruction_id(k), f.instruction_input(k), f.instruction_output(k)
        if op == ca.OP_INPUT:
            lines.append(f"  w{outs[0]} = *(const qt_v*) (arg[{ins[0]}] + {ins[1] * lanes});")
        elif op == ca.OP_OUTPUT:
            lines.append(f"  *(qt_v*) (res[{outs[0]}] + {outs[1] * lanes}) = w{ins[0]};")
        elif op == ca.OP_CONST:
            c = _c_constant(f.instruction_constant(k))
            lines.append(f"  w{outs[0]} = (qt_v) {{{', '.join([c] * lanes)}}};")
        elif op in _LANE_VECTOR:
            args = {"x": f"w{ins[0]}", "y": f"w{ins[1]}" if len(ins) > 1 else ""}
            lines.append(f"  w{outs[0]} = {_LANE_VECTOR[op].format(**args)};")
        elif op in _LANE_EACH:
            y = f"w{ins[1]}[l]" if len(ins) > 1 else "0"
            lines.append(f"  for (l = 0; l < {lanes}; ++l) {{ casadi_real x = w{ins[0]}[l], "
                         f"y = {y}; (void) y; w{outs[0]}[l] = {_LANE_EACH[op]}; }}")
        else:
            raise ValueError(f"{f.name()}: operation {op} has no lane code")
    lines.append("}")
    return "\n".join(lines) + "\n"


def supports_lanes(*functions: ca.Function) -> bool:
    """Whether :func:`lane_source` has code for every operation of these SX functions."""
    known = _LANE_VECTOR.keys() | _LANE_EACH.keys() | {ca.OP_INPUT, ca.OP_OUTPUT, ca.OP_CONST}
    return all(f.is_a("SXFunction")
               and all(f.instruction_id(k) in known for k in range(f.n_instructions()))
               for f in functions)
