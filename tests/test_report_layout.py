"""The report's seams: it imports no model build, its templates escape, the batch index page."""

import ast
from pathlib import Path

from quadtune.report.index import IndexFailure, IndexRow, render_index, write_index

ROOT = Path(__file__).resolve().parents[1]
FORBIDDEN = ("quadtune.tuning", "quadtune.identify", "quadtune.stand", "quadtune.model.closed_loop",
             "quadtune.app")


def test_report_imports_no_model_build():
    """tuner/report/ renders stored data: no tuning, identification, stand or closed-loop model."""
    bad = []
    for path in (ROOT / "tuner" / "report").rglob("*.py"):
        for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
            names = ([a.name for a in node.names] if isinstance(node, ast.Import)
                     else [node.module or ""] if isinstance(node, ast.ImportFrom) else [])
            if isinstance(node, ast.ImportFrom) and node.module == "quadtune.model":
                names += [f"quadtune.model.{a.name}" for a in node.names]
            bad += [f"{path.name}:{node.lineno} {n}" for n in names
                    if any(n == f or n.startswith(f + ".") for f in FORBIDDEN)]
    assert not bad, bad


def test_index_page_escapes_and_links(tmp_path):
    rows = [IndexRow(name="<quad>", status="tuned", link="quad/report/report.html", n_recordings=2,
                     objective_before=1.0, objective_after=0.5, ratio=0.5, safe=True, improved=True,
                     note="a & b"),
            IndexRow(name="log", status="failed", note="no gains")]
    page = render_index(in_dir=tmp_path, rows=rows,
                        failures=[IndexFailure(group="log", recording=None, reason="no gains")],
                        n_skipped=0, wall_time_s=1.25, workers="1 process", version="0.1")
    assert "&lt;quad&gt;" in page and "<quad>" not in page and "a &amp; b" in page
    assert '<a href="quad/report/report.html">' in page
    assert "1 &rarr; 0.5 (0.50&times;)" in page and "(group)" in page and "1.2 s" in page
    assert '<tr class="failed">' in page and "http" not in page
    path = write_index(tmp_path / "index.html", in_dir=tmp_path, rows=rows)
    assert path.read_text().startswith("<!DOCTYPE html>")
