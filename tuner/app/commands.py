"""What each ``quadtune`` command does, as library functions a lab script can call.

The CLI (:mod:`quadtune.app.cli`) parses arguments and calls one of these; each loads its
inputs, runs one library verb and writes its outputs, and returns what it wrote.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from quadtune.model import InputError, load_vehicle

from quadtune.app.defaults import (DEMO_MANOEUVRE_S, DEMO_STEP_DEG, DEMO_STEP_S,
                                   SIMULATE_DURATION_S)

__all__ = ["Saved", "is_flight_log", "tune_log_to_folder", "compare_logs_to_folder",
           "load_recordings", "load_vehicle_file", "require_fit_columns", "simulate_to_csv",
           "replay_to_folder", "fit_to_folder", "fit_rate_to_folder", "tune_to_folder",
           "write_demo", "plan_to_folder", "check_recordings", "stand_limits",
           "export_c_to_folder", "read_fit_folder"]


@dataclass(frozen=True, kw_only=True)
class Saved:
    """A library result and the files it was written to.

    Attributes
    ----------
    result : object
        The verb's result (``FitResult``, ``RunResult``, ``RateFitResult``, ...).
    paths : dict of str -> pathlib.Path
        The files written.
    """

    result: object
    paths: dict


def load_recordings(paths) -> list:
    """The recordings at ``paths`` (:func:`quadtune.data.recording.load_recording`).

    Raises
    ------
    InputError
        No path given, or a recording does not load.
    """
    from quadtune.data.recording import load_recording

    if not paths:
        raise InputError("no recordings given", field="DATASET")
    return [load_recording(p) for p in paths]


def load_vehicle_file(path):
    """:func:`quadtune.model.load_vehicle`, after checking that ``path`` is a regular file (a
    FIFO would block the read).

    Raises
    ------
    InputError
        Missing, a folder, a special file, or an invalid vehicle.
    """
    from quadtune.data.inputs import require_file

    require_file(Path(path), "a vehicle TOML file")
    return load_vehicle(path)


def _vehicle(path):
    return load_vehicle_file(path) if path else None


_ANGLES = ("roll", "pitch", "yaw")
_MOTOR_PARAMETERS = ("tau_motor", "delay", "tema_alpha", "gain_", "offset_")
"""Free parameters (names or prefixes) only the recorded thrusts identify: the motor's lag, delay,
filter and thrust curve act on the angles only through the thrusts."""


def require_fit_columns(recordings, mode: str, free, purpose: str) -> None:
    """Check that every recording has the columns a fit of ``free`` in ``mode`` needs.

    ``closed_loop``: the desired angles (the loop's input) and the angles (its output); the
    thrusts ``thrust_1..4`` when a motor parameter is free. ``open_loop``: thrusts and angles.

    Raises
    ------
    InputError
        Naming the recording, the missing columns and close matches among its columns.
    """
    from quadtune.data.columns import SETPOINT_COLUMNS, THRUST_COLUMNS, require_columns

    motor = [n for n in free if n.startswith(_MOTOR_PARAMETERS)]
    for rec in recordings:
        wanted = list(_ANGLES)
        if mode == "closed_loop":
            wanted = list(SETPOINT_COLUMNS) + wanted
        if mode != "closed_loop" or motor:
            wanted += THRUST_COLUMNS
        why = purpose if mode != "closed_loop" or not motor else (
            f"{purpose} (free {', '.join(motor)}: identified from the thrusts)")
        require_columns(rec.columns, wanted, purpose=why, path=rec.path)


def _out_folder(out_dir) -> Path:
    """``out_dir`` as a Path, refused when it is an existing file (not a folder)."""
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise InputError("the output folder is an existing file; give a folder", path=out,
                         field="--out")
    return out


def simulate_to_csv(vehicle_file, out, *, manoeuvre: str | None = None,
                    setpoints: dict | None = None, duration_s: float = SIMULATE_DURATION_S,
                    payload=None) -> Saved:
    """Simulate an open-loop manoeuvre (default hover) or closed-loop steps into ``out`` (CSV)
    and a plot beside it (PNG).

    Parameters
    ----------
    vehicle_file : path-like
    out : path-like
        Ends in ``.csv``.
    manoeuvre : str, optional
        See :data:`quadtune.stand.simulate.MANOEUVRES` (open loop).
    setpoints : dict, optional
        Axis -> step [deg] (closed loop); not with ``manoeuvre``.
    duration_s : float
        [s]
    payload : model.Payload, optional
    """
    from quadtune.stand.simulate import simulate_manoeuvre, simulate_setpoints

    vehicle = load_vehicle_file(vehicle_file)
    if setpoints:
        if manoeuvre:
            raise InputError("give either --manoeuvre or --setpoint, not both", field="--setpoint")
        result = simulate_setpoints(vehicle, setpoints, duration_s, payload=payload)
    else:
        result = simulate_manoeuvre(vehicle, manoeuvre or "hover", duration_s, payload=payload)
    out = Path(out)
    if out.suffix.lower() != ".csv":
        raise InputError(f"expected an output file ending in .csv, got '{out}'", field="--out")
    result.to_csv(out)
    result.plot(out.with_suffix(".png"))
    return Saved(result=result, paths={"csv": out, "png": out.with_suffix(".png")})


def replay_to_folder(dataset, out_dir, *, vehicle_file=None, rotational: str = "paper") -> Saved:
    """Drive the model with a recording's thrusts (:func:`quadtune.stand.replay.replay`); save."""
    from quadtune.stand.replay import replay

    _out_folder(out_dir)
    result = replay(load_recordings([dataset])[0], _vehicle(vehicle_file), rotational=rotational)
    return Saved(result=result, paths=result.save(out_dir))


def fit_to_folder(datasets, out_dir, *, vehicle_file=None, free=None, mode: str = "closed_loop",
                  fixed=None, validation_fraction: float | None = None,
                  rotational: str = "paper", plan_s: float | None = None) -> Saved:
    """Fit physical parameters to recordings (:func:`quadtune.identify.fit.fit`); save.

    ``free`` None: :data:`quadtune.identify.fit.DEFAULT_FREE`; ``validation_fraction`` None:
    the fit's default; ``plan_s``: also write the stand programme of that length [s] that
    would tighten the fit into ``out_dir/plan`` (:func:`quadtune.identify.plan.plan_for_fit`).
    """
    from quadtune.identify.fit import DEFAULT_FREE, fit
    from quadtune.identify.plan import check_plan_duration, plan_for_fit

    options = {} if validation_fraction is None else {"validation_fraction": validation_fraction}
    _out_folder(out_dir)
    if plan_s is not None:
        check_plan_duration(plan_s)
    recordings = load_recordings(datasets)
    free = list(DEFAULT_FREE if free is None else free)
    require_fit_columns(recordings, mode, free, purpose=f"the {mode.replace('_', '-')} fit")
    result = fit(recordings, _vehicle(vehicle_file), free, mode=mode, fixed=fixed,
                 rotational=rotational, **options)
    paths = result.save(out_dir)
    if plan_s is not None and result.converged:
        paths.update({f"plan_{k}": v for k, v in
                      plan_for_fit(result, plan_s).save(Path(out_dir) / "plan").items()})
    return Saved(result=result, paths=paths)


def fit_rate_to_folder(log, out_dir, *, horizon_s: float | None = None) -> Saved:
    """Identify the rate loop of a flight log (:func:`quadtune.identify.rate_loop.fit_rate_loop`
    at the log's analysis rate, :func:`quadtune.flightlog.prepare.at_fit_rate`) and save it
    (:func:`quadtune.flightlog.source.save_rate_fit`); ``horizon_s`` None: the fit's default
    [s]."""
    from quadtune.identify.rate_loop import fit_rate_loop
    from quadtune.flightlog.prepare import at_fit_rate
    from quadtune.flightlog.source import read_flight_log, save_rate_fit

    options = {} if horizon_s is None else {"horizon_s": horizon_s}
    _out_folder(out_dir)
    result = fit_rate_loop(at_fit_rate(read_flight_log(log)), **options)
    return Saved(result=result, paths=save_rate_fit(result, out_dir))


def tune_to_folder(datasets, out_dir, *, vehicle_file=None, spec=None, payload=None, free=None,
                   fixed=None, do_fit: bool = True, report: bool = True,
                   plan_s: float | None = None) -> Saved:
    """Fit then tune (:func:`quadtune.app.pipeline.tune_recordings`); save the run folder and,
    with ``report``, its report (:func:`quadtune.report.report.write_report`).

    ``spec`` None: ``TuneSpec()``; ``free`` None: :data:`quadtune.identify.fit.DEFAULT_FREE`;
    ``plan_s``: also the stand programme of that length [s] that would tighten the fit
    (``fit/plan/``, linked from the report).
    """
    from quadtune.app.pipeline import tune_recordings
    from quadtune.identify.fit import DEFAULT_FREE
    from quadtune.tuning.tune import TuneSpec

    _out_folder(out_dir)
    recordings = load_recordings(datasets)
    free = list(DEFAULT_FREE if free is None else free)
    if do_fit:
        require_fit_columns(recordings, "closed_loop", free, purpose="tune (its closed-loop fit)")
    from quadtune.app.pipeline import NotTunedError

    try:
        run = tune_recordings(recordings, vehicle=_vehicle(vehicle_file),
                              spec=spec if spec is not None else TuneSpec(), payload=payload,
                              free=free, fixed=fixed, do_fit=do_fit, plan_s=plan_s)
    except NotTunedError as exc:   # keep what the fit found, then report the failure
        if exc.fit is not None:
            exc.fit.save(Path(out_dir) / "fit")
        raise
    paths = run.save(out_dir)
    if report:
        from quadtune.report.report import write_report

        paths.update(write_report(out_dir))
    return Saved(result=run, paths=paths)


def is_flight_log(datasets) -> bool:
    """Whether ``quadtune tune``'s arguments are one flight log: a raw ``.bbl``, ``.bfl`` or
    ``.ulg``, or one converted recording of a flight log
    (:func:`quadtune.flightlog.source.is_flight_log`)."""
    from quadtune.flightlog.source import is_flight_log as one_flight_log

    return len(datasets) == 1 and one_flight_log(datasets[0])


def tune_log_to_folder(log, out_dir, *, firmware=None, vehicle_file=None, prepared=None,
                       report: bool = True, tune_filters: bool = True) -> Saved:
    """Tune the rate gains from a flight log alone
    (:func:`quadtune.flightlog.tune.tune_flight_log`) into ``out_dir``, and render its report
    (:func:`quadtune.report.log_report.write_log_report`)."""
    from quadtune.flightlog.tune import tune_flight_log

    _out_folder(out_dir)
    result = tune_flight_log(log, out_dir, firmware=firmware, vehicle=_vehicle(vehicle_file),
                             prepared=prepared, tune_filters=tune_filters)
    if report:
        import dataclasses
        import time

        from quadtune.report.log_report import write_log_report

        t0 = time.perf_counter()
        result = result.with_files(**write_log_report(out_dir))
        result = dataclasses.replace(result, stage_s={**result.stage_s,
                                                      "report": time.perf_counter() - t0})
    return Saved(result=result, paths=dict(result.files))


def compare_logs_to_folder(log_a, log_b, out_dir, *, report: bool = True, **options) -> Saved:
    """Compare two flight logs of one craft (:func:`quadtune.flightlog.pair.compare_flight_logs`)
    into ``out_dir`` and render the pair's report
    (:func:`quadtune.report.log_report.write_pair_report`)."""
    from quadtune.flightlog.pair import compare_flight_logs

    _out_folder(out_dir)
    result = compare_flight_logs(log_a, log_b, out_dir, **options)
    paths = dict(result.files)
    if report:
        from quadtune.report.log_report import write_pair_report

        paths.update(write_pair_report(out_dir))
    return Saved(result=result, paths=paths)


def stand_limits(cmd_range=None, angle_range_deg=None):
    """The stand's limits (:class:`quadtune.identify.design.StandLimits`): the defaults where
    an argument is None; one angle [deg] stands for all three axes."""
    from quadtune.identify.design import StandLimits

    options = {}
    if cmd_range is not None:
        options["cmd_range"] = tuple(cmd_range)
    if angle_range_deg is not None:
        a = tuple(angle_range_deg)
        options["angle_range_deg"] = a * 3 if len(a) == 1 else a
    return StandLimits(**options)


def plan_to_folder(vehicle_file, out_dir, duration_s: float, *, free=None, fixed=None,
                   like=None, limits=None, validation_fraction: float | None = None) -> Saved:
    """Design an excitation programme (:func:`quadtune.identify.plan.plan`) for the vehicle of
    ``vehicle_file`` and write it into ``out_dir`` (``plan.csv``, ``plan.png``, ``plan.json``,
    ``plan.md``).

    ``free`` None: the fit's default; ``like``: a recording of the stand whose sidecar gives
    the FC gains and the stand's settings; ``limits`` None: the defaults.
    """
    from quadtune.identify.defaults import DEFAULT_FREE, VALIDATION_FRACTION
    from quadtune.identify.plan import plan

    _out_folder(out_dir)
    vehicle = load_vehicle_file(vehicle_file)
    like_rec = load_recordings([like])[0] if like is not None else None
    result = plan(vehicle, duration_s, free=list(DEFAULT_FREE if free is None else free),
                  fixed=fixed, like=like_rec, limits=limits or stand_limits(),
                  validation_fraction=(VALIDATION_FRACTION if validation_fraction is None
                                       else validation_fraction))
    return Saved(result=result, paths=result.save(out_dir))


def check_recordings(datasets, out_dir=None, *, vehicle_file=None, free=None, fixed=None,
                     limits=None) -> Saved:
    """What a fit of the recordings can identify, before it
    (:func:`quadtune.identify.check.check`); written into ``out_dir`` (``check.json``,
    ``check.md``) when given."""
    from quadtune.identify.check import check
    from quadtune.identify.defaults import DEFAULT_FREE

    if out_dir is not None:
        _out_folder(out_dir)
    recordings = load_recordings(datasets)
    free = list(DEFAULT_FREE if free is None else free)
    require_fit_columns(recordings, "closed_loop", free, purpose="the check (a closed-loop fit)")
    result = check(recordings, vehicle=_vehicle(vehicle_file), free=free, fixed=fixed,
                   limits=limits or stand_limits())
    return Saved(result=result, paths=result.save(out_dir) if out_dir is not None else {})


def read_fit_folder(fit_dir, tema_alpha: float | None = None):
    """The fitted model of a fit folder (``quadtune fit --out``, or a run folder's ``fit/``):
    its plant with the stand's TEMA factor, the FC's recorded gains and settings, and the fit's
    summary.

    The TEMA factor is ``tema_alpha`` if given, else the fitted one, else the ``[stand]
    tema_alpha`` of the first fitted recording's sidecar that has one.

    Returns
    -------
    (PhysicalParams, Gains, FCConfig, dict)

    Raises
    ------
    InputError
        No fitted vehicle or fit summary, no FC gains, no TEMA factor to be found.
    """
    import json

    from quadtune.model import FCConfig, Gains
    from quadtune.data.sidecar import read_sidecar, sidecar_path
    from quadtune.report import runfolder as rf

    folder = Path(fit_dir)
    name = Path(rf.FITTED_VEHICLE).name
    if not (folder / name).is_file() and (folder / rf.FITTED_VEHICLE).is_file():
        folder = (folder / rf.FITTED_VEHICLE).parent           # a run folder: its fit/
    vehicle_file = folder / name
    summary_file = folder / Path(rf.FIT_JSON).name
    for path in (vehicle_file, summary_file):
        if not path.is_file():
            raise InputError("not a fit folder (written by quadtune fit, or a run folder's fit/): "
                             f"{path.name} is missing", path=folder, field="FIT_DIR")
    vehicle = load_vehicle_file(vehicle_file)
    summary = json.loads(summary_file.read_text(encoding="utf-8"))
    if "gains" not in vehicle.fc:
        raise InputError("the fitted vehicle has no [fc.gains] (its recordings held none): the "
                         "harness's FC needs them; add them to the file", path=vehicle_file,
                         field="fc.gains")
    gains = Gains.from_dict(vehicle.fc["gains"], path=vehicle_file, prefix="fc.gains")
    fc = FCConfig.from_vehicle(vehicle)
    alpha = tema_alpha
    fitted = (summary.get("parameters") or {}).get("tema_alpha")
    if alpha is None and fitted:
        alpha = float(fitted["value"])
    for rec in [] if alpha is not None else summary.get("recordings") or []:
        for candidate in (Path(rec), folder / rec):
            stand = read_sidecar(sidecar_path(candidate)).get("stand") or {}
            if "tema_alpha" in stand:
                alpha = float(stand["tema_alpha"])
                break
        if alpha is not None:
            break
    if alpha is None:
        raise InputError("the stand's TEMA factor is neither fitted nor in a fitted recording's "
                         "[stand] table: give --tema-alpha", path=summary_file,
                         field="--tema-alpha")
    params = vehicle.physical_params().replace(tema_alpha=alpha)
    return params, gains, fc, summary


def export_c_to_folder(fit_dir, out_dir, *, precision: str = "double",
                       tema_alpha: float | None = None, rotational: str = "paper") -> Saved:
    """The fitted model's stand step as C99 with a host harness
    (:func:`quadtune.stand.export.export_stand_model`) from a fit folder
    (:func:`read_fit_folder`) into ``out_dir``."""
    from quadtune.stand.export import export_stand_model

    _out_folder(out_dir)
    params, gains, fc, summary = read_fit_folder(fit_dir, tema_alpha)
    free = ", ".join(f"{n} = {p['value']:.6g}"
                     for n, p in (summary.get("parameters") or {}).items())
    result = export_stand_model(params, gains, fc, out_dir, precision=precision,
                                rotational=rotational,
                                description=f"Fitted in {Path(fit_dir)} ({free}); TEMA factor "
                                            f"{params.tema_alpha:g}.")
    return Saved(result=result, paths=dict(result.files))


def write_demo(vehicle_file, out_dir) -> list[Path]:
    """The paper's open-loop checks and a closed-loop pitch step (CSV + PNG each) into
    ``out_dir``; returns the CSV files."""
    from quadtune.stand.simulate import MANOEUVRES, simulate_manoeuvre, simulate_setpoints

    vehicle = load_vehicle_file(vehicle_file)
    out = Path(out_dir)
    written = []
    for name in MANOEUVRES:
        res = simulate_manoeuvre(vehicle, name, DEMO_MANOEUVRE_S)
        res.to_csv(out / f"{name}.csv")
        res.plot(out / f"{name}.png")
        written.append(out / f"{name}.csv")
    res = simulate_setpoints(vehicle, {"pitch": DEMO_STEP_DEG}, DEMO_STEP_S)
    stem = f"pitch-step-{DEMO_STEP_DEG:g}"
    res.to_csv(out / f"{stem}.csv")
    res.plot(out / f"{stem}.png")
    written.append(out / f"{stem}.csv")
    return written
