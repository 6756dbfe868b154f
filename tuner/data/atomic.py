"""Atomic file output: write beside the target, flush to disk, rename over it, flush the folder.

Every writer of the package goes through :func:`atomic_path`, the one implementation: a reader
sees the old file or the new one, never half of one, and after a crash the rename is either on
disk with the new contents or not at all.
"""

from __future__ import annotations

import os
import tempfile
from contextlib import contextmanager
from pathlib import Path

__all__ = ["atomic_path", "write_text", "write_bytes", "save_figure"]


@contextmanager
def atomic_path(target, suffix: str | None = None):
    """Yield a temporary path in ``target``'s folder; on success move it onto ``target``.

    The temporary file is flushed to disk (``fsync``) before it is renamed onto ``target``, and
    the folder after the rename, so the new name survives a crash. A failure (exception) removes
    the temporary file and leaves ``target`` as it was.

    Parameters
    ----------
    target : path-like
        The file to write; its folder is created if missing.
    suffix : str, optional
        Suffix of the temporary file (default: ``target``'s), for writers that choose the format
        by suffix.
    """
    target = Path(target)
    target.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{target.name}.", suffix=suffix or target.suffix,
                               dir=target.parent)
    os.close(fd)
    os.chmod(tmp, 0o666 & ~_umask())  # mkstemp makes 0600; give the usual permissions
    try:
        yield Path(tmp)
        _fsync_file(tmp)
        os.replace(tmp, target)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise
    _fsync_folder(target.parent)


def _fsync_file(path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _fsync_folder(folder: Path) -> None:
    """Flush a folder's entries (the rename). Best effort: the file is already in place, and
    some systems cannot open (Windows) or flush (some network file systems) a folder."""
    if not hasattr(os, "O_DIRECTORY"):
        return
    try:
        fd = os.open(folder, os.O_RDONLY | os.O_DIRECTORY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def write_text(target, text: str) -> Path:
    """Write ``text`` (UTF-8) to ``target`` atomically; return ``target`` as a Path."""
    with atomic_path(target) as tmp:
        tmp.write_text(text, encoding="utf-8")
    return Path(target)


def write_bytes(target, data: bytes) -> Path:
    """Write ``data`` to ``target`` atomically; return ``target`` as a Path."""
    with atomic_path(target) as tmp:
        tmp.write_bytes(data)
    return Path(target)


def save_figure(fig, path=None, dpi: int = 110):
    """Tight layout; write ``fig`` as PNG atomically when ``path`` is given (figures are
    :class:`matplotlib.figure.Figure` objects outside pyplot: nothing to close).

    Parameters
    ----------
    fig : matplotlib.figure.Figure
    path : path-like, optional
        The PNG file.
    dpi : int
        Resolution [dots per inch].

    Returns
    -------
    matplotlib.figure.Figure
        ``fig``.
    """
    fig.tight_layout()
    if path is not None:
        with atomic_path(path) as tmp:
            fig.savefig(tmp, dpi=dpi, format="png")
    return fig
