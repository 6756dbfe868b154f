"""The fitted model for the stand's microcontroller: C99 files and a host harness.

:func:`export_stand_model` writes the stand step of :mod:`quadtune.model.c_export` (measured
thrusts in, angles and rates out, with the stand's TEMA filter) as ``qt_stand_model.h`` /
``qt_stand_model.c``, the FC-and-motors bench and a host program that closes the loop in C
(``qt_bench.c``, ``qt_harness.c``), a ``Makefile`` for the harness and ``export.json`` (state
layout, units, parameters, operations per step).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from quadtune.model import FCConfig, Gains, ModelOptions, PhysicalParams
from quadtune.model.c_export import STAND_STATES, export_sources, operations, stand_functions

from quadtune.data.atomic import write_text
from quadtune.data.jsonio import write_json
from quadtune.stand.run import stand_options

__all__ = ["ExportResult", "export_stand_model", "HARNESS_FLAGS"]

HARNESS_FLAGS = ("-std=c99", "-Wall", "-Werror", "-O2")
"""Flags of the harness's Makefile (and of the test that builds it)."""


@dataclass(frozen=True, kw_only=True)
class ExportResult:
    """What :func:`export_stand_model` wrote.

    Attributes
    ----------
    files : dict of str -> pathlib.Path
        By file name.
    precision : str
        ``"float"`` or ``"double"``.
    dt : float
        Period of one step [s].
    states : tuple of (str, str)
        The stand step's state: name and unit, in order.
    operations : int
        Arithmetic operations of one stand step (CasADi's instructions without inputs,
        outputs and constants).
    bench_operations : int
        The same for the harness's bench step (FC, delay, motors).
    options : ModelOptions
        The model structure exported.
    """

    files: dict
    precision: str
    dt: float
    states: tuple
    operations: int
    bench_operations: int
    options: ModelOptions

    def to_dict(self) -> dict:
        """JSON-ready."""
        return {"precision": self.precision, "dt_s": self.dt,
                "states": [{"index": k, "name": n, "unit": u}
                           for k, (n, u) in enumerate(self.states)],
                "operations_per_step": self.operations,
                "bench_operations_per_step": self.bench_operations,
                "rotational": self.options.rotational,
                "delay_steps": self.options.delay_steps,
                "files": sorted(self.files)}


def export_stand_model(params: PhysicalParams, gains: Gains, fc: FCConfig, out_dir, *,
                       precision: str = "double", rotational: str = "paper",
                       description: str = "") -> ExportResult:
    """Write the stand model's C files into ``out_dir``.

    Parameters
    ----------
    params : PhysicalParams
        The plant (fitted values; its ``tema_alpha`` is the stand's filter).
    gains : Gains
        The FC's gains (the harness's bench flies them).
    fc : FCConfig
        The FC's settings (loop rate = the model's step).
    out_dir : path-like
    precision : {"float", "double"}
    rotational : {"paper", "newton_euler"}
        The rigid body's form (the fit's).
    description : str
        Where the model comes from, for the header.

    Returns
    -------
    ExportResult
    """
    options = stand_options(fc, rotational)
    fns = stand_functions(params, gains, fc, options)
    sources = export_sources(fns, precision, description=description)
    out = Path(out_dir)
    files = {name: write_text(out / name, text) for name, text in sources.items()}
    objects = " ".join(n for n in sorted(sources) if n.endswith(".c"))
    files["Makefile"] = write_text(out / "Makefile", (
        "# the host harness of the stand model (quadtune export-c)\n"
        f"CFLAGS ?= {' '.join(HARNESS_FLAGS)}\n"
        f"qt_harness: {objects} qt_stand_model.h\n"
        f"\t$(CC) $(CFLAGS) -o $@ {objects} -lm\n"))
    result = ExportResult(files=files, precision=precision, dt=options.dt, states=STAND_STATES,
                          operations=operations(fns.stand),
                          bench_operations=operations(fns.bench), options=options)
    files["export.json"] = write_json(out / "export.json", {
        **result.to_dict(), "description": description, "params": params.to_dict(),
        "gains": gains.to_dict(), "loop_rate_hz": fc.loop_rate_hz})
    return result
