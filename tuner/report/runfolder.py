"""The run folder's schema: its version, its file names and the records of the verdict files.

One module owns what a run folder (``quadtune tune``, :meth:`quadtune.app.pipeline.RunResult.save`)
is made of, so that the writer (the app) and the reader (the report) cannot drift apart. It lives
in the report's room because the report, a lower room than the app, must read it too.

``run.json`` says the schema (:data:`SCHEMA`) and lists the files the run wrote with their
sha256; ``verdict.json`` holds the :class:`Verdict` and the :class:`ConstraintCheck` rows,
``firmware.json`` the :class:`FirmwareRounding` table of each FC parameter file.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from dataclasses import dataclass, field
from pathlib import Path

from quadtune.model import InputError

from quadtune.data.jsonio import dumps_json, jsonable
from quadtune.report.values import num

__all__ = ["SCHEMA", "RUN_JSON", "RESULT_JSON", "GAINS_JSON", "VERDICT_JSON", "FIRMWARE_JSON",
           "STEP_METRICS_JSON", "STEPS_CSV", "BODE_CSV", "PARAMS_JSON", "REFERENCE_PNG",
           "REFERENCE_CSV", "FIT_JSON", "FIT_PNG", "FITTED_VEHICLE", "FIT_PLAN_DIR",
           "FIT_PLAN_JSON", "FIT_PLAN_MD", "FIT_PLAN_CSV", "REPORT_DIR", "FC_LABELS",
           "FailedCheck", "ConstraintCheck", "FirmwareRow", "FirmwareRounding", "Verdict",
           "sha256", "read_json", "check_schema", "verdict_file", "firmware_file",
           "step_metrics_file", "read_verdict", "read_firmware"]

SCHEMA = "quadtune-run/2"
"""Version of the run folder's layout; ``run.json`` says it (``"schema"``)."""

RUN_JSON = "run.json"
RESULT_JSON = "result.json"
GAINS_JSON = "gains.json"
VERDICT_JSON = "verdict.json"
FIRMWARE_JSON = "firmware.json"
STEP_METRICS_JSON = "step_metrics.json"
STEPS_CSV = "steps.csv"
BODE_CSV = "bode.csv"
PARAMS_JSON = "tuned_for_params.json"
REFERENCE_PNG = "reference.png"
REFERENCE_CSV = "reference.csv"
FIT_JSON = "fit/fit.json"
FIT_PNG = "fit/fit.png"
FITTED_VEHICLE = "fit/fitted_vehicle.toml"
FIT_PLAN_DIR = "fit/plan"
"""The stand programme that would tighten the fit (``quadtune tune --plan S``)."""
FIT_PLAN_JSON = "fit/plan/plan.json"
FIT_PLAN_MD = "fit/plan/plan.md"
FIT_PLAN_CSV = "fit/plan/plan.csv"
REPORT_DIR = "report"
"""Name of the report folder inside a run folder (it belongs to the report)."""

FC_LABELS = {"px4": "PX4", "betaflight": "Betaflight", "ardupilot": "ArduPilot"}
"""Display name of each FC parameter format."""


@dataclass(kw_only=True)
class FailedCheck:
    """A constraint that fails for the proposal in one scenario."""

    scenario: str
    constraint: str


@dataclass(kw_only=True)
class ConstraintCheck:
    """One constraint in one scenario: requirement, worst axis before and after, and whether it
    holds (None: not checked).

    ``before_value``/``after_value`` are in ``unit`` (a text range for the motor commands).
    """

    scenario: str
    constraint: str
    requirement: str
    unit: str
    before_value: float | str | None
    after_value: float | str | None
    before_ok: bool | None
    after_ok: bool | None


@dataclass(kw_only=True)
class FirmwareRow:
    """One FC parameter: current gains converted, the file's value, the exact proposal, and the
    rounding of the file against the proposal [%]."""

    parameter: str
    before: float | None
    after: float
    exact: float | None
    rounding_pct: float | None


@dataclass(kw_only=True)
class FirmwareRounding:
    """What one FC parameter file holds against the proposal of ``gains.json``.

    Attributes
    ----------
    format, file : str
        Format key (``px4``, ``betaflight``, ``ardupilot``) and file name in the run folder.
    sha256 : str or None
        Of the file as the run wrote it.
    tau_unit_nm : dict of axis -> float, or None
        Actuator effectiveness used [N m per unit command].
    rows : list of FirmwareRow
    largest_rounding_pct : float
        Largest rounding of a file value against the exact proposal [%], at parameter
        ``largest_rounding_at``.
    matches_proposal : bool
        Every value is inside the firmware's range and no proposed term is lost to rounding;
        else ``mismatched`` names the parameters and ``problems`` says why.
    firmware : str
        ``"family@version"`` the file is written for.
    target : bool
        The spec's target firmware (its ranges bounded the NLP, its structure was simulated).
    problems : list of str
        Each value the firmware would refuse or that rounding removes: parameter, value, range.
    rounded : bool
        The file's rounded values fly gains other than the proposal, checked on their own.
    flown_checks_hold : bool or None
        Every constraint holds in every scenario for what the file flies (None: the file flies
        the proposal itself, whose checks apply).
    flown_failing : list of str
        ``"check in scenario"`` that fail for what the file flies.
    flown_objective : float or None
        The objective of what the file flies.
    written_flashable : bool
        The file was written to be loaded (the verdict is FLASH and names it); False: written
        DO NOT FLASH (settings commented out, no save, ``*.DO_NOT_FLASH.*``).
    source : str
        Whose gains the file holds: ``"proposal"`` (``gains.json``'s ``after``) or ``"family
        box"`` (re-solved inside this firmware's box; ``gains.json``'s ``families``).
    box_cost : float or None
        The objective of what the file flies over the unbounded optimum's [1] (None: unknown).
    reason : str
        The physical reason no gains inside this firmware's box pass, or "".
    """

    format: str
    file: str
    sha256: str | None
    tau_unit_nm: dict | None
    rows: list = field(default_factory=list)
    largest_rounding_pct: float = 0.0
    largest_rounding_at: str | None = None
    matches_proposal: bool = True
    mismatched: list = field(default_factory=list)
    firmware: str = ""
    target: bool = False
    problems: list = field(default_factory=list)
    rounded: bool = False
    flown_checks_hold: bool | None = None
    flown_failing: list = field(default_factory=list)
    flown_objective: float | None = None
    written_flashable: bool = False
    source: str = "proposal"
    box_cost: float | None = None
    reason: str = ""

    @property
    def flashable(self) -> bool:
        """The file holds every value and what it flies passes every check (and, for a
        family's own proposal, some gains in its box pass)."""
        return self.matches_proposal and self.flown_checks_hold is not False and not self.reason

    @property
    def label(self) -> str:
        """Display name of the format."""
        return FC_LABELS.get(self.format, self.format)


@dataclass(kw_only=True)
class Verdict:
    """Flash or do not flash, with the reasons and the numbers behind them.

    Margins in deg and dB; objective values in the spec's measure (see ``objective_measure``).
    ``safe_payload_before_kg`` / ``safe_payload_after_kg``: the heaviest payload [kg] at
    ``safe_payload_offset_m`` for which every constraint still holds with the current / the
    proposed gains (None: not even without payload, or not computed); ``lift_limit_kg``: the
    heaviest the motors can hold with the spec's headroom.
    """

    decision: str
    flash: bool
    headline: str
    reasons: list
    caveats: list
    status: str
    improved: bool
    safe: bool
    proposal_is_current: bool
    objective_measure: str | None
    objective_aggregate: str | None
    objective_before: float
    objective_after: float
    objective_ratio: float
    all_constraints_hold: bool
    failing_constraints: list  # of FailedCheck
    min_phase_margin_deg: float
    min_gain_margin_db: float
    min_disk_margin: float
    required_phase_margin_deg: float
    required_gain_margin_db: float
    safe_payload_before_kg: float | None = None
    safe_payload_after_kg: float | None = None
    safe_payload_offset_m: list | None = None
    lift_limit_kg: float | None = None

    def to_dict(self) -> dict:
        """JSON-ready (inf as "inf", nan as None)."""
        return jsonable(dataclasses.asdict(self))

    def overruled(self, reasons) -> "Verdict":
        """This verdict turned into "do not flash" for ``reasons`` (e.g. a file changed since
        the run); a "do not flash" verdict only gains the reasons."""
        return dataclasses.replace(self, decision="do not flash", flash=False,
                                   reasons=list(self.reasons) + list(reasons),
                                   headline=self.headline if not self.flash else
                                   "The run folder changed since the run: do not flash; "
                                   "write the run again.")


def sha256(path) -> str | None:
    """sha256 of a file's bytes (None when it cannot be read)."""
    try:
        return hashlib.sha256(Path(path).read_bytes()).hexdigest()
    except OSError:
        return None


def read_json(path: Path, required: bool, notes: list | None = None, root: Path | None = None):
    """A JSON file's content; a missing or bad required file raises :class:`InputError`, an
    optional one gives None (and a note when it exists but cannot be read)."""
    path = Path(path)
    if not path.is_file():
        if required:
            raise InputError(f"missing {path.name}: not a complete 'quadtune tune' run folder",
                             path=path.parent)
        return None
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError) as exc:
        if required:
            raise InputError(f"cannot read: {exc}", path=path) from None
    except json.JSONDecodeError as exc:
        if required:
            raise InputError(f"not valid JSON: {exc}", path=path) from None
    if notes is not None:
        notes.append(f"{path.relative_to(root) if root else path.name} could not be read and is "
                     "ignored")
    return None


def check_schema(manifest, path: Path) -> None:
    """Raise :class:`InputError` unless ``manifest`` (``run.json``) says :data:`SCHEMA`."""
    found = manifest.get("schema") if isinstance(manifest, dict) else None
    if found != SCHEMA:
        era = "an older quadtune (before run-folder schemas)" if found is None else "another quadtune"
        raise InputError(f"run folder schema {found!r}, expected {SCHEMA!r}: written by {era}; "
                         "write the run again with 'quadtune tune'", path=path, field="schema")


def verdict_file(verdict: Verdict, checks) -> str:
    """The text of ``verdict.json``."""
    return dumps_json({"schema": SCHEMA, "verdict": verdict.to_dict(),
                       "checks": [dataclasses.asdict(c) for c in checks]})


def firmware_file(formats: dict) -> str:
    """The text of ``firmware.json`` (``formats``: format -> FirmwareRounding)."""
    return dumps_json({"schema": SCHEMA, "formats": {k: dataclasses.asdict(v)
                                                     for k, v in formats.items()}})


def step_metrics_file(tables: dict) -> str:
    """The text of ``step_metrics.json``: the paper's Tables 6-7 on the standard steps
    (``tables``: scenario -> axis -> gains -> row,
    :func:`quadtune.tuning.paper_tables.step_tables`)."""
    scenarios = {name: {axis: {when: row.to_dict() for when, row in rows.items()}
                        for axis, rows in axes.items()} for name, axes in tables.items()}
    return dumps_json({"schema": SCHEMA, "scenarios": scenarios})


def _build(cls, d, path: Path, what: str):
    """A dataclass from its JSON dict: every field required; float fields through :func:`num`."""
    if not isinstance(d, dict):
        raise InputError(f"expected an object for {what}", path=path, field=what)
    kwargs = {}
    for f in dataclasses.fields(cls):
        if f.name not in d:
            if f.default is not dataclasses.MISSING or f.default_factory is not dataclasses.MISSING:
                continue
            raise InputError(f"missing field '{f.name}' of {what}", path=path, field=f.name)
        v = d[f.name]
        kwargs[f.name] = num(v) if f.type == "float" else v
    return cls(**kwargs)


def _checked_schema(doc, path: Path) -> dict:
    if not isinstance(doc, dict) or doc.get("schema") != SCHEMA:
        found = doc.get("schema") if isinstance(doc, dict) else None
        raise InputError(f"schema {found!r}, expected {SCHEMA!r}: write the run again",
                         path=path, field="schema")
    return doc


def read_verdict(path: Path) -> tuple[Verdict, list]:
    """``verdict.json`` -> (Verdict, list of ConstraintCheck)."""
    doc = _checked_schema(read_json(path, True), path)
    v = dict(doc.get("verdict") or {})
    v["failing_constraints"] = [_build(FailedCheck, c, path, "failing_constraints")
                                for c in v.get("failing_constraints") or []]
    verdict = _build(Verdict, v, path, "verdict")
    checks = [_build(ConstraintCheck, c, path, "checks") for c in doc.get("checks") or []]
    return verdict, checks


def read_firmware(path: Path) -> dict:
    """``firmware.json`` -> format -> FirmwareRounding."""
    doc = _checked_schema(read_json(path, True), path)
    out = {}
    for fmt_key, d in (doc.get("formats") or {}).items():
        d = dict(d)
        d["rows"] = [_build(FirmwareRow, r, path, "rows") for r in d.get("rows") or []]
        out[fmt_key] = _build(FirmwareRounding, d, path, f"formats.{fmt_key}")
    return out
