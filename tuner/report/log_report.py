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

__all__ = ["write_log_report"]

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
            panel.plot(pred["t_s"], pred["mean"], "C0", lw=1.2, label="model, flown gains (same estimator)")
        if prop:
            panel.plot(prop["t_s"], prop["mean"], "C2--", lw=1.2, label="model, proposal (unit step, no FF)")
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
