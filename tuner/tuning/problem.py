"""The tuning NLP: reference-tracking costs, time-domain constraints on the standard steps and a
sensitivity bound on every loop at hover, over scaled gains.

The symbolic problem of one structure is built and compiled once per process
(:class:`BuiltProblem`, kept in a :class:`quadtune.model.cache.StructureCache`); a
:class:`Problem` fills it with one spec's data (plants, references, weights, bounds).
"""

from __future__ import annotations

import copy
import hashlib
import math
import threading
from dataclasses import dataclass, replace

import casadi as ca
import numpy as np

from quadtune.model import AXES, GAIN_NAMES, FCConfig, Gains, ModelOptions
from quadtune.model.c_lanes import LANES
from quadtune.model.cache import StructureCache
from quadtune.tuning.defaults import (FEASIBILITY_MAX_ITER, IPOPT_OPTIONS, NLP_FREQ_MIN_HZ,
                                      NLP_FREQUENCIES, NLP_NYQUIST_FRACTION, PENALTY,
                                      RATE_GAIN_GUESS, RATE_NORM_MIN, RATE_P_GUESS, SENS_MIN_BETA,
                                      SUBSAMPLE, TYPICAL_GAIN)
from quadtune.tuning.blocks import (LIMIT_NAMES, ROWS_ANGLE, ROWS_CMD, ROWS_RATE, ROWS_RATE_SP,
                                    ROWS_THRUST, block, clear_blocks, loop_of, n_envelopes,
                                    smooth_max)
from quadtune.tuning.constraints import envelope_bounds, max_violation, peak_sensitivity_bound
from quadtune.tuning.d_noise import loop_d_noise
from quadtune.tuning.give_up import GiveUp
from quadtune.tuning.reference import trajectories
from quadtune.tuning.sensitivity import axis_sensitivity, torque_effectiveness
from quadtune.tuning.spec import TuneSpec

__all__ = ["Problem", "BuiltProblem", "SolveOutcome", "GAVE_UP", "loop_of", "clear_structures",
           "ROWS_ANGLE", "ROWS_RATE", "ROWS_RATE_SP", "ROWS_CMD", "ROWS_THRUST", "LIMIT_NAMES"]

_STRUCTURES = StructureCache("tuning NLP structures")


def clear_structures() -> None:
    """Forget the built NLP structures and closed loops of this process (as a new process
    starts: compiled code stays on disk)."""
    _STRUCTURES.clear()
    clear_blocks()


@dataclass(frozen=True)
class _Evaluators:
    """The compiled problem of one structure: ``values(v, data...) -> out`` (costs per
    scenario, then constraints) and ``with_jacobian(v, data...) -> (out, d out / d v)``."""

    values: ca.Function
    with_jacobian: ca.Function


GAVE_UP = "Gave_Up_Above_Objective"
"""The status of a solve stopped by ``give_up_above`` (:meth:`Problem.solve`)."""


@dataclass(frozen=True)
class SolveOutcome:
    """IPOPT's answer from one start: the scaled gains ``v`` (clipped into the bounds), its
    return status, whether it converged and its iterations."""

    v: np.ndarray
    status: str
    success: bool
    iterations: int


class BuiltProblem:
    """The symbolic problem of one structure, compiled once per process: the evaluator
    ``(v, data...) -> [costs; constraints]``, the same with its Jacobian, and IPOPT solvers
    on them (one per thread: a CasADi solver is not re-entrant)."""

    def __init__(self, key, build):
        self.key = key
        self._build = build
        evaluators, self.shapes, self._blocks = build()
        self.evaluator, self.evaluator_vj = evaluators.values, evaluators.with_jacobian
        self.optimised = all(b.optimised for b in self._blocks)
        self._free: list = []
        self._generation = 0
        self._lock = threading.Lock()

    @property
    def blocks(self) -> list:
        """The :class:`~quadtune.model.compile.Progressive` rollout blocks the evaluator calls
        (one per trajectory; blocks of the same shape are one object)."""
        return list(self._blocks)

    def refresh(self) -> None:
        """Swap in the blocks' optimised builds once all are compiled (a first use on a fresh
        cache runs the quick builds meanwhile); the solvers on the quick ones are dropped."""
        if self.optimised or not all(b.optimised for b in self._blocks):
            return
        evaluators, _, blocks = self._build()
        with self._lock:
            self.evaluator, self.evaluator_vj = evaluators.values, evaluators.with_jacobian
            self._blocks = blocks
            self.optimised = all(b.optimised for b in blocks)
            self._free.clear()
            self._generation += 1

    @classmethod
    def get(cls, key, build) -> "BuiltProblem":
        """The structure ``key``, built by ``build() -> (evaluators, shapes, blocks)`` on first
        use (``blocks``: the :class:`~quadtune.model.compile.Progressive` builds it calls)."""
        return _STRUCTURES.get(key, lambda: cls(key, build))

    def nlp(self, ns: int, nv: int, aggregate: str, max_iter: int, give_up: bool = False):
        """An IPOPT solver ``(x0, p, bounds) -> x`` (reused when free), as ``(tag, solver,
        callback)``: ``callback`` a :class:`~quadtune.tuning.give_up.GiveUp` with ``give_up``,
        else None.

        Its variables are the scaled gains and an epigraph variable ``z``, its objective ``z``:
        the aggregate of the costs (each scenario's for ``"worst"``, their mean for ``"mean"``)
        is a constraint ``<= z`` like the others. So every evaluation IPOPT asks for is of the
        constraints, and their Jacobian comes with their values from one pass of the blocks."""
        self.refresh()
        with self._lock:
            tag = (aggregate, max_iter, self._generation, give_up)
            evaluator, evaluator_vj = self.evaluator, self.evaluator_vj
            for k, (tag_k, _, _) in enumerate(self._free):
                if tag_k == tag:
                    return self._free.pop(k)
        vx, z = ca.MX.sym("v", nv), ca.MX.sym("z")
        p = ca.MX.sym("p", sum(r * c for r, c in self.shapes))
        pieces, o = [], 0
        for r, c in self.shapes:
            pieces.append(ca.reshape(p[o:o + r * c], r, c))
            o += r * c

        # the aggregate's rows (cost - z <= 0): each scenario's cost, or their mean
        agg = ca.DM.eye(ns) if aggregate == "worst" else ca.DM.ones(1, ns) / ns
        n_agg = agg.size1()

        def constraints(rows):  # out, or its Jacobian in v: linear in both
            return ca.vertcat(ca.mtimes(agg, rows[:ns, :]), rows[ns:, :])

        x = ca.vertcat(vx, z)
        out, jac = evaluator_vj(vx, *pieces)
        d_z = ca.vertcat(-ca.DM.ones(n_agg), ca.DM.zeros(out.numel() - ns))
        jac_fun = ca.Function("tune_jac_g", [x, p], [constraints(out) + d_z * z,
                                                     ca.horzcat(constraints(jac), d_z)],
                              ["x", "p"], ["g", "jac_g_x"])
        g = constraints(evaluator(vx, *pieces)) + d_z * z
        callback = GiveUp(nv + 1, g.numel(), n_agg) if give_up else None
        solver = ca.nlpsol("tune", "ipopt", {"x": x, "f": z, "g": g, "p": p},
                           {**IPOPT_OPTIONS, "ipopt.max_iter": max_iter, "jac_g": jac_fun,
                            "calc_lam_p": False,
                            **({"iteration_callback": callback} if give_up else {})})
        return (tag, solver, callback)

    def feasibility_nlp(self, ns: int, nv: int, m: int, max_iter: int):
        """An IPOPT solver of the elastic feasibility problem (reused when free), as
        ``(tag, solver, None)``: variables the scaled gains and one slack ``s_i >= 0`` per constraint
        row, objective ``sum(s)``, rows ``g_i(v) + sign_i s_i`` inside the constraints' bounds
        (``sign`` -1 on rows bounded above, +1 on rows bounded below, the parameter after the
        data). Its minimum is 0 exactly where some gains meet every constraint."""
        self.refresh()
        with self._lock:
            tag = ("feasibility", max_iter, self._generation)
            evaluator, evaluator_vj = self.evaluator, self.evaluator_vj
            for k, (tag_k, _, _) in enumerate(self._free):
                if tag_k == tag:
                    return self._free.pop(k)
        vx, sl = ca.MX.sym("v", nv), ca.MX.sym("s", m)
        n_data = sum(r * c for r, c in self.shapes)
        p = ca.MX.sym("p", n_data + m)
        pieces, o = [], 0
        for r, c in self.shapes:
            pieces.append(ca.reshape(p[o:o + r * c], r, c))
            o += r * c
        sign = p[n_data:]
        x = ca.vertcat(vx, sl)
        out, jac = evaluator_vj(vx, *pieces)
        jac_fun = ca.Function("feasibility_jac_g", [x, p],
                              [out[ns:] + sign * sl, ca.horzcat(jac[ns:, :], ca.diag(sign))],
                              ["x", "p"], ["g", "jac_g_x"])
        g = evaluator(vx, *pieces)[ns:] + sign * sl
        solver = ca.nlpsol("feasibility", "ipopt", {"x": x, "f": ca.sum1(sl), "g": g, "p": p},
                           {**IPOPT_OPTIONS, "ipopt.max_iter": max_iter, "jac_g": jac_fun,
                            "calc_lam_p": False})
        return (tag, solver, None)

    def release(self, item) -> None:
        """Give a solver of :meth:`nlp` or :meth:`feasibility_nlp` back for reuse."""
        with self._lock:
            if item[0][2] == self._generation:  # not built on a replaced evaluator
                self._free.append(item)


class Problem:
    """The NLP for a set of scenarios: reference-tracking costs, time-domain constraints on the
    standard steps and a sensitivity bound on every loop at hover, one compiled function with
    its Jacobian (built once per problem structure and process).

    Parameters
    ----------
    spec : TuneSpec
    scen_params : list of PhysicalParams
        The plant of each scenario.
    fc : FCConfig
    current : Gains
        The current gains: the scale of the variables and the centre of the trust region.
    references : sequence of Reference
        The recorded references (``spec.reference == "recorded"``).
    limits : dict, optional
        ``{(axis, field): (low, high)}`` [physical units]: what the target firmware's parameter
        ranges can represent (:func:`quadtune.tuning.firmware_check.gain_limits`); the NLP's
        bounds are cut to them.
    structure : dict, optional
        :class:`~quadtune.model.ModelOptions` fields of the firmware's controller structure
        (``d_term``, ``yaw_torque_cutoff_hz``).
    tied_roll_pitch : tuple of str
        Gains that roll and pitch share (one firmware parameter), tuned as one variable.
    tied_axes : tuple of str
        Gains that all three axes share (PX4's and Betaflight's one D-term cutoff).
    gyro_noise : GyroNoise, optional
        The recordings' gyro noise: each axis' D noise is bounded (:attr:`d_noise`).
    parallel : int
        Threads of one evaluation: its rollout blocks run side by side (for one IPOPT start
        at a time; concurrent starts each take 1).
    """

    N_FREQ = NLP_FREQUENCIES
    SUBSAMPLE = SUBSAMPLE

    def __init__(self, spec: TuneSpec, scen_params: list, fc: FCConfig, current: Gains,
                 references=(), limits: dict | None = None, structure: dict | None = None,
                 tied_roll_pitch: tuple = (), tied_axes: tuple = (), gyro_noise=None,
                 parallel: int = 1):
        self.spec, self.fc, self.current = spec, fc, current
        self.parallel = max(1, int(parallel))
        self.scen_params = scen_params
        dt = fc.dt
        self.trajectories = trajectories(spec, dt, references)
        self.n = self.trajectories[0].n
        nd = max(int(math.ceil(max(p.delay for p in scen_params) / dt - 1e-9)), 0)
        self.smooth_opts = ModelOptions(loop_rate_hz=fc.loop_rate_hz, translation=False,
                                        saturation="smooth", delay_steps=nd, **(structure or {}))
        self.hard_opts = replace(self.smooth_opts, saturation="hard")
        self.t = np.arange(self.n) * dt
        # decision variables
        g0 = current.to_vector()
        self.var_index, self.var_names = [], []  # gain-vector indices of each variable, names
        tied = set(spec.variables) if spec.tie_roll_pitch else set(tied_roll_pitch)
        for axis in AXES:
            for f in spec.variables:
                if (axis == "pitch" and f in tied) or (axis != "roll" and f in tied_axes):
                    continue
                together = (AXES if f in tied_axes else ("roll", "pitch")
                            if axis == "roll" and f in tied else (axis,))
                self.var_index.append([GAIN_NAMES.index(f"{a}.{f}") for a in together])
                self.var_names.append(f"{'+'.join(together)}.{f}")
        nv = len(self.var_index)
        self.scale = np.empty(nv)
        self.lo, self.hi = np.empty(nv), np.empty(nv)
        for j, idx in enumerate(self.var_index):
            cur = float(np.mean(g0[idx]))
            field_name = self.var_names[j].split(".")[1]
            axis = self.var_names[j].split(".")[0].split("+")[0]
            rate_p = g0[GAIN_NAMES.index(f"{axis}.rate_p")]
            if field_name in RATE_GAIN_GUESS:
                guess = rate_p if field_name == "rate_i" else RATE_GAIN_GUESS[field_name] * rate_p
            elif field_name == "rate_p":
                guess = RATE_P_GUESS
            else:
                guess = TYPICAL_GAIN.get(field_name, 1.0)
            self.scale[j] = cur if cur > 0 else guess
            lo_f = 1.0 / spec.trust_factor if cur > 0 else 0.0
            if field_name == "rate_i" and cur > 0:
                lo_f = max(lo_f, spec.rate_i_min_fraction)
            self.lo[j], self.hi[j] = lo_f, spec.trust_factor
            for (axis_k, field_k), (low, high) in (limits or {}).items():
                if GAIN_NAMES.index(f"{axis_k}.{field_k}") in idx:
                    # the firmware's range is hard; the trust region yields where they do not meet
                    lo_j, hi_j = max(self.lo[j], low / self.scale[j]), min(self.hi[j], high / self.scale[j])
                    if lo_j > hi_j:
                        lo_j, hi_j = low / self.scale[j], high / self.scale[j]
                    self.lo[j], self.hi[j] = lo_j, hi_j
        self.v_current = self.v_of(current, g0)
        self.g0 = g0
        # |S| = |1 + T| <= Ms at the plant input: the Ms that gives every required margin
        self.ms_max = peak_sensitivity_bound(spec)
        self.settle_k = (None if spec.settling_time_s is None
                         else int(round(spec.settling_time_s / dt)))
        self.d_noise = None if gyro_noise is None else loop_d_noise(
            gyro_noise, scen_params[0], current, fc, self.hard_opts, spec)
        structure = (len(scen_params), nv, tuple((tr.n, tr.step_axis, tr.is_cost,
                                                  tr.disturbance is not None)
                                                 for tr in self.trajectories),
                     spec.objective, spec.effort_weight > 0, spec.rate_weight > 0, self.settle_k,
                     self.smooth_opts, self.N_FREQ, self.SUBSAMPLE, self.parallel,
                     self.d_noise is not None)
        # the hard model's compiled rollouts (for the checks) build alongside the NLP's blocks
        hard = threading.Thread(target=self._hard_rollouts, name="hard rollouts")
        hard.start()
        try:
            self.built = BuiltProblem.get(structure, lambda: self._build(structure, self.parallel))
        finally:
            hard.join()
        self.n_costs = len(scen_params)
        self._bounds()
        self.data = self._data()
        self.p_value = self._p_value()

    def gains_of(self, v) -> Gains:
        """The gains of the scaled variables ``v`` (the untuned gains stay current)."""
        g = self.g0.copy()
        for j, idx in enumerate(self.var_index):
            g[idx] = v[j] * self.scale[j]
        return Gains.from_vector(g)

    def v_of(self, gains: Gains, g=None) -> np.ndarray:
        """The scaled variables of ``gains`` (tied gains averaged)."""
        g = gains.to_vector() if g is None else g
        return np.array([np.mean(g[idx]) for idx in self.var_index]) / self.scale

    def in_bounds(self, gains: Gains) -> Gains:
        """``gains`` with the tuned entries clipped into the problem's bounds."""
        return self.gains_of(np.clip(self.v_of(gains), self.lo, self.hi))

    def block_key(self, tr) -> tuple:
        """The key of trajectory ``tr``'s rollout block (:func:`quadtune.tuning.blocks.block`)."""
        spec = self.spec
        return (tr.n, tr.step_axis is not None, tr.is_cost, tr.disturbance is not None,
                spec.objective, spec.effort_weight > 0, spec.rate_weight > 0, self.settle_k,
                self.smooth_opts, self.SUBSAMPLE)

    def _build(self, structure, parallel: int = 1) -> "_Evaluators":
        """The symbolic problem: ``(v, data...) -> [cost per scenario; constraints]``, and the
        same with its Jacobian in ``v``; the rollout blocks of one evaluation run on
        ``parallel`` threads."""
        loop = loop_of(self.smooth_opts)
        nx, ns, nv = loop.n_states, len(self.scen_params), len(self.var_index)
        n_freq = self.N_FREQ
        sym = {}

        def arg(name, rows, cols=1):
            sym[name] = ca.MX.sym(name, rows, cols)
            return sym[name]

        v = ca.MX.sym("v", nv)
        g_fixed, emap, scale = arg("g_fixed", len(GAIN_NAMES)), arg("E", len(GAIN_NAMES), nv), arg("scale", nv)
        fcv, x0s = arg("fc", self.fc.to_vector().size), arg("x0s", nx, ns)
        ps = arg("ps", len(self.scen_params[0].to_vector()), ns)
        zc, zs, kappa = arg("zc", n_freq), arg("zs", n_freq), arg("kappa", 3, ns)
        effort, rate_weight, rate_norm = arg("effort_weight", 1), arg("rate_weight", 1), arg("rate_norm", 3)
        limits = arg("limits", len(LIMIT_NAMES))
        if self.d_noise is not None:   # its weights and band frequencies: the data
            nb = self.d_noise.weight.shape[1]
            noise = (arg("noise_weight", 3, nb), arg("noise_cos", nb))
        traj = [(arg(f"ref{j}", 3, tr.n), arg(f"tw{j}", 1, tr.n), arg(f"w{j}", 3), arg(f"s{j}", 3),
                 arg(f"d{j}", 3) if tr.disturbance is not None else None)
                for j, tr in enumerate(self.trajectories)]
        gains = g_fixed + ca.mtimes(emap, scale * v)
        dgains_dv = emap * ca.repmat(scale.T, len(GAIN_NAMES), 1)
        progressive = [block(self.block_key(tr), self.fc.to_vector().size)
                       for tr in self.trajectories]
        # every (scenario, trajectory) pair of one block is one mapped call, over ``parallel``
        # threads: its values, and from the block's one-pass companion its values and Jacobian;
        # LANES pairs per call where the block has lane code
        pairs = [(k, j) for k in range(ns) for j in range(len(self.trajectories))]
        value_of, vj_value_of, vj_jac_of = {}, {}, {}
        for blk in dict.fromkeys(progressive):
            group = [(k, j) for k, j in pairs if progressive[j] is blk]
            name = blk.function.name()
            lanes = f"{name}_vj_x{LANES}" in blk.companions
            n_real = len(group)
            if lanes:  # whole sets of LANES pairs: the last pair repeated
                group += [group[-1]] * (-n_real % LANES)
            trs = [self.trajectories[j] for _, j in group]
            cols = [ca.horzcat(*c) for c in zip(*[
                (x0s[:, k], ps[:, k], traj[j][0], traj[j][1], traj[j][2], traj[j][3],
                 ca.DM.zeros(3) if tr.step_axis is None else ca.DM(np.eye(3)[tr.step_axis]))
                + (() if traj[j][4] is None else (traj[j][4],)) for (k, j), tr in zip(group, trs)])]
            x0_m, p_m, ref_m, tw_m, w_m, s_m, axis_m = cols[:7]
            args = [gains, x0_m, p_m, fcv, ref_m, tw_m, w_m, s_m, axis_m, effort, rate_weight,
                    rate_norm, limits] + cols[7:]
            calls = len(group) // LANES if lanes else len(group)
            how = ("thread", parallel) if parallel > 1 and calls > 1 else ("serial",)
            value_fn = blk.companions[f"{name}_x{LANES}"] if lanes else blk.function
            vj_fn = blk.companions[f"{name}_vj_x{LANES}" if lanes else f"{name}_vj"]
            vals = value_fn.map(calls, *how)(*args)
            vj_vals, vj_jac = vj_fn.map(calls, *how)(*args)
            n_gain = len(GAIN_NAMES)
            for i, pair in enumerate(group[:n_real]):
                value_of[pair], vj_value_of[pair] = vals[:, i], vj_vals[:, i]
                vj_jac_of[pair] = ca.mtimes(vj_jac[:, i * n_gain:(i + 1) * n_gain], dgains_dv)

        def stacked(of_pair):
            """Rows of the blocks' outputs (column vectors or Jacobian rows) as the evaluator
            stacks them: the cost of each scenario (the sum of its trajectories' first rows),
            then every block's constraint rows."""
            costs, cons = [], []
            for k in range(ns):
                total = 0
                for j, tr in enumerate(self.trajectories):
                    rows = of_pair[k, j]
                    if tr.is_cost:
                        total += rows[0, :]
                        rows = rows[1:, :]
                    cons.append(rows)
                costs.append(total)
            return ca.vertcat(*costs, *cons)

        ms = []
        for k in range(ns):
            sens = axis_sensitivity(ps[:, k], gains, kappa[:, k], zc, zs, self.fc.dt,
                                    self.smooth_opts.gyro_filters, self.smooth_opts.d_filters)
            for i in range(3):  # smallest |1 + L|^2 of each loop (a smooth minimum)
                ms.append(-smooth_max(-sens[i * n_freq:(i + 1) * n_freq], SENS_MIN_BETA))
        if self.d_noise is not None:   # the D-term noise per axis over its limit's (<= 1)
            ms += self.d_noise.rows(gains, *noise)
        ms = ca.vertcat(*ms)
        out = ca.vertcat(stacked(value_of), ms)
        names = list(sym)
        data = [sym[n] for n in names]
        tag = hashlib.sha256(repr(structure).encode()).hexdigest()[:10]
        values = ca.Function(f"tune_problem_{ns}_{nv}_{tag}", [v] + data, [out], ["v"] + names,
                             ["out"])
        both = [ca.vertcat(stacked(vj_value_of), ms),
                ca.vertcat(stacked(vj_jac_of), ca.jacobian(ms, v))]
        with_jacobian = ca.Function(f"tune_problem_vj_{ns}_{nv}_{tag}", [v] + data, both,
                                    ["v"] + names, ["out", "jac_out_v"])
        return _Evaluators(values, with_jacobian), [d.shape for d in data], progressive

    def _bounds(self, tighten: dict | None = None):
        """Bounds of the outputs after the costs and the blocks' ``limits`` (smooth maxima are
        conservative), tightened by ``tighten`` (``headroom``, ``overshoot``: fractions; ``ms``:
        factor on the allowed peak sensitivity) where the hard-model check found the smooth
        model optimistic."""
        spec = self.spec
        t = {"headroom": 0.0, "overshoot": 0.0, "ms": 1.0, **(tighten or {})}
        ns = len(self.scen_params)
        limits = envelope_bounds(spec, t)   # the constraints' smooth counterparts
        self.limits = np.array([limits[k] for k in LIMIT_NAMES])
        n_env = ns * sum(n_envelopes(tr.step_axis is not None, self.settle_k is not None)
                         for tr in self.trajectories)  # each <= 0
        lb = [-np.inf] * n_env + [1.0 / (self.ms_max * t["ms"]) ** 2] * (3 * ns)  # |1 + L|^2 >= 1 / Ms^2
        ub = [0.0] * n_env + [np.inf] * (3 * ns)
        if self.d_noise is not None:   # variance over the limit's <= 1 on the bounded axes
            lb, ub = lb + [-np.inf] * 3, ub + [1.0 if a else np.inf for a in self.d_noise.active]
        self.lbg, self.ubg = np.array(lb), np.array(ub)
        n_agg = ns if spec.aggregate == "worst" else 1  # the aggregate's rows: cost - z <= 0
        self.lbg_nlp = np.concatenate([np.full(n_agg, -np.inf), self.lbg])
        self.ubg_nlp = np.concatenate([np.zeros(n_agg), self.ubg])

    def _p_value(self) -> np.ndarray:
        return np.concatenate([np.asarray(d, float).ravel(order="F") for d in self.data])

    def _data(self) -> list:
        """The numeric inputs after ``v``, in the order of :meth:`_build`."""
        spec, dt = self.spec, self.fc.dt
        loop = loop_of(self.smooth_opts)
        nv = len(self.var_index)
        g_fix = self.g0.copy()
        e = np.zeros((len(GAIN_NAMES), nv))
        for j, idx in enumerate(self.var_index):
            g_fix[idx] = 0.0
            e[idx, j] = 1.0
        omega = np.logspace(math.log10(2 * math.pi * NLP_FREQ_MIN_HZ),
                            math.log10(NLP_NYQUIST_FRACTION * math.pi / dt), self.N_FREQ)
        # rate errors are normalised by the rate demand of the reference under the current gains
        self.rate_norm = np.maximum([getattr(self.current, a).angle_p for a in AXES], RATE_NORM_MIN)
        data = [g_fix, e, self.scale, self.fc.to_vector(),
                np.column_stack([loop.initial_state(p) for p in self.scen_params]),
                np.column_stack([p.to_vector() for p in self.scen_params]),
                np.cos(omega * dt), np.sin(omega * dt),
                np.column_stack([torque_effectiveness(p, self.fc) for p in self.scen_params]),
                np.array([spec.effort_weight]), np.array([spec.rate_weight]), self.rate_norm]
        self._limits_at = len(data)
        data.append(self.limits)
        if self.d_noise is not None:
            data += [self.d_noise.weight, self.d_noise.cos_theta]
        for tr in self.trajectories:
            data += [tr.angles, tr.time_weights(spec.objective, dt).reshape(1, -1), tr.weights,
                     tr.scale]
            if tr.disturbance is not None:
                data.append(tr.disturbance)
        return data

    def tighten(self, tighten: dict | None) -> None:
        """Tighten the NLP's bounds (see :meth:`_bounds`); None: back to the spec's."""
        self._bounds(tighten)
        self.data = list(self.data)  # copies of for_plants keep theirs
        self.data[self._limits_at] = self.limits
        self.p_value = self._p_value()

    @property
    def evaluator(self) -> ca.Function:
        """``(v, data...) -> [costs; constraints]`` (its blocks' best build so far)."""
        self.built.refresh()
        return self.built.evaluator

    @property
    def evaluator_vj(self) -> ca.Function:
        """``(v, data...) -> ([costs; constraints], d/dv)``: :attr:`evaluator` with its
        Jacobian, from one pass of the blocks."""
        self.built.refresh()
        return self.built.evaluator_vj

    def numeric(self, v):
        """(costs per scenario, constraint values) for gains ``v``."""
        out = np.asarray(self.evaluator(v, *self.data)).ravel()
        return out[:self.n_costs], out[self.n_costs:]

    def jacobian(self, v) -> np.ndarray:
        """The Jacobian of ``[costs; constraints]`` in the scaled gains ``v``."""
        return np.asarray(self.evaluator_vj(v, *self.data)[1])

    def _hard_rollouts(self) -> None:
        for tr in self.trajectories:
            self.hard_rollout(tr.n, tr.disturbance is not None)

    def hard_rollout(self, n: int | None = None, disturbance: bool = False):
        """The hard-limited model and its compiled rollout over ``n`` steps on numpy arrays
        (:meth:`~quadtune.model.ClosedLoop.rollout_numpy`; built on first use)."""
        loop = loop_of(self.hard_opts)
        return loop, loop.rollout_numpy(n or self.n, compiled=True, disturbance=disturbance)

    def for_plants(self, scen_params: list) -> "Problem":
        """This problem with other plants, for the hard-model checks only
        (:func:`quadtune.tuning.evaluate.evaluate`): the same model, references, spec and
        compiled rollouts, no new NLP. The plants must share this problem's transport delay
        steps (payload variants do)."""
        other = copy.copy(self)
        other.scen_params = list(scen_params)
        return other

    def aggregate(self, costs) -> float:
        """Worst case or mean of per-scenario costs (``spec.aggregate``)."""
        costs = np.asarray(costs, float).ravel()
        return float(costs.max() if self.spec.aggregate == "worst" else costs.mean())

    def solve(self, v0, give_up_above: float | None = None) -> "SolveOutcome":
        """IPOPT from ``v0``. Safe to call from several threads.

        ``give_up_above`` (optional): an answer is of use only below this objective; IPOPT
        stops (status :data:`GAVE_UP`) once its objective has stayed above it for
        ``FAMILY_GIVE_UP_ITER`` iterations in a row outside the smooth constraints
        (:class:`~quadtune.tuning.give_up.GiveUp`)."""
        costs0 = self.numeric(v0)[0]
        x0 = np.concatenate([v0, [self.aggregate(costs0)]])
        lbx = np.concatenate([self.lo, [-np.inf]])
        ubx = np.concatenate([self.hi, [np.inf]])
        item = self.built.nlp(self.n_costs, len(self.var_index), self.spec.aggregate,
                              self.spec.max_iter, give_up=give_up_above is not None)
        try:
            _, solver, callback = item
            if callback is not None:
                callback.reset(give_up_above, self.lbg, self.ubg)
            sol = solver(x0=x0, p=self.p_value, lbx=lbx, ubx=ubx, lbg=self.lbg_nlp, ubg=self.ubg_nlp)
            st = solver.stats()
            gave_up = callback is not None and callback.gave_up
        finally:
            self.built.release(item)
        v = np.asarray(sol["x"]).ravel()[:len(self.var_index)]
        return SolveOutcome(v=np.clip(v, self.lo, self.hi),
                            status=GAVE_UP if gave_up else st["return_status"],
                            success=bool(st["success"]), iterations=int(st["iter_count"]))

    def least_violation(self, v0, tighten: dict | None = None) -> tuple:
        """The gains closest to meeting every constraint, from ``v0``: IPOPT on the elastic
        feasibility problem (:meth:`BuiltProblem.feasibility_nlp`) with the bounds tightened
        by ``tighten`` (:meth:`_bounds`), so that a feasible answer lies inside them.

        Returns
        -------
        (SolveOutcome, float)
            The scaled gains and their violation of the spec's bounds (0: every constraint
            met on the smooth model).
        """
        self.tighten(tighten)
        try:
            _, g = self.numeric(v0)
            bounded_above = np.isfinite(self.ubg)
            sign = np.where(bounded_above, -1.0, 1.0)
            s0 = np.maximum(np.where(bounded_above, g - self.ubg, self.lbg - g), 0.0)
            m, nv = len(g), len(self.var_index)
            item = self.built.feasibility_nlp(self.n_costs, nv, m, FEASIBILITY_MAX_ITER)
            try:
                solver = item[1]
                sol = solver(x0=np.concatenate([v0, s0]),
                             p=np.concatenate([self.p_value, sign]),
                             lbx=np.concatenate([self.lo, np.zeros(m)]),
                             ubx=np.concatenate([self.hi, np.full(m, np.inf)]),
                             lbg=self.lbg, ubg=self.ubg)
                st = solver.stats()
            finally:
                self.built.release(item)
            v = np.clip(np.asarray(sol["x"]).ravel()[:nv], self.lo, self.hi)
        finally:
            self.tighten(None)
        _, g = self.numeric(v)            # against the spec's bounds
        violation = float(np.maximum(np.where(bounded_above, g - self.ubg, self.lbg - g),
                                     0.0).sum())
        return (SolveOutcome(v=v, status=st["return_status"], success=bool(st["success"]),
                             iterations=int(st["iter_count"])), violation)

    def constraint_violation(self, v) -> float:
        """The largest violation of the smooth constraints at gains ``v`` (0: every one met),
        IPOPT's measure of a point's infeasibility (the max-norm, in each row's unit)."""
        _, g = self.numeric(v)
        return max_violation(g, self.lbg, self.ubg)

    def smooth_objective(self, v) -> float:
        """The smooth model's objective at gains ``v`` (the NLP's, without its constraints)."""
        return self.aggregate(self.numeric(v)[0])

    def penalised(self, v) -> float:
        """Objective plus a penalty on constraint violation (the derivative-free baseline's)."""
        costs, g = self.numeric(v)
        viol = np.maximum(g - self.ubg, 0).sum() + np.maximum(self.lbg - g, 0).sum()
        return self.aggregate(costs) + PENALTY * viol
