"""The reference a trajectory hands to the controller: flat outputs and their derivatives."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class FlatReference:
    """Desired position (NED) with derivatives up to snap, and heading with two derivatives.

    A quadrotor is differentially flat in (position, yaw): these are exactly what the geometric
    controller needs for analytic feed-forward of attitude, rate and angular acceleration
    (Lee, Leok & McClamroch 2010; FDCL uav_simulator), with no numerical differentiation.
    """

    pos_ned: np.ndarray
    vel_ned: np.ndarray
    acc_ned: np.ndarray
    jerk_ned: np.ndarray
    snap_ned: np.ndarray
    yaw_rad: float = 0.0
    yaw_rate_rps: float = 0.0
    yaw_acc_rps2: float = 0.0

    @classmethod
    def hold(cls, pos_ned, yaw_rad: float = 0.0) -> FlatReference:
        z = np.zeros(3)
        return cls(np.asarray(pos_ned, dtype=float), z, z, z, z, yaw_rad)
