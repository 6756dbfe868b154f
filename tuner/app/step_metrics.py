"""The paper's Tables 6-7 on the step responses of a run (``steps.csv``), for its report."""

from __future__ import annotations

import json
from pathlib import Path

from quadtune.data.atomic import write_text
from quadtune.report.runfolder import SCHEMA
from quadtune.data.jsonio import jsonable
from quadtune.stand.replay import segment_metrics

__all__ = ["STEADY_FROM", "step_metrics", "write_step_metrics"]

STEADY_FROM = 2 / 3
"""The steady part of a step response starts after this fraction of its window: the steps of
the tuning settle within the first half, so the last third shows what is left."""


def step_metrics(steps) -> dict:
    """Per scenario, axis and gains (``before``/``after``): required and modelled extremes, MAE
    of the whole step, MAAE, MAE, MAPE and variance of the steady part [deg, %, deg^2].

    Parameters
    ----------
    steps : pandas.DataFrame
        ``steps.csv``: columns scenario, axis, t, desired, before, after [s, deg].
    """
    out = {}
    for (name, axis), s in steps.groupby(["scenario", "axis"], sort=False):
        t, r = s["t"].to_numpy(float), s["desired"].to_numpy(float)
        t_split = t[0] + STEADY_FROM * (t[-1] - t[0])
        whole = {"label": "all", "kind": "steady", "t0": float(t[0]), "t1": float(t[-1])}
        steady = {"label": "1", "kind": "steady", "t0": float(t_split), "t1": float(t[-1])}
        for when in ("before", "after"):
            y = s[when].to_numpy(float)
            m_all, m_steady = segment_metrics(t, r, y, [whole, steady])
            out.setdefault(str(name), {}).setdefault(str(axis), {})[when] = {
                "required_min": float(r.min()), "required_max": float(r.max()),
                "modelled_min": float(y.min()), "modelled_max": float(y.max()),
                "mae": m_all["mae"], "steady_maae": m_steady["maae"],
                "steady_mae": m_steady["mae"], "steady_mape": m_steady["mape"],
                "steady_variance": m_steady["variance"]}
    return out


def write_step_metrics(steps_csv, path) -> Path:
    """:func:`step_metrics` of the ``steps.csv`` as written (its 6 digits) into ``path``."""
    import pandas as pd

    doc = {"schema": SCHEMA, "scenarios": step_metrics(pd.read_csv(steps_csv))}
    return write_text(path, json.dumps(jsonable(doc), indent=2))
