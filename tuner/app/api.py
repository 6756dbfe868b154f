"""The verbs of ``import quadtune as qt``: fit once, tune many.

Every verb takes paths, :class:`~quadtune.data.recording.Recording` objects,
:class:`~quadtune.stand.run.StandRun` objects, or a mix of them, and interprets each recording
once. :func:`tune` also takes a :class:`~quadtune.identify.fit.FitResult`: it then reuses the
fit, the recorded gains and the FC settings, and a sweep over payloads or specs reuses the
compiled tuning problem (built once per problem structure and process).

Units: SI everywhere (kg, m, s, N, N m, rad inside the model); angles in recordings, tables and
reports are degrees; :class:`~quadtune.tuning.spec.TuneSpec` states each field's unit.
"""

from __future__ import annotations

from os import PathLike

import numpy as np

from quadtune.model import ArgumentError, InputError, Payload, Vehicle, known_keywords

from quadtune.data.recording import Recording
from quadtune.stand.run import StandRun

from quadtune.identify.defaults import VALIDATION_FRACTION
from quadtune.identify.fit import DEFAULT_FREE, FitResult
from quadtune.identify.fit import fit as _fit_runs
from quadtune.tuning.tune import TuneSpec
from quadtune.app.pipeline import RunResult, interpret, tune_recordings

__all__ = ["fit", "tune", "plan", "check", "LIBRARY_SPEC"]

LIBRARY_SPEC = TuneSpec(de_baseline=False)
"""The library's default spec: the CLI's defaults without the differential-evolution baseline,
which costs about 4 s a call and is a baseline for the report, not part of the answer
(``TuneSpec(de_baseline=True)`` turns it on)."""


@known_keywords
def fit(recordings, *, vehicle: Vehicle | None = None, free=DEFAULT_FREE, fixed: dict | None = None,
        mode: str = "closed_loop", validate=None,
        validation_fraction: float = VALIDATION_FRACTION) -> FitResult:
    """Fit the physical parameters of one vehicle to its recordings.

    Parameters
    ----------
    recordings : path, Recording, StandRun, or a sequence of them
        Recordings of one vehicle on the stand, with setpoints and the FC gains they flew.
    vehicle : Vehicle or path-like, optional
        Overrides the sidecars' vehicle file (a path is loaded).
    free : sequence of str
        Parameters to fit, of :data:`quadtune.identify.fit.FREE_PARAMETERS` (``"ixx"`` [kg m^2],
        ``"tau_motor"`` [s], ``"delay"`` [s], ...).
    fixed : dict, optional
        Values [SI units] replacing the nominal ones of parameters that are not free.
    mode : {"closed_loop", "open_loop"}
        Closed loop: the recorded setpoints drive the model with the recorded FC gains.
    validate : path, Recording, StandRun, or a sequence of them, optional
        Whole recordings held out of the fit, on which the fitted model is checked
        (``validation_["held_out_recordings"]``).
    validation_fraction : float
        Final fraction of each fitted recording held out (0..0.9).

    Returns
    -------
    FitResult
        Estimates with 95 % intervals; ``runs_`` holds the interpreted recordings, so that
        :func:`tune` can reuse them; ``simulate`` / ``predict`` give the model's response to
        any recording [deg].
    """
    runs = interpret(recordings, vehicle)
    return _fit_runs(runs, runs[0].vehicle, free, fixed=fixed, mode=mode, validate=validate,
                     validation_fraction=validation_fraction)


@known_keywords
def tune(data, spec: TuneSpec | None = None, *, payload: Payload | None = None,
         vehicle: Vehicle | None = None, free=DEFAULT_FREE, fixed: dict | None = None,
         do_fit: bool = True) -> RunResult:
    """Tune the gains of one vehicle: from a fit (reused) or from recordings (fitted first).

    Parameters
    ----------
    data : FitResult, or path / Recording / StandRun / a sequence of them
        A :class:`FitResult` is reused with its recordings, their gains and FC settings (no
        refit; a sweep over payloads or specs also reuses the compiled tuning problem).
    spec : TuneSpec, optional
        Default :data:`LIBRARY_SPEC` (the CLI's defaults without the differential-evolution
        baseline, which costs about 4 s a call).
    payload : Payload, optional
        Mass [kg], offset and size [m]: one scenario ``"payload +<g> g"`` added to the spec's
        scenarios, in place of the recordings' own payload (which is added when this is None).
        The spec's scenarios always stay.
    vehicle : Vehicle or path-like, optional
        Overrides the sidecars' vehicle file (recordings only; a path is loaded).
    free : sequence of str
        The fit's free parameters (recordings only; see :func:`fit`).
    fixed : dict, optional
        The fit's fixed parameters [SI] (recordings only).
    do_fit : bool
        False: tune the nominal vehicle file as it is (recordings only).

    Returns
    -------
    RunResult
        ``fit``, ``tune`` (:class:`~quadtune.tuning.result.TuneResult`), ``params``, ``vehicle``;
        ``save(folder)`` writes the run folder that :func:`quadtune.write_report` renders.

    Raises
    ------
    quadtune.app.pipeline.NotTunedError
        The fit failed, did not converge or saw no motion: nothing is proposed (its ``fit``
        holds the fit as far as it went).
    """
    spec = LIBRARY_SPEC if spec is None else spec
    if not isinstance(spec, TuneSpec):
        raise ArgumentError(f"expected a TuneSpec, got {type(spec).__name__}", field="spec")
    if payload is not None and not isinstance(payload, Payload):
        raise ArgumentError(f"expected a Payload, got {type(payload).__name__}", field="payload")
    if not isinstance(do_fit, bool):
        raise ArgumentError(f"expected True or False, got {do_fit!r}", field="do_fit")
    if not isinstance(data, (FitResult, str, PathLike, list, tuple, Recording, StandRun)):
        raise ArgumentError(f"expected a FitResult, or a path, Recording or StandRun or a list "
                            f"of them, got {type(data).__name__}", field="data")
    if isinstance(data, FitResult):
        extra = [name for name, given in (("vehicle", vehicle is not None),
                                          ("free", tuple(free) != tuple(DEFAULT_FREE)),
                                          ("fixed", fixed is not None), ("do_fit", not do_fit))
                 if given]
        if extra:
            raise InputError(f"{extra} apply to recordings, not to a FitResult (which is reused "
                             "as fitted)", field=extra[0])
        if not data.runs_:
            raise InputError("this FitResult holds no recordings to tune from (was it loaded "
                             "from fit.json?); pass the recordings instead", field="data")
        return tune_recordings(data.runs_, spec=spec, payload=payload, fit_result=data)
    return tune_recordings(data, vehicle=vehicle, spec=spec, payload=payload, free=free,
                           fixed=fixed, do_fit=do_fit)


@known_keywords
def plan(vehicle, duration_s: float, *, free=DEFAULT_FREE, fixed: dict | None = None, like=None,
         cmd_range=None, angle_range_deg=None,
         validation_fraction: float = VALIDATION_FRACTION):
    """Design an excitation programme for the stand by optimal experiment design.

    Parameters
    ----------
    vehicle : Vehicle or path
        The nominal vehicle; the FC flies its ``[fc.gains]`` (or ``like``'s).
    duration_s : float
        Length of the programme [s] (the paper's step sequence: 17 s).
    free : sequence of str
        The fit's free parameters the programme is designed for.
    fixed : dict, optional
        Values [SI] the fit will hold (e.g. ``{"c_m": 0.0145}`` from a torque cell).
    like : path or Recording, optional
        A recording of this stand: its FC gains, settings, payload and ``[stand]`` (TEMA factor,
        noise).
    cmd_range : (float, float), optional
        Motor commands the programme stays within (0..1; default 0.05..0.95).
    angle_range_deg : float or three floats, optional
        Largest |roll|, |pitch|, |yaw| [deg] (default 20).
    validation_fraction : float
        Share the fit will hold out.

    Returns
    -------
    quadtune.identify.plan.PlanResult
        The programme (``to_pandas()``: ``t, roll_sp, pitch_sp, yaw_sp``), its predicted 95 %
        intervals and correlations (``prediction``), the paper's step sequence of the same
        length (``baseline``), what no programme separates (``inseparable``); ``save(folder)``.
    """
    from quadtune.data.recording import Recording, load_recording
    from quadtune.identify.plan import plan as _plan
    from quadtune.app.commands import load_vehicle_file, stand_limits

    if vehicle is None or not isinstance(vehicle, (Vehicle, str, PathLike)):
        raise ArgumentError(f"expected a Vehicle or the path of a vehicle TOML file, got "
                            f"{type(vehicle).__name__}", field="vehicle")
    if not isinstance(vehicle, Vehicle):
        vehicle = load_vehicle_file(vehicle)
    if like is not None and not isinstance(like, Recording):
        like = load_recording(like)
    angles = None if angle_range_deg is None else tuple(np.atleast_1d(angle_range_deg))
    return _plan(vehicle, duration_s, free=free, fixed=fixed, like=like,
                 limits=stand_limits(cmd_range, angles), validation_fraction=validation_fraction)


@known_keywords
def check(recordings, *, vehicle: Vehicle | None = None, free=DEFAULT_FREE,
          fixed: dict | None = None):
    """What a closed-loop fit of these recordings can identify, before the fit.

    Parameters
    ----------
    recordings : path, Recording, StandRun, or a sequence of them
        Recordings of one vehicle on the stand.
    vehicle : Vehicle, optional
        Overrides the sidecars' vehicle file.
    free : sequence of str
        The fit's free parameters.
    fixed : dict, optional
        Values [SI] the fit will hold.

    Returns
    -------
    quadtune.identify.check.CheckResult
        Predicted 95 % intervals at the nominal parameters (``to_pandas()``), the parameters
        the set cannot pin (``weak``, in the fit's words in ``prediction.warnings``), the
        manoeuvre to add (``suggestions``) and what no programme separates (``inseparable``).
    """
    from quadtune.identify.check import check as _check

    return _check(interpret(recordings, vehicle), free=free, fixed=fixed)
