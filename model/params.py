"""Physical parameters as one flat vector, the only place that owns their order.

:class:`PhysicalParams` holds what the plant needs in SI units; ``to_vector``/``from_vector``
and :data:`PARAM_NAMES` give the CasADi parameter vector used by simulation, fitting and tuning.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from .errors import InputError

__all__ = ["PhysicalParams", "PARAM_NAMES", "PARAM_UNITS", "GRAVITY"]

GRAVITY = 9.80665  # m/s^2, standard gravity

N_MOTORS = 4


def _names():
    names = ["mass", "ixx", "iyy", "izz", "ixy", "ixz", "iyz"]
    names += [f"rx_{i}" for i in range(1, N_MOTORS + 1)]
    names += [f"ry_{i}" for i in range(1, N_MOTORS + 1)]
    names += [f"spin_{i}" for i in range(1, N_MOTORS + 1)]
    names += ["c_m", "tau_motor", "delay", "thrust_min", "thrust_max", "k_thrust",
              "j_rotor", "drag", "g", "tema_alpha"]
    names += [f"gain_{i}" for i in range(1, N_MOTORS + 1)]
    names += [f"offset_{i}" for i in range(1, N_MOTORS + 1)]
    return tuple(names)


PARAM_NAMES = _names()
"""Names of the entries of the physical parameter vector, in order."""

PARAM_UNITS = {"mass": "kg", **{k: "kg m^2" for k in ("ixx", "iyy", "izz", "ixy", "ixz", "iyz")},
               **{f"{a}_{i}": "m" for a in ("rx", "ry") for i in range(1, N_MOTORS + 1)},
               **{f"spin_{i}": "-" for i in range(1, N_MOTORS + 1)},
               "c_m": "m", "tau_motor": "s", "delay": "s", "thrust_min": "N", "thrust_max": "N",
               "k_thrust": "N s^2/rad^2", "j_rotor": "kg m^2", "drag": "N s/m", "g": "m/s^2",
               "tema_alpha": "-", **{f"gain_{i}": "-" for i in range(1, N_MOTORS + 1)},
               **{f"offset_{i}": "N" for i in range(1, N_MOTORS + 1)}}
"""Unit of each entry of the parameter vector (SI; ``-`` for factors and signs)."""


@dataclass(frozen=True)
class PhysicalParams:
    """Physical parameters of a quadcopter, SI units.

    Attributes
    ----------
    mass : float
        Total mass [kg].
    inertia : numpy.ndarray, shape (3, 3)
        Inertia tensor about the centre of gravity, body axes [kg m^2].
    rotor_xy : numpy.ndarray, shape (4, 2)
        Rotor positions (x forward, y right) relative to the centre of gravity [m].
    spins : numpy.ndarray, shape (4,)
        +1 counter-clockwise seen from above, -1 clockwise.
    c_m : float
        Reaction (drag) torque per unit thrust [m].
    tau_motor : float
        Motor time constant, first-order lag from command to thrust [s].
    delay : float
        Transport delay from command to motor [s] (needs a delay buffer in the model options).
    thrust_min, thrust_max : float
        Motor thrust limits [N].
    k_thrust : float
        Thrust coefficient ``C`` in ``T = C w^2`` [N s^2/rad^2].
    j_rotor : float
        Rotor (propeller + bell) inertia about its axis [kg m^2].
    drag : float
        Linear translational drag [N s/m].
    g : float
        Gravity [m/s^2].
    tema_alpha : float
        Smoothing factor of the stand's TEMA thrust filter per FC period, in (0, 1]; 1 is no
        filtering (used when the model's ``thrust_filter`` is ``"tema"``).
    motor_gain, motor_offset : numpy.ndarray, shape (4,)
        Per-motor thrust gain [-] and offset [N] on the commanded thrust (calibration errors).
    """

    mass: float
    inertia: np.ndarray
    rotor_xy: np.ndarray
    spins: np.ndarray
    c_m: float
    tau_motor: float = 0.03
    delay: float = 0.0
    thrust_min: float = 0.0
    thrust_max: float = 8.0
    k_thrust: float = 1.5e-5
    j_rotor: float = 3.0e-5
    drag: float = 0.0
    g: float = GRAVITY
    tema_alpha: float = 1.0
    motor_gain: np.ndarray = field(default_factory=lambda: np.ones(N_MOTORS))
    motor_offset: np.ndarray = field(default_factory=lambda: np.zeros(N_MOTORS))

    def __post_init__(self):
        object.__setattr__(self, "inertia", np.asarray(self.inertia, dtype=float).reshape(3, 3))
        object.__setattr__(self, "rotor_xy", np.asarray(self.rotor_xy, dtype=float).reshape(N_MOTORS, 2))
        for name in ("spins", "motor_gain", "motor_offset"):
            object.__setattr__(self, name, np.asarray(getattr(self, name), dtype=float).reshape(N_MOTORS))
        self.validate()

    def validate(self) -> None:
        """Raise :class:`InputError` naming the first parameter that is not physical."""
        positive = {"mass": self.mass, "tau_motor": self.tau_motor, "k_thrust": self.k_thrust,
                    "g": self.g, "thrust_max": self.thrust_max}
        for name, value in positive.items():
            if not np.isfinite(value) or value <= 0:
                raise InputError(f"must be a finite number > 0, got {value}", field=name)
        for name in ("delay", "j_rotor", "drag", "thrust_min", "c_m"):
            value = getattr(self, name)
            if not np.isfinite(value) or value < 0:
                raise InputError(f"must be a finite number >= 0, got {value}", field=name)
        if not (0 < self.tema_alpha <= 1):
            raise InputError(f"must lie in (0, 1], got {self.tema_alpha}", field="tema_alpha")
        if self.thrust_min >= self.thrust_max:
            raise InputError(f"thrust_min ({self.thrust_min} N) must be below thrust_max "
                             f"({self.thrust_max} N)", field="thrust_min")
        inertia = self.inertia
        if not np.all(np.isfinite(inertia)) or not np.allclose(inertia, inertia.T):
            raise InputError("inertia must be a finite symmetric 3x3 matrix", field="inertia")
        if np.any(np.linalg.eigvalsh(inertia) <= 0):
            raise InputError(f"inertia must be positive definite, got eigenvalues "
                             f"{np.linalg.eigvalsh(inertia)}", field="inertia")
        if not np.all(np.isin(self.spins, (-1.0, 1.0))):
            raise InputError(f"spins must be +1 or -1, got {self.spins}", field="spins")

    # -- flat vector ----------------------------------------------------------------------
    def to_vector(self) -> np.ndarray:
        """The parameters as a flat vector ordered as :data:`PARAM_NAMES`."""
        i = self.inertia
        v = [self.mass, i[0, 0], i[1, 1], i[2, 2], i[0, 1], i[0, 2], i[1, 2]]
        v += list(self.rotor_xy[:, 0]) + list(self.rotor_xy[:, 1]) + list(self.spins)
        v += [self.c_m, self.tau_motor, self.delay, self.thrust_min, self.thrust_max,
              self.k_thrust, self.j_rotor, self.drag, self.g, self.tema_alpha]
        v += list(self.motor_gain) + list(self.motor_offset)
        return np.asarray(v, dtype=float)

    @classmethod
    def from_vector(cls, v) -> "PhysicalParams":
        """Inverse of :meth:`to_vector`.

        Parameters
        ----------
        v : array_like
            The flat vector ordered as :data:`PARAM_NAMES` (SI units).
        """
        v = np.asarray(v, dtype=float).ravel()
        if v.size != len(PARAM_NAMES):
            raise InputError(f"expected {len(PARAM_NAMES)} parameters, got {v.size}",
                             field="params")
        d = dict(zip(PARAM_NAMES, v))
        inertia = np.array([[d["ixx"], d["ixy"], d["ixz"]],
                            [d["ixy"], d["iyy"], d["iyz"]],
                            [d["ixz"], d["iyz"], d["izz"]]])
        idx = range(1, N_MOTORS + 1)
        return cls(
            mass=d["mass"], inertia=inertia,
            rotor_xy=np.column_stack([[d[f"rx_{i}"] for i in idx], [d[f"ry_{i}"] for i in idx]]),
            spins=[d[f"spin_{i}"] for i in idx], c_m=d["c_m"], tau_motor=d["tau_motor"],
            delay=d["delay"], thrust_min=d["thrust_min"], thrust_max=d["thrust_max"],
            k_thrust=d["k_thrust"], j_rotor=d["j_rotor"], drag=d["drag"], g=d["g"],
            tema_alpha=d["tema_alpha"],
            motor_gain=[d[f"gain_{i}"] for i in idx], motor_offset=[d[f"offset_{i}"] for i in idx])

    @staticmethod
    def index(name: str) -> int:
        """Position of ``name`` in the parameter vector.

        Parameters
        ----------
        name : str
            One of :data:`PARAM_NAMES`.
        """
        try:
            return PARAM_NAMES.index(name)
        except ValueError:
            raise InputError(f"unknown physical parameter '{name}', expected one of "
                             f"{list(PARAM_NAMES)}", field="params") from None

    def replace(self, **changes) -> "PhysicalParams":
        """A copy with some fields changed (validated again)."""
        return replace(self, **changes)

    def with_values(self, **values) -> "PhysicalParams":
        """A copy with entries of the flat vector changed by name (e.g. ``ixx=0.02``)."""
        v = self.to_vector()
        for name, value in values.items():
            v[self.index(name)] = value
        return PhysicalParams.from_vector(v)

    def allocation(self) -> np.ndarray:
        """Allocation matrix (4x4: total thrust, roll, pitch, yaw torque per newton of thrust)."""
        from .geometry import allocation_matrix

        pos = np.column_stack([self.rotor_xy, np.zeros(N_MOTORS)])
        return allocation_matrix(pos, self.spins, self.c_m)

    def hover_thrust(self) -> np.ndarray:
        """Per-motor thrust [N] that holds the vehicle level with zero net torque."""
        from .geometry import mixer_matrix

        return mixer_matrix(self.allocation()) @ np.array([self.mass * self.g, 0.0, 0.0, 0.0])

    def to_dict(self) -> dict:
        """Plain-Python dictionary of the flat vector, keyed by :data:`PARAM_NAMES`."""
        return {k: float(v) for k, v in zip(PARAM_NAMES, self.to_vector())}
