"""What a Betaflight blackbox header says: the ``[fc.native]`` table of the gains and settings
that flew (:func:`native_gains`), the header values that are not the numbers they should be
(:func:`header_problems`), and what names the craft that logged a session (:func:`identity`,
:func:`craft_text`).
"""

from __future__ import annotations

import numpy as np

__all__ = ["native_gains", "header_problems", "native_and_problems", "identity", "craft_text"]

_AXES = ("roll", "pitch", "yaw")
_REFERENCE_HEADERS = {f"{a}PID" for a in _AXES} | {
    "feedforward_weight", "ff_weight", "dterm_lowpass_hz", "dterm_lpf1_static_hz",
    "dterm_lowpass2_hz", "dterm_lpf2_static_hz", "dterm_filter_type", "dterm_lpf1_type",
    "dterm_filter2_type", "dterm_lpf2_type", "dterm_lowpass_dyn_hz", "dterm_lpf1_dyn_hz",
    "pidsum_limit", "pidsum_limit_yaw", "motorOutput"}
"""Headers that make the loop that flew (gains, D filter, output limit, motor range): one that
does not hold numbers is a problem, not a silent default."""

# [fc.native] key -> header names that hold it (Betaflight renamed some across versions)
_SCALAR_HEADERS = {
    "looptime": ["looptime"],
    "pid_process_denom": ["pid_process_denom"],
    "gyro_sync_denom": ["gyro_sync_denom"],
    "d_min_gain": ["d_min_gain"],
    "d_min_advance": ["d_min_advance"],
    "ff_boost": ["ff_boost", "feedforward_boost"],
    "ff_transition": ["feedforward_transition", "ff_transition"],
    "dterm_lowpass_hz": ["dterm_lowpass_hz", "dterm_lpf1_static_hz"],
    "dterm_lowpass2_hz": ["dterm_lowpass2_hz", "dterm_lpf2_static_hz"],
    "dterm_filter_type": ["dterm_filter_type", "dterm_lpf1_type"],
    "dterm_filter2_type": ["dterm_filter2_type", "dterm_lpf2_type"],
    "gyro_lowpass_hz": ["gyro_lowpass_hz", "gyro_lpf1_static_hz"],
    "gyro_lowpass2_hz": ["gyro_lowpass2_hz", "gyro_lpf2_static_hz"],
    "yaw_lowpass_hz": ["yaw_lowpass_hz"],
    "iterm_relax_cutoff": ["iterm_relax_cutoff"],
    "tpa_rate": ["tpa_rate"],
    "tpa_breakpoint": ["tpa_breakpoint"],
    "pidsum_limit": ["pidsum_limit"],
    "pidsum_limit_yaw": ["pidsum_limit_yaw"],
    "motor_pwm_protocol": ["motor_pwm_protocol"],
    "rates_type": ["rates_type"],
}
_PAIR_HEADERS = {                   # [min, max] lists
    "dterm_lowpass_dyn": ["dterm_lowpass_dyn_hz", "dterm_lpf1_dyn_hz"],
    "gyro_lowpass_dyn": ["gyro_lowpass_dyn_hz", "gyro_lpf1_dyn_hz"],
}
_AXIS_HEADERS = {                   # per-axis lists [roll, pitch, yaw]
    "f": ["feedforward_weight", "ff_weight"],
    "d_min": ["d_min"],
    "d_max": ["d_max"],
    "rc_rate": ["rc_rates"],
    "rate": ["rates"],
    "rc_expo": ["rc_expo"],
}


def native_gains(headers: dict) -> dict:
    """The ``[fc.native]`` table from a blackbox header (Betaflight CLI names).

    ``rollPID = [35, 75, 35]`` becomes ``p_roll = 35, i_roll = 75, d_roll = 35``; per-axis lists
    (``feedforward_weight``, ``d_min``, rates) become ``<name>_<axis>``; filter cut-offs [Hz],
    ``looptime`` [us] and ``pid_process_denom`` are copied.
    """
    return native_and_problems(headers)[0]


def header_problems(headers: dict) -> list:
    """The header values :func:`native_gains` leaves out because they are not the numbers they
    should be (``rollPID:a,b,c``), one line each naming the header and its value."""
    return native_and_problems(headers)[1]


def native_and_problems(headers: dict) -> tuple[dict, list]:
    """``(native_gains(headers), header_problems(headers))`` from one pass over the header."""
    native: dict[str, float | int] = {}
    problems = []

    def numbers(name, n=None):
        """The header's finite numbers (``n`` of them when given), or None; a header the flown
        loop depends on (:data:`_REFERENCE_HEADERS`) that holds anything else is a problem."""
        value = headers.get(name)
        if value is None:
            return None
        values = value if isinstance(value, list) else [value]
        if (n is None or len(values) == n) and values and all(map(_is_number, values)):
            return values
        if name in _REFERENCE_HEADERS:
            problems.append(f"header {name} = {_shown(value)}: expected "
                            f"{n or 'some'} finite number(s)")
        return None

    def first(names):
        return next((n for n in names if n in headers), names[0])

    for axis in _AXES:
        for term, value in zip(("p", "i", "d"), numbers(f"{axis}PID", 3) or ()):
            native[f"{term}_{axis}"] = value
    for key, names in _AXIS_HEADERS.items():
        for axis, value in zip(_AXES, numbers(first(names)) or ()):
            native[f"{key}_{axis}"] = value
    for key, names in _SCALAR_HEADERS.items():
        value = numbers(first(names), 1)
        if value:
            native[key] = value[0]
    for key, names in _PAIR_HEADERS.items():
        value = numbers(first(names), 2)
        if value:
            native[f"{key}_min_hz"], native[f"{key}_max_hz"] = value
    output = numbers("motorOutput", 2)
    if output:
        native["motor_output_low"], native["motor_output_high"] = output
    return native, problems


def _is_number(value) -> bool:
    return (isinstance(value, (int, float)) and not isinstance(value, bool)
            and np.isfinite(value))


def _shown(value) -> str:
    """A header value as the header writes it (``a,b,c``), at most 60 characters."""
    text = ",".join(map(str, value)) if isinstance(value, list) else str(value)
    return repr(text if len(text) <= 60 else text[:57] + "...")


def craft_text(fc: dict) -> str:
    """What names the craft of a session, in words: craft name, board, firmware."""
    return (f"craft {fc.get('craft_name', '?')!r}, board {fc.get('board', '?')!r}, "
            f"{fc.get('firmware_version', 'firmware ?')}")


def identity(headers: dict) -> dict:
    """``craft_name``, ``board`` and ``firmware_version`` of a session's header (those it
    has)."""
    out = {}
    for key, header in (("craft_name", "Craft name"), ("board", "Board information"),
                        ("firmware_version", "Firmware revision")):
        if isinstance(headers.get(header), str) and headers[header].strip():
            out[key] = headers[header].strip()
    return out
