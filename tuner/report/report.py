"""The report of a tuning run folder: a verdict, tables and figures for the lab engineer.

:func:`write_report` reads a run folder written by ``quadtune tune`` (:meth:`quadtune.app.pipeline.
RunResult.save`, schema :data:`quadtune.report.runfolder.SCHEMA`) and writes ``report/`` inside it:

``report.html``
    One self-contained file: figures as base64 PNG data URIs, inline CSS, no external resource.
``report.md``
    The same text and tables; figures as relative links to the PNG files beside it.
``report.json``
    The verdict and every table as data (numbers unformatted, SI units as in the headings).
``report.pdf``
    A multi-page PDF (matplotlib ``PdfPages``) with the verdict, the key tables and the figures.

The figures follow the paper's Figs 16-20: desired and modelled angle before and after, their
differences and the motor thrusts with their limits (``steps.csv``), the Bode plots of the loops
(``bode.csv``) with the margins of ``result.json``, and the fit of the model to the recordings
(``fit/fit.png``). The verdict is the run's (``verdict.json``). Nothing is simulated or
linearised again: the report needs no vehicle file and no model build.

Only the run folder is read, and only ``report/`` is written; the folder ``report/`` belongs to
the report (stale figures of an earlier report are removed).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

from quadtune.model import known_keywords

from quadtune.data.atomic import write_bytes, write_text

from quadtune.report.data import load_run
from quadtune.report.figures import build_figures
from quadtune.report.html import render_run_report
from quadtune.report.markdown import render_markdown
from quadtune.report.pages import write_failure_report, write_identification_report
from quadtune.report.pdf import write_pdf
from quadtune.report.runfolder import REPORT_DIR
from quadtune.report.tables import build_tables
from quadtune.data.jsonio import write_json

__all__ = ["write_report", "REPORT_DIR", "write_identification_report", "write_failure_report"]


@known_keywords
def write_report(run_dir, *, pdf: bool = True) -> dict[str, Path]:
    """Write the report of a tuning run folder into ``run_dir/report/``.

    Parameters
    ----------
    run_dir : str or os.PathLike
        A folder written by ``quadtune tune``: ``result.json``, ``gains.json``, ``run.json``,
        ``verdict.json`` and ``firmware.json``; ``steps.csv``, ``bode.csv``,
        ``step_metrics.json``, ``reference.png`` and ``fit/`` are used when present (a note says
        what is missing).
    pdf : bool
        Also write ``report.pdf`` (False removes a stale one).

    Returns
    -------
    dict of str -> pathlib.Path
        ``html``, ``md``, ``json``, ``pdf`` (when written) and ``fig_<name>`` for every figure
        PNG written beside ``report.md``.

    Raises
    ------
    model.InputError
        The folder or a required file is missing or unreadable, a required field in them is
        missing, or the folder is of another schema than this quadtune's (written by an older
        one: write the run again).

    Notes
    -----
    Every file is written atomically (temporary file, then rename); nothing outside
    ``run_dir/report/`` is changed.
    """
    run = load_run(run_dir)
    figures = build_figures(run)
    tables = build_tables(run)
    out = run.dir / REPORT_DIR
    out.mkdir(exist_ok=True)
    paths: dict[str, Path] = {}
    for fig in figures:
        paths[f"fig_{fig.key}"] = write_bytes(out / fig.file, fig.png)
    as_json = {"run_dir": str(run.dir), "schema": run.manifest.get("schema"),
               "status": run.result.get("status", ""), "verdict": run.verdict.to_dict(),
               "checks": [dataclasses.asdict(c) for c in run.checks],
               "fc_units": {k: dataclasses.asdict(v) for k, v in run.firmware.items()},
               "figures": [{"key": f.key, "file": f.file, "title": f.title, "caption": f.caption}
                           for f in figures],
               "notes": list(run.notes), "tables": {t.key: t.to_dict() for t in tables}}
    paths["json"] = write_json(out / "report.json", as_json)
    paths["md"] = write_text(out / "report.md", render_markdown(run, tables, figures))
    paths["html"] = write_text(out / "report.html", render_run_report(run, tables, figures))
    if pdf:
        paths["pdf"] = write_pdf(out / "report.pdf", run, tables, figures)
    else:
        (out / "report.pdf").unlink(missing_ok=True)
    keep = {p.name for p in paths.values()}
    for stale in out.glob("*.png"):  # figures of an earlier report (e.g. other scenarios)
        if stale.name not in keep:
            stale.unlink(missing_ok=True)
    return paths
