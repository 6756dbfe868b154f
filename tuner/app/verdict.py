"""The verdict of a tuning run and the evidence behind it, decided once, when the run is saved.

:func:`decide` turns a :class:`quadtune.app.pipeline.RunResult` (and the FC parameter files it
wrote) into the records of ``verdict.json`` and ``firmware.json``
(:mod:`quadtune.report.runfolder`): each constraint per scenario with its worst value
(:func:`constraint_checks`), each FC file against the exact proposal (:func:`firmware_rounding`),
and flash / do not flash with the reasons (:func:`verdict`). The report only shows them.

FLASH needs evidence on every level: a fit that converged and passes the thresholds of
:func:`quadtune.identify.summary.fit_quality` on recordings without plausibility warnings, a
proposal better than the current gains with every constraint holding, and a parameter file whose
rounded values hold them too. Each failing condition is a reason, and a reason is no FLASH.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from quadtune.model import AXES, Gains, InputError

from quadtune.identify.summary import FitQuality, fit_quality
from quadtune.report.runfolder import (ConstraintCheck, FailedCheck, FirmwareRounding, FirmwareRow,
                                       Verdict, sha256)
from quadtune.report.values import fmt, num

__all__ = ["Decision", "decide", "NO_FIT", "constraint_checks", "firmware_rounding", "verdict",
           "ROUNDING_CAVEAT_PCT"]

ROUNDING_CAVEAT_PCT = 1.0
"""A file value rounded further than this from the proposal [%] is a caveat: 1 % is below what
a flight shows, yet a Betaflight integer at low gains can round by more."""


NO_FIT = FitQuality(passed=False, tunable=True, reasons=[
    "no model fit: the gains were tuned for the nominal vehicle file, never checked against a "
    "recording"])
"""The fit quality of a run tuned without a fit (``--no-fit``)."""


@dataclass(kw_only=True)
class Decision:
    """What :func:`decide` finds: the verdict, the constraint rows and the FC-file table."""

    verdict: Verdict
    checks: list  # of ConstraintCheck
    firmware: dict  # format -> FirmwareRounding


def decide(run, out_dir) -> Decision:
    """The verdict of ``run`` (a RunResult) whose FC files were written into ``out_dir``."""
    result = run.tune.to_dict()
    checks = constraint_checks(result)
    firmware = firmware_rounding(run, Path(out_dir))
    fit = run.fit.to_dict() if run.fit is not None else None
    quality = fit_quality(run.fit) if run.fit is not None else NO_FIT
    return Decision(verdict=verdict(result, run.tune.before, run.tune.after, checks, firmware, fit,
                                    quality=quality),
                    checks=checks, firmware=firmware)


def _axis_metric(sc: dict, when: str, axis: str, key: str) -> float:
    return num(((sc.get(when) or {}).get("axes") or {}).get(axis, {}).get(key))


def _min(values) -> float:
    """Smallest non-nan value (nan when there is none)."""
    a = np.asarray(values, float)
    a = a[~np.isnan(a)]
    return float(a.min()) if a.size else float("nan")


def _worst(sc: dict, when: str, key: str):
    """The worst axis of a scenario for one constraint (a text range for the motor commands)."""
    vals = lambda m: [_axis_metric(sc, when, a, m) for a in AXES]  # noqa: E731
    if key == "no_motor_saturation":
        lo, hi = np.nanmin(vals("min_cmd")), np.nanmax(vals("max_cmd"))
        return f"{fmt(lo, 3)} .. {fmt(hi, 3)}"
    if key == "overshoot":
        return float(np.nanmax(vals("overshoot_pct")))
    if key == "phase_margin":
        return float(np.nanmin(vals("phase_margin_deg")))
    if key == "gain_margin":
        return float(np.nanmin(vals("gain_margin_db")))
    if key == "settling_time":
        return float(np.nanmax(vals("settling_time_s")))
    return None


def constraint_checks(result: dict) -> list:
    """Each constraint per scenario of ``result`` (``TuneResult.to_dict()``): requirement, worst
    value and whether it holds."""
    spec = result.get("spec") or {}
    h = num(spec.get("headroom", 0.05))
    over = 100 * num(spec.get("overshoot_max", 0.05))
    pm_req, gm_req = num(spec.get("phase_margin_deg", 45.0)), num(spec.get("gain_margin_db", 6.0))
    settle = spec.get("settling_time_s")
    requirement = {
        "no_motor_saturation": f"motor commands within [{fmt(h)}, {fmt(1 - h)}]",
        "overshoot": f"overshoot <= {fmt(over)} % on every axis",
        "phase_margin": f"phase margin >= {fmt(pm_req)} deg on every loop",
        "gain_margin": f"gain margin >= {fmt(gm_req)} dB on every loop",
        "stable": "every loop stable at hover (linearised)",
        "settling_time": f"within 2 % after {fmt(settle)} s",
    }
    units = {"overshoot": "%", "phase_margin": "deg", "gain_margin": "dB", "settling_time": "s",
             "no_motor_saturation": "-"}
    rows = []
    for sc in result["scenarios"]:
        checks_b = (sc.get("before") or {}).get("checks") or {}
        checks_a = (sc.get("after") or {}).get("checks") or {}
        for key in list(dict.fromkeys(list(checks_a) + list(checks_b))):
            with np.errstate(all="ignore"):
                before, after = _worst(sc, "before", key), _worst(sc, "after", key)
            rows.append(ConstraintCheck(scenario=sc.get("name"), constraint=key,
                                        requirement=requirement.get(key, key),
                                        unit=units.get(key, ""), before_value=before,
                                        after_value=after, before_ok=checks_b.get(key),
                                        after_ok=checks_a.get(key)))
    return rows


def firmware_rounding(run, out_dir: Path) -> dict:
    """Per FC file the run wrote (``run.tune.firmware``, :mod:`quadtune.tuning.firmware_check`):
    the current gains converted, the file's values, the exact proposal, the rounding [%], the
    values the firmware would refuse, and the checks of what the rounded values fly;
    family -> FirmwareRounding."""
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
            format=file.firmware, file=file.file_name, sha256=sha256(Path(out_dir) / file.file_name),
            tau_unit_nm=dict(file.normalisation.torque_per_command), rows=rows,
            largest_rounding_pct=worst[0], largest_rounding_at=worst[1],
            matches_proposal=not problems, mismatched=[p.parameter for p in file.problems],
            firmware=file.label, target=check.target, problems=problems, rounded=check.rounded,
            flown_checks_hold=check.checks_hold, flown_failing=failing,
            flown_objective=check.objective)
    return out


def verdict(result: dict, before: Gains, after: Gains, checks: list, firmware: dict,
            fit: dict | None, *, quality: FitQuality | None = None) -> Verdict:
    """Flash or do not flash, with the reasons, in words.

    Parameters
    ----------
    result : dict
        ``TuneResult.to_dict()`` (the content of ``result.json``).
    before, after : Gains
        Current gains and proposal.
    checks : list of ConstraintCheck
    firmware : dict of str -> FirmwareRounding
    fit : dict or None
        ``FitResult.to_dict()`` (its warnings are caveats).
    quality : FitQuality, optional
        The fit's quality (:func:`quadtune.identify.summary.fit_quality`; :data:`NO_FIT` for a
        run without a fit): each of its reasons is a reason not to flash. None: judged by the
        caller (:func:`decide` always passes it).
    """
    res = result
    spec = res.get("spec") or {}
    obj = res.get("objective") or {}
    ratio = num(obj.get("ratio"))
    improved, safe = bool(res.get("improved")), bool(res.get("safe"))
    failing = [(c.scenario, c.constraint) for c in checks if c.after_ok is False]
    failing_before = sorted({c.constraint for c in checks if c.before_ok is False})
    scen = res["scenarios"]
    pm = [_axis_metric(s, "after", a, "phase_margin_deg") for s in scen for a in AXES]
    gm = [_axis_metric(s, "after", a, "gain_margin_db") for s in scen for a in AXES]
    dm = [_axis_metric(s, "after", a, "disk_margin") for s in scen for a in AXES]
    pm_min, gm_min, dm_min = _min(pm), _min(gm), _min(dm)
    pm_req, gm_req = num(spec.get("phase_margin_deg", 45.0)), num(spec.get("gain_margin_db", 6.0))
    same = np.allclose(before.to_vector(), after.to_vector(), rtol=1e-9, atol=0)
    measure = str(obj.get("measure", "itae")).upper()
    if obj.get("reference", "steps") != "steps":
        measure += f" of the {obj['reference']} reference"
    if num(spec.get("disturbance_weight", 0.0)) > 0:
        measure += " and of torque-step rejection"
    agg = "worst-case" if obj.get("aggregate", "worst") == "worst" else "mean"
    n_checks = sum(1 for c in checks if c.after_ok is not None)
    reasons, caveats = [], []
    margins_ok = pm_min >= pm_req and gm_min >= gm_req
    targets = [i for i in firmware.values() if i.target]
    considered = targets or list(firmware.values())
    good = [i for i in considered if i.flashable]
    bad = [i for i in firmware.values() if not i.flashable]
    fit_converged = fit is None or bool((fit.get("solver") or {}).get("converged", True))
    model_ok = quality.passed if quality is not None else fit_converged
    proposal_ok = (improved and safe and not failing and not same and margins_ok
                   and math.isfinite(ratio) and ratio < 1 and model_ok)
    flash = proposal_ok and bool(good) and not (targets and not targets[0].flashable)
    if flash:
        files = ", ".join(f"{i.file} ({i.firmware})" for i in good)
        headline = (f"FLASH {files}: the proposed gains lower the {agg} {measure} by "
                    f"{100 * (1 - ratio):.0f} % (ratio {ratio:.3f}) and every constraint holds in "
                    f"every scenario ({len(scen)} scenarios, {n_checks} checks), also for the "
                    f"files' rounded values; smallest margins {pm_min:.1f} deg phase "
                    f"(>= {fmt(pm_req)} required), {fmt(gm_min, 3)} dB gain (>= {fmt(gm_req)}), "
                    f"disk margin {fmt(dm_min, 3)}.")
        if bad:
            headline += " Not the other files: " + ", ".join(i.file for i in bad) + " (see below)."
    elif same:
        headline = ("No safe improvement was found: the proposal is the current gains, so there is "
                    "nothing to flash.")
    elif not model_ok and not same:
        headline = ("The model behind the proposal fails its checks: do not flash (see the "
                    "reasons below).")
    elif proposal_ok:
        headline = ("The proposal passes its checks, but no parameter file can hold it as it "
                    "is: do not flash them (see the parameters below).")
    else:
        headline = "The proposal is not both better and safe: keep the current gains."
    if not improved:
        reasons.append("the tuner reports no improvement (improved = false)")
    if not safe:
        reasons.append("the tuner reports the proposal unsafe (safe = false)")
    for name, check in failing:
        reasons.append(f"{check.replace('_', ' ')} FAILS in scenario '{name}'")
    if math.isnan(pm_min) or math.isnan(gm_min):
        reasons.append("the margins of the proposal are not in result.json")
    if pm_min < pm_req:
        reasons.append(f"smallest phase margin {pm_min:.1f} deg < {fmt(pm_req)} deg required")
    if gm_min < gm_req:
        reasons.append(f"smallest gain margin {fmt(gm_min, 3)} dB < {fmt(gm_req)} dB required")
    if not math.isfinite(ratio):
        reasons.append("the objective ratio is not in result.json")
    elif ratio >= 1:
        reasons.append(f"the {agg} objective does not decrease (ratio {ratio:.3f})")
    if failing_before:
        caveats.append("the current gains violate "
                       + ", ".join(c.replace("_", " ") for c in failing_before)
                       + " in at least one scenario" + (": the proposal fixes this" if flash else ""))
    for w in (fit or {}).get("warnings") or []:
        caveats.append(f"fit warning: {w}")
    if quality is not None:
        reasons += [f"model: {r}" for r in quality.reasons]
    elif not fit_converged:
        reasons.append("model: the model fit did not converge")
    for info in firmware.values():
        where = f"{info.file} ({info.firmware})"
        if info.problems:
            reasons.append(f"DO NOT FLASH {where}: " + "; ".join(info.problems))
        if info.flown_checks_hold is False:
            reasons.append(f"DO NOT FLASH {where}: its rounded values fail "
                           + ", ".join(info.flown_failing[:4]))
        if info.matches_proposal and info.largest_rounding_pct > ROUNDING_CAVEAT_PCT:
            caveats.append(f"{where} stores {info.largest_rounding_at} "
                           f"{info.largest_rounding_pct:.1f} % away from the proposal (the format's "
                           "rounding; what the file flies was checked"
                           + (" and passes)" if info.flown_checks_hold else ")"))
    caveats.append("evidence: simulation of the fitted model and margins linearised at hover; "
                   "confirm on the stand before free flight")
    sp = res.get("largest_safe_payload_kg") or {}
    if sp:
        def grams(v):
            return "unsafe even without payload" if v is None else f"{1000 * v:.0f} g"
        where = (f"at {sp.get('offset_m')} m" if len(sp.get("offsets_m") or ()) <= 1 else
                 f"at every checked offset of the box {sp.get('offsets_m')} m (the proposed "
                 f"gains limited at {sp.get('offset_m')} m"
                 + ("" if sp.get("before") is None else
                    f", the current at {sp.get('offset_before_m')} m") + ")")
        caveats.insert(0, f"largest safe payload {where}: current gains "
                          f"{grams(sp.get('before'))}, proposed gains {grams(sp.get('after'))} "
                          f"(within {1000 * num(sp.get('tolerance_kg')):.0f} g; the motors lift at "
                          f"most {1000 * num(sp.get('lift_limit_kg')):.0f} g with the headroom)")
    return Verdict(decision="flash" if flash else "do not flash", flash=flash, headline=headline,
                   reasons=reasons, caveats=caveats, status=res.get("status", ""),
                   improved=improved, safe=safe, proposal_is_current=bool(same),
                   objective_measure=obj.get("measure"), objective_aggregate=obj.get("aggregate"),
                   objective_before=num(obj.get("before")), objective_after=num(obj.get("after")),
                   objective_ratio=ratio, all_constraints_hold=not failing,
                   failing_constraints=[FailedCheck(scenario=s, constraint=c) for s, c in failing],
                   min_phase_margin_deg=pm_min, min_gain_margin_db=gm_min, min_disk_margin=dm_min,
                   required_phase_margin_deg=pm_req, required_gain_margin_db=gm_req,
                   safe_payload_before_kg=sp.get("before"), safe_payload_after_kg=sp.get("after"),
                   safe_payload_offset_m=sp.get("offset_m"), lift_limit_kg=sp.get("lift_limit_kg"))
