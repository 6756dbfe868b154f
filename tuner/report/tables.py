"""The report's tables, from the run folder's stored data (:class:`quadtune.report.data.RunData`)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path


from quadtune.model import AXES, PARAM_UNITS

from quadtune.report import runfolder as rf
from quadtune.report.data import RunData
from quadtune.report.values import fmt, num, slug

__all__ = ["Table", "MARKS", "build_tables", "steps_text", "GAIN_FIELDS", "GAIN_UNITS"]

GAIN_FIELDS = ("angle_p", "rate_p", "rate_i", "rate_d", "d_cutoff_hz", "rate_ff")
GAIN_UNITS = {"angle_p": "1/s", "rate_p": "N m s/rad", "rate_i": "N m/rad",
              "rate_d": "N m s^2/rad", "d_cutoff_hz": "Hz", "rate_ff": "N m s/rad"}
_PARAM_UNITS = {**PARAM_UNITS, "inertia_scale": "-"}
# result.json per-axis metrics: key, label, unit
_METRICS = (("itae", "ITAE (normalised)", "s^2"), ("ise", "ISE (normalised)", "s"),
            ("overshoot_pct", "overshoot", "%"), ("rise_time_s", "rise time 10-90 %", "s"),
            ("settling_time_s", "settling time (2 %)", "s"),
            ("peak_thrust_n", "highest motor thrust", "N"),
            ("min_thrust_n", "lowest motor thrust", "N"),
            ("max_cmd", "highest motor command", "-"), ("min_cmd", "lowest motor command", "-"),
            ("gain_margin_db", "gain margin", "dB"), ("phase_margin_deg", "phase margin", "deg"),
            ("disk_margin", "disk margin (alpha)", "-"), ("crossover_hz", "gain crossover", "Hz"))
# the paper's Tables 6-7 on the step responses (step_metrics.json): key, label, unit
_TRACE_METRICS = (("required_min", "required angle min", "deg"),
                  ("required_max", "required angle max", "deg"),
                  ("modelled_min", "modelled angle min", "deg"),
                  ("modelled_max", "modelled angle max", "deg"),
                  ("mae", "MAE, whole step", "deg"),
                  ("steady_maae", "MAAE, steady part", "deg"),
                  ("steady_mae", "MAE, steady part", "deg"),
                  ("steady_mape", "MAPE, steady part", "%"),
                  ("steady_variance", "variance, steady part", "deg^2"))

MARKS = {"mark": ("OK", "FAILS"), "safe": ("safe", "UNSAFE")}
"""Column kinds shown as words: True/False -> OK/FAILS or safe/UNSAFE."""


@dataclass(kw_only=True)
class Table:
    """Rows of raw values with a column kind each: 'text', 'num' (right-aligned), 'mark'
    (True/False shown as OK/FAILS) or 'safe' (shown as safe/UNSAFE)."""

    key: str
    title: str
    columns: list
    kinds: list
    rows: list
    note: str = ""
    section: str = ""
    links: tuple = ()
    """(label, path relative to the run folder) of files the table refers to."""

    def cell(self, j, v) -> str:
        """Display text of value ``v`` in column ``j``."""
        if self.kinds[j] in MARKS:
            return "-" if v is None else MARKS[self.kinds[j]][0 if v else 1]
        return fmt(v)

    def text_rows(self) -> list:
        """Every row as display text."""
        return [[self.cell(j, v) for j, v in enumerate(r)] for r in self.rows]

    def html_rows(self) -> list:
        """Every row as (text, CSS class) cells: marks ok/fail, numbers right-aligned."""
        out = []
        for raw, row in zip(self.rows, self.text_rows()):
            cells = []
            for j, (v, s) in enumerate(zip(raw, row)):
                if self.kinds[j] in MARKS:
                    cls = "" if v is None else ("ok" if v else "fail")
                elif self.kinds[j] == "num" and not isinstance(v, str):
                    cls = "num"
                else:
                    cls = ""
                cells.append((s, cls))
            out.append(cells)
        return out

    def to_dict(self) -> dict:
        """Title, columns, raw rows and note (for report.json)."""
        return {"title": self.title, "columns": self.columns, "rows": self.rows, "note": self.note,
                "links": [list(link) for link in self.links]}


def steps_text(run: RunData) -> str:
    """The spec's steps in words: ``"roll 10 deg, pitch 10 deg, yaw 5 deg over 1.5 s"``."""
    sd = run.spec.get("step_deg") or {}
    dur = run.spec.get("duration_s")
    return (", ".join(f"{a} {fmt(num(sd.get(a)))} deg" for a in AXES if a in sd)
            + (f" over {fmt(num(dur))} s" if dur is not None else ""))


def _axis_metric(sc: dict, when: str, axis: str, key: str) -> float:
    return num(((sc.get(when) or {}).get("axes") or {}).get(axis, {}).get(key))


def build_tables(run: RunData) -> list:
    """Every table of the report, in order (each knows its section)."""
    res = run.result
    tables = []
    tuned = set((res.get("solver") or {}).get("variables") or [])
    rows = []
    for axis in AXES:
        for f in GAIN_FIELDS:
            b, a = getattr(getattr(run.before, axis), f), getattr(getattr(run.after, axis), f)
            change = 100 * (a / b - 1) if b else (None if a == b else "new")
            is_tuned = f"{axis}.{f}" in tuned or (f"roll+pitch.{f}" in tuned and axis != "yaw")
            rows.append([axis, f, GAIN_UNITS[f], b, a, change, "yes" if is_tuned else "-"])
    tables.append(Table(key="gains", title="Gains in physical units",
                        columns=["axis", "gain", "unit", "before", "after", "change [%]", "tuned"],
                        kinds=["text", "text", "text", "num", "num", "num", "text"], rows=rows,
                        note="angle P on the angle error, rate PID on the rate error (D on the "
                             "filtered measured rate), torque in N m.", section="gains"))
    for fmt_key, info in run.firmware.items():
        rows = [[r.parameter, r.before, r.after, r.exact, r.rounding_pct] for r in info.rows]
        tau = info.tau_unit_nm
        note = (f"from {info.file} (sha256 {(info.sha256 or '?')[:12]}...); before: the "
                "current gains converted the same way")
        if tau:
            note += ("; actuator effectiveness [N m per unit command] "
                     + ", ".join(f"{a} {fmt(tau[a])}" for a in AXES))
        fw = info.firmware or info.label
        if info.source == "family box":
            note = ("gains re-solved inside the firmware's ranges (after (exact): this family's "
                    "proposal, gains.json 'families')" + (
                        f", objective {fmt(info.box_cost)} x the unbounded optimum's"
                        if info.box_cost is not None else "") + "; " + note)
        if info.written_flashable:
            note = (f"FLASH for {fw}: every value in the firmware's range"
                    + ("; what the rounded values fly passes every check" if info.rounded else "")
                    + ". " + note)
        else:
            why = (list(info.problems) + ([f"no gains inside its ranges pass: {info.reason}"]
                                          if info.reason else
                                          [f"the rounded values fail {f}" for f in info.flown_failing])
                   or ["the run's verdict is DO NOT FLASH (see its reasons)"])
            note = (f"DO NOT FLASH for {fw} (written with every setting commented out, no "
                    "save): " + "; ".join(why) + ". " + note)
        tables.append(Table(key=f"fc_{fmt_key}", title=f"{fw} parameters ({info.file})"
                                                      + ("" if info.written_flashable
                                                         else ": DO NOT FLASH"),
                            columns=["parameter", "before", "after (file)", "after (exact)",
                                     "rounding [%]"],
                            kinds=["text", "num", "num", "num", "num"], rows=rows, note=note,
                            section="gains"))
    for sc in res["scenarios"]:
        name = sc.get("name")
        rows = []
        cols = ["metric", "unit"] + [f"{a} {w}" for a in AXES for w in ("before", "after")]
        traces = run.step_metrics.get(str(name))
        for key, label, unit in _TRACE_METRICS:
            if traces is not None:
                rows.append([label, unit] + [num((traces.get(a) or {}).get(w, {}).get(key))
                                             if (traces.get(a) or {}).get(w) else None
                                             for a in AXES for w in ("before", "after")])
        for key, label, unit in _METRICS:
            rows.append([label, unit] + [_axis_metric(sc, w, a, key) for a in AXES
                                         for w in ("before", "after")])
        obj_b = num((sc.get("before") or {}).get("objective"))
        obj_a = num((sc.get("after") or {}).get("objective"))
        tables.append(Table(key=f"metrics_{slug(name)}", title=f"Step responses and margins: {name}",
                            columns=cols, kinds=["text", "text"] + ["num"] * 6, rows=rows,
                            note=f"steps of {steps_text(run)}; scenario objective {fmt(obj_b)} "
                                 f"before, {fmt(obj_a)} after; steady part: the last third of "
                                 "the window.", section="responses"))
    rows = [[c.scenario, c.constraint, c.requirement, c.before_value, c.before_ok, c.after_value,
             c.after_ok] for c in run.checks]
    tables.append(Table(key="constraints", title="Constraints per scenario",
                        columns=["scenario", "constraint", "requirement", "before", "before holds",
                                 "after", "after holds"],
                        kinds=["text", "text", "text", "num", "mark", "num", "mark"], rows=rows,
                        note="values: the worst axis of the scenario (lowest/highest motor command, "
                             "largest overshoot, smallest margins).", section="constraints"))
    tables += _baseline_tables(run)
    tables += _fit_tables(run)
    tables += _provenance_tables(run)
    return tables


def _baseline_tables(run: RunData) -> list:
    res = run.result
    base = res.get("baselines") or {}
    obj_cur = num((base.get("current") or {}).get("objective",
                                                   (res.get("objective") or {}).get("before")))
    labels = {"current": "current gains", "classical_rule": "classical rule (SIMC on the fitted model)",
              "differential_evolution": "differential evolution (scipy, same objective)"}
    rows = []
    for key, label in labels.items():
        b = base.get(key)
        if b is None:
            why = " (spec de_baseline = false)" if key == "differential_evolution" else ""
            rows.append([label, None, None, None, "not run" + why])
            continue
        o = num(b.get("objective"))
        extra = ", ".join(c.replace("_", " ") for c in b.get("failed_checks") or []) or "-"
        if "evaluations" in b:
            extra += f"; {b['evaluations']} evaluations in {num(b.get('wall_time_s')):.1f} s"
        rows.append([label, o, o / obj_cur if obj_cur else None, bool(b.get("safe")), extra])
    o = num((res.get("objective") or {}).get("after"))
    failed = sorted({k for sc in res["scenarios"]
                     for k, ok in ((sc.get("after") or {}).get("checks") or {}).items() if not ok})
    rows.append(["quadtune proposal (IPOPT, verified)", o, o / obj_cur if obj_cur else None,
                 bool(res.get("safe")), ", ".join(c.replace("_", " ") for c in failed) or "-"])
    obj = res.get("objective") or {}
    tables = [Table(key="baselines", title="Baselines",
                    columns=["gains", f"objective ({obj.get('measure', '')}, "
                                      f"{obj.get('aggregate', '')})",
                             "ratio to current", "safe", "failed checks / notes"],
                    kinds=["text", "num", "num", "safe", "text"], rows=rows,
                    note="objective: the sum over axes of the normalised tracking error, aggregated "
                         "over the scenarios; safe: every constraint holds in every scenario.",
                    section="baselines")]
    names = [k for k in ("classical_rule", "differential_evolution") if (base.get(k) or {}).get("gains")]
    if names:
        rows = []
        for axis in AXES:
            for f in GAIN_FIELDS:
                rows.append([f"{axis}.{f}", GAIN_UNITS[f], getattr(getattr(run.before, axis), f)]
                            + [num(base[k]["gains"].get(axis, {}).get(f)) for k in names]
                            + [getattr(getattr(run.after, axis), f)])
        tables.append(Table(key="baseline_gains", title="Gains of the baselines",
                            columns=["gain", "unit", "current"]
                            + [labels[k].split(" (")[0] for k in names] + ["proposal"],
                            kinds=["text", "text"] + ["num"] * (len(names) + 2), rows=rows,
                            section="baselines"))
    return tables


def _fit_tables(run: RunData) -> list:
    fit = run.fit
    if fit is None:
        return []
    rows = []
    for name, p in (fit.get("parameters") or {}).items():
        v, nom = num(p.get("value")), num(p.get("nominal"))
        ci = p.get("ci95") or (None, None)
        rows.append([name, _PARAM_UNITS.get(name, ""), nom, v,
                     100 * (v / nom - 1) if nom else None, num(ci[0]), num(ci[1]),
                     num(p.get("stderr"))])
    solver = fit.get("solver") or {}
    note = (f"mode {fit.get('mode', '?')}; solver: {solver.get('message', '?')}, "
            f"{solver.get('iterations', '?')} iterations, converged: "
            f"{fmt(bool(solver.get('converged')))}")
    if fit.get("warnings"):   # the fit's one list (correlated estimates among them)
        note += "; see the fit's warnings"
    tables = [Table(key="fit_parameters", title="Fitted parameters with 95 % intervals",
                    columns=["parameter", "unit", "nominal", "fitted", "change [%]", "95 % low",
                             "95 % high", "std. error"],
                    kinds=["text", "text"] + ["num"] * 6, rows=rows, note=note, section="fit")]
    rms = fit.get("residual_rms") or {}
    val = (fit.get("validation") or {}).get("per_recording") or []
    recs = fit.get("recordings") or []
    rows = []
    for k in range(max(len(recs), len(rms.get("after") or []))):
        rb = (rms.get("before") or [])[k] if k < len(rms.get("before") or []) else {}
        ra = (rms.get("after") or [])[k] if k < len(rms.get("after") or []) else {}
        vv = val[k] if k < len(val) else {}
        rows.append([Path(recs[k]).name if k < len(recs) else f"recording {k + 1}",
                     num(rb.get("angle_deg")), num(ra.get("angle_deg")), num(rb.get("thrust_n")),
                     num(ra.get("thrust_n")), num(vv.get("nominal_deg")), num(vv.get("fitted_deg"))])
    frac = (fit.get("validation") or {}).get("fraction")
    tables.append(Table(key="fit_residuals", title="Fit residuals and validation",
                        columns=["recording", "angle nominal [deg]", "angle fitted [deg]",
                                 "thrust nominal [N]", "thrust fitted [N]", "valid. nominal [deg]",
                                 "valid. fitted [deg]"],
                        kinds=["text"] + ["num"] * 6, rows=rows,
                        note="RMS residuals of the nominal and the fitted model; valid.: on the "
                             f"last {fmt(num(frac) * 100)} % of each recording, held out of the fit.",
                        section="fit"))
    warnings = fit.get("warnings") or []
    tables.append(Table(key="fit_warnings", title="Fit warnings", columns=["warning"],
                        kinds=["text"], rows=[[w] for w in warnings] or [["none"]], section="fit"))
    return tables + _plan_tables(run)


def _plan_tables(run: RunData) -> list:
    """The stand programme that would tighten the fit (``fit/plan/``), or how to get one."""
    plan, fit = run.fit_plan, run.fit or {}
    if plan is None:
        return [Table(key="fit_plan", title="Plan that would tighten this fit", columns=["how"],
                      kinds=["text"], section="fit", rows=[[
                          "no plan in this run folder: 'quadtune tune ... --plan 17' designs the "
                          "17 s stand programme that tightens the fit most (fit/plan/), or "
                          "'quadtune plan fit/fitted_vehicle.toml --duration 17'"]])]
    pred = (plan.get("prediction") or {}).get("parameters") or {}
    now = ((plan.get("current") or {}).get("parameters")) or {}
    base = ((plan.get("baseline") or {}).get("parameters")) or {}
    fitted = fit.get("parameters") or {}
    rows = []
    for name, p in pred.items():
        ci = (fitted.get(name) or {}).get("ci95") or (None, None)
        own = (num(ci[1]) - num(ci[0])) / 2 if None not in ci else None
        half = {k: 1.96 * num((d.get(name) or {}).get("stderr")) for k, d in
                (("now", now), ("plan", pred), ("paper", base))}
        rows.append([name, _PARAM_UNITS.get(name, ""), own, half["now"], half["plan"],
                     half["now"] / half["plan"] if half["plan"] else None, half["paper"]])
    duration = num(plan.get("duration_s"))
    segments = plan.get("segments") or []
    what = ", ".join(dict.fromkeys((s.get("manoeuvre") or {}).get("label", "?")
                                   for s in segments if s.get("part") == "fit"))
    tables = [Table(
        key="fit_plan", title=f"Plan that would tighten this fit ({fmt(duration)} s on the stand)",
        columns=["parameter", "unit", "fit's +-95 %", "predicted now +-95 %",
                 "with the plan +-95 %", "narrower", "with the paper's steps +-95 %"],
        kinds=["text", "text"] + ["num"] * 5, rows=rows, section="fit",
        note=(f"The programme {what} (plan.csv, in the recording format's setpoint columns) "
              "added to these recordings; predicted from the model's sensitivities and the "
              "stand's noise, at the fitted values. The fit's own intervals are calibrated wider "
              "and include model error."),
        links=(("plan.md", rf.FIT_PLAN_MD), ("plan.csv", rf.FIT_PLAN_CSV)))]
    groups = plan.get("inseparable") or []
    if groups:
        tables.append(Table(key="fit_inseparable", title="What no programme on this stand "
                            "separates", columns=["parameters", "why, and the measurement that "
                                                  "separates them"], kinds=["text", "text"],
                            rows=[[" and ".join(g.get("parameters") or []), g.get("sentence", "")]
                                  for g in groups], section="fit"))
    return tables


def _provenance_tables(run: RunData) -> list:
    m = run.manifest
    rows = [["run folder schema", m.get("schema")], ["quadtune", m.get("quadtune")],
            ["python", m.get("python")]]
    rows += [[k, v] for k, v in (m.get("versions") or {}).items()]
    rows += [["vehicle file", m.get("vehicle_file")], ["vehicle sha256", m.get("vehicle_sha256")],
             ["vehicle file now", run.vehicle_state],
             ["figures from", "the run folder (steps.csv, bode.csv, result.json)"]]
    for k, r in enumerate(m.get("recordings") or [], start=1):
        rows += [[f"recording {k}", r.get("path")], [f"recording {k} sha256", r.get("sha256")]]
    rows.append(["loop rate [Hz]", num(m.get("loop_rate_hz", run.gains_json.get("loop_rate_hz")))])
    if "delay_steps" in run.result:
        rows.append(["delay in the model [FC periods]", run.result["delay_steps"]])
    solver = run.result.get("solver") or {}
    for st in solver.get("starts") or []:
        rows.append([f"IPOPT start '{st.get('start')}'",
                     f"{st.get('status')}, {st.get('iterations')} iterations, smooth objective "
                     f"{fmt(num(st.get('objective_smooth')))}"])
    rule = solver.get("start_rule") or solver.get("random_starts")  # (older runs' name)
    if rule:  # which starts ran, and why
        rows.append(["IPOPT start rule", rule])
    if "wall_time_s" in solver:
        rows.append(["tuning wall time [s]", num(solver["wall_time_s"])])
    for info in run.firmware.values():
        rows.append([f"{info.file} sha256", info.sha256])
    tables = [Table(key="provenance", title="Provenance", columns=["item", "value"],
                    kinds=["text", "text"], rows=[[k, "-" if v is None else v] for k, v in rows],
                    section="provenance")]
    spec_rows = []
    for k, v in run.spec.items():
        if k == "scenarios":
            v = "; ".join(_scenario_text(s) for s in v) or "none (nominal only)"
        elif isinstance(v, dict):
            v = ", ".join(f"{a} {fmt(x)}" for a, x in v.items())
        elif isinstance(v, list):  # entries may be intervals (payload_offset_m's box)
            v = ", ".join("[" + ", ".join(fmt(y) for y in x) + "]" if isinstance(x, list)
                          else fmt(x) for x in v)
        spec_rows.append([k, "-" if v is None else v])
    tables.append(Table(key="spec", title="Tuning specification used", columns=["setting", "value"],
                        kinds=["text", "text"], rows=spec_rows, section="provenance"))
    return tables


def _scenario_text(s: dict) -> str:
    pl = s.get("payload")
    text = str(s.get("name"))
    if pl:
        where = ", ".join(fmt(num(x)) for x in pl.get("offset", ()))
        text += f" ({fmt(num(pl.get('mass')))} kg at {where} m)"
    for k in ("inertia_scale", "thrust_scale"):
        if num(s.get(k, 1.0)) != 1.0:
            text += f", {k} {fmt(num(s[k]))}"
    return text
