"""Simulations of the model: the paper's open-loop checks and closed-loop setpoint steps."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from quadtune.model import (ClosedLoop, FCConfig, Gains, InputError, ModelOptions, Payload, Plant,
                            Vehicle, mixer_matrix)
from quadtune.model.dynamics import PLANT_STATES

from quadtune.data.atomic import atomic_path, save_figure
from quadtune.stand.defaults import (CLOSED_LOOP_DURATION_S, CLOSED_LOOP_START_S,
                                     MAX_SETPOINT_DEG, OPEN_LOOP_DURATION_S,
                                     OPEN_LOOP_LOOP_RATE_HZ, OPEN_LOOP_START_S, TORQUE_FRACTION)

__all__ = ["MANOEUVRES", "Manoeuvre", "SimulationResult", "manoeuvre_targets",
           "simulate_manoeuvre", "simulate_setpoints", "parse_setpoints"]


@dataclass(frozen=True, kw_only=True)
class Manoeuvre:
    """An open-loop manoeuvre: the body wrench added to hover, as fractions of its range.

    Attributes
    ----------
    collective : float
        Added collective thrust [fraction of the weight].
    roll, pitch, yaw : float
        Added torque about each body axis [fraction of ``torque_fraction`` times the torque the
        hover thrusts can make on that axis]; signs as the FRD body axes.
    """

    collective: float = 0.0
    roll: float = 0.0
    pitch: float = 0.0
    yaw: float = 0.0


MANOEUVRES = {
    "hover": Manoeuvre(),
    "climb": Manoeuvre(collective=0.10),
    "roll-left": Manoeuvre(roll=-1.0),
    "roll-right": Manoeuvre(roll=1.0),
    "pitch-forward": Manoeuvre(pitch=-1.0),
    "pitch-back": Manoeuvre(pitch=1.0),
    "yaw-left": Manoeuvre(yaw=-1.0),
    "yaw-right": Manoeuvre(yaw=1.0),
}
"""Open-loop thrust patterns as in the paper's verification (Figs 10-13), from the geometry:
roll left is a negative roll torque (the right-hand motors raised), pitch forward a negative
pitch torque (nose down: rear motors raised), yaw left a negative yaw torque (counter-clockwise
seen from above)."""


@dataclass
class SimulationResult:
    """Time series of a simulation, SI units with angles in degrees (the recording format).

    Attributes
    ----------
    columns : dict of str -> numpy.ndarray
        ``t`` [s], ``roll, pitch, yaw`` [deg], ``p, q, r`` [deg/s], ``thrust_1..4`` [N],
        ``x, y, z`` [m] (NED: z down) and, in closed loop, ``roll_sp, pitch_sp, yaw_sp`` [deg],
        ``p_sp, q_sp, r_sp`` [deg/s], ``cmd_1..4`` [0..1], ``throttle`` [N].
    meta : dict
        What was simulated.
    """

    columns: dict
    meta: dict = field(default_factory=dict)

    def __getitem__(self, name) -> np.ndarray:
        return self.columns[name]

    def to_pandas(self):
        """The columns as a :class:`pandas.DataFrame`."""
        import pandas as pd

        return pd.DataFrame(self.columns)

    def to_csv(self, path) -> Path:
        """Write the CSV atomically; returns the path."""
        with atomic_path(path) as tmp:
            self.to_pandas().to_csv(tmp, index=False, float_format="%.9g")
        return Path(path)

    def plot(self, path=None):
        """Angles (with setpoints), motor thrusts and height over time; saved as PNG if ``path``."""
        from matplotlib.figure import Figure

        c = self.columns
        t = c["t"]
        fig = Figure(figsize=(8, 8))
        axes = fig.subplots(3, 1, sharex=True)
        for name, color in zip(("roll", "pitch", "yaw"), ("C0", "C1", "C2")):
            axes[0].plot(t, c[name], color=color, label=name)
            if f"{name}_sp" in c:
                axes[0].plot(t, c[f"{name}_sp"], color=color, ls="--", lw=1, label=f"{name} desired")
        axes[0].set_ylabel("angle [deg]")
        axes[0].legend(loc="best", fontsize=8, ncol=2)
        for i in range(1, 5):
            axes[1].plot(t, c[f"thrust_{i}"], label=f"M{i}")
        lim = self.meta.get("thrust_limits")
        if lim:
            for v in lim:
                axes[1].axhline(v, color="k", ls=":", lw=1)
        axes[1].set_ylabel("thrust [N]")
        axes[1].legend(loc="best", fontsize=8, ncol=4)
        axes[2].plot(t, -np.asarray(c["z"]), color="k")
        axes[2].set_ylabel("height -z [m]")
        axes[2].set_xlabel("time [s]")
        fig.suptitle(self.meta.get("title", "quadtune simulation"))
        return save_figure(fig, path)


def manoeuvre_targets(vehicle: Vehicle, name: str, payload: Payload | None = None,
                      torque_fraction: float = TORQUE_FRACTION) -> np.ndarray:
    """Per-motor thrust [N] of an open-loop manoeuvre (:data:`MANOEUVRES`).

    The wrench is hover plus ``torque_fraction`` of the largest torque the hover thrust allows on
    that axis, mapped to motors with the mixer computed from the geometry.
    """
    if name not in MANOEUVRES:
        raise InputError(f"unknown manoeuvre '{name}', expected one of {list(MANOEUVRES)}",
                         field="manoeuvre")
    p = vehicle.physical_params(payload)
    alloc = p.allocation()
    weight = p.mass * p.g
    hover = p.hover_thrust()
    # half the torque the hover thrusts could make on each axis: that axis' natural scale
    axis_scale = 0.5 * np.abs(alloc[1:]) @ hover
    move = MANOEUVRES[name]
    torque = np.array([move.roll, move.pitch, move.yaw])
    wrench = np.array([weight * (1 + move.collective), *(torque_fraction * axis_scale * torque)])
    return mixer_matrix(alloc) @ wrench


def simulate_manoeuvre(vehicle: Vehicle, name: str, duration: float = OPEN_LOOP_DURATION_S, *,
                       payload: Payload | None = None, options: ModelOptions | None = None,
                       start: float = OPEN_LOOP_START_S) -> SimulationResult:
    """Open-loop run of a manoeuvre: hover until ``start`` [s], then the thrust pattern."""
    options = options or ModelOptions(
        loop_rate_hz=float(vehicle.fc.get("loop_rate_hz", OPEN_LOOP_LOOP_RATE_HZ)))
    n = _steps(duration, options)
    p = vehicle.physical_params(payload)
    targets = np.tile(p.hover_thrust(), (n, 1))
    k0 = min(n, int(round(start / options.dt)))
    targets[k0:] = manoeuvre_targets(vehicle, name, payload)
    xs = Plant(options).simulate(p, targets)[:n]
    t = np.arange(n) * options.dt
    cols = {"t": t}
    for name_, idx in (("x", 0), ("y", 1), ("z", 2)):
        cols[name_] = xs[:, idx]
    for name_, idx in (("roll", 6), ("pitch", 7), ("yaw", 8), ("p", 9), ("q", 10), ("r", 11)):
        cols[name_] = np.degrees(xs[:, idx])
    for i in range(4):
        cols[f"thrust_{i + 1}"] = xs[:, 12 + i]
    return SimulationResult(cols, {"title": f"{vehicle.name}: open loop, {name}",
                                   "manoeuvre": name, "mode": "open_loop",
                                   "thrust_limits": [p.thrust_min, p.thrust_max],
                                   "states": PLANT_STATES})


def parse_setpoints(items) -> dict:
    """``["pitch=12", "roll=-5"]`` -> ``{"pitch": 12.0, "roll": -5.0}`` (degrees)."""
    out = {}
    for item in items or ():
        for part in str(item).split(","):
            if not part.strip():
                continue
            key, sep, value = part.partition("=")
            key = key.strip()
            if not sep or key not in ("roll", "pitch", "yaw"):
                raise InputError(f"expected AXIS=DEG with AXIS roll, pitch or yaw, got '{part}'",
                                 field="--setpoint")
            try:
                out[key] = float(value)
            except ValueError:
                raise InputError(f"expected a number of degrees, got '{value}'",
                                 field="--setpoint") from None
            if not math.isfinite(out[key]) or abs(out[key]) > MAX_SETPOINT_DEG:
                raise InputError(f"expected |angle| <= {MAX_SETPOINT_DEG:g} deg, got {value}",
                                 field="--setpoint")
    return out


def simulate_setpoints(vehicle: Vehicle, steps: dict,
                       duration: float = CLOSED_LOOP_DURATION_S, *, gains: Gains | None = None, payload: Payload | None = None,
                       options: ModelOptions | None = None, start: float = CLOSED_LOOP_START_S,
                       compiled: bool = False) -> SimulationResult:
    """Closed-loop setpoint step: level hover until ``start`` [s], then the angles ``steps`` [deg].

    The FC is configured for the vehicle without payload (its mixer, the shipped ``[fc]``
    settings); the plant carries the payload when given; throttle holds the nominal hover thrust.
    """
    fc = FCConfig.from_vehicle(vehicle)
    options = options or ModelOptions(loop_rate_hz=fc.loop_rate_hz)
    if gains is None:
        if "gains" not in vehicle.fc:
            raise InputError("the vehicle file has no [fc.gains] and no gains were given",
                             path=vehicle.path, field="fc.gains")
        gains = Gains.from_dict(vehicle.fc["gains"], path=vehicle.path, prefix="fc.gains")
    n = _steps(duration, options)
    truth = vehicle.physical_params(payload)
    sp = np.zeros((n, 4))
    sp[:, 3] = vehicle.mass * truth.g
    k0 = min(n, int(round(start / options.dt)))
    for i, axis in enumerate(("roll", "pitch", "yaw")):
        sp[k0:, i] = math.radians(steps.get(axis, 0.0))
    res = ClosedLoop(options).simulate(truth, gains, fc, sp, compiled=compiled)
    y = dict(zip(res["output_names"], res["y"].T))
    cols = {"t": res["t"]}
    for i, axis in enumerate(("roll", "pitch", "yaw")):
        cols[f"{axis}_sp"] = np.degrees(sp[:, i])
    for name in ("roll", "pitch", "yaw", "p", "q", "r", "p_sp", "q_sp", "r_sp"):
        cols[name] = np.degrees(y[name])
    for i in range(1, 5):
        cols[f"thrust_{i}"] = y[f"thrust_{i}"]
    for i in range(1, 5):
        cols[f"cmd_{i}"] = y[f"cmd_{i}"]
    for name in ("x", "y", "z"):
        cols[name] = y[name]
    cols["throttle"] = sp[:, 3]
    desc = ", ".join(f"{k}={v:g} deg" for k, v in steps.items()) or "level"
    return SimulationResult(cols, {"title": f"{vehicle.name}: closed loop, {desc}",
                                   "mode": "closed_loop", "setpoints_deg": dict(steps),
                                   "gains": gains.to_dict(),
                                   "thrust_limits": [truth.thrust_min, truth.thrust_max]})


def _steps(duration: float, options: ModelOptions) -> int:
    if not (math.isfinite(duration) and duration > 0):
        raise InputError(f"expected a duration > 0 s, got {duration}", field="--duration")
    return max(1, int(round(duration / options.dt)))
