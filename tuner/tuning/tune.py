"""Tuning: an NLP over the PID gains, worst case over scenarios, with hard constraints.

The model is the closed loop of :mod:`quadtune.model` with smooth saturations (exact
derivatives, IPOPT with a limited-memory Hessian); every candidate is then checked on the
hard-limited model and on the stability margins of each loop linearised at hover
(:mod:`quadtune.tuning.margins`), a verified outer loop: a proposal that violates anything is
pulled back towards the current gains, and if nothing safe is better the current gains are
proposed and the result says so.

This module is the tuning's face: it re-exports the public names of the room's modules
(:mod:`~quadtune.tuning.spec`, :mod:`~quadtune.tuning.reference`,
:mod:`~quadtune.tuning.problem`, :mod:`~quadtune.tuning.evaluate`,
:mod:`~quadtune.tuning.search`, :mod:`~quadtune.tuning.baselines`,
:mod:`~quadtune.tuning.result`), so ``from quadtune.tuning.tune import tune, TuneSpec`` works.
"""

from __future__ import annotations

from quadtune.analysis.step_response import StepMetrics
from quadtune.tuning.baselines import Baseline, simc_gains
from quadtune.tuning.evaluate import (AxisEvaluation, ReferenceEvaluation, ScenarioEvaluation,
                                      aggregate, evaluate)
from quadtune.tuning.problem import Problem, clear_structures
from quadtune.tuning.reference import Reference, Trajectory, trajectories
from quadtune.tuning.result import ScenarioResult, TuneResult
from quadtune.tuning.search import available_cores, default_threads, tune
from quadtune.tuning.sensitivity import axis_sensitivity, torque_effectiveness
from quadtune.tuning.spec import Scenario, TuneSpec, scenario_params

__all__ = ["Scenario", "TuneSpec", "scenario_params", "Reference", "Trajectory", "trajectories",
           "Problem", "clear_structures", "StepMetrics", "AxisEvaluation", "ReferenceEvaluation",
           "ScenarioEvaluation", "evaluate", "aggregate", "Baseline", "simc_gains",
           "ScenarioResult", "TuneResult", "tune", "available_cores", "default_threads",
           "torque_effectiveness", "axis_sensitivity"]
