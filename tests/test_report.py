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

from conftest import ROOT

GEN = ROOT / "datasets" / "generated"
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
def run_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("run")
    spec = dataclasses.replace(TuneSpec(), de_baseline=False, multistart=0)
    run = tune_recordings([GEN / "paper_pitch_fig16.csv", GEN / "paper_ident_chirp.csv"],
                          payload=Payload(0.1, (0.0, 0.0, 0.05)), spec=spec)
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


def test_html_is_self_contained(report, run_dir):
    html = report["html"]
    images = DATA_URI.findall(html)
    assert len(images) == len(FIGURES) == html.count("<img ")
    embedded = sorted(base64.b64decode(b64) for b64 in images)  # the PNGs written beside
    assert embedded == sorted((run_dir / REPORT_DIR / f"{n}.png").read_bytes() for n in FIGURES)
    text = DATA_URI.sub('src=""', html)  # base64 may spell anything
    assert "http" not in text.lower()
    for ref in re.findall(r'(?:src|href)\s*=\s*"([^"]*)"', text):
        assert ref == "" or ref.startswith("#"), ref
    assert "<link" not in text and "@import" not in text and "url(" not in text
    assert "<style>" in text


def test_html_has_every_table_and_its_values(report):
    html, res, gains, rep = report["html"], report["result"], report["gains"], report["json"]
    for table in rep["tables"].values():
        assert f">{table['title']}</h3>" in html
    for heading in ("Gains in physical units", "PX4 parameters", "Betaflight parameters",
                    "ArduPilot parameters", "Step responses and margins: nominal",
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
    px4 = (report["paths"]["html"].parents[1] / "px4.params").read_text()
    value = re.search(r"MC_ROLLRATE_P\t(\S+)", px4).group(1)
    assert "<td>MC_ROLLRATE_P</td>" in html and f">{float(value):.4g}<" in html
    bf = (report["paths"]["html"].parents[1] / "betaflight_cli.txt").read_text()
    p_roll = re.search(r"set p_roll = (\d+)", bf).group(1)
    assert '<td>p_roll</td><td class="num">' in html and f">{p_roll}<" in html
    fit = json.loads((report["paths"]["html"].parents[1] / "fit" / "fit.json").read_text())
    assert f">{fit['parameters']['ixx']['value']:.4g}<" in html
    assert f">{fit['parameters']['ixx']['ci95'][0]:.4g}<" in html
    assert "not run (spec de_baseline = false)" in html  # the DE baseline was switched off
    run = json.loads((report["paths"]["html"].parents[1] / "run.json").read_text())
    assert run["vehicle_sha256"] in html and run["recordings"][0]["sha256"] in html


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


def test_recomputed_thrusts_and_margins_agree_with_the_run(report):
    """The report simulates and linearises again; it must reproduce steps.csv and result.json."""
    rec, res = report["json"]["recomputed"], report["result"]
    assert rec["available"] and rec["max_angle_diff_deg"] < 1e-3
    for sc in res["scenarios"]:
        mine = rec["scenarios"][sc["name"]]
        t_min, t_max = mine["thrust_limits_n"]
        for when in ("before", "after"):
            for axis in AXES:
                ref, got = sc[when]["axes"][axis], mine[when][axis]
                assert got["peak_thrust_n"] == pytest.approx(ref["peak_thrust_n"], abs=1e-6)
                assert got["min_thrust_n"] == pytest.approx(ref["min_thrust_n"], abs=1e-6)
                assert t_min <= got["min_thrust_n"] <= got["peak_thrust_n"] <= t_max
                assert got["phase_margin_deg"] == pytest.approx(ref["phase_margin_deg"], abs=0.05)
                assert got["crossover_hz"] == pytest.approx(ref["crossover_hz"], rel=1e-3)
                gm = ref["gain_margin_db"]
                if math.isfinite(gm):
                    assert got["gain_margin_db"] == pytest.approx(gm, abs=0.05)


def test_pdf_has_text_and_figure_pages(report):
    data = report["paths"]["pdf"].read_bytes()
    assert data.startswith(b"%PDF")
    pages = len(re.findall(rb"/Type\s*/Page(?![a-zA-Z])", data))
    assert pages >= 2 + len(FIGURES)  # verdict and tables on >= 2 pages, one page per figure


def test_do_not_flash_when_a_constraint_fails(run_dir, tmp_path):
    """An edited result (a check fails, unsafe) must give 'do not flash' with the reason."""
    d = _copy_run(run_dir, tmp_path / "run")
    res = json.loads((d / "result.json").read_text())
    res["safe"] = False
    res["scenarios"][1]["after"]["checks"]["phase_margin"] = False
    (d / "result.json").write_text(json.dumps(res))
    (d / "run.json").unlink()  # no vehicle: quicker, and notes say what is missing
    (d / "fit" / "fitted_vehicle.toml").unlink()
    paths = write_report(d, pdf=False)
    assert "pdf" not in paths and not (d / REPORT_DIR / "report.pdf").exists()
    v = json.loads(paths["json"].read_text())["verdict"]
    assert v["decision"] == "do not flash" and not v["flash"]
    assert any("phase margin FAILS in scenario 'payload +100 g'" in r for r in v["reasons"])
    html = paths["html"].read_text(encoding="utf-8")
    assert 'class="verdict noflash"' in html and "Verdict: DO NOT FLASH" in html
    assert "run.json is missing" in html


def test_do_not_flash_fc_files_that_do_not_hold_the_proposal(run_dir, tmp_path):
    d = _copy_run(run_dir, tmp_path / "run")
    text = (d / "px4.params").read_text()
    (d / "px4.params").write_text(re.sub(r"(MC_ROLLRATE_P\t)\S+", r"\g<1>0.9", text))
    (d / "run.json").unlink()  # no vehicle: the file's own actuator effectiveness is used
    (d / "fit" / "fitted_vehicle.toml").unlink()
    paths = write_report(d, pdf=False)
    v = json.loads(paths["json"].read_text())["verdict"]
    assert v["decision"] == "do not flash"
    assert any(r.startswith("px4.params does not hold the proposal") and "MC_ROLLRATE_P" in r
               for r in v["reasons"])


def test_missing_vehicle_skips_recomputed_figures(run_dir, report, tmp_path):
    d = tmp_path / "run"
    shutil.copytree(run_dir, d)  # with the full report of the fixture in report/
    manifest = json.loads((d / "run.json").read_text())
    manifest["vehicle_file"] = str(tmp_path / "gone.toml")
    (d / "run.json").write_text(json.dumps(manifest))
    (d / "fit" / "fitted_vehicle.toml").unlink()
    paths = write_report(d, pdf=False)
    assert {k[4:] for k in paths if k.startswith("fig_")} == {"steps", "differences", "fit"}
    # the earlier report's thrust and Bode figures and its PDF are gone, not left stale
    assert {p.name for p in (d / REPORT_DIR).glob("*.png")} == {"steps.png", "differences.png", "fit.png"}
    assert not (d / REPORT_DIR / "report.pdf").exists()
    rep = json.loads(paths["json"].read_text())
    assert not rep["recomputed"]["available"]
    assert any("no vehicle file" in n for n in rep["notes"])
    html = paths["html"].read_text(encoding="utf-8")
    assert "No Bode plots" in html and "No thrust figure" in html
    assert rep["verdict"]["decision"] == report["json"]["verdict"]["decision"]


def test_missing_named_vehicle_falls_back_to_the_fitted_one(run_dir, tmp_path):
    d = _copy_run(run_dir, tmp_path / "run")
    manifest = json.loads((d / "run.json").read_text())
    manifest["vehicle_file"] = str(tmp_path / "gone.toml")
    (d / "run.json").write_text(json.dumps(manifest))
    paths = write_report(d, pdf=False)
    rep = json.loads(paths["json"].read_text())
    assert rep["recomputed"]["available"] and rep["recomputed"]["max_angle_diff_deg"] < 1e-3
    assert any("fitted_vehicle.toml" in n for n in rep["notes"])
    assert "fig_thrusts" in paths and "fig_bode_nominal" in paths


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
