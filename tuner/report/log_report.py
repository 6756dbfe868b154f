"""Report of a flight-log tuning, rendered from its ``report.json`` only.

Writes ``step_response.png`` (measured step with its spread, the model's prediction for the
flown gains, the proposal's), ``noise.png`` (gyro and D-term PSD), ``report.md`` and a
self-contained ``report.html``.
"""

from __future__ import annotations

import json
from pathlib import Path

from quadtune.model import InputError

from quadtune.data.atomic import atomic_path, write_text
from quadtune.report.html import render
from quadtune.report.values import fmt

__all__ = ["write_log_report", "write_pair_report"]

_COLUMNS = ["axis", "model %", "zero-order %", "ARX %", "credible", "tau-d separable",
            "rise meas. [ms]", "rise pred. [ms]", "overshoot meas. [%]", "overshoot pred. [%]",
            "P/I/D flown", "P/I/D proposed"]


def write_log_report(folder) -> dict[str, Path]:
    """Render ``folder/report.json`` (written by :func:`quadtune.app.log_tune.tune_flight_log`).

    Returns
    -------
    dict
        ``step_png``, ``noise_png``, ``report_md``, ``report_html`` -> written files.
    """
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib.figure import Figure

    folder = Path(folder)
    src = folder / "report.json"
    if not src.is_file():
        raise InputError("missing report.json: not a log-tuning folder", path=folder)
    data = json.loads(src.read_text(encoding="utf-8"))
    axes = data.get("axes", {})
    fig = Figure(figsize=(9, 2.6 * max(len(axes), 1)))
    panels = fig.subplots(max(len(axes), 1), 1, squeeze=False)[:, 0]
    rows = []
    for panel, (axis, a) in zip(panels, axes.items()):
        meas, pred = a.get("step_measured"), a.get("step_predicted_flown")
        prop = a.get("step_predicted_proposed")
        if meas:
            lo = [m - s for m, s in zip(meas["mean"], meas["spread"])]
            hi = [m + s for m, s in zip(meas["mean"], meas["spread"])]
            panel.fill_between(meas["t_s"], lo, hi, color="0.8", label="measured +-1 sd")
            panel.plot(meas["t_s"], meas["mean"], "k", lw=1.2,
                       label=f"measured ({meas['windows']} windows)")
        if pred:
            panel.plot(pred["t_s"], pred["mean"], "C0", lw=1.2, label="model, flown gains (band-limited as measured)")
        if prop:
            panel.plot(prop["t_s"], prop["mean"], "C2--", lw=1.2, label="model, proposal (flown FF kept)")
        panel.set_xlim(0, 0.5)
        panel.set_ylabel(f"{axis} [1]")
        panel.legend(fontsize=7, loc="lower right")
        v = a["validation"]
        flown = a.get("flown_native", {})
        tuned = a.get("tune", {}).get("native", {})
        mm = (meas or {}).get("metrics", {})
        pm = (pred or {}).get("metrics", {})
        rows.append([axis, fmt(v["model_percent"]), fmt(v["zero_order_percent"]),
                     fmt(v["arx_percent"]), "yes" if v["credible"] else "no",
                     "yes" if v["interval"]["separable"] else "no (lag only)",
                     fmt(_ms(mm.get("rise_s"))), fmt(_ms(pm.get("rise_s"))),
                     fmt(mm.get("overshoot_percent")), fmt(pm.get("overshoot_percent")),
                     "/".join(str(flown.get(k, "-")) for k in "pid"),
                     "/".join(fmt(tuned.get(k)) for k in "pid") if tuned else "-"])
    panels[-1].set_xlabel("time after the step [s]")
    fig.tight_layout()
    out = {"step_png": _save(fig, folder / "step_response.png")}
    nfig = Figure(figsize=(9, 3.2))
    ax = nfig.subplots()
    for axis, a in axes.items():
        s = a.get("gyro_psd")
        if s:
            ax.semilogy(s["f_hz"], s["psd"], lw=0.8, label=f"gyro {axis}")
        d = a.get("dterm_psd")
        if d:
            ax.semilogy(d["f_hz"], d["psd"], lw=0.8, ls="--", label=f"D term {axis}")
    ax.set_xlabel("frequency [Hz]")
    ax.set_ylabel("PSD [unit^2/Hz]")
    ax.legend(fontsize=7)
    nfig.tight_layout()
    out["noise_png"] = _save(nfig, folder / "noise.png")
    name = Path(str(data.get("source", folder.name))).name
    heading = f"quadtune: rate tuning from {name}"
    md = [f"# Rate tuning from {name}", "", f"**{data['verdict']}**", ""]
    md += [f"- {r}" for r in data.get("reasons", [])]
    md += ["", "| " + " | ".join(_COLUMNS) + " |", "|" + "---|" * len(_COLUMNS)]
    md += ["| " + " | ".join(r) + " |" for r in rows]
    md += ["", "![step response](step_response.png)", "", "![noise](noise.png)", ""]
    out["report_md"] = write_text(folder / "report.md", "\n".join(md))
    page = render("log_tune.html", title=heading, heading=heading, verdict=data["verdict"],
                  reasons=data.get("reasons", []), columns=_COLUMNS, rows=rows,
                  png=out["step_png"].read_bytes(), noise_png=out["noise_png"].read_bytes())
    out["report_html"] = write_text(folder / "report.html", page)
    return out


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
    """Render ``folder/pair.json`` (written by :func:`quadtune.app.log_pair.compare_flight_logs`):
    one figure per axis (measured A and B with their spread, predicted A and B by their own
    fits, the cross-predictions), ``pair.md`` and a self-contained ``pair.html``.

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
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib.figure import Figure

    folder = Path(folder)
    src = folder / "pair.json"
    if not src.is_file():
        raise InputError("missing pair.json: not a before/after pair folder", path=folder)
    data = json.loads(src.read_text(encoding="utf-8"))
    out, rows, agree_rows, figures, verdicts = {}, [], [], [], []
    score = data["score"]
    for axis, a in data["axes"].items():
        fig = Figure(figsize=(9, 3.4))
        panel = fig.subplots()
        for where, key, label, colour, style in _PAIR_CURVES:
            c = a[where].get(key)
            if not c:
                continue
            if where == "measured":
                lo = [m - s for m, s in zip(c["mean"], c["spread"])]
                hi = [m + s for m, s in zip(c["mean"], c["spread"])]
                panel.fill_between(c["t_s"], lo, hi, color=colour, alpha=0.18, lw=0)
                label = f"{label} (+-1 sd, {c['windows']} windows)"
            panel.plot(c["t_s"], c["mean"], color=colour, ls=style,
                       lw=1.6 if where == "measured" else 1.2, label=label)
        panel.axhline(1.0, color="0.5", lw=0.6)
        panel.axvline(score["horizon_s"], color="0.7", lw=0.6, ls="--")
        panel.set_xlim(0, 0.5)
        means = [v for where in ("measured", "predicted") for c in a[where].values() if c
                 for v in c["mean"]]
        panel.set_ylim(-0.3, min(max(1.6, 1.15 * max(means, default=1.0)), 3.0))
        panel.set_xlabel("time after the step [s]")
        panel.set_ylabel(f"{axis} gyro per setpoint [1]")
        panel.set_title(f"{axis}: {_agree_word(a['agree'])}", fontsize=9)
        panel.legend(fontsize=7, loc="lower right")
        fig.tight_layout()
        key = f"pair_{axis}_png"
        out[key] = _save(fig, folder / f"pair_{axis}.png")
        figures.append((axis, out[key].name, out[key].read_bytes()))
        gains = a["gains_native"]
        for r in a["rankings"]:
            rows.append([axis, "/".join(str(gains["A"][k]) for k in "pidf"),
                         "/".join(str(gains["B"][k]) for k in "pidf"), r["by"],
                         fmt(r["score_a_s2"]), fmt(r["score_b_s2"]), r["better"] or "-",
                         "yes" if r["beyond_spread"] else "no"])
        for g in a["agreements"]:
            agree_rows.append([axis, g["prediction"], fmt(g["rms_error"]), fmt(g["rms_spread"]),
                               fmt(g["inside_share"]), "yes" if g["within_spread"] else "no",
                               fmt(g["score_error_s2"]),
                               "yes" if g["score_within_spread"] else "no"])
        verdicts.append(f"{axis}: {_agree_word(a['agree'])}: {a['reason']}")
    logs = data["logs"]
    names = {k: Path(str(v["source"])).name for k, v in logs.items()}
    heading = f"quadtune: before/after, {names['A']} (A) vs {names['B']} (B)"
    method = (f"Score: {score['name']}, over the first {fmt(score['horizon_s'])} s [s^2], lower "
              f"is better; its standard error from {score['blocks']} consecutive blocks of each "
              f"log; beyond the spread: difference > {fmt(score['sigmas'])} standard errors. "
              "Predictions run each log's setpoints through the fitted closed loop and the same "
              "estimator; 'B_by_A' is the plant fitted to log A flown with B's gains.")
    overall = _agree_word(data["agree"])
    md = [f"# Before/after: {names['A']} (A) vs {names['B']} (B)", "",
          f"**Model ranks as measured: {overall}**", ""]
    md += [f"- {v}" for v in verdicts] + [f"- note: {n}" for n in data.get("notes", [])]
    md += ["", method, "", "| " + " | ".join(_PAIR_COLUMNS) + " |",
           "|" + "---|" * len(_PAIR_COLUMNS)] + ["| " + " | ".join(r) + " |" for r in rows]
    md += ["", "Predictions against the measured response of the log they predict:", "",
           "| " + " | ".join(_AGREE_COLUMNS) + " |", "|" + "---|" * len(_AGREE_COLUMNS)]
    md += ["| " + " | ".join(r) + " |" for r in agree_rows] + [""]
    md += [f"![{axis}]({name})\n" for axis, name, _ in figures]
    out["pair_md"] = write_text(folder / "pair.md", "\n".join(md))
    page = render("log_pair.html", title=heading, heading=heading, overall=overall,
                  agree=data["agree"], verdicts=verdicts, notes=data.get("notes", []),
                  method=method, columns=_PAIR_COLUMNS, rows=rows,
                  agree_columns=_AGREE_COLUMNS, agree_rows=agree_rows,
                  figures=[(axis, png) for axis, _, png in figures])
    out["pair_html"] = write_text(folder / "pair.html", page)
    return out


def _agree_word(agree) -> str:
    return "undetermined" if agree is None else ("yes" if agree else "no")
