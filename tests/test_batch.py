"""Batch tuning: discovery and grouping, one run folder per vehicle, failures listed with their
reasons, inputs untouched, re-runs that skip finished groups, resumption after a kill, and the
same gains from a Dask cluster as from local workers."""

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from quadtune.model import InputError
from quadtune.app.batch import BatchSummary, GroupOutcome, batch, discover
from quadtune.tuning.tune import TuneSpec

from conftest import PAPER_X, ROOT

GEN = ROOT / "datasets" / "generated"
REAL = ROOT / "datasets" / "real"
FAST = TuneSpec(de_baseline=False, multistart=0)
CROP_ROWS = 3000                      # 6 s at 500 Hz
try:
    import quadtune.report  # noqa: F401
    HAVE_REPORT = True
except ImportError:
    HAVE_REPORT = False


def _copy_recording(src_stem, dest: Path, *, rows=CROP_ROWS, edit_csv=None, edit_toml=None):
    """A cropped copy of a generated recording whose sidecar names the vehicle by absolute path."""
    dest.parent.mkdir(parents=True, exist_ok=True)
    lines = (GEN / f"{src_stem}.csv").read_text().splitlines()[:rows + 1]
    if edit_csv:
        lines = edit_csv(lines)
    dest.with_suffix(".csv").write_text("\n".join(lines) + "\n")
    toml = (GEN / f"{src_stem}.toml").read_text()
    toml = toml.replace('file = "../vehicles/paper_x.toml"', f'file = "{PAPER_X.as_posix()}"')
    assert PAPER_X.as_posix() in toml
    if edit_toml:
        toml = edit_toml(toml)
    dest.with_suffix(".toml").write_text(toml)


def _with_nan(lines):
    cells = lines[10].split(",")
    cells[4] = "nan"
    return lines[:10] + [",".join(cells)] + lines[11:]


def _without_angles(lines):
    header = lines[0].split(",")
    drop = {header.index(c) for c in ("roll", "pitch", "yaw")}
    return [",".join(v for k, v in enumerate(line.split(",")) if k not in drop) for line in lines]


def _tweak_roll_cutoff(toml):
    # [fc.gains.roll] comes first: another D cut-off makes other gains, so another group
    return toml.replace("d_cutoff_hz = 60.0", "d_cutoff_hz = 61.0", 1)


def _snapshot(folder: Path) -> dict:
    return {p: (p.read_bytes(), p.stat().st_mtime_ns) for p in sorted(folder.rglob("*"))
            if p.is_file()}


@pytest.fixture(scope="module")
def inputs(tmp_path_factory):
    """Two vehicles' worth of good recordings, three malformed ones and files to ignore."""
    d = tmp_path_factory.mktemp("batch_in")
    _copy_recording("paper_pitch_fig16", d / "stand" / "pitch")
    _copy_recording("paper_roll_fig16", d / "stand" / "roll")
    _copy_recording("paper_pitch_fig16", d / "stand2" / "pitch_tweak", edit_toml=_tweak_roll_cutoff)
    _copy_recording("paper_roll_fig16", d / "bad" / "nan", rows=500, edit_csv=_with_nan)
    _copy_recording("paper_pitch_fig16", d / "bad" / "no_angles", rows=500,
                    edit_csv=_without_angles)
    _copy_recording("paper_pitch_fig16", d / "bad" / "broken", rows=500,
                    edit_toml=lambda t: t.replace("[vehicle]", "[vehicle", 1))
    (d / "README.md").write_text("test recordings\n")
    (d / "stand" / "LICENSE").write_text("MIT\n")
    (d / "stand" / "ORIGIN.md").write_text("cropped from datasets/generated\n")
    (d / "notes.csv").write_text("a,b\n1,2\n")
    (d / "logs").mkdir()
    (d / "logs" / "trunc.ulg").write_bytes(b"ULog\x01\x12\x35\x01" + bytes(5))
    (d / "logs" / "junk.bbl").write_bytes(bytes(range(256)))
    (d / "motor").mkdir()
    (d / "motor" / "curve.csv").write_text("cmd,esc_us,thrust\n0.5,1500,3.0\n")
    (d / "motor" / "curve.toml").write_text('[recording]\nsource = "rcbenchmark"\n'
                                            'kind = "motor_curve"\n')
    return d


@pytest.fixture(scope="module")
def first(inputs, tmp_path_factory):
    """The first batch over ``inputs``: (summary, out_dir, input snapshot, wall time)."""
    before = _snapshot(inputs)
    out = tmp_path_factory.mktemp("batch_out")
    t0 = time.perf_counter()
    summary = batch(inputs, out, jobs=2, spec=FAST, progress=False, report_pdf=False)
    return summary, out, before, time.perf_counter() - t0


def _group(summary, member):
    return next(g for g in summary.groups if any(member in r for r in g.recordings + [
        d.recording for d in g.dropped]))


# ---- discovery -----------------------------------------------------------------------------

def test_discover_groups_by_vehicle_and_gains(inputs):
    groups, ignored = discover(inputs)
    tune = [g for g in groups if g.kind == "tune"]
    assert len(tune) == 2
    members = sorted(sorted(p.relative_to(inputs).as_posix() for p in g.recordings) for g in tune)
    assert members == [["bad/nan.csv", "bad/no_angles.csv", "stand/pitch.csv", "stand/roll.csv"],
                       ["stand2/pitch_tweak.csv"]]
    assert all(g.name.startswith("paper_x-") and g.vehicle_file == PAPER_X for g in tune)
    single = [g for g in groups if g.kind == "single"]
    assert [g.name for g in single] == ["broken"]
    reasons = {i.path: i.reason for i in ignored}
    assert "no sidecar" in reasons["notes.csv"] and "motor-curve" in reasons["motor/curve.csv"]
    assert groups == discover(inputs)[0]      # stable names


def test_discover_skips_output_and_run_folders(inputs, tmp_path):
    src = tmp_path / "in"
    shutil.copytree(inputs / "stand2", src / "stand2")
    shutil.copytree(inputs / "stand2", src / "results" / "copy")
    shutil.copytree(inputs / "stand2", src / "old_run")
    (src / "old_run" / "batch.json").write_text("{}")
    groups, _ = discover(src, src / "results")
    assert [[p.relative_to(src).as_posix() for p in g.recordings] for g in groups] == [
        ["stand2/pitch_tweak.csv"]]


def test_bad_arguments(inputs, tmp_path):
    with pytest.raises(InputError, match="not found"):
        batch(tmp_path / "missing", tmp_path / "out")
    (tmp_path / "empty").mkdir()
    with pytest.raises(InputError, match="no recordings found"):
        batch(tmp_path / "empty", tmp_path / "out")
    with pytest.raises(InputError, match="must differ"):
        batch(inputs, inputs)
    with pytest.raises(InputError, match="spec or spec_path"):
        batch(inputs, tmp_path / "out", spec=FAST, spec_path=ROOT / "datasets" / "tune_spec.toml")
    with pytest.raises(InputError, match="worker processes"):
        batch(inputs, tmp_path / "out", jobs=0)
    with pytest.raises(TypeError):
        batch(inputs, tmp_path / "out", job=2)
    assert not (tmp_path / "out").exists()


# ---- the first run -------------------------------------------------------------------------

@pytest.mark.slow  # runs whole batches
def test_every_fc_file_of_the_batch_follows_its_verdict(first):
    """Issue 25: no file that applies is written under DO NOT FLASH, in any group folder."""
    from conftest import assert_fc_files_follow_the_verdict

    _, out, _, _ = first
    assert assert_fc_files_follow_the_verdict(out)


@pytest.mark.slow  # runs whole batches
def test_good_groups_get_run_folders(first):
    summary, out, _, _ = first
    tuned = [g for g in summary.groups if g.status == "tuned"]
    assert len(tuned) == 2
    for g in tuned:
        folder = out / g.name
        assert g.run_dir == folder and not g.skipped
        for name in ("gains.json", "result.json", "steps.csv", "run.json", "px4*.params",
                     "fit/fit.json", "batch.json"):
            assert any(folder.glob(name)), name
        result = json.loads((folder / "result.json").read_text())
        assert result["objective"]["before"] == pytest.approx(g.objective_before)
        assert result["objective"]["after"] == pytest.approx(g.objective_after)
        assert g.objective_after <= g.objective_before and g.safe is not None
        record = json.loads((folder / "batch.json").read_text())
        assert record["hash"] == g.input_hash
        # table and sidecar of every recording (also those left out) and the vehicle file
        assert len(record["inputs"]) == 2 * (len(g.recordings) + len(g.dropped)) + 1
        if HAVE_REPORT:
            assert (folder / "report" / "report.html").is_file() and g.report is not None
            assert record["report"] == "done"
            text = (folder / "report" / "report.html").read_text()
            assert ".tmp-" not in text             # the report names the folder in place
    big = _group(summary, "stand/pitch.csv")
    assert big.recordings == ["stand/pitch.csv", "stand/roll.csv"]
    assert not any(p.name.startswith(".") and "tmp-" in p.name for p in out.iterdir())


@pytest.mark.slow  # runs whole batches
def test_each_malformed_recording_is_a_listed_failure(first):
    summary, out, _, _ = first
    reasons = {f.recording: f.reason for f in summary.failures}
    assert set(reasons) == {"bad/nan.csv", "bad/no_angles.csv", "bad/broken.csv"}
    assert "finite" in reasons["bad/nan.csv"] and "row 11" in reasons["bad/nan.csv"]
    assert "roll" in reasons["bad/no_angles.csv"] and "column" in reasons["bad/no_angles.csv"]
    assert "TOML" in reasons["bad/broken.csv"]
    broken = _group(summary, "bad/broken.csv")
    assert broken.status == "failed" and "TOML" in (out / "broken" / "error.txt").read_text()
    big = _group(summary, "stand/pitch.csv")
    assert big.status == "tuned" and [d.recording for d in big.dropped] == [
        "bad/nan.csv", "bad/no_angles.csv"]


@pytest.mark.slow  # runs whole batches
def test_summary_files(first):
    summary, out, _, _ = first
    import pandas as pd

    table = pd.read_csv(out / "summary.csv")
    assert sorted(table["group"]) == sorted(g.name for g in summary.groups)
    assert set(table["status"]) == {"tuned", "failed"} and not table["skipped"].any()
    data = json.loads((out / "summary.json").read_text())
    assert data["counts"]["failures"] == 3 and len(data["failures"]) == 3
    assert {i["path"] for i in data["ignored"]} == {
        "notes.csv", "motor/curve.csv", "motor/curve.toml", "README.md", "stand/LICENSE",
        "stand/ORIGIN.md", "logs/trunc.ulg", "logs/junk.bbl"}
    index = (out / "index.html").read_text()
    for g in summary.groups:
        assert g.name in index
    if HAVE_REPORT:
        for g in summary.groups:
            if g.status == "tuned":
                assert f'href="{g.name}/report/report.html"' in index
    assert "bad/broken.csv" in index and "TOML" in index
    text = summary.table()
    assert "FAILED broken" in text and "3 failure(s)" in text


@pytest.mark.slow  # runs whole batches
def test_every_input_file_is_in_the_summary(first, inputs):
    summary, out, _, _ = first
    files = {e["path"]: e for e in json.loads((out / "summary.json").read_text())["files"]}
    on_disk = {p.relative_to(inputs).as_posix() for p in inputs.rglob("*") if p.is_file()}
    assert set(files) == on_disk
    for entry in files.values():
        assert entry["status"] in ("used", "dropped", "refused", "failed", "ignored")
        assert (entry["status"] == "used") == (entry["reason"] is None), entry
    big = _group(summary, "stand/pitch.csv").name
    assert files["stand/roll.toml"]["status"] == "used" and files["stand/roll.toml"]["group"] == big
    assert files["bad/nan.toml"]["status"] == "dropped" and "finite" in files["bad/nan.toml"]["reason"]
    assert files["bad/broken.csv"]["status"] == "failed" and "TOML" in files["bad/broken.csv"]["reason"]
    assert files["README.md"]["reason"] == files["stand/LICENSE"]["reason"] == "not a recording"
    assert "ULog" in files["logs/trunc.ulg"]["reason"]
    assert "Betaflight" in files["logs/junk.bbl"]["reason"]
    assert "quadtune import" in files["logs/junk.bbl"]["reason"]
    text = summary.table()
    # one line per reason, not one per file
    line = next(x for x in text.splitlines() if x.startswith("ignored (not a recording)"))
    assert "README.md" in line and "stand/ORIGIN.md" in line
    assert "logs/trunc.ulg" in text and "logs/junk.bbl" in text


@pytest.mark.slow  # runs whole batches
def test_vehicle_file_inside_the_input_folder_is_used(tmp_path):
    src = tmp_path / "in"
    _copy_recording("paper_pitch_fig16", src / "pitch", rows=500)
    shutil.copyfile(PAPER_X, src / "paper_x.toml")
    side = src / "pitch.toml"
    side.write_text(side.read_text().replace(PAPER_X.as_posix(), "paper_x.toml"))
    (src / "other_vehicle.toml").write_text(PAPER_X.read_text())
    groups, ignored = discover(src)
    assert [g.vehicle_file.name for g in groups] == ["paper_x.toml"]
    assert [i.path for i in ignored] == ["other_vehicle.toml"]
    assert "vehicle file" in ignored[0].reason


@pytest.mark.slow  # runs whole batches
def test_strict_sets_the_exit_status(first):
    summary, _, _, _ = first
    assert not summary.strict and summary.exit_status == 0 and not summary.ok
    clean = BatchSummary(groups=[GroupOutcome(name="a", status="tuned")], ignored=[],
                         in_dir=Path("."), out_dir=Path("."), strict=True)
    assert clean.exit_status == 0 and clean.ok
    bad = BatchSummary(groups=[GroupOutcome(name="a", status="failed", recordings=["x.csv"],
                                            reason="bad")],
                       ignored=[], in_dir=Path("."), out_dir=Path("."), strict=True)
    assert bad.exit_status == 1 and bad.failures[0].recording == "x.csv"


@pytest.mark.slow  # runs whole batches
def test_inputs_unchanged(first, inputs):
    _, _, before, _ = first
    assert _snapshot(inputs) == before


# ---- re-runs -------------------------------------------------------------------------------

@pytest.mark.slow  # runs whole batches
def test_rerun_skips_unchanged_groups(first, inputs):
    summary, out, before, wall = first
    stamps = {g.name: (out / g.name / "batch.json").stat().st_mtime_ns for g in summary.groups}
    t0 = time.perf_counter()
    again = batch(inputs, out, jobs=2, spec=FAST, progress=False, strict=True, report_pdf=False)
    assert time.perf_counter() - t0 < min(5.0, wall / 2)
    assert all(g.skipped for g in again.groups) and again.n_skipped == len(summary.groups)
    assert {g.name: (out / g.name / "batch.json").stat().st_mtime_ns
            for g in again.groups} == stamps
    assert [f.to_dict() for f in again.failures] == [f.to_dict() for f in summary.failures]
    assert again.exit_status == 1               # strict, and the failures are still there
    data = json.loads((out / "summary.json").read_text())
    assert all(g["skipped"] for g in data["groups"])
    assert _snapshot(inputs) == before


@pytest.mark.slow  # runs whole batches
def test_changed_input_redoes_only_its_group(first, inputs, tmp_path):
    summary, out, _, _ = first
    src = tmp_path / "in"
    shutil.copytree(inputs, src)
    work = tmp_path / "out"
    shutil.copytree(out, work)
    # edit the malformed sidecar: only that group runs again
    side = src / "bad" / "broken.toml"
    side.write_text(side.read_text().replace("[vehicle", "[vehicle]", 1).replace(
        'file = "', 'file = "/nonexistent/', 1))
    again = batch(src, work, jobs=1, spec=FAST, progress=False, report_pdf=False)
    redone = [g.name for g in again.groups if not g.skipped]
    assert redone == ["broken"]
    assert "not found" in _group(again, "bad/broken.csv").reason


@pytest.mark.slow  # runs whole batches
@pytest.mark.skipif(not HAVE_REPORT, reason="quadtune.report not available")
def test_report_interrupted_is_written_alone(first, inputs, tmp_path):
    summary, out, _, _ = first
    work = tmp_path / "out"
    shutil.copytree(out, work)
    name = next(g.name for g in summary.groups if g.status == "tuned")
    record_path = work / name / "batch.json"
    record = json.loads(record_path.read_text())
    record["report"] = "pending"                 # as if killed while writing the report
    record_path.write_text(json.dumps(record))
    shutil.rmtree(work / name / "report")
    gains_mtime = (work / name / "gains.json").stat().st_mtime_ns
    again = batch(inputs, work, jobs=1, spec=FAST, progress=False, report_pdf=False)
    assert (work / name / "report" / "report.html").is_file()
    assert (work / name / "gains.json").stat().st_mtime_ns == gains_mtime   # not tuned again
    assert json.loads(record_path.read_text())["report"] == "done"
    assert [g.name for g in again.groups if not g.skipped] == [name]


@pytest.mark.slow  # runs whole batches
def test_folder_moved_aside_by_a_killed_commit_is_restored(first, inputs, tmp_path):
    summary, out, _, _ = first
    work = tmp_path / "out"
    shutil.copytree(out, work)
    name = next(g.name for g in summary.groups if g.status == "tuned")
    (work / name).rename(work / f".{name}.old-99999")      # killed between the two renames
    (work / f".{name}.tmp-99999").mkdir()                   # and its new folder half made
    again = batch(inputs, work, jobs=1, spec=FAST, progress=False, report_pdf=False)
    assert all(g.skipped for g in again.groups)             # nothing redone, nothing lost
    assert sorted(p.name for p in work.iterdir() if p.name.startswith(f".{name}")) == []


# ---- interruption --------------------------------------------------------------------------

@pytest.mark.slow  # runs whole batches
def test_killed_batch_resumes(inputs, tmp_path):
    out = tmp_path / "out"
    code = ("import sys; from quadtune.app.batch import batch; from quadtune.tuning.tune import TuneSpec; "
            "batch(sys.argv[1], sys.argv[2], jobs=1, progress=False, report=False, "
            "spec=TuneSpec(de_baseline=False, multistart=0))")
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    proc = subprocess.Popen([sys.executable, "-c", code, str(inputs), str(out)], env=env,
                            start_new_session=True, stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE)
    finished = []
    try:
        deadline = time.monotonic() + 240
        while not finished:
            assert proc.poll() is None, proc.stderr.read().decode()
            assert time.monotonic() < deadline, "no group finished in time"
            finished = [p.parent.name for p in out.glob("*/batch.json")
                        if json.loads(p.read_text())["outcome"]["status"] == "tuned"]
            time.sleep(0.05)
    finally:
        os.killpg(proc.pid, signal.SIGKILL)     # the batch and its workers
        proc.wait()
        proc.stderr.close()
    done = {p.parent.name: p.stat().st_mtime_ns for p in out.glob("*/batch.json")}
    assert 1 <= len(done) < 3
    again = batch(inputs, out, jobs=1, spec=FAST, progress=False, report=False)
    assert len(again.groups) == 3
    for g in again.groups:
        assert g.skipped == (g.name in done), g.name
        assert (out / g.name / "batch.json").is_file()
    assert {n: (out / n / "batch.json").stat().st_mtime_ns for n in done} == done
    assert sum(g.status == "tuned" for g in again.groups) == 2
    leftovers = [p.name for p in out.iterdir() if ".tmp-" in p.name or ".old-" in p.name]
    assert leftovers == []


# ---- rate-loop identification of flight logs -----------------------------------------------

@pytest.mark.slow  # runs whole batches
def test_flight_logs_without_gains(tmp_path):
    src = tmp_path / "in"
    for name in ("bf_gecko_flips", "px4_sitl_hover"):
        (src / name).mkdir(parents=True)
        for suffix in (".csv", ".toml"):
            shutil.copyfile(REAL / name / f"{name}{suffix}", src / name / f"{name}{suffix}")
        shutil.copyfile(REAL / name / "ORIGIN.md", src / name / "ORIGIN.md")
    summary = batch(src, tmp_path / "out", jobs=2, progress=False)
    by_name = {g.name: g for g in summary.groups}
    bf, px4 = by_name["bf_gecko_flips"], by_name["px4_sitl_hover"]
    # identified, then tuned from the log or refused with the pilot's reasons
    assert bf.status in ("identified", "tuned") and "from the log" in bf.reason
    fit = json.loads((tmp_path / "out" / "bf_gecko_flips" / "rate_fit.json").read_text())
    assert set(fit["axes"]) == {"roll", "pitch", "yaw"}
    log = json.loads((tmp_path / "out" / "bf_gecko_flips" / "log_tune" / "report.json").read_text())
    assert log["verdict"] in ("FLASH", "DO NOT FLASH")
    if bf.status == "identified":   # refused: every reason says what to do
        assert log["verdict"] == "DO NOT FLASH" and log["reasons"]
    # a log too slow for any rate fit is a limit of the data: refused with what to log, not a
    # failure of the tool
    assert px4.status == "refused" and "no physical FC gains" in px4.reason
    assert "100 Hz" in px4.reason and "SDLOG_PROFILE" in px4.reason   # what the pilot does
    assert summary.failures == [] and summary.exit_status == 0
    files = {e.path: e for e in summary.files()}
    assert files["px4_sitl_hover/px4_sitl_hover.csv"].status == "refused"
    assert "1 refused" in summary.table() and "0 failed" in summary.table()


# ---- Dask ----------------------------------------------------------------------------------

@pytest.mark.slow  # runs whole batches
def test_dask_cluster_gives_the_same_gains(first, inputs, tmp_path):
    distributed = pytest.importorskip("dask.distributed")
    summary, out, before, _ = first
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                                  dashboard_address=None) as cluster:
        remote = batch(inputs, tmp_path / "out", scheduler=cluster.scheduler_address,
                       spec=FAST, progress=False, report=False)
    assert remote.workers.startswith("dask")
    assert [(g.name, g.status) for g in remote.groups] == [(g.name, g.status)
                                                           for g in summary.groups]
    for g in summary.groups:
        if g.status == "tuned":
            local = json.loads((out / g.name / "gains.json").read_text())
            dask = json.loads((tmp_path / "out" / g.name / "gains.json").read_text())
            assert dask["after"] == local["after"]
            assert dask["before"] == local["before"]
    assert _snapshot(inputs) == before
