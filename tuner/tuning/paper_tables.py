"""The paper's Tables 6-7 on a tune's standard steps: per scenario, axis and gain set the
required and modelled extremes (Table 6) and the errors of the whole step and of its steady
part (Table 7, :func:`quadtune.stand.replay.segment_metrics`), from the responses the tune holds
(:class:`quadtune.tuning.evaluate.AxisEvaluation`). The run writes them as
``step_metrics.json`` for its report."""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from quadtune.stand.replay import segment_metrics
from quadtune.tuning.defaults import STEADY_FROM
from quadtune.tuning.result import TuneResult

__all__ = ["StepTableRow", "step_table_row", "step_tables"]


@dataclass(frozen=True, kw_only=True)
class StepTableRow:
    """The paper's Tables 6-7 on one step response against its desired angle.

    Attributes
    ----------
    required_min, required_max : float
        Extremes of the desired angle [deg].
    modelled_min, modelled_max : float
        Extremes of the modelled angle [deg].
    mae : float or None
        Mean absolute error over the whole step [deg].
    steady_maae, steady_mae : float or None
        Maximal and mean absolute error of the steady part (after ``STEADY_FROM`` of the
        window) [deg].
    steady_mape : float or None
        Mean absolute percentage error of the steady part [%] (None where the desired angle is
        below ``MAPE_MIN_DEG``).
    steady_variance : float or None
        Variance of the steady part's error [deg^2].
    """

    required_min: float
    required_max: float
    modelled_min: float
    modelled_max: float
    mae: float | None
    steady_maae: float | None
    steady_mae: float | None
    steady_mape: float | None
    steady_variance: float | None

    def to_dict(self) -> dict:
        """By field name."""
        return asdict(self)


def step_table_row(t: np.ndarray, required: np.ndarray, modelled: np.ndarray) -> StepTableRow:
    """:class:`StepTableRow` of the angle ``modelled`` against ``required`` over ``t``.

    Parameters
    ----------
    t : numpy.ndarray
        Time [s].
    required, modelled : numpy.ndarray
        Desired and modelled angle [deg].
    """
    t_split = t[0] + STEADY_FROM * (t[-1] - t[0])
    whole = {"label": "all", "kind": "steady", "t0": float(t[0]), "t1": float(t[-1])}
    steady = {"label": "1", "kind": "steady", "t0": float(t_split), "t1": float(t[-1])}
    m_all, m_steady = segment_metrics(t, required, modelled, [whole, steady])
    return StepTableRow(required_min=float(required.min()), required_max=float(required.max()),
                        modelled_min=float(modelled.min()), modelled_max=float(modelled.max()),
                        mae=m_all["mae"], steady_maae=m_steady["maae"],
                        steady_mae=m_steady["mae"], steady_mape=m_steady["mape"],
                        steady_variance=m_steady["variance"])


def step_tables(tune: TuneResult) -> dict:
    """The :class:`StepTableRow` of every standard step of ``tune``, with the current and the
    proposed gains.

    Parameters
    ----------
    tune : TuneResult

    Returns
    -------
    dict
        Scenario name -> axis -> ``"before"`` | ``"after"`` -> StepTableRow, in the run's order.
    """
    out = {}
    for res in tune.results:
        for axis, b in res.before.axes.items():
            required = np.full(b.t.size, b.desired_deg)
            out.setdefault(str(res.name), {})[str(axis)] = {
                when: step_table_row(b.t, required, ev.axes[axis].angle_deg)
                for when, ev in (("before", res.before), ("after", res.after))}
    return out
