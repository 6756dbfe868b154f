"""The emulated measuring stand and the shipped generated recordings."""

import numpy as np
import pytest

from quadtune.model import ClosedLoop, FCConfig, Gains, ModelOptions, OUTPUT_NAMES, PhysicalParams
from quadtune.stand.emulator import DATASETS, StandSettings, TruthChanges, emulate, generate_datasets
from quadtune.data.recording import load_recording, loads_to_thrust, stand_settings

from conftest import PAPER_X, ROOT

GENERATED = ROOT / "datasets" / "generated"


@pytest.mark.slow
def test_noise_free_emulator_equals_closed_loop_model(paper_vehicle):
    """Without noise and quantisation the stand chain is the model with thrust_filter='tema'."""
    stand = StandSettings(noise_counts=0.0, g_per_bit=1e-9, adc_bits=62, cell_imbalance=0.0)
    rec = emulate(paper_vehicle, "pitch_fig19", stand=stand, seed=3)
    truth = PhysicalParams.from_vector(
        [rec.meta["truth"]["params"][k] for k in rec.meta["truth"]["params"]])
    loop = ClosedLoop(ModelOptions(thrust_filter="tema", delay_steps=3))
    sp = np.column_stack([np.radians(rec.data[f"{a}_sp"]) for a in ("roll", "pitch", "yaw")]
                         + [rec.data["throttle"]])
    res = loop.simulate(truth, Gains.from_dict(rec.meta["fc"]["gains"]),
                        FCConfig.from_vehicle(paper_vehicle), sp)
    pitch = np.degrees(res["y"][:, OUTPUT_NAMES.index("pitch")])
    assert np.abs(pitch - rec.data["pitch"]).max() < 1e-5
    thrust = res["y"][:, OUTPUT_NAMES.index("thrust_1")]
    assert np.abs(thrust - rec.data["thrust_1"]).max() < 1e-6


@pytest.mark.slow
def test_truth_differs_as_declared(paper_vehicle):
    changes = TruthChanges(inertia_scale=(0.5, 2.0, 1.0), tau_motor=0.05, delay=0.006, c_m=0.01)
    rec = emulate(paper_vehicle, "yaw_steps", truth=changes, seed=1)
    t = rec.meta["truth"]["params"]
    nominal = paper_vehicle.physical_params()
    assert t["ixx"] == pytest.approx(0.5 * nominal.inertia[0, 0])
    assert t["iyy"] == pytest.approx(2.0 * nominal.inertia[1, 1])
    assert (t["tau_motor"], t["delay"], t["c_m"]) == (0.05, 0.006, 0.01)


@pytest.mark.slow
def test_emulator_is_reproducible_and_noisy(paper_vehicle):
    a = emulate(paper_vehicle, "yaw_steps", seed=5).data
    b = emulate(paper_vehicle, "yaw_steps", seed=5).data
    c = emulate(paper_vehicle, "yaw_steps", seed=6).data
    assert a.equals(b)
    assert not np.array_equal(a["load_1"], c["load_1"])
    # the stand's noise: one count is 0.0579625 g on each of 8 cells
    steady = a["t"] < 1.0
    spread = a.loc[steady, "load_1"].std()
    assert 0.5 < spread < 5


@pytest.mark.parametrize("name", sorted(DATASETS))
def test_shipped_datasets_load_and_match_their_load_cells(name):
    path = GENERATED / f"{name}.csv"
    if not path.exists():
        pytest.fail(f"{path} is missing: run `quadtune generate`")
    rec = load_recording(path)
    rec.require(["t", "pitch_sp", "pitch", "thrust_1", "thrust_4", "load_1", "load_8", "cmd_1"],
                purpose="test")
    assert rec.vehicle_path().resolve() == PAPER_X.resolve()
    thrust = loads_to_thrust(rec, **stand_settings(rec.meta))
    for i in range(1, 5):
        col = f"thrust_{i}"
        assert np.abs(thrust[col].to_numpy() - rec.data[col].to_numpy()).max() < 1e-5
    assert rec.dt == pytest.approx(0.002)


@pytest.mark.slow
def test_generated_files_are_current(tmp_path, paper_vehicle):
    """The shipped recordings are exactly what `quadtune generate` writes today."""
    name = "paper_yaw_steps"
    out = generate_datasets(paper_vehicle, PAPER_X, tmp_path, [name])[0]
    assert out.read_bytes() == (GENERATED / f"{name}.csv").read_bytes()


def test_payload_recording_has_more_mass(paper_vehicle):
    rec = load_recording(GENERATED / "paper_pitch_fig17_payload100g.csv")
    assert rec.meta["payload"]["mass_kg"] == 0.1
    assert rec.meta["truth"]["params"]["mass"] == pytest.approx(paper_vehicle.mass + 0.1)
