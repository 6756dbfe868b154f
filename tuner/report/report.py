"""The report of a tuning run folder: a verdict, tables and figures for the lab engineer.

:func:`write_report` reads a run folder written by ``quadtune tune`` (:meth:`quadtune.app.pipeline.
RunResult.save`) and writes ``report/`` inside it:

``report.html``
    One self-contained file: figures as base64 PNG data URIs, inline CSS, no external resource.
``report.md``
    The same text and tables; figures as relative links to the PNG files beside it.
``report.json``
    The verdict and every table as data (numbers unformatted, SI units as in the headings).
``report.pdf``
    A multi-page PDF (matplotlib ``PdfPages``) with the verdict, the key tables and the figures.

The figures follow the paper's Figs 16-20: desired and modelled angle before and after, their
differences (from ``steps.csv``), the motor thrusts with their limits and the Bode plots of the
loops with their margins (both recomputed from the fitted parameters, which needs the vehicle
file: the one named in ``run.json`` when it is there and unchanged, else the run's own
``fit/fitted_vehicle.toml``; without either they are left out with a note), and the fit of the
model to the recordings (``fit/fit.png``).

Only the run folder is read (plus that vehicle file), and only ``report/`` is written; the
folder ``report/`` belongs to the report (stale figures of an earlier report are removed).
"""

from __future__ import annotations

import base64
import hashlib
import html
import io
import json
import math
import re
import textwrap
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from quadtune.model import (AXES, OUTPUT_NAMES, PARAM_NAMES, ClosedLoop, FCConfig, Gains, InputError,
                   ModelOptions, Payload, PhysicalParams, Vehicle, load_vehicle)

from quadtune.data.atomic import atomic_path, write_bytes, write_text

__all__ = ["write_report", "REPORT_DIR"]

REPORT_DIR = "report"
"""Name of the report folder inside a run folder."""

_GAIN_FIELDS = ("angle_p", "rate_p", "rate_i", "rate_d", "d_cutoff_hz", "rate_ff")
_GAIN_UNITS = {"angle_p": "1/s", "rate_p": "N m s/rad", "rate_i": "N m/rad",
               "rate_d": "N m s^2/rad", "d_cutoff_hz": "Hz", "rate_ff": "N m s/rad"}
_PARAM_UNITS = {"mass": "kg", "ixx": "kg m^2", "iyy": "kg m^2", "izz": "kg m^2", "ixy": "kg m^2",
                "ixz": "kg m^2", "iyz": "kg m^2", "inertia_scale": "-", "c_m": "m",
                "tau_motor": "s", "delay": "s", "tema_alpha": "-", "thrust_min": "N",
                "thrust_max": "N", "k_thrust": "N s^2/rad^2", "j_rotor": "kg m^2",
                "drag": "N s/m", "g": "m/s^2"}
_PARAM_UNITS.update({f"gain_{i}": "-" for i in range(1, 5)})
_PARAM_UNITS.update({f"offset_{i}": "N" for i in range(1, 5)})
# result.json per-axis metrics: key, label, unit
_METRICS = (("itae", "ITAE (normalised)", "s^2"), ("ise", "ISE (normalised)", "s"),
            ("overshoot_pct", "overshoot", "%"), ("rise_time_s", "rise time 10-90 %", "s"),
            ("settling_time_s", "settling time (2 %)", "s"),
            ("peak_thrust_n", "highest motor thrust", "N"),
            ("min_thrust_n", "lowest motor thrust", "N"),
            ("max_cmd", "highest motor command", "-"), ("min_cmd", "lowest motor command", "-"),
            ("gain_margin_db", "gain margin", "dB"), ("phase_margin_deg", "phase margin", "deg"),
            ("disk_margin", "disk margin (alpha)", "-"), ("crossover_hz", "gain crossover", "Hz"))
# the paper's Tables 6-7 on the step responses (from steps.csv): key, label, unit
_TRACE_METRICS = (("required_min", "required angle min", "deg"),
                  ("required_max", "required angle max", "deg"),
                  ("modelled_min", "modelled angle min", "deg"),
                  ("modelled_max", "modelled angle max", "deg"),
                  ("mae", "MAE, whole step", "deg"),
                  ("steady_maae", "MAAE, steady part", "deg"),
                  ("steady_mae", "MAE, steady part", "deg"),
                  ("steady_mape", "MAPE, steady part", "%"),
                  ("steady_variance", "variance, steady part", "deg^2"))
# format -> (file, name, half range: see quadtune.firmware.formats.actuator_effectiveness)
_FC_FILES = {"px4": ("px4.params", "PX4", True),
             "betaflight": ("betaflight_cli.txt", "Betaflight", False),
             "ardupilot": ("ardupilot.param", "ArduPilot", True)}
_FIT_CORRELATION_NOTE = 0.9
_ROUNDING_CAVEAT_PCT = 1.0
_RECOMPUTE_TOL_DEG = 0.05


# -- entry point ---------------------------------------------------------------------------

def write_report(run_dir, *, pdf: bool = True) -> dict[str, Path]:
    """Write the report of a tuning run folder into ``run_dir/report/``.

    Parameters
    ----------
    run_dir : str or os.PathLike
        A folder written by ``quadtune tune``: at least ``result.json`` and ``gains.json``;
        ``steps.csv``, ``tuned_for_params.json``, ``run.json``, the FC parameter files and
        ``fit/`` are used when present (a note says what is missing).
    pdf : bool
        Also write ``report.pdf`` (False removes a stale one).

    Returns
    -------
    dict of str -> pathlib.Path
        ``html``, ``md``, ``json``, ``pdf`` (when written) and ``fig_<name>`` for every figure
        PNG written beside ``report.md``.

    Raises
    ------
    model.InputError
        The folder or ``result.json``/``gains.json`` is missing or unreadable, or a required
        field in them is missing.

    Notes
    -----
    Every file is written atomically (temporary file, then rename); nothing outside
    ``run_dir/report/`` is changed.
    """
    run = _load_run(Path(run_dir))
    data = _report_data(run)
    figures = _figures(run, data)
    tables = _tables(run, data)
    out = run.dir / REPORT_DIR
    out.mkdir(exist_ok=True)
    paths: dict[str, Path] = {}
    for fig in figures:
        paths[f"fig_{fig.key}"] = write_bytes(out / fig.file, fig.png)
    data["figures"] = [{"key": f.key, "file": f.file, "title": f.title, "caption": f.caption}
                       for f in figures]
    data["notes"] = list(run.notes)
    as_json = {**data, "tables": {t.key: t.to_dict() for t in tables}}
    paths["json"] = write_text(out / "report.json", json.dumps(_jsonable(as_json), indent=2))
    paths["md"] = write_text(out / "report.md", _markdown(run, data, tables, figures))
    paths["html"] = write_text(out / "report.html", _html(run, data, tables, figures))
    if pdf:
        paths["pdf"] = _pdf(out / "report.pdf", run, data, tables, figures)
    else:
        (out / "report.pdf").unlink(missing_ok=True)
    keep = {p.name for p in paths.values()}
    for stale in out.glob("*.png"):  # figures of an earlier report (e.g. other scenarios)
        if stale.name not in keep:
            stale.unlink(missing_ok=True)
    return paths


# -- reading the run folder ----------------------------------------------------------------

@dataclass
class _Run:
    """What the run folder holds (parsed), and the notes on what is missing."""

    dir: Path
    result: dict
    gains_json: dict
    before: Gains
    after: Gains
    manifest: dict = field(default_factory=dict)
    params: PhysicalParams | None = None
    fit: dict | None = None
    fit_png: bytes | None = None
    reference_png: bytes | None = None
    steps: object | None = None  # pandas.DataFrame
    fc_files: dict = field(default_factory=dict)
    vehicle: Vehicle | None = None
    vehicle_source: str = ""
    vehicle_state: str = "not recorded"
    recomputed: dict = field(default_factory=dict)
    notes: list = field(default_factory=list)

    @property
    def spec(self) -> dict:
        return self.result.get("spec") or {}


def _read_json(path: Path, required: bool, run: _Run | None = None):
    if not path.is_file():
        if required:
            raise InputError(f"missing {path.name}: not a complete 'quadtune tune' run folder",
                             path=path.parent)
        return None
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError) as exc:
        if required:
            raise InputError(f"cannot read: {exc}", path=path) from None
    except json.JSONDecodeError as exc:
        if required:
            raise InputError(f"not valid JSON: {exc}", path=path) from None
    if run is not None:
        run.notes.append(f"{path.relative_to(run.dir)} could not be read and is ignored")
    return None


def _sha256(path: Path) -> str | None:
    try:
        return hashlib.sha256(path.read_bytes()).hexdigest()
    except OSError:
        return None


def _load_run(run_dir: Path) -> _Run:
    if not run_dir.is_dir():
        raise InputError("expected a run folder written by 'quadtune tune', found no such folder",
                         path=run_dir)
    result = _read_json(run_dir / "result.json", True)
    gains = _read_json(run_dir / "gains.json", True)
    if not isinstance(result, dict) or not isinstance(result.get("scenarios"), list):
        raise InputError("expected a 'scenarios' list", path=run_dir / "result.json", field="scenarios")
    for key in ("before", "after"):
        if not isinstance(gains, dict) or key not in gains:
            raise InputError(f"expected the '{key}' gains", path=run_dir / "gains.json", field=key)
    run = _Run(run_dir, result, gains,
               Gains.from_dict(gains["before"], path=run_dir / "gains.json", prefix="before"),
               Gains.from_dict(gains["after"], path=run_dir / "gains.json", prefix="after"))
    run.manifest = _read_json(run_dir / "run.json", False, run) or {}
    if not (run_dir / "run.json").is_file():
        run.notes.append("run.json is missing: versions and input hashes are not known")
    p = _read_json(run_dir / "tuned_for_params.json", False, run)
    if p is not None:
        try:
            run.params = PhysicalParams.from_vector([p[k] for k in PARAM_NAMES])
        except (KeyError, InputError, TypeError, ValueError) as exc:
            run.notes.append(f"tuned_for_params.json is not a parameter set ({exc}); ignored")
    else:
        run.notes.append("tuned_for_params.json is missing: thrusts and Bode plots are not recomputed")
    run.fit = _read_json(run_dir / "fit" / "fit.json", False, run)
    if run.fit is None:
        run.notes.append("fit/fit.json is missing: the run tuned the vehicle file without a fit")
    if (run_dir / "fit" / "fit.png").is_file():
        run.fit_png = (run_dir / "fit" / "fit.png").read_bytes()
    if (run_dir / "reference.png").is_file():
        run.reference_png = (run_dir / "reference.png").read_bytes()
    if (run_dir / "steps.csv").is_file():
        import pandas as pd

        try:
            steps = pd.read_csv(run_dir / "steps.csv")
            missing = {"scenario", "axis", "t", "desired", "before", "after"} - set(steps.columns)
            if missing:
                run.notes.append(f"steps.csv lacks the columns {sorted(missing)}; ignored")
            else:
                run.steps = steps
        except (OSError, ValueError) as exc:
            run.notes.append(f"steps.csv could not be read ({exc}); ignored")
    else:
        run.notes.append("steps.csv is missing: no step-response figures")
    _load_fc_files(run)
    _load_vehicle(run)
    return run


def _load_fc_files(run: _Run) -> None:
    from quadtune.firmware.formats import read_ardupilot_params, read_betaflight_cli, read_px4_params

    readers = {"px4": read_px4_params, "betaflight": read_betaflight_cli,
               "ardupilot": read_ardupilot_params}
    for fmt, (name, label, _) in _FC_FILES.items():
        path = run.dir / name
        if not path.is_file():
            run.notes.append(f"{name} is missing: no {label} values")
            continue
        try:
            values = readers[fmt](path)
        except (OSError, InputError, ValueError) as exc:
            run.notes.append(f"{name} could not be read ({exc}); no {label} values")
            continue
        text = path.read_text(encoding="utf-8", errors="replace")
        m = re.search(r"actuator effectiveness[^:]*:\s*roll\s+([-\d.eE+]+),\s*pitch\s+([-\d.eE+]+),"
                      r"\s*yaw\s+([-\d.eE+]+)", text)
        tau = dict(zip(AXES, map(float, m.groups()))) if m else None
        run.fc_files[fmt] = {"file": name, "values": values, "tau": tau, "sha256": _sha256(path)}


def _load_vehicle(run: _Run) -> None:
    """The vehicle file named in run.json if unchanged, else the run's fitted_vehicle.toml."""
    named = run.manifest.get("vehicle_file")
    recorded_sha = run.manifest.get("vehicle_sha256")
    fitted = run.dir / "fit" / "fitted_vehicle.toml"
    candidates = []
    if named:
        path = Path(named)
        if not path.is_absolute() and not path.is_file():
            path = run.dir / named
        if path.is_file():
            sha = _sha256(path)
            if recorded_sha and sha != recorded_sha:
                run.vehicle_state = "changed since the run (sha256 differs)"
                run.notes.append(f"the vehicle file {named} changed since the run")
                candidates.append((fitted, "fit/fitted_vehicle.toml (the named file changed)"))
                candidates.append((path, f"{named} (changed since the run)"))
            else:
                run.vehicle_state = "unchanged (sha256 matches)" if recorded_sha else "present"
                candidates.append((path, str(named)))
        else:
            run.vehicle_state = "missing"
            candidates.append((fitted, "fit/fitted_vehicle.toml (the named vehicle file is missing)"))
    else:
        candidates.append((fitted, "fit/fitted_vehicle.toml (run.json names no vehicle file)"))
    for path, label in candidates:
        if path.is_file():
            try:
                run.vehicle = load_vehicle(path)
                run.vehicle_source = label
                if "fitted_vehicle" in str(path):
                    run.notes.append(f"recomputed figures use {label}")
                return
            except InputError as exc:
                run.notes.append(f"vehicle file not usable: {exc}")
    run.notes.append("no vehicle file: the motor thrusts and Bode plots are left out "
                     f"(named: {named or 'none'}; fit/fitted_vehicle.toml missing)")


# -- numbers -------------------------------------------------------------------------------

def _num(v) -> float:
    """A float from a JSON value ("inf" strings, None -> nan)."""
    if v is None:
        return float("nan")
    if isinstance(v, str):
        try:
            return float(v.replace("Infinity", "inf"))
        except ValueError:
            return float("nan")
    try:
        return float(v)
    except (TypeError, ValueError):
        return float("nan")


def _fmt(v, digits: int = 4) -> str:
    """Display form: 4 significant digits, integers as they are, None/nan as a dash."""
    if v is None:
        return "-"
    if isinstance(v, (bool, np.bool_)):
        return "yes" if v else "no"
    if isinstance(v, (int, np.integer)):
        return str(int(v))
    if isinstance(v, str):
        return v
    x = float(v)
    if math.isnan(x):
        return "-"
    if math.isinf(x):
        return "inf" if x > 0 else "-inf"
    if abs(x) < 1e-12:  # round-off of a zero
        return "0"
    return f"{x:.{digits}g}"


def _jsonable(o):
    if isinstance(o, dict):
        return {str(k): _jsonable(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [_jsonable(v) for v in o]
    if isinstance(o, (bool, np.bool_)):
        return bool(o)
    if isinstance(o, (int, np.integer)):
        return int(o)
    if isinstance(o, (float, np.floating)):
        x = float(o)
        return x if math.isfinite(x) else (None if math.isnan(x) else ("inf" if x > 0 else "-inf"))
    if isinstance(o, Path):
        return str(o)
    return o


# -- the report's data ---------------------------------------------------------------------

def _report_data(run: _Run) -> dict:
    data = {"run_dir": str(run.dir), "status": run.result.get("status", "")}
    run.recomputed = _recompute(run)
    data["recomputed"] = _recompute_summary(run.recomputed)
    data["checks"] = _checks(run)
    data["fc_units"] = _fc_rounding(run)
    data["verdict"] = _verdict(run, data)
    return data


def _scenario_objects(run: _Run) -> dict:
    """name -> quadtune.tuning.tune.Scenario, rebuilt from result.json's spec (or from the names)."""
    from quadtune.tuning.tune import Scenario, TuneSpec

    spec = run.spec
    names = [s.get("name") for s in run.result["scenarios"]]
    try:
        kwargs = {k: (tuple(v) if isinstance(v, list) else v) for k, v in spec.items()
                  if k in TuneSpec.__dataclass_fields__ and k != "scenarios"}
        sc = []
        for s in spec.get("scenarios") or []:
            pl = s.get("payload")
            payload = (Payload(float(pl["mass"]), tuple(pl.get("offset", (0, 0, 0))),
                               tuple(pl.get("size", (0, 0, 0)))) if pl else None)
            sc.append(Scenario(s["name"], payload, float(s.get("inertia_scale", 1.0)),
                               float(s.get("thrust_scale", 1.0))))
        found = {s.name: s for s in TuneSpec(scenarios=tuple(sc), **kwargs).all_scenarios()}
    except (InputError, TypeError, KeyError, ValueError):
        found = {}
    offset = tuple(spec.get("payload_offset_m") or (0.0, 0.0, 0.0))
    out = {}
    for name in names:
        if name in found:
            out[name] = found[name]
        elif name == "nominal":
            out[name] = Scenario("nominal")
        else:
            m = re.fullmatch(r"payload \+?([\d.eE+-]+) g", str(name))
            if m:
                out[name] = Scenario(name, Payload(float(m.group(1)) / 1000, offset))
    return out


def _recompute(run: _Run) -> dict:
    """Simulate each scenario's steps (thrusts) and linearise its loops (Bode), before and after."""
    rec = {"available": False, "vehicle": run.vehicle_source or None, "scenarios": {}}
    if run.vehicle is None or run.params is None:
        return rec
    import control

    from quadtune.tuning.margins import loop_transfer
    from quadtune.tuning.tune import scenario_params

    scen = _scenario_objects(run)
    rate = _num(run.gains_json.get("loop_rate_hz", run.manifest.get("loop_rate_hz")))
    settings = dict(run.vehicle.fc)
    if math.isfinite(rate):
        settings["loop_rate_hz"] = rate
    fc = FCConfig.from_vehicle(run.vehicle, settings)
    plants = {}
    for sc in run.result["scenarios"]:
        name = sc.get("name")
        if name not in scen:
            run.notes.append(f"scenario '{name}': its plant cannot be rebuilt from result.json; "
                             "no thrusts or Bode plot")
            continue
        plants[name] = scenario_params(run.vehicle, run.params, scen[name])
    if not plants:
        return rec
    nd = max(int(math.ceil(max(p.delay for p in plants.values()) * fc.loop_rate_hz - 1e-9)), 0)
    opts = ModelOptions(loop_rate_hz=fc.loop_rate_hz, translation=False, delay_steps=nd)
    loop = ClosedLoop(opts)
    step_deg = run.spec.get("step_deg") or {"roll": 10.0, "pitch": 10.0, "yaw": 5.0}
    n = int(round(_num(run.spec.get("duration_s", 1.5)) * fc.loop_rate_hz))
    rows_t = [OUTPUT_NAMES.index(f"thrust_{k}") for k in range(1, 5)]
    omega = np.logspace(-1, math.log10(0.999 * math.pi / fc.dt), 3000)
    worst = 0.0
    for name, p in plants.items():
        out = {"thrust": {}, "angle": {}, "bode": {}, "params": p,
               "thrust_limits_n": (p.thrust_min, p.thrust_max)}
        for when, gains in (("before", run.before), ("after", run.after)):
            for i, axis in enumerate(AXES):
                sp = np.zeros((n, 4))
                sp[:, i] = math.radians(_num(step_deg.get(axis, 10.0)))
                sp[:, 3] = p.mass * p.g
                y = loop.simulate(p, gains, fc, sp)["y"]
                out["thrust"][(when, axis)] = y[:, rows_t]
                out["angle"][(when, axis)] = np.degrees(y[:, OUTPUT_NAMES.index(axis)])
                lt = loop_transfer(p, gains, fc, axis, opts)
                resp = np.asarray(control.frequency_response(lt, omega).complex).ravel()
                out["bode"][(when, axis)] = (omega, resp, _margins_of(omega, resp))
        if run.steps is not None:  # the recomputation must reproduce steps.csv
            for (when, axis), ang in out["angle"].items():
                s = run.steps[(run.steps.scenario == name) & (run.steps.axis == axis)]
                if len(s) == ang.size:
                    worst = max(worst, float(np.max(np.abs(s[when].to_numpy() - ang))))
        rec["scenarios"][name] = out
    rec.update(available=True, t=np.arange(n) * fc.dt, fc=fc, delay_steps=nd,
               headroom=_num(run.spec.get("headroom", 0.0)),
               max_angle_diff_deg=worst if run.steps is not None else None)
    if run.steps is not None and worst > _RECOMPUTE_TOL_DEG:
        run.notes.append(f"the recomputed step responses differ from steps.csv by up to {worst:.3g} deg "
                         "(the recording's FC settings may differ from the vehicle file's): "
                         "read the thrust and Bode figures with care")
    return rec


def _recompute_summary(rec: dict) -> dict:
    """The recomputation as data: thrust extremes [N] and the margins read off the Bode plots."""
    out = {k: rec.get(k) for k in ("available", "vehicle", "delay_steps", "max_angle_diff_deg")}
    out["scenarios"] = {}
    for name, sc in (rec.get("scenarios") or {}).items():
        d = {"thrust_limits_n": list(sc["thrust_limits_n"]), "before": {}, "after": {}}
        for (when, axis), th in sc["thrust"].items():
            _, _, m = sc["bode"][(when, axis)]
            d[when][axis] = {"peak_thrust_n": float(th.max()), "min_thrust_n": float(th.min()),
                             "phase_margin_deg": m["phase_margin_deg"],
                             "gain_margin_db": m["gain_margin_db"],
                             "crossover_hz": m["crossover_rad_s"] / (2 * math.pi),
                             "phase_crossover_hz": m["phase_crossover_rad_s"] / (2 * math.pi)}
        out["scenarios"][name] = d
    return out


def _margins_of(omega, lv) -> dict:
    """Phase and gain margin of a frequency response, as :func:`quadtune.tuning.margins.loop_margins`
    reads them (main, highest-frequency gain crossover; smallest gain increase at a -180 deg
    crossing with ``|L| < 1``), with their frequencies [rad/s]."""
    mag = np.abs(lv)
    above = mag >= 1
    cross = np.nonzero(above[:-1] != above[1:])[0]
    pm, wgc = float("inf"), float("nan")
    if cross.size:
        k = cross[-1]
        w = np.log(mag[k]) / (np.log(mag[k]) - np.log(mag[k + 1]))
        lc = lv[k] + w * (lv[k + 1] - lv[k])
        pm = 180.0 - abs(math.degrees(math.atan2(lc.imag, lc.real)))
        wgc = float(omega[k] + w * (omega[k + 1] - omega[k]))
    flips = np.nonzero((np.sign(lv.imag[:-1]) != np.sign(lv.imag[1:])) & (lv.real[:-1] < 0))[0]
    gm, wpc = float("inf"), float("nan")
    for k in flips:
        w = lv.imag[k] / (lv.imag[k] - lv.imag[k + 1])
        m = abs(lv[k] + w * (lv[k + 1] - lv[k]))
        if m < 1 and -20 * math.log10(m) < gm:
            gm, wpc = -20 * math.log10(m), float(omega[k] + w * (omega[k + 1] - omega[k]))
    return {"phase_margin_deg": pm, "gain_margin_db": gm, "crossover_rad_s": wgc,
            "phase_crossover_rad_s": wpc}


def _min(values) -> float:
    """Smallest non-nan value (nan when there is none)."""
    a = np.asarray(values, float)
    a = a[~np.isnan(a)]
    return float(a.min()) if a.size else float("nan")


def _axis_metric(sc: dict, when: str, axis: str, key: str) -> float:
    return _num(((sc.get(when) or {}).get("axes") or {}).get(axis, {}).get(key))


def _checks(run: _Run) -> list:
    """Each constraint per scenario: requirement, worst value and whether it holds."""
    spec = run.spec
    h = _num(spec.get("headroom", 0.05))
    over = 100 * _num(spec.get("overshoot_max", 0.05))
    pm_req, gm_req = _num(spec.get("phase_margin_deg", 45.0)), _num(spec.get("gain_margin_db", 6.0))
    settle = spec.get("settling_time_s")
    rows = []
    for sc in run.result["scenarios"]:
        checks_b = (sc.get("before") or {}).get("checks") or {}
        checks_a = (sc.get("after") or {}).get("checks") or {}
        for key in list(dict.fromkeys(list(checks_a) + list(checks_b))):
            row = {"scenario": sc.get("name"), "constraint": key}

            def worst(when, key=key):
                vals = lambda m: [_axis_metric(sc, when, a, m) for a in AXES]  # noqa: E731
                if key == "no_motor_saturation":
                    lo, hi = np.nanmin(vals("min_cmd")), np.nanmax(vals("max_cmd"))
                    return f"{_fmt(lo, 3)} .. {_fmt(hi, 3)}"
                if key == "overshoot":
                    return float(np.nanmax(vals("overshoot_pct")))
                if key == "phase_margin":
                    return float(np.nanmin(vals("phase_margin_deg")))
                if key == "gain_margin":
                    return float(np.nanmin(vals("gain_margin_db")))
                if key == "settling_time":
                    return float(np.nanmax(vals("settling_time_s")))
                return None

            row["requirement"] = {
                "no_motor_saturation": f"motor commands within [{_fmt(h)}, {_fmt(1 - h)}]",
                "overshoot": f"overshoot <= {_fmt(over)} % on every axis",
                "phase_margin": f"phase margin >= {_fmt(pm_req)} deg on every loop",
                "gain_margin": f"gain margin >= {_fmt(gm_req)} dB on every loop",
                "stable": "every loop stable at hover (linearised)",
                "settling_time": f"within 2 % after {_fmt(settle)} s",
            }.get(key, key)
            row["unit"] = {"overshoot": "%", "phase_margin": "deg", "gain_margin": "dB",
                           "settling_time": "s", "no_motor_saturation": "-"}.get(key, "")
            with np.errstate(all="ignore"):
                row["before_value"], row["after_value"] = worst("before"), worst("after")
            row["before_ok"] = checks_b.get(key)
            row["after_ok"] = checks_a.get(key)
            rows.append(row)
    return rows


def _fc_rounding(run: _Run) -> dict:
    """Per FC format: before (computed), after as in the file, exact proposal, rounding [%]."""
    from quadtune.firmware.formats import FORMATS, actuator_effectiveness

    out = {}
    for fmt, info in run.fc_files.items():
        tau = info["tau"]  # as the file's header gives it (5 digits) ...
        if run.vehicle is not None:  # ... or exact, from the vehicle, when that agrees
            exact_tau = actuator_effectiveness(run.vehicle, half_range=_FC_FILES[fmt][2])
            if tau is None or all(abs(exact_tau[a] / tau[a] - 1) < 1e-4 for a in AXES):
                tau = exact_tau
        to_fmt = FORMATS[fmt][2]
        before = to_fmt(run.before, tau) if tau else {}
        exact = _exact_fc(fmt, run.after, tau) if tau else {}
        rows, worst, mismatch = [], (0.0, None), []
        for name, value in info["values"].items():
            b, e = before.get(name), exact.get(name)
            err = (100 * abs(value - e) / abs(e)) if e not in (None, 0) else None
            if fmt == "betaflight" and name in before:
                value = int(round(value))
            if err is not None and err > worst[0]:
                worst = (err, name)
            if e is not None and abs(value - e) > _rounding_bound(fmt, e):
                mismatch.append(name)
            rows.append({"parameter": name, "before": b, "after": value, "exact": e,
                         "rounding_pct": err})
        out[fmt] = {"file": info["file"], "sha256": info["sha256"], "tau_unit_nm": tau,
                    "rows": rows, "largest_rounding_pct": worst[0], "largest_rounding_at": worst[1],
                    "matches_proposal": not mismatch, "mismatched": mismatch}
    return out


def _rounding_bound(fmt: str, exact: float) -> float:
    """Largest difference the format's rounding explains: half an integer step for Betaflight,
    6 significant digits for PX4 and ArduPilot, and 0.01 % for a 5-digit actuator effectiveness."""
    rel = 1e-4 * abs(exact) + 1e-9
    return rel + (0.5 if fmt == "betaflight" else 0.0)


def _exact_fc(fmt: str, gains: Gains, tau: dict) -> dict:
    """The proposal in FC units before the format's rounding (Betaflight: not to integers)."""
    from quadtune.firmware.formats import BF_SCALE, FORMATS

    if fmt != "betaflight":
        return FORMATS[fmt][2](gains, tau)
    out = {}
    for axis in AXES:
        g = getattr(gains, axis)
        per_deg = 1000.0 / (tau[axis] * 180.0 / math.pi)
        out[f"p_{axis}"] = g.rate_p * per_deg / BF_SCALE["p"]
        out[f"i_{axis}"] = g.rate_i * per_deg / BF_SCALE["i"]
        out[f"d_{axis}"] = g.rate_d * per_deg / BF_SCALE["d"]
    out["p_level"] = 10 * 0.5 * (gains.roll.angle_p + gains.pitch.angle_p)
    out["dterm_lpf1_static_hz"] = gains.roll.d_cutoff_hz
    return out


def _verdict(run: _Run, data: dict) -> dict:
    """Flash or do not flash, with the reasons, in words."""
    res = run.result
    spec = run.spec
    obj = res.get("objective") or {}
    ratio = _num(obj.get("ratio"))
    improved, safe = bool(res.get("improved")), bool(res.get("safe"))
    checks = data["checks"]
    failing = [(c["scenario"], c["constraint"]) for c in checks if c["after_ok"] is False]
    failing_before = sorted({c["constraint"] for c in checks if c["before_ok"] is False})
    scen = res["scenarios"]
    pm = [_axis_metric(s, "after", a, "phase_margin_deg") for s in scen for a in AXES]
    gm = [_axis_metric(s, "after", a, "gain_margin_db") for s in scen for a in AXES]
    dm = [_axis_metric(s, "after", a, "disk_margin") for s in scen for a in AXES]
    pm_min, gm_min, dm_min = _min(pm), _min(gm), _min(dm)
    pm_req, gm_req = _num(spec.get("phase_margin_deg", 45.0)), _num(spec.get("gain_margin_db", 6.0))
    same = np.allclose(run.before.to_vector(), run.after.to_vector(), rtol=1e-9, atol=0)
    measure = str(obj.get("measure", "itae")).upper()
    if obj.get("reference", "steps") != "steps":
        measure += f" of the {obj['reference']} reference"
    if _num(spec.get("disturbance_weight", 0.0)) > 0:
        measure += " and of torque-step rejection"
    agg = "worst-case" if obj.get("aggregate", "worst") == "worst" else "mean"
    n_checks = sum(1 for c in checks if c["after_ok"] is not None)
    reasons, caveats = [], []
    margins_ok = pm_min >= pm_req and gm_min >= gm_req
    fc_bad = [info for info in data["fc_units"].values() if not info["matches_proposal"]]
    flash = (improved and safe and not failing and not same and margins_ok and not fc_bad
             and math.isfinite(ratio) and ratio < 1)
    if flash:
        headline = (f"The proposed gains lower the {agg} {measure} by {100 * (1 - ratio):.0f} % "
                    f"(ratio {ratio:.3f}) and every constraint holds in every scenario "
                    f"({len(scen)} scenarios, {n_checks} checks); smallest margins "
                    f"{pm_min:.1f} deg phase (>= {_fmt(pm_req)} required), "
                    f"{_fmt(gm_min, 3)} dB gain (>= {_fmt(gm_req)}), disk margin {_fmt(dm_min, 3)}.")
    elif same:
        headline = ("No safe improvement was found: the proposal is the current gains, so there is "
                    "nothing to flash.")
    elif fc_bad and improved and safe and not failing:
        headline = ("The proposal passes its checks, but the FC parameter files do not hold it: "
                    "do not flash them; write them again from gains.json.")
    else:
        headline = "The proposal is not both better and safe: keep the current gains."
    if not improved:
        reasons.append("the tuner reports no improvement (improved = false)")
    if not safe:
        reasons.append("the tuner reports the proposal unsafe (safe = false)")
    for name, check in failing:
        reasons.append(f"{check.replace('_', ' ')} FAILS in scenario '{name}'")
    if math.isnan(pm_min) or math.isnan(gm_min):
        reasons.append("the margins of the proposal are not in result.json")
    if pm_min < pm_req:
        reasons.append(f"smallest phase margin {pm_min:.1f} deg < {_fmt(pm_req)} deg required")
    if gm_min < gm_req:
        reasons.append(f"smallest gain margin {_fmt(gm_min, 3)} dB < {_fmt(gm_req)} dB required")
    if not math.isfinite(ratio):
        reasons.append("the objective ratio is not in result.json")
    elif ratio >= 1:
        reasons.append(f"the {agg} objective does not decrease (ratio {ratio:.3f})")
    if failing_before:
        caveats.append("the current gains violate "
                       + ", ".join(c.replace("_", " ") for c in failing_before)
                       + " in at least one scenario" + (": the proposal fixes this" if flash else ""))
    for w in (run.fit or {}).get("warnings") or []:
        caveats.append(f"fit warning: {w}")
    if run.fit is not None and not (run.fit.get("solver") or {}).get("converged", True):
        caveats.append("the model fit did not converge")
    for fmt, info in data["fc_units"].items():
        if not info["matches_proposal"]:
            reasons.append(f"{info['file']} does not hold the proposal of gains.json "
                           f"({', '.join(info['mismatched'][:4])} differ beyond the format's "
                           "rounding)")
        elif info["largest_rounding_pct"] > _ROUNDING_CAVEAT_PCT:
            caveats.append(f"{_FC_FILES[fmt][1]} stores {info['largest_rounding_at']} "
                           f"{info['largest_rounding_pct']:.1f} % away from the proposal (the format's "
                           "rounding; the checks used the exact gains)")
    rd = data["recomputed"].get("max_angle_diff_deg")
    if rd is not None and rd > _RECOMPUTE_TOL_DEG:
        caveats.append(f"the recomputed responses differ from steps.csv by {rd:.3g} deg")
    if run.vehicle_state.startswith("changed"):
        caveats.append("the vehicle file changed since the run")
    caveats.append("evidence: simulation of the fitted model and margins linearised at hover; "
                   "confirm on the stand before free flight")
    return {"decision": "flash" if flash else "do not flash", "flash": flash, "headline": headline,
            "reasons": reasons, "caveats": caveats, "status": res.get("status", ""),
            "improved": improved, "safe": safe, "proposal_is_current": bool(same),
            "objective_measure": obj.get("measure"), "objective_aggregate": obj.get("aggregate"),
            "objective_before": _num(obj.get("before")), "objective_after": _num(obj.get("after")),
            "objective_ratio": ratio, "all_constraints_hold": not failing,
            "failing_constraints": [{"scenario": s, "constraint": c} for s, c in failing],
            "min_phase_margin_deg": pm_min, "min_gain_margin_db": gm_min,
            "min_disk_margin": dm_min, "required_phase_margin_deg": pm_req,
            "required_gain_margin_db": gm_req}


# -- tables --------------------------------------------------------------------------------

_MARKS = {"mark": ("OK", "FAILS"), "safe": ("safe", "UNSAFE")}


class _Table:
    """Rows of raw values with a column kind each: 'text', 'num' (right-aligned), 'mark'
    (True/False shown as OK/FAILS) or 'safe' (shown as safe/UNSAFE)."""

    def __init__(self, key, title, columns, kinds, rows, note="", section=""):
        self.key, self.title, self.columns, self.kinds = key, title, list(columns), list(kinds)
        self.rows, self.note, self.section = rows, note, section

    def cell(self, j, v) -> str:
        if self.kinds[j] in _MARKS:
            return "-" if v is None else _MARKS[self.kinds[j]][0 if v else 1]
        return _fmt(v)

    def text_rows(self) -> list:
        return [[self.cell(j, v) for j, v in enumerate(r)] for r in self.rows]

    def to_dict(self) -> dict:
        return {"title": self.title, "columns": self.columns, "rows": self.rows, "note": self.note}


def _tables(run: _Run, data: dict) -> list:
    """Every table of the report, in order (each knows its section)."""
    res = run.result
    tables = []
    tuned = set((res.get("solver") or {}).get("variables") or [])
    rows = []
    for axis in AXES:
        for f in _GAIN_FIELDS:
            b, a = getattr(getattr(run.before, axis), f), getattr(getattr(run.after, axis), f)
            change = 100 * (a / b - 1) if b else (None if a == b else "new")
            is_tuned = f"{axis}.{f}" in tuned or (f"roll+pitch.{f}" in tuned and axis != "yaw")
            rows.append([axis, f, _GAIN_UNITS[f], b, a, change, "yes" if is_tuned else "-"])
    tables.append(_Table("gains", "Gains in physical units", ["axis", "gain", "unit", "before", "after",
                                                              "change [%]", "tuned"],
                         ["text", "text", "text", "num", "num", "num", "text"], rows,
                         "angle P on the angle error, rate PID on the rate error (D on the "
                         "filtered measured rate), torque in N m.", "gains"))
    for fmt, info in data["fc_units"].items():
        label = _FC_FILES[fmt][1]
        rows = [[r["parameter"], r["before"], r["after"], r["exact"], r["rounding_pct"]]
                for r in info["rows"]]
        tau = info["tau_unit_nm"]
        note = (f"from {info['file']} (sha256 {(info['sha256'] or '?')[:12]}...); before: the "
                "current gains converted the same way")
        if tau:
            note += ("; actuator effectiveness [N m per unit command] "
                     + ", ".join(f"{a} {_fmt(tau[a])}" for a in AXES))
        tables.append(_Table(f"fc_{fmt}", f"{label} parameters ({info['file']})",
                             ["parameter", "before", "after (file)", "after (exact)", "rounding [%]"],
                             ["text", "num", "num", "num", "num"], rows, note, "gains"))
    # metrics per scenario
    traces = _trace_metrics(run)
    for sc in res["scenarios"]:
        name = sc.get("name")
        rows = []
        cols = ["metric", "unit"] + [f"{a} {w}" for a in AXES for w in ("before", "after")]
        for key, label, unit in _TRACE_METRICS:
            if name in traces:
                rows.append([label, unit] + [traces[name].get((w, a), {}).get(key)
                                             for a in AXES for w in ("before", "after")])
        for key, label, unit in _METRICS:
            rows.append([label, unit] + [_axis_metric(sc, w, a, key) for a in AXES
                                         for w in ("before", "after")])
        obj_b = _num((sc.get("before") or {}).get("objective"))
        obj_a = _num((sc.get("after") or {}).get("objective"))
        tables.append(_Table(f"metrics_{_slug(name)}", f"Step responses and margins: {name}", cols,
                             ["text", "text"] + ["num"] * 6, rows,
                             f"steps of {_steps_text(run)}; scenario objective {_fmt(obj_b)} before, "
                             f"{_fmt(obj_a)} after; steady part: the last third of the window.",
                             "responses"))
    rows = [[c["scenario"], c["constraint"], c["requirement"], c["before_value"], c["before_ok"],
             c["after_value"], c["after_ok"]] for c in data["checks"]]
    tables.append(_Table("constraints", "Constraints per scenario", ["scenario", "constraint",
                                                                     "requirement", "before",
                                                                     "before holds", "after",
                                                                     "after holds"],
                         ["text", "text", "text", "num", "mark", "num", "mark"], rows,
                         "values: the worst axis of the scenario (lowest/highest motor command, "
                         "largest overshoot, smallest margins).", "constraints"))
    tables += _baseline_tables(run)
    tables += _fit_tables(run)
    tables += _provenance_tables(run, data)
    return tables


def _steps_text(run: _Run) -> str:
    sd = run.spec.get("step_deg") or {}
    dur = run.spec.get("duration_s")
    return (", ".join(f"{a} {_fmt(_num(sd.get(a)))} deg" for a in AXES if a in sd)
            + (f" over {_fmt(_num(dur))} s" if dur is not None else ""))


def _slug(name) -> str:
    return re.sub(r"[^a-z0-9]+", "_", str(name).lower()).strip("_") or "scenario"


def _trace_metrics(run: _Run) -> dict:
    """Tables 6-7 of the paper on steps.csv: name -> {(when, axis): metrics} [deg, %]."""
    from quadtune.stand.replay import segment_metrics

    out = {}
    if run.steps is None:
        return out
    for (name, axis), s in run.steps.groupby(["scenario", "axis"], sort=False):
        t, r = s["t"].to_numpy(float), s["desired"].to_numpy(float)
        t_split = t[0] + 2 / 3 * (t[-1] - t[0])
        whole = {"label": "all", "kind": "steady", "t0": float(t[0]), "t1": float(t[-1])}
        steady = {"label": "1", "kind": "steady", "t0": float(t_split), "t1": float(t[-1])}
        for when in ("before", "after"):
            y = s[when].to_numpy(float)
            m_all, m_steady = segment_metrics(t, r, y, [whole, steady])
            out.setdefault(name, {})[(when, axis)] = {
                "required_min": float(r.min()), "required_max": float(r.max()),
                "modelled_min": float(y.min()), "modelled_max": float(y.max()),
                "mae": m_all["mae"], "steady_maae": m_steady["maae"],
                "steady_mae": m_steady["mae"], "steady_mape": m_steady["mape"],
                "steady_variance": m_steady["variance"]}
    return out


def _baseline_tables(run: _Run) -> list:
    res = run.result
    base = res.get("baselines") or {}
    obj_cur = _num((base.get("current") or {}).get("objective",
                                                    (res.get("objective") or {}).get("before")))
    labels = {"current": "current gains", "classical_rule": "classical rule (SIMC on the fitted model)",
              "differential_evolution": "differential evolution (scipy, same objective)"}
    rows = []
    for key, label in labels.items():
        b = base.get(key)
        if b is None:
            why = " (spec de_baseline = false)" if key == "differential_evolution" else ""
            rows.append([label, None, None, None, "not run" + why])
            continue
        o = _num(b.get("objective"))
        extra = ", ".join(c.replace("_", " ") for c in b.get("failed_checks") or []) or "-"
        if "evaluations" in b:
            extra += f"; {b['evaluations']} evaluations in {_num(b.get('wall_time_s')):.1f} s"
        rows.append([label, o, o / obj_cur if obj_cur else None, bool(b.get("safe")), extra])
    o = _num((res.get("objective") or {}).get("after"))
    failed = sorted({k for sc in res["scenarios"]
                     for k, ok in ((sc.get("after") or {}).get("checks") or {}).items() if not ok})
    rows.append(["quadtune proposal (IPOPT, verified)", o, o / obj_cur if obj_cur else None,
                 bool(res.get("safe")), ", ".join(c.replace("_", " ") for c in failed) or "-"])
    obj = res.get("objective") or {}
    tables = [_Table("baselines", "Baselines", ["gains", f"objective ({obj.get('measure', '')}, "
                                                         f"{obj.get('aggregate', '')})",
                                                "ratio to current", "safe", "failed checks / notes"],
                     ["text", "num", "num", "safe", "text"], rows,
                     "objective: the sum over axes of the normalised tracking error, aggregated over "
                     "the scenarios; safe: every constraint holds in every scenario.", "baselines")]
    names = [k for k in ("classical_rule", "differential_evolution") if (base.get(k) or {}).get("gains")]
    if names:
        rows = []
        for axis in AXES:
            for f in _GAIN_FIELDS:
                rows.append([f"{axis}.{f}", _GAIN_UNITS[f], getattr(getattr(run.before, axis), f)]
                            + [_num(base[k]["gains"].get(axis, {}).get(f)) for k in names]
                            + [getattr(getattr(run.after, axis), f)])
        tables.append(_Table("baseline_gains", "Gains of the baselines",
                             ["gain", "unit", "current"] + [labels[k].split(" (")[0] for k in names]
                             + ["proposal"], ["text", "text"] + ["num"] * (len(names) + 2), rows,
                             "", "baselines"))
    return tables


def _fit_tables(run: _Run) -> list:
    fit = run.fit
    if fit is None:
        return []
    rows = []
    for name, p in (fit.get("parameters") or {}).items():
        v, nom = _num(p.get("value")), _num(p.get("nominal"))
        ci = p.get("ci95") or (None, None)
        rows.append([name, _PARAM_UNITS.get(name, ""), nom, v,
                     100 * (v / nom - 1) if nom else None, _num(ci[0]), _num(ci[1]),
                     _num(p.get("stderr"))])
    solver = fit.get("solver") or {}
    note = (f"mode {fit.get('mode', '?')}; solver: {solver.get('message', '?')}, "
            f"{solver.get('iterations', '?')} iterations, converged: "
            f"{_fmt(bool(solver.get('converged')))}")
    corr = np.asarray(fit.get("correlation") or [], float)
    names = list((fit.get("parameters") or {}).keys())
    strong = [f"{names[i]}/{names[j]} {corr[i, j]:+.2f}" for i in range(len(names))
              for j in range(i + 1, len(names))
              if corr.shape == (len(names), len(names)) and abs(corr[i, j]) >= _FIT_CORRELATION_NOTE]
    if strong:
        note += "; strongly correlated estimates: " + ", ".join(strong)
    tables = [_Table("fit_parameters", "Fitted parameters with 95 % intervals",
                     ["parameter", "unit", "nominal", "fitted", "change [%]", "95 % low", "95 % high",
                      "std. error"], ["text", "text"] + ["num"] * 6, rows, note, "fit")]
    rms = fit.get("residual_rms") or {}
    val = (fit.get("validation") or {}).get("per_recording") or []
    recs = fit.get("recordings") or []
    rows = []
    for k in range(max(len(recs), len(rms.get("after") or []))):
        rb = (rms.get("before") or [{}] * (k + 1))[k] if k < len(rms.get("before") or []) else {}
        ra = (rms.get("after") or [{}] * (k + 1))[k] if k < len(rms.get("after") or []) else {}
        vv = val[k] if k < len(val) else {}
        rows.append([Path(recs[k]).name if k < len(recs) else f"recording {k + 1}",
                     _num(rb.get("angle_deg")), _num(ra.get("angle_deg")), _num(rb.get("thrust_n")),
                     _num(ra.get("thrust_n")), _num(vv.get("nominal_deg")), _num(vv.get("fitted_deg"))])
    frac = (fit.get("validation") or {}).get("fraction")
    tables.append(_Table("fit_residuals", "Fit residuals and validation",
                         ["recording", "angle nominal [deg]", "angle fitted [deg]",
                          "thrust nominal [N]", "thrust fitted [N]", "valid. nominal [deg]",
                          "valid. fitted [deg]"],
                         ["text"] + ["num"] * 6, rows,
                         "RMS residuals of the nominal and the fitted model; valid.: on the last "
                         f"{_fmt(_num(frac) * 100)} % of each recording, held out of the fit.", "fit"))
    warnings = fit.get("warnings") or []
    tables.append(_Table("fit_warnings", "Fit warnings", ["warning"], ["text"],
                         [[w] for w in warnings] or [["none"]], "", "fit"))
    return tables


def _provenance_tables(run: _Run, data: dict) -> list:
    m = run.manifest
    rows = [["quadtune", m.get("quadtune")], ["python", m.get("python")]]
    rows += [[k, v] for k, v in (m.get("versions") or {}).items()]
    rows += [["vehicle file", m.get("vehicle_file")], ["vehicle sha256", m.get("vehicle_sha256")],
             ["vehicle file now", run.vehicle_state],
             ["recomputed figures use", run.vehicle_source or "nothing (left out)"]]
    for k, r in enumerate(m.get("recordings") or [], start=1):
        rows += [[f"recording {k}", r.get("path")], [f"recording {k} sha256", r.get("sha256")]]
    rows.append(["loop rate [Hz]", _num(m.get("loop_rate_hz", run.gains_json.get("loop_rate_hz")))])
    solver = run.result.get("solver") or {}
    for st in solver.get("starts") or []:
        rows.append([f"IPOPT start '{st.get('start')}'",
                     f"{st.get('status')}, {st.get('iterations')} iterations, smooth objective "
                     f"{_fmt(_num(st.get('objective_smooth')))}"])
    if "wall_time_s" in solver:
        rows.append(["tuning wall time [s]", _num(solver["wall_time_s"])])
    for fmt, info in run.fc_files.items():
        rows.append([f"{info['file']} sha256", info["sha256"]])
    rec = data["recomputed"]
    if rec.get("max_angle_diff_deg") is not None:
        rows.append(["recomputed vs steps.csv [deg]", rec["max_angle_diff_deg"]])
    tables = [_Table("provenance", "Provenance", ["item", "value"], ["text", "text"],
                     [[k, "-" if v is None else v] for k, v in rows], "", "provenance")]
    spec_rows = []
    for k, v in run.spec.items():
        if k == "scenarios":
            v = "; ".join(_scenario_text(s) for s in v) or "none (nominal only)"
        elif isinstance(v, dict):
            v = ", ".join(f"{a} {_fmt(x)}" for a, x in v.items())
        elif isinstance(v, list):
            v = ", ".join(_fmt(x) for x in v)
        spec_rows.append([k, "-" if v is None else v])
    tables.append(_Table("spec", "Tuning specification used", ["setting", "value"], ["text", "text"],
                         spec_rows, "", "provenance"))
    return tables


def _scenario_text(s: dict) -> str:
    pl = s.get("payload")
    text = str(s.get("name"))
    if pl:
        where = ", ".join(_fmt(_num(x)) for x in pl.get("offset", ()))
        text += f" ({_fmt(_num(pl.get('mass')))} kg at {where} m)"
    for k in ("inertia_scale", "thrust_scale"):
        if _num(s.get(k, 1.0)) != 1.0:
            text += f", {k} {_fmt(_num(s[k]))}"
    return text


# -- figures -------------------------------------------------------------------------------

@dataclass
class _Figure:
    key: str
    file: str
    title: str
    caption: str
    png: bytes
    mpl: object = None  # matplotlib Figure (for the PDF), None for embedded PNGs


def _new_figure(w, h):
    from matplotlib.figure import Figure

    return Figure(figsize=(w, h), dpi=100, layout="constrained")


def _png(fig) -> bytes:
    """PNG bytes; the layout is then frozen, so that the PDF page does not lay it out again."""
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=100, metadata={"Software": None})
    fig.set_layout_engine("none")
    return buf.getvalue()


def _figures(run: _Run, data: dict) -> list:
    figs = []
    if run.steps is not None:
        figs.append(_fig_steps(run, diff=False))
        figs.append(_fig_steps(run, diff=True))
    rec = run.recomputed
    if rec.get("available"):
        figs.append(_fig_thrusts(run, rec))
        for k, (name, sc) in enumerate(rec["scenarios"].items()):
            fig = _fig_bode(name, sc)
            if any(f.key == fig.key for f in figs):  # two names with one slug
                fig.key, fig.file = f"{fig.key}_{k + 1}", f"{fig.key}_{k + 1}.png"
            figs.append(fig)
    if run.reference_png is not None:
        kind = run.spec.get("reference", "steps")
        figs.append(_Figure("reference", "reference.png", f"The objective's references ({kind})",
                            "reference.png of the run: desired angles of the objective and the "
                            "modelled response, current gains (red) and proposal (blue); data in "
                            "reference.csv.", run.reference_png))
    if run.fit_png is not None:
        figs.append(_Figure("fit", "fit.png", "Fitted model against the recordings",
                            "fit/fit.png of the run: recorded and fitted signals.", run.fit_png))
    else:
        run.notes.append("fit/fit.png is missing: no fit figure")
    return figs


def _scenario_names(run: _Run) -> list:
    names = [s.get("name") for s in run.result["scenarios"]]
    if run.steps is not None:
        names = [n for n in names if n in set(run.steps["scenario"])] + \
                [n for n in dict.fromkeys(run.steps["scenario"]) if n not in names]
    return names


def _fig_steps(run: _Run, diff: bool) -> _Figure:
    names = _scenario_names(run)
    fig = _new_figure(11, 2.4 * len(names) + 0.6)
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
        caption = (f"Steps of {_steps_text(run)} on the fitted model with the hard limits, current "
                   "gains (red) and proposal (blue), per scenario and axis (cf. Figs 16, 17, 19).")
        key = "steps"
    fig.suptitle(title, fontsize=11)
    return _Figure(key, f"{key}.png", title, caption, _png(fig), fig)


def _fig_thrusts(run: _Run, rec: dict) -> _Figure:
    names = list(rec["scenarios"])
    t = rec["t"]
    fc, h = rec["fc"], rec["headroom"]
    fig = _new_figure(11, 2.2 * 2 * len(names) + 0.6)
    ax = fig.subplots(2 * len(names), 3, squeeze=False, sharex=True)
    for i, name in enumerate(names):
        sc = rec["scenarios"][name]
        t_min, t_max = sc["thrust_limits_n"]
        for k, when in enumerate(("before", "after")):
            for j, axis in enumerate(AXES):
                a = ax[2 * i + k, j]
                th = sc["thrust"][(when, axis)]
                for m in range(4):
                    a.plot(t, th[:, m], lw=1.1, color=f"C{m}", label=f"M{m + 1}")
                a.axhline(t_max, color="0.3", lw=1.2, label="thrust limits")
                a.axhline(t_min, color="0.3", lw=1.2)
                if h > 0:
                    span = fc.thrust_max - fc.thrust_min
                    a.axhline(fc.thrust_min + h * span, color="0.5", ls="--", lw=0.9,
                              label=f"headroom ({_fmt(h)} / {_fmt(1 - h)})")
                    a.axhline(fc.thrust_max - h * span, color="0.5", ls="--", lw=0.9)
                a.set_ylim(t_min - 0.05 * (t_max - t_min), t_max + 0.05 * (t_max - t_min))
                a.set_title(f"{name}, {when}: {axis} step", fontsize=9)
                a.set_ylabel("thrust [N]")
                a.grid(alpha=0.3)
        ax[2 * i, 0].legend(fontsize=6, ncol=2)
    for a in ax[-1]:
        a.set_xlabel("time [s]")
    title = "Motor thrusts with their limits"
    fig.suptitle(title, fontsize=11)
    caption = ("Thrust of motors M1-M4 [N] during each step, recomputed on the fitted model with "
               "the hard limits; solid grey: the motors' thrust range, dashed: the command headroom "
               "the constraints keep free.")
    return _Figure("thrusts", "thrusts.png", title, caption, _png(fig), fig)


def _fig_bode(name: str, sc: dict) -> _Figure:
    fig = _new_figure(11, 5.6)
    ax = fig.subplots(2, 3, sharex=True, squeeze=False)
    for j, axis in enumerate(AXES):
        am, ap = ax[0, j], ax[1, j]
        for when, color in (("before", "C3"), ("after", "C0")):
            omega, lv, m = sc["bode"][(when, axis)]
            f = omega / (2 * math.pi)
            mag = 20 * np.log10(np.maximum(np.abs(lv), 1e-300))
            phase = np.degrees(np.unwrap(np.angle(lv)))
            ref = (np.interp(m["crossover_rad_s"], omega, phase)
                   if math.isfinite(m["crossover_rad_s"]) else phase[phase.size // 2])
            phase = phase - 360.0 * math.ceil(ref / 360.0)  # the crossover's phase in (-360, 0]
            label = (f"{when}: PM {_fmt(m['phase_margin_deg'], 3)} deg, "
                     f"GM {_fmt(m['gain_margin_db'], 3)} dB")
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
        am.set_ylim(-60, 60)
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
    caption = (f"Bode plot of each loop opened at the plant input, linearised at hover ({name}), "
               "current gains (red) and proposal (blue); bars mark the phase margin at the gain "
               "crossover and the gain margin at the -180 deg crossing.")
    return _Figure(f"bode_{_slug(name)}", f"bode_{_slug(name)}.png", title, caption, _png(fig), fig)


# -- HTML ----------------------------------------------------------------------------------

_CSS = """
body{font-family:-apple-system,'Segoe UI',Helvetica,Arial,sans-serif;margin:2em auto;max-width:1150px;
color:#1d1d1d;line-height:1.4;padding:0 1em}
h1{font-size:1.6em;margin-bottom:0}h2{border-bottom:1px solid #ccc;padding-bottom:.2em;margin-top:2em}
h3{font-size:1.05em;margin-bottom:.3em}.sub{color:#555;margin-top:.2em}
.verdict{border:3px solid;border-radius:8px;padding:.8em 1.2em;margin:1.2em 0}
.verdict h2{border:none;margin:.1em 0 .4em;font-size:1.5em}
.verdict.flash{border-color:#1b7f3a;background:#eef8f0}.verdict.flash h2{color:#1b7f3a}
.verdict.noflash{border-color:#b3261e;background:#fbeeed}.verdict.noflash h2{color:#b3261e}
table{border-collapse:collapse;margin:.4em 0 1.2em;font-size:.86em}
th,td{border:1px solid #ccc;padding:.2em .5em;text-align:left;vertical-align:top}
th{background:#f0f0f0}td.num{text-align:right;font-variant-numeric:tabular-nums;white-space:nowrap}
td.ok{color:#1b7f3a;font-weight:bold}td.fail{color:#fff;background:#b3261e;font-weight:bold}
p.note{color:#555;font-size:.85em;margin-top:-.8em}figure{margin:1em 0}
figure img{max-width:100%;border:1px solid #ddd}figcaption{color:#444;font-size:.88em}
nav a{margin-right:1em}code{font-size:.95em}
"""

_SECTIONS = (("gains", "Gains"), ("responses", "Step responses"), ("constraints", "Constraints"),
             ("margins", "Loop margins"), ("thrusts", "Motor thrusts"), ("baselines", "Baselines"),
             ("fit", "Fitted model"), ("provenance", "Provenance"), ("notes", "Notes"))
_FIG_SECTION = {"steps": "responses", "differences": "responses", "thrusts": "thrusts",
                "fit": "fit"}

_IMG_SCRIPT = """<script>
window.addEventListener('load', function () {
  var im = document.images, n = 0;
  for (var i = 0; i < im.length; i++) { if (im[i].complete && im[i].naturalWidth > 0) { n++; } }
  document.body.dataset.imagesLoaded = String(n);
  document.body.dataset.imagesTotal = String(im.length);
});
</script>"""


def _fig_section(fig: _Figure) -> str:
    return "margins" if fig.key.startswith("bode_") else _FIG_SECTION.get(fig.key, "notes")


def _html_table(t: _Table) -> str:
    e = html.escape
    head = "".join(f"<th>{e(c)}</th>" for c in t.columns)
    body = []
    for raw, row in zip(t.rows, t.text_rows()):
        cells = []
        for j, (v, s) in enumerate(zip(raw, row)):
            if t.kinds[j] in _MARKS:
                cls = "" if v is None else (' class="ok"' if v else ' class="fail"')
            elif t.kinds[j] == "num" and not isinstance(v, str):
                cls = ' class="num"'
            else:
                cls = ""
            cells.append(f"<td{cls}>{e(s)}</td>")
        body.append("<tr>" + "".join(cells) + "</tr>")
    note = f'<p class="note">{e(t.note)}</p>' if t.note else ""
    return (f'<h3 id="t-{e(t.key)}">{e(t.title)}</h3><table><thead><tr>{head}</tr></thead>'
            f"<tbody>{''.join(body)}</tbody></table>{note}")


def _verdict_html(v: dict) -> str:
    e = html.escape
    cls = "flash" if v["flash"] else "noflash"
    items = "".join(f"<li>{e(r)}</li>" for r in v["reasons"])
    cav = "".join(f"<li>{e(c)}</li>" for c in v["caveats"])
    key = [("decision", v["decision"].upper()),
           (f"{v['objective_aggregate'] or ''} objective ({v['objective_measure'] or ''}) before",
            _fmt(v["objective_before"])), ("after", _fmt(v["objective_after"])),
           ("ratio after / before", _fmt(v["objective_ratio"])),
           ("every constraint holds in every scenario", "yes" if v["all_constraints_hold"] else "no"),
           ("smallest phase margin [deg]", f"{_fmt(v['min_phase_margin_deg'])} "
                                           f"(required {_fmt(v['required_phase_margin_deg'])})"),
           ("smallest gain margin [dB]", f"{_fmt(v['min_gain_margin_db'])} "
                                         f"(required {_fmt(v['required_gain_margin_db'])})"),
           ("smallest disk margin", _fmt(v["min_disk_margin"])),
           ("improved / safe (result.json)", f"{_fmt(v['improved'])} / {_fmt(v['safe'])}")]
    rows = "".join(f"<tr><th>{e(k)}</th><td>{e(x)}</td></tr>" for k, x in key)
    return (f'<section class="verdict {cls}" id="verdict"><h2>Verdict: {e(v["decision"].upper())}</h2>'
            f"<p><strong>{e(v['headline'])}</strong></p>"
            + (f"<p>Why not:</p><ul>{items}</ul>" if items else "")
            + f"<p>Tuner status: <code>{e(v['status'])}</code></p><table>{rows}</table>"
            + (f"<p>Caveats:</p><ul>{cav}</ul>" if cav else "") + "</section>")


def _html(run: _Run, data: dict, tables: list, figures: list) -> str:
    e = html.escape
    parts = ["<!DOCTYPE html>", '<html lang="en"><head><meta charset="utf-8">',
             '<meta name="viewport" content="width=device-width, initial-scale=1">',
             f"<title>quadtune report: {e(run.dir.name)}</title><style>{_CSS}</style></head><body>",
             f"<h1>quadtune report: {e(run.dir.name)}</h1>",
             f'<p class="sub">run folder <code>{e(str(run.dir))}</code>; quadtune '
             f"{e(str(run.manifest.get('quadtune', '?')))}</p>",
             _verdict_html(data["verdict"]),
             "<nav>" + "".join(f'<a href="#{k}">{e(t)}</a>' for k, t in _SECTIONS) + "</nav>"]
    for key, title in _SECTIONS:
        parts.append(f'<h2 id="{key}">{e(title)}</h2>')
        for fig in figures:
            if _fig_section(fig) == key:
                b64 = base64.b64encode(fig.png).decode("ascii")
                parts.append(f'<figure id="f-{e(fig.key)}"><img src="data:image/png;base64,{b64}" '
                             f'alt="{e(fig.title)}"><figcaption>{e(fig.title)}. {e(fig.caption)}'
                             "</figcaption></figure>")
        for t in tables:
            if t.section == key:
                parts.append(_html_table(t))
        if key == "margins" and not any(f.key.startswith("bode_") for f in figures):
            parts.append("<p>No Bode plots: see the notes.</p>")
        if key == "thrusts" and not any(f.key == "thrusts" for f in figures):
            parts.append("<p>No thrust figure: see the notes.</p>")
        if key == "notes":
            parts.append("<ul>" + "".join(f"<li>{e(n)}</li>" for n in data["notes"]) + "</ul>"
                         if data["notes"] else "<p>none</p>")
    parts += [_IMG_SCRIPT, "</body></html>"]
    return "\n".join(parts) + "\n"


# -- Markdown ------------------------------------------------------------------------------

def _md_cell(s: str) -> str:
    return s.replace("|", "\\|").replace("\n", " ")


def _md_table(t: _Table) -> str:
    lines = [f"### {t.title}", "", "| " + " | ".join(map(_md_cell, t.columns)) + " |",
             "|" + "|".join("---:" if k == "num" else "---" for k in t.kinds) + "|"]
    for raw, row in zip(t.rows, t.text_rows()):
        cells = [f"**{s}**" if t.kinds[j] in _MARKS and raw[j] is False else s
                 for j, s in enumerate(row)]
        lines.append("| " + " | ".join(map(_md_cell, cells)) + " |")
    if t.note:
        lines += ["", f"_{t.note}_"]
    return "\n".join(lines) + "\n"


def _markdown(run: _Run, data: dict, tables: list, figures: list) -> str:
    v = data["verdict"]
    out = [f"# quadtune report: {run.dir.name}", "",
           f"Run folder `{run.dir}`; quadtune {run.manifest.get('quadtune', '?')}.", "",
           f"> **Verdict: {v['decision'].upper()}.** {v['headline']}", ">"]
    for r in v["reasons"]:
        out.append(f"> - {r}")
    out += [">"] if v["reasons"] else []
    out += [f"> Tuner status: `{v['status']}`", ">",
            f"> {v['objective_aggregate'] or ''} objective ({v['objective_measure'] or ''}): "
            f"{_fmt(v['objective_before'])} -> {_fmt(v['objective_after'])} "
            f"(ratio {_fmt(v['objective_ratio'])}); every constraint holds: "
            f"{'yes' if v['all_constraints_hold'] else 'no'}; smallest margins "
            f"{_fmt(v['min_phase_margin_deg'])} deg / {_fmt(v['min_gain_margin_db'])} dB "
            f"(required {_fmt(v['required_phase_margin_deg'])} deg / "
            f"{_fmt(v['required_gain_margin_db'])} dB); disk margin {_fmt(v['min_disk_margin'])}.", ""]
    if v["caveats"]:
        out += ["Caveats:", ""] + [f"- {c}" for c in v["caveats"]] + [""]
    for key, title in _SECTIONS:
        out += [f"## {title}", ""]
        for fig in figures:
            if _fig_section(fig) == key:
                out += [f"![{fig.title}]({fig.file})", "", f"_{fig.caption}_", ""]
        for t in tables:
            if t.section == key:
                out += [_md_table(t)]
        if key == "notes":
            out += [f"- {n}" for n in data["notes"]] or ["none"]
            out.append("")
    return "\n".join(out)


# -- PDF -----------------------------------------------------------------------------------

_PAGE = (8.27, 11.69)  # A4 portrait [in]
_LINES_PER_PAGE = 84
_CHARS_PER_LINE = 104


def _text_table(t: _Table) -> list:
    """(text, style, scale) lines of a table in fixed-width columns; a wide table gets a
    smaller font (down to 70 %), and only beyond that are its lines wrapped."""
    rows = [t.columns] + t.text_rows()
    last = len(t.columns) - 1  # the last column is not cut (hashes, paths), only wrapped
    width = [max(len(r[j]) for r in rows) if j == last else min(max(len(r[j]) for r in rows), 48)
             for j in range(len(t.columns))]
    texts = []
    for k, r in enumerate(rows):
        cells = [c if len(c) <= width[j] else c[:width[j] - 1] + "~" for j, c in enumerate(r)]
        texts.append("  ".join(c.rjust(width[j]) if t.kinds[j] == "num" and k else c.ljust(width[j])
                               for j, c in enumerate(cells)).rstrip())
    longest = max(len(x) for x in texts)
    scale = min(1.0, max(0.7, _CHARS_PER_LINE / longest))
    per_line = int(_CHARS_PER_LINE / scale)
    lines = [(t.title, "h2", 1.0)]
    for k, line in enumerate(texts):
        for chunk in textwrap.wrap(line, per_line, drop_whitespace=False) or [""]:
            bad = "FAILS" in chunk or "UNSAFE" in chunk
            lines.append((chunk, "th" if k == 0 else ("fail" if bad else "td"), scale))
    if t.note:
        lines += [(s, "note", 1.0) for s in textwrap.wrap(t.note, _CHARS_PER_LINE)]
    lines.append(("", "td", 1.0))
    return lines


def _text_pages(pdf, lines: list, first=None, first_offset: float = 0) -> None:
    """Lay out (text, style, scale) lines on A4 pages; the first page may be given, begun."""
    from matplotlib.figure import Figure

    styles = {"h2": dict(size=9.5, weight="bold", family="sans-serif"),
              "th": dict(size=6.6, weight="bold", family="monospace"),
              "td": dict(size=6.6, family="monospace"),
              "fail": dict(size=6.6, family="monospace", color="#b3261e", weight="bold"),
              "note": dict(size=6.6, family="sans-serif", style="italic", color="#444444")}
    fig, pos = (first, first_offset) if first is not None else (Figure(figsize=_PAGE), 0)
    for text, style, scale in lines:
        if pos >= _LINES_PER_PAGE:
            pdf.savefig(fig)
            fig, pos = Figure(figsize=_PAGE), 0
        kw = dict(styles[style], size=styles[style]["size"] * scale)
        fig.text(0.06, 0.965 - pos * (0.93 / _LINES_PER_PAGE), text, va="top", **kw)
        pos += 1.6 if style == "h2" else max(scale, 0.85)
    pdf.savefig(fig)


def _pdf(path: Path, run: _Run, data: dict, tables: list, figures: list) -> Path:
    import matplotlib.image as mpimg
    from matplotlib.backends.backend_pdf import PdfPages
    from matplotlib.figure import Figure
    from matplotlib.patches import FancyBboxPatch

    v = data["verdict"]
    meta = {"Title": f"quadtune report: {run.dir.name}", "Creator": "quadtune",
            "CreationDate": None}
    with atomic_path(path) as tmp, PdfPages(tmp, metadata=meta) as pdf:
        # page 1: verdict box, then the key tables
        head = Figure(figsize=_PAGE)
        color = "#1b7f3a" if v["flash"] else "#b3261e"
        head.text(0.06, 0.965, f"quadtune report: {run.dir.name}", va="top", size=14, weight="bold")
        body = [v["headline"]] + [f"- {r}" for r in v["reasons"]] + [f"Tuner status: {v['status']}"]
        wrapped = [s for b in body for s in textwrap.wrap(b, 100)]
        box_h = 0.045 + 0.016 * len(wrapped)
        head.patches.append(FancyBboxPatch((0.05, 0.93 - box_h), 0.9, box_h, transform=head.transFigure,
                                           boxstyle="round,pad=0.005", fc="#f6f6f6", ec=color, lw=2.5))
        head.text(0.07, 0.925, f"Verdict: {v['decision'].upper()}", va="top", size=15, weight="bold",
                  color=color)
        for k, s in enumerate(wrapped):
            head.text(0.07, 0.895 - 0.016 * k, s, va="top", size=8)
        lines = [("Key numbers", "h2", 1.0)]
        lines += [(s, "td", 1.0) for s in (
            f"{v['objective_aggregate']} objective ({v['objective_measure']}): "
            f"{_fmt(v['objective_before'])} -> {_fmt(v['objective_after'])} "
            f"(ratio {_fmt(v['objective_ratio'])})",
            f"every constraint holds in every scenario: {'yes' if v['all_constraints_hold'] else 'no'}",
            f"smallest phase margin {_fmt(v['min_phase_margin_deg'])} deg (required "
            f"{_fmt(v['required_phase_margin_deg'])}), gain margin {_fmt(v['min_gain_margin_db'])} dB "
            f"(required {_fmt(v['required_gain_margin_db'])}), "
            f"disk margin {_fmt(v['min_disk_margin'])}")]
        if v["caveats"]:
            lines.append(("Caveats", "h2", 1.0))
            lines += [(s, "note", 1.0) for c in v["caveats"]
                      for s in textwrap.wrap("- " + c, _CHARS_PER_LINE)]
        lines.append(("", "td", 1.0))
        for t in tables:
            lines += _text_table(t)
        if data["notes"]:
            lines.append(("Notes", "h2", 1.0))
            lines += [(s, "note", 1.0) for n in data["notes"]
                      for s in textwrap.wrap("- " + n, _CHARS_PER_LINE)]
        _text_pages(pdf, lines, first=head,
                    first_offset=(0.05 + box_h) / (0.93 / _LINES_PER_PAGE) + 1)
        for fig in figures:
            f = fig.mpl
            if f is None:
                img = mpimg.imread(io.BytesIO(fig.png), format="png")
                hgt = min(_PAGE[0] * img.shape[0] / img.shape[1], 10.5)
                f = Figure(figsize=(_PAGE[0], hgt + 0.6))
                a = f.add_axes((0.02, 0.02, 0.96, hgt / (hgt + 0.6)))
                a.imshow(img)
                a.set_axis_off()
                f.text(0.5, 0.985, fig.title, ha="center", va="top", size=11, weight="bold")
            pdf.savefig(f)
    return path


def _simple_page(heading: str, border: str, background: str, box: str, body: str) -> str:
    """A self-contained one-page report: heading, a coloured verdict box, the body; the same
    image-loaded marker as the full report (for the browser test)."""
    return f"""<!DOCTYPE html><html><head><meta charset="utf-8"><title>{heading}</title>
<style>body{{font-family:sans-serif;max-width:1100px;margin:2em auto}}td,th{{border:1px solid #bbb;
padding:3px 8px}}table{{border-collapse:collapse}}img{{max-width:100%}}
.box{{border:2px solid {border};background:{background};padding:1em}}</style></head><body>
<h1>quadtune: {heading}</h1>
<div class="box">{box}</div>
{body}
<script>window.addEventListener("load",function(){{var i=document.images,n=0;for(var k=0;k<i.length;k++)
{{if(i[k].complete&&i[k].naturalWidth>0)n++;}}document.body.dataset.imagesLoaded=n;
document.body.dataset.imagesTotal=i.length;}});</script></body></html>"""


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
    rows, md_rows = [], []
    keys = ["b", "tau", "d", "fit_percent", "zero_order_percent"]
    for axis, a in (axes.items() if isinstance(axes, dict) else []):
        params = a.get("parameters", {})
        values = [params[k]["value"] if k in params else a.get(k) for k in keys]
        rows.append("<tr><td>" + html.escape(str(axis)) + "</td>"
                    + "".join(f"<td>{html.escape(_fmt(v))}</td>" for v in values) + "</tr>")
        md_rows.append("| " + " | ".join([str(axis)] + [_fmt(v) for v in values]) + " |")
    warns = [f"{axis}: {w}" for axis, a in (axes.items() if isinstance(axes, dict) else [])
             for w in a.get("warnings", [])]
    warn_html = ("<h2>Warnings</h2><ul>" + "".join(f"<li>{html.escape(w)}</li>" for w in warns)
                 + "</ul>") if warns else ""
    head = "".join(f"<th>{k}</th>" for k in ["axis"] + keys)
    img = ""
    png = folder / "rate_fit.png"
    if png.is_file():
        img = ('<img alt="measured vs predicted gyro" src="data:image/png;base64,'
               + base64.b64encode(png.read_bytes()).decode("ascii") + '">')
    heading = html.escape(title or folder.name)
    page = _simple_page(f"rate-loop identification of {heading}", "#c90", "#fff8e6", f"""
<b>Not tuned.</b> {html.escape(reason or "no physical FC gains or vehicle to tune from")}.
The rate loop of each axis was identified from the log (torque per unit command b
[deg/s^2], motor lag tau [s], delay d [s]); fit % is the held-out 50 ms-ahead prediction,
against holding the measured rate (zero-order).""", f"""
<h2>Rate-loop model per axis</h2><table><tr>{head}</tr>{''.join(rows)}</table>{warn_html}
<h2>Measured vs predicted gyro (held-out part)</h2>{img}""")
    out = folder / REPORT_DIR
    md = "\n".join([f"# Rate-loop identification of {title or folder.name}", "",
                    f"Not tuned: {reason or 'no physical FC gains or vehicle to tune from'}.", "",
                    "| " + " | ".join(["axis"] + keys) + " |",
                    "|" + "---|" * (len(keys) + 1), *md_rows, "", "![rate fit](../rate_fit.png)", ""])
    return {"html": write_text(out / "report.html", page), "md": write_text(out / "report.md", md),
            "json": write_text(out / "report.json", json.dumps({"kind": "rate_fit", "reason": reason,
                                                                "rate_fit": data}, indent=2))}


def write_failure_report(folder, recordings, reason: str, *, title: str = "") -> dict[str, Path]:
    """Report of a recording that could not be fitted or tuned: why, and what it contains.

    Writes ``folder/report/report.html`` (self-contained), ``report.md`` and ``report.json``:
    the reason, each recording's duration, sample rate and columns, and an overview plot of its
    angles, rates and motor commands when it loads.
    """
    from matplotlib.figure import Figure

    from quadtune.data.recording import load_recording

    folder = Path(folder)
    parts, md, info = [], [], []
    for path in recordings:
        entry = {"recording": Path(path).name}
        try:
            rec = load_recording(path, check_angle_units=False, allow_gaps=True)
        except InputError as exc:
            entry["error"] = str(exc)
            info.append(entry)
            parts.append(f"<h2>{html.escape(Path(path).name)}</h2><p>does not load: "
                         f"{html.escape(str(exc))}</p>")
            continue
        d = rec.data
        entry.update({"duration_s": float(rec.t[-1] - rec.t[0]) if len(d) > 1 else 0.0,
                      "rate_hz": float(1 / rec.dt) if rec.dt > 0 else None,
                      "rows": int(len(d)), "columns": list(map(str, d.columns))})
        info.append(entry)
        groups = [("angles [deg]", ["roll", "pitch", "yaw", "roll_sp", "pitch_sp", "yaw_sp"]),
                  ("rates [deg/s]", ["p", "q", "r"]), ("motor commands", [f"cmd_{i}" for i in range(1, 5)])]
        groups = [(label, [c for c in cols if c in d]) for label, cols in groups]
        groups = [g for g in groups if g[1]]
        img = ""
        if groups:
            fig = Figure(figsize=(9, 2.4 * len(groups)))
            axes = fig.subplots(len(groups), 1, squeeze=False, sharex=True)[:, 0]
            for ax, (label, cols) in zip(axes, groups):
                for c in cols:
                    ax.plot(rec.t, d[c].to_numpy(float), lw=0.8, label=c,
                            ls="--" if c.endswith("_sp") else "-")
                ax.set_ylabel(label)
                ax.legend(fontsize=7, ncol=6, loc="upper right")
            axes[-1].set_xlabel("time [s]")
            fig.tight_layout()
            buf = io.BytesIO()
            fig.savefig(buf, format="png", dpi=90)
            img = ('<img alt="recorded signals" src="data:image/png;base64,'
                   + base64.b64encode(buf.getvalue()).decode("ascii") + '">')
        parts.append(f"<h2>{html.escape(Path(path).name)}</h2><p>{entry['rows']} samples, "
                     f"{_fmt(entry['duration_s'])} s at {_fmt(entry['rate_hz'])} Hz; columns: "
                     f"{html.escape(', '.join(entry['columns']))}</p>{img}")
        md.append(f"- {entry['recording']}: {entry['rows']} samples, {_fmt(entry['duration_s'])} s "
                  f"at {_fmt(entry['rate_hz'])} Hz")
    heading = html.escape(title or folder.name)
    page = _simple_page(f"{heading} was not tuned", "#c33", "#fdecec",
                        f"<b>Not tuned, not identified.</b> {html.escape(reason)}", "".join(parts))
    out = folder / REPORT_DIR
    text = "\n".join([f"# {title or folder.name} was not tuned", "", reason, "", *md, ""])
    return {"html": write_text(out / "report.html", page), "md": write_text(out / "report.md", text),
            "json": write_text(out / "report.json", json.dumps({"kind": "failure", "reason": reason,
                                                                "recordings": info}, indent=2))}
