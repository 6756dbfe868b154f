"""Named numerical defaults of the experiment design (``quadtune plan``, ``quadtune check``).

Every value of :mod:`quadtune.identify.design`, :mod:`quadtune.identify.plan` and
:mod:`quadtune.identify.check` is here, each with the reason for it.
"""

from __future__ import annotations

__all__ = [
    "CANDIDATE_S", "LEAD_IN_S", "RAMP_S", "HOLD_TIMES_S", "PULSE_HOLD_TIMES_S",
    "PAIR_HOLD_TIMES_S", "MULTISINE_BANDS_HZ", "MULTISINE_TAPER_S", "SETTLE_S",
    "CMD_RANGE", "ANGLE_RANGE_DEG", "AMPLITUDE_MARGIN", "AMPLITUDE_BISECTIONS",
    "AMPLITUDE_MIN_DEG", "PLAN_MIN_DURATION_S", "PLAN_MAX_DURATION_S", "SEPARABILITY_PARAMETERS",
    "SEPARABILITY_VIF", "CHECK_CORRELATION", "SUGGESTION_S", "MEASUREMENTS", "IPOPT_OPTIONS",
    "RELAXATION_FLOOR", "EXCHANGE_ROUNDS",
]

# --------------------------------------------------------------------------------------------
# The family of manoeuvres (identify/design.py)
# --------------------------------------------------------------------------------------------
CANDIDATE_S = 2.0
"""Length of one manoeuvre with its settling [s]: one chunk of the fit's compiled function
(1000 periods at 500 Hz), and long enough for the paper's FC (angle P 5/s) to settle after a
0.7 s doublet, so that the information of consecutive manoeuvres adds up."""
LEAD_IN_S = 0.5
"""Rest at the start of a programme [s]: the stand settles and the fit's start state (at rest,
the first angles and thrusts) holds."""
RAMP_S = 0.03
"""Raised-cosine edge of every step [s]: a setpoint the FC can follow without an infinite rate
setpoint, still much faster than the motors (tau ~ 30 ms) so that a step shows their lag."""
SETTLE_S = 0.5
"""Least rest after a manoeuvre's last edge [s]: the angle loop's time constant (1 / angle P)
is 0.2-0.3 s."""
HOLD_TIMES_S = (0.08, 0.15, 0.3, 0.6)
"""Half-periods of the doublets [s]: from near the motors' bandwidth (0.08 s shows lag and delay)
to the angle loop's settling (0.6 s shows the inertia at low frequency)."""
PULSE_HOLD_TIMES_S = (0.3, 0.9)
"""Hold times of the pulses (a step and back, the paper's manoeuvre in short) [s]."""
PAIR_HOLD_TIMES_S = (0.15, 0.4)
"""Half-periods of the doublets on two axes at once [s]: the rotational coupling terms of eqs
(14)-(16) (products of two rates) need two axes moving together."""
MULTISINE_BANDS_HZ = ((0.5, 3.0), (2.0, 8.0))
"""Frequency bands of the multisines [Hz] (harmonics of 0.5 Hz, Schroeder phases): below and
around the closed loop's bandwidth (a few Hz)."""
MULTISINE_TAPER_S = 0.15
"""Cosine taper at each end of a multisine [s]: it starts and ends at rest."""

# --------------------------------------------------------------------------------------------
# Limits on the stand
# --------------------------------------------------------------------------------------------
CMD_RANGE = (0.05, 0.95)
"""Motor commands a plan keeps inside (0 = idle, 1 = full): a saturated motor carries no
information about the plant's dynamics (its thrust no longer follows the command), and ESCs
stall below idle; 5 % either side is room for the motor curve's uncertainty."""
ANGLE_RANGE_DEG = (20.0, 20.0, 20.0)
"""Largest |roll|, |pitch|, |yaw| [deg] of a plan: the servo platform's travel and the range
where the paper's small-angle rotational model (eqs 14-16) holds; the paper's own steps reach
12 deg."""
AMPLITUDE_MARGIN = 0.8
"""Share of the largest amplitude that stays inside the limits on the nominal model that a plan
uses: the real vehicle's inertia, motor lag and delay differ from the file's by tens of per
cent (the emulated one by up to 17 % in lag), and its peaks with them."""
AMPLITUDE_BISECTIONS = 12
"""Bisection steps of the largest amplitude within the limits: 12 halvings of 20 deg leave
0.005 deg."""
AMPLITUDE_MIN_DEG = 0.2
"""Smallest useful amplitude [deg]: twice the encoder's noise (SIGMA_DEG); a manoeuvre that
cannot reach it within the limits is dropped."""
PLAN_MIN_DURATION_S = 6.0
"""Shortest programme [s]: a lead-in, one manoeuvre to fit and one to validate."""
PLAN_MAX_DURATION_S = 600.0
"""Longest programme [s]: ten minutes of stand time; beyond it split the session."""

# --------------------------------------------------------------------------------------------
# Identifiability
# --------------------------------------------------------------------------------------------
SEPARABILITY_PARAMETERS = ("ixx", "iyy", "izz", "c_m", "tau_motor", "delay")
"""The vehicle's unknowns that the separability analysis examines beside the free ones: what a
vehicle file estimates rather than measures (inertia from formulas or CAD, the propellers'
C_M, the motors' lag and delay). The stand's own calibration (per-motor gain and offset, the
TEMA factor) is measured when the stand is calibrated."""
SEPARABILITY_VIF = 100.0
"""Variance inflation (``cov_jj * F_jj``, 1 / (1 - R^2) of a parameter on the others) beyond
which a parameter counts as not separable: even with every manoeuvre of the family its interval
is ten times wider than if the others were known (multiple correlation above 0.995)."""
CHECK_CORRELATION = 0.85
"""|predicted correlation| from which ``quadtune check`` names a pair as weak. The fit warns from
0.9 (``CORRELATION_WARNING``) on its own estimate of the correlation, which scatters by about
0.05 between noise realisations of one manoeuvre (-0.91 to -0.99 over 10 emulated chirps whose
predicted correlation is -0.88): a pair predicted above 0.85 is one the fit may flag."""
SUGGESTION_S = 10.0
"""Length of the recording ``quadtune check`` proposes to add [s]: one short stand session, its
manoeuvre repeated."""
MEASUREMENTS = {
    "c_m": ("a torque cell under one motor (reaction torque per thrust; an RCbenchmark / Tyto "
            "stand export through `quadtune import` gives c_m_m), then --fix c_m=VALUE", 0.02),
    "izz": ("a trifilar pendulum of the vehicle about its z axis (yaw inertia)", 0.02),
    "ixx": ("a bifilar or compound pendulum of the vehicle about its x axis", 0.02),
    "iyy": ("a bifilar or compound pendulum of the vehicle about its y axis", 0.02),
    "tau_motor": ("a thrust step of one motor on a load cell logged faster than the FC loop "
                  "and unfiltered (motor lag)", 0.05),
    "delay": ("ESC telemetry or an optical RPM probe timestamped against the FC's command "
              "(command-to-thrust delay)", 0.1),
}
"""Measurements besides the stand, by the parameter each one measures directly: what to do, and
its relative accuracy (a share of the nominal value; for the delay of a 5 ms typical value).
A parameter the stand cannot separate gets the one of these that separates it best."""

# --------------------------------------------------------------------------------------------
# The optimisation (identify/design.py)
# --------------------------------------------------------------------------------------------
IPOPT_OPTIONS = {"ipopt.print_level": 0, "print_time": False, "ipopt.tol": 1e-9,
                 "ipopt.max_iter": 200, "ipopt.sb": "yes"}
"""IPOPT on the relaxed design (a few dozen time shares): quiet, tight (the problem is small and
smooth), 200 iterations (it converges in 10-40)."""
RELAXATION_FLOOR = 1e-6
"""Regularisation of the relaxed information [scaled units] so that log det is finite at a
start that leaves a parameter unseen: far below the information of any useful design."""
EXCHANGE_ROUNDS = 50
"""Most rounds of the exchange that turns the relaxed design into whole manoeuvres (each round
swaps one; it stops when no swap improves, after a few)."""
