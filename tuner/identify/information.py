"""What a closed-loop fit will know before it runs: the covariance of its estimates.

The closed-loop fit (:mod:`quadtune.identify.fit`) minimises ``||r(theta)||^2`` with
``r = W (y(theta) - y_recorded)``. On the stand the randomness of the data is the load cells'
noise ``w`` (one value per motor and FC period, white, standard deviation ``sigma_w``,
:mod:`quadtune.stand.noise`): it enters the measured thrusts before the TEMA filter, and the
modelled angles, hence the FC's commands, integrate it. To first order
``y_recorded = y(theta*) + G w`` with ``G = dy/dw`` through the closed loop, and the estimate
scatters as

    theta_hat - theta* = B J^T W G w,      B = (J^T J)^-1,
    cov = B M B,      M = sigma_w^2 U^T U,      U = G^T W^T J,

the sandwich that the fit estimates from its residuals afterwards (Newey-West, since those
residuals are the closed loop's response to the noise and strongly autocorrelated). Here it is
computed from the model before any recording: ``J`` by the fit's own chunk function (forward
sensitivities), ``U`` by one adjoint sweep back through the closed loop with the noise as an
input (:meth:`quadtune.model.ClosedLoop.noise_step`), one seed per free parameter. Its inverse
``A M^-1 A`` (``A = J^T J``) is the Fisher information of the fit as it is done: output error
with the stand's noise propagated. On emulated chirps it predicts the estimates' spread within
the sampling error of 10 seeds, where ``(J^T J)^-1`` with the fit's residual scales (errors of
0.1 deg and 0.02 N, independent per sample) is 10-13 times too wide
(``benchmarks/information.py``).
"""

from __future__ import annotations

from dataclasses import dataclass

import casadi as ca
import numpy as np

from quadtune.model import PARAM_NAMES, ClosedLoop, InputError, ModelOptions
from quadtune.model.c_rollout import NumpyFunction
from quadtune.model.cache import StructureCache

from quadtune.identify import defaults as D
from quadtune.identify.fit import ClosedLoopProblem, closed_loop_data, fit_outputs, start_theta
from quadtune.identify.lsq import correlation
from quadtune.identify.parameters import directions
from quadtune.stand.noise import StandNoise
from quadtune.stand.run import StandRun

__all__ = ["Information", "run_information", "information_of"]


@dataclass(frozen=True, kw_only=True)
class Information:
    """The sensitivities of a closed-loop fit to its free parameters and to the stand's noise.

    Everything is in the fit's scaled parameters (``theta = value / scale``): information of
    several recordings adds up (:meth:`__add__`, the fit sums their residuals).

    Attributes
    ----------
    names : tuple of str
        Free parameters.
    scales : numpy.ndarray (k,)
        Physical value [SI] of one unit of ``theta``.
    nominal : numpy.ndarray (k,)
        ``theta`` of the nominal parameters.
    at : numpy.ndarray (k,)
        ``theta`` at which the sensitivities were taken: the fit's start
        (:func:`~quadtune.identify.fit.start_theta`, a delay moved off the sample it sits on).
    jtj : numpy.ndarray (k, k)
        ``A = J^T J`` of the weighted residuals (the fit's weights, held-out samples excluded).
    meat : numpy.ndarray (k, k)
        ``M = sigma_w^2 U^T U``: covariance of the score ``J^T r`` under the stand's noise.
    residuals : int
        Number of residuals the fit would use (weights non-zero).
    duration_s : float
        Length of the recordings [s].
    """

    names: tuple
    scales: np.ndarray
    nominal: np.ndarray
    at: np.ndarray
    jtj: np.ndarray
    meat: np.ndarray
    residuals: int
    duration_s: float

    def __add__(self, other: "Information") -> "Information":
        if tuple(other.names) != tuple(self.names):
            raise InputError(f"cannot add the information of {list(other.names)} to that of "
                             f"{list(self.names)}", field="free")
        return Information(names=self.names, scales=self.scales, nominal=self.nominal,
                           at=self.at, jtj=self.jtj + other.jtj, meat=self.meat + other.meat,
                           residuals=self.residuals + other.residuals,
                           duration_s=self.duration_s + other.duration_s)

    def scaled(self, factor: float) -> "Information":
        """The information of ``factor`` times as much of the same data (repetitions)."""
        f = float(factor)
        return Information(names=self.names, scales=self.scales, nominal=self.nominal,
                           at=self.at, jtj=f * self.jtj, meat=f * self.meat,
                           residuals=int(round(f * self.residuals)),
                           duration_s=f * self.duration_s)

    def restrict(self, names) -> "Information":
        """The information of a fit that frees only ``names`` (a subset, in any order): the
        sensitivities to each parameter do not depend on which others are free."""
        idx = [self.names.index(n) for n in names]
        sub = np.ix_(idx, idx)
        return Information(names=tuple(names), scales=self.scales[idx],
                           nominal=self.nominal[idx], at=self.at[idx], jtj=self.jtj[sub],
                           meat=self.meat[sub], residuals=self.residuals,
                           duration_s=self.duration_s)

    def covariance(self) -> np.ndarray:
        """``B M B``: covariance of the estimates (scaled ``theta``)."""
        inv = np.linalg.pinv(self.jtj)
        return inv @ self.meat @ inv

    def fisher(self) -> np.ndarray:
        """``A M^-1 A``: the information of the fit's estimates (inverse of :meth:`covariance`)."""
        return self.jtj @ np.linalg.pinv(self.meat) @ self.jtj

    def jacobian_root(self) -> np.ndarray:
        """A ``k x k`` matrix ``R`` with ``R^T R = A``: it has the singular values and column
        norms of the fit's Jacobian, so the fit's own identifiability test
        (:func:`quadtune.identify.summary.identifiability_warning`) applies to it."""
        ev, vec = np.linalg.eigh(0.5 * (self.jtj + self.jtj.T))
        return (vec * np.sqrt(np.maximum(ev, 0.0))).T

    def correlation(self) -> np.ndarray:
        """Correlations of the estimates."""
        return correlation(self.covariance())


class _NoiseAdjoint:
    """``U`` of one chunk: the adjoint of the weighted residuals and the chunk's end state with
    respect to the noise and the chunk's start state, for ``k`` seeds at once."""

    _cache: StructureCache = StructureCache("noise adjoint chunk")

    @classmethod
    def get(cls, options: ModelOptions, n_free: int) -> "_NoiseAdjoint":
        return cls._cache.get((options, n_free), lambda: cls(options, n_free))

    def __init__(self, options: ModelOptions, n_free: int):
        from quadtune.model.compile import compiled

        loop = ClosedLoop(options)
        step = loop.noise_step()
        L, nx = ClosedLoopProblem.CHUNK, loop.n_states
        x0 = ca.MX.sym("x0", nx)
        sp = ca.MX.sym("sp", 4, L)
        w = ca.MX.sym("w", 4, L)
        p = ca.MX.sym("p", len(PARAM_NAMES))
        gains = ca.MX.sym("gains", step.size1_in(3))
        fc = ca.MX.sym("fc", step.size1_in(4))
        weight = ca.MX.sym("weight", 7, L)
        seed_r = ca.MX.sym("seed_r", 7 * L, n_free)
        seed_x = ca.MX.sym("seed_x", nx, n_free)
        xs, y = step.mapaccum(L)(x0, sp, p, gains, fc, w)
        r = ca.vec(weight * fit_outputs(y))
        adj = ca.jtimes(ca.vertcat(r, xs[:, -1]), ca.vertcat(ca.vec(w), x0),
                        ca.vertcat(seed_r, seed_x), True)
        self.chunk = NumpyFunction(compiled(ca.Function(
            f"noise_adjoint_chunk_{n_free}", [x0, sp, w, p, gains, fc, weight, seed_r, seed_x],
            [ca.densify(adj[:4 * L, :]), ca.densify(adj[4 * L:, :])],
            ["x0", "sp", "w", "p", "gains", "fc", "weight", "seed_r", "seed_x"],
            ["U", "lam0"])))
        self.nx, self.length = nx, L


def run_information(run: StandRun, names, noise: StandNoise, *,
                    validation_fraction: float = D.VALIDATION_FRACTION,
                    sigma_deg: float = D.SIGMA_DEG, sigma_n: float = D.SIGMA_N) -> Information:
    """The information a closed-loop fit of ``names`` gets from one recording.

    Parameters
    ----------
    run : StandRun
        The recording as the fit sees it: its setpoints, FC gains and settings, start state
        (first angles and thrusts) and nominal parameters (at which the sensitivities are
        taken). Its recorded angles and thrusts are not used otherwise.
    names : sequence of str
        Free parameters (:data:`~quadtune.identify.defaults.FREE_PARAMETERS`).
    noise : StandNoise
        The stand's thrust noise.
    validation_fraction : float
        Share of the recording the fit holds out (its rule picks the block).
    sigma_deg, sigma_n : float
        The fit's residual scales [deg, N] (relative weights of angles and thrusts).

    Returns
    -------
    Information
    """
    dirs = directions(run, list(names))
    problem, data = closed_loop_data(run, dirs, dirs.nominal, sigma_deg, sigma_n,
                                     validation_fraction)
    k = len(dirs.names)
    theta = start_theta(dirs, run.options.dt)
    p_at = data.p_nom + data.dmat @ (theta - data.theta_nom)
    adjoint = _NoiseAdjoint.get(run.options, k)
    forward = []
    jtj = np.zeros((k, k))
    for (_, x_start, _, jac, _), (_, sp, _, weight) in zip(problem.sweep(theta, data),
                                                           problem.chunks(data)):
        jac = np.asarray(jac)
        jtj += jac.T @ jac
        forward.append((x_start, sp, weight, jac))
    zero = np.zeros((4, adjoint.length))
    lam = np.zeros((adjoint.nx, k))
    meat = np.zeros((k, k))
    for x_start, sp, weight, jac in reversed(forward):
        u, lam = adjoint.chunk(x_start, sp, zero, p_at, data.gains, data.fc, weight, jac, lam)
        meat += u.T @ u
    meat *= noise.sd_n ** 2
    return Information(names=tuple(dirs.names), scales=dirs.scales, nominal=dirs.nominal, at=theta,
                       jtj=jtj, meat=meat, residuals=int(np.count_nonzero(data.weight)),
                       duration_s=float(run.n * run.options.dt))


def information_of(runs, names, noise, **options) -> Information:
    """The summed :func:`run_information` of several recordings (a fit sums their residuals).

    Parameters
    ----------
    runs : sequence of StandRun
    names : sequence of str
        Free parameters.
    noise : StandNoise or sequence of StandNoise
        One for all recordings, or one per recording.
    **options
        As :func:`run_information` (``validation_fraction``, ``sigma_deg``, ``sigma_n``).

    Returns
    -------
    Information
    """
    noises = noise if isinstance(noise, (list, tuple)) else [noise] * len(runs)
    total = None
    for run, nz in zip(runs, noises):
        info = run_information(run, names, nz, **options)
        total = info if total is None else total + info
    if total is None:
        raise InputError("no recordings to analyse", field="recordings")
    return total
