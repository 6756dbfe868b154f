"""The paper's verification (Figs 10-13), equilibria, and the two rotational forms."""

import math

import casadi as ca
import numpy as np
import pytest

from quadtune.model import ModelOptions, Plant
from quadtune.model import dynamics as dyn
from quadtune.stand.simulate import MANOEUVRES, simulate_manoeuvre

ROLL, PITCH, YAW = 6, 7, 8


def test_hover_is_an_equilibrium(paper_vehicle):
    p = paper_vehicle.physical_params()
    for form in ("paper", "newton_euler"):
        xs = Plant(ModelOptions(rotational=form)).simulate(p, np.tile(p.hover_thrust(), (1000, 1)))
        assert np.abs(xs).max(axis=0)[:12].max() < 1e-12
        assert np.allclose(xs[:, 12:], p.hover_thrust(), atol=1e-12)


def test_climb_keeps_angles_exactly_zero(paper_vehicle):
    res = simulate_manoeuvre(paper_vehicle, "climb", 2.0)
    for name in ("roll", "pitch", "yaw", "p", "q", "r"):
        assert np.all(res[name] == 0.0), name
    assert res["z"][-1] < -0.5  # NED: climbing is negative z
    assert np.all(np.diff(res["z"]) <= 1e-15)
    assert np.all(res["x"] == 0) and np.all(res["y"] == 0)


@pytest.mark.parametrize("name, axis, sign", [
    ("roll-left", "roll", -1), ("roll-right", "roll", 1),
    ("pitch-forward", "pitch", -1), ("pitch-back", "pitch", 1),
    ("yaw-left", "yaw", -1), ("yaw-right", "yaw", 1),
])
def test_manoeuvre_signs_figs_11_to_13(paper_vehicle, name, axis, sign):
    res = simulate_manoeuvre(paper_vehicle, name, 1.0)
    assert sign * res[axis][-1] > 0.1  # degrees, clearly moved the right way
    for other in {"roll", "pitch", "yaw"} - {axis}:
        assert np.abs(res[other]).max() < 1e-9 * abs(res[axis][-1]) + 1e-12, other


def test_roll_left_raises_m1_m4(paper_vehicle):
    from quadtune.stand.simulate import manoeuvre_targets

    hover = paper_vehicle.physical_params().hover_thrust()
    d = manoeuvre_targets(paper_vehicle, "roll-left") - hover
    assert d[0] > 0 and d[3] > 0 and d[1] < 0 and d[2] < 0
    assert abs(d.sum()) < 1e-12


def test_every_manoeuvre_named():
    assert set(MANOEUVRES) == {"hover", "climb", "roll-left", "roll-right", "pitch-forward",
                               "pitch-back", "yaw-left", "yaw-right"}


def _rhs(form):
    x = ca.SX.sym("x", 12)
    t = ca.SX.sym("t", 4)
    p = ca.SX.sym("p", len(dyn.PARAM_NAMES))
    return ca.Function("f", [x, t, p], [dyn.rigid_body_rhs(x, t, dyn.ParamView(p), form)])


def test_forms_agree_at_small_angles(paper_vehicle):
    p = paper_vehicle.physical_params().to_vector()
    f_paper, f_ne = _rhs("paper"), _rhs("newton_euler")
    rng = np.random.default_rng(1)
    for scale in (1e-2, 1e-3):
        x = np.zeros(12)
        x[6:12] = rng.normal(scale=scale, size=6)
        t = 3.25 + rng.normal(scale=0.3, size=4)
        a = np.asarray(f_paper(x, t, p)).ravel()
        b = np.asarray(f_ne(x, t, p)).ravel()
        accel = np.abs(a[9:12]).max()
        # the difference is second order in the angles and rates
        assert np.abs(a - b)[6:12].max() < 10 * scale**2 * max(1.0, accel)
    # and they differ at large angles (the full kinematics matter)
    x = np.zeros(12)
    x[6:12] = [0.6, 0.5, 0.0, 1.0, 2.0, 1.5]
    t = np.full(4, 3.25)
    assert np.abs(np.asarray(f_paper(x, t, p) - f_ne(x, t, p))).max() > 0.1


def test_gyroscopic_term_signs(paper_vehicle):
    """Eqs (14)-(15): phi'' gets -J theta' Omega / Ixx, theta'' gets +J phi' Omega / Iyy."""
    p = paper_vehicle.physical_params()
    pv = p.to_vector()
    f = _rhs("paper")
    t = p.hover_thrust() + np.array([0.3, -0.3, 0.3, -0.3])  # CW motors (1, 3) faster
    w = np.sqrt(t / p.k_thrust)
    omega = -np.dot(p.spins, w)  # > 0: net rotor spin about body +z
    assert omega > 0
    x = np.zeros(12)
    x[10] = 0.5  # theta' only
    xdot = np.asarray(f(x, t, pv)).ravel()
    assert xdot[9] == pytest.approx(-p.j_rotor * 0.5 * omega / p.inertia[0, 0], rel=1e-5)
    x = np.zeros(12)
    x[9] = 0.5  # phi' only
    xdot = np.asarray(f(x, t, pv)).ravel()
    assert xdot[10] == pytest.approx(p.j_rotor * 0.5 * omega / p.inertia[1, 1], rel=1e-5)


def test_eq8_typo_not_reproduced(paper_vehicle):
    """y'' from the third column of R (NOTES.md), not the paper's eq. (8)."""
    p = paper_vehicle.physical_params()
    f = _rhs("paper")
    phi, theta, psi = 0.1, 0.2, 0.3
    x = np.zeros(12)
    x[6:9] = phi, theta, psi
    t = np.full(4, 3.0)
    u = t.sum()
    ydd = float(f(x, t, p.to_vector())[4])
    expected = -u / p.mass * (math.sin(psi) * math.sin(theta) * math.cos(phi)
                              - math.cos(psi) * math.sin(phi))
    assert ydd == pytest.approx(expected, rel=1e-12)


def test_tema_function_constant_and_ramp():
    f = dyn.tema_function(1)
    s = ca.DM([2.0, 2.0, 2.0])
    for _ in range(50):
        s, y = f(s, 2.0, 0.3)
    assert float(y) == pytest.approx(2.0)
    # a ramp is followed with zero steady lag (TEMA is exact for polynomials up to degree 2)
    s = ca.DM.zeros(3)
    for k in range(400):
        s, y = f(s, float(k), 0.2)
    assert float(y) == pytest.approx(399.0, abs=1e-6)
