"""The search: IPOPT from several starts, the verified outer loop (tighten the bounds where the
hard-model check fails, then pull candidates back towards the current gains until every check
passes), and the baselines. When the current gains violate a constraint and no candidate
both passes every check and beats them, phase one finds gains that meet every constraint
(:func:`quadtune.tuning.feasible.feasible_point`): they are a start (phase two, the objective
from inside the constraints), the anchor of the pull-back and a candidate, and any safe gains
beat the unsafe current ones; when it finds none, the status says which constraint no gains in
the box meet and why."""

from __future__ import annotations

import time
from concurrent.futures import ThreadPoolExecutor

import numpy as np

from quadtune.model import FCConfig, Gains, InputError, PhysicalParams, Vehicle
from quadtune.model.threads import available_cores, default_threads
from quadtune.tuning.firmware_check import (check_files, gain_limits, snapper,
                                            structure_options, target_firmwares, tied_axes,
                                            tied_gains)
from quadtune.tuning.baselines import baseline_of, differential_evolution_baseline, simc_gains
from quadtune.tuning.defaults import (PAYLOAD_ROUNDS, RANDOM_START_RANGE, SAFE_PAYLOAD_TOL_KG,
                                      SCREEN, START_AGREEMENT_RTOL)
from quadtune.tuning.evaluate import aggregate, evaluate
from quadtune.tuning.families import family_checks
from quadtune.tuning.feasible import feasible_point
from quadtune.tuning.outer_loop import FEASIBILITY_START, pull_back, tighten_rounds
from quadtune.tuning.payload_range import check_payload_range, holds_payload_range, remember
from quadtune.tuning.safe_payload import safe_payloads
from quadtune.tuning.problem import Problem
from quadtune.tuning.result import ScenarioResult, SolverRecord, StartRecord, TuneResult
from quadtune.tuning.spec import TuneSpec, payload_scenario, scenario_params

__all__ = ["tune", "available_cores", "default_threads", "informed_starts_agree"]


def _random_starts(problem: Problem, rng) -> list:
    """(label, v0) of the random IPOPT starts: each the best of SCREEN log-uniform samples, by
    the penalised objective."""
    lo_f, hi_f = RANDOM_START_RANGE
    starts = []
    for k in range(problem.spec.multistart):
        cands = np.exp(rng.uniform(np.log(np.maximum(problem.lo, lo_f)),
                                   np.log(np.minimum(problem.hi, hi_f)), size=(SCREEN, problem.lo.size)))
        starts.append((f"random {k + 1}", cands[int(np.argmin([problem.penalised(c) for c in cands]))]))
    return starts


def informed_starts_agree(stats, rtol: float = START_AGREEMENT_RTOL) -> bool:
    """Whether IPOPT from the current gains and from the classical rule converged to one
    optimum: both succeeded and their smooth objectives agree within ``rtol``.

    Parameters
    ----------
    stats : sequence of StartRecord
        The two starts' records.
    rtol : float
        Relative agreement [1].
    """
    objs = [float(s.objective_smooth) for s in stats]
    return (len(stats) == 2 and all(s.success for s in stats)
            and all(np.isfinite(objs)) and abs(objs[0] - objs[1]) <= rtol * min(map(abs, objs)))


def tune(vehicle: Vehicle, params: PhysicalParams, current: Gains, fc: FCConfig | None = None,
         spec: TuneSpec = TuneSpec(), references=(), threads: int | None = None,
         safe_payload: bool = True, families: bool = True, gyro_noise=None) -> TuneResult:
    """Propose PID gains for ``params`` (a fitted vehicle) and the spec's scenarios.

    With a payload interval (``spec.payload_mass_kg``) the proposal is checked on the hard
    model at evenly spaced payloads of the interval, each at every checked offset of
    ``spec.payload_offset_m`` (a point, or a box's corners and centre); the worst points (at
    each offset the worst violating payload, or else the one whose objective lies above the
    solved worst case) are added as scenarios and the problem solved again, up to
    ``PAYLOAD_ROUNDS`` times; in the last round only a proposal that holds every checked
    point is accepted (``TuneResult.payload_range``).

    Parameters
    ----------
    vehicle : Vehicle
        Nominal vehicle (geometry for payloads, mixer, FC formats).
    params : PhysicalParams
        The fitted plant (without payload).
    current : Gains
        The FC's current gains (the warm start and the fallback).
    fc : FCConfig, optional
        Default: from the vehicle.
    spec : TuneSpec
    references : sequence of Reference
        The recorded references of ``spec.reference = "recorded"``.
    threads : int, optional
        IPOPT starts run side by side on this many threads (default: the processor cores
        this process may use, ``$QUADTUNE_THREADS`` if set).
    safe_payload : bool
        Find the largest safe payload at ``spec.payload_offset_m`` (at every checked offset of
        its box) for the current and the proposed gains (``TuneResult.largest_safe_payload``;
        a bisection on the hard-model check).
    families : bool
        Without a target firmware (``spec.firmware`` None) and with an improvement: each
        default firmware family's file holds the physical optimum where that firmware can
        store it and pass, else the proposal re-solved inside its box
        (:func:`quadtune.tuning.families.family_checks`). False: every file holds the optimum.
    gyro_noise : GyroNoise, optional
        The recordings' gyro noise (:func:`quadtune.analysis.noise.gyro_noise`): each axis' D-term
        noise at the motors is a constraint (:mod:`quadtune.tuning.d_noise`).

    Returns
    -------
    TuneResult
        ``safe`` and ``improved`` say whether the proposal satisfies every constraint in every
        scenario (and every checked payload of the interval) and beats the current gains;
        otherwise ``after`` is the current gains.
    """
    t_start = time.perf_counter()
    fc = fc or FCConfig.from_vehicle(vehicle)
    if spec.reference == "recorded" and not references:
        raise InputError("reference = 'recorded' needs recordings whose desired angles move",
                         field="reference")
    label = spec.payload_offset_is_range
    centre = spec.payload_offset_centre_m
    # points (mass, offset) already solved for: the nominal and the spec's payload scenarios
    solved = {(0.0, centre)} | {(s.payload.mass, tuple(s.payload.offset))
                                for s in spec.all_scenarios() if s.payload is not None}
    added, rounds, final = [], [], spec.payload_mass_kg is None
    while True:
        final = final or len(rounds) >= PAYLOAD_ROUNDS
        scenarios = spec.all_scenarios() + [payload_scenario(m, o, label) for m, o in added]
        result, problem, range_check = _tune_scenarios(
            vehicle, params, current, fc, spec, scenarios, references, threads,
            range_accept=final and spec.payload_mass_kg is not None, added=added,
            gyro_noise=gyro_noise)
        rounds.append(result.solver.wall_time_s)
        if final:
            break
        worst = range_check.worst(result.objective_after)
        if not worst:  # every checked payload holds, none is worse than the solved ones
            break
        new = [p for p in dict.fromkeys((m, centre if m == 0 else o) for m, o in worst)
               if p not in solved and p not in added]
        if new:
            added += new  # the worst point of each offset where one fails
        else:
            final = True  # already solved for: the last round accepts only what holds them all
    if families and spec.firmware is None and result.improved:
        t0 = time.perf_counter()
        result.firmware, result.solver.families = family_checks(
            vehicle, params, current, fc, spec, scenarios, references,
            threads or default_threads(), result,
            range_accept=spec.payload_mass_kg is not None, gyro_noise=gyro_noise)
        result.solver.families_s = time.perf_counter() - t0
    if spec.de_baseline:  # on the same cores as the IPOPT starts
        result.baselines["differential_evolution"] = differential_evolution_baseline(
            problem, [r.name for r in result.results], result.solver.threads)
    if safe_payload:
        t0 = time.perf_counter()
        for g, evals in ((result.before, [r.before for r in result.results]),
                         (result.after, [r.after for r in result.results])):
            remember(problem, vehicle, params, g, scenarios, evals)  # checks made already
        result.largest_safe_payload = safe_payloads(problem, vehicle, params, result.before,
                                                    result.after, SAFE_PAYLOAD_TOL_KG)
        result.solver.largest_safe_payload_s = time.perf_counter() - t0
    result.solver.payload_rounds_s = rounds
    result.solver.wall_time_s = time.perf_counter() - t_start
    return result


def _tune_scenarios(vehicle, params, current, fc, spec, scenarios, references, threads,
                    range_accept: bool, added, gyro_noise=None) -> tuple:
    """One solve over ``scenarios``: ``(TuneResult, Problem, RangeCheck or None)``.
    ``range_accept``: a proposal must also hold the payload interval's checks."""
    t_start = time.perf_counter()
    scen_params = [scenario_params(vehicle, params, s) for s in scenarios]
    names = [s.name for s in scenarios]
    n_threads = threads or default_threads()
    # one start at a time (screened) takes every thread inside its evaluations
    problem = Problem(spec, scen_params, fc, current,
                      references if spec.reference == "recorded" else (),
                      limits=gain_limits(vehicle, spec.firmware),
                      structure=structure_options(spec.firmware, vehicle),
                      tied_roll_pitch=tied_gains(spec.firmware),
                      tied_axes=tied_axes(spec.firmware), gyro_noise=gyro_noise,
                      parallel=n_threads if spec.starts == "screened" else 1)
    build_s = time.perf_counter() - t_start

    rng = np.random.default_rng(spec.seed)
    simc = problem.in_bounds(simc_gains(params, fc, current))
    t_nlp = time.perf_counter()
    informed = [("current", problem.v_current), ("classical rule", problem.v_of(simc))]

    def run_start(start):
        label, v0 = start
        t0, c0 = time.perf_counter(), time.thread_time()
        sol = problem.solve(np.clip(v0, problem.lo, problem.hi))
        return sol.v, StartRecord(
            start=label, status=sol.status, success=sol.success, iterations=sol.iterations,
            objective_smooth=problem.smooth_objective(sol.v),
            wall_time_s=time.perf_counter() - t0, threads=problem.parallel,
            # this thread's CPU time: the start's own when it runs on one thread
            cpu_time_s=time.thread_time() - c0 if problem.parallel == 1 else None)

    for tr in problem.trajectories:  # compiled before the threads start
        problem.hard_rollout(tr.n, tr.disturbance is not None)
    if spec.starts == "screened":  # the informed start the smooth model rates better first
        screen = [problem.penalised(np.clip(v0, problem.lo, problem.hi)) for _, v0 in informed]
        informed = [informed[k] for k in np.argsort(screen, kind="stable")]
        first, second = informed[:1], informed[1:]
    else:
        first, second = informed, []
    # the first starts and the checks of the current gains and the classical rule share the
    # threads; the others run only when those do not settle the answer
    n_threads = max(1, min(len(informed) + spec.multistart, n_threads))
    with ThreadPoolExecutor(n_threads) as pool:
        futures = [pool.submit(run_start, s) for s in first]
        before_future = pool.submit(evaluate, problem, current, names)
        simc_future = pool.submit(evaluate, problem, simc, names)
        done = [f.result() for f in futures]
        if second and done[0][1].success:
            others = f"the {second[0][0]} start" + (f" and {spec.multistart} random"
                                                    if spec.multistart else "")
            start_rule = (f"{others} not run: IPOPT converged from the {first[0][0]} start, "
                             f"which has the lower penalised objective ({min(screen):.4g} "
                             f"against {max(screen):.4g})")
        elif second:
            more = second + (_random_starts(problem, rng) if spec.multistart else [])
            done += [f.result() for f in [pool.submit(run_start, s) for s in more]]
            start_rule = (f"the {second[0][0]} start and {spec.multistart} random run: IPOPT "
                             f"did not converge from the {first[0][0]} start")
        elif spec.multistart and informed_starts_agree([d[1] for d in done]):
            start_rule = (f"{spec.multistart} not run: the current-gains and classical-rule "
                             f"starts converged within {START_AGREEMENT_RTOL:.1%} of each other")
        elif spec.multistart:
            done += [f.result() for f in [pool.submit(run_start, s)
                                          for s in _random_starts(problem, rng)]]
            start_rule = (f"{spec.multistart} run: the informed starts did not converge to "
                             "one optimum")
        else:
            start_rule = "none asked for (multistart = 0)"
        before_eval, simc_eval = before_future.result(), simc_future.result()
    runs, solver_stats = [d[0] for d in done], [d[1] for d in done]
    obj_before = aggregate(spec, before_eval)
    current_ok = all(e.ok for e in before_eval)
    nlp_s = time.perf_counter() - t_nlp

    def holds(g):   # the range check's answer, stopping at the first failing point
        return holds_payload_range(problem, vehicle, params, g)

    t_tighten = time.perf_counter()
    best, checked = tighten_rounds(problem, runs, solver_stats, names)
    t_check = time.perf_counter()
    tighten_s = t_check - t_tighten  # the best candidate's check and any re-solves
    snap, accept = snapper(vehicle, spec.firmware), holds if range_accept else None
    chosen, chosen_eval, how = pull_back(problem, runs, solver_stats, best, checked, names,
                                          obj_before, snap, accept)
    feasibility = None
    if chosen is None and not current_ok:
        # phase one: gains that meet every constraint; then the objective from them, and any
        # safe gains beat the unsafe current ones
        feasibility = feasible_point(problem, names, before_eval, [problem.v_of(simc)])
        if feasibility.found:
            runs.append(feasibility.v)
            solver_stats.append(StartRecord(
                start=FEASIBILITY_START, status=feasibility.status, success=True,
                iterations=feasibility.iterations,
                objective_smooth=problem.smooth_objective(feasibility.v),
                wall_time_s=feasibility.seconds, threads=problem.parallel))
            v2, record = run_start(("feasible point", feasibility.v))
            runs.append(v2)
            solver_stats.append(record)
            checked[len(runs) - 2] = feasibility.evaluations
            chosen, chosen_eval, how = pull_back(problem, runs, solver_stats, len(runs) - 1,
                                                  checked, names, np.inf, snap, accept,
                                                  anchor=feasibility.v)
    if chosen is not None and spec.firmware:
        how += f", as {spec.firmware} stores it"
    if chosen is None:
        chosen, chosen_eval = current, before_eval
        if current_ok and spec.payload_mass_kg is not None:
            current_ok = holds(current)
        status = ("no safe improvement found: the current gains are proposed"
                  + ("" if current_ok else " (they violate constraints too, see scenarios)"))
        if feasibility is not None:
            status = (f"no safe gains found: {feasibility.summary()}; the current gains are "
                      "proposed, unsafe: do not flash them")
        improved, safe = False, current_ok
    else:
        status = ("improved and every constraint holds in every scenario"
                  + (" and every checked payload of the interval" if range_accept else "")
                  + f" ({how})")
        if feasibility is not None:
            status = (f"safe gains found: {feasibility.summary()}; the proposal meets every "
                      "constraint in every scenario" + (" and every checked payload of the "
                                                        "interval" if range_accept else "")
                      + f" ({how})")
        improved, safe = True, True
    obj_after = aggregate(spec, chosen_eval)
    range_check = (None if spec.payload_mass_kg is None
                   else check_payload_range(problem, vehicle, params, chosen, added))
    check_s = time.perf_counter() - t_check

    baseline = {"current": baseline_of(spec, before_eval),
                "classical_rule": baseline_of(spec, simc_eval, simc)}
    t_files = time.perf_counter()
    firmware = check_files(vehicle, chosen, target_firmwares(spec),
                           lambda g: evaluate(problem, g, names), lambda ev: aggregate(spec, ev),
                           obj_after, spec.firmware, note=f"status: {status}")
    solver = SolverRecord(starts=solver_stats, start_rule=start_rule, threads=n_threads,
                          variables=problem.var_names, build_s=build_s, nlp_s=nlp_s,
                          tighten_s=tighten_s, check_s=check_s,
                          firmware_files_s=time.perf_counter() - t_files,
                          wall_time_s=time.perf_counter() - t_start)
    result = TuneResult(
        before=current, after=chosen, improved=improved, safe=safe, status=status,
        objective_before=obj_before, objective_after=obj_after,
        results=[ScenarioResult(name=b.name, before=b, after=a) for b, a in zip(before_eval, chosen_eval)],
        baselines=baseline, solver=solver, spec=spec, fc=fc, model_options=problem.hard_opts,
        vehicle=vehicle, firmware=firmware, payload_range=range_check, feasibility=feasibility,
        d_noise=problem.d_noise)
    return result, problem, range_check
