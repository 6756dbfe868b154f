"""The firmware parameters a vehicle file gives (``[fc.params]``, the firmware's own names and
units) and the file rows that pin the gyro filters the model assumed."""

from __future__ import annotations

import math

from quadtune.model import InputError

from quadtune.firmware.base import Entry

__all__ = ["filter_entries", "firmware_params"]


def firmware_params(vehicle) -> dict:
    """The firmware parameters the vehicle file gives in ``[fc.params]`` (the firmware's own
    names and units, e.g. ``IMU_GYRO_CUTOFF = 60.0``), or ``{}``."""
    if vehicle is None:
        return {}
    raw = getattr(vehicle, "fc", {}).get("params", {})
    if not isinstance(raw, dict):
        raise InputError(f"expected a table of firmware parameters, got {raw!r}",
                         path=getattr(vehicle, "path", None), field="fc.params")
    out = {}
    for k, v in raw.items():
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise InputError(f"expected a finite number, got {v!r}",
                             path=getattr(vehicle, "path", None), field=f"fc.params.{k}")
        out[str(k)] = float(v)
    return out


def filter_entries(stages, given: dict) -> list:
    """:class:`Entry` rows that pin the firmware's gyro filters the model assumed: for each
    ``(ParamSpec, assumed value)`` of ``stages``, the vehicle's ``[fc.params]`` value when it
    gives one (``given``), else the assumed default."""
    return [Entry(spec=spec, exact=given.get(spec.name, value)) for spec, value in stages]
