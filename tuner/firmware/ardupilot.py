"""ArduPilot Copter 4.3 .. 4.6.

Normalisation (ArduPilot ``libraries/AP_Motors/AP_MotorsMatrix.cpp`` ``normalise_rpy_factors``,
Copter 4.3+): the roll, pitch and yaw factor columns of the frame table (roll ``cos(angle + 90)``,
pitch ``cos(angle)``, i.e. proportional to ``-y_i`` and ``x_i``; yaw +-1 by spin) are each
scaled to a largest magnitude of 0.5. A unit ``set_roll`` thus moves the most-driven motor by
half of its thrust range: quad X ``sqrt(2) d dT`` (roll, pitch), ``2 k_m dT`` (yaw). The
factors are built from the vehicle geometry (the matrix frames are geometric). Thrust
(``libraries/AP_Motors/AP_Motors_Thrust_Linearization.cpp``): the thrust fraction t gives the
actuator ratio a with ``t = (1 - e) a + e a^2`` (``MOT_THST_EXPO`` = e), output
``MOT_SPIN_MIN + (MOT_SPIN_MAX - MOT_SPIN_MIN) a``.

Rate loop (``libraries/AC_PID/AC_PID.cpp`` ``update_all``, 4.3+): the target is low-passed at
FLTT, the error at FLTE, its derivative at FLTD (first-order each, 0 = off);
``out = P e + I int e + D d(e)/dt`` with **D on the error**, I clamped at IMAX; the feed-forward
``FF x target`` is added by the motors library (``set_roll_ff``). Ranges:
``libraries/AC_AttitudeControl/AC_AttitudeControl_Multi.cpp`` and ``AC_AttitudeControl.cpp``
``var_info`` (Copter 4.5 stored version). ArduPilot does not clamp on ``param set``; the ranges are
the ground station's. quadtune writes FLTT = 0 and FLTE = 0 (no target or error filter, as its
model), FLTD = the D cutoff, and ``INS_GYRO_FILTER`` as the model assumed it (the gyro's
second-order low-pass, ``libraries/Filter/LowPassFilter2p.cpp``: the vehicle's ``[fc.params]``
or Copter's 20 Hz default, ``AP_InertialSensor.cpp`` ``DEFAULT_GYRO_FILTER``). FLTD's default is
20 Hz on roll and pitch (``AC_ATC_MULTI_RATE_RP_FILT_HZ``, ``AC_AttitudeControl_Multi.h``).
Types: the gains and filters are ``AP_Float`` (``AC_PID.h`` ``_kp _ki _kd _kff _kimax _filt_T_hz
_filt_E_hz _filt_D_hz``, ``AC_P.h`` ``_kp``, ``AP_MotorsMulticopter.h`` ``_thrust_curve_expo``).
File: ``NAME,VALUE`` lines, loaded by Mission Planner and by MAVProxy's ``param load``
(``MAVProxy/modules/lib/mavparm.py`` ``MAVParmDict.load``: ``#`` lines skipped, commas as spaces,
exactly two words a line); ``tests/test_ground_station_files.py``.
"""

from __future__ import annotations

import re

import numpy as np

from quadtune.model import AXES, AxisGains, Gains

from quadtune.firmware.base import (
    ControllerStructure, Entry, FilterStage, FirmwareAdapter, GainRange, Normalisation,
    ParamSpec, PhysicalBounds, integrator_limits, register)
from quadtune.firmware.filters import filter_entries, firmware_params
from quadtune.firmware.paramfile import read_key_value_file, render_lines
from quadtune.firmware.thrust import hover_thrust_per_motor, linear_span

__all__ = ["ArduPilotAdapter", "normalise_rpy_factors", "ADAPTER"]

_CODE = {"roll": "RLL", "pitch": "PIT", "yaw": "YAW"}
_FACTOR_MAX = 0.5        # normalise_rpy_factors: largest |factor| per axis
# AC_AttitudeControl_Multi.cpp var_info (Copter 4.5): (min, max) per axis and term
_RANGES = {
    "roll": {"P": (0.01, 0.5), "I": (0.01, 2.0), "D": (0.0, 0.05), "FF": (0.0, 0.5),
             "IMAX": (0.0, 1.0), "FLTT": (5.0, 100.0), "FLTE": (0.0, 100.0), "FLTD": (5.0, 100.0)},
    "yaw": {"P": (0.10, 2.5), "I": (0.01, 1.0), "D": (0.0, 0.02), "FF": (0.0, 0.5),
            "IMAX": (0.0, 1.0), "FLTT": (1.0, 50.0), "FLTE": (0.0, 20.0), "FLTD": (5.0, 50.0)},
}
_RANGES["pitch"] = _RANGES["roll"]
_STEP = {"P": 0.005, "I": 0.01, "D": 0.001, "FF": 0.001, "IMAX": 0.01,
         "FLTT": 1.0, "FLTE": 1.0, "FLTD": 1.0}
_ANGLE_RANGE = (3.0, 12.0)          # ATC_ANG_*_P (AC_AttitudeControl.cpp)
# INS_GYRO_FILTER: LowPassFilter2p on every gyro sample, DEFAULT_GYRO_FILTER 20 Hz for Copter
# (libraries/AP_InertialSensor/AP_InertialSensor.cpp); an integer, @Range 0 127 in the stored
# var_info (the range every 4.x accepts)
_GYRO_FILTER_HZ = 20.0
_GYRO_FILTER_RANGE = (0.0, 127.0)
_ANGLE_YAW_MAX_OLD = 6.0            # ATC_ANG_YAW_P upper limit before 4.5
# NAME,VALUE (Mission Planner), NAME VALUE (MAVProxy), or QGC's 'sys comp NAME VALUE type'
_LINE = re.compile(r"^(?:\d+\s+\d+\s+)?([A-Za-z_]\w*)\s*(?:,|\s)\s*([-+0-9.eEinfa]+)"
                   r"(?:\s+\d+)?\s*$")


def normalise_rpy_factors(factors) -> np.ndarray:
    """Each column (roll, pitch, yaw) scaled to a largest magnitude of 0.5, as ArduPilot does."""
    f = np.asarray(factors, dtype=float).copy()
    for k in range(f.shape[1]):
        top = np.abs(f[:, k]).max()
        if top > 0:
            f[:, k] *= _FACTOR_MAX / top
    return f


def _spec(name, lo, hi, step, off=None):
    return ParamSpec(name=name, minimum=lo, maximum=hi, step=step, off_value=off)


class ArduPilotAdapter(FirmwareAdapter):
    """ArduPilot multicopter attitude controller; see the module docstring for sources."""

    family = "ardupilot"
    versions = ("4.3", "4.4", "4.5", "4.6")
    file_name = "ardupilot.param"
    filter_parameters = ("INS_GYRO_FILTER",)
    """The gyro chain's parameters (:meth:`gyro_stages`)."""

    def normalisation(self, vehicle, version, params=None, thrust_curve=None):
        params = params or {}
        p = vehicle.physical_params()
        x, y = p.rotor_xy[:, 0], p.rotor_xy[:, 1]
        mix = normalise_rpy_factors(np.column_stack([-y, x, p.spins]))
        slope = linear_span(vehicle)
        if thrust_curve is not None:
            expo = float(params.get("MOT_THST_EXPO", thrust_curve.quadratic_factor()))
            spin = (float(params.get("MOT_SPIN_MIN", 0.15)), float(params.get("MOT_SPIN_MAX", 0.95)))
            slope = thrust_curve.slope(hover_thrust_per_motor(vehicle), factor=expo, spin=spin)
        b_phys = np.vstack([-y, x, p.c_m * p.spins]) * slope
        tau = {a: float((b_phys @ mix)[k, k]) for k, a in enumerate(AXES)}
        return Normalisation(torque_per_command=tau, motor_mix=mix, thrust_slope=slope,
                             command="normalised axis command (set_roll/pitch/yaw) 1.0",
                             source="normalise_rpy_factors on the vehicle geometry")

    @staticmethod
    def gyro_stages(version, params=None) -> tuple:
        """The gyro chain: ``INS_GYRO_FILTER``'s second-order Butterworth
        (``libraries/Filter/LowPassFilter2p.cpp``), the parameter's value or 20 Hz. The
        harmonic notch (``INS_HNTCH_ENABLE``, off by default) is not modelled."""
        cutoff = float((params or {}).get("INS_GYRO_FILTER", _GYRO_FILTER_HZ))
        return (FilterStage(kind="butterworth2", cutoff_hz=cutoff, parameter="INS_GYRO_FILTER"),)

    def structure(self, version, params=None, norm=None):
        params = params or {}
        d_filters, out = (), {}
        for axis in AXES:
            c = _CODE[axis]
            flte = params.get(f"ATC_RAT_{c}_FLTE", 0.0)
            out[axis] = (FilterStage(kind="pt1", cutoff_hz=params.get(f"ATC_RAT_{c}_FLTT", 0.0),
                                     parameter=f"ATC_RAT_{c}_FLTT (target: P, D, FF)"),
                         FilterStage(kind="pt1", cutoff_hz=flte,
                                     parameter=f"ATC_RAT_{c}_FLTE (error: P, I, D)"))
            d_filters += (FilterStage(kind="pt1", cutoff_hz=params.get(f"ATC_RAT_{c}_FLTD", 0.0),
                                      parameter=f"ATC_RAT_{c}_FLTD", gain_field="d_cutoff_hz"),)
        limits = tuple(params.get(f"ATC_RAT_{_CODE[a]}_IMAX", 0.5)
                       * (norm.torque_per_command[a] if norm else 1.0) for a in AXES)
        return ControllerStructure(
            firmware=f"ardupilot@{version}", d_on="error",
            gyro_filters=self.gyro_stages(version, params),
            d_filters=d_filters, output_filters=out, feedforward="rate_setpoint",
            integrator_limit_nm=limits, yaw_angle_loop=True, dynamic_d=False,
            notes=("D acts on the error: a setpoint step kicks D (quadtune models D on the "
                   "measurement; equal for disturbances)",
                   "the FLTT/FLTE stages listed per axis filter the target and the error",
                   "SMAX (slew limit) and PDMX (4.5+) can lower P and D; 0 = off",
                   "battery voltage compensation keeps the thrust slope at full-battery value"))

    def _specs(self, axis, version):
        c, r = _CODE[axis], _RANGES[axis]
        out = {t: _spec(f"ATC_RAT_{c}_{t}", *r[t], _STEP[t]) for t in r}
        out["FLTT"] = _spec(f"ATC_RAT_{c}_FLTT", *r["FLTT"], 1.0, off=0.0)
        hi = _ANGLE_YAW_MAX_OLD if (axis == "yaw" and version in ("4.3", "4.4")) else _ANGLE_RANGE[1]
        out["ANG"] = _spec(f"ATC_ANG_{c}_P", _ANGLE_RANGE[0], hi, 0.01)
        return out

    def entries(self, gains, vehicle, norm, version):
        out = []
        i_limit = integrator_limits(vehicle)
        for k, axis in enumerate(AXES):
            g, tau, s = getattr(gains, axis), norm.torque_per_command[axis], self._specs(axis, version)
            for key, term in (("P", "rate_p"), ("I", "rate_i"), ("D", "rate_d"), ("FF", "rate_ff")):
                out.append(Entry(spec=s[key], exact=getattr(g, term) / tau, axis=axis, term=term,
                                 per_unit=tau, physical_exact=getattr(g, term)))
            out.append(Entry(spec=s["IMAX"], exact=i_limit[k] / tau, axis=axis))
            out.append(Entry(spec=s["FLTT"], exact=0.0, axis=axis))
            out.append(Entry(spec=s["FLTE"], exact=0.0, axis=axis))
            cutoff = g.d_cutoff_hz
            if g.rate_d == 0:  # no D: the cutoff does nothing, keep it inside the range
                cutoff = min(max(cutoff, s["FLTD"].minimum), s["FLTD"].maximum)
            out.append(Entry(spec=s["FLTD"], exact=cutoff, axis=axis, term="d_cutoff_hz",
                             per_unit=1.0, physical_exact=g.d_cutoff_hz))
            out.append(Entry(spec=s["ANG"], exact=g.angle_p, axis=axis, term="angle_p",
                             per_unit=1.0, physical_exact=g.angle_p))
        # the gyro low-pass the model assumed (the vehicle's [fc.params] or the default)
        out += filter_entries([(ParamSpec(name="INS_GYRO_FILTER", kind="int",
                                          minimum=_GYRO_FILTER_RANGE[0],
                                          maximum=_GYRO_FILTER_RANGE[1], step=1, unit="Hz"),
                                _GYRO_FILTER_HZ)], firmware_params(vehicle))
        return out

    def thrust_entry(self, curve) -> Entry:
        """``MOT_THST_EXPO`` fitted to a measured thrust curve (AP_Motors range -0.2..1)."""
        return Entry(spec=_spec("MOT_THST_EXPO", -0.2, 1.0, 0.01), exact=curve.quadratic_factor())

    def render(self, version, rows, header, profile=0, flashable=True):
        how = ("Mission Planner Config > Full Parameter List > Load from file, or MAVProxy "
               "'param load'" if flashable else
               "do not load: the settings are commented out, a ground station skips them")
        lines = render_lines(header, [f"ArduPilot Copter {version}: {how}"],
                             [f"{r.name},{r.written:.6g}" for r in rows], flashable)
        return "\n".join(lines) + "\n", {}

    def read(self, path):
        """``NAME,VALUE`` (Mission Planner), ``NAME VALUE`` (MAVProxy) or QGroundControl's
        5-column lines; ``#`` comments skipped."""
        return read_key_value_file(path, _LINE)

    def gains_from(self, values, norm, version, fallback=None):
        axes = []
        for axis in AXES:
            c, tau = _CODE[axis], norm.torque_per_command[axis]
            fb = getattr(fallback, axis) if fallback else None
            axes.append(AxisGains(
                angle_p=float(values[f"ATC_ANG_{c}_P"]),
                rate_p=float(values[f"ATC_RAT_{c}_P"]) * tau,
                rate_i=float(values.get(f"ATC_RAT_{c}_I", 0.0)) * tau,
                rate_d=float(values.get(f"ATC_RAT_{c}_D", 0.0)) * tau,
                d_cutoff_hz=float(values.get(f"ATC_RAT_{c}_FLTD", 0.0))
                or (fb.d_cutoff_hz if fb else 20.0),
                rate_ff=float(values.get(f"ATC_RAT_{c}_FF", 0.0)) * tau))
        return Gains(*axes)

    def ranges(self, norm, version):
        out = {}
        for axis in AXES:
            s, tau = self._specs(axis, version), norm.torque_per_command[axis]
            box = {term: GainRange(low=s[key].minimum * tau, high=s[key].maximum * tau,
                                   parameter=s[key].name)
                   for key, term in (("P", "rate_p"), ("I", "rate_i"), ("D", "rate_d"),
                                     ("FF", "rate_ff"))}
            box["angle_p"] = GainRange(low=s["ANG"].minimum, high=s["ANG"].maximum,
                                       parameter=s["ANG"].name)
            box["d_cutoff_hz"] = GainRange(low=s["FLTD"].minimum, high=s["FLTD"].maximum,
                                           parameter=s["FLTD"].name)
            out[axis] = box
        return PhysicalBounds(firmware=f"ardupilot@{version}", **out)


ADAPTER = register(ArduPilotAdapter())
