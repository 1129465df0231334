"""``companion run``: the asyncio MAVLink service that estimates the wind at 200 Hz and streams WIND_COV.

This module is the wiring. Frames arrive on the link and are logged raw. Then companion.link.ingest
checks and timestamps them (after the signature check, when the link is signed), the reorder window
(service.reorder) puts them in vehicle-clock order, and the flight's estimator (service.flight) runs on
that clock (never on arrival time, so the same flight gives the same estimate whatever the load). The
outputs (service.outputs) go back on the link and on any extra outputs: WIND_COV at the configured
rate, HEARTBEAT with the estimator's health, STATUSTEXT on events. Stream supervision
(service.supervision) requests the streams and asks again for a quiet one.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import os
import sys
import time
from dataclasses import asdict, replace

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import common as mavlink  # noqa: E402

from companion import __version__  # noqa: E402
from companion.estimation.ukf_kernel_api import KERNEL  # noqa: E402
from companion.link.ingest import PX4_ESC_MOTOR_ORDER_SINCE, FrameParser, Ingest, VehicleEvent  # noqa: E402
from companion.link.profiles import profile_for  # noqa: E402
from companion.link.signing import SignatureVerifier, enable_outgoing, load_key  # noqa: E402
from companion.link.transport import Link  # noqa: E402
from companion.logs.channels import CHANNELS, timestamp  # noqa: E402
from companion.logs.logbook import Logbook  # noqa: E402
from companion.service.config import ServiceConfig  # noqa: E402
from companion.service.flight import STATUS_NAMES, FlightEstimator  # noqa: E402
from companion.service.outputs import Outputs  # noqa: E402
from companion.service.records import FlightRecorder  # noqa: E402
from companion.service.reorder import ReorderWindow  # noqa: E402
from companion.service.supervision import StreamSupervisor  # noqa: E402
from companion.service.systemd import sd_notify  # noqa: E402
from companion.service.vehicle_parameters import ParameterReader, is_bytewise, settings_from_parameters  # noqa: E402

WATCHDOG_PERIOD_S = 0.5
HEARTBEAT_PERIOD_S = 1.0
HEALTH_PERIOD_S = 1.0
AIDING_VELOCITY_RATE_HZ = 50.0  # LOCAL_POSITION_NED, when the estimator is aided by the autopilot's velocity


class WindService:
    def __init__(self, config: ServiceConfig, log_dir: str | None = None, outputs: tuple[str, ...] = (),
                 config_text: str = "", log_file: str | None = None, clock_ns=None, record_history: bool = False):
        """``log_file`` and ``clock_ns``: for replay, one output file written synchronously, and log times
        from the replayed log instead of the wall clock (so a replay's log lines up with the original).
        ``record_history``: the estimators keep what the smoother needs (replay --smooth)."""
        self.cfg = config
        self.output_urls = outputs
        self.parser = FrameParser()
        self.ingest = Ingest(config.airframe.motors, config.link.vehicle_sysid, config.link.vehicle_compid,
                             config.link.motor_port, config.link.motor_outputs, config.estimator.reorder_window_s,
                             config.link.motor_encoding, config.link.motor_range, config.link.imu_filter_hz,
                             config.link.dshot_min, config.link.gyro_filter_hz,
                             config.link.gps_delay_s)
        self.reorder = ReorderWindow(config.estimator.reorder_window_s, self.ingest.reject)
        self.frames_in = 0
        self.events: list[str] = []
        self._replay = clock_ns is not None
        self._clock_ns = clock_ns or time.time_ns
        self.live = None
        if config.foxglove.listen:  # the log's channels live (companion.logs.live)
            from companion.logs.live import LiveView, parse_listen

            host, port = parse_listen(config.foxglove.listen)
            self.live = LiveView(host, port, backlog=config.foxglove.backlog_messages)
        self.log = Logbook(log_dir or config.logging.dir, CHANNELS, {
            "software": {"name": "companion-wind", "version": __version__},
            "config": {"source": config.source, "toml": config_text or "(defaults)"},
        }, rotate_bytes=config.logging.rotate_mb * 1e6, rotate_s=config.logging.rotate_s,
            queue_size=config.logging.queue_size, file_path=log_file, synchronous=self._replay, live=self.live,
            writer=config.logging.writer)
        self.outputs = Outputs(config.output, config.link.vehicle_sysid, self.put, self._clock_ns)
        self.supervisor = StreamSupervisor(config.link, self.outputs.send, self.outputs.mav, self.event,
                                           AIDING_VELOCITY_RATE_HZ if config.estimator.autopilot_velocity_noise_mps > 0
                                           else 0.0, profile_for(config.link.autopilot, None), self._select,
                                           esc_thrust_known=config.airframe.motors.thrust_coeff_n_s2 > 0.0)
        self._said_motor_range = False
        self.parameter_reader = ParameterReader(self.outputs.send, self.outputs.mav, self._on_parameters) \
            if config.link.from_parameters else None
        self.recorder = FlightRecorder(self.put, config.estimator.gps_pos_noise_m, config.estimator.gps_alt_noise_m,
                                       record_history)
        imu_fresh = (lambda: True) if self._replay else self.supervisor.imu_fresh
        self.flight = FlightEstimator(config, self.recorder, self.event, imu_fresh, lambda: self.ingest.origin,
                                      record_history, self._imu_bias_corrected)
        self.verifier: SignatureVerifier | None = None
        if config.link.signing_key_file:
            key = load_key(config.link.signing_key_file)
            self.verifier = SignatureVerifier(key, clock_s=lambda: self._clock_ns() * 1e-9)
            enable_outgoing(self.outputs.mav, key, unix_s=self._clock_ns() * 1e-9)
        if config.link.thrust_source == "esc_rpm" and not self.supervisor.esc_thrust_known:
            self.event("thrust from the motor outputs: ESC telemetry is logged, but [airframe.motors] "
                       "thrust_coeff_n_s2 is not set; run companion calibrate on this flight",
                       mavlink.MAV_SEVERITY_WARNING)

    # ------------------------------------------------------------------ what the parts share
    def put(self, topic: str, t_ns: int, payload) -> None:
        self.log.put(topic, t_ns, payload, block=self._replay)

    def event(self, text: str, severity: int = mavlink.MAV_SEVERITY_NOTICE) -> None:
        """An event: printed, logged, and sent as STATUSTEXT (first 50 characters)."""
        self.events.append(text)
        print(f"companion: {text}", file=sys.stderr, flush=True)
        self.put("/events", self._clock_ns(), {"timestamp": timestamp(self._vehicle_time_s()), "severity": severity,
                                               "text": text})
        self.outputs.statustext(text, severity)

    def _vehicle_time_s(self) -> float:
        """The vehicle's time of a record that is not a measurement's: its newest IMU sample's (0 before one)."""
        newest = self.reorder.newest_imu_s
        return newest if math.isfinite(newest) else 0.0

    @property
    def estimator(self):
        return self.flight.estimator

    @property
    def finished_estimators(self):
        return self.flight.finished_estimators

    @property
    def status(self) -> int:
        return self.flight.status

    def wind_trusted(self) -> bool:
        return self.flight.wind_trusted()

    def send(self, msg) -> None:
        self.outputs.send(msg)

    def _imu_bias_corrected(self) -> bool:
        """The profile says whether the autopilot takes its bias estimate out of the IMU message in use."""
        return self.supervisor.profile.imu_bias_corrected.get(self.ingest.imu_message, True)

    def _select(self, stream: str, message: str) -> None:
        """The stream negotiation chose the message a stream is read from."""
        if stream == "imu":
            self.ingest.imu_message = message
        elif stream == "motors":
            self.ingest.motor_message = message

    def _kernel_loaded(self) -> None:
        """The compiled filter kernel's outcome, said once (an estimator started before it ran the numpy steps
        until now: the two agree to 1e-9)."""
        ok = KERNEL.function is not None and KERNEL.how != "jit"
        self.event(f"filter kernel: {KERNEL.describe()}",
                   mavlink.MAV_SEVERITY_INFO if ok else mavlink.MAV_SEVERITY_WARNING)

    def send_wind_message(self) -> bool:
        """ArduPilot's WIND beside WIND_COV: ``[output] wind_message``, on for ArduPilot vehicles by default."""
        setting = self.cfg.output.wind_message
        return setting == "on" or setting == "auto" and self.supervisor.profile.wind_message

    def wind_cov_message(self):
        origin = self.ingest.origin
        return self.outputs.wind_cov_message(self.flight.estimator, self.flight.wind_trusted(),
                                             self.reorder.newest_imu_s, origin.alt_m if origin else None,
                                             self.flight.vertical_trusted() if self.flight.estimator else None,
                                             self.flight.reported_wind_cov)

    # ------------------------------------------------------------------ incoming
    def on_bytes(self, data: bytes) -> None:
        arrival = time.perf_counter_ns()
        now_ns = self._clock_ns()
        for msg in self.parser.feed(data):
            bad = msg.get_type() == "BAD_DATA"
            raw = bytes(getattr(msg, "data", b"")) if bad else msg.get_msgbuf()
            self.frames_in += 1
            self.put("/mavlink/in", now_ns, bytes(raw))
            if self.verifier is not None and not bad:
                reason = self.verifier.check(raw, msg.get_srcSystem(), msg.get_srcComponent())
                if reason is not None:
                    self.ingest.reject(reason)  # logged above, counted, never acted on
                    continue
            if not bad and msg.get_srcSystem() == self.ingest.sysid:
                kind = msg.get_type()
                if kind == "COMMAND_ACK":
                    self.supervisor.on_ack(msg)
                elif kind == "PARAM_VALUE":
                    if self.parameter_reader is not None:
                        self.parameter_reader.on_param_value(msg, now_ns * 1e-9)
                elif kind == "SERVO_OUTPUT_RAW":
                    if msg.port == self.ingest.motor_port:  # another port's servos are not the motors' rate
                        self.supervisor.frame(kind)
                elif kind == "GPS_RAW_INT":
                    self.supervisor.frame(kind, msg.time_usec)  # a repeated fix is not the receiver's rate
                elif kind == "ESC_STATUS":
                    if msg.index == 0:  # a report of more than four ESCs comes in several messages
                        self.supervisor.frame(kind)
                else:
                    self.supervisor.frame(kind)
            for item in self.ingest.handle(msg):
                if isinstance(item, VehicleEvent):
                    self._on_vehicle_event(item)
                    continue
                if self.reorder.push(item):
                    self.supervisor.heard(item)
        if self.parameter_reader is not None:
            self.parameter_reader.poll(now_ns * 1e-9)
        for item in self.reorder.pop_due():
            self.flight.process(item, arrival, self._clock_ns())

    def _on_vehicle_event(self, ev: VehicleEvent) -> None:
        if ev.kind == "sysid":
            self.outputs.mav.srcSystem = self.ingest.sysid
            profile = profile_for(self.cfg.link.autopilot, self.ingest.autopilot)
            if profile is not self.supervisor.profile:
                self.supervisor.set_profile(profile)
            if self.outputs.links:  # live: the vehicle hears us at once, not at the next 1 Hz tick (a link that
                self.outputs.heartbeat(self.flight.update_status())  # listens learns its peer from this frame)
            self.event(f"{ev.text} ({profile.name} profile)", mavlink.MAV_SEVERITY_INFO)
            self._read_parameters(profile)
            if profile.name == "px4":  # its version says how ESC_STATUS is ordered
                self.outputs.send(self.outputs.mav.command_long_encode(
                    self.ingest.sysid, self.ingest.compid, mavlink.MAV_CMD_REQUEST_MESSAGE,
                    0, mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION, 0, 0, 0, 0, 0, 0))
            self.supervisor.request_streams(self.ingest.sysid)
        elif ev.kind == "version":
            self._firmware_version(ev.text)
        elif ev.kind == "esc_unusable":
            self.supervisor.abandon("motors", ev.text)
        elif ev.kind == "gps_lag":
            self.event(ev.text, mavlink.MAV_SEVERITY_INFO)
            self._cover_gps_age()
        elif ev.kind == "reboot":
            self.reorder.clear()
            self.flight.on_reboot()
            self.event(f"{ev.text}; estimator restarts", mavlink.MAV_SEVERITY_WARNING)
            self.supervisor.request_streams(self.ingest.sysid)  # a rebooted vehicle forgets what it was asked
        else:
            self.event(ev.text, mavlink.MAV_SEVERITY_INFO)

    def _firmware_version(self, text: str) -> None:
        """PX4's version says its ESC_STATUS order (link.ingest.PX4_ESC_MOTOR_ORDER_SINCE)."""
        if self.supervisor.profile.name != "px4":
            self.event(text, mavlink.MAV_SEVERITY_INFO)
            return
        motor_order = self.ingest.firmware_version[:2] >= PX4_ESC_MOTOR_ORDER_SINCE
        self.ingest.set_esc_status_order("motor" if motor_order else "actuator")
        self.event(f"PX4 {text.removeprefix('firmware ')}: ESC_STATUS read in "
                   + ("motor order" if motor_order else "output order (PX4 before v1.17, PR #25849)"),
                   mavlink.MAV_SEVERITY_INFO)

    # ------------------------------------------------------------------ the vehicle's parameters
    def _read_parameters(self, profile) -> None:
        """The link settings the config leaves out: the profile's GPS delay at once, then what the vehicle's
        parameters say (service.vehicle_parameters), its measurements held until they are in."""
        wanted = self.cfg.link.from_parameters
        if "gps_delay_s" in wanted:
            self.ingest.gps_delay_s = profile.gps_delay_default_s
        reader = self.parameter_reader
        if reader is None or reader.state != "idle":
            return
        if profile.name not in ("px4", "ardupilot"):
            reader.state = "failed"
            self.event(f"the {profile.name} profile's parameters are not known to the service: the [link] "
                       "settings are the config's defaults", mavlink.MAV_SEVERITY_WARNING)
            return
        self.ingest.awaiting_parameters = True
        reader.start(self.ingest.sysid, self.ingest.compid, is_bytewise(self.ingest.autopilot),
                     self._clock_ns() * 1e-9)

    def _on_parameters(self, params: dict | None, failure: str) -> None:
        self.ingest.awaiting_parameters = False
        link, taken, left_out = self.cfg.link, {}, []
        if params is not None:
            taken, left_out = settings_from_parameters(params, self.supervisor.profile.name, link.from_parameters,
                                                       self.cfg.airframe.motors.rotor_count, link)
            self._apply_link_settings(taken)
        self.put("/vehicle/parameters", self._clock_ns(), {
            "timestamp": timestamp(self._vehicle_time_s()), "parameters": params or {},
            "settings": {k: list(v) if isinstance(v, tuple) else v for k, v in taken.items()}, "failure": failure})
        if params is None:
            self.event(f"vehicle parameters not read ({failure}): motor_encoding = {self.ingest.motor_encoding}, "
                       f"gps_delay_s = {self.ingest.gps_delay_s:g} (the profile's default); companion setup writes "
                       "them into the config", mavlink.MAV_SEVERITY_WARNING)
            return
        said = ", ".join(f"{k} = {v}" for k, v in taken.items()) or "nothing the config leaves out"
        self.event(f"from the vehicle's {len(params)} parameters: {said}", mavlink.MAV_SEVERITY_INFO)
        for text in left_out:
            self.event(text, mavlink.MAV_SEVERITY_WARNING)

    def _apply_link_settings(self, taken: dict) -> None:
        ing = self.ingest
        if {"motor_port", "motor_outputs", "motor_encoding", "dshot_min"} & taken.keys():
            ing.set_motor_reading(taken.get("motor_port", ing.motor_port),
                                  taken.get("motor_outputs", ing.motor_outputs),
                                  taken.get("motor_encoding", ing.motor_encoding),
                                  taken.get("dshot_min", ing.dshot_min), self.cfg.link.motor_range)
            self.supervisor.cfg = replace(self.supervisor.cfg, motor_port=ing.motor_port)  # its AUX hint
        if {"imu_filter_hz", "gyro_filter_hz"} & taken.keys():
            ing.set_imu_filters(taken.get("imu_filter_hz", ing.imu_filter_hz),
                                taken.get("gyro_filter_hz", ing.gyro_filter_hz))
        if "gps_delay_s" in taken:
            ing.gps_delay_s = taken["gps_delay_s"]
            if ing.gps_stamp_convention == "fix":  # measured: the stamp is the fix's time (link.ingest)
                ing.gps_delay_s = 0.0
            self._cover_gps_age()

    def _cover_gps_age(self) -> None:
        """A fix is this old when it arrives: the measured lag of its stamp (link.ingest.StampLag, 0 until
        measured) plus the delay taken out of its stamp. The fusion horizon covers that with 20 ms to spare,
        or every fix would be stale; a raise is said (it applies from the estimator's next start)."""
        ing = self.ingest
        lag = ing.gps_arrival_lag.lag_s
        age = (max(lag, 0.0) if math.isfinite(lag) else 0.0) + ing.gps_delay_s
        est = self.flight.cfg.estimator
        needed = round(age + 0.02, 3)
        if age + 0.01 > est.fusion_horizon_s:
            self.flight.cfg = replace(self.flight.cfg, estimator=replace(est, fusion_horizon_s=needed))
            self.event(f"fusion horizon {est.fusion_horizon_s:g} s raised to {needed:.3f} s: a fix is {age:.3f} s "
                       "old when it arrives", mavlink.MAV_SEVERITY_INFO)

    # ------------------------------------------------------------------ live: links and timers
    async def run(self, stop: asyncio.Event) -> None:
        main = Link(self.cfg.link.connect, self.on_bytes, self.event)
        links = [main] + [Link(url, lambda data: None, self.event) for url in self.output_urls]
        self.outputs.links = links
        for link in links:
            await link.start()
        self.event(f"companion {__version__} started on {self.cfg.link.connect}", mavlink.MAV_SEVERITY_INFO)
        if self.live is not None:
            self.event(f"Foxglove WebSocket on ws://{self.live.host}:{self.live.port} (no client publishing, "
                       "parameters or services)", mavlink.MAV_SEVERITY_INFO)
        sd_notify("READY=1")
        if self.cfg.estimator.kernel == "compiled":  # the JIT in a thread: neither the link nor start-up waits
            loop = asyncio.get_running_loop()
            KERNEL.load_in_background(lambda: loop.call_soon_threadsafe(self._kernel_loaded))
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
            for link in links:
                await link.close()
            self.log.close()
            self.close_live()

    def close_live(self) -> None:
        if self.live is not None:
            self.live.close()

    @property
    def links(self) -> list:
        return self.outputs.links

    async def _wind_cov_loop(self) -> None:
        period = 1.0 / self.cfg.output.wind_cov_rate_hz
        next_t = time.monotonic()
        while True:
            next_t += period
            now = time.monotonic()
            if next_t < now:  # a stall: the ticks it missed are gone, not sent in a burst to catch up
                next_t = now + period
            await asyncio.sleep(next_t - now)
            if self.ingest.sysid == 0:
                continue
            wind_cov = self.wind_cov_message()
            self.outputs.send(wind_cov)
            if self.send_wind_message():
                wind = self.outputs.wind_message(wind_cov)
                if wind is not None:
                    self.outputs.send(wind)

    async def _heartbeat_loop(self) -> None:
        while True:
            self.outputs.heartbeat(self.flight.update_status())
            sd_notify("WATCHDOG=1")
            await asyncio.sleep(HEARTBEAT_PERIOD_S)

    async def _watchdog_loop(self) -> None:
        while True:
            await asyncio.sleep(WATCHDOG_PERIOD_S)
            self.supervisor.check(self.ingest.sysid)

    async def _health_loop(self) -> None:
        while True:
            await asyncio.sleep(HEALTH_PERIOD_S)
            self._health()

    def _health(self) -> None:
        """The kernel's drops on each link (said when they grow), and a /health record of everything."""
        est = self.flight.estimator
        t = est.t_s if est else max(self.reorder.newest_imu_s, 0.0)
        for link in self.links:
            dropped = link.refresh_kernel_drops()
            if dropped:
                self.event(f"link {link.url}: the kernel dropped {dropped} datagrams (the service fell behind; "
                           f"{link.stats.kernel_drops} in all)", mavlink.MAV_SEVERITY_WARNING)
        rejected_motors = self.ingest.rejections.get("motor_out_of_range", 0)
        if rejected_motors >= 50 and not self._said_motor_range:
            self._said_motor_range = True
            self.event(f"{rejected_motors} motor reports out of the {self.ingest.motor_encoding} range: check "
                       "[link] motor_encoding (PX4 DShot: dshot) and motor_outputs", mavlink.MAV_SEVERITY_ERROR)
        self.put("/health", self._clock_ns(), {
            "timestamp": timestamp(t), "status": STATUS_NAMES.get(self.flight.status, "?"),
            "phase": self.flight.phase.phase, "profile": self.supervisor.profile.name,
            "streams": self.supervisor.health(), "gps_time_base": self.ingest.gps_time_base,
            # each stream's stamp against the newest IMU sample at its arrival (link.ingest.StampLag), and what
            # the GPS's says of its convention
            "stamp_lag_s": {"gps": self.ingest.gps_arrival_lag.lag_s, "motors": self.ingest.motor_arrival_lag.lag_s},
            "gps_stamp": {"convention": self.ingest.gps_stamp_convention or "not measured yet",
                          "delay_s": self.ingest.gps_delay_s},
            "repeated": dict(self.ingest.repeated),
            "rejections": dict(self.ingest.rejections), "estimator": dict(est.counters) if est else {},
            "validity": self.flight.judge.health() if est and self.flight.judge else {},
            "link": {link.url: asdict(link.stats) for link in self.links}, "log_dropped": self.log.dropped,
            **({"foxglove": self.live.health()} if self.live is not None else {})})
