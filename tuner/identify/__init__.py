"""Identification: the model's parameters from stand recordings and flight logs.

Stand fits (recordings of the measuring stand, :func:`quadtune.identify.fit.fit`):

- :mod:`~quadtune.identify.fit` -- closed-loop output error, the entry point (``mode=``)
- :mod:`~quadtune.identify.open_loop` -- recorded thrusts through the rigid body, in windows
- :mod:`~quadtune.identify.parameters` -- free parameters, scaling, bounds, fixed values, runs
- :mod:`~quadtune.identify.summary` -- values, intervals, warnings of a solved fit
- :mod:`~quadtune.identify.result` -- :class:`FitResult` (summary, table, plot, vehicle file)

Experiment design (before a fit: what a programme or a set of recordings will identify):

- :mod:`~quadtune.identify.information` -- the fit's covariance from the model: sensitivities
  and the stand's noise through the closed loop
- :mod:`~quadtune.identify.identifiability` -- predicted intervals and the fit's warnings, what
  the stand cannot separate
- :mod:`~quadtune.identify.design` -- the family of manoeuvres, their amplitudes, D-optimal
  shares
- :mod:`~quadtune.identify.library` -- a stand's candidate library, cached
- :mod:`~quadtune.identify.plan` -- ``quadtune plan``: :class:`PlanResult`
- :mod:`~quadtune.identify.check` -- ``quadtune check``: :class:`CheckResult`
- :mod:`~quadtune.identify.design_defaults` -- their named defaults

Rate loop (flight logs, :func:`quadtune.identify.rate_loop.fit_rate_loop`):

- :mod:`~quadtune.identify.rate_loop` -- the fit per axis
- :mod:`~quadtune.identify.rate_inputs` -- axis commands from the motors, the flying part
- :mod:`~quadtune.identify.rate_model` -- the sampled axis model in CasADi
- :mod:`~quadtune.identify.rate_result` -- :class:`RateFitResult`

Shared: :mod:`~quadtune.identify.lsq` (the one bounded Gauss-Newton solver and its
covariances) and :mod:`~quadtune.identify.defaults` (every tolerance, bound and start value).
"""
