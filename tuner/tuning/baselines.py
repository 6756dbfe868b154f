"""What a proposal is compared with: a classical rule (SIMC) and a derivative-free search
(scipy's differential evolution) on the same penalised objective and bounds."""

from __future__ import annotations

import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, replace

from quadtune.model import AXES, FCConfig, Gains, PhysicalParams
from quadtune.tuning.defaults import (DE_POPSIZE, DE_TOL, SIMC_ANGLE_SEPARATION, SIMC_EXTRA_PERIODS,
                                      SIMC_TAU_C_FACTOR, SIMC_YAW_DETUNE)
from quadtune.tuning.evaluate import aggregate, evaluate
from quadtune.tuning.problem import Problem
from quadtune.tuning.spec import TuneSpec

__all__ = ["Baseline", "simc_gains", "baseline_of", "differential_evolution_baseline"]


@dataclass(frozen=True, kw_only=True)
class Baseline:
    """Objective and feasibility of a comparison gain set on the hard model.

    Attributes
    ----------
    objective : float
        The spec's aggregate objective.
    safe : bool
        Every check holds in every scenario.
    failed_checks : list of str
        The checks that fail somewhere.
    gains : Gains or None
        The gain set (None for the current gains).
    wall_time_s : float or None
        Time of the search [s] (derivative-free search only).
    evaluations : int or None
        Objective evaluations of the search.
    """

    objective: float
    safe: bool
    failed_checks: list
    gains: Gains | None = None
    wall_time_s: float | None = None
    evaluations: int | None = None

    def to_dict(self) -> dict:
        """result.json's entry (the keys that apply)."""
        out = {"objective": self.objective, "safe": self.safe, "failed_checks": self.failed_checks}
        if self.gains is not None:
            out["gains"] = self.gains.to_dict()
        if self.wall_time_s is not None:
            out.update({"wall_time_s": self.wall_time_s, "evaluations": self.evaluations})
        return out


def baseline_of(spec: TuneSpec, evals, gains: Gains | None = None, **search) -> Baseline:
    """The :class:`Baseline` of the evaluations ``evals`` (:func:`quadtune.tuning.evaluate.evaluate`)."""
    return Baseline(objective=aggregate(spec, evals), safe=all(e.ok for e in evals),
                    failed_checks=sorted({k for e in evals for k, ok in e.checks.items() if not ok}),
                    gains=gains, **search)


def simc_gains(params: PhysicalParams, fc: FCConfig, current: Gains) -> Gains:
    """A classical rule on the fitted model: SIMC for an integrating process with lag and delay.

    Rate loop per axis: ``G = (1/I) e^{-theta s} / (s (tau_m s + 1))`` with ``theta`` the
    transport delay plus 1.5 FC periods; SIMC series PID ``Kc = I / (tau_c + theta)``,
    ``tau_I = 4 (tau_c + theta)``, ``tau_D = tau_m``, with ``tau_c = 1.5 max(theta, tau_m)``
    (``4 x`` on yaw, whose authority is small); angle loop ``angle_p = 1 / (3 (tau_c + theta))``.
    The untuned fields (D cut-off, feed-forward) stay as in ``current``.
    """
    theta = params.delay + SIMC_EXTRA_PERIODS * fc.dt
    tau_m = params.tau_motor
    axes = []
    for i, axis in enumerate(AXES):
        inertia = params.inertia[i, i]
        tau_c = SIMC_TAU_C_FACTOR * max(theta, tau_m) * (SIMC_YAW_DETUNE if axis == "yaw" else 1.0)
        kc = inertia / (tau_c + theta)
        tau_i = 4 * (tau_c + theta)
        tau_d = tau_m
        cur = getattr(current, axis)
        axes.append(replace(cur, angle_p=1.0 / (SIMC_ANGLE_SEPARATION * (tau_c + theta)),
                            rate_p=kc * (1 + tau_d / tau_i), rate_i=kc / tau_i,
                            rate_d=kc * tau_d if axis != "yaw" else 0.0))
    return Gains(*axes)


def differential_evolution_baseline(problem: Problem, names, n_threads: int) -> Baseline:
    """scipy's differential evolution on the problem's penalised objective and bounds
    (``spec.de_maxiter`` generations), its answer checked like a proposal.

    Parameters
    ----------
    problem : Problem
    names : list of str
        The scenarios' names.
    n_threads : int
        Workers (the cores of the IPOPT starts).
    """
    from scipy.optimize import differential_evolution

    spec = problem.spec
    t_de = time.perf_counter()
    with ThreadPoolExecutor(n_threads) as pool:
        de = differential_evolution(problem.penalised, list(zip(problem.lo, problem.hi)),
                                    maxiter=spec.de_maxiter, popsize=DE_POPSIZE, seed=spec.seed,
                                    tol=DE_TOL, polish=False,
                                    updating="deferred" if n_threads > 1 else "immediate",
                                    workers=pool.map if n_threads > 1 else 1)
    g_de = problem.gains_of(de.x)
    evals = evaluate(problem, g_de, names)
    return baseline_of(spec, evals, g_de, wall_time_s=time.perf_counter() - t_de,
                       evaluations=int(de.nfev))
