"""One rule for a sidecar's vehicle file, and atomic output that reaches the disk."""

from __future__ import annotations

import os

import pandas as pd
import pytest

from quadtune.model.errors import InputError
from quadtune.data import atomic
from quadtune.data.sidecar import vehicle_path
from quadtune.data.table import Recording


def _vehicle(tmp_path):
    folder = tmp_path / "vehicles"
    folder.mkdir()
    path = folder / "quad.toml"
    path.write_text("name = 'quad'\n")
    return path


def test_vehicle_path_is_the_real_path_from_the_sidecar_folder(tmp_path):
    target = _vehicle(tmp_path)
    runs = tmp_path / "runs"
    runs.mkdir()
    meta = {"vehicle": {"file": "../vehicles/quad.toml"}}
    assert vehicle_path(meta, runs / "a.toml") == target.resolve()
    assert vehicle_path(meta, runs / "a.csv") == target.resolve()   # the data file works too
    link = tmp_path / "link"
    link.symlink_to(runs, target_is_directory=True)
    assert vehicle_path(meta, link / "a.toml") == target.resolve()
    assert vehicle_path({"vehicle": {"file": str(target)}}, None) == target.resolve()
    rec = Recording(pd.DataFrame({"t": [0.0]}), meta, link / "a.csv")
    assert rec.vehicle_path() == vehicle_path(meta, link / "a.csv")


def test_vehicle_path_without_a_file_is_none():
    assert vehicle_path({}, None) is None
    assert vehicle_path({"vehicle": {"inline": {}}}, "x.toml") is None


@pytest.mark.parametrize("meta, sidecar, message", [
    ({"vehicle": {"file": "missing.toml"}}, "run.toml", "not found"),
    ({"vehicle": {"file": "quad.toml"}}, None, "has no path"),
    ({"vehicle": {"file": 3}}, "run.toml", "expected a string"),
])
def test_vehicle_path_errors_name_the_field(tmp_path, meta, sidecar, message):
    where = None if sidecar is None else tmp_path / sidecar
    with pytest.raises(InputError, match=message) as info:
        vehicle_path(meta, where)
    assert info.value.field == "vehicle.file"


def test_atomic_writers_flush_the_file_then_its_folder(tmp_path, monkeypatch):
    flushed = []
    real_fsync = os.fsync

    def fsync(fd):
        flushed.append(os.path.isdir(f"/proc/self/fd/{fd}") if os.path.isdir("/proc/self/fd")
                       else None)
        real_fsync(fd)

    monkeypatch.setattr(os, "fsync", fsync)
    atomic.write_text(tmp_path / "a.txt", "x")
    if flushed[0] is not None:
        assert flushed == [False, True]
    else:
        assert len(flushed) == 2
    flushed.clear()
    Recording(pd.DataFrame({"t": [0.0, 1.0]}), {"recording": {"source": "generated"}}).save(
        tmp_path / "r.csv")
    assert len(flushed) == 4                # table and sidecar, each then the folder
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.txt", "r.csv", "r.toml"]


def test_a_failed_write_leaves_the_target_as_it_was(tmp_path):
    target = atomic.write_text(tmp_path / "a.txt", "old")
    with pytest.raises(RuntimeError):
        with atomic.atomic_path(target) as tmp:
            tmp.write_text("new")
            raise RuntimeError("writer failed")
    assert target.read_text() == "old"
    assert [p.name for p in tmp_path.iterdir()] == ["a.txt"]
