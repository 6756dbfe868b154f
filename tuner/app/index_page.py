"""The batch's ``index.html``: one row per group with a link to its report, then the failures.

This module works out what each row shows (:func:`index_rows`); the page itself is the report
room's template (:func:`quadtune.report.index.render_index`).
"""

from __future__ import annotations

from quadtune import __version__
from quadtune.report.index import IndexFailure, IndexIgnored, IndexPair, IndexRow, render_index

from quadtune.app.defaults import PAIR_DIR
from quadtune.app.outcome import join_notes

__all__ = ["index_rows", "index_html"]


def index_rows(summary) -> list[IndexRow]:
    """The rows of ``summary``'s (a :class:`~quadtune.app.summary.BatchSummary`) index page."""
    out = []
    for g, r in zip(summary.groups, summary.rows()):
        link = None
        if r.report:
            link = r.report
        elif r.run_dir and g.status == "identified":
            link = f"{r.run_dir}/rate_fit.png"
        elif r.run_dir:
            link = f"{r.run_dir}/"
        note = g.tune_status or g.reason or ""
        if g.skipped:
            note = join_notes("kept from an earlier run (inputs and spec unchanged)", note)
        if g.dropped:
            note = join_notes(note, f"{len(g.dropped)} recording(s) left out, see below")
        out.append(IndexRow(name=g.name, status=g.status, link=link,
                            n_recordings=len(g.recordings), objective_before=g.objective_before,
                            objective_after=g.objective_after, ratio=r.ratio, safe=g.safe,
                            improved=g.improved, note=note))
    return out


def index_html(summary) -> str:
    """The page of ``summary`` (a :class:`~quadtune.app.summary.BatchSummary`)."""
    return render_index(
        in_dir=summary.in_dir, rows=index_rows(summary),
        failures=[IndexFailure(group=f.group, recording=f.recording, reason=f.reason)
                  for f in summary.failures],
        ignored=[IndexIgnored(path=i.path, reason=i.reason) for i in summary.ignored],
        n_skipped=summary.n_skipped, wall_time_s=summary.wall_time_s, workers=summary.workers,
        version=__version__,
        pairs=[IndexPair(name=p.name, link=f"{PAIR_DIR}/{p.name}/pair.html", status=p.status,
                         agree=p.agree, reason=p.reason) for p in summary.pairs])
