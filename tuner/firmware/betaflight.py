"""Betaflight 4.2, 4.3, 4.4, 4.5 and 2025.12.

Scales (betaflight ``src/main/flight/pid.h``, unchanged 4.0 .. 2025.12): ``PTERM_SCALE 0.032029``,
``ITERM_SCALE 0.244381``, ``DTERM_SCALE 0.000529``, ``FEEDFORWARD_SCALE 0.013754``; yaw's Ki is
multiplied by 2.5 (``pid_init.c`` ``pidInitConfig``; confirmed on the shipped 4.2 logs, see
tests/test_firmware_betaflight.py). Rate loop (``pid.c`` ``pidController``, deg/s):
``P = Kp e``, ``I += Ki e dT`` (clamped at ``iterm_limit``), ``D = -Kd d(gyro_dterm)/dt`` on the
measurement after the D-term low-pass chain (``dterm_lpf1`` static or dynamic, ``dterm_lpf2``),
``F = Kf d(setpoint)/dt`` (an acceleration feed-forward; a torque-per-rate feed-forward has no
Betaflight equivalent). Mixer (``mixer.c`` ``mixTable``): ``pidSum / 1000`` (``PID_MIXER_SCALING``)
moves each motor by the table coefficient (+-1 on quad X) times its output range, so a PID sum of
1000 makes ``sum_i |lever_i| dT`` of torque. Parameter names and limits: ``src/main/cli/settings.c``
(4.3/4.4: ``angle_level_strength``, ``d_min_*``; 4.5: ``angle_p_gain``, ``d_min_*``; 2025.12:
``angle_p_gain``, ``d_max_*`` with ``d_*`` the base D, betaflight PR #13908); P/I/D are uint8
0..250 (``PID_GAIN_MAX``), F uint16 0..1000 (``F_GAIN_MAX``).

Betaflight 4.2 (the shipped logs: 4.2.0, 4.2.8) has other names and ranges: the settings table
``src/main/cli/settings.c`` of the 4.2 development line (cited as stored for
IllusionFpv/betaflight at 0a3230630d865618013db010a09db1bb551ceb38, the author of 4.2's deadband
change #9579: ``rates_type`` BETAFLIGHT/RACEFLIGHT/KISS, before Actual rates) has ``p_/i_/d_*``
uint8 0..200 and ``f_*`` uint16 0..2000 (PID_GAIN_MAX was raised to 250 and F lowered to 1000 in
4.3 with simplified tuning, betaflight PR #10919; issue #10527 asks for more than 200 on 4.2),
``d_min_*`` 0..100, ``angle_level_strength`` 0..200, ``dterm_lowpass_type`` PT1/BIQUAD,
``dterm_lowpass_hz``, ``dyn_lpf_dterm_min_hz`` / ``_max_hz`` 0..1000, ``dterm_lowpass2_hz``,
``thrust_linear`` 0..100, and no ``simplified_*`` settings (4.3). The 4.2 blackbox header of the
shipped logs writes the same D-term settings as ``dterm_filter_type``, ``dterm_lowpass_hz``,
``dterm_lowpass_dyn_hz`` and ``dterm_lowpass2_hz``. :meth:`BetaflightAdapter.version_of_log`
picks the version from a log's ``Firmware revision``.

Written so that the loaded profile is the linear controller quadtune tuned:
``simplified_pids_mode = OFF`` and ``simplified_dterm_filter = OFF`` (else the sliders recompute
the gains), dynamic D off (``d_min_* = 0`` / ``d_max_* = 0``), D-term ``lpf1`` PT1 static at the
cutoff with ``dterm_lpf1_dyn_min_hz = 0`` (else the dynamic LPF ignores the static value),
``dterm_lpf2_static_hz = 0``, ``f_* = 0``, ``thrust_linear = 0``; the gyro low-passes the model
assumed (:meth:`BetaflightAdapter.gyro_stages`) static PT1 (``gyro_lpf1_dyn_min_hz = 0``,
``simplified_gyro_filter = OFF`` from 4.3).
"""

from __future__ import annotations

import re

import numpy as np

from quadtune.model import AXES, AxisGains, Gains, InputError

from quadtune.data.revision import firmware_version

from quadtune.firmware.log_conventions import FlownGains, LogConventions, with_fc_params
from quadtune.firmware.base import (
    DEG_PER_RAD, ControllerStructure, Entry, FilterStage, FirmwareAdapter, GainRange,
    Normalisation, ParamSpec, PhysicalBounds, Problem, register,
    shared_cutoff_problems, unique_cutoff)
from quadtune.firmware.filters import firmware_params
from quadtune.firmware.paramfile import enabled_line, read_parameter_text, render_lines
from quadtune.firmware.thrust import hover_thrust_per_motor, linear_span

__all__ = ["BetaflightAdapter", "BetaflightLog", "BF_SCALES", "YAW_I_FACTOR",
           "PID_MIXER_SCALING", "ADAPTER"]

BF_SCALES = {"p": 0.032029, "i": 0.244381, "d": 0.000529, "f": 0.013754}
"""pid.h PTERM_SCALE, ITERM_SCALE, DTERM_SCALE, FEEDFORWARD_SCALE (F per 100 of f_*)."""
YAW_I_FACTOR = 2.5
"""pid_init.c: yaw Ki is 2.5 x ITERM_SCALE x i_yaw."""
PID_MIXER_SCALING = 1000.0
"""mixer.c: the PID sum divided by this is the motor mix input."""
_PID_MAX = 250          # PID_GAIN_MAX (4.3+)
_F_MAX = 1000           # F_GAIN_MAX (4.3+)
_PID_MAX_42 = 200       # 4.2 settings.c p_/i_/d_* { 0, 200 }
_F_MAX_42 = 2000        # 4.2 settings.c f_* { 0, 2000 }
_THRUST_LINEAR_MAX = {"4.2": 100}   # 4.2 settings.c { 0, 100 }; 150 from 4.3
_ANGLE_MAX = 200        # angle_level_strength / angle_p_gain
_LPF_MAX = 1000         # dterm_lpf*_hz upper limit (4.2: within 0..FILTER_FREQUENCY_MAX)
_ITERM_LIMIT = 400      # iterm_limit default, PID-sum units (not written)
_YAW_LOWPASS_HZ = 100.0  # yaw_lowpass_hz default (PT1 on yaw P; not written)
_PROFILES = 4           # PID_PROFILE_COUNT (4.3+)
_SET = re.compile(r"^set\s+(\w+)\s*=\s*(-?\d+(?:\.\d+)?)\s*$")
_FILTER_KINDS = {0: "pt1", 1: "biquad", 2: "pt2", 3: "pt3"}   # filter.h lowpassFilterType_e
_ANGLE_P_FLOWN = 5.0    # [1/s] angle_level_strength 50, the default (a log does not identify it)
_PIDSUM_LIMIT = {"roll": 500.0, "pitch": 500.0, "yaw": 400.0}   # pid.h PIDSUM_LIMIT(_YAW), 4.x
_PID_SUM_RANGE = (100, 1000)   # pid.h PIDSUM_LIMIT_MIN, PIDSUM_LIMIT_MAX: pidsum_limit(_yaw)'s range
_NAMES_42 = {           # 4.2 CLI name -> the 4.3+ name this module reads internally
    "dterm_lowpass_type": "dterm_lpf1_type", "dterm_lowpass_hz": "dterm_lpf1_static_hz",
    "dyn_lpf_dterm_min_hz": "dterm_lpf1_dyn_min_hz",
    "dyn_lpf_dterm_max_hz": "dterm_lpf1_dyn_max_hz", "dterm_lowpass2_hz": "dterm_lpf2_static_hz",
    "dterm_lowpass2_type": "dterm_lpf2_type",
    "gyro_lowpass_type": "gyro_lpf1_type", "gyro_lowpass_hz": "gyro_lpf1_static_hz",
    "dyn_lpf_gyro_min_hz": "gyro_lpf1_dyn_min_hz", "dyn_lpf_gyro_max_hz": "gyro_lpf1_dyn_max_hz",
    "gyro_lowpass2_type": "gyro_lpf2_type", "gyro_lowpass2_hz": "gyro_lpf2_static_hz"}
# gyro filter defaults (betaflight-configurator getFilterDefaults, the firmware's own table by
# MSP API version; sensors/gyro.h GYRO_LPF1_DYN_MIN_HZ_DEFAULT 250, _MAX 500, GYRO_LPF2_HZ_DEFAULT
# 500 in 4.3+): lpf1 PT1 dynamic (hover: its minimum), lpf2 PT1 static [Hz]
_GYRO_LPF = {"4.2": (200.0, 250.0)}
_GYRO_LPF_43 = (250.0, 500.0)
# dynamic notch (pg/dyn_notch.c PG_RESET_TEMPLATE, 4.3+: dyn_notch_count 3, dyn_notch_q 300 =
# Q 3.0, dyn_notch_min_hz 100; 150 in 4.3, configurator API 1.44 -> 1.45); 4.2's notch is
# taken from the header only (its defaults are not checked here)
_DYN_NOTCH = {"4.3": (3, 3.0, 150.0)}
_DYN_NOTCH_44 = (3, 3.0, 100.0)
_HEADER_NAMES = {"gyro_lowpass_dyn_min_hz": "gyro_lpf1_dyn_min_hz"}   # 4.2 blackbox header


def _int(name, lo, hi):
    return ParamSpec(name=name, kind="int", minimum=lo, maximum=hi, step=1)


def _word(name):
    return ParamSpec(name=name, kind="enum")


class BetaflightAdapter(FirmwareAdapter):
    """Betaflight PID profile; see the module docstring for sources."""

    family = "betaflight"
    versions = ("4.2", "4.3", "4.4", "4.5", "2025.12")
    file_name = "betaflight_cli.txt"
    filter_parameters = ("gyro_lpf1_type", "gyro_lpf1_static_hz", "gyro_lpf1_dyn_min_hz",
                         "gyro_lpf2_type", "gyro_lpf2_static_hz", "gyro_lowpass_type",
                         "gyro_lowpass_hz", "dyn_lpf_gyro_min_hz", "gyro_lowpass_dyn_min_hz",
                         "gyro_lowpass2_type", "gyro_lowpass2_hz", "dyn_notch_count",
                         "dyn_notch_q", "dyn_notch_min_hz")
    """The gyro chain's settings (:meth:`gyro_stages`; 4.3+ and 4.2 CLI names, and the 4.2
    blackbox header's), kept from a log."""

    def __init__(self):
        self.log = BetaflightLog(self)

    def version_of_log(self, revision: str) -> str:
        """The supported version of a blackbox header's ``Firmware revision`` (``"Betaflight
        4.2.8 (101738d8e) STM32F7X2"`` -> ``"4.2"``).

        Raises
        ------
        InputError
            Not a Betaflight revision, or a version this adapter does not write.
        """
        found = firmware_version(revision)
        if found is None:
            raise InputError(f"'{revision}' is not a Betaflight firmware revision",
                             field="Firmware revision")
        return self.version(f"{found[0]}.{found[1]}")

    @staticmethod
    def angle_name(version) -> str:
        """``angle_level_strength`` (4.2 .. 4.4) or ``angle_p_gain`` (4.5+)."""
        return "angle_level_strength" if version in ("4.2", "4.3", "4.4") else "angle_p_gain"

    @staticmethod
    def gain_max(version) -> tuple:
        """``(PID_GAIN_MAX, F_GAIN_MAX)`` of ``version``: (200, 2000) in 4.2, (250, 1000) after."""
        return (_PID_MAX_42, _F_MAX_42) if version == "4.2" else (_PID_MAX, _F_MAX)

    @staticmethod
    def dterm_names(version) -> dict:
        """CLI names of the D-term low-pass settings, keyed by their 4.3+ names."""
        if version == "4.2":
            return {new: old for old, new in _NAMES_42.items()}
        return {n: n for n in _NAMES_42.values()}

    @staticmethod
    def dynamic_d_name(version) -> str:
        """Prefix of the dynamic-D gains: ``d_min`` (4.3 .. 4.5) or ``d_max`` (2025.12)."""
        return "d_max" if version.startswith("20") else "d_min"

    # -- normalisation ------------------------------------------------------------------
    def normalisation(self, vehicle, version, params=None, thrust_curve=None):
        p = vehicle.physical_params()
        x, y = p.rotor_xy[:, 0], p.rotor_xy[:, 1]
        # Betaflight's mixer table is fixed: +-1 by quadrant (mixerQuadX), 0 on an axis line
        mix = np.column_stack([-np.sign(np.round(y, 9)), np.sign(np.round(x, 9)), p.spins])
        slope = linear_span(vehicle)
        if thrust_curve is not None:  # thrust_linear = 0: no linearisation
            slope = thrust_curve.slope(hover_thrust_per_motor(vehicle))
        b_phys = np.vstack([-y, x, p.c_m * p.spins]) * slope
        tau = {a: float((b_phys @ mix)[k, k]) for k, a in enumerate(AXES)}
        return Normalisation(torque_per_command=tau, motor_mix=mix, thrust_slope=slope,
                             command="PID sum 1000 (PID_MIXER_SCALING)",
                             source="Betaflight's fixed mixer table on the vehicle geometry")

    def scale(self, axis: str, term: str, norm: Normalisation) -> float:
        """Physical value of one unit of ``p_``/``i_``/``d_``/``f_`` on ``axis`` [N m s/rad,
        N m/rad, N m s^2/rad, N m s^2/rad (acceleration feed-forward)]."""
        per_pid_sum = norm.torque_per_command[axis] * DEG_PER_RAD / PID_MIXER_SCALING
        factor = YAW_I_FACTOR if (term == "i" and axis == "yaw") else 1.0
        f = BF_SCALES[term] / (100.0 if term == "f" else 1.0)
        return f * factor * per_pid_sum

    # -- controller structure -----------------------------------------------------------
    @staticmethod
    def gyro_defaults(version) -> tuple:
        """``(lpf1 at hover, lpf2)`` default cutoffs [Hz] of ``version`` (PT1 both)."""
        return _GYRO_LPF.get(version, _GYRO_LPF_43)

    def gyro_stages(self, version, params=None) -> tuple:
        """The gyro chain P, I and D see (``sensors/gyro_filter_impl.c``: RPM notches, lpf1,
        lpf2, the static notches, the dynamic notch): ``gyro_lpf1`` (dynamic: its lower end,
        where it sits at hover), ``gyro_lpf2``, and the dynamic notch as ``dyn_notch_count``
        notches at ``dyn_notch_min_hz`` (a delay at the crossover, :mod:`quadtune.model.filters`).
        Values from ``params`` (4.2 or 4.3+ names, or a 4.2 blackbox header's) or the defaults;
        the RPM filter (off without bidirectional DShot) is not modelled."""
        p = _canonical(params or {})
        for old, new in _HEADER_NAMES.items():
            if old in p and new not in p:
                p[new] = p[old]
        lpf1, lpf2 = self.gyro_defaults(version)
        dyn = p.get("gyro_lpf1_dyn_min_hz", 0.0)
        cut1 = float(dyn) if dyn else float(p.get("gyro_lpf1_static_hz", lpf1))
        kinds = [_FILTER_KINDS.get(int(p.get(k, 0)), "pt1") for k in ("gyro_lpf1_type", "gyro_lpf2_type")]
        out = [FilterStage(kind=kinds[0], cutoff_hz=cut1, parameter="gyro_lpf1_static_hz / _dyn_min_hz"),
               FilterStage(kind=kinds[1], cutoff_hz=float(p.get("gyro_lpf2_static_hz", lpf2)),
                           parameter="gyro_lpf2_static_hz")]
        count, q, low = _DYN_NOTCH.get(version, _DYN_NOTCH_44) if version != "4.2" else (0, 1.0, 0.0)
        count = int(p.get("dyn_notch_count", count))
        q = float(p.get("dyn_notch_q", q * 100.0)) / 100.0
        low = float(p.get("dyn_notch_min_hz", low))
        if q > 0 and low > 0:
            out += [FilterStage(kind="notch", cutoff_hz=low, q=q, parameter="dyn_notch_min_hz")] * count
        return tuple(out)

    def structure(self, version, params=None, norm=None):
        params = _canonical(params or {})
        dyn_min = params.get("dterm_lpf1_dyn_min_hz", 0.0)
        dyn = (dyn_min, params.get("dterm_lpf1_dyn_max_hz", 2 * dyn_min)) if dyn_min else None
        kind = _FILTER_KINDS.get(int(params.get("dterm_lpf1_type", 0)))
        d_filters = (FilterStage(kind=kind, cutoff_hz=params.get("dterm_lpf1_static_hz", 0.0),
                                 parameter="dterm_lpf1_static_hz", dynamic_hz=dyn,
                                 gain_field="d_cutoff_hz"),
                     FilterStage(kind="pt1", cutoff_hz=params.get("dterm_lpf2_static_hz", 0.0),
                                 parameter="dterm_lpf2_static_hz"))
        limit = params.get("iterm_limit", _ITERM_LIMIT) / PID_MIXER_SCALING
        limits = tuple(limit * (norm.torque_per_command[a] if norm else 1.0) for a in AXES)
        dyn_d = any(params.get(f"{self.dynamic_d_name(version)}_{a}", 0) > 0 for a in AXES)
        return ControllerStructure(
            firmware=f"betaflight@{version}", d_on="measurement",
            gyro_filters=self.gyro_stages(version, params),
            d_filters=d_filters,
            # yaw_lowpass_hz filters yaw P alone, not the axis output: a note, not an output filter
            output_filters={"roll": (), "pitch": (), "yaw": ()},
            feedforward="setpoint_derivative", integrator_limit_nm=limits,
            yaw_angle_loop=False, dynamic_d=dyn_d, shared_roll_pitch=("angle_p",),
            shared_d_cutoff=True,
            notes=("yaw I uses 2.5 x ITERM_SCALE (included in the conversion)",
                   f"yaw_lowpass_hz ({params.get('yaw_lowpass_hz', _YAW_LOWPASS_HZ):g} Hz) "
                   "low-passes yaw P only (not modelled)",
                   "the RPM filter and the static gyro notches act before P, I and D (not "
                   "modelled; gyro_lpf1/2 and the dynamic notch are)",
                   "TPA lowers P and D above tpa_breakpoint; gains hold below it",
                   "iterm_relax and anti_gravity change I during stick moves",
                   "angle mode has no yaw angle loop: yaw is rate-controlled"))

    # -- parameters ---------------------------------------------------------------------
    def entries(self, gains, vehicle, norm, version):
        pid_max, f_max = self.gain_max(version)
        kept = firmware_params(vehicle)       # settings the vehicle pins (a log's, as flown)
        out = [] if version == "4.2" else [   # the sliders arrived in 4.3
            Entry(spec=_word("simplified_pids_mode"), exact="OFF"),
            Entry(spec=_word("simplified_dterm_filter"), exact="OFF")]
        for axis in AXES:
            g = getattr(gains, axis)
            for term, key in (("rate_p", "p"), ("rate_i", "i"), ("rate_d", "d")):
                unit = self.scale(axis, key, norm)
                out.append(Entry(spec=_int(f"{key}_{axis}", 0, pid_max),
                                 exact=getattr(g, term) / unit, axis=axis, term=term,
                                 per_unit=unit, physical_exact=getattr(g, term)))
            out.append(Entry(spec=_int(f"f_{axis}", 0, f_max),
                             exact=float(kept.get(f"f_{axis}", 0.0)), axis=axis,
                             term="rate_ff", per_unit=0.0, physical_exact=g.rate_ff,
                             lost_reason="a feed-forward on the rate setpoint has no Betaflight "
                                         "equivalent (f_* acts on the setpoint's derivative)"))
        dyn = self.dynamic_d_name(version)
        dyn_max = 100 if version == "4.2" else pid_max      # 4.2 d_min_* { 0, 100 }
        out += [Entry(spec=_int(f"{dyn}_{a}", 0, dyn_max), exact=float(kept.get(f"{dyn}_{a}", 0.0)))
                for a in AXES]
        angle = 5.0 * (gains.roll.angle_p + gains.pitch.angle_p)
        out.append(Entry(spec=_int(self.angle_name(version), 0, _ANGLE_MAX), exact=angle,
                         term="angle_p", per_unit=0.1, physical_exact=angle / 10.0))
        cutoff = unique_cutoff(gains)
        name = self.dterm_names(version)
        out += [Entry(spec=_word(name["dterm_lpf1_type"]), exact="PT1"),
                Entry(spec=_int(name["dterm_lpf1_dyn_min_hz"], 0, _LPF_MAX), exact=0.0),
                Entry(spec=_int(name["dterm_lpf1_static_hz"], 0, _LPF_MAX), exact=cutoff,
                      term="d_cutoff_hz", per_unit=1.0, physical_exact=cutoff),
                Entry(spec=_int(name["dterm_lpf2_static_hz"], 0, _LPF_MAX), exact=0.0),
                Entry(spec=_int("thrust_linear", 0, _THRUST_LINEAR_MAX.get(version, 150)),
                      exact=0.0)]
        return out + self._gyro_entries(vehicle, version)

    def _gyro_entries(self, vehicle, version) -> list:
        """The gyro low-passes the model assumed (the vehicle's ``[fc.params]`` or the
        defaults), written static PT1 at the value they take at hover, the sliders off."""
        stages = self.gyro_stages(version, firmware_params(vehicle))
        name = self.dterm_names(version)
        out = [] if version == "4.2" else [Entry(spec=_word("simplified_gyro_filter"), exact="OFF")]
        return out + [Entry(spec=_word(name["gyro_lpf1_type"]), exact="PT1"),
                      Entry(spec=_int(name["gyro_lpf1_dyn_min_hz"], 0, _LPF_MAX), exact=0.0),
                      Entry(spec=_int(name["gyro_lpf1_static_hz"], 0, _LPF_MAX),
                            exact=stages[0].cutoff_hz),
                      Entry(spec=_word(name["gyro_lpf2_type"]), exact="PT1"),
                      Entry(spec=_int(name["gyro_lpf2_static_hz"], 0, _LPF_MAX),
                            exact=stages[1].cutoff_hz)]

    def checks(self, gains, rows, version):
        """Roll and pitch share one angle gain and one D cutoff in Betaflight."""
        out = shared_cutoff_problems(gains, self.dterm_names(version)["dterm_lpf1_static_hz"])
        if abs(gains.roll.angle_p - gains.pitch.angle_p) > 0.05:  # half a written step
            out.append(Problem(parameter=self.angle_name(version),
                            value=f"{gains.roll.angle_p:g} / {gains.pitch.angle_p:g} 1/s",
                            range=f"[0, {_ANGLE_MAX}]",
                            reason="roll and pitch share one angle gain in Betaflight"))
        return out

    # -- files --------------------------------------------------------------------------
    def render(self, version, rows, header, profile: int = 0, flashable: bool = True):
        how = ("paste into the CLI tab, then the board saves and reboots" if flashable else
               "do not paste: the settings are commented out, the CLI would ignore them")
        body = [f"profile {int(profile)}"] + [f"set {r.name} = {r.written}" for r in rows]
        lines = render_lines(header, [f"Betaflight {version}: {how}"], body, flashable,
                             closing=["save"])
        return "\n".join(lines) + "\n", {}

    def read(self, path):
        """Numeric ``set name = value`` lines (words such as ``OFF`` and other CLI commands
        are skipped), also those a DO NOT FLASH file comments out."""
        out = {}
        for line in read_parameter_text(path).splitlines():
            m = _SET.match(enabled_line(line))
            if m:
                out[m.group(1)] = float(m.group(2))
        return out

    def gains_from(self, values, norm, version, fallback=None):
        values = _canonical(values)
        angle_key = next((k for k in ("angle_p_gain", "angle_level_strength", "p_level")
                          if k in values), None)
        cutoff = values.get("dterm_lpf1_static_hz", values.get("dterm_lowpass_hz", 0.0))
        if values.get("dterm_lpf1_dyn_min_hz", 0.0) > 0:  # dynamic: the low end acts at hover
            cutoff = values["dterm_lpf1_dyn_min_hz"]
        axes = []
        for axis in AXES:
            fb = getattr(fallback, axis) if fallback else None
            if angle_key and axis != "yaw":
                angle = float(values[angle_key]) / 10.0
            else:  # no yaw angle loop in Betaflight: keep the caller's (outer loop) value
                angle = fb.angle_p if fb else 0.0
            axes.append(AxisGains(
                angle_p=angle,
                rate_p=float(values.get(f"p_{axis}", 0.0)) * self.scale(axis, "p", norm),
                rate_i=float(values.get(f"i_{axis}", 0.0)) * self.scale(axis, "i", norm),
                rate_d=float(values.get(f"d_{axis}", 0.0)) * self.scale(axis, "d", norm),
                d_cutoff_hz=float(cutoff) or (fb.d_cutoff_hz if fb else 100.0),
                rate_ff=0.0))
        return Gains(*axes)

    def ranges(self, norm, version):
        out = {}
        pid_max = self.gain_max(version)[0]
        cutoff_name = self.dterm_names(version)["dterm_lpf1_static_hz"]
        for axis in AXES:
            box = {t: GainRange(low=0.0, high=pid_max * self.scale(axis, k, norm),
                                parameter=f"{k}_{axis}")
                   for t, k in (("rate_p", "p"), ("rate_i", "i"), ("rate_d", "d"))}
            box["rate_ff"] = GainRange(low=0.0, high=0.0, parameter=f"f_{axis}")
            if axis != "yaw":
                box["angle_p"] = GainRange(low=0.0, high=_ANGLE_MAX / 10.0,
                                           parameter=self.angle_name(version))
            box["d_cutoff_hz"] = GainRange(low=0.0, high=float(_LPF_MAX),
                                           parameter=cutoff_name)
            out[axis] = box
        return PhysicalBounds(firmware=f"betaflight@{version}", **out)


class BetaflightLog(LogConventions):
    """Betaflight blackbox logs: the controller units are the PID sum, its terms logged as
    ``term_[pidf]_<axis>`` (``axisP/I/D/F``); the gains ``p_roll`` ... of ``[fc.native]`` (the
    importer's names, :func:`quadtune.data.importers.betaflight.native_gains`) scaled by
    :data:`BF_SCALES` (``pid.h``, ``pid_init.c``); the mixer input is ``pidSum / 1000``
    (``mixer.c``)."""

    family = "betaflight"
    name = "Betaflight"
    default_firmware = "betaflight@4.3"
    gain_key = "p_roll"
    layout = "betaflight_quad_x"
    output_name = "PID sum"

    def __init__(self, adapter):
        self.adapter = adapter

    @staticmethod
    def _scales(axis):
        return {k: BF_SCALES[k] * (YAW_I_FACTOR if (k == "i" and axis == "yaw") else 1.0)
                for k in ("p", "i", "d")}

    def scales(self, native, axis):
        return self._scales(axis)

    def flown(self, native, axis):
        s = self._scales(axis)
        return FlownGains(kp=native.get(f"p_{axis}", 0) * s["p"],
                          ki=native.get(f"i_{axis}", 0) * s["i"],
                          kd=native.get(f"d_{axis}", 0) * s["d"],
                          kf=native.get(f"f_{axis}", 0) * BF_SCALES["f"] / 100.0,
                          d_filter=self.d_filter(native))

    def flown_native(self, native, axis):
        return {k: native.get(f"{k}_{axis}", 0) for k in "pidf"}

    def output(self, rec, axis):
        """The PID sum: the logged ``axisP/I/D/F`` of ``axis`` added (None when none is
        logged)."""
        terms = self.terms(rec, axis)
        return sum(terms.values()) if terms else None

    def terms(self, rec, axis):
        """``axisP/I/D/F`` as imported (``term_[pidf]_<axis>``)."""
        return {x: rec.data[f"term_{x}_{axis}"].to_numpy(float) for x in "pidf"
                if f"term_{x}_{axis}" in rec.data}

    def d_filter(self, native):
        """The flown D-term low-pass stages from the log header (the dynamic low end when the
        dynamic LPF is on: it acts at hover)."""
        lpf1 = native.get("dterm_lowpass_dyn_min_hz", 0) or native.get("dterm_lowpass_hz", 0) or 0
        lpf2 = native.get("dterm_lowpass2_hz", 0) or 0
        k1 = _FILTER_KINDS.get(int(native.get("dterm_filter_type", 0)), "pt1")
        k2 = _FILTER_KINDS.get(int(native.get("dterm_filter2_type", 0)), "pt1")
        return tuple(s for s in ((k1, float(lpf1)), (k2, float(lpf2))) if s[1] > 0)

    def gyro_lowpass(self, native):
        """``gyro_lpf1`` as flown (the dynamic one's lower end, where it sits at hover; 4.2
        header names ``gyro_lowpass_*``), written as a static PT1 (:meth:`BetaflightAdapter.
        _gyro_entries`) in 0..1000 Hz."""
        dyn = float(native.get("gyro_lowpass_dyn_min_hz", native.get("gyro_lpf1_dyn_min_hz", 0))
                    or 0)
        cut = dyn or float(native.get("gyro_lowpass_hz", native.get("gyro_lpf1_static_hz", 0))
                           or 0)
        kind = _FILTER_KINDS.get(int(native.get("gyro_lowpass_type",
                                                native.get("gyro_lpf1_type", 0))), "pt1")
        return (kind, cut, "pt1", float(_LPF_MAX)) if cut > 0 else None

    def with_gyro_lowpass(self, vehicle, cutoff_hz):
        return with_fc_params(vehicle, {"gyro_lpf1_static_hz": float(cutoff_hz),
                                      "gyro_lpf1_dyn_min_hz": 0.0})

    def as_flown(self, native, gains, firmware):
        """The feed-forward ``f_<axis>`` as flown and the dynamic D ``d_min_<axis>`` scaled by
        the proposal's ``d`` over the flown one, for the file's ``[fc.params]``. Betaflight flies
        ``D x (p + (1 - p) boost)`` with ``p = d_min / d`` when ``0 < d_min < d``, else ``p = 0``
        and no dynamic D (``pid_init.c`` ``dMinPercent``, ``pid.c`` ``dMinFactor``; 4.2-4.5),
        so scaling ``d_min`` with ``d`` keeps ``p`` and D flies at the share of ``d`` the
        controller replay measured (``d_min`` kept below ``d``). Returns ``(settings,
        problem)``, the problem (or None) when the file's version
        cannot carry the flown dynamic D (2025.12's ``d_max_*`` count from ``d`` upwards)."""
        version = firmware.partition("@")[2]
        out = {f"f_{a}": float(native.get(f"f_{a}", 0) or 0) for a in AXES}
        dyn = {a: float(native.get(f"d_min_{a}", 0) or 0) for a in AXES}
        if not any(dyn.values()):
            return out, None
        if self.adapter.dynamic_d_name(version) != "d_min":
            return out, (f"the log flew dynamic D (d_min_* {', '.join(f'{v:g}' for v in dyn.values())}), "
                         f"which Betaflight {version}'s d_max_* cannot carry as flown: write the "
                         f"log's own version (--firmware betaflight@4.x)")
        for a in AXES:
            d_flown, d_new = float(native.get(f"d_{a}", 0) or 0), float(gains[a].get("d", 0))
            scaled = float(round(dyn[a] * d_new / d_flown)) if d_flown > 0 else 0.0
            if 0 < dyn[a] < d_flown:          # dynamic D flew: it must stay on (d_min < d)
                scaled = min(scaled, d_new - 1)
            out[f"d_min_{a}"] = max(scaled, 0.0)
        return out, None

    def output_limit(self, native, axis):
        """``pidsum_limit`` / ``pidsum_limit_yaw`` of the header, else their 4.x defaults
        (``pid.h`` ``PIDSUM_LIMIT`` 500, ``PIDSUM_LIMIT_YAW`` 400)."""
        return float(native.get("pidsum_limit_yaw" if axis == "yaw" else "pidsum_limit",
                                _PIDSUM_LIMIT[axis]))

    def physical_scale(self, axis, term, norm):
        return self.adapter.scale(axis, term, norm)

    def to_native(self, tuned):
        return dict(tuned)                      # the tuner's units are Betaflight's

    def angle_p(self, native, axis):
        return _ANGLE_P_FLOWN

    def flown_ranges(self, fc):
        """``p_/i_/d_<axis>`` in 0..PID_GAIN_MAX and ``f_<axis>`` in 0..F_GAIN_MAX of the log's
        version (:meth:`BetaflightAdapter.gain_max`: 200 / 2000 in 4.2, 250 / 1000 after; the
        widest of them when the log's version is not one the adapter writes), the D-term
        low-pass settings in 0..1000 Hz, their types one of ``filter.h``'s and the PID-sum
        limits in 100..1000 (``pid.h``)."""
        try:
            version = self.adapter.version_of_log(fc.get("firmware_version", ""))
            pid_max, f_max = self.adapter.gain_max(version)
            what = f"Betaflight {version}'s range"
        except InputError:
            pid_max, f_max = (max(m) for m in zip(*(self.adapter.gain_max(v)
                                                      for v in self.adapter.versions)))
            what = "every Betaflight version's range"
        out = {f"{k}_{a}": (0.0, float(pid_max), what) for k in "pid" for a in AXES}
        out.update({f"f_{a}": (0.0, float(f_max), what) for a in AXES})
        out.update({k: (0.0, float(_LPF_MAX), what) for k in (
            "dterm_lowpass_hz", "dterm_lowpass2_hz", "dterm_lowpass_dyn_min_hz",
            "dterm_lowpass_dyn_max_hz")})
        out.update({k: (*map(float, _PID_SUM_RANGE), what) for k in ("pidsum_limit",
                                                                     "pidsum_limit_yaw")})
        out.update({k: (0.0, float(max(_FILTER_KINDS)), what) for k in ("dterm_filter_type",
                                                                        "dterm_filter2_type")})
        return out

    def default_for(self, fc):
        """The log's own version when the adapter writes it (4.2 names for a 4.2 log), else the
        oldest it writes."""
        try:
            return f"betaflight@{self.adapter.version_of_log(fc.get('firmware_version', ''))}"
        except InputError:
            return self.default_firmware

    def version_problem(self, fc, firmware):
        version = str(fc.get("firmware_version", ""))
        if version and firmware.split("@")[1] not in version:
            return (f"the log is from {version}; the file uses {firmware} parameter names: "
                    "update the firmware or pass the matching --firmware")
        return None


def _canonical(values: dict) -> dict:
    """``values`` with 4.2 D-term names as their 4.3+ names (a 4.3+ name wins if both)."""
    out = dict(values)
    for old, new in _NAMES_42.items():
        if old in values and new not in values:
            out[new] = values[old]
    return out


ADAPTER = register(BetaflightAdapter())
