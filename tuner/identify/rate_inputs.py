"""The rate fit's inputs from a flight log: the roll, pitch and yaw commands and the flying part.

The axis commands come from the logged motor commands through the geometry of the recording's
layout (:mod:`quadtune.model.geometry`); see :mod:`quadtune.identify.rate_loop` for the sign
conventions.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from quadtune.model.errors import InputError
from quadtune.model.geometry import allocation_matrix, get_layout, rotor_positions

from quadtune.data.recording import Recording
from quadtune.identify import defaults as D
from quadtune.identify import rate_defaults as RD

__all__ = ["AXES", "GYRO_COLUMNS", "source_of", "layout_of", "require_columns", "axis_commands",
           "yaw_spin_sign", "flying_spans", "StickSnaps", "stick_snaps"]

AXES = ("roll", "pitch", "yaw")
"""Body axes, in the order of the allocation matrix rows 1..3."""
GYRO_COLUMNS = {"roll": "p", "pitch": "q", "yaw": "r"}
"""Gyro column [deg/s] of each axis."""

def source_of(rec: Recording) -> str | None:
    """The file a recording came from, for error messages (its path, else the importer's note)."""
    if rec.path is not None:
        return str(rec.path)
    origin = rec.meta.get("recording", {}).get("origin")
    return str(origin) if origin else None


def layout_of(rec: Recording, layout):
    name = layout if layout is not None else rec.layout
    if name is None:
        raise InputError("the rate fit needs the motor numbering: no [vehicle].layout in the "
                         "sidecar and no layout= argument", path=source_of(rec),
                         field="vehicle.layout")
    try:
        return get_layout(name)
    except InputError as exc:
        raise InputError(exc.message, path=source_of(rec), field="vehicle.layout") from None


def require_columns(rec: Recording, columns: Sequence[str], purpose: str) -> None:
    missing = [c for c in columns if c not in rec.data.columns]
    if missing:
        raise InputError(f"{purpose} needs column(s) {', '.join(missing)}; columns found: "
                         f"{', '.join(map(str, rec.data.columns))}", path=source_of(rec),
                         field=",".join(missing))


def axis_commands(rec: Recording, *, layout: str | None = None) -> dict[str, np.ndarray]:
    """Roll, pitch and yaw commands [1] from the motor commands through the layout's geometry.

    ``u_axis = sum_i a_i cmd_i / sum_i |a_i|`` with ``a`` the axis row of the allocation matrix
    of unit-distance rotors and ``C_M = 1`` (see the module docstring); the yaw command is
    negated when the logged yaw PID sum shows the props spinning opposite to the layout
    (:func:`yaw_spin_sign`).

    Parameters
    ----------
    rec : Recording
        With ``cmd_1 .. cmd_n`` [0..1] in the layout's motor numbering.
    layout : str, optional
        Layout name (:data:`model.geometry.LAYOUTS`); default the sidecar's ``[vehicle].layout``.

    Returns
    -------
    dict of str -> numpy.ndarray
        ``{"roll": u_roll, "pitch": u_pitch, "yaw": u_yaw}``, one value per sample.

    Raises
    ------
    InputError
        No layout, or a motor command column missing.
    """
    lay = layout_of(rec, layout)
    columns = [f"cmd_{i}" for i in range(1, lay.n_motors + 1)]
    require_columns(rec, columns, f"the axis commands of layout '{lay.name}'")
    cmd = rec.data[columns].to_numpy(dtype=float)
    alloc = allocation_matrix(rotor_positions(lay, 1.0), lay.spins, 1.0)
    out = {}
    for row, axis in enumerate(AXES, start=1):
        a = alloc[row]
        out[axis] = cmd @ (a / np.abs(a).sum())
    out["yaw"] = yaw_spin_sign(rec, out["yaw"]) * out["yaw"]
    return out


def yaw_spin_sign(rec: Recording, u_yaw: np.ndarray) -> float:
    """``-1`` when the rotors spin opposite to the layout's directions, judged from the FC's own
    yaw PID sum, else ``+1``.

    A flying FC's yaw PID sum (``term_{p,i,f}_yaw``, error-signed: its P term follows
    ``r_sp - r``) accelerates the yaw rate positive, or the loop would diverge. Its mixer turns
    that sum into the motor commands, with the sign set by Betaflight's ``yaw_motors_reversed``
    (``src/main/flight/mixer.c``, ``mixTable``: ``scaledAxisPidYaw`` changes sign unless
    ``yaw_motors_reversed``; betaflight/betaflight 4.2), which the 4.2 blackbox header does not
    record. So when the layout's yaw command ``u_yaw`` correlates with the PID sum by less than
    ``-YAW_SIGN_MIN_CORRELATION`` the props turn the other way (props out, or the motor
    directions reversed): the command is negated so that the fitted ``b`` is the physical,
    positive angular acceleration per unit command. A PX4 log's rate-controller output, the
    yaw torque setpoint (``torque_yaw``, ``vehicle_torque_setpoint``), serves the same way.
    Without either, or with a weak correlation, the layout is trusted (``+1``).

    Parameters
    ----------
    rec : Recording
        With the yaw PID terms when logged.
    u_yaw : numpy.ndarray
        The layout's yaw command [1], one value per sample.

    Returns
    -------
    float
    """
    terms = [c for c in ("term_p_yaw", "term_i_yaw", "term_d_yaw", "term_f_yaw")
             if c in rec.data.columns]
    if "term_p_yaw" in terms:
        pid = rec.data[terms].to_numpy(dtype=float).sum(axis=1)
    elif "torque_yaw" in rec.data.columns:   # PX4: the rate controller's torque setpoint
        pid = rec.data["torque_yaw"].to_numpy(dtype=float)
    else:
        return 1.0
    ok = np.isfinite(pid) & np.isfinite(u_yaw)
    if np.count_nonzero(ok) < 3 or np.std(pid[ok]) == 0 or np.std(u_yaw[ok]) == 0:
        return 1.0
    corr = float(np.corrcoef(pid[ok], u_yaw[ok])[0, 1])
    return -1.0 if corr < -RD.YAW_SIGN_MIN_CORRELATION else 1.0


def flying_spans(rec: Recording, *, min_command: float = D.RATE_MIN_COMMAND,
                 join_s: float = D.RATE_JOIN_S,
                 edge_s: float = D.RATE_EDGE_S, layout: str | None = None) -> list[tuple[int, int]]:
    """Index ranges ``[i0, i1)`` of the flying part of a recording.

    A sample is *active* when the mean motor command exceeds ``min_command``; active runs closer
    than ``join_s`` are joined (throttle cuts in flips and dives keep flying); spans break at time
    gaps (a step longer than 1.5 median periods); ``edge_s`` is trimmed from both ends of every
    span (take-off and landing touch the ground, a crash ends a log). Samples inside the
    sidecar's ``gaps`` (listed by :meth:`~quadtune.data.recording.Recording.resample`) are not active.

    Parameters
    ----------
    rec : Recording
        With ``cmd_1 .. cmd_n`` [0..1].
    min_command : float
        Mean motor command [0..1] above which the motors count as active.
    join_s : float
        Inactive stretches shorter than this [s] inside a flight are kept.
    edge_s : float
        Trimmed from each end of a span [s].
    layout : str, optional
        Layout name; default the sidecar's.

    Returns
    -------
    list of (int, int)
        Possibly empty, in time order.
    """
    lay = layout_of(rec, layout)
    columns = [f"cmd_{i}" for i in range(1, lay.n_motors + 1)]
    require_columns(rec, columns, "finding the flying part")
    cmd = rec.data[columns].to_numpy(dtype=float)
    t = rec.t
    if t.size < 2:
        return []
    dt = float(np.median(np.diff(t)))
    with np.errstate(invalid="ignore"):
        active = np.nan_to_num(cmd.mean(axis=1), nan=-1.0) > min_command
    for t_before, t_after in rec.meta.get("gaps", []):          # interpolated by a resample
        active[(t > t_before) & (t < t_after)] = False
    breaks = np.flatnonzero(np.diff(t) > D.RATE_GAP * dt) + 1       # first sample after a gap
    pieces = np.split(np.arange(t.size), breaks)
    spans: list[tuple[int, int]] = []
    for piece in pieces:
        runs = _runs(active[piece])
        merged: list[list[int]] = []
        for i0, i1 in runs:
            if merged and (t[piece[i0]] - t[piece[merged[-1][1] - 1]]) < join_s:
                merged[-1][1] = i1
            else:
                merged.append([i0, i1])
        for i0, i1 in merged:
            start = piece[0] + i0
            stop = piece[0] + i1
            trim = int(round(edge_s / dt))
            start, stop = start + trim, stop - trim
            if stop - start >= 2:
                spans.append((int(start), int(stop)))
    return spans


def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """Runs of True as [i0, i1) pairs."""
    edges = np.diff(np.r_[0, mask.astype(np.int8), 0])
    return list(zip(np.flatnonzero(edges == 1).tolist(), np.flatnonzero(edges == -1).tolist()))



@dataclass(frozen=True, kw_only=True)
class StickSnaps:
    """The stick snaps of one axis' rate setpoint, as the rate loop sees them.

    A snap leaves centre stick (``|setpoint| < SNAP_FROM_DEG_S``), reaches beyond
    ``threshold_deg_s`` within ``SNAP_RISE_S`` and holds there for ``SNAP_HOLD_S``.

    Attributes
    ----------
    positive, negative : int
        Snaps in each direction (roll right / left, pitch up / down, yaw right / left).
    samples_beyond : int
        Samples with ``|setpoint|`` beyond the threshold.
    threshold_deg_s : float
        [deg/s]
    """

    positive: int
    negative: int
    samples_beyond: int
    threshold_deg_s: float

    def enough(self, wanted: int = RD.SNAPS_WANTED) -> bool:
        """At least ``wanted`` snaps in each direction."""
        return min(self.positive, self.negative) >= wanted

    def to_dict(self) -> dict:
        """JSON-ready."""
        return {"positive": self.positive, "negative": self.negative,
                "samples_beyond": self.samples_beyond, "threshold_deg_s": self.threshold_deg_s}


def stick_snaps(setpoint, rate_hz: float, *,
                threshold_deg_s: float = RD.SNAP_RANGE_DEG_S[0]) -> StickSnaps:
    """Count the stick snaps of a rate setpoint (:class:`StickSnaps`).

    Parameters
    ----------
    setpoint : array_like
        Rate setpoint [deg/s] of the flying samples, uniformly sampled.
    rate_hz : float
        Its rate [Hz].
    threshold_deg_s : float
        The rate a snap must reach [deg/s].
    """
    sp = np.nan_to_num(np.asarray(setpoint, float))
    rise = max(1, int(round(RD.SNAP_RISE_S * rate_hz)))
    hold = max(1, int(round(RD.SNAP_HOLD_S * rate_hz)))
    counts = []
    for sign in (1.0, -1.0):
        x = sign * sp
        beyond = x > threshold_deg_s
        starts = np.flatnonzero(beyond[1:] & ~beyond[:-1]) + 1
        n = 0
        for i in starts:
            came_from_centre = np.any(np.abs(sp[max(0, i - rise):i]) < RD.SNAP_FROM_DEG_S)
            held = i + hold <= x.size and bool(np.all(beyond[i:i + hold]))
            n += bool(came_from_centre and held)
        counts.append(n)
    return StickSnaps(positive=counts[0], negative=counts[1],
                      samples_beyond=int(np.count_nonzero(np.abs(sp) > threshold_deg_s)),
                      threshold_deg_s=float(threshold_deg_s))
