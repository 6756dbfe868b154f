"""What an input file must be before it is read: a regular file (a FIFO would block the read),
within the size limit of its kind (:mod:`quadtune.data.defaults`), and for small text files
UTF-8. Every refusal is one :class:`~quadtune.model.errors.InputError` naming the file.
"""

from __future__ import annotations

import os
from pathlib import Path

from quadtune.model.errors import ArgumentError, InputError

from quadtune.data.defaults import MAX_TEXT_BYTES

__all__ = ["read_text", "require_file", "require_size", "size_text"]


def require_file(path: Path, what: str) -> None:
    """Raise :class:`InputError` unless ``path`` is an existing regular file.

    Missing, a folder, and a special file (a FIFO, device or socket, whose reading may block)
    are told apart in the message; ``what`` says what was expected ("a log file").
    """
    path = Path(path)
    if path.is_file():
        return
    if path.is_dir():
        raise InputError(f"is a folder; expected {what}", path=path)
    if path.exists():
        raise InputError(f"not a regular file (a FIFO, device or socket); expected {what}",
                         path=path)
    raise InputError("file not found", path=path)


def size_text(n_bytes: float) -> str:
    """A file size in words: ``"615 MB"``, ``"1 MiB"`` style (powers of 1024, one decimal below 10)."""
    for unit, scale in (("GiB", 2 ** 30), ("MiB", 2 ** 20), ("kiB", 2 ** 10)):
        if n_bytes >= scale:
            value = n_bytes / scale
            return f"{value:.1f} {unit}" if value < 10 else f"{value:.0f} {unit}"
    return f"{int(n_bytes)} bytes"


def require_size(path: Path, limit: int, what: str) -> int:
    """The size of the regular file ``path`` [bytes], refused above ``limit``.

    Parameters
    ----------
    path : pathlib.Path
    limit : int
        The largest size of this kind of input [bytes] (:mod:`quadtune.data.defaults`).
    what : str
        The kind of input, for the message (``"a recording table"``).

    Raises
    ------
    InputError
        Larger than ``limit``: one line naming the file, its size and the limit.
    """
    size = Path(path).stat().st_size
    if size > limit:
        raise InputError(f"the file is {size_text(size)} ({size} bytes), larger than the "
                         f"{size_text(limit)} limit for {what}; split it or cut it to the "
                         "part to be used", path=path)
    return size


def read_text(path, what: str, *, limit: int = MAX_TEXT_BYTES, errors: str = "strict") -> str:
    """The text of a small file (a TOML sidecar or spec, a parameter file) as UTF-8.

    Parameters
    ----------
    path : path-like
    what : str
        What the file should be, for the messages (``"a tuning spec TOML file"``).
    limit : int
        Largest size [bytes] (:data:`~quadtune.data.defaults.MAX_TEXT_BYTES`).
    errors : str
        ``"strict"``: bytes that are not UTF-8 are an error; ``"replace"``: replaced.

    Raises
    ------
    InputError
        Not a regular file, larger than ``limit``, unreadable, or not UTF-8 text.
    """
    if not isinstance(path, (str, os.PathLike)):
        raise ArgumentError(f"expected the path of {what}, got {type(path).__name__}",
                            field="path")
    path = Path(path)
    require_file(path, what)
    require_size(path, limit, what)
    try:
        raw = path.read_bytes()
    except OSError as exc:
        raise InputError(f"cannot read the file ({exc.strerror or exc}); expected {what}",
                         path=path) from None
    try:
        return raw.decode("utf-8", errors=errors)
    except UnicodeDecodeError as exc:
        raise InputError(f"not UTF-8 text (byte {exc.start} is 0x{raw[exc.start]:02x}); "
                         f"expected {what}", path=path) from None
