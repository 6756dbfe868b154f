"""The report's figures, drawn from the run folder's stored data only.

Step responses and their differences (``steps.csv``), motor thrusts with their limits
(``steps.csv``'s thrust columns, ``result.json``'s ``thrust_limits_n``), Bode plots of the loops
(``bode.csv``) with the margins the run computed (``result.json``), and the run's own PNGs (the
objective's references, the fit).
"""

from __future__ import annotations

import io
import math
from dataclasses import dataclass

import numpy as np

from quadtune.model import AXES

from quadtune.report import defaults as D
from quadtune.report.data import RunData
from quadtune.report.tables import steps_text
from quadtune.report.values import fmt, num, slug

__all__ = ["Figure", "build_figures", "bode_figure", "thrust_figure", "steps_figure",
           "figure_section", "bode_curves"]


@dataclass(kw_only=True)
class Figure:
    """One figure: key, PNG file name, title, caption, the PNG and (for the PDF) the
    matplotlib figure (None for a PNG of the run embedded as it is)."""

    key: str
    file: str
    title: str
    caption: str
    png: bytes
    mpl: object = None


_FIG_SECTION = {"steps": "responses", "differences": "responses", "thrusts": "thrusts",
                "fit": "fit"}


def figure_section(fig: Figure) -> str:
    """The report section a figure belongs to."""
    return "margins" if fig.key.startswith("bode_") else _FIG_SECTION.get(fig.key, "notes")


def _new_figure(w, h):
    from matplotlib.figure import Figure as MplFigure

    return MplFigure(figsize=(w, h), dpi=D.FIG_DPI, layout="constrained")


def _png(fig) -> bytes:
    """PNG bytes; the layout is then frozen, so that the PDF page does not lay it out again."""
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=D.FIG_DPI, metadata={"Software": None})
    fig.set_layout_engine("none")
    return buf.getvalue()


def build_figures(run: RunData) -> list:
    """Every figure the run folder has the data for, in order; a note for each one left out."""
    figs = []
    if run.steps is not None:
        figs.append(steps_figure(run, diff=False))
        figs.append(steps_figure(run, diff=True))
        if run.thrusts:
            figs.append(thrust_figure(run))
    if run.bode is not None:
        for k, name in enumerate(_bode_names(run)):
            fig = bode_figure(run, name)
            if any(f.key == fig.key for f in figs):  # two names with one slug
                fig.key, fig.file = f"{fig.key}_{k + 1}", f"{fig.key}_{k + 1}.png"
            figs.append(fig)
    if run.reference_png is not None:
        kind = run.spec.get("reference", "steps")
        figs.append(Figure(key="reference", file="reference.png",
                           title=f"The objective's references ({kind})",
                           caption="reference.png of the run: desired angles of the objective and "
                                   "the modelled response, current gains (red) and proposal "
                                   "(blue); data in reference.csv.", png=run.reference_png))
    if run.fit_png is not None:
        figs.append(Figure(key="fit", file="fit.png", title="Fitted model against the recordings",
                           caption="fit/fit.png of the run: recorded and fitted signals.",
                           png=run.fit_png))
    else:
        run.notes.append("fit/fit.png is missing: no fit figure")
    return figs


def _scenario_names(run: RunData, present) -> list:
    """result.json's scenario order, then any other names of ``present``."""
    names = [s.get("name") for s in run.result["scenarios"]]
    have = list(dict.fromkeys(present))
    return [n for n in names if n in set(have)] + [n for n in have if n not in names]


def _bode_names(run: RunData) -> list:
    return _scenario_names(run, run.bode["scenario"])


def _scenario(run: RunData, name) -> dict:
    return next((s for s in run.result["scenarios"] if s.get("name") == name), {})


def steps_figure(run: RunData, diff: bool) -> Figure:
    """Desired and modelled angle (or their difference) per scenario and axis [deg]."""
    names = _scenario_names(run, run.steps["scenario"])
    fig = _new_figure(D.FIG_WIDTH_IN, D.STEP_ROW_IN * len(names) + D.TITLE_ROOM_IN)
    ax = fig.subplots(len(names), 3, squeeze=False, sharex=True)
    for i, name in enumerate(names):
        for j, axis in enumerate(AXES):
            s = run.steps[(run.steps.scenario == name) & (run.steps.axis == axis)]
            a = ax[i, j]
            if s.empty:
                a.set_axis_off()
                continue
            t, r = s["t"].to_numpy(), s["desired"].to_numpy()
            if diff:
                a.axhline(0, color="k", lw=0.8)
                a.plot(t, s["before"] - r, color="C3", lw=1.2, label="before - desired")
                a.plot(t, s["after"] - r, color="C0", lw=1.2, label="after - desired")
                a.set_ylabel("difference [deg]")
            else:
                a.plot(t, r, "k--", lw=1, label="desired")
                a.plot(t, s["before"], color="C3", lw=1.2, label="modelled, before")
                a.plot(t, s["after"], color="C0", lw=1.2, label="modelled, after")
                a.set_ylabel("angle [deg]")
            a.set_title(f"{name}: {axis}", fontsize=9)
            a.grid(alpha=0.3)
        ax[i, 0].legend(fontsize=7)
    for a in ax[-1]:
        a.set_xlabel("time [s]")
    if diff:
        title = "Difference between modelled and desired angle"
        caption = ("Modelled minus desired angle [deg], before (red) and after (blue), per scenario "
                   "and axis (cf. the paper's Figs 18 and 20).")
        key = "differences"
    else:
        title = "Desired and modelled angle, before and after"
        caption = (f"Steps of {steps_text(run)} on the fitted model with the hard limits, current "
                   "gains (red) and proposal (blue), per scenario and axis (cf. Figs 16, 17, 19).")
        key = "steps"
    fig.suptitle(title, fontsize=11)
    return Figure(key=key, file=f"{key}.png", title=title, caption=caption, png=_png(fig), mpl=fig)


def thrust_figure(run: RunData) -> Figure:
    """Motor thrusts [N] during each step with the motors' range and the command headroom."""
    names = _scenario_names(run, run.steps["scenario"])
    h = num(run.spec.get("headroom", 0.0))
    fc_range = run.manifest.get("fc_thrust_range_n")
    fig = _new_figure(D.FIG_WIDTH_IN, D.THRUST_ROW_IN * 2 * len(names) + D.TITLE_ROOM_IN)
    ax = fig.subplots(2 * len(names), 3, squeeze=False, sharex=True)
    for i, name in enumerate(names):
        limits = _scenario(run, name).get("thrust_limits_n")
        t_min, t_max = (num(limits[0]), num(limits[1])) if limits else (math.nan, math.nan)
        f_min, f_max = (num(fc_range[0]), num(fc_range[1])) if fc_range else (t_min, t_max)
        for k, when in enumerate(("before", "after")):
            for j, axis in enumerate(AXES):
                a = ax[2 * i + k, j]
                s = run.steps[(run.steps.scenario == name) & (run.steps.axis == axis)]
                t = s["t"].to_numpy()
                for m in range(4):
                    a.plot(t, s[f"thrust_{when}_{m + 1}"].to_numpy(), lw=1.1, color=f"C{m}",
                           label=f"M{m + 1}")
                if math.isfinite(t_min) and math.isfinite(t_max):
                    a.axhline(t_max, color="0.3", lw=1.2, label="thrust limits")
                    a.axhline(t_min, color="0.3", lw=1.2)
                    a.set_ylim(t_min - 0.05 * (t_max - t_min), t_max + 0.05 * (t_max - t_min))
                if h > 0 and math.isfinite(f_min) and math.isfinite(f_max):
                    span = f_max - f_min
                    a.axhline(f_min + h * span, color="0.5", ls="--", lw=0.9,
                              label=f"headroom ({fmt(h)} / {fmt(1 - h)})")
                    a.axhline(f_max - h * span, color="0.5", ls="--", lw=0.9)
                a.set_title(f"{name}, {when}: {axis} step", fontsize=9)
                a.set_ylabel("thrust [N]")
                a.grid(alpha=0.3)
        ax[2 * i, 0].legend(fontsize=6, ncol=2)
    for a in ax[-1]:
        a.set_xlabel("time [s]")
    title = "Motor thrusts with their limits"
    fig.suptitle(title, fontsize=11)
    caption = ("Thrust of motors M1-M4 [N] during each step, simulated by the run on the fitted "
               "model with the hard limits; solid grey: the motors' thrust range, dashed: the "
               "command headroom the constraints keep free.")
    return Figure(key="thrusts", file="thrusts.png", title=title, caption=caption, png=_png(fig),
                  mpl=fig)


def bode_curves(run: RunData, name, when: str, axis: str):
    """``bode.csv``'s loop transfer of one loop: (omega [rad/s], complex response)."""
    b = run.bode
    s = b[(b.scenario == name) & (b.axis == axis) & (b["when"] == when)]
    return s["omega_rad_s"].to_numpy(float), s["re"].to_numpy(float) + 1j * s["im"].to_numpy(float)


def _margins(run: RunData, name, when: str, axis: str) -> dict:
    """The margins the run computed (result.json) and their frequencies [rad/s]."""
    m = ((_scenario(run, name).get(when) or {}).get("axes") or {}).get(axis) or {}
    return {"phase_margin_deg": num(m.get("phase_margin_deg")),
            "gain_margin_db": num(m.get("gain_margin_db")),
            "crossover_rad_s": 2 * math.pi * num(m.get("crossover_hz")),
            "phase_crossover_rad_s": 2 * math.pi * num(m.get("phase_crossover_hz"))}


def bode_figure(run: RunData, name) -> Figure:
    """Bode plot of each loop of scenario ``name`` before and after, with the stored margins."""
    fig = _new_figure(D.FIG_WIDTH_IN, D.BODE_HEIGHT_IN)
    ax = fig.subplots(2, 3, sharex=True, squeeze=False)
    for j, axis in enumerate(AXES):
        am, ap = ax[0, j], ax[1, j]
        for when, color in (("before", "C3"), ("after", "C0")):
            omega, lv = bode_curves(run, name, when, axis)
            if omega.size == 0:
                continue
            m = _margins(run, name, when, axis)
            f = omega / (2 * math.pi)
            mag = 20 * np.log10(np.maximum(np.abs(lv), D.BODE_MIN_MAG))
            phase = np.degrees(np.unwrap(np.angle(lv)))
            ref = (np.interp(m["crossover_rad_s"], omega, phase)
                   if math.isfinite(m["crossover_rad_s"]) else phase[phase.size // 2])
            phase = phase - 360.0 * math.ceil(ref / 360.0)  # the crossover's phase in (-360, 0]
            label = (f"{when}: PM {fmt(m['phase_margin_deg'], 3)} deg, "
                     f"GM {fmt(m['gain_margin_db'], 3)} dB")
            am.semilogx(f, mag, color=color, lw=1.2, label=label)
            ap.semilogx(f, phase, color=color, lw=1.2)
            if math.isfinite(m["crossover_rad_s"]):
                fc_hz = m["crossover_rad_s"] / (2 * math.pi)
                pc = float(np.interp(m["crossover_rad_s"], omega, phase))
                am.axvline(fc_hz, color=color, ls=":", lw=0.9)
                ap.vlines(fc_hz, -180, pc, color=color, lw=2.2)
                ap.annotate(f"PM {m['phase_margin_deg']:.0f}", (fc_hz, pc), fontsize=7, color=color,
                            xytext=(-30 if when == "before" else 3, 3), textcoords="offset points")
            if math.isfinite(m["phase_crossover_rad_s"]):
                fp_hz = m["phase_crossover_rad_s"] / (2 * math.pi)
                mp = float(np.interp(m["phase_crossover_rad_s"], omega, mag))
                am.vlines(fp_hz, mp, 0, color=color, lw=2.2)
                am.annotate(f"GM {m['gain_margin_db']:.0f}", (fp_hz, mp), fontsize=7, color=color,
                            xytext=(-30 if when == "before" else 3, -10), textcoords="offset points")
                ap.axvline(fp_hz, color=color, ls=":", lw=0.9)
        am.axhline(0, color="k", lw=0.8)
        ap.axhline(-180, color="k", lw=0.8)
        am.set_title(f"{axis} loop", fontsize=9)
        am.set_ylim(-D.BODE_MAG_DB, D.BODE_MAG_DB)
        ap.set_ylim(-360, 0)
        ap.set_yticks(np.arange(-360, 1, 90))
        am.legend(fontsize=7, loc="lower left")
        am.grid(alpha=0.3)
        ap.grid(alpha=0.3)
        ap.set_xlabel("frequency [Hz]")
    ax[0, 0].set_ylabel("|L| [dB]")
    ax[1, 0].set_ylabel("phase of L [deg]")
    title = f"Loop transfer at hover: {name}"
    fig.suptitle(title, fontsize=11)
    caption = (f"Bode plot of each loop opened at the plant input, linearised at hover ({name}) by "
               "the run, current gains (red) and proposal (blue); bars mark the phase margin at "
               "the gain crossover and the gain margin at the -180 deg crossing (as result.json "
               "gives them).")
    return Figure(key=f"bode_{slug(name)}", file=f"bode_{slug(name)}.png", title=title,
                  caption=caption, png=_png(fig), mpl=fig)
