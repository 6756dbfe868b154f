"""Motor thrust per unit firmware output at the operating point, and the firmwares' thrust
linearisation.

Without a measured curve the slope is the vehicle's linear span ``thrust_max - thrust_min`` [N]
(quadtune's model assumes thrust linear in the command over that span). With a curve (thrust
against the normalised motor output 0..1, e.g. from a thrust stand) the slope is taken at hover,
through what the firmware does to linearise:

* PX4 ``THR_MDL_FAC`` = f (``src/lib/mixer_module/functions/FunctionMotors.hpp``, v1.14):
  the output x solves ``rel_thrust = f x^2 + (1 - f) x``;
* ArduPilot ``MOT_THST_EXPO`` = e with ``MOT_SPIN_MIN``/``MOT_SPIN_MAX``
  (``libraries/AP_Motors/AP_Motors_Thrust_Linearization.cpp``, 4.3+): the actuator ratio a solves
  ``thrust = (1 - e) a + e a^2`` and the output is ``spin_min + (spin_max - spin_min) a``;
* Betaflight with ``thrust_linear = 0`` (what quadtune writes): the output is the mix itself.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from quadtune.model import InputError

__all__ = ["ThrustCurve", "linear_span", "hover_thrust_per_motor"]


@dataclass(frozen=True, kw_only=True)
class ThrustCurve:
    """Measured static thrust against the normalised motor output.

    Attributes
    ----------
    output : numpy.ndarray
        Motor output, 0 (idle/min) .. 1 (full) [-], increasing.
    thrust : numpy.ndarray
        Thrust at each output [N], increasing.
    """

    output: np.ndarray
    thrust: np.ndarray

    def __post_init__(self):
        x = np.asarray(self.output, dtype=float).ravel()
        t = np.asarray(self.thrust, dtype=float).ravel()
        if x.size != t.size or x.size < 3:
            raise InputError("a thrust curve needs >= 3 (output, thrust) points of equal count",
                             field="thrust_curve")
        if np.any(np.diff(x) <= 0) or np.any(np.diff(t) < 0):
            raise InputError("thrust curve outputs must increase and thrust must not decrease",
                             field="thrust_curve")
        object.__setattr__(self, "output", x)
        object.__setattr__(self, "thrust", t)

    def _poly(self) -> np.poly1d:
        # a quadratic is the shape both PX4 and ArduPilot linearise against
        return np.poly1d(np.polyfit(self.output, self.thrust, 2))

    def thrust_at(self, x) -> np.ndarray:
        """Thrust [N] at output ``x`` (quadratic fit of the points)."""
        return self._poly()(x)

    def output_for(self, thrust: float) -> float:
        """Output [-] that gives ``thrust`` [N] (inverse of the fit, clipped to 0..1)."""
        grid = np.linspace(0.0, 1.0, 2001)
        return float(np.interp(thrust, self.thrust_at(grid), grid))

    def quadratic_factor(self) -> float:
        """f in ``T/T_span = f x^2 + (1 - f) x`` (least squares, clipped to 0..1): the value for
        PX4 ``THR_MDL_FAC`` and ArduPilot ``MOT_THST_EXPO``."""
        x = self.output
        r = (self.thrust - self.thrust_at(0.0)) / (self.thrust_at(1.0) - self.thrust_at(0.0))
        basis = x * x - x
        f = float(basis @ (r - x) / (basis @ basis))
        return min(max(f, 0.0), 1.0)

    def slope(self, hover_thrust: float, factor: float = 0.0, spin=(0.0, 1.0)) -> float:
        """Thrust per unit linearised command at ``hover_thrust`` [N].

        Parameters
        ----------
        hover_thrust : float
            Thrust of one motor at the operating point [N].
        factor : float
            The firmware's quadratic factor (``THR_MDL_FAC`` / ``MOT_THST_EXPO``); 0: none.
        spin : (float, float)
            Outputs the linearised command 0 and 1 map to (ArduPilot ``MOT_SPIN_MIN/MAX``).
        """
        lo, hi = spin
        x = self.output_for(hover_thrust)
        a = (x - lo) / (hi - lo)
        d_thrust_dx = float(self._poly().deriv()(x))
        return d_thrust_dx * (hi - lo) / ((1.0 - factor) + 2.0 * factor * a)


def linear_span(vehicle) -> float:
    """``thrust_max - thrust_min`` [N]: the slope when thrust is linear in the output."""
    return float(vehicle.motor.thrust_max - vehicle.motor.thrust_min)


def hover_thrust_per_motor(vehicle) -> float:
    """Mean motor thrust [N] holding the vehicle (no payload) in hover."""
    p = vehicle.physical_params()
    return float(np.mean(p.hover_thrust()))
