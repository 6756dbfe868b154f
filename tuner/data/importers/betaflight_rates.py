"""Betaflight's stick-to-rate curves: the rate setpoint of logs that record ``rcCommand`` only.

Betaflight 3.x logs have no ``setpoint[0..2]`` fields (they were added by betaflight PR #7458,
January 2019, first released in 4.0); they record ``rcCommand[0..2]`` and the rate settings in the
header. :func:`setpoint_from_rc` recomputes the setpoint from them as the firmware does, per axis
and in Betaflight's own axes and signs (the importer turns it into FRD like the logged one).

Sources (betaflight/betaflight):

- 3.1 .. 3.2 ``src/main/fc/fc_rc.c`` ``calculateSetpointRate``: one curve (Betaflight rates),
  roll and pitch share ``rcRate8`` / ``rcExpo8``, yaw has ``rcYawRate8`` / ``rcYawExpo8``;
  ``rcCommandf = rcCommand / 500``; result limited to ``SETPOINT_RATE_LIMIT`` (1998 deg/s).
  The blackbox header (``blackbox.c`` ``blackboxWriteSysinfo``) names them ``rcRate``,
  ``rcExpo``, ``rcYawRate``, ``rcYawExpo`` and ``rates``.
- 3.3 .. 4.1: per-axis ``rcRates[]`` / ``rcExpo[]`` (PR #4973, which also added RaceFlight
  rates), header ``rc_rates``, ``rc_expo``, ``rates``; KISS rates from 4.0. The header does not
  say which curve flew (``rates_type`` is logged from 4.2 on, PR #9703): Betaflight rates are
  assumed and the recording's metadata says so.
- 4.2 ``src/main/fc/rc.c`` ``applyBetaflightRates``, ``applyRaceFlightRates``,
  ``applyKissRates``, ``applyActualRates`` (PR #9495), ``applyQuickRates``, selected by
  ``rates_type`` (``controlrate_profile.h`` ``ratesType_e``: 0 BETAFLIGHT, 1 RACEFLIGHT, 2 KISS,
  3 ACTUAL, 4 QUICK); ``calculateSetpointRate`` divides ``rcCommand`` by ``500 - deadband``
  (``yaw_deadband`` on yaw; PR #9579, so that full stick reaches full rate) and limits the
  result to ``rate_limits`` (header ``rate_limits``). The same functions run in 4.3 .. 2025.12.

Stored copies read: ``fc_rc.c`` at 001fb8d4322ca32a41edfa91c0a314b56ad01d73 (3.1/3.2), a 4.2-line
``rc.c`` (``USE_INTERPOLATED_SP``, ``rcCommandDivider = 500.0f - deadband``) and ``rc.c`` of
master at 0000ddc4ff105ee0c0711bc5f2123d25551c297e (the same five curves); ``blackbox.c`` of the
4.2 line (``ff_interpolate_sp`` header, ``rcCommand`` and ``setpoint`` logged with ``lrintf``)
and of 3.1/3.2 (``rcRate``/``rcYawRate`` header lines).

Common to all: ``rcRate > 2`` adds ``RC_RATE_INCREMENTAL`` (14.54) per unit above 2 (Betaflight
rates); the super-rate factor ``1 / (1 - |x| rate / 100)`` is held between 1 and 100. The sign
of ``rcCommand`` is the sign of the setpoint: ``updateRcCommands`` already applies
``yaw_control_reversed`` to ``rcCommand[YAW]``, and every curve is odd.

Agreement with the firmware, on the shipped Betaflight 4.2 logs that record both fields
(tests/test_betaflight_rates.py): the derived setpoint is within ``0.5 + 0.5 |d setpoint /
d rcCommand|`` deg/s of the logged one on all but a few frames at the start of a log: both fields
are logged as rounded integers (``lrintf`` in ``blackbox.c`` ``loadMainState``). The logged
``rcCommand`` is the one the setpoint was computed from (after RC smoothing / interpolation,
which act on ``rcCommand`` before ``calculateSetpointRate``); feed-forward does not change the
setpoint. Not modelled: angle/horizon modes, acro trainer, GPS rescue, FPV camera-angle mixing
and in-flight rate adjustments change the setpoint the PID controller used (only the logged
``setpoint`` fields show them).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from quadtune.model.errors import InputError

from quadtune.data.revision import firmware_version

__all__ = ["RATES_TYPES", "RC_RATE_INCREMENTAL", "SETPOINT_RATE_LIMIT", "RateSettings",
           "apply_rates", "firmware_version", "rate_settings", "setpoint_from_rc"]

RATES_TYPES = {0: "BETAFLIGHT", 1: "RACEFLIGHT", 2: "KISS", 3: "ACTUAL", 4: "QUICK"}
"""``rates_type`` header value -> curve (``ratesType_e`` of ``controlrate_profile.h``)."""
RC_RATE_INCREMENTAL = 14.54
"""rc.c / fc_rc.c: Betaflight rates add this per unit of rc rate above 2.0."""
SETPOINT_RATE_LIMIT = 1998.0
"""[deg/s] rc.c / fc_rc.c ``SETPOINT_RATE_LIMIT``: the largest setpoint any curve gives; the
default of ``rate_limits`` (``CONTROL_RATE_CONFIG_RATE_LIMIT_MAX``)."""
_RC_HALF_RANGE = 500.0      # rcCommand at full stick without deadband (PWM 1500 +- 500)
_SUPER_MIN = 0.01           # constrainf(1 - |x| rate/100, 0.01, 1) in every super-rate factor
_AXES = ("roll", "pitch", "yaw")


@dataclass(frozen=True, kw_only=True)
class RateSettings:
    """The rate settings of one log session, as the firmware applied them.

    Attributes
    ----------
    rates_type : int
        Curve (key of :data:`RATES_TYPES`).
    rc_rate, rc_expo, super_rate : tuple of float
        Header ``rc_rates``, ``rc_expo`` and ``rates`` per axis (roll, pitch, yaw), in the
        firmware's integer units (rc rate 100 = 1.00).
    rate_limit : tuple of float
        [deg/s] Setpoint limit per axis.
    divider : tuple of float
        ``rcCommand`` per unit stick deflection per axis (500, or 500 minus the deadband).
    quick_rates_rc_expo : bool
        ``quickrates_rc_expo`` (Quick rates only).
    version : tuple of int or None
        Betaflight (major, minor) from ``Firmware revision``.
    fields : tuple of str
        Header names the settings came from.
    assumptions : tuple of str
        What the header did not say and was assumed.
    """

    rates_type: int
    rc_rate: tuple
    rc_expo: tuple
    super_rate: tuple
    rate_limit: tuple
    divider: tuple
    quick_rates_rc_expo: bool
    version: tuple | None
    fields: tuple
    assumptions: tuple

    @property
    def curve(self) -> str:
        """Name of the curve (``"BETAFLIGHT"``, ``"ACTUAL"``, ...)."""
        return RATES_TYPES[self.rates_type]

    def describe(self) -> str:
        """One line for the recording's metadata: curve, values and the firmware source."""
        src = ("fc_rc.c calculateSetpointRate (Betaflight 3.x)" if self.version and
               self.version < (4, 0) else f"rc.c apply{self.curve.title()}Rates")
        text = (f"setpoint derived from rcCommand[0..2] with {self.curve} rates as {src}: "
                f"rc_rates {_fmt(self.rc_rate)}, rc_expo {_fmt(self.rc_expo)}, rates "
                f"{_fmt(self.super_rate)}, rate_limits {_fmt(self.rate_limit)}, rcCommand per "
                f"full stick {_fmt(self.divider)}")
        return text + (f"; assumed: {'; '.join(self.assumptions)}" if self.assumptions else "")


def rate_settings(headers: dict, *, path=None) -> RateSettings:
    """The rate settings from a blackbox header (any Betaflight from 3.1 on).

    Parameters
    ----------
    headers : dict
        orangebox ``Parser.headers`` of one session (lists for comma-separated values).
    path : path-like, optional
        The log, for error messages.

    Returns
    -------
    RateSettings

    Raises
    ------
    InputError
        A rate setting is missing or out of range (the message names the header fields), the
        ``rates_type`` is unknown, or the firmware is Betaflight older than 3.1 (different
        curves).
    """
    version = firmware_version(headers.get("Firmware revision"))
    if version is not None and version < (3, 1):
        raise InputError(f"deriving the setpoint needs Betaflight 3.1 or later (fc_rc.c rates); "
                         f"the log is from {headers.get('Firmware revision')}", path=path,
                         field="Firmware revision")
    assumptions, fields = [], []
    rc_rate = _per_axis(headers, ("rc_rates",), (("rcRate", "rc_rate"), ("rcYawRate",
                        "rc_rate_yaw")), fields, path, "rc rate")
    rc_expo = _per_axis(headers, ("rc_expo",), (("rcExpo", "rc_expo"), ("rcYawExpo",
                        "rc_expo_yaw", "rc_yaw_expo")), fields, path, "rc expo")
    super_rate = _per_axis(headers, ("rates",), None, fields, path, "super rate")
    if "rates_type" in headers:
        rates_type = _integer(headers["rates_type"], "rates_type", path)
        fields.append("rates_type")
        if rates_type not in RATES_TYPES:
            raise InputError(f"rates_type {rates_type} is not one of {RATES_TYPES}", path=path,
                             field="rates_type")
    else:
        rates_type = 0
        assumptions.append("rates_type is not in the header (logged from Betaflight 4.2 on): "
                           "Betaflight rates (the only curve before 3.3, the default after)")
    limits = headers.get("rate_limits")
    if limits is None:
        rate_limit = (SETPOINT_RATE_LIMIT,) * 3
    else:
        rate_limit = _three(limits, "rate_limits", path)
        fields.append("rate_limits")
    modern = version >= (4, 2) if version else "rates_type" in headers
    divider = (_RC_HALF_RANGE,) * 3
    if modern:  # PR #9579: rcCommand / (500 - deadband), full stick gives full rate
        bands = []
        for name in ("deadband", "deadband", "yaw_deadband"):
            if name in headers:
                bands.append(float(_integer(headers[name], name, path)))
                fields.append(name)
            else:
                bands.append(0.0)
                if f"{name} = 0" not in assumptions:
                    assumptions.append(f"{name} = 0 (not in the header)")
        divider = tuple(_RC_HALF_RANGE - b for b in bands)
    quick = bool(_integer(headers.get("quickrates_rc_expo", 0), "quickrates_rc_expo", path))
    if rates_type == 4 and "quickrates_rc_expo" not in headers:
        assumptions.append("quickrates_rc_expo = OFF (not in the header)")
    return RateSettings(rates_type=rates_type, rc_rate=rc_rate, rc_expo=rc_expo,
                        super_rate=super_rate, rate_limit=rate_limit, divider=divider,
                        quick_rates_rc_expo=quick, version=version,
                        fields=tuple(dict.fromkeys(fields)), assumptions=tuple(assumptions))


def apply_rates(axis: int, deflection, settings: RateSettings) -> np.ndarray:
    """Setpoint [deg/s] for stick deflection ``deflection`` (-1..1) on ``axis`` (0 roll,
    1 pitch, 2 yaw) through the settings' curve, before the ``rate_limits`` clip."""
    x = np.asarray(deflection, dtype=float)
    a = np.abs(x)
    rc, expo, rate = (settings.rc_rate[axis], settings.rc_expo[axis] / 100.0,
                      settings.super_rate[axis])
    curve = settings.rates_type
    if curve == 0:                                    # applyBetaflightRates
        if expo:
            x = x * a ** 3 * expo + x * (1.0 - expo)
        rc_f = rc / 100.0
        if rc_f > 2.0:
            rc_f += RC_RATE_INCREMENTAL * (rc_f - 2.0)
        out = 200.0 * rc_f * x
        if rate:
            out = out / np.clip(1.0 - a * rate / 100.0, _SUPER_MIN, 1.0)
        return out
    if curve == 1:                                    # applyRaceFlightRates
        x = (1.0 + expo * (x * x - 1.0)) * x
        return 10.0 * rc * x * (1.0 + a * rate * 0.01)
    if curve == 2:                                    # applyKissRates
        use = 1.0 / np.clip(1.0 - a * rate / 100.0, _SUPER_MIN, 1.0)
        kiss = (x ** 3 * expo + x * (1.0 - expo)) * (rc / 1000.0)
        return np.clip(2000.0 * use * kiss, -SETPOINT_RATE_LIMIT, SETPOINT_RATE_LIMIT)
    if curve == 3:                                    # applyActualRates
        shaped = a * (x ** 5 * expo + x * (1.0 - expo))
        centre = rc * 10.0
        return x * centre + max(0.0, rate * 10.0 - centre) * shaped
    rc_q = float(int(rc) * 2)                         # applyQuickRates (uint16 arithmetic)
    if rc_q <= 0:
        return np.zeros_like(x)
    top = float(max(int(rate) * 10, int(rc_q)))
    factor = (top / rc_q - 1.0) / (top / rc_q)
    if settings.quick_rates_rc_expo:
        shaped = x ** 3 * expo + x * (1.0 - expo)
        out = shaped * rc_q / np.clip(1.0 - a * factor, _SUPER_MIN, 1.0)
    else:
        shaped = a ** 3 * expo + a * (1.0 - expo)
        out = x * rc_q / np.clip(1.0 - shaped * factor, _SUPER_MIN, 1.0)
    return np.clip(out, -SETPOINT_RATE_LIMIT, SETPOINT_RATE_LIMIT)


def setpoint_from_rc(rc_command, settings: RateSettings) -> np.ndarray:
    """Rate setpoint [deg/s] per axis from ``rcCommand[0..2]``, in Betaflight's axes and signs.

    Parameters
    ----------
    rc_command : array_like, shape (n, 3)
        Logged ``rcCommand[0..2]`` (about -500..500).
    settings : RateSettings
        From :func:`rate_settings`.

    Returns
    -------
    numpy.ndarray, shape (n, 3)
        ``apply_rates(rcCommand / divider)`` limited to +-``rate_limit``.
    """
    rc_command = np.asarray(rc_command, dtype=float)
    if rc_command.ndim != 2 or rc_command.shape[1] != 3:
        raise ValueError(f"rcCommand must be (n, 3), got {rc_command.shape}")
    out = np.empty_like(rc_command)
    for k in range(3):
        sp = apply_rates(k, rc_command[:, k] / settings.divider[k], settings)
        out[:, k] = np.clip(sp, -settings.rate_limit[k], settings.rate_limit[k])
    return out + 0.0


# --------------------------------------------------------------------------------------------

def _fmt(values) -> str:
    return "[" + ", ".join(f"{v:g}" for v in values) + "]"


def _integer(value, name, path) -> int:
    try:
        return int(value)
    except (TypeError, ValueError):
        raise InputError(f"header {name} must be an integer, found {value!r}", path=path,
                         field=name) from None


def _three(value, name, path) -> tuple:
    if not isinstance(value, (list, tuple)) or len(value) != 3:
        raise InputError(f"header {name} must list roll, pitch and yaw, found {value!r}",
                         path=path, field=name)
    out = tuple(float(_integer(v, name, path)) for v in value)
    if any(v < 0 for v in out):
        raise InputError(f"header {name} must not be negative, found {list(value)}", path=path,
                         field=name)
    return out


def _per_axis(headers, list_names, legacy, fields, path, what) -> tuple:
    """A per-axis setting from its list header (3.3+) or the roll/pitch + yaw pair (3.1, 3.2)."""
    for name in list_names:
        value = headers.get(name)
        if isinstance(value, (list, tuple)):
            fields.append(name)
            return _three(value, name, path)
    if legacy:
        (rp_names, yaw_names) = legacy
        rp = next((n for n in rp_names if n in headers and not isinstance(headers[n], list)),
                  None)
        yaw = next((n for n in yaw_names if n in headers), None)
        if rp and yaw:
            fields += [rp, yaw]
            both = _three([headers[rp], headers[rp], headers[yaw]], f"{rp}/{yaw}", path)
            return both
    expected = " or ".join(list_names + tuple(
        f"{'/'.join(rp)} with {'/'.join(y)}" for rp, y in ([legacy] if legacy else [])))
    raise InputError(f"the header has no {what} (expected {expected}) to derive the setpoint "
                     "from rcCommand", path=path, field=list_names[0])
