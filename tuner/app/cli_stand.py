"""The ``quadtune`` commands of the stand's side of the loop: ``plan`` (an excitation programme),
``check`` (what recordings can identify, before a fit) and ``export-c`` (the fitted model as C
for the stand's microcontroller). Each only parses its arguments and calls one function of
:mod:`quadtune.app.commands`."""

from __future__ import annotations

import sys

from quadtune.app.cli_args import FREE_HELP, add_fit_args, parse_fixed, parse_floats, parse_free

__all__ = ["add_stand_commands"]


def _limits(args):
    from quadtune.app.commands import stand_limits

    return stand_limits(parse_floats(args.cmd_range, "--cmd-range", (2,)),
                        parse_floats(args.angle_range, "--angle-range", (1, 3)))


def _cmd_plan(args) -> int:
    from quadtune.app.commands import plan_to_folder

    saved = plan_to_folder(args.vehicle_file, args.out, args.duration,
                           free=parse_free(args.free), fixed=parse_fixed(args.fix),
                           like=args.like, limits=_limits(args),
                           validation_fraction=args.validation)
    res = saved.result
    for seg in res.segments:
        m = seg["manoeuvre"]
        print(f"{seg['t_start_s']:6.2f} s  {m['label']:32s} "
              + ", ".join(f"{a:5.2f}" for a in m["amplitude_deg"]) + f" deg  ({seg['part']})")
    table = res.prediction.to_pandas()
    table["paper_steps_relative_pct"] = [res.baseline.parameter(n).relative_pct
                                         for n in res.prediction.names]
    print(table.to_string(float_format=lambda v: f"{v:.4g}"))
    for w in res.warnings + res.prediction.warnings:
        print(f"warning: {w}", file=sys.stderr)
    for g in res.inseparable:
        print(f"stand: {g.sentence()}")
    print(f"wrote {', '.join(str(p) for p in saved.paths.values())}")
    return 0 if res.within_limits else 3


def _cmd_check(args) -> int:
    from quadtune.app.commands import check_recordings

    saved = check_recordings(args.dataset, args.out, vehicle_file=args.vehicle,
                             free=parse_free(args.free), fixed=parse_fixed(args.fix),
                             limits=_limits(args))
    print(saved.result.to_pandas().to_string(float_format=lambda v: f"{v:.4g}"))
    for line in saved.result.lines():
        print(line)
    if saved.paths:
        print(f"wrote {', '.join(str(p) for p in saved.paths.values())}")
    return 0


def _cmd_export_c(args) -> int:
    from quadtune.app.commands import export_c_to_folder

    saved = export_c_to_folder(args.fit_dir, args.out, precision=args.precision,
                               tema_alpha=args.tema_alpha, rotational=args.rotational)
    res = saved.result
    print(f"stand step: {len(res.states)} states, {res.operations} operations per "
          f"{res.dt * 1000:g} ms step ({res.precision})")
    print(f"wrote {', '.join(str(p) for p in saved.paths.values())}")
    return 0


def _add_limit_args(p) -> None:
    """The stand's limits of ``plan`` and ``check``."""
    p.add_argument("--cmd-range", metavar="LO,HI",
                   help="motor commands the manoeuvres stay within, 0..1 (default 0.05,0.95)")
    p.add_argument("--angle-range", metavar="DEG[,DEG,DEG]",
                   help="largest |roll|, |pitch|, |yaw| of the stand [deg] (default 20)")



def add_stand_commands(sub) -> None:
    """Add ``plan``, ``check`` and ``export-c`` to the ``quadtune`` subparsers ``sub``."""
    p = sub.add_parser("plan", help="design an excitation programme for the stand (optimal "
                                     "experiment design)")
    p.add_argument("vehicle_file", metavar="VEHICLE",
                   help="vehicle TOML file (its [fc] gains fly)")
    p.add_argument("--duration", type=float, required=True, metavar="S",
                   help="length of the programme [s] (the paper's step sequence: 17)")
    p.add_argument("--free", help=FREE_HELP)
    p.add_argument("--fix", action="append", metavar="NAME=VALUE",
                   help="a value the fit will hold, e.g. c_m=0.0145 from a torque cell "
                        "(repeatable)")
    p.add_argument("--like", metavar="RECORDING",
                   help="a recording of this stand: its FC gains, settings and [stand] are used")
    _add_limit_args(p)
    p.add_argument("--validation", type=float, metavar="FRACTION",
                   help="share the fit will hold out (default: the fit's, 0.25)")
    p.add_argument("--out", required=True, metavar="DIR",
                   help="plan.csv, plan.png, plan.json, plan.md")
    p.set_defaults(func=_cmd_plan)

    p = sub.add_parser("check", help="before a fit: what recordings can identify, and the "
                                      "manoeuvre to add")
    p.add_argument("dataset", nargs="+", metavar="RECORDING", help="recordings of one vehicle")
    add_fit_args(p, free_help=FREE_HELP, fix_help="a value the fit will hold (repeatable)")
    _add_limit_args(p)
    p.add_argument("--out", metavar="DIR", help="also write check.json and check.md")
    p.set_defaults(func=_cmd_check)

    p = sub.add_parser("export-c", help="the fitted model's stand step as C99 for the stand's "
                                         "microcontroller, with a host harness")
    p.add_argument("fit_dir", metavar="FIT_DIR",
                   help="a fit folder (quadtune fit --out) or a run folder with fit/")
    p.add_argument("--precision", choices=("float", "double"), default="double",
                   help="C type of the arithmetic (default %(default)s)")
    p.add_argument("--tema-alpha", type=float, metavar="ALPHA",
                   help="the stand's TEMA factor (default: fitted, or the recordings' [stand])")
    p.add_argument("--rotational", default="paper", choices=("paper", "newton_euler"),
                   help="the rigid body's form (the fit's; default %(default)s)")
    p.add_argument("--out", required=True, metavar="DIR",
                   help="qt_stand_model.h/.c, qt_bench.c, qt_harness.c, Makefile, export.json")
    p.set_defaults(func=_cmd_export_c)
