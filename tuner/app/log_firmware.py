"""What a flight log's firmware means for tuning from it: one small description per firmware.

:func:`quadtune.app.log_tune.tune_flight_log` is the same for every firmware; what differs is
said here (:class:`LogFirmware`): which header keys hold the gains that flew and in which units,
what the controller's logged output is, the D filter, the output limit and how the tuned gains
become the firmware's parameter values. The tuner (:mod:`quadtune.tuning.rate_tune`) works in
*controller units* ("PID-sum units"): the controller output of which 1/1000 is the mixer input.

* Betaflight (:class:`BetaflightLog`): the PID sum, its terms logged as ``term_[pidf]_<axis>``;
  gains ``p_roll`` ... scaled by ``BF_SCALES`` of :mod:`quadtune.firmware.betaflight`
  (``pid.h``, ``pid_init.c``), the mixer input is ``pidSum / 1000`` (``mixer.c``).
* PX4 (:class:`Px4Log`), v1.14/v1.15 ``src/lib/rate_control/rate_control.cpp`` with the gains set
  in ``src/modules/mc_rate_control/MulticopterRateControl.cpp``:
  ``torque_sp = K (P e + I int e - D d(omega)/dt) + FF omega_sp`` in rad/s, normalised torque
  (``vehicle_torque_setpoint.xyz``, -1..1, the control allocator's input). Controller units are
  ``1000 m_axis torque_sp`` with ``m_axis`` the axis command per unit torque through PX4's
  normalised mix (0.7071 roll and pitch, 1 yaw on a quad X, :meth:`Px4Log.motor_share`): the
  same motor differential as Betaflight's PID sum, so the tuner's limits and steps in PID-sum
  units mean the same motor motion on both firmwares; ``kp = 1000 m_axis K P pi / 180`` per
  deg/s. The D input is the gyro after its notch and ``IMU_GYRO_CUTOFF`` filters (the signal
  logged as ``vehicle_angular_velocity``), differentiated per sample and low-passed first-order
  (``AlphaFilter``) at ``IMU_DGYRO_CUTOFF``
  (``src/modules/sensors/vehicle_angular_velocity/VehicleAngularVelocity.cpp``
  ``FilterAngularAcceleration``, ``.hpp`` ``_lp_filter_acceleration`` at PX4-Autopilot commit
  85e60904): the tuner's D on the logged gyro through a PT1. The gyro filters' lag is in the
  rate fit's delay. PX4's FF acts on the rate setpoint itself (not its derivative, as
  Betaflight's), so it is not in the tuner's model: the flown FF is kept in the file and said so.
  The tuner's units are ``1e-4`` of PX4's P and I and ``1e-5`` of D (``K`` folded in) so that
  its whole-unit rounding is finer than the metadata's increments (0.01, 0.01, 0.0005 in
  ``mc_rate_control_params.c``, commit 00ba1d75); :func:`quadtune.firmware.propose.propose`
  then splits ``K x P`` into ``MC_*RATE_K`` and ``MC_*RATE_P`` inside their ranges.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from quadtune.model import InputError
from quadtune.model.geometry import allocation_matrix, get_layout, rotor_positions

from quadtune.firmware.base import DEG_PER_RAD
from quadtune.firmware.betaflight import ADAPTER as BETAFLIGHT, BF_SCALES, YAW_I_FACTOR
from quadtune.firmware.px4 import ADAPTER as PX4, px4_normalised_mix
from quadtune.identify import defaults as ID
from quadtune.tuning.rate_tune import PidGains

__all__ = ["LogFirmware", "BetaflightLog", "Px4Log", "LOG_FIRMWARES", "log_firmware_of",
           "PX4_TORQUE_COLUMNS", "PX4_HIGH_RATE_HINT"]

PX4_TORQUE_COLUMNS = {"roll": "torque_roll", "pitch": "torque_pitch", "yaw": "torque_yaw"}
"""Columns of ``vehicle_torque_setpoint.xyz`` [normalised, -1..1] in an imported ULog."""
PX4_HIGH_RATE_HINT = ("log with SDLOG_PROFILE bit 4 'High rate' (+16: vehicle_angular_velocity, "
                      "vehicle_torque_setpoint and actuator_motors at the logger's full rate, "
                      "~250 Hz) or bit 3 'System identification' (+8), reboot, and fly again")
"""What a pilot does about a PX4 log too slow for the rate fit (logger ``params.c``)."""

_ANGLE_P_BF = 5.0          # [1/s] angle_level_strength 50, Betaflight's default (not identified)
_FILTER_KIND = {0: "pt1", 1: "biquad", 2: "pt2", 3: "pt3"}
_BF_OUTPUT_LIMIT = 1000.0  # pidsum_limit default when the header has none
_PX4_UNIT = {"p": 1e-4, "i": 1e-4, "d": 1e-5}    # PX4 value per tuner unit (K folded in)
_PX4_OUTPUT_LIMIT = 1000.0     # x m_axis: a unit torque setpoint is the allocator's range
_PX4_DGYRO_DEFAULT_HZ = 30.0   # IMU_DGYRO_CUTOFF default (imu_gyro_parameters.c, v1.14)
_PX4_AXIS = {"roll": "MC_ROLLRATE", "pitch": "MC_PITCHRATE", "yaw": "MC_YAWRATE"}
_PX4_INT_LIM = {"roll": "MC_RR_INT_LIM", "pitch": "MC_PR_INT_LIM", "yaw": "MC_YR_INT_LIM"}
_PX4_ANGLE = {"roll": "MC_ROLL_P", "pitch": "MC_PITCH_P", "yaw": "MC_YAW_P"}
_PX4_ANGLE_DEFAULT = {"roll": 6.5, "pitch": 6.5, "yaw": 2.8}   # mc_att_control_params.c
_PX4_PER_RAD = 1000.0 / DEG_PER_RAD   # controller units per (torque_sp per rad/s), per deg/s


class LogFirmware:
    """What tuning from a log needs to know about its firmware (one subclass per firmware).

    Attributes
    ----------
    family : str
        ``[fc].firmware`` of the log.
    default_firmware : str
        ``"family@version"`` of the written file when none is given.
    gain_key : str
        The ``fc.native`` key that must be there (the roll P that flew).
    output_name : str
        What the controller units are, in words (for the report).
    tuner_unit : dict
        Firmware value per tuner unit of ``"p"``, ``"i"``, ``"d"``.
    """

    family = ""
    default_firmware = ""
    gain_key = ""
    output_name = ""
    tuner_unit = {"p": 1.0, "i": 1.0, "d": 1.0}

    def default_for(self, fc: dict) -> str:
        """The file's ``"family@version"`` when none is asked for, given the log's ``[fc]``."""
        return self.default_firmware

    def check(self, rec, path) -> None:
        """Refuse a log this firmware's path cannot tune (InputError naming file and field).

        Parameters
        ----------
        rec : Recording
        path : path-like
        """
        if self.gain_key not in rec.meta.get("fc", {}).get("native", {}):
            raise InputError(f"tuning from a {self.family} log needs its gains in the header "
                             f"(fc.native {self.gain_key} ...)", path=path, field="fc.native")

    def flown(self, native: dict, axis: str) -> PidGains:
        """The gains that flew on ``axis`` in controller units with their D filter."""
        raise NotImplementedError

    def flown_native(self, native: dict, axis: str) -> dict:
        """The flown gains as the firmware names them (for the report)."""
        raise NotImplementedError

    def scales(self, native: dict, axis: str) -> dict:
        """Controller units per tuner unit of ``"p"``, ``"i"``, ``"d"``."""
        raise NotImplementedError

    def output(self, rec, axis: str):
        """The logged controller output of ``axis`` [controller units], or None."""
        raise NotImplementedError

    def dterm(self, rec, axis: str):
        """The logged D term of ``axis`` [controller units], or None."""
        return None

    def d_filter(self, native: dict) -> tuple:
        """The flown D low-pass stages ``(kind, cutoff_hz)``."""
        raise NotImplementedError

    def proposed_filter(self, native: dict) -> tuple:
        """The D low-pass stages of the proposal (the flown first stage as a PT1)."""
        flown = self.d_filter(native)
        return (("pt1", flown[0][1] if flown else 100.0),)

    def output_limit(self, native: dict, axis: str) -> float:
        """The firmware's limit of the controller output [controller units]."""
        raise NotImplementedError

    def physical_scale(self, axis: str, term: str, norm) -> float:
        """Physical gain per firmware unit of ``term`` (``"p"``, ``"i"``, ``"d"``) on ``axis``
        [N m s/rad, N m/rad, N m s^2/rad] under the normalisation ``norm``."""
        raise NotImplementedError

    def to_native(self, tuned: dict) -> dict:
        """Tuner units -> firmware values (``"p"``, ``"i"``, ``"d"``)."""
        return {k: v * self.tuner_unit[k] for k, v in tuned.items()}

    def angle_p(self, native: dict, axis: str) -> float:
        """Angle-loop P [1/s] written with the rate gains."""
        raise NotImplementedError

    def rate_ff(self, native: dict, axis: str, norm) -> float:
        """Physical rate feed-forward written with the rate gains [N m s/rad]."""
        return 0.0

    def params(self, native: dict):
        """The log's parameters for the normalisation and the file (None: the geometry's)."""
        return None

    def vehicle_for_file(self, vehicle, native: dict, norm):
        """The vehicle handed to :func:`~quadtune.firmware.propose.propose`: its FC settings
        replaced by the log's where the file would otherwise take them from the vehicle."""
        return vehicle

    def version_problem(self, fc: dict, firmware: str):
        """A reason not to flash when the log's firmware differs from the file's, or None."""
        return None

    def notes(self, native: dict) -> list:
        """What the model leaves out for these settings (for the report)."""
        return []

    def command_per_output(self, rec, layout) -> dict:
        """Axis command per ``output / 1000`` when the output is not logged, from the mix."""
        raise InputError(f"the {self.family} log has no controller output to scale the gains",
                         path=rec.path, field="controller output")


class BetaflightLog(LogFirmware):
    """Betaflight 4.x blackbox logs (see the module docstring)."""

    family = "betaflight"
    default_firmware = "betaflight@4.3"
    gain_key = "p_roll"
    output_name = "PID sum"

    def _scales(self, axis):
        return {k: BF_SCALES[k] * (YAW_I_FACTOR if (k == "i" and axis == "yaw") else 1.0)
                for k in ("p", "i", "d")}

    def scales(self, native, axis):
        return self._scales(axis)

    def flown(self, native, axis):
        s = self._scales(axis)
        return PidGains(kp=native.get(f"p_{axis}", 0) * s["p"],
                        ki=native.get(f"i_{axis}", 0) * s["i"],
                        kd=native.get(f"d_{axis}", 0) * s["d"],
                        kf=native.get(f"f_{axis}", 0) * BF_SCALES["f"] / 100.0,
                        d_filter=self.d_filter(native))

    def flown_native(self, native, axis):
        return {k: native.get(f"{k}_{axis}", 0) for k in "pidf"}

    def output(self, rec, axis):
        return sum(rec.data[c].to_numpy(float) for c in
                   (f"term_{x}_{axis}" for x in "pidf") if c in rec.data)

    def dterm(self, rec, axis):
        c = f"term_d_{axis}"
        return rec.data[c].to_numpy(float) if c in rec.data else None

    def d_filter(self, native):
        """The flown D-term low-pass stages from the log header (4.2 and 4.3+ names)."""
        dyn = native.get("dterm_lowpass_dyn_min_hz", native.get("dterm_lpf1_dyn_min_hz", 0)) or 0
        lpf1 = dyn or native.get("dterm_lowpass_hz", native.get("dterm_lpf1_static_hz", 0)) or 0
        lpf2 = native.get("dterm_lowpass2_hz", native.get("dterm_lpf2_static_hz", 0)) or 0
        k1 = _FILTER_KIND.get(int(native.get("dterm_filter_type",
                                             native.get("dterm_lpf1_type", 0))), "pt1")
        k2 = _FILTER_KIND.get(int(native.get("dterm_filter2_type",
                                             native.get("dterm_lpf2_type", 0))), "pt1")
        return tuple(s for s in ((k1, float(lpf1)), (k2, float(lpf2))) if s[1] > 0)

    def output_limit(self, native, axis):
        return float(native.get("pidsum_limit_yaw" if axis == "yaw" else "pidsum_limit",
                                _BF_OUTPUT_LIMIT))

    def physical_scale(self, axis, term, norm):
        return BETAFLIGHT.scale(axis, term, norm)

    def to_native(self, tuned):
        return dict(tuned)                      # the tuner's units are Betaflight's

    def angle_p(self, native, axis):
        return _ANGLE_P_BF

    def default_for(self, fc):
        """The log's own version when the adapter writes it (``version_of_log``: 4.2 names for a
        4.2 log), else the oldest it writes."""
        try:
            return f"betaflight@{BETAFLIGHT.version_of_log(fc.get('firmware_version', ''))}"
        except InputError:
            return self.default_firmware

    def version_problem(self, fc, firmware):
        version = str(fc.get("firmware_version", ""))
        if version and firmware.split("@")[1] not in version:
            return (f"the log is from {version}; the file uses {firmware} parameter names: "
                    "update the firmware or pass the matching --firmware")
        return None


class Px4Log(LogFirmware):
    """PX4 v1.14/v1.15 ULogs (see the module docstring)."""

    family = "px4"
    default_firmware = "px4@1.15"
    gain_key = "MC_ROLLRATE_P"
    output_name = ("1000 x m_axis x normalised torque setpoint (vehicle_torque_setpoint; m_axis "
                   "the axis command per unit torque of PX4's mix): a PID sum's motor motion")
    tuner_unit = dict(_PX4_UNIT)

    def default_for(self, fc):
        """The log's own release when the adapter writes it (``Px4Adapter.versions``)."""
        release = ".".join(str(fc.get("firmware_version", "")).lstrip("v").split(".")[:2])
        return f"px4@{release}" if release in PX4.versions else self.default_firmware

    def check(self, rec, path):
        super().check(rec, path)
        self._check_geometry(rec.meta["fc"]["native"], rec.layout, path)
        if rec.dt > 0 and 1.0 / rec.dt < ID.RATE_MIN_HZ:
            raise InputError(
                f"the PX4 log is at {1.0 / rec.dt:.3g} Hz; tuning the rate loop needs "
                f"{ID.RATE_MIN_HZ:g} Hz or faster (its dynamics, motor lag and delay, are at "
                f"20-100 Hz): {PX4_HIGH_RATE_HINT}", path=path, field="t")

    @staticmethod
    def _check_geometry(native, layout, path):
        """The log's ``CA_ROTOR*`` must be the layout's: corners and spin (``KM > 0``: CCW)."""
        count = native.get("CA_ROTOR_COUNT")
        lay = get_layout(layout or "px4_quad_x")
        if count is not None and int(count) != lay.n_motors:
            raise InputError(f"the log's CA_ROTOR_COUNT is {int(count)}; tuning from a PX4 log "
                             f"knows the {lay.n_motors}-rotor layout '{lay.name}' only",
                             path=path, field="CA_ROTOR_COUNT")
        for i, ((x, y), spin) in enumerate(zip(lay.directions, lay.spins)):
            keys = [f"CA_ROTOR{i}_{c}" for c in ("PX", "PY", "KM")]
            if not all(k in native for k in keys):
                continue
            px, py, km = (float(native[k]) for k in keys)
            if np.sign(px) != np.sign(x) or np.sign(py) != np.sign(y) or np.sign(km) != spin:
                raise InputError(
                    f"rotor {i} is at ({px:g}, {py:g}) m with KM {km:g} in the log, not at the "
                    f"{'front' if x > 0 else 'rear'}-{'right' if y > 0 else 'left'} corner "
                    f"spinning {'CCW' if spin > 0 else 'CW'} as in '{lay.name}': set the "
                    "airframe's CA_ROTOR* as the motors are, or this is not a quad X",
                    path=path, field=keys[0])

    @staticmethod
    def _gain(native, axis, term, default=0.0):
        return float(native.get(f"{_PX4_AXIS[axis]}_{term}", default))

    @staticmethod
    def motor_share(native: dict) -> dict:
        """``m_axis``: the axis command (:func:`~quadtune.identify.rate_inputs.axis_commands`
        of ``px4_quad_x``) per unit torque setpoint through PX4's normalised mix
        (:func:`~quadtune.firmware.px4.px4_normalised_mix`) of the log's ``CA_ROTOR*``, or of
        the layout's geometry without them: 0.7071 roll and pitch, 1 yaw on a quad X.

        Parameters
        ----------
        native : dict
            The log's ``[fc.native]``.
        """
        lay = get_layout("px4_quad_x")
        pos = rotor_positions(lay, 1.0)
        keys = [[f"CA_ROTOR{i}_{c}" for c in ("PX", "PY", "KM")] for i in range(lay.n_motors)]
        if all(k in native for row in keys for k in row):
            ca = np.array([[float(native[k]) for k in row] for row in keys])
            mix = px4_normalised_mix(ca[:, :2], ca[:, 2])
        else:
            mix = px4_normalised_mix(pos[:, :2], 0.05 * np.asarray(lay.spins, float))
        alloc = allocation_matrix(pos, lay.spins, 1.0)
        return {axis: float(alloc[k + 1] @ mix[:, k] / np.abs(alloc[k + 1]).sum())
                for k, axis in enumerate(("roll", "pitch", "yaw"))}

    def scales(self, native, axis):
        m = self.motor_share(native)[axis]
        return {k: _PX4_UNIT[k] * _PX4_PER_RAD * m for k in ("p", "i", "d")}

    def flown(self, native, axis):
        k = self._gain(native, axis, "K", 1.0) * _PX4_PER_RAD * self.motor_share(native)[axis]
        return PidGains(kp=k * self._gain(native, axis, "P"), ki=k * self._gain(native, axis, "I"),
                        kd=k * self._gain(native, axis, "D"), kf=0.0,
                        d_filter=self.d_filter(native))

    def flown_native(self, native, axis):
        return {t.lower(): self._gain(native, axis, t, 1.0 if t == "K" else 0.0)
                for t in ("P", "I", "D", "FF", "K")}

    def output(self, rec, axis):
        c = PX4_TORQUE_COLUMNS[axis]
        if c not in rec.data:
            return None
        m = self.motor_share(rec.meta.get("fc", {}).get("native", {}))[axis]
        return 1000.0 * m * rec.data[c].to_numpy(float)

    def d_filter(self, native):
        cutoff = float(native.get("IMU_DGYRO_CUTOFF", _PX4_DGYRO_DEFAULT_HZ))
        return (("pt1", cutoff),) if cutoff > 0 else ()

    def proposed_filter(self, native):
        return self.d_filter(native) or (("pt1", _PX4_DGYRO_DEFAULT_HZ),)

    def output_limit(self, native, axis):
        return _PX4_OUTPUT_LIMIT * self.motor_share(native)[axis]

    def physical_scale(self, axis, term, norm):
        return norm.torque_per_command[axis]    # K x P [torque_sp per rad/s] x N m per unit

    def angle_p(self, native, axis):
        return float(native.get(_PX4_ANGLE[axis], _PX4_ANGLE_DEFAULT[axis]))

    def rate_ff(self, native, axis, norm):
        return self._gain(native, axis, "FF") * norm.torque_per_command[axis]

    def params(self, native):
        return {k: v for k, v in native.items() if k.startswith(("CA_", "THR_MDL_FAC"))} or None

    def vehicle_for_file(self, vehicle, native, norm):
        """The log's ``MC_*R_INT_LIM`` [torque setpoint] kept (the file writes the vehicle's
        ``[fc] i_limit_nm`` over the torque per unit setpoint)."""
        limits = [native.get(name) for name in _PX4_INT_LIM.values()]
        if any(v is None for v in limits):
            return vehicle
        i_limit = [float(v) * norm.torque_per_command[a] for v, a in zip(limits, _PX4_AXIS)]
        return replace(vehicle, fc={**vehicle.fc, "i_limit_nm": i_limit})

    def version_problem(self, fc, firmware):
        version = str(fc.get("firmware_version", ""))
        wanted = firmware.split("@")[1]
        if version and not (version.lstrip("v") + ".").startswith(wanted + "."):
            return (f"the log is from PX4 {version}; the file is for {firmware}: pass the "
                    "matching --firmware")
        return None

    def notes(self, native):
        out = []
        if any(self._gain(native, a, "FF") for a in _PX4_AXIS):
            out.append("MC_*RATE_FF (feed-forward on the rate setpoint) is not in the model: "
                       "the predicted response of the flown gains leaves it out; the file keeps it")
        return out

    def command_per_output(self, rec, layout):
        """1 on every axis: the controller units are the axis command through PX4's mix
        (:meth:`motor_share`), so without a logged torque setpoint the mix is taken as it is."""
        return {axis: 1.0 for axis in _PX4_AXIS}


LOG_FIRMWARES = {d.family: d for d in (BetaflightLog(), Px4Log())}
"""The firmwares a flight log can be tuned for, by ``[fc].firmware``."""


def log_firmware_of(rec, path) -> LogFirmware:
    """The description of a log's firmware; InputError when it is none of :data:`LOG_FIRMWARES`.

    Parameters
    ----------
    rec : Recording
        The imported log (``meta["fc"]["firmware"]`` and ``["native"]``).
    path : path-like
        For the error message.
    """
    fc = rec.meta.get("fc", {})
    desc = LOG_FIRMWARES.get(fc.get("firmware"))
    if desc is None:
        raise InputError(f"tuning from a log needs a Betaflight or PX4 log, found firmware "
                         f"{fc.get('firmware')!r}", path=path, field="fc.firmware")
    desc.check(rec, path)
    return desc
