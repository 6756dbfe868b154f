"""End to end for one vehicle: recordings -> fit -> tune -> outputs (the library's short path)."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from quadtune.model import FCConfig, InputError, PhysicalParams, Vehicle

from quadtune.data.atomic import write_text
from quadtune.identify.fit import DEFAULT_FREE, FitResult, fit
from quadtune.data.recording import Recording, load_recording
from quadtune.stand.run import payload_of, stand_run, vehicle_of
from quadtune.tuning.tune import Reference, TuneResult, TuneSpec, tune
from quadtune.report import runfolder as rf
from quadtune.app.step_metrics import write_step_metrics
from quadtune.app.verdict import decide

__all__ = ["fitted_params", "tune_recordings", "RunResult"]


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
    """A fit and a tuning of one vehicle's recordings."""

    fit: FitResult | None
    tune: TuneResult
    params: PhysicalParams
    vehicle: Vehicle

    def to_dict(self) -> dict:
        """Summary of both steps."""
        return {"fit": None if self.fit is None else self.fit.to_dict(), "tune": self.tune.to_dict()}

    def save(self, out_dir) -> dict:
        """The run folder (schema :data:`quadtune.report.runfolder.SCHEMA`): fit outputs into
        ``out_dir/fit``, tuning outputs, FC parameter files, the verdict (``verdict.json``), the
        FC files' rounding (``firmware.json``), the step metrics and, last, ``run.json``, which
        lists every file written with its sha256.

        Returns
        -------
        dict of str -> pathlib.Path
            Every file written.
        """
        from quadtune.firmware.formats import write_formats

        out = Path(out_dir)
        paths = {}
        if self.fit is not None:
            paths.update({f"fit_{k}": v for k, v in self.fit.save(out / "fit").items()})
        paths.update(self.tune.save(out))
        paths.update(write_formats(self.tune.after, self.vehicle, out,
                                   note=f"status: {self.tune.status}"))
        paths["params"] = write_text(out / rf.PARAMS_JSON,
                                     json.dumps(self.params.to_dict(), indent=2))
        if (out / rf.STEPS_CSV).is_file():
            paths["step_metrics"] = write_step_metrics(out / rf.STEPS_CSV, out / rf.STEP_METRICS_JSON)
        decision = decide(self, out)
        paths["verdict"] = write_text(out / rf.VERDICT_JSON,
                                      rf.verdict_file(decision.verdict, decision.checks))
        paths["firmware"] = write_text(out / rf.FIRMWARE_JSON, rf.firmware_file(decision.firmware))
        files = {Path(p).relative_to(out).as_posix(): rf.sha256(p) for p in paths.values()}
        paths["run"] = write_text(out / rf.RUN_JSON,
                                  json.dumps(self.manifest(files=files), indent=2))
        return paths

    def manifest(self, files: dict | None = None) -> dict:
        """``run.json``: the schema, what the run used (vehicle file, recordings, versions) and
        the files it wrote (``files``: path relative to the run folder -> sha256)."""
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


def tune_recordings(recordings, *, vehicle: Vehicle | None = None, spec: TuneSpec = TuneSpec(),
                    payload=None, free=DEFAULT_FREE, fixed=None, do_fit: bool = True) -> RunResult:
    """Fit the vehicle to its recordings, then tune its gains for the spec's scenarios.

    Parameters
    ----------
    recordings : sequence of Recording or paths
    vehicle : Vehicle, optional
        Default: the first recording's.
    spec : TuneSpec
    payload : Payload, optional
        Adds a payload scenario; default: the payload of any recording that has one.
    free, fixed :
        The fit's free and fixed parameters (:func:`quadtune.identify.fit.fit`).
    do_fit : bool
        False: tune the nominal vehicle file as it is.
    """
    recs = [r if isinstance(r, Recording) else load_recording(r) for r in recordings]
    if not recs:
        raise InputError("no recordings given", field="DATASET")
    vehicle = vehicle_of(recs[0], vehicle)
    run = stand_run(recs[0], vehicle)
    current = run.require_gains("tuning")
    fit_result = fit(recs, vehicle, free, fixed=fixed) if do_fit else None
    params = fitted_params(vehicle, fit_result) if fit_result else vehicle.physical_params()
    if payload is None:
        payload = next((payload_of(r) for r in recs if payload_of(r) is not None), None)
    spec = spec.with_payload(payload) if payload is not None else spec
    references = []
    if spec.reference == "recorded":
        for r in recs:  # recordings of one manoeuvre (e.g. with and without payload) count once
            sr = stand_run(r, vehicle)
            if abs(sr.fc.loop_rate_hz - run.fc.loop_rate_hz) > 1e-9:
                raise InputError(f"reference = 'recorded': loop rate {sr.fc.loop_rate_hz:g} Hz differs "
                                 f"from the first recording's {run.fc.loop_rate_hz:g} Hz",
                                 path=r.sidecar_path or r.path, field="fc.loop_rate_hz")
            ref = Reference.from_run(sr, spec.reference_window_s)
            if ref is not None and not any(o.angles.shape == ref.angles.shape
                                           and np.allclose(o.angles, ref.angles, atol=1e-9)
                                           for o in references):
                references.append(ref)
        if not references:
            raise InputError("reference = 'recorded': the desired angles of these recordings never "
                             "move (columns roll_sp, pitch_sp, yaw_sp)",
                             path=recs[0].path, field="roll_sp")
    result = tune(vehicle, params, current, run.fc, spec, references=references)
    return RunResult(fit_result, result, params, vehicle)
