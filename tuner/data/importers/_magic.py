"""The check every binary log reader makes first."""

from __future__ import annotations

from pathlib import Path

from quadtune.model import InputError


def require_magic(path: Path, magic: bytes, what: str) -> None:
    """Raise :class:`InputError` unless ``path`` is a file that starts with ``magic``."""
    if not path.is_file():
        raise InputError("file not found", path=path)
    with open(path, "rb") as handle:
        head = handle.read(len(magic))
    if head != magic:
        raise InputError(f"not a {what}: expected it to start with {magic!r}, found {head!r}",
                         path=path)
