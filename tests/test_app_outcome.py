"""The batch's typed task, outcome and summary rows: keyword construction, a lossless
``batch.json`` round trip, and the columns of ``summary.csv``."""

import dataclasses
from pathlib import Path

import pytest

from quadtune.app.batch import BatchSummary, DroppedRecording, GroupOutcome, IgnoredFile
from quadtune.app.groups import RecordingGroup
from quadtune.app.summary import CSV_COLUMNS
from quadtune.app.tasks import make_task, settings_text
from quadtune.tuning.tune import TuneSpec

from conftest import PAPER_X, ROOT

LEGACY_COLUMNS = ["group", "status", "skipped", "n_recordings", "recordings", "n_dropped",
                  "objective_before", "objective_after", "ratio", "safe", "improved",
                  "tune_status", "reason", "wall_time_s", "cpu_time_s", "run_dir", "report"]


def test_keyword_construction_only():
    with pytest.raises(TypeError):
        GroupOutcome("a", "tuned")
    with pytest.raises(dataclasses.FrozenInstanceError):
        GroupOutcome(name="a", status="tuned").status = "failed"


def test_outcome_round_trip():
    o = GroupOutcome(name="g", status="tuned", recordings=["a.csv"],
                     dropped=[DroppedRecording(recording="b.csv", reason="no angles")],
                     objective_before=2.0, objective_after=1.0, safe=True, improved=True,
                     run_dir=Path("/tmp/x"), report=Path("/tmp/x/report/report.html"))
    d = o.to_dict()
    assert d["dropped"] == [{"recording": "b.csv", "reason": "no angles"}]
    assert d["run_dir"] == "/tmp/x"
    assert GroupOutcome.from_dict(d) == o
    assert [f.to_dict() for f in o.failures] == [
        {"group": "g", "recording": "b.csv", "reason": "no angles"}]


def test_summary_columns_and_rows():
    assert CSV_COLUMNS == LEGACY_COLUMNS
    s = BatchSummary(groups=[GroupOutcome(name="g", status="tuned", objective_before=2.0,
                                          objective_after=1.0, run_dir=Path("/o/g"))],
                     ignored=[IgnoredFile(path="n.csv", reason="no sidecar n.toml")],
                     in_dir=Path("/i"), out_dir=Path("/o"))
    (row,) = s.rows()
    assert row.ratio == 0.5 and row.run_dir == "g"
    assert s.to_dict()["ignored"] == [{"path": "n.csv", "reason": "no sidecar n.toml"}]
    assert list(s.to_pandas().columns) == LEGACY_COLUMNS


def test_task_hash_depends_on_the_settings():
    rec = ROOT / "datasets" / "generated" / "paper_pitch_fig16.csv"
    group = RecordingGroup(name="g", kind="tune", recordings=(rec,), vehicle_file=PAPER_X)
    args = dict(in_root=rec.parents[1], out_dir=Path("/o"), payload=None, report=True,
                report_pdf=False)
    a = make_task(group, spec=TuneSpec(), settings=settings_text(TuneSpec(), None), **args)
    b = make_task(group, spec=TuneSpec(), settings=settings_text(TuneSpec(multistart=0), None),
                  **args)
    assert a.input_hash != b.input_hash
    assert a.relative == ("generated/paper_pitch_fig16.csv",)
    assert [i.path for i in a.inputs][:2] == ["generated/paper_pitch_fig16.csv",
                                              "generated/paper_pitch_fig16.toml"]
    assert a.final_dir == Path("/o/g")
