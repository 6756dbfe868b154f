"""The face documents itself: every public function and method reachable from
``quadtune.__all__`` has a numpydoc docstring whose "Parameters" section names each of its
parameters (as python-control checks its own docstrings).

Names whose modules belong to other rooms and are not documented yet are listed in
``UNDOCUMENTED``; the test fails when one of them becomes documented (take it off the list) as
well as when a new gap appears.
"""

from __future__ import annotations

import inspect
import re

import pytest

import quadtune as qt

# "qualified name" -> the parameters its docstring does not document yet
UNDOCUMENTED: dict[str, set] = {}

_SECTION = re.compile(r"^(\w[\w ]*)\n-{3,}\s*$", re.M)
_ENTRY = re.compile(r"^(\*{0,2}[A-Za-z_][\w, *]*?)\s*(?::.*)?$")


def sections(doc: str) -> dict:
    """numpydoc sections of a docstring: title -> body text."""
    doc = inspect.cleandoc(doc or "")
    marks = list(_SECTION.finditer(doc))
    return {m.group(1).strip(): doc[m.end():(marks[k + 1].start() if k + 1 < len(marks) else len(doc))]
            for k, m in enumerate(marks)}


def documented(body: str) -> set:
    """Names an entry list documents: the unindented lines ``name : type`` or ``a, b : type``."""
    names = set()
    for line in body.splitlines():
        if not line or line[0].isspace():
            continue
        m = _ENTRY.match(line.strip())
        if m:
            names |= {n.strip().lstrip("*") for n in m.group(1).split(",") if n.strip()}
    return names


def parameters(func) -> list:
    """The parameters a caller passes (not self/cls, not *args/**kwargs)."""
    try:
        sig = inspect.signature(func)
    except (TypeError, ValueError):
        return []
    return [p.name for p in sig.parameters.values()
            if p.name not in ("self", "cls") and p.kind not in (p.VAR_POSITIONAL, p.VAR_KEYWORD)]


def public_callables():
    """(qualified name, callable, whether it is a class constructor) of the face."""
    out = []
    for name in qt.__all__:
        if name.startswith("_"):
            continue
        obj = getattr(qt, name)
        if inspect.isclass(obj):
            if issubclass(obj, BaseException):
                continue
            out.append((name, obj, True))
            for attr, member in vars(obj).items():
                if attr.startswith("_"):
                    continue
                if isinstance(member, (classmethod, staticmethod)):
                    member = member.__func__
                if inspect.isfunction(member):
                    out.append((f"{name}.{attr}", member, False))
        elif callable(obj):
            out.append((name, obj, False))
    return out


def missing_parameters(func, is_class: bool) -> set:
    """Parameters of ``func`` its docstring does not document."""
    if is_class:
        params = parameters(func)
        doc = sections(func.__doc__)
        names = documented(doc.get("Parameters", "")) | documented(doc.get("Attributes", ""))
    else:
        params = parameters(func)
        names = documented(sections(func.__doc__).get("Parameters", ""))
    return set(params) - names


CALLABLES = public_callables()


def test_the_face_has_public_callables():
    names = {n for n, _, _ in CALLABLES}
    for verb in ("fit", "tune", "load_recording", "load_vehicle", "write_report", "batch",
                 "TuneSpec.with_payload", "FitResult.simulate", "TuneResult.to_pandas"):
        assert verb in names


@pytest.mark.parametrize("qualname, func, is_class", CALLABLES, ids=[c[0] for c in CALLABLES])
def test_every_parameter_is_documented(qualname, func, is_class):
    assert func.__doc__, f"{qualname} has no docstring"
    missing = missing_parameters(func, is_class)
    known = UNDOCUMENTED.get(qualname, set())
    assert missing <= known, f"{qualname}: parameters not in its docstring: {sorted(missing - known)}"
    assert known <= missing, (f"{qualname}: {sorted(known - missing)} are documented now; "
                              "take them off UNDOCUMENTED")


def test_the_parser_sees_a_missing_parameter():
    def documented_one(a, b):
        """Do something.

        Parameters
        ----------
        a : float
            Documented [m].
        """

    def documented_both(a, b):
        """Do something.

        Parameters
        ----------
        a, b : float
            Both [m].
        """
    assert missing_parameters(documented_one, False) == {"b"}
    assert missing_parameters(documented_both, False) == set()
