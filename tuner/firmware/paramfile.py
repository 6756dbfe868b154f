"""The text of a parameter file: written FLASH or DO NOT FLASH, and read back.

A flashable file is what its firmware loads (Betaflight's CLI ending in ``save``, QGroundControl's
``.params``, PX4's ``param set`` script ending in ``param save``, ArduPilot's ``.param``). A DO NOT
FLASH file holds the same values but cannot be pasted or loaded into effect: it starts with
:data:`NOT_FLASHABLE_BANNER`, every setting is behind :data:`DISABLED_PREFIX` (a comment to every
one of those tools), there is no save, and its name says so (:func:`not_flashable_name`). The
readers recover its values (:func:`enabled_line`), so that a report can say what it holds.
"""

from __future__ import annotations

from pathlib import Path

from quadtune.model import InputError

from quadtune.data.inputs import read_text

__all__ = ["DISABLED_PREFIX", "NOT_FLASHABLE_BANNER", "not_flashable_name", "render_lines",
           "enabled_line", "read_parameter_text", "read_key_value_file"]

DISABLED_PREFIX = "# [DO NOT FLASH] "
"""What a DO NOT FLASH file puts before each of its settings: a comment to the firmware's CLI,
QGroundControl, nsh, Mission Planner and MAVProxy alike (they skip lines that start with ``#``),
so that pasting or loading the file changes nothing; :func:`enabled_line` reads it back."""
NOT_FLASHABLE_BANNER = ("DO NOT FLASH: not to be loaded into a flight controller. Every setting "
                        f"below is commented out ('{DISABLED_PREFIX.strip()}'), and there is no "
                        "save: pasted or loaded, this file changes nothing")
"""The first line of a DO NOT FLASH file."""
_NOT_FLASHABLE_TAG = "DO_NOT_FLASH"


def not_flashable_name(file_name: str) -> str:
    """The name of a DO NOT FLASH file: ``betaflight_cli.txt`` -> ``betaflight_cli.DO_NOT_FLASH.txt``.

    Parameters
    ----------
    file_name : str
        The name of the file when it may be flashed.
    """
    stem, dot, suffix = file_name.rpartition(".")
    return f"{stem}.{_NOT_FLASHABLE_TAG}.{suffix}" if dot else f"{file_name}.{_NOT_FLASHABLE_TAG}"


def render_lines(header, instructions, body, flashable: bool, closing=()) -> list:
    """The lines of a parameter file: the header and instructions as ``#`` comments, the
    settings, and the ``closing`` commands (Betaflight's ``save``, PX4's ``param save``).

    A file that is not flashable starts with :data:`NOT_FLASHABLE_BANNER`, has every setting
    behind :data:`DISABLED_PREFIX` and no closing command: nothing in it takes effect.

    Parameters
    ----------
    header, instructions : sequence of str
        Comment lines (without the ``#``).
    body : sequence of str
        The settings, one command or ``NAME VALUE`` line each.
    flashable : bool
    closing : sequence of str
        Commands after the settings, only in a flashable file.
    """
    lines = [] if flashable else [f"# {NOT_FLASHABLE_BANNER}"]
    lines += [f"# {h}" for h in (*header, *instructions)]
    lines += list(body) if flashable else [DISABLED_PREFIX + b for b in body]
    return lines + (list(closing) if flashable else [])


def enabled_line(line: str) -> str:
    """``line`` stripped, with the :data:`DISABLED_PREFIX` of a DO NOT FLASH file's setting
    removed (the readers recover what such a file would have set)."""
    s = line.strip()
    return s[len(DISABLED_PREFIX):].strip() if s.startswith(DISABLED_PREFIX) else s


def read_key_value_file(path, pattern) -> dict:
    """``{name: float}`` from the lines of ``path`` that ``pattern`` (a compiled regex with groups
    name and value) matches; ``#`` comments and blank lines skipped, the settings a DO NOT FLASH
    file comments out read (:func:`enabled_line`).

    Raises
    ------
    InputError
        A line is neither a comment nor a match; names the file and the line.
    """
    text = read_parameter_text(path)
    path = Path(path)
    out = {}
    for k, line in enumerate(text.splitlines(), start=1):
        s = enabled_line(line)
        if not s or s.startswith("#"):
            continue
        m = pattern.match(s)
        if m is None:
            raise InputError(f"expected NAME,VALUE or NAME VALUE, got '{line}'", path=path, row=k)
        try:
            out[m.group(1)] = float(m.group(2))
        except ValueError:
            raise InputError(f"value of {m.group(1)} is not a number: '{m.group(2)}'",
                             path=path, row=k) from None
    return out


def read_parameter_text(path) -> str:
    """The text of a parameter file (bytes that are not UTF-8 replaced).

    Raises
    ------
    InputError
        Not a regular file, larger than :data:`~quadtune.data.defaults.MAX_TEXT_BYTES`, or
        unreadable; the message names the file.
    """
    return read_text(path, "a parameter file", errors="replace")
