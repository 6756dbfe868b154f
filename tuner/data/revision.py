"""The firmware version of a Betaflight blackbox header (one parser for the importer and the
firmware adapter)."""

from __future__ import annotations

import re

__all__ = ["firmware_version"]

_REVISION = re.compile(r"Betaflight\s+(\d+)\.(\d+)(?:\.(\d+))?", re.IGNORECASE)


def firmware_version(revision) -> tuple | None:
    """``(major, minor)`` from a header ``Firmware revision`` such as ``"Betaflight 4.2.8
    (101738d8e) STM32F7X2"``; None for other firmwares or an unreadable text.

    Parameters
    ----------
    revision : str or None
        The header's ``Firmware revision`` text.
    """
    match = _REVISION.search(str(revision or ""))
    return (int(match.group(1)), int(match.group(2))) if match else None
