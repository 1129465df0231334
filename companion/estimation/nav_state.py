"""The production filter's state and its retraction (it belongs to the model, not the filter).

Mean: position and velocity (NED), rotation body FRD -> NED, wind (NED), and optionally the wind's
rate and the world-frame force disturbance Delta1. Tangent vector, in this order:

    [dpos (3), dvel (3), dtheta (3), dwind (3), (dwind_rate (3)), (dDelta1 (3))]

with ``R (+) dtheta = R exp(hat(dtheta))`` (paper-notes item 5) and plain addition elsewhere.
``x.plus(dx).minus(x) == dx`` for |dtheta| < pi (tested). Batches are struct-of-arrays so that every
sigma point is retracted and propagated in one pass.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from companion.model import so3


@dataclass(frozen=True)
class NavLayout:
    """Which optional blocks the state carries, and where each sits in the tangent vector."""

    wind_rate: bool = True
    force_disturbance: bool = False

    @property
    def dof(self) -> int:
        return 12 + 3 * self.wind_rate + 3 * self.force_disturbance

    @property
    def rate_slice(self) -> slice | None:
        return slice(12, 15) if self.wind_rate else None

    @property
    def dist_slice(self) -> slice | None:
        if not self.force_disturbance:
            return None
        start = 15 if self.wind_rate else 12
        return slice(start, start + 3)


POS, VEL, ATT, WIND = slice(0, 3), slice(3, 6), slice(6, 9), slice(9, 12)


@dataclass
class NavBatch:
    """N states as arrays: pos, vel, wind, wind_rate, force_dist (N, 3); rot (N, 3, 3)."""

    pos: np.ndarray
    vel: np.ndarray
    rot: np.ndarray
    wind: np.ndarray
    wind_rate: np.ndarray
    force_dist: np.ndarray


@dataclass
class NavState:
    """One state of the production filter (see the module docstring)."""

    pos_ned: np.ndarray
    vel_ned: np.ndarray
    rot_body_to_ned: np.ndarray
    wind_ned: np.ndarray
    wind_rate_ned: np.ndarray
    force_dist_ned: np.ndarray
    layout: NavLayout

    @property
    def dof(self) -> int:
        return self.layout.dof

    def copy(self) -> NavState:
        return NavState(self.pos_ned.copy(), self.vel_ned.copy(), self.rot_body_to_ned.copy(),
                        self.wind_ned.copy(), self.wind_rate_ned.copy(), self.force_dist_ned.copy(),
                        self.layout)

    def plus(self, dx: np.ndarray) -> NavState:
        L = self.layout
        rate = self.wind_rate_ned + dx[L.rate_slice] if L.wind_rate else self.wind_rate_ned
        dist = self.force_dist_ned + dx[L.dist_slice] if L.force_disturbance else self.force_dist_ned
        return NavState(self.pos_ned + dx[POS], self.vel_ned + dx[VEL],
                        so3.plus(self.rot_body_to_ned, dx[ATT]), self.wind_ned + dx[WIND], rate, dist, L)

    def minus(self, other: NavState) -> np.ndarray:
        L = self.layout
        parts = [self.pos_ned - other.pos_ned, self.vel_ned - other.vel_ned,
                 so3.minus(self.rot_body_to_ned, other.rot_body_to_ned), self.wind_ned - other.wind_ned]
        if L.wind_rate:
            parts.append(self.wind_rate_ned - other.wind_rate_ned)
        if L.force_disturbance:
            parts.append(self.force_dist_ned - other.force_dist_ned)
        return np.concatenate(parts)

    # -- batch forms ---------------------------------------------------------------------------
    def plus_batch(self, dx: np.ndarray) -> NavBatch:
        """Retract every row of dx (N, dof) at this state."""
        L = self.layout
        rate = self.wind_rate_ned + dx[:, L.rate_slice] if L.wind_rate else \
            np.broadcast_to(self.wind_rate_ned, (len(dx), 3))
        dist = self.force_dist_ned + dx[:, L.dist_slice] if L.force_disturbance else \
            np.broadcast_to(self.force_dist_ned, (len(dx), 3))
        return NavBatch(self.pos_ned + dx[:, POS], self.vel_ned + dx[:, VEL],
                        self.rot_body_to_ned @ so3.exp_batch(dx[:, ATT]), self.wind_ned + dx[:, WIND],
                        rate, dist)

    def minus_batch(self, batch: NavBatch, att_dev: np.ndarray | None = None) -> np.ndarray:
        """Tangent vectors (N, dof) from this state to each member of ``batch``.

        ``att_dev`` may supply the attitude part when the caller knows it exactly (the process
        model does), saving the batch log.
        """
        L = self.layout
        n = batch.pos.shape[0]
        out = np.empty((n, L.dof))
        out[:, POS] = batch.pos - self.pos_ned
        out[:, VEL] = batch.vel - self.vel_ned
        out[:, ATT] = so3.minus_batch(batch.rot, self.rot_body_to_ned) if att_dev is None else att_dev
        out[:, WIND] = batch.wind - self.wind_ned
        if L.wind_rate:
            out[:, L.rate_slice] = batch.wind_rate - self.wind_rate_ned
        if L.force_disturbance:
            out[:, L.dist_slice] = batch.force_dist - self.force_dist_ned
        return out
