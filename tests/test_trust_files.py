"""Nothing that applies under DO NOT FLASH (issue 25, item 4): a DO NOT FLASH file cannot be
pasted or loaded into effect (every setting commented out, no save, a name that says so); a
FLASH file ends in its save; the stand path writes the files its verdict allows and hashes them
as written; the readers still recover a DO NOT FLASH file's values."""

import json
import re

import pytest

import quadtune as qt
from conftest import PAPER_X, ROOT, assert_fc_files_follow_the_verdict
from quadtune.firmware.paramfile import DISABLED_PREFIX
from quadtune.firmware.propose import propose, read_params, with_verdict
from quadtune.report.runfolder import sha256

REC = ROOT / "datasets" / "generated" / "paper_pitch_fig16.csv"
AXIS = qt.AxisGains(angle_p=5.0, rate_p=0.05, rate_i=0.08, rate_d=0.0008, d_cutoff_hz=60.0)
GAINS = qt.Gains(AXIS, AXIS, qt.AxisGains(angle_p=3.0, rate_p=0.05, rate_i=0.05, rate_d=0.0,
                                          d_cutoff_hz=60.0))
FIRMWARES = ("betaflight@4.5", "betaflight@4.2", "px4@1.16", "ardupilot@4.5")


def _commands(text) -> list:
    """The lines a CLI, nsh or a ground station would execute: not comments, not blank."""
    return [ln for ln in text.splitlines() if ln.strip() and not ln.startswith("#")]


@pytest.mark.parametrize("firmware", FIRMWARES)
def test_a_do_not_flash_file_changes_nothing_when_loaded(tmp_path, firmware):
    vehicle = qt.load_vehicle(PAPER_X)
    ok = propose(vehicle, GAINS, firmware)
    bad = propose(vehicle, GAINS, firmware, flashable=False, note="DO NOT FLASH: a test")
    assert ok.flashable and not bad.flashable
    assert "DO_NOT_FLASH" in bad.file_name and "DO_NOT_FLASH" not in ok.file_name
    for name, text in [(bad.file_name, bad.text), *bad.extra_files.items()]:
        assert "DO_NOT_FLASH" in name
        assert _commands(text) == [], (name, _commands(text))
        assert text.startswith("# DO NOT FLASH:")
        assert not any(ln.endswith("save") for ln in text.splitlines() if "[DO NOT FLASH]" in ln)
    for name, text in [(ok.file_name, ok.text), *ok.extra_files.items()]:
        assert _commands(text)
    if firmware.startswith("betaflight"):
        assert ok.text.splitlines()[-1] == "save" and "save" not in bad.text.split("\n")
    if firmware.startswith("px4"):
        assert ok.extra_files["px4_param_set.txt"].splitlines()[-1] == "param save"
        assert "param save" not in bad.extra_files["px4_param_set.DO_NOT_FLASH.txt"]
    # the readers recover what the DO NOT FLASH file would set (the report reads it back)
    a, b = ok.write(tmp_path / "ok"), bad.write(tmp_path / "bad")
    assert read_params(b[bad.file_name], firmware) == read_params(a[ok.file_name], firmware)
    assert read_params(a[ok.file_name], firmware)


def test_a_file_with_problems_is_never_flashable():
    vehicle = qt.load_vehicle(PAPER_X)
    huge = qt.Gains(*[qt.AxisGains(angle_p=5.0, rate_p=50.0, rate_i=0.1, rate_d=0.001,
                                   d_cutoff_hz=60.0)] * 3)
    file = propose(vehicle, huge, "betaflight@4.5")
    assert file.problems and not file.flashable and "DO_NOT_FLASH" in file.file_name
    assert not with_verdict(file, True).flashable          # a verdict cannot make it loadable
    assert all(DISABLED_PREFIX in ln or ln.startswith("# ") for ln in file.text.splitlines())


def test_the_verdict_renders_the_file_again():
    vehicle = qt.load_vehicle(PAPER_X)
    unjudged = propose(vehicle, GAINS, "px4@1.16", flashable=False)
    flash = with_verdict(unjudged, True)
    assert flash.flashable and flash.file_name == "px4.params"
    assert flash.parameters == unjudged.parameters
    refused = with_verdict(unjudged, False, ["the fit did not converge"])
    assert refused.file_name == "px4.DO_NOT_FLASH.params"
    assert "DO NOT FLASH: the fit did not converge" in refused.text


@pytest.fixture(scope="module")
def unfitted_run(tmp_path_factory):
    """A stand run without a fit: its verdict is DO NOT FLASH (no model to stand behind it)."""
    run = qt.tune(REC, qt.TuneSpec(de_baseline=False, multistart=0), do_fit=False)
    folder = tmp_path_factory.mktemp("unfitted")
    run.save(folder)
    qt.write_report(folder)
    return run, folder


def test_a_do_not_flash_run_writes_only_do_not_flash_files(unfitted_run):
    run, folder = unfitted_run
    verdict = json.loads((folder / "verdict.json").read_text())["verdict"]
    assert not verdict["flash"]
    files = assert_fc_files_follow_the_verdict(folder)
    names = {p.name for p in files}
    assert names == {"px4.DO_NOT_FLASH.params", "px4_param_set.DO_NOT_FLASH.txt",
                     "betaflight_cli.DO_NOT_FLASH.txt", "ardupilot.DO_NOT_FLASH.param"}
    # firmware.json names the files as written and hashes them as written; so does run.json
    firmware = json.loads((folder / "firmware.json").read_text())["formats"]
    manifest = json.loads((folder / "run.json").read_text())["files"]
    for info in firmware.values():
        assert not info["written_flashable"]
        assert info["sha256"] == sha256(folder / info["file"]) == manifest[info["file"]]
    result = json.loads((folder / "result.json").read_text())
    assert {c["file"] for c in result["firmware"]} == {i["file"] for i in firmware.values()}


def test_the_report_says_do_not_flash_about_every_file_of_a_do_not_flash_run(unfitted_run):
    _, folder = unfitted_run
    html = (folder / "report" / "report.html").read_text(encoding="utf-8")
    assert "FLASH-able" not in html and not re.search(r"(?<!NOT )FLASH for ", html)
    assert html.count("DO NOT FLASH for ") >= 3


def test_a_changed_do_not_flash_file_still_voids_the_run(unfitted_run, tmp_path):
    import shutil

    _, folder = unfitted_run
    copy = tmp_path / "run"
    shutil.copytree(folder, copy)
    bf = copy / "betaflight_cli.DO_NOT_FLASH.txt"
    bf.write_text(bf.read_text().replace("# [DO NOT FLASH] set p_roll", "set p_roll"))
    v = json.loads(qt.write_report(copy, pdf=False)["json"].read_text())["verdict"]
    assert not v["flash"]
    assert any(r.startswith("betaflight_cli.DO_NOT_FLASH.txt does not hold the proposal")
               and "p_roll" not in r.split("(")[0] for r in v["reasons"]), v["reasons"]
