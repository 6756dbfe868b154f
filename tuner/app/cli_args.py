"""Argument helpers shared by the ``quadtune`` commands (:mod:`quadtune.app.cli` and
:mod:`quadtune.app.cli_stand`): free and fixed parameters, lists of numbers."""

from __future__ import annotations

from quadtune.model import InputError

__all__ = ["FREE_HELP", "add_fit_args", "parse_fixed", "parse_free", "parse_floats"]

FREE_HELP = ("comma-separated: ixx, iyy, izz, inertia_scale, c_m, tau_motor, delay, tema_alpha, "
             "gain_1..4, offset_1..4 (default: ixx,iyy,izz,tau_motor,delay)")


def add_fit_args(p, *, free_help: str, fix_help: str) -> None:
    """The options of ``fit``, ``tune`` and ``check``: nominal vehicle, free and fixed
    parameters."""
    p.add_argument("--vehicle", help="nominal vehicle TOML (default: the sidecar's)")
    p.add_argument("--free", help=free_help)
    p.add_argument("--fix", action="append", metavar="NAME=VALUE", help=fix_help)


def parse_fixed(items) -> dict:
    """``--fix NAME=VALUE`` (repeatable) as a dict of floats [SI]."""
    out = {}
    for item in items or ():
        key, sep, value = item.partition("=")
        try:
            out[key.strip()] = float(value)
        except ValueError:
            sep = ""
        if not sep:
            raise InputError(f"expected NAME=VALUE (SI units), got '{item}'", field="--fix")
    return out


def parse_free(text):
    """``--free``: the names, or None for the fit's default."""
    return None if text is None else [n.strip() for n in text.split(",") if n.strip()]


def parse_floats(text, flag: str, count) -> tuple | None:
    """``A,B,...`` as floats (``count``: the numbers allowed), or None for None."""
    if text is None:
        return None
    try:
        values = tuple(float(v) for v in text.split(","))
    except ValueError:
        values = ()
    if len(values) not in count:
        raise InputError(f"expected {' or '.join(str(c) for c in count)} comma-separated "
                         f"numbers, got '{text}'", field=flag)
    return values
