"""The layout's rules, read from the source: arrows point down, nothing private crosses a module,
no import cycle, no module over ~600 lines, ``__all__`` names what the module defines."""

import ast
import importlib
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SOURCES = {"quadtune.model": ROOT / "model", "quadtune": ROOT / "tuner"}

# Rank of each room: a module may import from its own room or from a room of lower rank.
RANK = {"model": 0, "data": 1, "stand": 2, "firmware": 2, "identify": 3, "analysis": 3, "tuning": 4,
        "flightlog": 5, "report": 6, "app": 7}
MAX_LINES = 620   # "about 600": a docstring's worth of slack


def _modules():
    """dotted name -> (path, is_package) for every module of the package."""
    out = {}
    for prefix, folder in SOURCES.items():
        for path in folder.rglob("*.py"):
            rel = path.relative_to(folder).with_suffix("")
            parts = list(rel.parts)
            if prefix == "quadtune" and parts and parts[0] == "model":
                continue
            is_pkg = parts[-1] == "__init__"
            if is_pkg:
                parts = parts[:-1]
            out[".".join([prefix, *parts])] = (path, is_pkg)
    return out


MODULES = _modules()


def _room(name: str) -> str | None:
    """The room of a module; None for the face (``quadtune`` and ``python -m quadtune``)."""
    parts = name.split(".")
    return parts[1] if len(parts) > 1 and parts[1] != "__main__" else None


def _imports(name: str):
    """(imported module, imported names, line) of every import in a module, relative ones
    resolved; names are those of ``from X import a, b``."""
    path, is_pkg = MODULES[name]
    tree = ast.parse(path.read_text(), filename=str(path))
    package = name if is_pkg else name.rpartition(".")[0]
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for a in node.names:
                yield a.name, (), node.lineno
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                if node.level > 1:
                    base = base[: -(node.level - 1)]
                mod = ".".join(base + ([node.module] if node.module else []))
            else:
                mod = node.module or ""
            yield mod, tuple(a.name for a in node.names), node.lineno


def _target(mod: str, names) -> list[str]:
    """The package modules an import statement loads (a submodule named in ``from pkg import m``
    counts as that submodule)."""
    out = []
    if mod in MODULES:
        out.append(mod)
    for n in names:
        if f"{mod}.{n}" in MODULES:
            out.append(f"{mod}.{n}")
    return out


def test_arrows_point_down():
    bad = []
    for name in MODULES:
        src_room = _room(name)
        if src_room is None:   # the face (quadtune/__init__) may import every room
            continue
        for mod, names, line in _imports(name):
            for tgt in _target(mod, names):
                tgt_room = _room(tgt)
                if tgt_room is None:
                    if names != ("__version__",):
                        bad.append(f"{name}:{line} imports the face {tgt}")
                    continue
                if tgt_room == src_room:
                    continue
                if RANK[tgt_room] >= RANK[src_room]:
                    bad.append(f"{name}:{line} ({src_room}) imports {tgt} ({tgt_room})")
    assert not bad, "\n".join(bad)


def test_no_private_name_crosses_a_module():
    bad = []
    for name in MODULES:
        for mod, names, line in _imports(name):
            if not mod.startswith("quadtune") or mod == name:
                continue
            for n in names:
                if n.startswith("_") and not n.startswith("__"):
                    bad.append(f"{name}:{line} imports {mod}.{n}")
            if any(p.startswith("_") and not p.startswith("__") for p in mod.split(".")):
                bad.append(f"{name}:{line} imports the private module {mod}")
    assert not bad, "\n".join(bad)


def test_no_import_cycle():
    graph = {name: set() for name in MODULES}
    for name in MODULES:
        for mod, names, _ in _imports(name):
            for tgt in _target(mod, names):
                # a package's __init__ that re-exports its own modules is not a cycle
                if tgt != name and not (MODULES[tgt][1] and name.startswith(tgt + ".")):
                    graph[name].add(tgt)
    state, stack, cycles = {}, [], []

    def visit(n):
        state[n] = 1
        stack.append(n)
        for m in graph[n]:
            if MODULES[n][1] and m.startswith(n + "."):
                continue   # a package importing its own submodules
            if state.get(m) == 1:
                cycles.append(stack[stack.index(m):] + [m])
            elif m not in state:
                visit(m)
        stack.pop()
        state[n] = 2

    for n in sorted(graph):
        if n not in state:
            visit(n)
    assert not cycles, "\n".join(" -> ".join(c) for c in cycles)


@pytest.mark.parametrize("name", sorted(MODULES))
def test_module_size(name):
    n = len(MODULES[name][0].read_text().splitlines())
    assert n <= MAX_LINES, f"{MODULES[name][0]} has {n} lines (at most ~600)"


@pytest.mark.parametrize("name", sorted(MODULES))
def test_all_names_exist(name):
    module = importlib.import_module(name)
    for n in getattr(module, "__all__", ()):
        assert hasattr(module, n), f"{name}.__all__ names {n!r}, which it does not define"


def test_subpackages_have_their_rooms():
    rooms = {p.name for p in (ROOT / "tuner").iterdir() if (p / "__init__.py").exists()}
    assert set(RANK) - {"model"} <= rooms


def test_every_source_folder_is_an_installed_package():
    """setup.py's package list holds every folder with Python files (each with its __init__)."""
    import runpy

    installed = set(runpy.run_path(str(ROOT / "setup.py"), run_name="setup")["packages"]())
    for prefix, folder in SOURCES.items():
        for path in folder.rglob("*.py"):
            rel = path.parent.relative_to(folder)
            if prefix == "quadtune" and rel.parts[:1] == ("model",):
                continue
            name = ".".join([prefix, *rel.parts])
            assert (path.parent / "__init__.py").is_file(), f"{path.parent} has no __init__.py"
            assert name in installed, f"{name} ({path.parent}) is not installed by setup.py"


def test_every_third_party_import_is_a_declared_dependency():
    """What the package imports outside the standard library is a dependency of pyproject.toml
    (core or an extra): an undeclared one would break a fresh install, even when the test
    environment happens to have it."""
    import re
    import sys
    import tomllib
    from importlib.metadata import packages_distributions

    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    declared = project["dependencies"] + [d for extra in project["optional-dependencies"].values()
                                          for d in extra]
    names = {re.split(r"[\[<>=!~ ;]", d, maxsplit=1)[0].lower().replace("_", "-")
             for d in declared}
    dists = packages_distributions()
    undeclared = []
    for name in MODULES:
        for mod, _, line in _imports(name):
            top = mod.split(".")[0]
            if not top or top == "quadtune" or top in sys.stdlib_module_names:
                continue
            owners = {d.lower().replace("_", "-") for d in dists.get(top, [top])}
            if not owners & names:
                undeclared.append(f"{name}:{line} imports {top} ({', '.join(sorted(owners))})")
    assert not undeclared, "\n".join(undeclared)
