"""An emulator of the paper's measuring chain, and the recordings ``quadtune generate`` ships.

The chain (paper, Fig. 14): the operator's desired angle goes to the flight controller (FC); the
FC drives the motors; each motor's thrust is measured by two load cells (16-bit ADC,
0.0579625 g/bit per sensor, noise, tare) and TEMA-filtered; the dynamic model turns the measured
thrusts into attitude angles, and the servo platform tilts the FC to those angles, closing the
loop. The emulated "truth" (inertia, motor lag, delay, C_M, thrust filter) may differ from the
nominal vehicle file, so that fitting has something to find; it is written to the sidecar.
"""

from __future__ import annotations

import math
import os
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path

import casadi as ca
import numpy as np
import pandas as pd

from quadtune.model import (FCConfig, Gains, InputError, ModelOptions, Payload, PhysicalParams,
                            Plant, Vehicle)
from quadtune.model.controller import fc_update

from quadtune.data.recording import G_PER_BIT, GRAMS_FORCE_TO_N, Recording
from quadtune.stand.defaults import (EMULATOR_ADC_BITS, EMULATOR_CELL_IMBALANCE,
                                     EMULATOR_NOISE_COUNTS, EMULATOR_TARE_RANGE,
                                     EMULATOR_TEMA_ALPHA, TRUTH_C_M, TRUTH_DELAY_S,
                                     TRUTH_INERTIA_SCALE, TRUTH_TAU_MOTOR_S)

__all__ = ["DATASETS", "PAYLOAD_100G", "PROFILES", "Profile", "StandSettings", "TruthChanges",
           "emulate", "generate_datasets", "setpoint_profile", "steps_profile", "table_profile"]


@dataclass(frozen=True)
class StandSettings:
    """The measuring stand.

    Attributes
    ----------
    g_per_bit : float
        Resolution of one load cell [g/bit] (paper: 0.0579625).
    noise_counts : float
        Standard deviation of each cell's noise [ADC counts].
    tema_alpha : float
        TEMA smoothing factor per FC period (0, 1].
    cell_imbalance : float
        Spread of the share of a motor's thrust that falls on its first cell (0.5 +- this).
    tare_range : tuple of 2 ints
        Range of the cells' zero offsets [ADC counts].
    adc_bits : int
        ADC resolution [bits] (paper: 16).
    """

    g_per_bit: float = G_PER_BIT
    noise_counts: float = EMULATOR_NOISE_COUNTS
    tema_alpha: float = EMULATOR_TEMA_ALPHA
    cell_imbalance: float = EMULATOR_CELL_IMBALANCE
    tare_range: tuple = EMULATOR_TARE_RANGE
    adc_bits: int = EMULATOR_ADC_BITS


@dataclass(frozen=True)
class TruthChanges:
    """How the emulated vehicle differs from the nominal vehicle file.

    Attributes
    ----------
    inertia_scale : tuple of 3 floats
        Factors on Ixx, Iyy, Izz.
    tau_motor : float or None
        Motor time constant [s] (None: the file's).
    delay : float
        Command-to-motor transport delay [s].
    c_m : float or None
        Reaction torque per thrust [m] (None: the file's).
    """

    inertia_scale: tuple = TRUTH_INERTIA_SCALE
    tau_motor: float | None = TRUTH_TAU_MOTOR_S
    delay: float = TRUTH_DELAY_S
    c_m: float | None = TRUTH_C_M

    def apply(self, params: PhysicalParams) -> PhysicalParams:
        """The truth parameters from the nominal ones."""
        inertia = params.inertia.copy()
        scale = np.sqrt(np.outer(self.inertia_scale, self.inertia_scale))
        inertia = inertia * scale  # keeps the tensor positive definite and symmetric
        return params.replace(
            inertia=inertia,
            tau_motor=params.tau_motor if self.tau_motor is None else self.tau_motor,
            delay=self.delay, c_m=params.c_m if self.c_m is None else self.c_m)


def steps_profile(t, levels, ramp: float = 0.4) -> np.ndarray:
    """Piecewise-constant ``levels = [(t_start [s], value), ...]`` from 0, joined by
    raised-cosine ramps of ``ramp`` [s], at the times ``t`` [s] (values in any unit)."""
    out = np.zeros_like(t)
    prev = 0.0
    for t0, value in levels:
        s = np.clip((t - t0) / ramp, 0, 1)
        out += (value - prev) * (0.5 - 0.5 * np.cos(np.pi * s))
        prev = value
    return out


def _chirp(t, f0, f1, amplitude, t0=1.0, t1=None):
    t1 = t[-1] - 1.0 if t1 is None else t1
    tau = np.clip(t - t0, 0, t1 - t0)
    k = (f1 - f0) / (t1 - t0)
    window = np.clip((t - t0) / 0.5, 0, 1) * np.clip((t1 - t) / 0.5, 0, 1)
    return amplitude * window * np.sin(2 * np.pi * (f0 * tau + 0.5 * k * tau ** 2))


# the paper's setpoint levels: (start [s], angle [deg]) of Figs 16 and 19
_FIG16 = [(2.0, -11.96), (6.0, 0.0), (10.0, 12.06), (14.0, 0.0)]
_FIG19 = [(1.5, 8.0), (4.5, -10.0), (8.0, 5.0), (11.0, -6.0), (14.0, 0.0)]

@dataclass(frozen=True, kw_only=True)
class Profile:
    """An operator input of the emulated stand.

    Attributes
    ----------
    duration_s : float
        Length of the run [s].
    angles : callable
        ``angles(t) -> {axis: desired angle [deg]}`` for the times ``t`` [s]; axes left out
        stay at 0 deg.
    """

    duration_s: float
    angles: Callable[[np.ndarray], dict]


def _ident_chirps(t):
    return {"roll": _chirp(t, 0.2, 4.0, 5.0), "pitch": _chirp(t, 0.25, 4.5, 5.0, t0=1.3),
            "yaw": _chirp(t, 0.1, 1.5, 1.5, t0=1.6)}


PROFILES = {
    "pitch_fig16": Profile(duration_s=17.0,
                           angles=lambda t: {"pitch": steps_profile(t, _FIG16)}),
    "pitch_fig19": Profile(duration_s=17.0,
                           angles=lambda t: {"pitch": steps_profile(t, _FIG19)}),
    "roll_fig16": Profile(duration_s=17.0, angles=lambda t: {"roll": steps_profile(t, _FIG16)}),
    "yaw_steps": Profile(duration_s=12.0, angles=lambda t: {
        "yaw": steps_profile(t, [(1.5, 2.0), (5.0, -1.5), (8.5, 0.0)], 0.8)}),
    "ident_chirp": Profile(duration_s=20.0, angles=_ident_chirps),
    "ident_chirp_60s": Profile(duration_s=60.0, angles=_ident_chirps),
}
"""Operator inputs by name."""


def setpoint_profile(name, rate_hz: float) -> tuple[np.ndarray, dict]:
    """Times [s] and desired angles [deg] of a profile: a name of :data:`PROFILES` or a
    :class:`Profile`."""
    if isinstance(name, Profile):
        profile = name
    elif name not in PROFILES:
        raise InputError(f"unknown profile '{name}', expected one of {list(PROFILES)}",
                         field="profile")
    else:
        profile = PROFILES[name]
    t = np.arange(int(round(profile.duration_s * rate_hz))) / rate_hz
    angles = {axis: np.zeros_like(t) for axis in ("roll", "pitch", "yaw")}
    angles.update(profile.angles(t))
    return t, angles


def table_profile(rec: Recording) -> Profile:
    """A recording's desired angles (``roll_sp, pitch_sp, yaw_sp`` [deg], e.g. a plan's CSV) as
    an operator profile, linearly interpolated between its samples."""
    t = rec.t - rec.t[0]
    columns = {a: rec.data[f"{a}_sp"].to_numpy(float) for a in ("roll", "pitch", "yaw")
               if rec.has(f"{a}_sp")}
    if not columns:
        raise InputError("no desired angles (roll_sp, pitch_sp, yaw_sp) to play",
                         path=rec.path, field="roll_sp")
    return Profile(duration_s=float(t[-1] + rec.dt),
                   angles=lambda tt: {a: np.interp(tt, t, v) for a, v in columns.items()})


class _FCStep:
    """The FC's cascaded loop as one numeric CasADi function."""

    def __init__(self, dt):
        xc, ang, rates, sp = (ca.SX.sym(n, k) for n, k in (("xc", 6), ("ang", 3), ("rates", 3), ("sp", 4)))
        gains, fc = ca.SX.sym("gains", 18), ca.SX.sym("fc", 24)
        out = fc_update(xc, ang, rates, sp, gains, fc, dt)
        self.f = ca.Function("fc_step", [xc, ang, rates, sp, gains, fc], list(out),
                             ["xc", "angles", "rates", "sp", "gains", "fc"],
                             ["xc_next", "thrust_sp", "rate_sp", "torque"])


def emulate(vehicle: Vehicle, profile="pitch_fig16", *, payload: Payload | None = None,
            truth: TruthChanges = TruthChanges(), stand: StandSettings = StandSettings(),
            gains: Gains | None = None, seed: int = 0,
            options: ModelOptions | None = None) -> Recording:
    """Run the emulated stand on an operator profile; return the recording.

    Parameters
    ----------
    vehicle : Vehicle
        Nominal vehicle: the FC is configured for it (mixer, gains from its ``[fc]``).
    profile : str or Profile
        Operator input: a name of :data:`PROFILES`, or a :class:`Profile` (e.g. a plan's
        programme, :func:`table_profile`).
    payload : Payload, optional
        Added to the emulated vehicle only (the FC keeps its gains and mixer).
    truth : TruthChanges
        How the emulated vehicle differs from the file.
    stand : StandSettings
    gains : Gains, optional
        FC gains (default: the vehicle file's ``[fc.gains]``).
    seed : int
        Seed of the noise and of the stand's tare and cell imbalance.
    options : ModelOptions, optional
        Rigid-body form and substeps (loop rate from the vehicle's FC).

    Returns
    -------
    Recording
        Columns ``t, roll_sp, pitch_sp, yaw_sp, roll, pitch, yaw, p, q, r, p_sp, q_sp, r_sp,
        thrust_1..4`` (measured and TEMA-filtered, the model's input) ``, cmd_1..4, load_1..8,
        throttle``; sidecar with vehicle, FC, payload, stand and truth.
    """
    fc = FCConfig.from_vehicle(vehicle)
    options = options or ModelOptions(loop_rate_hz=fc.loop_rate_hz)
    dt = options.dt
    if gains is None:
        gains = Gains.from_dict(vehicle.fc["gains"], path=vehicle.path, prefix="fc.gains")
    p_true = truth.apply(vehicle.physical_params(payload)).replace(tema_alpha=stand.tema_alpha)
    rng = np.random.default_rng(seed)
    tare = rng.integers(*stand.tare_range, size=8)
    share = 0.5 + rng.uniform(-stand.cell_imbalance, stand.cell_imbalance, size=4)
    counts_per_newton = 1.0 / (stand.g_per_bit * GRAMS_FORCE_TO_N)

    t, angles_deg = setpoint_profile(profile, options.loop_rate_hz)
    label = "programme" if isinstance(profile, Profile) else profile
    n = t.size
    sp = np.column_stack([np.radians(angles_deg[a]) for a in ("roll", "pitch", "yaw")]
                         + [np.full(n, vehicle.mass * p_true.g)])
    fc_step = _FCStep(dt).f
    replay = Plant(options).replay_step
    gv, fv, pv = gains.to_vector(), fc.to_vector(), p_true.to_vector()

    nd = int(math.ceil(p_true.delay / dt)) + 1
    decay = math.exp(-dt / p_true.tau_motor)
    hover = p_true.hover_thrust()
    thrust = hover.copy()
    cmd_hist = [np.clip((hover - p_true.thrust_min) / (p_true.thrust_max - p_true.thrust_min), 0, 1)] * (nd + 1)
    ema = None
    x_rb = np.zeros(12)
    xc = np.zeros(6)

    rec = {k: np.empty(n) for k in ("roll", "pitch", "yaw", "p", "q", "r", "p_sp", "q_sp", "r_sp")}
    meas_out, cmd_out, loads_out = np.empty((n, 4)), np.empty((n, 4)), np.empty((n, 8))
    s = p_true.delay / dt
    k0, w1 = int(math.floor(s)), s - math.floor(s)
    for k in range(n):
        # FC reads the platform's (modelled) angles and rates
        xc_next, thrust_sp, rate_sp, _ = fc_step(xc, x_rb[6:9], x_rb[9:12], sp[k], gv, fv)
        xc = np.asarray(xc_next).ravel()
        cmd = (np.asarray(thrust_sp).ravel() - fc.thrust_min) / (fc.thrust_max - fc.thrust_min)
        cmd_hist = [cmd] + cmd_hist[:-1]
        delayed = (1 - w1) * cmd_hist[k0] + w1 * cmd_hist[min(k0 + 1, nd)]
        target = np.clip(p_true.motor_gain * (p_true.thrust_min + delayed * (p_true.thrust_max - p_true.thrust_min))
                         + p_true.motor_offset, p_true.thrust_min, p_true.thrust_max)
        # the stand measures the motors' thrust at the start of the period
        cells = np.repeat(thrust, 2) * np.column_stack([share, 1 - share]).ravel()
        counts = np.round(cells * counts_per_newton + tare + rng.normal(0, stand.noise_counts, 8))
        counts = np.clip(counts, 0, 2 ** stand.adc_bits - 1)
        measured = ((counts - tare) / counts_per_newton).reshape(4, 2).sum(axis=1)
        if ema is None:  # the filter starts at the first sample
            ema = np.tile(measured, (3, 1))
        ema[0] += stand.tema_alpha * (measured - ema[0])
        ema[1] += stand.tema_alpha * (ema[0] - ema[1])
        ema[2] += stand.tema_alpha * (ema[1] - ema[2])
        filtered = 3 * ema[0] - 3 * ema[1] + ema[2]
        for i, name in enumerate(("roll", "pitch", "yaw", "p", "q", "r")):
            rec[name][k] = x_rb[6 + i]
        for i, name in enumerate(("p_sp", "q_sp", "r_sp")):
            rec[name][k] = float(rate_sp[i])
        meas_out[k], cmd_out[k], loads_out[k] = filtered, cmd, counts
        # the model integrates the measured thrust; the motors follow their commands
        x_rb = np.asarray(replay(x_rb, filtered, pv)).ravel()
        thrust = target + (thrust - target) * decay

    cols = {"t": t}
    for a in ("roll", "pitch", "yaw"):
        cols[f"{a}_sp"] = angles_deg[a]
    for name in rec:
        cols[name] = np.degrees(rec[name])
    for i in range(4):
        cols[f"thrust_{i + 1}"] = meas_out[:, i]
    for i in range(4):
        cols[f"cmd_{i + 1}"] = cmd_out[:, i]
    for i in range(8):
        cols[f"load_{i + 1}"] = loads_out[:, i].astype(np.int64)
    cols["throttle"] = sp[:, 3]
    meta = {
        "recording": {"source": "generated", "origin": f"quadtune emulator, profile {label}, seed {seed}",
                      "licence": "MIT (generated by quadtune)",
                      "description": f"emulated stand run '{label}'"
                                     + (f" with payload {payload.mass:g} kg" if payload else "")},
        "vehicle": {"layout": vehicle.layout.name},
        "fc": {"firmware": "quadtune", "loop_rate_hz": fc.loop_rate_hz, "gains": gains.to_dict(),
               "rate_max_deg_s": [math.degrees(v) for v in fc.rate_max],
               "i_limit_nm": list(fc.i_limit)},
        "stand": {"g_per_bit": stand.g_per_bit, "tare": [int(v) for v in tare],
                  "cells": [[1, 2], [3, 4], [5, 6], [7, 8]], "tema_alpha": stand.tema_alpha,
                  "noise_counts": stand.noise_counts, "thrust_columns": "TEMA-filtered"},
        "truth": {"changes": {k: (list(v) if isinstance(v, tuple) else v)
                              for k, v in asdict(truth).items() if v is not None},
                  "params": p_true.to_dict()},
    }
    if payload is not None:
        meta["payload"] = {"mass_kg": payload.mass, "offset_m": list(payload.offset)}
    return Recording(pd.DataFrame(cols), meta)


PAYLOAD_100G = Payload(0.1, (0.0, 0.0, 0.05))
"""The payload of the paper's Figs 17 and 19: 100 g, 5 cm below the centre of mass [kg, m]."""

DATASETS = {
    "paper_pitch_fig16": dict(profile="pitch_fig16", seed=16),
    "paper_pitch_fig17_payload100g": dict(profile="pitch_fig16", payload=PAYLOAD_100G, seed=17),
    "paper_pitch_fig19_payload100g": dict(profile="pitch_fig19", payload=PAYLOAD_100G, seed=19),
    "paper_roll_fig16": dict(profile="roll_fig16", seed=21),
    "paper_yaw_steps": dict(profile="yaw_steps", seed=22),
    "paper_ident_chirp": dict(profile="ident_chirp", seed=23),
}
"""The shipped recordings: name -> arguments of :func:`emulate`."""


def generate_datasets(vehicle: Vehicle, vehicle_path: Path, out_dir, names=None,
                      overwrite: bool = True) -> list[Path]:
    """Write the :data:`DATASETS` recordings (CSV + sidecar) into ``out_dir``.

    Parameters
    ----------
    vehicle : Vehicle
        The nominal vehicle.
    vehicle_path : pathlib.Path
        Its file, named relative to ``out_dir`` in each sidecar's ``[vehicle].file``.
    out_dir : path-like
    names : list of str, optional
        Some of :data:`DATASETS` (default: all).
    overwrite : bool
        Replace existing files.

    Returns
    -------
    list of pathlib.Path
        The CSV files written.
    """
    out_dir = Path(out_dir)
    names = list(DATASETS) if not names else list(names)
    unknown = [n for n in names if n not in DATASETS]
    if unknown:
        raise InputError(f"unknown dataset(s) {unknown}, expected some of {list(DATASETS)}",
                         field="--name")
    written = []
    rel = os.path.relpath(Path(vehicle_path).resolve(), out_dir.resolve())
    for name in names:
        rec = emulate(vehicle, **DATASETS[name])
        meta = dict(rec.meta)
        meta["vehicle"] = {"file": Path(rel).as_posix(), "layout": vehicle.layout.name}
        rec = Recording(rec.data, meta)
        written.append(rec.save(out_dir / f"{name}.csv", overwrite=overwrite, float_format="%.7g"))
    return written
