"""Physical gains to a firmware's parameter file, and back: the room's public entry points.

* :func:`propose` - one call per firmware: vehicle + physical gains (+ the firmware's own
  parameters from a log or parameter file) -> :class:`~quadtune.firmware.base.FirmwareFile`
  (text ready to load, every written row with its range and the physical value it stands for,
  and the problems that make it not flashable);
* :func:`with_verdict` - the same file rendered as a verdict allows (DO NOT FLASH: every
  setting commented out, no save, a name that says so);
* :func:`physical_gains_of` - the gains the written (rounded) file flies;
* :func:`physical_bounds` - each gain's representable range in physical units (for NLP bounds);
* :func:`in_box` - gains moved into what one firmware can store (ranges, shared gains, one D
  cutoff): the start of a tune inside that firmware's box;
* :func:`controller_structure`, :func:`normalisation` - what runs, and torque per command;
* :func:`read_params` - a parameter file of any supported firmware;
* :func:`write_formats` - one file per firmware family for a set of gains.

The firmware is named ``"family@version"`` (``"betaflight@4.5"``, ``"px4@1.15"``,
``"ardupilot@4.5"``); see :func:`~quadtune.firmware.base.known_firmwares`.
"""

from __future__ import annotations

from dataclasses import replace

from quadtune.model import AXES, ArgumentError, Gains, InputError, as_vehicle, known_keywords

from quadtune.firmware.base import (
    ControllerStructure, FirmwareFile, Normalisation, PhysicalBounds, parse_firmware,
    rounded_values, rows_from_entries)
from quadtune.firmware.paramfile import not_flashable_name
from quadtune.firmware.defaults import BETAFLIGHT_PROFILE, DEFAULT_FIRMWARES

__all__ = ["propose", "with_verdict", "physical_gains_of", "physical_bounds", "controller_structure",
           "normalisation", "read_params", "write_formats", "in_box"]


def normalisation(vehicle, firmware: str, params: dict | None = None,
                  thrust_curve=None) -> Normalisation:
    """Torque per unit axis command of ``firmware`` on ``vehicle``.

    Parameters
    ----------
    vehicle : quadtune.model.Vehicle
    firmware : str
        ``"family@version"``.
    params : dict, optional
        The firmware's own parameters (a log's or a parameter file's), e.g. PX4 ``CA_ROTOR*``.
    thrust_curve : quadtune.firmware.thrust.ThrustCurve, optional
        Measured thrust against motor output; the slope is then taken at hover.
    """
    adapter, version = parse_firmware(firmware)
    return adapter.normalisation(vehicle, version, params, thrust_curve)


def controller_structure(firmware: str, params: dict | None = None, vehicle=None,
                         thrust_curve=None) -> ControllerStructure:
    """The controller ``firmware`` runs with ``params`` (integrator limits in N m when the
    vehicle is given)."""
    adapter, version = parse_firmware(firmware)
    norm = None if vehicle is None else adapter.normalisation(vehicle, version, params,
                                                              thrust_curve)
    return adapter.structure(version, params, norm)


@known_keywords
def propose(vehicle, gains: Gains, firmware: str, params: dict | None = None,
            thrust_curve=None, note: str = "", profile: int = BETAFLIGHT_PROFILE,
            flashable: bool = True) -> FirmwareFile:
    """The parameter file for ``gains`` on ``vehicle`` in ``firmware``.

    Parameters
    ----------
    vehicle : quadtune.model.Vehicle or path-like
        As the FC is configured (no payload), or its vehicle file.
    gains : Gains
        Physical gains (angle P [1/s], rate P [N m s/rad], I [N m/rad], D [N m s^2/rad],
        D cutoff [Hz], rate FF [N m s/rad]).
    firmware : str
        ``"family@version"``; unknown names raise InputError listing the known ones.
    params : dict, optional
        The firmware's parameters from a log or parameter file (override the geometry).
    thrust_curve : ThrustCurve, optional
        Measured motor curve: the slope at hover is used, and the firmware's linearisation
        parameter (PX4 ``THR_MDL_FAC``, ArduPilot ``MOT_THST_EXPO``) fitted and written.
    note : str
        One line for the header (e.g. the tuning status).
    profile : int
        Betaflight PID profile selected by the file.
    flashable : bool
        False: a DO NOT FLASH file (every setting commented out, no save, the name says so;
        ``note`` should say why). A file with ``problems`` is never flashable.

    Returns
    -------
    FirmwareFile
        ``problems`` is empty only if every value is inside the firmware's range and no
        proposed term is lost to rounding; ``flashable`` only then and when asked.
    """
    if not isinstance(flashable, bool):
        raise InputError(f"expected True or False, got {flashable!r}", field="flashable")
    vehicle = _required_vehicle(vehicle)
    adapter, version = parse_firmware(firmware)
    norm = adapter.normalisation(vehicle, version, params, thrust_curve)
    entries = adapter.entries(gains, vehicle, norm, version)
    if thrust_curve is not None and hasattr(adapter, "thrust_entry"):
        entries.append(adapter.thrust_entry(thrust_curve))
    rows, problems = rows_from_entries(entries)
    problems += adapter.checks(gains, rows, version)
    written = rounded_values(rows)
    structure = adapter.structure(version, written, norm)
    tau = norm.torque_per_command
    header = [f"quadtune gains for {vehicle.name} ({adapter.family} {version}). {note}".rstrip(),
              "actuator effectiveness [N m per unit command]: "
              + ", ".join(f"{a} {tau[a]:.5g}" for a in AXES),
              f"unit command: {norm.command}; mix from {norm.source}; motor thrust slope "
              f"{norm.thrust_slope:.4g} N per unit output"]
    if any(getattr(gains, a).rate_ff for a in AXES) and structure.feedforward != "rate_setpoint":
        header.append("rate_ff not converted: this firmware's feed-forward acts on the setpoint "
                      "derivative")
    if problems:
        header.append("DO NOT FLASH: " + "; ".join(f"{p.parameter} = {p.value} {p.range}: "
                                                   f"{p.reason}" for p in problems))
    file = FirmwareFile(firmware=adapter.family, version=version, file_name="", text="",
                        parameters=rows, problems=tuple(problems), normalisation=norm,
                        structure=structure, proposal=gains, header=tuple(header),
                        profile=int(profile))
    return _rendered(file, flashable and not problems)


def _required_vehicle(vehicle):
    """:func:`~quadtune.model.as_vehicle`, None refused."""
    if vehicle is None:
        raise ArgumentError("expected a Vehicle or the path of a vehicle TOML file, got None",
                            field="vehicle")
    return as_vehicle(vehicle)


def with_verdict(file: FirmwareFile, flashable: bool, reasons=()) -> FirmwareFile:
    """``file`` rendered again as the verdict allows: flashable (settings active, ending in its
    save) only when ``flashable`` and the file has no problems, else DO NOT FLASH with
    ``reasons`` in its header (every setting commented out, no save, the name says so).

    Parameters
    ----------
    file : FirmwareFile
        As :func:`propose` made it.
    flashable : bool
        What the verdict allows for this file.
    reasons : sequence of str
        Why it may not be flashed (a header line when it is not).
    """
    flashable = bool(flashable) and file.representable
    header = list(file.header)
    if not flashable and reasons:
        header.append("DO NOT FLASH: " + "; ".join(reasons))
    return _rendered(replace(file, header=tuple(header)), flashable)


def _rendered(file: FirmwareFile, flashable: bool) -> FirmwareFile:
    """``file`` with its text, extra files and names rendered by its adapter for
    ``flashable``."""
    adapter, version = parse_firmware(file.label)
    text, extra = adapter.render(version, file.parameters, list(file.header),
                                 profile=file.profile, flashable=flashable)
    name = (lambda n: n) if flashable else not_flashable_name
    return replace(file, file_name=name(adapter.file_name), text=text, flashable=flashable,
                   extra_files={name(k): v for k, v in extra.items()})


def physical_gains_of(file: FirmwareFile) -> Gains:
    """The physical gains the written (rounded) file flies, through the same normalisation.

    A term rounded to 0 is 0 here; Betaflight's rate feed-forward is 0 (not representable) and
    its yaw angle P is the proposal's (Betaflight has no yaw angle loop: see
    ``file.structure.yaw_angle_loop``).
    """
    adapter, version = parse_firmware(file.label)
    return adapter.gains_from(rounded_values(file.parameters), file.normalisation, version,
                              fallback=file.proposal)


def physical_bounds(vehicle, firmware: str, params: dict | None = None,
                    thrust_curve=None) -> PhysicalBounds:
    """Each gain's representable range [physical units] from the firmware's parameter ranges.

    For the NLP's bounds (per axis ``{field: GainRange(low, high, parameter)}``). PX4's ranges
    assume ``MC_*RATE_K`` is free in 0.01..5; since one K is shared by P, I and D of an axis,
    a corner of the box may still need :func:`propose`'s problems check.
    """
    adapter, version = parse_firmware(firmware)
    return adapter.ranges(adapter.normalisation(vehicle, version, params, thrust_curve), version)


def in_box(vehicle, gains: Gains, firmware: str, thrust_curve=None) -> Gains:
    """``gains`` moved into what ``firmware`` can store on ``vehicle``: each gain clipped into
    its representable range (:func:`physical_bounds`), the gains roll and pitch share in one
    parameter set to their mean, and one D cutoff for every axis where the firmware has one
    (``ControllerStructure.shared_d_cutoff``: that of the first axis with D, clipped).

    Parameters
    ----------
    vehicle : Vehicle or path-like
        As the FC is configured.
    gains : Gains
        Physical gains (see :func:`propose`).
    firmware : str
        ``"family@version"``.
    thrust_curve : ThrustCurve, optional
        Measured motor curve (the slope at hover sets the ranges in physical units).

    Returns
    -------
    Gains
        Inside the box; a tune in that box starts here (rounding is still the file's check).
    """
    vehicle = _required_vehicle(vehicle)
    bounds = physical_bounds(vehicle, firmware, thrust_curve=thrust_curve)
    structure = controller_structure(firmware)
    axes = {}
    for axis in AXES:
        box, g = bounds.axis(axis), getattr(gains, axis)
        axes[axis] = {f: min(max(getattr(g, f), box[f].low), box[f].high) if f in box
                      else getattr(g, f) for f in ("angle_p", "rate_p", "rate_i", "rate_d",
                                                   "d_cutoff_hz", "rate_ff")}
    for f in structure.shared_roll_pitch:
        axes["roll"][f] = axes["pitch"][f] = 0.5 * (axes["roll"][f] + axes["pitch"][f])
    if structure.shared_d_cutoff:
        with_d = [a for a in AXES if axes[a]["rate_d"] > 0] or list(AXES)
        for a in AXES:
            axes[a]["d_cutoff_hz"] = axes[with_d[0]]["d_cutoff_hz"]
    return Gains(*(type(getattr(gains, a))(**axes[a]) for a in AXES))


@known_keywords
def read_params(path, firmware: str) -> dict:
    """``{name: value}`` of a parameter file in ``firmware``'s format (numeric values).

    Parameters
    ----------
    path : str or path
        A PX4 ``.params`` (QGroundControl), Betaflight CLI dump or ArduPilot ``.param`` file
        (Mission Planner's ``NAME,VALUE`` or MAVProxy's ``NAME VALUE``).
    firmware : str
        ``"family@version"``.
    """
    adapter, _ = parse_firmware(firmware)
    return adapter.read(path)


@known_keywords
def write_formats(gains: Gains, vehicle, out_dir, note: str = "",
                  firmwares=DEFAULT_FIRMWARES) -> dict:
    """Write ``gains`` as each firmware's parameter file into ``out_dir`` (each file as
    :func:`propose` makes it, with its checks in its header).

    A tuning run writes the files its tuning checked (:mod:`quadtune.tuning.firmware_check`);
    this is for gains from elsewhere, e.g. a lab script's.

    Parameters
    ----------
    gains : Gains
        Physical gains.
    vehicle : Vehicle or path-like
        The nominal vehicle (the FC's configuration), or its vehicle file.
    out_dir : path-like
    note : str
        One line for the files' headers.
    firmwares : sequence of str
        ``"family@version"`` of each file (default: the newest of each family).

    Returns
    -------
    dict
        ``{family: path}`` of the parameter files, plus ``{stem: path}`` for each extra file
        (PX4's ``param set`` script as ``"px4_param_set"``).
    """
    out = {}
    vehicle = _required_vehicle(vehicle)
    for firmware in firmwares:
        file = propose(vehicle, gains, firmware, note=note)
        for fname, path in file.write(out_dir).items():
            out[file.firmware if fname == file.file_name else fname.rsplit(".", 1)[0]] = path
    return out
