"""The C around CasADi's generated functions (model/templates, model.c_templates), read by the
C tools: every source the tuning blocks and the rollouts render from the real model compiles
without a warning under strict flags; a real block built with AddressSanitizer and UBSan runs
clean and gives the bits of the normal build; a work layout wrong by one entry is reported."""

import re
import subprocess
from pathlib import Path

import casadi as ca
import numpy as np
import pytest

from quadtune.model import FCConfig, Gains, Payload, load_vehicle
from quadtune.model import c_gradient
from quadtune.model.c_lanes import LANES
from quadtune.model.c_rollout import ROLLOUT_FLAGS, ROLLOUT_QUICK_FLAGS, loop_rollout_source
from quadtune.model.c_templates import TEMPLATES, WorkLayout, environment
from quadtune.model.compile import compiler_available
from quadtune.tuning.blocks import block, block_source, loop_of
from quadtune.tuning.problem import Problem
from quadtune.tuning.tune import TuneSpec, scenario_params

from conftest import PAPER_X

needs_cc = pytest.mark.skipif(not compiler_available(), reason="no C compiler")

STRICT = ("-std=c99", "-Wall", "-Wextra", "-Wpedantic", "-Wshadow", "-Wstrict-prototypes",
          "-Wcast-qual", "-Wconversion", "-Wsign-conversion", "-Wdouble-promotion", "-Wvla",
          "-Wcast-align", "-Wundef", "-Wwrite-strings", "-Wold-style-definition", "-Wlogical-op",
          "-Wnull-dereference", "-Wduplicated-cond", "-Wfloat-equal", "-Werror")
"""The warnings every hand-written line passes. Not asked: -Wmissing-prototypes (and
-Wmissing-declarations): a library's exported functions are entry points that casadi.external
finds with dlsym, with no header to declare them in (CasADi's own exports have none either)."""
CASADI_RELAXED = {
    "-Wunused-parameter": "CasADi's generated functions all take (arg, res, iw, w, mem) and its "
                          "_release functions (int mem), whether they use them or not",
    "-Wfloat-equal": "CasADi's MX code of mmax's derivative compares doubles exactly (the arg "
                     "max), on purpose",
}
"""Warnings relaxed for CasADi's generated part of a source only (by pragmas around it): the
hand-written part that follows is compiled with all of :data:`STRICT`."""
OWN_PART = "#ifndef QT_WORK_LAYOUT"
"""The first line of the hand-written part (templates/work_layout.h.j2, which every loop
template includes first): everything before it is CasADi's CodeGenerator output."""
SANITIZE = (*ROLLOUT_QUICK_FLAGS, "-fsanitize=address,undefined", "-fno-sanitize-recover=all",
            "-fno-omit-frame-pointer")
"""The sanitizer build of a library: the quick build's flags (bit-identical to the optimised
build's results), AddressSanitizer and UBSan, every report fatal. (No -g: the reports name
the functions from the symbols; debug information made the compile 5x slower.)"""
CHECK_ONLY = ("-O0", *ROLLOUT_FLAGS[1:], "-fsanitize=address")
"""The build that only has to report an overrun (compiles in a quarter of the time)."""
GUARD = 8
"""Entries between the slots of a checking build (poisoned for AddressSanitizer)."""
HARNESS = Path(__file__).with_name("asan_harness.c")
SPECS = {"steps": {}, "disturbance": {"disturbance_weight": 1.0},
         "rate_effort_settle": {"rate_weight": 0.5, "effort_weight": 0.1, "settling_time_s": 0.8,
                                "objective": "ise"}}
"""Tuning specs whose blocks differ in their C: the standard steps (cost and envelopes), a
torque disturbance (one more held input), the rate error, the command effort and a settling
band in the reduction."""


def _problem(**spec_kw) -> Problem:
    vehicle = load_vehicle(PAPER_X)
    spec = TuneSpec(de_baseline=False, **spec_kw).with_payload(Payload(0.1, (0.0, 0.0, 0.05)))
    params = vehicle.physical_params()
    scen = [scenario_params(vehicle, params, s) for s in spec.all_scenarios()]
    return Problem(spec, scen, FCConfig.from_vehicle(vehicle), Gains.from_dict(vehicle.fc["gains"]))


@pytest.fixture(scope="module")
def problems():
    return {label: _problem(**kw) for label, kw in SPECS.items()}


def _sources(problems) -> dict:
    """label -> C source of every distinct rollout block and compiled rollout of the specs."""
    out = {}
    for label, pr in problems.items():
        n_fc = pr.fc.to_vector().size
        for key in dict.fromkeys(pr.block_key(tr) for tr in pr.trajectories):
            name = block(key, n_fc).function.name()
            out[f"{label}:{name}"] = block_source(key, n_fc)
    pr = problems["steps"]
    for opts in (pr.smooth_opts, pr.hard_opts):
        loop = loop_of(opts)
        for disturbance in (False, True):
            names = ["x0", "sp", "p", "gains", "fc"] + (["delta"] if disturbance else [])
            name = f"closed_loop_rollout_{pr.n}{'_disturbed' if disturbance else ''}"
            out[f"{opts.saturation}:{name}"] = loop_rollout_source(
                name, *loop.held_split(disturbance), pr.n, names)
    return out


def _strict_source(code: str) -> str:
    """``code`` with :data:`CASADI_RELAXED` relaxed for CasADi's part only."""
    at = code.index(OWN_PART)
    ignored = "".join(f'#pragma GCC diagnostic ignored "{w}"\n' for w in CASADI_RELAXED)
    return ("#pragma GCC diagnostic push\n" + ignored + code[:at]
            + "#pragma GCC diagnostic pop\n" + code[at:])


def _gcc(args, cwd):
    proc = subprocess.run(["gcc", *args], capture_output=True, text=True, cwd=cwd)
    assert proc.returncode == 0, proc.stderr[-4000:]
    return proc


@needs_cc
@pytest.mark.slow
def test_every_rendered_source_compiles_without_warnings(problems, tmp_path):
    """Each distinct source (the steps and the disturbance spec share their step blocks) at -O2
    with the production flags: -Warray-bounds and -Wstrict-aliasing need -O2's passes (-O1
    misses both). The checking build (QT_GUARD) differs only in what QT_SLOT and QT_EXTENT
    expand to, which only the front end sees: -fsyntax-only gives all its warnings (-O0 adds
    only "defined but not used" of file-scope statics, which those macros cannot change)."""
    sources = _sources(problems)
    assert sum(k.split(":")[1].startswith("tune_block") for k in sources) >= 3
    distinct = {}
    for label, code in sources.items():
        for tag in ("{{", "{%", "{#"):  # nothing of Jinja left
            assert tag not in code[code.index(OWN_PART):], (label, tag)
        distinct.setdefault(code, label)
    for code, label in distinct.items():
        src = tmp_path / f"{label.replace(':', '_')}.c"
        src.write_text(_strict_source(code))
        _gcc(["-O2", *ROLLOUT_FLAGS[1:], *STRICT, "-c", src.name, "-o", "out.o"], tmp_path)
        _gcc(["-fsyntax-only", *ROLLOUT_FLAGS[1:], *STRICT, f"-DQT_GUARD={GUARD}", src.name],
             tmp_path)


def _block_case(pr: Problem):
    """The first step trajectory's block of ``pr``: (loaded block, C source, LANES input sets
    of its (scenario, trajectory) pairs, as lists of arrays in the block's input order)."""
    tr0 = pr.trajectories[0]
    key, n_fc = pr.block_key(tr0), pr.fc.to_vector().size
    blk = block(key, n_fc)
    loop = loop_of(pr.smooth_opts)
    gains = pr.gains_of(pr.v_current * 1.1).to_vector()
    sets = []
    for p in pr.scen_params:
        for tr in pr.trajectories:
            if pr.block_key(tr) != key:
                continue
            axis = np.zeros(3) if tr.step_axis is None else np.eye(3)[tr.step_axis]
            sets.append([gains, loop.initial_state(p), p.to_vector(), pr.fc.to_vector(), tr.angles,
                         tr.time_weights(pr.spec.objective, pr.fc.dt).reshape(1, -1), tr.weights,
                         tr.scale, axis, np.array([pr.spec.effort_weight]),
                         np.array([pr.spec.rate_weight]), pr.rate_norm, pr.limits]
                        + ([] if tr.disturbance is None else [tr.disturbance]))
    assert len(sets) >= LANES and f"{blk.function.name()}_vj_x{LANES}" in blk.companions
    return blk, block_source(key, n_fc), sets[:LANES]


def _calls(blk, sets) -> dict:
    """function name -> (inputs, outputs of the normal build) of every function of the block's
    library: the block, its one-pass companion, the Jacobian, and each of them on LANES sets
    (CasADi's map layout: the sets' inputs side by side)."""
    name = blk.function.name()
    one = [ca.DM(a) for a in sets[0]]
    lanes = [ca.horzcat(*[ca.DM(s[i]) for s in sets]) for i in range(len(one))]
    out = {}
    for fn, args in ((name, one), (f"{name}_x{LANES}", lanes)):
        f = blk.function if fn == name else blk.companions[fn]
        vj = blk.companions[f"{name}_vj" if fn == name else f"{name}_vj_x{LANES}"]
        value = f(*args)
        nominal = ca.DM.zeros(value.sparsity())
        out[fn] = (args, [value])
        out[vj.name()] = (args, list(vj(*args)))
        out[f"jac_{fn}"] = (args + [nominal], list(f.jacobian()(*args, nominal)))
    return out


def _harness(code: str, functions, tmp_path, name: str, flags=SANITIZE) -> Path:
    """An executable of ``code`` and tests/asan_harness.c, the checking build (QT_GUARD)
    compiled with ``flags``."""
    src = tmp_path / f"{name}.c"
    listing = " ".join(f"X({f})" for f in functions)
    src.write_text(_strict_source(code) + f"\n#define QT_HARNESS_FUNCTIONS {listing}\n"
                   + HARNESS.read_text())
    exe = tmp_path / name
    _gcc([*flags, *STRICT, f"-DQT_GUARD={GUARD}", src.name, "-o", exe.name, "-lm"], tmp_path)
    return exe


def _nonzeros(values) -> np.ndarray:
    """The nonzeros of CasADi matrices one after the other, as the harness reads and writes."""
    return np.concatenate([np.asarray(v.nonzeros(), float) for v in values])


def _write_inputs(folder: Path, calls) -> None:
    for fn, (args, _) in calls.items():
        (folder / f"{fn}.in").write_bytes(_nonzeros(args).tobytes())


def _run(exe: Path, folder: Path):
    env = {"ASAN_OPTIONS": "detect_leaks=1:abort_on_error=0",
           "UBSAN_OPTIONS": "print_stacktrace=1", "PATH": "/usr/bin:/bin"}
    return subprocess.run([str(exe), str(folder)], capture_output=True, text=True, env=env)


@needs_cc
@pytest.mark.slow
def test_block_under_sanitizers_is_clean_and_gives_the_same_bits(problems, tmp_path):
    blk, code, sets = _block_case(problems["steps"])
    calls = _calls(blk, sets)
    assert len(calls) == 6
    exe = _harness(code, calls, tmp_path, "block_asan")
    _write_inputs(tmp_path, calls)
    proc = _run(exe, tmp_path)
    assert proc.returncode == 0 and "Sanitizer" not in proc.stderr, proc.stderr[-4000:]
    assert "runtime error" not in proc.stderr, proc.stderr[-4000:]
    for fn, (_, outs) in calls.items():
        got = np.fromfile(tmp_path / f"{fn}.out")
        expect = _nonzeros(outs)
        assert got.size == expect.size, fn
        assert np.array_equal(got, expect), (fn, np.flatnonzero(got != expect)[:10])
        assert np.isfinite(expect).all() and np.abs(expect).max() > 0, fn


@needs_cc
@pytest.mark.slow
@pytest.mark.parametrize("layout, slot, function", [
    ("vj", "y", "{name}_vj"),                      # the scalar loop's outputs, written each step
    ("lane_vj", "LAM2", "{name}_vj_x%d" % LANES),  # the lanes' adjoints, written by lane code
    ("lane_value", "tmp", "{name}_x%d" % LANES),   # a slot that pre's C cuts up in turn
])
def test_a_slot_one_entry_short_is_reported(problems, tmp_path, monkeypatch, layout, slot,
                                            function):
    """The table is the only statement of a layout, so the pointers and the reported size
    cannot disagree; a slot too small for what the code writes into it is reported by the
    checking build (the gap after it is poisoned), in CasADi's code as in the hand-written."""
    tables = c_gradient.work_layouts

    def one_short(*args):
        out = tables(*args)
        size = next(s.size for s in out[layout].slots if s.name == slot)
        out[layout] = out[layout].resized(slot, size - 1)
        return out

    monkeypatch.setattr(c_gradient, "work_layouts", one_short)
    blk, code, sets = _block_case(problems["steps"])
    fn = function.format(name=blk.function.name())
    calls = {fn: _calls(blk, sets)[fn]}
    exe = _harness(code, calls, tmp_path, "short_asan", CHECK_ONLY)
    _write_inputs(tmp_path, calls)
    proc = _run(exe, tmp_path)
    # a write into the poisoned gap (a wide lane store that straddles it is "unknown-crash")
    # from within the function that owns the layout
    assert proc.returncode != 0
    report = proc.stderr
    assert re.search(r"ERROR: AddressSanitizer: (use-after-poison|unknown-crash)", report), report
    assert re.search(r"^WRITE of size \d+", report, re.M), report[-4000:]
    assert re.search(rf"#\d+ 0x[0-9a-f]+ in {fn}(\.localalias)? ", report), report[-4000:]


def test_work_layout_sizes_and_guards():
    held = WorkLayout.of(("x0", 3), ("u", 8), ("e", 0))
    outer = WorkLayout.of(("c", 5), ("tmp", held), ("wk", 7))
    assert (held.size, held.guards) == (11, 1)  # no gap before an empty slot
    assert (outer.size, outer.guards) == (23, 2 + 1)
    assert outer.resized("wk", 6).size == 22
    with pytest.raises(KeyError, match="no slot 'y'"):
        outer.resized("y", 1)


_PROBE = """#include <stdio.h>
#define casadi_real double
{% import "casadi_external.c.j2" as ext %}
{% include "work_layout.h.j2" %}
static void cut(casadi_real* tmp, casadi_real* w) {
{{ ext.carve(held, "tmp") }}
  printf("%ld %ld %ld\\n", (long) (x0 - w), (long) (u - w), (long) (e - w));
}
int main(void) {
  static casadi_real w[1000];
{{ ext.carve(outer, "w") }}
  cut(tmp, w);
  printf("%ld %ld %ld %ld\\n", (long) (c - w), (long) (tmp - w), (long) (wk - w), (long) ({{ ext.extent(outer) }}));
  return 0;
}
"""


@needs_cc
@pytest.mark.parametrize("guard", [0, 5])
def test_carved_pointers_end_where_the_reported_size_ends(tmp_path, guard):
    """The C that the templates render from a layout: the slots follow each other (with the
    checking build's gaps), and the last one ends at the size the work functions report."""
    held = WorkLayout.of(("x0", 3), ("u", 8), ("e", 4))
    outer = WorkLayout.of(("c", 5), ("tmp", held), ("z", 0), ("wk", 7))
    (tmp_path / "probe.c").write_text(environment().from_string(_PROBE).render(held=held,
                                                                                outer=outer))
    _gcc([*STRICT, f"-DQT_GUARD={guard}", "probe.c", "-o", "probe"], tmp_path)
    lines = subprocess.run([str(tmp_path / "probe")], capture_output=True, text=True).stdout
    inner, top = [list(map(int, ln.split())) for ln in lines.splitlines()]
    g = guard
    assert top == [0, 5 + g, 5 + g + 15 + 2 * g + g, outer.size + outer.guards * g]
    assert inner == [5 + g, 5 + g + 3 + g, 5 + g + 3 + g + 8 + g]
    assert top[2] + 7 == top[3]  # the last slot ends at the reported size


def test_templates_are_package_data():
    names = {p.name for p in TEMPLATES.iterdir()}
    assert {"casadi_external.c.j2", "gradient_loop.c.j2", "gradient_lanes.c.j2", "gradient_macros.c.j2",
            "lane_kernel.c.j2", "lane_prelude.h.j2", "rollout_loop.c.j2",
            "work_layout.h.j2"} <= names
