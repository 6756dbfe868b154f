"""Loop margins at hover: the exact linearisation, the NLP's per-axis model, and trends."""

import math

import casadi as ca
import control
import numpy as np
import pytest

from quadtune.model import AXES, FCConfig, Gains, ModelOptions
from quadtune.tuning.margins import hover_loop_margins, loop_transfer
from quadtune.tuning.sensitivity import axis_sensitivity, torque_effectiveness


@pytest.fixture
def setup(paper_vehicle):
    p = paper_vehicle.physical_params().with_values(delay=0.0046, tau_motor=0.035)
    return p, Gains.from_dict(paper_vehicle.fc["gains"]), FCConfig.from_vehicle(paper_vehicle)


def test_per_axis_model_matches_exact_linearisation(setup):
    p, g, fc = setup
    dt = fc.dt
    omega = np.logspace(math.log10(2 * math.pi * 0.3), math.log10(0.95 * math.pi / dt), 120)
    approx = np.sqrt(np.asarray(ca.evalf(axis_sensitivity(
        ca.DM(p.to_vector()), ca.DM(g.to_vector()), ca.DM(torque_effectiveness(p, fc)),
        ca.DM(np.cos(omega * dt)), ca.DM(np.sin(omega * dt)), dt))).ravel())
    for i, axis in enumerate(AXES):
        lt = loop_transfer(p, g, fc, axis, ModelOptions(translation=False, delay_steps=3))
        exact = np.abs(1 + np.asarray(control.frequency_response(lt, omega).complex).ravel())
        assert np.max(np.abs(approx[i * 120:(i + 1) * 120] / exact - 1)) < 2e-3


def test_margin_trends(setup):
    p, g, fc = setup
    base = hover_loop_margins(p, g, fc)["pitch"]
    assert base.stable and 30 < base.phase_margin_deg < 70
    slower = hover_loop_margins(p.with_values(delay=0.012), g, fc)["pitch"]
    assert slower.phase_margin_deg < base.phase_margin_deg - 2
    assert slower.gain_margin_db < base.gain_margin_db
    hot = hover_loop_margins(p, g.replace_axis("pitch", rate_p=3 * g.pitch.rate_p), fc)["pitch"]
    assert hot.crossover_hz > base.crossover_hz
    wild = hover_loop_margins(p, g.replace_axis("pitch", angle_p=40.0), fc)["pitch"]
    assert not wild.stable


def test_roll_and_pitch_margins_equal_for_a_symmetric_vehicle(setup):
    p, g, fc = setup
    m = hover_loop_margins(p, g, fc)
    assert m["roll"].phase_margin_deg == pytest.approx(m["pitch"].phase_margin_deg, abs=1e-6)


# -- the margin reader against loops whose margins are known analytically -------------------

def _delayed_servo(w, k=10.0, a=2.0, delay=0.05):
    """L(jw) of K e^{-sT} / (s (s + a))."""
    s = 1j * w
    return k * np.exp(-s * delay) / (s * (s + a))


def test_margins_of_a_delayed_servo_loop():
    from scipy.optimize import brentq

    from quadtune.tuning.margins import margins_from_response

    k, a, delay = 10.0, 2.0, 0.05
    wc = math.sqrt((-a ** 2 + math.sqrt(a ** 4 + 4 * k ** 2)) / 2)   # |L(j wc)| = 1
    pm = 90.0 - math.degrees(math.atan(wc / a)) - math.degrees(wc * delay)
    w180 = brentq(lambda w: math.atan(w / a) + w * delay - math.pi / 2, 1e-3, 100.0)
    gm_db = 20 * math.log10(w180 * math.sqrt(w180 ** 2 + a ** 2) / k)
    omega = np.logspace(-1, 2, 3000)
    m = margins_from_response(omega, _delayed_servo(omega, k, a, delay))
    assert m.crossover_hz == pytest.approx(wc / (2 * math.pi), rel=1e-4)
    assert m.phase_margin_deg == pytest.approx(pm, abs=0.01)
    assert m.phase_crossover_hz == pytest.approx(w180 / (2 * math.pi), rel=1e-4)
    assert m.gain_margin_db == pytest.approx(gm_db, abs=0.01)


def test_conditionally_stable_loop_reads_the_highest_crossover():
    """L = K (s + 1)^2 e^{-sT} / s^3: phase -270 deg at low frequency, crossing -180 deg near
    1 rad/s with |L| >> 1 (a gain decrease, not a margin), the gain crossover near K."""
    from scipy.optimize import brentq

    from quadtune.tuning.margins import margins_from_response

    k, delay = 20.0, 0.01

    def lv(w):
        s = 1j * w
        return k * (s + 1) ** 2 * np.exp(-s * delay) / s ** 3

    def phase(w):  # continuous phase [rad]
        return -1.5 * math.pi + 2 * math.atan(w) - w * delay

    wc = brentq(lambda w: abs(lv(w)) - 1, 2.0, 1000.0)
    w180 = brentq(lambda w: phase(w) + math.pi, wc, 1000.0)   # the one above crossover
    omega = np.logspace(-2, 3, 4000)
    m = margins_from_response(omega, lv(omega))
    assert m.crossover_hz == pytest.approx(wc / (2 * math.pi), rel=1e-4)
    assert m.phase_margin_deg == pytest.approx(math.degrees(phase(wc) + math.pi), abs=0.01)
    assert m.phase_crossover_hz == pytest.approx(w180 / (2 * math.pi), rel=1e-4)
    assert m.gain_margin_db == pytest.approx(-20 * math.log10(abs(lv(w180))), abs=0.01)


def test_no_crossing_gives_infinite_margins():
    from quadtune.tuning.margins import margins_from_response

    omega = np.logspace(-1, 2, 500)
    m = margins_from_response(omega, 0.5 / (1j * omega + 1))
    assert math.isinf(m.phase_margin_deg) and math.isinf(m.gain_margin_db)
    assert math.isnan(m.crossover_hz) and math.isnan(m.phase_crossover_hz)


def test_discrete_loop_margins_match_the_analytic_ones():
    """A sampled integrator with a one-step delay, L(z) = K dt / (z (z - 1)): on the unit circle
    |L| = K dt / (2 sin(w dt / 2)) and arg L = -pi/2 - 3 w dt / 2, so the phase crosses -180 deg
    at w dt = pi / 3 (gain margin 1 / (K dt)) and the gain crosses 1 at 2 asin(K dt / 2)."""
    from quadtune.tuning.margins import margins_from_response

    dt, k = 0.002, 100.0
    omega = np.logspace(-1, math.log10(0.999 * math.pi / dt), 3000)
    lv = np.asarray(control.frequency_response(control.tf([k * dt], [1, -1, 0], dt), omega).complex).ravel()
    m = margins_from_response(omega, lv)
    wc = 2 * math.asin(k * dt / 2) / dt
    assert m.crossover_hz == pytest.approx(wc / (2 * math.pi), rel=1e-4)
    assert m.phase_margin_deg == pytest.approx(90 - math.degrees(1.5 * wc * dt), abs=0.01)
    assert m.phase_crossover_hz == pytest.approx(math.pi / 3 / dt / (2 * math.pi), rel=1e-4)
    assert m.gain_margin_db == pytest.approx(20 * math.log10(1 / (k * dt)), abs=0.01)


def test_the_margin_core_agrees_with_python_control():
    """L = K / (s (s + 1) (s + 2)), K = 2: the phase crosses -180 deg at sqrt(2) rad/s where
    |L| = K / 6, so the gain margin is 3 (9.54 dB); python-control's stability_margins reads the
    same margins and crossovers."""
    from quadtune.tuning.margins import margins_from_response

    loop = control.tf([2.0], [1.0, 3.0, 2.0, 0.0])
    gm, pm, _, wpc, wgc, _ = control.stability_margins(loop)
    assert gm == pytest.approx(3.0, rel=1e-9) and wpc == pytest.approx(math.sqrt(2), rel=1e-9)
    omega = np.logspace(-2, 2, 4000)
    m = margins_from_response(omega, np.asarray(control.frequency_response(loop, omega).complex))
    assert m.gain_margin_db == pytest.approx(20 * math.log10(gm), abs=1e-3)
    assert m.phase_margin_deg == pytest.approx(pm, abs=1e-3)
    assert m.crossover_hz == pytest.approx(wgc / (2 * math.pi), rel=1e-4)
    assert m.phase_crossover_hz == pytest.approx(wpc / (2 * math.pi), rel=1e-4)


@pytest.mark.filterwarnings("ignore::RuntimeWarning")   # python-control at the pole z = 1
def test_rate_loop_margins_agree_with_python_control():
    """A log's rate axis under P control, k b / (s (tau s + 1)) e^{-d s} sampled with a zero-order
    hold, built again with python-control: rate_loop_margins reads it with the one core."""
    from quadtune.tuning.rate_tune import PidGains, RateAxisPlant, rate_loop_margins

    plant, rate_hz = RateAxisPlant(b=20000.0, tau=0.02, d=0.003, k=1.0), 2000.0
    pid = PidGains(kp=0.6, ki=0.0, kd=0.0)
    ts = 1 / rate_hz
    sampled = control.sample_system(control.tf([plant.gain], [plant.tau, 1.0, 0.0]), ts, "zoh")
    delay = control.tf([1.0], [1.0] + [0.0] * int(round(plant.d / ts)), ts)
    gm, pm, _, wpc, wgc, _ = control.stability_margins(pid.kp * sampled * delay, method="poly")
    m = rate_loop_margins(plant, pid, rate_hz)
    assert m.phase_margin_deg == pytest.approx(pm, abs=0.1)
    assert m.gain_margin_db == pytest.approx(20 * math.log10(gm), abs=0.05)
    assert m.crossover_hz == pytest.approx(wgc / (2 * math.pi), rel=5e-3)
    assert m.phase_crossover_hz == pytest.approx(wpc / (2 * math.pi), rel=5e-3)


def test_the_two_entry_points_have_their_own_names():
    from quadtune.tuning import margins, rate_tune

    assert not hasattr(margins, "loop_margins")
    assert not hasattr(rate_tune, "loop_margins")


def test_loop_margins_read_their_response_with_the_one_reader(setup):
    """hover_loop_margins equals margins_from_response on its own grid and loop transfer."""
    from quadtune.tuning.margins import frequency_grid, loop_response, margins_from_response

    p, g, fc = setup
    m = hover_loop_margins(p, g, fc)["pitch"]
    omega = frequency_grid(fc)
    r = margins_from_response(omega, loop_response(loop_transfer(p, g, fc, "pitch"), omega))
    # hover_loop_margins evaluates L from the discrete linearisation directly, loop_response through
    # python-control's state space: the same response to round-off
    assert (m.phase_margin_deg, m.gain_margin_db, m.crossover_hz, m.phase_crossover_hz) == (
        pytest.approx((r.phase_margin_deg, r.gain_margin_db, r.crossover_hz, r.phase_crossover_hz),
                      rel=1e-9))
    assert 0 < m.crossover_hz < m.phase_crossover_hz < fc.loop_rate_hz / 2


def test_discrete_responses_solve_each_frequency_exactly():
    """The column-by-column back substitution through the Schur form equals a dense solve of
    (z I - A) x = b at every point, for each input/output pair, on a non-normal system."""
    from quadtune.tuning.margins import _discrete_responses

    rng = np.random.default_rng(3)
    n = 12
    a = 0.9 * np.diag(rng.uniform(-1, 1, n)) + np.triu(rng.normal(0, 0.5, (n, n)), 1)
    a = (q := np.linalg.qr(rng.normal(size=(n, n)))[0]) @ a @ q.T   # not triangular any more
    b, c, d = rng.normal(size=(n, 3)), rng.normal(size=(3, n)), rng.normal(size=3)
    z = np.exp(1j * np.linspace(0.01, np.pi, 200))
    got = _discrete_responses(a, b, c, d, z)
    want = np.array([[c[i] @ np.linalg.solve(zk * np.eye(n) - a, b[:, i]) + d[i] for zk in z]
                     for i in range(3)])
    assert got.shape == (3, z.size)
    assert np.allclose(got, want, rtol=1e-10, atol=1e-12 * np.abs(want).max())
