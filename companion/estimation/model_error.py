"""The wind's uncertainty from what the filter takes as known: the drag law and the accelerometer's offset.

The filter's covariance is the wind's uncertainty given its model. Two parts of that model are parameters the
filter does not estimate, and an error in either moves the wind it infers without any innovation showing it:
at a steady airspeed the wind state absorbs the whole of it (issue 37: a default drag on an airframe whose
drag is four times larger gave 5.5 m/s of error with 19% of it inside the filter's 2 sigma, all "valid").
So the wind the service reports carries their uncertainty too, added to the filter's covariance (project
model, docs/estimator.md "The model's error in the sigma"):

- **The drag law.** The horizontal drag is ``F(s) = k s + h s^2`` along the airspeed, s its size and
  ``h = 1/2 rho c`` (paper eq. 6 with the linear term, model.dynamics.drag_body; body x's coefficients). If
  the true drag is ``F exp(e)`` with ``e ~ N(0, u^2)``, the filter, seeing the true force, explains it with
  its own airspeed ``s_m``, and the true airspeed solves ``F(s_t) = F(s_m) exp(-e)``. The 1-sigma is the mean
  of ``|s_m - s_t|`` at ``e = +u`` and ``e = -u``, along the airspeed (first order: ``u F / F'``, which is
  ``u s`` for a linear drag and ``u s / 2`` for a quadratic one). ``u`` is the drag law's relative 1-sigma on
  this vehicle: the airframe's own (``[airframe.calibration] drag_rel_std``), else ``DRAG_CALIBRATED_REL_STD``
  where a calibration identified the horizontal drag, else ``DRAG_PRIOR_REL_STD``.
- **The accelerometer's offset.** An offset b fixed to the airframe is a force ``m b`` the filter puts into
  the drag: ``F(s_t) = F(s_m) -+ m sigma_b`` (s_t at least 0), the 1-sigma again the mean of the two
  ``|s_m - s_t|``, in any horizontal direction (per axis). At a hover with a quadratic drag that is
  ``sqrt(m sigma_b / h)``: 5.5 m/s for the default 2 kg airframe and 0.3 m/s^2, the false wind the shared PX4
  flights showed. ``sigma_b`` is the airframe's (``[airframe.calibration] accel_offset_std_mps2``), else
  ``ACCEL_OFFSET_CALIBRATED_STD_MPS2`` where a calibration identified it, else ``ACCEL_OFFSET_PRIOR_STD_MPS2``;
  none where the filter estimates the offset (its covariance carries it).

Both are added as a covariance: ``sigma_drag^2 a a^T`` (a the unit airspeed, horizontal NE) plus
``sigma_offset^2 I``. The vertical is not widened here: it is claimed only where a calibration identified the
thrust and the vertical drag (service.config.vertical_observability).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

# A drag law from defaults or another airframe (no calibration of this vehicle): a factor of two either way is
# common (the SITL's real vehicle against the default airframe: 4 times the force at 4 m/s). 1-sigma, relative.
DRAG_PRIOR_REL_STD = 1.0
# A calibrated drag law, carried to another flight: the mast hover's halves gave k_lin 0.32 and 0.26 (issue 38),
# 20% apart. 1-sigma, relative.
DRAG_CALIBRATED_REL_STD = 0.2
# An accelerometer offset nobody calibrated: PX4's bias-corrected IMU kept 0.3-0.5 m/s^2 in body y on the
# shared PX4 flights of 2023-06-07 (../shared/data/real-flights/README.md).
ACCEL_OFFSET_PRIOR_STD_MPS2 = 0.3
ACCEL_OFFSET_CALIBRATED_STD_MPS2 = 0.05  # a calibration's typical 1-sigma of the offset (companion calibrate)
MIN_DRAG_SLOPE_NPMPS = 1e-3  # F'(s) at least this (N per m/s): a vehicle with no drag at all has no wind
HORIZONTAL_PARTS = ("drag_xy", "accel_offset")  # the calibrated parts (model.airframe) these two terms rest on


def horizontal_priors(airframe) -> list[str]:
    """The parts of HORIZONTAL_PARTS no calibration identified on this vehicle: the priors the wind's sigma
    carries at their prior's uncertainty."""
    return [p for p in HORIZONTAL_PARTS if p not in airframe.identified]


@dataclass(frozen=True)
class ModelErrorSigma:
    """The two terms' parameters for one airframe (module docstring)."""

    mass_kg: float
    k_lin_kgps: float  # body x linear drag, N per m/s
    half_rho_cd: float  # 1/2 rho C_d of body x, N per (m/s)^2
    drag_rel_std: float  # u
    accel_offset_std_mps2: float  # sigma_b (0 where the filter estimates the offset)
    _drag_growth: float = field(init=False, repr=False, compare=False)  # exp(u), once: widen() runs at 200 Hz

    def __post_init__(self) -> None:
        object.__setattr__(self, "_drag_growth", math.exp(self.drag_rel_std))

    @classmethod
    def of_airframe(cls, airframe, accel_bias_estimated: bool = False) -> ModelErrorSigma:
        cal = airframe.identified
        u = airframe.drag_rel_std
        if u is None:
            u = DRAG_CALIBRATED_REL_STD if "drag_xy" in cal else DRAG_PRIOR_REL_STD
        sb = airframe.accel_offset_std_mps2
        if sb is None:
            sb = ACCEL_OFFSET_CALIBRATED_STD_MPS2 if "accel_offset" in cal else ACCEL_OFFSET_PRIOR_STD_MPS2
        if accel_bias_estimated:
            sb = 0.0
        return cls(airframe.mass_kg, float(airframe.drag_linear_kgps[0]),
                   0.5 * airframe.air_density_kgm3 * float(airframe.drag_quadratic_m2[0]), float(u), float(sb))

    def _airspeed_of_force(self, force_n: float) -> float:
        """``F^-1``: the airspeed whose drag is ``force_n`` (0 for a force at or below zero)."""
        if force_n <= 0.0:
            return 0.0
        k, h = self.k_lin_kgps, self.half_rho_cd
        if h <= 0.0:
            return force_n / max(k, MIN_DRAG_SLOPE_NPMPS)
        return 2.0 * force_n / (k + math.sqrt(k * k + 4.0 * h * force_n))  # the root of h s^2 + k s - F, stably

    def sigmas(self, airspeed_mps: float) -> tuple[float, float]:
        """(sigma_drag along the airspeed, sigma_offset per axis), m/s, at the filter's horizontal airspeed."""
        s = airspeed_mps
        force = self.k_lin_kgps * s + self.half_rho_cd * s * s
        grow = self._drag_growth
        sd_drag = 0.5 * (abs(s - self._airspeed_of_force(force / grow))
                         + abs(s - self._airspeed_of_force(force * grow)))
        dforce = self.mass_kg * self.accel_offset_std_mps2
        sd_offset = 0.5 * (abs(s - self._airspeed_of_force(force - dforce))
                           + abs(s - self._airspeed_of_force(force + dforce)))
        return sd_drag, sd_offset

    def horizontal_cov(self, airspeed_n_mps: float, airspeed_e_mps: float) -> tuple[float, float, float]:
        """The added covariance (nn, ne, ee), (m/s)^2, at the filter's horizontal airspeed (NED)."""
        s = math.hypot(airspeed_n_mps, airspeed_e_mps)
        sd_drag, sd_offset = self.sigmas(s)
        var_offset = sd_offset * sd_offset
        if s < 1e-9:
            return var_offset, 0.0, var_offset
        an, ae = airspeed_n_mps / s, airspeed_e_mps / s
        v = sd_drag * sd_drag
        return var_offset + v * an * an, v * an * ae, var_offset + v * ae * ae

    def widen(self, cov9: list[float], airspeed_n_mps: float, airspeed_e_mps: float) -> list[float]:
        """The filter's wind covariance (row-major 3x3) with the terms added to its horizontal block."""
        nn, ne, ee = self.horizontal_cov(airspeed_n_mps, airspeed_e_mps)
        out = list(cov9)
        out[0] += nn
        out[1] += ne
        out[3] += ne
        out[4] += ee
        return out
