"""What the tuning's rollouts track: recorded references and the problem's trajectories.

A :class:`Trajectory` is one rollout per scenario (a standard step, a doublet, a recorded
reference or a torque disturbance) with what it is used for (cost weights, constraints).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from quadtune.model import AXES
from quadtune.tuning.defaults import (CHANGE_DEG, HOLD_S, MIN_REFERENCE_SCALE_DEG, MOVE_DEG,
                                      REFERENCE_LEAD_S)
from quadtune.tuning.spec import TuneSpec

__all__ = ["Reference", "Trajectory", "trajectories"]


@dataclass(frozen=True)
class Reference:
    """A recorded reference for the objective: desired angles at the FC rate.

    Attributes
    ----------
    name : str
        Where it comes from (a recording's file name).
    angles : numpy.ndarray (N, 3)
        Desired roll, pitch, yaw [rad] relative to the first sample (yaw unwrapped), sample
        ``k`` at ``k / loop_rate``.
    """

    name: str
    angles: np.ndarray

    @classmethod
    def from_run(cls, run, window_s: float, lead_s: float = REFERENCE_LEAD_S) -> "Reference | None":
        """The recording's desired angles over ``window_s`` from just before they first move.

        Parameters
        ----------
        run : quadtune.stand.run.StandRun
        window_s : float
            Length [s].
        lead_s : float
            Time kept before the first change [s].

        Returns
        -------
        Reference or None
            None when the desired angles never move.
        """
        sp = np.asarray(run.setpoints[:, :3], float).copy()
        sp[:, 2] = np.unwrap(sp[:, 2])
        moving = np.nonzero(np.any(np.abs(sp - sp[0]) > math.radians(MOVE_DEG), axis=1))[0]
        if not moving.size:
            return None
        dt = 1.0 / run.fc.loop_rate_hz
        k0 = max(int(moving[0] - round(lead_s / dt)), 0)
        n = min(int(round(window_s / dt)), sp.shape[0] - k0)
        if n < 2:
            return None
        # relative to the window's start: the model starts level at rest (heading and trim are
        # not part of the manoeuvre)
        return cls(Path(str(run.recording.path)).name, sp[k0:k0 + n] - sp[k0])


@dataclass(frozen=True)
class Trajectory:
    """One rollout of the problem per scenario: a reference and what it is used for.

    Attributes
    ----------
    name : str
        ``"pitch step"``, ``"roll doublet"``, ``"recorded: <file>"``, ``"yaw disturbance"``.
    angles : numpy.ndarray (3, n)
        Desired roll, pitch, yaw [rad].
    weights : numpy.ndarray (3,)
        Axis weights of the cost (zeros: constraints only).
    scale : numpy.ndarray (3,)
        Normalisation of each axis' error [rad].
    step_axis : int or None
        The axis whose overshoot and settling are constrained (standard steps), None for
        other references.
    disturbance : numpy.ndarray (3,) or None
        A torque step at the plant input [N m] (disturbance rejection), None for tracking.
    """

    name: str
    angles: np.ndarray
    weights: np.ndarray
    scale: np.ndarray
    step_axis: int | None
    disturbance: np.ndarray | None = None

    @property
    def n(self) -> int:
        """Samples."""
        return self.angles.shape[1]

    @property
    def is_cost(self) -> bool:
        """Whether the rollout enters the objective."""
        return bool(np.any(self.weights > 0))

    def time_weights(self, objective: str, dt: float) -> np.ndarray:
        """Weights of the error samples [s^2 for ITAE, s for ISE].

        ITAE weighs each sample by the time since the current manoeuvre started: where the
        reference (zero before the start) changes after holding still for ``HOLD_S``. A step or
        each half of a doublet counts like a step response, a ramp from its first sample, and a
        reference that keeps moving (a chirp, stick inputs) from its start.
        """
        if objective != "itae":
            return np.full(self.n, dt)
        prev = np.concatenate([np.zeros((3, 1)), self.angles[:, :-1]], axis=1)
        changed = np.any(np.abs(self.angles - prev) > math.radians(CHANGE_DEG), axis=0)
        k = np.arange(self.n)
        hold = max(int(round(HOLD_S / dt)), 1)
        # a manoeuvre starts where the reference changes after holding still for HOLD_S
        count = np.concatenate([[0], np.cumsum(changed)])  # changes before each sample
        starts = changed & (count[k] - count[np.maximum(k - hold, 0)] == 0)
        last = np.maximum.accumulate(np.where(starts, k, 0))
        return (k - last) * dt * dt


def trajectories(spec: TuneSpec, dt: float, references=()) -> list:
    """The standard steps (constraints, and the cost for ``reference="steps"``) and the
    objective's doublets, recorded references and disturbance steps, as :class:`Trajectory`."""
    n = int(round(spec.duration_s / dt))
    steps = np.radians([spec.step_deg[a] for a in AXES])
    aw = np.array([spec.axis_weights.get(a, 1.0) for a in AXES], float)
    out = []
    for i, axis in enumerate(AXES):
        ang = np.zeros((3, n))
        ang[i] = steps[i]
        w = np.where(np.arange(3) == i, aw, 0.0) if spec.reference == "steps" else np.zeros(3)
        out.append(Trajectory(f"{axis} step", ang, w, np.full(3, steps[i]), i))
    if spec.reference == "doublets":
        nd = int(round(spec.doublet_s / dt))
        for i, axis in enumerate(AXES):
            ang = np.zeros((3, n))
            ang[i, :nd] = steps[i]
            ang[i, nd:2 * nd] = -steps[i]
            out.append(Trajectory(f"{axis} doublet", ang, np.where(np.arange(3) == i, aw, 0.0),
                                  np.full(3, steps[i]), None))
    elif spec.reference == "recorded":
        for ref in references:
            ang = np.asarray(ref.angles, float).T
            scale = np.maximum(np.max(np.abs(ang), axis=1), math.radians(MIN_REFERENCE_SCALE_DEG))
            out.append(Trajectory(f"recorded: {ref.name}", ang, aw, scale, None))
    if spec.disturbance_weight > 0:
        for i, axis in enumerate(AXES):
            d = np.zeros(3)
            d[i] = spec.disturbance_nm.get(axis, 0.0)
            if d[i]:
                out.append(Trajectory(f"{axis} disturbance", np.zeros((3, n)),
                                      np.where(np.arange(3) == i, spec.disturbance_weight * aw, 0.0),
                                      np.full(3, steps[i]), None, d))
    return out
