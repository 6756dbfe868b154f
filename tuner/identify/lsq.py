"""The one bounded least-squares solver of the identification, and its standard errors.

:func:`gauss_newton` minimises ``0.5 ||r(x)||^2`` subject to ``lo <= x <= hi`` by Gauss-Newton
steps with Levenberg-Marquardt damping (Marquardt's diagonal scaling): each step solves the
damped, bounded linear least-squares problem

    min ||J s + r||^2 + lam ||diag(sqrt(diag(J^T J))) s||^2,   lo - x <= s <= hi - x

by bounded-variable least squares (:func:`scipy.optimize.lsq_linear`, ``bvls``), so a variable
at a bound whose gradient points outwards simply stays there. With Marquardt's rule (the stand
fits) a step is accepted when it does not raise the cost (``lam`` then falls a decade), else
``lam`` rises a decade and the step is solved again; with Nielsen's rule (the rate fit) ``lam``
follows the ratio of actual to predicted decrease. The closed-loop, open-loop and rate-loop fits
all use it on parameters scaled by typical values (order 1).

The covariance helpers return the white-noise estimate ``s^2 (J^T J)^-1`` and sandwich
estimates ``B M B`` (``B = (J^T J)^-1``) with the meat ``M`` from per-sample scores: Newey-West
(Bartlett weights) for autocorrelated residuals, or sums over independent clusters (windows).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from scipy.linalg import cho_factor, solve_triangular
from scipy.optimize import lsq_linear

from quadtune.identify import defaults as D

__all__ = ["LsqResult", "gauss_newton", "bread", "white_covariance", "sandwich", "newey_west",
           "cluster_sums", "correlation_length", "stderr", "correlation", "scaled_condition"]


@dataclass(frozen=True, kw_only=True)
class LsqResult:
    """What :func:`gauss_newton` found.

    Attributes
    ----------
    x : numpy.ndarray
        Solution (scaled units of the problem).
    residuals : numpy.ndarray
        Residuals at ``x``.
    jacobian : numpy.ndarray
        Jacobian of the residuals at ``x`` (rows: residuals, columns: ``x``).
    cost, cost_start : float
        ``0.5 ||r||^2`` at ``x`` and at the start.
    iterations : int
        Gauss-Newton iterations taken.
    converged : bool
        Whether a stopping test was met (else the iteration limit or a stuck step ended it).
    message : str
        Why it stopped.
    at_lower, at_upper : numpy.ndarray of bool
        Variables within :data:`~quadtune.identify.defaults.BOUND_TOL` (relative) of their
        lower / upper bound.
    """

    x: np.ndarray
    residuals: np.ndarray
    jacobian: np.ndarray
    cost: float
    cost_start: float
    iterations: int
    converged: bool
    message: str
    at_lower: np.ndarray
    at_upper: np.ndarray

    @property
    def at_bound(self) -> np.ndarray:
        """Variables at either bound (bool per variable)."""
        return self.at_lower | self.at_upper

    def status(self) -> dict:
        """JSON-ready solver status: iterations, converged, message, cost_start, cost_end."""
        return {"iterations": self.iterations, "converged": self.converged,
                "message": self.message, "cost_start": self.cost_start, "cost_end": self.cost}


def _step_augmented(jac, r, lam, diag, lower, upper):
    """The damped, bounded step from the augmented system ``[J; sqrt(lam D)] s = [-r; 0]``."""
    a = np.vstack([jac, np.diag(np.sqrt(lam * diag))])
    b = -np.concatenate([r, np.zeros(jac.shape[1])])
    return lsq_linear(a, b, bounds=(lower, upper), method="bvls").x


def _step_normal(jtj, grad, lam, diag, lower, upper):
    """The same step from the normal equations: ``A = J^T J + lam D = L L^T`` and
    ``min ||L^T s + L^-1 J^T r||`` (k by k, for tall Jacobians; equal up to round-off)."""
    chol = cho_factor(jtj + lam * np.diag(diag), lower=True)[0]
    low = np.tril(chol)
    c = solve_triangular(low, grad, lower=True)
    return lsq_linear(low.T, -c, bounds=(lower, upper), method="bvls").x


def gauss_newton(rj: Callable, x0, lo, hi, *, max_iter: int = D.MAX_ITER,
                 tol: float = D.GN_COST_TOL, step_atol: float = D.GN_STEP_ATOL,
                 step_rtol: float = D.GN_STEP_RTOL, residual: Callable | None = None,
                 damping: str = "marquardt", normal_equations: bool = False) -> LsqResult:
    """Bounded Gauss-Newton with Levenberg-Marquardt damping (see the module docstring).

    Parameters
    ----------
    rj : callable
        ``rj(x) -> (r, J)``: residuals (m,) and Jacobian (m, n).
    x0 : array_like
        Start (n,), clipped to the bounds.
    lo, hi : array_like
        Bounds (n,); ``-inf`` / ``inf`` for none.
    max_iter : int
        Most iterations.
    tol : float
        Stopping test, with the step test: an accepted step lowered the cost by at most
        ``tol`` times the cost...
    step_atol, step_rtol : float
        ... and moved no variable by ``step_atol + step_rtol max|x|`` or more. A step below
        :data:`~quadtune.identify.defaults.GN_STEP_FLOOR` stops it on its own.
    residual : callable, optional
        ``residual(x) -> r`` for trial steps, when it is cheaper than ``rj``; ``rj`` is then
        evaluated once per accepted step. The iterates are the same either way.
    damping : {"marquardt", "nielsen"}
        How ``lam`` follows the steps. ``"marquardt"``: a step that does not raise the cost is
        taken and ``lam`` falls a decade, else it rises a decade. ``"nielsen"``: a step that
        lowers the cost as the linear model predicts is taken and ``lam`` follows the ratio of
        actual to predicted decrease (H. B. Nielsen, *Damping parameter in Marquardt's method*,
        IMM-REP-1999-05), which stops the zig-zag of Gauss-Newton steps in curved valleys; a
        refused step multiplies ``lam`` by 2, 4, 8, ...
    normal_equations : bool
        Solve each step from the k-by-k normal equations instead of the augmented m-by-k
        system: much cheaper for tall Jacobians, equal up to round-off.

    Returns
    -------
    LsqResult
    """
    if damping not in ("marquardt", "nielsen"):
        raise ValueError(f"damping must be 'marquardt' or 'nielsen', got {damping!r}")
    nielsen = damping == "nielsen"
    lam_max = D.NIELSEN_LAMBDA_MAX if nielsen else D.LM_LAMBDA_MAX
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    x = np.clip(np.asarray(x0, float), lo, hi)
    r, jac = rj(x)
    cost = 0.5 * float(r @ r)
    cost_start = cost
    lam, nu = D.LM_LAMBDA_START, D.NIELSEN_NU
    iterations, converged, message = 0, False, f"stopped after {max_iter} iterations"
    for it in range(1, max_iter + 1):
        iterations = it
        if normal_equations or nielsen:
            jtj, grad = jac.T @ jac, jac.T @ r
        if normal_equations:
            diag = np.maximum(np.diag(jtj).copy(), D.JTJ_DIAG_FLOOR)
        else:
            diag = np.maximum(np.einsum("ij,ij->j", jac, jac), D.JTJ_DIAG_FLOOR)
        stuck = False
        while True:
            if normal_equations:
                step = _step_normal(jtj, grad, lam, diag, lo - x, hi - x)
            else:
                step = _step_augmented(jac, r, lam, diag, lo - x, hi - x)
            x_new = np.clip(x + step, lo, hi)
            if residual is None:
                r_new, jac_new = rj(x_new)
            else:
                r_new, jac_new = residual(x_new), None
            cost_new = 0.5 * float(r_new @ r_new)
            if nielsen:
                taken = x_new - x
                predicted = -float(grad @ taken) - 0.5 * float(taken @ jtj @ taken)
                if np.isfinite(cost_new) and cost_new < cost and predicted > 0:
                    rho = (cost - cost_new) / predicted
                    lam *= max(D.NIELSEN_MIN_FACTOR, 1.0 - (2.0 * rho - 1.0) ** 3)
                    nu = D.NIELSEN_NU
                    break
                if not np.max(np.abs(taken)) > D.NIELSEN_MIN_TAKEN:
                    stuck = True
                    break
                lam *= nu
                nu *= 2.0
            else:
                if np.isfinite(cost_new) and cost_new <= cost:
                    break
                lam *= D.LM_LAMBDA_FACTOR
            if lam > lam_max:
                stuck = True
                break
        if stuck:
            message = "no step lowers the cost"
            converged = bool(np.max(np.abs(step)) < D.GN_STUCK_STEP)
            if converged and nielsen:
                message = "converged: no step lowers the cost"
            break
        if jac_new is None:
            r_new, jac_new = rj(x_new)
        decrease = cost - cost_new
        x, r, jac, cost = x_new, r_new, jac_new, cost_new
        if not nielsen:
            lam = max(lam / D.LM_LAMBDA_FACTOR, D.LM_LAMBDA_MIN)
        moved = np.max(np.abs(step))
        if decrease <= tol * max(cost, D.TINY) and moved < step_atol + step_rtol * np.max(np.abs(x)):
            converged, message = True, "converged: cost and step stalled"
            break
        if moved < D.GN_STEP_FLOOR:
            converged, message = True, "converged: step below 1e-9"  # GN_STEP_FLOOR
            break
    near = D.BOUND_TOL * np.maximum(1.0, np.abs(x))
    return LsqResult(x=x, residuals=r, jacobian=jac, cost=cost, cost_start=cost_start,
                     iterations=iterations, converged=converged, message=message,
                     at_lower=x - lo < near, at_upper=hi - x < near)


def bread(jac: np.ndarray) -> np.ndarray:
    """``(J^T J)^-1`` (pseudo-inverse: a direction the data do not see gets no information)."""
    return np.linalg.pinv(jac.T @ jac)


def white_covariance(jac: np.ndarray, r: np.ndarray, n_residuals: int, *,
                     inverse: np.ndarray | None = None) -> np.ndarray:
    """``s^2 (J^T J)^-1`` with ``s^2 = ||r||^2 / (n_residuals - k)``: white, equal-variance
    residuals. ``inverse``: ``(J^T J)^-1`` if already computed."""
    inv = bread(jac) if inverse is None else inverse
    return inv * float(r @ r) / max(n_residuals - jac.shape[1], 1)


def sandwich(inverse: np.ndarray, meat: np.ndarray) -> np.ndarray:
    """``B M B`` with ``B = (J^T J)^-1`` (``inverse``) and the meat ``M`` (the caller applies
    its degrees-of-freedom correction)."""
    return inverse @ meat @ inverse


def newey_west(scores: np.ndarray, max_lag: int) -> np.ndarray:
    """Long-run covariance of per-sample score vectors (N, k), Bartlett weights."""
    s = scores.T @ scores
    for lag in range(1, max_lag + 1):
        w = 1.0 - lag / (max_lag + 1.0)
        g = scores[lag:].T @ scores[:-lag]
        s += w * (g + g.T)
    return s


def cluster_sums(scores: np.ndarray, first: np.ndarray) -> np.ndarray:
    """Per-cluster sums of per-sample scores (N, k); clusters start at the rows ``first``.

    ``S^T S`` of the result is the meat of a cluster-robust sandwich.
    """
    return np.add.reduceat(scores, first, axis=0)


def correlation_length(series: np.ndarray, limit: int) -> int:
    """Lag after which every column's autocorrelation stays below
    :data:`~quadtune.identify.defaults.ACF_THRESHOLD` (capped at ``limit``)."""
    x = series - series.mean(axis=0)
    n = x.shape[0]
    size = 1 << int(math.ceil(math.log2(2 * n)))
    spec = np.fft.rfft(x, size, axis=0)
    acf = np.fft.irfft(np.abs(spec) ** 2, size, axis=0)[:n]
    acf = np.abs(acf / np.maximum(acf[0], D.TINY)).max(axis=1)
    above = np.nonzero(acf[:limit] >= D.ACF_THRESHOLD)[0]
    return int(min(above[-1] + 1 if above.size else 1, limit))


def stderr(cov: np.ndarray) -> np.ndarray:
    """Standard errors: square roots of the (non-negative part of the) diagonal."""
    return np.sqrt(np.maximum(np.diag(cov), 0.0))


def correlation(cov: np.ndarray) -> np.ndarray:
    """Correlation matrix of a covariance (zero variances guarded)."""
    sd = np.sqrt(np.maximum(np.diag(cov), D.TINY))
    return cov / np.outer(sd, sd)


def scaled_condition(jac: np.ndarray) -> tuple[float, np.ndarray]:
    """Condition number of the column-normalised Jacobian and its weakest direction.

    Returns
    -------
    (float, numpy.ndarray)
        ``sigma_max / sigma_min`` and the right singular vector of ``sigma_min`` (which
        combination of the variables the data do not see).
    """
    cols = jac / np.maximum(np.linalg.norm(jac, axis=0), D.TINY)
    _, sv, vt = np.linalg.svd(cols, full_matrices=False)
    return float(sv[0] / max(sv[-1], D.TINY)), vt[-1]
