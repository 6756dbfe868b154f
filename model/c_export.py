"""The stand's dynamics model as dependency-free C99, for the stand's microcontroller.

On the paper's stand a microcontroller turns the measured motor thrusts into the attitude the
servo platform tilts the FC to. :func:`stand_functions` cuts that part out of the closed loop's
own step (:attr:`model.ClosedLoop.step`, so that the C computes exactly what the fit's model
does): the **stand step** ``(x[18], thrust[4]) -> (x_next[18], angles[3], rates[3])`` (the
TEMA filter of the measured thrusts, then one RK4 step of the rigid body driven by them), and,
for the host harness only, the **bench step** (the FC's cascaded loop with its gains, the
command delay and the motors: what the real FC and motors do on the stand). The physical
parameters, gains and FC settings are constants of the generated code.

:func:`export_sources` generates C with CasADi's code generator in ``float`` or ``double``,
with CasADi's ``fmin``/``fmax``/``fabs`` helpers written as comparisons and ``tan`` as
``sin / cos`` (no libm beyond ``sin``, ``cos`` and ``sqrt``), static work arrays (no
``malloc``), a header with the state layout and units, and a host harness that closes the loop
in C (``templates/stand_*.j2``).
"""

from __future__ import annotations

import os
import re
import tempfile
from dataclasses import dataclass
from pathlib import Path

import casadi as ca
import numpy as np

from .closed_loop import ClosedLoop, ModelOptions
from .controller import FCConfig, Gains
from .errors import InputError
from .params import PhysicalParams

__all__ = ["STAND_STATES", "STAND_UNITS", "StandFunctions", "stand_functions",
           "export_sources", "libm_calls", "operations", "PRECISIONS", "ALLOWED_LIBM"]

STAND_STATES = (("roll", "rad"), ("pitch", "rad"), ("yaw", "rad"),
                ("p", "rad/s"), ("q", "rad/s"), ("r", "rad/s"),
                *((f"tema{j}_{i}", "N") for j in (1, 2, 3) for i in range(1, 5)))
"""The stand step's state, in order, with units: the Euler angles, the rates the model
integrates (Euler-angle rates in the paper's form), the three EMAs of each motor's TEMA."""
STAND_UNITS = dict(STAND_STATES)
PRECISIONS = {"float": "float", "double": "double"}
"""C types of ``casadi_real`` by option."""
ALLOWED_LIBM = frozenset({"sin", "cos", "sqrt"})
"""The only <math.h> functions the exported C calls."""
_LIBM = frozenset({"sin", "cos", "tan", "asin", "acos", "atan", "atan2", "sinh", "cosh", "tanh",
                   "exp", "log", "log10", "pow", "sqrt", "fabs", "fmin", "fmax", "floor", "ceil",
                   "fmod", "erf", "expm1", "log1p", "hypot", "cbrt", "round", "trunc",
                   "copysign", "sinf", "cosf", "sqrtf", "fabsf", "fminf", "fmaxf", "tanf",
                   "expf", "logf", "powf"})


@dataclass(frozen=True)
class StandFunctions:
    """The stand step and the bench step of a closed loop, with their start states.

    Attributes
    ----------
    stand : casadi.Function
        ``qt_stand_step: (x[18], thrust[4]) -> (x_next, angles[3], rates[3])``; SI units.
    bench : casadi.Function
        ``qt_bench_step: (xb, sp[4], angles[3], rates[3]) -> (xb_next, thrust[4])``: the FC,
        the delay and the motors; ``thrust`` is the motors' thrust at the start of the period
        (what the load cells measure in it).
    stand_x0, bench_x0 : numpy.ndarray
        Level, at rest, motors at hover (as :meth:`ClosedLoop.initial_state`).
    bench_states : tuple of str
        Names of the bench step's state.
    throttle_n : float
        The total thrust command of hover [N] (the FC's throttle on the stand).
    dt : float
        Period [s].
    """

    stand: ca.Function
    bench: ca.Function
    stand_x0: np.ndarray
    bench_x0: np.ndarray
    bench_states: tuple
    throttle_n: float
    dt: float


def stand_functions(params: PhysicalParams, gains: Gains, fc: FCConfig,
                    options: ModelOptions) -> StandFunctions:
    """The stand step and the bench step cut out of :attr:`ClosedLoop.step` (see the module
    docstring), with ``params``, ``gains`` and ``fc`` as constants.

    Parameters
    ----------
    params : PhysicalParams
        The plant [SI]; ``tema_alpha`` is the stand's filter.
    gains : Gains
        The FC's gains (the bench's).
    fc : FCConfig
        The FC's settings; the period is the loop's.
    options : ModelOptions
        The model's structure (TEMA filter, no translation).

    Returns
    -------
    StandFunctions

    Raises
    ------
    InputError
        ``options`` without the stand's TEMA filter, or with translation (a stand holds the
        vehicle in place).
    """
    if options.thrust_filter != "tema" or options.translation:
        raise InputError("the stand's model filters the measured thrusts (thrust_filter='tema') "
                         "and holds the vehicle in place (translation=False)", field="options")
    loop = ClosedLoop(options)
    names = loop.state_names
    rigid = [names.index(n) for n in ("roll", "pitch", "yaw", "p", "q", "r")]
    tema = [k for k, n in enumerate(names) if n.startswith("tema")]
    motors = [names.index(f"thrust_{i}") for i in range(1, 5)]
    # the bench: the motors, the command delay and the FC's states (after the filter's)
    bench = sorted(set(motors) | {k for k, n in enumerate(names) if n.startswith("buf_")}
                   | set(range(max(tema) + 1, len(names))))
    p, g, f = (ca.DM(v.to_vector()) for v in (params, gains, fc))
    nx = len(names)

    xs = ca.SX.sym("x", len(STAND_STATES))
    thrust = ca.SX.sym("thrust", 4)
    full = [ca.SX(0)] * nx
    for k, j in zip(rigid + tema, range(len(STAND_STATES))):
        full[k] = xs[j]
    for k, j in zip(motors, range(4)):
        full[k] = thrust[j]
    x_next, _ = loop.step(ca.vertcat(*full), ca.DM.zeros(4), p, g, f)
    stand = ca.Function("qt_stand_step", [xs, thrust],
                        [x_next[rigid + tema], x_next[rigid[:3]], x_next[rigid[3:]]],
                        ["x", "thrust"], ["x_next", "angles", "rates"], {"cse": True})

    xb = ca.SX.sym("xb", len(bench))
    sp = ca.SX.sym("sp", 4)
    ang = ca.SX.sym("angles", 3)
    rates = ca.SX.sym("rates", 3)
    full = [ca.SX(0)] * nx
    for k, j in zip(bench, range(len(bench))):
        full[k] = xb[j]
    for k, j in zip(rigid, range(6)):
        full[k] = ca.vertcat(ang, rates)[j]
    xb_next, _ = loop.step(ca.vertcat(*full), sp, p, g, f)
    bench_f = ca.Function("qt_bench_step", [xb, sp, ang, rates],
                          [xb_next[bench], ca.vertcat(*[full[k] for k in motors])],
                          ["xb", "sp", "angles", "rates"], ["xb_next", "thrust"], {"cse": True})
    x0 = loop.initial_state(params)
    return StandFunctions(stand=stand, bench=bench_f, stand_x0=x0[rigid + tema],
                          bench_x0=x0[bench], bench_states=tuple(names[k] for k in bench),
                          throttle_n=float(params.mass * params.g), dt=options.dt)


def operations(f: ca.Function) -> int:
    """Arithmetic operations of an SX function (inputs, outputs and constants not counted)."""
    skip = (ca.OP_INPUT, ca.OP_OUTPUT, ca.OP_CONST)
    return sum(1 for k in range(f.n_instructions()) if f.instruction_id(k) not in skip)


def libm_calls(source: str) -> set:
    """The <math.h> functions a C source calls."""
    return {m for m in re.findall(r"(?<![A-Za-z0-9_])([a-z0-9_]+)\s*\(", source) if m in _LIBM}


_HELPERS = {  # CasADi's helpers' C99 branches, as comparisons (no libm)
    "return fmax(x, y);": "return x>y ? x : y;",
    "return fmin(x, y);": "return x<y ? x : y;",
    "return fabs(x);": "return x>0 ? x : -x;",
}


def _casadi_source(functions, real: str, allowed=ALLOWED_LIBM) -> str:
    """CasADi's C of ``functions`` (one file), with its libm helpers made comparisons and
    ``tan`` as ``sin / cos``; an InputError if it calls other libm functions than
    ``allowed``."""
    with tempfile.TemporaryDirectory(prefix="quadtune_export_") as tmp:
        cg = ca.CodeGenerator("qt_stand_model.c", {"with_header": False, "casadi_real": real,
                                                   "casadi_int": "int"})
        for f in functions:
            cg.add(f)
        cg.generate(str(tmp) + os.sep)
        code = (Path(tmp) / "qt_stand_model.c").read_text()
    for old, new in _HELPERS.items():
        code = code.replace(old, new)
    code = re.sub(r"(?<![A-Za-z0-9_])tan\(", "qt_tan(", code)
    if "qt_tan(" in code:
        code = code.replace("#include <math.h>\n", "#include <math.h>\n\nstatic casadi_real "
                            "qt_tan(casadi_real x) { return sin(x) / cos(x); }\n", 1)
    extra = libm_calls(code) - set(allowed)
    if extra:
        raise InputError(f"the generated C calls {sorted(extra)} from libm (allowed: "
                         f"{sorted(allowed)})", field="precision")
    return code


def _c_array(values) -> str:
    return ", ".join(f"{float(v):.17g}" for v in values)


def export_sources(fns: StandFunctions, precision: str = "double", *,
                   description: str = "") -> dict:
    """The C files of the stand model and its harness.

    Parameters
    ----------
    fns : StandFunctions
    precision : {"float", "double"}
        ``casadi_real`` of the generated code.
    description : str
        What the model is (the fit it comes from), for the header's comment.

    Returns
    -------
    dict of str -> str
        ``qt_stand_model.h``, ``qt_stand_model.c`` (the stand step with its header: the
        deliverable), ``qt_bench.c`` (the FC, delay and motors, for the harness) and
        ``qt_harness.c`` (a host program that closes the loop in C).
    """
    from .c_templates import render

    if precision not in PRECISIONS:
        raise InputError(f"expected precision 'float' or 'double', got {precision!r}",
                         field="precision")
    real = PRECISIONS[precision]
    common = dict(real=real, precision=precision, description=description,
                  states=[(k, n, u) for k, (n, u) in enumerate(STAND_STATES)],
                  nx=len(STAND_STATES), dt=fns.dt, x0=_c_array(fns.stand_x0))
    stand_code = _casadi_source([fns.stand], real)
    # the harness's FC wraps the yaw error with floor (host code, not the stand model)
    bench_code = _casadi_source([fns.bench], real, ALLOWED_LIBM | {"floor"}).replace(
        "qt_stand_model", "qt_bench")
    sizes = {f.name(): (f.sz_arg(), f.sz_res(), f.sz_iw(), f.sz_w())
             for f in (fns.stand, fns.bench)}
    return {
        "qt_stand_model.h": render("stand_model.h.j2", **common),
        "qt_stand_model.c": stand_code + render("stand_model.c.j2", **common,
                                                sizes=sizes["qt_stand_step"]),
        "qt_bench.c": bench_code + render("stand_bench.c.j2", **common,
                                          sizes=sizes["qt_bench_step"],
                                          nb=len(fns.bench_states),
                                          bench_states=list(fns.bench_states),
                                          xb0=_c_array(fns.bench_x0), throttle=fns.throttle_n),
        "qt_harness.c": render("stand_harness.c.j2", **common),
    }
