"""End to end for one vehicle: recordings -> fit -> tune -> outputs (the library's short path)."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from quadtune.model import (AXES, FCConfig, InputError, NumericalError, PhysicalParams, Vehicle,
                           known_keywords)

from quadtune.data.atomic import write_text
from quadtune.data.jsonio import write_json
from quadtune.identify.fit import DEFAULT_FREE, FitResult, fit
from quadtune.identify.parameters import stand_runs
from quadtune.identify.plan import PlanResult, check_plan_duration, plan_for_fit
from quadtune.identify.summary import NO_FIT, FitQuality, fit_quality
from quadtune.analysis.noise import gyro_noise
from quadtune.stand.run import StandRun
from quadtune.tuning.paper_tables import step_tables
from quadtune.tuning.tune import Reference, TuneResult, TuneSpec, tune
from quadtune.report import runfolder as rf
from quadtune.app.verdict import decide

__all__ = ["fitted_params", "interpret", "recorded_references", "tune_recordings", "RunResult",
           "NotTunedError", "check_gains"]


class NotTunedError(NumericalError):
    """The recordings gave no model to tune from (the fit failed, did not converge, or saw
    nothing): the group ends as "not tuned: <reason>", never as a proposal.

    Parameters
    ----------
    reason : str
        Why, in words (the message is ``"not tuned: " + reason``).
    fit : FitResult, optional
        The fit as far as it went, for its report (``fit.save(folder)``).
    """

    def __init__(self, reason: str, *, fit: FitResult | None = None):
        self.reason = reason
        self.fit = fit
        super().__init__(f"not tuned: {reason}")


def fitted_params(vehicle: Vehicle, result: FitResult) -> PhysicalParams:
    """The vehicle without payload with the fitted values, as flown (no stand filter)."""
    p = vehicle.physical_params()
    values = {k: v for k, v in result.values_.items() if k != "inertia_scale"}
    if "inertia_scale" in result.values_:
        p = p.replace(inertia=p.inertia * result.values_["inertia_scale"])
    values.pop("tema_alpha", None)
    return p.with_values(**values).replace(tema_alpha=1.0)


@dataclass
class RunResult:
    """A fit and a tuning of one vehicle's recordings.

    Attributes
    ----------
    fit : FitResult or None
        The fit (None for ``do_fit=False``).
    tune : TuneResult
        The tuning: proposal, evaluations, baselines, the firmware files checked.
    params : PhysicalParams
        The fitted vehicle without payload, as flown (SI units).
    vehicle : Vehicle
        The nominal vehicle file.
    quality : FitQuality
        Whether the fit may stand behind flashed gains
        (:func:`quadtune.identify.summary.fit_quality`, judged once, before the tune;
        :data:`~quadtune.identify.summary.NO_FIT` without a fit).
    plan : PlanResult or None
        The stand programme that would tighten the fit
        (:func:`quadtune.identify.plan.plan_for_fit`), saved into ``fit/plan/``.
    """

    fit: FitResult | None
    tune: TuneResult
    params: PhysicalParams
    vehicle: Vehicle
    quality: FitQuality
    plan: PlanResult | None = None

    def to_dict(self) -> dict:
        """Summary of both steps."""
        return {"fit": None if self.fit is None else self.fit.to_dict(), "tune": self.tune.to_dict()}

    def save(self, out_dir) -> dict:
        """Write the run folder ``out_dir``.

        Parameters
        ----------
        out_dir : str or path
            The run folder (created when missing).

        Notes
        -----
        The verdict is decided first, in memory (:func:`quadtune.app.verdict.decide`), and
        the FC parameter files are written as it allows: only a file the FLASH verdict names is
        loadable; every other is DO NOT FLASH (settings commented out, no save, named
        ``*.DO_NOT_FLASH.*``). The run folder (schema :data:`quadtune.report.runfolder.SCHEMA`):
        fit outputs into ``out_dir/fit``, tuning outputs, FC parameter files, the paper's Tables 6-7 on the steps
        (``step_metrics.json``), the verdict (``verdict.json``), the FC files' rounding
        (``firmware.json``) and, last, ``run.json``, which
        lists every file written with its sha256.

        Returns
        -------
        dict of str -> pathlib.Path
            Every file written.
        """
        out = Path(out_dir)
        paths = {}
        decision = decide(self)   # in memory: the FC files are written as the verdict allows
        tune = dataclasses.replace(self.tune, firmware=[
            dataclasses.replace(c, file=decision.files[c.file.firmware]) for c in self.tune.firmware])
        if self.fit is not None:
            paths.update({f"fit_{k}": v for k, v in self.fit.save(out / "fit").items()})
        if self.plan is not None:
            paths.update({f"plan_{k}": v for k, v in self.plan.save(out / rf.FIT_PLAN_DIR).items()})
        paths.update(tune.save(out))
        firmware = {}
        for fmt, file in decision.files.items():   # each firmware's file, as the verdict allows
            paths.update({f"fc_{name}": p for name, p in file.write(out).items()})
            firmware[fmt] = dataclasses.replace(decision.firmware[fmt],
                                                sha256=rf.sha256(out / file.file_name))
        paths["params"] = write_json(out / rf.PARAMS_JSON, self.params.to_dict())
        paths["step_metrics"] = write_text(out / rf.STEP_METRICS_JSON,
                                           rf.step_metrics_file(step_tables(tune)))
        paths["verdict"] = write_text(out / rf.VERDICT_JSON,
                                      rf.verdict_file(decision.verdict, decision.checks))
        paths["firmware"] = write_text(out / rf.FIRMWARE_JSON, rf.firmware_file(firmware))
        files = {Path(p).relative_to(out).as_posix(): rf.sha256(p) for p in paths.values()}
        paths["run"] = write_json(out / rf.RUN_JSON, self.manifest(files=files))
        return paths

    def manifest(self, files: dict | None = None) -> dict:
        """``run.json``: the schema, what the run used (vehicle file, recordings, versions) and
        the files it wrote.

        Parameters
        ----------
        files : dict, optional
            Path relative to the run folder -> sha256 of every file the run wrote.
        """
        import hashlib
        import platform

        from quadtune import __version__ as qt_version

        def sha(path):
            try:
                return hashlib.sha256(Path(path).read_bytes()).hexdigest()
            except (OSError, TypeError):
                return None

        import casadi
        import control
        import numpy
        import scipy

        recs = [str(p) for p in (self.fit.recordings if self.fit else [])]
        fc = FCConfig.from_vehicle(self.vehicle)
        return {"schema": rf.SCHEMA, "quadtune": qt_version, "python": platform.python_version(),
                "versions": {"casadi": casadi.__version__, "numpy": numpy.__version__,
                             "scipy": scipy.__version__, "control": control.__version__},
                "vehicle_file": str(self.vehicle.path) if self.vehicle.path else None,
                "vehicle_sha256": sha(self.vehicle.path) if self.vehicle.path else None,
                "recordings": [{"path": r, "sha256": sha(r)} for r in recs],
                "loop_rate_hz": self.tune.loop_rate_hz,
                "scenarios": [{"name": s["name"]} for s in self.tune.scenarios],
                "fc_thrust_range_n": [fc.thrust_min, fc.thrust_max],
                "files": dict(files or {})}


def interpret(recordings, vehicle: Vehicle | None = None) -> list[StandRun]:
    """Each recording interpreted once for the model (loaded first when given as a path).

    Parameters
    ----------
    recordings : StandRun, Recording, path, or a sequence of them (mixed freely)
    vehicle : Vehicle, optional
        Overrides the sidecars' vehicle for recordings and paths (a StandRun keeps its own).

    Returns
    -------
    list of StandRun
    """
    return stand_runs(recordings, vehicle)


def recorded_references(runs, window_s: float) -> list[Reference]:
    """The desired angles of the runs as tuning references (a manoeuvre recorded twice, e.g.
    with and without payload, counts once)."""
    first = runs[0]
    references = []
    for sr in runs:
        if abs(sr.fc.loop_rate_hz - first.fc.loop_rate_hz) > 1e-9:
            r = sr.recording
            raise InputError(f"reference = 'recorded': loop rate {sr.fc.loop_rate_hz:g} Hz differs "
                             f"from the first recording's {first.fc.loop_rate_hz:g} Hz",
                             path=r.sidecar_path or r.path, field="fc.loop_rate_hz")
        ref = Reference.from_run(sr, window_s)
        if ref is not None and not any(o.angles.shape == ref.angles.shape
                                       and np.allclose(o.angles, ref.angles, atol=1e-9)
                                       for o in references):
            references.append(ref)
    if not references:
        raise InputError("reference = 'recorded': the desired angles of these recordings never "
                         "move (columns roll_sp, pitch_sp, yaw_sp)",
                         path=first.recording.path, field="roll_sp")
    return references


def check_gains(runs) -> None:
    """Refuse recorded gains that mean nothing at the runs' loop rates: a derivative cutoff
    above the Nyquist frequency (half the loop rate) cannot be realised by the FC's filter.

    Raises
    ------
    InputError
        Naming the file the gains came from (sidecar or vehicle file) and the field.
    """
    for sr in runs:
        if sr.gains is None:
            continue
        nyquist = 0.5 * sr.fc.loop_rate_hz
        rec = sr.recording
        in_sidecar = "gains" in (rec.meta.get("fc") or {})
        where = (rec.sidecar_path or rec.path) if in_sidecar else sr.vehicle.path
        for axis in AXES:
            cutoff = getattr(sr.gains, axis).d_cutoff_hz
            if cutoff > nyquist:
                raise InputError(f"expected a derivative cutoff at most the Nyquist frequency "
                                 f"{nyquist:g} Hz of the {sr.fc.loop_rate_hz:g} Hz loop, got "
                                 f"{cutoff:g} Hz", path=where,
                                 field=f"fc.gains.{axis}.d_cutoff_hz")


def _with_vehicle_firmware(spec: TuneSpec, vehicle: Vehicle) -> TuneSpec:
    """The spec with the vehicle file's ``[fc] firmware`` as its target when it names none."""
    name = vehicle.fc.get("firmware") if isinstance(vehicle.fc, dict) else None
    if spec.firmware is not None or name is None:
        return spec
    try:
        return dataclasses.replace(spec, firmware=name)
    except InputError as exc:
        raise InputError(exc.message, path=vehicle.path, field="fc.firmware") from None


@known_keywords
def tune_recordings(recordings, *, vehicle: Vehicle | None = None, spec: TuneSpec = TuneSpec(),
                    payload=None, free=DEFAULT_FREE, fixed=None, do_fit: bool = True,
                    fit_result: FitResult | None = None,
                    plan_s: float | None = None, families: bool = True) -> RunResult:
    """Fit the vehicle to its recordings, then tune its gains for the spec's scenarios.

    Parameters
    ----------
    recordings : StandRun, Recording, path, or a sequence of them
        Each is interpreted once (:func:`interpret`).
    vehicle : Vehicle, optional
        Default: the first recording's.
    spec : TuneSpec
    payload : Payload, optional
        Adds a payload scenario; default: the payload of any recording that has one.
    free, fixed :
        The fit's free and fixed parameters (:func:`quadtune.identify.fit.fit`).
    do_fit : bool
        False: tune the nominal vehicle file as it is.
    fit_result : FitResult, optional
        A fit of these recordings to reuse instead of fitting again.
    plan_s : float, optional
        Also design the stand programme of this length [s] that would tighten the fit
        (:attr:`RunResult.plan`).
    families : bool
        Without a target firmware: re-solve inside each firmware family's box where that
        family cannot hold the physical optimum (:func:`quadtune.tuning.tune`'s ``families``);
        False: every file holds the optimum (a faster run, files that may be DO NOT FLASH).

    Raises
    ------
    InputError
        Recorded gains that mean nothing at the loop rate (:func:`check_gains`), a payload the
        motors cannot hold.
    NotTunedError
        The fit failed, did not converge or saw no motion
        (:attr:`quadtune.identify.summary.FitQuality.tunable`): nothing is proposed.
    """
    if plan_s is not None:
        check_plan_duration(plan_s)
    runs = interpret(recordings, vehicle)
    run = runs[0]
    vehicle = run.vehicle
    current = run.require_gains("tuning")
    check_gains(runs)
    if fit_result is None and do_fit:
        try:
            fit_result = fit(runs, vehicle, free, fixed=fixed)
        except NumericalError as exc:
            raise NotTunedError(f"the model fit failed: {exc}") from None
    quality = fit_quality(fit_result) if fit_result is not None else NO_FIT
    if not quality.tunable:
        raise NotTunedError("; ".join(quality.reasons), fit=fit_result)
    params = fitted_params(vehicle, fit_result) if fit_result else vehicle.physical_params()
    if payload is None:
        payload = next((r.payload for r in runs if r.payload is not None), None)
    spec = spec.with_payload(payload) if payload is not None else spec
    spec = _with_vehicle_firmware(spec, vehicle)
    for scenario in spec.all_scenarios():   # refused up front: no gains hold what cannot hover
        lift = vehicle.lift_check(scenario.payload, spec.headroom)
        if not lift.ok:
            raise InputError(f"scenario '{scenario.name}': {lift.message}",
                             path=vehicle.path, field="payload")
    references = (recorded_references(runs, spec.reference_window_s)
                  if spec.reference == "recorded" else [])
    noise = gyro_noise(runs)
    if noise is not None and spec.d_filter == "auto" and "d_cutoff_hz" not in spec.variables:
        spec = dataclasses.replace(spec, variables=spec.variables + ("d_cutoff_hz",))
    result = tune(vehicle, params, current, run.fc, spec, references=references,
                  gyro_noise=noise, families=families)
    planned = (plan_for_fit(fit_result, plan_s)
               if plan_s is not None and fit_result is not None else None)
    return RunResult(fit_result, result, params, vehicle, quality, planned)
