"""``quadtune check``: before a fit, what the recordings a lab already has can identify.

:func:`check` computes the closed-loop fit's information of the recordings at the nominal
parameters (:mod:`quadtune.identify.information`: the recorded setpoints, FC gains, start
states, held-out blocks and the stand's noise, as the fit will use them), predicts the fit's
95 % intervals and correlations, names the parameters the set cannot pin with the fit's own
warnings (:func:`~quadtune.identify.identifiability.predict`), says which manoeuvre of the
family (:mod:`quadtune.identify.design`) to add to pin them, and what no programme on this
stand separates.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd

from quadtune.data.atomic import write_text
from quadtune.data.jsonio import write_json
from quadtune.identify import design_defaults as DD
from quadtune.identify.defaults import DEFAULT_FREE, VALIDATION_FRACTION
from quadtune.identify.design import Stand, StandLimits
from quadtune.identify.library import candidates
from quadtune.identify.fit import check_fixed, check_free
from quadtune.identify.identifiability import Prediction, inseparable, predict
from quadtune.identify.information import Information, run_information
from quadtune.identify.parameters import stand_runs, with_fixed
from quadtune.identify.plan import analysis_names
from quadtune.stand.noise import stand_noise

__all__ = ["Suggestion", "CheckResult", "check", "CHECK_FILES"]

CHECK_FILES = {"summary": "check.json", "md": "check.md"}
"""The files :meth:`CheckResult.save` writes, by kind."""

SUGGESTIONS = 3
"""Manoeuvres a check proposes, best first."""


@dataclass(frozen=True, kw_only=True)
class Suggestion:
    """A manoeuvre to add to the recordings, and what the fit would then know.

    Attributes
    ----------
    manoeuvre : dict
        Its description (:meth:`~quadtune.identify.design.Manoeuvre.to_dict`), at its largest
        amplitude inside the stand's limits.
    repetitions : int
        How many times to fly it (one recording of about
        :data:`~quadtune.identify.design_defaults.SUGGESTION_S`).
    weak_pairs_after : list of str
        The weak pairs left, with their predicted correlations.
    narrower : dict of str -> float
        Current predicted standard deviation / the one with the manoeuvre added, by parameter.
    """

    manoeuvre: dict
    repetitions: int
    weak_pairs_after: list
    narrower: dict

    def to_dict(self) -> dict:
        """JSON-ready."""
        return {"manoeuvre": self.manoeuvre, "repetitions": self.repetitions,
                "weak_pairs_after": list(self.weak_pairs_after), "narrower": dict(self.narrower)}


@dataclass(frozen=True, kw_only=True)
class CheckResult:
    """What a set of recordings can identify, predicted before a fit.

    Attributes
    ----------
    recordings : list of str
        Their names.
    prediction : Prediction
        Predicted intervals, correlations and the fit's warnings.
    per_recording : dict of str -> dict of str -> float
        Each recording's share [%] of the set's information on each parameter (diagonal of
        ``J^T J``): which recording pins what.
    suggestions : list of Suggestion
        Manoeuvres to add, best first (empty when nothing is weak).
    inseparable : list of Inseparable
        What no programme on this stand separates, with the measurement that would (its
        effect predicted on every manoeuvre of the family together: a property of the stand).
    noise : list of str
        Each recording's thrust noise and where it comes from.
    """

    recordings: list
    prediction: Prediction
    per_recording: dict
    suggestions: list
    inseparable: list
    noise: list = field(default_factory=list)

    @property
    def weak(self) -> tuple:
        """The parameters the set cannot pin."""
        return self.prediction.weak

    def to_pandas(self) -> pd.DataFrame:
        """Predicted intervals by parameter (:meth:`Prediction.to_pandas`)."""
        return self.prediction.to_pandas()

    def to_dict(self) -> dict:
        """JSON-ready."""
        return {"recordings": list(self.recordings), "prediction": self.prediction.to_dict(),
                "weak": list(self.weak), "per_recording": self.per_recording,
                "suggestions": [s.to_dict() for s in self.suggestions],
                "inseparable": [g.to_dict() for g in self.inseparable],
                "noise": list(self.noise)}

    def lines(self) -> list:
        """What the command line prints: the weak parameters, the manoeuvre to add, what the
        stand cannot separate."""
        out = []
        if self.weak:
            out.append("weak: " + ", ".join(self.weak))
        else:
            out.append("weak: none (every free parameter is pinned by these recordings)")
        out += [f"warning: {w}" for w in self.prediction.warnings]
        if self.prediction.weak_pairs:
            out.append("predicted correlations: " + ", ".join(self.prediction.weak_pairs))
        if self.suggestions:
            s = self.suggestions[0]
            left = ", ".join(s.weak_pairs_after) if s.weak_pairs_after else "no weak pair left"
            gains = ", ".join(f"{n} {v:.2g}x" for n, v in s.narrower.items()
                              if n in self.weak and math.isfinite(v))
            out.append(f"add: {s.repetitions} x {s.manoeuvre['label']} at "
                       + ", ".join(f"{a:.2f}" for a in s.manoeuvre["amplitude_deg"])
                       + f" deg ({left}; intervals narrower: {gains})")
        out += [f"stand: {g.sentence()}" for g in self.inseparable]
        return out

    def to_markdown(self) -> str:
        """The check for a lab notebook."""
        p = self.prediction
        md = ["# Identifiability check (before the fit)", "",
              "Recordings: " + ", ".join(self.recordings) + ".", "",
              "| parameter | unit | nominal | +-95 % | +-% |", "|---|---|---:|---:|---:|"]
        md += [f"| {q.name} | {q.unit} | {q.nominal:.6g} | {1.96 * q.stderr:.3g} | "
               f"{q.relative_pct:.3g} |" for q in p.parameters]
        md += ["", *[f"- {line}" for line in self.lines()], "", "## Which recording pins what",
               "", "| recording | " + " | ".join(p.names) + " |",
               "|---|" + "---:|" * len(p.names)]
        for name, shares in self.per_recording.items():
            md.append(f"| {name} | " + " | ".join(f"{shares[n]:.0f} %" for n in p.names) + " |")
        if self.suggestions:
            md += ["", "## Manoeuvres to add", ""]
            for s in self.suggestions:
                md.append(f"- {s.repetitions} x {s.manoeuvre['label']}: weak pairs left "
                          + (", ".join(s.weak_pairs_after) or "none") + "; narrower "
                          + ", ".join(f"{n} {v:.2g}x" for n, v in s.narrower.items()
                                      if math.isfinite(v)))
        md += ["", "Noise: " + "; ".join(self.noise) + "."]
        return "\n".join(md) + "\n"

    def save(self, out_dir) -> dict:
        """Write :data:`CHECK_FILES` into ``out_dir``; returns the paths by kind."""
        out = Path(out_dir)
        return {"summary": write_json(out / CHECK_FILES["summary"], self.to_dict()),
                "md": write_text(out / CHECK_FILES["md"], self.to_markdown())}


def check(recordings, *, vehicle=None, free=DEFAULT_FREE, fixed: dict | None = None,
          limits: StandLimits = StandLimits(),
          validation_fraction: float = VALIDATION_FRACTION) -> CheckResult:
    """What a closed-loop fit of these recordings will be able to identify, before the fit.

    Parameters
    ----------
    recordings : path, Recording, StandRun, or a sequence of them
        Recordings of one vehicle on the stand (setpoints, angles, thrusts, FC gains).
    vehicle : Vehicle, optional
        Overrides the sidecars' vehicle file.
    free : sequence of str
        The fit's free parameters.
    fixed : dict, optional
        Values [SI] the fit will hold.
    limits : StandLimits
        The stand's limits for the manoeuvres it suggests.
    validation_fraction : float
        Share of each recording the fit will hold out.

    Returns
    -------
    CheckResult
    """
    names = check_free(free)
    fixed = check_fixed(fixed, names)
    runs = [with_fixed(r, fixed) for r in stand_runs(recordings, vehicle)]
    every = analysis_names(names, fixed)
    noises = [stand_noise(r.recording) for r in runs]
    infos = [run_information(r, names, nz, validation_fraction=validation_fraction)
             for r, nz in zip(runs, noises)]
    mine: Information = infos[0]
    for info in infos[1:]:
        mine = mine + info
    prediction = predict(mine)
    diag = np.diag(mine.jtj)
    per_recording = {}
    for r, info in zip(runs, infos):
        d = np.diag(info.jtj)
        per_recording[r.recording.name] = {n: float(100 * d[j] / diag[j]) if diag[j] > 0 else 0.0
                                           for j, n in enumerate(names)}
    stand = Stand(runs[0].vehicle, like=runs[0].recording, noise=noises[0], fixed=fixed)
    cands = candidates(stand, every, limits)
    union = cands[0].information
    for c in cands[1:]:
        union = union + c.information
    suggestions = _suggestions(prediction, mine, cands, names) if prediction.weak else []
    return CheckResult(recordings=[r.recording.name for r in runs], prediction=prediction,
                       per_recording=per_recording, suggestions=suggestions,
                       inseparable=inseparable(union),
                       noise=[f"{r.recording.name}: {1000 * nz.sd_n:.3g} mN ({nz.source})"
                              for r, nz in zip(runs, noises)])


def _suggestions(prediction: Prediction, mine: Information, cands, names) -> list:
    """The candidates that leave the fewest weak pairs, then the weakest correlation, then the
    largest log det, each repeated over one short recording
    (:data:`~quadtune.identify.design_defaults.SUGGESTION_S`)."""
    weak = [n for n in prediction.weak]
    scored = []
    for c in cands:
        info = c.information.restrict(names)
        reps = max(1, int(round(DD.SUGGESTION_S / max(info.duration_s, 1e-9))))
        after = predict(mine + info.scaled(reps))
        corr = np.nan_to_num(np.abs(after.correlation), nan=1.0)
        idx = [names.index(n) for n in weak]
        worst = max((corr[i, j] for i in idx for j in range(len(names)) if i != j), default=0.0)
        sign, logdet = np.linalg.slogdet((mine + info.scaled(reps)).fisher())
        narrower = {n: (prediction.parameter(n).stderr / after.parameter(n).stderr
                        if after.parameter(n).stderr > 0 else math.inf) for n in names}
        scored.append(((len(after.weak_pairs), round(worst, 3), -logdet if sign > 0 else math.inf),
                       Suggestion(manoeuvre=c.manoeuvre.to_dict(), repetitions=reps,
                                  weak_pairs_after=after.weak_pairs, narrower=narrower)))
    scored.sort(key=lambda x: x[0])
    return [s for _, s in scored[:SUGGESTIONS]]
