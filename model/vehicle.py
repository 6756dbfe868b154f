"""Vehicle description files (TOML) and the payload change.

A vehicle file describes the frame, its components and its motors; :func:`load_vehicle`
validates it into a frozen :class:`Vehicle`, and :meth:`Vehicle.physical_params` derives the
:class:`~model.params.PhysicalParams` the dynamics use, optionally with a payload added by
Steiner's theorem. See ``datasets/vehicles/paper_x.toml`` for a commented example.
"""

from __future__ import annotations

import math
import os
import stat
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .errors import ArgumentError, InputError, known_keywords
from .geometry import Layout, get_layout, rotor_positions
from .inertia import Component, MassProperties, combine, paper_inertia
from .params import GRAVITY, PhysicalParams

__all__ = ["Vehicle", "Payload", "MotorSpec", "LiftCheck", "load_vehicle", "vehicle_from_dict",
           "as_vehicle", "PLAUSIBLE"]

INERTIA_MODELS = ("paper", "components", "direct")


@dataclass(frozen=True)
class _Bounds:
    """Physical bounds a vehicle file's values must respect (beyond them a value is a unit or
    typing error, not a vehicle this tool can model)."""

    # the largest multirotor arms (heavy-lift octocopters) are about 1.5 m
    arm_m: float = 5.0
    # a quadcopter of more than 200 kg is outside every regulation class this tool targets
    mass_kg: float = 200.0
    # body and payload edges, offsets: the size of the largest frames, with room
    size_m: float = 5.0
    # ESC + motor transport delays are 1-30 ms; 0.1 s keeps the model's delay buffer at <= 50 FC
    # periods at 500 Hz (longer buffers make the compiled loop grow without limit)
    delay_s: float = 0.1
    # motor lags are 10-100 ms; 1 s is no motor a rate loop could hold
    time_constant_s: float = 1.0
    # per-motor thrust of the largest multirotor motors (~ 100 kgf) with room
    thrust_n: float = 5000.0
    # relative tolerance of the inertia triangle inequalities (round-off of the Steiner sums)
    triangle_rtol: float = 1e-9
    # a vehicle file is a few kB of TOML; 1 MiB leaves room for long thrust curves and comments
    # (the text is parsed in memory)
    file_bytes: int = 2 ** 20


PLAUSIBLE = _Bounds()
"""The physical bounds :func:`load_vehicle` enforces (:class:`_Bounds`, SI units)."""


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
    thrust_curve : tuple of (output, thrust) pairs, or None
        Measured static thrust [N] against the normalised motor output 0..1 (a thrust stand),
        for the firmware files' thrust per command at hover; None: linear over the range.
    """

    thrust_min: float = 0.0
    thrust_max: float = 8.0
    time_constant: float = 0.03
    delay: float = 0.0
    c_m: float = 0.016
    thrust_coefficient: float = 1.5e-5
    rotor_inertia: float = 3.0e-5
    thrust_curve: tuple | None = None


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
        if (isinstance(self.mass, bool) or not isinstance(self.mass, (int, float))
                or not math.isfinite(self.mass) or not 0 <= self.mass <= PLAUSIBLE.mass_kg):
            raise InputError(f"payload mass must be a number in [0, {PLAUSIBLE.mass_kg:g}] kg, "
                             f"got {self.mass!r}", field="payload.mass_kg")
        for name, value in (("offset_m", self.offset), ("size_m", self.size)):
            if (not isinstance(value, (tuple, list)) or len(value) != 3
                    or not all(isinstance(v, (int, float)) and not isinstance(v, bool)
                               and math.isfinite(v) and abs(v) <= PLAUSIBLE.size_m for v in value)):
                raise InputError(f"payload {name[:-2]} takes 3 finite numbers X,Y,Z within "
                                 f"+-{PLAUSIBLE.size_m:g} m, got {value!r}", field=f"payload.{name}")
        if any(v < 0 for v in self.size):
            raise InputError(f"payload size edges must be >= 0 m, got {self.size}",
                             field="payload.size_m")

    def as_component(self) -> Component:
        """The payload as a point mass or cuboid component."""
        shape = "cuboid" if any(self.size) else "point"
        return Component("payload", float(self.mass), tuple(map(float, self.offset)), shape,
                         tuple(map(float, self.size)))


@dataclass(frozen=True, kw_only=True)
class LiftCheck:
    """Whether the motors hold the vehicle (and payload) in hover with the stated headroom.

    Attributes
    ----------
    hover_thrust_n : tuple of 4 floats
        Per-motor thrust that holds the vehicle level [N].
    usable_min_n, usable_max_n : float
        The motor range less the headroom at each end [N].
    headroom : float
        Fraction of the motor range kept free at each end for control (0..0.5).
    margin_n : float
        Smallest distance of a hover thrust to the usable range [N]; negative when outside.
    lift_margin : float
        Usable thrust of all motors over the weight (1.0: just holds hover).
    ok : bool
        Every motor's hover thrust inside the usable range.
    message : str
        One line saying what holds or fails.
    """

    hover_thrust_n: tuple
    usable_min_n: float
    usable_max_n: float
    headroom: float
    margin_n: float
    lift_margin: float
    ok: bool
    message: str

    def to_dict(self) -> dict:
        """Plain-Python dictionary (JSON)."""
        return {"hover_thrust_n": list(self.hover_thrust_n), "usable_min_n": self.usable_min_n,
                "usable_max_n": self.usable_max_n, "headroom": self.headroom,
                "margin_n": self.margin_n, "lift_margin": self.lift_margin, "ok": self.ok,
                "message": self.message}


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
        """Mass properties with ``payload`` added (Steiner), or without when None.

        Parameters
        ----------
        payload : Payload, optional
        """
        if payload is None or payload.mass == 0:
            return self.mass_properties
        return self.mass_properties.with_component(payload.as_component())

    def physical_params(self, payload: Payload | None = None, g: float = GRAVITY) -> PhysicalParams:
        """The parameters the dynamics use, with ``payload`` added when given.

        Parameters
        ----------
        payload : Payload, optional
        g : float
            Gravity [m/s^2].
        """
        mp = self.mass_properties_with(payload)
        pos = rotor_positions(self.layout, self.arm_length, mp.cg)
        m = self.motor
        return PhysicalParams(
            mass=mp.mass, inertia=mp.inertia, rotor_xy=pos[:, :2], spins=self.layout.spins,
            c_m=m.c_m, tau_motor=m.time_constant, delay=m.delay, thrust_min=m.thrust_min,
            thrust_max=m.thrust_max, k_thrust=m.thrust_coefficient, j_rotor=m.rotor_inertia, g=g)

    def lift_check(self, payload: Payload | None = None, headroom: float = 0.0) -> LiftCheck:
        """Whether each motor's hover thrust (with ``payload``) lies inside the motor range less
        ``headroom`` (a fraction of the range at each end, as :class:`~tuner.tuning.TuneSpec`'s
        ``headroom``).

        Parameters
        ----------
        payload : Payload, optional
        headroom : float
            Fraction of the motor range [0, 0.5) kept free at each end.
        """
        if not 0 <= headroom < 0.5:
            raise InputError(f"headroom must lie in [0, 0.5), got {headroom}", field="headroom")
        p = self.physical_params(payload)
        hover = p.hover_thrust()
        span = p.thrust_max - p.thrust_min
        lo, hi = p.thrust_min + headroom * span, p.thrust_max - headroom * span
        margin = float(min(np.min(hover - lo), np.min(hi - hover)))
        weight = p.mass * p.g
        lift = 4 * hi / weight if weight > 0 else math.inf
        ok = bool(margin >= 0)
        what = "the vehicle" if payload is None or payload.mass == 0 else (
            f"the vehicle with {payload.mass * 1000:g} g at {tuple(payload.offset)} m")
        if ok:
            msg = (f"{what} hovers at {hover.min():.3g}..{hover.max():.3g} N per motor, inside the "
                   f"usable range {lo:.3g}..{hi:.3g} N (lift margin {lift:.2f}x)")
        else:
            worst = int(np.argmax(np.maximum(lo - hover, hover - hi))) + 1
            msg = (f"{what} needs {hover[worst - 1]:.3g} N on motor {worst}, outside the usable "
                   f"range {lo:.3g}..{hi:.3g} N (motor range {p.thrust_min:g}..{p.thrust_max:g} N, "
                   f"headroom {headroom:g}); lift margin {lift:.2f}x: the motors cannot hold it")
        return LiftCheck(hover_thrust_n=tuple(float(v) for v in hover), usable_min_n=float(lo),
                         usable_max_n=float(hi), headroom=float(headroom), margin_n=margin,
                         lift_margin=float(lift), ok=ok, message=msg)

    def summary(self, payload: Payload | None = None, headroom: float = 0.0) -> dict:
        """What the model derives (the ``quadtune vehicle --json`` output), with the lift check
        (``lift``) and its warning (``warnings``) when the motors cannot hold the payload.

        Parameters
        ----------
        payload : Payload, optional
        headroom : float
            Fraction of the motor range kept free at each end for the lift check.
        """
        from .geometry import mixer_matrix

        p = self.physical_params(payload)
        lift = self.lift_check(payload, headroom)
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
            "lift": lift.to_dict(),
            "warnings": [] if lift.ok else [lift.message],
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

    def number(self, key, default=None, *, positive=False, nonneg=False, maximum=None):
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
        if maximum is not None and abs(v) > maximum:
            raise self._err(key, f"expected at most {maximum:g} (a physical bound), got {v:g}")
        return float(v)

    def vector(self, key, n, default=None, *, nonneg=False, maximum=None):
        if key not in self.data:
            if default is None:
                raise self._err(key, f"missing, expected {n} numbers")
            return tuple(float(x) for x in default)
        v = self.data[key]
        if (not isinstance(v, list) or len(v) != n
                or not all(isinstance(x, (int, float)) and not isinstance(x, bool)
                           and math.isfinite(x) for x in v)):
            raise self._err(key, f"expected a list of {n} finite numbers, got {v!r}")
        if nonneg and any(x < 0 for x in v):
            raise self._err(key, f"expected {n} numbers >= 0, got {v!r}")
        if maximum is not None and any(abs(x) > maximum for x in v):
            raise self._err(key, f"expected numbers within +-{maximum:g} (a physical bound), got {v!r}")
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


@known_keywords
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
    if not isinstance(path, (str, os.PathLike)):
        raise ArgumentError(f"expected the path of a vehicle TOML file, got "
                            f"{type(path).__name__}", field="vehicle")
    path = Path(path)
    try:
        info = path.stat()
        if not stat.S_ISREG(info.st_mode):      # a folder, or a FIFO whose read would block
            raise InputError("not a regular file; expected a vehicle TOML file", path=path)
        if info.st_size > PLAUSIBLE.file_bytes:
            raise InputError(f"the file is {info.st_size} bytes, larger than the "
                             f"{PLAUSIBLE.file_bytes} bytes a vehicle TOML file may have",
                             path=path)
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


def as_vehicle(value, field: str = "vehicle"):
    """A vehicle given as a :class:`Vehicle` or the path of its TOML file (loaded), or None.

    Parameters
    ----------
    value : Vehicle, str, os.PathLike or None
    field : str
        The argument's name, for the message.

    Raises
    ------
    ArgumentError
        Anything else, naming the argument and the types it takes.
    InputError
        A path that does not load (:func:`load_vehicle`).
    """
    if value is None or isinstance(value, Vehicle):
        return value
    if isinstance(value, (str, os.PathLike)):
        return load_vehicle(value)
    raise ArgumentError(f"expected a Vehicle or the path of a vehicle TOML file, got "
                        f"{type(value).__name__} {value!r:.60}", field=field)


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
        arm = frame.number("arm_length_m", positive=True, maximum=PLAUSIBLE.arm_m)
        arm_inner = frame.number("arm_inner_m", 0.0, nonneg=True, maximum=PLAUSIBLE.arm_m)
    else:
        arm_inner = frame.number("arm_inner_m", nonneg=True, maximum=PLAUSIBLE.arm_m)
        arm = arm_inner + frame.number("arm_outer_m", positive=True, maximum=PLAUSIBLE.arm_m)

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
        total = (masses.number("total_kg", positive=True, maximum=PLAUSIBLE.mass_kg)
                 if masses.has("total_kg")
                 else sum(c.mass for c in components))
        if total <= 0:
            raise InputError("missing, expected the total mass for inertia.model = 'direct'",
                             path=path, field="masses.total_kg")
        i_max = PLAUSIBLE.mass_kg * PLAUSIBLE.size_m ** 2
        inertia = np.array([
            [inertia_t.number("ixx_kg_m2", positive=True, maximum=i_max),
             inertia_t.number("ixy_kg_m2", 0.0, maximum=i_max),
             inertia_t.number("ixz_kg_m2", 0.0, maximum=i_max)],
            [0.0, inertia_t.number("iyy_kg_m2", positive=True, maximum=i_max),
             inertia_t.number("iyz_kg_m2", 0.0, maximum=i_max)],
            [0.0, 0.0, inertia_t.number("izz_kg_m2", positive=True, maximum=i_max)]])
        inertia = np.triu(inertia) + np.triu(inertia, 1).T
        cg = np.array(inertia_t.vector("cg_m", 3, (0.0, 0.0, 0.0), maximum=PLAUSIBLE.size_m))
        mp = MassProperties(total, cg, inertia)
    elif model == "paper":
        for key in ("motors_propellers", "frame_arms", "battery", "electronics", "frame_centre"):
            masses.number(key, nonneg=True, maximum=PLAUSIBLE.mass_kg)
        m_arm = masses.number("motors_propellers") + masses.number("frame_arms")
        m_body = (masses.number("battery") + masses.number("electronics")
                  + masses.number("frame_centre"))
        a, b, c = body.vector("size_m", 3, nonneg=True, maximum=PLAUSIBLE.size_m)
        mp = MassProperties(m_arm + m_body, np.zeros(3), paper_inertia(m_arm, m_body, arm, a, b, c))
    else:
        if not components:
            raise InputError("inertia.model = 'components' needs [masses] or [[components]]",
                             path=path, field="components")
        mp = combine(components)

    if not np.all(np.isfinite(mp.inertia)) or not math.isfinite(mp.mass):
        raise InputError("mass or inertia is not finite", path=path, field="inertia")
    if not 0 < mp.mass <= PLAUSIBLE.mass_kg:
        raise InputError(f"total mass {mp.mass:g} kg outside (0, {PLAUSIBLE.mass_kg:g}] kg",
                         path=path, field="masses")
    principal = np.linalg.eigvalsh(mp.inertia)
    if np.any(principal <= 0):
        raise InputError(f"inertia is not positive definite: {mp.inertia.tolist()}", path=path,
                         field="inertia")
    # a rigid body's principal moments obey I1 + I2 >= I3 (equality only for a flat plate)
    if principal[0] + principal[1] < principal[2] * (1 - PLAUSIBLE.triangle_rtol):
        raise InputError(f"principal moments {principal.round(6).tolist()} kg m^2 violate the "
                         f"triangle inequality I1 + I2 >= I3 (no physical body has them; is Izz "
                         f"larger than Ixx + Iyy?)", path=path, field="inertia")

    mt = root.table("motor", required=True)
    motor = MotorSpec(
        thrust_min=mt.number("thrust_min_n", 0.0, nonneg=True, maximum=PLAUSIBLE.thrust_n),
        thrust_max=mt.number("thrust_max_n", positive=True, maximum=PLAUSIBLE.thrust_n),
        time_constant=mt.number("time_constant_s", positive=True,
                                maximum=PLAUSIBLE.time_constant_s),
        delay=mt.number("delay_s", 0.0, nonneg=True, maximum=PLAUSIBLE.delay_s),
        c_m=mt.number("c_m_m", positive=True),
        thrust_coefficient=mt.number("thrust_coefficient", positive=True),
        rotor_inertia=mt.number("rotor_inertia_kg_m2", 0.0, nonneg=True),
        thrust_curve=_thrust_curve(mt),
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


def _thrust_curve(motor: _Table):
    """``[motor] thrust_curve = [[output, thrust_n], ...]`` (output 0..1 increasing, thrust [N]
    not decreasing, at least 3 points), or None."""
    if not motor.has("thrust_curve"):
        return None
    v = motor.data["thrust_curve"]
    ok = (isinstance(v, list) and len(v) >= 3
          and all(isinstance(p, list) and len(p) == 2
                  and all(isinstance(x, (int, float)) and not isinstance(x, bool)
                          and math.isfinite(x) for x in p) for p in v))
    if ok:
        out = [float(p[0]) for p in v]
        thr = [float(p[1]) for p in v]
        ok = (all(0 <= x <= 1 for x in out) and all(b > a for a, b in zip(out, out[1:]))
              and all(b >= a for a, b in zip(thr, thr[1:])) and thr[0] >= 0
              and thr[-1] <= PLAUSIBLE.thrust_n)
    if not ok:
        raise motor._err("thrust_curve", "expected >= 3 pairs [output 0..1, thrust N] with the "
                         f"output increasing and the thrust not decreasing, got {v!r}")
    return tuple((float(p[0]), float(p[1])) for p in v)


def _components(items, path) -> tuple:
    if not isinstance(items, list):
        raise InputError("expected an array of tables [[components]]", path=path, field="components")
    out = []
    for k, item in enumerate(items):
        t = _Table(item, path, f"components[{k}].")
        shape = t.string("shape", default="point", choices=("point", "cuboid", "rod"))
        out.append(Component(
            name=t.string("name", default=f"component {k}"),
            mass=t.number("mass_kg", nonneg=True, maximum=PLAUSIBLE.mass_kg),
            position=t.vector("position_m", 3, (0.0, 0.0, 0.0), maximum=PLAUSIBLE.size_m),
            shape=shape,
            size=(t.vector("size_m", 3, (0.0, 0.0, 0.0), maximum=PLAUSIBLE.size_m)
                  if shape != "point" else (0.0, 0.0, 0.0))))
    return tuple(out)


def _derived_components(masses: _Table, body: _Table, layout: Layout, arm: float,
                        arm_inner: float) -> tuple:
    """Physically consistent parts from the paper's Tables 3-4.

    Motors + propellers as point masses at the rotors; each arm a thin rod from ``l`` to
    ``l + L`` along its motor's direction; battery, electronics and central frame as one cuboid
    ``a x b x c`` whose centre lies ``body.offset_z_m`` below the rotor plane.
    """
    n = layout.n_motors
    m_motor = masses.number("motors_propellers", nonneg=True, maximum=PLAUSIBLE.mass_kg) / n
    m_arm = masses.number("frame_arms", 0.0, nonneg=True, maximum=PLAUSIBLE.mass_kg) / n
    m_body = sum(masses.number(k, 0.0, nonneg=True, maximum=PLAUSIBLE.mass_kg)
                 for k in ("battery", "electronics", "frame_centre"))
    size = body.vector("size_m", 3, (0.0, 0.0, 0.0), nonneg=True, maximum=PLAUSIBLE.size_m)
    dz = body.number("offset_z_m", 0.0, maximum=PLAUSIBLE.size_m)
    parts = [Component("central body", m_body, (0.0, 0.0, dz),
                       "cuboid" if any(size) else "point", size)]
    for i, (ux, uy) in enumerate(layout.directions, start=1):
        parts.append(Component(f"motor {i}", m_motor, (ux * arm, uy * arm, 0.0)))
        mid = 0.5 * (arm + arm_inner)
        length = arm - arm_inner
        parts.append(Component(f"arm {i}", m_arm, (ux * mid, uy * mid, 0.0), "rod",
                               (ux * length, uy * length, 0.0)))
    return tuple(parts)
