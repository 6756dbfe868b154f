"""Named numerical defaults of the tuning: one table, each value with the reason for it.

Changing a value here changes the tuner's answers (gains.json, result.json): do so deliberately.
"""

from __future__ import annotations

from quadtune.firmware.defaults import DEFAULT_FIRMWARES as _FIRMWARE_DEFAULTS

__all__ = [
    "TRUST_FACTOR", "RATE_I_MIN_FRACTION", "DE_MAXITER", "DE_POPSIZE", "DE_TOL", "MAX_ITER",
    "MAX_ITER_LIMIT", "FEASIBILITY_TIGHTEN", "FEASIBILITY_MAX_ITER", "DE_MAXITER_LIMIT", "MULTISTART_LIMIT",
    "SEED_LIMIT", "PAYLOAD_RANGE_MAX_N",
    "AXIS_WEIGHT_MAX", "DISTURBANCE_MAX_NM",
    "TIGHTEN_ROUNDS", "TIGHTEN_STEP", "MS_TIGHTEN", "SCREEN", "RANDOM_START_RANGE",
    "START_AGREEMENT_RTOL",
    "PULL_BACK_STEPS", "IMPROVEMENT_TOL", "HOLD_S", "CHANGE_DEG", "MOVE_DEG", "REFERENCE_LEAD_S",
    "MIN_REFERENCE_SCALE_DEG", "RATE_NORM_MIN", "CMD_TOL", "OVERSHOOT_TOL_PCT",
    "HEADROOM_SHORTFALL_MIN", "OVERSHOOT_SHORTFALL_MIN", "SETTLE_BAND", "TYPICAL_GAIN",
    "RATE_GAIN_GUESS", "RATE_P_GUESS", "PENALTY", "SMOOTH_MAX_BETA", "SENS_MIN_BETA",
    "SMOOTH_ABS_EPS", "SETTLE_EPS", "NLP_FREQUENCIES", "NLP_FREQ_MIN_HZ", "NLP_NYQUIST_FRACTION",
    "SUBSAMPLE", "IPOPT_OPTIONS", "SIMC_EXTRA_PERIODS", "SIMC_TAU_C_FACTOR", "SIMC_YAW_DETUNE",
    "SIMC_ANGLE_SEPARATION", "MARGIN_FREQUENCIES", "BODE_FREQUENCIES", "OMEGA_MIN_RAD_S",
    "NYQUIST_FRACTION", "DISK_MARGIN_STRIDE", "STABLE_TOL", "DEFAULT_FIRMWARES", "FLOWN_RTOL",
    "PAYLOAD_GRID", "PAYLOAD_ROUNDS", "PAYLOAD_OBJECTIVE_RTOL", "SAFE_PAYLOAD_TOL_KG",
    "SAFE_PAYLOAD_MAX_KG", "STEADY_FROM", "FAMILY_SCREEN_RTOL", "FAMILY_MAX_ITER",
    "FAMILY_INFEASIBLE_TOL", "FAMILY_GIVE_UP_ITER", "MAX_D_NOISE_GROWTH", "D_NOISE_FLOOR_PCT",
    "D_NOISE_BANDS", "D_NOISE_CROSSOVER_FACTOR", "D_NOISE_TOL",
]

# -- the D-term noise (stand: tuning/d_noise.py; flight log: tuning/rate_tune.py) ------------
MAX_D_NOISE_GROWTH = 0.20       # D noise at the motors may grow by 20 % over the current gains'
D_NOISE_FLOOR_PCT = 1.0         # [% of the command range, rms] always allowed: a motor moved by
#                                 less than 1 % rms is not heated or heard (a 5" racer's motors
#                                 carry several % from vibration), so D's lag is not worth keeping
D_NOISE_BANDS = 32              # frequency bands of the NLP's noise sum (the PT1 per band centre)
D_NOISE_CROSSOVER_FACTOR = 2.0  # the noise counts above twice the fastest loop crossover: below,
#                                 the gyro follows the loop's own settling, which D acts on by design
D_NOISE_TOL = 1e-6              # the check's relative tolerance: the NLP's row is the same sum

# -- the spec's defaults --------------------------------------------------------------------
TRUST_FACTOR = 4.0          # gains stay within [current / 4, current x 4]: the fitted model is trusted that far
RATE_I_MIN_FRACTION = 0.5   # steps do not measure disturbance rejection: keep half the integral action
DE_MAXITER = 12             # the baseline's generations: enough to show where DE stands in seconds
MAX_ITER = 150              # IPOPT iterations per start; converged runs take 20-80
MAX_ITER_LIMIT = 5000       # most a spec may ask for: 30x the default, converged runs take 20-80
DE_MAXITER_LIMIT = 1000     # most DE generations: ~12 s each 100 on 2 cores, the 0.5 % match takes ~300
MULTISTART_LIMIT = 32       # most random starts: each is an IPOPT solve, the benchmarks need 0-1
SEED_LIMIT = 2 ** 32 - 1    # numpy's seed range of one 32-bit word
PAYLOAD_RANGE_MAX_N = 25    # most samples of payload_range_kg: each is a scenario (cost ~linear in them)
AXIS_WEIGHT_MAX = 1000.0    # a larger factor between axes is a typing error, not a priority
DISTURBANCE_MAX_NM = 1000.0  # torque step per axis [N m]: beyond any multirotor's motors
DE_POPSIZE = 10             # per variable; matched quadtune's objective sooner than scipy's 15 (README)
DE_TOL = 1e-8               # effectively off: the baseline runs its full maxiter

# -- search: starts, tightening, pull-back ------------------------------------------------------
TIGHTEN_ROUNDS = 3          # re-solves with tightened bounds when the hard-model check fails; 1-2 suffice in practice
TIGHTEN_STEP = 0.002        # added to a headroom/overshoot shortfall, so the re-solve clears it rather than touches it
MS_TIGHTEN = 0.97           # factor on the allowed peak sensitivity per round when a margin check fails
SCREEN = 32                 # log-uniform samples screened for each random start (cheap, one evaluation each)
RANDOM_START_RANGE = (0.25, 3.0)  # random starts within these factors of the current gains (inside the bounds)
START_AGREEMENT_RTOL = 0.005  # the two informed starts converged to within 0.5 % of each other
                              # (DE's match criterion): one optimum, the random starts are not run
FEASIBILITY_TIGHTEN = {"headroom": 0.005, "overshoot": 0.005, "ms": 0.97}
"""The bounds of the feasibility search (phase one from unsafe gains) tightened by this (half a
percent of command and of overshoot, 3 % of the peak sensitivity): its answer lies inside the
constraints, where the hard model's check holds too, not on their edge."""
FEASIBILITY_MAX_ITER = 300
"""IPOPT iterations of the feasibility search: the elastic problem of the racer from unsafe
gains converges in 60-90; its own budget, as a spec's max_iter may be set low for speed."""
FAMILY_MAX_ITER = 25        # IPOPT iterations of a family's re-solve from the physical optimum: on the
                            # racer and paper_x the files' gains and box costs are those of 150
                            # iterations within 0.1 % (PX4 on the racer: 1.790 against 1.788)
FAMILY_INFEASIBLE_TOL = 1e-2  # a family's capped re-solve ending further outside a smooth constraint
                            # (IPOPT's acceptable_constr_viol_tol) found no point of the box that meets
                            # them: no re-solve with tightened bounds, which move the target further
                            # away (on the racer the violation grew 4-10x in three rounds)
FAMILY_GIVE_UP_ITER = 3     # a family's re-solve stops once IPOPT's objective has stayed above what its
                            # file must beat (the screen's) for 3 iterations in a row outside the smooth
                            # constraints: ArduPilot's box on paper_x and the benchmark after 6 of 25
                            # iterations (its capped end is 1.6x the current gains'); no iterate of a
                            # family's solve that passed (paper_x, benchmark, racer) ever did so
FAMILY_SCREEN_RTOL = 0.02   # a family's candidate is checked on the hard model only when its smooth
                            # objective is within 2 % of beating the current gains' (the smooth and
                            # hard objectives agree within 0.02 %: CASADI-NOTES)
PULL_BACK_STEPS = (1.0, 0.8, 0.6, 0.4, 0.2)  # fractions of a candidate's step tried until every check passes
IMPROVEMENT_TOL = 1e-3      # a proposal must beat the current gains by 0.1 % to count as an improvement
PENALTY = 100.0             # per unit of constraint violation in the derivative-free objective: dominates the cost

# -- payload interval and the largest safe payload ------------------------------------------------
PAYLOAD_GRID = 11           # evenly spaced payloads of the interval checked on the hard model (ends included)
PAYLOAD_ROUNDS = 2          # re-solves with scenarios added at the worst checked payloads (one per offset
                            # that fails, so a box's corners join together): each one new NLP shape
PAYLOAD_OBJECTIVE_RTOL = 0.01  # a checked payload whose objective is 1 % above the solved worst case is added too
SAFE_PAYLOAD_TOL_KG = 0.005    # bisection of the largest safe payload to 5 g: below a scale's reading of a payload
SAFE_PAYLOAD_MAX_KG = 100.0    # the bisection's search ceiling [kg], before the lift check cuts it to what hovers

# -- references and the objective -----------------------------------------------------------
HOLD_S = 0.05               # a reference holding still this long [s] restarts the ITAE clock when it moves
CHANGE_DEG = 0.01           # a reference sample differing by more [deg] is a change (recording noise is below)
MOVE_DEG = 0.05             # a recording's desired angles move when they leave their start by this much [deg]
REFERENCE_LEAD_S = 0.25     # kept before a recording's first move [s]: the response starts from rest
MIN_REFERENCE_SCALE_DEG = 1.0  # an axis' error normaliser is at least 1 deg: small axes do not dominate
RATE_NORM_MIN = 1e-6        # floor of the rate-error normaliser (angle P) [1/s]: no division by zero

# -- checks on the hard model -----------------------------------------------------------------
CMD_TOL = 1e-6              # motor command tolerance of the saturation check (round-off of the clip)
OVERSHOOT_TOL_PCT = 0.05    # overshoot tolerance [percentage points]: the NLP's smooth max lands on the bound
HEADROOM_SHORTFALL_MIN = 1e-6   # smaller headroom shortfalls are the check's tolerance, not a miss
OVERSHOOT_SHORTFALL_MIN = 5e-4  # smaller overshoot shortfalls [fraction] are within OVERSHOOT_TOL_PCT
SETTLE_BAND = 0.02          # settling: within 2 % of the step (the textbook band)

# -- the paper's Tables 6-7 on the step responses ----------------------------------------------
STEADY_FROM = 2 / 3         # the steady part of a step starts after this fraction of its window: the
                            # steps settle within the first half, so the last third shows what is left

# -- the NLP ------------------------------------------------------------------------------------
TYPICAL_GAIN = {"angle_p": 4.0, "d_cutoff_hz": 50.0}  # scale of a gain whose current value is 0
RATE_GAIN_GUESS = {"rate_i": 1.0, "rate_d": 0.02, "rate_ff": 0.1}  # x rate_p: scale of a zero rate gain
RATE_P_GUESS = 0.5          # scale of a zero rate P [N m s/rad]
SMOOTH_MAX_BETA = 500.0     # log-sum-exp sharpness of the constraint maxima: conservative by log(n)/500
SENS_MIN_BETA = 200.0       # sharpness of the smooth minimum of |1 + L|^2 over the frequency grid
SMOOTH_ABS_EPS = 1e-6       # |x| ~ sqrt(x^2 + eps): differentiable at zero error
SETTLE_EPS = 1e-8           # the same for the settling band's |y/r - 1|
NLP_FREQUENCIES = 40        # frequency grid of the NLP's sensitivity bound (the exact check uses more)
NLP_FREQ_MIN_HZ = 0.3       # its lowest frequency [Hz]: below, the loops' gain is far above 1
NLP_NYQUIST_FRACTION = 0.95  # its highest frequency, a fraction of Nyquist
SUBSAMPLE = 10              # every 10th sample enters the time-domain constraints (50 Hz at 500 Hz)
IPOPT_OPTIONS = {
    "ipopt.hessian_approximation": "limited-memory",  # an exact Hessian of the rollouts costs 10x more
    "ipopt.tol": 1e-5, "ipopt.acceptable_tol": 1e-4,  # gains to ~4 digits: well below the model's accuracy
    "ipopt.acceptable_iter": 3,
    "ipopt.print_level": 0, "print_time": False, "ipopt.sb": "yes",  # silent
}

# -- the classical rule (SIMC) ----------------------------------------------------------------
SIMC_EXTRA_PERIODS = 1.5    # FC periods added to the transport delay (sample and hold, computation)
SIMC_TAU_C_FACTOR = 1.5     # closed-loop time constant in units of max(delay, motor lag): SIMC's robust choice
SIMC_YAW_DETUNE = 4.0       # yaw's closed-loop time constant is 4x slower: its authority is small
SIMC_ANGLE_SEPARATION = 3.0  # the angle loop 3x slower than the rate loop (cascade separation)

# -- margins ----------------------------------------------------------------------------------------
MARGIN_FREQUENCIES = 1200   # log grid of the margin checks: crossings interpolated to well below 0.1 deg
BODE_FREQUENCIES = 3000     # log grid of bode.csv (the report's figures)
OMEGA_MIN_RAD_S = 0.1       # lowest frequency [rad/s]: below every crossover of a multicopter's loops
NYQUIST_FRACTION = 0.999    # highest frequency, a fraction of Nyquist (the response is periodic beyond)
DISK_MARGIN_STRIDE = 10     # every 10th frequency for the disk margin (it is reported, not checked)
STABLE_TOL = 1e-9           # eigenvalues within 1 - 1e-9 of the unit circle count as stable

# -- the written parameter files --------------------------------------------------------------------
# without a target firmware: one file per family, at the firmware room's default versions
DEFAULT_FIRMWARES = _FIRMWARE_DEFAULTS
FLOWN_RTOL = 1e-5           # a file whose gains are within 1e-5 of the proposal flies the proposal:
                            # 6 significant digits (PX4/ArduPilot files) round by <= 5e-6; not checked again
