"""The report of a run folder: files, figures and tables, the verdict, bad input, and the HTML
rendered by a real browser (headless Chromium)."""

import base64
import dataclasses
import hashlib
import json
import math
import re
import shutil
import subprocess
from pathlib import Path

import pytest

from quadtune.model import AXES, InputError, Payload
from quadtune.app.pipeline import tune_recordings
from quadtune.report.report import REPORT_DIR, write_report
from quadtune.tuning.tune import TuneSpec

from conftest import PAPER_RECORDINGS, ROOT

CHROMIUM = Path("/usr/bin/chromium")
FIGURES = ("steps", "differences", "thrusts", "bode_nominal", "bode_payload_100_g", "fit")
DATA_URI = re.compile(r'src="data:image/png;base64,([A-Za-z0-9+/=]+)"')


def _snapshot(folder: Path) -> dict:
    """sha256 and mtime of every file outside report/."""
    return {str(p.relative_to(folder)): (hashlib.sha256(p.read_bytes()).hexdigest(), p.stat().st_mtime_ns)
            for p in sorted(folder.rglob("*"))
            if p.is_file() and REPORT_DIR not in p.relative_to(folder).parts}


def _copy_run(src: Path, dst: Path) -> Path:
    shutil.copytree(src, dst, ignore=shutil.ignore_patterns(REPORT_DIR))
    return dst


@pytest.fixture(scope="module")
def run(paper_run):
    """The acceptance case without the DE baseline and the screened start, tuned from
    ``paper_run``'s fit of the same recordings (conftest)."""
    spec = dataclasses.replace(TuneSpec(), de_baseline=False, multistart=0)
    return tune_recordings(list(PAPER_RECORDINGS), payload=Payload(0.1, (0.0, 0.0, 0.05)),
                           spec=spec, fit_result=paper_run.fit)


@pytest.fixture(scope="module")
def run_dir(run, tmp_path_factory):
    out = tmp_path_factory.mktemp("run")
    run.save(out)
    return out


@pytest.fixture(scope="module")
def report(run_dir):
    before = _snapshot(run_dir)
    paths = write_report(run_dir)
    return {"paths": paths, "untouched": before == _snapshot(run_dir),
            "result": json.loads((run_dir / "result.json").read_text()),
            "gains": json.loads((run_dir / "gains.json").read_text()),
            "html": paths["html"].read_text(encoding="utf-8"),
            "json": json.loads(paths["json"].read_text())}


@pytest.mark.slow
def test_every_file_written_into_report_only(report, run_dir):
    paths = report["paths"]
    out = run_dir / REPORT_DIR
    for key in ("html", "md", "json", "pdf"):
        assert paths[key].parent == out and paths[key].stat().st_size > 0
    assert {k[4:] for k in paths if k.startswith("fig_")} == set(FIGURES)
    md = paths["md"].read_text(encoding="utf-8")
    for name in FIGURES:
        png = out / f"{name}.png"
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        assert f"]({name}.png)" in md  # relative link beside report.md
    assert report["untouched"], "write_report changed files outside report/"
    assert not list(out.glob(".*")), "temporary files left behind"


@pytest.mark.slow
def test_html_is_self_contained(report, run_dir):
    html = report["html"]
    images = DATA_URI.findall(html)
    assert len(images) == len(FIGURES) == html.count("<img ")
    embedded = sorted(base64.b64decode(b64) for b64 in images)  # the PNGs written beside
    assert embedded == sorted((run_dir / REPORT_DIR / f"{n}.png").read_bytes() for n in FIGURES)
    text = DATA_URI.sub('src=""', html)  # base64 may spell anything
    assert "http" not in text.lower()
    for ref in re.findall(r'(?:src|href)\s*=\s*"([^"]*)"', text):   # anchors, or files of the run
        assert ref == "" or ref.startswith("#") or (
            (run_dir / REPORT_DIR / ref).resolve().is_relative_to(run_dir.resolve())
            and (run_dir / REPORT_DIR / ref).is_file()), ref
    assert "<link" not in text and "@import" not in text and "url(" not in text
    assert "<style>" in text


@pytest.mark.slow
def test_html_has_every_table_and_its_values(report):
    html, res, gains, rep = report["html"], report["result"], report["gains"], report["json"]
    for table in rep["tables"].values():
        assert f">{table['title']}</h3>" in html
    for heading in ("Gains in physical units", "px4@1.16 parameters", "betaflight@4.5 parameters",
                    "ardupilot@4.5 parameters", "Step responses and margins: nominal",
                    "Step responses and margins: payload +100 g", "Constraints per scenario",
                    "Baselines", "Fitted parameters with 95 % intervals", "Fit warnings",
                    "Provenance", "Tuning specification used"):
        assert heading in html
    rows = re.findall(r"<tr>(.*?)</tr>", html)
    after = gains["after"]["roll"]["rate_p"]
    row = next(r for r in rows if r.startswith("<td>roll</td><td>rate_p</td>"))
    assert f">{after:.4g}<" in row and f">{gains['before']['roll']['rate_p']:.4g}<" in row
    nominal = res["scenarios"][0]["after"]["axes"]
    for key in ("phase_margin_deg", "gain_margin_db", "itae", "overshoot_pct"):
        assert f">{nominal['roll'][key]:.4g}<" in html
    assert f">{res['objective']['after']:.4g}<" in html
    # which IPOPT starts ran, and why the others did not, as the run stored it
    prov = rep["tables"]["provenance"]["rows"]
    assert ["IPOPT start rule", res["solver"]["start_rule"]] in prov
    folder = report["paths"]["html"].parents[1]   # each FC file under the name it was written as
    px4 = next(folder.glob("px4*.params")).read_text()
    value = re.search(r"MC_ROLLRATE_P\t(\S+)", px4).group(1)
    assert "<td>MC_ROLLRATE_P</td>" in html and f">{float(value):.4g}<" in html
    bf = next(folder.glob("betaflight_cli*.txt")).read_text()
    p_roll = re.search(r"set p_roll = (\d+)", bf).group(1)
    assert '<td>p_roll</td><td class="num">' in html and f">{p_roll}<" in html
    fit = json.loads((report["paths"]["html"].parents[1] / "fit" / "fit.json").read_text())
    assert f">{fit['parameters']['ixx']['value']:.4g}<" in html
    assert f">{fit['parameters']['ixx']['ci95'][0]:.4g}<" in html
    assert "not run (spec de_baseline = false)" in html  # the DE baseline was switched off
    run = json.loads((report["paths"]["html"].parents[1] / "run.json").read_text())
    assert run["vehicle_sha256"] in html and run["recordings"][0]["sha256"] in html


@pytest.mark.slow
def test_every_fc_file_of_the_run_follows_its_verdict(run_dir):
    """Issue 25: only the file the FLASH verdict names may be loaded; the others are DO NOT
    FLASH (commented out, no save), and firmware.json hashes each as written."""
    from conftest import assert_fc_files_follow_the_verdict

    files = assert_fc_files_follow_the_verdict(run_dir)
    firmware = json.loads((run_dir / "firmware.json").read_text())["formats"]
    assert {i["file"] for i in firmware.values()} <= {p.name for p in files}
    for info in firmware.values():
        assert info["sha256"] == hashlib.sha256((run_dir / info["file"]).read_bytes()).hexdigest()
        assert info["written_flashable"] == ("DO_NOT_FLASH" not in info["file"])


@pytest.mark.slow
def test_verdict_and_constraints_match_result(report):
    res, v = report["result"], report["json"]["verdict"]
    assert v["decision"] == ("flash" if res["safe"] and res["improved"] else "do not flash")
    assert v["status"] == res["status"] and v["objective_ratio"] == pytest.approx(res["objective"]["ratio"])
    cls = "flash" if v["flash"] else "noflash"
    assert f'class="verdict {cls}"' in report["html"]
    assert f"Verdict: {v['decision'].upper()}" in report["html"]
    assert report["html"].index("Verdict:") < report["html"].index(">Gains in physical units<")
    pm = min(s["after"]["axes"][a]["phase_margin_deg"] for s in res["scenarios"] for a in AXES)
    assert v["min_phase_margin_deg"] == pytest.approx(pm)
    rows = report["json"]["tables"]["constraints"]["rows"]
    expected = [(s["name"], k, s["before"]["checks"][k], ok) for s in res["scenarios"]
                for k, ok in s["after"]["checks"].items()]
    assert [(r[0], r[1], r[4], r[6]) for r in rows] == expected
    # the marks in the HTML: one OK or FAILS cell per check, before and after
    n_fail = sum(not r[4] for r in rows) + sum(not r[6] for r in rows)
    assert report["html"].count('<td class="fail">FAILS</td>') == n_fail


@pytest.mark.slow
def test_figures_and_verdict_are_the_stored_data(report, run_dir):
    """The report renders what the run wrote: the Bode curves are bode.csv, the thrusts are
    steps.csv, the margin markers result.json's, the verdict verdict.json's."""
    import numpy as np
    import pandas as pd

    from quadtune.report.data import load_run
    from quadtune.report.figures import bode_figure, thrust_figure

    stored = json.loads((run_dir / "verdict.json").read_text())
    assert report["json"]["verdict"] == stored["verdict"]
    assert report["json"]["checks"] == stored["checks"]
    run = load_run(run_dir)
    bode = pd.read_csv(run_dir / "bode.csv")
    res = report["result"]
    for sc in res["scenarios"]:
        fig = bode_figure(run, sc["name"]).mpl
        for j, axis in enumerate(AXES):
            mag_axes = fig.axes[j]  # first row: |L| [dB] per axis
            curves = {ln.get_label().split(":")[0]: ln for ln in mag_axes.get_lines()}
            for when in ("before", "after"):
                line = curves[when]
                s = bode[(bode.scenario == sc["name"]) & (bode.axis == axis) & (bode["when"] == when)]
                lv = s["re"].to_numpy() + 1j * s["im"].to_numpy()
                assert np.allclose(line.get_xdata(), s["omega_rad_s"] / (2 * math.pi))
                assert np.allclose(line.get_ydata(), 20 * np.log10(np.abs(lv)))
                m = sc[when]["axes"][axis]
                assert f"PM {m['phase_margin_deg']:.3g} deg" in line.get_label()
    steps = pd.read_csv(run_dir / "steps.csv")
    fig = thrust_figure(run).mpl
    first = steps[(steps.scenario == res["scenarios"][0]["name"]) & (steps.axis == "roll")]
    for m, line in enumerate(fig.axes[0].get_lines()[:4], start=1):
        assert np.allclose(line.get_ydata(), first[f"thrust_before_{m}"])


@pytest.mark.slow
def test_report_renders_without_the_vehicle_file(run_dir, tmp_path):
    """`quadtune report RUN` needs the run folder only: the vehicle file deleted first, every
    figure is still there."""
    from quadtune.app.cli import main

    d = _copy_run(run_dir, tmp_path / "run")
    manifest = json.loads((d / "run.json").read_text())
    vehicle = tmp_path / "vehicle.toml"
    shutil.copy(manifest["vehicle_file"], vehicle)
    manifest["vehicle_file"] = str(vehicle)
    (d / "run.json").write_text(json.dumps(manifest))
    vehicle.unlink()
    (d / "fit" / "fitted_vehicle.toml").unlink()
    assert main(["report", str(d), "--no-pdf"]) == 0
    html = (d / REPORT_DIR / "report.html").read_text(encoding="utf-8")
    assert len(DATA_URI.findall(html)) == len(FIGURES)
    for name in FIGURES:
        assert f'id="f-{name}"' in html and (d / REPORT_DIR / f"{name}.png").is_file()
    assert "missing (not needed by the report)" in html


@pytest.mark.slow
def test_pdf_has_text_and_figure_pages(report):
    data = report["paths"]["pdf"].read_bytes()
    assert data.startswith(b"%PDF")
    pages = len(re.findall(rb"/Type\s*/Page(?![a-zA-Z])", data))
    assert pages >= 2 + len(FIGURES)  # verdict and tables on >= 2 pages, one page per figure


@pytest.mark.slow
def test_do_not_flash_when_a_constraint_fails(run):
    """A result with a failing check (unsafe) gives 'do not flash' with the reason."""
    from quadtune.app.verdict import constraint_checks, verdict

    first, second = run.tune.results
    failing = dataclasses.replace(second.after, checks={**second.after.checks,
                                                        "phase_margin": False})
    res = dataclasses.replace(run.tune, safe=False,
                              results=[first, dataclasses.replace(second, after=failing)])
    checks = constraint_checks(res)
    v = verdict(res, checks, {}, run.quality, fit=run.fit)
    assert v.decision == "do not flash" and not v.flash
    assert any("phase margin FAILS in scenario 'payload +100 g'" in r for r in v.reasons)
    assert "the tuner reports the proposal unsafe (safe = false)" in v.reasons


@pytest.mark.slow
def test_step_tables_are_those_of_the_written_steps(run_dir):
    """step_metrics.json is computed from the responses in memory; from steps.csv (6 digits)
    the same tables come out to 1e-5."""
    import pandas as pd

    from quadtune.tuning.paper_tables import step_table_row

    doc = json.loads((run_dir / "step_metrics.json").read_text())
    steps = pd.read_csv(run_dir / "steps.csv")
    n = 0
    for (name, axis), s in steps.groupby(["scenario", "axis"], sort=False):
        for when in ("before", "after"):
            row = step_table_row(s["t"].to_numpy(), s["desired"].to_numpy(), s[when].to_numpy())
            stored = doc["scenarios"][name][axis][when]
            for key, value in row.to_dict().items():
                if value is None:
                    assert stored[key] is None
                else:
                    assert stored[key] == pytest.approx(value, rel=1e-5, abs=1e-5), (name, key)
            n += 1
    assert n == 2 * 3 * 2


@pytest.mark.slow
def test_a_file_changed_since_the_run_voids_the_verdict(run_dir, tmp_path):
    d = _copy_run(run_dir, tmp_path / "run")
    res = json.loads((d / "result.json").read_text())
    res["safe"] = False
    (d / "result.json").write_text(json.dumps(res))
    paths = write_report(d, pdf=False)
    assert "pdf" not in paths and not (d / REPORT_DIR / "report.pdf").exists()
    v = json.loads(paths["json"].read_text())["verdict"]
    assert v["decision"] == "do not flash" and not v["flash"]
    assert any(r.startswith("result.json changed since the run") for r in v["reasons"])
    html = paths["html"].read_text(encoding="utf-8")
    assert 'class="verdict noflash"' in html and "Verdict: DO NOT FLASH" in html


@pytest.mark.slow
def test_do_not_flash_fc_files_that_do_not_hold_the_proposal(run_dir, tmp_path):
    d = _copy_run(run_dir, tmp_path / "run")
    px4 = next(d.glob("px4*.params"))              # FLASH or DO NOT FLASH, as the verdict says
    px4.write_text(re.sub(r"(MC_ROLLRATE_P\t)\S+", r"\g<1>0.9", px4.read_text()))
    paths = write_report(d, pdf=False)
    v = json.loads(paths["json"].read_text())["verdict"]
    assert v["decision"] == "do not flash"
    assert any(r.startswith(f"{px4.name} does not hold the proposal") and "MC_ROLLRATE_P" in r
               for r in v["reasons"])


@pytest.mark.slow
@pytest.mark.parametrize("schema", [None, "quadtune-run/1"])
def test_older_run_folder_is_named_with_its_schema(run_dir, tmp_path, schema):
    d = _copy_run(run_dir, tmp_path / "run")
    manifest = json.loads((d / "run.json").read_text())
    manifest.pop("schema")
    if schema:
        manifest["schema"] = schema
    (d / "run.json").write_text(json.dumps(manifest))
    with pytest.raises(InputError) as err:
        write_report(d, pdf=False)
    text = str(err.value)
    assert "run.json" in text and repr(schema) in text and "quadtune-run/2" in text
    (d / "run.json").unlink()
    with pytest.raises(InputError, match="missing run.json"):
        write_report(d, pdf=False)


@pytest.mark.slow
@pytest.mark.parametrize("missing", ["result.json", "gains.json"])
def test_missing_required_file_names_folder_and_file(run_dir, tmp_path, missing):
    d = tmp_path / "partial"
    d.mkdir()
    other = "gains.json" if missing == "result.json" else "result.json"
    shutil.copy(run_dir / other, d / other)
    with pytest.raises(InputError) as err:
        write_report(d)
    assert str(d) in str(err.value) and missing in str(err.value)
    assert not (d / REPORT_DIR).exists()


def test_bad_calls(tmp_path):
    with pytest.raises(InputError, match="no such folder"):
        write_report(tmp_path / "nothing")
    with pytest.raises(TypeError):
        write_report(tmp_path, True)  # pdf is keyword-only
    (tmp_path / "result.json").write_text("{not json")
    (tmp_path / "gains.json").write_text("{}")
    with pytest.raises(InputError, match="not valid JSON"):
        write_report(tmp_path)


@pytest.mark.slow
@pytest.mark.skipif(not CHROMIUM.exists(), reason="needs /usr/bin/chromium (Debian package chromium)")
def test_chromium_loads_every_image(report, tmp_path):
    html = report["paths"]["html"]
    cmd = [str(CHROMIUM), "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic",
           "--no-first-run", "--disable-background-networking", "--disable-component-update",
           "--disable-sync", f"--user-data-dir={tmp_path / 'profile'}", "--virtual-time-budget=5000",
           "--dump-dom", html.as_uri()]
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    body = re.search(r"<body[^>]*>", out.stdout)
    assert body, f"no DOM from chromium: {out.stderr[-2000:]}"
    loaded = re.search(r'data-images-loaded="(\d+)"', body.group(0))
    total = re.search(r'data-images-total="(\d+)"', body.group(0))
    assert loaded and total, body.group(0)
    assert int(loaded.group(1)) == int(total.group(1)) == len(FIGURES)


def test_identification_report(tmp_path):
    """A flight log that can only be identified still gets a self-contained report."""
    import json as _json

    from quadtune.report.report import write_identification_report

    folder = tmp_path / "bf"
    folder.mkdir()
    (folder / "rate_fit.json").write_text(_json.dumps({"axes": {"roll": {
        "parameters": {"b": {"value": 16430.8}, "tau": {"value": 0.0149}, "d": {"value": 0.0082}},
        "fit_percent": 58.6, "zero_order_percent": 65.0, "warnings": ["does not beat zero-order"]}}}))
    paths = write_identification_report(folder, title="bf", reason="no physical gains")
    page = paths["html"].read_text()
    assert "Not tuned" in page and "no physical gains" in page
    assert "1.643e+04" in page or "16430" in page
    assert "does not beat zero-order" in page and "http" not in page
    with pytest.raises(InputError, match="rate_fit.json"):
        write_identification_report(tmp_path)


def test_failure_report_explains_and_shows_the_recording(tmp_path):
    from quadtune.report.report import write_failure_report

    real = ROOT / "datasets" / "real" / "px4_sample_hand_roll" / "px4_sample_hand_roll.csv"
    if not real.exists():
        pytest.skip("no datasets/real")
    paths = write_failure_report(tmp_path, [real, tmp_path / "gone.csv"], "no physical gains",
                                 title="px4")
    page = paths["html"].read_text()
    assert "was not tuned" in page and "no physical gains" in page
    assert page.count("data:image/png;base64,") == 1 and "83.3 Hz" in page
    assert "gone.csv" in page and "does not load" in page
