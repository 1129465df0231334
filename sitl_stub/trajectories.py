"""Reference trajectories with analytic derivatives up to snap (for the geometric controller).

Each trajectory is a callable ``reference(t_s) -> FlatReference``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property

import numpy as np

from companion.control.reference import FlatReference


def _septic_smoothstep(tau: float) -> tuple[float, float, float, float, float]:
    """s(tau) = 35 tau^4 - 84 tau^5 + 70 tau^6 - 20 tau^7 and its four derivatives in tau.

    s(0) = 0, s(1) = 1, and the first three derivatives vanish at both ends, so a move built on it
    starts and stops with zero velocity, acceleration and jerk (finite snap).
    """
    if tau <= 0.0:
        return 0.0, 0.0, 0.0, 0.0, 0.0
    if tau >= 1.0:
        return 1.0, 0.0, 0.0, 0.0, 0.0
    t2, t3 = tau * tau, tau**3
    t4 = t2 * t2
    s = t4 * (35.0 - 84.0 * tau + 70.0 * t2 - 20.0 * t3)
    ds = t3 * (140.0 - 420.0 * tau + 420.0 * t2 - 140.0 * t3)
    dds = t2 * (420.0 - 1680.0 * tau + 2100.0 * t2 - 840.0 * t3)
    ddds = tau * (840.0 - 5040.0 * tau + 8400.0 * t2 - 4200.0 * t3)
    dddds = 840.0 - 10080.0 * tau + 25200.0 * t2 - 16800.0 * t3
    return s, ds, dds, ddds, dddds


@dataclass(frozen=True)
class PointToPoint:
    """Rest-to-rest move along a straight line from ``start`` to ``end``, then hold ``end``.

    ``x_d(t) = start + s((t - t0)/T) (end - start)`` with the septic smoothstep s. The paper's
    hover is start [0, 0, 0], end [1, 0, -1]; the straight-line flight is a longer move.
    """

    start_ned_m: np.ndarray
    end_ned_m: np.ndarray
    duration_s: float
    start_time_s: float = 0.0
    yaw_rad: float = 0.0

    def __call__(self, t_s: float) -> FlatReference:
        T = self.duration_s
        s, ds, dds, ddds, dddds = _septic_smoothstep((t_s - self.start_time_s) / T)
        d = np.asarray(self.end_ned_m) - np.asarray(self.start_ned_m)
        return FlatReference(
            np.asarray(self.start_ned_m) + s * d, (ds / T) * d, (dds / T**2) * d,
            (ddds / T**3) * d, (dddds / T**4) * d, self.yaw_rad,
        )


@dataclass(frozen=True)
class Lissajous:
    """``x_d,i(t) = a_i sin(w_i t + phi_i) + c_i`` per NED axis; the k-th derivative is
    ``a_i w_i^k sin(w_i t + phi_i + k pi/2)``.

    The paper's curve ``[sin t, sin 2t, -1 + 0.2 cos 2t]`` is a = [1, 1, 0.2], w = [1, 2, 2],
    phi = [0, 0, pi/2], c = [0, 0, -1].
    """

    amplitude_m: np.ndarray
    angular_rate_rps: np.ndarray
    phase_rad: np.ndarray
    offset_ned_m: np.ndarray
    yaw_rad: float = 0.0

    @cached_property
    def _coefficients(self) -> np.ndarray:
        """(5, 3): ``a_i w_i^k`` with the sign of ``sin(x + k pi/2)`` written as +-sin or +-cos."""
        a, w = np.asarray(self.amplitude_m, float), np.asarray(self.angular_rate_rps, float)
        return a * w ** np.arange(5)[:, None] * np.array([1.0, 1.0, -1.0, -1.0, 1.0])[:, None]

    def deviation(self, t_s: float) -> np.ndarray:
        """(5, 3): the derivatives 0..4 of ``x_d(t) - c`` (rows: position, velocity, ..., snap)."""
        arg = np.asarray(self.angular_rate_rps, float) * t_s + np.asarray(self.phase_rad, float)
        s, c = np.sin(arg), np.cos(arg)
        return self._coefficients * np.stack((s, c, s, c, s))

    def __call__(self, t_s: float) -> FlatReference:
        x = self.deviation(t_s)
        x[0] += np.asarray(self.offset_ned_m, float)
        return FlatReference(x[0], x[1], x[2], x[3], x[4], self.yaw_rad)


def paper_lissajous() -> Lissajous:
    """The paper's Lissajous ``[sin t, sin 2t, -1 + 0.2 cos 2t]`` (Section II-D)."""
    return Lissajous(np.array([1.0, 1.0, 0.2]), np.array([1.0, 2.0, 2.0]),
                     np.array([0.0, 0.0, math.pi / 2]), np.array([0.0, 0.0, -1.0]))


def figure_eight(half_width_m: float, mean_speed_mps: float, altitude_m: float = 5.0,
                 yaw_rad: float = 0.0) -> Lissajous:
    """Horizontal figure-eight ``[A sin wt, (A/2) sin 2wt, -h]`` flown at a mean ground speed.

    w is chosen so that one loop (period 2 pi / w) covers the curve's length L at the requested
    mean speed: ``w = 2 pi v / L``, L from the arc-length integral of the unit-rate curve.
    """
    if half_width_m <= 0.0 or mean_speed_mps <= 0.0:
        raise ValueError("figure_eight: half_width_m and mean_speed_mps must be positive")
    u = np.linspace(0.0, 2.0 * math.pi, 4001)
    speed_unit = np.hypot(half_width_m * np.cos(u), half_width_m * np.cos(2.0 * u))
    length_m = float(np.sum(0.5 * (speed_unit[1:] + speed_unit[:-1]) * np.diff(u)))
    w = 2.0 * math.pi * mean_speed_mps / length_m
    return Lissajous(np.array([half_width_m, 0.5 * half_width_m, 0.0]), np.array([w, 2.0 * w, 0.0]),
                     np.zeros(3), np.array([0.0, 0.0, -altitude_m]), yaw_rad)


_LEIBNIZ_K, _LEIBNIZ_M = np.tril_indices(5)  # x^(k) = sum_m C(k, m) e^(k - m) p^(m), m <= k
_LEIBNIZ_C = np.array([math.comb(k, m) for k, m in zip(_LEIBNIZ_K, _LEIBNIZ_M, strict=True)], float)


def _binomial_product(e: tuple[float, ...], p: np.ndarray) -> np.ndarray:
    """Derivatives 0..4 of a product ``e(t) p(t)`` from those of its factors (Leibniz's rule):
    ``(e p)^(k) = sum_m C(k, m) e^(k-m) p^(m)``. ``p``: (5, 3), its rows the derivatives 0..4."""
    L = np.zeros((5, 5))
    L[_LEIBNIZ_K, _LEIBNIZ_M] = _LEIBNIZ_C * np.asarray(e)[_LEIBNIZ_K - _LEIBNIZ_M]
    return L @ p


@dataclass(frozen=True)
class Mission:
    """A whole flight from the ground, as a real vehicle flies one: on the ground at ``ground_ned_m``
    until ``takeoff_s``, a climb to ``altitude_m`` over ``climb_s``, a pattern (its deviation from its
    centre, so a pattern may climb and sink about the mission's altitude) flown under an envelope
    that fades it in over ``blend_s`` and out again before ``land_s``, then a descent of ``climb_s`` to
    ``sink_m`` below the ground (so that the vehicle touches down with a small vertical speed, as a
    land detector needs), and on the ground after.

        x_d(t) = g + e(t) (p(t) - c) + z(t) e3
        z(t)   = -h s((t - t_to) / T_c) + (h + d) s((t - t_land) / T_c)
        e(t)   = s((t - t_to - T_c) / T_b) - s((t - t_land + T_b) / T_b)

    with s the septic smoothstep, p the pattern and c its centre (its offset): every derivative up to
    snap is analytic (Leibniz's rule for e p), so the geometric controller's feed-forward needs no
    numerical differentiation. The heading swings with the same envelope, ``psi(t) = psi_p + Y e(t)``
    (``yaw_swing_rad``), so that a body-fixed error and the wind can be told apart, as on real
    flights that turn.
    """

    pattern: Lissajous
    ground_ned_m: np.ndarray
    altitude_m: float
    takeoff_s: float
    climb_s: float
    blend_s: float
    land_s: float
    sink_m: float = 0.3
    yaw_swing_rad: float = 0.0

    @property
    def landed_s(self) -> float:
        """When the descent's reference reaches its end (below the ground)."""
        return self.land_s + self.climb_s

    def __call__(self, t_s: float) -> FlatReference:
        tc, tb = self.climb_s, self.blend_s
        h, d = self.altitude_m, self.sink_m
        up = _septic_smoothstep((t_s - self.takeoff_s) / tc)
        down = _septic_smoothstep((t_s - self.land_s) / tc)
        z = [(-h * up[k] + (h + d) * down[k]) / tc**k for k in range(5)]
        fade_in = _septic_smoothstep((t_s - self.takeoff_s - tc) / tb)
        fade_out = _septic_smoothstep((t_s - self.land_s + tb) / tb)
        e = tuple((fade_in[k] - fade_out[k]) / tb**k for k in range(5))
        x = _binomial_product(e, self.pattern.deviation(t_s))
        x[0] += np.asarray(self.ground_ned_m, float)
        x[:, 2] += z
        Y = self.yaw_swing_rad
        return FlatReference(x[0], x[1], x[2], x[3], x[4], self.pattern.yaw_rad + Y * e[0], Y * e[1], Y * e[2])
