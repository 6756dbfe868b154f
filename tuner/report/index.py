"""The batch index page (``index.html``): one row per group with a link to its report."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from quadtune.data.atomic import write_text
from quadtune.report.html import render

__all__ = ["IndexRow", "IndexFailure", "IndexIgnored", "render_index", "write_index", "IndexPair"]


@dataclass(kw_only=True)
class IndexRow:
    """One group of a batch.

    Attributes
    ----------
    name : str
        Group name (the link text).
    status : str
        ``tuned``, ``identified``, ``refused``, ``failed`` (also the row's CSS class).
    link : str or None
        Relative href of the group's report (or folder, or PNG); None: no link.
    n_recordings : int
    objective_before, objective_after, ratio : float or None
        The objective before and after, and their ratio (shown as ``a -> b (r x)``).
    safe, improved : bool or None
        Shown as yes / no / -.
    note : str
    """

    name: str
    status: str
    link: str | None = None
    n_recordings: int = 0
    objective_before: float | None = None
    objective_after: float | None = None
    ratio: float | None = None
    safe: bool | None = None
    improved: bool | None = None
    note: str = ""


@dataclass(kw_only=True)
class IndexFailure:
    """A failure of a group or of one of its recordings (``recording`` None: the group)."""

    group: str
    recording: str | None
    reason: str


@dataclass(kw_only=True)
class IndexIgnored:
    """A file in the input folder that is not a recording, and why."""

    path: str
    reason: str


@dataclass(kw_only=True)
class IndexPair:
    """A before/after pair of one craft's flight logs (``link``: its page)."""

    name: str
    link: str
    status: str
    agree: bool | None
    reason: str


def render_index(*, in_dir, rows, failures=(), ignored=(), n_skipped: int = 0,
                 wall_time_s: float = 0.0, workers: str = "", version: str = "",
                 pairs=()) -> str:
    """The batch index page as HTML (self-contained, the reports' base layout).

    Parameters
    ----------
    in_dir : str or os.PathLike
        The batch's input folder (shown).
    rows : sequence of IndexRow
    failures : sequence of IndexFailure
    ignored : sequence of IndexIgnored
    n_skipped : int
        Groups kept from an earlier run.
    wall_time_s : float
        Wall time of the batch [s].
    workers : str
        How it ran (e.g. ``"2 processes"``).
    version : str
        quadtune's version.
    pairs : sequence of IndexPair
        Before/after pairs of flight logs.
    """
    return render("index.html", title=f"quadtune batch: {in_dir}", heading="quadtune batch",
                  in_dir=str(in_dir), rows=list(rows), failures=list(failures),
                  ignored=list(ignored), n_skipped=n_skipped, wall_time_s=float(wall_time_s),
                  workers=workers, version=version, pairs=list(pairs))


def write_index(path, **kwargs) -> Path:
    """:func:`render_index` (same keyword arguments) written atomically to ``path``."""
    return write_text(Path(path), render_index(**kwargs))
