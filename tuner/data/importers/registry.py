"""The registry of log importers, and :func:`detect_kind` / :func:`import_log` dispatching on it.

Each importer module describes itself with an :class:`Importer` and calls :func:`register` when it
is imported; this module knows no format by name. See the package docstring
(:mod:`quadtune.data.importers`) for the template of a new importer.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from quadtune.model.errors import InputError, known_keywords

from quadtune.data.defaults import MAX_LOG_BYTES
from quadtune.data.inputs import require_file, require_size

__all__ = ["Importer", "check_input_file", "detect_kind", "get_importer", "import_log",
           "importers", "kinds", "read_head", "register", "require_magic"]


@dataclass(frozen=True, kw_only=True)
class Importer:
    """One log format: how to recognise a file of it and how to read and convert it.

    Attributes
    ----------
    kind : str
        Short name (``"px4"``), the ``kind`` argument of :func:`import_log`.
    description : str
        The format as a user would name it, with its suffix, for messages:
        ``"a PX4 ULog (.ulg)"``.
    suffixes : tuple of str
        File suffixes of the format, lower case with the dot (``(".ulg",)``).
    read : callable
        ``read(path) -> object``: the reader for scripts (a Recording, or the format's result
        object).
    convert : callable
        ``convert(path, out_dir, *, overwrite) -> list[Path]``: write canonical CSV + TOML files
        into the existing folder ``out_dir``; returns the CSV files.
    magic : bytes, optional
        First bytes of every file of the format; detection by content uses it first.
    content : str
        What a file of the format is called in "not a ..." messages (``"ULog file"``); needed
        with ``magic``.
    sniff : callable, optional
        ``sniff(path) -> bool`` for formats without magic bytes (text exports); asked only for
        files with one of :attr:`suffixes`, after every importer's magic bytes.
    """

    kind: str
    description: str
    suffixes: tuple[str, ...]
    read: Callable[..., object]
    convert: Callable[..., list[Path]]
    magic: bytes | None = None
    content: str = ""
    sniff: Callable[[Path], bool] | None = None

    def __post_init__(self):
        if self.magic is None and self.sniff is None:
            raise ValueError(f"importer {self.kind!r} needs magic bytes or a sniff function")
        if self.magic is not None and not self.content:
            raise ValueError(f"importer {self.kind!r} has magic bytes but no content name")


_REGISTRY: dict[str, Importer] = {}


def register(importer: Importer) -> Importer:
    """Add ``importer`` to the registry (detection asks importers in registration order).

    Returns
    -------
    Importer
        ``importer``, so that a module may keep it as a constant.

    Raises
    ------
    ValueError
        If another importer has the same kind.
    """
    known = _REGISTRY.get(importer.kind)
    if known is not None and known != importer:
        raise ValueError(f"an importer of kind {importer.kind!r} is registered already")
    _REGISTRY[importer.kind] = importer
    return importer


def importers() -> tuple[Importer, ...]:
    """The registered importers, in registration order."""
    return tuple(_REGISTRY.values())


def kinds() -> tuple[str, ...]:
    """The kinds :func:`import_log` understands, in registration order."""
    return tuple(_REGISTRY)


def get_importer(kind: str) -> Importer:
    """The importer of ``kind``.

    Raises
    ------
    InputError
        With ``field="kind"`` for an unknown kind.
    """
    if kind not in _REGISTRY:
        raise InputError(f"unknown log kind {kind!r}, expected one of {', '.join(_REGISTRY)}",
                         field="kind")
    return _REGISTRY[kind]


def check_input_file(path: Path) -> None:
    """Raise :class:`InputError` unless ``path`` is an existing regular file (a log) of at most
    :data:`~quadtune.data.defaults.MAX_LOG_BYTES`."""
    require_file(path, "a log file")
    require_size(path, MAX_LOG_BYTES, "a log file")


def read_head(path: Path, length: int) -> bytes:
    """The first ``length`` bytes of the regular file ``path``.

    Raises
    ------
    InputError
        If it is not a regular file (:func:`check_input_file`) or cannot be read
        (permissions, I/O error), naming the file and the reason.
    """
    check_input_file(path)
    try:
        with open(path, "rb") as handle:
            return handle.read(length)
    except OSError as exc:
        raise InputError(f"cannot read the file ({exc.strerror or exc})", path=path) from None


def require_magic(path: Path, magic: bytes, what: str) -> None:
    """Raise :class:`InputError` unless ``path`` is a file that starts with ``magic``.

    Parameters
    ----------
    path : pathlib.Path
    magic : bytes
        The format's first bytes.
    what : str
        The format's name in the message (``"ULog file"`` -> "not a ULog file").
    """
    head = read_head(path, len(magic))
    if head != magic:
        raise InputError(f"not a {what}: expected it to start with {magic!r}, found {head!r}",
                         path=path)


def detect_kind(path: str | os.PathLike) -> str:
    """The kind of a log file, from its first bytes and then its extension.

    Magic bytes first (every importer's), then the content test (``sniff``) of importers whose
    suffix the file has: ``.ulg`` / ULog magic -> ``"px4"``; ``.bbl``, ``.bfl`` (any case) /
    blackbox header -> ``"betaflight"``; ``.csv`` with RCbenchmark headers -> ``"rcbench"``.

    Raises
    ------
    InputError
        If the file is missing or of no registered kind.
    """
    path = Path(path)
    registered = importers()
    length = max((len(imp.magic) for imp in registered if imp.magic), default=0)
    head = read_head(path, length)
    for imp in registered:
        if imp.magic is not None and head.startswith(imp.magic):
            return imp.kind
    suffix = path.suffix.lower()
    for imp in registered:
        if imp.sniff is not None and suffix in imp.suffixes and imp.sniff(path):
            return imp.kind
    for imp in registered:
        if imp.magic is not None and suffix in imp.suffixes:
            raise InputError(f"the extension says a {imp.content} but the content does not "
                             f"(first bytes {head[:16]!r})", path=path)
    names = [imp.description for imp in registered]
    expected = names[0] if len(names) < 2 else f"{', '.join(names[:-1])} or {names[-1]}"
    raise InputError(f"unknown log kind: expected {expected}", path=path)


@known_keywords
def import_log(path: str | os.PathLike, out_dir: str | os.PathLike, *, kind: str | None = None,
               overwrite: bool = False) -> list[Path]:
    """Convert a log into canonical CSV + TOML sidecar files in ``out_dir``.

    Parameters
    ----------
    path : path-like
        The log: PX4 ``.ulg``, Betaflight ``.bbl`` / ``.bfl``, RCbenchmark ``.csv`` (any
        registered kind).
    out_dir : path-like
        Folder for the output (created if missing). Output names: ``<stem>.csv`` for PX4 and
        RCbenchmark, ``<stem>_s<NN>.csv`` per Betaflight session.
    kind : str, optional
        One of :func:`kinds` (``"px4"``, ``"betaflight"``, ``"rcbench"``); skips detection
        (:func:`detect_kind`).
    overwrite : bool
        Replace existing output files.

    Returns
    -------
    list of pathlib.Path
        The CSV files written (each with its ``.toml`` sidecar). Betaflight sessions that do not
        decode are logged as warnings and listed in every sidecar's
        ``recording.skipped_sessions``.

    Raises
    ------
    InputError
        Unknown kind, unreadable log, existing outputs without ``overwrite``, or a Betaflight file
        in which no session decodes.
    """
    path = Path(path)
    out_dir = Path(out_dir)
    importer = get_importer(detect_kind(path) if kind is None else kind)
    check_input_file(path)
    if out_dir.exists() and not out_dir.is_dir():
        raise InputError("the output folder is an existing file; give a folder",
                         path=out_dir, field="out_dir")
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise InputError(f"cannot create the output folder ({exc.strerror or exc})",
                         path=out_dir, field="out_dir") from None
    return importer.convert(path, out_dir, overwrite=overwrite)
