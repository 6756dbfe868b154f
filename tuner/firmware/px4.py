"""PX4 (v1.12 mixer era, v1.13+ control allocator; the default ``SYS_CTRL_ALLOC`` from v1.14).

Normalisation (PX4-Autopilot ``src/modules/control_allocator/ActuatorEffectiveness/
ActuatorEffectivenessRotors.cpp`` ``computeEffectivenessMatrix`` and ``ControlAllocation/
ControlAllocationPseudoInverse.cpp`` ``updateControlAllocationMatrixScale``, v1.14/v1.15;
the mixer era's ``src/lib/mixer/MultirotorMixer/geometries/tools/px_generate_mixers.py``
``normalize_mix_px4`` applies the same rule): the effectiveness ``B`` (rotor i: roll ``-CT y_i``,
pitch ``CT x_i``, yaw ``CT KM_i``) is pseudo-inverted, then the roll and pitch columns are divided
by ``sqrt(max(|m_roll|^2, |m_pitch|^2) / (n/2))`` and the yaw column by its largest entry. On a
quad X each motor moves +-0.7071 of its range per unit roll or pitch torque setpoint and +-1 per
unit yaw, so the torque per unit setpoint is ``2 d dT`` (roll, pitch) and ``4 k_m dT`` (yaw).
With the log's ``CA_ROTOR*`` the mix is computed from them, else from the vehicle geometry.

Rate loop (``src/lib/rate_control/rate_control.cpp``, v1.14+, gains set in
``src/modules/mc_rate_control/MulticopterRateControl.cpp``):
``torque_sp = K (P e + I int e - D d(omega)/dt) + FF omega_sp``, D on the measurement, FF not
scaled by K, the integrator state (which includes K) clamped at ``MC_*R_INT_LIM``. Parameter
metadata: ``src/modules/mc_rate_control/mc_rate_control_params.c`` (``.yaml`` from v1.15),
``mc_att_control_params.c``, ``src/modules/sensors/vehicle_angular_velocity/
imu_gyro_parameters.c``. The D input is the gyro after ``IMU_GYRO_CUTOFF`` (2nd-order), then
differentiated and low-passed first-order at ``IMU_DGYRO_CUTOFF``. v1.16+ low-passes the yaw
torque at ``MC_YAW_TQ_CUTOFF`` (default 2 Hz): quadtune writes 0 (off), as its model has none.
Motor thrust model: ``src/lib/mixer_module/functions/FunctionMotors.hpp`` (``THR_MDL_FAC``).
File: QGroundControl's ``.params`` (``src/FactSystem/ParameterManager.cc``
``readParametersFromStream``, commit e7680e08: tab-separated ``Vehicle-Id Component-Id Name
Value Type``, ``#`` lines skipped), ``Type`` the ``MAV_PARAM_TYPE`` of the parameter's
declaration: every parameter written here is ``PARAM_DEFINE_FLOAT`` in the files above (9,
REAL32; an ``int`` spec would be written 6, INT32). ``tests/test_ground_station_files.py``.
"""

from __future__ import annotations

import math
import re
from dataclasses import replace

import numpy as np

from quadtune.model import AXES, AxisGains, Gains, InputError
from quadtune.model.geometry import allocation_matrix, get_layout, rotor_positions

from quadtune.data.columns import TORQUE_SETPOINT_COLUMNS

from quadtune.firmware.log_conventions import FlownGains, LogConventions, with_fc_params
from quadtune.firmware.base import (
    DEG_PER_RAD, ControllerStructure, Entry, FilterStage, FirmwareAdapter, GainRange, Normalisation,
    ParamSpec, PhysicalBounds, integrator_limits, register,
    shared_cutoff_problems, unique_cutoff)
from quadtune.firmware.filters import filter_entries, firmware_params
from quadtune.firmware.paramfile import read_key_value_file, render_lines
from quadtune.firmware.thrust import ThrustCurve, hover_thrust_per_motor, linear_span

__all__ = ["Px4Adapter", "Px4Log", "px4_normalised_mix", "HIGH_RATE_HINT", "ADAPTER"]

_RATE = {"roll": "MC_ROLLRATE", "pitch": "MC_PITCHRATE", "yaw": "MC_YAWRATE"}
_INT_LIM = {"roll": "MC_RR_INT_LIM", "pitch": "MC_PR_INT_LIM", "yaw": "MC_YR_INT_LIM"}
_ANGLE = {"roll": "MC_ROLL_P", "pitch": "MC_PITCH_P", "yaw": "MC_YAW_P"}
# metadata ranges of mc_rate_control_params (v1.14): P max differs per axis
_P_RANGE = {"roll": (0.01, 0.5), "pitch": (0.01, 0.6), "yaw": (0.0, 0.6)}
_D_MAX = {"roll": 0.01, "pitch": None, "yaw": None}
_ANGLE_MAX = {"roll": 12.0, "pitch": 12.0, "yaw": 5.0}
_K_RANGE = (0.01, 5.0)
_MAX_ROTORS = 12         # CA_ROTOR0..11 (control_allocator's NUM_ROTORS_MAX)
_K_STEP = 0.0005
_ZERO_ENTRY = 1e-3       # PX4 zeroes |mix| entries below this (normalizeControlAllocationMatrix)
_DEFAULT_GYRO_CUTOFF_HZ = 40.0   # IMU_GYRO_CUTOFF default (2nd-order Butterworth), v1.12+
# IMU_DGYRO_CUTOFF default by release: 30 Hz up to v1.14 (imu_gyro_parameters.c; the shipped
# ULogs px4_f450_ground, px4_sitl_hover fly 40 / 30), 20 Hz in imu_gyro_parameters.yaml (v1.15+,
# PX4-Autopilot commit 00623da7)
_DGYRO_DEFAULT = {"1.12": 30.0, "1.13": 30.0, "1.14": 30.0, "1.15": 20.0, "1.16": 20.0}
_REBOOT_PREFIXES = ("IMU_GYRO_CUTOFF", "IMU_DGYRO_CUTOFF", "IMU_GYRO_NF")
"""Parameters PX4 reads at boot only (``@reboot_required true`` in imu_gyro_parameters.c)."""
_GYRO_CUTOFF_MAX = 1000.0        # IMU_GYRO_CUTOFF / IMU_DGYRO_CUTOFF @max [Hz]
_DEFAULT_INT_LIM = 0.30          # MC_*R_INT_LIM default [torque setpoint]
_DEFAULT_DGYRO_CUTOFF_HZ = 30.0  # IMU_DGYRO_CUTOFF default (imu_gyro_parameters.c, v1.14)
_ANGLE_DEFAULT = {"roll": 6.5, "pitch": 6.5, "yaw": 2.8}   # mc_att_control_params.c defaults
_LOG_UNIT = {"p": 1e-4, "i": 1e-4, "d": 1e-5}   # PX4 value per tuner unit (K folded in)
_OUTPUT_LIMIT = 1000.0   # x m_axis: a unit torque setpoint is the allocator's whole range
_PER_RAD = 1000.0 / DEG_PER_RAD   # controller units per (torque_sp per rad/s), per deg/s
HIGH_RATE_HINT = ("log with SDLOG_PROFILE bit 4 'High rate' (+16: vehicle_angular_velocity, "
                  "vehicle_torque_setpoint and actuator_motors at the logger's full rate, "
                  "~250 Hz) or bit 3 'System identification' (+8), reboot, and fly again")
"""What a pilot does about a PX4 log too slow for the rate fit (logger ``params.c``)."""
_LINE = re.compile(r"^\s*\S+\s+\S+\s+(\w+)\s+(\S+)(?:\s+\S+)?\s*$")


def px4_normalised_mix(positions_xy, km) -> np.ndarray:
    """PX4's normalised mix, motor output per unit (roll, pitch, yaw) torque setpoint.

    Parameters
    ----------
    positions_xy : array_like, shape (n, 2)
        Rotor positions as PX4 has them (``CA_ROTORn_PX/PY``), FRD [m].
    km : array_like of n floats
        ``CA_ROTORn_KM`` (positive: counter-clockwise seen from above) [m].

    Returns
    -------
    numpy.ndarray, shape (n, 3)
    """
    pos = np.asarray(positions_xy, dtype=float)
    km = np.asarray(km, dtype=float)
    n = len(km)
    b = np.zeros((6, n))  # CT = 1 for every rotor: CT only scales, and the scale is normalised
    b[0], b[1], b[2], b[5] = -pos[:, 1], pos[:, 0], km, -1.0
    mix = np.linalg.pinv(b)
    s_rp = np.sqrt(max((mix[:, 0] ** 2).sum(), (mix[:, 1] ** 2).sum()) / (n / 2.0))
    s_yaw = mix[:, 2].max()
    out = np.column_stack([mix[:, 0] / s_rp, mix[:, 1] / s_rp, mix[:, 2] / s_yaw])
    out[np.abs(out) < _ZERO_ENTRY] = 0.0
    return out


def _spec(name, lo=None, hi=None, step=None, kind="float", unit=""):
    return ParamSpec(name=name, kind=kind, minimum=lo, maximum=hi, step=step, unit=unit)


class Px4Adapter(FirmwareAdapter):
    """PX4 multicopter rate and attitude controller; see the module docstring for sources."""

    family = "px4"
    versions = ("1.12", "1.13", "1.14", "1.15", "1.16")
    file_name = "px4.params"
    filter_parameters = ("IMU_GYRO_CUTOFF", "IMU_GYRO_NF_FREQ", "IMU_GYRO_NF_BW", "IMU_GYRO_NF0_FRQ",
                         "IMU_GYRO_NF0_BW", "IMU_GYRO_NF1_FRQ", "IMU_GYRO_NF1_BW")
    """The gyro chain's parameters (:meth:`gyro_stages`), kept from a log."""

    def __init__(self):
        self.log = Px4Log(self)

    # -- normalisation ------------------------------------------------------------------
    def normalisation(self, vehicle, version, params=None, thrust_curve=None):
        params = params or {}
        n_ca = int(params.get("CA_ROTOR_COUNT", 0))
        p = vehicle.physical_params()
        if n_ca and all(f"CA_ROTOR{i}_PX" in params for i in range(n_ca)):
            pos = np.array([[params[f"CA_ROTOR{i}_PX"], params[f"CA_ROTOR{i}_PY"]]
                            for i in range(n_ca)], dtype=float)
            km = np.array([params.get(f"CA_ROTOR{i}_KM", 0.05) for i in range(n_ca)], float)
            spins = np.sign(km)
            source = "CA_ROTOR* parameters of the firmware"
        else:
            pos, spins = p.rotor_xy, p.spins
            km = p.c_m * spins
            source = "vehicle geometry (no CA_ROTOR* parameters given)"
        mix = px4_normalised_mix(pos, km)
        slope = linear_span(vehicle)
        if thrust_curve is not None:
            fac = float(params.get("THR_MDL_FAC", thrust_curve.quadratic_factor()))
            slope = thrust_curve.slope(hover_thrust_per_motor(vehicle), factor=fac)
        # physical torque per motor output: real positions, real k_m, thrust slope
        b_phys = np.vstack([-pos[:, 1], pos[:, 0], p.c_m * spins]) * slope
        tau = {a: float((b_phys @ mix)[k, k]) for k, a in enumerate(AXES)}
        return Normalisation(torque_per_command=tau, motor_mix=mix, thrust_slope=slope,
                             command="normalised torque setpoint (vehicle_torque_setpoint) 1.0",
                             source=source)

    # -- controller structure -----------------------------------------------------------
    @staticmethod
    def notch_names(version) -> list:
        """``(frequency, bandwidth)`` names of the static gyro notches: ``IMU_GYRO_NF_FREQ/BW``
        up to v1.13, ``IMU_GYRO_NF0_FRQ/BW`` and ``NF1`` from v1.14 (imu_gyro_parameters.yaml,
        two instances); all off (0 Hz) by default."""
        if tuple(map(int, version.split("."))) < (1, 14):
            return [("IMU_GYRO_NF_FREQ", "IMU_GYRO_NF_BW")]
        return [(f"IMU_GYRO_NF{i}_FRQ", f"IMU_GYRO_NF{i}_BW") for i in (0, 1)]

    def gyro_stages(self, version, params=None) -> tuple:
        """The gyro chain P, I and D see (``VehicleAngularVelocity.cpp``: the static notches,
        then ``IMU_GYRO_CUTOFF``'s ``LowPassFilter2p``; the D input is differentiated from this
        filtered rate): :class:`FilterStage` with the parameters' values or their defaults.
        The dynamic notches (``IMU_GYRO_DNF_EN``, off by default) are not modelled."""
        params = params or {}
        out = []
        for freq, bw in self.notch_names(version):
            f, b = float(params.get(freq, 0.0)), float(params.get(bw, 20.0))
            if f > 0 and b > 0:
                out.append(FilterStage(kind="notch", cutoff_hz=f, q=f / b, parameter=freq))
        out.append(FilterStage(kind="butterworth2", parameter="IMU_GYRO_CUTOFF",
                               cutoff_hz=float(params.get("IMU_GYRO_CUTOFF", _DEFAULT_GYRO_CUTOFF_HZ))))
        return tuple(out)

    def structure(self, version, params=None, norm=None):
        params = params or {}
        dgyro = float(params.get("IMU_DGYRO_CUTOFF", _DGYRO_DEFAULT[version]))
        out = {a: () for a in AXES}
        if self._has_yaw_tq(version):
            out["yaw"] = (FilterStage(kind="pt1", cutoff_hz=float(params.get("MC_YAW_TQ_CUTOFF", 0.0)),
                                      parameter="MC_YAW_TQ_CUTOFF"),)
        limits = tuple(float(params.get(_INT_LIM[a], _DEFAULT_INT_LIM))
                       * (norm.torque_per_command[a] if norm else 1.0) for a in AXES)
        notes = ("integrator gain reduced for large errors: i_factor = 1 - (e / 400 deg/s)^2",
                 "integration stops towards a saturated axis (control_allocator_status)",
                 "MC_BAT_SCALE_EN = 1 scales the torque setpoint with battery voltage")
        return ControllerStructure(
            firmware=f"px4@{version}", d_on="measurement",
            gyro_filters=self.gyro_stages(version, params),
            d_filters=(FilterStage(kind="pt1", cutoff_hz=dgyro, parameter="IMU_DGYRO_CUTOFF",
                                   gain_field="d_cutoff_hz"),),
            output_filters=out, feedforward="rate_setpoint", integrator_limit_nm=limits,
            yaw_angle_loop=True, dynamic_d=False, shared_d_cutoff=True, notes=notes)

    @staticmethod
    def _has_yaw_tq(version) -> bool:
        return tuple(map(int, version.split("."))) >= (1, 16)

    # -- parameters ---------------------------------------------------------------------
    def specs(self, axis: str) -> dict:
        """The rate and angle parameters of one axis (mc_rate_control / mc_att_control metadata)."""
        r = _RATE[axis]
        lo, hi = _P_RANGE[axis]
        return {"rate_p": _spec(f"{r}_P", lo, hi, 0.01),
                "rate_i": _spec(f"{r}_I", 0.0, None, 0.01),
                "rate_d": _spec(f"{r}_D", 0.0, _D_MAX[axis], 0.0005),
                "rate_ff": _spec(f"{r}_FF", 0.0, None),
                "k": _spec(f"{r}_K", *_K_RANGE, _K_STEP),
                "int_lim": _spec(_INT_LIM[axis], 0.0, None, 0.01),
                "angle_p": _spec(_ANGLE[axis], 0.0, _ANGLE_MAX[axis], 0.1, unit="1/s")}

    @staticmethod
    def choose_k(needed: dict, specs: dict) -> float:
        """``MC_*RATE_K``: 1 when P and D fit their ranges, else the nearest value (on the
        metadata's step) that brings them inside."""
        k_lo, k_hi = 0.0, np.inf
        for term in ("rate_p", "rate_d"):
            value, spec = needed[term], specs[term]
            if value <= 0:
                continue
            if spec.maximum is not None:
                k_lo = max(k_lo, value / spec.maximum)
            if spec.minimum:
                k_hi = min(k_hi, value / spec.minimum)
        if k_lo <= 1.0 <= k_hi:
            return 1.0
        k = k_lo if k_lo > 1.0 else k_hi
        k = np.ceil(k / _K_STEP) * _K_STEP if k_lo > 1.0 else np.floor(k / _K_STEP) * _K_STEP
        return float(min(max(k, _K_RANGE[0]), _K_RANGE[1]))

    def entries(self, gains, vehicle, norm, version):
        out = []
        i_limit = integrator_limits(vehicle)
        for k, axis in enumerate(AXES):
            g, tau, s = getattr(gains, axis), norm.torque_per_command[axis], self.specs(axis)
            need = {t: getattr(g, t) / tau for t in ("rate_p", "rate_i", "rate_d")}
            gain_k = s["k"].store(self.choose_k(need, s))
            out.append(Entry(spec=s["k"], exact=gain_k, axis=axis, term=None))
            for term in ("rate_p", "rate_i", "rate_d"):
                out.append(Entry(spec=s[term], exact=need[term] / gain_k, axis=axis, term=term,
                                 per_unit=gain_k * tau, physical_exact=getattr(g, term)))
            out.append(Entry(spec=s["rate_ff"], exact=g.rate_ff / tau, axis=axis, term="rate_ff",
                             per_unit=tau, physical_exact=g.rate_ff))
            out.append(Entry(spec=s["int_lim"], exact=i_limit[k] / tau, axis=axis, term=None))
            out.append(Entry(spec=s["angle_p"], exact=g.angle_p, axis=axis, term="angle_p",
                             per_unit=1.0, physical_exact=g.angle_p))
        cutoff = unique_cutoff(gains)
        out.append(Entry(spec=_spec("IMU_DGYRO_CUTOFF", 0.0, _GYRO_CUTOFF_MAX, 0.1, unit="Hz"),
                         exact=cutoff, term="d_cutoff_hz", per_unit=1.0, physical_exact=cutoff))
        # the gyro low-pass the model assumed (the vehicle's [fc.params] or the default)
        out += filter_entries([(_spec("IMU_GYRO_CUTOFF", 0.0, _GYRO_CUTOFF_MAX, 0.1, unit="Hz"),
                                _DEFAULT_GYRO_CUTOFF_HZ)], firmware_params(vehicle))
        if self._has_yaw_tq(version):
            out.append(Entry(spec=_spec("MC_YAW_TQ_CUTOFF", 0.0, 10.0, unit="Hz"), exact=0.0))
        return out

    def checks(self, gains, rows, version):
        """One IMU_DGYRO_CUTOFF for all axes."""
        return shared_cutoff_problems(gains, "IMU_DGYRO_CUTOFF")

    def thrust_entry(self, curve: ThrustCurve) -> Entry:
        """``THR_MDL_FAC`` fitted to a measured thrust curve."""
        return Entry(spec=_spec("THR_MDL_FAC", 0.0, 1.0, 0.01), exact=curve.quadratic_factor())

    # -- files --------------------------------------------------------------------------
    def render(self, version, rows, header, profile=0, flashable=True):
        params, sets = [], []
        for r in rows:
            kind = 6 if isinstance(r.written, int) else 9   # MAV_PARAM_TYPE_INT32 / REAL32
            value = f"{r.written:d}" if kind == 6 else f"{r.written:.6g}"
            params.append(f"1\t1\t{r.name}\t{value}\t{kind}")
            sets.append(f"param set {r.name} {value}")
        how = ("paste into the MAVLink console (QGroundControl > Analyze > MAVLink Console) or "
               "nsh" if flashable else "do not paste: the settings are commented out")
        reboot = [r.name for r in rows if r.name.startswith(_REBOOT_PREFIXES)]
        after = ([f"reboot after loading: {', '.join(reboot)} take effect at boot "
                  "(@reboot_required)"] if reboot and flashable else [])
        lines = render_lines(header, ["Onboard parameters for Vehicle 1", *after, "",
                                      "Vehicle-Id Component-Id Name Value Type"], params,
                             flashable)
        script = render_lines(header, [how, *after], sets, flashable, closing=["param save"])
        return "\n".join(lines) + "\n", {"px4_param_set.txt": "\n".join(script) + "\n"}

    def read(self, path):
        return read_key_value_file(path, _LINE)

    def gains_from(self, values, norm, version, fallback=None):
        axes = []
        cutoff = float(values.get("IMU_DGYRO_CUTOFF", 0.0)) or (
            fallback.roll.d_cutoff_hz if fallback else _DEFAULT_DGYRO_CUTOFF_HZ)
        for axis in AXES:
            r, tau = _RATE[axis], norm.torque_per_command[axis]
            k = float(values.get(f"{r}_K", 1.0))
            axes.append(AxisGains(angle_p=float(values[_ANGLE[axis]]),
                                  rate_p=k * float(values[f"{r}_P"]) * tau,
                                  rate_i=k * float(values.get(f"{r}_I", 0.0)) * tau,
                                  rate_d=k * float(values.get(f"{r}_D", 0.0)) * tau,
                                  d_cutoff_hz=cutoff,
                                  rate_ff=float(values.get(f"{r}_FF", 0.0)) * tau))
        return Gains(*axes)

    def ranges(self, norm, version):
        """With ``MC_*RATE_K`` free in 0.01..5: P, I, D from ``K_min x min`` to ``K_max x max``
        (one K per axis is shared by P, I and D, so not every corner is writable at once)."""
        out = {}
        for axis in AXES:
            s, tau = self.specs(axis), norm.torque_per_command[axis]
            box = {}
            for term in ("rate_p", "rate_i", "rate_d"):
                spec = s[term]
                hi = np.inf if spec.maximum is None else spec.maximum * _K_RANGE[1] * tau
                box[term] = GainRange(low=(spec.minimum or 0.0) * _K_RANGE[0] * tau, high=hi,
                                      parameter=f"{spec.name} x {s['k'].name}")
            box["rate_ff"] = GainRange(low=0.0, high=np.inf, parameter=s["rate_ff"].name)
            box["angle_p"] = GainRange(low=0.0, high=_ANGLE_MAX[axis], parameter=_ANGLE[axis])
            box["d_cutoff_hz"] = GainRange(low=0.0, high=1000.0, parameter="IMU_DGYRO_CUTOFF")
            out[axis] = box
        return PhysicalBounds(firmware=f"px4@{version}", **out)


class Px4Log(LogConventions):
    """PX4 v1.14/v1.15 ULogs, ``src/lib/rate_control/rate_control.cpp`` with the gains set in
    ``src/modules/mc_rate_control/MulticopterRateControl.cpp``:
    ``torque_sp = K (P e + I int e - D d(omega)/dt) + FF omega_sp`` in rad/s, normalised torque
    (``vehicle_torque_setpoint.xyz``, -1..1, the control allocator's input).

    Controller units are ``1000 m_axis torque_sp`` with ``m_axis`` the axis command per unit
    torque through PX4's normalised mix (0.7071 roll and pitch, 1 yaw on a quad X,
    :meth:`motor_share`): the same motor differential as Betaflight's PID sum, so the tuner's
    limits and steps in PID-sum units mean the same motor motion on both firmwares;
    ``kp = 1000 m_axis K P pi / 180`` per deg/s. The D input is the gyro after its notch and
    ``IMU_GYRO_CUTOFF`` filters (the signal logged as ``vehicle_angular_velocity``),
    differentiated per sample and low-passed first-order (``AlphaFilter``) at
    ``IMU_DGYRO_CUTOFF`` (``src/modules/sensors/vehicle_angular_velocity/
    VehicleAngularVelocity.cpp`` ``FilterAngularAcceleration``, ``.hpp``
    ``_lp_filter_acceleration`` at PX4-Autopilot commit 85e60904): the tuner's D on the logged
    gyro through a PT1. The gyro filters' lag is in the rate fit's delay. PX4's FF acts on the
    rate setpoint itself (not its derivative, as Betaflight's), so it is not in the tuner's
    model: the flown FF is kept in the file and said so. The tuner's units are ``1e-4`` of PX4's
    P and I and ``1e-5`` of D (``K`` folded in) so that its whole-unit rounding is finer than
    the metadata's increments (0.01, 0.01, 0.0005 in ``mc_rate_control_params.c``, commit
    00ba1d75); :func:`quadtune.firmware.propose.propose` then splits ``K x P`` into
    ``MC_*RATE_K`` and ``MC_*RATE_P`` inside their ranges.
    """

    family = "px4"
    name = "PX4"
    default_firmware = "px4@1.15"
    gain_key = "MC_ROLLRATE_P"
    layout = "px4_quad_x"
    output_name = ("1000 x m_axis x normalised torque setpoint (vehicle_torque_setpoint; m_axis "
                   "the axis command per unit torque of PX4's mix): a PID sum's motor motion")
    tuner_unit = dict(_LOG_UNIT)

    def __init__(self, adapter):
        self.adapter = adapter

    def default_for(self, fc):
        """The log's own release when the adapter writes it (``Px4Adapter.versions``)."""
        release = ".".join(str(fc.get("firmware_version", "")).lstrip("v").split(".")[:2])
        return f"px4@{release}" if release in self.adapter.versions else self.default_firmware

    def check(self, rec, path):
        super().check(rec, path)
        self._check_geometry(rec.meta["fc"]["native"], rec.layout, path)

    def flown_ranges(self, fc):
        """``MC_*RATE_P/I/D/FF/K`` in the metadata ranges of ``mc_rate_control_params.c``
        (:meth:`Px4Adapter.specs`: P 0.01..0.5 roll, 0.01..0.6 pitch, 0..0.6 yaw; D <= 0.01
        on roll; I, FF, the integrator limits >= 0; K 0.01..5: a gain scale of 0 flies no rate
        loop at all; the angle P of ``mc_att_control_params.c``), ``IMU_DGYRO_CUTOFF`` in
        0..1000 Hz, ``THR_MDL_FAC`` in 0..1 and the ``CA_ROTOR*`` geometry finite."""
        what = "PX4's parameter range (mc_rate_control_params.c)"
        out = {"IMU_DGYRO_CUTOFF": (0.0, 1000.0, what), "THR_MDL_FAC": (0.0, 1.0, what),
               "CA_ROTOR_COUNT": (1.0, float(_MAX_ROTORS), what)}
        for axis in AXES:
            specs = self.adapter.specs(axis)
            for term in ("rate_p", "rate_i", "rate_d", "rate_ff", "k", "int_lim", "angle_p"):
                spec = specs[term]
                out[spec.name] = (spec.minimum or 0.0,
                                  math.inf if spec.maximum is None else spec.maximum, what)
        for i in range(_MAX_ROTORS):   # the geometry: any finite position and moment ratio
            out.update({f"CA_ROTOR{i}_{c}": (-math.inf, math.inf, "finite numbers")
                        for c in ("PX", "PY", "KM")})
        return out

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
        return float(native.get(f"{_RATE[axis]}_{term}", default))

    @staticmethod
    def motor_share(native: dict) -> dict:
        """``m_axis``: the axis command (``axis_commands`` of ``px4_quad_x``) per unit torque
        setpoint through PX4's normalised mix (:func:`px4_normalised_mix`) of the log's
        ``CA_ROTOR*``, or of the layout's geometry without them: 0.7071 roll and pitch, 1 yaw
        on a quad X.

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
                for k, axis in enumerate(AXES)}

    def scales(self, native, axis):
        m = self.motor_share(native)[axis]
        return {k: _LOG_UNIT[k] * _PER_RAD * m for k in ("p", "i", "d")}

    def flown(self, native, axis):
        k = self._gain(native, axis, "K", 1.0) * _PER_RAD * self.motor_share(native)[axis]
        return FlownGains(kp=k * self._gain(native, axis, "P"),
                          ki=k * self._gain(native, axis, "I"),
                          kd=k * self._gain(native, axis, "D"), kf=0.0,
                          d_filter=self.d_filter(native))

    def flown_native(self, native, axis):
        return {t.lower(): self._gain(native, axis, t, 1.0 if t == "K" else 0.0)
                for t in ("P", "I", "D", "FF", "K")}

    def output(self, rec, axis):
        c = TORQUE_SETPOINT_COLUMNS[AXES.index(axis)]
        if c not in rec.data:
            return None
        m = self.motor_share(rec.meta.get("fc", {}).get("native", {}))[axis]
        return 1000.0 * m * rec.data[c].to_numpy(float)

    def d_filter(self, native):
        cutoff = float(native.get("IMU_DGYRO_CUTOFF", _DEFAULT_DGYRO_CUTOFF_HZ))
        return (("pt1", cutoff),) if cutoff > 0 else ()

    def proposed_filter(self, native):
        return self.d_filter(native) or (("pt1", _DEFAULT_DGYRO_CUTOFF_HZ),)

    def gyro_lowpass(self, native):
        """``IMU_GYRO_CUTOFF`` as flown (default 40 Hz), 2nd-order, 0..1000 Hz."""
        cut = float(native.get("IMU_GYRO_CUTOFF", _DEFAULT_GYRO_CUTOFF_HZ))
        return ("butterworth2", cut, "butterworth2", _GYRO_CUTOFF_MAX) if cut > 0 else None

    def with_gyro_lowpass(self, vehicle, cutoff_hz):
        return with_fc_params(vehicle, {"IMU_GYRO_CUTOFF": float(cutoff_hz)})

    def output_limit(self, native, axis):
        return _OUTPUT_LIMIT * self.motor_share(native)[axis]

    def physical_scale(self, axis, term, norm):
        return norm.torque_per_command[axis]    # K x P [torque_sp per rad/s] x N m per unit

    def angle_p(self, native, axis):
        return float(native.get(_ANGLE[axis], _ANGLE_DEFAULT[axis]))

    def rate_ff(self, native, axis, norm):
        return self._gain(native, axis, "FF") * norm.torque_per_command[axis]

    def params(self, native):
        return {k: v for k, v in native.items() if k.startswith(("CA_", "THR_MDL_FAC"))} or None

    def vehicle_for_file(self, vehicle, native, norm):
        """The log's ``MC_*R_INT_LIM`` [torque setpoint] kept (the file writes the vehicle's
        ``[fc] i_limit_nm`` over the torque per unit setpoint), and its gyro filters."""
        vehicle = self.with_flown_filters(vehicle, native)
        limits = [native.get(_INT_LIM[a]) for a in AXES]
        if any(v is None for v in limits):
            return vehicle
        i_limit = [float(v) * norm.torque_per_command[a] for v, a in zip(limits, AXES)]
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
        if any(self._gain(native, a, "FF") for a in AXES):
            out.append("MC_*RATE_FF (feed-forward on the rate setpoint) is not in the model: "
                       "the predicted response of the flown gains leaves it out; the file keeps it")
        return out

    def command_per_output(self, rec, layout):
        """1 on every axis: the controller units are the axis command through PX4's mix
        (:meth:`motor_share`), so without a logged torque setpoint the mix is taken as it is."""
        return {axis: 1.0 for axis in AXES}

    def slow_log_hint(self):
        return HIGH_RATE_HINT


ADAPTER = register(Px4Adapter())
