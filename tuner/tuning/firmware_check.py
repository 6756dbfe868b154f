"""What the written parameter files fly: each firmware's file from the proposal, the gains its
rounded values represent, and those gains checked on the hard model like the proposal.

A term rounded to 0 is a term the quadcopter no longer has; a value outside the firmware's
range is refused by the firmware. So the verdict judges the files, not the exact proposal:
:func:`check_files` writes each file's content (:func:`quadtune.firmware.propose.propose`), takes
back the physical gains it flies (:func:`~quadtune.firmware.propose.physical_gains_of`), and
evaluates them on the same hard model and constraints when they differ from the proposal.

With a target firmware (``TuneSpec.firmware``), :func:`gain_limits` bounds the NLP by that
firmware's parameter ranges (in physical units) and :func:`structure_options` makes the model
run its controller structure (where D acts, the yaw torque low-pass).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from quadtune.model import AXES, Gains, InputError, Vehicle

from quadtune.firmware.base import FirmwareFile
from quadtune.firmware.filters import firmware_params
from quadtune.firmware.thrust import ThrustCurve
from quadtune.firmware.propose import (controller_structure, physical_bounds, physical_gains_of,
                                       propose)
from quadtune.tuning.defaults import DEFAULT_FIRMWARES, FLOWN_RTOL

__all__ = ["FirmwareCheck", "target_firmwares", "structure_options", "model_filters", "tied_gains", "tied_axes", "snapper",
           "gain_limits", "check_files", "thrust_curve_of"]


@dataclass(frozen=True, kw_only=True)
class FirmwareCheck:
    """One firmware's file for the proposal and whether what it flies passes the checks.

    Attributes
    ----------
    file : FirmwareFile
        The file's content, its parameter rows and the values it cannot hold (``problems``);
        rendered DO NOT FLASH: only the run's verdict makes a file flashable
        (:func:`quadtune.firmware.propose.with_verdict`).
    flown : Gains
        The physical gains the written (rounded) values represent.
    rounded : bool
        ``flown`` differs from the proposal (relative tolerance
        :data:`~quadtune.tuning.defaults.FLOWN_RTOL`), so it is checked on its own when the
        file is representable.
    evaluations : list of ScenarioEvaluation or None
        The hard-model checks of ``flown`` per scenario (None: the proposal's own apply, or the
        file holds values its firmware refuses and is not flashable anyway).
    objective : float
        The spec's aggregate objective of ``flown`` (the proposal's when not rounded; nan when
        not checked).
    target : bool
        The spec's target firmware: its structure was simulated and its ranges bounded the NLP.
    error : str
        Why the file's values stand for no valid gains (e.g. a cutoff of 0), or "".
    source : str
        Whose gains the file holds: ``"proposal"`` (the run's proposal, the physical optimum
        without a target firmware) or ``"family box"`` (re-solved inside this firmware's box,
        :mod:`quadtune.tuning.families`).
    box_cost : float
        ``objective`` over the unbounded optimum's [1]: what this firmware's box costs (1: none;
        nan: no gains in the box pass).
    reason : str
        The physical reason no gains inside the firmware's box pass, or "".
    how : str
        How a family's gains were found (IPOPT start, re-solves, pull-back), or "".
    """

    file: FirmwareFile
    flown: Gains
    rounded: bool
    evaluations: list | None
    objective: float
    target: bool
    error: str = ""
    source: str = "proposal"
    box_cost: float = float("nan")
    reason: str = ""
    how: str = ""

    @property
    def label(self) -> str:
        """``"family@version"``."""
        return self.file.label

    @property
    def checks_hold(self) -> bool | None:
        """Every constraint holds for the flown gains in every scenario (None: not checked
        separately, the proposal's checks apply)."""
        return None if self.evaluations is None else all(e.ok for e in self.evaluations)

    @property
    def failing(self) -> list:
        """``(scenario, check)`` that fail for the flown gains."""
        return [(e.name, k) for e in (self.evaluations or []) for k, ok in e.checks.items() if not ok]

    def to_dict(self) -> dict:
        """JSON-ready summary (result.json's ``firmware``)."""
        return {"firmware": self.label, "file": self.file.file_name, "target": self.target,
                "representable": self.file.representable,
                "problems": [{"parameter": p.parameter, "value": p.value, "range": p.range,
                              "reason": p.reason} for p in self.file.problems],
                "rounded": self.rounded, "checks_hold": self.checks_hold,
                "failing": [{"scenario": s, "check": c} for s, c in self.failing],
                "objective": self.objective, "flown": self.flown.to_dict(), "error": self.error,
                "source": self.source, "proposal": self.file.proposal.to_dict(),
                "box_cost": self.box_cost, "reason": self.reason, "how": self.how}


def thrust_curve_of(vehicle: Vehicle):
    """The vehicle file's measured motor curve (``[motor] thrust_curve``) as the firmware room's
    :class:`~quadtune.firmware.thrust.ThrustCurve`, or None (thrust linear over the range)."""
    pts = getattr(vehicle.motor, "thrust_curve", None)
    if not pts:
        return None
    return ThrustCurve(output=np.array([p[0] for p in pts]), thrust=np.array([p[1] for p in pts]))


def target_firmwares(spec) -> tuple:
    """The firmwares whose files a run writes: the spec's target, or one default version of
    each family (:data:`~quadtune.tuning.defaults.DEFAULT_FIRMWARES`)."""
    return (spec.firmware,) if spec.firmware else DEFAULT_FIRMWARES


def structure_options(firmware: str | None, vehicle: Vehicle | None = None) -> dict:
    """The :class:`~quadtune.model.ModelOptions` fields of the firmware's controller structure
    (``d_term``, ``yaw_torque_cutoff_hz``, the gyro and D-path filter chains read from the
    vehicle's ``[fc.params]`` or the firmware's defaults); empty for None (quadtune's generic
    loop, no filters: the paper's stand FC)."""
    if not firmware:
        return {}
    s = controller_structure(firmware, params=firmware_params(vehicle), vehicle=vehicle)
    # the output filters low-pass the whole axis output (PX4 MC_YAW_TQ_CUTOFF)
    yaw = [f.cutoff_hz for f in s.output_filters.get("yaw", ()) if f.cutoff_hz > 0]
    return {"d_term": s.d_on, "yaw_torque_cutoff_hz": float(yaw[0]) if yaw else 0.0,
            **model_filters(s)}


def model_filters(structure) -> dict:
    """The :class:`~quadtune.model.ModelOptions` filter chains of a controller structure: its
    gyro chain, and the D-path stages that no gain carries (the D-term PT1 at ``d_cutoff_hz``
    is the gains' own)."""
    return {"gyro_filters": tuple(f.model_stage() for f in structure.gyro_filters if f.cutoff_hz > 0),
            "d_filters": tuple(f.model_stage() for f in structure.d_filters
                               if f.cutoff_hz > 0 and f.gain_field is None)}


def tied_gains(firmware: str | None) -> tuple:
    """The gains roll and pitch share in one of the firmware's parameters (empty for None)."""
    return controller_structure(firmware).shared_roll_pitch if firmware else ()


def tied_axes(firmware: str | None) -> tuple:
    """The gains all three axes share in one parameter (``d_cutoff_hz`` where the firmware
    stores one D-term cutoff; empty for None)."""
    return ("d_cutoff_hz",) if firmware and controller_structure(firmware).shared_d_cutoff else ()


def snapper(vehicle: Vehicle, firmware: str | None):
    """``Gains -> Gains or None``: the gains the firmware's file for them flies, or None when
    the file cannot hold them (a value out of range, a term lost to rounding); None for no
    firmware."""
    if not firmware:
        return None

    curve = thrust_curve_of(vehicle)

    def snap(gains: Gains):
        file = propose(vehicle, gains, firmware, thrust_curve=curve)
        if not file.representable:
            return None
        try:
            return physical_gains_of(file)
        except InputError:
            return None

    return snap


def gain_limits(vehicle: Vehicle, firmware: str | None) -> dict:
    """``{(axis, field): (low, high)}`` [physical units]: what the firmware's parameter ranges
    can represent (empty for None)."""
    if not firmware:
        return {}
    bounds = physical_bounds(vehicle, firmware, thrust_curve=thrust_curve_of(vehicle))
    return {(axis, name): (float(r.low), float(r.high))
            for axis in AXES for name, r in bounds.axis(axis).items()}


def check_files(vehicle: Vehicle, gains: Gains, firmwares, evaluate_gains, aggregate_of,
                proposal_objective: float, target: str | None, note: str = "") -> list:
    """Each firmware's file for ``gains`` and the hard-model checks of what it flies.

    Parameters
    ----------
    vehicle : Vehicle
        The nominal vehicle (the FC's configuration).
    gains : Gains
        The proposal (physical units).
    firmwares : sequence of str
        ``"family@version"`` of each file to write.
    evaluate_gains : callable
        ``Gains -> list of ScenarioEvaluation`` on the run's hard model.
    aggregate_of : callable
        ``list of ScenarioEvaluation -> float``, the spec's objective.
    proposal_objective : float
        The proposal's objective (used when the file holds the proposal exactly).
    target : str or None
        The spec's target firmware.
    note : str
        One line for the files' headers.

    Returns
    -------
    list of FirmwareCheck
    """
    out = []
    g0 = gains.to_vector()
    curve = thrust_curve_of(vehicle)
    for fw in firmwares:
        # DO NOT FLASH until the run's verdict allows it (quadtune.app.verdict.decide)
        file = propose(vehicle, gains, fw, note=note, thrust_curve=curve, flashable=False)
        try:
            flown = physical_gains_of(file)
        except InputError as exc:   # written values that no physical gains match
            out.append(FirmwareCheck(file=file, flown=gains, rounded=True, evaluations=None,
                                     objective=float("nan"), target=bool(target) and fw == target,
                                     error=str(exc)))
            continue
        rounded = not np.allclose(flown.to_vector(), g0, rtol=FLOWN_RTOL, atol=0.0)
        # a file the firmware refuses is DO NOT FLASH already: what it would fly is not checked
        checked = rounded and file.representable
        evaluations = evaluate_gains(flown) if checked else None
        objective = aggregate_of(evaluations) if checked else (
            proposal_objective if not rounded else float("nan"))
        out.append(FirmwareCheck(file=file, flown=flown, rounded=rounded, evaluations=evaluations,
                                 objective=float(objective), target=bool(target) and fw == target))
    return out
