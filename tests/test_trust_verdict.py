"""A verdict that cannot be fooled (issue 14): no FLASH on a bad fit, a bad recording, or gains
that mean nothing at the loop rate; a failed or unconverged fit is "not tuned", never a proposal.

Each case runs on a copy of a generated recording cropped to a few seconds (the vehicles folder
copied alongside, so that the sidecar's relative vehicle path resolves).
"""

import dataclasses
import json
import shutil
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from conftest import good_result
from quadtune.model import Gains, InputError, QuadtuneError, load_vehicle

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT / "datasets"
RECORDING = "paper_pitch_fig16"        # a pitch step at 2 s
CROP_S = 3.0                           # the step and 1 s of its response
PITCH_FREE = ("iyy", "tau_motor", "delay")   # what a pitch step identifies


def copy_recording(folder: Path, mutate=None, sidecar=None) -> Path:
    """A cropped copy of the recording (and the vehicles) in ``folder``; ``mutate(df)`` edits
    the table, ``sidecar(text)`` the sidecar's text."""
    (folder / "generated").mkdir(parents=True, exist_ok=True)
    if not (folder / "vehicles").exists():
        shutil.copytree(DATA / "vehicles", folder / "vehicles")
    df = pd.read_csv(DATA / "generated" / f"{RECORDING}.csv")
    df = df[df.t < CROP_S].copy()
    if mutate is not None:
        mutate(df)
    csv = folder / "generated" / f"{RECORDING}.csv"
    df.to_csv(csv, index=False)
    text = (DATA / "generated" / f"{RECORDING}.toml").read_text()
    csv.with_suffix(".toml").write_text(sidecar(text) if sidecar else text)
    return csv


def run_cli_tune(csv: Path, out: Path, capsys) -> tuple[int, str]:
    from quadtune.app.cli import main

    code = main(["tune", str(csv), "--no-de", "--no-report", "--out", str(out)])
    return code, capsys.readouterr().err


def assert_no_flash(out: Path):
    verdict = out / "verdict.json"
    if verdict.exists():
        assert json.loads(verdict.read_text())["verdict"]["flash"] is False


@pytest.fixture(scope="module")
def clean_fit(tmp_path_factory):
    """A fit of the clean cropped pitch step, with what it identifies free."""
    import quadtune as qt

    csv = copy_recording(tmp_path_factory.mktemp("clean"))
    return qt.fit(csv, free=PITCH_FREE)


def decide(quality):
    """The verdict on :func:`good_result` with one flashable file and ``quality``."""
    from quadtune.app.verdict import verdict
    from quadtune.report.runfolder import FirmwareRounding

    px4 = FirmwareRounding(format="px4", file="px4.params", sha256=None, tau_unit_nm=None,
                           firmware="px4@1.16", target=True)
    g0 = Gains.from_dict(load_vehicle(DATA / "vehicles" / "racer_5in.toml").fc["gains"])
    return verdict(good_result(g0, g0.replace_axis("roll", rate_p=0.31)), [], {"px4": px4},
                   quality)


# ---------------------------------------------------------------------------------------------
# corrupt samples and no motion: never a proposal
# ---------------------------------------------------------------------------------------------
@pytest.mark.parametrize("column, value", [("thrust_1", 1e300), ("pitch", 1e300)])
def test_cli_tune_refuses_a_sample_of_1e300(tmp_path, capsys, column, value):
    """One corrupt sample: one line, exit 2 (refused at load) or 3 (not tuned), no FLASH."""
    def spike(df):
        df.loc[df.index[len(df) // 2], column] = value

    csv = copy_recording(tmp_path / "data", spike)
    code, err = run_cli_tune(csv, tmp_path / "out", capsys)
    assert code in (2, 3)
    assert len(err.strip().splitlines()) == 1 and "Traceback" not in err
    assert column in err or "not tuned" in err
    assert not (tmp_path / "out" / "gains.json").exists()
    assert_no_flash(tmp_path / "out")


@pytest.mark.slow
def test_no_motion_is_not_tuned(tmp_path):
    """A recording that never moves: the fit sees only noise, nothing is proposed."""
    from quadtune.app.pipeline import NotTunedError, tune_recordings
    from quadtune.tuning.tune import TuneSpec

    def still(df):
        for c in ("roll_sp", "pitch_sp", "yaw_sp", "roll", "pitch", "yaw", "p", "q", "r",
                  "p_sp", "q_sp", "r_sp"):
            df[c] = 0.0

    csv = copy_recording(tmp_path, still)
    with pytest.raises(NotTunedError) as exc:
        tune_recordings(csv, spec=TuneSpec(de_baseline=False, multistart=0))
    assert str(exc.value).startswith("not tuned: ") and "move" in str(exc.value)
    assert exc.value.fit is not None     # what the fit found is handed on for its report


@pytest.mark.slow
def test_unconverged_fit_is_not_tuned(clean_fit):
    """A fit the solver did not finish is not tuned from, even when passed in ready-made."""
    from quadtune.app.pipeline import NotTunedError, tune_recordings
    from quadtune.tuning.tune import TuneSpec

    stuck = dataclasses.replace(clean_fit, status_=dict(clean_fit.status_, converged=False,
                                                        message="no step lowers the cost"))
    with pytest.raises(NotTunedError, match="did not converge") as exc:
        tune_recordings(stuck.runs_, spec=TuneSpec(de_baseline=False, multistart=0),
                        fit_result=stuck)
    assert exc.value.fit is stuck


# ---------------------------------------------------------------------------------------------
# gains that mean nothing at the loop rate
# ---------------------------------------------------------------------------------------------
def test_d_cutoff_above_nyquist_is_refused_before_tuning(tmp_path, capsys):
    from quadtune.app.pipeline import tune_recordings

    csv = copy_recording(tmp_path / "data", sidecar=lambda t: t.replace(
        "d_cutoff_hz = 60.0", "d_cutoff_hz = 1000000.0", 1))
    with pytest.raises(InputError) as exc:
        tune_recordings(csv)
    assert exc.value.field == "fc.gains.roll.d_cutoff_hz"
    assert exc.value.path == str(csv.with_suffix(".toml"))
    assert "250 Hz" in exc.value.message      # Nyquist of the 500 Hz loop
    code, err = run_cli_tune(csv, tmp_path / "out", capsys)
    assert code == 2 and "d_cutoff_hz" in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "out").exists() or not any((tmp_path / "out").iterdir())


# ---------------------------------------------------------------------------------------------
# the verdict: every failing condition of the model is a reason, and a reason is no FLASH
# ---------------------------------------------------------------------------------------------
@pytest.mark.slow
def test_a_good_fit_passes_and_flashes(clean_fit):
    """The control of the cases below: the clean fit passes, and so the verdict flashes."""
    from quadtune.identify.summary import fit_quality

    quality = fit_quality(clean_fit)
    assert quality.passed and quality.tunable and not quality.reasons
    assert decide(quality).flash


@pytest.mark.slow
def test_a_stand_run_warning_blocks_flash(clean_fit):
    from quadtune.identify.summary import fit_quality

    warned = dataclasses.replace(clean_fit, runs_=[
        dataclasses.replace(clean_fit.runs_[0], warnings=("thrust_2: 3 spikes beyond 6 MAD",))])
    quality = fit_quality(warned)
    assert not quality.passed and quality.tunable
    v = decide(quality)
    assert not v.flash and v.decision == "do not flash"
    assert any("spikes" in r for r in v.reasons)


def test_a_failing_fit_quality_blocks_flash():
    from quadtune.identify.summary import NO_FIT, FitQuality

    assert decide(FitQuality(passed=True, tunable=True)).flash
    bad = FitQuality(passed=False, tunable=True, reasons=["angle error RMS 3 deg > 1 deg"])
    v = decide(bad)
    assert not v.flash and "model: angle error RMS 3 deg > 1 deg" in v.reasons
    assert not decide(NO_FIT).flash


@pytest.mark.slow
def test_validation_beyond_the_threshold_is_do_not_flash(tmp_path, clean_fit):
    """The held-out part drifts away from what the model can predict (a gimbal slipping):
    the fitted part still fits, the validation fails, and the verdict is DO NOT FLASH."""
    import quadtune as qt
    from quadtune.identify import defaults as D
    from quadtune.identify.summary import fit_quality

    def drift(df):
        held = df.index[int(len(df) * (1 - D.VALIDATION_FRACTION)):]
        df.loc[held, "pitch"] += np.linspace(0.0, 6.0, held.size)

    fitted = qt.fit(copy_recording(tmp_path, drift), free=PITCH_FREE)
    quality = fit_quality(fitted)
    assert fitted.converged and quality.tunable and not quality.passed
    assert any("held-out part" in r for r in quality.reasons)
    assert not any("fitted part" in r for r in quality.reasons)
    held = fitted.validation_["per_recording"][0]["fitted_deg"]
    assert held > clean_fit.validation_["per_recording"][0]["fitted_deg"]
    v = decide(quality)
    assert not v.flash and any("held-out part" in r for r in v.reasons)


def test_quality_errors_are_project_errors():
    """NotTunedError is a NumericalError: the CLI prints one line and exits with 3."""
    from quadtune.app.pipeline import NotTunedError
    from quadtune.model import NumericalError

    exc = NotTunedError("the model fit did not converge")
    assert isinstance(exc, NumericalError) and isinstance(exc, QuadtuneError)
    assert str(exc) == "not tuned: the model fit did not converge"
