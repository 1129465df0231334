"""Stochastic process models of the wind, shared by the production filter and the oracle.

The paper holds the wind constant between steps (``v_w' = 0``, paper-notes "Model"). A filter needs
a stochastic model (paper-notes item 6). Two are offered, each discretised exactly over dt:

- ``random_walk``: state w; ``w' = n_w``, ``E[n_w n_w^T] = q_w^2 I delta(t)``.
  ``F = I``, ``Q = q_w^2 dt I``.
- ``constant_rate``: state [w, w_dot]; ``w' = w_dot + n_w``, ``w_dot' = -w_dot / tau + n_r``
  (tau = inf: an integrated random walk, "nearly constant rate"). With ``a = e^(-dt/tau)``:
  ``F = [[I, tau (1 - a) I], [0, a I]]``; Q is the exact integral of the noise over dt, below.

Units: q_w in m/s/sqrt(s), q_r in m/s^2/sqrt(s), tau in s.

The vertical prior (``vertical_std_mps`` > 0; project model, docs/estimator.md "The vertical wind"): where
the thrust is not known independently of the vertical wind, nothing in the accelerometer separates the
two, and an unbounded vertical random walk wanders to metres per second, where, through the tilt
(``v_r = R^T (v - v_w)``), it moves the body-horizontal airspeed and with it the horizontal wind. The
vertical component is then a first-order Gauss-Markov process about zero, the atmosphere's own
vertical turbulence near the ground (Dryden: sigma_w of 0.5-1 m/s, a few seconds to tens of seconds):
``w_d' = -w_d / tau_v + n``, stationary 1-sigma ``s_v``: ``F = e^(-dt/tau_v)``, ``Q = s_v^2 (1 - F^2)``; its
rate is held at zero (``F = 0``, a variance of ``VERTICAL_RATE_STD^2`` so that the covariance stays
positive definite).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

VERTICAL_RATE_STD = 1e-3  # m/s^2: the vertical rate's 1-sigma under the vertical prior (module docstring)
# the diagonals of the 3x3 blocks in a matrix's first six rows and columns (indices for filling in place): upper
# left, upper right, lower left, lower right (also nav_models' transition)
DIAG_UPPER = (np.arange(3), np.arange(3))
DIAG_CROSS = (np.arange(3), np.arange(3, 6))
DIAG_CROSS_T = (np.arange(3, 6), np.arange(3))
DIAG_LOWER = (np.arange(3, 6), np.arange(3, 6))


@dataclass(frozen=True)
class WindProcess:
    kind: str = "constant_rate"
    q_wind: float = 0.1
    q_rate: float = 1.0
    rate_tau_s: float = math.inf
    vertical_std_mps: float = 0.0  # > 0: the vertical prior (module docstring); 0: the vertical as the others
    vertical_tau_s: float = 10.0

    def __post_init__(self) -> None:
        if self.kind not in ("random_walk", "constant_rate"):
            raise ValueError(f"wind process kind must be random_walk or constant_rate, got {self.kind!r}")
        if self.q_wind < 0 or self.q_rate < 0 or self.rate_tau_s <= 0:
            raise ValueError("wind process: q_wind, q_rate must be >= 0 and rate_tau_s > 0")
        if self.vertical_std_mps < 0 or self.vertical_tau_s <= 0:
            raise ValueError("wind process: vertical_std_mps must be >= 0 and vertical_tau_s > 0")

    @property
    def dim(self) -> int:
        return 3 if self.kind == "random_walk" else 6

    def transition(self, dt: float) -> tuple[np.ndarray, np.ndarray]:
        """(F, Q) of the discrete model over dt, for the wind block (3 or 6 states)."""
        F, Q = self._isotropic(dt)
        if self.vertical_std_mps > 0.0:
            a = math.exp(-dt / self.vertical_tau_s)
            z = [2] if self.kind == "random_walk" else [2, 5]
            F[z, :] = 0.0
            F[:, z] = 0.0
            Q[z, :] = 0.0
            Q[:, z] = 0.0
            F[2, 2] = a
            Q[2, 2] = self.vertical_std_mps**2 * (1.0 - a * a)
            if self.kind != "random_walk":
                Q[5, 5] = VERTICAL_RATE_STD**2
        return F, Q

    def _isotropic(self, dt: float) -> tuple[np.ndarray, np.ndarray]:
        if self.kind == "random_walk":
            I3 = np.eye(3)
            return I3.copy(), I3 * (self.q_wind**2 * dt)
        tau = self.rate_tau_s
        if math.isinf(tau):
            g, h, k = dt, dt**3 / 3.0, dt**2 / 2.0  # int phi12, int phi12^2, int phi12 phi22
            a, m = 1.0, dt  # phi22, int phi22^2
        else:
            a = math.exp(-dt / tau)
            g = tau * (1.0 - a)
            # phi12(s) = tau (1 - e^(-s/tau)), phi22(s) = e^(-s/tau), integrated over s in [0, dt]
            h = tau**2 * (dt - 2.0 * tau * (1.0 - a) + 0.5 * tau * (1.0 - a * a))
            k = tau * (tau * (1.0 - a) - 0.5 * tau * (1.0 - a * a))
            m = 0.5 * tau * (1.0 - a * a)
        q_r2 = self.q_rate**2
        # filled in place (np.block costs more than the rest of a filter step's set-up)
        F = np.zeros((6, 6))
        F[DIAG_UPPER] = 1.0
        F[DIAG_CROSS] = g
        F[DIAG_LOWER] = a
        Q = np.zeros((6, 6))
        Q[DIAG_UPPER] = q_r2 * h + self.q_wind**2 * dt
        Q[DIAG_CROSS] = Q[DIAG_CROSS_T] = q_r2 * k
        Q[DIAG_LOWER] = q_r2 * m
        return F, Q
