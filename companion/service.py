"""``companion run``: the asyncio MAVLink service that estimates the wind at 200 Hz and streams WIND_COV.

Frames arrive on the link and are logged raw. Then companion.link.ingest checks and timestamps them,
a short reorder window puts them in vehicle-clock order, and the estimator runs on that clock (never
on arrival time, so the same flight gives the same estimate whatever the load). The outputs go back
on the link (and on any extra outputs): WIND_COV at the configured rate, HEARTBEAT with the
estimator's health, STATUSTEXT on events.
"""

from __future__ import annotations

import asyncio
import contextlib
import heapq
import math
import os
import signal
import socket
import sys
import time
from collections import deque
from dataclasses import asdict

import numpy as np

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import common as mavlink  # noqa: E402

from companion import __version__  # noqa: E402
from companion.config import ServiceConfig  # noqa: E402
from companion.estimation.interface import GpsMeasurement, ImuMeasurement  # noqa: E402
from companion.estimation.postfilter import CausalButterworth  # noqa: E402
from companion.estimation.ukf import WindUKF  # noqa: E402
from companion.geo import wind_from_direction_deg  # noqa: E402
from companion.link.ingest import (  # noqa: E402
    AttitudeMeasurement,
    FrameParser,
    Ingest,
    MotorMeasurement,
    VehicleEvent,
)
from companion.link.signing import SignatureVerifier, enable_outgoing, load_key  # noqa: E402
from companion.link.transport import Link  # noqa: E402
from companion.logbook import Logbook  # noqa: E402
from companion.model import so3  # noqa: E402
from companion.model.state import RigidBodyState  # noqa: E402

COMPID = mavlink.MAV_COMP_ID_ONBOARD_COMPUTER  # 191
ESTIMATOR_LOG_DECIMATION = 4  # /estimator at a quarter of the IMU rate
# The estimate is not vouched for when its inputs are this old: the motor outputs in vehicle time (the
# thrust is held, and a held thrust is soon wrong), the IMU in wall time (live only: with the IMU gone
# the filter's clock stops, so only the wall clock shows it).
MOTOR_STALE_S = 0.5
IMU_STALE_WALL_S = 0.25
# An IMU gap longer than this (vehicle time) restarts the estimator: one prediction over it would be
# meaningless (the link was gone, or the vehicle's clock jumped ahead).
MAX_IMU_GAP_S = 0.5
START_FIX_AGE_S = 0.5  # the estimator starts only from a GPS fix this recent
_STREAMS = {"imu": mavlink.MAVLINK_MSG_ID_HIGHRES_IMU, "gps": mavlink.MAVLINK_MSG_ID_GPS_RAW_INT,
            "motors": mavlink.MAVLINK_MSG_ID_SERVO_OUTPUT_RAW, "attitude": mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION}
_PRIORITY = {MotorMeasurement: 0, AttitudeMeasurement: 1, ImuMeasurement: 2, GpsMeasurement: 3}


def _ts(t_s: float) -> dict:
    """A foxglove Timestamp of vehicle time."""
    sec = math.floor(t_s)
    return {"sec": int(sec), "nsec": int(round((t_s - sec) * 1e9)) % 1_000_000_000}


_TS = {"type": "object", "properties": {"sec": {"type": "integer"}, "nsec": {"type": "integer"}}}
_ARR = {"type": "array", "items": {"type": "number"}}


def _schema(title: str, **props) -> dict:
    return {"title": title, "type": "object", "properties": {"timestamp": _TS, **props}}


_WIND = {"wind_ned_mps": _ARR, "covariance": _ARR, "valid": {"type": "boolean"}, "sigma_ned_mps": _ARR,
         "speed_horizontal_mps": {"type": "number"}, "direction_from_deg": {"type": "number"},
         "lower_2sigma_ned_mps": _ARR, "upper_2sigma_ned_mps": _ARR}

CHANNELS = {
    "/mavlink/in": ("mavlink2.frame", None),
    "/mavlink/out": ("mavlink2.frame", None),
    "/imu": ("companion.Imu", _schema("companion.Imu", accel_body_mps2=_ARR, gyro_body_rps=_ARR)),
    "/gps": ("foxglove.LocationFix", _schema(
        "foxglove.LocationFix", frame_id={"type": "string"}, latitude={"type": "number"},
        longitude={"type": "number"}, altitude={"type": "number"}, position_covariance=_ARR,
        position_covariance_type={"type": "integer"})),
    "/motors": ("companion.Motors", _schema("companion.Motors", pwm_us=_ARR, thrust_n={"type": "number"},
                                            moment_body_nm=_ARR)),
    "/wind": ("companion.Wind", _schema("companion.Wind", **_WIND)),
    "/estimator": ("companion.EstimatorState", _schema(
        "companion.EstimatorState", pos_ned_m=_ARR, vel_ned_mps=_ARR, quat_wxyz=_ARR, wind_rate_ned_mps2=_ARR,
        nis_accel={"type": "number"}, nis_gps={"type": "number"}, step_us={"type": "number"},
        innovation_accel_mps2=_ARR)),
    "/innovation/gps": ("companion.GpsInnovation", _schema(
        "companion.GpsInnovation", innovation_ned_m=_ARR, nis={"type": "number"}, fused={"type": "boolean"})),
    "/wind/smoothed": ("companion.Wind", _schema("companion.Wind", **_WIND)),
    "/health": ("companion.Health", _schema(
        "companion.Health", status={"type": "string"}, rejections={"type": "object"},
        estimator={"type": "object"}, link={"type": "object"}, log_dropped={"type": "integer"})),
    "/events": ("companion.Event", _schema("companion.Event", severity={"type": "integer"}, text={"type": "string"})),
}



def wind_payload(t_s: float, wind_ned: np.ndarray, cov: np.ndarray, valid: bool) -> dict:
    """A /wind record: the estimate, its covariance and sigmas, and the horizontal speed and direction."""
    sigma = np.sqrt(np.maximum(np.diag(cov), 0.0))
    return {"timestamp": _ts(t_s), "wind_ned_mps": wind_ned.tolist(), "covariance": cov.reshape(9).tolist(),
            "valid": bool(valid), "sigma_ned_mps": sigma.tolist(),
            "speed_horizontal_mps": float(math.hypot(wind_ned[0], wind_ned[1])),
            "direction_from_deg": wind_from_direction_deg(wind_ned),
            # the 2-sigma band as two series, for plot panels that cannot do arithmetic (Foxglove)
            "lower_2sigma_ned_mps": (wind_ned - 2.0 * sigma).tolist(),
            "upper_2sigma_ned_mps": (wind_ned + 2.0 * sigma).tolist()}


class WindService:
    def __init__(self, config: ServiceConfig, log_dir: str | None = None, outputs: tuple[str, ...] = (),
                 config_text: str = "", log_file: str | None = None, clock_ns=None, record_history: bool = False):
        """``log_file`` and ``clock_ns``: for replay, one output file written synchronously, and log times
        from the replayed log instead of the wall clock (so a replay's log lines up with the original).
        ``record_history``: the estimators keep what the smoother needs (replay --smooth)."""
        self.cfg = config
        self.parser = FrameParser()
        self.ingest = Ingest(config.airframe.motors, config.link.vehicle_sysid, config.link.vehicle_compid)
        self.out = mavlink.MAVLink(None, srcSystem=max(config.link.vehicle_sysid, 1), srcComponent=COMPID)
        self.estimator: WindUKF | None = None
        self.outputs = outputs
        self.links: list[Link] = []
        self._heap: list = []
        self._seq = 0
        self._newest_imu_s = -math.inf
        self._held_thrust = (config.airframe.hover_thrust_n, np.zeros(3))
        self._last_motor_t_s = -math.inf
        self._attitude: np.ndarray | None = None
        self._last_fix: GpsMeasurement | None = None
        self._last_data_wall: dict[str, float] = {}
        self._requested = False
        self.status = mavlink.MAV_STATE_STANDBY
        self.frames_in = 0
        self.frames_out = 0
        self.step_us: deque[float] = deque(maxlen=20000)
        self.latency_us: deque[float] = deque(maxlen=20000)
        self.events: list[str] = []
        self._gust_filter = CausalButterworth(1.0, config.output.wind_cov_rate_hz) \
            if config.output.wind_cov_rate_hz > 2.0 else None
        self._gust: deque = deque()
        self.last_wind_cov = None
        self._estimator_logs = 0
        self.log = Logbook(log_dir or config.logging.dir, CHANNELS, {
            "software": {"name": "companion-wind", "version": __version__},
            "config": {"source": config.source, "toml": config_text or "(defaults)"},
        }, rotate_bytes=config.logging.rotate_mb * 1e6, rotate_s=config.logging.rotate_s,
            queue_size=config.logging.queue_size, file_path=log_file, synchronous=clock_ns is not None)
        self._clock_ns = clock_ns or time.time_ns
        self.verifier: SignatureVerifier | None = None
        if config.link.signing_key_file:
            key = load_key(config.link.signing_key_file)
            self.verifier = SignatureVerifier(key, clock_s=lambda: self._clock_ns() * 1e-9)
            enable_outgoing(self.out, key, unix_s=self._clock_ns() * 1e-9)
        self._replay = clock_ns is not None
        self.record_history = record_history
        self.finished_estimators: list[WindUKF] = []  # replaced after a vehicle reboot
        self.wind_log_times: deque[tuple[float, int]] = deque()  # (estimator t_s, log ns), with record_history

    def _put(self, topic: str, t_ns: int, payload) -> None:
        self.log.put(topic, t_ns, payload, block=self._replay)

    # ------------------------------------------------------------------ lifecycle
    async def run(self, stop: asyncio.Event) -> None:
        main = Link(self.cfg.link.connect, self.on_bytes, self.event)
        self.links = [main] + [Link(url, lambda data: None, self.event) for url in self.outputs]
        for link in self.links:
            await link.start()
        self.event(f"companion {__version__} started on {self.cfg.link.connect}", mavlink.MAV_SEVERITY_INFO)
        sd_notify("READY=1")
        tasks = [asyncio.create_task(c) for c in (self._heartbeat_loop(), self._wind_cov_loop(),
                                                  self._watchdog_loop(), self._health_loop())]
        try:
            await stop.wait()
        finally:
            for t in tasks:
                t.cancel()
            for t in tasks:
                with contextlib.suppress(asyncio.CancelledError):
                    await t
            for link in self.links:
                await link.close()
            self.log.close()

    def event(self, text: str, severity: int = mavlink.MAV_SEVERITY_NOTICE) -> None:
        """An event: printed, logged, and sent as STATUSTEXT (first 50 characters)."""
        self.events.append(text)
        print(f"companion: {text}", file=sys.stderr, flush=True)
        t = self._newest_imu_s if math.isfinite(self._newest_imu_s) else 0.0
        self._put("/events", self._clock_ns(), {"timestamp": _ts(t), "severity": severity, "text": text})
        if self.links:
            self.send(self.out.statustext_encode(severity, text[:50].encode()))

    # ------------------------------------------------------------------ incoming
    def on_bytes(self, data: bytes) -> None:
        arrival = time.perf_counter_ns()
        now_ns = self._clock_ns()
        for msg in self.parser.feed(data):
            raw = msg.get_msgbuf() if msg.get_type() != "BAD_DATA" else bytes(getattr(msg, "data", b""))
            self.frames_in += 1
            self._put("/mavlink/in", now_ns, bytes(raw))
            if self.verifier is not None and msg.get_type() != "BAD_DATA":
                reason = self.verifier.check(raw, msg.get_srcSystem(), msg.get_srcComponent())
                if reason is not None:
                    self.ingest.reject(reason)  # logged above, counted, never acted on
                    continue
            for item in self.ingest.handle(msg):
                if isinstance(item, VehicleEvent):
                    self._on_vehicle_event(item)
                    continue
                self._push(item)
        self._release(arrival)

    def _push(self, item) -> None:
        heapq.heappush(self._heap, (item.t_s, _PRIORITY[type(item)], self._seq, item))
        self._seq += 1
        if isinstance(item, ImuMeasurement):
            self._newest_imu_s = max(self._newest_imu_s, item.t_s)
            self._last_data_wall["imu"] = time.monotonic()
        elif isinstance(item, GpsMeasurement):
            self._last_data_wall["gps"] = time.monotonic()
        elif isinstance(item, MotorMeasurement):
            self._last_data_wall["motors"] = time.monotonic()
        else:
            self._last_data_wall["attitude"] = time.monotonic()

    def _release(self, arrival_ns: int) -> None:
        limit = self._newest_imu_s - self.cfg.estimator.reorder_window_s
        while self._heap and self._heap[0][0] <= limit + 1e-9:
            _, _, _, item = heapq.heappop(self._heap)
            self._process(item, arrival_ns)

    def _on_vehicle_event(self, ev: VehicleEvent) -> None:
        if ev.kind == "sysid":
            self.out.srcSystem = self.ingest.sysid
            self.event(ev.text, mavlink.MAV_SEVERITY_INFO)
            self._request_streams()
        elif ev.kind == "reboot":
            self._heap.clear()
            self._newest_imu_s = -math.inf
            self._last_motor_t_s = -math.inf  # the old boot's clock: its thrust is of unknown age now
            if self.estimator is not None:
                self.finished_estimators.append(self.estimator)
                self.estimator = None
                self.status = mavlink.MAV_STATE_CRITICAL
            self.event(f"{ev.text}; estimator restarts", mavlink.MAV_SEVERITY_WARNING)
        else:
            self.event(ev.text, mavlink.MAV_SEVERITY_INFO)

    # ------------------------------------------------------------------ estimation
    def _process(self, item, arrival_ns: int) -> None:
        t_ns = self._clock_ns()
        if isinstance(item, MotorMeasurement):
            self._held_thrust = (item.thrust_n, item.moment_body_nm)
            self._last_motor_t_s = item.t_s
            self._put("/motors", t_ns, {"timestamp": _ts(item.t_s), "pwm_us": item.pwm_us.tolist(),
                                           "thrust_n": item.thrust_n, "moment_body_nm": item.moment_body_nm.tolist()})
        elif isinstance(item, AttitudeMeasurement):
            self._attitude = item.quat_wxyz
        elif isinstance(item, GpsMeasurement):
            self._last_fix = item
            o = self.ingest.origin
            lat, lon, alt = o.to_geodetic(*item.pos_ned_m)
            sn = self.cfg.estimator.gps_pos_noise_m ** 2
            self._put("/gps", t_ns, {"timestamp": _ts(item.t_s), "frame_id": "wgs84", "latitude": lat,
                                        "longitude": lon, "altitude": alt,
                                        "position_covariance": [sn, 0, 0, 0, sn, 0, 0, 0,
                                                                self.cfg.estimator.gps_alt_noise_m ** 2],
                                        "position_covariance_type": 2})
            if self.estimator is not None:
                self.estimator.update(item)
        elif isinstance(item, ImuMeasurement):
            self._put("/imu", t_ns, {"timestamp": _ts(item.t_s), "accel_body_mps2": item.accel_body_mps2.tolist(),
                                        "gyro_body_rps": item.gyro_body_rps.tolist()})
            if self.estimator is not None and item.t_s - self.estimator.t_s > MAX_IMU_GAP_S + \
                    self.estimator.config.fusion_horizon_s:
                gap = item.t_s - self.estimator.t_s
                self.finished_estimators.append(self.estimator)
                self.estimator = None
                self.event(f"IMU gap of {gap:.1f} s: estimator restarts at the next GPS fix",
                           mavlink.MAV_SEVERITY_WARNING)
            if self.estimator is None:
                self._maybe_start(item.t_s)
                return
            t0 = time.perf_counter_ns()
            f, M = self._held_thrust
            self.estimator.predict(f, M, 0.0, thrust_age_s=item.t_s - self._last_motor_t_s)
            self.estimator.update(item)
            t1 = time.perf_counter_ns()
            self.step_us.append((t1 - t0) / 1e3)
            self.latency_us.append((t1 - arrival_ns) / 1e3)
            self._log_estimate(t_ns, (t1 - t0) / 1e3)

    def _maybe_start(self, t_s: float) -> None:
        fix = self._last_fix
        if fix is None or abs(t_s - fix.t_s) > START_FIX_AGE_S:
            return  # start from a fix of now, not one from before an outage
        rot = so3.from_quaternion_wxyz(self._attitude) if self._attitude is not None else np.eye(3)
        vel = np.zeros(3)
        if fix.vel_ned_mps is not None and np.all(np.isfinite(fix.vel_ned_mps[:2])):
            vel[:2] = fix.vel_ned_mps[:2]
        init = RigidBodyState(np.asarray(fix.pos_ned_m, float), vel, rot, np.zeros(3))
        self.estimator = WindUKF(self.cfg.airframe, init, self.cfg.estimator.ukf_config(),
                                 force_dist_ned_n=self.cfg.airframe.disturbance_force_ned_n, t0_s=t_s,
                                 record_history=self.record_history)
        self.status = mavlink.MAV_STATE_ACTIVE
        how = "autopilot attitude" if self._attitude is not None else "LEVEL attitude (no ATTITUDE_QUATERNION yet)"
        self.event(f"estimator started at t={t_s:.2f} s from the GPS fix and {how}", mavlink.MAV_SEVERITY_INFO)

    def _log_estimate(self, t_ns: int, step_us: float) -> None:
        est = self.estimator
        while est.gps_innovations:
            t_fix, nu, nis, fused = est.gps_innovations.popleft()
            self._put("/innovation/gps", t_ns, {"timestamp": _ts(t_fix), "innovation_ned_m": nu.tolist(),
                                                "nis": nis, "fused": bool(fused)})
        m = est.mean
        P = est.wind_cov
        if self.record_history:
            self.wind_log_times.append((est.t_s, t_ns))
        self._put("/wind", t_ns, wind_payload(est.t_s, m.wind_ned, P, self.wind_trusted()))
        self._estimator_logs += 1
        if self._estimator_logs % ESTIMATOR_LOG_DECIMATION:
            return  # the full state at 50 Hz; the wind (above) and every raw frame at full rate
        q = so3.to_quaternion_wxyz(m.rot_body_to_ned)
        self._put("/estimator", t_ns, {
            "timestamp": _ts(est.t_s), "pos_ned_m": m.pos_ned.tolist(), "vel_ned_mps": m.vel_ned.tolist(),
            "quat_wxyz": q, "wind_rate_ned_mps2": m.wind_rate_ned.tolist(),
            "nis_accel": est.last_nis.get("accel", math.nan), "nis_gps": est.last_nis.get("gps", math.nan),
            "step_us": step_us, "innovation_accel_mps2": est.last_accel_innovation.tolist()})

    # ------------------------------------------------------------------ outgoing
    def send(self, msg) -> None:
        buf = msg.pack(self.out)
        self.out.seq = (self.out.seq + 1) % 256
        self.frames_out += 1
        self._put("/mavlink/out", self._clock_ns(), bytes(buf))
        for link in self.links:
            link.send(bytes(buf))

    def _request_streams(self) -> None:
        if self.ingest.sysid == 0:
            return
        lc = self.cfg.link
        for name, mid in _STREAMS.items():
            rate = {"imu": lc.imu_rate_hz, "gps": lc.gps_rate_hz, "motors": lc.motor_rate_hz,
                    "attitude": lc.attitude_rate_hz}[name]
            self.send(self.out.command_long_encode(self.ingest.sysid, lc.vehicle_compid,
                                                   mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 0, mid, 1e6 / rate,
                                                   0, 0, 0, 0, 0))
        self._requested = True

    def wind_cov_message(self):
        """WIND_COV as the contract fills it (NaN wind and zero accuracies while not valid)."""
        est = self.estimator
        nan = float("nan")
        if est is None:
            t_us = int(max(self._newest_imu_s, 0.0) * 1e6)
            return self.out.wind_cov_encode(t_us, nan, nan, nan, nan, nan, nan, 0.0, 0.0)
        t_us = int(round(est.t_s * 1e6))
        m, P = est.mean, est.wind_cov
        alt = self.ingest.origin.alt_m - m.pos_ned[2] if self.ingest.origin else nan
        if not self.wind_trusted():
            return self.out.wind_cov_encode(t_us, nan, nan, nan, nan, nan, alt, 0.0, 0.0)
        var_h, var_v = self._gustiness(est.t_s, m.wind_ned)
        return self.out.wind_cov_encode(t_us, float(m.wind_ned[0]), float(m.wind_ned[1]), float(m.wind_ned[2]),
                                        var_h, var_v, float(alt), math.sqrt(max(P[0, 0] + P[1, 1], 0.0)),
                                        math.sqrt(max(P[2, 2], 0.0)))

    def _gustiness(self, t_s: float, wind: np.ndarray) -> tuple[float, float]:
        """1-sigma variability of the 1 Hz low-passed wind over the last window (NaN until it is full)."""
        w = self._gust_filter.step(wind) if self._gust_filter else wind
        self._gust.append((t_s, w))
        window = self.cfg.output.gustiness_window_s
        while self._gust and self._gust[0][0] < t_s - window:
            self._gust.popleft()
        if t_s - self._gust[0][0] < 0.95 * window:
            return float("nan"), float("nan")
        arr = np.array([g[1] for g in self._gust])
        return float(math.sqrt(arr[:, 0].var() + arr[:, 1].var())), float(arr[:, 2].std())

    async def _wind_cov_loop(self) -> None:
        period = 1.0 / self.cfg.output.wind_cov_rate_hz
        next_t = time.monotonic()
        while True:
            next_t += period
            await asyncio.sleep(max(0.0, next_t - time.monotonic()))
            if self.ingest.sysid == 0:
                continue
            msg = self.wind_cov_message()
            self.last_wind_cov = msg
            self.send(msg)

    def _health_status(self) -> int:
        if self.estimator is None:
            was_critical = self.status == mavlink.MAV_STATE_CRITICAL
            return mavlink.MAV_STATE_CRITICAL if was_critical else mavlink.MAV_STATE_STANDBY
        return mavlink.MAV_STATE_ACTIVE if self.wind_trusted() else mavlink.MAV_STATE_CRITICAL

    def wind_trusted(self) -> bool:
        """The estimator vouches for its wind (``wind_valid``) and its inputs are fresh: motor outputs
        within MOTOR_STALE_S of vehicle time and, live, IMU samples within IMU_STALE_WALL_S of wall time."""
        est = self.estimator
        if est is None or not est.wind_valid or est.t_s - self._last_motor_t_s > MOTOR_STALE_S:
            return False
        return self._replay or time.monotonic() - self._last_data_wall.get("imu", -math.inf) <= IMU_STALE_WALL_S

    async def _heartbeat_loop(self) -> None:
        while True:
            self.status = self._health_status()
            self.send(self.out.heartbeat_encode(mavlink.MAV_TYPE_ONBOARD_CONTROLLER, mavlink.MAV_AUTOPILOT_INVALID,
                                                0, 0, self.status))
            sd_notify("WATCHDOG=1")
            await asyncio.sleep(1.0)

    async def _watchdog_loop(self) -> None:
        """Request the streams again when one goes quiet; say so once per outage."""
        quiet: set[str] = set()
        while True:
            await asyncio.sleep(0.5)
            if self.ingest.sysid == 0:
                continue
            now = time.monotonic()
            timeout = self.cfg.link.stream_timeout_s
            gone = {k for k in _STREAMS if now - self._last_data_wall.get(k, -math.inf) > timeout}
            for name in gone - quiet:
                self.event(f"stream {name} lost", mavlink.MAV_SEVERITY_WARNING)
            for name in quiet - gone:
                self.event(f"stream {name} back", mavlink.MAV_SEVERITY_INFO)
            if gone:
                self._request_streams()
            quiet = gone

    async def _health_loop(self) -> None:
        while True:
            await asyncio.sleep(1.0)
            est = self.estimator
            t = est.t_s if est else max(self._newest_imu_s, 0.0)
            for link in self.links:
                dropped = link.refresh_kernel_drops()
                if dropped:
                    self.event(f"link {link.url}: the kernel dropped {dropped} datagrams (the service fell behind; "
                               f"{link.stats.kernel_drops} in all)", mavlink.MAV_SEVERITY_WARNING)
            self._put("/health", self._clock_ns(), {
                "timestamp": _ts(t), "status": {3: "STANDBY", 4: "ACTIVE", 5: "CRITICAL"}.get(self.status, "?"),
                "rejections": dict(self.ingest.rejections), "estimator": dict(est.counters) if est else {},
                "link": {link.url: asdict(link.stats) for link in self.links}, "log_dropped": self.log.dropped})


def sd_notify(state: str) -> None:
    """systemd's notify protocol (Type=notify, WatchdogSec): a datagram to $NOTIFY_SOCKET, if set."""
    addr = os.environ.get("NOTIFY_SOCKET")
    if not addr:
        return
    if addr.startswith("@"):
        addr = "\0" + addr[1:]
    with contextlib.suppress(OSError), socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM) as s:
        s.connect(addr)
        s.sendall(state.encode())


def run_service(config: ServiceConfig, log_dir: str | None, outputs: tuple[str, ...], config_text: str = "") -> int:
    service = WindService(config, log_dir, outputs, config_text)

    async def main() -> None:
        stop = asyncio.Event()
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGTERM, signal.SIGINT):
            loop.add_signal_handler(sig, stop.set)
        await service.run(stop)

    asyncio.run(main())
    if service.step_us:
        s, lat = np.array(service.step_us), np.array(service.latency_us)
        cpu = time.process_time()
        print(f"companion: stopped; {service.frames_in} frames in, {service.frames_out} out; estimator step median "
              f"{np.median(s):.0f} us; IMU arrival to estimate median {np.median(lat):.0f} us p99 "
              f"{np.percentile(lat, 99):.0f} us; process CPU {cpu:.2f} s; log records {service.log.written} written, "
              f"{service.log.dropped} dropped, queue peak {service.log.queue_peak}; kernel drops "
              f"{sum(link.stats.kernel_drops for link in service.links)}; "
              f"rejections {dict(service.ingest.rejections)}; "
              f"log {[str(p) for p in service.log.files]}", file=sys.stderr)
    return 0
