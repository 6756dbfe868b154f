"""Giving up a solve that cannot be of use: IPOPT's iteration callback of a family's re-solve
(:mod:`quadtune.tuning.families`), whose file must beat the current gains. Once IPOPT's
objective has stayed above what the file must beat while the iterate is still outside the
smooth constraints, the solve stops: on every case measured (README, "One proposal per firmware
family") no solve with such a stretch ended with a file that passed."""

from __future__ import annotations

import casadi as ca
import numpy as np

from quadtune.tuning.constraints import max_violation
from quadtune.tuning.defaults import FAMILY_GIVE_UP_ITER, FAMILY_INFEASIBLE_TOL

__all__ = ["GiveUp"]


class GiveUp(ca.Callback):
    """IPOPT's iteration callback of a solve that must end below an objective to be of use (a
    family's re-solve, whose file must beat the current gains): it stops the solve once IPOPT's
    objective has stayed above :attr:`threshold` for ``FAMILY_GIVE_UP_ITER`` iterations in a
    row with the iterate outside the smooth constraints by more than ``FAMILY_INFEASIBLE_TOL``
    (each row's violation as
    :meth:`~quadtune.tuning.problem.Problem.constraint_violation` measures it). Its state is set
    per solve (:meth:`reset`); one solver, so one callback, serves one thread at a time."""

    def __init__(self, nx: int, ng: int, n_agg: int):
        ca.Callback.__init__(self)
        self.nx, self.ng, self.n_agg = nx, ng, n_agg
        self.reset(np.inf, np.full(ng - n_agg, -np.inf), np.full(ng - n_agg, np.inf))
        self.construct("give_up", {})

    def reset(self, threshold: float, lbg, ubg) -> None:
        """A new solve: give up above ``threshold``, the constraint rows' bounds ``lbg``/``ubg``."""
        self.threshold, self.lbg, self.ubg = float(threshold), np.asarray(lbg), np.asarray(ubg)
        self.above = 0
        self.gave_up = False

    def get_n_in(self):
        return ca.nlpsol_n_out()

    def get_n_out(self):
        return 1

    def get_name_in(self, i):
        return ca.nlpsol_out(i)

    def get_name_out(self, i):
        return "stop"

    def get_sparsity_in(self, i):
        name = ca.nlpsol_out(i)
        if name == "f":
            return ca.Sparsity.scalar()
        if name in ("x", "lam_x"):
            return ca.Sparsity.dense(self.nx)
        if name in ("g", "lam_g"):
            return ca.Sparsity.dense(self.ng)
        return ca.Sparsity(0, 0)

    def eval(self, arg):
        g = np.asarray(arg[2]).ravel()[self.n_agg:]   # after the aggregate's rows
        out = (float(arg[1]) > self.threshold
               and max_violation(g, self.lbg, self.ubg) > FAMILY_INFEASIBLE_TOL)
        self.above = self.above + 1 if out else 0
        self.gave_up = self.above >= FAMILY_GIVE_UP_ITER
        return [1.0 if self.gave_up else 0.0]
