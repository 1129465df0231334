"""What every wind estimator offers: predict with (f, M, dt) and the age of the report they come from,
update with a measurement, and a snapshot of the estimate. The service, the experiments and replay use
only this."""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass

import numpy as np

from companion.model.state import RigidBodyState


@dataclass(frozen=True)
class ImuMeasurement:
    """Body FRD specific force (m/s^2) and angular rate (rad/s) at vehicle time t_s."""

    t_s: float
    accel_body_mps2: np.ndarray
    gyro_body_rps: np.ndarray


@dataclass(frozen=True)
class GpsMeasurement:
    """Position (NED, m) and velocity (NED, m/s) of the instant t_s the fix describes."""

    t_s: float
    pos_ned_m: np.ndarray
    vel_ned_mps: np.ndarray | None = None


@dataclass(frozen=True)
class Estimate:
    """A snapshot: rigid-body state, wind in NED and its 3x3 covariance, disturbances if estimated."""

    state: RigidBodyState
    wind_ned_mps: np.ndarray
    wind_cov: np.ndarray
    force_dist_ned_n: np.ndarray | None = None
    torque_dist_body_nm: np.ndarray | None = None
    t_s: float | None = None  # the time the estimate describes, where it differs from "now"


class WindEstimator(ABC):
    """Common interface of paper-ukf, paper-ekf, the oracle and the production filters."""

    name: str = "estimator"

    @abstractmethod
    def predict(self, thrust_n: float, moment_body_nm: np.ndarray, dt_s: float, thrust_age_s: float = 0.0) -> None:
        """Propagate the estimate by dt_s under the thrust and torque that act over the step. ``thrust_age_s``:
        how old the motor report they come from is (0: given as they act, the paper's setting); an
        estimator that does not model a held thrust's error ignores it."""

    @abstractmethod
    def update(self, measurement: ImuMeasurement | GpsMeasurement) -> None:
        """Fuse one measurement."""

    @abstractmethod
    def estimate(self) -> Estimate:
        """The current estimate."""
