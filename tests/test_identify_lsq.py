"""The identification's one bounded least-squares solver and its covariances (quadtune.identify.lsq)
against scipy and closed forms."""

import numpy as np
import pytest
from scipy.optimize import curve_fit, least_squares
from scipy.signal import lfilter

from quadtune.identify.lsq import (bread, cluster_sums, correlation_length, gauss_newton,
                                   newey_west, sandwich, stderr, white_covariance)


def _decay(seed=0, n=200):
    """y = a exp(-k t) + noise, a = 2, k = 3 (scaled unknowns of order 1)."""
    rng = np.random.default_rng(seed)
    t = np.linspace(0.0, 2.0, n)
    y = 2.0 * np.exp(-3.0 * t) + rng.normal(0.0, 0.01, n)

    def rj(x):
        e = np.exp(-x[1] * t)
        r = x[0] * e - y
        return r, np.column_stack([e, -x[0] * t * e])

    return t, y, rj


def test_unbounded_fit_matches_scipy_and_its_covariance():
    t, y, rj = _decay()
    sol = gauss_newton(rj, [1.0, 1.0], [-np.inf, -np.inf], [np.inf, np.inf])
    ref = least_squares(lambda x: rj(x)[0], [1.0, 1.0], xtol=1e-14, ftol=1e-14, gtol=1e-14)
    assert sol.converged and sol.iterations < 40
    np.testing.assert_allclose(sol.x, ref.x, rtol=1e-7)
    assert sol.cost == pytest.approx(ref.cost, rel=1e-9) and sol.cost < sol.cost_start
    _, pcov = curve_fit(lambda tt, a, k: a * np.exp(-k * tt), t, y, p0=[2.0, 3.0])
    cov = white_covariance(sol.jacobian, sol.residuals, t.size)
    np.testing.assert_allclose(stderr(cov), np.sqrt(np.diag(pcov)), rtol=1e-4)
    assert not sol.at_bound.any()
    status = sol.status()
    assert list(status) == ["iterations", "converged", "message", "cost_start", "cost_end"]


def test_active_bound_is_held_and_reported():
    _, _, rj = _decay()
    sol = gauss_newton(rj, [1.0, 1.0], [0.0, 0.0], [1.5, np.inf])     # a <= 1.5 < 2
    assert sol.converged
    assert sol.x[0] == pytest.approx(1.5) and sol.at_upper[0] and not sol.at_lower.any()
    # with a held at 1.5, k is the best rate for that amplitude
    ref = least_squares(lambda k: rj([1.5, k[0]])[0], [1.0])
    assert sol.x[1] == pytest.approx(ref.x[0], rel=1e-6)


def test_trial_residuals_give_the_same_iterates():
    _, _, rj = _decay(seed=3)
    a = gauss_newton(rj, [0.5, 5.0], [0.0, 0.0], [10.0, 10.0])
    b = gauss_newton(rj, [0.5, 5.0], [0.0, 0.0], [10.0, 10.0], residual=lambda x: rj(x)[0])
    np.testing.assert_array_equal(a.x, b.x)
    assert a.iterations == b.iterations and a.message == b.message


def test_iteration_limit_is_not_convergence():
    _, _, rj = _decay()
    sol = gauss_newton(rj, [0.1, 8.0], [0.0, 0.0], [10.0, 10.0], max_iter=1)
    assert sol.iterations == 1 and not sol.converged and "1 iterations" in sol.message


def test_sandwich_pieces_reduce_to_closed_forms():
    rng = np.random.default_rng(1)
    scores = rng.normal(size=(50, 3))
    np.testing.assert_allclose(newey_west(scores, 0), scores.T @ scores)
    lag1 = scores.T @ scores + 0.5 * (scores[1:].T @ scores[:-1] + scores[:-1].T @ scores[1:])
    np.testing.assert_allclose(newey_west(scores, 1), lag1)
    sums = cluster_sums(scores, np.array([0, 20, 35]))
    np.testing.assert_allclose(sums, [scores[:20].sum(0), scores[20:35].sum(0),
                                      scores[35:].sum(0)])
    jac = rng.normal(size=(50, 3))
    inv = bread(jac)
    np.testing.assert_allclose(sandwich(inv, jac.T @ jac), inv, atol=1e-12)


def test_correlation_length_sees_autocorrelation():
    rng = np.random.default_rng(2)
    white = rng.normal(size=(20000, 1))
    ar = lfilter([1.0], [1.0, -0.8], white, axis=0)   # AR(1): autocorrelation 0.8^lag
    assert correlation_length(white, 200) == 1
    assert correlation_length(ar, 200) == 14           # 0.8^14 = 0.044 < 0.05 < 0.8^13
    assert correlation_length(ar, 5) == 5              # capped


@pytest.mark.parametrize("bounds", [([-np.inf, -np.inf], [np.inf, np.inf]), ([0.0, 0.0], [1.5, 9.0])])
def test_nielsen_damping_on_normal_equations_reaches_the_same_minimum(bounds):
    _, _, rj = _decay(seed=4)
    lo, hi = bounds
    a = gauss_newton(rj, [0.5, 6.0], lo, hi, tol=1e-14, step_atol=1e-12)
    b = gauss_newton(rj, [0.5, 6.0], lo, hi, tol=1e-14, step_atol=1e-12, damping="nielsen",
                     normal_equations=True, residual=lambda x: rj(x)[0])
    assert a.converged and b.converged
    np.testing.assert_allclose(b.x, a.x, rtol=1e-8)
    np.testing.assert_array_equal(b.at_upper, a.at_upper)
    with pytest.raises(ValueError, match="damping"):
        gauss_newton(rj, [0.5, 6.0], lo, hi, damping="trust-region")
