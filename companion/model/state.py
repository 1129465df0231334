"""The vehicle's rigid-body state with a retraction (navlie-style ``plus``/``minus``/``dof``).

The tangent vector is ``dx = [dpos (3), dvel (3), dtheta (3), drate (3)]``, dof 12, with the
attitude perturbed on the right: ``R (+) dtheta = R exp(hat(dtheta))`` (paper-notes item 5). The
contract every estimator relies on is ``x.plus(dx).minus(x) == dx`` for |dtheta| < pi.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from companion.model import so3
from companion.model.dynamics import POS, RATE, ROT, STATE_DIM, VEL


@dataclass(frozen=True)
class RigidBodyState:
    """Position and velocity in NED, rotation body FRD -> NED, body angular rate."""

    pos_ned: np.ndarray
    vel_ned: np.ndarray
    rot_body_to_ned: np.ndarray
    rate_body: np.ndarray

    dof = 12

    @classmethod
    def from_array(cls, flat: np.ndarray) -> RigidBodyState:
        """From the (18,) layout of companion.model.dynamics."""
        flat = np.asarray(flat, dtype=float)
        return cls(flat[POS].copy(), flat[VEL].copy(), flat[ROT].reshape(3, 3).copy(),
                   flat[RATE].copy())

    @classmethod
    def at_rest(cls, pos_ned=(0.0, 0.0, 0.0)) -> RigidBodyState:
        """Level, still, at ``pos_ned``."""
        return cls(np.array(pos_ned, dtype=float), np.zeros(3), np.eye(3), np.zeros(3))

    def to_array(self) -> np.ndarray:
        out = np.empty(STATE_DIM)
        out[POS] = self.pos_ned
        out[VEL] = self.vel_ned
        out[ROT] = np.reshape(self.rot_body_to_ned, 9)
        out[RATE] = self.rate_body
        return out

    def plus(self, dx: np.ndarray) -> RigidBodyState:
        """``x (+) dx``: vector parts add, the rotation is ``R exp(hat(dtheta))``."""
        dx = np.asarray(dx, dtype=float)
        return RigidBodyState(self.pos_ned + dx[0:3], self.vel_ned + dx[3:6],
                              so3.plus(self.rot_body_to_ned, dx[6:9]), self.rate_body + dx[9:12])

    def minus(self, other: RigidBodyState) -> np.ndarray:
        """``x (-) other`` such that ``other.plus(x.minus(other)) == x``."""
        return np.concatenate([
            self.pos_ned - other.pos_ned,
            self.vel_ned - other.vel_ned,
            so3.minus(self.rot_body_to_ned, other.rot_body_to_ned),
            self.rate_body - other.rate_body,
        ])
