"""Vehicle description files (TOML) and the payload change.

A vehicle file describes the frame, its components and its motors; :func:`load_vehicle`
validates it into a frozen :class:`Vehicle`, and :meth:`Vehicle.physical_params` derives the
:class:`~model.params.PhysicalParams` the dynamics use, optionally with a payload added by
Steiner's theorem. See ``datasets/vehicles/paper_x.toml`` for a commented example.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .errors import InputError
from .geometry import Layout, get_layout, rotor_positions
from .inertia import Component, MassProperties, combine, paper_inertia
from .params import GRAVITY, PhysicalParams

__all__ = ["Vehicle", "Payload", "MotorSpec", "load_vehicle", "vehicle_from_dict"]

INERTIA_MODELS = ("paper", "components", "direct")


@dataclass(frozen=True)
class MotorSpec:
    """Motor and propeller data, SI units.

    Attributes
    ----------
    thrust_min, thrust_max : float
        Thrust limits [N].
    time_constant : float
        First-order lag from command to thrust [s].
    delay : float
        Transport delay [s].
    c_m : float
        Reaction torque per unit thrust [m].
    thrust_coefficient : float
        ``C`` in ``T = C w^2`` [N s^2/rad^2].
    rotor_inertia : float
        Rotor inertia about its axis [kg m^2].
    """

    thrust_min: float = 0.0
    thrust_max: float = 8.0
    time_constant: float = 0.03
    delay: float = 0.0
    c_m: float = 0.016
    thrust_coefficient: float = 1.5e-5
    rotor_inertia: float = 3.0e-5


@dataclass(frozen=True)
class Payload:
    """A payload rigidly attached to the vehicle.

    Attributes
    ----------
    mass : float
        Mass [kg].
    offset : tuple of 3 floats
        Its centre of mass relative to the frame centre (x forward, y right, z down) [m].
    size : tuple of 3 floats
        Cuboid edges [m]; zeros for a point mass.
    """

    mass: float
    offset: tuple = (0.0, 0.0, 0.0)
    size: tuple = (0.0, 0.0, 0.0)

    def __post_init__(self):
        if not math.isfinite(self.mass) or self.mass < 0:
            raise InputError(f"payload mass must be >= 0 kg, got {self.mass}", field="payload.mass_kg")
        if len(self.offset) != 3 or not all(math.isfinite(v) for v in self.offset):
            raise InputError(f"payload offset takes 3 finite numbers X,Y,Z [m], got {self.offset}",
                             field="payload.offset_m")

    def as_component(self) -> Component:
        """The payload as a point mass or cuboid component."""
        shape = "cuboid" if any(self.size) else "point"
        return Component("payload", float(self.mass), tuple(map(float, self.offset)), shape,
                         tuple(map(float, self.size)))


@dataclass(frozen=True)
class Vehicle:
    """A validated vehicle description.

    Attributes
    ----------
    name : str
    layout : Layout
        Motor numbering and spin directions.
    arm_length : float
        Frame centre to rotor axis [m].
    components : tuple of Component
        Parts for the component inertia model (may be empty for ``"direct"``).
    inertia_model : str
        ``"paper"`` (eqs 17-18), ``"components"`` (Steiner sum of the parts) or ``"direct"``.
    mass_properties : MassProperties
        Mass, centre of gravity and inertia of the vehicle without payload.
    motor : MotorSpec
    fc : dict
        The file's ``[fc]`` table (default flight-controller settings), unparsed.
    source : str
        Where the numbers come from.
    path : Path or None
        The file it was read from.
    """

    name: str
    layout: Layout
    arm_length: float
    components: tuple
    inertia_model: str
    mass_properties: MassProperties
    motor: MotorSpec
    fc: dict = field(default_factory=dict)
    source: str = ""
    path: Path | None = None

    @property
    def mass(self) -> float:
        """Total mass without payload [kg]."""
        return self.mass_properties.mass

    @property
    def inertia(self) -> np.ndarray:
        """Inertia about the centre of gravity without payload [kg m^2]."""
        return self.mass_properties.inertia

    def mass_properties_with(self, payload: Payload | None = None) -> MassProperties:
        """Mass properties with ``payload`` added (Steiner), or without when None."""
        if payload is None or payload.mass == 0:
            return self.mass_properties
        return self.mass_properties.with_component(payload.as_component())

    def physical_params(self, payload: Payload | None = None, g: float = GRAVITY) -> PhysicalParams:
        """The parameters the dynamics use, with ``payload`` added when given."""
        mp = self.mass_properties_with(payload)
        pos = rotor_positions(self.layout, self.arm_length, mp.cg)
        m = self.motor
        return PhysicalParams(
            mass=mp.mass, inertia=mp.inertia, rotor_xy=pos[:, :2], spins=self.layout.spins,
            c_m=m.c_m, tau_motor=m.time_constant, delay=m.delay, thrust_min=m.thrust_min,
            thrust_max=m.thrust_max, k_thrust=m.thrust_coefficient, j_rotor=m.rotor_inertia, g=g)

    def summary(self, payload: Payload | None = None) -> dict:
        """What the model derives (the ``quadtune vehicle --json`` output)."""
        from .geometry import mixer_matrix

        p = self.physical_params(payload)
        alloc = p.allocation()
        mp = self.mass_properties_with(payload)
        return {
            "name": self.name,
            "layout": self.layout.name,
            "inertia_model": self.inertia_model,
            "mass": p.mass,
            "cg": mp.cg.tolist(),
            "inertia": p.inertia.tolist(),
            "allocation": alloc.tolist(),
            "mixer": mixer_matrix(alloc).tolist(),
            "hover_thrust": p.hover_thrust().tolist(),
            "rotor_positions": p.rotor_xy.tolist(),
            "spins": p.spins.astype(int).tolist(),
            "thrust_limits": [p.thrust_min, p.thrust_max],
            "payload": None if payload is None else {"mass": payload.mass,
                                                     "offset": list(payload.offset)},
        }


# -- file reading ---------------------------------------------------------------------------

class _Table:
    """Typed access to a TOML table with errors naming the file and the dotted field."""

    def __init__(self, data: dict, path, prefix: str = ""):
        if not isinstance(data, dict):
            raise InputError(f"expected a table, got {type(data).__name__}", path=path,
                             field=prefix.rstrip(".") or None)
        self.data, self.path, self.prefix = data, path, prefix

    def _err(self, key, msg):
        return InputError(msg, path=self.path, field=self.prefix + key)

    def has(self, key):
        return key in self.data

    def table(self, key, required=False):
        if key not in self.data:
            if required:
                raise self._err(key, "missing table")
            return _Table({}, self.path, self.prefix + key + ".")
        return _Table(self.data[key], self.path, self.prefix + key + ".")

    def number(self, key, default=None, *, positive=False, nonneg=False):
        if key not in self.data:
            if default is None:
                raise self._err(key, "missing, expected a number")
            return float(default)
        v = self.data[key]
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise self._err(key, f"expected a finite number, got {v!r}")
        if positive and v <= 0:
            raise self._err(key, f"expected a number > 0, got {v}")
        if nonneg and v < 0:
            raise self._err(key, f"expected a number >= 0, got {v}")
        return float(v)

    def vector(self, key, n, default=None):
        if key not in self.data:
            if default is None:
                raise self._err(key, f"missing, expected {n} numbers")
            return tuple(float(x) for x in default)
        v = self.data[key]
        if (not isinstance(v, list) or len(v) != n
                or not all(isinstance(x, (int, float)) and not isinstance(x, bool)
                           and math.isfinite(x) for x in v)):
            raise self._err(key, f"expected a list of {n} finite numbers, got {v!r}")
        return tuple(float(x) for x in v)

    def string(self, key, default=None, choices=None):
        if key not in self.data:
            if default is None:
                raise self._err(key, "missing, expected a string")
            return default
        v = self.data[key]
        if not isinstance(v, str):
            raise self._err(key, f"expected a string, got {v!r}")
        if choices is not None and v not in choices:
            raise self._err(key, f"expected one of {list(choices)}, got '{v}'")
        return v


def load_vehicle(path) -> Vehicle:
    """Read and validate a vehicle TOML file.

    Parameters
    ----------
    path : str or os.PathLike

    Returns
    -------
    Vehicle

    Raises
    ------
    InputError
        The file is missing, is not TOML, or a field is missing or not physical; the message
        names the file and the dotted field.
    """
    path = Path(path)
    try:
        text = path.read_bytes().decode("utf-8")
    except OSError as exc:
        raise InputError(f"cannot read vehicle file: {exc.strerror}", path=path) from None
    except UnicodeDecodeError:
        raise InputError("not a UTF-8 text file, expected a TOML vehicle file", path=path) from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise InputError(f"not valid TOML: {exc}", path=path) from None
    return vehicle_from_dict(data, path=path)


def vehicle_from_dict(data: dict, path=None) -> Vehicle:
    """Validate a parsed vehicle description (the content of a vehicle TOML file)."""
    root = _Table(data, path)
    name = root.string("name", default=Path(path).stem if path else "vehicle")
    frame = root.table("frame", required=True)
    try:
        layout = get_layout(frame.string("layout"))
    except InputError as exc:
        raise InputError(exc.message, path=path, field="frame.layout") from None
    if frame.has("arm_length_m"):
        arm = frame.number("arm_length_m", positive=True)
        arm_inner = frame.number("arm_inner_m", 0.0, nonneg=True)
    else:
        arm_inner = frame.number("arm_inner_m", nonneg=True)
        arm = arm_inner + frame.number("arm_outer_m", positive=True)

    masses = root.table("masses")
    body = root.table("body")
    inertia_t = root.table("inertia")
    model = inertia_t.string("model", default="components" if root.has("components") else "paper",
                             choices=INERTIA_MODELS)

    components = ()
    if root.has("components"):
        components = _components(root.data["components"], path)
    elif masses.data:
        components = _derived_components(masses, body, layout, arm, arm_inner)

    if model == "direct":
        total = (masses.number("total_kg", positive=True) if masses.has("total_kg")
                 else sum(c.mass for c in components))
        if total <= 0:
            raise InputError("missing, expected the total mass for inertia.model = 'direct'",
                             path=path, field="masses.total_kg")
        inertia = np.array([
            [inertia_t.number("ixx_kg_m2", positive=True), inertia_t.number("ixy_kg_m2", 0.0),
             inertia_t.number("ixz_kg_m2", 0.0)],
            [0.0, inertia_t.number("iyy_kg_m2", positive=True), inertia_t.number("iyz_kg_m2", 0.0)],
            [0.0, 0.0, inertia_t.number("izz_kg_m2", positive=True)]])
        inertia = np.triu(inertia) + np.triu(inertia, 1).T
        cg = np.array(inertia_t.vector("cg_m", 3, (0.0, 0.0, 0.0)))
        mp = MassProperties(total, cg, inertia)
    elif model == "paper":
        for key in ("motors_propellers", "frame_arms", "battery", "electronics", "frame_centre"):
            masses.number(key, nonneg=True)
        m_arm = masses.number("motors_propellers") + masses.number("frame_arms")
        m_body = (masses.number("battery") + masses.number("electronics")
                  + masses.number("frame_centre"))
        a, b, c = body.vector("size_m", 3)
        mp = MassProperties(m_arm + m_body, np.zeros(3), paper_inertia(m_arm, m_body, arm, a, b, c))
    else:
        if not components:
            raise InputError("inertia.model = 'components' needs [masses] or [[components]]",
                             path=path, field="components")
        mp = combine(components)

    if np.any(np.linalg.eigvalsh(mp.inertia) <= 0):
        raise InputError(f"inertia is not positive definite: {mp.inertia.tolist()}", path=path,
                         field="inertia")

    mt = root.table("motor", required=True)
    motor = MotorSpec(
        thrust_min=mt.number("thrust_min_n", 0.0, nonneg=True),
        thrust_max=mt.number("thrust_max_n", positive=True),
        time_constant=mt.number("time_constant_s", positive=True),
        delay=mt.number("delay_s", 0.0, nonneg=True),
        c_m=mt.number("c_m_m", positive=True),
        thrust_coefficient=mt.number("thrust_coefficient", positive=True),
        rotor_inertia=mt.number("rotor_inertia_kg_m2", 0.0, nonneg=True),
    )
    if motor.thrust_min >= motor.thrust_max:
        raise InputError(f"thrust_min_n ({motor.thrust_min}) must be below thrust_max_n "
                         f"({motor.thrust_max})", path=path, field="motor.thrust_min_n")
    if 4 * motor.thrust_max <= mp.mass * GRAVITY:
        raise InputError(f"4 x thrust_max_n = {4 * motor.thrust_max:.3g} N cannot lift the "
                         f"vehicle's weight {mp.mass * GRAVITY:.3g} N", path=path,
                         field="motor.thrust_max_n")
    fc = data.get("fc", {})
    if not isinstance(fc, dict):
        raise InputError("expected a table", path=path, field="fc")
    return Vehicle(name=name, layout=layout, arm_length=arm, components=tuple(components),
                   inertia_model=model, mass_properties=mp, motor=motor, fc=fc,
                   source=root.string("source", default=""), path=Path(path) if path else None)


def _components(items, path) -> tuple:
    if not isinstance(items, list):
        raise InputError("expected an array of tables [[components]]", path=path, field="components")
    out = []
    for k, item in enumerate(items):
        t = _Table(item, path, f"components[{k}].")
        shape = t.string("shape", default="point", choices=("point", "cuboid", "rod"))
        out.append(Component(
            name=t.string("name", default=f"component {k}"),
            mass=t.number("mass_kg", nonneg=True),
            position=t.vector("position_m", 3, (0.0, 0.0, 0.0)),
            shape=shape,
            size=t.vector("size_m", 3, (0.0, 0.0, 0.0)) if shape != "point" else (0.0, 0.0, 0.0)))
    return tuple(out)


def _derived_components(masses: _Table, body: _Table, layout: Layout, arm: float,
                        arm_inner: float) -> tuple:
    """Physically consistent parts from the paper's Tables 3-4.

    Motors + propellers as point masses at the rotors; each arm a thin rod from ``l`` to
    ``l + L`` along its motor's direction; battery, electronics and central frame as one cuboid
    ``a x b x c`` whose centre lies ``body.offset_z_m`` below the rotor plane.
    """
    n = layout.n_motors
    m_motor = masses.number("motors_propellers", nonneg=True) / n
    m_arm = masses.number("frame_arms", 0.0, nonneg=True) / n
    m_body = sum(masses.number(k, 0.0, nonneg=True)
                 for k in ("battery", "electronics", "frame_centre"))
    size = body.vector("size_m", 3, (0.0, 0.0, 0.0))
    dz = body.number("offset_z_m", 0.0)
    parts = [Component("central body", m_body, (0.0, 0.0, dz),
                       "cuboid" if any(size) else "point", size)]
    for i, (ux, uy) in enumerate(layout.directions, start=1):
        parts.append(Component(f"motor {i}", m_motor, (ux * arm, uy * arm, 0.0)))
        mid = 0.5 * (arm + arm_inner)
        length = arm - arm_inner
        parts.append(Component(f"arm {i}", m_arm, (ux * mid, uy * mid, 0.0), "rod",
                               (ux * length, uy * length, 0.0)))
    return tuple(parts)
