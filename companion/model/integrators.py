"""Fixed-step integrators for batch vector fields (the paper's RK4, Section II-C)."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np


def rk4_step(field: Callable[..., np.ndarray], state: np.ndarray, dt: float, *inputs) -> np.ndarray:
    """Classical fourth-order Runge-Kutta step with inputs held over the step (zero-order hold).

    ``k1 = F(s), k2 = F(s + dt/2 k1), k3 = F(s + dt/2 k2), k4 = F(s + dt k3)``,
    ``s+ = s + dt/6 (k1 + 2 k2 + 2 k3 + k4)``, F(s) = field(s, *inputs).

    ``state`` may be a whole batch (N, n); ``field`` must accept the batch. On the rotation block
    the step is the embedded (9-entry) RK4 of the paper; its departure from SO(3) is O(dt^5) per
    step, and callers that need an exact rotation project with so3.orthonormalize.
    """
    half = 0.5 * dt
    k1 = field(state, *inputs)
    k2 = field(state + half * k1, *inputs)
    k3 = field(state + half * k2, *inputs)
    k4 = field(state + dt * k3, *inputs)
    k2 += k3
    k2 *= 2.0
    k2 += k1
    k2 += k4
    k2 *= dt / 6.0
    return state + k2


def rk4_step_scalar(field: Callable[..., list], state: list, dt: float, *inputs) -> list:
    """rk4_step for one state held as a list of floats (no array overhead)."""
    half = 0.5 * dt
    k1 = field(state, *inputs)
    k2 = field([s + half * k for s, k in zip(state, k1, strict=True)], *inputs)
    k3 = field([s + half * k for s, k in zip(state, k2, strict=True)], *inputs)
    k4 = field([s + dt * k for s, k in zip(state, k3, strict=True)], *inputs)
    sixth = dt / 6.0
    return [s + sixth * (a + 2.0 * (b + c) + d) for s, a, b, c, d in zip(state, k1, k2, k3, k4, strict=True)]
