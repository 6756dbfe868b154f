"""Tuning references besides the standard steps: doublets and the recorded desired angles; the
parallel starts; the objective's time weights checked against a direct computation."""

import math

import numpy as np
import pandas as pd
import pytest

from quadtune.model import AXES, GAIN_NAMES, OUTPUT_NAMES, ClosedLoop, FCConfig, Gains, InputError, ModelOptions, Payload
from quadtune.app.cli import main
from quadtune.data.recording import load_recording
from quadtune.stand.run import stand_run
from quadtune.tuning.tune import Reference, Trajectory, TuneSpec, tune

from conftest import ROOT

GEN = ROOT / "datasets" / "generated"
PAYLOAD = Payload(0.1, (0.0, 0.0, 0.05))
QUICK = dict(de_baseline=False, multistart=0)
ONE = dict(families=False)   # the references, not the firmware families, are these tests' subject


@pytest.fixture(scope="module")
def plant(paper_vehicle):
    """The emulator's true plant of the paper vehicle (as a fit would give it)."""
    from quadtune.model import PhysicalParams

    rec = load_recording(GEN / "paper_pitch_fig16.csv")
    truth = PhysicalParams.from_vector(list(rec.meta["truth"]["params"].values()))
    base = paper_vehicle.physical_params().replace(inertia=truth.inertia, tau_motor=truth.tau_motor,
                                                   delay=truth.delay, c_m=truth.c_m)
    return base, Gains.from_dict(paper_vehicle.fc["gains"]), FCConfig.from_vehicle(paper_vehicle)


def _itae_direct(t, r, y, scale):
    """ITAE of a piecewise-constant reference, the clock restarting at every change of r."""
    total, t0 = 0.0, 0.0
    prev = 0.0
    dt = t[1] - t[0]
    for k in range(t.size):
        if abs(r[k] - prev) > 1e-9:
            t0 = t[k]
        prev = r[k]
        total += (t[k] - t0) * abs(r[k] - y[k]) / scale * dt
    return total


def test_time_weights_restart_at_each_change():
    dt = 0.01
    ang = np.zeros((3, 100))
    ang[1, :30] = 0.1
    ang[1, 30:60] = -0.1
    tr = Trajectory("d", ang, np.array([0, 1.0, 0]), np.full(3, 0.1), None)
    w = tr.time_weights("itae", dt) / dt
    assert w[0] == 0 and w[29] == pytest.approx(0.29) and w[30] == 0 and w[60] == 0
    assert w[99] == pytest.approx(0.39)
    step = Trajectory("s", np.full((3, 50), 0.1), np.ones(3), np.ones(3), 0)
    assert np.allclose(step.time_weights("itae", dt), np.arange(50) * dt * dt)
    chirp = Trajectory("c", np.sin(np.linspace(0, 20, 100))[None].repeat(3, 0), np.ones(3),
                        np.ones(3), None)
    # a chirp from zero moves from sample 1 on: one manoeuvre, timed from there
    assert np.allclose(chirp.time_weights("itae", dt), np.maximum(np.arange(100) - 1, 0) * dt * dt)
    assert np.allclose(step.time_weights("ise", dt), dt)
    # a ramp restarts the clock once, at its first sample, and its error counts from there
    ramp = np.zeros((3, 12))
    ramp[1, 2:6] = np.linspace(0.01, 0.04, 4)
    ramp[1, 6:] = 0.04
    w = Trajectory("r", ramp, np.ones(3), np.ones(3), None).time_weights("itae", dt) / dt ** 2
    assert np.allclose(w, [0, 1, 0, 1, 2, 3, 4, 5, 6, 7, 8, 9])
    # no reference motion at all (disturbance rejection): the clock runs from the start
    still = Trajectory("z", np.zeros((3, 10)), np.ones(3), np.ones(3), None)
    assert np.allclose(still.time_weights("itae", dt) / dt ** 2, np.arange(10))


@pytest.mark.slow
def test_doublets_lower_their_cost_and_match_a_direct_simulation(paper_vehicle, plant):
    base, current, fc = plant
    spec = TuneSpec(reference="doublets", **QUICK).with_payload(PAYLOAD)
    res = tune(paper_vehicle, base, current, fc, spec, **ONE)
    assert res.improved and res.safe, res.status
    assert res.objective_after < 0.9 * res.objective_before
    # the objective is the ITAE of the doublets, recomputed here from a plain simulation
    sc = res.scenarios[0]
    from quadtune.tuning.tune import scenario_params

    p = scenario_params(paper_vehicle, base, spec.all_scenarios()[0])
    loop = ClosedLoop(ModelOptions(loop_rate_hz=fc.loop_rate_hz, translation=False,
                                   delay_steps=math.ceil(p.delay * fc.loop_rate_hz - 1e-9)))
    n = int(round(spec.duration_s * fc.loop_rate_hz))
    nd = int(round(spec.doublet_s * fc.loop_rate_hz))
    t = np.arange(n) * fc.dt
    for gains, key in ((res.before, "before"), (res.after, "after")):
        total = 0.0
        for i, axis in enumerate(AXES):
            r = np.zeros(n)
            r[:nd], r[nd:2 * nd] = spec.step_deg[axis], -spec.step_deg[axis]
            sp = np.zeros((n, 4))
            sp[:, i] = np.radians(r)
            sp[:, 3] = p.mass * p.g
            y = np.degrees(loop.simulate(p, gains, fc, sp)["y"][:, OUTPUT_NAMES.index(axis)])
            total += _itae_direct(t, r, y, spec.step_deg[axis])
        assert sc[key]["objective"] == pytest.approx(total, rel=1e-6)
    # the standard steps still carry the constraints and the reported metrics
    assert sc["after"]["axes"]["pitch"]["overshoot_pct"] <= 5.05
    refs = res.results[0].before.references
    assert list(refs) == ["roll doublet", "pitch doublet", "yaw doublet"]
    r_deg = refs["pitch doublet"].desired_deg
    assert r_deg[1, 0] == 10.0 and r_deg[1, nd] == -10.0 and r_deg[1, 2 * nd] == 0.0


@pytest.mark.slow
def test_recorded_reference_window_and_outputs(paper_vehicle, plant, tmp_path):
    base, current, fc = plant
    run = stand_run(load_recording(GEN / "paper_pitch_fig16.csv"))
    ref = Reference.from_run(run, window_s=3.0)
    k_move = np.nonzero(np.abs(run.setpoints[:, 1]) > math.radians(0.05))[0][0]
    assert ref.angles.shape == (1500, 3)
    # starts 0.25 s before the desired pitch first moves and follows the recording
    k0 = k_move - 125
    assert np.array_equal(ref.angles, run.setpoints[k0:k0 + 1500, :3] - run.setpoints[k0, :3])
    # relative to the window's start, yaw unwrapped: a heading of 179 deg is no manoeuvre
    from dataclasses import replace as dc_replace

    sp = run.setpoints.copy()
    sp[:, 2] = np.radians(179.0) + np.where(np.arange(sp.shape[0]) > k_move, np.radians(3.0), 0.0)
    sp[:, 2] = (sp[:, 2] + np.pi) % (2 * np.pi) - np.pi  # wrapped as a log has it
    yawed = Reference.from_run(dc_replace(run, setpoints=sp), window_s=3.0)
    assert np.allclose(np.degrees(yawed.angles[:, 2]), np.where(np.arange(1500) > 125, 3.0, 0.0))
    spec = TuneSpec(reference="recorded", reference_window_s=3.0, **QUICK).with_payload(PAYLOAD)
    res = tune(paper_vehicle, base, current, fc, spec, references=[ref], **ONE)
    assert res.improved and res.safe, res.status
    assert res.objective_after < res.objective_before
    paths = res.save(tmp_path)
    table = pd.read_csv(paths["reference"])
    pitch = table[(table.scenario == "payload +100 g") & (table.axis == "pitch")]
    assert len(pitch) == 1500
    assert np.allclose(pitch["desired"], np.degrees(ref.angles[:, 1]), atol=1e-5)
    assert (tmp_path / "reference.png").stat().st_size > 0
    # the recorded manoeuvre is tracked better after (its error integral is smaller)
    err = lambda col: np.abs(pitch[col] - pitch["desired"]).sum()  # noqa: E731
    assert err("after") < err("before")


@pytest.mark.slow
@pytest.mark.parametrize("starts", ["screened", "informed"])
def test_parallel_starts_give_the_serial_answer(paper_vehicle, plant, starts):
    base, current, fc = plant
    spec = TuneSpec(de_baseline=False, multistart=1, starts=starts).with_payload(PAYLOAD)
    one = tune(paper_vehicle, base, current, fc, spec, threads=1, **ONE)
    two = tune(paper_vehicle, base, current, fc, spec, threads=2, **ONE)
    assert two.solver.threads == 2 and one.solver.threads == 1
    labels = [s.start for s in one.solver.starts]
    if starts == "informed":  # both informed starts side by side; the random one only when
        assert labels[:2] == ["current", "classical rule"]  # they do not reach one optimum
    else:  # one start, its rollouts on both threads
        assert labels[0] in ("current", "classical rule")
        assert two.solver.starts[0].threads == 2
    assert labels == [s.start for s in two.solver.starts]
    assert np.array_equal(one.after.to_vector(), two.after.to_vector())
    for a, b in zip(one.solver.starts, two.solver.starts):
        assert a.iterations == b.iterations


def test_reference_errors(paper_vehicle, plant, tmp_path):
    base, current, fc = plant
    with pytest.raises(InputError, match="steps") as err:
        TuneSpec(reference="chirp")
    assert err.value.field == "reference"
    with pytest.raises(InputError, match="does not fit") as err:
        TuneSpec(reference="doublets", doublet_s=1.0, duration_s=1.5)
    assert err.value.field == "doublet_s"
    for bad in ({"rate_weight": "high"}, {"disturbance_nm": 0.1}, {"reference_window_s": math.nan},
                {"disturbance_nm": {"roll": "x"}}, {"step_deg": {"roll": 10.0}}, {"multistart": 1.5},
                {"disturbance_weight": True}, {"starts": "all"}):
        with pytest.raises(InputError) as err:
            TuneSpec(**bad)
        assert err.value.field.split(".")[0] == next(iter(bad))
    toml = tmp_path / "spec.toml"
    toml.write_text('rate_weight = "high"\n')
    with pytest.raises(InputError, match="finite number") as err:
        TuneSpec.from_toml(toml)
    assert err.value.path == str(toml) and err.value.field == "rate_weight"
    with pytest.raises(InputError, match="needs recordings"):
        tune(paper_vehicle, base, current, fc, TuneSpec(reference="recorded", **QUICK))
    # a recording whose desired angles never move: the CLI names the file and exits with 2
    src = GEN / "paper_pitch_fig16.csv"
    flat = tmp_path / "flat.csv"
    data = pd.read_csv(src)
    data[["roll_sp", "pitch_sp", "yaw_sp"]] = 0.0
    data.to_csv(flat, index=False)
    (tmp_path / "flat.toml").write_text((GEN / "paper_pitch_fig16.toml").read_text()
                                        .replace('"../vehicles/', f'"{GEN.parent}/vehicles/'))
    assert Reference.from_run(stand_run(load_recording(flat)), 4.0) is None
    code = main(["tune", str(flat), "--reference", "recorded", "--no-fit", "--no-de",
                 "--no-report", "--out", str(tmp_path / "o")])
    assert code == 2
    assert not (tmp_path / "o" / "gains.json").exists()


def test_disturbance_rollout_holds_attitude_against_a_torque_step(paper_vehicle, plant):
    """A constant input torque: the attitude deviates, the rate integrator brings it back; its
    deviation grows when the I gain goes down (what the disturbance objective measures)."""
    base, current, fc = plant
    loop = ClosedLoop(ModelOptions(loop_rate_hz=fc.loop_rate_hz, translation=False, delay_steps=3))
    n = 1500
    roll = loop.rollout(n, disturbance=True)
    sp = np.zeros((4, n))
    sp[3] = base.mass * base.g
    d = np.array([0.1, 0.0, 0.0])
    peaks = []
    for scale in (1.0, 0.3):
        g = Gains.from_dict(paper_vehicle.fc["gains"]).to_vector()
        g[GAIN_NAMES.index("roll.rate_i")] *= scale
        _, y = roll(loop.initial_state(base), sp, base.to_vector(), g, fc.to_vector(), d)
        r = np.degrees(np.asarray(y)[OUTPUT_NAMES.index("roll")])
        assert r.max() > 0.1 and abs(r[-1]) < 0.5 * r.max()  # pushed positive, recovering
        assert np.abs(np.asarray(y)[OUTPUT_NAMES.index("pitch")]).max() < 0.02 * r.max()
        peaks.append(np.sum(np.abs(r)))
    assert peaks[1] > 1.5 * peaks[0]


@pytest.mark.slow
def test_disturbance_objective_keeps_the_integral_action(paper_vehicle, plant):
    base, current, fc = plant
    free = TuneSpec(rate_i_min_fraction=0.0, **QUICK)
    steps_only = tune(paper_vehicle, base, current, fc, free, **ONE)
    with_dist = tune(paper_vehicle, base, current, fc,
                     TuneSpec(rate_i_min_fraction=0.0, disturbance_weight=5.0, **QUICK), **ONE)
    assert steps_only.improved and with_dist.improved and with_dist.safe
    for axis in ("roll", "pitch"):
        assert getattr(with_dist.after, axis).rate_i > 1.5 * getattr(steps_only.after, axis).rate_i
    names = list(with_dist.results[0].before.references)
    assert names == ["roll disturbance", "pitch disturbance", "yaw disturbance"]


@pytest.mark.slow
def test_rate_weight_is_data_of_the_shared_problem(paper_vehicle, plant):
    """Problems of one structure share compiled code; the rate weight must still act linearly."""
    from quadtune.tuning.tune import Problem, evaluate, scenario_params

    base, current, fc = plant
    costs, hard = [], []
    for w in (0.5, 1.0, 2.0):
        spec = TuneSpec(rate_weight=w, **QUICK)
        p = [scenario_params(paper_vehicle, base, s) for s in spec.all_scenarios()]
        problem = Problem(spec, p, fc, current)
        costs.append(problem.numeric(problem.v_current)[0][0])
        hard.append(evaluate(problem, current, ["nominal"])[0].objective)
    assert costs[1] - costs[0] > 0
    assert costs[2] - costs[1] == pytest.approx(2 * (costs[1] - costs[0]), rel=1e-9)
    # the hard-model verification scores the rate error the same way (smooth |x| aside)
    assert hard[2] - hard[1] == pytest.approx(costs[2] - costs[1], rel=0.02)


@pytest.mark.slow
def test_pipeline_counts_a_repeated_manoeuvre_once():
    """fig16 and fig17 (+100 g) fly the same desired angles: one reference, not two."""
    from quadtune.app.pipeline import tune_recordings

    spec = TuneSpec(reference="recorded", reference_window_s=1.5, **QUICK)
    run = tune_recordings([GEN / "paper_pitch_fig16.csv", GEN / "paper_pitch_fig17_payload100g.csv"],
                          spec=spec, do_fit=False, **ONE)
    assert [s["name"] for s in run.tune.scenarios] == ["nominal", "payload +100 g"]
    assert list(run.tune.results[0].before.references) == ["recorded: paper_pitch_fig16.csv"]
    assert run.tune.to_dict()["objective"]["reference"] == "recorded"
