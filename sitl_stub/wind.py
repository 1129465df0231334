"""Wind fields for the simulator: velocity of the air mass in NED, m/s (the way it blows toward).

Every field has ``reset(rng, dt_s)`` (called once before a run) and ``sample(t_s)`` for
non-decreasing times. Deterministic fields ignore the generator; Dryden turbulence draws from it,
so a seed fixes the run.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np


def expm_small(M: np.ndarray) -> np.ndarray:
    """``expm(M)`` of a small square matrix by scaling and squaring its Taylor series: M / 2^s with
    ``|M / 2^s|_inf <= 1/4``, the series summed until a term adds nothing, then squared s times (Moler & Van
    Loan 2003, "Nineteen dubious ways to compute the exponential of a matrix": the Taylor series with scaling and
    squaring, sound for the well-conditioned 1x1 and 2x2 shaping filters here). Equal to scipy.linalg.expm to
    rounding (tests/test_wind.py), without scipy.linalg's 0.3 s import in every SITL process."""
    n = M.shape[0]
    norm = float(np.abs(M).sum(axis=1).max())
    s = max(0, math.ceil(math.log2(norm / 0.25))) if norm > 0.25 else 0
    X = M / 2.0**s
    E = np.eye(n)
    term = np.eye(n)
    for k in range(1, 30):
        term = term @ X / k
        E = E + term
        if np.abs(term).max() <= 1e-17 * np.abs(E).max():
            break
    for _ in range(s):
        E = E @ E
    return E


def lyapunov_small(A: np.ndarray, Q: np.ndarray) -> np.ndarray:
    """The P with ``A P + P A^T + Q = 0`` (A stable: the stationary covariance of ``x' = A x + w``,
    ``E[w w^T] = Q``), solved as ``(I kron A + A kron I) vec P = -vec Q``: exact for the 1x1 and 2x2 shaping
    filters (scipy.linalg.solve_continuous_lyapunov(A, -Q) gives the same to rounding)."""
    n = A.shape[0]
    eye = np.eye(n)
    P = np.linalg.solve(np.kron(eye, A) + np.kron(A, eye), -Q.reshape(-1)).reshape(n, n)
    return 0.5 * (P + P.T)


def block_diagonal(*blocks: np.ndarray) -> np.ndarray:
    """The blocks (2-D) on the diagonal of one matrix, zeros elsewhere (scipy.linalg.block_diag)."""
    out = np.zeros((sum(b.shape[0] for b in blocks), sum(b.shape[1] for b in blocks)))
    r = c = 0
    for b in blocks:
        out[r:r + b.shape[0], c:c + b.shape[1]] = b
        r, c = r + b.shape[0], c + b.shape[1]
    return out


class WindField:
    """Interface: air-mass velocity in NED as a function of time."""

    def reset(self, rng: np.random.Generator, dt_s: float) -> None:  # noqa: B027 - optional hook
        """Prepare for a run sampled every ``dt_s`` seconds."""

    def sample(self, t_s: float) -> np.ndarray:
        raise NotImplementedError


@dataclass
class ConstantWind(WindField):
    """``v_w = const`` (paper case 1: [4, 5, 0] m/s)."""

    wind_ned_mps: np.ndarray

    def sample(self, t_s: float) -> np.ndarray:
        return np.asarray(self.wind_ned_mps, dtype=float)


@dataclass
class SinusoidalWind(WindField):
    """``v_w,i = a_i sin(2 pi f_i t + phi_i) + c_i`` per NED axis.

    The paper's field (cases 2 and 3) is a = [5, 4, 4] m/s, f = [1/15, 2/15, 2/15] Hz.
    """

    amplitude_mps: np.ndarray
    frequency_hz: np.ndarray
    phase_rad: np.ndarray = field(default_factory=lambda: np.zeros(3))
    mean_ned_mps: np.ndarray = field(default_factory=lambda: np.zeros(3))

    def sample(self, t_s: float) -> np.ndarray:
        arg = 2.0 * math.pi * np.asarray(self.frequency_hz) * t_s + np.asarray(self.phase_rad)
        return np.asarray(self.amplitude_mps) * np.sin(arg) + np.asarray(self.mean_ned_mps)


def paper_sinusoidal_wind() -> SinusoidalWind:
    """``[5 sin(2 pi t/15), 4 sin(2 pi 2t/15), 4 sin(2 pi 2t/15)]`` m/s (paper Section II-D)."""
    return SinusoidalWind(np.array([5.0, 4.0, 4.0]), np.array([1.0, 2.0, 2.0]) / 15.0)


@dataclass
class OneCosineGust(WindField):
    """Discrete 1-cosine gust (MIL-F-8785C / MIL-HDBK-1797 shape), in time.

    Rises as ``(V/2)(1 - cos(pi (t - t0)/T_rise))`` over T_rise, holds V for ``hold_s``, then falls
    back with the mirrored shape. ``hold_s = inf`` is the standard's ramp-and-hold form.
    """

    amplitude_ned_mps: np.ndarray
    start_s: float
    rise_s: float
    hold_s: float = 0.0

    def sample(self, t_s: float) -> np.ndarray:
        tau = t_s - self.start_s
        if tau <= 0.0:
            level = 0.0
        elif tau < self.rise_s:
            level = 0.5 * (1.0 - math.cos(math.pi * tau / self.rise_s))
        elif tau < self.rise_s + self.hold_s:
            level = 1.0
        elif tau < 2.0 * self.rise_s + self.hold_s:
            level = 0.5 * (1.0 + math.cos(math.pi * (tau - self.rise_s - self.hold_s) / self.rise_s))
        else:
            level = 0.0
        return level * np.asarray(self.amplitude_ned_mps, dtype=float)


@dataclass
class SumWind(WindField):
    """Superposition of fields (a mean, turbulence, gusts)."""

    parts: list[WindField]

    def reset(self, rng: np.random.Generator, dt_s: float) -> None:
        for child_rng, part in zip(rng.spawn(len(self.parts)), self.parts, strict=True):
            part.reset(child_rng, dt_s)

    def sample(self, t_s: float) -> np.ndarray:
        return sum((p.sample(t_s) for p in self.parts), start=np.zeros(3))


def dryden_low_altitude_scales(altitude_m: float) -> tuple[np.ndarray, np.ndarray]:
    """MIL-HDBK-1797 low-altitude (h < 1000 ft) length scales and intensity ratios.

    ``L_u = 2 L_v = h / (0.177 + 0.000823 h)^1.2``, ``L_w = h / 2`` (h and L in feet), and
    ``sigma_u / sigma_w = sigma_v / sigma_w = 1 / (0.177 + 0.000823 h)^0.4``.
    Returns (L_uvw in metres, sigma ratios [u, v, w] / sigma_u).
    """
    ft = 0.3048
    h_ft = max(altitude_m / ft, 10.0)  # the formulas lose meaning below ~10 ft
    den = 0.177 + 0.000823 * h_ft
    L_u = h_ft / den**1.2
    lengths_m = np.array([L_u, L_u / 2.0, h_ft / 2.0]) * ft
    ratio_w = den**0.4
    return lengths_m, np.array([1.0, 1.0, ratio_w])


@dataclass
class DrydenTurbulence(WindField):
    """Dryden turbulence (MIL-HDBK-1797 transfer functions) on a mean wind, seeded.

    Along-wind u, cross-wind v and vertical w components are white noise shaped by

        H_u(s) = sigma_u sqrt(2 L_u / (pi V)) / (1 + (L_u/V) s)
        H_v(s) = sigma_v sqrt(2 L_v / (pi V)) (1 + (2 sqrt(3) L_v/V) s) / (1 + (2 L_v/V) s)^2
        H_w    as H_v with L_w, sigma_w

    (frozen turbulence advected past the vehicle at airspeed V). Each filter is discretised
    exactly: ``x+ = Ad x + n``, ``Ad = expm(A dt)``, ``n ~ N(0, P - Ad P Ad^T)`` with P the
    stationary covariance (continuous Lyapunov equation), and starts in its stationary
    distribution, so the output has the requested sigma from the first sample. The components are
    turned from the (u along the mean wind's horizontal direction, v to its right, w down) frame
    into NED and added to the mean.

    ``sigma_mps``: three values (u, v, w), or one value for sigma_u with sigma_v = sigma_u and
    sigma_w from the low-altitude ratio. Length scales from ``altitude_m`` unless given.
    """

    mean_ned_mps: np.ndarray
    sigma_mps: np.ndarray | float
    altitude_m: float = 10.0
    airspeed_mps: float | None = None
    length_scale_m: np.ndarray | None = None

    def __post_init__(self) -> None:
        lengths, ratios = dryden_low_altitude_scales(self.altitude_m)
        if self.length_scale_m is not None:
            lengths = np.asarray(self.length_scale_m, dtype=float)
        sigma = np.atleast_1d(np.asarray(self.sigma_mps, dtype=float))
        self.sigma_uvw = sigma if sigma.size == 3 else sigma[0] * ratios
        if np.any(self.sigma_uvw < 0.0):
            raise ValueError("DrydenTurbulence: sigma must be >= 0")
        self.lengths_uvw = lengths
        mean = np.asarray(self.mean_ned_mps, dtype=float)
        V = self.airspeed_mps if self.airspeed_mps is not None else float(np.linalg.norm(mean))
        self.V = max(V, 1.0)  # frozen-turbulence time scales blow up as V -> 0
        heading = math.atan2(mean[1], mean[0]) if np.hypot(mean[0], mean[1]) > 1e-6 else 0.0
        ch, sh = math.cos(heading), math.sin(heading)
        # columns: u (along wind), v (to its right), w (down) expressed in NED
        self.uvw_to_ned = np.array([[ch, -sh, 0.0], [sh, ch, 0.0], [0.0, 0.0, 1.0]])

    def _filters(self):
        """Continuous state-space (A, B, C) of each shaping filter, gains normalised later."""
        out = []
        L_u, L_v, L_w = self.lengths_uvw
        V = self.V
        out.append((np.array([[-V / L_u]]), np.array([[1.0]]), np.array([[1.0]])))
        for L in (L_v, L_w):
            b = 2.0 * L / V  # denominator (1 + b s)^2
            a = 2.0 * math.sqrt(3.0) * L / V  # numerator (1 + a s)
            A = np.array([[0.0, 1.0], [-1.0 / b**2, -2.0 / b]])
            B = np.array([[0.0], [1.0]])
            C = np.array([[1.0 / b**2, a / b**2]])
            out.append((A, B, C))
        return out

    def reset(self, rng: np.random.Generator, dt_s: float) -> None:
        self._rng = rng
        self._dt = dt_s
        self._t = 0.0
        parts = []
        for (A, B, C), sigma in zip(self._filters(), self.sigma_uvw, strict=True):
            P = lyapunov_small(A, B @ B.T)
            c = C[0] * (sigma / math.sqrt((C @ P @ C.T).item()))  # output variance exactly sigma^2
            Ad = expm_small(A * dt_s)
            Qd = P - Ad @ P @ Ad.T
            Lq = np.linalg.cholesky(Qd + 1e-15 * np.eye(len(Qd)))
            x = np.linalg.cholesky(P + 1e-15 * np.eye(len(P))) @ rng.standard_normal(len(P))
            parts.append((Ad, Lq, c, x))
        # The three filters as one block-diagonal system: one draw and two products per step (the draws
        # are those of the three filters in turn, and the zero blocks add exact zeros).
        self._Ad = block_diagonal(*(p[0] for p in parts))
        self._Lq = block_diagonal(*(p[1] for p in parts))
        self._C = block_diagonal(*(p[2][None, :] for p in parts))
        self._x = np.concatenate([p[3] for p in parts])
        self._mean_ned = np.asarray(self.mean_ned_mps, dtype=float)
        self._value = self._output()

    def _output(self) -> np.ndarray:
        return self._mean_ned + self.uvw_to_ned @ (self._C @ self._x)

    def sample(self, t_s: float) -> np.ndarray:
        # advance on the grid; between grid points the last value holds
        while self._t + 0.5 * self._dt <= t_s:
            self._x = self._Ad @ self._x + self._Lq @ self._rng.standard_normal(len(self._x))
            self._t += self._dt
            self._value = self._output()
        return self._value
