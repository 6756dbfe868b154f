"""What a firmware's flight log means for tuning from it: the interface each adapter fills.

A firmware adapter (:class:`quadtune.firmware.base.FirmwareAdapter`) that can be tuned from its
own logs carries a :class:`LogConventions` as ``adapter.log``: which ``[fc.native]`` keys hold
the gains that flew and in which units, what the controller's logged output is, its D filter,
its output limit and how tuned gains become parameter values. The flight-log room
(:mod:`quadtune.flightlog`) is the same for every firmware and asks these questions only.

The tuner works in *controller units* ("PID-sum units"): the controller output of which 1/1000
is the mixer input (Betaflight's PID sum; PX4's torque setpoint scaled to the same motor motion,
see :mod:`quadtune.firmware.px4`).
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass, replace

from quadtune.model import InputError
from quadtune.model.geometry import get_layout

__all__ = ["FlownGains", "LogConventions", "TERMS", "with_fc_params"]

TERMS = ("p", "i", "d")
"""The tuned terms of a rate loop, as the tuner names them."""
_MOTOR_COLUMN = re.compile(r"cmd_\d+")


@dataclass(frozen=True, kw_only=True)
class FlownGains:
    """Rate gains of one axis in controller units, as a log says they flew.

    Attributes
    ----------
    kp : float
        Per rate error [controller units per deg/s].
    ki : float
        Per integrated rate error [controller units per deg].
    kd : float
        Per rate derivative, on the measurement [controller units per deg/s^2].
    kf : float
        Per setpoint derivative [controller units per deg/s^2] (0 where the firmware's
        feed-forward is not a setpoint derivative).
    d_filter : tuple of (str, float)
        The D low-pass stages ``(kind, cutoff_hz)``.
    """

    kp: float
    ki: float
    kd: float
    kf: float = 0.0
    d_filter: tuple = ()


class LogConventions:
    """What tuning from a log needs to know about its firmware (one subclass per firmware).

    Attributes
    ----------
    family : str
        ``[fc].firmware`` of the log (the adapter's family).
    name : str
        The firmware's name as pilots write it (for messages).
    default_firmware : str
        ``"family@version"`` of the written file when neither the caller nor the log says.
    gain_key : str
        The ``[fc.native]`` key that must be there (the roll P that flew).
    layout : str
        The motor layout of the firmware's logs (``[vehicle].layout`` when the log lacks it).
    output_name : str
        What the controller units are, in words (for the report).
    tuner_unit : dict
        Firmware value per tuner unit of ``"p"``, ``"i"``, ``"d"``.
    """

    family = ""
    name = ""
    default_firmware = ""
    gain_key = ""
    layout = ""
    output_name = ""
    tuner_unit = {"p": 1.0, "i": 1.0, "d": 1.0}

    def default_for(self, fc: dict) -> str:
        """The file's ``"family@version"`` when none is asked for, given the log's ``[fc]``."""
        return self.default_firmware

    def check(self, rec, path) -> None:
        """Refuse a log whose header cannot be the reference of a tune: header values that
        are not numbers, no gains, flown gains outside the firmware version's ranges
        (:meth:`flown_ranges`), or more motors than the layout has.

        Parameters
        ----------
        rec : Recording
        path : path-like
            For the message.

        Raises
        ------
        InputError
            Naming the file, the field, the value and what is allowed.
        """
        fc = rec.meta.get("fc", {})
        native = fc.get("native", {})
        problems = fc.get("header_problems") or []
        if problems:
            raise InputError(f"the {self.name} log's header does not say which gains flew: "
                             + "; ".join(problems[:3]), path=path, field="fc.native")
        if self.gain_key not in native:
            raise InputError(f"tuning from a {self.family} log needs its gains in the header "
                             f"(fc.native {self.gain_key} ...)", path=path, field="fc.native")
        for key, (lo, hi, what) in self.flown_ranges(fc).items():
            if key not in native:
                continue
            value = native[key]
            number = isinstance(value, (int, float)) and not isinstance(value, bool)
            if not (number and math.isfinite(value) and lo <= value <= hi):
                allowed = what if math.isinf(lo) else f"{what} [{lo:g}, {hi:g}]"
                raise InputError(f"the log says {key} = {value!r} flew, outside {allowed}: a "
                                 f"header no {self.name} flies, not a reference to tune from",
                                 path=path, field=f"fc.native.{key}")
        self._check_motors(rec, fc, path)

    def _check_motors(self, rec, fc, path) -> None:
        """The log commands as many motors as its layout has (``fc.motor_count``, the
        ``cmd_*`` columns)."""
        layout = get_layout(rec.layout or self.layout)
        count = max([int(fc.get("motor_count") or 0)]
                    + [int(c[4:]) for c in rec.columns if _MOTOR_COLUMN.fullmatch(c)])
        if count and count != layout.n_motors:
            raise InputError(f"the log commands {count} motors; tuning from a {self.name} log "
                             f"knows the {layout.n_motors}-motor layout '{layout.name}' only, "
                             f"and a {count}-motor craft tuned as it would get gains for "
                             "another craft", path=path, field="fc.motor_count")

    def flown_ranges(self, fc: dict) -> dict:
        """``{fc.native key: (lowest, highest, what the range is)}`` of the flown gains the
        log's firmware version can hold (the adapter's ranges)."""
        return {}

    def flown(self, native: dict, axis: str) -> FlownGains:
        """The gains that flew on ``axis`` in controller units with their D filter."""
        raise NotImplementedError

    def flown_native(self, native: dict, axis: str) -> dict:
        """The flown gains of ``axis`` as the firmware names them (for the report)."""
        raise NotImplementedError

    def scales(self, native: dict, axis: str) -> dict:
        """Controller units per tuner unit of ``"p"``, ``"i"``, ``"d"`` on ``axis``."""
        raise NotImplementedError

    def output(self, rec, axis: str):
        """The logged controller output of ``axis`` [controller units], or None."""
        raise NotImplementedError

    def dterm(self, rec, axis: str):
        """The logged D term of ``axis`` [controller units], or None."""
        return self.terms(rec, axis).get("d")

    def terms(self, rec, axis: str) -> dict:
        """The logged controller terms of ``axis``: ``"p"``, ``"i"``, ``"d"``, ``"f"`` ->
        samples [controller units], those the log holds (empty when it logs none)."""
        return {}

    def d_filter(self, native: dict) -> tuple:
        """The flown D low-pass stages ``(kind, cutoff_hz)``."""
        raise NotImplementedError

    def proposed_filter(self, native: dict) -> tuple:
        """The D low-pass stages of the proposal (the flown first stage as a PT1)."""
        flown = self.d_filter(native)
        return (("pt1", flown[0][1] if flown else 100.0),)

    def gyro_lowpass(self, native: dict) -> tuple | None:
        """The flown gyro low-pass the proposal may move, ``(kind, cutoff_hz, written kind,
        highest cutoff the firmware takes)``; None when the log's firmware has none on."""
        return None

    def with_gyro_lowpass(self, vehicle, cutoff_hz: float):
        """``vehicle`` with its ``[fc.params]`` setting the gyro low-pass of
        :meth:`gyro_lowpass` to ``cutoff_hz`` (static), for the file."""
        return vehicle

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

    def as_flown(self, native: dict, gains: dict, firmware: str):
        """Settings of the file that keep what the log flew beside the tuned gains (``gains``:
        per axis in the firmware's units), for its ``[fc.params]``: ``(settings, problem)``,
        ``problem`` (or None) saying what the file's version cannot keep. None here."""
        return {}, None

    def vehicle_for_file(self, vehicle, native: dict, norm):
        """The vehicle handed to :func:`~quadtune.firmware.propose.propose`: its FC settings
        replaced by the log's where the file would otherwise take them from the vehicle (the
        flown gyro filters, :meth:`with_flown_filters`)."""
        return self.with_flown_filters(vehicle, native)

    def with_flown_filters(self, vehicle, native: dict):
        """``vehicle`` with the log's gyro filter settings (the adapter's
        ``filter_parameters`` found in ``native``) in its ``[fc.params]``: the file then pins
        the filters that flew, not the firmware's defaults."""
        names = getattr(getattr(self, "adapter", None), "filter_parameters", ())
        flown = {k: float(native[k]) for k in names if k in native}
        if not flown:
            return vehicle
        return with_fc_params(vehicle, flown)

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

    def slow_log_hint(self) -> str | None:
        """What a pilot does about a log too slow for the rate fit, or None."""
        return None


def with_fc_params(vehicle, params: dict):
    """``vehicle`` with ``params`` added to its ``[fc.params]``."""
    return replace(vehicle, fc={**vehicle.fc, "params": {**vehicle.fc.get("params", {}), **params}})
