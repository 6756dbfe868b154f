"""From a recording and its sidecar to the model's inputs: vehicle, FC, setpoints, measurements."""

from __future__ import annotations

import difflib
import math
from dataclasses import dataclass

import numpy as np

from quadtune.model import (FCConfig, Gains, InputError, ModelOptions, Payload, PhysicalParams,
                            Vehicle, load_vehicle, vehicle_from_dict)

from quadtune.data.columns import (CANONICAL_UNITS, SETPOINT_COLUMNS, THRUST_COLUMNS,
                                   require_columns)
from quadtune.data.sidecar import vehicle_path
from quadtune.data.recording import Recording
from quadtune.data.validate import check_plausible
from quadtune.stand.defaults import LOOP_RATE_TOLERANCE, MAX_DELAY_S

__all__ = ["StandRun", "stand_run", "stand_options", "vehicle_of", "payload_of"]


def vehicle_of(rec: Recording, vehicle: Vehicle | None = None) -> Vehicle:
    """The recording's vehicle: ``vehicle`` if given, else its sidecar's file or inline table.

    The file is found by :func:`quadtune.data.sidecar.vehicle_path` (the one rule).

    Raises
    ------
    InputError
        If there is no vehicle, or the file named is missing or invalid.
    """
    if vehicle is not None:
        return vehicle
    path = vehicle_path(rec.meta, rec.path)
    if path is not None:
        return load_vehicle(path)
    inline = rec.vehicle_inline()
    if inline is not None:
        return vehicle_from_dict(inline, path=rec.sidecar_path)
    raise InputError("needs a vehicle: give one, or [vehicle].file / [vehicle.inline] in the sidecar",
                     path=rec.sidecar_path or rec.path, field="vehicle.file")


def payload_of(rec: Recording) -> Payload | None:
    """The sidecar's ``[payload]``, or None."""
    table = rec.meta.get("payload")
    if not table or not table.get("mass_kg"):
        return None
    try:
        return Payload(float(table["mass_kg"]), tuple(table.get("offset_m", (0.0, 0.0, 0.0))))
    except (InputError, TypeError, ValueError) as exc:
        field = getattr(exc, "field", None) or "payload"
        raise InputError(getattr(exc, "message", str(exc)), path=rec.sidecar_path or rec.path,
                         field=field) from None


@dataclass(frozen=True, kw_only=True)
class StandRun:
    """A recording as the model sees it (SI units, radians).

    Attributes
    ----------
    recording : Recording
        The recording interpreted.
    vehicle : Vehicle
        Nominal vehicle (without payload).
    payload : Payload or None
        The sidecar's ``[payload]``.
    params : PhysicalParams
        Nominal parameters of the vehicle with the payload (and the stand's TEMA factor).
    gains : Gains or None
        The FC's gains in physical units, when the sidecar has them.
    fc : FCConfig
        The FC's configuration: the vehicle's ``[fc]`` with the recording's loop rate and limits.
    options : ModelOptions
        Loop rate of the recording, TEMA thrust filter when the thrust columns are filtered.
    t : numpy.ndarray (N,)
        Sample times from 0 [s].
    setpoints : numpy.ndarray (N, 4)
        Desired roll, pitch, yaw [rad], throttle [N] (nominal hover if not recorded).
    angles : numpy.ndarray (N, 3) or None
        Recorded roll, pitch, yaw [rad].
    thrust : numpy.ndarray (N, 4) or None
        Recorded thrusts [N].
    warnings : tuple of str
        Why the data may mislead a fit though they load (spikes, thrust outside the motor range,
        no motion, a payload the motors cannot hold): one line each, naming file and column. A
        run with warnings must not lead to gains being flashed unseen.
    """

    recording: Recording
    vehicle: Vehicle
    payload: Payload | None
    params: PhysicalParams
    gains: Gains | None
    fc: FCConfig
    options: ModelOptions
    t: np.ndarray
    setpoints: np.ndarray
    angles: np.ndarray | None
    thrust: np.ndarray | None
    warnings: tuple = ()

    @property
    def n(self) -> int:
        """Number of samples."""
        return self.t.size

    def require_gains(self, purpose: str) -> Gains:
        """The gains, or an error naming the sidecar field."""
        if self.gains is None:
            raise InputError(f"{purpose} needs the FC gains in physical units ([fc.gains.roll] ...)",
                             path=self.recording.sidecar_path or self.recording.path,
                             field="fc.gains")
        return self.gains

    def require_columns(self, columns, purpose: str) -> "StandRun":
        """Check that the recording has ``columns``; return ``self`` for chaining.

        Raises
        ------
        InputError
            Naming the missing columns and any close matches among the columns found.
        """
        require_columns(self.recording.columns, columns, purpose=purpose,
                        path=self.recording.path)
        return self


def stand_run(rec: Recording, vehicle: Vehicle | None = None, *, rotational: str = "paper",
              max_delay_s: float = MAX_DELAY_S) -> StandRun:
    """Interpret ``rec`` for the model.

    Parameters
    ----------
    rec : Recording
        Uniformly sampled at the FC loop rate (resample it first otherwise).
    vehicle : Vehicle, optional
        Overrides the sidecar's vehicle.
    rotational : str
        Form of the rotational dynamics.
    max_delay_s : float
        Length of the model's delay buffer [s].

    Returns
    -------
    StandRun

    Raises
    ------
    InputError
        No vehicle, invalid gains or ``[fc]`` settings, a sidecar layout other than the
        vehicle's, a sample period other than the FC loop period, an incomplete or misspelt
        group of columns (setpoints, angles, thrusts), or implausible values
        (:func:`quadtune.data.validate.check_plausible`).
    """
    vehicle = vehicle_of(rec, vehicle)
    payload = payload_of(rec)
    where = rec.sidecar_path or rec.path
    layout = rec.layout
    if layout is not None and layout != vehicle.layout.name:
        raise InputError(f"motor layout {layout!r} differs from the vehicle's "
                         f"{vehicle.layout.name!r} ({vehicle.path or 'inline vehicle'}): the "
                         "motor numbering of the thrust and command columns would be wrong",
                         path=where, field="vehicle.layout")
    fc = _fc_config(vehicle, rec.meta.get("fc", {}), where)
    dt = rec.dt
    if abs(dt * fc.loop_rate_hz - 1) > LOOP_RATE_TOLERANCE:
        raise InputError(f"sample period {dt:.6g} s does not match the FC loop rate "
                         f"{fc.loop_rate_hz:g} Hz; resample the recording to the loop rate",
                         path=where, field="fc.loop_rate_hz")
    stand = rec.meta.get("stand", {})
    filtered = "tema_alpha" in stand and stand.get("thrust_columns", "TEMA-filtered") == "TEMA-filtered"
    options = stand_options(fc, rotational, thrust_filter="tema" if filtered else "none",
                            max_delay_s=max_delay_s)
    params = vehicle.physical_params(payload)
    if filtered:
        params = params.replace(tema_alpha=float(stand["tema_alpha"]))
    gains = None
    if "gains" in rec.meta.get("fc", {}):
        gains = _checked_gains(rec.meta["fc"]["gains"], fc, where)
    elif "gains" in vehicle.fc:
        gains = _checked_gains(vehicle.fc["gains"], fc, vehicle.path)
    data = rec.data
    for group in (SETPOINT_COLUMNS, ("roll", "pitch", "yaw"), THRUST_COLUMNS):
        _check_group(rec, group)
    warnings = check_plausible(rec, thrust_range=(fc.thrust_min, fc.thrust_max))
    if payload is not None:
        lift = vehicle.lift_check(payload)
        if not lift.ok:
            warnings += (f"{where}: [payload]: {lift.message}",)
    n = len(data)
    sp = np.zeros((n, 4))
    for i, axis in enumerate(("roll", "pitch", "yaw")):
        if f"{axis}_sp" in data:
            sp[:, i] = np.radians(data[f"{axis}_sp"].to_numpy(float))
    sp[:, 3] = data["throttle"].to_numpy(float) if "throttle" in data else vehicle.mass * params.g
    angles = None
    if all(a in data for a in ("roll", "pitch", "yaw")):
        angles = np.radians(np.column_stack([data[a].to_numpy(float) for a in ("roll", "pitch", "yaw")]))
    thrust = None
    if all(f"thrust_{i}" in data for i in range(1, 5)):
        thrust = np.column_stack([data[f"thrust_{i}"].to_numpy(float) for i in range(1, 5)])
    return StandRun(recording=rec, vehicle=vehicle, payload=payload, params=params, gains=gains,
                    fc=fc, options=options, t=rec.t - rec.t[0], setpoints=sp, angles=angles,
                    thrust=thrust, warnings=warnings)


def stand_options(fc: FCConfig, rotational: str = "paper", *, thrust_filter: str = "tema",
                  max_delay_s: float = MAX_DELAY_S) -> ModelOptions:
    """The model structure of a stand recording: the FC's loop rate, a delay buffer of
    ``max_delay_s`` [s], the stand's thrust filter, no translation (the stand holds the
    vehicle)."""
    return ModelOptions(rotational=rotational, loop_rate_hz=fc.loop_rate_hz,
                        delay_steps=int(math.ceil(max_delay_s * fc.loop_rate_hz)),
                        thrust_filter=thrust_filter, translation=False)


def _fc_config(vehicle: Vehicle, sidecar_fc, where) -> FCConfig:
    """The FC settings: the vehicle's ``[fc]`` with the sidecar's loop rate and limits; an error
    names the file the bad value came from."""
    keys = ("loop_rate_hz", "rate_max_deg_s", "i_limit_nm")
    own = {k: v for k, v in sidecar_fc.items() if k in keys}
    try:
        return FCConfig.from_vehicle(vehicle, {**vehicle.fc, **own})
    except InputError as exc:
        key = (exc.field or "").removeprefix("fc.").split("[")[0]
        raise InputError(exc.message, path=where if key in own else vehicle.path,
                         field=exc.field) from None


def _checked_gains(table, fc: FCConfig, path) -> Gains:
    """The ``[fc.gains]`` of ``path``, each D-term cutoff below the loop's Nyquist frequency
    (above it the discrete filter is no low-pass: a typing or unit error)."""
    gains = Gains.from_dict(table, path=path, prefix="fc.gains")
    nyquist = fc.loop_rate_hz / 2
    for axis in ("roll", "pitch", "yaw"):
        cutoff = getattr(gains, axis).d_cutoff_hz
        if cutoff > nyquist:
            raise InputError(f"expected a D-term cutoff below the Nyquist frequency {nyquist:g} Hz "
                             f"of the {fc.loop_rate_hz:g} Hz loop, found {cutoff:g} Hz",
                             path=path, field=f"fc.gains.{axis}.d_cutoff_hz")
    return gains


def _check_group(rec: Recording, group) -> None:
    """Columns that only make sense together: all or none, and none misspelt."""
    present = [c for c in group if rec.has(c)]
    if present:
        require_columns(rec.columns, group, purpose=f"the group {', '.join(group)}",
                        path=rec.path)
        return
    unknown = [c for c in rec.columns if c not in CANONICAL_UNITS]
    if any(difflib.get_close_matches(c, unknown, n=1, cutoff=0.75) for c in group):
        require_columns(rec.columns, group, purpose=f"the group {', '.join(group)}",
                        path=rec.path)
