"""What the service says on the link, and on any extra outputs (a ground station): WIND_COV, HEARTBEAT
with the estimator's health, STATUSTEXT on events, and its own commands. Every frame it sends is
logged on ``/mavlink/out``."""

from __future__ import annotations

import math
import os
from collections import deque
from collections.abc import Callable

import numpy as np

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import common as mavlink  # noqa: E402

from companion.estimation.postfilter import CausalButterworth  # noqa: E402
from companion.link.signing import advance_outgoing  # noqa: E402
from companion.service.config import OutputConfig  # noqa: E402

COMPID = mavlink.MAV_COMP_ID_ONBOARD_COMPUTER  # 191
STATUSTEXT_CHARS = 50


class Gustiness:
    """1-sigma variability of the 1 Hz low-passed wind over the last ``window_s`` (WIND_COV's var_horiz
    and var_vert): ``sqrt(var(w_n) + var(w_e))`` and ``std(w_d)``, NaN until the window is full."""

    def __init__(self, rate_hz: float, window_s: float):
        self.window_s = window_s
        self._filter = CausalButterworth(1.0, rate_hz) if rate_hz > 2.0 else None
        self._samples: deque = deque()

    def step(self, t_s: float, wind_ned: np.ndarray) -> tuple[float, float]:
        w = self._filter.step(wind_ned) if self._filter else wind_ned
        self._samples.append((t_s, w))
        while self._samples and self._samples[0][0] < t_s - self.window_s:
            self._samples.popleft()
        if t_s - self._samples[0][0] < 0.95 * self.window_s:
            return float("nan"), float("nan")
        arr = np.array([g[1] for g in self._samples])
        return float(math.sqrt(arr[:, 0].var() + arr[:, 1].var())), float(arr[:, 2].std())


class Outputs:
    def __init__(self, config: OutputConfig, sysid: int, put: Callable[[str, int, object], None],
                 clock_ns: Callable[[], int]):
        """``put(topic, log_ns, payload)`` logs; ``clock_ns`` gives the log time."""
        self.cfg = config
        self.mav = mavlink.MAVLink(None, srcSystem=max(sysid, 1), srcComponent=COMPID)
        self.links: list = []
        self.frames_out = 0
        self._put = put
        self._clock_ns = clock_ns
        self._gustiness = Gustiness(config.wind_cov_rate_hz, config.gustiness_window_s)
        self._gust_estimator = None  # the estimator whose wind the gustiness holds
        self._gust_t_s = -math.inf

    def send(self, msg) -> None:
        if self.mav.signing.sign_outgoing:
            advance_outgoing(self.mav, self._clock_ns() * 1e-9)
        buf = msg.pack(self.mav)
        self.mav.seq = (self.mav.seq + 1) % 256
        self.frames_out += 1
        self._put("/mavlink/out", self._clock_ns(), bytes(buf))
        for link in self.links:
            link.send(bytes(buf))

    def statustext(self, text: str, severity: int) -> None:
        """STATUSTEXT of the first 50 characters, when there is a link to say it on."""
        if self.links:
            self.send(self.mav.statustext_encode(severity, text[:STATUSTEXT_CHARS].encode()))

    def heartbeat(self, status: int) -> None:
        self.send(self.mav.heartbeat_encode(mavlink.MAV_TYPE_ONBOARD_CONTROLLER, mavlink.MAV_AUTOPILOT_INVALID,
                                            0, 0, status))

    def wind_message(self, wind_cov):
        """ArduPilot's WIND (168, ardupilotmega) from the WIND_COV just made, as ArduPilot fills it
        (GCS_MAVLINK::send_wind: direction the wind comes *from* in degrees, atan2(-w_e, -w_n), -180..180;
        speed_z the NED down component); speed is the horizontal speed, as the message defines it (ArduPilot
        sends the 3-D length). None while the wind is not vouched for (ArduPilot sends no WIND then either)."""
        w_n, w_e, w_d = wind_cov.wind_x, wind_cov.wind_y, wind_cov.wind_z
        if not (math.isfinite(w_n) and math.isfinite(w_e)):
            return None
        from pymavlink.dialects.v20 import ardupilotmega  # here: only ArduPilot vehicles need the dialect

        return ardupilotmega.MAVLink_wind_message(math.degrees(math.atan2(-w_e, -w_n)), math.hypot(w_n, w_e), w_d)

    def wind_cov_message(self, estimator, trusted: bool, newest_imu_s: float, origin_alt_m: float | None,
                         vertical_trusted: bool | None = None, wind_cov9: list[float] | None = None):
        """WIND_COV as the contract fills it: NaN wind and zero accuracies while not ``trusted``; wind_z
        and var_vert NaN and vert_accuracy 0 while the horizontal is trusted and the vertical not
        (``vertical_trusted``, default: as ``trusted``). The gustiness starts again with every estimator.
        ``wind_cov9``: the wind's covariance as reported (row-major; service.flight: the filter's with the
        model's error added), else the filter's own."""
        nan = float("nan")
        enc = self.mav.wind_cov_encode
        if estimator is None:
            t_us = int(max(newest_imu_s, 0.0) * 1e6)
            return enc(t_us, nan, nan, nan, nan, nan, nan, 0.0, 0.0)
        t_us = int(round(estimator.t_s * 1e6))
        m, P = estimator.mean, (np.asarray(wind_cov9).reshape(3, 3) if wind_cov9 is not None else estimator.wind_cov)
        alt = origin_alt_m - m.pos_ned[2] if origin_alt_m is not None else nan
        if not trusted:
            return enc(t_us, nan, nan, nan, nan, nan, alt, 0.0, 0.0)
        if estimator is not self._gust_estimator or estimator.t_s < self._gust_t_s:
            # a new estimator (a restart, a reboot) or a clock that went back: none of the old wind counts
            self._gustiness = Gustiness(self.cfg.wind_cov_rate_hz, self.cfg.gustiness_window_s)
            self._gust_estimator = estimator
        self._gust_t_s = estimator.t_s
        var_h, var_v = self._gustiness.step(estimator.t_s, m.wind_ned)
        if vertical_trusted is False:
            return enc(t_us, float(m.wind_ned[0]), float(m.wind_ned[1]), nan, var_h, nan, float(alt),
                       math.sqrt(max(P[0, 0] + P[1, 1], 0.0)), 0.0)
        return enc(t_us, float(m.wind_ned[0]), float(m.wind_ned[1]), float(m.wind_ned[2]), var_h, var_v,
                   float(alt), math.sqrt(max(P[0, 0] + P[1, 1], 0.0)), math.sqrt(max(P[2, 2], 0.0)))
