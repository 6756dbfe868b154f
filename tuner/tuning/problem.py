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
from dataclasses import replace

import casadi as ca
import numpy as np

from quadtune.model import (AXES, GAIN_NAMES, OUTPUT_NAMES, PARAM_NAMES, ClosedLoop, FCConfig, Gains,
                            ModelOptions)
from quadtune.model.cache import StructureCache
from quadtune.model.compile import Progressive, compiled_progressive
from quadtune.tuning.defaults import (IPOPT_OPTIONS, NLP_FREQ_MIN_HZ, NLP_FREQUENCIES,
                                      NLP_NYQUIST_FRACTION, PENALTY, RATE_GAIN_GUESS, RATE_NORM_MIN,
                                      RATE_P_GUESS, SENS_MIN_BETA, SETTLE_BAND, SETTLE_EPS,
                                      SMOOTH_ABS_EPS, SMOOTH_MAX_BETA, SUBSAMPLE, TYPICAL_GAIN)
from quadtune.tuning.reference import trajectories
from quadtune.tuning.sensitivity import axis_sensitivity, torque_effectiveness
from quadtune.tuning.spec import TuneSpec

__all__ = ["Problem", "BuiltProblem", "hard_loop", "clear_structures", "ROWS_ANGLE", "ROWS_RATE",
           "ROWS_RATE_SP", "ROWS_CMD", "ROWS_THRUST"]

ROWS_ANGLE = [OUTPUT_NAMES.index(a) for a in AXES]
"""Rows of the model's outputs: roll, pitch, yaw [rad]."""
ROWS_RATE = [OUTPUT_NAMES.index(a) for a in ("p", "q", "r")]
"""Body rates [rad/s]."""
ROWS_RATE_SP = [OUTPUT_NAMES.index(a) for a in ("p_sp", "q_sp", "r_sp")]
"""The FC's rate setpoints [rad/s]."""
ROWS_CMD = [OUTPUT_NAMES.index(f"cmd_{k}") for k in range(1, 5)]
"""Motor commands (0..1)."""
ROWS_THRUST = [OUTPUT_NAMES.index(f"thrust_{k}") for k in range(1, 5)]
"""Motor thrusts [N]."""

_STRUCTURES = StructureCache("tuning NLP structures")
_HARD_LOOPS = StructureCache("hard-limited closed loops")
_BLOCKS = StructureCache("compiled rollout blocks of the tuning NLP")


def clear_structures() -> None:
    """Forget the built NLP structures and hard-model loops of this process (as a new process
    starts: compiled code stays on disk)."""
    _STRUCTURES.clear()
    _HARD_LOOPS.clear()
    _BLOCKS.clear()


def hard_loop(options: ModelOptions) -> ClosedLoop:
    """One hard-limited closed loop per model structure (its compiled rollouts are kept)."""
    return _HARD_LOOPS.get(options, lambda: ClosedLoop(options))


def _gain_rollout(step: ca.Function, n: int) -> ca.Function:
    """The closed loop's rollout (``mapaccum`` of ``step`` over ``n`` periods, as
    :meth:`quadtune.model.ClosedLoop.rollout`) differentiable in the state and the gains only:
    its reverse sweep then skips the adjoints of the setpoints, plant parameters and FC
    settings of every step (the same operations otherwise: half the Jacobian's time)."""
    xs = [ca.SX.sym(name, step.sparsity_in(i)) for i, name in enumerate(step.name_in())]
    diff = [name in ("x", "gains") for name in step.name_in()]
    kernel = ca.Function(f"{step.name()}_gains", xs, step(*xs), step.name_in(), step.name_out(),
                         {"is_diff_in": diff, "cse": True})
    ins = [ca.MX.sym(name, step.size1_in(i), n if name == "sp" else 1)
           for i, name in enumerate(step.name_in())]
    xs_n, ys_n = kernel.mapaccum(n)(*ins)
    return ca.Function(f"{step.name()}_gains_rollout_{n}", ins, [xs_n, ys_n])


def _smooth_max(x, beta):
    """Log-sum-exp maximum of the entries of ``x``: above the true maximum by at most
    ``log(n) / beta``, so constraints on it are conservative."""
    m = ca.mmax(x)
    return m + ca.log(ca.sum1(ca.exp(beta * (ca.vec(x) - m)))) / beta


def _smooth_abs(x):
    return ca.sqrt(x ** 2 + SMOOTH_ABS_EPS)


class BuiltProblem:
    """The symbolic problem of one structure, compiled once per process: the evaluator
    ``(v, data...) -> [costs; constraints]`` with its Jacobian, and IPOPT solvers on it (one
    per thread: a CasADi solver is not re-entrant)."""

    def __init__(self, key, build):
        self.key = key
        self._build = build
        self.evaluator, self.shapes, self._blocks = build()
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
        evaluator, _, blocks = self._build()
        with self._lock:
            self.evaluator, self._blocks = evaluator, blocks
            self.optimised = all(b.optimised for b in blocks)
            self._free.clear()
            self._generation += 1

    @classmethod
    def get(cls, key, build) -> "BuiltProblem":
        """The structure ``key``, built by ``build() -> (evaluator, shapes, blocks)`` on first
        use (``blocks``: the :class:`~quadtune.model.compile.Progressive` builds it calls)."""
        return _STRUCTURES.get(key, lambda: cls(key, build))

    def nlp(self, ns: int, nv: int, aggregate: str, max_iter: int):
        """An IPOPT solver ``(x0, p, bounds) -> x`` (reused when free), as ``(tag, solver)``."""
        self.refresh()
        with self._lock:
            tag = (aggregate, max_iter, self._generation)
            evaluator = self.evaluator
            for k, (tag_k, _) in enumerate(self._free):
                if tag_k == tag:
                    return self._free.pop(k)
        vx = ca.MX.sym("v", nv)
        p = ca.MX.sym("p", sum(r * c for r, c in self.shapes))
        pieces, o = [], 0
        for r, c in self.shapes:
            pieces.append(ca.reshape(p[o:o + r * c], r, c))
            o += r * c
        out = evaluator(vx, *pieces)
        cost, g = out[:ns], out[ns:]
        if aggregate == "worst":
            z = ca.MX.sym("z")
            x, f, g = ca.vertcat(vx, z), z, ca.vertcat(cost - z, g)
        else:
            x, f = vx, ca.sum1(cost) / ns
        solver = ca.nlpsol("tune", "ipopt", {"x": x, "f": f, "g": g, "p": p},
                           {**IPOPT_OPTIONS, "ipopt.max_iter": max_iter})
        return (tag, solver)

    def release(self, item) -> None:
        """Give a solver of :meth:`nlp` back for reuse."""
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
    """

    N_FREQ = NLP_FREQUENCIES
    SUBSAMPLE = SUBSAMPLE

    def __init__(self, spec: TuneSpec, scen_params: list, fc: FCConfig, current: Gains,
                 references=(), limits: dict | None = None, structure: dict | None = None,
                 tied_roll_pitch: tuple = ()):
        self.spec, self.fc, self.current = spec, fc, current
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
        self.var_index = []  # list of lists of gain-vector indices per variable
        self.var_names = []
        tied = set(spec.variables) if spec.tie_roll_pitch else set(tied_roll_pitch)
        for axis in AXES:
            for f in spec.variables:
                if axis == "pitch" and f in tied:
                    continue
                idx = [GAIN_NAMES.index(f"{axis}.{f}")]
                if axis == "roll" and f in tied:
                    idx.append(GAIN_NAMES.index(f"pitch.{f}"))
                self.var_index.append(idx)
                self.var_names.append(f"{'roll+pitch' if len(idx) > 1 else axis}.{f}")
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
        # |S| = |1 + T| <= Ms at the plant input guarantees PM >= 2 asin(1/(2 Ms)) and
        # GM >= Ms / (Ms - 1); take the Ms that gives both required margins
        gm = 10 ** (spec.gain_margin_db / 20)
        self.ms_max = min(1 / (2 * math.sin(math.radians(spec.phase_margin_deg) / 2)),
                          gm / (gm - 1) if gm > 1 else np.inf)
        self.settle_k = (None if spec.settling_time_s is None
                         else int(round(spec.settling_time_s / dt)))
        structure = (len(scen_params), nv, tuple((tr.n, tr.step_axis, tr.is_cost,
                                                  tr.disturbance is not None)
                                                 for tr in self.trajectories),
                     spec.objective, spec.effort_weight > 0, spec.rate_weight > 0, self.settle_k,
                     self.smooth_opts, self.N_FREQ, self.SUBSAMPLE)
        # the hard model's compiled rollouts (for the checks) build alongside the NLP's blocks
        hard = threading.Thread(target=self._hard_rollouts, name="hard rollouts")
        hard.start()
        try:
            self.built = BuiltProblem.get(structure, lambda: self._build(structure))
        finally:
            hard.join()
        self.n_costs = len(scen_params)
        self._bounds()
        self.data = self._data()
        self.p_value = np.concatenate([np.asarray(d, float).ravel(order="F") for d in self.data])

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

    def _build(self, structure):
        """The symbolic problem: ``(v, data...) -> [cost per scenario; constraints]``."""
        loop = ClosedLoop(self.smooth_opts)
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
        traj = [(arg(f"ref{j}", 3, tr.n), arg(f"tw{j}", 1, tr.n), arg(f"w{j}", 3), arg(f"s{j}", 3),
                 arg(f"d{j}", 3) if tr.disturbance is not None else None)
                for j, tr in enumerate(self.trajectories)]
        gains = g_fixed + ca.mtimes(emap, scale * v)
        progressive = [self._block(tr.n, tr.step_axis is not None, tr.is_cost,
                                   tr.disturbance is not None) for tr in self.trajectories]
        blocks = [b.function for b in progressive]
        costs, cons, ms = [], [], []
        for k in range(ns):
            p, x0 = ps[:, k], x0s[:, k]
            total = 0
            for tr, block, (ref, tw, w, s, dist) in zip(self.trajectories, blocks, traj):
                axis = ca.DM.zeros(3) if tr.step_axis is None else ca.DM(np.eye(3)[tr.step_axis])
                out_kj = block(gains, x0, p, fcv, ref, tw, w, s, axis, effort, rate_weight,
                               rate_norm, *([] if dist is None else [dist]))
                if tr.is_cost:
                    total += out_kj[0]
                    out_kj = out_kj[1:]
                cons.append(out_kj)
            costs.append(total)
            sens = axis_sensitivity(p, gains, kappa[:, k], zc, zs, self.fc.dt)
            for i in range(3):  # smallest |1 + L|^2 of each loop (a smooth minimum)
                ms.append(-_smooth_max(-sens[i * n_freq:(i + 1) * n_freq], SENS_MIN_BETA))
        out = ca.vertcat(*costs, *cons, *ms)
        names = list(sym)
        data = [sym[n] for n in names]
        tag = hashlib.sha256(repr(structure).encode()).hexdigest()[:10]
        fun = ca.Function(f"tune_problem_{ns}_{nv}_{tag}", [v] + data, [out], ["v"] + names, ["out"],
                          {"is_diff_in": [True] + [False] * len(data), "ad_weight": 1})
        return fun, [d.shape for d in data], progressive

    def _block(self, n: int, step: bool, is_cost: bool, disturbance: bool) -> Progressive:
        spec = self.spec
        key = (n, step, is_cost, disturbance, spec.objective, spec.effort_weight > 0,
               spec.rate_weight > 0, self.settle_k, self.smooth_opts, self.SUBSAMPLE)
        return _BLOCKS.get(key, lambda: self._build_block(key))

    def _build_block(self, key) -> Progressive:
        """The compiled rollout block of one (scenario, trajectory) pair: ``(gains, x0, p, fc,
        ref, tw, w, s, axis, effort, rate_weight, rate_norm[, d]) -> [cost; constraints]`` with
        its Jacobian in the gains (reverse mode: a handful of outputs, 18 inputs). One block
        serves every scenario and every step axis (``axis`` is one-hot), so its C code does
        not grow with the number of scenarios and is shared by every problem of that shape."""
        n, step, is_cost, disturbance = key[:4]
        spec = self.spec
        loop = ClosedLoop(self.smooth_opts)
        gains, x0 = ca.MX.sym("gains", len(GAIN_NAMES)), ca.MX.sym("x0", loop.n_states)
        p, fcv = ca.MX.sym("p", len(PARAM_NAMES)), ca.MX.sym("fc", self.fc.to_vector().size)
        ref, tw = ca.MX.sym("ref", 3, n), ca.MX.sym("tw", 1, n)
        w, s, axis = ca.MX.sym("w", 3), ca.MX.sym("s", 3), ca.MX.sym("axis", 3)
        effort, rate_weight, rate_norm = ca.MX.sym("effort", 1), ca.MX.sym("rate_weight", 1), ca.MX.sym("rate_norm", 3)
        ins = [gains, x0, p, fcv, ref, tw, w, s, axis, effort, rate_weight, rate_norm]
        thrust = p[PARAM_NAMES.index("mass")] * p[PARAM_NAMES.index("g")]  # hover
        sp = ca.vertcat(ref, ca.repmat(thrust, 1, n))
        if disturbance:
            d = ca.MX.sym("d", 3)
            ins.append(d)
            _, y = _gain_rollout(loop.loop_break_step(), n)(x0, sp, p, gains, fcv, d)
        else:
            _, y = _gain_rollout(loop.step, n)(x0, sp, p, gains, fcv)
        measure = _smooth_abs if spec.objective == "itae" else (lambda x: x ** 2)
        out = []
        if is_cost:
            err = measure((ref - y[ROWS_ANGLE, :]) / ca.repmat(s, 1, n))
            if spec.rate_weight > 0:
                er = (y[ROWS_RATE_SP, :] - y[ROWS_RATE, :]) / ca.repmat(s * rate_norm, 1, n)
                err = err + rate_weight * measure(er)
            total = ca.dot(w, ca.mtimes(err, tw.T))
            if spec.effort_weight > 0:
                total += effort * ca.sumsqr(ca.diff(y[ROWS_CMD, :], 1, 1))
            out.append(total)
        sub = slice(0, n, self.SUBSAMPLE)
        cmd = ca.vec(y[ROWS_CMD, sub])
        ang = ca.mtimes(axis.T, y[ROWS_ANGLE, :]) / ca.dot(axis, s)  # the step axis' angle / step
        if step:
            out.append(_smooth_max(ang[:, sub], SMOOTH_MAX_BETA))  # overshoot
        out.append(_smooth_max(cmd, SMOOTH_MAX_BETA))         # highest motor command
        out.append(_smooth_max(-cmd, SMOOTH_MAX_BETA))        # minus the lowest
        if step and self.settle_k is not None:
            dev = ang[:, self.settle_k::self.SUBSAMPLE] - 1
            out.append(_smooth_max(ca.sqrt(dev ** 2 + SETTLE_EPS), SMOOTH_MAX_BETA))
        tag = hashlib.sha256(repr(key).encode()).hexdigest()[:10]
        fun = ca.Function(f"tune_block_{n}_{tag}", ins, [ca.vertcat(*out)],
                          {"is_diff_in": [True] + [False] * (len(ins) - 1), "ad_weight": 1})
        return compiled_progressive(fun, with_jacobian=True)

    def _bounds(self, tighten: dict | None = None):
        """Bounds of the outputs after the costs (smooth maxima are conservative), tightened by
        ``tighten`` (``headroom``, ``overshoot``: fractions; ``ms``: factor on the allowed peak
        sensitivity) where the hard-model check found the smooth model optimistic."""
        spec = self.spec
        t = {"headroom": 0.0, "overshoot": 0.0, "ms": 1.0, **(tighten or {})}
        ns = len(self.scen_params)
        lb, ub = [], []
        for _ in self.scen_params:
            for tr in self.trajectories:
                if tr.step_axis is not None:
                    lb.append(-np.inf)
                    ub.append(1 + spec.overshoot_max - t["overshoot"])
                lb += [-np.inf, -np.inf]
                ub += [1 - spec.headroom - t["headroom"], -spec.headroom - t["headroom"]]
                if tr.step_axis is not None and self.settle_k is not None:
                    lb.append(-np.inf)
                    ub.append(SETTLE_BAND)
        lb += [1.0 / (self.ms_max * t["ms"]) ** 2] * (3 * ns)  # |1 + L|^2 >= 1 / Ms^2
        ub += [np.inf] * (3 * ns)
        self.lbg, self.ubg = np.array(lb), np.array(ub)
        if spec.aggregate == "worst":
            self.lbg_nlp = np.concatenate([np.full(ns, -np.inf), self.lbg])
            self.ubg_nlp = np.concatenate([np.zeros(ns), self.ubg])
        else:
            self.lbg_nlp, self.ubg_nlp = self.lbg, self.ubg

    def _data(self) -> list:
        """The numeric inputs after ``v``, in the order of :meth:`_build`."""
        spec, dt = self.spec, self.fc.dt
        loop = ClosedLoop(self.smooth_opts)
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
        for tr in self.trajectories:
            data += [tr.angles, tr.time_weights(spec.objective, dt).reshape(1, -1), tr.weights,
                     tr.scale]
            if tr.disturbance is not None:
                data.append(tr.disturbance)
        return data

    def tighten(self, tighten: dict | None) -> None:
        """Tighten the NLP's bounds (see :meth:`_bounds`); None: back to the spec's."""
        self._bounds(tighten)

    @property
    def evaluator(self) -> ca.Function:
        """``(v, data...) -> [costs; constraints]`` (its blocks' best build so far)."""
        self.built.refresh()
        return self.built.evaluator

    def numeric(self, v):
        """(costs per scenario, constraint values) for gains ``v``."""
        out = np.asarray(self.evaluator(v, *self.data)).ravel()
        return out[:self.n_costs], out[self.n_costs:]

    def _hard_rollouts(self) -> None:
        for tr in self.trajectories:
            self.hard_rollout(tr.n, tr.disturbance is not None)

    def hard_rollout(self, n: int | None = None, disturbance: bool = False):
        """The hard-limited model and its compiled rollout over ``n`` steps (built on first use)."""
        loop = hard_loop(self.hard_opts)
        return loop, loop.rollout(n or self.n, compiled=True, disturbance=disturbance)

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

    def solve(self, v0):
        """IPOPT from ``v0``; returns (v, stats). Safe to call from several threads."""
        costs0 = self.numeric(v0)[0]
        if self.spec.aggregate == "worst":
            x0 = np.concatenate([v0, [costs0.max()]])
            lbx = np.concatenate([self.lo, [-np.inf]])
            ubx = np.concatenate([self.hi, [np.inf]])
        else:
            x0, lbx, ubx = v0, self.lo, self.hi
        item = self.built.nlp(self.n_costs, len(self.var_index), self.spec.aggregate,
                              self.spec.max_iter)
        try:
            solver = item[1]
            sol = solver(x0=x0, p=self.p_value, lbx=lbx, ubx=ubx, lbg=self.lbg_nlp, ubg=self.ubg_nlp)
            st = solver.stats()
        finally:
            self.built.release(item)
        v = np.asarray(sol["x"]).ravel()[:len(self.var_index)]
        return np.clip(v, self.lo, self.hi), {"status": st["return_status"],
                                               "success": bool(st["success"]),
                                               "iterations": int(st["iter_count"])}

    def penalised(self, v) -> float:
        """Objective plus a penalty on constraint violation (the derivative-free baseline's)."""
        costs, g = self.numeric(v)
        viol = np.maximum(g - self.ubg, 0).sum() + np.maximum(self.lbg - g, 0).sum()
        return self.aggregate(costs) + PENALTY * viol
