"""What the service writes to its log besides the raw frames: the measurements as it used them
(``/imu``, ``/gps``, ``/motors``), and every estimator step's wind (``/wind``), its GPS innovations and,
at a quarter of the IMU rate, the full state (``/estimator``). Channels: companion.logs.channels."""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Callable

import numpy as np

from companion.logs.channels import timestamp
from companion.model import so3
from companion.model.geo import GeoReference, wind_from_direction_deg
from companion.model.measurements import GpsMeasurement, ImuMeasurement, MotorMeasurement

ESTIMATOR_LOG_DECIMATION = 4  # /estimator at a quarter of the IMU rate


def wind_payload(t_s: float, wind_ned, cov, valid: bool, valid_vertical: bool | None = None) -> dict:
    """A /wind record: the estimate, its covariance and sigmas, and the horizontal speed and direction.
    ``wind_ned`` (3) and ``cov`` (3 x 3, or its 9 entries row by row): arrays or lists of floats.
    ``valid``: the horizontal wind is vouched for; ``valid_vertical``: the vertical too (default: as valid)."""
    w = wind_ned.tolist() if isinstance(wind_ned, np.ndarray) else list(wind_ned)
    c = cov.reshape(9).tolist() if isinstance(cov, np.ndarray) else list(cov)
    sigma = [math.sqrt(max(c[0], 0.0)), math.sqrt(max(c[4], 0.0)), math.sqrt(max(c[8], 0.0))]
    return {"timestamp": timestamp(t_s), "wind_ned_mps": w, "covariance": c,
            "valid": bool(valid), "valid_vertical": bool(valid if valid_vertical is None else valid_vertical),
            "sigma_ned_mps": sigma,
            "speed_horizontal_mps": math.hypot(w[0], w[1]),
            "direction_from_deg": wind_from_direction_deg(w),
            # the 2-sigma band as two series, for plot panels that cannot do arithmetic (Foxglove)
            "lower_2sigma_ned_mps": [w[0] - 2.0 * sigma[0], w[1] - 2.0 * sigma[1], w[2] - 2.0 * sigma[2]],
            "upper_2sigma_ned_mps": [w[0] + 2.0 * sigma[0], w[1] + 2.0 * sigma[1], w[2] + 2.0 * sigma[2]]}


class FlightRecorder:
    def __init__(self, put: Callable[[str, int, object], None], gps_pos_noise_m: float, gps_alt_noise_m: float,
                 record_history: bool = False):
        """``put(topic, log_ns, payload)`` logs. ``record_history``: keep the log time of every wind
        estimate, for the smoother's records to line up with them (replay --smooth)."""
        self._put = put
        sn = gps_pos_noise_m ** 2
        self._gps_cov = [sn, 0, 0, 0, sn, 0, 0, 0, gps_alt_noise_m ** 2]
        self.record_history = record_history
        self.wind_log_times: deque[tuple[float, int]] = deque()  # (estimator t_s, log ns)
        self._estimates = 0

    def motors(self, t_ns: int, item: MotorMeasurement) -> None:
        record = {"timestamp": timestamp(item.t_s), "pwm_us": item.pwm_us.tolist(), "thrust_n": item.thrust_n,
                  "moment_body_nm": item.moment_body_nm.tolist()}
        if item.rotor_rpm is not None:
            record["rotor_rpm"] = item.rotor_rpm.tolist()
        self._put("/motors", t_ns, record)

    def gps(self, t_ns: int, item: GpsMeasurement, origin: GeoReference) -> None:
        lat, lon, alt = origin.to_geodetic(*item.pos_ned_m)
        self._put("/gps", t_ns, {"timestamp": timestamp(item.t_s), "frame_id": "wgs84", "latitude": lat,
                                 "longitude": lon, "altitude": alt, "position_covariance": self._gps_cov,
                                 "position_covariance_type": 2})

    def imu(self, t_ns: int, item: ImuMeasurement) -> None:
        self._put("/imu", t_ns, {"timestamp": timestamp(item.t_s), "accel_body_mps2": item.accel_body_mps2.tolist(),
                                 "gyro_body_rps": item.gyro_body_rps.tolist()})

    def estimate(self, t_ns: int, est, valid: bool, step_us: float, valid_vertical: bool | None = None,
                 wind_now=None) -> None:
        """One estimator step: the GPS innovations since the last, the wind, and every fourth the state.
        ``wind_now``: the estimator's ``wind_now()`` where the caller has it already."""
        while est.gps_innovations:
            t_fix, nu, nis, fused = est.gps_innovations.popleft()
            self._put("/innovation/gps", t_ns, {"timestamp": timestamp(t_fix), "innovation_ned_m": nu.tolist(),
                                                "nis": nis, "fused": bool(fused)})
        if self.record_history:
            self.wind_log_times.append((est.t_s, t_ns))
        wind, cov = (wind_now or est.wind_now())[:2]
        self._put("/wind", t_ns, wind_payload(est.t_s, wind, cov, valid, valid_vertical))
        self._estimates += 1
        if self._estimates % ESTIMATOR_LOG_DECIMATION:
            return  # the full state at 50 Hz; the wind (above) and every raw frame at full rate
        m = est.mean
        q = so3.to_quaternion_wxyz(m.rot_body_to_ned)
        self._put("/estimator", t_ns, {
            "timestamp": timestamp(est.t_s), "pos_ned_m": m.pos_ned.tolist(), "vel_ned_mps": m.vel_ned.tolist(),
            "quat_wxyz": q, "wind_rate_ned_mps2": m.wind_rate_ned.tolist(),
            "nis_accel": est.last_nis.get("accel", math.nan), "nis_gps": est.last_nis.get("gps", math.nan),
            "step_us": step_us, "innovation_accel_mps2": est.last_accel_innovation.tolist(),
            "accel_noise_mps2": est.accel_noise_sigma()})
