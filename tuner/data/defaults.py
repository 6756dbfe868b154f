"""Named numerical defaults of :mod:`quadtune.data` (recording checks, stand channels, importers).

Each value says why it is what it is. Changing one changes what loads, so change them only with a
test that shows why.
"""

from __future__ import annotations

__all__ = [
    "BLACKBOX_MIN_FRAMES", "CMD_TOLERANCE", "DEFAULT_CELLS", "DEG_COMPANION_MIN",
    "DERIVATIVE_SMOOTHING_S", "ESC_RANGE_US", "G_PER_BIT", "GAP_FACTOR", "GRID_ROUNDING",
    "MIN_CORRELATION", "MIN_THRUST_FRACTION", "MIN_THRUST_N", "PWM_RANGE_US",
    "PX4_MIN_OVERLAP", "QUATERNION_NORM_TOLERANCE", "RAD_COMPANION_MAX", "RAD_MAX",
    "RATIO_TOLERANCE", "SLOPE_GRID_POINTS", "THRUST_NOISE_N", "TORQUE_CORRELATION_MIN",
    "ANGLE_LIMIT_DEG", "MIN_DURATION_S", "MIN_MOTION_DEG", "RATE_LIMIT_DEG_S",
    "SPIKE_FLOOR", "SPIKE_MAD_FACTOR", "SPIKE_WINDOW", "THRUST_LIMIT_FACTOR",
    "THRUST_WARN_FRACTION",
    "MAX_TABLE_BYTES", "MAX_TABLE_ROWS", "MAX_RECORDING_S", "MAX_LOG_BYTES", "MAX_LOG_FRAMES",
    "MAX_TEXT_BYTES",
]

# ---- input limits: every input is refused past these, before it is parsed --------------------
# Peak memory of any command stays below 1 GB at the limits (README "Limits"): a table of
# MAX_TABLE_ROWS rows and 30 columns is 240 MB as float64, and the loader holds at most the
# file's bytes and two copies of the table at once.
MAX_TABLE_BYTES = 256 * 2 ** 20
"""Largest recording table (CSV or Parquet) [bytes], 256 MiB: a 30-column stand recording
takes ~250 bytes a row, so the limit holds MAX_TABLE_ROWS rows of it; checked on the file size
before anything is read."""
MAX_TABLE_ROWS = 1_000_000
"""Most rows of a recording table (and samples of a decoded log session): 33 min at a 500 Hz
loop, 8 min of a 2 kHz blackbox log, far beyond any stand manoeuvre (seconds to a minute) or
battery of a flight; counted from the file's line breaks before it is parsed."""
MAX_RECORDING_S = 3600.0
"""Longest recording [s]: one hour, longer than any battery lasts or stand session runs; the
first and last rows' times are read before the table is parsed."""
MAX_LOG_BYTES = 256 * 2 ** 20
"""Largest raw log (PX4 ULog, Betaflight blackbox, stand export) [bytes], 256 MiB: a PX4 log at
the high-rate profile grows by a few MB a minute, a 2 kHz blackbox log by ~1 MB; checked on the
file size before it is decoded."""
MAX_LOG_FRAMES = MAX_TABLE_ROWS
"""Most frames of one decoded blackbox session: the rows of the recording it becomes; decoding
stops there and the session is refused."""
MAX_TEXT_BYTES = 2 ** 20
"""Largest TOML or parameter text file (sidecar, tuning spec, FC parameter file) [bytes], 1 MiB:
they are a few kB; the vehicle file has the same bound (``quadtune.model.PLAUSIBLE.file_bytes``)."""

# ---- the recording's time base ----------------------------------------------------------------
GAP_FACTOR = 3.0
"""A time step longer than this many median sample periods is a gap: logger jitter stays well
below 3 periods, while one lost sample already makes a step of 2 and two lost ones of 3."""
GRID_ROUNDING = 1e-12
"""Relative slack when counting the samples of a resampling grid, so that a span that is an
exact multiple of the period in decimal (but not in binary) keeps its last sample."""

# ---- value checks of validate_recording ------------------------------------------------------
THRUST_NOISE_N = 0.02
"""Thrust [N] may dip this far below zero: the noise of the paper's load cells around zero
(about 2 g) after the tare."""
CMD_TOLERANCE = 1e-3
"""Motor commands may leave 0..1 by this much: loggers round normalised PWM to 3 decimals."""

# ---- the radians-in-degree-columns test (rules in datasets/README.md) -------------------------
RAD_MAX = 3.2
"""An angle in radians stays below pi (3.14...) in magnitude; this is pi with rounding room."""
RAD_COMPANION_MAX = 0.2
"""An angle column whose magnitude stays below this (0.2 rad = 11 deg; 0.2 deg is level) ..."""
DEG_COMPANION_MIN = 5.0
"""... while its companion exceeds 5 deg, is radians: a real setpoint and angle differ by less."""
RATIO_TOLERANCE = 2.5
"""Accepted factor around 57.3 (deg per rad) in the ratio tests: wide enough for lag and noise,
far from 1 (equal units)."""
MIN_CORRELATION = 0.7
"""The angle's derivative and its rate must correlate this well before their ratio judges units;
below it the signal is mostly noise or held still."""
DERIVATIVE_SMOOTHING_S = 0.02
"""Moving-average window [s] of angle and rate before the derivative ratio: removes sample noise,
short against the attitude dynamics (>= 0.1 s)."""

# ---- the stand's load cells --------------------------------------------------------------------
G_PER_BIT = 0.0579625
"""Resolution of one stand load cell [g/bit]: the paper's stand (16-bit ADC); the default of
``[stand].g_per_bit``."""
DEFAULT_CELLS = ((1, 2), (3, 4), (5, 6), (7, 8))
"""Load cells summed per motor (1-based sensor numbers): the paper's stand has two per motor,
wired in motor order; the default of ``[stand].cells``."""

# ---- importers ---------------------------------------------------------------------------------
PX4_MIN_OVERLAP = 0.5
"""A PX4 topic covering less than this share of the attitude's time span is left out: keeping it
would cut the common grid to less than half the flight."""
QUATERNION_NORM_TOLERANCE = 1e-3
"""A logged setpoint quaternion whose norm is off 1 by more is not a rotation (PX4 logs zeros or
NaN when no attitude setpoint is active); the Euler setpoint fields are used instead."""
PWM_RANGE_US = (1000.0, 2000.0)
"""PWM pulse [us] of motor off and full throttle when the log has no ``PWM_MAIN_MIN/MAX``: the
common ESC calibration."""
BLACKBOX_MIN_FRAMES = 50
"""Blackbox sessions with fewer usable frames are skipped: fewer than 50 frames (0.1 s at a
typical 500 Hz logging rate) hold no usable response."""
ESC_RANGE_US = (1000.0, 2000.0)
"""ESC pulse [us] mapped to ``cmd = 0`` and ``cmd = 1`` for stand exports: the common ESC
calibration."""
MIN_THRUST_N = 0.01
"""Thrust-curve fits skip rows below this thrust [N] (1 g, the stand's noise) ..."""
MIN_THRUST_FRACTION = 0.03
"""... or below this share of the largest thrust: below it the motor has not started."""
TORQUE_CORRELATION_MIN = 0.9
"""|torque| must correlate this well with thrust for C_M to be a measurement, not noise."""
SLOPE_GRID_POINTS = 50
"""Commands at which the thrust fit's slope is checked for monotonicity: fine enough for a
quadratic."""


# ---- plausibility of a recording against its vehicle (check_plausible) -----------------------
THRUST_LIMIT_FACTOR = 1.5
"""Thrust above this multiple of the vehicle's ``thrust_max`` is an error: no motor delivers 50 %
more than its rated maximum, so the value is a unit error, a broken load cell or another vehicle."""
THRUST_WARN_FRACTION = 0.1
"""Thrust beyond the motor range by more than this share of the range (but below
:data:`THRUST_LIMIT_FACTOR`) is a warning: load-cell noise and a conservative rating stay within
10 %, more means the vehicle file's limits or the tare are off."""
ANGLE_LIMIT_DEG = 360.0
"""|roll|, |pitch|, |yaw| and their setpoints beyond one full turn [deg] are no Euler angles
(logged yaw wraps at +-180 deg; a stand cannot turn further)."""
RATE_LIMIT_DEG_S = 5000.0
"""|p|, |q|, |r| and their setpoints beyond this [deg/s] are no body rates: FC gyros saturate at
2000-4000 deg/s."""
MIN_DURATION_S = 0.5
"""A recording shorter than this [s] is an error: it cannot hold one attitude step and its
settling (attitude dynamics >= 0.1 s, motor lags and delays up to 0.1 s)."""
MIN_MOTION_DEG = 0.5
"""Recorded angles and setpoints whose peak-to-peak range stays below this [deg] on every axis
hold no excitation (the stand's angle noise is ~0.1 deg); a warning, as a hover replay may want it."""
SPIKE_WINDOW = 5
"""Samples of the running median a sample is compared with: an odd window that keeps steps
(a median preserves edges) and removes one- and two-sample spikes."""
SPIKE_MAD_FACTOR = 12.0
"""A sample farther than this many robust standard deviations (1.4826 x the median absolute
deviation of the residual to the running median) from the running median is a spike: Gaussian
noise exceeds 12 sigma with probability ~1e-32, so a genuine signal is never flagged."""
SPIKE_FLOOR = {"angle": 2.0, "rate": 100.0, "thrust": 0.1}
"""Smallest spike reported per kind of column [deg, deg/s, share of the motor range]: a clean
(simulated) signal has a residual MAD near zero, so departures below these are sensor
resolution, not spikes."""
