"""Identification on the shipped emulated recordings (known truth) and its failure modes."""

import json

import numpy as np
import pytest

from quadtune.model import InputError, PhysicalParams, load_vehicle
from quadtune.app.cli import main
from quadtune.identify.fit import fit
from quadtune.data.recording import Recording, load_recording
from quadtune.stand.replay import find_segments, replay

from conftest import ROOT

GEN = ROOT / "datasets" / "generated"


def _rec(name):
    return load_recording(GEN / f"{name}.csv")


def _truth(rec):
    return rec.meta["truth"]["params"]


@pytest.fixture(scope="module")
def chirp_fit():
    rec = _rec("paper_ident_chirp")
    # C_M from a single-motor thrust-stand measurement (stand angles only see C_M / Izz)
    return rec, fit(rec, free=["ixx", "iyy", "izz", "tau_motor", "delay"],
                    fixed={"c_m": _truth(rec)["c_m"]})


def test_closed_loop_fit_recovers_truth(chirp_fit):
    rec, res = chirp_fit
    truth = _truth(rec)
    assert res.converged and not res.warnings_
    for name in res.names:
        assert res.values_[name] == pytest.approx(truth[name], rel=0.02), name
        lo, hi = res.ci95_[name]
        assert lo <= truth[name] <= hi, name
    # the nominal vehicle was clearly wrong: the fit moved every inertia by more than 2 %
    for name in ("ixx", "iyy", "izz"):
        assert abs(res.nominal_[name] / truth[name] - 1) > 0.02


def test_fit_lowers_error_on_held_out_part(chirp_fit):
    _, res = chirp_fit
    v = res.validation_["per_recording"][0]
    assert v["fitted_deg"] < 0.2 * v["nominal_deg"]
    assert res.residual_rms_["after"][0]["angle_deg"] < res.residual_rms_["before"][0]["angle_deg"]
    assert res.status_["cost_end"] < res.status_["cost_start"]


def test_c_m_recovered_when_izz_is_known():
    rec = _rec("paper_yaw_steps")
    truth = _truth(rec)
    base = load_vehicle(ROOT / "datasets" / "vehicles" / "paper_x.toml").inertia
    res = fit(rec, free=["c_m"], fixed={"izz": base[2, 2] * 0.95, "tau_motor": truth["tau_motor"],
                                        "delay": truth["delay"]})
    assert res.values_["c_m"] == pytest.approx(truth["c_m"], rel=0.02)
    assert res.ci95_["c_m"][0] <= truth["c_m"] <= res.ci95_["c_m"][1]


def test_c_m_and_izz_together_are_flagged():
    res = fit(_rec("paper_yaw_steps"), free=["izz", "c_m"], validation_fraction=0.0)
    assert any("c_m" in w and "izz" in w for w in res.warnings_) or \
        sum("wider than the value" in w for w in res.warnings_) == 2


def test_unexcited_axis_is_flagged():
    truth = _truth(_rec("paper_pitch_fig16"))
    res = fit(_rec("paper_pitch_fig16"), free=["ixx", "iyy"],
              fixed={"tau_motor": truth["tau_motor"], "delay": truth["delay"]})
    assert any("ixx" in w for w in res.warnings_)  # a pitch-only recording cannot see Ixx
    assert res.values_["iyy"] == pytest.approx(truth["iyy"], rel=0.02)


def test_open_loop_windows_recover_inertia():
    rec = _rec("paper_ident_chirp")
    truth = _truth(rec)
    res = fit(rec, free=["ixx", "iyy", "izz"], mode="open_loop", fixed={"c_m": truth["c_m"]})
    for name in res.names:
        assert res.values_[name] == pytest.approx(truth[name], rel=0.01)


def test_replay_fig16_matches_paper_metrics(chirp_fit):
    _, res = chirp_fit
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
