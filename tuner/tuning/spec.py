"""What to tune for: :class:`Scenario` and :class:`TuneSpec`, with their one schema.

``TuneSpec.to_dict`` / ``TuneSpec.from_dict`` are the only spelling of a spec as data: the TOML
file (:meth:`TuneSpec.from_toml`), the ``"spec"`` entry of ``result.json`` and anything that reads
a spec back go through them, and ``TuneSpec.from_dict(spec.to_dict()) == spec``.
"""

from __future__ import annotations

import tomllib
from dataclasses import dataclass, field, fields, replace
from pathlib import Path

import numpy as np

from quadtune.model import AXES, InputError, Payload, PhysicalParams, Vehicle, known_keywords
from quadtune.data.inputs import read_text
from quadtune.firmware.base import parse_firmware
from quadtune.tuning.defaults import (AXIS_WEIGHT_MAX, D_NOISE_FLOOR_PCT, DE_MAXITER,
                                      DE_MAXITER_LIMIT, DISTURBANCE_MAX_NM, MAX_D_NOISE_GROWTH,
                                      MAX_ITER, MAX_ITER_LIMIT,
                                      MULTISTART_LIMIT, RATE_I_MIN_FRACTION, SEED_LIMIT,
                                      TRUST_FACTOR)
from quadtune.tuning.spec_checks import (axis_table, flag, gain_names, number, offset_box,
                                         payload_masses, payload_range, setting, whole_number)

__all__ = ["Scenario", "TuneSpec", "TUNABLE_GAINS", "START_RULES", "D_FILTER_RULES",
           "scenario_params", "payload_scenario"]

START_RULES = ("screened", "informed")
"""Which IPOPT starts a tune runs (:attr:`TuneSpec.starts`)."""

D_FILTER_RULES = ("auto", "keep")
"""Whether a stand tune moves the D-term cutoff (:attr:`TuneSpec.d_filter`)."""

TUNABLE_GAINS = ("angle_p", "rate_p", "rate_i", "rate_d", "d_cutoff_hz", "rate_ff")
"""The per-axis gains a spec may tune (``TuneSpec.variables``)."""

_FLOAT_FIELDS = ("duration_s", "doublet_s", "reference_window_s", "rate_weight", "effort_weight",
                 "disturbance_weight", "headroom", "overshoot_max", "settling_time_s",
                 "phase_margin_deg", "gain_margin_db", "trust_factor", "rate_i_min_fraction",
                 "d_noise_growth_max", "d_noise_floor_pct")
_TUPLE_FIELDS = ("payload_range_kg", "payload_offset_m", "variables")

@known_keywords
@dataclass(frozen=True)
class Scenario:
    """A vehicle variant the gains must work for.

    Attributes
    ----------
    name : str
    payload : Payload or None
        Added to the (fitted) vehicle.
    inertia_scale : float
        Factor on the inertia (uncertainty).
    thrust_scale : float
        Factor on every motor's thrust gain (uncertainty).
    """

    name: str
    payload: Payload | None = None
    inertia_scale: float = 1.0
    thrust_scale: float = 1.0

    def __post_init__(self):
        if not isinstance(self.name, str) or not self.name:
            raise InputError(f"expected a non-empty name, got {self.name!r}", field="name")
        if self.payload is not None and not isinstance(self.payload, Payload):
            raise InputError(f"expected a Payload or None, got {type(self.payload).__name__}",
                             field="payload")
        for name in ("inertia_scale", "thrust_scale"):
            value = number(getattr(self, name), name)
            if not 0.1 <= value <= 10:
                raise InputError(f"expected a factor in [0.1, 10], got {value:g}", field=name)
            object.__setattr__(self, name, value)

    def to_dict(self) -> dict:
        """JSON-ready: ``{"name", "payload": {"mass", "offset", "size"} or None, "inertia_scale",
        "thrust_scale"}`` (mass [kg], offset and size [m])."""
        pl = self.payload
        return {"name": self.name,
                "payload": None if pl is None else {"mass": pl.mass, "offset": list(pl.offset),
                                                    "size": list(pl.size)},
                "inertia_scale": self.inertia_scale, "thrust_scale": self.thrust_scale}

    @classmethod
    def from_dict(cls, d: dict, default_name: str = "scenario") -> "Scenario":
        """The inverse of :meth:`to_dict`.

        A TOML file may also give the payload flat, as ``payload_mass_kg`` [kg] and
        ``payload_offset_m`` [m] (a mass of 0 or none: no payload).

        Parameters
        ----------
        d : dict
            The scenario's settings.
        default_name : str
            Its name when ``d`` has none.
        """
        if not isinstance(d, dict):
            raise InputError(f"expected a table, got {d!r}", field="scenarios")
        known = {"name", "payload", "payload_mass_kg", "payload_offset_m", "inertia_scale",
                 "thrust_scale"}
        unknown = sorted(set(d) - known)
        if unknown:
            raise InputError(f"unknown setting(s) {unknown}, expected some of {sorted(known)}",
                             field="scenarios")
        payload = None
        if d.get("payload") is not None:
            pl = d["payload"]
            if not isinstance(pl, dict) or "mass" not in pl:
                raise InputError(f"expected a table with mass, offset, size, got {pl!r}",
                                 field="scenarios.payload")
            payload = Payload(number(pl["mass"], "scenarios.payload.mass"),
                              tuple(pl.get("offset", (0.0, 0.0, 0.0))),
                              tuple(pl.get("size", (0.0, 0.0, 0.0))))
        elif d.get("payload_mass_kg"):
            payload = Payload(number(d["payload_mass_kg"], "scenarios.payload_mass_kg"),
                              tuple(d.get("payload_offset_m", (0, 0, 0))))
        return cls(str(d.get("name", default_name)), payload,
                   number(d.get("inertia_scale", 1.0), "scenarios.inertia_scale"),
                   number(d.get("thrust_scale", 1.0), "scenarios.thrust_scale"))


@known_keywords
@dataclass(frozen=True)
class TuneSpec:
    """What to tune for (TOML file or Python object).

    Every setting is refused at construction (:class:`~quadtune.model.errors.InputError` naming
    the field, its unit and its allowed range) when it has the wrong type or lies outside what a
    multirotor loop can be asked for.

    Units, one convention for the spec, the tables and the report: each name ends in its unit
    (``_deg`` degrees, ``_s`` seconds, ``_hz`` hertz, ``_db`` decibels, ``_kg`` kilograms,
    ``_m`` metres, ``_nm`` newton metres); a name without a unit is a fraction or a factor
    (``overshoot_max = 0.05`` is 5 %, ``headroom = 0.05`` is 5 % of the motor command range).
    Percent is a unit like the others, ``_pct``: ``overshoot_max = 0.05`` (a fraction) and a
    measured ``overshoot_pct = 5.0`` are the same 5 %. Tables (``TuneResult.to_pandas()``,
    ``result.json``) and the report follow the same rule.

    Attributes
    ----------
    scenarios : tuple of Scenario
        Empty: nominal only (the CLI adds the payload scenario).
    payload_range_kg : tuple or None
        ``(min, max, n)``: n payload masses sampled at ``payload_offset_m``, each a fixed
        scenario (the interval between them is not checked; see ``payload_mass_kg``);
        ``0 <= min < max <= 200`` kg, ``n`` a whole number in ``[2, PAYLOAD_RANGE_MAX_N]``.
    payload_mass_kg : tuple or None
        ``(min, max)`` [kg]: every payload in the interval, at every offset of
        ``payload_offset_m``. The solver starts from its ends and midpoint (at the offset's
        centre), checks the gains on the hard model at ``PAYLOAD_GRID`` evenly spaced masses
        (at each checked offset of a box: its corners and centre) and adds the worst one as a
        scenario until every one holds (:mod:`quadtune.tuning.payload_range`). A single
        number: that payload only.
    payload_offset_m : tuple of 3 entries
        Where the payloads hang, from the frame centre [m] (x forward, y right, z down). Each
        coordinate is a number or an interval ``(min, max)``: ``([-0.02, 0.02], 0.0, 0.05)``
        is any point of a box (a TOML file writes ``[[-0.02, 0.02], 0.0, 0.05]``). With a box,
        ``payload_mass_kg``'s check covers its corners and centre too (the worst case over
        mass x offset), the fixed scenarios sit at the box's centre
        (:attr:`payload_offset_centre_m`), and the largest safe payload holds at every checked
        offset (it reports the one that limits it).
    step_deg : dict
        Standard step per axis [deg]: the reference of the constraints (overshoot, settling,
        saturation) and of the reported step metrics.
    duration_s : float
        Length of each step response [s].
    reference : {"steps", "doublets", "recorded"}
        What the objective tracks: the standard steps; a doublet per axis (``+step`` for
        ``doublet_s``, ``-step`` for ``doublet_s``, then zero); or the recordings' desired
        angles over ``reference_window_s`` (errors normalised by each axis' largest desired
        angle, at least 1 deg). Saturation is constrained on every reference.
    doublet_s : float
        Length of each half of a doublet [s].
    reference_window_s : float
        Length of each recording's reference [s], from just before its desired angles move.
    objective : {"itae", "ise"}
        Angle tracking error measure, normalised by the step size.
    rate_weight : float
        Weight of the rate loop's error (setpoint minus gyro) in the objective, normalised by
        the reference's rate demand under the current angle P (0: angles only).
    disturbance_weight : float
        Weight of disturbance rejection in the objective: per axis, the ITAE of the angle's
        deviation (normalised by that axis' step) after a torque step ``disturbance_nm`` at the
        plant input, attitude held at zero. Steps alone do not measure integral action; with
        this term the rate I gains are tuned for it (0: off).
    disturbance_nm : dict
        Torque disturbance per axis [N m], each in ``[0, DISTURBANCE_MAX_NM]``.
    axis_weights : dict
        Weight of each axis in the objective, each in ``[0, AXIS_WEIGHT_MAX]``, one at least
        above 0.
    effort_weight : float
        Weight on the squared motor command changes.
    aggregate : {"worst", "mean"}
        Over scenarios: worst case (epigraph) or mean.
    headroom : float
        Motor commands must stay within ``[headroom, 1 - headroom]`` (a fraction, 0..0.5).
    overshoot_max : float
        Largest overshoot, a fraction of the step (0.05 = 5 %; 0..1), reported as
        ``overshoot_pct``.
    settling_time_s : float or None
        Within 2 % of the step after this time [s].
    phase_margin_deg, gain_margin_db : float
        Required margins of every loop (checked on each scenario): phase [deg], 20..90; gain
        [dB], 0..40.
    trust_factor : float
        Each gain stays within ``[current / f, current * f]`` (a factor > 1).
    rate_i_min_fraction : float
        The rate I gains stay at or above this fraction of the current ones: step responses
        without disturbances do not measure disturbance rejection, which needs integral action.
    variables : tuple of str
        Tuned gains per axis (of ``angle_p, rate_p, rate_i, rate_d, d_cutoff_hz, rate_ff``),
        at least one, each once.
    d_filter : {"auto", "keep"}
        ``"auto"``: when the recordings hold body rates ``p, q, r`` (a gyro noise spectrum,
        :func:`quadtune.analysis.noise.gyro_noise`), ``d_cutoff_hz`` joins ``variables``, traded
        against the D-term noise limit. ``"keep"``: the cutoffs stay as the vehicle file has
        them (the noise limit still bounds the D gains).
    d_noise_growth_max : float
        With a gyro noise spectrum, the D-term noise at the motors (rms, per axis) may grow by
        this fraction over the current gains' (0.2 = 20 %; 0..10) ...
    d_noise_floor_pct : float
        ... or reach this much [% of the motor command range, rms; 0..100], whichever is larger
        (:mod:`quadtune.tuning.d_noise`).
    tie_roll_pitch : bool
        Roll and pitch share their gains (True or False: a string is refused).
    multistart : int
        Random starts besides the current gains and the classical rule, run when the informed
        starts do not settle the answer (see ``starts``); 0 .. ``MULTISTART_LIMIT``.
    starts : {"screened", "informed"}
        ``"screened"``: IPOPT from whichever of the current gains and the classical rule has
        the lower penalised objective on the smooth model; the other one, and the random
        starts, only when it does not converge. ``"informed"``: IPOPT from both, and the random
        starts when the two do not reach one optimum (within ``START_AGREEMENT_RTOL``).
    de_baseline : bool
        Run scipy's differential evolution on the same objective as a baseline (True or
        False: a string is refused).
    de_maxiter : int
        Its generations, 1 .. ``DE_MAXITER_LIMIT``.
    max_iter : int
        IPOPT iterations per start, 1 .. ``MAX_ITER_LIMIT``.
    seed : int
        Of the random starts, 0 .. ``2**32 - 1``.
    firmware : str or None
        The flight controller's firmware, ``"family@version"`` (e.g. ``"betaflight@4.5"``,
        ``"px4@1.15"``): the NLP is bounded by its parameter ranges (in physical units), the
        model runs its controller structure (where D acts, the yaw torque low-pass) and only
        its file is written. None: quadtune's generic loop, one file per firmware family, each
        checked for what its rounded values fly.
    """

    scenarios: tuple = ()
    payload_range_kg: tuple | None = None
    payload_mass_kg: tuple | None = None
    payload_offset_m: tuple = (0.0, 0.0, 0.05)
    step_deg: dict = field(default_factory=lambda: {"roll": 10.0, "pitch": 10.0, "yaw": 5.0})
    duration_s: float = 1.5
    reference: str = "steps"
    doublet_s: float = 0.3
    reference_window_s: float = 4.0
    objective: str = "itae"
    rate_weight: float = 0.0
    disturbance_weight: float = 0.0
    disturbance_nm: dict = field(default_factory=lambda: {"roll": 0.1, "pitch": 0.1, "yaw": 0.02})
    axis_weights: dict = field(default_factory=lambda: {"roll": 1.0, "pitch": 1.0, "yaw": 1.0})
    effort_weight: float = 0.0
    aggregate: str = "worst"
    headroom: float = 0.05
    overshoot_max: float = 0.05
    settling_time_s: float | None = None
    phase_margin_deg: float = 45.0
    gain_margin_db: float = 6.0
    trust_factor: float = TRUST_FACTOR
    rate_i_min_fraction: float = RATE_I_MIN_FRACTION
    variables: tuple = ("angle_p", "rate_p", "rate_i", "rate_d")
    d_filter: str = "auto"
    d_noise_growth_max: float = MAX_D_NOISE_GROWTH
    d_noise_floor_pct: float = D_NOISE_FLOOR_PCT
    tie_roll_pitch: bool = False
    multistart: int = 1
    starts: str = "screened"
    de_baseline: bool = True
    de_maxiter: int = DE_MAXITER
    max_iter: int = MAX_ITER
    seed: int = 0
    firmware: str | None = None

    def __post_init__(self):
        if self.firmware is not None:
            if not isinstance(self.firmware, str):
                raise InputError(f"expected 'family@version' (a string), got {self.firmware!r}",
                                 field="firmware")
            adapter, version = parse_firmware(self.firmware)
            object.__setattr__(self, "firmware", f"{adapter.family}@{version}")
        for name in _FLOAT_FIELDS:
            value = getattr(self, name)
            if value is None and name == "settling_time_s":
                continue
            object.__setattr__(self, name, setting(value, name))
        if not isinstance(self.scenarios, (tuple, list)) or isinstance(self.scenarios, str):
            raise InputError(f"expected a tuple of Scenario, got {type(self.scenarios).__name__}",
                             field="scenarios")
        for k, sc in enumerate(self.scenarios):
            if not isinstance(sc, Scenario):
                hint = (" (wrap it: Scenario('name', payload=...), or use payload_mass_kg / "
                        "with_payload)" if isinstance(sc, Payload) else "")
                raise InputError(f"expected a Scenario, got {type(sc).__name__}{hint}",
                                 field=f"scenarios[{k}]")
        object.__setattr__(self, "scenarios", tuple(self.scenarios))
        object.__setattr__(self, "variables", gain_names(self.variables, TUNABLE_GAINS))
        object.__setattr__(self, "payload_offset_m", offset_box(self.payload_offset_m))
        object.__setattr__(self, "payload_mass_kg", payload_masses(self.payload_mass_kg))
        object.__setattr__(self, "payload_range_kg", payload_range(self.payload_range_kg))
        for name, lo, hi in (("multistart", 0, MULTISTART_LIMIT), ("de_maxiter", 1, DE_MAXITER_LIMIT),
                             ("max_iter", 1, MAX_ITER_LIMIT), ("seed", 0, SEED_LIMIT)):
            object.__setattr__(self, name, whole_number(getattr(self, name), name, lo, hi))
        for name in ("tie_roll_pitch", "de_baseline"):
            object.__setattr__(self, name, flag(getattr(self, name), name))
        object.__setattr__(self, "step_deg", axis_table(self.step_deg, "step_deg", lo=0.0,
                                                        hi=90.0, unit="deg"))
        object.__setattr__(self, "axis_weights", axis_table(
            self.axis_weights, "axis_weights", lo=0.0, hi=AXIS_WEIGHT_MAX, unit="(a factor)",
            some_positive=True))
        object.__setattr__(self, "disturbance_nm", axis_table(
            self.disturbance_nm, "disturbance_nm", lo=0.0, hi=DISTURBANCE_MAX_NM, unit="N m"))
        for axis, step in self.step_deg.items():
            if not 0 < step <= 90:
                raise InputError(f"expected a step in deg in (0, 90], got {step:g}",
                                 field=f"step_deg.{axis}")
        missing = [a for a in AXES if not self.step_deg.get(a, 0) > 0]
        if missing:
            raise InputError(f"expected a positive step for every axis, missing or <= 0: {missing}",
                             field="step_deg")
        for name, allowed in (("objective", ("itae", "ise")),
                              ("reference", ("steps", "doublets", "recorded")),
                              ("starts", START_RULES), ("aggregate", ("worst", "mean")),
                              ("d_filter", D_FILTER_RULES)):
            if getattr(self, name) not in allowed:
                raise InputError(f"expected one of {list(allowed)}, got {getattr(self, name)!r}",
                                 field=name)
        if self.reference == "doublets" and not 0 < 2 * self.doublet_s < self.duration_s:
            raise InputError(f"a doublet of 2 x {self.doublet_s} s does not fit in duration_s = "
                             f"{self.duration_s} s", field="doublet_s")
        for name in ("rate_weight", "effort_weight", "disturbance_weight"):
            if getattr(self, name) < 0:
                raise InputError(f"expected a weight >= 0, got {getattr(self, name)}", field=name)

    def to_dict(self) -> dict:
        """JSON-ready, every setting by its field name (tuples as lists, scenarios by
        :meth:`Scenario.to_dict`); read back by :meth:`from_dict`."""
        out = {}
        for f in fields(self):
            value = getattr(self, f.name)
            if f.name == "scenarios":
                value = [s.to_dict() for s in value]
            elif isinstance(value, tuple):
                value = [list(v) if isinstance(v, tuple) else v for v in value]
            elif isinstance(value, dict):
                value = dict(value)
            out[f.name] = value
        return out

    @classmethod
    def from_dict(cls, d: dict) -> "TuneSpec":
        """The spec of a dictionary of settings (:meth:`to_dict`, a TOML file, ``result.json``'s
        ``"spec"``); missing settings take their defaults, unknown ones are an InputError.

        Parameters
        ----------
        d : dict
            Settings by field name (tuples may be lists, scenarios tables).
        """
        if not isinstance(d, dict):
            raise InputError(f"expected a table of settings, got {type(d).__name__}")
        known = {f.name for f in fields(cls)}
        kwargs = {}
        for key, value in d.items():
            if key not in known:
                raise InputError(f"unknown setting, expected one of {sorted(known)}", field=key)
            if key == "scenarios":
                if not isinstance(value, (list, tuple)):
                    raise InputError(f"expected a list of tables, got {value!r}", field=key)
                value = tuple(s if isinstance(s, Scenario) else
                              Scenario.from_dict(s, f"scenario {k + 1}") for k, s in enumerate(value))
            elif isinstance(value, list):
                value = tuple(value)
            kwargs[key] = value
        return cls(**kwargs)

    @classmethod
    def from_toml(cls, path) -> "TuneSpec":
        """Read a tuning specification (see ``datasets/tune_spec.toml``).

        Parameters
        ----------
        path : path-like
            The TOML file; its errors name it.
        """
        path = Path(path)
        text = read_text(path, "a tuning spec TOML file")   # a file, <= 1 MiB, UTF-8
        try:
            data = tomllib.loads(text)
        except tomllib.TOMLDecodeError as exc:
            raise InputError(f"not valid TOML: {exc}", path=path) from None
        try:
            return cls.from_dict(data)
        except InputError as exc:
            raise InputError(exc.message, path=path, field=exc.field) from None

    def with_payload(self, payload: Payload | None) -> "TuneSpec":
        """The spec with one more scenario, ``"payload +<g> g"``, carrying ``payload``.

        The spec's own scenarios stay; the new one is added after them (the CLI's
        ``--payload-mass``; :func:`quadtune.tune`'s ``payload=``, which takes the place of the
        recordings' payload, not of the spec's scenarios).

        Parameters
        ----------
        payload : Payload or None
            Mass [kg], offset and size [m]. None: the spec unchanged.

        Returns
        -------
        TuneSpec
        """
        if payload is not None and not isinstance(payload, Payload):
            raise InputError(f"expected a Payload or None, got {type(payload).__name__}",
                             field="payload")
        if payload is None:
            return self
        name = f"payload +{payload.mass * 1000:g} g"
        return replace(self, scenarios=tuple(self.scenarios) + (Scenario(name, payload),))

    @property
    def payload_offset_box_m(self) -> tuple:
        """``payload_offset_m`` as 3 intervals ``(min, max)`` [m] (a number: min = max)."""
        return tuple(c if isinstance(c, tuple) else (c, c) for c in self.payload_offset_m)

    @property
    def payload_offset_centre_m(self) -> tuple:
        """The centre of ``payload_offset_m``'s box [m] (the offset itself when it is a point):
        where the spec's payload scenarios sit."""
        return tuple(0.5 * (lo + hi) for lo, hi in self.payload_offset_box_m)

    @property
    def payload_offset_is_range(self) -> bool:
        """Some coordinate of ``payload_offset_m`` is an interval."""
        return any(isinstance(c, tuple) for c in self.payload_offset_m)

    def all_scenarios(self) -> list:
        """Nominal first, then the given scenarios, the payload interval's ends and midpoint
        (``payload_mass_kg``) and the sampled payload range (``payload_range_kg``)."""
        out = [Scenario("nominal")]
        out += [s for s in self.scenarios if s.name != "nominal"]
        if self.payload_mass_kg is not None:
            lo, hi = self.payload_mass_kg
            for m in dict.fromkeys((lo, 0.5 * (lo + hi), hi)):
                if m > 0:
                    out.append(payload_scenario(m, self.payload_offset_centre_m))
        if self.payload_range_kg:
            lo, hi, n = self.payload_range_kg
            for m in np.linspace(lo, hi, n):
                if m > 0:
                    out.append(Scenario(f"payload {m * 1000:g} g", Payload(float(m), self.payload_offset_centre_m)))
        return out


def payload_scenario(mass_kg: float, offset_m, label_offset: bool = False) -> Scenario:
    """The scenario ``"payload <g> g"`` of a payload of ``mass_kg`` [kg] at ``offset_m`` [m].

    Parameters
    ----------
    mass_kg : float
        Payload mass [kg].
    offset_m : sequence of 3 floats
        Where it sits [m].
    label_offset : bool
        Name the offset too (``"payload <g> g at (x, y, z) m"``): payloads of one mass at
        several offsets of a box.
    """
    name = f"payload {mass_kg * 1000:.4g} g"
    if label_offset:
        name += " at (" + ", ".join(f"{v:+.4g}" for v in offset_m) + ") m"
    return Scenario(name, Payload(float(mass_kg), tuple(float(v) for v in offset_m)))


def scenario_params(vehicle: Vehicle, base: PhysicalParams, scenario: Scenario) -> PhysicalParams:
    """The plant of a scenario: the fitted parameters with the payload (Steiner) and factors."""
    p = base
    if scenario.payload is not None and scenario.payload.mass > 0:
        nominal = vehicle.physical_params()
        with_payload = vehicle.physical_params(scenario.payload)
        # the payload's changes on top of the fitted parameters
        p = p.replace(mass=p.mass + scenario.payload.mass,
                      inertia=p.inertia + (with_payload.inertia - nominal.inertia),
                      rotor_xy=p.rotor_xy + (with_payload.rotor_xy - nominal.rotor_xy))
    if scenario.inertia_scale != 1.0:
        p = p.replace(inertia=p.inertia * scenario.inertia_scale)
    if scenario.thrust_scale != 1.0:
        p = p.replace(motor_gain=p.motor_gain * scenario.thrust_scale)
    return p
