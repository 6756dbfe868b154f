"""Mass properties from components: parallel-axis (Steiner) sums, the paper's formulas.

All quantities in SI units: kg, m, kg m^2. Positions are relative to the frame centre
(the rotor plane at the geometric centre, body axes x forward, y right, z down).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .errors import InputError

__all__ = ["Component", "MassProperties", "combine", "paper_inertia", "steiner"]


@dataclass(frozen=True)
class Component:
    """A rigid part of the vehicle.

    Attributes
    ----------
    name : str
        What the part is.
    mass : float
        Mass [kg].
    position : tuple of 3 floats
        Centre of mass relative to the frame centre [m].
    shape : str
        ``"point"``, ``"cuboid"`` (``size`` = edge lengths along x, y, z [m]) or ``"rod"``
        (thin rod from ``position`` - ``size``/2 to ``position`` + ``size``/2, ``size`` the
        vector along the rod [m]).
    size : tuple of 3 floats
        See ``shape``.
    """

    name: str
    mass: float
    position: tuple = (0.0, 0.0, 0.0)
    shape: str = "point"
    size: tuple = (0.0, 0.0, 0.0)

    def __post_init__(self):
        if not np.isfinite(self.mass) or self.mass < 0:
            raise InputError(f"mass must be a finite number >= 0 kg, got {self.mass}",
                             field=f"components.{self.name}.mass_kg")
        if self.shape not in ("point", "cuboid", "rod"):
            raise InputError(f"shape must be 'point', 'cuboid' or 'rod', got '{self.shape}'",
                             field=f"components.{self.name}.shape")
        if len(self.position) != 3 or len(self.size) != 3:
            raise InputError("position and size take 3 numbers (x, y, z) [m]",
                             field=f"components.{self.name}")

    def inertia_about_own_centre(self) -> np.ndarray:
        """Inertia tensor about the component's own centre of mass [kg m^2]."""
        m = self.mass
        s = np.asarray(self.size, dtype=float)
        if self.shape == "point":
            return np.zeros((3, 3))
        if self.shape == "cuboid":
            a, b, c = s
            return m / 12.0 * np.diag([b * b + c * c, a * a + c * c, a * a + b * b])
        # thin rod along vector s: I = m L^2/12 (1 - u u^T)
        length = float(np.linalg.norm(s))
        if length == 0.0:
            return np.zeros((3, 3))
        u = s / length
        return m * length ** 2 / 12.0 * (np.eye(3) - np.outer(u, u))


@dataclass(frozen=True)
class MassProperties:
    """Mass, centre of gravity and inertia tensor about the centre of gravity.

    Attributes
    ----------
    mass : float
        Total mass [kg].
    cg : numpy.ndarray, shape (3,)
        Centre of gravity relative to the frame centre [m].
    inertia : numpy.ndarray, shape (3, 3)
        Inertia tensor about the centre of gravity, body axes [kg m^2].
    """

    mass: float
    cg: np.ndarray
    inertia: np.ndarray

    def with_component(self, part: Component) -> "MassProperties":
        """Mass properties after adding ``part`` (e.g. a payload), by Steiner's theorem."""
        return combine([self.as_component("base"), part])

    def as_component(self, name: str = "body") -> Component:
        """This body as a point-like component carrying its own inertia (see :func:`combine`)."""
        return _Lumped(name, self.mass, tuple(self.cg), "point", (0, 0, 0), self.inertia)


@dataclass(frozen=True)
class _Lumped(Component):
    inertia: np.ndarray = None

    def inertia_about_own_centre(self) -> np.ndarray:
        return np.asarray(self.inertia, dtype=float)


def steiner(mass: float, offset) -> np.ndarray:
    """Parallel-axis term ``m (|r|^2 1 - r r^T)`` for a mass ``m`` [kg] at ``offset`` [m]."""
    r = np.asarray(offset, dtype=float)
    return mass * (float(r @ r) * np.eye(3) - np.outer(r, r))


def combine(parts) -> MassProperties:
    """Mass properties of rigidly joined parts about their common centre of gravity.

    Parameters
    ----------
    parts : iterable of Component

    Returns
    -------
    MassProperties
    """
    parts = list(parts)
    mass = sum(p.mass for p in parts)
    if mass <= 0:
        raise InputError("the vehicle's components have no mass", field="components")
    cg = sum(p.mass * np.asarray(p.position, dtype=float) for p in parts) / mass
    inertia = np.zeros((3, 3))
    for p in parts:
        inertia += p.inertia_about_own_centre() + steiner(p.mass, np.asarray(p.position) - cg)
    return MassProperties(float(mass), cg, inertia)


def paper_inertia(m_arms_motors: float, m_body: float, arm_length: float,
                  a: float, b: float, c: float) -> np.ndarray:
    """Inertia by the paper's eqs (17)-(18).

    ``Ixx = Iyy = 2 m (l+L)^2 + M_t (c^2 + b^2)/12 + M_t (c/2)^2``,
    ``Izz = M_t (a^2 + b^2)/12 + 4 m (l+L)^2``, products zero (eqs 19-20).

    Parameters
    ----------
    m_arms_motors : float
        ``m``: motors, propellers and arms together [kg] (0.472 kg in the paper).
    m_body : float
        ``M_t``: battery, electronics and central frame [kg] (0.853 kg).
    arm_length : float
        ``l + L`` [m].
    a, b, c : float
        Central cuboid edges [m].

    Returns
    -------
    numpy.ndarray, shape (3, 3)
        Diagonal inertia [kg m^2]. These formulas count the arm/motor part four times over
        compared with point masses on the diagonals (see NOTES); they reproduce Table 5.
    """
    d2 = arm_length ** 2
    ixx = 2.0 * m_arms_motors * d2 + m_body * (c * c + b * b) / 12.0 + m_body * (c / 2.0) ** 2
    izz = m_body * (a * a + b * b) / 12.0 + 4.0 * m_arms_motors * d2
    return np.diag([ixx, ixx, izz])
