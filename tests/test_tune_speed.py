"""The tuning NLP's compiled structure: rollout blocks shared by scenarios and step axes, the
quick build swapped for the optimised one, values and derivatives against independent ones."""

import numpy as np
import casadi as ca
import pytest

from quadtune.model import ClosedLoop, Payload
from quadtune.model.compile import compiled_progressive, compiler_available
from quadtune.tuning.defaults import SMOOTH_ABS_EPS, SMOOTH_MAX_BETA
from quadtune.tuning.problem import ROWS_ANGLE, ROWS_CMD, Problem
from quadtune.tuning.tune import TuneSpec, scenario_params

from conftest import ROOT

needs_cc = pytest.mark.skipif(not compiler_available(), reason="no C compiler")


def _problem(payloads=(0.1,)):
    from quadtune.model import FCConfig, Gains, load_vehicle

    vehicle = load_vehicle(ROOT / "datasets" / "vehicles" / "paper_x.toml")
    spec = TuneSpec(de_baseline=False)
    for m in payloads:
        spec = spec.with_payload(Payload(m, (0.0, 0.0, 0.05)))
    params = vehicle.physical_params()
    scen = [scenario_params(vehicle, params, s) for s in spec.all_scenarios()]
    return Problem(spec, scen, FCConfig.from_vehicle(vehicle), Gains.from_dict(vehicle.fc["gains"]))


@needs_cc
def test_progressive_build_quick_then_optimised(tmp_path, monkeypatch):
    monkeypatch.setenv("QUADTUNE_CACHE", str(tmp_path))
    monkeypatch.delenv("QUADTUNE_BUILD", raising=False)  # the optimised build is the subject
    x = ca.SX.sym("x", 3)
    f = ca.Function("speed_probe", [x], [ca.vertcat(ca.sin(x[0]) * x[1] ** 2, ca.exp(x[2]) * x[0])])
    vj = ca.Function("speed_probe_vj", [x], [f(x), ca.jacobian(f(x), x)])
    x0 = np.array([0.3, -1.2, 0.7])
    p = compiled_progressive(f, with_jacobian=True, companions=[vj])
    assert not p.optimised  # a fresh cache: the quick build first
    quick = np.asarray(p.function(x0)).ravel()
    quick_vj = p.companions["speed_probe_vj"]
    assert p.wait(60)
    # the companion comes from the same library as the function, quick or optimised
    assert p.companions["speed_probe_vj"] is not quick_vj
    for g in (quick_vj, p.companions["speed_probe_vj"]):
        val, jac_vj = g(x0)
        np.testing.assert_allclose(np.asarray(val).ravel(), np.asarray(f(x0)).ravel(), rtol=1e-14)
        np.testing.assert_allclose(np.asarray(jac_vj), np.asarray(vj(x0)[1]), rtol=1e-14)
    np.testing.assert_allclose(np.asarray(p.function(x0)).ravel(), np.asarray(f(x0)).ravel(), rtol=1e-14)
    np.testing.assert_allclose(quick, np.asarray(f(x0)).ravel(), rtol=1e-14)
    jac = np.asarray(p.function.jacobian()(x0, np.zeros(2)))
    np.testing.assert_allclose(jac, np.asarray(f.jacobian()(x0, np.zeros(2))), rtol=1e-12)
    assert compiled_progressive(f, with_jacobian=True, companions=[vj]).optimised  # from the cache


@needs_cc
def test_one_library_is_compiled_once_by_processes_asking_at_once(tmp_path):
    """Two processes that need the same library at the same moment (two test workers, two
    batch workers) compile it once: the second waits for the first's build and loads it."""
    import os
    import subprocess
    import sys

    calls = tmp_path / "calls"
    cc = tmp_path / "cc"
    cc.write_text(f'#!/bin/sh\ncase "$*" in *" -c "*) echo x >> {calls}; sleep 1;; esac\n'
                  'exec gcc "$@"\n')
    cc.chmod(0o755)
    code = ("import casadi as ca, numpy as np; from quadtune.model.compile import compiled; "
            "x = ca.SX.sym('x', 2); f = ca.Function('lock_probe', [x], [ca.sin(x) * x[1]]); "
            f"g = compiled(f, cc={str(cc)!r}); print(float(g([0.3, 2.0])[0]))")
    env = dict(os.environ, QUADTUNE_CACHE=str(tmp_path / "cache"))
    procs = [subprocess.Popen([sys.executable, "-c", code], env=env, stdout=subprocess.PIPE,
                              text=True) for _ in range(2)]
    outs = [p.communicate(timeout=120)[0] for p in procs]
    assert all(p.returncode == 0 for p in procs)
    assert [float(o) for o in outs] == [pytest.approx(np.sin(0.3) * 2.0)] * 2
    assert calls.read_text().count("x") == 1
    assert len(list((tmp_path / "cache").glob("lock_probe_*.so"))) == 1


def test_stale_build_folders_are_removed(tmp_path):
    import os
    import time

    from quadtune.model.compile import BUILD_TIMEOUT_S, remove_stale_builds

    old, fresh, lib = tmp_path / ".build_old", tmp_path / ".build_new", tmp_path / "f_0123.so"
    for d in (old, fresh):
        d.mkdir()
        (d / "f.c").write_text("int x;")
    lib.write_text("")
    t = time.time() - BUILD_TIMEOUT_S - 60
    os.utime(old, (t, t))
    os.utime(lib, (t, t))
    assert remove_stale_builds(tmp_path) == [old]
    assert not old.exists() and fresh.exists() and lib.exists()  # a live build, the cache kept


def _smooth_max(x):
    m = x.max()
    return m + np.log(np.exp(SMOOTH_MAX_BETA * (x - m)).sum()) / SMOOTH_MAX_BETA


@pytest.mark.slow
def test_blocks_agree_with_uncompiled_rollouts_and_differences():
    pr = _problem()
    v = pr.v_current * 1.05
    costs, cons = pr.numeric(v)
    # independently: the smooth loop's rollouts, uncompiled, and the costs and constraints in numpy
    loop = ClosedLoop(pr.smooth_opts)
    spec, expect_costs, expect_cons = pr.spec, [], []
    gains = pr.gains_of(v).to_vector()
    for p in pr.scen_params:
        total = 0.0
        for tr in pr.trajectories:
            sp = np.vstack([tr.angles, np.full((1, tr.n), p.mass * p.g)])
            _, y = loop.rollout(tr.n)(loop.initial_state(p), sp, p.to_vector(), gains, pr.fc.to_vector())
            y = np.asarray(y)
            err = np.sqrt(((tr.angles - y[ROWS_ANGLE]) / tr.scale[:, None]) ** 2 + SMOOTH_ABS_EPS)
            total += float(tr.weights @ (err @ tr.time_weights(spec.objective, pr.fc.dt)))
            cmd = y[ROWS_CMD, ::pr.SUBSAMPLE].ravel(order="F")
            peak = y[ROWS_ANGLE[tr.step_axis], ::pr.SUBSAMPLE] / tr.scale[tr.step_axis]
            # the overshoot's excess, and one envelope of both motor-command bounds' excess
            expect_cons += [_smooth_max(peak - (1 + spec.overshoot_max)),
                            _smooth_max(np.concatenate([cmd - (1 - spec.headroom),
                                                        spec.headroom - cmd]))]
        expect_costs.append(total)
    np.testing.assert_allclose(costs, expect_costs, rtol=1e-9)
    np.testing.assert_allclose(cons[:len(expect_cons)], expect_cons, rtol=1e-9, atol=1e-12)
    # the Jacobian (reverse mode through the blocks, in the gains only) against central
    # differences: the one-pass evaluator's, and CasADi's derivative of the plain one
    jac = pr.jacobian(v)
    np.testing.assert_allclose(np.asarray(pr.evaluator_vj(v, *pr.data)[0]).ravel(),
                               np.concatenate([costs, cons]), rtol=1e-13)
    np.testing.assert_allclose(
        np.asarray(pr.evaluator.jacobian()(v, *pr.data, np.zeros(pr.evaluator.size1_out(0)))[0]),
        jac, rtol=1e-13)
    h = 1e-6
    for j in (0, 5, 11):
        dv = np.zeros_like(v)
        dv[j] = h
        fd = (np.asarray(pr.evaluator(v + dv, *pr.data)).ravel()
              - np.asarray(pr.evaluator(v - dv, *pr.data)).ravel()) / (2 * h)
        np.testing.assert_allclose(jac[:, j], fd, rtol=2e-4, atol=1e-6 * np.abs(fd).max())


def test_scenarios_share_one_compiled_block():
    two, four = _problem((0.1,)), _problem((0.05, 0.1, 0.2))
    assert len(two.scen_params) == 2 and len(four.scen_params) == 4
    # three step axes, any number of scenarios: one block of C code
    assert len({id(b) for b in two.built.blocks}) == 1
    assert two.built.blocks[0] is four.built.blocks[0]
    assert four.numeric(four.v_current)[0].shape == (4,)


@needs_cc
@pytest.mark.slow
def test_quick_build_is_swapped_for_the_optimised_one(tmp_path, monkeypatch):
    from quadtune.model.compile import wait_for_builds
    from quadtune.tuning.problem import clear_structures

    monkeypatch.setenv("QUADTUNE_CACHE", str(tmp_path))
    clear_structures()
    monkeypatch.delenv("QUADTUNE_BUILD", raising=False)  # the optimised build is the subject
    try:
        pr = _problem()
        assert not pr.built.optimised  # an empty cache: the -O1 blocks first
        v = pr.v_current * 0.9
        quick = np.concatenate(pr.numeric(v))
        quick_run = pr.solve(pr.v_current)
        wait_for_builds(300)
        full = np.concatenate(pr.numeric(v))
        assert pr.built.optimised
        # the same bits: which build a process loads cannot change its answer
        assert np.array_equal(full, quick)
        full_run = pr.solve(pr.v_current)  # a new solver on the optimised blocks
        assert np.array_equal(full_run.v, quick_run.v)
        assert quick_run.success and quick_run.iterations == full_run.iterations
    finally:
        clear_structures()  # other tests use the shared cache's builds


@needs_cc
@pytest.mark.parametrize("mode", ["once", "quick"])
def test_build_modes_compile_each_library_once(tmp_path, monkeypatch, mode):
    """``QUADTUNE_BUILD`` (``once``: the suite's setting, tests/conftest.py): one build of each
    library, none in the background; ``once`` the optimised one, ``quick`` the quick one
    (:func:`compiled` at the quick level in both)."""
    from quadtune.model.compile import build_mode, compiled

    monkeypatch.setenv("QUADTUNE_CACHE", str(tmp_path))
    monkeypatch.setenv("QUADTUNE_BUILD", mode)
    assert build_mode() == mode
    x = ca.SX.sym("x", 2)
    f = ca.Function(f"mode_probe_{mode}", [x], [ca.sin(x) * x[1]])
    p = compiled_progressive(f)
    assert p.optimised == (mode == "once") and p.wait(0) == (mode == "once")
    assert p.function.name() == f.name() and "external" in str(p.function.class_name()).lower()
    assert np.allclose(np.asarray(p.function([0.3, 2.0])).ravel(), np.sin([0.3, 2.0]) * 2.0)
    assert len(list(tmp_path.glob(f"mode_probe_{mode}_*.so"))) == 1     # nothing else built
    assert not list(tmp_path.glob(".*building")) and not list(tmp_path.glob(".build_*"))
    assert compiled_progressive(f).optimised == (mode == "once")        # the same library
    g = compiled(ca.Function(f"mode_probe2_{mode}", [x], [x * 2]))
    assert float(g([1.0, 2.0])[1]) == 4.0
    # the library's key holds the flags: -O1's, not the default -O3's
    from quadtune.model.compile import DEFAULT_FLAGS, QUICK_FLAGS, shared_library

    src = tmp_path / f"mode_probe2_{mode}.c"     # as compiled() generates it
    cg = ca.CodeGenerator(src.name, {"with_header": False})
    cg.add(ca.Function(f"mode_probe2_{mode}", [x], [x * 2]))
    cg.generate(str(tmp_path) + "/")
    built = {p.name for p in tmp_path.glob(f"mode_probe2_{mode}_*.so")}
    assert built == {shared_library(f"mode_probe2_{mode}", src, QUICK_FLAGS, "gcc",
                                    build=False).name}
    assert shared_library(f"mode_probe2_{mode}", src, DEFAULT_FLAGS, "gcc",
                          build=False).name not in built
    monkeypatch.setenv("QUADTUNE_BUILD", "fast")
    with pytest.raises(ValueError, match="QUADTUNE_BUILD"):
        build_mode()
