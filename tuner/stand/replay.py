"""Replay: the recorded thrusts drive the model; modelled angles against recorded and desired ones.

Metrics follow the paper: per axis the extremes of the required and modelled angle and their
differences (Table 6); per segment (steady parts 1, 2, ... and transitions A, B, ..., found from
the setpoint or given) the maximal absolute error MAAE, mean absolute error MAE, mean absolute
percentage error MAPE and the error's variance (Table 7).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from quadtune.model import PhysicalParams, Plant, Vehicle, known_keywords
from quadtune.model.controller import AXES

from quadtune.data.atomic import atomic_path, save_figure
from quadtune.data.recording import Recording
from quadtune.data.jsonio import write_json
from quadtune.stand.defaults import (MAPE_MIN_DEG, SEGMENT_MIN_STEADY_S, SEGMENT_RATE_DEG_S,
                                     SEGMENT_SETTLE_S)
from quadtune.stand.run import stand_run

__all__ = ["ReplayResult", "replay", "find_segments", "segment_metrics"]


def find_segments(t: np.ndarray, setpoint: np.ndarray, *, rate_deg_s: float = SEGMENT_RATE_DEG_S,
                  settle_s: float = SEGMENT_SETTLE_S,
                  min_steady_s: float = SEGMENT_MIN_STEADY_S) -> list[dict]:
    """Steady parts and transitions of a setpoint signal.

    A transition is where the setpoint moves faster than ``rate_deg_s`` plus ``settle_s`` after
    it stops; the rest is steady. Steady parts are numbered 1, 2, ..., transitions A, B, ...

    Returns
    -------
    list of dict
        ``{"label", "kind" ("steady" | "transition"), "t0", "t1"}`` [s], in time order.
    """
    t = np.asarray(t, float)
    sp = np.asarray(setpoint, float)
    dt = np.median(np.diff(t))
    moving = np.abs(np.gradient(sp, t)) > rate_deg_s
    settle = int(round(settle_s / dt))
    if settle > 0 and moving.any():
        kernel = np.ones(settle + 1)
        moving = np.convolve(moving.astype(float), kernel)[:moving.size] > 0
    segments, start = [], 0
    for k in range(1, t.size + 1):
        if k == t.size or moving[k] != moving[start]:
            segments.append([bool(moving[start]), start, k - 1])
            start = k
    merged = []
    for seg in segments:  # short steady pieces belong to the transition around them
        if not seg[0] and (t[seg[2]] - t[seg[1]]) < min_steady_s and merged:
            merged[-1][2] = seg[2]
        elif merged and merged[-1][0] == seg[0]:
            merged[-1][2] = seg[2]
        else:
            merged.append(seg)
    out, n_steady, n_trans = [], 0, 0
    for is_moving, i0, i1 in merged:
        if is_moving:
            label = chr(ord("A") + n_trans % 26) + ("" if n_trans < 26 else str(n_trans // 26))
            n_trans += 1
        else:
            n_steady += 1
            label = str(n_steady)
        out.append({"label": label, "kind": "transition" if is_moving else "steady",
                    "t0": float(t[i0]), "t1": float(t[i1])})
    return out


def segment_metrics(t, required, modelled, segments, *,
                    mape_min_deg: float = MAPE_MIN_DEG) -> list[dict]:
    """Table 7: MAAE, MAE, MAPE [%] and variance of ``modelled - required`` [deg] per segment.

    MAPE is taken over samples with ``|required| >= mape_min_deg`` and is None where there are
    none (a segment at 0 deg, like the paper's part 1).
    """
    t = np.asarray(t, float)
    out = []
    for seg in segments:
        sel = (t >= seg["t0"]) & (t <= seg["t1"])
        e = np.asarray(modelled, float)[sel] - np.asarray(required, float)[sel]
        req = np.asarray(required, float)[sel]
        big = np.abs(req) >= mape_min_deg
        out.append(dict(seg, samples=int(sel.sum()),
                        maae=float(np.abs(e).max()) if e.size else None,
                        mae=float(np.abs(e).mean()) if e.size else None,
                        mape=float(100 * np.mean(np.abs(e[big]) / np.abs(req[big]))) if big.any() else None,
                        variance=float(np.var(e)) if e.size else None))
    return out


@dataclass(kw_only=True)
class ReplayResult:
    """Modelled angles from recorded thrusts, with the paper's metrics.

    Attributes
    ----------
    t : numpy.ndarray
        Times [s].
    required, recorded, modelled : dict of axis -> numpy.ndarray
        Desired, recorded and replayed angles [deg].
    table6 : dict
        Per axis: ``required_min/max``, ``modelled_min/max``, ``min_difference``,
        ``max_difference`` (differences of the extremes) and ``max_abs_difference`` [deg].
    table7 : dict
        Per axis: list of segment metrics (:func:`segment_metrics`) of modelled vs required.
    fidelity : dict
        Per axis: MAE and maximal error of modelled vs recorded angle [deg].
    source : str
        The recording's data file, or ``""``.
    meta : dict
        How the replay was run (``rotational``); merged into :meth:`to_dict`.

    The metrics are JSON records (they are written as ``replay.json`` as they are).
    """

    t: np.ndarray
    required: dict
    recorded: dict
    modelled: dict
    table6: dict
    table7: dict
    fidelity: dict
    source: str = ""
    meta: dict = field(default_factory=dict)

    def to_dict(self) -> dict:
        """JSON-ready metrics."""
        return {"source": self.source, "table6": self.table6, "table7": self.table7,
                "fidelity": self.fidelity, **self.meta}

    def to_pandas(self):
        """The time series: ``t`` and per axis ``*_required``, ``*_recorded``, ``*_modelled``."""
        import pandas as pd

        cols = {"t": self.t}
        for a in self.modelled:
            cols[f"{a}_required"] = self.required[a]
            if a in self.recorded:
                cols[f"{a}_recorded"] = self.recorded[a]
            cols[f"{a}_modelled"] = self.modelled[a]
        return pd.DataFrame(cols)

    def segments_table(self):
        """Table 7 as a DataFrame (one row per axis and segment)."""
        import pandas as pd

        rows = [dict(axis=a, **m) for a, segs in self.table7.items() for m in segs]
        return pd.DataFrame(rows)

    def plot(self, path=None, axes=None):
        """Desired, recorded and modelled angle with the segments shaded, and the error below.

        Parameters
        ----------
        path : path-like, optional
            Write the figure there as PNG (and close it).
        axes : list of str, optional
            Axes to draw (default: those whose desired angle moves by more than 0.5 deg).

        Returns
        -------
        matplotlib.figure.Figure
        """
        from matplotlib.figure import Figure
        from matplotlib.ticker import MaxNLocator

        axes = axes or [a for a in self.modelled if np.ptp(self.required[a]) > 0.5] or ["pitch"]
        fig = Figure(figsize=(9, 4.2 * len(axes)))
        ax = fig.subplots(2 * len(axes), 1, sharex=True, squeeze=False,
                          height_ratios=[3, 1.6] * len(axes))
        for i, a in enumerate(axes):
            top, bottom = ax[2 * i, 0], ax[2 * i + 1, 0]
            top.plot(self.t, self.required[a], "k--", lw=1, label="desired")
            if a in self.recorded:
                top.plot(self.t, self.recorded[a], color="0.5", lw=1, label="recorded")
            top.plot(self.t, self.modelled[a], color="C0", lw=1, label="modelled (replay)")
            for seg in self.table7.get(a, []):
                if seg["kind"] == "transition":
                    top.axvspan(seg["t0"], seg["t1"], color="C2", alpha=0.1)
            top.set_ylabel(f"{a} [deg]")
            top.legend(fontsize=8, loc="best")
            bottom.plot(self.t, self.modelled[a] - self.required[a], color="C3", lw=1,
                        label="modelled - desired")
            bottom.set_ylabel("error [deg]")
            bottom.legend(fontsize=8, loc="upper right")
            for panel in (top, bottom):   # no tick label at the edges, where panels meet
                panel.yaxis.set_major_locator(MaxNLocator(nbins=5, prune="both"))
        ax[-1, 0].set_xlabel("time [s]")
        fig.suptitle(f"replay of {Path(self.source).name if self.source else 'recording'}")
        return save_figure(fig, path)

    def save(self, out_dir) -> dict:
        """Write ``replay.json``, ``replay.csv``, ``segments.csv`` and ``replay.png``."""
        out = Path(out_dir)
        paths = {"metrics": write_json(out / "replay.json", self.to_dict())}
        for name, frame in (("replay.csv", self.to_pandas()), ("segments.csv", self.segments_table())):
            with atomic_path(out / name) as tmp:
                frame.to_csv(tmp, index=False, float_format="%.6g")
            paths[name] = out / name
        self.plot(out / "replay.png")
        paths["plot"] = out / "replay.png"
        return paths


@known_keywords
def replay(rec: Recording, vehicle: Vehicle | None = None, *, params: PhysicalParams | None = None,
           rotational: str = "paper", segments: list | None = None) -> ReplayResult:
    """Feed a recording's measured thrusts into the rigid-body model.

    Parameters
    ----------
    rec : Recording
        With ``thrust_1..4`` and the desired angles ``*_sp``; ``roll, pitch, yaw`` if recorded.
    vehicle : Vehicle, optional
        Default: the sidecar's (with the sidecar's payload).
    params : PhysicalParams, optional
        Use these instead (e.g. a fit's ``params_[0]``).
    rotational : str
    segments : list of dict, optional
        ``[{"label", "t0", "t1", "kind"}]`` instead of the automatic ones (same for all axes).
    """
    rec.require([f"thrust_{i}" for i in range(1, 5)], purpose="replay")
    run = stand_run(rec, vehicle, rotational=rotational)
    p = params or run.params
    plant = Plant(run.options)
    x0 = np.zeros(12)
    if run.angles is not None:
        x0[6:9] = run.angles[0]
    xs = np.asarray(plant.replay_step.mapaccum(run.n - 1)(x0, run.thrust[:-1].T, p.to_vector()))
    states = np.column_stack([x0, xs]).T
    if not np.all(np.isfinite(states)):
        from quadtune.model import NumericalError

        raise NumericalError("the replay diverged (non-finite angles)")
    t = run.t
    required = {a: np.degrees(run.setpoints[:, i]) for i, a in enumerate(AXES)}
    modelled = {a: np.degrees(states[:, 6 + i]) for i, a in enumerate(AXES)}
    recorded = ({a: np.degrees(run.angles[:, i]) for i, a in enumerate(AXES)}
                if run.angles is not None else {})
    table6, table7, fidelity = {}, {}, {}
    for a in AXES:
        req, mod = required[a], modelled[a]
        table6[a] = {"required_min": float(req.min()), "required_max": float(req.max()),
                     "modelled_min": float(mod.min()), "modelled_max": float(mod.max()),
                     "min_difference": float(abs(mod.min() - req.min())),
                     "max_difference": float(abs(mod.max() - req.max())),
                     "max_abs_difference": float(np.abs(mod - req).max())}
        segs = segments if segments is not None else find_segments(t, req)
        table7[a] = segment_metrics(t, req, mod, segs)
        if a in recorded:
            e = mod - recorded[a]
            fidelity[a] = {"mae": float(np.abs(e).mean()), "max": float(np.abs(e).max())}
    return ReplayResult(t=t, required=required, recorded=recorded, modelled=modelled,
                        table6=table6, table7=table7, fidelity=fidelity,
                        source=str(rec.path or ""), meta={"rotational": rotational})
