"""Error types shared by every part of quadtune.

The CLI turns any :class:`QuadtuneError` into a one-line message and a non-zero exit code;
everything else is a bug and keeps its traceback.
"""

from __future__ import annotations

import functools
import inspect


class QuadtuneError(Exception):
    """Base class of the errors quadtune reports to its users."""


class InputError(QuadtuneError, ValueError):
    """Bad input: a file, a field or a value that is not what was expected.

    Parameters
    ----------
    message : str
        What was expected and what was found.
    path : str or os.PathLike, optional
        The file the value came from.
    field : str, optional
        The field, column or option concerned (dotted for nested TOML tables).
    row : int, optional
        The data row (1-based, as a spreadsheet shows it) where the problem was found.
    """

    def __init__(self, message, *, path=None, field=None, row=None):
        self.path = None if path is None else str(path)
        self.field = field
        self.row = row
        self.message = message
        super().__init__(self._format())

    def _format(self) -> str:
        where = []
        if self.path:
            where.append(self.path)
        if self.field:
            where.append(f"field '{self.field}'")
        if self.row is not None:
            where.append(f"row {self.row}")
        return (": ".join([", ".join(where), self.message]) if where else self.message)


class ArgumentError(InputError, TypeError):
    """A call with an argument the function does not take, or of a type it does not take: an
    :class:`InputError` that is also a :class:`TypeError` (Python's own error for such calls),
    naming the argument and what is allowed (the valid keyword arguments, the types)."""


class NumericalError(QuadtuneError, RuntimeError):
    """A solver did not converge, a simulation diverged or a result failed its checks."""


def known_keywords(target):
    """Make a function or class (a dataclass) refuse arguments it does not take with an
    :class:`ArgumentError` that lists the ones it takes (Python's own TypeError names only the
    wrong one).

    Parameters
    ----------
    target : function or class
        A class gets its ``__init__`` checked.

    Returns
    -------
    The function wrapped, or the class with its ``__init__`` wrapped.
    """
    func = target.__init__ if isinstance(target, type) else target
    signature = inspect.signature(func)
    names = [n for n, p in signature.parameters.items() if n != "self"
             and p.kind in (p.POSITIONAL_OR_KEYWORD, p.KEYWORD_ONLY)]

    open_ended = any(p.kind == p.VAR_KEYWORD for p in signature.parameters.values())

    @functools.wraps(func)
    def checked(*args, **kwargs):
        unknown = [] if open_ended else sorted(set(kwargs) - set(names))
        if unknown:
            raise ArgumentError(f"unknown argument(s) {unknown}; {target.__qualname__} takes "
                                f"{names}", field=unknown[0])
        try:
            signature.bind(*args, **kwargs)
        except TypeError as exc:
            raise ArgumentError(f"{exc}; {target.__qualname__} takes {names}") from None
        return func(*args, **kwargs)

    if isinstance(target, type):
        target.__init__ = checked
        return target
    return checked
