"""The files of a recording: reading its CSV / Parquet table, writing table and sidecar atomically.

These functions work on a DataFrame and a metadata dict; :class:`~quadtune.data.table.Recording`
and :func:`~quadtune.data.recording.load_recording` are built on them.
"""

from __future__ import annotations

import codecs
import csv
import io
import math
import os
import warnings
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

import pandas as pd

from quadtune.model.errors import InputError

from quadtune.data.atomic import atomic_path
from quadtune.data.columns import DATA_SUFFIXES, describe_columns
from quadtune.data.defaults import MAX_RECORDING_S, MAX_TABLE_BYTES, MAX_TABLE_ROWS
from quadtune.data.inputs import require_file, require_size, size_text
from quadtune.data.sidecar import sidecar_path, sidecar_text

__all__ = ["data_path", "read_table", "write_recording_files"]

# pandas < 3 parses floats fast but up to 1 ulp off unless asked; pandas 3 is exact by default
_PRECISE_FLOATS = ({"float_precision": "round_trip"} if int(pd.__version__.split(".")[0]) < 3
                   else {})


def data_path(path: Path) -> Path:
    """The table of a recording given the table or its ``.toml`` sidecar.

    Raises
    ------
    InputError
        If the file is missing, not a file, or a sidecar without a table beside it.
    """
    if path.suffix.lower() == ".toml":
        for suffix in DATA_SUFFIXES:
            if path.with_suffix(suffix).is_file():
                return path.with_suffix(suffix)
        raise InputError("no data table beside this sidecar (looked for "
                         f"{', '.join(path.with_suffix(s).name for s in DATA_SUFFIXES)})",
                         path=path)
    require_file(path, "a recording (CSV or Parquet table)")
    return path


def read_table(path: Path) -> pd.DataFrame:
    """The table at ``path`` (CSV, or Parquet by suffix) as read, before any value check.

    Raises
    ------
    InputError
        For unreadable files, a header without ``t``, duplicated or empty column names and rows
        with another number of fields than the header (the CSV line is named).
    """
    require_size(path, MAX_TABLE_BYTES, "a recording table")
    suffix = path.suffix.lower()
    if suffix in (".parquet", ".pq"):
        try:
            frame = pd.read_parquet(path)
        except ImportError as exc:
            raise InputError(f"reading Parquet needs pyarrow ({exc}); `pip install pyarrow` "
                             "or convert to CSV", path=path) from None
        except Exception as exc:                         # pyarrow raises many types
            raise InputError(f"not a readable Parquet file ({exc})", path=path) from None
        frame.columns = [str(c).strip() for c in frame.columns]
        if len(frame) > MAX_TABLE_ROWS:
            raise InputError(f"the table has {len(frame)} rows, more than the {MAX_TABLE_ROWS} "
                             "rows a recording may have; cut it to the part to be used",
                             path=path)
        return frame
    scan = _scan_csv(path)
    header = _read_header(scan.header, path)
    if "t" not in header:
        hint = ""
        if {"cmd", "thrust"} <= set(header):
            hint = (" (this looks like a motor-curve table: read it with "
                    "quadtune.data.importers.read_rcbench)")
        raise InputError(f"no time column 't' [s]; columns found: {describe_columns(header)}"
                         f"{hint}", path=path, field="t")
    _check_extent(scan, header, path)
    try:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always", pd.errors.ParserWarning)
            # trailing blank lines are no rows: nrows stops before them
            frame = pd.read_csv(path, nrows=scan.rows, skip_blank_lines=False, index_col=False,
                                skipinitialspace=True, encoding="utf-8-sig", **_PRECISE_FLOATS)
    except OSError as exc:
        raise InputError(f"cannot read the file ({exc.strerror or exc})", path=path) from None
    except (pd.errors.ParserError, ValueError) as exc:
        _check_field_counts(path, len(header), scan.rows)
        raise InputError(f"not a well-formed CSV table ({str(exc).strip()})", path=path) from None
    if caught or frame.shape[1] != len(header) or frame.isna().to_numpy().any():
        _check_field_counts(path, len(header), scan.rows)   # only files with a problem pay for this
    frame.columns = header
    return frame


@dataclass(frozen=True)
class _CsvScan:
    """What one pass over a CSV file's bytes finds before it is parsed: its header line, its
    number of data rows (trailing blank lines left out), its first and last data rows."""

    header: str
    rows: int
    first: bytes
    last: bytes
    size: int


_BLOCK = 1 << 20      # bytes read at a time by the scan: the file is never held whole


def _scan_csv(path: Path) -> _CsvScan:
    """One pass over the file in blocks: UTF-8, no NUL byte, not empty; the header, the row
    count and the first and last rows (:class:`_CsvScan`)."""
    decoder = codecs.getincrementaldecoder("utf-8-sig")()
    head, tail, newlines, trailing, offset = b"", b"", 0, 0, 0
    try:
        with open(path, "rb") as fh:
            while block := fh.read(_BLOCK):
                try:
                    decoder.decode(block)
                except UnicodeDecodeError as exc:
                    raise InputError(f"not UTF-8 text (byte {offset + exc.start}); expected a "
                                     "CSV table", path=path) from None
                if b"\x00" in block:
                    raise InputError("contains NUL bytes; expected a CSV text table", path=path)
                if head.count(b"\n") < 2 and len(head) < _BLOCK:
                    head += block[:_BLOCK]
                content = block.rstrip()
                if content:                      # the trailing whitespace starts after it
                    tail = (tail + content)[-_BLOCK:]
                    trailing = block[len(content):].count(b"\n")
                else:
                    trailing += block.count(b"\n")
                newlines += block.count(b"\n")
                offset += len(block)
            decoder.decode(b"", final=True)
    except UnicodeDecodeError:
        raise InputError(f"not UTF-8 text (the file ends inside a character, byte {offset}); "
                         "expected a CSV table", path=path) from None
    except OSError as exc:
        raise InputError(f"cannot read the file ({exc.strerror or exc})", path=path) from None
    if not tail:
        raise InputError("file is empty; expected a header line with the column names "
                         "(at least 't') and data rows", path=path)
    lines = head.removeprefix(b"\xef\xbb\xbf").split(b"\n", 2)
    rows = newlines - trailing                   # lines after the header, up to the last one
    return _CsvScan(header=lines[0].decode("utf-8", errors="replace"), rows=rows,
                    first=lines[1] if len(lines) > 1 else b"",
                    last=tail[tail.rfind(b"\n") + 1:], size=offset)


def _check_extent(scan: _CsvScan, header: list, path: Path) -> None:
    """Refuse a table with more than ``MAX_TABLE_ROWS`` rows, or whose first and last rows are
    more than ``MAX_RECORDING_S`` apart, before it is parsed (the rows counted by the scan, the
    two rows' ``t`` read alone)."""
    if scan.rows > MAX_TABLE_ROWS:
        raise InputError(f"the table has {scan.rows} rows ({size_text(scan.size)}), more than "
                         f"the {MAX_TABLE_ROWS} rows a recording may have; cut it to the part "
                         "to be used, or resample it", path=path)
    column = header.index("t")
    try:
        t0, t1 = (float(line.split(b",")[column]) for line in (scan.first, scan.last))
    except (ValueError, IndexError):
        return                                   # the full parse names the bad row
    if math.isfinite(t0) and math.isfinite(t1) and t1 - t0 > MAX_RECORDING_S:
        raise InputError(f"the recording spans {t1 - t0:.6g} s (t from {t0:.6g} to {t1:.6g} "
                         f"s), longer than the {MAX_RECORDING_S:g} s a recording may last; cut "
                         "it to the part to be used", path=path, field="t")


def write_recording_files(frame: pd.DataFrame, meta: Mapping, path: str | os.PathLike, *,
                          source: Path | None = None, overwrite: bool = False,
                          float_format: str | None = None) -> Path:
    """Write a table (``t`` first) and its sidecar atomically; return the table's path.

    Both files are written to temporary files beside their targets, flushed to disk, and only
    then renamed into place (table first), so a reader never sees half a file.

    Parameters
    ----------
    frame : pandas.DataFrame
        The table, with a column ``t``.
    meta : mapping
        The sidecar (see :func:`~quadtune.data.sidecar.sidecar_text`).
    path : path-like
        ``*.csv`` or ``*.parquet``; the sidecar goes beside it as ``*.toml``.
    source : pathlib.Path, optional
        The table the data were read from: it and its sidecar are never replaced.
    overwrite : bool
        Replace existing files.
    float_format : str, optional
        printf-style format for CSV floats (e.g. ``"%.7g"``); default: shortest exact repr.

    Raises
    ------
    InputError
        Unsupported suffix, a target that is the source, or existing files without
        ``overwrite``.
    """
    target = Path(path)
    suffix = target.suffix.lower()
    if suffix not in DATA_SUFFIXES:
        raise InputError(f"cannot save as '{target.suffix}', expected one of "
                         f"{', '.join(DATA_SUFFIXES)}", path=target)
    side = sidecar_path(target)
    if source is not None:
        sources = {_same_file_key(source), _same_file_key(sidecar_path(source))}
        for out in (target, side):
            if _same_file_key(out) in sources:
                raise InputError("refusing to overwrite the recording's own input file; "
                                 "save under another name", path=out)
    if not overwrite:
        for out in (target, side):
            if out.exists():
                raise InputError("file exists; pass overwrite=True to replace it", path=out,
                                 field="overwrite")
    frame = frame[["t"] + [c for c in frame.columns if c != "t"]]
    if suffix == ".csv":
        payload = frame.to_csv(index=False, lineterminator="\n",
                               float_format=float_format).encode("utf-8")
    else:
        buffer = io.BytesIO()
        try:
            frame.to_parquet(buffer, index=False)
        except ImportError as exc:
            raise InputError(f"writing Parquet needs pyarrow ({exc}); save as .csv or "
                             "`pip install pyarrow`", path=target) from None
        payload = buffer.getvalue()
    side_text = sidecar_text(meta)
    # the inner context renames first: the table, then the sidecar
    with atomic_path(side) as side_tmp, atomic_path(target) as data_tmp:
        data_tmp.write_bytes(payload)
        side_tmp.write_bytes(side_text.encode("utf-8"))
    return target


def _same_file_key(path: Path):
    return os.path.normcase(os.path.abspath(os.path.realpath(path)))


def _read_header(text: str, path: Path) -> list[str]:
    first_line = text.splitlines()[0] if text.splitlines() else ""
    try:
        header = next(csv.reader([first_line]))
    except (csv.Error, StopIteration) as exc:
        raise InputError(f"cannot read the header line ({exc})", path=path, row=1) from None
    header = [h.strip() for h in header]
    for k, name in enumerate(header, start=1):
        if not name:
            raise InputError(f"column {k} of the header has no name", path=path, row=1)
    seen = set()
    for name in header:
        if name in seen:
            raise InputError(f"column name '{name}' appears twice in the header", path=path,
                             field=name, row=1)
        seen.add(name)
    return header


def _check_field_counts(path: Path, expected: int, rows: int) -> None:
    """Raise for the first line (of the header and ``rows`` data rows) whose number of fields
    differs from the header's."""
    with open(path, encoding="utf-8-sig", newline="") as fh:
        for line, fields in enumerate(csv.reader(fh), start=1):
            if line > rows + 1:
                return
            if len(fields) == expected:
                continue
            found = "an empty line" if not fields else f"{len(fields)} field(s)"
            raise InputError(f"expected {expected} comma-separated fields as in the header, "
                             f"found {found}", path=path, row=line)
