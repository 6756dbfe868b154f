"""Argument helpers shared by the ``quadtune`` commands (:mod:`quadtune.app.cli` and
:mod:`quadtune.app.cli_stand`): free and fixed parameters, lists of numbers."""

from __future__ import annotations

import math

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
    """``--fix NAME=VALUE`` (repeatable) as a dict of finite floats [SI], each a parameter the
    fit knows."""
    from quadtune.identify.defaults import FREE_PARAMETERS

    out = {}
    for item in items or ():
        key, sep, value = item.partition("=")
        key = key.strip()
        try:
            out[key] = float(value)
        except ValueError:
            sep = ""
        if not sep or not math.isfinite(out[key]):
            raise InputError(f"expected NAME=VALUE with a finite value (SI units), got '{item}'",
                             field="--fix")
        if key not in FREE_PARAMETERS:
            raise InputError(f"unknown parameter '{key}', expected one of "
                             f"{', '.join(FREE_PARAMETERS)}", field="--fix")
    return out


def parse_free(text):
    """``--free``: the names (each a parameter the fit knows), or None for the fit's default."""
    from quadtune.identify.defaults import FREE_PARAMETERS

    if text is None:
        return None
    names = [n.strip() for n in text.split(",") if n.strip()]
    unknown = [n for n in names if n not in FREE_PARAMETERS]
    if unknown or not names:
        raise InputError(f"unknown parameter(s) {unknown or [text]}, expected some of "
                         f"{', '.join(FREE_PARAMETERS)}", field="--free")
    return names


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
