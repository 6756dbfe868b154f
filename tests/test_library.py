"""The library a lab scripts against (issue 13): ``import quadtune as qt`` from any folder, the
verbs taking paths and recordings alike, inputs refused where they are given, results in the
recordings' units, fit once and tune many."""

from __future__ import annotations

import os
import re
import subprocess
import sys
import tomllib
from pathlib import Path

import numpy as np
import pytest

import quadtune as qt
from quadtune.model import InputError

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT / "datasets" / "generated"
FIG16 = DATA / "paper_pitch_fig16.csv"
ROLL16 = DATA / "paper_roll_fig16.csv"

LAB_MODULES = {  # what a lab folder holds: its own modules with the names of the source folders
    "model.py": "raise RuntimeError('the lab folder model.py was imported')\n",
    "tuner.py": "raise RuntimeError('the lab folder tuner.py was imported')\n",
}


def _lab_folder(tmp_path: Path) -> Path:
    for name, text in LAB_MODULES.items():
        (tmp_path / name).write_text(text)
    (tmp_path / "datasets").symlink_to(ROOT / "datasets")
    return tmp_path


def _run(code: str, cwd: Path, timeout: float):
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    env["MPLBACKEND"] = "Agg"
    return subprocess.run([sys.executable, "-c", code], cwd=cwd, env=env, capture_output=True,
                          text=True, timeout=timeout)


def readme_library_code() -> str:
    """The python blocks of the README's Library section, in order."""
    text = (ROOT / "README.md").read_text(encoding="utf-8")
    section = text.split("## Library\n", 1)[1].split("\n## ", 1)[0]
    return "\n".join(re.findall(r"```python\n(.*?)```", section, re.S))


# ---- the face ------------------------------------------------------------------------------

FACE = ("load_recording", "load_vehicle", "fit", "tune", "TuneSpec", "Scenario", "Payload",
        "write_report", "batch", "replay", "propose", "write_formats", "read_params",
        "FitResult", "TuneResult", "Recording", "InputError")


@pytest.mark.slow
def test_face_names_import_from_a_lab_folder_with_its_own_model_and_tuner(tmp_path):
    lab = _lab_folder(tmp_path)
    code = ("import quadtune as qt\n"
            f"names = {list(FACE)!r}\n"
            "missing = [n for n in names if n not in qt.__all__ or getattr(qt, n) is None]\n"
            "assert not missing, missing\n"
            "import sys; assert 'model' not in sys.modules and 'tuner' not in sys.modules\n"
            "print('ok')\n")
    out = _run(code, lab, 120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "ok"


def test_face_all_is_what_it_resolves():
    for name in qt.__all__:
        assert getattr(qt, name) is not None
    with pytest.raises(AttributeError):
        qt.no_such_name  # noqa: B018


@pytest.mark.slow
def test_readme_library_example_runs_as_written_from_a_lab_folder(tmp_path):
    code = readme_library_code()
    assert "qt.fit(" in code and "for mass_kg in" in code   # both blocks, fit and sweep
    lab = _lab_folder(tmp_path)
    out = _run(code, lab, 900)
    assert out.returncode == 0, out.stderr[-3000:]
    # the sweep printed a line per payload, each with its time
    lines = [ln for ln in out.stdout.splitlines() if re.match(r"\s*\d+ g: objective", ln)]
    assert len(lines) == 5
    assert (lab / "reports" / "my_run" / "report" / "report.html").is_file()
    assert (lab / "pitch_fig16.png").is_file() and (lab / "pitch_fig16_model.png").is_file()


# ---- inputs refused where they are given -------------------------------------------------

@pytest.mark.parametrize("kwargs, field, words", [
    (dict(overshoot_max=3), "overshoot_max", ("fraction", "[0, 1]")),
    (dict(overshoot_max=-0.1), "overshoot_max", ("fraction",)),
    (dict(phase_margin_deg=0.87), "phase_margin_deg", ("deg", "[20, 90]")),
    (dict(gain_margin_db=60), "gain_margin_db", ("dB", "[0, 40]")),
    (dict(headroom=0.5), "headroom", ("fraction", "0.5)")),
    (dict(trust_factor=1.0), "trust_factor", ("(1,",)),
    (dict(rate_i_min_fraction=2), "rate_i_min_fraction", ("fraction",)),
    (dict(settling_time_s=-1), "settling_time_s", (" s,",)),
    (dict(step_deg={"roll": 0.2, "pitch": 500, "yaw": 5}), "step_deg.pitch", ("deg",)),
    (dict(variables="rate_p"), "variables", ("rate_p",)),
    (dict(payload_offset_m=(0, 0)), "payload_offset_m", ("[m]",)),
    (dict(overshoot_max="5 %"), "overshoot_max", ("number",)),
])
def test_tune_spec_refuses_values_naming_parameter_unit_and_range(kwargs, field, words):
    with pytest.raises(InputError) as err:
        qt.TuneSpec(**kwargs)
    assert err.value.field == field
    for w in words:
        assert w in err.value.message, err.value.message


def test_tune_spec_accepts_the_ends_of_its_ranges():
    spec = qt.TuneSpec(overshoot_max=0.0, phase_margin_deg=90, gain_margin_db=0, headroom=0.0)
    assert spec.overshoot_max == 0.0 and spec.phase_margin_deg == 90.0
    assert qt.TuneSpec.from_dict(spec.to_dict()) == spec


def test_a_payload_where_a_scenario_belongs_is_refused_at_construction():
    with pytest.raises(InputError) as err:
        qt.TuneSpec(scenarios=(qt.Payload(0.1),))
    assert err.value.field == "scenarios[0]" and "Scenario" in err.value.message
    with pytest.raises(InputError):
        qt.Scenario("heavy", payload=0.1)
    with pytest.raises(InputError) as err:
        qt.Scenario("soft", inertia_scale=0)
    assert err.value.field == "inertia_scale"
    ok = qt.TuneSpec(scenarios=[qt.Scenario("heavy", qt.Payload(0.2))])
    assert isinstance(ok.scenarios, tuple)


def test_with_payload_adds_a_scenario_and_keeps_the_spec_s():
    spec = qt.TuneSpec(scenarios=(qt.Scenario("soft", inertia_scale=1.2),))
    out = spec.with_payload(qt.Payload(0.1, (0.0, 0.0, 0.05)))
    names = [s.name for s in out.all_scenarios()]
    assert names[:2] == ["nominal", "soft"] and len(names) == 3
    assert out.scenarios[-1].payload.mass == pytest.approx(0.1)
    assert spec.with_payload(None) == spec
    with pytest.raises(InputError):
        spec.with_payload(0.1)


@pytest.mark.parametrize("free, words", [
    (["Ixx"], ("Ixx", "ixx", "lower case")),
    ("ixx", ("sequence",)),
    ([], ("at least one",)),
    (["ixx", "inertia_scale"], ("inertia_scale",)),
])
def test_fit_refuses_free_naming_the_parameter_and_the_valid_names(free, words):
    from quadtune.identify.fit import FREE_PARAMETERS, fit

    for verb in (qt.fit, fit):
        with pytest.raises(InputError) as err:
            verb(FIG16, free=free)
        assert err.value.field == "free"
        assert "--free" not in str(err.value)
        for w in words:
            assert w in err.value.message
    with pytest.raises(InputError) as err:
        qt.fit(FIG16, free=["Ixx"])
    assert all(n in err.value.message for n in FREE_PARAMETERS)


def test_fit_refuses_bad_fixed_values():
    with pytest.raises(InputError) as err:
        qt.fit(FIG16, fixed={"ixx": 0.01})        # also free by default
    assert err.value.field == "fixed"
    with pytest.raises(InputError) as err:
        qt.fit(FIG16, free=["izz"], fixed={"c_m": "0.01"})
    assert err.value.field == "fixed.c_m"


def test_tune_refuses_what_is_not_a_spec_or_payload():
    with pytest.raises(InputError) as err:
        qt.tune(FIG16, spec={"overshoot_max": 0.05})
    assert err.value.field == "spec"
    with pytest.raises(InputError) as err:
        qt.tune(FIG16, payload=0.1)
    assert err.value.field == "payload"


# ---- results in the recordings' units ----------------------------------------------------

def _hand_fit(rec, tau_factor: float = 1.0):
    """A FitResult made by hand around one interpreted recording (no solve)."""
    from quadtune.identify.result import FitResult
    from quadtune.stand.run import stand_run

    run = stand_run(rec)
    tau = run.params.tau_motor
    return FitResult(names=["tau_motor"], mode="closed_loop", values_={"tau_motor": tau * tau_factor},
                     nominal_={"tau_motor": tau}, stderr_={"tau_motor": 0.0},
                     ci95_={"tau_motor": (tau, tau)}, correlation_=np.eye(1),
                     params_=[run.params.replace(tau_motor=tau * tau_factor)],
                     residual_rms_={}, validation_={}, warnings_=[], status_={},
                     recordings=[rec.path], runs_=[run])


def test_simulate_and_predict_are_in_degrees_like_the_recording():
    rec = qt.load_recording(FIG16).segment(0.0, 6.0)
    fr = _hand_fit(rec)
    sim = fr.simulate(rec)
    assert isinstance(sim, qt.Recording)
    recorded = rec.data["pitch"].to_numpy()
    assert np.ptp(recorded) > 5                          # the steps move the pitch by degrees
    err = sim.data["pitch"].to_numpy() - recorded
    # the emulated stand is near the nominal model: degrees match degrees, radians would not
    assert np.sqrt(np.mean(err ** 2)) < 0.05 * np.ptp(recorded)
    assert np.allclose(sim.data["t"], rec.t)
    pred = fr.predict(rec)
    assert pred.shape == (len(rec.t), 3)
    assert np.allclose(pred[:, 1], sim.data["pitch"])
    # a slower motor is a different model: the prediction moves
    slower = _hand_fit(rec, tau_factor=3.0)
    assert np.abs(slower.predict(rec)[:, 1] - pred[:, 1]).max() > 0.05


def test_validate_names_each_held_out_recording():
    rec = qt.load_recording(FIG16).segment(0.0, 4.0)
    other = qt.load_recording(ROLL16).segment(0.0, 4.0)
    out = _hand_fit(rec).validate([other, other.segment(0.0, 3.0)])
    assert [v["recording"] for v in out] == [other.name] * 2
    assert all(v["fitted_deg"] >= 0 and v["nominal_deg"] >= 0 for v in out)


def test_fitted_vehicle_keeps_the_gains_the_recordings_flew():
    from quadtune.data.table import replace_meta

    rec = qt.load_recording(FIG16)
    flown = {a: dict(t) for a, t in rec.meta["fc"]["gains"].items()}
    flown["roll"]["angle_p"], flown["roll"]["rate_p"] = 4.0, 0.12   # not the vehicle file's
    fc = {**rec.meta["fc"], "gains": flown, "i_limit_nm": [0.25, 0.25, 0.1]}
    fr = _hand_fit(replace_meta(rec, fc=fc).segment(0.0, 2.0))
    data = tomllib.loads(fr.vehicle_toml())
    assert data["fc"]["gains"]["roll"]["angle_p"] == pytest.approx(4.0)
    assert data["fc"]["gains"]["roll"]["rate_p"] == pytest.approx(0.12)
    assert data["fc"]["i_limit_nm"] == pytest.approx([0.25, 0.25, 0.1])
    assert "recorded with" in data["fit"]["fc"]
    vehicle = tomllib.loads(Path(fr.runs_[0].vehicle.path).read_text())
    assert vehicle["fc"]["gains"]["roll"]["angle_p"] != pytest.approx(4.0)


def test_fitted_vehicle_says_when_it_holds_no_gains():
    from dataclasses import replace

    fr = _hand_fit(qt.load_recording(FIG16).segment(0.0, 2.0))
    fr.runs_ = [replace(fr.runs_[0], gains=None)]
    data = tomllib.loads(fr.vehicle_toml())
    assert "gains" not in data.get("fc", {})
    assert data["fit"]["fc"].startswith("none")


def test_correlation_warnings_list_every_pair_beyond_the_threshold():
    from quadtune.identify.fit import CORRELATION_WARNING, correlation_warnings

    corr = np.array([[1, -0.95, 0.1], [-0.95, 1, 0.2], [0.1, 0.2, 1]])
    out = correlation_warnings(["a", "b", "c"], corr)
    assert out == ["strongly correlated estimates: a/b -0.95"]
    assert correlation_warnings(["a", "b"], np.eye(2) * CORRELATION_WARNING) == []


# ---- figures whose labels do not overlap --------------------------------------------------

def _label_boxes(fig):
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    canvas = FigureCanvasAgg(fig)   # the pixels of a PNG (a plot's Figure has no canvas of its own)
    canvas.draw()
    r = canvas.get_renderer()
    boxes = []
    for ax in fig.axes:
        for text in (ax.yaxis.label, ax.xaxis.label, ax.title):
            if text.get_text():
                boxes.append(text.get_window_extent(r))
        boxes += [t.label1.get_window_extent(r) for t in ax.yaxis.get_major_ticks()
                  if t.label1.get_visible() and t.label1.get_text()]
    return boxes


def _overlaps(boxes) -> list:
    return [(a, b) for i, a in enumerate(boxes) for b in boxes[i + 1:]
            if a.overlaps(b) and min(a.width, b.width) > 0]


def test_recording_plot_has_a_panel_per_quantity_and_no_overlapping_labels(tmp_path):
    import matplotlib.pyplot as plt

    rec = qt.load_recording(FIG16)
    fig = rec.plot()
    labels = [ax.get_ylabel() for ax in fig.axes]
    assert labels == ["angle [deg]", "rate [deg/s]", "thrust [N]", "command [1]"]
    assert not _overlaps(_label_boxes(fig))
    plt.close(fig)
    fig = rec.plot(tmp_path / "r.png", columns=["pitch", "pitch_sp"])
    assert len(fig.axes) == 1 and (tmp_path / "r.png").is_file()
    with pytest.raises(InputError):
        rec.plot(columns=["no_such_column"])


def test_replay_plot_labels_do_not_overlap():
    import matplotlib.pyplot as plt

    fig = qt.replay(qt.load_recording(FIG16)).plot()
    assert not _overlaps(_label_boxes(fig))
    plt.close(fig)


# ---- fit once, tune many ------------------------------------------------------------------

@pytest.fixture(scope="module")
def fit_and_tune():
    rec = qt.load_recording(FIG16).segment(0.0, 9.0)
    fit = qt.fit([rec], validate=qt.load_recording(ROLL16).segment(0.0, 6.0))
    run = qt.tune(fit, payload=qt.Payload(0.05, (0.0, 0.0, 0.05)))
    return rec, fit, run


@pytest.mark.slow
def test_fit_validation_is_named_and_its_warnings_are_one_list(fit_and_tune):
    from quadtune.identify.fit import CORRELATION_WARNING

    rec, fit, _ = fit_and_tune
    block = fit.validation_["per_recording"][0]
    assert block["recording"] == rec.name
    # the end of the recording, or the quarter that moves most when the end only settles
    assert block["t_start_s"] < block["t_end_s"] <= rec.t[-1] + 1e-9
    assert block["excited"] is True
    held = fit.validation_["held_out_recordings"]
    assert [h["recording"] for h in held] == [ROLL16.name]
    names, corr = fit.names, np.asarray(fit.correlation_)
    for i in range(len(names)):
        for j in range(i + 1, len(names)):
            pair = f"{names[i]}/{names[j]}"
            listed = any(pair in w for w in fit.warnings_)
            assert listed == (abs(corr[i, j]) >= CORRELATION_WARNING), pair
    assert fit.to_dict()["warnings"] == fit.warnings_
    # the fitted model's traces are what simulate gives for a fitted recording [deg]
    sim = fit.simulate(fit.runs_[0])
    assert np.allclose(np.radians(sim.data["pitch"]), fit.traces_[0].fitted[1], atol=1e-9)


@pytest.mark.slow
def test_tune_from_a_fit_reuses_it_and_tables_are_wide(fit_and_tune):
    _, fit, run = fit_and_tune
    assert run.fit is fit
    table = run.tune.to_pandas()
    assert table.index.names == ["scenario", "axis"]
    assert list(table["overshoot_pct"].columns) == ["before", "after"]
    scenarios = list(dict.fromkeys(table.index.get_level_values("scenario")))
    assert scenarios[0] == "nominal" and scenarios[1].startswith("payload +50")
    long = run.tune.to_pandas(layout="long")
    assert len(long) == 2 * len(table)
    after = long[long.gains == "after"].set_index(["scenario", "axis"])["overshoot_pct"]
    assert np.allclose(after.loc[table.index], table["overshoot_pct"]["after"])
    with pytest.raises(InputError):
        run.tune.to_pandas(layout="tall")
    with pytest.raises(InputError) as err:
        qt.tune(fit, free=["izz"])
    assert err.value.field == "free"
