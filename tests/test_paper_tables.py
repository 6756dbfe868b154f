"""The paper's Tables 6-7 on a tune's standard steps, from the responses in memory."""

import math

import numpy as np
import pytest

from conftest import ROOT, good_result
from quadtune.model import AXES, Gains, load_vehicle
from quadtune.tuning.defaults import STEADY_FROM
from quadtune.tuning.paper_tables import StepTableRow, step_table_row, step_tables


def test_a_first_order_step_against_its_errors():
    """10 deg desired, 10 (1 - exp(-t / tau)) flown: the errors are 10 exp(-t / tau)."""
    tau, t = 0.2, np.arange(0.0, 3.0, 0.002)
    required, modelled = np.full(t.size, 10.0), 10 * (1 - np.exp(-t / tau))
    row = step_table_row(t, required, modelled)
    err = 10 * np.exp(-t / tau)
    steady = t >= STEADY_FROM * t[-1]
    assert (row.required_min, row.required_max) == (10.0, 10.0)
    assert (row.modelled_min, row.modelled_max) == (0.0, pytest.approx(modelled.max()))
    assert row.mae == pytest.approx(err.mean())
    assert row.steady_maae == pytest.approx(err[steady].max())
    assert row.steady_maae == pytest.approx(10 * math.exp(-t[steady][0] / tau), rel=1e-12)
    assert row.steady_mae == pytest.approx(err[steady].mean())
    assert row.steady_mape == pytest.approx(100 * err[steady].mean() / 10.0)
    assert row.steady_variance == pytest.approx(err[steady].var())


def test_every_step_of_every_scenario_before_and_after():
    vehicle = load_vehicle(ROOT / "datasets" / "vehicles" / "racer_5in.toml")
    g0 = Gains.from_dict(vehicle.fc["gains"])
    tune = good_result(g0, g0)
    tables = step_tables(tune)
    assert list(tables) == ["nominal"] and list(tables["nominal"]) == list(AXES)
    for rows in tables["nominal"].values():
        assert set(rows) == {"before", "after"}
        assert all(isinstance(r, StepTableRow) for r in rows.values())
        assert rows["after"].mae == 0.0 and rows["after"].required_max == 10.0
        assert list(rows["after"].to_dict())[:2] == ["required_min", "required_max"]
