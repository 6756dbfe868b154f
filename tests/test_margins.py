"""Loop margins at hover: the exact linearisation, the NLP's per-axis model, and trends."""

import math

import casadi as ca
import control
import numpy as np
import pytest

from quadtune.model import AXES, FCConfig, Gains, ModelOptions
from quadtune.tuning.margins import loop_margins, loop_transfer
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
    base = loop_margins(p, g, fc)["pitch"]
    assert base.stable and 30 < base.phase_margin_deg < 70
    slower = loop_margins(p.with_values(delay=0.012), g, fc)["pitch"]
    assert slower.phase_margin_deg < base.phase_margin_deg - 2
    assert slower.gain_margin_db < base.gain_margin_db
    hot = loop_margins(p, g.replace_axis("pitch", rate_p=3 * g.pitch.rate_p), fc)["pitch"]
    assert hot.crossover_hz > base.crossover_hz
    wild = loop_margins(p, g.replace_axis("pitch", angle_p=40.0), fc)["pitch"]
    assert not wild.stable


def test_roll_and_pitch_margins_equal_for_a_symmetric_vehicle(setup):
    p, g, fc = setup
    m = loop_margins(p, g, fc)
    assert m["roll"].phase_margin_deg == pytest.approx(m["pitch"].phase_margin_deg, abs=1e-6)
