"""Which rate plant flies like the log? Candidate identifications compared on real logs.

Issue 22: the model's closed loop with the flown gains must reproduce the measured step
response (t50 and t90 within 15 %, peak within 0.08). For every real Betaflight log and
session at hand (datasets/real/, and ../shared/data/betaflight_blackbox/ when present: LOG00037,
btfl_002, the sessions of btfl_all that decode, and the two halves of btfl_002) and every axis,
this prints the measured step (:func:`quadtune.flightlog.prepare.prepare_log`) against the step
predicted for the flown gains by:

* ``observer``: the product's rate fit (multiple-shooting prediction error with a disturbance
  observer, :mod:`quadtune.identify.rate_loop`), as the flight-log path predicts it (at the
  log's rate);
* ``iv``: the plant ``b exp(-d s) / (s (tau s + 1))`` (yaw: plus the spin-up term) fitted to
  ``G = S_ry / S_ru``, the command -> gyro response with the setpoint ``r`` as instrument
  (disturbances are uncorrelated with ``r``, so feedback does not bias it), coherence-weighted,
  1.5-60 Hz;
* ``closed``: the same plant fitted so that the closed loop with the controller matches
  ``T = S_ry / S_rr`` (setpoint -> gyro), 1.5-30 Hz;
* ``joint``: both at once;
* ``flown_loop``: the product's plant (:mod:`quadtune.flightlog.loop_fit`): fitted so that the
  controller as flown (the replay's effective P, I, D; the logged feed-forward as input),
  flown on the log's own setpoint, reproduces the logged gyro (output error); its credential
  is the simulated flight's step measured by the same deconvolution as the log's;
* ``closed_identified``: the controller as the log flew it, identified from its own logged
  terms, and the plant fitted so that the closed loop with it matches ``T = S_ry / S_rr``
  (:mod:`quadtune.identify.rate_closed`); its step is that loop's, by inverse FFT, band-limited
  as the measured one (so are the ``T_step`` rows: the measured ``T`` itself the same way);

The measured step is also given without the windows whose setpoint exceeds 500 deg/s (flips
and rolls: motors and the PID sum saturate there; PID-Analyzer splits its response at the same
input strength): ``measured_linear``. Each prediction is checked against both.

Each is predicted (on an 8 kHz grid, band-limited as the measured step, read on the log's grid)
with the flown gains as the header says (``nominal``) and with the effective factors the
controller replay finds against the logged terms (``effective``:
:mod:`quadtune.flightlog.replay`: P, D and F scaled by what the firmware flew). Also: the plants
of the two halves of btfl_002 and of btfl_002 against btfl_all's longest session (one craft):
``b`` and the lag ``tau + d`` side by side.

    python benchmarks/rate_plant.py [--json OUT]
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
SHARED = ROOT.parent / "shared" / "data" / "betaflight_blackbox"
FINE_HZ = 8000.0          # [Hz] prediction grid: the PID loop's rate of the shipped crafts
SEGMENT_S = 0.5           # [s] Welch segments of the spectra
BANDS = {"G": (1.5, 60.0), "T": (1.5, 30.0)}   # [Hz] fitted bands
T50, T90, PEAK = 0.15, 0.15, 0.08                # issue 22's agreement
SNAP_LIMIT_DEG_S = 500.0  # [deg/s] PID-Analyzer's split of the response by input strength


def _spectra(r, x, spans, fs):
    """Welch cross spectrum of r and x averaged over the flying spans, weighted by length."""
    from quadtune.identify.rate_closed import cross_spectrum

    # whole samples by truncation, as the README's table was computed (the logs' rates are a
    # hair below 500 / 1000 Hz: 249 / 499 samples)
    return cross_spectrum(r, x, spans, fs, segment_s=int(fs * SEGMENT_S) / fs)


def _plant_response(f, p, spin):
    from quadtune.identify.rate_plant import RateAxisPlant

    return RateAxisPlant(b=p[0], tau=p[1], d=p[2], k=1000.0,
                         b_spin=p[3] if spin else 0.0).response(f)


def _closed_response(f, p, spin, pid, k):
    from quadtune.analysis.filters import chain_response

    s = 2j * np.pi * f
    g = _plant_response(f, p, spin) * k / 1000.0
    c_pi = pid.kp + pid.ki / s
    c_d = pid.kd * s * chain_response(pid.d_filter, f)
    return (pid.kf * s + c_pi) * g / (1 + (c_pi + c_d) * g)


def _fit(parts, f, data, coh, spin, pid, k, fs):
    """The plant (b, tau, d[, b_spin]) fitted to the parts ("G", "T") of the data."""
    def residual(p):
        out = []
        for part in parts:
            lo, hi = BANDS[part]
            m = (f >= lo) & (f <= min(hi, fs / 4)) & np.isfinite(data[part])
            model = (_plant_response(f[m], p, spin) if part == "G"
                     else _closed_response(f[m], p, spin, pid, k))
            e = np.log(model / data[part][m]) * np.sqrt(np.clip(coh[m], 0, 1))
            out += [e.real, e.imag]
        return np.concatenate(out)

    m = (f >= BANDS["G"][0]) & (f <= min(BANDS["G"][1], fs / 4))
    b0 = float(np.median(np.abs(data["G"][m] * 2j * np.pi * f[m])))
    return _multistart(residual, [b0], (0.008, 0.02, 0.04), (0.001, 0.004, 0.01), spin)


def _multistart(residual, b_starts, tau_starts, d_starts, spin):
    """``(b, tau, d, b_spin)``: :func:`~quadtune.identify.rate_closed.fit_plant`'s best fit
    (``b_spin`` 0 when not ``spin``)."""
    from quadtune.identify.rate_closed import fit_plant

    best = fit_plant(residual, b_starts, tau_starts, d_starts, spin)
    return tuple(float(v) for v in best.x) + (() if spin else (0.0,))


def _times(t, y):
    """t50, t90 [s] and peak of a step response relative to its final value, as the product
    reads them (:func:`quadtune.analysis.step_response.step_times`)."""
    from quadtune.analysis.step_response import step_times

    st = step_times(t, y)
    return st.t50_s, st.t90_s, st.peak


def _predict(plant, pid, t_log, rate_hz):
    from quadtune.analysis.defaults import STEP_CUTOFF_HZ, STEP_LENGTH_S
    from quadtune.tuning.rate_tune import closed_loop_step

    t, y, _ = closed_loop_step(plant, pid, duration_s=STEP_LENGTH_S, smooth_hz=STEP_CUTOFF_HZ,
                               rate_hz=rate_hz)
    return np.interp(t_log, t, y)


def _agrees(m, p):
    return bool(m is not None and abs(p[0] / m[0] - 1) <= T50 and abs(p[1] / m[1] - 1) <= T90
                and abs(p[2] - m[2]) <= PEAK)


def _linear_step(sp, g, fs):
    """The measured step of the chunks (one deconvolution window long) whose setpoint stays
    below :data:`SNAP_LIMIT_DEG_S`; None when none or all are above."""
    from quadtune.analysis.defaults import STEP_WINDOW_S
    from quadtune.analysis.step_response import measured_step_response

    n = int(round(STEP_WINDOW_S * fs))
    keep = [slice(i, i + n) for i in range(0, sp.size - n + 1, n)
            if np.max(np.abs(sp[i:i + n])) < SNAP_LIMIT_DEG_S]
    if not keep or len(keep) == sp.size // n:
        return None
    m = measured_step_response(np.concatenate([sp[k] for k in keep]),
                               np.concatenate([g[k] for k in keep]), fs)
    return None if m is None else _times(m.t, m.mean)


def _unsaturated(spans, sp_all, fs):
    """The flying spans cut into deconvolution-window chunks whose setpoints (all axes) stay
    below :data:`SNAP_LIMIT_DEG_S`."""
    from quadtune.analysis.defaults import STEP_WINDOW_S

    n = int(round(STEP_WINDOW_S * fs))
    out = []
    for a, b in spans:
        for i in range(a, b - n + 1, n):
            if max(np.max(np.abs(s[i:i + n])) for s in sp_all) < SNAP_LIMIT_DEG_S:
                if out and out[-1][1] == i:
                    out[-1] = (out[-1][0], i + n)
                else:
                    out.append((i, i + n))
    return out


def analyse(log, label, linear_fit=False):
    """Per axis: the measured step and each method's prediction (a JSON-ready dict)."""
    from quadtune.analysis.defaults import STEP_CUTOFF_HZ
    from quadtune.analysis.step_response import band_limit_coefficients
    from quadtune.identify.rate_closed import (closed_loop_response, fit_closed_loop_plant,
                                               flown_controller, measured_closed_loop,
                                               step_from_response)
    from quadtune.identify.rate_inputs import axis_commands, flying_spans
    from quadtune.flightlog.prepare import prepare_log
    from quadtune.tuning.rate_tune import RateAxisPlant

    prep = prepare_log(log)
    rec, fs = prep.recording, prep.rate_hz
    spans = flying_spans(rec)
    if linear_fit:                  # the plants of the unsaturated part of the flight only
        spans = _unsaturated(spans, [rec.data[c].to_numpy(float) for c in ("p_sp", "q_sp", "r_sp")],
                             fs) or spans
    cmds = axis_commands(rec, layout=prep.fit.layout)
    out = {"log": label, "rate_hz": fs, "flying_s": sum(b - a for a, b in spans) / fs, "axes": {}}
    for axis, a in prep.axes.items():
        if a.measured is None:
            out["axes"][axis] = {"measured": None}
            continue
        col = {"roll": "p", "pitch": "q", "yaw": "r"}[axis]
        g, sp = rec.data[col].to_numpy(float), rec.data[f"{col}_sp"].to_numpy(float)
        f, s_ru = _spectra(sp, cmds[axis], spans, fs)
        _, s_ry = _spectra(sp, g, spans, fs)
        _, s_rr = _spectra(sp, sp, spans, fs)
        _, s_yy = _spectra(g, g, spans, fs)
        data = {"G": s_ry / s_ru, "T": s_ry / s_rr}
        coh = np.abs(s_ry) ** 2 / np.abs(s_rr * s_yy)
        rp = a.replay
        effective = replace(a.flown, kp=a.flown.kp * rp.factor("p"), kd=a.flown.kd * rp.factor("d"),
                            kf=a.flown.kf * rp.factor("f"))
        measured = _times(a.measured.t, a.measured.mean)
        linear = _linear_step(a.setpoint, a.gyro, fs)
        rows = {"measured": dict(zip(("t50_s", "t90_s", "peak"), measured)),
                "measured_linear": None if linear is None else dict(
                    zip(("t50_s", "t90_s", "peak"), linear))}
        if a.loop is not None:          # the product's plant: flown in closed loop on the log
            lp, ag, one = a.loop.plant, a.loop.agreement, a.loop.one_plant
            rows["flown_loop"] = {
                "b": lp.b, "tau_s": lp.tau, "d_s": lp.d, "b_spin": lp.b_spin,
                "damping_per_s": lp.damping, "fit_pct": a.loop.fit_pct,
                "halves": [{"b": h.b, "lag_s": h.tau + h.d} for h in a.loop.halves],
                "one_plant": None if one is None else one.to_dict(),
                "on_bound": list(a.loop.on_bound),
                "flown": None if ag is None else {
                    "log": ag.measured.to_dict(), "simulated": ag.simulated.to_dict(),
                    "agrees": ag.agrees}}
        o = a.plant
        plants = {"observer": (o.b, o.tau, o.d, o.b_spin)}
        spin = axis == "yaw"
        for name, parts in (("iv", ("G",)), ("closed", ("T",)), ("joint", ("G", "T"))):
            plants[name] = _fit(parts, f, data, coh, spin, effective, a.k_mix, fs)
        as_flown = flown_controller(
            g, sp, {k: np.asarray(v, float) for k, v in prep.conventions.terms(rec, axis).items()},
            spans, fs, a.flown.ki * (rp.factor("i") if rp is not None and rp.factor("i") else 1.0))
        if as_flown is not None:
            band = band_limit_coefficients(STEP_CUTOFF_HZ, fs)
            closed = fit_closed_loop_plant(as_flown, g, sp, spans, k=a.k_mix, spin=axis == "yaw",
                                           b_start=abs(o.b) if o.b else 5e4)
            p = (closed.plant.b, closed.plant.tau, closed.plant.d, closed.plant.b_spin)
            pred = _times(a.measured.t, step_from_response(
                as_flown.f_hz, closed_loop_response(as_flown, closed.plant), fs, a.measured.t,
                band=band))
            t_meas = measured_closed_loop(g, sp, spans, fs)[1]
            t_step = _times(a.measured.t, step_from_response(as_flown.f_hz, t_meas, fs,
                                                             a.measured.t,
                                                             band=band))
            rows["T_step"] = dict(zip(("t50_s", "t90_s", "peak"), t_step))
            rows["closed_identified"] = {
                "b": p[0], "tau_s": p[1], "d_s": p[2], "b_spin": p[3],
                "identified": {"t50_s": pred[0], "t90_s": pred[1], "peak": pred[2],
                               "agrees": _agrees(measured, pred),
                               "agrees_linear": _agrees(linear or measured, pred),
                               "agrees_T_step": _agrees(t_step, pred)}}
        for name, p in plants.items():
            plant = RateAxisPlant(b=p[0], tau=p[1], d=p[2], k=a.k_mix, b_spin=p[3])
            row = {"b": p[0], "tau_s": p[1], "d_s": p[2], "b_spin": p[3]}
            for ctl, pid in (("nominal", a.flown), ("effective", effective)):
                rate = fs if name == "observer" and ctl == "nominal" else FINE_HZ
                pred = _times(a.measured.t, _predict(plant, pid, a.measured.t, rate))
                row[ctl] = {"t50_s": pred[0], "t90_s": pred[1], "peak": pred[2],
                            "agrees": _agrees(measured, pred),
                            "agrees_linear": _agrees(linear or measured, pred)}
            rows[name] = row
        out["axes"][axis] = rows
    return out


def _logs():
    logs = [(ROOT / "datasets/real/bf_ar8_acro/bf_ar8_acro.csv", "bf_ar8_acro"),
            (ROOT / "datasets/real/bf_gecko_flips/bf_gecko_flips.csv", "bf_gecko_flips")]
    if not SHARED.is_dir():
        return logs
    from quadtune.data.importers import read_blackbox

    logs.append((SHARED / "LOG00037.BFL", "LOG00037"))
    whole = max(read_blackbox(SHARED / "btfl_002.bbl"), key=lambda r: len(r.data))
    logs.append((whole, "btfl_002"))
    t = whole.t
    half = float(t[0] + 0.5 * (t[-1] - t[0]))
    for name, keep in (("btfl_002 first half", t < half), ("btfl_002 second half", t >= half)):
        part = replace(whole, data=whole.data[keep].reset_index(drop=True))
        logs.append((part, name))
    sessions = sorted(read_blackbox(SHARED / "btfl_all.bbl"), key=lambda r: -len(r.data))
    for rec in sessions:
        if len(rec.data) * rec.dt >= 20.0:             # at least 20 s of log
            logs.append((rec, f"btfl_all s{rec.meta['recording'].get('session')}"))
    return logs


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", type=Path)
    ap.add_argument("--linear-fit", action="store_true",
                    help="fit the plants on the windows below 500 deg/s only")
    args = ap.parse_args(argv)
    sys.path.insert(0, str(ROOT))
    t0 = time.perf_counter()
    results = []
    for log, label in _logs():
        try:
            results.append(analyse(log, label, linear_fit=args.linear_fit))
        except Exception as exc:  # noqa: BLE001 - a log that cannot be analysed is listed
            results.append({"log": label, "error": f"{type(exc).__name__}: {exc}"})
    methods = ("observer", "iv", "closed", "joint")
    summary = {f"{m}/{c}{suffix}": sum(bool(r.get("axes", {}).get(ax, {}).get(m, {}).get(c, {})
                                            .get("agrees" + suffix))
                                       for r in results for ax in r.get("axes", {}))
               for suffix in ("", "_linear") for m in methods for c in ("nominal", "effective")}
    for suffix in ("", "_linear", "_T_step"):
        summary[f"closed_identified/identified{suffix}"] = sum(
            bool(r.get("axes", {}).get(ax, {}).get("closed_identified", {}).get("identified", {})
                 .get("agrees" + suffix)) for r in results for ax in r.get("axes", {}))
    summary["flown_loop/flown"] = sum(
        bool((r.get("axes", {}).get(ax, {}).get("flown_loop") or {}).get("flown", {})
             and r["axes"][ax]["flown_loop"]["flown"]["agrees"])
        for r in results for ax in r.get("axes", {}))
    summary["flown_loop/flown_off_bounds"] = sum(
        bool((r.get("axes", {}).get(ax, {}).get("flown_loop") or {}).get("flown", {})
             and r["axes"][ax]["flown_loop"]["flown"]["agrees"]
             and not r["axes"][ax]["flown_loop"]["on_bound"])
        for r in results for ax in r.get("axes", {}))
    summary["flown_loop/one_plant"] = sum(
        bool(((r.get("axes", {}).get(ax, {}).get("flown_loop") or {}).get("one_plant") or {})
             .get("holds")) for r in results for ax in r.get("axes", {}))
    summary["axes"] = sum(1 for r in results for ax, v in r.get("axes", {}).items()
                          if v.get("measured"))
    doc = {"results": results, "agreeing_axes": summary, "wall_s": time.perf_counter() - t0}
    text = json.dumps(doc, indent=1, default=float)
    if args.json:
        args.json.write_text(text)
    print(text if not args.json else json.dumps(summary, indent=1))
    for r in results:
        for ax, v in r.get("axes", {}).items():
            m = v.get("measured")
            if not m:
                continue
            lin = v.get("measured_linear") or m
            cells = [f"{r['log']:22s} {ax:5s} meas {1e3 * m['t50_s']:5.1f} {1e3 * m['t90_s']:5.1f}"
                     f" {m['peak']:.2f} (<500: {1e3 * lin['t50_s']:5.1f} {1e3 * lin['t90_s']:5.1f}"
                     f" {lin['peak']:.2f})"]
            fl = v.get("flown_loop")
            if fl and fl["flown"]:
                e, lg = fl["flown"]["simulated"], fl["flown"]["log"]
                cells.append(f"flown_loop b {fl['b']:7.0f} lag {1e3 * (fl['tau_s'] + fl['d_s']):4.1f}"
                             f" a {fl['damping_per_s']:4.2f} fit {fl['fit_pct']:4.1f}% -> log"
                             f" {1e3 * lg['t50_s']:5.1f} {1e3 * lg['t90_s']:5.1f} {lg['peak']:.2f}"
                             f" sim {1e3 * e['t50_s']:5.1f} {1e3 * e['t90_s']:5.1f} {e['peak']:.2f}"
                             f" {'ok' if fl['flown']['agrees'] else '--'}")
            for name in methods + ("closed_identified",):
                if name not in v:
                    continue
                e = v[name]["identified" if name == "closed_identified" else "effective"]
                cells.append(f"{name} b {v[name]['b']:7.0f} lag {1e3 * (v[name]['tau_s'] + v[name]['d_s']):4.1f}"
                             f" -> {1e3 * e['t50_s']:5.1f} {1e3 * e['t90_s']:5.1f} {e['peak']:.2f}"
                             f" {'ok' if e['agrees'] else '--'}{'/ok' if e['agrees_linear'] else '/--'}")
            print(" | ".join(cells), file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
