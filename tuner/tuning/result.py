"""A tuning run's result and its files: gains.json, result.json, steps.csv, bode.csv, the
reference table and the figures. Everything a report shows is written here, so it renders from
the run folder alone."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from quadtune.data.atomic import atomic_path, save_figure
from quadtune.data.jsonio import write_json
from quadtune.model import AXES, FCConfig, Gains, InputError, ModelOptions, Vehicle
from quadtune.tuning.defaults import BODE_FREQUENCIES
from quadtune.tuning.evaluate import ScenarioEvaluation
from quadtune.tuning.margins import frequency_grid, loop_response, loop_transfer
from quadtune.tuning.payload_range import RangeCheck
from quadtune.tuning.safe_payload import SafePayload
from quadtune.tuning.spec import TuneSpec

__all__ = ["ScenarioResult", "TuneResult", "StartRecord", "SolverRecord", "GAIN_UNITS"]

GAIN_UNITS = {"angle_p": "1/s", "rate_p": "N m s/rad", "rate_i": "N m/rad",
              "rate_d": "N m s^2/rad", "d_cutoff_hz": "Hz", "rate_ff": "N m s/rad"}
"""Units of the gains in gains.json."""

_WHEN = ("before", "after")


@dataclass(frozen=True, kw_only=True)
class ScenarioResult:
    """One scenario's evaluation with the current and the proposed gains.

    Attributes
    ----------
    name : str
    before, after : ScenarioEvaluation
    """

    name: str
    before: ScenarioEvaluation
    after: ScenarioEvaluation

    def to_dict(self) -> dict:
        """result.json's scenario entry: name, before, after, the plant's thrust limits [N] and
        its physical parameters (:meth:`quadtune.model.PhysicalParams.to_dict`)."""
        p = self.before.params
        return {"name": self.name, "before": self.before.to_dict(), "after": self.after.to_dict(),
                "thrust_limits_n": [float(p.thrust_min), float(p.thrust_max)],
                "params": p.to_dict()}


@dataclass(frozen=True, kw_only=True)
class StartRecord:
    """One IPOPT run of a tune: from a start, or a re-solve with tightened bounds.

    Attributes
    ----------
    start : str
        The start: ``"current"``, ``"classical rule"``, ``"random k"``.
    status : str
        IPOPT's return status.
    success : bool
        IPOPT converged.
    iterations : int
    objective_smooth : float
        The aggregate objective of its answer on the smooth model.
    wall_time_s : float or None
        Its wall time [s] (None for a re-solve).
    cpu_time_s : float or None
        Its CPU time [s] when it ran on one thread, else None.
    threads : int
        Threads of its evaluations.
    tightened_rounds : int
        0 for a start; k for the k-th re-solve with tightened bounds.
    tightened : dict or None
        The tightening of a re-solve (``headroom``, ``overshoot``: fractions; ``ms``: factor).
    """

    start: str
    status: str
    success: bool
    iterations: int
    objective_smooth: float
    wall_time_s: float | None = None
    cpu_time_s: float | None = None
    threads: int = 1
    tightened_rounds: int = 0
    tightened: dict | None = None

    def to_dict(self) -> dict:
        """result.json's entry (fields that do not apply left out)."""
        d = asdict(self)
        if not self.tightened_rounds:
            del d["tightened_rounds"], d["tightened"]
        return {k: v for k, v in d.items() if v is not None}


@dataclass(kw_only=True)
class SolverRecord:
    """How a tune searched, and where its time went.

    Attributes
    ----------
    starts : list of StartRecord
        Every IPOPT run, in order: the starts, then the re-solves.
    start_rule : str
        Which starts ran and why the others did not, in words.
    threads : int
        Threads the starts shared.
    variables : list of str
        The NLP's variables (``axis.gain``, ``roll+pitch.gain`` when tied).
    build_s, nlp_s, tighten_s, check_s, firmware_files_s, wall_time_s : float
        Wall time [s]: building the problem, the starts, the checks and re-solves of the best,
        the final checks, the firmware files, the whole tune.
    largest_safe_payload_s : float or None
        The largest safe payload's searches [s]; None when not computed.
    payload_rounds_s : list of float
        Wall time of each round of a payload interval's scenarios [s].
    families : list of FamilyRun
        Without a target firmware: each family's file, kept from the physical optimum or
        re-solved inside its box (:mod:`quadtune.tuning.families`).
    families_s : float
        Wall time of the families' files [s] (0 with a target firmware).
    """

    starts: list
    start_rule: str
    threads: int
    variables: list
    build_s: float
    nlp_s: float
    tighten_s: float
    check_s: float
    firmware_files_s: float
    wall_time_s: float
    largest_safe_payload_s: float | None = None
    payload_rounds_s: list = field(default_factory=list)
    families: list = field(default_factory=list)
    families_s: float = 0.0

    def to_dict(self) -> dict:
        """result.json's ``solver``."""
        d = {k: v for k, v in asdict(self).items() if k not in ("starts", "families")}
        return {"starts": [s.to_dict() for s in self.starts],
                "families": [f.to_dict() for f in self.families], **d}


@dataclass(kw_only=True)
class TuneResult:
    """A tuning run: proposal, baselines, per-scenario checks.

    Attributes
    ----------
    before, after : Gains
        Current and proposed gains (physical units).
    improved : bool
        The proposal differs from the current gains and is better.
    safe : bool
        Every constraint holds in every scenario for the proposal.
    status : str
        What happened, in words (also when the current gains are proposed).
    objective_before, objective_after : float
        The spec's aggregate objective of the current and proposed gains (hard model).
    results : list of ScenarioResult
        Per scenario: the hard-model evaluation before and after.
    baselines : dict
        Name -> :class:`quadtune.tuning.baselines.Baseline`: the current gains, the classical
        rule and the derivative-free search.
    solver : SolverRecord
        The IPOPT runs, the start rule and where the time went.
    spec : TuneSpec
    fc : FCConfig
        The FC the gains are for.
    model_options : ModelOptions
        The hard-limited model of the checks (delay steps, loop rate).
    vehicle : Vehicle or None
        The nominal vehicle the gains are for.
    firmware : list of FirmwareCheck
        Each firmware's parameter file for the proposal and the checks of what its rounded
        values fly (:mod:`quadtune.tuning.firmware_check`).
    payload_range : RangeCheck or None
        The proposal checked over the spec's payload interval (``TuneSpec.payload_mass_kg``)
        at every checked offset of ``TuneSpec.payload_offset_m``, with the points (mass,
        offset) the search added as scenarios (:mod:`quadtune.tuning.payload_range`); None
        without an interval.
    largest_safe_payload : SafePayload or None
        The heaviest payload for which every constraint holds at ``TuneSpec.payload_offset_m``
        (with a box: at each of its corners and its centre, and the offset that limits it),
        with the current and the proposed gains [kg]; None when not computed.
    feasibility : Feasibility or None
        When the current gains violate a constraint: the search for gains that meet every
        constraint (phase one, :mod:`quadtune.tuning.feasible`), what no gains in the box meet
        and why when it found none; None when the current gains are safe.
    d_noise : DNoise or None
        The D-term noise limit the NLP and the checks held (the recordings' gyro noise, its
        band and each axis' limit, :mod:`quadtune.tuning.d_noise`); None without a spectrum.
    """

    before: Gains
    after: Gains
    improved: bool
    safe: bool
    status: str
    objective_before: float
    objective_after: float
    results: list
    baselines: dict
    solver: SolverRecord
    spec: TuneSpec
    fc: FCConfig
    model_options: ModelOptions
    vehicle: Vehicle | None = None
    firmware: list = field(default_factory=list)
    payload_range: RangeCheck | None = None
    largest_safe_payload: SafePayload | None = None
    feasibility: object = None
    d_noise: object = None

    @property
    def loop_rate_hz(self) -> float:
        """The FC loop rate [Hz]."""
        return self.fc.loop_rate_hz

    @property
    def delay_steps(self) -> int:
        """Transport delay of the checked model [FC steps]."""
        return self.model_options.delay_steps

    @property
    def objective_ratio(self) -> float | None:
        """``objective_after / objective_before`` (None when the current gains' objective is 0)."""
        return self.objective_after / self.objective_before if self.objective_before else None

    @property
    def scenarios(self) -> list:
        """Per scenario, JSON-ready (result.json's ``scenarios``): see :meth:`ScenarioResult.to_dict`."""
        return [r.to_dict() for r in self.results]

    def gains_dict(self) -> dict:
        """``gains.json``: ``{"before": G, "after": G, "loop_rate_hz": ..., "families": ...}``;
        ``families``: per firmware file, the gains it holds (``source`` "proposal": ``after``;
        "family box": re-solved inside that firmware's box), their objective, ``box_cost``
        (that objective over the unbounded optimum's) and the ``reason`` when none pass."""
        families = {c.file.firmware: {"firmware": c.label, "source": c.source,
                                      "gains": c.file.proposal.to_dict(),
                                      "objective": c.objective, "box_cost": c.box_cost,
                                      "reason": c.reason} for c in self.firmware}
        return {"before": self.before.to_dict(), "after": self.after.to_dict(),
                "loop_rate_hz": self.loop_rate_hz, "units": dict(GAIN_UNITS),
                "families": families}

    def to_dict(self) -> dict:
        """``result.json``."""
        return {"status": self.status, "improved": self.improved, "safe": self.safe,
                "objective": {"measure": self.spec.objective, "aggregate": self.spec.aggregate,
                              "reference": self.spec.reference,
                              "before": self.objective_before, "after": self.objective_after,
                              "ratio": self.objective_ratio},
                "scenarios": self.scenarios,
                "baselines": {k: b.to_dict() for k, b in self.baselines.items()},
                "solver": self.solver.to_dict(), "spec": self.spec.to_dict(),
                "loop_rate_hz": self.loop_rate_hz, "delay_steps": self.delay_steps,
                "firmware": [c.to_dict() for c in self.firmware],
                "payload_range": None if self.payload_range is None else self.payload_range.to_dict(),
                "largest_safe_payload_kg": (None if self.largest_safe_payload is None
                                            else self.largest_safe_payload.to_dict()),
                "feasibility": None if self.feasibility is None else self.feasibility.to_dict(),
                "d_noise": None if self.d_noise is None else self.d_noise.to_dict()}

    def to_pandas(self, layout: str = "wide"):
        """Per scenario and axis: the step metrics and margins with the current and the proposed gains.

        Column names carry their unit as a suffix (``overshoot_pct`` [%], ``rise_time_s`` [s],
        ``phase_margin_deg`` [deg], ``gain_margin_db`` [dB], ``crossover_hz`` [Hz],
        ``peak_thrust_n`` [N]); a name without one is a fraction or a number without unit
        (``max_cmd``, ``disk_margin``, ``itae``, ``ise``), as in :class:`TuneSpec`.

        Parameters
        ----------
        layout : {"wide", "long"}
            ``"wide"``: one row per (scenario, axis) index, columns a two-level index
            ``(metric, "before" | "after")``, so ``df["overshoot_pct"]["after"]`` is a column
            and ``df.xs("after", axis=1, level=1)`` the proposal's table. ``"long"``: one row per
            scenario, axis and gain set, the set in the column ``gains``.

        Returns
        -------
        pandas.DataFrame
        """
        import pandas as pd

        if layout not in ("wide", "long"):
            raise InputError(f"expected 'wide' or 'long', got {layout!r}", field="layout")
        rows = []
        for sc in self.scenarios:
            for axis in AXES:
                for when in _WHEN:
                    rows.append(dict(scenario=sc["name"], axis=axis, gains=when,
                                     **sc[when]["axes"][axis]))
        long = pd.DataFrame(rows)
        if layout == "long":
            return long
        wide = long.pivot(index=["scenario", "axis"], columns="gains")
        metrics = [c for c in long.columns if c not in ("scenario", "axis", "gains")]
        order = pd.MultiIndex.from_product([metrics, list(_WHEN)])
        wide = wide.reindex(columns=order)
        # scenarios and axes in the run's order, not sorted by name
        index = pd.MultiIndex.from_tuples(list(dict.fromkeys(zip(long.scenario, long.axis))),
                                          names=["scenario", "axis"])
        return wide.reindex(index)

    def bode(self, n_freq: int = BODE_FREQUENCIES):
        """``L(j w)`` at hover of every scenario, axis and gain set, on the margins' log grid
        (:func:`quadtune.tuning.margins.frequency_grid`) with ``n_freq`` points.

        Parameters
        ----------
        n_freq : int
            Number of frequencies of the grid.

        Returns
        -------
        omega : numpy.ndarray (n_freq,)
            [rad/s]
        responses : dict
            ``(scenario, axis, when) -> complex array (n_freq,)``.
        """
        omega = frequency_grid(self.fc, n_freq)
        out = {}
        for r in self.results:
            for when, gains in (("before", self.before), ("after", self.after)):
                for axis in AXES:
                    lt = loop_transfer(r.before.params, gains, self.fc, axis, self.model_options)
                    out[(r.name, axis, when)] = loop_response(lt, omega)
        return omega, out

    def plot(self, path=None):
        """Step responses before/after per scenario and axis.

        Parameters
        ----------
        path : path-like, optional
            Write the figure there as PNG (and close it).

        Returns
        -------
        matplotlib.figure.Figure
        """
        from matplotlib.figure import Figure

        fig = Figure(figsize=(11, 2.6 * len(self.results)))
        ax = fig.subplots(len(self.results), 3, squeeze=False, sharex=True)
        for i, res in enumerate(self.results):
            for j, axis in enumerate(AXES):
                b, a_ = res.before.axes[axis], res.after.axes[axis]
                a = ax[i, j]
                a.plot(b.t, np.full_like(b.t, b.desired_deg), "k--", lw=1, label="desired")
                a.plot(b.t, b.angle_deg, color="C3", lw=1.2, label="before")
                a.plot(b.t, a_.angle_deg, color="C0", lw=1.2, label="after")
                a.set_title(f"{res.name}: {axis}", fontsize=9)
                a.set_ylabel("deg")
        ax[0, 0].legend(fontsize=8)
        for a in ax[-1]:
            a.set_xlabel("time [s]")
        return save_figure(fig, path)

    def plot_reference(self, path=None):
        """The objective's references (doublets, recorded) before/after: a row per scenario
        and reference, a column per axis.

        Parameters
        ----------
        path : path-like, optional
            Write the figure there as PNG (and close it).
        """
        from matplotlib.figure import Figure

        rows = [(res, name) for res in self.results for name in res.before.references]
        fig = Figure(figsize=(11, 2.6 * len(rows)))
        ax = fig.subplots(len(rows), 3, squeeze=False)
        for i, (res, name) in enumerate(rows):
            b, a_ = res.before.references[name], res.after.references[name]
            for j, axis in enumerate(AXES):
                a = ax[i, j]
                a.plot(b.t, b.desired_deg[j], "k--", lw=1, label="desired")
                a.plot(b.t, b.angle_deg[j], color="C3", lw=1.1, label="before")
                a.plot(b.t, a_.angle_deg[j], color="C0", lw=1.1, label="after")
                a.set_title(f"{res.name}, {name}: {axis}", fontsize=8)
                a.set_ylabel("deg")
                lo, hi = a.get_ylim()
                if hi - lo < 1.0:  # an axis that does not move: rounding noise, not a response
                    mid = 0.5 * (lo + hi)
                    a.set_ylim(mid - 0.5, mid + 0.5)
        ax[0, 0].legend(fontsize=8)
        for a in ax[-1]:
            a.set_xlabel("time [s]")
        return save_figure(fig, path)

    def save(self, out_dir) -> dict:
        """``gains.json``, ``result.json``, ``steps.csv``, ``bode.csv`` and ``steps.png`` (and the
        references' table and figure) into ``out_dir``; returns the paths. The FC parameter files
        are the app's (:meth:`quadtune.app.pipeline.RunResult.save`).

        Parameters
        ----------
        out_dir : path-like
            The run folder (created if needed).
        """
        out = Path(out_dir)
        paths = {"gains": write_json(out / "gains.json", self.gains_dict()),
                 "result": write_json(out / "result.json", self.to_dict())}
        self.plot(out / "steps.png")
        paths["plot"] = out / "steps.png"
        paths["steps"] = self._write_steps(out / "steps.csv")
        paths["bode"] = self._write_bode(out / "bode.csv")
        if any(r.before.references for r in self.results):
            paths["reference"] = self._write_reference(out / "reference.csv")
            self.plot_reference(out / "reference.png")
            paths["reference_plot"] = out / "reference.png"
        return paths

    def _write_reference(self, path) -> Path:
        """The references as a long table: scenario, reference, axis, t, desired, before, after [deg]."""
        import pandas as pd

        frames = []
        for res in self.results:
            for name, b in res.before.references.items():
                a_ = res.after.references[name]
                for j, axis in enumerate(AXES):
                    frames.append(pd.DataFrame({"scenario": res.name, "reference": name, "axis": axis,
                                                "t": b.t, "desired": b.desired_deg[j],
                                                "before": b.angle_deg[j], "after": a_.angle_deg[j]}))
        with atomic_path(path) as tmp:
            pd.concat(frames).to_csv(tmp, index=False, float_format="%.6g")
        return Path(path)

    def _write_steps(self, path) -> Path:
        """Step responses before/after as a long table: scenario, axis, t [s], desired, before,
        after [deg], then thrust_before_k, thrust_after_k [N] and cmd_before_k, cmd_after_k
        (0..1) of motor k = 1..4, from the same hard-model rollouts."""
        import pandas as pd

        frames = []
        for res in self.results:
            for axis in res.before.axes:
                b, a_ = res.before.axes[axis], res.after.axes[axis]
                cols = {"scenario": res.name, "axis": axis, "t": b.t,
                        "desired": np.full(b.t.size, b.desired_deg), "before": b.angle_deg,
                        "after": a_.angle_deg}
                for kind, attr in (("thrust", "thrust_n"), ("cmd", "cmd")):
                    for when, ev in (("before", b), ("after", a_)):
                        for k in range(4):
                            cols[f"{kind}_{when}_{k + 1}"] = getattr(ev, attr)[k]
                frames.append(pd.DataFrame(cols))
        with atomic_path(path) as tmp:
            pd.concat(frames).to_csv(tmp, index=False, float_format="%.6g")
        return Path(path)

    def _write_bode(self, path) -> Path:
        """:meth:`bode` as a long table: scenario, axis, when, omega_rad_s, re, im."""
        import pandas as pd

        omega, resp = self.bode()
        frames = [pd.DataFrame({"scenario": sc, "axis": axis, "when": when, "omega_rad_s": omega,
                                "re": lv.real, "im": lv.imag})
                  for (sc, axis, when), lv in resp.items()]
        with atomic_path(path) as tmp:
            pd.concat(frames).to_csv(tmp, index=False, float_format="%.10g")
        return Path(path)
