"""Identification: recovery of known parameters from an independent simulation, and the fit's
failure modes and outputs on the shipped emulated recordings.

The "fit recovers the truth" tests fit recordings made by the plain-numpy reference of the closed
loop (``tests/reference_numpy.py``), which shares no code with the CasADi ``Plant`` /
``fc_update`` that both the fitter and the emulator use: agreement there tests the model, not
only the optimiser.
"""

import json
import math

import numpy as np
import pandas as pd
import pytest

import reference_numpy
from quadtune.model import (OUTPUT_NAMES, PARAM_NAMES, FCConfig, Gains, InputError, ModelOptions,
                            PhysicalParams, load_vehicle)
from quadtune.app.cli import main
from quadtune.identify.fit import fit
from quadtune.data.recording import G_PER_BIT, Recording, load_recording
from quadtune.stand.emulator import setpoint_profile
from quadtune.stand.replay import find_segments, replay
from quadtune.stand.run import stand_run

from conftest import PAPER_X, ROOT

GEN = ROOT / "datasets" / "generated"

# Stand noise of the reference recordings. Thrust: two load cells per motor, each with 1.5 ADC
# counts of noise at G_PER_BIT grams per count (the emulator's stand); angles: 0.02 deg, a fifth
# of the fit's residual scale sigma_deg.
THRUST_NOISE_N = math.sqrt(2.0) * 1.5 * G_PER_BIT * 9.80665e-3
ANGLE_NOISE_DEG = 0.02
INERTIA_FACTORS = (0.92, 1.06, 0.95)   # truth / nominal vehicle file, on Ixx, Iyy, Izz


def _rec(name):
    return load_recording(GEN / f"{name}.csv")


def _truth(rec):
    return rec.meta["truth"]["params"]


def reference_recording(truth: PhysicalParams, profile: str, *, seed: int = 0):
    """A stand recording of the paper's quad simulated by ``reference_numpy`` with ``truth``.

    The FC runs the vehicle file's gains on the operator profile (:func:`setpoint_profile`);
    the recording holds the setpoints, the angles and the motor thrusts with white stand noise
    (:data:`ANGLE_NOISE_DEG`, :data:`THRUST_NOISE_N`). It has no ``[stand]`` table: the thrusts
    are the motors' own, not TEMA-filtered, which is what the reference simulates.

    Returns
    -------
    (Recording, dict)
        The recording (vehicle file ``paper_x.toml``) and the truth by parameter name [SI].
    """
    vehicle = load_vehicle(PAPER_X)
    fc = FCConfig.from_vehicle(vehicle, dict(vehicle.fc))
    gains = Gains.from_dict(vehicle.fc["gains"])
    # the model structure stand_run gives such a recording: 12 ms delay buffer, no translation
    options = ModelOptions(rotational="paper", loop_rate_hz=fc.loop_rate_hz,
                           delay_steps=math.ceil(0.012 * fc.loop_rate_hz), translation=False)
    t, angles_deg = setpoint_profile(profile, fc.loop_rate_hz)
    sp = np.column_stack([np.radians(angles_deg[a]) for a in ("roll", "pitch", "yaw")]
                         + [np.full(t.size, vehicle.mass * truth.g)])
    y, _ = reference_numpy.closed_loop_simulate(truth.to_vector(), gains.to_vector(),
                                                fc.to_vector(), sp, options=options)
    rng = np.random.default_rng(seed)
    row = {n: i for i, n in enumerate(OUTPUT_NAMES)}
    data = {"t": t}
    data.update({f"{a}_sp": angles_deg[a] for a in ("roll", "pitch", "yaw")})
    data.update({a: np.degrees(y[:, row[a]]) + rng.normal(0.0, ANGLE_NOISE_DEG, t.size)
                 for a in ("roll", "pitch", "yaw")})
    data.update({f"thrust_{i}": y[:, row[f"thrust_{i}"]] + rng.normal(0.0, THRUST_NOISE_N, t.size)
                 for i in range(1, 5)})
    meta = {"recording": {"source": "generated", "origin": "tests/test_fit.py reference_numpy"},
            "vehicle": {"file": str(PAPER_X), "layout": "paper"}}
    return Recording(pd.DataFrame(data), meta), dict(zip(PARAM_NAMES, truth.to_vector()))


def _reference_truth() -> PhysicalParams:
    """The paper's quad with other inertia, motor lag, delay and C_M than its vehicle file."""
    p = load_vehicle(PAPER_X).physical_params()
    factors = np.sqrt(np.outer(INERTIA_FACTORS, INERTIA_FACTORS))
    return p.replace(inertia=p.inertia * factors, tau_motor=0.035, delay=0.0047, c_m=0.0145)


@pytest.fixture(scope="module")
def reference_chirp():
    """The identification chirp (20 s) simulated by the reference, and its truth."""
    return reference_recording(_reference_truth(), "ident_chirp", seed=1)


@pytest.fixture(scope="module")
def chirp_fit(reference_chirp):
    rec, truth = reference_chirp
    # C_M from a single-motor thrust-stand measurement (stand angles only see C_M / Izz)
    return rec, truth, fit(rec, free=["ixx", "iyy", "izz", "tau_motor", "delay"],
                           fixed={"c_m": truth["c_m"]})


@pytest.mark.slow
def test_closed_loop_fit_recovers_truth(chirp_fit):
    rec, truth, res = chirp_fit
    # tau_motor and delay trade off on any recording (the correlation warning is physics, not
    # a failed fit); nothing else may be flagged
    assert res.converged
    assert not [w for w in res.warnings_ if not w.startswith("strongly correlated")], res.warnings_
    for name in res.names:
        assert res.values_[name] == pytest.approx(truth[name], rel=0.02), name
        lo, hi = res.ci95_[name]
        assert lo <= truth[name] <= hi, name
    # the nominal vehicle was clearly wrong: the fit moved every inertia by more than 2 %
    for name in ("ixx", "iyy", "izz"):
        assert abs(res.nominal_[name] / truth[name] - 1) > 0.02


@pytest.mark.slow
def test_fit_lowers_error_on_held_out_part(chirp_fit):
    _, _, res = chirp_fit
    v = res.validation_["per_recording"][0]
    # the fitted model predicts the held-out part to the noise floor, the nominal one does not
    assert v["fitted_deg"] < 1.05 * ANGLE_NOISE_DEG < 0.5 * v["nominal_deg"]
    assert res.residual_rms_["after"][0]["angle_deg"] < res.residual_rms_["before"][0]["angle_deg"]
    assert res.status_["cost_end"] < res.status_["cost_start"]


@pytest.mark.slow
def test_c_m_recovered_when_izz_is_known(reference_chirp):
    rec, truth = reference_chirp
    res = fit(rec, free=["c_m"], fixed={"izz": truth["izz"], "tau_motor": truth["tau_motor"],
                                        "delay": truth["delay"]})
    assert res.values_["c_m"] == pytest.approx(truth["c_m"], rel=0.02)
    assert res.ci95_["c_m"][0] <= truth["c_m"] <= res.ci95_["c_m"][1]


@pytest.mark.slow
def test_open_loop_windows_recover_inertia(reference_chirp):
    rec, truth = reference_chirp
    res = fit(rec, free=["ixx", "iyy", "izz"], mode="open_loop", fixed={"c_m": truth["c_m"]})
    for name in res.names:
        assert res.values_[name] == pytest.approx(truth[name], rel=0.01)


@pytest.mark.slow
def test_fit_takes_interpreted_runs(reference_chirp, tmp_path):
    """A StandRun (a recording interpreted once) fits like the recording it came from."""
    rec, truth = reference_chirp
    kwargs = dict(free=["iyy"], fixed={"c_m": truth["c_m"], "tau_motor": truth["tau_motor"],
                                       "delay": truth["delay"]}, max_iter=3)
    from_rec = fit(rec, **kwargs)
    from_run = fit(stand_run(rec), **kwargs)
    assert from_run.values_ == from_rec.values_
    assert from_run.runs_[0].recording is rec


@pytest.mark.slow
def test_c_m_and_izz_together_are_flagged():
    res = fit(_rec("paper_yaw_steps"), free=["izz", "c_m"], validation_fraction=0.0)
    assert any("c_m" in w and "izz" in w for w in res.warnings_) or \
        sum("wider than the value" in w for w in res.warnings_) == 2


@pytest.mark.slow
def test_unexcited_axis_is_flagged():
    truth = _truth(_rec("paper_pitch_fig16"))
    res = fit(_rec("paper_pitch_fig16"), free=["ixx", "iyy"],
              fixed={"tau_motor": truth["tau_motor"], "delay": truth["delay"]})
    assert any("ixx" in w for w in res.warnings_)  # a pitch-only recording cannot see Ixx
    assert res.values_["iyy"] == pytest.approx(truth["iyy"], rel=0.02)


@pytest.fixture(scope="module")
def emulated_chirp_fit():
    rec = _rec("paper_ident_chirp")
    return rec, fit(rec, free=["ixx", "iyy", "izz", "tau_motor", "delay"],
                    fixed={"c_m": _truth(rec)["c_m"]})


@pytest.mark.slow
def test_replay_fig16_matches_paper_metrics(emulated_chirp_fit):
    """The paper's Tables 6-7 on its emulated stand (the emulator's own TEMA-filtered chain)."""
    _, res = emulated_chirp_fit
    rec = _rec("paper_pitch_fig16")
    nominal = replay(rec)
    fitted = replay(rec, params=PhysicalParams.from_vector(
        [_truth(rec)[k] for k in _truth(rec)]).with_values(
        ixx=res.values_["ixx"], iyy=res.values_["iyy"], izz=res.values_["izz"]))
    assert fitted.fidelity["pitch"]["mae"] < 0.25
    assert fitted.fidelity["pitch"]["mae"] < nominal.fidelity["pitch"]["mae"]
    steady = [s for s in fitted.table7["pitch"] if s["kind"] == "steady"]
    assert len(steady) == 5
    assert all(s["mae"] < 0.25 for s in steady)
    mapes = [s["mape"] for s in steady if s["mape"] is not None]
    assert mapes and all(m < 1.0 for m in mapes)  # Table 7: below 1 %
    t6 = fitted.table6["pitch"]
    assert t6["required_min"] == pytest.approx(-11.96) and t6["required_max"] == pytest.approx(12.06)


def test_segments_found_like_table7():
    t = np.arange(0, 10, 0.01)
    sp = np.where(t < 3, 0.0, np.where(t < 6, -12.0, 12.0))
    segs = find_segments(t, sp)
    assert [s["label"] for s in segs] == ["1", "A", "2", "B", "3"]


def test_fit_refuses_bad_requests():
    rec = _rec("paper_yaw_steps")
    with pytest.raises(InputError, match="cannot free"):
        fit(rec, free=["mass"])
    with pytest.raises(InputError, match="both free and fixed"):
        fit(rec, free=["c_m"], fixed={"c_m": 0.01})
    meta = dict(rec.meta)
    meta["fc"] = {k: v for k, v in meta["fc"].items() if k != "gains"}
    meta["vehicle"] = {"file": str(ROOT / "datasets" / "vehicles" / "paper_x.toml"), "layout": "paper"}
    # the vehicle file has default gains; an inline vehicle without them cannot be fitted closed-loop
    import tomllib

    inline = tomllib.loads((ROOT / "datasets" / "vehicles" / "paper_x.toml").read_text())
    inline["fc"].pop("gains")
    meta["vehicle"] = {"inline": inline, "layout": "paper"}
    with pytest.raises(InputError, match="fc.gains"):
        fit(Recording(rec.data, meta), free=["izz"])


def test_cli_fit_writes_loadable_vehicle(tmp_path):
    out = tmp_path / "fit"
    code = main(["fit", str(GEN / "paper_roll_fig16.csv"), "--free", "ixx,tau_motor",
                 "--fix", "delay=0.0047", "--out", str(out)])
    assert code == 0
    summary = json.loads((out / "fit.json").read_text())
    fitted = load_vehicle(out / "fitted_vehicle.toml")
    truth = _truth(_rec("paper_roll_fig16"))
    assert fitted.inertia[0, 0] == pytest.approx(summary["parameters"]["ixx"]["value"])
    assert fitted.inertia[0, 0] == pytest.approx(truth["ixx"], rel=0.02)
    assert fitted.motor.time_constant == pytest.approx(truth["tau_motor"], rel=0.02)
    assert (out / "fit.png").stat().st_size > 1000


def test_cli_replay_and_bad_dataset(tmp_path, capsys):
    assert main(["replay", str(GEN / "paper_pitch_fig16.csv"), "--out", str(tmp_path / "r")]) == 0
    metrics = json.loads((tmp_path / "r" / "replay.json").read_text())
    assert set(metrics["table6"]) == {"roll", "pitch", "yaw"}
    assert main(["fit", str(tmp_path / "missing.csv"), "--out", str(tmp_path / "f")]) == 2
    assert "missing.csv" in capsys.readouterr().err
    assert main(["fit", str(GEN / "paper_yaw_steps.csv"), "--free", "mass", "--out",
                 str(tmp_path / "f")]) == 2


def test_held_out_block_is_chosen_to_contain_excitation():
    """The yaw-step recording's last quarter only settles (setpoints still within 0.5 deg):
    its held-out block moves to the quarter whose setpoints move most, and says so."""
    from quadtune.identify.fit import EXCITATION_SPAN_DEG

    rec = ROOT / "datasets" / "generated" / "paper_yaw_steps.csv"
    res = fit([rec], free=["izz"], max_iter=3)
    (block,) = res.validation_["per_recording"]
    assert block["recording"].startswith("paper_yaw_steps")
    assert block["excited"] and block["setpoint_span_deg"] >= EXCITATION_SPAN_DEG
    duration = res.traces_[0].t[-1]
    assert block["t_end_s"] < duration - 1.0          # not the settling tail
    assert block["t_end_s"] - block["t_start_s"] == pytest.approx(0.25 * duration, rel=0.01)
    assert not any("has no excitation" in w for w in res.warnings_)
