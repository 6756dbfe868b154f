"""HTML from Jinja2 templates (``templates/``, autoescape on), one base layout for every page:
the run report, the identification and failure reports and the batch index."""

from __future__ import annotations

import base64
from functools import lru_cache
from pathlib import Path

from quadtune.report.figures import figure_section
from quadtune.report.values import fmt

__all__ = ["TEMPLATES", "render", "render_run_report", "SECTIONS"]

TEMPLATES = Path(__file__).with_name("templates")
"""Folder of the templates (package data of quadtune.report)."""

SECTIONS = (("gains", "Gains"), ("responses", "Step responses"), ("constraints", "Constraints"),
            ("margins", "Loop margins"), ("thrusts", "Motor thrusts"), ("baselines", "Baselines"),
            ("fit", "Fitted model"), ("provenance", "Provenance"), ("notes", "Notes"))
"""The run report's sections in order: (anchor, heading)."""


@lru_cache(maxsize=1)
def _environment():
    import jinja2

    env = jinja2.Environment(loader=jinja2.FileSystemLoader(str(TEMPLATES)), autoescape=True,
                             undefined=jinja2.StrictUndefined, keep_trailing_newline=True)
    env.filters["b64"] = lambda data: base64.b64encode(data).decode("ascii")
    env.filters["fmt"] = fmt
    env.filters["yes"] = lambda flag: "-" if flag is None else ("yes" if flag else "no")
    return env


def render(template: str, **context) -> str:
    """Render ``templates/<template>`` with ``context`` (values are HTML-escaped)."""
    return _environment().get_template(template).render(**context)


def _key_numbers(v) -> list:
    return [("decision", v.decision.upper()),
            (f"{v.objective_aggregate or ''} objective ({v.objective_measure or ''}) before",
             fmt(v.objective_before)), ("after", fmt(v.objective_after)),
            ("ratio after / before", fmt(v.objective_ratio)),
            ("every constraint holds in every scenario", "yes" if v.all_constraints_hold else "no"),
            ("smallest phase margin [deg]", f"{fmt(v.min_phase_margin_deg)} "
                                            f"(required {fmt(v.required_phase_margin_deg)})"),
            ("smallest gain margin [dB]", f"{fmt(v.min_gain_margin_db)} "
                                          f"(required {fmt(v.required_gain_margin_db)})"),
            ("smallest disk margin", fmt(v.min_disk_margin)),
            ("improved / safe (result.json)", f"{fmt(v.improved)} / {fmt(v.safe)}"),
            ("largest safe payload, current / proposed [kg]",
             f"{_kg(v.safe_payload_before_kg)} / {_kg(v.safe_payload_after_kg)}"
             + (f" at {v.safe_payload_offset_m} m" if v.safe_payload_offset_m else ""))]


def _kg(value) -> str:
    return "none (unsafe without payload)" if value is None else fmt(value)


def render_run_report(run, tables: list, figures: list) -> str:
    """``report.html`` of a run (RunData), its tables and figures: self-contained (figures as
    data URIs, inline CSS)."""
    name = run.dir.name
    return render("run_report.html", title=f"quadtune report: {name}",
                  heading=f"quadtune report: {name}", run_dir=str(run.dir),
                  version=str(run.manifest.get("quadtune", "?")), v=run.verdict,
                  key_numbers=_key_numbers(run.verdict), sections=SECTIONS, figures=figures,
                  tables=tables, section_of=figure_section, notes=run.notes,
                  has_bode=any(f.key.startswith("bode_") for f in figures),
                  has_thrusts=any(f.key == "thrusts" for f in figures))
