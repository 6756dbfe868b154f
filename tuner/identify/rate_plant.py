"""The rate plant of one axis: what the log's rate loop is identified as and the rate tuner
(:mod:`quadtune.tuning.rate_tune`) closes its loop around.

From the axis command ``u`` (``k`` times the PID sum / 1000) to the gyro rate, a lagged and
delayed integrator whose lag a share ``b_spin`` of the gain bypasses (yaw: the rotors' spin-up
reaction torque acts at once, their drag follows the lagged speed), damped by the air at the rate
``damping`` (0: a pure integrator):

    G(s) = k (b + b_spin tau s) exp(-d s) / (1000 (s + damping) (tau s + 1))
    [deg/s per PID-sum unit].
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["RateAxisPlant"]


@dataclass(frozen=True, kw_only=True)
class RateAxisPlant:
    """One corner of the rate plant of an axis.

    Attributes
    ----------
    b : float
        Angular acceleration per unit axis command [deg/s^2].
    tau : float
        Motor lag [s].
    d : float
        Delay [s].
    k : float
        Axis command per ``pidSum / 1000`` [1] (logged).
    b_spin : float
        The share of ``b`` that follows the delayed command without the motor lag [deg/s^2]
        (yaw: the rotors' spin-up reaction torque; 0 on roll and pitch): the rate sees
        ``(b - b_spin) m + b_spin u(t - d)`` with ``m`` the lagged command.
    damping : float
        Rate damping [1/s]: the body's rate decays as ``exp(-damping t)`` without a command
        (aerodynamic damping of the rotors and the frame; 0: none).
    """

    b: float
    tau: float
    d: float
    k: float = 1.0
    b_spin: float = 0.0
    damping: float = 0.0

    @property
    def gain(self) -> float:
        """Angular acceleration per PID-sum unit [deg/s^2]."""
        return self.k * self.b / 1000.0

    def response(self, f_hz) -> np.ndarray:
        """``G`` at ``f_hz`` [Hz]: gyro [deg/s] per PID-sum unit (infinite at 0 Hz without
        damping)."""
        s = 2j * np.pi * np.asarray(f_hz, float)
        with np.errstate(divide="ignore", invalid="ignore"):
            return (self.k / 1000.0 * (self.b + self.b_spin * self.tau * s) * np.exp(-s * self.d)
                    / ((s + self.damping) * (self.tau * s + 1)))
