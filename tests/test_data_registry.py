"""The importer registry: a new log format is one module that registers itself."""

from __future__ import annotations

import pandas as pd
import pytest

from quadtune.model.errors import InputError
from quadtune.data.importers import KINDS, detect_kind, import_log, registry
from quadtune.data.importers.registry import Importer, register, require_magic
from quadtune.data.table import Recording


@pytest.fixture
def scratch_registry(monkeypatch):
    """The registry as shipped, restored after the test."""
    monkeypatch.setattr(registry, "_REGISTRY", dict(registry._REGISTRY))


def test_shipped_kinds_in_detection_order():
    assert KINDS == ("px4", "betaflight", "rcbench")
    assert registry.kinds() == KINDS


def _foo_importer():
    def read_foo(path):
        require_magic(path, b"FOO1", "Foo log")
        return Recording(pd.DataFrame({"t": [0.0, 0.01, 0.02], "pitch": [0.0, 1.0, 2.0]}),
                         {"recording": {"source": "generated"}})

    def import_foo(path, out_dir, *, overwrite=False):
        return [read_foo(path).save(out_dir / f"{path.stem}.csv", overwrite=overwrite)]

    return Importer(kind="foo", description="a Foo log (.foo)", suffixes=(".foo",),
                    magic=b"FOO1", content="Foo log", read=read_foo, convert=import_foo)


def test_a_registered_importer_is_detected_and_used(tmp_path, scratch_registry):
    register(_foo_importer())
    log = tmp_path / "flight.foo"
    log.write_bytes(b"FOO1 rest of the log")
    assert detect_kind(log) == "foo"
    [out] = import_log(log, tmp_path / "out")
    assert out == tmp_path / "out" / "flight.csv"
    assert out.with_suffix(".toml").is_file()
    fake = tmp_path / "other.foo"
    fake.write_bytes(b"nothing")
    with pytest.raises(InputError, match="extension says a Foo log"):
        detect_kind(fake)
    with pytest.raises(InputError, match="or a Foo log"):
        detect_kind(tmp_path / "out" / "flight.toml")


def test_registry_refuses_a_second_importer_of_a_kind(scratch_registry):
    register(_foo_importer())
    with pytest.raises(ValueError, match="registered already"):
        register(Importer(kind="foo", description="x", suffixes=(".x",), magic=b"X",
                          content="x", read=print, convert=print))


def test_an_importer_needs_a_way_to_be_recognised():
    with pytest.raises(ValueError, match="magic bytes or a sniff"):
        Importer(kind="bar", description="x", suffixes=(".x",), read=print, convert=print)


def test_unknown_kind_names_every_registered_kind(tmp_path):
    with pytest.raises(InputError, match="expected one of px4, betaflight, rcbench"):
        import_log(tmp_path / "x.ulg", tmp_path, kind="nope")
    text = tmp_path / "notes.txt"
    text.write_text("hello\n")
    with pytest.raises(InputError, match=r"a PX4 ULog \(\.ulg\), a Betaflight blackbox log "
                                         r"\(\.bbl/\.bfl\) or an RCbenchmark CSV export"):
        detect_kind(text)
