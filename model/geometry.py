"""Rotor layouts, the allocation matrix and the mixer.

Body frame: x forward, y right (starboard), z down (NED-style, as in the paper). A rotor at
body position ``(x_i, y_i)`` producing thrust ``T_i`` (acting along -z) and spinning with
``spin_i = +1`` counter-clockwise seen from above (``-1`` clockwise) gives

* roll torque  ``tau_x = -y_i T_i``,
* pitch torque ``tau_y = +x_i T_i``,
* yaw torque   ``tau_z = C_M spin_i T_i`` (the reaction torque of a CCW rotor turns the body
  clockwise seen from above, i.e. positive yaw in NED).

The paper's numbering (eq. 13) puts M1 rear-right, M2 rear-left, M3 front-left, M4 front-right,
with M1/M3 spinning clockwise and M2/M4 counter-clockwise; eq. (13) is reproduced exactly with
``l`` the moment arm ``d / sqrt(2)`` of a rotor at distance ``d`` from the centre.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .errors import InputError

__all__ = ["Layout", "LAYOUTS", "get_layout", "rotor_positions", "allocation_matrix", "mixer_matrix"]


@dataclass(frozen=True)
class Layout:
    """A motor numbering: where each motor sits and which way it spins.

    Attributes
    ----------
    name : str
        Preset name.
    directions : tuple of (float, float)
        Per motor, the unit vector (x forward, y right) from the centre to the rotor.
    spins : tuple of int
        Per motor, +1 counter-clockwise seen from above, -1 clockwise.
    description : str
        Where the numbering comes from.
    """

    name: str
    directions: tuple
    spins: tuple
    description: str = ""

    @property
    def n_motors(self) -> int:
        """Number of motors."""
        return len(self.spins)


_S = float(np.sqrt(0.5))
_RR, _RL, _FL, _FR = (-_S, _S), (-_S, -_S), (_S, -_S), (_S, _S)

LAYOUTS = {
    "paper": Layout(
        "paper", (_RR, _RL, _FL, _FR), (-1, +1, -1, +1),
        "Paper eq. (13): M1 rear-right CW, M2 rear-left CCW, M3 front-left CW, M4 front-right CCW"),
    "px4_quad_x": Layout(
        "px4_quad_x", (_FR, _RL, _FL, _RR), (+1, +1, -1, -1),
        "PX4 Quadrotor x: 1 front-right CCW, 2 rear-left CCW, 3 front-left CW, 4 rear-right CW"),
    "betaflight_quad_x": Layout(
        "betaflight_quad_x", (_RR, _FR, _RL, _FL), (-1, +1, +1, -1),
        "Betaflight QUADX (props in): 1 rear-right CW, 2 front-right CCW, 3 rear-left CCW, "
        "4 front-left CW"),
    "plus": Layout(
        "plus", ((-1.0, 0.0), (0.0, -1.0), (1.0, 0.0), (0.0, 1.0)), (+1, -1, +1, -1),
        "Paper Table 2, '+' column with the sign convention of eq. (13): M1 rear CCW, "
        "M2 left CW, M3 front CCW, M4 right CW"),
}


def get_layout(name: str) -> Layout:
    """Return the layout preset ``name``; raise :class:`InputError` listing the known ones."""
    try:
        return LAYOUTS[name]
    except KeyError:
        raise InputError(f"unknown layout '{name}', expected one of {sorted(LAYOUTS)}",
                         field="layout") from None


def rotor_positions(layout: Layout, arm_length: float, cg=(0.0, 0.0, 0.0)) -> np.ndarray:
    """Rotor hub positions relative to the centre of gravity.

    Parameters
    ----------
    layout : Layout
        Motor numbering.
    arm_length : float
        Distance from the frame centre to each rotor axis [m].
    cg : array_like of 3 floats
        Centre of gravity relative to the frame centre [m].

    Returns
    -------
    numpy.ndarray, shape (n_motors, 3)
        Rotor positions in the body frame relative to the centre of gravity [m] (z of the rotor
        plane is 0 relative to the frame centre).
    """
    d = np.array(layout.directions, dtype=float) * float(arm_length)
    pos = np.column_stack([d, np.zeros(len(d))])
    return pos - np.asarray(cg, dtype=float)[None, :]


def allocation_matrix(positions, spins, c_m) -> np.ndarray:
    """Allocation matrix: body wrench per newton of each motor's thrust.

    Parameters
    ----------
    positions : array_like, shape (n, 3)
        Rotor positions relative to the centre of gravity [m].
    spins : array_like of n ints
        +1 counter-clockwise seen from above, -1 clockwise.
    c_m : float
        Reaction torque per unit thrust [m] (``tau_i = C_M T_i``).

    Returns
    -------
    numpy.ndarray, shape (4, n)
        Rows: total thrust [N/N], roll torque, pitch torque, yaw torque [N m/N]; columns: motors
        in the layout's numbering.
    """
    pos = np.asarray(positions, dtype=float)
    spins = np.asarray(spins, dtype=float)
    return np.vstack([np.ones(len(spins)), -pos[:, 1], pos[:, 0], c_m * spins])


def mixer_matrix(allocation) -> np.ndarray:
    """Mixer: motor thrusts [N] per unit of (total thrust [N], roll, pitch, yaw torque [N m]).

    The inverse of the allocation matrix, or its Moore-Penrose pseudo-inverse when it is not
    square.
    """
    a = np.asarray(allocation, dtype=float)
    if a.shape[0] == a.shape[1]:
        return np.linalg.inv(a)
    return np.linalg.pinv(a)
