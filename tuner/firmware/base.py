"""The firmware adapter template, its typed results and the registry of firmware families.

A flight controller acts on a normalised axis command; how much torque a unit command makes, how
the rate loop is built and which parameter names, types and ranges store the gains differ by
firmware family and version. Each family is one module of this package (``px4.py``,
``betaflight.py``, ``ardupilot.py``) defining a :class:`FirmwareAdapter` subclass and calling
:func:`register` on it; a new firmware is one new file (the registry imports every module of the
package on first use).

The adapter supplies three things:

* :meth:`FirmwareAdapter.normalisation` - torque per unit axis command (its own mixer rule,
  from the firmware's parameters when given, else from the vehicle geometry), motor thrust slope;
* :meth:`FirmwareAdapter.structure` - the controller that actually runs (:class:`ControllerStructure`);
* :meth:`FirmwareAdapter.entries` - the parameters for physical gains, each with the physical
  value one written unit stands for; this module rounds them as the firmware stores them, checks
  them against the firmware's ranges and collects the :class:`Problem` rows.

Public entry points are in :mod:`quadtune.firmware.propose` (``propose``, ``physical_gains_of``,
``physical_bounds``).
"""

from __future__ import annotations

import importlib
import math
import pkgutil
from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from quadtune.data.atomic import write_text
from quadtune.model import AXES, Gains, InputError

__all__ = ["ParamSpec", "ParamRow", "Problem", "Entry", "Normalisation", "FilterStage",
           "ControllerStructure", "FirmwareFile", "GainRange", "PhysicalBounds",
           "FirmwareAdapter", "register", "log_conventions", "parse_firmware", "known_firmwares",
           "rows_from_entries", "rounded_values", "unique_cutoff",
           "shared_cutoff_problems", "integrator_limits", "DEFAULT_I_LIMIT_NM",
           "DEG_PER_RAD"]

DEG_PER_RAD = 180.0 / math.pi
_SIG_DIGITS = 6   # float parameters are written with 6 significant digits (float32 holds ~7)

# -- parameter definitions and rows ------------------------------------------------------------

@dataclass(frozen=True, kw_only=True)
class ParamSpec:
    """One parameter as the firmware defines it.

    Attributes
    ----------
    name : str
        The firmware's name (version-correct).
    kind : str
        ``"float"``, ``"int"`` or ``"enum"`` (a word such as ``OFF``).
    minimum, maximum : float or None
        The firmware's range (None: unbounded). For PX4 and ArduPilot these are the metadata
        ranges the ground stations enforce; for Betaflight the CLI's hard limits.
    step : float or None
        Storage quantum for integers (1), else the metadata's increment (informative).
    off_value : float or None
        A value outside the range the firmware accepts as "feature off" (e.g. ArduPilot
        FLTT = 0, see ``AC_PID::get_filt_alpha``).
    unit : str
        Unit of the stored value.
    """

    name: str
    kind: str = "float"
    minimum: float | None = None
    maximum: float | None = None
    step: float | None = None
    off_value: float | None = None
    unit: str = ""

    def store(self, value):
        """The value as the firmware stores it: an int, a 6-digit float, or the word itself."""
        if self.kind == "enum" or isinstance(value, str):
            return value
        if self.kind == "int":
            return int(round(value))
        return float(f"{value:.{_SIG_DIGITS}g}")

    def inside(self, value) -> bool:
        """Whether a stored value is accepted (in range, or the documented off value)."""
        if self.kind == "enum" or isinstance(value, str):
            return True
        if self.off_value is not None and value == self.off_value:
            return True
        lo_ok = self.minimum is None or value >= self.minimum - 1e-12
        hi_ok = self.maximum is None or value <= self.maximum + 1e-12
        return lo_ok and hi_ok

    @property
    def range_text(self) -> str:
        """``"[min, max]"`` for messages."""
        lo = "-inf" if self.minimum is None else f"{self.minimum:g}"
        hi = "inf" if self.maximum is None else f"{self.maximum:g}"
        return f"[{lo}, {hi}]"


@dataclass(frozen=True, kw_only=True)
class Entry:
    """What an adapter asks to write for one parameter (before rounding).

    Attributes
    ----------
    spec : ParamSpec
    exact : float or str
        The value that represents the proposal exactly (a word for settings such as ``OFF``).
    axis, term : str or None
        ``"roll"``/``"pitch"``/``"yaw"`` and the physical gain field it carries
        (``"rate_p"`` ...), None for settings.
    per_unit : float or None
        Physical value [the field's unit] that one unit of the written value stands for.
    physical_exact : float or None
        The proposal's physical value (for the rounding percentage and the 'rounded to 0' check).
    lost_reason : str or None
        Why the term is lost when the written value represents 0 of a non-zero proposal
        (default: rounded to 0).
    """

    spec: ParamSpec
    exact: float | str
    axis: str | None = None
    term: str | None = None
    per_unit: float | None = None
    physical_exact: float | None = None
    lost_reason: str | None = None


@dataclass(frozen=True, kw_only=True)
class ParamRow:
    """One written parameter.

    Attributes
    ----------
    name : str
    written : int, float or str
        The value in the file.
    exact : float or str
        The unrounded value that would represent the proposal.
    minimum, maximum, step : float or None
        The firmware's range and step (see :class:`ParamSpec`).
    axis, term : str or None
        Axis and physical gain field, None for settings.
    physical : float or None
        Physical value the written value represents [unit of ``term``].
    rounding_pct : float or None
        ``100 |written - exact| / |exact|`` (None when exact is 0 or not a number).
    """

    name: str
    written: int | float | str
    exact: float | str
    minimum: float | None
    maximum: float | None
    step: float | None
    axis: str | None
    term: str | None
    physical: float | None
    rounding_pct: float | None


@dataclass(frozen=True, kw_only=True)
class Problem:
    """A proposal that cannot be written as it is.

    Attributes
    ----------
    parameter : str
    value : float or str
        The value written (or needed).
    range : str
        The firmware's range, ``"[min, max]"``.
    reason : str
        In words, e.g. ``"above the firmware's maximum"`` or ``"rounded to 0: the term is lost"``.
    """

    parameter: str
    value: float | str
    range: str
    reason: str


# -- what runs on the flight controller ----------------------------------------------------------

@dataclass(frozen=True, kw_only=True)
class Normalisation:
    """From a unit firmware axis command to torque.

    Attributes
    ----------
    torque_per_command : dict
        ``{axis: N m}`` produced by a unit axis command (PX4: torque setpoint 1; Betaflight:
        PID sum 1000; ArduPilot: ``set_roll`` 1).
    motor_mix : numpy.ndarray, shape (n_motors, 3)
        Motor output [fraction of its range] per unit roll, pitch, yaw command.
    thrust_slope : float
        Motor thrust per unit motor output at the operating point (hover) [N].
    command : str
        What the unit command is, in words.
    source : str
        Where the mix came from (the firmware's parameters or the vehicle geometry).
    """

    torque_per_command: dict
    motor_mix: np.ndarray
    thrust_slope: float
    command: str
    source: str


@dataclass(frozen=True, kw_only=True)
class FilterStage:
    """A filter stage in the rate loop.

    Attributes
    ----------
    kind : str
        ``"pt1"``, ``"pt2"``, ``"pt3"``, ``"biquad"``, ``"butterworth2"`` or ``"notch"``.
    cutoff_hz : float
        Cutoff (a notch's centre) [Hz], 0 = off; a dynamic stage's value at hover (its minimum).
    parameter : str
        The firmware parameter(s) that set it.
    dynamic_hz, q : tuple or None, float or None
        ``(min, max)`` [Hz] of a dynamic stage; a notch's quality factor (centre / bandwidth).
    gain_field : str or None
        The :class:`~quadtune.model.AxisGains` field that carries the cutoff (``"d_cutoff_hz"``:
        the D-term PT1 quadtune tunes), None for a stage the model takes as structure.
    """

    kind: str
    cutoff_hz: float
    parameter: str
    dynamic_hz: tuple | None = None
    q: float | None = None
    gain_field: str | None = None

    def model_stage(self) -> tuple:
        """``(kind, cutoff_hz[, q])`` for :attr:`quadtune.model.ModelOptions.gyro_filters`."""
        return (self.kind, float(self.cutoff_hz)) + ((float(self.q),) if self.kind == "notch" else ())


@dataclass(frozen=True, kw_only=True)
class ControllerStructure:
    """The rate controller that runs on the firmware, where it differs from a textbook PID.

    Attributes
    ----------
    firmware : str
        ``"family@version"``.
    d_on : str
        ``"measurement"`` or ``"error"``: what the D term differentiates.
    gyro_filters : tuple of FilterStage
        Low-pass stages on the rate that P and I see (and D after them).
    d_filters : tuple of FilterStage
        Extra stages on the D path, in order.
    output_filters : dict
        ``{axis: tuple of FilterStage}`` on the axis output (PX4 yaw torque cutoff).
    feedforward : str
        ``"rate_setpoint"`` (torque per rate setpoint) or ``"setpoint_derivative"``.
    integrator_limit_nm : tuple of 3 floats
        Integrator clamps [N m] (roll, pitch, yaw) as written or the firmware's default.
    yaw_angle_loop : bool
        Whether the firmware closes a yaw angle loop in its angle mode.
    dynamic_d : bool
        Whether D changes with stick/gyro activity (Betaflight d_min/d_max).
    shared_roll_pitch : tuple of str
        Gains that roll and pitch share in one parameter (Betaflight's angle gain).
    shared_d_cutoff : bool
        One D-term cutoff [Hz] for all axes (PX4 ``IMU_DGYRO_CUTOFF``, Betaflight
        ``dterm_lpf1_static_hz``); False: one per axis (ArduPilot ``ATC_RAT_*_FLTD``).
    notes : tuple of str
        What else differs from quadtune's model, in words.
    """

    firmware: str
    d_on: str
    gyro_filters: tuple
    d_filters: tuple
    output_filters: dict
    feedforward: str
    integrator_limit_nm: tuple
    yaw_angle_loop: bool = True
    dynamic_d: bool = False
    shared_roll_pitch: tuple = ()
    shared_d_cutoff: bool = False
    notes: tuple = ()


@dataclass(frozen=True, kw_only=True)
class FirmwareFile:
    """A parameter file for one firmware version, ready to load as it is.

    Attributes
    ----------
    firmware, version : str
        Family (``"px4"``, ``"betaflight"``, ``"ardupilot"``) and version (``"4.5"``).
    file_name : str
        Its file name: the adapter's, or
        :func:`~quadtune.firmware.paramfile.not_flashable_name` of it when not flashable.
    text : str
        The file's content (:func:`~quadtune.firmware.paramfile.render_lines`).
    parameters : tuple of ParamRow
    problems : tuple of Problem
        Empty when every value is representable; otherwise DO NOT FLASH.
    normalisation : Normalisation
    structure : ControllerStructure
    proposal : Gains
        The physical gains asked for.
    extra_files : dict
        ``{file name: text}`` written beside (PX4: the ``param set`` script).
    flashable : bool
        The file may be loaded: its settings are active and it ends in its save command. False:
        DO NOT FLASH (every setting commented out, no save, the name says so); always False
        when there are ``problems``.
    header : tuple of str
        Its header lines (without the ``#``), kept to render it again.
    profile : int
        The Betaflight PID profile it selects (other firmwares ignore it).
    """

    firmware: str
    version: str
    file_name: str
    text: str
    parameters: tuple
    problems: tuple
    normalisation: Normalisation
    structure: ControllerStructure
    proposal: Gains
    extra_files: dict = field(default_factory=dict)
    flashable: bool = False
    header: tuple = ()
    profile: int = 0

    @property
    def label(self) -> str:
        """``"family@version"``."""
        return f"{self.firmware}@{self.version}"

    @property
    def representable(self) -> bool:
        """True when no value is out of range or lost to rounding."""
        return not self.problems

    def values(self) -> dict:
        """``{name: written value}`` in file order."""
        return {r.name: r.written for r in self.parameters}

    def write(self, out_dir, file_name: str | None = None) -> dict:
        """Write the file (and its extra files) atomically; ``{file name: path}``."""
        out = Path(out_dir)
        paths = {self.file_name: write_text(out / (file_name or self.file_name), self.text)}
        for name, text in self.extra_files.items():
            paths[name] = write_text(out / name, text)
        return paths


@dataclass(frozen=True, kw_only=True)
class GainRange:
    """Representable physical range of one gain: ``low``..``high`` [the gain's unit], with the
    parameter that limits it."""

    low: float
    high: float
    parameter: str


@dataclass(frozen=True, kw_only=True)
class PhysicalBounds:
    """Per axis, ``{field: GainRange}`` for the fields the firmware stores (``rate_p`` ...)."""

    firmware: str
    roll: dict
    pitch: dict
    yaw: dict

    def axis(self, name: str) -> dict:
        """The ranges of one axis."""
        return getattr(self, name)


# -- the template ---------------------------------------------------------------------------

class FirmwareAdapter(ABC):
    """One firmware family. Subclasses set the class attributes and implement the methods.

    Attributes
    ----------
    family : str
        Name used in ``family@version``.
    versions : tuple of str
        Supported versions, oldest first; the last is the default.
    file_name : str
        Default name of the written file.
    log : LogConventions or None
        What this firmware's flight logs mean for tuning from them
        (:mod:`quadtune.firmware.log_conventions`); None when quadtune does not tune from them.
    """

    family: str = ""
    versions: tuple = ()
    file_name: str = ""
    log = None
    filter_parameters: tuple = ()   # the gyro chain's parameters, kept from a log

    def version(self, version: str | None) -> str:
        """The supported version matching ``version`` (``"4.5.1"`` -> ``"4.5"``; None: newest)."""
        if not version:
            return self.versions[-1]
        for v in sorted(self.versions, key=len, reverse=True):
            if version == v or version.startswith(v + "."):
                return v
        raise InputError(f"unknown {self.family} version '{version}', expected one of "
                         f"{list(self.versions)}", field="firmware")

    @abstractmethod
    def normalisation(self, vehicle, version: str, params: dict | None = None,
                      thrust_curve=None) -> Normalisation:
        """Torque per unit axis command for ``vehicle`` (``params``: the firmware's own, from a
        log or parameter file, override the geometry and motor settings)."""

    @abstractmethod
    def structure(self, version: str, params: dict | None = None,
                  norm: Normalisation | None = None) -> ControllerStructure:
        """The controller that runs, from ``params`` (or the values this adapter writes)."""

    @abstractmethod
    def entries(self, gains: Gains, vehicle, norm: Normalisation, version: str) -> list:
        """The :class:`Entry` list for ``gains``, in file order (``vehicle`` may be None: the
        default integrator limits are used)."""

    @abstractmethod
    def render(self, version: str, rows: tuple, header: list, profile: int = 0,
               flashable: bool = True) -> tuple:
        """``(text, extra_files)`` of the file from its rows and header lines (``profile``:
        the Betaflight PID profile; other firmwares ignore it), through
        :func:`~quadtune.firmware.paramfile.render_lines`:
        not ``flashable``, every setting is commented out and there is no save."""

    @abstractmethod
    def gains_from(self, values: dict, norm: Normalisation, version: str,
                   fallback: Gains | None = None) -> Gains:
        """Physical gains from parameter values (``fallback`` for what the firmware lacks)."""

    @abstractmethod
    def read(self, path) -> dict:
        """Parameter values of a file in this firmware's format."""

    def checks(self, gains: Gains, rows: tuple, version: str) -> list:
        """Problems beyond ranges and rounding (e.g. one value shared by two axes)."""
        return []

    @abstractmethod
    def ranges(self, norm: Normalisation, version: str) -> PhysicalBounds:
        """Physical range of each stored gain."""


# -- registry ------------------------------------------------------------------------------

_REGISTRY: dict = {}
_DISCOVERED = False


def register(adapter: FirmwareAdapter) -> FirmwareAdapter:
    """Add an adapter (called by each firmware module when it is imported)."""
    _REGISTRY[adapter.family] = adapter
    return adapter


def _discover() -> None:
    """Import every module of this package once, so that each adapter registers itself."""
    global _DISCOVERED
    if _DISCOVERED:
        return
    package = __name__.rpartition(".")[0]
    folder = Path(__file__).parent
    for info in pkgutil.iter_modules([str(folder)]):
        if not info.name.startswith("_"):
            importlib.import_module(f"{package}.{info.name}")
    _DISCOVERED = True


def known_firmwares() -> list:
    """Every supported ``family@version``."""
    _discover()
    return [f"{a.family}@{v}" for a in _REGISTRY.values() for v in a.versions]


def parse_firmware(text: str) -> tuple:
    """``"betaflight@4.5"`` -> ``(adapter, "4.5")``; ``"px4"`` takes the newest version.

    Raises
    ------
    InputError
        Unknown family or version, or an ``@`` with no version after it; the message lists
        the known ones.
    """
    _discover()
    family, at, version = str(text).strip().lower().partition("@")
    if at and not version:
        raise InputError(f"firmware '{text}' names no version after '@', expected NAME@VERSION, "
                         f"one of {known_firmwares()}", field="firmware")
    if family not in _REGISTRY:
        raise InputError(f"unknown firmware '{text}', expected NAME@VERSION, one of "
                         f"{known_firmwares()}", field="firmware")
    adapter = _REGISTRY[family]
    try:
        return adapter, adapter.version(version or None)
    except InputError:
        raise InputError(f"unknown firmware version '{text}', expected one of "
                         f"{known_firmwares()}", field="firmware") from None


def log_conventions(family):
    """The flight-log conventions of the firmware that wrote a log (``[fc].firmware``).

    Raises
    ------
    InputError
        No registered firmware of that family reads its own logs; the message lists those that
        do.
    """
    _discover()
    adapter = _REGISTRY.get(family) if isinstance(family, str) else None
    if adapter is None or adapter.log is None:
        known = sorted(a.family for a in _REGISTRY.values() if a.log is not None)
        raise InputError(f"tuning from a log needs a log of {' or '.join(known)}, found "
                         f"firmware {family!r}", field="fc.firmware")
    return adapter.log


# -- shared helpers --------------------------------------------------------------------------

def rows_from_entries(entries) -> tuple:
    """Round each entry as the firmware stores it; ``(rows, problems)``."""
    rows, problems = [], []
    for e in entries:
        spec = e.spec
        written = spec.store(e.exact)
        physical = None if e.per_unit is None or isinstance(written, str) else written * e.per_unit
        pct = None
        if not isinstance(e.exact, str) and e.exact != 0:
            pct = 100.0 * abs(written - e.exact) / abs(e.exact)
        if not spec.inside(written):
            side = "below the minimum" if spec.minimum is not None and written < spec.minimum \
                else "above the maximum"
            problems.append(Problem(parameter=spec.name, value=written, range=spec.range_text,
                                    reason=f"{side} the firmware accepts"))
        elif (e.physical_exact and physical == 0 and not isinstance(written, str)):
            problems.append(Problem(parameter=spec.name, value=written, range=spec.range_text,
                                    reason=e.lost_reason
                                    or "rounded to 0: the proposed term would be lost"))
        rows.append(ParamRow(name=spec.name, written=written, exact=e.exact,
                             minimum=spec.minimum, maximum=spec.maximum, step=spec.step,
                             axis=e.axis, term=e.term, physical=physical, rounding_pct=pct))
    return tuple(rows), problems


def rounded_values(rows) -> dict:
    """``{name: written}`` of numeric rows."""
    return {r.name: r.written for r in rows if not isinstance(r.written, str)}


def unique_cutoff(gains: Gains, axes=AXES) -> float:
    """The one D cutoff [Hz] a firmware with a single D-term filter gets: that of the first axis
    with D (all axes' when none has D)."""
    with_d = [getattr(gains, a).d_cutoff_hz for a in axes if getattr(gains, a).rate_d > 0]
    return with_d[0] if with_d else getattr(gains, axes[0]).d_cutoff_hz


def shared_cutoff_problems(gains: Gains, parameter: str) -> list:
    """A :class:`Problem` when the axes with D ask for different D cutoffs but the firmware has
    one (``parameter``)."""
    cut = {a: getattr(gains, a).d_cutoff_hz for a in AXES if getattr(gains, a).rate_d > 0}
    if cut and max(cut.values()) > 1.01 * min(cut.values()):
        return [Problem(parameter=parameter,
                        value=", ".join(f"{a} {v:g}" for a, v in cut.items()) + " Hz",
                        range="one value", reason="the firmware has one D-term cutoff for all "
                                                  "axes; the proposal asks for several")]
    return []


DEFAULT_I_LIMIT_NM = (0.3, 0.3, 0.15)
"""Integrator clamps [N m] when the vehicle gives none: quadtune's FCConfig default."""


def integrator_limits(vehicle) -> tuple:
    """The vehicle's ``[fc] i_limit_nm`` [N m] (roll, pitch, yaw), or the FCConfig default."""
    if vehicle is None:
        return DEFAULT_I_LIMIT_NM
    return tuple(float(v) for v in vehicle.fc.get("i_limit_nm", DEFAULT_I_LIMIT_NM))
