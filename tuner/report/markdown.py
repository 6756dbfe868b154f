"""``report.md``: the report's text and tables, figures as links to the PNGs beside it."""

from __future__ import annotations

from quadtune.report.figures import figure_section
from quadtune.report.html import SECTIONS
from quadtune.report.tables import MARKS, Table
from quadtune.report.values import fmt

__all__ = ["render_markdown", "markdown_table"]


def _cell(s: str) -> str:
    return s.replace("|", "\\|").replace("\n", " ")


def markdown_table(t: Table) -> str:
    """A table in GitHub Markdown; failing marks in bold."""
    lines = [f"### {t.title}", "", "| " + " | ".join(map(_cell, t.columns)) + " |",
             "|" + "|".join("---:" if k == "num" else "---" for k in t.kinds) + "|"]
    for raw, row in zip(t.rows, t.text_rows()):
        cells = [f"**{s}**" if t.kinds[j] in MARKS and raw[j] is False else s
                 for j, s in enumerate(row)]
        lines.append("| " + " | ".join(map(_cell, cells)) + " |")
    if t.note:
        lines += ["", f"_{t.note}_"]
    if t.links:
        lines += ["", "Files: " + ", ".join(f"[{label}](../{path})" for label, path in t.links)]
    return "\n".join(lines) + "\n"


def render_markdown(run, tables: list, figures: list) -> str:
    """``report.md`` of a run (RunData)."""
    v = run.verdict
    out = [f"# quadtune report: {run.dir.name}", "",
           f"Run folder `{run.dir}`; quadtune {run.manifest.get('quadtune', '?')}.", "",
           f"> **Verdict: {v.decision.upper()}.** {v.headline}", ">"]
    for r in v.reasons:
        out.append(f"> - {r}")
    out += [">"] if v.reasons else []
    out += [f"> Tuner status: `{v.status}`", ">",
            f"> {v.objective_aggregate or ''} objective ({v.objective_measure or ''}): "
            f"{fmt(v.objective_before)} -> {fmt(v.objective_after)} "
            f"(ratio {fmt(v.objective_ratio)}); every constraint holds: "
            f"{'yes' if v.all_constraints_hold else 'no'}; smallest margins "
            f"{fmt(v.min_phase_margin_deg)} deg / {fmt(v.min_gain_margin_db)} dB "
            f"(required {fmt(v.required_phase_margin_deg)} deg / "
            f"{fmt(v.required_gain_margin_db)} dB); disk margin {fmt(v.min_disk_margin)}.", ""]
    if v.caveats:
        out += ["Caveats:", ""] + [f"- {c}" for c in v.caveats] + [""]
    for key, title in SECTIONS:
        out += [f"## {title}", ""]
        for fig in figures:
            if figure_section(fig) == key:
                out += [f"![{fig.title}]({fig.file})", "", f"_{fig.caption}_", ""]
        for t in tables:
            if t.section == key:
                out += [markdown_table(t)]
        if key == "notes":
            out += [f"- {n}" for n in run.notes] or ["none"]
            out.append("")
    return "\n".join(out)
