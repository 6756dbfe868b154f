"""A run folder read into one typed record, :class:`RunData`, for the report to render.

Nothing is recomputed: the figures and tables show what the run wrote (``steps.csv``,
``bode.csv``, ``result.json``, ``verdict.json``, ``firmware.json``, ``step_metrics.json``, ...);
the only checks are of the folder itself: its schema (``run.json``) and whether a file changed
since the run (sha256 against ``run.json``), which turns the verdict into "do not flash".
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path

from quadtune.model import Gains, InputError

from quadtune.report import runfolder as rf

__all__ = ["RunData", "load_run", "STEPS_COLUMNS", "THRUST_COLUMNS", "BODE_COLUMNS"]

STEPS_COLUMNS = ("scenario", "axis", "t", "desired", "before", "after")
"""Columns of ``steps.csv`` the step-response figures need."""
THRUST_COLUMNS = tuple(f"thrust_{w}_{k}" for w in ("before", "after") for k in range(1, 5))
"""Columns of ``steps.csv`` with the motor thrusts [N]."""
BODE_COLUMNS = ("scenario", "axis", "when", "omega_rad_s", "re", "im")
"""Columns of ``bode.csv``: the loop transfer at hover, real and imaginary part."""
# files whose change since the run voids the run's verdict
_VERDICT_FILES = (rf.RESULT_JSON, rf.GAINS_JSON, rf.VERDICT_JSON, rf.FIRMWARE_JSON)


@dataclass(kw_only=True)
class RunData:
    """What a run folder holds, parsed, and the notes on what is missing or changed.

    Attributes
    ----------
    dir : pathlib.Path
    manifest, result, gains_json : dict
        ``run.json``, ``result.json``, ``gains.json``.
    before, after : Gains
    verdict : Verdict
        As the run decided it, overruled to "do not flash" when a file it rests on changed.
    checks : list of ConstraintCheck
    firmware : dict of str -> FirmwareRounding
    steps, bode : pandas.DataFrame or None
        ``steps.csv`` (step responses [deg], motor thrusts [N]) and ``bode.csv``.
    step_metrics : dict
        ``step_metrics.json``'s scenarios: name -> axis -> when -> metrics [deg, %].
    fit : dict or None
        ``fit/fit.json``.
    fit_plan : dict or None
        ``fit/plan/plan.json``: the stand programme that would tighten the fit.
    fit_png, reference_png : bytes or None
    vehicle_state : str
        The named vehicle file now (unchanged, changed, missing): provenance only.
    notes : list of str
    """

    dir: Path
    manifest: dict
    result: dict
    gains_json: dict
    before: Gains
    after: Gains
    verdict: rf.Verdict
    checks: list
    firmware: dict
    steps: object | None = None
    bode: object | None = None
    step_metrics: dict = field(default_factory=dict)
    fit: dict | None = None
    fit_plan: dict | None = None
    fit_png: bytes | None = None
    reference_png: bytes | None = None
    vehicle_state: str = "not recorded"
    notes: list = field(default_factory=list)

    @property
    def spec(self) -> dict:
        """``result.json``'s spec."""
        return self.result.get("spec") or {}

    @property
    def thrusts(self) -> bool:
        """Whether ``steps.csv`` has the motor thrusts."""
        return self.steps is not None and set(THRUST_COLUMNS) <= set(self.steps.columns)


def load_run(run_dir) -> RunData:
    """Read a run folder of schema :data:`quadtune.report.runfolder.SCHEMA`.

    Raises
    ------
    InputError
        No such folder; ``result.json``, ``gains.json``, ``run.json``, ``verdict.json`` or
        ``firmware.json`` missing or unreadable; a schema other than this quadtune's.
    """
    d = Path(run_dir)
    if not d.is_dir():
        raise InputError("expected a run folder written by 'quadtune tune', found no such folder",
                         path=d)
    result = rf.read_json(d / rf.RESULT_JSON, True)
    gains = rf.read_json(d / rf.GAINS_JSON, True)
    if not isinstance(result, dict) or not isinstance(result.get("scenarios"), list):
        raise InputError("expected a 'scenarios' list", path=d / rf.RESULT_JSON, field="scenarios")
    for key in ("before", "after"):
        if not isinstance(gains, dict) or key not in gains:
            raise InputError(f"expected the '{key}' gains", path=d / rf.GAINS_JSON, field=key)
    if not (d / rf.RUN_JSON).is_file():
        raise InputError(f"missing {rf.RUN_JSON}: not a run folder of schema {rf.SCHEMA!r} "
                         "(written by an older quadtune?); write the run again with "
                         "'quadtune tune'", path=d)
    manifest = rf.read_json(d / rf.RUN_JSON, True)
    rf.check_schema(manifest, d / rf.RUN_JSON)
    verdict, checks = rf.read_verdict(d / rf.VERDICT_JSON)
    run = RunData(dir=d, manifest=manifest, result=result, gains_json=gains,
                  before=Gains.from_dict(gains["before"], path=d / rf.GAINS_JSON, prefix="before"),
                  after=Gains.from_dict(gains["after"], path=d / rf.GAINS_JSON, prefix="after"),
                  verdict=verdict, checks=checks, firmware=rf.read_firmware(d / rf.FIRMWARE_JSON))
    run.fit = rf.read_json(d / rf.FIT_JSON, False, run.notes, d)
    if run.fit is None:
        run.notes.append(f"{rf.FIT_JSON} is missing: the run tuned the vehicle file without a fit")
    run.fit_plan = rf.read_json(d / rf.FIT_PLAN_JSON, False, run.notes, d)
    if (d / rf.FIT_PNG).is_file():
        run.fit_png = (d / rf.FIT_PNG).read_bytes()
    if (d / rf.REFERENCE_PNG).is_file():
        run.reference_png = (d / rf.REFERENCE_PNG).read_bytes()
    run.steps = _read_csv(run, rf.STEPS_CSV, STEPS_COLUMNS, "no step-response figures")
    if run.steps is not None and not run.thrusts:
        run.notes.append(f"{rf.STEPS_CSV} has no motor thrusts (columns thrust_before_1..4, "
                         "thrust_after_1..4): no thrust figure; write the run again")
    run.bode = _read_csv(run, rf.BODE_CSV, BODE_COLUMNS, "no Bode plots; write the run again")
    metrics = rf.read_json(d / rf.STEP_METRICS_JSON, False, run.notes, d)
    run.step_metrics = (metrics or {}).get("scenarios") or {}
    _check_files(run)
    _vehicle_state(run)
    return run


def _read_csv(run: RunData, name: str, columns, missing_note: str):
    import pandas as pd

    path = run.dir / name
    if not path.is_file():
        run.notes.append(f"{name} is missing: {missing_note}")
        return None
    try:
        frame = pd.read_csv(path)
    except (OSError, ValueError) as exc:
        run.notes.append(f"{name} could not be read ({exc}); ignored")
        return None
    missing = set(columns) - set(frame.columns)
    if missing:
        run.notes.append(f"{name} lacks the columns {sorted(missing)}; ignored")
        return None
    return frame


def _fc_values(fmt_key: str, path: Path) -> dict:
    """The one place that reads an FC parameter file (to name what changed in it)."""
    from quadtune.firmware.propose import read_params

    return read_params(path, fmt_key)


def _changed_fc_reason(run: RunData, info: rf.FirmwareRounding) -> str:
    """Why a changed FC file does not hold the proposal: the parameters that differ from the
    file the run wrote (and checked against gains.json)."""
    try:
        now = _fc_values(info.format, run.dir / info.file)
    except (OSError, InputError, ValueError) as exc:
        return f"{info.file} does not hold the proposal of gains.json (it cannot be read: {exc})"
    stored = {r.parameter: r.after for r in info.rows}

    def same(k):
        if k not in stored or k not in now:
            return False
        if info.format == "betaflight":  # integers in the CLI
            return round(now[k]) == round(stored[k])
        return abs(now[k] - stored[k]) <= 1e-9 * max(1.0, abs(stored[k]))

    differ = [k for k in dict.fromkeys([*stored, *now]) if not same(k)]
    what = (f"{', '.join(differ[:4])} differ from the file the run wrote" if differ
            else "it changed since the run")
    return (f"{info.file} does not hold the proposal of gains.json ({what}); write it again "
            "from gains.json")


def _check_files(run: RunData) -> None:
    """Compare every file run.json lists with its sha256 then; a changed file the verdict rests
    on turns it into "do not flash"."""
    files = run.manifest.get("files") or {}
    reasons = []
    fc_by_file = {info.file: info for info in run.firmware.values()}
    for rel, sha in files.items():
        path = run.dir / rel
        if not path.is_file():
            run.notes.append(f"{rel} (written by the run) is missing")
            if rel in _VERDICT_FILES or rel in fc_by_file:
                reasons.append(f"{rel} (written by the run) is missing")
            continue
        if sha is None or rf.sha256(path) == sha:
            continue
        run.notes.append(f"{rel} changed since the run (sha256 differs from {rf.RUN_JSON})")
        if rel in fc_by_file:
            reasons.append(_changed_fc_reason(run, fc_by_file[rel]))
        elif rel in _VERDICT_FILES:
            reasons.append(f"{rel} changed since the run (sha256 differs from {rf.RUN_JSON}): the "
                           "run's verdict does not apply to it; write the run again")
    if reasons:
        run.verdict = run.verdict.overruled(reasons)


def _vehicle_state(run: RunData) -> None:
    """The vehicle file named in run.json now (provenance; the report does not use it)."""
    named, recorded = run.manifest.get("vehicle_file"), run.manifest.get("vehicle_sha256")
    if not named:
        return
    path = Path(named)
    if not path.is_absolute() and not path.is_file():
        path = run.dir / named
    if not path.is_file():
        run.vehicle_state = "missing (not needed by the report)"
    elif recorded and rf.sha256(path) != recorded:
        run.vehicle_state = "changed since the run (sha256 differs)"
        run.notes.append(f"the vehicle file {named} changed since the run")
        run.verdict = dataclasses.replace(
            run.verdict, caveats=[*run.verdict.caveats, "the vehicle file changed since the run"])
    else:
        run.vehicle_state = "unchanged (sha256 matches)" if recorded else "present"
