"""Reports of the flight-log room, rendered from what the run stored only.

:func:`write_log_report` renders a log tuning's ``report.json``
(:func:`quadtune.flightlog.stored.read_log_tune`): ``step_response.png`` (measured step with
its spread, the model's prediction for the flown gains, the proposal's), ``noise.png`` (gyro and
D-term PSD), ``report.md`` and a self-contained ``report.html``. :func:`write_pair_report`
renders a before/after pair's ``pair.json`` (:func:`quadtune.flightlog.stored.read_pair`).
"""

from __future__ import annotations

from pathlib import Path

from matplotlib.figure import Figure

from quadtune.data.atomic import atomic_path, write_text
from quadtune.flightlog.stored import read_log_tune, read_pair
from quadtune.report.html import render
from quadtune.report.values import fmt

__all__ = ["write_log_report", "write_pair_report"]

_COLUMNS = ["axis", "model %", "zero-order %", "ARX %", "credible", "tau-d separable",
            "rise meas. [ms]", "rise pred. [ms]", "overshoot meas. [%]", "overshoot pred. [%]",
            "P/I/D flown", "P/I/D proposed", "D filter flown", "D filter proposed",
            "gyro low-pass flown -> proposed", "D noise proposed / flown",
            "replay error P/I/D/F [%] (effective factor)",
            "flies like the log: t50/t90 [ms], peak, log -> model (fit)", "halves: one plant"]


def write_log_report(folder) -> dict[str, Path]:
    """Render ``folder/report.json`` (written by
    :func:`quadtune.flightlog.tune.tune_flight_log`).

    Returns
    -------
    dict
        ``step_png``, ``noise_png``, ``report_md``, ``report_html`` -> written files.

    Raises
    ------
    InputError
        No log tuning's ``report.json`` in ``folder``.
    """
    folder = Path(folder)
    data = read_log_tune(folder)
    axes = data.axes
    fig = Figure(figsize=(9, 2.6 * max(len(axes), 1)))
    panels = fig.subplots(max(len(axes), 1), 1, squeeze=False)[:, 0]
    rows = []
    for panel, (axis, a) in zip(panels, axes.items()):
        meas, pred, prop = a.measured, a.predicted_flown, a.predicted_proposed
        if meas:
            lo = [m - s for m, s in zip(meas.mean, meas.spread)]
            hi = [m + s for m, s in zip(meas.mean, meas.spread)]
            panel.fill_between(meas.t_s, lo, hi, color="0.8", label="measured +-1 sd")
            panel.plot(meas.t_s, meas.mean, "k", lw=1.2,
                       label=f"measured ({meas.windows} windows)")
        if pred:
            panel.plot(pred.t_s, pred.mean, "C0", lw=1.2,
                       label="model flying the log, flown gains (measured as the log)")
        if prop:
            panel.plot(prop.t_s, prop.mean, "C2--", lw=1.2,
                       label="model flying the log, proposal (flown FF kept)")
        panel.set_xlim(0, 0.5)
        panel.set_ylabel(f"{axis} [1]")
        panel.legend(fontsize=7, loc="lower right")
        tuned = a.proposed_native
        rows.append([axis, fmt(a.model_percent), fmt(a.zero_order_percent),
                     fmt(a.arx_percent), "yes" if a.credible else "no",
                     "yes" if a.separable else "no (lag only)",
                     fmt(_ms(meas.rise_time_s if meas else None)),
                     fmt(_ms(pred.rise_time_s if pred else None)),
                     fmt(meas.overshoot_pct if meas else None),
                     fmt(pred.overshoot_pct if pred else None),
                     "/".join(str(a.flown_native.get(k, "-")) for k in "pid"),
                     ("kept as flown" if a.kept_as_flown else
                      "/".join(fmt(tuned.get(k)) for k in "pid") if tuned else "-"),
                     _chain(a.d_filter_flown),
                     "as flown" if a.kept_as_flown else (
                         _chain(a.d_filter_proposed) if tuned else "-"),
                     "as flown" if a.kept_as_flown else _gyro_text(a.gyro_change),
                     fmt(a.d_noise_ratio, 2),
                     " ".join(f"{k.upper()} {fmt(a.replay_error_pct[k], 2)} "
                              f"(x{fmt(a.replay_factor[k], 2)})"
                              for k in "pidf" if k in a.replay_error_pct) or "-",
                     _loop_text(a.loop_fit), _halves_text(a.loop_fit)])
    panels[-1].set_xlabel("time after the step [s]")
    fig.tight_layout()
    out = {"step_png": _save(fig, folder / "step_response.png")}
    nfig = Figure(figsize=(9, 3.2))
    ax = nfig.subplots()
    for axis, a in axes.items():
        if a.gyro_psd:
            ax.semilogy(a.gyro_psd.f_hz, a.gyro_psd.psd, lw=0.8, label=f"gyro {axis}")
        if a.dterm_psd:
            ax.semilogy(a.dterm_psd.f_hz, a.dterm_psd.psd, lw=0.8, ls="--",
                        label=f"D term {axis}")
    ax.set_xlabel("frequency [Hz]")
    ax.set_ylabel("PSD [unit^2/Hz]")
    ax.legend(fontsize=7)
    nfig.tight_layout()
    out["noise_png"] = _save(nfig, folder / "noise.png")
    name = Path(data.source).name
    heading = f"quadtune: rate tuning from {name}"
    md = [f"# Rate tuning from {name}", "", f"**{data.verdict}**", ""]
    md += [f"- {r}" for r in data.reasons]
    md += [f"- {n}" for n in data.notes]
    md += ["", "| " + " | ".join(_COLUMNS) + " |", "|" + "---|" * len(_COLUMNS)]
    md += ["| " + " | ".join(r) + " |" for r in rows]
    md += ["", "![step response](step_response.png)", "", "![noise](noise.png)", ""]
    out["report_md"] = write_text(folder / "report.md", "\n".join(md))
    page = render("log_tune.html", title=heading, heading=heading, verdict=data.verdict,
                  reasons=list(data.reasons) + list(data.notes), columns=_COLUMNS, rows=rows,
                  png=out["step_png"].read_bytes(), noise_png=out["noise_png"].read_bytes())
    out["report_html"] = write_text(folder / "report.html", page)
    return out


def _loop_text(fit) -> str:
    """The loop fit's credential as the report shows it."""
    g = (fit or {}).get("agreement")
    if not g:
        return "-"

    def times(x):
        return f"{fmt(_ms(x['t50_s']))}/{fmt(_ms(x['t90_s']))}, {fmt(x['peak'], 2)}"

    return (f"{times(g['measured'])} -> {times(g['simulated'])} ({fmt(fit['fit_pct'])} %): "
            + ("yes" if g["agrees"] else "no"))


def _halves_text(fit) -> str:
    """Whether the two halves of the flight gave one plant."""
    one = (fit or {}).get("one_plant")
    if not one:
        return "-"
    return (f"b {fmt(100 * one['b_difference'])} %, lag {fmt(100 * one['lag_difference'])} %: "
            + ("yes" if one["holds"] else "no"))


def _chain(stages) -> str:
    """A D filter chain as the report shows it: ``"PT1 199 Hz + PT1 180 Hz"``."""
    return " + ".join(f"{kind.upper()} {fmt(cutoff)} Hz" for kind, cutoff in stages) or "none"


def _gyro_text(change) -> str:
    """The gyro low-pass change as the report shows it: ``"PT1 300 Hz -> PT1 200 Hz"``."""
    if not change:
        return "as flown"
    flown_kind, flown_hz, kind, hz = change[0]
    return f"{_chain([(flown_kind, flown_hz)])} -> {_chain([(kind, hz)])}"


def _ms(v):
    return None if v is None else 1e3 * v


def _save(fig, path: Path) -> Path:
    with atomic_path(path, suffix=".png") as tmp:
        fig.savefig(tmp, dpi=100, format="png")
    return path


_PAIR_CURVES = (  # (where, key, label, colour, style): measured with bands, then predictions
    ("measured", "A", "measured A", "C0", "-"), ("measured", "B", "measured B", "C1", "-"),
    ("predicted", "A_by_A", "predicted A (fit A)", "C0", "--"),
    ("predicted", "B_by_B", "predicted B (fit B)", "C1", "--"),
    ("predicted", "B_by_A", "cross: B by fit A", "C3", ":"),
    ("predicted", "A_by_B", "cross: A by fit B", "C2", ":"))
_PAIR_COLUMNS = ["axis", "P/I/D/F A", "P/I/D/F B", "score by", "A [s^2]", "B [s^2]",
                 "better", "beyond spread"]
_AGREE_COLUMNS = ["axis", "prediction", "RMS error [1]", "RMS spread [1]", "inside +-1 sd",
                  "curve within spread", "score error [s^2]", "score within spread"]


def write_pair_report(folder) -> dict[str, Path]:
    """Render ``folder/pair.json`` (written by
    :func:`quadtune.flightlog.pair.compare_flight_logs`): one figure per axis (measured A and B
    with their spread, predicted A and B by their own fits, the cross-predictions),
    ``pair.md`` and a self-contained ``pair.html``.

    Parameters
    ----------
    folder : path-like
        The folder holding ``pair.json``; the report is written beside it.

    Returns
    -------
    dict
        ``pair_<axis>_png`` per axis, ``pair_md``, ``pair_html`` -> written files.

    Raises
    ------
    InputError
        No ``pair.json`` in ``folder``.
    """
    folder = Path(folder)
    data = read_pair(folder)
    out, rows, agree_rows, figures, verdicts = {}, [], [], [], []
    score = data.score
    for axis, a in data.axes.items():
        fig = Figure(figsize=(9, 3.4))
        panel = fig.subplots()
        for where, key, label, colour, style in _PAIR_CURVES:
            c = getattr(a, where).get(key)
            if not c:
                continue
            if where == "measured":
                lo = [m - s for m, s in zip(c.mean, c.spread)]
                hi = [m + s for m, s in zip(c.mean, c.spread)]
                panel.fill_between(c.t_s, lo, hi, color=colour, alpha=0.18, lw=0)
                label = f"{label} (+-1 sd, {c.windows} windows)"
            panel.plot(c.t_s, c.mean, color=colour, ls=style,
                       lw=1.6 if where == "measured" else 1.2, label=label)
        panel.axhline(1.0, color="0.5", lw=0.6)
        panel.axvline(score.horizon_s, color="0.7", lw=0.6, ls="--")
        panel.set_xlim(0, 0.5)
        means = [v for curves in (a.measured, a.predicted) for c in curves.values() if c
                 for v in c.mean]
        panel.set_ylim(-0.3, min(max(1.6, 1.15 * max(means, default=1.0)), 3.0))
        panel.set_xlabel("time after the step [s]")
        panel.set_ylabel(f"{axis} gyro per setpoint [1]")
        panel.set_title(f"{axis}: {_agree_word(a.agree)}", fontsize=9)
        panel.legend(fontsize=7, loc="lower right")
        fig.tight_layout()
        key = f"pair_{axis}_png"
        out[key] = _save(fig, folder / f"pair_{axis}.png")
        figures.append((axis, out[key].name, out[key].read_bytes()))
        gains = a.gains_native
        for r in a.rankings:
            rows.append([axis, "/".join(str(gains["A"][k]) for k in "pidf"),
                         "/".join(str(gains["B"][k]) for k in "pidf"), r.by,
                         fmt(r.score_a_s2), fmt(r.score_b_s2), r.better or "-",
                         "yes" if r.beyond_spread else "no"])
        for g in a.agreements:
            agree_rows.append([axis, g.prediction, fmt(g.rms_error), fmt(g.rms_spread),
                               fmt(g.inside_share), "yes" if g.within_spread else "no",
                               fmt(g.score_error_s2), "yes" if g.score_within_spread else "no"])
        verdicts.append(f"{axis}: {_agree_word(a.agree)}: {a.reason}")
    names = {k: Path(v).name for k, v in data.sources.items()}
    heading = f"quadtune: before/after, {names['A']} (A) vs {names['B']} (B)"
    method = (f"Score: {score.name}, over the first {fmt(score.horizon_s)} s [s^2], lower "
              f"is better; its standard error from {score.blocks} consecutive blocks of each "
              f"log; beyond the spread: difference > {fmt(score.sigmas)} standard errors. "
              "Predictions run each log's setpoints through the fitted closed loop and the same "
              "estimator; 'B_by_A' is the plant fitted to log A flown with B's gains.")
    overall = _agree_word(data.agree)
    md = [f"# Before/after: {names['A']} (A) vs {names['B']} (B)", "",
          f"**Model ranks as measured: {overall}**", ""]
    md += [f"- {v}" for v in verdicts] + [f"- note: {n}" for n in data.notes]
    md += ["", method, "", "| " + " | ".join(_PAIR_COLUMNS) + " |",
           "|" + "---|" * len(_PAIR_COLUMNS)] + ["| " + " | ".join(r) + " |" for r in rows]
    md += ["", "Predictions against the measured response of the log they predict:", "",
           "| " + " | ".join(_AGREE_COLUMNS) + " |", "|" + "---|" * len(_AGREE_COLUMNS)]
    md += ["| " + " | ".join(r) + " |" for r in agree_rows] + [""]
    md += [f"![{axis}]({name})\n" for axis, name, _ in figures]
    out["pair_md"] = write_text(folder / "pair.md", "\n".join(md))
    page = render("log_pair.html", title=heading, heading=heading, overall=overall,
                  agree=data.agree, verdicts=verdicts, notes=list(data.notes),
                  method=method, columns=_PAIR_COLUMNS, rows=rows,
                  agree_columns=_AGREE_COLUMNS, agree_rows=agree_rows,
                  figures=[(axis, png) for axis, _, png in figures])
    out["pair_html"] = write_text(folder / "pair.html", page)
    return out


def _agree_word(agree) -> str:
    return "undetermined" if agree is None else ("yes" if agree else "no")
