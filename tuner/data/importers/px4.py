"""PX4 ULog flight logs -> canonical :class:`~quadtune.data.recording.Recording` (parsing by pyulog).

Topics used (instance 0), each converted to the recording's units:

=============================  ==========================================  ===================
columns                        topic and field                             conversion
=============================  ==========================================  ===================
``roll pitch yaw``             ``vehicle_attitude.q``                      quaternion -> deg
``roll_sp pitch_sp yaw_sp``    ``vehicle_attitude_setpoint.q_d``           quaternion -> deg
                               (else ``roll_body`` ...)                    rad -> deg
``p q r``                      ``vehicle_angular_velocity.xyz``            rad/s -> deg/s
                               (else ``vehicle_attitude.rollspeed`` ...,
                               else ``sensor_combined.gyro_rad``)
``p_sp q_sp r_sp``             ``vehicle_rates_setpoint.roll`` ...         rad/s -> deg/s
``torque_roll torque_pitch``   ``vehicle_torque_setpoint.xyz``              normalised (-1..1)
``torque_yaw``                 (the rate controller's output)
``cmd_1 .. cmd_4``             ``actuator_motors.control[0..3]``           0..1 (NaN -> 0)
                               (else ``actuator_outputs.output[0..3]``)    PWM us -> 0..1
``x y z``                      ``vehicle_local_position.x`` ...            m, NED
=============================  ==========================================  ===================

Logging dropouts of the gyro or the motors are listed in ``meta["gaps"]``. All series are
interpolated onto one uniform grid over the time span they share (default: the
attitude rate, or the rate of ``vehicle_angular_velocity`` when that is faster, as in a log with
``SDLOG_PROFILE`` "High rate" or "System identification": the rate loop's own signals set the
grid); angles are interpolated the short way round +-180 deg. ``[fc]`` holds the PX4 release
(``firmware_version`` from the ULog's ``ver_sw_release``) and ``[fc.native]`` the rate-loop
parameters and the ``CA_ROTOR*`` geometry (the control allocator's mix).
"""

from __future__ import annotations

import math
import os
from pathlib import Path

import numpy as np
import pandas as pd

from quadtune.model.errors import InputError

from quadtune.data.columns import TORQUE_SETPOINT_COLUMNS
from quadtune.data.defaults import PWM_RANGE_US, PX4_MIN_OVERLAP, QUATERNION_NORM_TOLERANCE
from quadtune.data.importers.registry import Importer, register, require_magic
from quadtune.data.table import Recording, find_gaps
from quadtune.data.validate import validate_recording

__all__ = ["IMPORTER", "NATIVE_PARAMETERS", "ULOG_MAGIC", "import_ulog", "quaternion_to_euler_deg",
           "read_ulog"]

ULOG_MAGIC = b"ULog\x01\x12\x35"
"""First bytes of every ULog file."""

NATIVE_PARAMETERS = tuple(
    [f"MC_{axis}RATE_{term}" for axis in ("ROLL", "PITCH", "YAW")
     for term in ("P", "I", "D", "K", "FF", "MAX")]
    + [f"MC_{axis}_P" for axis in ("ROLL", "PITCH", "YAW")]
    + ["MC_YAW_WEIGHT", "MC_RR_INT_LIM", "MC_PR_INT_LIM", "MC_YR_INT_LIM",
       "IMU_GYRO_CUTOFF", "IMU_DGYRO_CUTOFF", "IMU_GYRO_RATEMAX", "IMU_INTEG_RATE",
       "PWM_MAIN_MIN", "PWM_MAIN_MAX", "PWM_MAIN_RATE", "SYS_AUTOSTART", "CA_AIRFRAME",
       "CA_ROTOR_COUNT", "MC_YAW_TQ_CUTOFF", "MC_BAT_SCALE_EN", "THR_MDL_FAC", "SDLOG_PROFILE"]
    + [f"CA_ROTOR{i}_{c}" for i in range(8) for c in ("PX", "PY", "KM")])
"""PX4 parameters copied into ``[fc.native]`` when the log has them."""

_TOPICS = ["vehicle_attitude", "vehicle_attitude_setpoint", "vehicle_angular_velocity",
           "vehicle_rates_setpoint", "vehicle_torque_setpoint", "sensor_combined",
           "actuator_motors", "actuator_outputs", "vehicle_local_position"]
_DEG = 180.0 / math.pi


def read_ulog(path: str | os.PathLike, *, rate_hz: float | None = None) -> Recording:
    """Read a PX4 ULog into a recording on a uniform time grid.

    Parameters
    ----------
    path : path-like
        The ``.ulg`` file.
    rate_hz : float, optional
        Grid rate [Hz]; default: the median rate of ``vehicle_attitude``, or of
        ``vehicle_angular_velocity`` when that is faster.

    Returns
    -------
    Recording
        Columns ``t`` [s] (0 at the first grid point), ``roll pitch yaw`` [deg] and whatever else
        the log has (see the module docstring). ``meta`` holds ``[recording]`` (source, origin,
        topics used, topics missing), ``[vehicle] layout = "px4_quad_x"`` and ``[fc]``
        (firmware, loop rate from ``IMU_GYRO_RATEMAX`` when logged, ``[fc.native]`` gains).

    Raises
    ------
    InputError
        If the file is not a ULog, cannot be parsed or has no ``vehicle_attitude`` at all.
    """
    path = Path(path)
    ulog = _open_ulog(path)
    topics = {d.name: d.data for d in ulog.data_list if d.multi_id == 0}
    used: dict[str, str] = {}
    missing: list[str] = []
    series: list[tuple[str, np.ndarray, dict[str, np.ndarray]]] = []

    attitude = topics.get("vehicle_attitude")
    if attitude is None or not _has(attitude, "q[0]", "q[1]", "q[2]", "q[3]"):
        found = ", ".join(sorted(topics)) or "(none)"
        raise InputError(f"the log has no attitude (topic vehicle_attitude with q); topics "
                         f"found: {found}", path=path, field="vehicle_attitude")
    euler = quaternion_to_euler_deg(_stack(attitude, [f"q[{i}]" for i in range(4)]))
    series.append(("attitude", attitude["timestamp"],
                   {"roll": euler[:, 0], "pitch": euler[:, 1], "yaw": euler[:, 2]}))
    used["attitude"] = "vehicle_attitude.q"

    setpoint = topics.get("vehicle_attitude_setpoint")
    if setpoint is not None and _has(setpoint, *[f"q_d[{i}]" for i in range(4)]) and \
            np.all(np.abs(np.linalg.norm(_stack(setpoint, [f"q_d[{i}]" for i in range(4)]),
                                         axis=1) - 1.0) < QUATERNION_NORM_TOLERANCE):
        euler_sp = quaternion_to_euler_deg(_stack(setpoint, [f"q_d[{i}]" for i in range(4)]))
        used["attitude_setpoint"] = "vehicle_attitude_setpoint.q_d"
    elif setpoint is not None and _has(setpoint, "roll_body", "pitch_body", "yaw_body"):
        euler_sp = _stack(setpoint, ["roll_body", "pitch_body", "yaw_body"]) * _DEG
        used["attitude_setpoint"] = "vehicle_attitude_setpoint.roll_body"
    else:
        euler_sp = None
        missing.append("vehicle_attitude_setpoint")
    if euler_sp is not None:
        series.append(("attitude_setpoint", setpoint["timestamp"],
                       {"roll_sp": euler_sp[:, 0], "pitch_sp": euler_sp[:, 1],
                        "yaw_sp": euler_sp[:, 2]}))

    rates = _rates(topics, used, missing)
    if rates is not None:
        series.append(rates)

    rates_sp = topics.get("vehicle_rates_setpoint")
    if rates_sp is not None and _has(rates_sp, "roll", "pitch", "yaw"):
        values = _stack(rates_sp, ["roll", "pitch", "yaw"]) * _DEG
        series.append(("rate_setpoint", rates_sp["timestamp"],
                       {"p_sp": values[:, 0], "q_sp": values[:, 1], "r_sp": values[:, 2]}))
        used["rate_setpoint"] = "vehicle_rates_setpoint"
    else:
        missing.append("vehicle_rates_setpoint")

    torque = topics.get("vehicle_torque_setpoint")
    if torque is not None and _has(torque, "xyz[0]", "xyz[1]", "xyz[2]"):
        values = _stack(torque, ["xyz[0]", "xyz[1]", "xyz[2]"])
        series.append(("torque_setpoint", torque["timestamp"],
                       dict(zip(TORQUE_SETPOINT_COLUMNS, values.T))))
        used["torque_setpoint"] = "vehicle_torque_setpoint.xyz"
    else:
        missing.append("vehicle_torque_setpoint")

    parameters = _numeric_parameters(ulog.initial_parameters, path)
    notes: dict[str, object] = {}
    motors = _motors(topics, parameters, used, missing, notes)
    if motors is not None:
        series.append(motors)

    position = topics.get("vehicle_local_position")
    if position is not None and _has(position, "x", "y", "z"):
        series.append(("position", position["timestamp"],
                       {k: position[k].astype(float) for k in ("x", "y", "z")}))
        used["position"] = "vehicle_local_position (NED)"
    else:
        missing.append("vehicle_local_position")

    if rate_hz is None and rates is not None and used.get("rates") == \
            "vehicle_angular_velocity.xyz":
        rate_hz = max(_median_rate(attitude["timestamp"]), _median_rate(rates[1]))
    grid_us, frame, dropped = _common_grid(series, rate_hz, path)
    for name in dropped:
        used.pop(name, None)

    meta = {
        "recording": {
            "source": "px4_ulog",
            "origin": _origin(path, ulog),
            "licence": "unknown: the terms of the source log apply",
            "description": (f"PX4 ULog imported by quadtune; t = 0 at log time "
                            f"{int(grid_us[0])} us; resampled to "
                            f"{1e6 / np.median(np.diff(grid_us)):.4g} Hz"),
            "log_t0_us": int(grid_us[0]),
            "topics": used,
            "missing_topics": missing,
            "partial_topics": dropped,
            **notes,
        },
        "vehicle": {"layout": "px4_quad_x"},
        "fc": _fc_meta(parameters, ulog),
    }
    if "motor_count" in notes:                    # the motors the log commands, for the checks
        meta["fc"]["motor_count"] = meta["recording"].pop("motor_count")
    gaps = _dropouts(series, grid_us)
    if gaps:
        meta["gaps"] = gaps
    try:
        return validate_recording(Recording(frame, meta, None), allow_gaps=True)
    except InputError as exc:   # the log's values (a NaN gyro): name the log and its topic
        topic = used.get({"p": "rates", "q": "rates", "r": "rates"}.get(exc.field, exc.field), "")
        where = f" in {topic}" if topic else ""
        if exc.row is not None and 0 < exc.row <= len(frame):     # a grid row is no file row
            where += f" at t = {frame['t'].iloc[exc.row - 1]:.4g} s of the log"
        raise InputError(f"{exc.message}{where}", path=path, field=exc.field) from None


def import_ulog(path: Path, out_dir: Path, *, overwrite: bool = False) -> list[Path]:
    """Convert a ULog into ``out_dir/<stem>.csv`` + ``.toml`` (the registry's ``convert``).

    Returns
    -------
    list of pathlib.Path
        The one CSV file written.
    """
    return [read_ulog(path).save(out_dir / f"{path.stem}.csv", overwrite=overwrite)]


def quaternion_to_euler_deg(q: np.ndarray) -> np.ndarray:
    """ZYX Euler angles (roll, pitch, yaw) [deg] from quaternions ``[w, x, y, z]`` (PX4 order).

    Parameters
    ----------
    q : numpy.ndarray, shape (n, 4)
        Unit quaternions rotating body to NED.

    Returns
    -------
    numpy.ndarray, shape (n, 3)
        Roll, pitch, yaw in degrees; yaw in (-180, 180].
    """
    q = np.asarray(q, dtype=float)
    w, x, y, z = q[:, 0], q[:, 1], q[:, 2], q[:, 3]
    roll = np.arctan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y))
    pitch = np.arcsin(np.clip(2.0 * (w * y - z * x), -1.0, 1.0))
    yaw = np.arctan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
    return np.column_stack([roll, pitch, yaw]) * _DEG


# --------------------------------------------------------------------------------------------

def _open_ulog(path: Path):
    from pyulog import ULog                              # imported here: only this reader needs it

    require_magic(path, ULOG_MAGIC, "ULog file")
    try:
        return ULog(str(path), _TOPICS)
    except Exception as exc:                             # pyulog raises several types
        raise InputError(f"pyulog cannot parse the log ({type(exc).__name__}: {exc})",
                         path=path) from None


def _has(data: dict, *names: str) -> bool:
    return all(n in data for n in names) and len(data["timestamp"]) > 1


def _stack(data: dict, names: list[str]) -> np.ndarray:
    return np.column_stack([np.asarray(data[n], dtype=float) for n in names])


def _rates(topics, used, missing):
    velocity = topics.get("vehicle_angular_velocity")
    if velocity is not None and _has(velocity, "xyz[0]", "xyz[1]", "xyz[2]"):
        values, source = _stack(velocity, ["xyz[0]", "xyz[1]", "xyz[2]"]), velocity
        used["rates"] = "vehicle_angular_velocity.xyz"
    else:
        missing.append("vehicle_angular_velocity")
        attitude = topics["vehicle_attitude"]
        combined = topics.get("sensor_combined")
        if _has(attitude, "rollspeed", "pitchspeed", "yawspeed"):
            values = _stack(attitude, ["rollspeed", "pitchspeed", "yawspeed"])
            source = attitude
            used["rates"] = "vehicle_attitude.rollspeed"
        elif combined is not None and _has(combined, "gyro_rad[0]", "gyro_rad[1]", "gyro_rad[2]"):
            values = _stack(combined, ["gyro_rad[0]", "gyro_rad[1]", "gyro_rad[2]"])
            source = combined
            used["rates"] = "sensor_combined.gyro_rad"
        else:
            missing.append("sensor_combined")
            return None
    values = values * _DEG
    return ("rates", source["timestamp"], {"p": values[:, 0], "q": values[:, 1],
                                           "r": values[:, 2]})


_MAX_MOTORS = 12   # actuator_motors.control[0..11] (ActuatorMotors.msg NUM_CONTROLS)


def _motors(topics, parameters, used, missing, notes):
    motors = topics.get("actuator_motors")
    names = [f"cmd_{i}" for i in range(1, 5)]
    if motors is not None and _has(motors, *[f"control[{i}]" for i in range(4)]):
        values = _stack(motors, [f"control[{i}]" for i in range(4)])
        stopped = int(np.isnan(values).sum())
        if stopped:
            notes["motor_nan_as_zero"] = stopped   # PX4 logs NaN for stopped motors
        values = np.clip(np.nan_to_num(values, nan=0.0), 0.0, 1.0)
        used["motors"] = "actuator_motors.control"
        # outputs that ever carry a command: PX4 logs NaN for the motors the airframe lacks
        notes["motor_count"] = sum(1 for i in range(_MAX_MOTORS) if f"control[{i}]" in motors
                                   and np.isfinite(np.asarray(motors[f"control[{i}]"], float)).any())
        return ("motors", motors["timestamp"], dict(zip(names, values.T)))
    missing.append("actuator_motors")
    outputs = topics.get("actuator_outputs")
    if outputs is None or not _has(outputs, *[f"output[{i}]" for i in range(4)]):
        missing.append("actuator_outputs")
        return None
    pwm = _stack(outputs, [f"output[{i}]" for i in range(4)])
    low, high = [], []
    for i in range(1, 5):
        low.append(_pwm_limit(parameters, f"PWM_MAIN_MIN{i}", "PWM_MAIN_MIN", PWM_RANGE_US[0]))
        high.append(_pwm_limit(parameters, f"PWM_MAIN_MAX{i}", "PWM_MAIN_MAX", PWM_RANGE_US[1]))
    low, high = np.array(low), np.array(high)
    values = np.clip((pwm - low) / (high - low), 0.0, 1.0)
    used["motors"] = "actuator_outputs.output"
    notes["motor_pwm_range_us"] = [[float(a), float(b)] for a, b in zip(low, high)]
    return ("motors", outputs["timestamp"], dict(zip(names, values.T)))


def _dropouts(series, grid_us) -> list[list[float]]:
    """Where the gyro or the motors went silent (logging dropouts) on the grid's clock [s], as
    ``[t_before, t_after]``: interpolated over on the grid, so the rate fit leaves them out."""
    gaps = []
    for name, t_us, _ in series:
        if name in ("rates", "motors"):
            t_s = (np.asarray(t_us, dtype=float) - grid_us[0]) / 1e6
            gaps += [g for g in find_gaps(t_s) if g[1] > 0 and g[0] < t_s[-1]]
    merged: list[list[float]] = []
    for g in sorted(gaps):                       # one gap where both topics stop
        if merged and g[0] <= merged[-1][1]:
            merged[-1][1] = max(merged[-1][1], g[1])
        else:
            merged.append(list(g))
    return merged


def _median_rate(t_us) -> float:
    """Median sample rate [Hz] of a topic's time stamps [us], to 3 significant digits."""
    return float(f"{1e6 / float(np.median(np.diff(np.asarray(t_us, dtype=float)))):.3g}")


def _pwm_limit(parameters, per_channel, common, default):
    for name in (per_channel, common):
        value = parameters.get(name)
        if value is not None and value > 0:
            return float(value)
    return default


def _common_grid(series, rate_hz, path):
    """Interpolate every series onto one uniform grid over their shared span."""
    attitude_t = np.asarray(series[0][1], dtype=float)
    start, end = attitude_t[0], attitude_t[-1]
    kept, dropped = [], []
    for name, t_us, columns in series:
        t_us = np.asarray(t_us, dtype=float)
        overlap = min(end, t_us[-1]) - max(start, t_us[0])
        if name != "attitude" and overlap < PX4_MIN_OVERLAP * (end - start):
            dropped.append(name)
            continue
        kept.append((name, t_us, columns))
    lo = max(t[0] for _, t, _ in kept)
    hi = min(t[-1] for _, t, _ in kept)
    if rate_hz is None:
        rate_hz = 1e6 / float(np.median(np.diff(attitude_t)))
        rate_hz = float(f"{rate_hz:.3g}")
    if not (rate_hz > 0 and math.isfinite(rate_hz)):
        raise InputError(f"grid rate must be a positive number of Hz, got {rate_hz}", path=path,
                         field="rate_hz")
    step_us = 1e6 / rate_hz
    n = int(math.floor((hi - lo) / step_us)) + 1
    if n < 2:
        raise InputError("the logged topics share less than two grid samples of time",
                         path=path, field="timestamp")
    grid = lo + np.arange(n) * step_us
    frame = {"t": (grid - grid[0]) / 1e6}
    for name, t_us, columns in kept:
        order = np.argsort(t_us, kind="stable")
        t_sorted = t_us[order]
        unique = np.r_[True, np.diff(t_sorted) > 0]
        for column, values in columns.items():
            values = np.asarray(values, dtype=float)[order][unique]
            wraps = column in ("yaw", "yaw_sp", "roll", "roll_sp")
            if wraps:
                values = np.unwrap(values, period=360.0)
            resampled = np.interp(grid, t_sorted[unique], values)
            if wraps:
                resampled = (resampled + 180.0) % 360.0 - 180.0
            frame[column] = resampled
    return grid, pd.DataFrame(frame), dropped


def _numeric_parameters(parameters: dict, path: Path) -> dict:
    """The log's parameters, each an int or a float (ULog stores INT32 and FLOAT); anything
    else is a damaged log, refused naming the parameter."""
    for name, value in parameters.items():
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise InputError(f"parameter {name} holds {value!r:.40}, not a number (ULog stores "
                             "INT32 and FLOAT parameters): the log is damaged",
                             path=path, field=f"parameters.{name}")
    return dict(parameters)


def _fc_meta(parameters, ulog) -> dict:
    native = {}
    for name in NATIVE_PARAMETERS:
        if name in parameters:
            native[name] = _float32_value(parameters[name])
    fc = {"firmware": "px4"}
    release = ulog.get_version_info()          # ver_sw_release: (major, minor, patch, type)
    if release is not None and release[0] > 0:
        fc["firmware_version"] = f"{release[0]}.{release[1]}.{release[2]}"
    rate_max = parameters.get("IMU_GYRO_RATEMAX")
    if rate_max is not None and rate_max > 0:
        fc["loop_rate_hz"] = float(rate_max)            # rate loop runs on each gyro sample
    changed = sorted({name for _, name, _ in ulog.changed_parameters if name in native})
    if changed:
        fc["native_changed_in_flight"] = changed
    fc["native"] = native
    return fc


def _float32_value(value):
    """Parameters are stored as float32: 0.14000000059604645 -> 0.14."""
    if isinstance(value, float):
        return float(str(np.float32(value)))
    return int(value)


def _origin(path: Path, ulog) -> str:
    info = ulog.msg_info_dict
    parts = [path.name, "PX4 ULog"]
    if info.get("ver_hw"):
        parts.append(f"hardware {info['ver_hw']}")
    if info.get("ver_sw"):
        parts.append(f"firmware git {str(info['ver_sw'])[:12]}")
    return ", ".join(parts)


IMPORTER = register(Importer(
    kind="px4", description="a PX4 ULog (.ulg)", suffixes=(".ulg",), magic=ULOG_MAGIC,
    content="ULog file", read=read_ulog, convert=import_ulog))
"""PX4 ULog logs in the importer registry."""
