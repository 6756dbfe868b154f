"""``quadtune plan``: the excitation programme a lab should fly on the stand, and what it will
tell the fit.

:func:`plan` designs a programme of a given length (:mod:`quadtune.identify.design`: the
family of manoeuvres at their largest amplitudes inside the stand's limits, D-optimal shares),
predicts the closed-loop fit's intervals and correlations on it
(:mod:`quadtune.identify.information`, :func:`~quadtune.identify.identifiability.predict`),
compares them with the paper's step sequence of the same length, and names what no programme
on this stand can separate (:func:`~quadtune.identify.identifiability.inseparable`) with the
measurement that would. :meth:`PlanResult.save` writes ``plan.csv`` (the programme in the
recording format's setpoint columns), ``plan.png``, ``plan.json`` and ``plan.md``.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd

from quadtune.model import InputError, Vehicle

from quadtune.data.atomic import save_figure, write_text
from quadtune.data.jsonio import write_json
from quadtune.data.recording import Recording
from quadtune.identify import design_defaults as DD
from quadtune.identify.defaults import DEFAULT_FREE, FREE_PARAMETERS, VALIDATION_FRACTION
from quadtune.identify.design import AXES, Stand, StandLimits, d_optimal, sequence
from quadtune.identify.library import candidates
from quadtune.identify.fit import check_fixed, check_free
from quadtune.identify.identifiability import Prediction, inseparable, predict
from quadtune.identify.information import Information, run_information
from quadtune.stand.noise import StandNoise

__all__ = ["PlanResult", "plan", "plan_for_fit", "check_plan_duration", "analysis_names",
           "baseline_setpoints", "PLAN_FILES"]

PLAN_FILES = {"csv": "plan.csv", "plot": "plan.png", "summary": "plan.json", "md": "plan.md"}
"""The files :meth:`PlanResult.save` writes, by kind."""

BASELINE_PROFILE = "pitch_fig16"
"""The emulator's profile of the paper's step sequence (Fig. 16: pitch to -12, 0, +12, 0 deg)."""


def analysis_names(free, fixed=None) -> list:
    """The free parameters and the vehicle's other unknowns
    (:data:`~quadtune.identify.design_defaults.SEPARABILITY_PARAMETERS`) not fixed: what the
    separability analysis examines, in the order of
    :data:`~quadtune.identify.defaults.FREE_PARAMETERS` (one library per stand, whatever the
    order of ``free``)."""
    fixed = fixed or {}
    names = set(free)
    names |= {n for n in DD.SEPARABILITY_PARAMETERS if n not in fixed
              and not ("inertia_scale" in names and n in ("ixx", "iyy", "izz"))}
    return [n for n in FREE_PARAMETERS if n in names]


def baseline_setpoints(n: int, dt: float) -> np.ndarray:
    """The paper's step sequence (:data:`BASELINE_PROFILE`) as desired angles [deg] (n, 3),
    repeated or cut to ``n`` FC periods."""
    from quadtune.stand.emulator import setpoint_profile

    _, angles = setpoint_profile(BASELINE_PROFILE, 1.0 / dt)
    one = np.column_stack([angles[a] for a in AXES])
    reps = int(math.ceil(n / one.shape[0]))
    return np.vstack([one] * reps)[:n]


@dataclass(frozen=True, kw_only=True)
class PlanResult:
    """An excitation programme for the stand and what a fit will know from it.

    Attributes
    ----------
    vehicle : str
        The vehicle's name (and file).
    duration_s, dt : float
        Length of the programme and FC period [s].
    t : numpy.ndarray (N,)
        Times [s].
    setpoints_deg : numpy.ndarray (N, 3)
        Desired roll, pitch, yaw [deg].
    predicted_deg : numpy.ndarray (N, 3)
        The nominal model's angles [deg].
    commands : numpy.ndarray (N, 4)
        The nominal model's motor commands (0..1).
    segments : list of dict
        Each manoeuvre: ``manoeuvre`` (its description), ``t_start_s``, ``part`` (``"fit"`` or
        ``"validation"``, the block the fit holds out).
    prediction : Prediction
        Predicted intervals and correlations of the fit's free parameters on the programme (the
        fit holding out its validation block), with the prior's recordings when there are.
    baseline : Prediction
        The same for the paper's step sequence of the same length instead.
    inseparable : list of Inseparable
        What no programme on this stand separates, with the measurement that would.
    limits : StandLimits
    peaks : dict
        Largest |angle| per axis [deg] and the motor commands' range on the nominal model.
    within_limits : bool
    noise : StandNoise
    design : dict
        The optimisation: relaxed and whole ``log det``, D-efficiency, solver status, the
        candidates' amplitudes and shares.
    warnings : list of str
    current : Prediction or None
        With a prior (:func:`plan_for_fit`): what its recordings alone give.
    """

    vehicle: str
    duration_s: float
    dt: float
    t: np.ndarray
    setpoints_deg: np.ndarray
    predicted_deg: np.ndarray
    commands: np.ndarray
    segments: list
    prediction: Prediction
    baseline: Prediction
    inseparable: list
    limits: StandLimits
    peaks: dict
    within_limits: bool
    noise: StandNoise
    design: dict
    warnings: list = field(default_factory=list)
    current: Prediction | None = None

    @property
    def improvement(self) -> dict:
        """Baseline standard deviation / planned one, by parameter (inf: the baseline does not
        see it)."""
        out = {}
        for p in self.prediction.parameters:
            b = self.baseline.parameter(p.name).stderr
            out[p.name] = float(b / p.stderr) if p.stderr > 0 else math.inf
        return out

    def to_pandas(self) -> pd.DataFrame:
        """The programme: ``t`` [s], ``roll_sp, pitch_sp, yaw_sp`` [deg] (the recording
        format's setpoint columns)."""
        data = {"t": self.t}
        for i, a in enumerate(AXES):
            data[f"{a}_sp"] = self.setpoints_deg[:, i]
        return pd.DataFrame(data)

    def recording(self) -> Recording:
        """The programme as a recording of setpoints (for the emulator, or the stand's player)."""
        return Recording(self.to_pandas(), {"recording": {"source": "generated",
                                                          "description": "quadtune plan"}})

    def to_dict(self) -> dict:
        """JSON-ready summary (everything but the time series)."""
        return {"vehicle": self.vehicle, "duration_s": self.duration_s,
                "loop_rate_hz": 1.0 / self.dt, "segments": self.segments,
                "prediction": self.prediction.to_dict(), "baseline": {
                    "programme": f"the paper's step sequence ({BASELINE_PROFILE}), same length",
                    **self.baseline.to_dict()},
                "improvement": self.improvement,
                "inseparable": [g.to_dict() for g in self.inseparable],
                "limits": {"cmd_range": list(self.limits.cmd_range),
                           "angle_range_deg": list(self.limits.angle_range_deg)},
                "peaks": self.peaks, "within_limits": self.within_limits,
                "noise": {"thrust_sd_n": self.noise.sd_n, "source": self.noise.source},
                "design": self.design, "warnings": list(self.warnings),
                "current": None if self.current is None else self.current.to_dict()}

    def plot(self, path=None):
        """Desired and predicted angles, motor commands with their limits, and the predicted
        intervals against the paper's sequence.

        Parameters
        ----------
        path : path-like, optional
            Write the figure there as PNG.

        Returns
        -------
        matplotlib.figure.Figure
        """
        from matplotlib.figure import Figure

        fig = Figure(figsize=(10, 10))
        axes = fig.subplots(5, 1, gridspec_kw={"height_ratios": [1, 1, 1, 1, 1.2]})
        for i, a in enumerate(AXES):
            ax = axes[i]
            ax.plot(self.t, self.setpoints_deg[:, i], color="k", lw=1, ls="--", label="desired")
            ax.plot(self.t, self.predicted_deg[:, i], color="C0", lw=1, label="nominal model")
            r = self.limits.angle_range_deg[i]
            ax.axhline(r, color="C3", lw=0.8, ls=":")
            ax.axhline(-r, color="C3", lw=0.8, ls=":")
            ax.set_ylabel(f"{a} [deg]")
        axes[0].legend(fontsize=8, loc="upper right")
        ax = axes[3]
        for m in range(4):
            ax.plot(self.t, self.commands[:, m], lw=0.8, label=f"M{m + 1}")
        for v in self.limits.cmd_range:
            ax.axhline(v, color="C3", lw=0.8, ls=":")
        ax.set_ylabel("motor command")
        ax.set_xlabel("time [s]")
        ax.legend(fontsize=7, ncol=4, loc="upper right")
        for seg in self.segments:
            if seg["part"] == "validation":
                for axx in axes[:4]:
                    axx.axvspan(seg["t_start_s"], seg["t_start_s"] + seg["manoeuvre"]["duration_s"],
                                color="0.92", zorder=0)
        ax = axes[4]
        names = list(self.prediction.names)
        x = np.arange(len(names))
        planned = [self.prediction.parameter(n).relative_pct for n in names]
        paper = [self.baseline.parameter(n).relative_pct for n in names]
        ax.bar(x - 0.2, [v if math.isfinite(v) else 0.0 for v in planned], 0.4,
               label="this plan", color="C0")
        ax.bar(x + 0.2, [v if math.isfinite(v) else 0.0 for v in paper], 0.4,
               label="paper's steps, same length", color="C7")
        ax.set_yscale("log")
        for xi, v in zip(x, paper):
            if not math.isfinite(v):
                ax.text(xi + 0.2, 1.0, "not\nseen", ha="center", va="bottom", fontsize=7,
                        transform=ax.get_xaxis_transform())
        ax.set_xticks(x, names)
        ax.set_ylabel("95 % interval [+-%]")
        ax.legend(fontsize=8)
        fig.suptitle(f"excitation programme for {self.vehicle} ({self.duration_s:g} s; grey: "
                     "held out by the fit)")
        return save_figure(fig, path)

    def to_markdown(self) -> str:
        """The plan for a lab notebook: programme, predicted intervals, what the stand cannot
        separate."""
        lines = [f"# Excitation programme for {self.vehicle}", "",
                 f"{self.duration_s:g} s at {1 / self.dt:g} Hz; desired angles in `plan.csv` "
                 f"(columns `t, roll_sp, pitch_sp, yaw_sp`). Motor commands "
                 f"{self.peaks['cmd_min']:.2f}..{self.peaks['cmd_max']:.2f} (limits "
                 f"{self.limits.cmd_range[0]:g}..{self.limits.cmd_range[1]:g}), largest angles "
                 + ", ".join(f"{a} {self.peaks['angle_deg'][a]:.1f}" for a in AXES)
                 + " deg (limits " + ", ".join(f"{v:g}" for v in self.limits.angle_range_deg)
                 + " deg) on the nominal model.", "",
                 "| start [s] | manoeuvre | amplitude [deg] | part |", "|---:|---|---:|---|"]
        for seg in self.segments:
            m = seg["manoeuvre"]
            lines.append(f"| {seg['t_start_s']:.2f} | {m['label']} | "
                         + ", ".join(f"{a:.2f}" for a in m["amplitude_deg"])
                         + f" | {seg['part']} |")
        lines += ["", "## Predicted 95 % intervals of the closed-loop fit", "",
                  f"Stand noise {1000 * self.noise.sd_n:.3g} mN per motor ({self.noise.source}). "
                  "The fit's own intervals are calibrated to be wider (CLOSED_LOOP_SE_FACTOR).",
                  "", "| parameter | unit | nominal | +-95 % | +-% | paper's steps +-% "
                  "| narrower |",
                  "|---|---|---:|---:|---:|---:|---:|"]
        for p in self.prediction.parameters:
            b = self.baseline.parameter(p.name)
            ratio = self.improvement[p.name]
            lines.append(f"| {p.name} | {p.unit} | {p.nominal:.6g} | {1.96 * p.stderr:.3g} | "
                         f"{p.relative_pct:.3g} | {_pct(b.relative_pct)} | "
                         f"{'not seen' if not math.isfinite(ratio) else f'{ratio:.3g}x'} |")
        corr = self.prediction.correlation
        names = self.prediction.names
        pairs = [f"{names[i]}/{names[j]} {corr[i, j]:+.2f}" for i in range(len(names))
                 for j in range(i + 1, len(names)) if abs(corr[i, j]) >= 0.5]
        lines += ["", "Correlations above 0.5: " + (", ".join(pairs) if pairs else "none") + "."]
        lines += ["", "## What no programme on this stand separates", ""]
        if not self.inseparable:
            lines.append("Nothing: every parameter examined is separable with the family's "
                         "manoeuvres.")
        for g in self.inseparable:
            lines.append(f"- {g.sentence()}.")
            for m in g.measurements:
                after = ", ".join(f"{k} +-{1.96 * v:.3g}" for k, v in m.stderr_after.items())
                lines.append(f"  - with {m.parameter} measured to {100 * m.accuracy:g} % "
                             f"({m.what}): {after} (95 %)")
        if self.warnings or self.prediction.warnings:
            lines += ["", "## Warnings", ""]
            lines += [f"- {w}" for w in self.warnings + self.prediction.warnings]
        d = self.design
        lines += ["", "## Design", "",
                  f"D-optimal shares of {d['candidates']} manoeuvres (IPOPT: "
                  f"{d['solver']['ipopt']}, "
                  f"{d['solver']['iterations']} iterations), then whole manoeuvres by exchange: "
                  f"D-efficiency {d['efficiency']:.3f} of the relaxed optimum."]
        return "\n".join(lines) + "\n"

    def save(self, out_dir) -> dict:
        """Write :data:`PLAN_FILES` into ``out_dir``; returns the paths by kind."""
        out = Path(out_dir)
        paths = {"csv": write_text(out / PLAN_FILES["csv"],
                                   self.to_pandas().to_csv(index=False, float_format="%.6g")),
                 "summary": write_json(out / PLAN_FILES["summary"], self.to_dict()),
                 "md": write_text(out / PLAN_FILES["md"], self.to_markdown())}
        self.plot(out / PLAN_FILES["plot"])
        paths["plot"] = out / PLAN_FILES["plot"]
        return paths


def _pct(v: float) -> str:
    return "not seen" if not math.isfinite(v) else f"{v:.3g}"


def check_plan_duration(duration_s) -> float:
    """``duration_s`` [s] if it is a programme's length, else an InputError naming the range
    (:data:`~quadtune.identify.design_defaults.PLAN_MIN_DURATION_S`..``PLAN_MAX_DURATION_S``)."""
    if isinstance(duration_s, bool) or not (isinstance(duration_s, (int, float)) and
                                            DD.PLAN_MIN_DURATION_S <= duration_s
                                            <= DD.PLAN_MAX_DURATION_S):
        raise InputError(f"expected a programme of {DD.PLAN_MIN_DURATION_S:g}.."
                         f"{DD.PLAN_MAX_DURATION_S:g} s, got {duration_s!r}", field="duration_s")
    return float(duration_s)


def plan(vehicle: Vehicle, duration_s: float, *, free=DEFAULT_FREE, fixed: dict | None = None,
         like: Recording | None = None, limits: StandLimits = StandLimits(),
         noise: StandNoise | None = None,
         validation_fraction: float = VALIDATION_FRACTION,
         prior: Information | None = None, values: dict | None = None) -> PlanResult:
    """Design an excitation programme for the stand.

    Parameters
    ----------
    vehicle : Vehicle
        The nominal vehicle; the FC flies its ``[fc.gains]`` (or ``like``'s).
    duration_s : float
        Length of the programme [s].
    free : sequence of str
        The fit's free parameters the programme is designed for.
    fixed : dict, optional
        Values [SI] the fit will hold (e.g. ``{"c_m": 0.0145}`` from a torque cell).
    like : Recording, optional
        A recording of this stand: its FC gains, settings, payload and ``[stand]`` are used.
    limits : StandLimits
        Motor command and angle limits.
    noise : StandNoise, optional
        The stand's thrust noise (default: ``like``'s, else the emulated paper stand's).
    validation_fraction : float
        Share of the programme the fit will hold out (its last manoeuvres repeat the first).
    prior : Information, optional
        Information the lab has already (its recordings, of :func:`analysis_names` of ``free``
        and ``fixed``): the programme then tightens what they leave open.
    values : dict, optional
        Values [SI] of free parameters to design at instead of the vehicle file's (a fit's).

    Returns
    -------
    PlanResult

    Raises
    ------
    InputError
        A duration outside :data:`~quadtune.identify.design_defaults.PLAN_MIN_DURATION_S`..
        ``PLAN_MAX_DURATION_S``, unknown free parameters, limits no manoeuvre fits in.
    """
    check_plan_duration(duration_s)
    names = check_free(free)
    fixed = check_fixed(fixed, names)
    every = analysis_names(names, fixed)
    stand = Stand(vehicle, like=like, noise=noise, fixed={**(values or {}), **fixed})
    dt = stand.dt
    slots = int((duration_s - DD.LEAD_IN_S) // DD.CANDIDATE_S)
    held = int(round(validation_fraction * slots)) if validation_fraction > 0 else 0
    held = max(held, 1) if validation_fraction > 0 else 0
    if slots - held < 1:
        raise InputError(f"{duration_s:g} s holds {slots} manoeuvres of {DD.CANDIDATE_S:g} s: too "
                         "few to fit and validate; give a longer duration", field="duration_s")
    cands = candidates(stand, every, limits)
    design_prior = None
    if prior is not None:
        design_prior = prior.restrict(names)
    sub = [type(c)(manoeuvre=c.manoeuvre, information=c.information.restrict(names),
                   peaks=c.peaks) for c in cands]
    sol = d_optimal(sub, slots - held, prior=design_prior)
    n = int(round(duration_s / dt))
    lead = duration_s - slots * DD.CANDIDATE_S
    sp, placed = sequence(cands, sol.counts, held, dt, lead_s=lead)
    sp = np.vstack([sp, np.zeros((max(n - sp.shape[0], 0), 3))])[:n]
    y = stand.simulate(sp)
    info = run_information(stand.run(sp, y), every, stand.noise,
                           validation_fraction=validation_fraction)
    base_sp = baseline_setpoints(n, dt)
    base = run_information(stand.run(base_sp), every, stand.noise,
                           validation_fraction=validation_fraction)
    union = cands[0].information
    for c in cands[1:]:
        union = union + c.information
    data = info if prior is None else info + prior
    prediction = predict(data.restrict(names), values)
    groups = inseparable(union, data)
    peaks = stand.peaks(y)
    inside = stand.within(y, limits)
    warnings = [] if inside else ["the programme leaves the stand's limits on the nominal model "
                                  "(see peaks): lower the amplitudes"]
    from quadtune.model import OUTPUT_NAMES

    cmd_rows = [OUTPUT_NAMES.index(f"cmd_{i}") for i in range(1, 5)]
    ang_rows = [OUTPUT_NAMES.index(a) for a in AXES]
    design = {"candidates": len(cands), "slots_fit": slots - held, "slots_validation": held,
              "log_det_relaxed": sol.log_det_relaxed, "log_det": sol.log_det,
              "efficiency": sol.efficiency, "solver": sol.solver,
              "shares": [{"manoeuvre": c.manoeuvre.to_dict(), "share": float(s),
                          "count": int(k)} for c, s, k in zip(cands, sol.shares, sol.counts)
                         if s > 1e-3 or k > 0],
              "prior": prior is not None}
    return PlanResult(vehicle=f"{vehicle.name}" + (f" ({vehicle.path})" if vehicle.path else ""),
                      duration_s=float(duration_s), dt=dt, t=np.arange(n) * dt,
                      setpoints_deg=sp, predicted_deg=np.degrees(y[:, ang_rows]),
                      commands=y[:, cmd_rows],
                      segments=[{"manoeuvre": m.to_dict(), "t_start_s": float(t0), "part": part}
                                for m, t0, part in placed],
                      prediction=prediction,
                      baseline=predict((base if prior is None else base + prior).restrict(names),
                                       values),
                      inseparable=groups,
                      limits=limits, peaks=peaks, within_limits=inside, noise=stand.noise,
                      design=design, warnings=warnings)


def plan_for_fit(fit, duration_s: float, *, limits: StandLimits = StandLimits()) -> PlanResult:
    """The programme that would tighten a closed-loop fit most: designed at the fitted values,
    with the information of the fit's own recordings as prior (what they already pin is not
    bought again).

    Parameters
    ----------
    fit : FitResult
        A closed-loop fit holding its recordings (``runs_``).
    duration_s : float
        Length of the programme [s].
    limits : StandLimits

    Returns
    -------
    PlanResult
        ``prediction`` is for the fit's recordings and the programme together; ``baseline``
        for the recordings and the paper's step sequence of the same length.
    """
    from quadtune.identify.information import information_of
    from quadtune.identify.parameters import with_fixed
    from quadtune.stand.noise import stand_noise

    if not fit.runs_ or fit.mode != "closed_loop":
        raise InputError("a plan that tightens a fit needs a closed-loop fit with its "
                         "recordings", field="fit")
    names = list(fit.names)
    every = analysis_names(names, fit.fixed_)
    values = {n: float(fit.values_[n]) for n in names}
    runs = [with_fixed(r, values) for r in fit.runs_]
    prior = information_of(runs, every, [stand_noise(r.recording) for r in runs])
    result = plan(runs[0].vehicle, duration_s, free=names, fixed=fit.fixed_,
                  like=runs[0].recording, limits=limits, prior=prior, values=values)
    return dataclasses.replace(result, current=predict(prior.restrict(names), values),
                               design={**result.design,
                                       "prior": [r.recording.name for r in runs]})
