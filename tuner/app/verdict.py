"""The verdict of a tuning run and the evidence behind it, decided once, when the run is saved.

:func:`decide` turns a :class:`quadtune.app.pipeline.RunResult` (and the FC parameter files it
wrote) into the records of ``verdict.json`` and ``firmware.json``
(:mod:`quadtune.report.runfolder`): each constraint per scenario with its worst value
(:func:`constraint_checks`), each FC file against the exact proposal (:func:`firmware_rounding`),
and flash / do not flash with the reasons (:func:`verdict`). The report only shows them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from quadtune.model import AXES, Gains, InputError, Vehicle

from quadtune.report.runfolder import (ConstraintCheck, FailedCheck, FirmwareRounding, FirmwareRow,
                                       Verdict, sha256)
from quadtune.report.values import fmt, num

__all__ = ["Decision", "decide", "constraint_checks", "firmware_rounding", "verdict",
           "ROUNDING_CAVEAT_PCT"]

ROUNDING_CAVEAT_PCT = 1.0
"""A file value rounded further than this from the proposal [%] is a caveat: 1 % is below what
a flight shows, yet a Betaflight integer at low gains can round by more."""
_ROUNDING_REL = 1e-4  # a file's 6 significant digits, with room: 0.01 %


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
    firmware = firmware_rounding(run.tune.before, run.tune.after, run.vehicle, Path(out_dir))
    fit = run.fit.to_dict() if run.fit is not None else None
    return Decision(verdict=verdict(result, run.tune.before, run.tune.after, checks, firmware, fit),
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


def _fc_files(out_dir: Path, vehicle: Vehicle, before: Gains, after: Gains):
    """The one place that uses the firmware room. Per FC file written into ``out_dir``
    (:func:`quadtune.firmware.formats.write_formats`): format, file name, its values, the
    actuator effectiveness [N m per unit command], the current gains in the same units, the
    exact (unrounded) proposal and each parameter's rounding step (None: none). Files that
    are missing or cannot be read are skipped."""
    from quadtune.firmware.defaults import DEFAULT_FIRMWARES
    from quadtune.firmware.formats import FORMATS
    from quadtune.firmware.propose import propose, read_params

    for firmware in DEFAULT_FIRMWARES:
        family = firmware.partition("@")[0]
        name = FORMATS[family][0] if family in FORMATS else None
        path = Path(out_dir) / name if name else None
        if path is None or not path.is_file():
            continue
        try:
            values = read_params(path, firmware)
        except (OSError, InputError, ValueError):
            continue
        proposal, current = propose(vehicle, after, firmware), propose(vehicle, before, firmware)
        numeric = lambda v: isinstance(v, (int, float)) and not isinstance(v, bool)  # noqa: E731
        exact = {r.name: float(r.exact) for r in proposal.parameters if numeric(r.exact)}
        conv = {r.name: r.written for r in current.parameters if numeric(r.written)}
        steps = {r.name: r.step for r in proposal.parameters}
        tau = dict(proposal.normalisation.torque_per_command)
        yield family, name, values, tau, conv, exact, steps


def _rounding_bound(exact: float, step: float | None) -> float:
    """Largest difference the format's rounding explains: half the parameter's step (Betaflight:
    integers), and 0.01 % for the file's digits."""
    return _ROUNDING_REL * abs(exact) + 1e-9 + (0.5 * step if step else 0.0)


def firmware_rounding(before: Gains, after: Gains, vehicle: Vehicle, out_dir: Path) -> dict:
    """Per FC file in ``out_dir``: before (converted), after as in the file, exact proposal and
    rounding [%]; format -> FirmwareRounding (files that are missing or unreadable are left out)."""
    out = {}
    for fmt_key, name, values, tau, conv, exact, steps in _fc_files(out_dir, vehicle, before,
                                                                     after):
        rows, worst, mismatch = [], (0.0, None), []
        for pname, value in values.items():
            b, e = conv.get(pname), exact.get(pname)
            err = (100 * abs(value - e) / abs(e)) if e not in (None, 0) else None
            if fmt_key == "betaflight" and pname in conv:
                value = int(round(value))
            if err is not None and err > worst[0]:
                worst = (err, pname)
            if e is not None and abs(value - e) > _rounding_bound(e, steps.get(pname)):
                mismatch.append(pname)
            rows.append(FirmwareRow(parameter=pname, before=b, after=value, exact=e,
                                    rounding_pct=err))
        out[fmt_key] = FirmwareRounding(format=fmt_key, file=name,
                                        sha256=sha256(Path(out_dir) / name), tau_unit_nm=tau, rows=rows, largest_rounding_pct=worst[0],
                                        largest_rounding_at=worst[1],
                                        matches_proposal=not mismatch, mismatched=mismatch)
    return out


def verdict(result: dict, before: Gains, after: Gains, checks: list, firmware: dict,
            fit: dict | None) -> Verdict:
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
        ``FitResult.to_dict()`` (its warnings and convergence become caveats).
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
    fc_bad = [info for info in firmware.values() if not info.matches_proposal]
    flash = (improved and safe and not failing and not same and margins_ok and not fc_bad
             and math.isfinite(ratio) and ratio < 1)
    if flash:
        headline = (f"The proposed gains lower the {agg} {measure} by {100 * (1 - ratio):.0f} % "
                    f"(ratio {ratio:.3f}) and every constraint holds in every scenario "
                    f"({len(scen)} scenarios, {n_checks} checks); smallest margins "
                    f"{pm_min:.1f} deg phase (>= {fmt(pm_req)} required), "
                    f"{fmt(gm_min, 3)} dB gain (>= {fmt(gm_req)}), disk margin {fmt(dm_min, 3)}.")
    elif same:
        headline = ("No safe improvement was found: the proposal is the current gains, so there is "
                    "nothing to flash.")
    elif fc_bad and improved and safe and not failing:
        headline = ("The proposal passes its checks, but the FC parameter files do not hold it: "
                    "do not flash them; write them again from gains.json.")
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
    if fit is not None and not (fit.get("solver") or {}).get("converged", True):
        caveats.append("the model fit did not converge")
    for info in firmware.values():
        if not info.matches_proposal:
            reasons.append(f"{info.file} does not hold the proposal of gains.json "
                           f"({', '.join(info.mismatched[:4])} differ beyond the format's "
                           "rounding)")
        elif info.largest_rounding_pct > ROUNDING_CAVEAT_PCT:
            caveats.append(f"{info.label} stores {info.largest_rounding_at} "
                           f"{info.largest_rounding_pct:.1f} % away from the proposal (the format's "
                           "rounding; the checks used the exact gains)")
    caveats.append("evidence: simulation of the fitted model and margins linearised at hover; "
                   "confirm on the stand before free flight")
    return Verdict(decision="flash" if flash else "do not flash", flash=flash, headline=headline,
                   reasons=reasons, caveats=caveats, status=res.get("status", ""),
                   improved=improved, safe=safe, proposal_is_current=bool(same),
                   objective_measure=obj.get("measure"), objective_aggregate=obj.get("aggregate"),
                   objective_before=num(obj.get("before")), objective_after=num(obj.get("after")),
                   objective_ratio=ratio, all_constraints_hold=not failing,
                   failing_constraints=[FailedCheck(scenario=s, constraint=c) for s, c in failing],
                   min_phase_margin_deg=pm_min, min_gain_margin_db=gm_min, min_disk_margin=dm_min,
                   required_phase_margin_deg=pm_req, required_gain_margin_db=gm_req)
