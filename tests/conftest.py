import os
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PAPER_X = ROOT / "datasets" / "vehicles" / "paper_x.toml"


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
    # compiled functions go to a per-run folder unless the caller chose one
    if "QUADTUNE_CACHE" not in os.environ:
        os.environ["QUADTUNE_CACHE"] = str(tmp_path_factory.mktemp("cache"))
    yield
