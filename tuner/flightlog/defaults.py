"""Named defaults of the flight-log room, each with the reason for its value."""

from __future__ import annotations

__all__ = ["FIT_MAX_HZ", "B_FLOOR", "STEP_AGREEMENT_SPREADS", "DIVERGED", "CURVE_EVERY",
           "PAIR_CURVE_EVERY", "PAIR_SCORE_HORIZON_S", "PAIR_BLOCKS", "PAIR_SIGMAS",
           "FLIGHT_LOG_SUFFIXES", "FLIGHT_LOG_SOURCES", "RATE_FIT_MIN_COLUMNS",
           "DEFAULT_FIRMWARE", "D_CUTOFF_FLOOR_HZ", "D_CUTOFF_BAND_SHARE",
           "LOOP_TIME_TOLERANCE", "LOOP_PEAK_TOLERANCE", "ONE_PLANT_B", "ONE_PLANT_LAG",
           "LOOP_DELAY_MAX_S", "LOOP_B_BOUNDS", "LOOP_TAU_BOUNDS", "LOOP_DAMPING_MAX",
           "LOOP_B_STARTS", "LOOP_TAU_START", "LOOP_DELAY_START_S", "LOOP_TOLERANCE", "LOOP_MIN_FLYING_S", "LOOP_DIVERGED", "LOOP_BOUND_SHARE"]

FIT_MAX_HZ = 1000.0
"""[Hz] faster logs are resampled to this before the rate fit and the analysis (one rate for
both): 20x the motor lag's bandwidth, and the fit's time grows with the samples (spectra then
end at 500 Hz)."""

B_FLOOR = 0.3
"""Lowest plant gain tuned for, as a share of the fit's: the identification interval of ``b``
is cut there (a lower corner would be a plant the log did not fly)."""

STEP_AGREEMENT_SPREADS = 1.0
"""The model's step may differ from the measured one by the measurement's spread (rms over the
shown response) and still count as reproducing it."""

DIVERGED = 10.0
"""A unit step response beyond 10x has diverged (an unstable model loop)."""

CURVE_EVERY = 4
"""report.json stores every 4th sample of the step curves (4 ms at 1 kHz: finer than the plot
shows)."""

PAIR_CURVE_EVERY = 2
"""pair.json stores every 2nd sample of the curves (2 ms at 1 kHz)."""

PAIR_SCORE_HORIZON_S = 0.3
"""[s] the pair's score is the ITAE of the step response over its first 0.3 s: a rate loop
settles within 0.1-0.2 s (the rate tuning's ITAE horizon), and later samples mostly carry the
estimator's drift."""

PAIR_BLOCKS = 6
"""The flying part of a log is cut into 6 consecutive blocks whose scores give the score's
standard error: the blocks do not overlap (the windows do, so the windows' count overstates the
independent ones); 6 blocks of a 30-60 s log hold 9-19 deconvolution windows each (fewer
blocks gave standard errors that swung with one block on the synthetic pair)."""

PAIR_SIGMAS = 2.0
"""Two scores differ beyond their spread when the difference exceeds 2 standard errors of the
difference (about 95 % for normal errors)."""

FLIGHT_LOG_SUFFIXES = (".bbl", ".bfl", ".ulg")
"""Raw flight logs: Betaflight blackbox and PX4 ULog files."""

FLIGHT_LOG_SOURCES = ("betaflight_blackbox", "px4_ulog")
"""``[recording].source`` of a converted recording that is a flight log."""

RATE_FIT_MIN_COLUMNS = ("p", "q", "r", "cmd_1")
"""Columns a flight log needs for the rate-loop identification: body rates and motor commands."""

DEFAULT_FIRMWARE = "betaflight@4.3"
"""The oldest Betaflight the adapter writes with the 4.3+ names (scales unchanged since 4.0);
a log's own version is preferred (see the firmware's log conventions)."""

D_CUTOFF_FLOOR_HZ = 20.0
"""[Hz] lowest D-term cutoff the log tune proposes: below it the D term's own lag reaches the
rate loop's crossover (10-30 Hz on the shipped crafts) and D stops adding phase."""

D_CUTOFF_BAND_SHARE = 0.4
"""Highest D-term cutoff the log tune proposes, as a share of the log's rate (0.8 of its
Nyquist frequency): above it the noise the cutoff lets through lies beyond the measured
gyro spectrum, and the D-noise check could not see it."""

LOOP_TIME_TOLERANCE = 0.15
"""The simulated flight's step reaches 50 % and 90 % within 15 % of the times the log's does
(issue 22's bar for a model that flies like the log)."""

LOOP_PEAK_TOLERANCE = 0.08
"""... and peaks within 0.08 of the log's peak (issue 22)."""

ONE_PLANT_B = 0.15
"""Two halves of one flight give one plant when their ``b`` differ by at most 15 % ..."""

ONE_PLANT_LAG = 0.20
"""... and their lag ``tau + d`` by at most 20 % (issue 22)."""

LOOP_DELAY_MAX_S = 0.008
"""[s] longest delay of the loop fit (searched in whole samples): the loop's transport delay
(gyro filters, the PID loop, the ESC) is 1-5 ms on the shipped crafts; the lag beyond it is the
motors' ``tau``."""

LOOP_B_BOUNDS = (1.0, 1e7)
"""[deg/s^2] bounds of ``b`` (and ``b_spin``) in the loop fit: positive, and far above any
craft's."""

LOOP_TAU_BOUNDS = (1e-3, 0.2)
"""[s] bounds of the motor lag: 1 ms (a sample) to 200 ms (far slower than any propeller)."""

LOOP_DAMPING_MAX = 20.0
"""[1/s] largest rate damping: a decay time of 50 ms, below which damping would be the loop's
own dynamics rather than the air's."""

LOOP_B_STARTS = (0.3, 1.0, 3.0)
"""Starts of ``b`` as multiples of the prediction-error fit's (which may be several times off
in closed loop, issue 22)."""

LOOP_TAU_START = 0.02
"""[s] start of the motor lag (the shipped crafts' 10-30 ms)."""

LOOP_DELAY_START_S = 0.002
"""[s] the delay the search over whole samples starts from (then towards the better
neighbour)."""

LOOP_TOLERANCE = 1e-6
"""Relative tolerance of the loop fit's least squares on the cost and the parameters: the
step's times move by far less than their 15 % bar below it."""

LOOP_MIN_FLYING_S = 2.0
"""[s] least flight (and half-flight) the loop fit takes: three deconvolution windows (1 s, half
overlapping)."""

LOOP_DIVERGED = 1e5
"""[deg/s] a simulated gyro beyond this has diverged (the residual is capped there)."""

LOOP_BOUND_SHARE = 0.02
"""A fitted parameter within 2 % of a bound of the loop fit sits on it: the log does not
determine it (a 1 ms motor lag is no propeller's), and the axis is not tuned on it."""
