"""The verdict of a tuning run and the evidence behind it, decided once, when the run is saved.

:func:`decide` turns a :class:`quadtune.app.pipeline.RunResult` into the records of
``verdict.json`` and ``firmware.json`` and the FC parameter files as the verdict allows them
(:mod:`quadtune.report.runfolder`): each constraint per scenario with its worst value
(:func:`constraint_checks`, from the table :data:`quadtune.tuning.constraints.CONSTRAINTS`),
each FC file against the exact proposal (:func:`firmware_rounding`), and flash / do not flash
with the reasons (:func:`verdict`). The report only shows them.

FLASH needs evidence on every level: a fit that converged and passes the thresholds of
:func:`quadtune.identify.summary.fit_quality` on recordings without plausibility warnings, a
proposal better than the current gains with every constraint holding, and a parameter file whose
rounded values hold them too. Each failing condition is a reason, and a reason is no FLASH.

:func:`verdict` reads the typed results in stages: what the tune says of its proposal
(:class:`ProposalEvidence`, from the :class:`~quadtune.tuning.result.TuneResult` and its
:class:`~quadtune.tuning.spec.TuneSpec`), which files may be flashed (:class:`FileEvidence`),
then the decision and its headline, the reasons and the caveats.
"""

from __future__ import annotations

import math
import dataclasses
from dataclasses import dataclass, field

import numpy as np

from quadtune.model import AXES, InputError

from quadtune.identify.result import FitResult
from quadtune.identify.summary import FitQuality
from quadtune.tuning.constraints import CONSTRAINTS
from quadtune.tuning.result import TuneResult
from quadtune.tuning.safe_payload import SafePayload
from quadtune.report.runfolder import (ConstraintCheck, FailedCheck, FirmwareRounding, FirmwareRow,
                                       Verdict)
from quadtune.report.values import fmt

__all__ = ["Decision", "decide", "constraint_checks", "firmware_rounding", "ProposalEvidence",
           "proposal_evidence", "FileEvidence", "file_evidence", "verdict", "ROUNDING_CAVEAT_PCT"]

ROUNDING_CAVEAT_PCT = 1.0
"""A file value rounded further than this from the proposal [%] is a caveat: 1 % is below what
a flight shows, yet a Betaflight integer at low gains can round by more."""


@dataclass(kw_only=True)
class Decision:
    """What :func:`decide` finds: the verdict, the constraint rows, the FC-file table and the
    FC files as the verdict allows them to be written.

    Attributes
    ----------
    verdict : Verdict
    checks : list of ConstraintCheck
    firmware : dict of str -> FirmwareRounding
        Per format, the evidence of its file under the name it is written as (``sha256`` None:
        set by whoever writes the files, of the file as written).
    files : dict of str -> FirmwareFile
        Per format, the file to write: flashable (settings active, ending in its save) only
        when the verdict is FLASH and names it; otherwise DO NOT FLASH (every setting commented
        out, no save, ``*.DO_NOT_FLASH.*``), with the reasons in its header.
    """

    verdict: Verdict
    checks: list  # of ConstraintCheck
    firmware: dict  # format -> FirmwareRounding
    files: dict = field(default_factory=dict)  # format -> FirmwareFile


def decide(run) -> Decision:
    """The verdict of ``run`` (a RunResult, with its fit's quality), and its FC files as the
    verdict allows them: decided in memory, before anything is written, so that no file that
    could be loaded into effect is written under DO NOT FLASH."""
    from quadtune.firmware.propose import with_verdict

    checks = constraint_checks(run.tune)
    evidence = firmware_rounding(run)
    first = verdict(run.tune, checks, evidence, run.quality, fit=run.fit)
    allowed = {i.format for i in file_evidence(evidence).good} if first.flash else set()
    files, firmware = {}, {}
    for check in run.tune.firmware:
        fmt = check.file.firmware
        info = evidence[fmt]
        why = [] if fmt in allowed else (
            list(info.problems) + ([f"no gains inside its ranges pass: {info.reason}"]
                                   if info.reason else
                                   [f"its rounded values fail {f}" for f in info.flown_failing])
            or ["the run's verdict is DO NOT FLASH: " + "; ".join(first.reasons[:3])
                if not first.flash else "the verdict names another firmware's file"])
        files[fmt] = with_verdict(check.file, fmt in allowed, why)
        firmware[fmt] = dataclasses.replace(info, file=files[fmt].file_name,
                                            written_flashable=files[fmt].flashable)
    return Decision(verdict=verdict(run.tune, checks, firmware, run.quality, fit=run.fit),
                    checks=checks, firmware=firmware, files=files)


def _min(values) -> float:
    """Smallest non-nan value (nan when there is none)."""
    a = np.asarray(values, float)
    a = a[~np.isnan(a)]
    return float(a.min()) if a.size else float("nan")


def _worst(constraint, evaluation):
    """The worst axis of a scenario's evaluation for one constraint, in its unit (the motor
    commands as a text range; None without a value)."""
    if constraint.worst is None:
        return None
    with np.errstate(all="ignore"):
        value = constraint.worst(evaluation.axes)
    if isinstance(value, tuple):
        return f"{fmt(value[0], 3)} .. {fmt(value[1], 3)}"
    return value


def constraint_checks(tune: TuneResult) -> list:
    """Each constraint per scenario of ``tune``: requirement (from its spec), worst value and
    whether it holds, in the order of :data:`quadtune.tuning.constraints.CONSTRAINTS`.

    Parameters
    ----------
    tune : TuneResult

    Returns
    -------
    list of ConstraintCheck
    """
    rows = []
    for r in tune.results:
        for c in CONSTRAINTS:
            if c.name not in r.after.checks and c.name not in r.before.checks:
                continue
            rows.append(ConstraintCheck(scenario=r.name, constraint=c.name,
                                        requirement=c.requirement_text(tune.spec, fmt),
                                        unit=c.unit, before_value=_worst(c, r.before),
                                        after_value=_worst(c, r.after),
                                        before_ok=r.before.checks.get(c.name),
                                        after_ok=r.after.checks.get(c.name)))
    return rows


def firmware_rounding(run) -> dict:
    """Per FC file of the run (``run.tune.firmware``, :mod:`quadtune.tuning.firmware_check`):
    the current gains converted, the file's values, the exact proposal, the rounding [%], the
    values the firmware would refuse, and the checks of what the rounded values fly;
    family -> FirmwareRounding (``sha256`` None: the file is not written yet)."""
    from quadtune.firmware.propose import propose
    from quadtune.tuning.firmware_check import thrust_curve_of

    out = {}
    numeric = lambda v: isinstance(v, (int, float)) and not isinstance(v, bool)  # noqa: E731
    for check in run.tune.firmware:
        file = check.file
        try:
            current = {r.name: r.written for r in propose(
                run.vehicle, run.tune.before, check.label,
                thrust_curve=thrust_curve_of(run.vehicle)).parameters}
        except InputError:
            current = {}
        rows, worst = [], (0.0, None)
        for r in file.parameters:
            if not numeric(r.written):
                continue
            e = float(r.exact) if numeric(r.exact) else None
            err = None if r.rounding_pct is None else float(r.rounding_pct)
            if err is not None and err > worst[0]:
                worst = (err, r.name)
            b = current.get(r.name)
            rows.append(FirmwareRow(parameter=r.name, before=b if numeric(b) else None,
                                    after=r.written, exact=e, rounding_pct=err))
        problems = [f"{p.parameter} = {p.value} {p.range}: {p.reason}" for p in file.problems]
        if check.error:
            problems.append(check.error)
        failing = [f"{c.replace('_', ' ')} in scenario '{sc}'" for sc, c in check.failing]
        out[file.firmware] = FirmwareRounding(
            format=file.firmware, file=file.file_name, sha256=None,
            tau_unit_nm=dict(file.normalisation.torque_per_command), rows=rows,
            largest_rounding_pct=worst[0], largest_rounding_at=worst[1],
            matches_proposal=not problems, mismatched=[p.parameter for p in file.problems],
            firmware=file.label, target=check.target, problems=problems, rounded=check.rounded,
            flown_checks_hold=check.checks_hold, flown_failing=failing,
            flown_objective=check.objective, source=check.source,
            box_cost=float(check.box_cost) if math.isfinite(check.box_cost) else None,
            reason=check.reason)
    return out


@dataclass(frozen=True, kw_only=True)
class ProposalEvidence:
    """What the tune says of its proposal (the verdict's first stage).

    Attributes
    ----------
    improved, safe : bool
        As the tuner reports them.
    same : bool
        The proposal is the current gains.
    ratio : float
        Objective of the proposal / of the current gains (nan when unknown).
    measure : str
        The objective in words (``"ITAE"``, ``"... of the recorded reference"`` ...).
    aggregate : str
        ``"worst-case"`` or ``"mean"``.
    scenarios, checks : int
        Scenarios, and checks of the proposal made.
    failing : list of (str, str)
        (scenario, constraint) that fail for the proposal.
    failing_before : list of str
        Constraints the current gains violate in some scenario.
    pm_min, gm_min, dm_min : float
        The proposal's smallest phase [deg], gain [dB] and disk margin over scenarios and axes.
    pm_req, gm_req : float
        The spec's phase [deg] and gain margin [dB].
    infeasible : str
        When the current gains violate a constraint and no gains in the box meet every one:
        what and why (:attr:`quadtune.tuning.feasible.Feasibility.summary`), else "".
    """

    improved: bool
    safe: bool
    same: bool
    ratio: float
    measure: str
    aggregate: str
    scenarios: int
    checks: int
    failing: list
    failing_before: list
    pm_min: float
    gm_min: float
    dm_min: float
    pm_req: float
    gm_req: float
    infeasible: str = ""

    @property
    def fixes_current(self) -> bool:
        """The current gains violate a constraint that the proposal holds with every other:
        safe gains for unsafe ones, whatever the objective."""
        return bool(self.failing_before) and not self.failing

    @property
    def margins_ok(self) -> bool:
        """Both smallest margins meet the spec."""
        return self.pm_min >= self.pm_req and self.gm_min >= self.gm_req

    @property
    def ok(self) -> bool:
        """Better, safe, not the current gains, every constraint and margin holding."""
        better = math.isfinite(self.ratio) and (self.ratio < 1 or self.fixes_current)
        return (self.improved and self.safe and not self.failing and not self.same
                and self.margins_ok and better)


def proposal_evidence(tune: TuneResult, checks: list) -> ProposalEvidence:
    """The :class:`ProposalEvidence` of ``tune`` and its constraint rows ``checks``.

    Parameters
    ----------
    tune : TuneResult
    checks : list of ConstraintCheck
        :func:`constraint_checks` of ``tune``.
    """
    spec = tune.spec
    margins = [r.after.axes[a].margins for r in tune.results for a in AXES]
    measure = spec.objective.upper()
    if spec.reference != "steps":
        measure += f" of the {spec.reference} reference"
    if spec.disturbance_weight > 0:
        measure += " and of torque-step rejection"
    ratio = tune.objective_ratio
    return ProposalEvidence(
        improved=bool(tune.improved), safe=bool(tune.safe),
        same=bool(np.allclose(tune.before.to_vector(), tune.after.to_vector(), rtol=1e-9,
                              atol=0)),
        ratio=float("nan") if ratio is None else float(ratio), measure=measure,
        aggregate="worst-case" if spec.aggregate == "worst" else "mean",
        scenarios=len(tune.results), checks=sum(1 for c in checks if c.after_ok is not None),
        failing=[(c.scenario, c.constraint) for c in checks if c.after_ok is False],
        failing_before=sorted({c.constraint for c in checks if c.before_ok is False}),
        pm_min=_min([m.phase_margin_deg for m in margins]),
        gm_min=_min([m.gain_margin_db for m in margins]),
        dm_min=_min([m.disk_margin for m in margins]),
        pm_req=float(spec.phase_margin_deg), gm_req=float(spec.gain_margin_db),
        infeasible=("" if tune.feasibility is None or tune.feasibility.found
                    else tune.feasibility.summary()))


@dataclass(frozen=True, kw_only=True)
class FileEvidence:
    """Which FC parameter files may be flashed (the verdict's second stage).

    Attributes
    ----------
    good : list of FirmwareRounding
        The flashable files among the target firmware's (among all without a target).
    bad : list of FirmwareRounding
        Every file that is not flashable.
    target_refused : bool
        The target firmware's file is not flashable (then no file is).
    """

    good: list
    bad: list
    target_refused: bool


def file_evidence(firmware: dict) -> FileEvidence:
    """The :class:`FileEvidence` of the FC files ``firmware`` (format -> FirmwareRounding).

    Parameters
    ----------
    firmware : dict of str -> FirmwareRounding
    """
    targets = [i for i in firmware.values() if i.target]
    return FileEvidence(good=[i for i in (targets or list(firmware.values())) if i.flashable],
                        bad=[i for i in firmware.values() if not i.flashable],
                        target_refused=bool(targets) and not targets[0].flashable)


def _headline(p: ProposalEvidence, files: FileEvidence, model_ok: bool, flash: bool) -> str:
    if flash:
        names = ", ".join(f"{i.file} ({i.firmware}" + (
            f"; its own gains inside its ranges: {p.measure} {i.box_cost * p.ratio:.2f} x the "
            f"current gains', {i.box_cost:.2f} x the unbounded optimum's"
            + (", safe where the current gains as it stores them are not"
               if i.box_cost * p.ratio >= 1 else "")
            if i.source == "family box" and i.box_cost is not None else "") + ")"
            for i in files.good)
        violated = ", ".join(c.replace("_", " ") for c in p.failing_before)
        gain = (f"the proposed gains lower the {p.aggregate} {p.measure} by "
                f"{100 * (1 - p.ratio):.0f} % (ratio {p.ratio:.3f})" if p.ratio < 1 else
                f"the current gains violate {violated}; the proposed gains do not, at a "
                f"{p.aggregate} {p.measure} {p.ratio:.3f} x the current (safe before fast)")
        headline = (f"FLASH {names}: {gain}, and every constraint "
                    f"holds in every scenario ({p.scenarios} scenarios, {p.checks} checks), also "
                    f"for the files' rounded values; smallest margins {p.pm_min:.1f} deg phase "
                    f"(>= {fmt(p.pm_req)} required), {fmt(p.gm_min, 3)} dB gain "
                    f"(>= {fmt(p.gm_req)}), disk margin {fmt(p.dm_min, 3)}.")
        if files.bad:
            headline += (" Not the other files: " + ", ".join(i.file for i in files.bad)
                         + " (see below).")
        return headline
    if p.same and p.infeasible:
        return ("No gains in the tuning's box meet every constraint, and the current gains "
                "violate them: do not flash, see the reasons below.")
    if p.same:
        return ("No safe improvement was found: the proposal is the current gains, so there is "
                "nothing to flash.")
    if not model_ok:
        return ("The model behind the proposal fails its checks: do not flash (see the "
                "reasons below).")
    if p.ok:
        return ("The proposal passes its checks, but no parameter file can hold it as it "
                "is: do not flash them (see the parameters below).")
    return "The proposal is not both better and safe: keep the current gains."


def _proposal_reasons(p: ProposalEvidence) -> list:
    reasons = []
    if not p.improved:
        reasons.append("the tuner reports no improvement (improved = false)")
    if not p.safe:
        reasons.append("the tuner reports the proposal unsafe (safe = false)")
    for name, check in p.failing:
        reasons.append(f"{check.replace('_', ' ')} FAILS in scenario '{name}'")
    if math.isnan(p.pm_min) or math.isnan(p.gm_min):
        reasons.append("the margins of the proposal are not in result.json")
    if p.pm_min < p.pm_req:
        reasons.append(f"smallest phase margin {p.pm_min:.1f} deg < {fmt(p.pm_req)} deg required")
    if p.gm_min < p.gm_req:
        reasons.append(f"smallest gain margin {fmt(p.gm_min, 3)} dB < {fmt(p.gm_req)} dB "
                       "required")
    if not math.isfinite(p.ratio):
        reasons.append("the objective ratio is not in result.json")
    elif p.ratio >= 1 and not p.fixes_current:
        reasons.append(f"the {p.aggregate} objective does not decrease (ratio {p.ratio:.3f})")
    if p.infeasible:
        reasons.append(p.infeasible)
    return reasons


def _file_reasons_and_caveats(firmware: dict) -> tuple[list, list]:
    reasons, caveats = [], []
    for info in firmware.values():
        where = f"{info.file} ({info.firmware})"
        if info.problems:
            reasons.append(f"DO NOT FLASH {where}: " + "; ".join(info.problems))
        if info.reason:
            reasons.append(f"DO NOT FLASH {where}: no gains inside its ranges pass: {info.reason}")
        elif info.flown_checks_hold is False:
            reasons.append(f"DO NOT FLASH {where}: its rounded values fail "
                           + ", ".join(info.flown_failing[:4]))
        if info.matches_proposal and info.largest_rounding_pct > ROUNDING_CAVEAT_PCT:
            caveats.append(f"{where} stores {info.largest_rounding_at} "
                           f"{info.largest_rounding_pct:.1f} % away from the proposal (the format's "
                           "rounding; what the file flies was checked"
                           + (" and passes)" if info.flown_checks_hold else ")"))
    return reasons, caveats


def _payload_caveat(sp: SafePayload) -> str:
    def grams(v):
        return "unsafe even without payload" if v is None else f"{1000 * v:.0f} g"

    offset, offsets = list(sp.offset_m), [list(o) for o in sp.offsets_m]
    where = (f"at {offset} m" if len(offsets) <= 1 else
             f"at every checked offset of the box {offsets} m (the proposed gains limited at "
             f"{offset} m" + ("" if sp.before is None else
                              f", the current at {list(sp.offset_before_m or sp.offset_m)} m")
             + ")")
    return (f"largest safe payload {where}: current gains {grams(sp.before)}, proposed gains "
            f"{grams(sp.after)} (within {1000 * float(sp.tolerance_kg):.0f} g; the motors lift at "
            f"most {1000 * float(sp.lift_limit_kg):.0f} g with the headroom)")


def verdict(tune: TuneResult, checks: list, firmware: dict, quality: FitQuality, *,
            fit: FitResult | None = None) -> Verdict:
    """Flash or do not flash, with the reasons, in words.

    Parameters
    ----------
    tune : TuneResult
        The tuning: current gains and proposal, its evaluations and spec.
    checks : list of ConstraintCheck
        :func:`constraint_checks` of ``tune``.
    firmware : dict of str -> FirmwareRounding
        :func:`firmware_rounding` of the run's FC files.
    quality : FitQuality
        The fit's quality (:func:`quadtune.identify.summary.fit_quality`;
        :data:`quadtune.identify.summary.NO_FIT` for a run without a fit): each of its reasons
        is a reason not to flash.
    fit : FitResult, optional
        The fit (its warnings are caveats).
    """
    p = proposal_evidence(tune, checks)
    files = file_evidence(firmware)
    flash = p.ok and quality.passed and bool(files.good) and not files.target_refused
    file_reasons, file_caveats = _file_reasons_and_caveats(firmware)
    reasons = (_proposal_reasons(p) + [f"model: {r}" for r in quality.reasons] + file_reasons)
    caveats = []
    if p.failing_before:
        caveats.append("the current gains violate "
                       + ", ".join(c.replace("_", " ") for c in p.failing_before)
                       + " in at least one scenario"
                       + (": the proposal fixes this" if flash else ""))
    caveats += [f"fit warning: {w}" for w in (fit.warnings_ if fit is not None else ())]
    caveats += file_caveats
    caveats.append("evidence: simulation of the fitted model and margins linearised at hover; "
                   "confirm on the stand before free flight")
    sp = tune.largest_safe_payload
    if sp is not None:
        caveats.insert(0, _payload_caveat(sp))
    spec = tune.spec
    return Verdict(decision="flash" if flash else "do not flash", flash=flash,
                   headline=_headline(p, files, quality.passed, flash), reasons=reasons,
                   caveats=caveats, status=tune.status, improved=p.improved, safe=p.safe,
                   proposal_is_current=p.same, objective_measure=spec.objective,
                   objective_aggregate=spec.aggregate,
                   objective_before=float(tune.objective_before),
                   objective_after=float(tune.objective_after), objective_ratio=p.ratio,
                   all_constraints_hold=not p.failing,
                   failing_constraints=[FailedCheck(scenario=s, constraint=c)
                                        for s, c in p.failing],
                   min_phase_margin_deg=p.pm_min, min_gain_margin_db=p.gm_min,
                   min_disk_margin=p.dm_min, required_phase_margin_deg=p.pm_req,
                   required_gain_margin_db=p.gm_req,
                   safe_payload_before_kg=None if sp is None else sp.before,
                   safe_payload_after_kg=None if sp is None else sp.after,
                   safe_payload_offset_m=None if sp is None else list(sp.offset_m),
                   lift_limit_kg=None if sp is None else sp.lift_limit_kg)
