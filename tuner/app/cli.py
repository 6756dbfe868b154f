"""The ``quadtune`` command line: thin wrappers over library calls.

Each command's function only turns its arguments into values and calls one library function
(most of them in :mod:`quadtune.app.commands`, callable from a lab script), then prints what
was written.

Every command's errors of type :class:`model.QuadtuneError` print one line on stderr and exit
with status 2 (bad input) or 3 (numerical failure); nothing is half-written.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

from quadtune.model import InputError, NumericalError, Payload, QuadtuneError

from quadtune.app.cli_args import FREE_HELP, add_fit_args, parse_fixed, parse_free
from quadtune.app.cli_stand import add_stand_commands
from quadtune.app.defaults import SIMULATE_DURATION_S

__all__ = ["main", "build_parser"]


def _payload(args) -> Payload | None:
    if args.payload_mass is None:
        if args.payload_offset is not None:
            raise InputError("--payload-offset needs --payload-mass", field="--payload-offset")
        return None
    offset = (0.0, 0.0, 0.0)
    if args.payload_offset is not None:
        try:
            offset = tuple(float(v) for v in args.payload_offset.split(","))
        except ValueError:
            offset = ()
        if len(offset) != 3:
            raise InputError(f"expected X,Y,Z in metres, got '{args.payload_offset}'",
                             field="--payload-offset")
    return Payload(args.payload_mass, offset)


def _add_payload_args(p):
    p.add_argument("--payload-mass", type=float, metavar="KG", help="payload mass [kg]")
    p.add_argument("--payload-offset", metavar="X,Y,Z",
                   help="payload position from the frame centre [m], x forward, y right, z down")


def _cmd_vehicle(args) -> int:
    from quadtune.app.commands import load_vehicle_file

    summary = load_vehicle_file(args.file).summary(_payload(args))
    for w in summary["warnings"]:
        print(f"warning: {w}", file=sys.stderr)
    if args.json:
        print(json.dumps(summary, indent=2))
    else:
        import numpy as np

        np.set_printoptions(precision=6, suppress=True)
        print(f"{summary['name']} ({summary['layout']}, inertia model {summary['inertia_model']})")
        print(f"mass {summary['mass']:.6g} kg, hover thrust "
              f"{', '.join(f'{v:.4g}' for v in summary['hover_thrust'])} N")
        for key in ("inertia", "allocation", "mixer"):
            print(f"{key}:\n{np.array(summary[key])}")
    return 0


def _cmd_simulate(args) -> int:
    from quadtune.stand.simulate import parse_setpoints

    from quadtune.app.commands import simulate_to_csv

    saved = simulate_to_csv(args.vehicle, args.out, manoeuvre=args.manoeuvre,
                            setpoints=parse_setpoints(args.setpoint) if args.setpoint else None,
                            duration_s=args.duration, payload=_payload(args))
    print(f"wrote {saved.paths['csv']} and {saved.paths['png']}")
    return 0


def _cmd_import(args) -> int:
    from quadtune.data.importers import import_log

    for path in import_log(args.file, args.out, kind=args.kind, overwrite=args.force):
        print(f"wrote {path}")
    return 0


def _cmd_generate(args) -> int:
    from quadtune.stand.emulator import generate_datasets

    from quadtune.app.commands import load_vehicle_file

    for path in generate_datasets(load_vehicle_file(args.vehicle), args.vehicle, args.out,
                                  args.name):
        print(f"wrote {path}")
    return 0


def _cmd_replay(args) -> int:
    from quadtune.app.commands import replay_to_folder

    saved = replay_to_folder(args.dataset, args.out, vehicle_file=args.vehicle,
                             rotational=args.rotational)
    for axis, m in saved.result.fidelity.items():
        print(f"{axis:5s} modelled vs recorded: MAE {m['mae']:.4f} deg, max {m['max']:.4f} deg")
    print(f"wrote {', '.join(str(p) for p in saved.paths.values())}")
    return 0


def _cmd_fit(args) -> int:
    from quadtune.app.commands import fit_to_folder

    saved = fit_to_folder(args.dataset, args.out, vehicle_file=args.vehicle,
                          free=parse_free(args.free), mode=args.mode,
                          fixed=parse_fixed(args.fix), validation_fraction=args.validation,
                          rotational=args.rotational, plan_s=args.plan)
    result = saved.result
    print(result.to_pandas().to_string(float_format=lambda v: f"{v:.6g}"))
    for w in result.warnings_:
        print(f"warning: {w}", file=sys.stderr)
    print(f"wrote {', '.join(str(p) for p in saved.paths.values())}")
    if not result.converged:
        print(f"quadtune fit: numerical failure: {result.status_['message']} (results written, "
              "marked unconverged)", file=sys.stderr)
        return 3
    return 0


def _cmd_fit_rate(args) -> int:
    from quadtune.app.commands import fit_rate_to_folder

    saved = fit_rate_to_folder(args.log, args.out, horizon_s=args.horizon)
    print(saved.result.to_pandas().to_string())
    print(f"wrote {', '.join(str(p) for p in saved.paths.values())}")
    return 0


def _firmware_arg(args) -> str | None:
    """``--firmware`` checked before anything is read or imported: ``"family@version"`` of a
    known firmware (the message lists them), or None."""
    if getattr(args, "firmware", None) is None:
        return None
    from quadtune.firmware.base import parse_firmware

    try:
        adapter, version = parse_firmware(args.firmware)
    except InputError as exc:
        raise InputError(exc.message, field="--firmware") from None
    return f"{adapter.family}@{version}"


def _spec_arg(args):
    """The tuning spec of ``--spec`` (or the defaults), without DE when ``--no-de``."""
    from dataclasses import replace

    from quadtune.tuning.tune import TuneSpec

    if args.spec:
        from quadtune.data.inputs import require_file

        require_file(Path(args.spec), "a tuning spec TOML file")    # a FIFO would block
    spec = TuneSpec.from_toml(args.spec) if args.spec else TuneSpec()
    if getattr(args, "reference", None):
        spec = replace(spec, reference=args.reference)
    if getattr(args, "firmware", None):
        spec = replace(spec, firmware=args.firmware)
    if getattr(args, "keep_d_filter", False):
        spec = replace(spec, d_filter="keep")
    return replace(spec, de_baseline=False) if args.no_de else spec


def _cmd_tune(args) -> int:
    args.firmware = _firmware_arg(args)     # refused before any import or fit
    from quadtune.app.commands import is_flight_log, tune_log_to_folder, tune_to_folder

    if is_flight_log(args.dataset):   # a pilot's log, no stand: tuned from the log alone
        saved = tune_log_to_folder(args.dataset[0], args.out, firmware=args.firmware,
                                   vehicle_file=args.vehicle,
                                   tune_filters=not args.keep_d_filter)
        res = saved.result
        session = res.prepared.recording.meta.get("recording", {}).get("session_choice")
        if session:
            print(f"{args.dataset[0]}: tuned {session}")
        print(f"{res.verdict}: " + ("the proposed rate gains pass every check"
                                    if not res.reasons else "; ".join(res.reasons)))
        for note in res.notes:
            print(note)
        print(f"wrote {args.out} ({', '.join(sorted(p.name for p in saved.paths.values()))})")
        return 0 if res.verdict == "FLASH" else 3

    spec = _spec_arg(args)
    saved = tune_to_folder(args.dataset, args.out, vehicle_file=args.vehicle, spec=spec,
                           payload=_payload(args), free=parse_free(args.free),
                           fixed=parse_fixed(args.fix), do_fit=not args.no_fit,
                           report=not args.no_report, plan_s=args.plan)
    res = saved.result.tune
    print(f"objective ({spec.objective} of the {spec.reference}"
          f"{' and torque steps' if spec.disturbance_weight > 0 else ''}, "
          f"{spec.aggregate} over {len(res.scenarios)} scenarios): "
          f"{res.objective_before:.4g} -> {res.objective_after:.4g}")
    for sc in res.scenarios:
        failed = [k for k, ok in sc["after"]["checks"].items() if not ok]
        print(f"  {sc['name']}: {'all constraints hold' if not failed else 'FAILS ' + ', '.join(failed)}")
    print(res.status)
    sp = res.largest_safe_payload
    if sp is not None:
        def grams(v):
            return "unsafe even without payload" if v is None else f"{1000 * v:.0f} g"
        if len(sp.offsets_m) > 1:  # an offset box: the limit at its worst checked offset
            def at(v, offset):
                return "" if v is None else f" (limited at {tuple(offset)} m)"
            print(f"largest safe payload at every checked offset of the box "
                  f"{spec.payload_offset_m} m (corners and centre): current {grams(sp.before)}"
                  f"{at(sp.before, sp.offset_before_m)}, proposed {grams(sp.after)}"
                  f"{at(sp.after, sp.offset_m)}; the motors lift at least "
                  f"{1000 * sp.lift_limit_kg:.0f} g at every one")
        else:
            print(f"largest safe payload at {tuple(sp.offset_m)} m: current {grams(sp.before)}, "
                  f"proposed {grams(sp.after)} (motors lift {1000 * sp.lift_limit_kg:.0f} g)")
    report = saved.paths.get("html")
    print(f"wrote {args.out} ({len(saved.paths)} files"
          + (f"; report: {report})" if report is not None else "; no report)"))
    if not res.safe or not res.improved:
        infeasible = res.feasibility is not None and not res.feasibility.found
        print("quadtune tune: " + ("no gains in the box meet every constraint (see above); the "
                                   "current, unsafe gains are proposed: DO NOT FLASH" if infeasible
                                   else "no safe improvement; the current gains are proposed"),
              file=sys.stderr)
        return 3
    return 0


def _cmd_report(args) -> int:
    from quadtune.report.report import write_report

    paths = write_report(args.run_dir, pdf=not args.no_pdf)
    for key in ("html", "pdf", "md", "json"):
        if key in paths:
            print(f"wrote {paths[key]}")
    return 0


def _cmd_batch(args) -> int:
    args.firmware = _firmware_arg(args)     # refused before any import or fit
    from quadtune.app.batch import batch

    summary = batch(args.in_dir, args.out, jobs=args.jobs, scheduler=args.scheduler,
                    strict=args.strict, spec=_spec_arg(args), payload=_payload(args),
                    progress=not args.no_progress, force=args.force,
                    report=not args.no_report, report_pdf=not args.no_pdf)
    print(summary.table())
    print(f"wrote {summary.paths['index']}, {summary.paths['summary_csv'].name}, "
          f"{summary.paths['summary_json'].name} and {len(summary.groups)} group folder(s)")
    if "pairs" in summary.paths:
        print(f"before/after pairs of one craft with different gains: {summary.paths['pairs']}")
    if summary.exit_status:
        print(f"quadtune batch: {len(summary.failures)} failure(s) (--strict)", file=sys.stderr)
    return summary.exit_status


def _cmd_compare(args) -> int:
    from quadtune.app.commands import compare_logs_to_folder

    saved = compare_logs_to_folder(args.log_a, args.log_b, args.out)
    result = saved.result
    for axis, a in result.axes.items():
        word = "undetermined" if a.agree is None else ("yes" if a.agree else "no")
        print(f"{axis:5s} model ranks as measured: {word}: {a.reason}")
    for note in result.notes:
        print(f"note: {note}")
    print(f"wrote {', '.join(str(p) for p in saved.paths.values())}")
    return 0


def _cmd_demo(args) -> int:
    from quadtune.app.commands import write_demo

    written = write_demo(args.vehicle, args.out)
    print(f"wrote {len(written)} simulations (CSV + PNG) into {args.out}")
    return 0


def _add_tuning_args(p) -> None:
    """The options of ``tune`` and ``batch``: the spec, its reference, a payload, no DE, no
    report."""
    p.add_argument("--spec", help="tuning specification TOML (see datasets/tune_spec.toml)")
    p.add_argument("--reference", choices=("steps", "doublets", "recorded"),
                   help="what the objective tracks: standard steps, doublets, or the recordings' "
                        "desired angles (overrides the spec's reference)")
    _add_payload_args(p)
    p.add_argument("--no-de", action="store_true", help="skip the differential-evolution baseline")
    p.add_argument("--no-report", action="store_true",
                   help="do not write report/ (of each group, for batch)")
    p.add_argument("--firmware", metavar="NAME@VER",
                   help="the FC's firmware, e.g. betaflight@4.5, px4@1.15, ardupilot@4.5: tune "
                        "within its parameter ranges and controller structure and write only its "
                        "file (default: the vehicle file's [fc] firmware, else one file per "
                        "firmware family)")


_PAPER_VEHICLE = "datasets/vehicles/paper_x.toml"   # the paper's quadcopter, in the repository

def build_parser() -> argparse.ArgumentParser:
    """The argument parser of the ``quadtune`` command."""
    parser = argparse.ArgumentParser(
        prog="quadtune",
        description="Tune quadcopter flight-controller PID gains from stand recordings and logs.")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    p = sub.add_parser("batch", help="fit and tune every vehicle's recordings under a folder")
    p.add_argument("in_dir", metavar="DIR",
                   help="folder searched recursively for recordings (table + TOML sidecar)")
    p.add_argument("--out", required=True, metavar="DIR",
                   help="one run folder per group, summary.csv, summary.json, index.html")
    p.add_argument("--jobs", type=int, metavar="N",
                   help="local worker processes (default: the number of CPUs)")
    p.add_argument("--scheduler", metavar="ADDRESS",
                   help="run on this Dask scheduler (e.g. tcp://host:8786) instead")
    _add_tuning_args(p)
    p.add_argument("--strict", action="store_true",
                   help="exit with status 1 when any recording or group failed")
    p.add_argument("--force", action="store_true",
                   help="redo also the groups whose inputs and spec are unchanged")
    p.add_argument("--no-pdf", action="store_true", help="reports without the PDF")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=_cmd_batch)

    p = sub.add_parser("compare", help="before/after: two flight logs of one craft with "
                                        "different gains, measured and predicted steps")
    p.add_argument("log_a", metavar="LOG_A", help="the 'before' log (.bbl/.bfl or recording)")
    p.add_argument("log_b", metavar="LOG_B", help="the 'after' log, other gains")
    p.add_argument("--out", required=True, metavar="DIR",
                   help="pair.json, pair.md, pair.html, one figure per axis")
    p.set_defaults(func=_cmd_compare)

    p = sub.add_parser("vehicle", help="print what the model derives from a vehicle file")
    p.add_argument("file", help="vehicle TOML file")
    p.add_argument("--json", action="store_true", help="JSON output")
    _add_payload_args(p)
    p.set_defaults(func=_cmd_vehicle)

    p = sub.add_parser("simulate", help="simulate an open-loop manoeuvre or a closed-loop step")
    p.add_argument("--vehicle", required=True, help="vehicle TOML file")
    p.add_argument("--manoeuvre", help="hover, climb, roll-left, roll-right, pitch-forward, "
                   "pitch-back, yaw-left, yaw-right (open loop)")
    p.add_argument("--setpoint", action="append", metavar="AXIS=DEG",
                   help="closed-loop step, e.g. pitch=12 (repeatable)")
    p.add_argument("--duration", type=float, default=SIMULATE_DURATION_S, metavar="S",
                   help="seconds (default %(default)g)")
    p.add_argument("--out", required=True, metavar="FILE.csv", help="output CSV (PNG beside it)")
    _add_payload_args(p)
    p.set_defaults(func=_cmd_simulate)

    p = sub.add_parser("import", help="convert a PX4 ULog, Betaflight blackbox or stand CSV")
    p.add_argument("file", help="log file")
    p.add_argument("--out", required=True, metavar="DIR", help="output folder")
    p.add_argument("--kind", choices=("px4", "betaflight", "rcbench"),
                   help="format (default: from the file's content and name)")
    p.add_argument("--force", action="store_true", help="replace existing outputs")
    p.set_defaults(func=_cmd_import)

    p = sub.add_parser("replay", help="drive the model with a recording's thrusts; paper metrics")
    p.add_argument("dataset", help="recording (CSV + TOML sidecar)")
    p.add_argument("--vehicle", help="vehicle TOML (default: the sidecar's)")
    p.add_argument("--rotational", default="paper", choices=("paper", "newton_euler"))
    p.add_argument("--out", required=True, metavar="DIR")
    p.set_defaults(func=_cmd_replay)

    p = sub.add_parser("fit", help="fit physical parameters to recordings")
    p.add_argument("dataset", nargs="+", help="recordings of one vehicle")
    add_fit_args(p, free_help=FREE_HELP,
                  fix_help="set a parameter that is not free, e.g. c_m=0.0145 (repeatable)")
    p.add_argument("--mode", default="closed_loop", choices=("closed_loop", "open_loop"))
    p.add_argument("--validation", type=float, metavar="FRACTION",
                   help="final fraction held out (default: the fit's, 0.25)")
    p.add_argument("--rotational", default="paper", choices=("paper", "newton_euler"))
    p.add_argument("--plan", type=float, metavar="S",
                   help="also write plan/: the S-second stand programme that would tighten this "
                        "fit most")
    p.add_argument("--out", required=True, metavar="DIR")
    p.set_defaults(func=_cmd_fit)

    p = sub.add_parser("fit-rate", help="identify the rate loop from a flight log (BF, PX4)")
    p.add_argument("log", help="Betaflight .bbl/.bfl, PX4 .ulg or a recording CSV")
    p.add_argument("--horizon", type=float, metavar="S",
                   help="prediction horizon of the windows [s] (default: the fit's, 0.05)")
    p.add_argument("--out", required=True, metavar="DIR")
    p.set_defaults(func=_cmd_fit_rate)

    p = sub.add_parser("tune", help="fit the vehicle to recordings, then tune its PID gains")
    p.add_argument("dataset", nargs="+", help="recordings of one vehicle (the first one's FC gains "
                   "are the current gains), or one Betaflight flight log (.bbl/.bfl, or its "
                   "converted recording): its rate gains tuned from the log alone")
    _add_tuning_args(p)
    add_fit_args(p, free_help=FREE_HELP, fix_help="the fit's fixed values")
    p.add_argument("--no-fit", action="store_true", help="tune the vehicle file as it is")
    p.add_argument("--keep-d-filter", action="store_true",
                   help="keep the D-term cutoffs (a flight log: and the gyro low-pass) as "
                        "flown; default: tuned against the gyro noise of the log or of the "
                        "stand recordings' p, q, r, within the firmware's ranges (the spec's "
                        "d_filter = \"keep\")")
    p.add_argument("--plan", type=float, metavar="S",
                   help="also write fit/plan/ (linked from the report): the S-second stand "
                        "programme that would tighten the fit most")
    p.add_argument("--out", required=True, metavar="DIR")
    p.set_defaults(func=_cmd_tune)

    add_stand_commands(sub)

    p = sub.add_parser("report", help="write the report of a tuning run folder")
    p.add_argument("run_dir", help="a folder written by quadtune tune")
    p.add_argument("--no-pdf", action="store_true", help="HTML, Markdown and JSON only")
    p.set_defaults(func=_cmd_report)

    p = sub.add_parser("generate", help="write the emulated stand recordings (paper's manoeuvres)")
    p.add_argument("--vehicle", default=_PAPER_VEHICLE, help="nominal vehicle")
    p.add_argument("--name", action="append", help="only these datasets (repeatable)")
    p.add_argument("--out", default="datasets/generated", metavar="DIR")
    p.set_defaults(func=_cmd_generate)

    p = sub.add_parser("demo", help="simulate the paper's checks and a pitch step into a folder")
    p.add_argument("--vehicle", default=_PAPER_VEHICLE, help="vehicle TOML file")
    p.add_argument("--out", default="reports/demo", metavar="DIR")
    p.set_defaults(func=_cmd_demo)
    return parser


_CLI_NAMES = {"overwrite": "--force", "out_dir": "--out"}
"""Library argument names an InputError may name, and the command-line flag the user sets."""

_POSITIONAL = {"dataset": "DATASET", "file": "FILE", "in_dir": "DIR", "log": "LOG",
               "vehicle_file": "VEHICLE", "fit_dir": "FIT_DIR",
               "log_a": "LOG_A", "log_b": "LOG_B",
               "run_dir": "RUN_DIR"}
"""Positional arguments by their ``dest``, as the usage line names them."""


def _input_message(exc: InputError) -> str:
    """``exc`` in the words of the command line (``--force``, not ``overwrite=True``)."""
    flag = _CLI_NAMES.get(exc.field)
    if flag is None:
        return str(exc)
    message = exc.message.replace(f"{exc.field}=True", flag)
    if flag not in message:
        message = f"{message} ({flag})"
    return str(InputError(message, path=exc.path, row=exc.row))


def _argument_of(args, filename) -> str | None:
    """The command-line argument whose path is ``filename`` or a folder holding it."""
    if filename is None:
        return None
    target = Path(str(filename)).absolute()
    for dest, value in vars(args).items():
        for item in value if isinstance(value, list) else [value]:
            if not isinstance(item, str) or not item:
                continue
            given = Path(item).absolute()
            if target == given or given in target.parents or target in given.parents:
                return _POSITIONAL.get(dest, "--" + dest.replace("_", "-"))
    return None


def _os_message(exc: OSError, args) -> str:
    """One line for a file-system error: the file, the reason, the argument that named it."""
    where = exc.filename
    flag = _argument_of(args, where)
    if where is None and getattr(args, "out", None):
        where, flag = args.out, "--out"               # a write that failed inside --out
    reason = exc.strerror or str(exc)
    if isinstance(exc, (FileExistsError, NotADirectoryError)) and where is not None \
            and Path(str(where)).is_file():
        reason = f"{reason}: a file where a folder is needed"
    told = f" (given by {flag})" if flag else ""
    return f"{where}: {reason}{told}" if where is not None else reason


def _check_numbers(args) -> None:
    """The number options of every command, checked before any work: finite and in their
    ranges (the library checks them again; here a bad one costs no import)."""
    from quadtune.identify.defaults import VALIDATION_FRACTION_MAX

    from quadtune.app.defaults import HORIZON_MAX_S, SIMULATE_MAX_S

    ranges = {"validation": (0.0, VALIDATION_FRACTION_MAX, "a fraction of each recording, "
                             f"0 <= f < {VALIDATION_FRACTION_MAX:g}"),
              "horizon": (0.0, HORIZON_MAX_S, f"s, 0 < h <= {HORIZON_MAX_S:g}"),
              "duration": (0.0, SIMULATE_MAX_S, f"s, 0 < d <= {SIMULATE_MAX_S:g}"),
              "payload_mass": (0.0, math.inf, "kg, >= 0")}
    for dest, (lo, hi, allowed) in ranges.items():
        value = getattr(args, dest, None)
        if value is None:
            continue
        inside = math.isfinite(value) and (lo <= value if dest in ("validation", "payload_mass")
                                           else lo < value) and value <= hi
        if dest == "validation":
            inside = inside and value < hi
        if not inside:
            raise InputError(f"expected {allowed}, got {value:g}",
                             field="--" + dest.replace("_", "-"))
    jobs = getattr(args, "jobs", None)
    if jobs is not None and jobs < 1:
        raise InputError(f"expected a number of worker processes >= 1, got {jobs}",
                         field="--jobs")


def main(argv=None) -> int:
    """Run the ``quadtune`` command; returns the exit status.

    :class:`~quadtune.model.InputError` and file-system errors (an :class:`OSError` with an
    ``errno``: unreadable, missing, a folder, read-only, disk full) print one line naming the
    file and exit with 2; :class:`~quadtune.model.NumericalError` exits with 3. Anything else
    is a bug and keeps its traceback.
    """
    import logging

    logging.basicConfig(level=logging.WARNING, format="quadtune: %(message)s")
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        _check_numbers(args)
        return args.func(args)
    except InputError as exc:
        print(f"quadtune {args.command}: error: {_input_message(exc)}", file=sys.stderr)
        return 2
    except OSError as exc:
        if exc.errno is None:                          # not the file system's: a bug
            raise
        print(f"quadtune {args.command}: error: {_os_message(exc, args)}", file=sys.stderr)
        return 2
    except NumericalError as exc:
        print(f"quadtune {args.command}: numerical failure: {exc}", file=sys.stderr)
        return 3
    except QuadtuneError as exc:
        print(f"quadtune {args.command}: error: {exc}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
