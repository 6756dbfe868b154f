"""Betaflight / Cleanflight blackbox logs (``.bbl``, ``.bfl``) -> recordings (via orangebox).

Every log session in a file becomes its own :class:`~quadtune.data.recording.Recording`; sessions that
do not decode are reported in :attr:`BlackboxImport.skipped`, not raised.

Fields used and conversions:

===========================  =============================  ===================================
columns                      blackbox field                 conversion
===========================  =============================  ===================================
``t``                        ``time``                       us -> s from the first kept frame
``p q r``                    ``gyroADC[0..2]``              deg/s; pitch and yaw sign flipped
``p_sp q_sp r_sp``           ``setpoint[0..2]``, or         deg/s; pitch and yaw sign flipped
                             ``rcCommand[0..2]`` + header   (derived as the firmware does, see
                             rate settings                  :mod:`.betaflight_rates`)
``cmd_1 .. cmd_4``           ``motor[0..3]``                ``(m - low) / (high - low)`` with
                                                            the header ``motorOutput``, clipped
                                                            to 0..1
``rc_throttle``              ``setpoint[3]`` (mixer         0..1000 -> 0..1; ``rcCommand[3]``
                             throttle), else                1000..2000 -> 0..1
                             ``rcCommand[3]``
``term_{p,i,d,f}_<axis>``    ``axisP/I/D/F[0..2]``          Betaflight PID-sum units, FRD signs
===========================  =============================  ===================================

Betaflight's body axes are x forward, y left, z up: a positive pitch rate is nose down and a
positive yaw rate is nose left. The recording uses the FRD body frame of the model (x forward,
y right, z down), so pitch and yaw rates, setpoints and PID terms change sign. Motor ``motor[k]``
is motor ``k + 1`` of the ``betaflight_quad_x`` layout (1 rear-right, 2 front-right, 3 rear-left,
4 front-left).

Logs without ``setpoint[0..2]`` (Betaflight 3.x) get the setpoint from ``rcCommand[0..2]`` and the
header's rate settings; ``[recording] setpoint_source`` says ``"logged"`` or ``"derived"`` and
``setpoint_derivation`` how (curve, values, assumptions). A session with neither is skipped with
the missing fields named.

Decoder artefacts (frames with negative motor values or desynchronised time, as orangebox
produces around frame errors) are dropped: each session keeps its longest run of frames with a
regular time step, minus frames with negative motor values; the counts go into the sidecar.
Values of the fields the firmware logs unsigned against a predictor (``rcCommand[3]`` against
``minthrottle``, ``motor[*]`` against the lowest motor output) that orangebox decodes as
``2**32 + value`` (the firmware's 32-bit wrap of a value below the predictor, summed in Python's
unbounded integers) are read back as the value (count: ``values_unsigned_wrap``).
"""

from __future__ import annotations

import contextlib
import logging
import os
import re
from collections.abc import Iterator
from dataclasses import dataclass
from operator import itemgetter
from pathlib import Path

import numpy as np
import pandas as pd

from quadtune.model.errors import InputError

from quadtune.data.defaults import BLACKBOX_MIN_FRAMES, GAP_FACTOR, MAX_LOG_FRAMES
from quadtune.data.inputs import size_text
from quadtune.data.importers.betaflight_header import (craft_text, header_problems, identity,
                                                       native_and_problems, native_gains)
from quadtune.data.importers.betaflight_rates import rate_settings, setpoint_from_rc
from quadtune.data.importers.registry import Importer, register, require_magic
from quadtune.data.table import Recording
from quadtune.data.validate import validate_recording

__all__ = ["BLACKBOX_MAGIC", "IMPORTER", "BlackboxImport", "SkippedSession", "header_problems",
           "import_blackbox", "native_gains", "read_blackbox"]

BLACKBOX_MAGIC = b"H Product:Blackbox flight data recorder"
"""First bytes of every blackbox log session."""

_log = logging.getLogger(__name__)
_AXES = ("roll", "pitch", "yaw")
_FRD_SIGN = (1.0, -1.0, -1.0)       # Betaflight (x fwd, y left, z up) -> FRD per axis
_NEEDED = ["time", "gyroADC[0]", "gyroADC[1]", "gyroADC[2]", "motor[0]", "motor[1]", "motor[2]",
           "motor[3]"]
_SETPOINT = ["setpoint[0]", "setpoint[1]", "setpoint[2]"]
_RC_COMMAND = ["rcCommand[0]", "rcCommand[1]", "rcCommand[2]"]
_TERMS = {"p": "axisP", "i": "axisI", "d": "axisD", "f": "axisF"}
_UNSIGNED_PREDICTED = ("rcCommand[3]",) + tuple(f"motor[{k}]" for k in range(8))
"""Fields held as ``int16`` and logged UNSIGNED against a predictor (``blackbox.c``
``blackboxMainFields``: ``rcCommand[3]`` I-frame ``PREDICT(MINTHROTTLE)`` with
``blackboxWriteUnsignedVB(rcCommand[THROTTLE] - minthrottle)`` in the 3.x line, ``motor[0]``
``PREDICT(MINMOTOR)``, the other motors predicted from it; P frames add signed deltas to the
previous value). Below its predictor a value is written as its unsigned 32-bit wrap, which
orangebox decodes as ``2**32 + value`` (reported on Betaflight 3.1.5 logs at low stick, 1.6-14 %
of the frames; none of the shipped 4.2 logs holds one)."""
_MOTOR_FIELD = re.compile(r"motor\[\d+\]")
_FRAME_BLOCK = 65536   # frames decoded into one float block: 65536 x ~25 fields is 13 MB

@dataclass(frozen=True, kw_only=True)
class SkippedSession:
    """A log session that was not imported.

    Attributes
    ----------
    index : int
        1-based session number within the file.
    reason : str
        Why it was skipped.
    craft : str or None
        The craft, board and firmware its header names (None: the header did not decode).
    """

    index: int
    reason: str
    craft: str | None = None


@dataclass(frozen=True, kw_only=True)
class BlackboxImport:
    """Result of :func:`read_blackbox`: the decoded sessions and the skipped ones.

    Iterating over it, ``len()`` and indexing act on :attr:`recordings`.

    Attributes
    ----------
    path : pathlib.Path
        The log file.
    session_count : int
        Sessions found in the file.
    recordings : tuple of Recording
        One per decoded session, in file order (``meta["recording"]["session"]`` is its number).
    skipped : tuple of SkippedSession
        The sessions that did not decode, with the reason.
    """

    path: Path
    session_count: int
    recordings: tuple[Recording, ...]
    skipped: tuple[SkippedSession, ...]

    def __iter__(self) -> Iterator[Recording]:
        return iter(self.recordings)

    def __len__(self) -> int:
        return len(self.recordings)

    def __getitem__(self, index: int) -> Recording:
        return self.recordings[index]

    def flight_session(self) -> Recording:
        """The session a tune from this file uses: the longest decoded one, when every decoded
        session is of one craft; ``meta["recording"]["session_choice"]`` says which and why.

        Raises
        ------
        InputError
            No session decodes (the reasons listed), or the sessions name different craft,
            boards or firmware (logs of several craft concatenated into one file).
        """
        if not self.recordings:
            why = "; ".join(f"session {s.index}: {s.reason}" for s in self.skipped[:3])
            raise InputError(f"no decodable flight session ({self.session_count} found"
                             + (f"; {why}" if why else "") + ")", path=self.path)
        crafts = {}                   # also of the sessions whose frames do not decode
        for rec in self.recordings:
            crafts.setdefault(craft_text(rec.meta["fc"]), []).append(rec.meta["recording"]["session"])
        for skip in self.skipped:
            if skip.craft is not None:
                crafts.setdefault(skip.craft, []).append(skip.index)
        if len(crafts) > 1:
            seen = "; ".join(f"session(s) {', '.join(map(str, sorted(idx)))}: {craft}"
                             for craft, idx in crafts.items())
            raise InputError(f"the file holds logs of {len(crafts)} different craft ({seen}): "
                             "logs of several craft concatenated, and gains of one craft are "
                             "no reference for another's; split them with 'quadtune import' "
                             "(one recording per session) and tune each", path=self.path,
                             field="Craft name")
        best = max(self.recordings, key=lambda r: len(r.data))
        info = best.meta["recording"]
        others = [r for r in self.recordings if r is not best]
        why = "the only decoded session" if not others else (
            f"the longest of {len(self.recordings)} decoded sessions ({best.duration:.1f} s; "
            "the others " + ", ".join(f"{r.duration:.1f}" for r in others[:8])
            + (" ..." if len(others) > 8 else "") + " s)")
        info["session_choice"] = f"session {info['session']} of {self.session_count}: {why}"
        return best

    def report(self) -> str:
        """One line per session: decoded (duration, rows) or skipped (reason)."""
        lines = [f"{self.path.name}: {self.session_count} session(s), {len(self.recordings)} "
                 f"decoded, {len(self.skipped)} skipped"]
        for rec in self.recordings:
            info = rec.meta["recording"]
            lines.append(f"  session {info['session']}: {rec.duration:.2f} s, "
                         f"{len(rec.data)} frames")
        for skip in self.skipped:
            lines.append(f"  session {skip.index}: skipped ({skip.reason})")
        return "\n".join(lines)


def read_blackbox(path: str | os.PathLike, *,
                  min_frames: int = BLACKBOX_MIN_FRAMES) -> BlackboxImport:
    """Decode every session of a Betaflight blackbox log.

    Parameters
    ----------
    path : path-like
        A ``.bbl`` / ``.bfl`` file (one or more sessions).
    min_frames : int
        Sessions with fewer usable frames are skipped.

    Returns
    -------
    BlackboxImport
        The recordings (columns as in the module docstring; ``meta`` with ``[recording]``,
        ``[vehicle] layout = "betaflight_quad_x"``, ``[fc]`` with the loop rate and
        ``[fc.native]`` gains from the header) and the skipped sessions.

    Raises
    ------
    InputError
        If orangebox is not installed, the file is missing, or it is not a blackbox log. Damaged
        sessions are not errors: they are listed in ``skipped``.
    """
    path = Path(path)
    parser_class = _orangebox_parser()
    require_magic(path, BLACKBOX_MAGIC, "blackbox log")
    recordings, skipped = [], []
    with _quiet_orangebox():
        try:
            parser = parser_class.load(str(path))
        except Exception as exc:                          # orangebox raises many types
            raise InputError(f"orangebox cannot read the log ({type(exc).__name__}: {exc})",
                             path=path) from None
        count = parser.reader.log_count
        for index in range(1, count + 1):
            try:
                rec = _read_session(parser, index, path, count, min_frames)
            except _SessionSkipped as skip:
                skipped.append(SkippedSession(index=index, reason=str(skip), craft=skip.craft))
                continue
            recordings.append(rec)
    for rec in recordings:
        rec.meta["recording"]["skipped_sessions"] = [s.index for s in skipped]
    return BlackboxImport(path=path, session_count=count, recordings=tuple(recordings),
                          skipped=tuple(skipped))


def import_blackbox(path: Path, out_dir: Path, *, overwrite: bool = False) -> list[Path]:
    """Convert every decoded session into ``out_dir/<stem>_s<NN>.csv`` + ``.toml``.

    Skipped sessions are logged as one warning (grouped by reason) and listed in every
    sidecar's ``recording.skipped_sessions``. This is the registry's ``convert``.

    Returns
    -------
    list of pathlib.Path
        The CSV files written, in session order.

    Raises
    ------
    InputError
        If no session decodes, or as :func:`read_blackbox` and
        :meth:`~quadtune.data.table.Recording.save`.
    """
    result = read_blackbox(path)
    if result.skipped:
        by_reason: dict[str, list[int]] = {}
        for skip in result.skipped:
            by_reason.setdefault(skip.reason, []).append(skip.index)
        _log.warning("%s: %d of %d session(s) skipped: %s", path.name, len(result.skipped),
                     result.session_count, "; ".join(
                         f"session(s) {', '.join(map(str, idx))}: {reason}"
                         for reason, idx in by_reason.items()))
    if not result.recordings:
        raise InputError(f"no session decodes ({result.session_count} found; "
                         f"{'; '.join(f'{s.index}: {s.reason}' for s in result.skipped)})",
                         path=path)
    width = max(2, len(str(result.session_count)))
    return [rec.save(out_dir / f"{path.stem}_s{rec.meta['recording']['session']:0{width}d}.csv",
                     overwrite=overwrite) for rec in result.recordings]


# --------------------------------------------------------------------------------------------

class _SessionSkipped(Exception):
    """Internal: the session cannot be imported; the message says why (``craft``: what its
    header names, when it decoded)."""

    craft = None


def _orangebox_parser():
    try:
        from orangebox import Parser
    except ImportError:
        raise InputError("reading Betaflight blackbox logs needs the orangebox package; see "
                         "datasets/README.md for the install command") from None
    return Parser


@contextlib.contextmanager
def _quiet_orangebox():
    """orangebox logs every frame error as a warning; keep them out of the user's terminal."""
    logger = logging.getLogger("orangebox")
    level = logger.level
    logger.setLevel(logging.CRITICAL)
    try:
        yield
    finally:
        logger.setLevel(level)


def _read_session(parser, index: int, path: Path, count: int, min_frames: int) -> Recording:
    try:
        parser.set_log_index(index)
    except ValueError as exc:
        if "non-negative" in str(exc):
            raise _SessionSkipped("no frame data after the header (orangebox cannot size "
                                  f"the session: {exc})") from None
        raise _SessionSkipped(f"header does not decode ({exc})") from None
    except Exception as exc:
        raise _SessionSkipped(f"header does not decode ({type(exc).__name__}: {exc})") from None
    headers = parser.headers
    try:
        return _decode_session(parser, headers, index, path, count, min_frames)
    except _SessionSkipped as skip:      # its header still names the craft that logged it
        skip.craft = craft_text(identity(headers))
        raise


def _decode_session(parser, headers, index, path, count, min_frames) -> Recording:
    names = parser.field_names
    absent = [n for n in _NEEDED if n not in names]
    if absent:
        raise _SessionSkipped(f"fields missing from the header: {', '.join(absent)}")
    rates = None
    if any(n not in names for n in _SETPOINT):
        lacking = [n for n in _RC_COMMAND if n not in names]
        if lacking:
            raise _SessionSkipped("no rate setpoint: the log has neither setpoint[0..2] nor "
                                  f"rcCommand[0..2] (missing {', '.join(lacking)}) to derive "
                                  "it from")
        try:
            rates = rate_settings(headers, path=path)
        except InputError as exc:
            raise _SessionSkipped(f"no setpoint[0..2] fields, and {exc.message}") from None
    source = _RC_COMMAND if rates else _SETPOINT
    throttle = [n for n in ("setpoint[3]", "rcCommand[3]") if n in names][:1]
    term_names = [f"{field}[{k}]" for field in _TERMS.values() for k in range(3)
                  if f"{field}[{k}]" in names]
    wanted = _NEEDED + source + throttle + term_names
    pick = itemgetter(*[names.index(n) for n in wanted])
    table, stop_reason = _frames(parser, pick, len(wanted), path, index, count)
    wrapped = _unwrap_unsigned(table, wanted)
    decoded = len(table)
    if decoded < min_frames:
        raise _SessionSkipped(f"{decoded} frame(s) decoded, fewer than {min_frames}"
                              + (f"; {stop_reason}" if stop_reason else ""))
    column = {name: k for k, name in enumerate(wanted)}
    keep, notes = _regular_run(table[:, column["time"]])
    motors = table[:, [column[f"motor[{k}]"] for k in range(4)]]
    negative = (motors < 0).any(axis=1) & keep
    keep &= ~negative
    notes["frames_negative_motor"] = int(negative.sum())
    notes["values_unsigned_wrap"] = wrapped
    table = table[keep]
    if len(table) < min_frames:
        raise _SessionSkipped(f"only {len(table)} usable frame(s) after dropping decoder "
                              f"artefacts, fewer than {min_frames}")

    low, high = _motor_range(headers)
    frame = {"t": (table[:, column["time"]] - table[0, column["time"]]) / 1e6}
    setpoint = table[:, [column[n] for n in source]]
    if rates:
        setpoint = setpoint_from_rc(setpoint, rates)
        notes["setpoint_source"] = "derived"
        notes["setpoint_derivation"] = rates.describe()
    else:
        notes["setpoint_source"] = "logged"
    for k, (rate, rate_sp) in enumerate((("p", "p_sp"), ("q", "q_sp"), ("r", "r_sp"))):
        frame[rate] = _to_frd(k, table[:, column[f"gyroADC[{k}]"]])
        frame[rate_sp] = _to_frd(k, setpoint[:, k])
    raw_cmd = (table[:, [column[f"motor[{k}]"] for k in range(4)]] - low) / (high - low)
    notes["cmd_samples_clipped"] = int(((raw_cmd < 0) | (raw_cmd > 1)).sum())
    for k in range(4):
        frame[f"cmd_{k + 1}"] = np.clip(raw_cmd[:, k], 0.0, 1.0)
    if "setpoint[3]" in column:           # the mixer's throttle, 0..1000
        frame["rc_throttle"] = np.clip(table[:, column["setpoint[3]"]] / 1000.0, 0.0, 1.0)
    elif "rcCommand[3]" in column:        # 3.x: the stick throttle after thr_mid/thr_expo
        frame["rc_throttle"] = np.clip((table[:, column["rcCommand[3]"]] - 1000.0) / 1000.0,
                                       0.0, 1.0)
        notes["rc_throttle_source"] = "rcCommand[3] (1000..2000), not the mixer throttle"
    for term, field in _TERMS.items():
        for k, axis in enumerate(_AXES):
            if f"{field}[{k}]" in column:
                frame[f"term_{term}_{axis}"] = _to_frd(k, table[:, column[f"{field}[{k}]"]])

    log_rate = 1.0 / float(np.median(np.diff(frame["t"])))
    fc = {"firmware": "betaflight"}
    looptime, denom = headers.get("looptime"), headers.get("pid_process_denom", 1)
    if isinstance(looptime, (int, float)) and looptime > 0 and isinstance(denom, (int, float)) \
            and denom > 0:
        fc["loop_rate_hz"] = 1e6 / (looptime * denom)   # gyro period [us] x PID denominator
    if isinstance(headers.get("Firmware revision"), str):
        fc["firmware_version"] = headers["Firmware revision"]
    fc["native"], problems = native_and_problems(headers)
    if problems:
        fc["header_problems"] = problems
    fc["motor_count"] = sum(1 for n in names if _MOTOR_FIELD.fullmatch(n))
    fc.update({k: v for k, v in identity(headers).items() if k != "firmware_version"})
    recording = {
        "source": "betaflight_blackbox",
        "origin": f"{path.name}, session {index} of {count}"
                  + (f", craft '{headers['Craft name']}'" if headers.get("Craft name") else ""),
        "licence": "unknown: the terms of the source log apply",
        "description": (f"Betaflight blackbox session imported by quadtune; logged at "
                        f"{log_rate:.4g} Hz; t = 0 at log time "
                        f"{int(table[0, column['time']])} us"),
        "session": index,
        "sessions_in_file": count,
        "log_rate_hz": float(f"{log_rate:.6g}"),
        "frames_decoded": decoded,
        "frames_kept": len(table),
        **notes,
    }
    if stop_reason:
        recording["truncated"] = stop_reason
    meta = {"recording": recording, "vehicle": {"layout": "betaflight_quad_x"}, "fc": fc}
    try:
        return validate_recording(Recording(pd.DataFrame(frame), meta, None), allow_gaps=True)
    except InputError as exc:
        raise _SessionSkipped(f"decoded values fail validation ({exc.message})") from None


def _frames(parser, pick, width: int, path: Path, index: int, count: int):
    """The session's frames as a float table, decoded in blocks of ``_FRAME_BLOCK`` rows (no
    Python object per value), and why decoding stopped early (None: the end was reached).

    Raises
    ------
    InputError
        More than :data:`~quadtune.data.defaults.MAX_LOG_FRAMES` frames: the memory of a
        session is bounded.
    _SessionSkipped
        A frame holds values that are not numbers.
    """
    blocks, block, n, stop_reason = [], np.empty((_FRAME_BLOCK, width)), 0, None
    try:
        for frame in parser.frames():
            if n % _FRAME_BLOCK == 0 and n:
                blocks.append(block)
                block = np.empty((_FRAME_BLOCK, width))
            if n >= MAX_LOG_FRAMES:
                raise InputError(f"session {index} of {count} holds more than {MAX_LOG_FRAMES} "
                                 f"frames, the most a log session may have (the file is "
                                 f"{size_text(path.stat().st_size)}); log at a lower "
                                 "blackbox_sample_rate or split the flight", path=path)
            try:
                block[n % _FRAME_BLOCK] = pick(frame.data)
            except (TypeError, ValueError) as exc:
                raise _SessionSkipped(f"frames hold non-numeric values ({exc})") from None
            n += 1
    except (InputError, _SessionSkipped):
        raise
    except Exception as exc:                             # truncated or corrupt tail
        stop_reason = f"decoding stopped after {n} frames ({type(exc).__name__}: {exc})"
    table = np.concatenate(blocks + [block])[:n] if blocks else block[:n]
    return table, stop_reason


def _unwrap_unsigned(table: np.ndarray, names) -> int:
    """Read the 32-bit wraps of :data:`_UNSIGNED_PREDICTED` back as the values (in place):
    ``2**32 + v`` -> ``v``, the signed 32-bit sum the firmware's ``int16`` value gives. Returns
    how many values were wrapped."""
    cols = [k for k, name in enumerate(names) if name in _UNSIGNED_PREDICTED]
    if not cols or not len(table):
        return 0
    part = table[:, cols]
    wrapped = part >= 2.0 ** 31
    table[:, cols] = np.where(wrapped, part - 2.0 ** 32, part)
    return int(wrapped.sum())


def _to_frd(axis: int, values: np.ndarray) -> np.ndarray:
    """Betaflight axis ``axis`` (0 roll, 1 pitch, 2 yaw) in the FRD frame (+ 0.0: no -0.0)."""
    return _FRD_SIGN[axis] * values + 0.0


def _regular_run(time_us: np.ndarray) -> tuple[np.ndarray, dict]:
    """Mask of the longest run of frames whose time steps are within GAP_FACTOR of the median."""
    steps = np.diff(time_us)
    keep = np.zeros(time_us.size, dtype=bool)
    positive = steps[steps > 0]
    if positive.size == 0:
        return keep, {"frames_irregular_time": int(time_us.size)}
    median = float(np.median(positive))
    broken = (steps <= 0) | (steps > GAP_FACTOR * median) | (steps < median / GAP_FACTOR)
    bounds = np.r_[0, np.flatnonzero(broken) + 1, time_us.size]
    lengths = np.diff(bounds)
    best = int(np.argmax(lengths))
    keep[bounds[best]:bounds[best + 1]] = True
    return keep, {"frames_irregular_time": int(time_us.size - lengths[best]),
                  "runs_of_regular_time": int(lengths.size)}


def _motor_range(headers: dict) -> tuple[float, float]:
    output = headers.get("motorOutput")
    if isinstance(output, list) and len(output) == 2 and output[1] > output[0]:
        return float(output[0]), float(output[1])
    raise _SessionSkipped(f"header motorOutput must be [low, high], found {output!r}")


def _first_header(headers: dict, names: list[str]):
    for name in names:
        if name in headers:
            return headers[name]
    return None


IMPORTER = register(Importer(
    kind="betaflight", description="a Betaflight blackbox log (.bbl/.bfl)",
    suffixes=(".bbl", ".bfl"), magic=BLACKBOX_MAGIC, content="blackbox log", read=read_blackbox,
    convert=import_blackbox))
"""Betaflight / Cleanflight blackbox logs in the importer registry."""
