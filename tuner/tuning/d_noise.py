"""The D-term noise of the stand tune: the recordings' gyro noise through each axis' D path, at
the motors, as a constraint of the NLP and a check of the hard model.

The D term of axis ``i`` turns the gyro noise ``S_i(f)`` into motor-command noise of variance

    sigma_i^2 = (m_i k_d,i / (T_max - T_min))^2  sum_b  S_i(f_b) |F(f_b)|^2 |H_D(f_b; f_c,i)|^2 df_b

with ``H_D`` the controller's D path (its PT1 at ``d_cutoff_hz`` and the backward difference,
:func:`quadtune.model.controller.fc_update`), ``F`` the firmware's fixed gyro and D-path stages,
and ``m_i`` the largest motor thrust per unit torque of the mixer. Only the bands above
``D_NOISE_CROSSOVER_FACTOR`` times the fastest loop crossover of the current gains count: below
it the gyro follows the loop's own settling, which D acts on by design.

The limit per axis is the larger of ``(1 + d_noise_growth_max)`` times the current gains' and
``d_noise_floor_pct`` of the command range (rms): a noise far below the motors' resolution
is no reason to keep the D term's lag. :class:`DNoise` holds the bands and weights so that the
NLP's row and the hard check are the same sum.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import casadi as ca
import numpy as np

from quadtune.model import AXES, GAIN_NAMES, Gains
from quadtune.model.filters import chain_sections, sections_response
from quadtune.tuning.defaults import D_NOISE_BANDS, D_NOISE_CROSSOVER_FACTOR

__all__ = ["DNoise", "d_path_gain2", "d_noise_of", "loop_d_noise"]


def d_path_gain2(cutoff_hz, cos_theta, dt: float):
    """``|H_D|^2`` of the controller's D path at ``cos(w dt)`` [1/s^2]: the PT1
    ``alpha = w_c dt / (w_c dt + 1)`` then the difference over ``dt``. Arithmetic only, so numpy
    arrays and CasADi expressions alike."""
    w = 2 * math.pi * dt * cutoff_hz
    alpha = w / (w + 1)
    rest = 1 - alpha
    return alpha ** 2 * (2 - 2 * cos_theta) / ((1 - 2 * rest * cos_theta + rest ** 2) * dt ** 2)


@dataclass(frozen=True, kw_only=True)
class DNoise:
    """The D-noise rows of one problem.

    Attributes
    ----------
    cos_theta : numpy.ndarray (nb,)
        ``cos(2 pi f_b dt)`` of each band's frequency.
    weight : numpy.ndarray (3, nb)
        ``(m_i / (range limit_i))^2`` times band ``b``'s gyro power through ``F`` and the
        difference, over the difference's gain at the band's centre: so that ``k_d^2 sum_b
        weight |H_D(f_b)|^2`` is the axis' command variance over its limit's (<= 1), the PT1
        taken at the band's centre.
    limit : numpy.ndarray (3,)
        The allowed rms command noise per axis (fraction of the range; inf: not bounded).
    current : numpy.ndarray (3,)
        The current gains' rms command noise per axis.
    band_min_hz : float
        The lowest band counted [Hz].
    dt : float
        The FC period [s].
    source : str
    """

    cos_theta: np.ndarray
    weight: np.ndarray
    limit: np.ndarray
    current: np.ndarray
    band_min_hz: float
    dt: float
    source: str

    @property
    def active(self) -> np.ndarray:
        """Axes with a bound (a D term and a measured spectrum)."""
        return np.isfinite(self.limit)

    def rows(self, gains, weight=None, cos_theta=None):
        """Each axis' command variance over its limit's, for a gain vector (numpy or CasADi,
        :data:`~quadtune.model.GAIN_NAMES`): a list of three expressions. ``weight`` and
        ``cos_theta`` (default: this object's) may be symbols, the NLP's data."""
        weight = self.weight if weight is None else weight
        cos_theta = self.cos_theta if cos_theta is None else cos_theta
        out = []
        for i, axis in enumerate(AXES):
            kd = gains[GAIN_NAMES.index(f"{axis}.rate_d")]
            fc = gains[GAIN_NAMES.index(f"{axis}.d_cutoff_hz")]
            h2 = d_path_gain2(fc, cos_theta, self.dt)
            out.append(kd ** 2 * _dot(weight[i, :], h2))
        return out

    def rms(self, gains: Gains) -> dict:
        """Axis -> the rms command noise [fraction of the range] of ``gains`` (None: unbounded)."""
        rows = self.rows(gains.to_vector())
        return {a: (float(math.sqrt(max(float(r), 0.0)) * self.limit[i]) if self.active[i]
                    else None) for i, (a, r) in enumerate(zip(AXES, rows))}

    def to_dict(self) -> dict:
        """JSON-ready summary."""
        return {"source": self.source, "band_min_hz": self.band_min_hz,
                "limit_cmd_rms": [float(v) if math.isfinite(v) else None for v in self.limit],
                "current_cmd_rms": [float(v) for v in self.current]}


def _dot(row, column):
    """``row @ column`` for numpy arrays or a CasADi row and column."""
    if isinstance(row, np.ndarray):
        return float(np.dot(row, column))
    return ca.mtimes(row, column)


def d_noise_of(noise, current: Gains, mixer: np.ndarray, thrust_range_n: float, dt: float,
               crossover_hz: float, growth_max: float, floor_pct: float,
               gyro_filters=(), d_filters=()) -> DNoise | None:
    """The :class:`DNoise` of a gyro noise measurement for a loop.

    Parameters
    ----------
    noise : GyroNoise
        :func:`quadtune.analysis.noise.gyro_noise`.
    current : Gains
        The gains the recordings flew: the reference of the growth limit.
    mixer : numpy.ndarray (4, 4)
        The FC's mixer (motor thrust per collective thrust and per axis torque).
    thrust_range_n : float
        ``T_max - T_min`` of a motor [N]: a command of 1.
    dt : float
        FC period [s].
    crossover_hz : float
        The fastest loop crossover of the current gains at hover [Hz].
    growth_max : float
        Allowed growth of the current rms (0.2: 20 %).
    floor_pct : float
        Rms command noise always allowed [% of the range].
    gyro_filters, d_filters : tuple
        The model's fixed stages on the D path (:class:`~quadtune.model.ModelOptions`).

    Returns
    -------
    DNoise or None
        None when no axis has a spectrum (or a limit above 0: no D term now and no floor).
    """
    nyquist = 0.5 / dt
    band_min = min(D_NOISE_CROSSOVER_FACTOR * crossover_hz, 0.5 * nyquist)
    edges = np.linspace(band_min, nyquist, D_NOISE_BANDS + 1)
    centre = 0.5 * (edges[:-1] + edges[1:])
    secs = chain_sections(tuple(gyro_filters) + tuple(d_filters), dt)
    g0 = current.to_vector()
    cos_theta = np.cos(2 * math.pi * centre * dt)
    diff_centre = (2 - 2 * cos_theta) / dt ** 2     # the difference's gain at each band's centre
    weight = np.zeros((3, D_NOISE_BANDS))
    for i, spec in enumerate(noise.spectra):
        if spec is None:
            continue
        f, s = spec.f_hz, spec.psd
        df = f[1] - f[0] if f.size > 1 else 0.0
        fixed2 = (np.abs(sections_response(secs, np.exp(1j * 2 * math.pi * f * dt))) ** 2
                  if secs else np.ones(f.size))
        # D-weighted power per bin; the PT1 is taken at the band's centre
        power = s * fixed2 * df * (2 - 2 * np.cos(2 * math.pi * f * dt)) / dt ** 2
        band = np.digitize(f, edges) - 1
        keep = (band >= 0) & (f <= nyquist)
        band = np.minimum(band[keep], D_NOISE_BANDS - 1)
        weight[i] = np.bincount(band, weights=power[keep], minlength=D_NOISE_BANDS) / diff_centre
    m = np.abs(np.asarray(mixer, float)[:, 1:]).max(axis=0) / thrust_range_n
    limit, cur = np.full(3, np.inf), np.zeros(3)
    for i, axis in enumerate(AXES):
        kd = g0[GAIN_NAMES.index(f"{axis}.rate_d")]
        fc = g0[GAIN_NAMES.index(f"{axis}.d_cutoff_hz")]
        var = (m[i] * kd) ** 2 * float(weight[i] @ d_path_gain2(fc, cos_theta, dt))
        cur[i] = math.sqrt(var)
        allowed = max((1 + growth_max) * cur[i], floor_pct / 100.0)
        if noise.spectra[i] is not None and weight[i].any() and allowed > 0:
            limit[i] = allowed
    if not np.isfinite(limit).any():
        return None
    scale = (m / limit) ** 2            # 0 on the unbounded axes (limit inf)
    return DNoise(cos_theta=cos_theta, weight=weight * scale[:, None], limit=limit, current=cur,
                  band_min_hz=float(band_min), dt=dt, source=noise.source)


def loop_d_noise(noise, params, current: Gains, fc, options, spec) -> DNoise | None:
    """:func:`d_noise_of` for a tune's loop: its band above the current gains' fastest loop
    crossover at hover on ``params`` (the nominal plant), the limits of ``spec``
    (``d_noise_growth_max``, ``d_noise_floor_pct``), the fixed stages of ``options``
    (:class:`~quadtune.model.ModelOptions`)."""
    from quadtune.tuning.margins import hover_loop_margins

    margins = hover_loop_margins(params, current, fc, options)
    crossover = max((m.crossover_hz for m in margins.values() if math.isfinite(m.crossover_hz)),
                    default=0.0)
    return d_noise_of(noise, current, fc.mixer, fc.thrust_max - fc.thrust_min, fc.dt, crossover,
                      spec.d_noise_growth_max, spec.d_noise_floor_pct, options.gyro_filters,
                      options.d_filters)
