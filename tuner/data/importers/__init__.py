"""Importers of real logs into the recording format (see ``datasets/README.md``).

:func:`import_log` converts one file of any registered kind into canonical CSV + TOML files; the
readers behind it return objects for use in scripts:

- :func:`read_ulog` (PX4 ``.ulg``, via pyulog) -> :class:`~quadtune.data.table.Recording`
- :func:`read_blackbox` (Betaflight ``.bbl`` / ``.bfl``, via orangebox) -> :class:`BlackboxImport`
- :func:`read_rcbench` (RCbenchmark / Tyto stand ``.csv``) -> :class:`MotorCurveTable`, and
  :func:`thrust_curve_fit` on it.

Adding a log format
-------------------
A new format is ONE new module in this folder; the package imports every public module here
(names not starting with ``_``) when it is imported, after ``px4``, ``betaflight`` and
``rcbench``, and each module registers itself. The template::

    \"\"\"Foo logs (``.foo``) -> recordings. Columns used and their conversions: ...\"\"\"
    from pathlib import Path

    from quadtune.data.importers.registry import Importer, register, require_magic
    from quadtune.data.table import Recording
    from quadtune.data.validate import validate_recording

    __all__ = ["FOO_MAGIC", "IMPORTER", "import_foo", "read_foo"]

    FOO_MAGIC = b"FOO1"

    def read_foo(path) -> Recording:
        path = Path(path)
        require_magic(path, FOO_MAGIC, "Foo log")
        ...                                    # columns in the units of quadtune.data.columns
        meta = {"recording": {"source": "foo_log", ...}, "vehicle": {...}, "fc": {...}}
        return validate_recording(Recording(frame, meta, None), allow_gaps=True)

    def import_foo(path: Path, out_dir: Path, *, overwrite: bool = False) -> list[Path]:
        return [read_foo(path).save(out_dir / f"{path.stem}.csv", overwrite=overwrite)]

    IMPORTER = register(Importer(kind="foo", description="a Foo log (.foo)",
                                 suffixes=(".foo",), magic=FOO_MAGIC, content="Foo log",
                                 read=read_foo, convert=import_foo))

Import from :mod:`quadtune.data.importers.registry` and the modules of :mod:`quadtune.data`,
never from this package (it is still being imported when the module runs). A text format
without magic bytes gives ``sniff=`` (see ``rcbench``). The ``[recording].source`` value must be
one of :data:`quadtune.data.columns.SOURCES` (the sidecar schema), so a new source name is
added there.
"""

from __future__ import annotations

import importlib
import pkgutil

# the order of these imports is the order of registration, in which detection asks
from quadtune.data.importers.px4 import read_ulog  # isort: skip
from quadtune.data.importers.betaflight import BlackboxImport, SkippedSession, read_blackbox
from quadtune.data.importers.rcbench import (MotorCurveTable, ThrustCurveFit, is_rcbench_csv,
                                             read_rcbench, thrust_curve_fit)
from quadtune.data.importers.registry import (Importer, detect_kind, get_importer, import_log,
                                              importers, kinds, register)

__all__ = ["KINDS", "BlackboxImport", "Importer", "MotorCurveTable", "SkippedSession",
           "ThrustCurveFit", "detect_kind", "get_importer", "import_log", "importers",
           "is_rcbench_csv", "kinds", "read_blackbox", "read_rcbench", "read_ulog", "register",
           "thrust_curve_fit"]

for _module in pkgutil.iter_modules(__path__):
    if not _module.name.startswith("_"):
        importlib.import_module(f"{__name__}.{_module.name}")

KINDS = kinds()
"""Log kinds :func:`import_log` understands (the registered importers, in detection order)."""
