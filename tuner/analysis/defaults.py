"""Named defaults of the log analysis, each with its reason."""

from __future__ import annotations

__all__ = ["STEP_WINDOW_S", "STEP_OVERLAP", "STEP_LENGTH_S", "STEP_CUTOFF_HZ", "STEP_NOISE",
           "STEP_MIN_SETPOINT_SPAN", "STEP_MIN_WINDOWS", "SETTLE_BAND", "FINAL_FROM_S",
           "WELCH_SEGMENT_S", "THROTTLE_BINS", "SPECTRUM_MAX_HZ"]

STEP_WINDOW_S = 1.0            # [s] deconvolution window: PID-Analyzer's frame length
STEP_OVERLAP = 0.5             # share of a window overlapping the next (PID-Analyzer: half)
STEP_LENGTH_S = 0.5            # [s] step response shown: a rate loop settles within 0.2 s
STEP_CUTOFF_HZ = 25.0          # [Hz] above this the deconvolution is regularised away (PID-Analyzer)
STEP_NOISE = 1e-4              # regulariser below the cutoff, share of the window's peak |X|^2
STEP_MIN_SETPOINT_SPAN = 20.0  # [deg/s] a window with less setpoint movement carries no step
STEP_MIN_WINDOWS = 3           # fewer usable windows give no spread to judge a response by
SETTLE_BAND = 0.05             # settling: within 5 % of the final value from then on
FINAL_FROM_S = 0.2             # [s] final value = mean of the response after this time
WELCH_SEGMENT_S = 0.25         # [s] Welch segment: 4 Hz resolution, many averages per log
THROTTLE_BINS = 5              # throttle classes of the spectrum over throttle (quantiles)
SPECTRUM_MAX_HZ = 1000.0       # [Hz] highest frequency stored (motor noise sits below)
