"""What every wind estimator offers: the inputs of the next IMU interval (f, M, dt and the age of the
motor report they come from), an update with a measurement, and a snapshot of the estimate. The
experiments use only this. The measurement types are companion.model.measurements'."""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass

import numpy as np

from companion.model.measurements import GpsMeasurement, ImuMeasurement
from companion.model.state import RigidBodyState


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
    def set_inputs(self, thrust_n: float, moment_body_nm: np.ndarray, dt_s: float, thrust_age_s: float = 0.0) -> None:
        """The thrust and torque that act from now until the next IMU sample, dt_s later. ``thrust_age_s``:
        how old the motor report they come from is (0: given as they act, the paper's setting); an
        estimator that does not model a held thrust's error ignores it. What an estimator does with them
        is its own: the paper's filters predict over dt_s at once (their ``predict``), the production
        filter holds the thrust for the interval it runs when that sample arrives (``hold_thrust``)."""

    @abstractmethod
    def update(self, measurement: ImuMeasurement | GpsMeasurement) -> None:
        """Fuse one measurement."""

    @abstractmethod
    def estimate(self) -> Estimate:
        """The current estimate."""
