"""Named numerical defaults of :mod:`quadtune.stand` (interpretation, replay, simulation, emulator).

Each value says why it is what it is. The emulator's values define the shipped recordings
(``quadtune generate``): changing one changes ``datasets/generated``.
"""

from __future__ import annotations

__all__ = [
    "CLOSED_LOOP_DURATION_S", "CLOSED_LOOP_START_S", "EMULATOR_ADC_BITS",
    "EMULATOR_CELL_IMBALANCE", "EMULATOR_NOISE_COUNTS", "EMULATOR_TARE_RANGE",
    "EMULATOR_TEMA_ALPHA", "LOOP_RATE_TOLERANCE", "MAPE_MIN_DEG", "MAX_DELAY_S",
    "MAX_SETPOINT_DEG", "OPEN_LOOP_DURATION_S", "QUANTISATION_VARIANCE_COUNTS2", "OPEN_LOOP_LOOP_RATE_HZ", "OPEN_LOOP_START_S",
    "SEGMENT_MIN_STEADY_S", "SEGMENT_RATE_DEG_S", "SEGMENT_SETTLE_S", "TORQUE_FRACTION",
    "TRUTH_C_M", "TRUTH_DELAY_S", "TRUTH_INERTIA_SCALE", "TRUTH_TAU_MOTOR_S",
]

# ---- interpreting a recording (run.py) ----------------------------------------------------------
MAX_DELAY_S = 0.012
"""Length of the model's delay buffer [s]: more than twice the paper's stand delay (4.7 ms), so a
fitted delay never reaches the end of the buffer."""
LOOP_RATE_TOLERANCE = 1e-3
"""Relative mismatch of the sample period and the FC loop period that still counts as equal:
logged times are rounded to microseconds."""

# ---- replay metrics (replay.py; the paper's Table 7) --------------------------------------------
SEGMENT_RATE_DEG_S = 2.0
"""A setpoint moving faster than this [deg/s] is in a transition: the operator's steps move at
tens of deg/s, a held setpoint drifts by far less."""
SEGMENT_SETTLE_S = 1.0
"""A transition lasts this long [s] after the setpoint stops: the stand settles within 1 s."""
SEGMENT_MIN_STEADY_S = 0.3
"""Steady parts shorter than this [s] belong to the transition around them: too short to settle."""
MAPE_MIN_DEG = 1.0
"""MAPE is taken over samples whose required angle is at least this [deg]: near 0 deg a
percentage error is meaningless (the paper's part 1 has none)."""

# ---- simulations (simulate.py) ------------------------------------------------------------------
TORQUE_FRACTION = 0.02
"""Open-loop manoeuvres add this share of the hover thrust's torque range: small enough that the
motors stay inside their limits for the 2 s the paper's Figs 10-13 show."""
OPEN_LOOP_LOOP_RATE_HZ = 500.0
"""Integration rate [Hz] of open-loop runs when the vehicle file has no ``[fc].loop_rate_hz``:
the paper's FC loop rate."""
OPEN_LOOP_DURATION_S = 2.0
"""Length [s] of an open-loop run, as the paper's Figs 10-13."""
OPEN_LOOP_START_S = 0.2
"""Hover [s] before the open-loop thrust pattern starts, so the plot shows the equilibrium."""
CLOSED_LOOP_DURATION_S = 4.0
"""Length [s] of a closed-loop setpoint step: the tuned loops settle within 2 s."""
CLOSED_LOOP_START_S = 0.5
"""Level hover [s] before the setpoint step."""
MAX_SETPOINT_DEG = 90.0
"""Largest setpoint angle [deg] accepted: beyond it the Euler angles are singular."""

# ---- the emulated stand (emulator.py; these make datasets/generated) ----------------------------
EMULATOR_NOISE_COUNTS = 1.5
"""Standard deviation of each load cell's noise [ADC counts]: about what the paper's cells show at
rest (0.09 g)."""
QUANTISATION_VARIANCE_COUNTS2 = 1.0 / 12.0
"""Variance [counts^2] the ADC's rounding to whole counts adds to each cell's reading: a uniform
error of +-0.5 count."""
EMULATOR_TEMA_ALPHA = 0.35
"""TEMA smoothing factor per FC period: removes the cell noise while lagging the thrust by a few
ms."""
EMULATOR_CELL_IMBALANCE = 0.03
"""Spread of the share of a motor's thrust on its first cell (0.5 +- this): mounting tolerance."""
EMULATOR_TARE_RANGE = (1500, 3500)
"""Range of the cells' zero offsets [ADC counts]: the paper's cells rest at a few thousand
counts."""
EMULATOR_ADC_BITS = 16
"""ADC resolution [bits]: the paper's stand."""
TRUTH_INERTIA_SCALE = (0.92, 1.06, 0.95)
"""Factors on Ixx, Iyy, Izz of the emulated vehicle: a few per cent off the file, as a CAD
estimate is, so that the fit has something to find."""
TRUTH_TAU_MOTOR_S = 0.035
"""Motor time constant [s] of the emulated vehicle: a typical 5-inch motor and propeller."""
TRUTH_DELAY_S = 0.0047
"""Command-to-motor transport delay [s] of the emulated vehicle: the paper's stand (4.7 ms)."""
TRUTH_C_M = 0.0145
"""Reaction torque per thrust [m] of the emulated vehicle: typical of 5-inch propellers."""
