"""What a stand fit frees, how it is scaled and bounded, and the runs it is fitted on.

A fit moves the physical parameter vector along fixed directions,
``p(theta) = p_nominal + D (theta - theta_nominal)``, one column of ``D`` per free parameter,
scaled so that ``theta`` is 1 at the nominal value (or, for a parameter whose nominal value is
zero, in units of its typical size). ``inertia_scale`` scales all inertia entries of the vehicle
without payload together.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, replace
from os import PathLike

import numpy as np

from quadtune.model import PARAM_NAMES, ArgumentError, InputError, PhysicalParams, Vehicle, as_vehicle

from quadtune.data.recording import Recording, load_recording
from quadtune.identify import defaults as D
from quadtune.stand.run import StandRun, stand_run

__all__ = ["INERTIA_ENTRIES", "Directions", "base_inertia_entries", "check_samples", "directions",
           "stand_runs", "with_fixed"]

INERTIA_ENTRIES = ("ixx", "iyy", "izz", "ixy", "ixz", "iyz")
"""Entries of the inertia tensor [kg m^2] in the parameter vector."""


@dataclass(frozen=True, kw_only=True)
class Directions:
    """The map from scaled free parameters ``theta`` to the physical parameter vector.

    Attributes
    ----------
    names : tuple of str
        Free parameters (:data:`~quadtune.identify.defaults.FREE_PARAMETERS`).
    matrix : numpy.ndarray (len(PARAM_NAMES), k)
        ``D``: change of the parameter vector [SI] per unit of ``theta``.
    scales : numpy.ndarray (k,)
        Physical value [SI] of one unit of ``theta``.
    lower, upper : numpy.ndarray (k,)
        Bounds of ``theta``.
    nominal : numpy.ndarray (k,)
        ``theta`` of the nominal parameters (1, except for parameters whose nominal is 0).
    """

    names: tuple
    matrix: np.ndarray
    scales: np.ndarray
    lower: np.ndarray
    upper: np.ndarray
    nominal: np.ndarray

    def params(self, run: StandRun, theta, theta_nominal=None) -> PhysicalParams:
        """``run``'s parameters moved to ``theta`` (from ``theta_nominal``, default the own)."""
        start = self.nominal if theta_nominal is None else theta_nominal
        return PhysicalParams.from_vector(run.params.to_vector()
                                          + self.matrix @ (np.asarray(theta) - start))

    def physical(self, theta) -> dict:
        """``theta`` in physical units [SI], by name."""
        return {n: float(theta[j] * self.scales[j]) for j, n in enumerate(self.names)}


def base_inertia_entries(run: StandRun) -> dict:
    """Inertia entries [kg m^2] of the vehicle without payload, by name."""
    i = run.vehicle.inertia
    return dict(zip(INERTIA_ENTRIES, (i[0, 0], i[1, 1], i[2, 2], i[0, 1], i[0, 2], i[1, 2])))


def directions(run: StandRun, names: Sequence[str]) -> Directions:
    """The scaled directions, bounds and nominal ``theta`` of the free parameters ``names``.

    Raises
    ------
    InputError
        An unknown free parameter, or ``inertia_scale`` together with ``ixx/iyy/izz``.
    """
    names = list(names)
    unknown = [n for n in names if n not in D.FREE_PARAMETERS]
    if unknown:
        raise InputError(f"cannot free {unknown}; free parameters are {list(D.FREE_PARAMETERS)}",
                         field="free")
    if "inertia_scale" in names and set(names) & {"ixx", "iyy", "izz"}:
        raise InputError("free either inertia_scale or ixx/iyy/izz, not both", field="free")
    base = base_inertia_entries(run)
    p = run.params.to_vector()
    d = np.zeros((len(PARAM_NAMES), len(names)))
    scales, lo, hi = np.ones(len(names)), np.zeros(len(names)), np.zeros(len(names))
    for j, name in enumerate(names):
        if name == "inertia_scale":
            for k in INERTIA_ENTRIES:
                d[PARAM_NAMES.index(k), j] = base[k]
            scales[j] = 1.0
        else:
            k = PARAM_NAMES.index(name)
            nominal = base[name] if name in base else p[k]
            scales[j] = nominal if abs(nominal) > D.NOMINAL_ZERO else D.TYPICAL_SCALE.get(name, 1.0)
            d[k, j] = scales[j]
        b_lo, b_hi = D.PARAMETER_BOUNDS.get(name, (None, None))
        if name.startswith("offset_"):
            b_lo, b_hi = D.OFFSET_BOUNDS_N
        lo[j] = D.THETA_LOWER if b_lo is None else b_lo / scales[j]
        hi[j] = D.THETA_UPPER if b_hi is None else b_hi / scales[j]
    theta = np.ones(len(names))
    for j, name in enumerate(names):
        if name != "inertia_scale" and name not in INERTIA_ENTRIES:
            theta[j] = p[PARAM_NAMES.index(name)] / scales[j]
    return Directions(names=tuple(names), matrix=d, scales=scales, lower=lo, upper=hi,
                      nominal=theta)


def with_fixed(run: StandRun, fixed: Mapping[str, float] | None) -> StandRun:
    """``run`` with some nominal values [SI] replaced (e.g. C_M measured on a thrust stand)."""
    if not fixed:
        return run
    dirs = directions(run, list(fixed))
    target = np.array([float(fixed[n]) for n in dirs.names]) / dirs.scales
    return replace(run, params=dirs.params(run, target))


def stand_runs(recordings, vehicle: Vehicle | None = None, *,
               rotational: str = D.ROTATIONAL) -> list[StandRun]:
    """Each recording interpreted for the model once.

    Parameters
    ----------
    recordings : StandRun, Recording, path, or a sequence of them
        A :class:`~quadtune.stand.run.StandRun` is used as it is (its vehicle and options);
        recordings and paths are interpreted with ``vehicle`` and ``rotational``.
    vehicle : Vehicle or path-like, optional
        A vehicle file is loaded.
    rotational : str

    Returns
    -------
    list of StandRun

    Raises
    ------
    InputError
        No recordings, or one that cannot be loaded or interpreted.
    """
    kinds = "a path, a Recording or a StandRun, or a list of them"
    vehicle = as_vehicle(vehicle)
    if isinstance(recordings, (StandRun, Recording, str, PathLike)):
        recordings = [recordings]
    if not isinstance(recordings, (list, tuple)):
        raise ArgumentError(f"expected {kinds}, got {type(recordings).__name__}",
                            field="recordings")
    runs = []
    for item in recordings:
        if isinstance(item, StandRun):
            runs.append(item)
            continue
        if not isinstance(item, (Recording, str, PathLike)):
            raise ArgumentError(f"expected {kinds}, got a list holding "
                                f"{type(item).__name__}", field="recordings")
        rec = item if isinstance(item, Recording) else load_recording(item)
        runs.append(stand_run(rec, vehicle, rotational=rotational))
    if not runs:
        raise InputError("no recordings to fit", field="recordings")
    return runs


def check_samples(runs) -> None:
    """Refuse a fit of more samples than :data:`~quadtune.identify.defaults.FIT_MAX_SAMPLES`
    (its memory grows with them), naming the recordings and their samples.

    Raises
    ------
    InputError
    """
    total = sum(run.n for run in runs)
    if total > D.FIT_MAX_SAMPLES:
        named = ", ".join(f"{run.recording.name} ({run.n})" for run in runs[:4])
        raise InputError(f"the fit's recordings hold {total} samples ({named}), more than the "
                         f"{D.FIT_MAX_SAMPLES} one fit takes (its memory grows with them, about "
                         "2 kB a sample); fit a part of them, e.g. the manoeuvres, or fewer "
                         "recordings", path=runs[0].recording.path, field="t")
