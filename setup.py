"""Package discovery for the two source folders that install under one import name.

``tuner/`` is the package ``quadtune`` and ``model/`` is ``quadtune.model`` (so that a lab
folder's own ``model.py`` cannot shadow them). Every metadata field is in ``pyproject.toml``;
only the package list is computed here, from the folders, so that a new room is installed
without editing a list.
"""

from pathlib import Path

from setuptools import find_packages, setup

ROOT = Path(__file__).resolve().parent
ROOTS = {"quadtune": "tuner", "quadtune.model": "model"}


def packages() -> list[str]:
    """Every package of both source folders, under its ``quadtune`` name."""
    out = []
    for name, folder in ROOTS.items():
        out.append(name)
        out += [f"{name}.{p}" for p in find_packages(str(ROOT / folder))
                if not (name == "quadtune" and p.split(".")[0] == "model")]
    return sorted(out)


if __name__ == "__main__":
    setup(packages=packages(), package_dir=dict(ROOTS))
