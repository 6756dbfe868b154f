"""Gains in the flight controllers' own parameter formats: PX4, Betaflight, ArduPilot.

All three act on normalised axis commands; a unit command becomes a torque through the motors'
range and the geometry, the vehicle's *actuator effectiveness* ``tau_unit`` [N m per unit
command], computed from the mixer (:func:`actuator_effectiveness`):

* PX4 and ArduPilot: a unit roll/pitch/yaw command moves the motor that the axis drives most by
  half of its thrust range (their mixers are normalised so that full commands span the motor
  output around mid-range). Rate gains act on rad/s: ``rate_p = MC_ROLLRATE_P * MC_ROLLRATE_K *
  tau_unit`` (PX4), ``rate_p = ATC_RAT_RLL_P * tau_unit`` (ArduPilot); I and D likewise on
  rad/s integrated and differentiated; angle gains are 1/s directly.
* Betaflight: the PID sum divided by 1000 moves the motors with mixer coefficients of +-1 over
  the full range, and its terms act on deg/s with the internal scales ``P 0.032029``,
  ``I 0.244381``, ``D 0.000529``; angle mode: ``angle_p = p_level / 10``. Its feed-forward acts
  on the setpoint's derivative, not on the setpoint, so ``rate_ff`` has no Betaflight value.

Each writer rounds to what the format stores (Betaflight: integers), and each reader returns
the physical gains, so that ``read(write(g))`` equals ``g`` within that rounding.
"""

from __future__ import annotations

import math
import re
from pathlib import Path

import numpy as np

from quadtune.model import AXES, AxisGains, Gains, InputError, Vehicle, mixer_matrix

from quadtune.data.atomic import write_text

__all__ = ["actuator_effectiveness", "to_px4", "from_px4", "to_betaflight", "from_betaflight",
           "to_ardupilot", "from_ardupilot", "write_formats", "BF_SCALE", "FORMATS"]

BF_SCALE = {"p": 0.032029, "i": 0.244381, "d": 0.000529}
"""Betaflight's internal PID scales (pid.h: PTERM_SCALE, ITERM_SCALE, DTERM_SCALE)."""
_DEG = 180.0 / math.pi
_PX4_AXES = {"roll": ("MC_ROLLRATE", "MC_ROLL_P"), "pitch": ("MC_PITCHRATE", "MC_PITCH_P"),
             "yaw": ("MC_YAWRATE", "MC_YAW_P")}
_AP_AXES = {"roll": "RLL", "pitch": "PIT", "yaw": "YAW"}


def actuator_effectiveness(vehicle: Vehicle, half_range: bool = True) -> dict:
    """Torque [N m] per unit normalised command on each axis.

    Parameters
    ----------
    vehicle : Vehicle
        Its geometry (without payload, as the FC is configured) and motor thrust range.
    half_range : bool
        True for PX4/ArduPilot (a unit command moves the most-driven motor by half its range),
        False for Betaflight (by its full range).
    """
    p = vehicle.physical_params()
    alloc = p.allocation()
    mix = mixer_matrix(alloc)
    span = (p.thrust_max - p.thrust_min) * (0.5 if half_range else 1.0)
    out = {}
    for i, axis in enumerate(AXES, start=1):
        column = mix[:, i] / np.abs(mix[:, i]).max()  # unit command: largest motor offset = 1
        out[axis] = float(alloc[i] @ column * span)
    return out


def _phys(gains: Gains, axis: str) -> AxisGains:
    return getattr(gains, axis)


def to_px4(gains: Gains, tau_unit: dict) -> dict:
    """PX4 parameters (MC_*RATE_P/I/D/FF with K = 1, MC_*_P, IMU_DGYRO_CUTOFF)."""
    out = {}
    for axis, (rate, angle) in _PX4_AXES.items():
        g, t = _phys(gains, axis), tau_unit[axis]
        out[f"{rate}_P"] = g.rate_p / t
        out[f"{rate}_I"] = g.rate_i / t
        out[f"{rate}_D"] = g.rate_d / t
        out[f"{rate}_FF"] = g.rate_ff / t
        out[f"{rate}_K"] = 1.0
        out[angle] = g.angle_p
    out["IMU_DGYRO_CUTOFF"] = gains.roll.d_cutoff_hz
    return out


def from_px4(params: dict, tau_unit: dict) -> Gains:
    """Physical gains from PX4 parameters."""
    axes = []
    for axis, (rate, angle) in _PX4_AXES.items():
        t = tau_unit[axis]
        k = float(params.get(f"{rate}_K", 1.0))
        axes.append(AxisGains(angle_p=float(params[angle]), rate_p=k * float(params[f"{rate}_P"]) * t,
                              rate_i=k * float(params[f"{rate}_I"]) * t,
                              rate_d=k * float(params[f"{rate}_D"]) * t,
                              d_cutoff_hz=float(params.get("IMU_DGYRO_CUTOFF", 30.0)),
                              rate_ff=float(params.get(f"{rate}_FF", 0.0)) * t))
    return Gains(*axes)


def to_betaflight(gains: Gains, tau_unit: dict) -> dict:
    """Betaflight CLI values (integers): p_roll, i_roll, d_roll, ..., p_level, dterm_lpf1_static_hz."""
    out = {}
    for axis in AXES:
        g, t = _phys(gains, axis), tau_unit[axis]
        per_deg = 1000.0 / (t * _DEG)  # PID-sum units per (N m per rad/s) ...
        out[f"p_{axis}"] = int(round(g.rate_p * per_deg / BF_SCALE["p"]))
        out[f"i_{axis}"] = int(round(g.rate_i * per_deg / BF_SCALE["i"]))
        out[f"d_{axis}"] = int(round(g.rate_d * per_deg / BF_SCALE["d"]))
    out["p_level"] = int(round(10 * 0.5 * (gains.roll.angle_p + gains.pitch.angle_p)))
    out["dterm_lpf1_static_hz"] = int(round(gains.roll.d_cutoff_hz))
    return out


def from_betaflight(values: dict, tau_unit: dict, yaw_angle_p: float = 0.0) -> Gains:
    """Physical gains from Betaflight values (yaw has no angle loop in Betaflight)."""
    axes = []
    for axis in AXES:
        t = tau_unit[axis]
        per_unit = t * _DEG / 1000.0
        angle_p = float(values["p_level"]) / 10.0 if axis != "yaw" else yaw_angle_p
        axes.append(AxisGains(angle_p=angle_p,
                              rate_p=float(values[f"p_{axis}"]) * BF_SCALE["p"] * per_unit,
                              rate_i=float(values[f"i_{axis}"]) * BF_SCALE["i"] * per_unit,
                              rate_d=float(values[f"d_{axis}"]) * BF_SCALE["d"] * per_unit,
                              d_cutoff_hz=float(values.get("dterm_lpf1_static_hz", 100.0))))
    return Gains(*axes)


def to_ardupilot(gains: Gains, tau_unit: dict) -> dict:
    """ArduPilot parameters ATC_RAT_{RLL,PIT,YAW}_{P,I,D,FF,FLTD}, ATC_ANG_*_P."""
    out = {}
    for axis, code in _AP_AXES.items():
        g, t = _phys(gains, axis), tau_unit[axis]
        out[f"ATC_RAT_{code}_P"] = g.rate_p / t
        out[f"ATC_RAT_{code}_I"] = g.rate_i / t
        out[f"ATC_RAT_{code}_D"] = g.rate_d / t
        out[f"ATC_RAT_{code}_FF"] = g.rate_ff / t
        out[f"ATC_RAT_{code}_FLTD"] = g.d_cutoff_hz
        out[f"ATC_ANG_{code}_P"] = g.angle_p
    return out


def from_ardupilot(params: dict, tau_unit: dict) -> Gains:
    """Physical gains from ArduPilot parameters."""
    axes = []
    for axis, code in _AP_AXES.items():
        t = tau_unit[axis]
        axes.append(AxisGains(angle_p=float(params[f"ATC_ANG_{code}_P"]),
                              rate_p=float(params[f"ATC_RAT_{code}_P"]) * t,
                              rate_i=float(params[f"ATC_RAT_{code}_I"]) * t,
                              rate_d=float(params[f"ATC_RAT_{code}_D"]) * t,
                              d_cutoff_hz=float(params.get(f"ATC_RAT_{code}_FLTD", 20.0)),
                              rate_ff=float(params.get(f"ATC_RAT_{code}_FF", 0.0)) * t))
    return Gains(*axes)


# -- files ----------------------------------------------------------------------------------

def _px4_text(params: dict, header: str) -> str:
    lines = [f"# {line}" for line in header.splitlines()]
    lines.append("# Vehicle-Id Component-Id Name Value Type")
    for name, value in params.items():
        lines.append(f"1\t1\t{name}\t{value:.6g}\t9")
    return "\n".join(lines) + "\n"


def read_px4_params(path) -> dict:
    """A QGroundControl/PX4 parameter file (tab-separated: vehicle, component, name, value, type)."""
    out = {}
    for k, line in enumerate(Path(path).read_text().splitlines(), start=1):
        if not line.strip() or line.startswith("#"):
            continue
        parts = line.split("\t")
        if len(parts) < 4:
            raise InputError(f"expected 'vehicle component name value type', got '{line}'",
                             path=path, row=k)
        out[parts[2]] = float(parts[3])
    return out


def _bf_text(values: dict, header: str) -> str:
    lines = [f"# {line}" for line in header.splitlines()]
    lines += [f"set {name} = {value}" for name, value in values.items()]
    return "\n".join(lines + ["save"]) + "\n"


def read_betaflight_cli(path) -> dict:
    """``set name = value`` lines of a Betaflight CLI dump."""
    out = {}
    for line in Path(path).read_text().splitlines():
        m = re.match(r"\s*set\s+(\w+)\s*=\s*(-?\d+(?:\.\d+)?)\s*$", line)
        if m:
            out[m.group(1)] = float(m.group(2))
    return out


def _ap_text(params: dict, header: str) -> str:
    lines = [f"# {line}" for line in header.splitlines()]
    lines += [f"{name},{value:.6g}" for name, value in params.items()]
    return "\n".join(lines) + "\n"


def read_ardupilot_params(path) -> dict:
    """``NAME,VALUE`` lines of an ArduPilot parameter file."""
    out = {}
    for k, line in enumerate(Path(path).read_text().splitlines(), start=1):
        if not line.strip() or line.startswith("#"):
            continue
        name, sep, value = line.partition(",")
        if not sep:
            raise InputError(f"expected NAME,VALUE, got '{line}'", path=path, row=k)
        out[name.strip()] = float(value)
    return out


FORMATS = {
    "px4": ("px4.params", True, to_px4, _px4_text),
    "betaflight": ("betaflight_cli.txt", False, to_betaflight, _bf_text),
    "ardupilot": ("ardupilot.param", True, to_ardupilot, _ap_text),
}


def write_formats(gains: Gains, vehicle: Vehicle, out_dir, note: str = "") -> dict:
    """Write the gains in every FC format into ``out_dir``; returns ``{format: path}``."""
    out = {}
    for name, (filename, half, to_fmt, text) in FORMATS.items():
        tau = actuator_effectiveness(vehicle, half_range=half)
        header = (f"quadtune gains for {vehicle.name} ({name}). {note}\n"
                  f"actuator effectiveness [N m per unit command]: "
                  + ", ".join(f"{a} {tau[a]:.5g}" for a in AXES))
        if name == "betaflight" and any(getattr(gains, a).rate_ff for a in AXES):
            header += "\nrate_ff not converted: Betaflight's feed-forward acts on the setpoint derivative"
        out[name] = write_text(Path(out_dir) / filename, text(to_fmt(gains, tau), header))
    return out
