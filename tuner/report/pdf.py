"""``report.pdf``: the verdict and the tables on A4 text pages, then one page per figure."""

from __future__ import annotations

import io
import textwrap
from pathlib import Path

from quadtune.data.atomic import atomic_path

from quadtune.report.defaults import PDF_CHARS_PER_LINE, PDF_LINES_PER_PAGE, PDF_PAGE_IN
from quadtune.report.tables import Table
from quadtune.report.values import fmt

__all__ = ["write_pdf", "text_table"]


def text_table(t: Table) -> list:
    """(text, style, scale) lines of a table in fixed-width columns; a wide table gets a
    smaller font (down to 70 %), and only beyond that are its lines wrapped."""
    rows = [t.columns] + t.text_rows()
    last = len(t.columns) - 1  # the last column is not cut (hashes, paths), only wrapped
    width = [max(len(r[j]) for r in rows) if j == last else min(max(len(r[j]) for r in rows), 48)
             for j in range(len(t.columns))]
    texts = []
    for k, r in enumerate(rows):
        cells = [c if len(c) <= width[j] else c[:width[j] - 1] + "~" for j, c in enumerate(r)]
        texts.append("  ".join(c.rjust(width[j]) if t.kinds[j] == "num" and k else c.ljust(width[j])
                               for j, c in enumerate(cells)).rstrip())
    longest = max(len(x) for x in texts)
    scale = min(1.0, max(0.7, PDF_CHARS_PER_LINE / longest))
    per_line = int(PDF_CHARS_PER_LINE / scale)
    lines = [(t.title, "h2", 1.0)]
    for k, line in enumerate(texts):
        for chunk in textwrap.wrap(line, per_line, drop_whitespace=False) or [""]:
            bad = "FAILS" in chunk or "UNSAFE" in chunk
            lines.append((chunk, "th" if k == 0 else ("fail" if bad else "td"), scale))
    if t.note:
        lines += [(s, "note", 1.0) for s in textwrap.wrap(t.note, PDF_CHARS_PER_LINE)]
    if t.links:
        lines.append(("files: " + ", ".join(path for _, path in t.links), "note", 1.0))
    lines.append(("", "td", 1.0))
    return lines


def _text_pages(pdf, lines: list, first=None, first_offset: float = 0) -> None:
    """Lay out (text, style, scale) lines on A4 pages; the first page may be given, begun."""
    from matplotlib.figure import Figure

    styles = {"h2": dict(size=9.5, weight="bold", family="sans-serif"),
              "th": dict(size=6.6, weight="bold", family="monospace"),
              "td": dict(size=6.6, family="monospace"),
              "fail": dict(size=6.6, family="monospace", color="#b3261e", weight="bold"),
              "note": dict(size=6.6, family="sans-serif", style="italic", color="#444444")}
    fig, pos = (first, first_offset) if first is not None else (Figure(figsize=PDF_PAGE_IN), 0)
    for text, style, scale in lines:
        if pos >= PDF_LINES_PER_PAGE:
            pdf.savefig(fig)
            fig, pos = Figure(figsize=PDF_PAGE_IN), 0
        kw = dict(styles[style], size=styles[style]["size"] * scale)
        fig.text(0.06, 0.965 - pos * (0.93 / PDF_LINES_PER_PAGE), text, va="top", **kw)
        pos += 1.6 if style == "h2" else max(scale, 0.85)
    pdf.savefig(fig)


def write_pdf(path: Path, run, tables: list, figures: list) -> Path:
    """Write ``report.pdf`` of a run (RunData) atomically; returns ``path``."""
    import matplotlib.image as mpimg
    from matplotlib.backends.backend_pdf import PdfPages
    from matplotlib.figure import Figure
    from matplotlib.patches import FancyBboxPatch

    v = run.verdict
    meta = {"Title": f"quadtune report: {run.dir.name}", "Creator": "quadtune",
            "CreationDate": None}
    with atomic_path(path) as tmp, PdfPages(tmp, metadata=meta) as pdf:
        # page 1: verdict box, then the key tables
        head = Figure(figsize=PDF_PAGE_IN)
        color = "#1b7f3a" if v.flash else "#b3261e"
        head.text(0.06, 0.965, f"quadtune report: {run.dir.name}", va="top", size=14, weight="bold")
        body = [v.headline] + [f"- {r}" for r in v.reasons] + [f"Tuner status: {v.status}"]
        wrapped = [s for b in body for s in textwrap.wrap(b, 100)]
        box_h = 0.045 + 0.016 * len(wrapped)
        head.patches.append(FancyBboxPatch((0.05, 0.93 - box_h), 0.9, box_h, transform=head.transFigure,
                                           boxstyle="round,pad=0.005", fc="#f6f6f6", ec=color, lw=2.5))
        head.text(0.07, 0.925, f"Verdict: {v.decision.upper()}", va="top", size=15, weight="bold",
                  color=color)
        for k, s in enumerate(wrapped):
            head.text(0.07, 0.895 - 0.016 * k, s, va="top", size=8)
        lines = [("Key numbers", "h2", 1.0)]
        lines += [(s, "td", 1.0) for s in (
            f"{v.objective_aggregate} objective ({v.objective_measure}): "
            f"{fmt(v.objective_before)} -> {fmt(v.objective_after)} "
            f"(ratio {fmt(v.objective_ratio)})",
            f"every constraint holds in every scenario: {'yes' if v.all_constraints_hold else 'no'}",
            f"smallest phase margin {fmt(v.min_phase_margin_deg)} deg (required "
            f"{fmt(v.required_phase_margin_deg)}), gain margin {fmt(v.min_gain_margin_db)} dB "
            f"(required {fmt(v.required_gain_margin_db)}), "
            f"disk margin {fmt(v.min_disk_margin)}")]
        if v.caveats:
            lines.append(("Caveats", "h2", 1.0))
            lines += [(s, "note", 1.0) for c in v.caveats
                      for s in textwrap.wrap("- " + c, PDF_CHARS_PER_LINE)]
        lines.append(("", "td", 1.0))
        for t in tables:
            lines += text_table(t)
        if run.notes:
            lines.append(("Notes", "h2", 1.0))
            lines += [(s, "note", 1.0) for n in run.notes
                      for s in textwrap.wrap("- " + n, PDF_CHARS_PER_LINE)]
        _text_pages(pdf, lines, first=head,
                    first_offset=(0.05 + box_h) / (0.93 / PDF_LINES_PER_PAGE) + 1)
        for fig in figures:
            f = fig.mpl
            if f is None:
                img = mpimg.imread(io.BytesIO(fig.png), format="png")
                hgt = min(PDF_PAGE_IN[0] * img.shape[0] / img.shape[1], 10.5)
                f = Figure(figsize=(PDF_PAGE_IN[0], hgt + 0.6))
                a = f.add_axes((0.02, 0.02, 0.96, hgt / (hgt + 0.6)))
                a.imshow(img)
                a.set_axis_off()
                f.text(0.5, 0.985, fig.title, ha="center", va="top", size=11, weight="bold")
            pdf.savefig(f)
    return path
