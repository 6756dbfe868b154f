"""One-page reports of a batch group that was not tuned: identified only, or failed."""

from __future__ import annotations

import io
import json
from pathlib import Path

from quadtune.model import InputError

from quadtune.data.atomic import write_text
from quadtune.data.jsonio import write_json
from quadtune.report.defaults import FAILURE_FIG_DPI
from quadtune.report.html import render
from quadtune.report.runfolder import REPORT_DIR
from quadtune.report.values import fmt

__all__ = ["write_identification_report", "write_failure_report"]

_RATE_KEYS = ("b", "tau", "d", "fit_percent", "zero_order_percent")


def write_identification_report(folder, *, title: str = "", reason: str = "") -> dict[str, Path]:
    """Report of a flight log that could only be identified (``rate_fit.json`` + ``.png``).

    Writes ``folder/report/report.html`` (self-contained), ``report.md`` and ``report.json``:
    why no tuning was possible, and the rate-loop model per axis with its held-out fit against
    the zero-order prediction.

    Raises
    ------
    InputError
        The folder has no ``rate_fit.json``.
    """
    folder = Path(folder)
    summary = folder / "rate_fit.json"
    if not summary.is_file():
        raise InputError("missing rate_fit.json: not a rate-loop identification folder",
                         path=folder)
    data = json.loads(summary.read_text(encoding="utf-8"))
    axes = data.get("axes", {})
    axes = axes if isinstance(axes, dict) else {}
    rows = []
    for axis, a in axes.items():
        params = a.get("parameters", {})
        rows.append([str(axis)] + [fmt(params[k]["value"] if k in params else a.get(k))
                                   for k in _RATE_KEYS])
    warns = [f"{axis}: {w}" for axis, a in axes.items() for w in a.get("warnings", [])]
    png = folder / "rate_fit.png"
    why = reason or "no physical FC gains or vehicle to tune from"
    name = title or folder.name
    heading = f"quadtune: rate-loop identification of {name}"
    page = render("identification.html", title=heading, heading=heading, reason=why,
                  columns=["axis", *_RATE_KEYS], rows=rows, warnings=warns,
                  png=png.read_bytes() if png.is_file() else None)
    out = folder / REPORT_DIR
    md = "\n".join([f"# Rate-loop identification of {name}", "", f"Not tuned: {why}.", "",
                    "| " + " | ".join(["axis", *_RATE_KEYS]) + " |",
                    "|" + "---|" * (len(_RATE_KEYS) + 1), *("| " + " | ".join(r) + " |" for r in rows),
                    "", "![rate fit](../rate_fit.png)", ""])
    return {"html": write_text(out / "report.html", page), "md": write_text(out / "report.md", md),
            "json": write_json(out / "report.json", {"kind": "rate_fit", "reason": reason,
                                                     "rate_fit": data})}


def _overview_png(rec) -> bytes | None:
    """Angles, rates and motor commands of a recording, one row each (PNG)."""
    from matplotlib.figure import Figure

    d = rec.data
    groups = [("angles [deg]", ["roll", "pitch", "yaw", "roll_sp", "pitch_sp", "yaw_sp"]),
              ("rates [deg/s]", ["p", "q", "r"]), ("motor commands", [f"cmd_{i}" for i in range(1, 5)])]
    groups = [(label, [c for c in cols if c in d]) for label, cols in groups]
    groups = [g for g in groups if g[1]]
    if not groups:
        return None
    fig = Figure(figsize=(9, 2.4 * len(groups)))
    axes = fig.subplots(len(groups), 1, squeeze=False, sharex=True)[:, 0]
    for ax, (label, cols) in zip(axes, groups):
        for c in cols:
            ax.plot(rec.t, d[c].to_numpy(float), lw=0.8, label=c, ls="--" if c.endswith("_sp") else "-")
        ax.set_ylabel(label)
        ax.legend(fontsize=7, ncol=6, loc="upper right")
    axes[-1].set_xlabel("time [s]")
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=FAILURE_FIG_DPI)
    return buf.getvalue()


def write_failure_report(folder, recordings, reason: str, *, title: str = "") -> dict[str, Path]:
    """Report of a recording that could not be fitted or tuned: why, and what it contains.

    Writes ``folder/report/report.html`` (self-contained), ``report.md`` and ``report.json``:
    the reason, each recording's duration, sample rate and columns, and an overview plot of its
    angles, rates and motor commands when it loads.
    """
    from quadtune.data.recording import load_recording

    folder = Path(folder)
    shown, md, info = [], [], []
    for path in recordings:
        entry = {"recording": Path(path).name}
        try:
            rec = load_recording(path, check_angle_units=False, allow_gaps=True)
        except InputError as exc:
            entry["error"] = str(exc)
            info.append(entry)
            shown.append({"name": Path(path).name, "error": str(exc)})
            continue
        d = rec.data
        entry.update({"duration_s": float(rec.t[-1] - rec.t[0]) if len(d) > 1 else 0.0,
                      "rate_hz": float(1 / rec.dt) if rec.dt > 0 else None,
                      "rows": int(len(d)), "columns": list(map(str, d.columns))})
        info.append(entry)
        shown.append({"name": Path(path).name, "error": None, "rows": entry["rows"],
                      "duration": fmt(entry["duration_s"]), "rate": fmt(entry["rate_hz"]),
                      "columns": ", ".join(entry["columns"]), "png": _overview_png(rec)})
        md.append(f"- {entry['recording']}: {entry['rows']} samples, {fmt(entry['duration_s'])} s "
                  f"at {fmt(entry['rate_hz'])} Hz")
    name = title or folder.name
    heading = f"quadtune: {name} was not tuned"
    page = render("failure.html", title=heading, heading=heading, reason=reason, recordings=shown)
    out = folder / REPORT_DIR
    text = "\n".join([f"# {name} was not tuned", "", reason, "", *md, ""])
    return {"html": write_text(out / "report.html", page), "md": write_text(out / "report.md", text),
            "json": write_json(out / "report.json", {"kind": "failure", "reason": reason,
                                                     "recordings": info})}
