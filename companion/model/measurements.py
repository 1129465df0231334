"""What the vehicle's sensors and outputs report, in SI units and the project's frames, on the vehicle
clock: the vocabulary the MAVLink layer produces and the estimators consume. It lives with the physics
so that both may read it and neither need know the other."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class ImuMeasurement:
    """Body FRD specific force (m/s^2) and angular rate (rad/s) at vehicle time t_s."""

    t_s: float
    accel_body_mps2: np.ndarray
    gyro_body_rps: np.ndarray


@dataclass(frozen=True)
class GpsMeasurement:
    """Position (NED, m) and velocity (NED, m/s) of the instant t_s the fix describes, and the receiver's
    own 1-sigma of the position (horizontal, vertical; m) where it reports one (GPS_RAW_INT h_acc, v_acc)."""

    t_s: float
    pos_ned_m: np.ndarray
    vel_ned_mps: np.ndarray | None = None
    pos_std_m: tuple[float, float] | None = None


@dataclass(frozen=True)
class VelocityMeasurement:
    """The autopilot's own velocity estimate (NED, m/s) at vehicle time t_s (LOCAL_POSITION_NED: PX4's
    vehicle_local_position, ArduPilot's EKF), which fuses the receiver at its full rate and the barometer."""

    t_s: float
    vel_ned_mps: np.ndarray


@dataclass(frozen=True)
class MotorMeasurement:
    """The motors at vehicle time t_s and the collective thrust (N) and body FRD moment (N m) they make
    (companion.model.motors): from the outputs (``pwm_us``, in the motor model's PWM range) or, from ESC
    telemetry, from the rotor speeds (``rotor_rpm``; ``pwm_us`` then empty)."""

    t_s: float
    pwm_us: np.ndarray
    thrust_n: float
    moment_body_nm: np.ndarray
    rotor_rpm: np.ndarray | None = None


@dataclass(frozen=True)
class AttitudeMeasurement:
    """The autopilot's attitude at vehicle time t_s: body FRD to NED, as a unit quaternion (w, x, y, z)."""

    t_s: float
    quat_wxyz: np.ndarray


@dataclass(frozen=True)
class FlightStateReport:
    """What the vehicle says of its flight state (HEARTBEAT's armed flag, EXTENDED_SYS_STATE's
    landed_state, MAV_LANDED_STATE_*), placed at t_s: the vehicle time of the newest IMU sample when it
    came (neither message carries a time of its own). A field the message does not hold is None."""

    t_s: float
    armed: bool | None = None
    landed_state: int | None = None
