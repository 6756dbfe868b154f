"""Named defaults of the rate-loop baselines and the log verdict, each with its reason."""

from __future__ import annotations

__all__ = ["ARX_MAX_NA", "ARX_NB_CHOICES", "ARX_DELAY_STEPS", "ARX_MIN_DELAY", "ARX_MULTI_STEP_CANDIDATES",
           "ARX_DELAY_CANDIDATES",
           "MIN_ERROR_REDUCTION", "MIN_AXIS_SPAN_DEG_S", "SNAP_RANGE_DEG_S", "INTERVAL_SIGMAS",
           "SNAP_FROM_DEG_S", "SNAP_RISE_S", "SNAP_HOLD_S", "SNAPS_WANTED",
           "OBSERVER_T_START_S", "OBSERVER_T_MIN_PERIODS", "OBSERVER_T_MAX_S", "OBSERVER_T_GRID_S", "SPIN_UP_TAU_START_S",
           "YAW_SIGN_MIN_CORRELATION"]

ARX_MAX_NA = 3                   # output orders 1..3: integrator + motor lag + one filter pole
ARX_NB_CHOICES = (2, 4, 8)       # input orders: a ramp, a lag, a short filter's impulse
ARX_MULTI_STEP_CANDIDATES = 4   # best one-step orders judged by the multi-step fit
ARX_DELAY_CANDIDATES = 5         # delays spread over the range also judged by the multi-step fit
ARX_DELAY_STEPS = 15             # at most ~15 input delays tried (the rate fit's delay range)
ARX_MIN_DELAY = 1                # [samples] u[k] is computed from y[k]: predicting y[k] with it leaks
MIN_ERROR_REDUCTION = 0.02       # the model's held-out error 2 % below each baseline's: not noise
MIN_AXIS_SPAN_DEG_S = 200.0      # [deg/s] 5..95 % gyro span below this: too little excitation
SNAP_RANGE_DEG_S = (200, 500)    # [deg/s] stick snaps that excite the rate loop without flips
SNAP_FROM_DEG_S = 50.0           # [deg/s] a snap starts near centre stick (below this setpoint)
SNAP_RISE_S = 0.1                # [s] ... and reaches the snap range within 0.1 s: a step
SNAP_HOLD_S = 0.1                # [s] ... and holds it 0.1 s: the loop's response is seen
SNAPS_WANTED = 5                 # snaps per direction and axis a log should hold: a few windows
                                 # each, so the deconvolution and the fit average over several
INTERVAL_SIGMAS = 2.0            # robust standard errors per side of the identification interval
OBSERVER_T_START_S = 0.03       # [s] disturbance observer start: prop wash and gusts last 10s of ms
OBSERVER_T_MIN_PERIODS = 2.0     # t_obs >= 2 log periods: shorter only differentiates gyro noise
OBSERVER_T_MAX_S = 2.0           # [s] slower than this the observer is a constant bias
YAW_SIGN_MIN_CORRELATION = 0.5  # |corr(PID sum, yaw command)| above this decides the spin sense
OBSERVER_T_GRID_S = (0.01, 0.03, 0.1, 0.3)   # [s] start grid of t_obs: fast gusts .. slow trim
SPIN_UP_TAU_START_S = 0.02      # [s] tau start with b_spin free: a typical quad motor lag
