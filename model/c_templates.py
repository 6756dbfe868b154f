"""The hand-written C around CasADi's generated functions, as Jinja2 templates of C files
(``templates/*.j2``), and the one table of each work array's layout.

A loop function receives one ``casadi_real`` work array ``w`` from CasADi and cuts it into
slots (the states it keeps, the held values, the sub-functions' own work). A
:class:`WorkLayout` lists those slots once: the macro ``carve`` of
``templates/casadi_external.c.j2`` renders the C pointer set-up from it, and the macro
``external`` the size that the library's ``<fn>_work`` reports to CasADi
(:attr:`WorkLayout.size`), so the two cannot disagree.

A checking build compiled with ``-DQT_GUARD=<n> -fsanitize=address`` leaves ``n`` entries
before every slot (but the first and the empty ones) and poisons them, so that a slot written
past its end is reported by AddressSanitizer (``templates/work_layout.h.j2``;
tests/test_c_templates.py). Without ``QT_GUARD`` the macros add 0: the production code is the
same arithmetic.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

__all__ = ["Slot", "WorkLayout", "render", "environment", "TEMPLATES", "max_sizes"]

TEMPLATES = Path(__file__).with_name("templates")
"""Folder of the C templates (package data of quadtune.model)."""


@dataclass(frozen=True)
class Slot:
    """One slot of a work array.

    Attributes
    ----------
    name : str
        The C pointer to the slot's first entry.
    size : int
        Entries [casadi_real].
    guards : int
        Guard gaps inside the slot (a slot that a callee cuts into a :class:`WorkLayout` of
        its own; 0 for a plain array).
    """

    name: str
    size: int
    guards: int = 0


@dataclass(frozen=True)
class WorkLayout:
    """Consecutive slots of a ``casadi_real`` work array, in order.

    Attributes
    ----------
    slots : tuple of Slot
    """

    slots: tuple

    def __post_init__(self):
        names = [s.name for s in self.slots]
        if len(set(names)) != len(names):
            raise ValueError(f"work layout: slot names must differ, got {names}")

    @classmethod
    def of(cls, *entries) -> WorkLayout:
        """A layout from ``(name, size)`` pairs; a size may be a :class:`WorkLayout` (a slot
        that a callee cuts up in turn)."""
        slots = []
        for name, size in entries:
            if isinstance(size, WorkLayout):
                slots.append(Slot(name, size.size, size.guards))
            else:
                slots.append(Slot(name, int(size)))
        return cls(tuple(slots))

    @property
    def size(self) -> int:
        """Entries of the whole array [casadi_real] (without the checking build's guards)."""
        return sum(s.size for s in self.slots)

    @property
    def guards(self) -> int:
        """Guard gaps of the checking build: one before every slot but the first and the empty
        ones (so that the data end where the layout ends, and a slot that holds this layout
        one entry short is reported), and the slots' own."""
        return (sum(1 for s in self.slots[1:] if s.size or s.guards)
                + sum(s.guards for s in self.slots))

    def resized(self, name: str, size: int) -> WorkLayout:
        """The same layout with slot ``name`` of ``size`` entries (e.g. a deliberately wrong
        one, to check that the checking build reports it)."""
        if name not in {s.name for s in self.slots}:
            raise KeyError(f"no slot {name!r} in {[s.name for s in self.slots]}")
        return WorkLayout(tuple(Slot(s.name, size, s.guards) if s.name == name else s
                                for s in self.slots))


def max_sizes(functions) -> tuple[int, int, int, int]:
    """The largest work sizes of CasADi functions: what a caller that runs them one after the
    other on the same arrays must provide.

    Parameters
    ----------
    functions : iterable of casadi.Function

    Returns
    -------
    tuple of int
        ``(sz_arg, sz_res, sz_iw, sz_w)``: pointers to inputs and outputs, integer and
        ``casadi_real`` work entries.
    """
    functions = list(functions)
    return (max(f.sz_arg() for f in functions), max(f.sz_res() for f in functions),
            max(f.sz_iw() for f in functions), max(f.sz_w() for f in functions))


@lru_cache(maxsize=1)
def environment():
    """The Jinja2 environment of the C templates (``jinja2.StrictUndefined``: a missing value
    is an error, not an empty string in the C)."""
    import jinja2

    # Jinja's own delimiters: C never opens an expression with "{{" or "{%" (the templates
    # write nested initialisers as "{ {"); block tags on their own lines leave no trace
    return jinja2.Environment(loader=jinja2.FileSystemLoader(str(TEMPLATES)),
                              undefined=jinja2.StrictUndefined, keep_trailing_newline=True,
                              trim_blocks=True, lstrip_blocks=True, autoescape=False)


def render(template: str, **context) -> str:
    """C source from a template.

    Parameters
    ----------
    template : str
        A file name in ``templates/``.
    **context
        The template's values (C identifiers, numbers, :class:`WorkLayout` tables; not
        escaped). A value the template uses but ``context`` lacks raises
        ``jinja2.UndefinedError``.

    Returns
    -------
    str
    """
    return environment().get_template(template).render(**context)
