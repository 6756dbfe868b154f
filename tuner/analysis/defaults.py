"""Named defaults of the log analysis, each with its reason."""

from __future__ import annotations

__all__ = ["STEP_WINDOW_S", "STEP_OVERLAP", "STEP_LENGTH_S", "STEP_CUTOFF_HZ",
           "STEP_MIN_SETPOINT_SPAN", "STEP_MIN_WINDOWS", "STEP_PRIOR_GAIN",
           "STEP_NOISE_SMOOTH_HZ", "STEP_POWER_FLOOR", "STEP_GAIN_BAND_HZ",
           "STEP_MIN_DATA_SHARE", "STEP_LEAD_S", "STEP_MIN_FINAL", "SETTLE_BAND", "FINAL_FROM_S",
           "WELCH_SEGMENT_S", "THROTTLE_BINS", "SPECTRUM_MAX_HZ", "QUIET_AFTER_S"]

STEP_WINDOW_S = 1.0            # [s] deconvolution window: PID-Analyzer's frame length
STEP_OVERLAP = 0.5             # share of a window overlapping the next (PID-Analyzer: half)
STEP_LENGTH_S = 0.5            # [s] step response shown: a rate loop settles within 0.2 s
STEP_CUTOFF_HZ = 25.0          # [Hz] -3 dB of the estimate's PT2 band limit (PID-Analyzer's cutoff;
#                                its 10-90 % rise, 14 ms, is the tuner's 25 Hz PT1 step smoothing's)
STEP_MIN_SETPOINT_SPAN = 20.0  # [deg/s] a window with less setpoint movement carries no step
#                                (PID-Analyzer and PIDtoolbox: 20 deg/s minimum input)
STEP_MIN_WINDOWS = 3           # fewer usable windows give no spread to judge a response by
STEP_PRIOR_GAIN = 1.0          # [1] prior |H| of the Wiener shrink: a rate loop tracks ~1:1 in band
STEP_NOISE_SMOOTH_HZ = 2.0     # [Hz] smoothing of the noise spectrum: the 1 s Hann's main lobe
STEP_POWER_FLOOR = 1e-12       # share of the peak setpoint power added to avoid 0/0 (numerical)
STEP_GAIN_BAND_HZ = 2.0        # [Hz] band whose data share decides whether the gain is measured
STEP_MIN_DATA_SHARE = 0.5      # below: the prior, not the log, would set the gain -> no answer
STEP_LEAD_S = 0.02             # [s] impulse before t = 0 kept in the step: a logged setpoint may lag
#                                the loop's input (btfl_002 roll: ~6 ms, 15 % of the step)
STEP_MIN_FINAL = 0.1           # [1] a final value below 10 % of the step has no rise or overshoot
SETTLE_BAND = 0.05             # settling: within 5 % of the final value from then on
FINAL_FROM_S = 0.2             # [s] final value = mean of the response after this time
WELCH_SEGMENT_S = 0.25         # [s] Welch segment: 4 Hz resolution, many averages per log
THROTTLE_BINS = 5              # throttle classes of the spectrum over throttle (quantiles)
QUIET_AFTER_S = 0.75           # [s] a stand loop settles within this after a setpoint step (paper
#                                steps: within 2 % in < 0.5 s); later samples are its noise
SPECTRUM_MAX_HZ = 1000.0       # [Hz] highest frequency stored (motor noise sits below)
