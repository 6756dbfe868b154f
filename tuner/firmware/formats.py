"""Deprecated: the old one-module interface, kept as thin wrappers over the firmware adapters.

Use :mod:`quadtune.firmware.propose` instead (``propose``, ``physical_gains_of``,
``physical_bounds``, ``read_params``): it takes ``firmware="family@version"`` and has no
convention argument to get wrong. Here each function keeps its old signature:

* :func:`actuator_effectiveness` with ``half_range`` is the old rule (a unit command moves the
  most-driven motor by half (True) or all (False) of its range). It is right for ArduPilot
  (half) and Betaflight (full) but **not for PX4** (0.7071 on roll/pitch, 1.0 on yaw for a quad
  X); pass ``firmware=`` to get the adapter's normalisation.
* ``to_*``/``from_*`` convert with a given ``tau_unit`` through the adapters (PX4 may now write
  ``MC_*RATE_K`` != 1 when P or D would leave its range; Betaflight yaw I includes the
  firmware's 2.5 factor).
* :func:`write_formats` writes one file per firmware (default versions in
  :data:`quadtune.firmware.defaults.DEFAULT_FIRMWARES`) with each firmware's own normalisation.
"""

from __future__ import annotations

import numpy as np

from quadtune.model import AXES, Gains, Vehicle, mixer_matrix

from quadtune.firmware.base import Normalisation, parse_firmware, rows_from_entries
from quadtune.firmware.betaflight import BF_SCALES
from quadtune.firmware.defaults import DEFAULT_FIRMWARES
from quadtune.firmware.propose import propose

__all__ = ["actuator_effectiveness", "to_px4", "from_px4", "to_betaflight", "from_betaflight",
           "to_ardupilot", "from_ardupilot", "write_formats", "read_px4_params",
           "read_betaflight_cli", "read_ardupilot_params", "BF_SCALE", "FORMATS"]

BF_SCALE = {k: BF_SCALES[k] for k in ("p", "i", "d")}
"""Deprecated: Betaflight's PID scales (pid.h); yaw I is further multiplied by 2.5 in the
firmware (:data:`quadtune.firmware.betaflight.YAW_I_FACTOR`)."""


def _version(family: str) -> str:
    return next(f for f in DEFAULT_FIRMWARES if f.startswith(family + "@"))


def actuator_effectiveness(vehicle: Vehicle, half_range: bool = True,
                           firmware: str | None = None) -> dict:
    """Deprecated: torque [N m] per unit normalised command on each axis.

    Parameters
    ----------
    vehicle : Vehicle
    half_range : bool
        The old rule: True (ArduPilot; formerly also used for PX4, which is wrong) or False
        (Betaflight). Ignored when ``firmware`` is given.
    firmware : str, optional
        ``"family@version"``: the adapter's normalisation (right for every firmware).
    """
    if firmware is not None:
        adapter, version = parse_firmware(firmware)
        return dict(adapter.normalisation(vehicle, version).torque_per_command)
    p = vehicle.physical_params()
    alloc = p.allocation()
    mix = mixer_matrix(alloc)
    span = (p.thrust_max - p.thrust_min) * (0.5 if half_range else 1.0)
    out = {}
    for i, axis in enumerate(AXES, start=1):
        column = mix[:, i] / np.abs(mix[:, i]).max()
        out[axis] = float(alloc[i] @ column * span)
    return out


def _norm(tau_unit: dict) -> Normalisation:
    return Normalisation(torque_per_command=dict(tau_unit), motor_mix=np.zeros((0, 3)),
                         thrust_slope=float("nan"), command="given", source="caller's tau_unit")


def _values(family: str, gains: Gains, tau_unit: dict, rounded: bool) -> dict:
    adapter, version = parse_firmware(_version(family))
    entries = adapter.entries(gains, None, _norm(tau_unit), version)
    rows, _ = rows_from_entries(entries)
    key = "written" if rounded else "exact"
    return {r.name: getattr(r, key) for r in rows if not isinstance(r.written, str)}


def to_px4(gains: Gains, tau_unit: dict) -> dict:
    """Deprecated: PX4 parameter values (exact, before the file's 6-digit rounding)."""
    return _values("px4", gains, tau_unit, rounded=False)


def to_betaflight(gains: Gains, tau_unit: dict) -> dict:
    """Deprecated: Betaflight CLI values (integers as written; words such as OFF omitted)."""
    return _values("betaflight", gains, tau_unit, rounded=True)


def to_ardupilot(gains: Gains, tau_unit: dict) -> dict:
    """Deprecated: ArduPilot parameter values (exact)."""
    return _values("ardupilot", gains, tau_unit, rounded=False)


def _from(family: str, values: dict, tau_unit: dict, fallback=None) -> Gains:
    adapter, version = parse_firmware(_version(family))
    return adapter.gains_from(values, _norm(tau_unit), version, fallback=fallback)


def from_px4(params: dict, tau_unit: dict) -> Gains:
    """Deprecated: physical gains from PX4 parameters."""
    return _from("px4", params, tau_unit)


def from_betaflight(values: dict, tau_unit: dict, yaw_angle_p: float = 0.0) -> Gains:
    """Deprecated: physical gains from Betaflight values (yaw angle P given: none in Betaflight)."""
    g = _from("betaflight", values, tau_unit)
    return g.replace_axis("yaw", angle_p=yaw_angle_p)


def from_ardupilot(params: dict, tau_unit: dict) -> Gains:
    """Deprecated: physical gains from ArduPilot parameters."""
    return _from("ardupilot", params, tau_unit)


def read_px4_params(path) -> dict:
    """A QGroundControl/PX4 parameter file (vehicle, component, name, value, type)."""
    return parse_firmware("px4")[0].read(path)


def read_betaflight_cli(path) -> dict:
    """Numeric ``set name = value`` lines of a Betaflight CLI file."""
    return parse_firmware("betaflight")[0].read(path)


def read_ardupilot_params(path) -> dict:
    """An ArduPilot parameter file: ``NAME,VALUE`` (Mission Planner) or ``NAME VALUE``
    (MAVProxy)."""
    return parse_firmware("ardupilot")[0].read(path)


FORMATS = {
    "px4": ("px4.params", True, to_px4, None),
    "betaflight": ("betaflight_cli.txt", False, to_betaflight, None),
    "ardupilot": ("ardupilot.param", True, to_ardupilot, None),
}
"""Deprecated: ``{format: (file name, old half-range rule, to_* converter, unused)}``."""


def write_formats(gains: Gains, vehicle: Vehicle, out_dir, note: str = "",
                  firmwares=DEFAULT_FIRMWARES) -> dict:
    """Write the gains in every firmware's format into ``out_dir`` (deprecated: a run writes
    the files its tuning checked, :mod:`quadtune.tuning.firmware_check`).

    Parameters
    ----------
    gains : Gains
        Physical gains.
    vehicle : Vehicle
        The nominal vehicle (the FC's configuration).
    out_dir : str or path
    note : str
        One line for the files' headers.
    firmwares : sequence of str
        ``"family@version"`` of each file.

    Returns
    -------
    dict
        ``{family: path}`` of the parameter files, plus ``{family}_{extra}`` for extra files
        (PX4's ``param set`` script as ``"px4_param_set"``).
    """
    out = {}
    for firmware in firmwares:
        file = propose(vehicle, gains, firmware, note=note)
        name = FORMATS[file.firmware][0] if file.firmware in FORMATS else file.file_name
        paths = file.write(out_dir, file_name=name)
        for fname, path in paths.items():
            key = file.firmware if fname == file.file_name else fname.rsplit(".", 1)[0]
            out[key] = path
    return out
