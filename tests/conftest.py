import os
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PAPER_X = ROOT / "datasets" / "vehicles" / "paper_x.toml"


def good_result() -> dict:
    """A tuning result (``TuneResult.to_dict()``) that is better and safe on every count, for
    unit tests of the verdict."""
    return {"improved": True, "safe": True, "status": "improved",
            "objective": {"measure": "itae", "aggregate": "worst", "before": 1.0, "after": 0.5,
                          "ratio": 0.5},
            "scenarios": [{"name": "nominal", "after": {"axes": {
                a: {"phase_margin_deg": 50.0, "gain_margin_db": 10.0, "disk_margin": 0.9}
                for a in ("roll", "pitch", "yaw")}}}],
            "spec": {}}


def shared_data() -> Path:
    """The real recordings of ../shared/data (or $QUADTUNE_SHARED_DATA)."""
    env = os.environ.get("QUADTUNE_SHARED_DATA")
    return Path(env) if env else ROOT.parent / "shared" / "data"


@pytest.fixture(scope="session")
def paper_vehicle():
    from quadtune.model import load_vehicle

    return load_vehicle(PAPER_X)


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
