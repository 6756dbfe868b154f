"""Optimal experiment design on the stand: which manoeuvres, how large, how often.

The family
    Per axis: doublets (``+a`` for ``h``, ``-a`` for ``h``, back), pulses (a step and back) and
    multisines (Schroeder-phased harmonics of 0.5 Hz in a band, tapered); doublets on two axes
    at once. Each manoeuvre lasts :data:`~quadtune.identify.design_defaults.CANDIDATE_S` with its
    settling, starts and ends at rest, and is flown by the FC with its current gains.
Amplitudes
    The information of the closed-loop fit grows with the square of the amplitude (sensitivities
    and the noise's score both scale with it, the covariance with its inverse square), so the
    best amplitude of a shape is the largest inside the stand's limits: motor commands within
    :data:`~quadtune.identify.design_defaults.CMD_RANGE`, angles within
    :data:`~quadtune.identify.design_defaults.ANGLE_RANGE_DEG`. It is found by bisection on the
    hard-limited model (a 1-D monotone search), then backed off by
    :data:`~quadtune.identify.design_defaults.AMPLITUDE_MARGIN` for the vehicle's uncertainty.
Timing
    Manoeuvres that start and end at rest add their information (``A`` and the noise's ``M``
    of :class:`~quadtune.identify.information.Information`). How much of the programme each one
    gets is the D-optimal design: maximise ``log det (A M^-1 A)`` over time shares, first relaxed
    (continuous shares, IPOPT with CasADi's exact derivatives: a smooth problem in a few dozen
    variables), then made of whole manoeuvres by exchange (swap one manoeuvre for another while
    ``log det`` rises), whose D-efficiency against the relaxation is reported. A direct
    optimisation of amplitudes and switching times through the closed loop would need second
    derivatives of 10^4-step rollouts and has many local optima; this search is well posed and
    its optimum comes with a bound.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import casadi as ca
import numpy as np
import pandas as pd

from quadtune.model import OUTPUT_NAMES, ClosedLoop, InputError, Vehicle

from quadtune.data.recording import Recording
from quadtune.identify import design_defaults as DD
from quadtune.identify.information import Information
from quadtune.identify.parameters import with_fixed
from quadtune.stand.emulator import steps_profile
from quadtune.stand.noise import StandNoise, stand_noise
from quadtune.stand.run import StandRun, stand_run

__all__ = ["AXES", "StandLimits", "Manoeuvre", "Stand", "family", "largest_amplitude",
           "Candidate", "DesignSolution", "d_optimal", "log_det", "sequence"]

AXES = ("roll", "pitch", "yaw")
_ANGLES = [OUTPUT_NAMES.index(a) for a in AXES]
_CMDS = [OUTPUT_NAMES.index(f"cmd_{i}") for i in range(1, 5)]


@dataclass(frozen=True, kw_only=True)
class StandLimits:
    """What a programme must stay within on the stand.

    Attributes
    ----------
    cmd_range : (float, float)
        Lowest and highest motor command (0 = idle .. 1 = full).
    angle_range_deg : (float, float, float)
        Largest |roll|, |pitch|, |yaw| [deg].
    """

    cmd_range: tuple = DD.CMD_RANGE
    angle_range_deg: tuple = DD.ANGLE_RANGE_DEG

    def __post_init__(self):
        lo, hi = (float(v) for v in self.cmd_range)
        if not 0.0 <= lo < hi <= 1.0:
            raise InputError(f"expected 0 <= low < high <= 1, got {self.cmd_range!r}",
                             field="cmd_range")
        angles = tuple(float(v) for v in self.angle_range_deg)
        if len(angles) != 3 or not all(0.0 < a <= 90.0 for a in angles):
            raise InputError(f"expected three angles in (0, 90] deg (roll, pitch, yaw), got "
                             f"{self.angle_range_deg!r}", field="angle_range_deg")
        object.__setattr__(self, "cmd_range", (lo, hi))
        object.__setattr__(self, "angle_range_deg", angles)


def _multisine(t, band, t0, t1):
    """Unit-peak Schroeder multisine of the harmonics of ``1 / (t1 - t0)`` in ``band`` [Hz],
    tapered to zero at ``t0`` and ``t1``."""
    f0 = 1.0 / (t1 - t0)
    ks = np.arange(max(1, math.ceil(band[0] / f0 - 1e-9)), math.floor(band[1] / f0 + 1e-9) + 1)
    tau = np.clip(t - t0, 0.0, t1 - t0)
    phases = -np.pi * ks * (ks - 1) / len(ks)
    x = np.sum(np.cos(2 * np.pi * f0 * ks[:, None] * tau[None, :] + phases[:, None]), axis=0)
    taper = np.clip(np.minimum(tau, t1 - t0 - tau) / DD.MULTISINE_TAPER_S, 0.0, 1.0)
    x = x * (0.5 - 0.5 * np.cos(np.pi * taper))
    x[(t < t0) | (t > t1)] = 0.0
    peak = np.max(np.abs(x))
    return x / peak if peak > 0 else x


@dataclass(frozen=True, kw_only=True)
class Manoeuvre:
    """One manoeuvre of the family, from rest to rest.

    Attributes
    ----------
    kind : {"doublet", "pulse", "multisine"}
    axes : tuple of str
        The axes it moves (of :data:`AXES`), with the same shape on each.
    hold_s : float
        Doublet half-period or pulse hold [s] (0 for multisines).
    band_hz : (float, float) or None
        Multisine band [Hz].
    amplitude_deg : tuple of float
        Peak desired angle per axis of ``axes`` [deg] (1 before :func:`largest_amplitude`).
    duration_s : float
        Length with its settling [s].
    """

    kind: str
    axes: tuple
    hold_s: float = 0.0
    band_hz: tuple | None = None
    amplitude_deg: tuple = ()
    duration_s: float = DD.CANDIDATE_S

    @property
    def label(self) -> str:
        """E.g. ``"pitch doublet 0.15 s"``, ``"roll+pitch doublet 0.4 s"``."""
        what = ("multisine {:g}-{:g} Hz".format(*self.band_hz) if self.kind == "multisine"
                else f"{self.kind} {self.hold_s:g} s")
        return f"{'+'.join(self.axes)} {what}"

    def with_amplitude(self, amplitude_deg) -> "Manoeuvre":
        """The same manoeuvre with these amplitudes [deg] (one per axis, or one for all)."""
        a = np.broadcast_to(np.asarray(amplitude_deg, float), (len(self.axes),))
        return dataclasses.replace(self, amplitude_deg=tuple(float(v) for v in a))

    def setpoints(self, t) -> np.ndarray:
        """Desired roll, pitch, yaw [deg] at the times ``t`` [s] from its start, (N, 3)."""
        t = np.asarray(t, float)
        start = DD.RAMP_S
        if self.kind == "doublet":
            shape = steps_profile(t, [(start, 1.0), (start + self.hold_s, -1.0),
                                      (start + 2 * self.hold_s, 0.0)], DD.RAMP_S)
        elif self.kind == "pulse":
            shape = steps_profile(t, [(start, 1.0), (start + self.hold_s, 0.0)], DD.RAMP_S)
        elif self.kind == "multisine":
            shape = _multisine(t, self.band_hz, start, self.duration_s - DD.SETTLE_S)
        else:
            raise InputError(f"unknown manoeuvre kind {self.kind!r}", field="kind")
        out = np.zeros((t.size, 3))
        amplitude = self.amplitude_deg or (1.0,) * len(self.axes)
        for axis, a in zip(self.axes, amplitude):
            out[:, AXES.index(axis)] = a * shape
        return out

    def to_dict(self) -> dict:
        """JSON-ready description."""
        return {"label": self.label, "kind": self.kind, "axes": list(self.axes),
                "hold_s": self.hold_s, "band_hz": list(self.band_hz) if self.band_hz else None,
                "amplitude_deg": list(self.amplitude_deg), "duration_s": self.duration_s}


def family() -> list:
    """Every manoeuvre shape of the family (unit amplitude): see the module docstring."""
    out = []
    for axis in AXES:
        out += [Manoeuvre(kind="doublet", axes=(axis,), hold_s=h) for h in DD.HOLD_TIMES_S]
        out += [Manoeuvre(kind="pulse", axes=(axis,), hold_s=h) for h in DD.PULSE_HOLD_TIMES_S]
        out += [Manoeuvre(kind="multisine", axes=(axis,), band_hz=b)
                for b in DD.MULTISINE_BANDS_HZ]
    for i, a in enumerate(AXES):
        for b in AXES[i + 1:]:
            out += [Manoeuvre(kind="doublet", axes=(a, b), hold_s=h) for h in DD.PAIR_HOLD_TIMES_S]
    return out


class Stand:
    """The stand as a plan sees it: the vehicle, the FC with its current gains, the stand's
    filter and noise, and the model a fit will use.

    Parameters
    ----------
    vehicle : Vehicle
        The nominal vehicle (its ``[fc]`` gains unless ``like`` has gains).
    like : Recording, optional
        A recording of this stand: its sidecar's FC gains and settings, payload and ``[stand]``
        (TEMA factor, noise) are used; the default is the emulated paper stand's.
    noise : StandNoise, optional
        Overrides the stand's thrust noise.
    fixed : dict, optional
        Values [SI] replacing the vehicle file's (as the fit's ``fixed``).

    Attributes
    ----------
    template : StandRun
        A recording at rest on this stand as the fit interprets it (options, parameters,
        gains, FC settings).
    noise : StandNoise
    dt : float
        FC period [s].
    """

    def __init__(self, vehicle: Vehicle, like: Recording | None = None,
                 noise: StandNoise | None = None, fixed: dict | None = None):
        from quadtune.stand.emulator import StandSettings

        if like is not None:
            meta = {k: v for k, v in like.meta.items() if k in ("fc", "stand", "payload")}
        else:
            stand = StandSettings()
            meta = {"stand": {"g_per_bit": stand.g_per_bit, "tema_alpha": stand.tema_alpha,
                              "noise_counts": stand.noise_counts,
                              "thrust_columns": "TEMA-filtered"}}
        meta = {**meta, "vehicle": {"layout": vehicle.layout.name},
                "recording": {"source": "generated", "description": "quadtune plan"}}
        self.vehicle = vehicle
        self.meta = meta
        fc = meta.get("fc") or {}
        self.dt = 1.0 / float(fc.get("loop_rate_hz", vehicle.fc.get("loop_rate_hz", 500.0)))
        probe = self._recording(np.zeros((int(round(DD.CANDIDATE_S / self.dt)), 3)), None)
        self.template = with_fixed(stand_run(probe, vehicle), fixed)
        self.gains = self.template.require_gains("a plan")
        self.noise = noise or (stand_noise(like) if like is not None else stand_noise(probe))
        self.loop = ClosedLoop(self.template.options)
        self.x0 = self.loop.initial_state(self.template.params)

    def _recording(self, setpoints_deg, outputs) -> Recording:
        n = setpoints_deg.shape[0]
        cols = {"t": np.arange(n) * self.dt}
        for i, a in enumerate(AXES):
            cols[f"{a}_sp"] = setpoints_deg[:, i]
        if outputs is None:
            hover = self.vehicle.physical_params().hover_thrust()
            outputs = np.zeros((n, len(OUTPUT_NAMES)))
            for i in range(4):
                outputs[:, OUTPUT_NAMES.index(f"thrust_{i + 1}")] = hover[i]
        for a in AXES:
            cols[a] = np.degrees(outputs[:, OUTPUT_NAMES.index(a)])
        for i in range(1, 5):
            cols[f"thrust_{i}"] = outputs[:, OUTPUT_NAMES.index(f"thrust_{i}")]
        return Recording(pd.DataFrame(cols), self.meta)

    def simulate(self, setpoints_deg) -> np.ndarray:
        """The nominal model's outputs (hard limits) from rest.

        Parameters
        ----------
        setpoints_deg : array_like (N, 3)
            Desired roll, pitch, yaw [deg] per FC period (throttle: hover).

        Returns
        -------
        numpy.ndarray (N, len(OUTPUT_NAMES))
            The closed loop's outputs (SI units, radians) at the start of each period.
        """
        sp = np.asarray(setpoints_deg, float)
        full = np.column_stack([np.radians(sp),
                                np.full(sp.shape[0], self.template.setpoints[0, 3])])
        run = self.template
        _, ys = self.loop.rollout_numpy(sp.shape[0])(self.x0, full.T, run.params.to_vector(),
                                                     self.gains.to_vector(), run.fc.to_vector())
        return ys.T

    def run(self, setpoints_deg, outputs=None) -> StandRun:
        """A programme as the fit will see its recording.

        Parameters
        ----------
        setpoints_deg : array_like (N, 3)
            Desired roll, pitch, yaw [deg].
        outputs : numpy.ndarray, optional
            :meth:`simulate`'s outputs for them (simulated when None): the nominal model's
            noise-free response, as the recorded angles and thrusts.

        Returns
        -------
        StandRun
        """
        sp = np.asarray(setpoints_deg, float)
        y = self.simulate(sp) if outputs is None else np.asarray(outputs)
        rec = self._recording(sp, y)
        n = sp.shape[0]
        throttle = np.full((n, 1), self.template.setpoints[0, 3])
        return dataclasses.replace(
            self.template, recording=rec, t=np.arange(n) * self.dt,
            setpoints=np.column_stack([np.radians(sp), throttle]),
            angles=y[:, _ANGLES], thrust=y[:, [OUTPUT_NAMES.index(f"thrust_{i}")
                                               for i in range(1, 5)]], warnings=())

    def peaks(self, outputs) -> dict:
        """Largest |angle| per axis [deg] and the motor commands' range of outputs."""
        y = np.asarray(outputs)
        ang = np.degrees(np.abs(y[:, _ANGLES])).max(axis=0)
        cmd = y[:, _CMDS]
        return {"angle_deg": dict(zip(AXES, (float(v) for v in ang))),
                "cmd_min": float(cmd.min()), "cmd_max": float(cmd.max())}

    def within(self, outputs, limits: StandLimits) -> bool:
        """Whether outputs stay inside the limits."""
        pk = self.peaks(outputs)
        lo, hi = limits.cmd_range
        return (pk["cmd_min"] >= lo and pk["cmd_max"] <= hi
                and all(pk["angle_deg"][a] <= r for a, r in zip(AXES, limits.angle_range_deg)))


def largest_amplitude(man: Manoeuvre, stand: Stand, limits: StandLimits) -> Manoeuvre | None:
    """``man`` at :data:`~quadtune.identify.design_defaults.AMPLITUDE_MARGIN` of the largest
    amplitude inside ``limits`` on the nominal model (bisection).

    Parameters
    ----------
    man : Manoeuvre
        The shape (its amplitudes are replaced).
    stand : Stand
    limits : StandLimits

    Returns
    -------
    Manoeuvre or None
        None when the amplitude would be below
        :data:`~quadtune.identify.design_defaults.AMPLITUDE_MIN_DEG`.
    """
    t = np.arange(int(round(man.duration_s / stand.dt))) * stand.dt
    top = min(limits.angle_range_deg[AXES.index(a)] for a in man.axes)

    def ok(a):
        return stand.within(stand.simulate(man.with_amplitude(a).setpoints(t)), limits)

    lo, hi = 0.0, top
    if ok(hi):
        lo = hi
    else:
        for _ in range(DD.AMPLITUDE_BISECTIONS):
            mid = 0.5 * (lo + hi)
            lo, hi = (mid, hi) if ok(mid) else (lo, mid)
    a = DD.AMPLITUDE_MARGIN * lo
    return man.with_amplitude(a) if a >= DD.AMPLITUDE_MIN_DEG else None


@dataclass(frozen=True, kw_only=True)
class Candidate:
    """A manoeuvre at its amplitude and the information a fit gets from it.

    Attributes
    ----------
    manoeuvre : Manoeuvre
    information : Information
    peaks : dict
        Largest |angle| per axis [deg], motor command range on the nominal model.
    """

    manoeuvre: Manoeuvre
    information: Information
    peaks: dict


def log_det(info: Information) -> float:
    """``log det`` of the information ``A M^-1 A`` (-inf when singular)."""
    sign, value = np.linalg.slogdet(info.fisher())
    return float(value) if sign > 0 else -math.inf


@dataclass(frozen=True, kw_only=True)
class DesignSolution:
    """A D-optimal allocation of manoeuvres.

    Attributes
    ----------
    counts : numpy.ndarray of int
        Whole manoeuvres of each candidate.
    shares : numpy.ndarray
        The relaxed optimum (continuous counts).
    log_det_relaxed, log_det : float
        ``log det`` of the information of the relaxed and of the whole design.
    efficiency : float
        D-efficiency of the whole design against the relaxed optimum (``exp((ld - ld_relaxed) /
        k)``, at most about 1).
    solver : dict
        IPOPT's status and iterations; exchange rounds.
    """

    counts: np.ndarray
    shares: np.ndarray
    log_det_relaxed: float
    log_det: float
    efficiency: float
    solver: dict


def _combined(infos, weights) -> Information:
    total = None
    for info, w in zip(infos, weights):
        if w <= 0:
            continue
        part = info.scaled(w)
        total = part if total is None else total + part
    return total


def d_optimal(cands: list, slots: int, prior: Information | None = None) -> DesignSolution:
    """The D-optimal choice of ``slots`` manoeuvres among ``cands`` (repetitions allowed).

    Parameters
    ----------
    cands : list of Candidate
    slots : int
        Manoeuvres in the programme's fitted part.
    prior : Information, optional
        What the lab's recordings already give (of the same parameters), added to the
        programme's.

    Returns
    -------
    DesignSolution
    """
    infos = [c.information for c in cands]
    k = len(infos[0].names)
    n = len(infos)
    floor = DD.RELAXATION_FLOOR * np.eye(k)
    a0 = floor if prior is None else floor + prior.jtj
    m0 = floor if prior is None else floor + prior.meat
    # relaxed: max 2 log det A(w) - log det M(w), w >= 0, sum w = slots (CasADi + IPOPT)
    w = ca.SX.sym("w", n)
    a = sum(w[i] * ca.DM(infos[i].jtj) for i in range(n)) + ca.DM(a0)
    m = sum(w[i] * ca.DM(infos[i].meat) for i in range(n)) + ca.DM(m0)
    objective = -(2 * _logdet_sym(a) - _logdet_sym(m))
    solver = ca.nlpsol("d_optimal", "ipopt", {"x": w, "f": objective, "g": ca.sum1(w)},
                       DD.IPOPT_OPTIONS)
    sol = solver(x0=np.full(n, slots / n), lbx=0.0, ubx=float(slots), lbg=slots, ubg=slots)
    shares = np.maximum(np.asarray(sol["x"]).ravel(), 0.0)
    stats = solver.stats()
    relaxed = -float(sol["f"])

    def value(counts):
        a_ = sum(c * i.jtj for c, i in zip(counts, infos)) + a0
        m_ = sum(c * i.meat for c, i in zip(counts, infos)) + m0
        sa, la = np.linalg.slogdet(a_)
        sm, lm = np.linalg.slogdet(m_)
        return 2 * la - lm if sa > 0 and sm > 0 else -math.inf

    counts = _round(shares, slots)
    best = value(counts)
    rounds = 0
    for rounds in range(1, DD.EXCHANGE_ROUNDS + 1):   # exchange: move one manoeuvre at a time
        move = None
        for i in np.nonzero(counts)[0]:
            for j in range(n):
                if i == j:
                    continue
                trial = counts.copy()
                trial[i] -= 1
                trial[j] += 1
                v = value(trial)
                if v > best + 1e-12:
                    best, move = v, trial
        if move is None:
            break
        counts = move
    return DesignSolution(counts=counts, shares=shares, log_det_relaxed=relaxed, log_det=best,
                          efficiency=float(math.exp((best - relaxed) / k)),
                          solver={"ipopt": stats.get("return_status"),
                                  "iterations": int(stats.get("iter_count", 0)),
                                  "exchange_rounds": rounds})


def _logdet_sym(mat):
    """``log det`` of a symmetric positive definite CasADi matrix (Cholesky)."""
    chol = ca.chol(mat)
    return 2 * ca.sum1(ca.log(ca.diag(chol)))


def _round(shares, slots) -> np.ndarray:
    """Whole counts summing to ``slots`` nearest the relaxed shares (largest remainders)."""
    base = np.floor(shares + 1e-9).astype(int)
    rest = slots - int(base.sum())
    if rest > 0:
        order = np.argsort(-(shares - base))
        base[order[:rest]] += 1
    while base.sum() > slots:
        base[np.argmax(base)] -= 1
    return base


def sequence(cands: list, counts, validation_slots: int, dt: float,
             lead_s: float = DD.LEAD_IN_S):
    """The programme: the chosen manoeuvres one after the other (axes interleaved, so that no
    axis rests long), then the first ``validation_slots`` of them again for the fit's
    held-out part, after ``lead_s`` [s] at rest.

    Parameters
    ----------
    cands : list of Candidate
    counts : sequence of int
        Whole manoeuvres of each candidate (:attr:`DesignSolution.counts`).
    validation_slots : int
        Manoeuvres repeated at the end for the held-out block.
    dt : float
        FC period [s].
    lead_s : float
        Rest at the start [s].

    Returns
    -------
    (numpy.ndarray (N, 3), list of (Manoeuvre, t_start [s], part))
        Desired roll, pitch, yaw [deg] from ``t = 0`` (after a lead-in at rest), and each
        manoeuvre with its start and ``"fit"`` or ``"validation"``.
    """
    chosen = [cands[i].manoeuvre for i in np.argsort(-np.asarray(counts), kind="stable")
              for _ in range(int(counts[i]))]
    chosen = _interleave(chosen)
    order = [(m, "fit") for m in chosen] + [(m, "validation") for m in chosen[:validation_slots]]
    lead = int(round(lead_s / dt))
    blocks, placed, t0 = [np.zeros((lead, 3))], [], lead * dt
    for man, part in order:
        n = int(round(man.duration_s / dt))
        blocks.append(man.setpoints(np.arange(n) * dt))
        placed.append((man, t0, part))
        t0 += n * dt
    return np.vstack(blocks), placed


def _interleave(mans: list) -> list:
    """The manoeuvres reordered round-robin by their axes."""
    groups: dict = {}
    for m in mans:
        groups.setdefault(m.axes, []).append(m)
    out = []
    while any(groups.values()):
        for key in list(groups):
            if groups[key]:
                out.append(groups[key].pop(0))
    return out
