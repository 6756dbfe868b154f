"""The plant and the flight controller composed into one discrete-time CasADi step.

One step is one FC period: the FC reads the plant's angles and rates, forms motor commands,
and the plant (rigid body + motors, optional command delay) is integrated over the period with
RK4 substeps and the commands held. Rollouts are ``mapaccum`` of the step; all functions are
differentiable with respect to the physical parameters, the gains and the FC settings.
"""

from __future__ import annotations

from dataclasses import dataclass

import casadi as ca
import numpy as np

from . import dynamics as dyn
from .c_rollout import NumpyFunction, loop_rollout
from .controller import (CONTROLLER_STATES, D_TERMS, FC_NAMES, GAIN_NAMES, YAW_TORQUE_STATE,
                         FCConfig, Gains, fc_update, filter_state_names)
from .errors import InputError
from .filters import check_chain
from .params import N_MOTORS, PARAM_NAMES, PhysicalParams

__all__ = ["ModelOptions", "ClosedLoop", "Plant", "OUTPUT_NAMES", "SETPOINT_NAMES"]

SETPOINT_NAMES = ("roll_sp", "pitch_sp", "yaw_sp", "throttle")
"""Closed-loop inputs: desired roll, pitch, yaw [rad] and total thrust command [N]."""

OUTPUT_NAMES = (("roll", "pitch", "yaw", "p", "q", "r", "p_sp", "q_sp", "r_sp")
                + tuple(f"thrust_{i}" for i in range(1, N_MOTORS + 1))
                + tuple(f"cmd_{i}" for i in range(1, N_MOTORS + 1))
                + ("x", "y", "z", "torque_roll", "torque_pitch", "torque_yaw"))
"""Closed-loop outputs per step (SI units, radians), taken at the start of the step. With
``thrust_filter="tema"`` the ``thrust_i`` are the filtered (measured) thrusts."""


@dataclass(frozen=True)
class ModelOptions:
    """Structural choices of the model (everything numeric is a parameter instead).

    Attributes
    ----------
    rotational : {"paper", "newton_euler"}
        Form of the rotational dynamics (:mod:`model.dynamics`).
    loop_rate_hz : float
        FC loop rate = rate of the discrete model [Hz].
    n_substeps : int
        RK4 substeps of the plant per FC period.
    delay_steps : int
        Length of the command delay buffer [FC periods]; the parameter ``delay`` [s] is
        interpolated linearly within it (0: no transport delay, ``delay`` is ignored; symbolic
        delays beyond the buffer are cut to its length, :meth:`ClosedLoop.simulate` refuses them).
    saturation : {"hard", "smooth"}
        Exact limits (simulation, checks) or smooth ones (optimisation).
    smooth_width : float
        Width of the smooth limits [N] (torque and rate limits use proportional widths).
    translation : bool
        Integrate position and velocity (False: attitude only, as on the stand).
    thrust_filter : {"none", "tema"}
        ``"tema"``: the rigid body is driven by the motor thrusts as the paper's stand measures
        them, sampled once per FC period and TEMA-filtered (parameter ``tema_alpha``), instead
        of the motors' thrust itself; the filter adds 12 states.
    d_term : {"measurement", "error"}
        Where the FC's rate D term acts (:func:`model.controller.fc_update`): on the measured
        rate (PX4, Betaflight; the default) or on the rate error (ArduPilot).
    yaw_torque_cutoff_hz : float
        First-order low-pass of the FC's yaw torque output [Hz] (PX4 ``MC_YAW_TQ_CUTOFF``);
        0 (the default) for none. A structure, like the loop rate: it adds a controller state.
    gyro_filters : tuple of stages
        The firmware's gyro filter chain ``(kind, cutoff_hz[, q])`` (:mod:`model.filters`) on
        the rates P, I and D see; empty (the default): none. A structure: each stage adds
        controller states, its cutoff is a constant of the built model.
    d_filters : tuple of stages
        Further stages on the D path (after the gyro chain), besides the gains' own PT1 at
        ``d_cutoff_hz``; empty (the default): none.
    """

    rotational: str = "paper"
    loop_rate_hz: float = 500.0
    n_substeps: int = 1
    delay_steps: int = 0
    saturation: str = "hard"
    smooth_width: float = 0.05
    translation: bool = True
    thrust_filter: str = "none"
    d_term: str = "measurement"
    yaw_torque_cutoff_hz: float = 0.0
    gyro_filters: tuple = ()
    d_filters: tuple = ()

    def __post_init__(self):
        object.__setattr__(self, "gyro_filters", check_chain(self.gyro_filters, "gyro_filters"))
        object.__setattr__(self, "d_filters", check_chain(self.d_filters, "d_filters"))
        if self.rotational not in dyn.ROTATIONAL_FORMS:
            raise InputError(f"expected one of {dyn.ROTATIONAL_FORMS}, got {self.rotational!r}",
                             field="rotational")
        if self.saturation not in ("hard", "smooth"):
            raise InputError(f"expected 'hard' or 'smooth', got {self.saturation!r}",
                             field="saturation")
        if self.thrust_filter not in ("none", "tema"):
            raise InputError(f"expected 'none' or 'tema', got {self.thrust_filter!r}",
                             field="thrust_filter")
        if not (self.loop_rate_hz > 0):
            raise InputError(f"expected > 0 Hz, got {self.loop_rate_hz}", field="loop_rate_hz")
        if int(self.n_substeps) != self.n_substeps or self.n_substeps < 1:
            raise InputError(f"expected an integer >= 1, got {self.n_substeps}", field="n_substeps")
        if int(self.delay_steps) != self.delay_steps or self.delay_steps < 0:
            raise InputError(f"expected an integer >= 0, got {self.delay_steps}", field="delay_steps")
        if self.d_term not in D_TERMS:
            raise InputError(f"expected one of {D_TERMS}, got {self.d_term!r}", field="d_term")
        if not (0 <= self.yaw_torque_cutoff_hz < 0.5 * self.loop_rate_hz):
            raise InputError(f"expected 0 (none) or a cutoff below the Nyquist frequency "
                             f"{0.5 * self.loop_rate_hz:g} Hz, got {self.yaw_torque_cutoff_hz}",
                             field="yaw_torque_cutoff_hz")

    @property
    def dt(self) -> float:
        """FC period [s]."""
        return 1.0 / self.loop_rate_hz

    @property
    def width(self):
        """Smoothing width, or None for hard limits."""
        return self.smooth_width if self.saturation == "smooth" else None


class Plant:
    """Open-loop plant: rigid body with motors, driven by thrust targets or measured thrusts.

    Attributes
    ----------
    step : casadi.Function
        ``(x[16], target[4], p) -> x_next``: one period with the motor thrust targets [N] held
        (limited to the thrust range, then the motor lag).
    replay_step : casadi.Function
        ``(x[12], thrust[4], p) -> x_next``: the rigid body alone driven by measured thrusts [N].
    """

    def __init__(self, options: ModelOptions = ModelOptions()):
        self.options = options
        o = options
        x = ca.SX.sym("x", len(dyn.PLANT_STATES))
        target = ca.SX.sym("target", N_MOTORS)
        p = ca.SX.sym("p", len(PARAM_NAMES))
        pv = dyn.ParamView(p)
        target_lim = dyn.clip(target, pv.thrust_min, pv.thrust_max, o.width)
        f = lambda xx, uu: plant_rhs(xx, uu, pv, o)  # noqa: E731
        self.step = ca.Function("plant_step", [x, target, p],
                                [dyn.rk4(f, x, target_lim, o.dt, o.n_substeps)],
                                ["x", "target", "p"], ["x_next"], {"cse": True})
        xr = ca.SX.sym("x", len(dyn.RIGID_BODY_STATES))
        thrust = ca.SX.sym("thrust", N_MOTORS)
        g = lambda xx, uu: dyn.rigid_body_rhs(xx, uu, pv, o.rotational, o.translation)  # noqa: E731
        self.replay_step = ca.Function("replay_step", [xr, thrust, p],
                                       [dyn.rk4(g, xr, thrust, o.dt, o.n_substeps)],
                                       ["x", "thrust", "p"], ["x_next"], {"cse": True})

    def simulate(self, params: PhysicalParams, targets, x0=None) -> np.ndarray:
        """States at every FC period for a sequence of thrust targets.

        Parameters
        ----------
        params : PhysicalParams
        targets : array_like, shape (N, 4)
            Motor thrust targets [N] per period.
        x0 : array_like of 16, optional
            Initial plant state (default: at rest, level, motors at the first targets).

        Returns
        -------
        numpy.ndarray, shape (N + 1, 16)
            States (:data:`model.dynamics.PLANT_STATES`) from ``x0`` on.
        """
        targets = np.atleast_2d(np.asarray(targets, dtype=float))
        if x0 is None:
            x0 = np.zeros(len(dyn.PLANT_STATES))
            x0[12:16] = np.clip(targets[0], params.thrust_min, params.thrust_max)
        roll = self.step.mapaccum(targets.shape[0])
        xs = np.asarray(roll(x0, targets.T, params.to_vector()))
        return np.column_stack([np.asarray(x0, dtype=float), xs]).T


class _Reciprocals:
    """``v -> 1 / v`` as a new symbol (its value recorded): a product with it stays a product,
    and the reciprocal is part of the work on the held inputs (:meth:`ClosedLoop.held_split`).
    A matrix gets its inverse."""

    def __init__(self):
        self.symbols, self.values = [], []

    def __call__(self, v):
        sym = ca.SX.sym(f"recip_{len(self.symbols)}", v.shape)
        self.symbols.append(sym)
        self.values.append(ca.inv(v) if v.is_square() and v.numel() > 1 else 1 / v)
        return sym


def plant_rhs(x, target, p: dyn.ParamView, o: ModelOptions, drive=None):
    """Derivative of the plant state: motor lag, rigid body driven by the thrust states.

    ``drive`` (4 thrusts [N], held) replaces the thrust states as the rigid body's input, for
    the stand's filtered thrust measurement.
    """
    thrust = x[12:16]
    return ca.vertcat(dyn.rigid_body_rhs(x[:12], thrust if drive is None else drive, p,
                                         o.rotational, o.translation),
                      dyn.motor_rhs(thrust, target, p))


class ClosedLoop:
    """The plant in closed loop with the FC's cascaded PID loop.

    Parameters
    ----------
    options : ModelOptions

    Notes
    -----
    The FC reads the rate states as its gyro: body rates with ``rotational="newton_euler"``,
    Euler-angle rates with ``"paper"`` (equal at small angles, as that form assumes); the
    ``p, q, r`` outputs mean the same in each case.

    Attributes
    ----------
    state_names : tuple of str
        Plant states, delay buffer, controller states.
    step : casadi.Function
        ``(x, sp[4], p, gains[18], fc[24]) -> (x_next, y)`` with ``y`` as :data:`OUTPUT_NAMES`.

    Examples
    --------
    >>> loop = ClosedLoop()
    >>> res = loop.simulate(params, gains, fc, setpoints)        # doctest: +SKIP
    """

    def __init__(self, options: ModelOptions = ModelOptions()):
        self.options = o = options
        nd = o.delay_steps
        nf = 12 if o.thrust_filter == "tema" else 0
        self.state_names = (dyn.PLANT_STATES
                            + tuple(f"buf_{k}_{i}" for k in range(1, nd + 1) for i in range(1, 5))
                            + tuple(f"tema{j}_{i}" for j in range(1, nf // 4 + 1) for i in range(1, 5))
                            + CONTROLLER_STATES
                            + ((YAW_TORQUE_STATE,) if o.yaw_torque_cutoff_hz > 0 else ())
                            + filter_state_names(o.gyro_filters, o.d_filters, o.dt))
        self.step = self._build(with_delta=False)
        self._rollouts = {}
        self._loop_break = None
        self._noise_step = None
        self._splits = {}

    def loop_break_step(self) -> ca.Function:
        """``(x, sp, p, gains, fc, delta[3]) -> (x_next, y)`` with ``delta`` [N m] added to the
        FC's torque commands before the mixer (``y`` still reports the FC's own torques): the
        loop opened at the plant input, for margins."""
        if self._loop_break is None:
            self._loop_break = self._build(with_delta=True)
        return self._loop_break

    def noise_step(self) -> ca.Function:
        """``(x, sp, p, gains, fc, noise[4]) -> (x_next, y)`` with ``noise`` [N] added to the
        motor thrusts the stand measures: with ``thrust_filter="tema"`` before the filter (so
        that it drives the rigid body, as the load cells' noise does on the paper's stand),
        else to the thrust outputs only. At ``noise = 0`` it is :attr:`step`; its derivative
        with respect to ``noise`` is how the stand's noise reaches every output (the covariance
        of a fit, :mod:`quadtune.identify.information`)."""
        if self._noise_step is None:
            ins, names, outs = self._expressions(False, with_noise=True)
            self._noise_step = ca.Function("closed_loop_noise_step", ins, outs, names,
                                           ["x_next", "y"], {"cse": True})
        return self._noise_step

    def _build(self, with_delta: bool) -> ca.Function:
        ins, names, outs = self._expressions(with_delta)
        return ca.Function("closed_loop_break_step" if with_delta else "closed_loop_step", ins,
                           outs, names, ["x_next", "y"], {"cse": True})

    def _expressions(self, with_delta: bool, reciprocal=None, with_noise: bool = False):
        """Inputs, their names and the outputs ``(x_next, y)`` of the step (SX); ``reciprocal``
        as :class:`model.dynamics.ParamView`'s; ``with_noise``: one more input, the thrust
        measurement noise (:meth:`noise_step`)."""
        o = self.options
        nd = o.delay_steps
        nf = 12 if o.thrust_filter == "tema" else 0
        n_plant = len(dyn.PLANT_STATES)
        x = ca.SX.sym("x", len(self.state_names))
        sp = ca.SX.sym("sp", len(SETPOINT_NAMES))
        p = ca.SX.sym("p", len(PARAM_NAMES))
        gains = ca.SX.sym("gains", len(GAIN_NAMES))
        fc = ca.SX.sym("fc", len(FC_NAMES))
        delta = ca.SX.sym("delta", 3)
        noise = ca.SX.sym("noise", N_MOTORS)
        pv = dyn.ParamView(p, reciprocal)

        xp = x[:n_plant]
        buf = x[n_plant:n_plant + 4 * nd]
        xf = x[n_plant + 4 * nd:n_plant + 4 * nd + nf]
        xc = x[n_plant + 4 * nd + nf:]
        xc_next, thrust_sp, rate_sp, torque = fc_update(
            xc, xp[6:9], xp[9:12], sp, gains, fc, o.dt, o.width,
            torque_offset=delta if with_delta else None, d_term=o.d_term,
            yaw_torque_cutoff_hz=o.yaw_torque_cutoff_hz, reciprocal=reciprocal,
            gyro_filters=o.gyro_filters, d_filters=o.d_filters)
        t_min_fc, t_max_fc = fc[16], fc[17]
        if reciprocal is None:
            cmd = (thrust_sp - t_min_fc) / (t_max_fc - t_min_fc)
        else:
            cmd = (thrust_sp - t_min_fc) * reciprocal(t_max_fc - t_min_fc)

        if nd:
            taps = [cmd] + [buf[4 * k:4 * k + 4] for k in range(nd)]
            s = dyn.clip(pv.delay / o.dt, 0, nd)
            cmd_delayed = sum(ca.fmax(0, 1 - ca.fabs(s - k)) * tap for k, tap in enumerate(taps))
            buf_next = ca.vertcat(cmd, buf[:4 * (nd - 1)])
        else:
            cmd_delayed = cmd
            buf_next = ca.SX(0, 1)

        target = (pv.motor("gain") * (pv.thrust_min + cmd_delayed * (pv.thrust_max - pv.thrust_min))
                  + pv.motor("offset"))
        target = dyn.clip(target, pv.thrust_min, pv.thrust_max, o.width)
        sensed = xp[12:16] + noise if with_noise else xp[12:16]
        if nf:
            xf_next, measured = self._tema(xf, sensed, pv.tema_alpha)
            f = lambda xx, uu: plant_rhs(xx, uu, pv, o, measured)  # noqa: E731
        else:
            xf_next, measured = ca.SX(0, 1), sensed
            f = lambda xx, uu: plant_rhs(xx, uu, pv, o)  # noqa: E731
        xp_next = dyn.rk4(f, xp, target, o.dt, o.n_substeps)
        y = ca.vertcat(xp[6:12], rate_sp, measured, cmd, xp[0:3], torque)
        ins, names = [x, sp, p, gains, fc], ["x", "sp", "p", "gains", "fc"]
        if with_delta:
            ins, names = ins + [delta], names + ["delta"]
        if with_noise:
            ins, names = ins + [noise], names + ["noise"]
        return ins, names, [ca.vertcat(xp_next, buf_next, xf_next, xc_next), y]

    _tema = staticmethod(dyn.tema_function(N_MOTORS))

    @property
    def n_states(self) -> int:
        """Number of states."""
        return len(self.state_names)

    def held_split(self, disturbance: bool = False) -> tuple[ca.Function, ca.Function]:
        """The step with the work on its held inputs taken out, for rollouts.

        Parameters
        ----------
        disturbance : bool
            Split :meth:`loop_break_step` (one more held input ``delta``) instead of :attr:`step`.

        Returns
        -------
        prep : casadi.Function
            ``(p, gains, fc) -> c``: every part of the step that depends on the physical
            parameters, gains and FC settings only, evaluated once per rollout.
        core : casadi.Function
            ``(x, sp, c[, delta]) -> (x_next, y)``: the rest; ``core(x, sp, prep(p, gains, fc))``
            is :attr:`step` (or :meth:`loop_break_step` with ``disturbance``) to round-off: it
            multiplies by reciprocals of held values where the step divides by them.
        """
        key = bool(disturbance)
        if key not in self._splits:
            recip = _Reciprocals()
            ins, names, outs = self._expressions(disturbance, recip)
            held_in = ins[2:5]
            ret, syms, held = ca.extract_parametric(outs, held_in + recip.symbols,
                                                    {"extract_trivial": True})
            held = ca.substitute(held, recip.symbols, recip.values)
            tag = "_disturbed" if disturbance else ""
            core = ca.Function(f"closed_loop_core{tag}", [ins[0], ins[1], ca.vertcat(*syms)]
                               + ins[5:], [ca.densify(e) for e in ret],
                               ["x", "sp", "c"] + names[5:], ["x_next", "y"], {"cse": True})
            prep = ca.Function(f"closed_loop_prep{tag}", held_in, [ca.densify(ca.vertcat(*held))],
                               ["p", "gains", "fc"], ["c"], {"cse": True})
            self._splits[key] = prep, core
        return self._splits[key]

    def rollout(self, n_steps: int, compiled: bool = False, disturbance: bool = False) -> ca.Function:
        """``(x0, sp[4 x N], p, gains, fc) -> (X[nx x N], Y[ny x N])`` over ``n_steps`` periods.

        Column ``k`` of ``X`` is the state after step ``k``; column ``k`` of ``Y`` the outputs at
        the start of step ``k`` (time ``k dt``). Parameters, gains and FC settings are held over
        the rollout: their share of the step (:meth:`held_split`) is computed once.

        Parameters
        ----------
        n_steps : int
        compiled : bool
            Generate C (one loop over the step, :func:`model.c_rollout.loop_rollout`), compile and
            load it (cached on disk; falls back to the plain function without a compiler). The
            compiled rollout has no derivatives.
        disturbance : bool
            One more input ``delta[3]`` [N m], held: a torque disturbance added to the FC's
            torque commands before the mixer (:meth:`loop_break_step`) from the first step on.
        """
        key = (int(n_steps), bool(compiled), bool(disturbance))
        if key not in self._rollouts:
            n = int(n_steps)
            prep, core = self.held_split(disturbance)
            names = ["x0", "sp", "p", "gains", "fc"] + (["delta"] if disturbance else [])
            name = f"closed_loop_rollout_{n}{'_disturbed' if disturbance else ''}"
            f = loop_rollout(name, prep, core, n, names) if compiled else None
            if f is None:
                step = self.loop_break_step() if disturbance else self.step
                ins = [ca.MX.sym(nm, step.size1_in(i), n if nm == "sp" else 1)
                       for i, nm in enumerate(step.name_in())]
                c = prep(*ins[2:5])
                xs, ys = core.mapaccum(n)(ins[0], ins[1], c, *ins[5:])
                f = ca.Function(name, ins, [xs, ys], names, ["X", "Y"])
            self._rollouts[key] = f
        return self._rollouts[key]

    def rollout_numpy(self, n_steps: int, compiled: bool = True,
                      disturbance: bool = False) -> NumpyFunction:
        """:meth:`rollout` called with and returning numpy arrays, without CasADi's conversions
        (for checks and simulation: ~5x less time per call than ``rollout(...)(*arrays)`` and
        ``numpy.asarray`` of its outputs for a 1.5 s rollout).

        Parameters
        ----------
        n_steps : int
        compiled : bool
            As :meth:`rollout` (default: compiled).
        disturbance : bool
            As :meth:`rollout`.

        Returns
        -------
        NumpyFunction
            ``(x0, sp[4 x N], p, gains, fc[, delta]) -> (X[nx x N], Y[ny x N])`` as arrays.
        """
        key = ("numpy", int(n_steps), bool(compiled), bool(disturbance))
        if key not in self._rollouts:
            self._rollouts[key] = NumpyFunction(self.rollout(n_steps, compiled, disturbance))
        return self._rollouts[key]

    def initial_state(self, params: PhysicalParams, thrust=None) -> np.ndarray:
        """Level, at rest, motors at ``thrust`` (default the hover thrust), controller at zero.

        Parameters
        ----------
        params : PhysicalParams
        thrust : array_like of 4 floats, optional
            Motor thrusts [N] (default: the hover thrust of ``params``).
        """
        x0 = np.zeros(self.n_states)
        x0[12:16] = params.hover_thrust() if thrust is None else thrust
        nd = self.options.delay_steps
        if nd:  # the commands that hold the motors where they are (inverse of the calibration)
            cmd = (((x0[12:16] - params.motor_offset) / params.motor_gain - params.thrust_min)
                   / (params.thrust_max - params.thrust_min))
            x0[16:16 + 4 * nd] = np.tile(cmd, nd)
        if self.options.thrust_filter == "tema":
            k = 16 + 4 * nd
            x0[k:k + 12] = np.tile(x0[12:16], 3)
        return x0

    def simulate(self, params: PhysicalParams, gains: Gains, fc: FCConfig, setpoints, x0=None,
                 compiled: bool = False) -> dict:
        """Closed-loop simulation.

        Parameters
        ----------
        params : PhysicalParams
            The plant ("truth").
        gains : Gains
        fc : FCConfig
            Must have the loop rate of the model options.
        setpoints : array_like, shape (N, 4)
            Desired roll, pitch, yaw [rad] and total thrust [N] per period.
        x0 : array_like, optional
            Initial state (default :meth:`initial_state`).
        compiled : bool
            Use the compiled rollout.

        Returns
        -------
        dict
            ``t`` (N,) [s]; ``y`` (N, len(OUTPUT_NAMES)) outputs at each ``t``; ``x`` (N + 1, nx)
            states from ``x0`` on; ``output_names``; ``state_names``.
        """
        if abs(fc.loop_rate_hz - self.options.loop_rate_hz) > 1e-9:
            raise InputError(f"FC loop rate {fc.loop_rate_hz} Hz differs from the model's "
                             f"{self.options.loop_rate_hz} Hz", field="fc.loop_rate_hz")
        sp = np.atleast_2d(np.asarray(setpoints, dtype=float))
        if sp.shape[1] != len(SETPOINT_NAMES):
            raise InputError(f"setpoints need {len(SETPOINT_NAMES)} columns {SETPOINT_NAMES}, "
                             f"got {sp.shape[1]}", field="setpoints")
        if params.delay > self.options.delay_steps * self.options.dt + 1e-12:
            raise InputError(f"delay {params.delay} s exceeds the model's delay buffer of "
                             f"{self.options.delay_steps} periods ({self.options.delay_steps * self.options.dt} s); "
                             "raise ModelOptions.delay_steps", field="delay")
        x0 = self.initial_state(params) if x0 is None else np.asarray(x0, dtype=float)
        n = sp.shape[0]
        xs, ys = self.rollout_numpy(n, compiled)(x0, sp.T, params.to_vector(),
                                                 gains.to_vector(), fc.to_vector())
        return {"t": np.arange(n) * self.options.dt, "y": ys.T,
                "x": np.column_stack([x0, xs]).T, "output_names": OUTPUT_NAMES,
                "state_names": self.state_names}
