"""A fast sample of the mutation fuzzer (benchmarks/fuzz.py runs the long version): every
importer and loader either loads a mutated file or refuses it with a QuadtuneError; none raises
anything else or hangs."""

import random
import sys
import tempfile
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from conftest import ROOT

sys.path.insert(0, str(ROOT / "benchmarks"))
import fuzz  # noqa: E402

TARGETS = {t.kind: t for t in fuzz.targets(quick=True)}
PER_CASE_S = 20.0


@pytest.mark.parametrize("kind", [pytest.param(k, marks=pytest.mark.slow) if k == "blackbox" else k
                                  for k in sorted(TARGETS)])   # decoding a blackbox log takes ~0.5 s
@settings(max_examples=8, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(mutator=st.sampled_from(fuzz.MUTATORS), seed=st.integers(0, 2**32 - 1))
def test_mutant_loads_or_is_refused(kind, mutator, seed):
    target = TARGETS[kind]
    data = mutator(target.path.read_bytes(), random.Random(seed))
    with tempfile.TemporaryDirectory() as tmp:
        out = fuzz.run_case(target, mutator.__name__, data, Path(tmp), PER_CASE_S)
    assert out.status in ("loaded", "warned", "refused"), \
        f"{kind} {target.path.name} {mutator.__name__}: {out.message}"


def test_unmutated_files_load():
    for kind, target in TARGETS.items():
        with tempfile.TemporaryDirectory() as tmp:
            out = fuzz.run_case(target, "none", target.path.read_bytes(), Path(tmp), PER_CASE_S)
        assert out.status == "loaded", f"{kind} {target.path.name}: {out.message}"


def test_summary_counts_failures():
    outcomes = [fuzz.Outcome(kind="ulog", file="a", mutation="m", status="traceback", message="x"),
                fuzz.Outcome(kind="ulog", file="a", mutation="m", status="refused")]
    s = fuzz.summarise(outcomes)
    assert s["tracebacks"] == 1 and s["counts"]["ulog"] == {"traceback": 1, "refused": 1}
