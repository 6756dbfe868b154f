"""Tuning: what to tune for (spec), the NLP (problem), its verification on the hard model
(evaluate, margins), the search (search) and its baselines, and the result and its files.

The public names are re-exported here (and by :mod:`quadtune.tuning.tune`), except the verb
``tune`` itself: ``quadtune.tuning.tune`` stays the module, import the function as
``from quadtune.tuning.tune import tune``.
"""

from quadtune.analysis.step_response import StepMetrics
from quadtune.tuning.baselines import Baseline, simc_gains
from quadtune.tuning.constraints import CONSTRAINTS, Constraint
from quadtune.tuning.evaluate import AxisEvaluation, ReferenceEvaluation, ScenarioEvaluation
from quadtune.tuning.margins import (LoopMargins, ResponseMargins, hover_loop_margins,
                                     loop_transfer, margins_from_response)
from quadtune.tuning.reference import Reference
from quadtune.tuning.result import ScenarioResult, TuneResult
from quadtune.tuning.search import available_cores
from quadtune.tuning.sensitivity import axis_sensitivity, torque_effectiveness
from quadtune.tuning.spec import Scenario, TuneSpec, scenario_params

__all__ = ["Scenario", "TuneSpec", "scenario_params", "Reference", "StepMetrics", "AxisEvaluation",
           "ReferenceEvaluation", "ScenarioEvaluation", "Constraint", "CONSTRAINTS", "Baseline",
           "simc_gains", "ScenarioResult", "TuneResult", "available_cores", "torque_effectiveness",
           "axis_sensitivity", "LoopMargins", "ResponseMargins", "hover_loop_margins",
           "loop_transfer", "margins_from_response"]
