import os
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PAPER_X = ROOT / "datasets" / "vehicles" / "paper_x.toml"

# every library compiled once, before its first call (model/compile.py build_mode): on the
# suite's 2 saturated cores a quick build first and the optimised one in the background cost
# more CPU (two compiles; the slower code meanwhile) than the first call's wait. Measured on a
# cold cache: the default 908 s CPU (220 s of it gcc); all quick (QUADTUNE_BUILD=quick) 890 s
# (-128 s gcc, +110 s in slower tunes); optimised tuning blocks alone 804 s; the fit's chunks at
# -O1 took test_plan.py and test_fit.py from 141 to 121 s CPU. The tests of the progressive
# build itself unset it (test_tune_speed.py, test_gradient_loop.py).
os.environ.setdefault("QUADTUNE_BUILD", "once")


def good_result(before, after, spec=None):
    """A :class:`~quadtune.tuning.result.TuneResult` from ``before`` to ``after`` (Gains) that is
    better (objective 1.0 -> 0.5) and safe on every count (one scenario, every check of ``spec``
    (default ``TuneSpec()``) holding, margins 50 deg, 10 dB, disk margin 0.9), for unit tests of
    the verdict."""
    import numpy as np

    from quadtune.analysis.step_response import StepMetrics
    from quadtune.model import AXES, FCConfig, ModelOptions, load_vehicle
    from quadtune.tuning.constraints import CONSTRAINTS
    from quadtune.tuning.evaluate import AxisEvaluation, ScenarioEvaluation
    from quadtune.tuning.margins import LoopMargins
    from quadtune.tuning.result import ScenarioResult, SolverRecord, TuneResult
    from quadtune.tuning.spec import TuneSpec

    vehicle = load_vehicle(ROOT / "datasets" / "vehicles" / "racer_5in.toml")
    spec, t = spec or TuneSpec(), np.arange(10) * 0.002

    def evaluation(objective):
        axes = {a: AxisEvaluation(
            metrics=StepMetrics(rise_time_s=0.05, overshoot_pct=2.0, settling_time_s=0.2,
                                final=1.0),
            itae=0.1, ise=0.05,
            margins=LoopMargins(axis=a, gain_margin_db=10.0, phase_margin_deg=50.0,
                                crossover_hz=5.0, phase_crossover_hz=20.0, disk_margin=0.9,
                                stable=True),
            t=t, desired_deg=10.0, angle_deg=np.full(t.size, 10.0), thrust_n=np.ones((4, t.size)),
            cmd=np.full((4, t.size), 0.5)) for a in AXES}
        return ScenarioEvaluation(name="nominal", params=vehicle.physical_params(), axes=axes,
                                  references={}, objective=objective, peak_thrust_n=1.0,
                                  min_thrust_n=1.0,
                                  checks={c.name: True for c in CONSTRAINTS
                                          if c.applies(spec, axes)})

    solver = SolverRecord(starts=[], start_rule="", threads=1, variables=[], build_s=0.0,
                          nlp_s=0.0, tighten_s=0.0, check_s=0.0, firmware_files_s=0.0,
                          wall_time_s=0.0)
    return TuneResult(before=before, after=after, improved=True, safe=True, status="improved",
                      objective_before=1.0, objective_after=0.5,
                      results=[ScenarioResult(name="nominal", before=evaluation(1.0),
                                              after=evaluation(0.5))],
                      baselines={}, solver=solver, spec=spec, fc=FCConfig.from_vehicle(vehicle),
                      model_options=ModelOptions())



def betaflight_pt1(x, fc, dt):
    """Betaflight's PT1 (``filter.c``: ``y += k (x - y)``, ``k = dt / (dt + 1 / (2 pi fc))``),
    written out sample by sample: the tests' own implementation, against which the package's
    filters and the logged D terms are checked. A cutoff of 0 passes ``x`` through."""
    import math

    import numpy as np

    if fc <= 0:
        return np.array(x, dtype=float)
    k = dt / (dt + 1 / (2 * math.pi * fc))
    y, s = np.empty(len(x)), float(x[0])
    for i, v in enumerate(x):
        s += k * (v - s)
        y[i] = s
    return y


def shared_data() -> Path:
    """The real recordings of ../shared/data (or $QUADTUNE_SHARED_DATA)."""
    env = os.environ.get("QUADTUNE_SHARED_DATA")
    return Path(env) if env else ROOT.parent / "shared" / "data"


@pytest.fixture(scope="session")
def paper_vehicle():
    from quadtune.model import load_vehicle

    return load_vehicle(PAPER_X)


PAPER_RECORDINGS = (ROOT / "datasets" / "generated" / "paper_pitch_fig16.csv",
                    ROOT / "datasets" / "generated" / "paper_ident_chirp.csv")
"""The paper's pitch step (Fig. 16) and identification chirp: the stand recordings of the
acceptance case."""


@pytest.fixture(scope="session")
def paper_run():
    """The acceptance case end to end (tests/test_tune.py): the pipeline fits
    :data:`PAPER_RECORDINGS` and tunes with the CLI's spec for +100 g, 5 cm below the centre.
    Its fit also serves tests/test_report.py's run (same recordings, same free parameters)."""
    from quadtune.app.pipeline import tune_recordings
    from quadtune.model import Payload

    return tune_recordings(list(PAPER_RECORDINGS), payload=Payload(0.1, (0.0, 0.0, 0.05)))


# ---- how pytest-xdist shares the suite out (scripts/test.sh: -n logical --dist loadgroup) ----

SHARED_GROUPS = {"test_tune.py": "paper_run", "test_report.py": "paper_run"}
"""Modules whose tests share a session fixture (:func:`paper_run`), run by one worker; every
other module is a group of its own, so that its module fixtures are built once."""
SLOWEST_GROUPS = {
    "test_tune_reference.py": 133, "test_plan.py": 105, "paper_run": 103, "test_batch.py": 91,
    "test_library.py": 78, "test_wheel.py": 74, "test_firmware_tuning.py": 72,
    "test_c_templates.py": 50, "test_batch_kill.py": 50, "test_log_tune_px4.py": 46,
    "test_rate_fit.py": 44, "test_log_pair.py": 38, "test_trust_unsafe.py": 36,
    "test_log_tune.py": 36, "test_fit.py": 35, "test_trust_limits.py": 27, "test_fuzz.py": 25,
    "test_importers.py": 23, "test_emulator.py": 16}
"""Group -> its seconds in a ``-n 2`` run of the suite on this quiet 2-core machine: the
workers take the groups longest first, so that the short ones fill the end; unnamed groups
follow in file order (the run's test time summed to 1214 s over 622 s of wall time)."""


def xdist_group_of(item) -> str:
    """The xdist group of a test: its module's, or the module's shared one."""
    return SHARED_GROUPS.get(item.path.name, item.path.name)


def pytest_configure(config):
    # pytest-xdist declares the marker; without it (-p no:xdist) --strict-markers would refuse it
    config.addinivalue_line("markers", "xdist_group(name): the tests one xdist worker runs")


def pytest_collection_modifyitems(config, items):
    for item in items:
        item.add_marker(pytest.mark.xdist_group(xdist_group_of(item)))
    items.sort(key=lambda item: -SLOWEST_GROUPS.get(xdist_group_of(item), 0.0))   # stable


@pytest.fixture(autouse=True, scope="session")
def _cache_dir(tmp_path_factory):
    # compiled functions go to a per-run folder unless the caller chose one; the workers of a
    # pytest-xdist run share it (a library is built once and renamed into place atomically)
    if "QUADTUNE_CACHE" not in os.environ:
        base = tmp_path_factory.getbasetemp()
        if os.environ.get("PYTEST_XDIST_WORKER"):
            folder = base.parent / "quadtune-cache"
            folder.mkdir(exist_ok=True)
        else:
            folder = tmp_path_factory.mktemp("cache")
        os.environ["QUADTUNE_CACHE"] = str(folder)
    yield


FC_FILE_PATTERNS = ("betaflight_cli*.txt", "px4*.params", "px4_param_set*.txt", "ardupilot*.param")
"""Every flight-controller file quadtune writes, FLASH or DO NOT FLASH."""


def assert_fc_files_follow_the_verdict(folder) -> list:
    """Issue 25's rule on every FC file under ``folder`` (a run folder, a log tune's, a batch's):
    a DO NOT FLASH file (``*.DO_NOT_FLASH.*``) starts with the banner, holds no line a CLI or
    ground station would execute (every line a ``#`` comment) and no save; a file that may be
    flashed exists only where the verdict beside it (``verdict.json`` or ``report.json``) is
    FLASH, holds no "DO NOT FLASH" and ends in its save (Betaflight ``save``, PX4's script
    ``param save``). Returns the files checked."""
    import json

    folder = Path(folder)
    files = sorted({p for pattern in FC_FILE_PATTERNS for p in folder.rglob(pattern)})
    for path in files:
        lines = [ln for ln in path.read_text(encoding="utf-8").splitlines() if ln.strip()]
        if "DO_NOT_FLASH" in path.name:
            assert lines[0].startswith("# DO NOT FLASH:"), path
            assert all(ln.startswith("#") for ln in lines), (path, [ln for ln in lines
                                                                    if not ln.startswith("#")])
            assert not any(ln.strip() in ("save", "param save") for ln in lines), path
            assert any(ln.startswith("# [DO NOT FLASH] ") for ln in lines), path
            continue
        here = path.parent
        if (here / "verdict.json").is_file():
            verdict = json.loads((here / "verdict.json").read_text())["verdict"]
            named = "px4.params" if path.name.startswith("px4_param_set") else path.name
            assert verdict["flash"] and named in verdict["headline"], path   # its script too
        else:
            report = json.loads((here / "report.json").read_text())
            assert report["verdict"] == "FLASH", path
        assert "DO NOT FLASH" not in path.read_text(encoding="utf-8"), path
        if path.name.startswith("betaflight"):
            assert lines[-1] == "save", path
        if path.name.startswith("px4_param_set"):
            assert lines[-1] == "param save", path
    return files
