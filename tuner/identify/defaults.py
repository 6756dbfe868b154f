"""Named numerical defaults of the identification (closed-loop, open-loop and rate-loop fits).

Every tolerance, bound, iteration limit and start value of :mod:`quadtune.identify` is here, each
with the reason for its value. Changing one changes the fits' results.
"""

from __future__ import annotations

__all__ = [
    # solver
    "LM_LAMBDA_START", "LM_LAMBDA_FACTOR", "LM_LAMBDA_MAX", "LM_LAMBDA_MIN", "JTJ_DIAG_FLOOR",
    "GN_COST_TOL", "GN_STEP_ATOL", "GN_STEP_RTOL", "GN_STEP_FLOOR", "GN_STUCK_STEP",
    "NIELSEN_NU", "NIELSEN_MIN_FACTOR", "NIELSEN_LAMBDA_MAX", "NIELSEN_MIN_TAKEN",
    "BOUND_TOL", "TINY",
    # uncertainty and warnings
    "Z95", "CONDITION_LIMIT", "NULL_INVOLVEMENT", "ACF_THRESHOLD", "MAX_LAG_FRACTION",
    "CLOSED_LOOP_SE_FACTOR",
    # fit quality (what a fit must show before its tuning may be flashed)
    "QUALITY_MAX_ANGLE_RMS_DEG", "QUALITY_MAX_RELATIVE_RMS", "QUALITY_MIN_SPREAD_DEG",
    "QUALITY_MAX_THRUST_RMS_SHARE",
    # stand fits
    "FREE_PARAMETERS", "DEFAULT_FREE", "THETA_LOWER", "THETA_UPPER", "OFFSET_BOUNDS_N",
    "TYPICAL_SCALE", "PARAMETER_BOUNDS", "NOMINAL_ZERO", "MAX_ITER", "VALIDATION_FRACTION",
    "SIGMA_DEG", "SIGMA_N", "ROTATIONAL", "CHUNK", "THRUST_START_SAMPLES", "DELAY_START_OFFSET",
    "ON_SAMPLE_TOL",
    "VALIDATION_FRACTION_MAX", "FIT_MAX_SAMPLES",
    "OPEN_LOOP_FREE", "OPEN_LOOP_RIGID", "OPEN_LOOP_WINDOW_S", "OPEN_LOOP_MIN_WINDOW",
    "OPEN_LOOP_STATE_SCALE",
    # rate loop
    "RATE_MIN_HZ", "RATE_TAU_GRID", "RATE_DELAY_GRID", "RATE_TAU_MIN", "RATE_TAU_MAX",
    "RATE_A_BOUNDS", "RATE_A_SCALE", "RATE_TAU_SCALE", "RATE_D_SCALE", "RATE_GAP",
    "RATE_TAYLOR_ORDER", "RATE_BLOCK", "RATE_WARM_UP_S", "RATE_FIT_FRACTION", "RATE_HORIZON_S",
    "RATE_MAX_DELAY_S", "RATE_MIN_COMMAND", "RATE_JOIN_S", "RATE_EDGE_S", "RATE_MAX_ITER",
    "RATE_COST_TOL", "RATE_STEP_ATOL", "RATE_C_SCALE_MIN", "RATE_C_SCALE_B_SHARE",
    "RATE_TRADE_OFF", "RATE_BOUND_FLOOR_S", "RATE_FIXED_TOL", "RATE_JITTER",
    "RATE_MAX_DELAY_LIMIT_S",
    "RATE_CACHE_CAPACITY",
]

# --------------------------------------------------------------------------------------------
# The bounded Gauss-Newton / Levenberg-Marquardt solver (quadtune.identify.lsq)
# --------------------------------------------------------------------------------------------
LM_LAMBDA_START = 1e-3      # nearly Gauss-Newton from the start: the scaled problems are mild
LM_LAMBDA_FACTOR = 10.0     # one decade per rejected / accepted step (Marquardt's rule)
LM_LAMBDA_MAX = 1e10        # damping beyond this is a step of ~1e-10: no step lowers the cost
LM_LAMBDA_MIN = 1e-9        # keeps the damped system regular where J^T J is nearly singular
JTJ_DIAG_FLOOR = 1e-12      # Marquardt scaling of a column the data do not see
GN_COST_TOL = 1e-10         # relative cost decrease counted as stalled (round-off of 7 N residuals)
GN_STEP_ATOL = 1e-7         # absolute part of the stalled-step test [scaled units, nominal = 1]
GN_STEP_RTOL = 1e-5         # relative part of the stalled-step test
GN_STEP_FLOOR = 1e-9        # a step below this has converged whatever the cost does
GN_STUCK_STEP = 1e-8        # "no step lowers the cost" with a step below this counts as converged
NIELSEN_NU = 2.0            # Nielsen's rule: a refused step doubles the growth of lam
NIELSEN_MIN_FACTOR = 1.0 / 3.0  # Nielsen's rule: lam falls at most threefold per good step
NIELSEN_LAMBDA_MAX = 1e12   # Nielsen's rule: damping beyond this moves nothing any more
NIELSEN_MIN_TAKEN = 1e-12   # a refused step this small: the start is already the minimum
BOUND_TOL = 1e-6            # relative distance to a bound reported as "at a bound"
TINY = 1e-300               # guard of divisions by norms and costs that can be exactly zero

# --------------------------------------------------------------------------------------------
# Uncertainty and identifiability warnings
# --------------------------------------------------------------------------------------------
Z95 = 1.96                  # two-sided 95 % normal quantile of the intervals
CONDITION_LIMIT = 1e6       # column-scaled Jacobian condition above which a combination is unseen
NULL_INVOLVEMENT = 0.3      # share of the near-null vector that names a parameter as involved
ACF_THRESHOLD = 0.05        # autocorrelation below which the Newey-West lag window may end
MAX_LAG_FRACTION = 4        # Newey-West lag at most N / 4: longer lags leave too few pairs
CLOSED_LOOP_SE_FACTOR = 2.0
"""Calibration of the closed-loop standard errors. On emulated stand recordings (12 noise
seeds, ``benchmarks/fit_coverage.py``) the estimates scattered about 1.5-1.7 times more than the
Newey-West standard errors say (the noise enters the loop and its response is long-correlated);
the reported standard errors and intervals are this factor times the sandwich estimate."""

# --------------------------------------------------------------------------------------------
# Fit quality (quadtune.identify.summary.fit_quality): the gates before FLASH
# --------------------------------------------------------------------------------------------
QUALITY_MAX_ANGLE_RMS_DEG = 1.0
"""Largest angle error RMS [deg] of the fitted model, on the fitted and on the held-out part of
each recording: ten times the stand's encoder noise (SIGMA_DEG); a model further off misses
dynamics that the tuned margins rely on."""
QUALITY_MAX_RELATIVE_RMS = 0.25
"""Largest angle error RMS relative to the recording's angle spread (RMS about the mean), on
the fitted and on the held-out part: a fit of at least 75 % in the sense of the normalised RMS
fit (system identification's usual acceptance of 70-80 %)."""
QUALITY_MIN_SPREAD_DEG = 0.3
"""Smallest angle spread [deg RMS about the mean] of a recording: three times the encoder noise
(SIGMA_DEG); a recording that moves less shows the fit mostly noise."""
QUALITY_MAX_THRUST_RMS_SHARE = 0.05
"""Largest thrust error RMS of the fitted model per motor, as a share of the motor's maximum
thrust: 5 % (0.4 N of 8 N, twenty times the load cells' noise SIGMA_N); beyond it the thrust
channel, hence the motor model, is wrong."""

# --------------------------------------------------------------------------------------------
# Stand fits (closed loop, open loop)
# --------------------------------------------------------------------------------------------
FREE_PARAMETERS = ("ixx", "iyy", "izz", "inertia_scale", "c_m", "tau_motor", "delay",
                   "tema_alpha", "gain_1", "gain_2", "gain_3", "gain_4",
                   "offset_1", "offset_2", "offset_3", "offset_4")
"""Parameters a fit can free. ``ixx, iyy, izz`` and ``inertia_scale`` act on the vehicle
without payload (the payload's Steiner terms stay as computed)."""
DEFAULT_FREE = ("ixx", "iyy", "izz", "tau_motor", "delay")
"""What a stand recording identifies well: the inertia, the motor lag and the delay."""
THETA_LOWER = 0.1           # a parameter a tenth of its nominal value means a wrong vehicle file
THETA_UPPER = 10.0          # ten times its nominal value, likewise
OFFSET_BOUNDS_N = (-2.0, 2.0)   # thrust offsets [N]: a quarter of the motor range of 8 N
TYPICAL_SCALE = {"delay": 0.005, "offset_1": 0.1, "offset_2": 0.1, "offset_3": 0.1,
                 "offset_4": 0.1}
"""Scale [SI] of a parameter whose nominal value is zero: a typical delay [s] / offset [N]."""
PARAMETER_BOUNDS = {"delay": (0.0, None), "tema_alpha": (0.02, 1.0)}
"""Physical bounds [SI] (None: the scaled default): no negative delay; a TEMA factor in (0, 1]."""
NOMINAL_ZERO = 1e-12        # |nominal| below this is zero: the parameter is scaled by TYPICAL_SCALE
MAX_ITER = 40               # the closed-loop fits converge in 4-10 iterations
FIT_MAX_SAMPLES = 300_000
"""Most samples of one closed-loop fit, over all its recordings: 10 min at a 500 Hz loop, far
beyond the stand manoeuvres (seconds to a minute each). The residuals and their Jacobian are
held whole (7 rows a sample x the free parameters): measured, a fit of 300 000 samples peaks at
735 MB resident (240 s), one of 1 000 000 passed 1.5 GB; the bound keeps a fit below 1 GB."""
VALIDATION_FRACTION = 0.25  # last quarter held out: enough to see a wrong model, 3/4 left to fit
VALIDATION_FRACTION_MAX = 0.9   # above this too little is left to fit
SIGMA_DEG = 0.1             # angle residual scale [deg]: the stand's encoder noise
SIGMA_N = 0.02              # thrust residual scale [N]: the load cells' noise
ROTATIONAL = "paper"        # the paper's form of the rotational dynamics (eqs 14-16)
CHUNK = 1000                # FC periods per compiled chunk: 2 s at 500 Hz, compiles in seconds
THRUST_START_SAMPLES = 10   # the stand starts at rest: average the first thrusts' noise out
DELAY_START_OFFSET = 0.5    # [periods] the delay interpolation has no slope exactly on a sample
ON_SAMPLE_TOL = 1e-9        # [periods] a nominal delay this close to a sample sits on it

OPEN_LOOP_FREE = ("ixx", "iyy", "izz")
"""Default of the open-loop fit: the rigid body's inertia."""
OPEN_LOOP_RIGID = ("ixx", "iyy", "izz", "inertia_scale", "c_m")
"""What the rigid body alone (no motors) identifies."""
OPEN_LOOP_WINDOW_S = 1.0    # [s] short enough that noisy thrust does not drift the integration
OPEN_LOOP_MIN_WINDOW = 3    # samples: angle and rate of the start plus one prediction
OPEN_LOOP_STATE_SCALE = (0.05, 0.05, 0.05, 0.2, 0.2, 0.2)
"""Scale of each window's start state: angles [rad] (~3 deg), rates [rad/s] (~11 deg/s)."""

# --------------------------------------------------------------------------------------------
# Rate loop (flight logs)
# --------------------------------------------------------------------------------------------
RATE_MIN_HZ = 100.0                     # below this the motor lag (tens of ms) is not visible
RATE_TAU_GRID = (0.01, 0.02, 0.04)      # start grid of tau [s]: small to large quad motors
RATE_DELAY_GRID = (0.0, 0.004, 0.008, 0.015)    # start grid of d [s]: 0 .. a few log periods
RATE_TAU_MIN = 0.001                    # [s]; also >= dt / 2 (accuracy of the series)
RATE_TAU_MAX = 0.25                     # [s] slower than any propeller motor
RATE_A_BOUNDS = (0.0, 200.0)            # damping [1/s]: passive (>= 0), far above aerodynamics
RATE_A_SCALE = 10.0                     # [1/s] typical aerodynamic damping of a small quad
RATE_TAU_SCALE = 0.02                   # [s] typical motor lag
RATE_D_SCALE = 0.005                    # [s] typical delay
RATE_C_SCALE_MIN = 1.0                  # [deg/s^2] smallest scale of the bias
RATE_C_SCALE_B_SHARE = 0.01             # bias scale at least 1 % of b (a 1 % trim command)
RATE_GAP = 1.5                          # a step longer than this many periods breaks a span
RATE_JITTER = 0.01                      # steps off the median period by more than 1 %: resample
RATE_TAYLOR_ORDER = 16                  # exp(M h) series: |M h| <= 2 + a dt (tau >= dt / 2)
RATE_BLOCK = 32                         # samples per call of the step function (fewer calls)
RATE_WARM_UP_S = 0.3                    # motor-lag state run-in before the first span [s]
RATE_FIT_FRACTION = 0.6                 # share of the flight fitted; the rest validates
RATE_HORIZON_S = 0.05                   # prediction windows [s]: several motor time constants
RATE_MAX_DELAY_S = 0.03                 # [s] gyro filters + logging offset stay below this
RATE_MAX_DELAY_LIMIT_S = 1.0            # [s] a longer delay bound is a typing error
RATE_MIN_COMMAND = 0.05                 # mean motor command above which the motors are active
RATE_JOIN_S = 1.0                       # [s] throttle cuts in flips and dives keep flying
RATE_EDGE_S = 0.5                       # [s] take-off, landing and crashes touch the ground
RATE_MAX_ITER = 50                      # the axes converge in 5-20 iterations
RATE_COST_TOL = 1e-6                    # relative cost decrease counted as stalled: the
                                        # prediction errors are noise-dominated far above this
RATE_STEP_ATOL = 1e-2                   # [scaled units] a step below 1 % of a typical value
                                        # changes nothing the fit's figures show
RATE_TRADE_OFF = -0.95                  # tau-d correlation below this: only their sum is seen
RATE_BOUND_FLOOR_S = 1e-3               # [s] "at its bound" is judged on at least 1 ms
RATE_FIXED_TOL = 1e-12                  # fixed values may sit on their bounds up to round-off
RATE_CACHE_CAPACITY = 8                 # crop-length problems kept: each holds a long MX graph
