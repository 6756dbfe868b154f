"""Plots of the result objects draw on their own matplotlib Figure: a notebook's backend and
pyplot's figures are left as they were."""

import matplotlib
import matplotlib.pyplot as plt
import numpy as np
import pytest
from matplotlib.figure import Figure

import quadtune as qt
from conftest import ROOT, good_result
from quadtune.model import Gains

FIG16 = ROOT / "datasets" / "generated" / "paper_pitch_fig16.csv"


@pytest.fixture
def svg_backend():
    """A backend other than Agg for the test (restored after it)."""
    before = matplotlib.get_backend()
    matplotlib.use("svg")
    plt.close("all")
    yield "svg"
    plt.close("all")
    matplotlib.use(before)


def _tune_plot(path):
    vehicle = qt.load_vehicle(ROOT / "datasets" / "vehicles" / "racer_5in.toml")
    g0 = Gains.from_dict(vehicle.fc["gains"])
    return good_result(g0, g0).plot(path)


def _simulation_plot(path):
    from quadtune.stand.simulate import simulate_manoeuvre

    vehicle = qt.load_vehicle(ROOT / "datasets" / "vehicles" / "paper_x.toml")
    return simulate_manoeuvre(vehicle, "pitch-forward", 0.2).plot(path)


def _replay_plot(path):
    return qt.replay(qt.load_recording(FIG16)).plot(path)


@pytest.mark.parametrize("draw", [_tune_plot, _simulation_plot, _replay_plot],
                         ids=["TuneResult", "SimulationResult", "ReplayResult"])
def test_plots_leave_the_backend_and_pyplot_alone(draw, svg_backend, tmp_path):
    fig = draw(None)
    assert isinstance(fig, Figure) and fig.axes
    path = tmp_path / "plot.png"
    draw(path)
    assert path.read_bytes().startswith(b"\x89PNG")
    assert matplotlib.get_backend() == svg_backend
    assert plt.get_fignums() == []
    assert np.isfinite(fig.get_size_inches()).all()
