"""The production filter's state and its retraction (it belongs to the model, not the filter).

Mean: position and velocity (NED), rotation body FRD -> NED, wind (NED), and optionally the wind's
rate and the world-frame force disturbance Delta1. Tangent vector, in this order:

    [dpos (3), dvel (3), dtheta (3), dwind (3), (dwind_rate (3)), (dDelta1 (3))]

with ``R (+) dtheta = R exp(hat(dtheta))`` (paper-notes item 5) and plain addition elsewhere.
``x.plus(dx).minus(x) == dx`` for |dtheta| < pi (tested). Sigma points are kept flat: one
(N, dof - 3) array of the Euclidean parts and one (N, 3, 3) array of rotations, so every point is
retracted and propagated in one pass.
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

    # -- flat forms: the filter keeps its mean as vector() and a rotation; the batch forms serve tests and tools
    def vector(self) -> np.ndarray:
        """The Euclidean parts in tangent order without the attitude: [x, v, v_w, (v_w'), (Delta1)]."""
        parts = [self.pos_ned, self.vel_ned, self.wind_ned]
        if self.layout.wind_rate:
            parts.append(self.wind_rate_ned)
        if self.layout.force_disturbance:
            parts.append(self.force_dist_ned)
        return np.concatenate(parts)

    @classmethod
    def from_vector(cls, vec: np.ndarray, rot: np.ndarray, layout: NavLayout, template: NavState) -> NavState:
        rate = vec[9:12] if layout.wind_rate else template.wind_rate_ned
        k = 12 if layout.wind_rate else 9
        dist = vec[k : k + 3] if layout.force_disturbance else template.force_dist_ned
        return cls(vec[0:3], vec[3:6], rot, vec[6:9], rate, dist, layout)

    def plus_batch(self, dx: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Retract every row of dx (N, dof): (vector parts (N, dof - 3), rotations (N, 3, 3))."""
        vec = self.vector() + dx[:, vector_index(self.layout)]
        return vec, self.rot_body_to_ned @ so3.exp_batch(dx[:, ATT])

    def minus_batch(self, vec: np.ndarray, rot: np.ndarray) -> np.ndarray:
        """Tangent vectors (N, dof) from this state to each (vector, rotation) pair."""
        out = np.empty((vec.shape[0], self.layout.dof))
        out[:, vector_index(self.layout)] = vec - self.vector()
        out[:, ATT] = so3.minus_batch(rot, self.rot_body_to_ned)
        return out


_VECTOR_INDEX: dict[NavLayout, np.ndarray] = {}


def vector_index(layout: NavLayout) -> np.ndarray:
    """Tangent-vector columns of the Euclidean parts, in the order of NavState.vector() (cached)."""
    idx = _VECTOR_INDEX.get(layout)
    if idx is None:
        idx = _VECTOR_INDEX[layout] = np.r_[0:6, 9 : layout.dof]
    return idx
