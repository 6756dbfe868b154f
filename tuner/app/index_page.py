"""The batch's ``index.html``: one row per group with a link to its report, then the failures.

The page is rendered here with f-strings until the report room offers a template for it (the
issue's Jinja2 base layout); :class:`IndexRow` is what each row shows, already worked out.
"""

from __future__ import annotations

import html
from dataclasses import dataclass

from quadtune import __version__

from quadtune.app.outcome import join_notes, yes_no

__all__ = ["IndexRow", "index_rows", "index_html"]


@dataclass(frozen=True, kw_only=True)
class IndexRow:
    """One group's row of the index page (plain text; escaped when rendered).

    Attributes
    ----------
    name, status : str
    href : str or None
        Link of the group's name: its report, its rate-fit plot, or its folder.
    n_recordings : int
    before, after, ratio : float or None
        The objective of the current and the proposed gains, and their ratio.
    safe, improved : str
        ``"yes"``, ``"no"`` or ``"-"``.
    note : str
    """

    name: str
    status: str
    href: str | None
    n_recordings: int
    before: float | None
    after: float | None
    ratio: float | None
    safe: str
    improved: str
    note: str


def index_rows(summary) -> list[IndexRow]:
    """The rows of ``summary``'s (a :class:`~quadtune.app.summary.BatchSummary`) index page."""
    out = []
    for g, r in zip(summary.groups, summary.rows()):
        href = None
        if r.report:
            href = r.report
        elif r.run_dir and g.status == "identified":
            href = f"{r.run_dir}/rate_fit.png"
        elif r.run_dir:
            href = f"{r.run_dir}/"
        note = g.tune_status or g.reason or ""
        if g.skipped:
            note = join_notes("kept from an earlier run (inputs and spec unchanged)", note)
        if g.dropped:
            note = join_notes(note, f"{len(g.dropped)} recording(s) left out, see below")
        out.append(IndexRow(name=g.name, status=g.status, href=href,
                            n_recordings=len(g.recordings), before=g.objective_before,
                            after=g.objective_after, ratio=r.ratio, safe=yes_no(g.safe),
                            improved=yes_no(g.improved), note=note))
    return out


def index_html(summary) -> str:
    """The page of ``summary`` (a :class:`~quadtune.app.summary.BatchSummary`)."""
    e = html.escape
    rows = []
    for r in index_rows(summary):
        link = e(r.name) if r.href is None else f'<a href="{e(r.href)}">{e(r.name)}</a>'
        obj = "-"
        if r.before is not None and r.after is not None:
            obj = f"{r.before:.4g} &rarr; {r.after:.4g}"
            if r.ratio is not None:
                obj += f" ({r.ratio:.2f}&times;)"
        rows.append(f'<tr class="{e(r.status)}"><td>{link}</td><td>{e(r.status)}</td>'
                    f'<td>{r.n_recordings}</td><td class="num">{obj}</td>'
                    f'<td>{r.safe}</td>'
                    f'<td>{r.improved}</td><td>{e(r.note)}</td></tr>')
    fails = "".join(f"<tr><td>{e(f.group)}</td><td>{e(f.recording or '(group)')}</td>"
                    f"<td>{e(f.reason)}</td></tr>" for f in summary.failures)
    ignored = "".join(f"<li>{e(i.path)}: {e(i.reason)}</li>" for i in summary.ignored)
    return f"""<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8"><title>quadtune batch: {e(str(summary.in_dir))}</title>
<style>
body {{ font-family: sans-serif; margin: 2em; }}
table {{ border-collapse: collapse; }} td, th {{ border: 1px solid #ccc; padding: 4px 8px; }}
th {{ background: #eee; text-align: left; }} tr.failed td {{ background: #fdd; }}
td.num {{ white-space: nowrap; }}
tr.identified td {{ background: #ffd; }}
</style></head><body>
<h1>quadtune batch</h1>
<p>Input <code>{e(str(summary.in_dir))}</code>, {len(summary.groups)} group(s), {summary.n_skipped} kept
from an earlier run, {len(summary.failures)} failure(s), {summary.wall_time_s:.1f} s
({e(summary.workers)}), quadtune {e(__version__)}.</p>
<table><tr><th>group</th><th>status</th><th>recordings</th><th>objective before &rarr; after</th>
<th>safe</th><th>improved</th><th>note</th></tr>
{chr(10).join(rows)}
</table>
<h2>Failures</h2>
{"<table><tr><th>group</th><th>recording</th><th>reason</th></tr>" + fails + "</table>"
 if fails else "<p>None.</p>"}
{"<h2>Not recordings</h2><ul>" + ignored + "</ul>" if ignored else ""}
</body></html>
"""
