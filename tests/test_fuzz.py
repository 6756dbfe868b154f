"""A fast sample of the mutation fuzzer (benchmarks/fuzz.py runs the long version): every
importer and loader either loads a mutated file or refuses it with a QuadtuneError; none raises
anything else or hangs."""

import random
import sys
import tempfile
from pathlib import Path

import pytest
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from conftest import ROOT

sys.path.insert(0, str(ROOT / "benchmarks"))   # fuzz and fuzz_inputs
import fuzz  # noqa: E402

TARGETS = {t.kind: t for t in fuzz.targets(quick=True)}
PER_CASE_S = 20.0


@pytest.mark.parametrize("kind", [pytest.param(k, marks=pytest.mark.slow) if k == "blackbox" else k
                                  for k in sorted(TARGETS)])   # decoding a blackbox log takes ~0.5 s
@settings(max_examples=8, deadline=None, derandomize=True,   # the same sample in every run
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(mutator=st.sampled_from(fuzz.MUTATORS), seed=st.integers(0, 2**32 - 1))
@example(mutator=fuzz.flip_bytes, seed=5763)   # f450 ULog: a parameter's value bytes, not a number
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


# ---- the input kinds of issue 25: log path, compare, spec files, CLI options, library calls --

import fuzz_inputs  # noqa: E402

INPUT_KINDS = [k for k in fuzz_inputs.KINDS if k != "log_tune"]   # whole tunes: the full run


@pytest.mark.parametrize("kind", INPUT_KINDS)
def test_a_fixed_seed_sample_of_each_input_kind(kind, tmp_path):
    """The whole catalogue of impossible inputs (each refused) and 6 random inputs (hypothesis
    strategies for TuneSpec, the CLI and the verbs; mutated spec files and log headers), seed
    0: no traceback, no hang, nothing impossible accepted."""
    cases = fuzz_inputs.input_cases(kind, tmp_path, 6, seed=0)
    assert sum(c.impossible for c in cases) >= 5 and sum(not c.impossible for c in cases) >= 6
    outcomes = [fuzz.run_input(c, PER_CASE_S) for c in cases]
    bad = [(o.file, o.status, o.message) for o in outcomes if o.status in fuzz.FAILURES]
    assert not bad, bad
    assert all(o.status == "refused" for o, c in zip(outcomes, cases) if c.impossible)


def test_a_silent_acceptance_and_a_flash_count_as_failures():
    def accepts():
        return None

    out = fuzz.run_input(fuzz_inputs.Case(kind="spec", name="x", call=accepts, impossible=True),
                         PER_CASE_S)
    assert out.status == "silent"

    def flashes():
        raise fuzz_inputs.FlashOnMutant("FLASH")

    out = fuzz.run_input(fuzz_inputs.Case(kind="log_tune", name="y", call=flashes), PER_CASE_S)
    assert out.status == "flash"
    s = fuzz.summarise([out])
    assert s["flash_on_mutated_input"] == 1 and s["failures"]


@pytest.mark.slow
def test_one_mutated_log_is_tuned_whole_without_flash(tmp_path):
    cases = fuzz_inputs.input_cases("log_tune", tmp_path, 1, seed=0)
    for case in cases:
        out = fuzz.run_input(case, 300.0)
        assert out.status in ("accepted", "refused"), (out.file, out.message)
