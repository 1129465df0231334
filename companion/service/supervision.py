"""Stream supervision: the service asks the vehicle for its streams, knows what each request got, measures
what arrives, and asks again only for a stream that went quiet.

- **Negotiation.** Each stream is asked for with MAV_CMD_SET_MESSAGE_INTERVAL, one command at a time
  (COMMAND_ACK names the command, not the message, so two in flight could not be told apart; MAVSDK
  keeps one per command id for the same reason). An unanswered request is sent again with a growing
  back-off (confirmation counting up, as the command protocol asks); ACCEPTED ends it; DENIED or
  UNSUPPORTED moves to the profile's next message for that stream (ArduPilot 4.5: RAW_IMU when
  HIGHRES_IMU is refused); with none left at this rate, the stream is asked for again from the first
  at RATE_STEP of the rate, down to the floor the wind needs (ArduPilot DENIES an interval shorter than
  its main loop allows, ``cap_message_interval``: "too fast, increase SCHED_LOOP_RATE"; a 200 Hz IMU on
  a 200 Hz loop gets 140), and with none left at the floor it is said to be missing and why. FAILED is
  retried with back-off, and after FAILED_LIMIT of them taken as a refusal (PX4 answers FAILED for an
  id it has no stream for, for ever).
- **Rates.** Every frame of a stream's message counts, on the wall clock, whatever its content (a GPS
  without a fix still arrives: it is not a quiet stream). The achieved rate is in ``health()`` (logged on
  ``/health``); below the floor the wind needs (IMU 100 Hz, motors 20 Hz, GPS 4 Hz) a warning names the
  stream, its rate and the vehicle parameter that limits it.
- **Quiet streams.** A stream heard before and quiet for ``stream_timeout_s`` is "lost", and only it is
  asked for again, with back-off; one never heard is "missing", not lost. A stream under its floor
  ("low") is asked for again too, with the same back-off: a ground station's REQUEST_DATA_STREAM on
  ArduPilot overwrites the intervals the service set.

Freshness is kept on the wall clock (``time.monotonic``): with the IMU gone the vehicle clock the
estimator runs on stops, so only the wall clock shows it.
"""

from __future__ import annotations

import math
import os
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import common as mavlink  # noqa: E402

from companion.link.profiles import (  # noqa: E402
    GENERIC,
    PX4_AUX_STREAM_HINT,
    RATE_FLOOR_HZ,
    AutopilotProfile,
    message_id,
    motor_candidates,
)
from companion.model.measurements import (  # noqa: E402
    AttitudeMeasurement,
    FlightStateReport,
    GpsMeasurement,
    ImuMeasurement,
    MotorMeasurement,
    VelocityMeasurement,
)
from companion.service.config import LinkConfig  # noqa: E402

REQUIRED = ("imu", "gps", "motors", "attitude")
_STREAM_OF = {ImuMeasurement: "imu", GpsMeasurement: "gps", MotorMeasurement: "motors",
              AttitudeMeasurement: "attitude", FlightStateReport: "state", VelocityMeasurement: "velocity"}
# The estimate is not vouched for when the IMU is this old on the wall clock (live only).
IMU_STALE_WALL_S = 0.25
ACK_TIMEOUT_S = 1.0  # a request unanswered this long is sent again
# after a timeout nothing is sent for this long, so that a late answer cannot be taken for the next request's
ACK_GRACE_S = 1.0
MAX_BACKOFF_S = 8.0
RATE_STEP = 0.7  # a stream refused at every message at a rate is asked for at this share of it
FAILED_LIMIT = 3  # FAILED answers in a row taken as a refusal
RATE_WINDOW_S = 2.0  # the achieved rate is measured over this much wall time
RATE_SETTLE_S = 3.0  # a stream is judged on its rate only this long after it was first heard
# A stream whose message never came is read from another of its candidates once that one has come this
# often (an answer lost, a replayed log whose vehicle streamed the other: ArduPilot's RAW_IMU by default)
ALTERNATE_FRAMES = 50
_RESULT_NAMES = {mavlink.MAV_RESULT_ACCEPTED: "accepted",
                 mavlink.MAV_RESULT_TEMPORARILY_REJECTED: "temporarily rejected", mavlink.MAV_RESULT_DENIED: "denied",
                 mavlink.MAV_RESULT_UNSUPPORTED: "unsupported",
                 mavlink.MAV_RESULT_FAILED: "failed", mavlink.MAV_RESULT_IN_PROGRESS: "in progress"}


@dataclass
class StreamState:
    """What the service knows of one stream."""

    candidates: tuple[str, ...]
    rate_hz: float  # asked for
    wanted_hz: float = 0.0  # what the configuration asks (rate_hz is lowered where it is refused)
    failures: int = 0  # FAILED answers in a row
    choice: int = 0  # index into candidates: the message in use
    request: str = "not sent"  # the last answer: accepted, denied, unsupported, no answer, ...
    attempts: int = 0
    next_request_wall: float = 0.0  # a request is not sent before this (back-off after no or a bad answer)
    rerequest_wall: float = 0.0  # a quiet stream is not asked for again before this
    quiet_requests: int = 0  # how often it was asked for again while quiet
    first_heard_wall: float | None = None
    last_heard_wall: float = -math.inf
    frames: int = 0
    counts: deque = field(default_factory=lambda: deque(maxlen=64))  # (wall, frames) snapshots
    achieved_hz: float = 0.0
    state: str = "missing"  # ok, low, lost, missing
    said: str = ""  # what was last said of it, so each change is said once
    last_key: object = None  # of the last frame counted (frame(key=...))

    @property
    def message(self) -> str:
        return self.candidates[self.choice]


class StreamSupervisor:
    def __init__(self, link: LinkConfig, send: Callable, encoder, event: Callable[[str, int], None],
                 velocity_rate_hz: float = 0.0, profile: AutopilotProfile = GENERIC,
                 on_select: Callable[[str, str], None] = lambda stream, message: None,
                 clock: Callable[[], float] = time.monotonic, esc_thrust_known: bool = True):
        """``send(msg)`` puts a message on the link; ``encoder`` is the MAVLink encoder it packs with;
        ``velocity_rate_hz``: LOCAL_POSITION_NED is requested at this rate too (0: not at all);
        ``on_select(stream, message)``: told which message now carries a stream (a fallback taken).
        ``esc_thrust_known``: with ``thrust_source = "esc_rpm"``, whether the airframe has the rotors' thrust
        coefficient; without it the ESC telemetry is asked for as a stream of its own, only to be logged."""
        self.esc_thrust_known = esc_thrust_known
        self.cfg = link
        self.velocity_rate_hz = velocity_rate_hz
        self._send = send
        self._encoder = encoder
        self._event = event
        self._on_select = on_select
        self._clock = clock
        self.last_data_wall: dict[str, float] = {}  # measurements, per stream (the IMU's freshness)
        self.sysid = 0
        self._requested_wall: float | None = None  # when the streams were first asked for
        self.set_profile(profile)

    # ------------------------------------------------------------------ configuration
    def set_profile(self, profile: AutopilotProfile) -> None:
        """The streams and their candidate messages, from the autopilot's profile."""
        self.profile = profile
        lc = self.cfg
        rates = {"imu": lc.imu_rate_hz, "gps": lc.gps_rate_hz, "motors": lc.motor_rate_hz,
                 "attitude": lc.attitude_rate_hz}
        esc_thrust = lc.thrust_source == "esc_rpm" and self.esc_thrust_known
        candidates = dict(profile.candidates, motors=motor_candidates(profile, "esc_rpm" if esc_thrust else "outputs"))
        self.streams: dict[str, StreamState] = {k: StreamState(candidates[k], rates[k], rates[k]) for k in REQUIRED}
        # optional: the land detector (service.phase) and the vehicle's UTC (link.ingest), at 1 Hz; the
        # autopilot's velocity where the estimator is aided by it
        self.streams["state"] = StreamState(("EXTENDED_SYS_STATE",), 1.0)
        self.streams["time"] = StreamState(("SYSTEM_TIME",), 1.0)
        if lc.thrust_source == "esc_rpm" and not esc_thrust:
            self.streams["esc"] = StreamState((profile.esc_message,), lc.motor_rate_hz)  # for companion calibrate
        if self.velocity_rate_hz > 0.0:
            self.streams["velocity"] = StreamState(("LOCAL_POSITION_NED",), self.velocity_rate_hz)
        self._by_message = {s.message: name for name, s in self.streams.items()}
        self._alternate_frames: dict[str, int] = {}  # frames of a stream's other candidates, by message
        self._queue: deque[str] = deque()  # streams waiting for their request to be sent
        self._in_flight: tuple[str, str, float] | None = None  # (stream, message asked for, wall time sent)
        self._hold_until = -math.inf  # no request before this (ACK_GRACE_S after a timeout)
        for name, s in self.streams.items():
            self._on_select(name, s.message)

    def selected(self, stream: str) -> str:
        return self.streams[stream].message

    # ------------------------------------------------------------------ what arrives
    def heard(self, item) -> None:
        """A measurement of one of the streams came in (wall clock)."""
        self.last_data_wall[_STREAM_OF[type(item)]] = self._clock()

    def frame(self, kind: str, key=None) -> None:
        """A frame from the vehicle (any content, before its checks): counted for its stream's rate. With a
        ``key`` (a GPS fix's time), a frame with the same key as the last is a repeat, not counted."""
        name = self._by_message.get(kind)
        if name is None:
            self._alternate(kind)
            return
        s = self.streams[name]
        if key is not None:
            if key == s.last_key:
                return
            s.last_key = key
        now = self._clock()
        if now - s.last_heard_wall > self.cfg.stream_timeout_s and s.first_heard_wall is not None:
            s.first_heard_wall = now  # back after a quiet spell: its rate is measured afresh
            s.counts.clear()
        s.frames += 1
        s.last_heard_wall = now
        if s.first_heard_wall is None:
            s.first_heard_wall = now

    def _alternate(self, kind: str) -> None:
        """Another candidate of a stream whose own message never came: taken once it is clearly streaming."""
        for name, s in self.streams.items():
            if kind in s.candidates and s.frames == 0:
                n = self._alternate_frames.get(kind, 0) + 1
                self._alternate_frames[kind] = n
                if n >= ALTERNATE_FRAMES:
                    never = s.message
                    self._use(name, s.candidates.index(kind))
                    s.request, s.attempts = "not sent", 0
                    self._event(f"{never} never came, {kind} does: {name} from {kind}", mavlink.MAV_SEVERITY_WARNING)
                    if name not in self._queue:
                        self._queue.append(name)  # at the rate the service wants
                    self._send_next()
                return

    def imu_fresh(self) -> bool:
        return self._clock() - self.last_data_wall.get("imu", -math.inf) <= IMU_STALE_WALL_S

    def on_ack(self, msg) -> None:
        """A COMMAND_ACK from the vehicle: the answer to the request in flight."""
        if msg.command != mavlink.MAV_CMD_SET_MESSAGE_INTERVAL or self._in_flight is None:
            return
        if msg.target_system not in (0, self._encoder.srcSystem) or \
                msg.target_component not in (0, self._encoder.srcComponent):
            return  # the answer to someone else's request (a ground station on the same link)
        name, asked, _ = self._in_flight
        s = self.streams[name]
        result = int(msg.result)
        now = self._clock()
        if result == mavlink.MAV_RESULT_IN_PROGRESS:
            self._in_flight = (name, asked, now)  # the final answer is still to come
            return
        self._in_flight = None
        if s.message != asked:  # the stream moved to another message meanwhile: this answer is for the old one
            self._send_next()
            return
        s.request = _RESULT_NAMES.get(result, f"result {result}")
        s.failures = s.failures + 1 if result == mavlink.MAV_RESULT_FAILED else 0
        refusal = result in (mavlink.MAV_RESULT_DENIED, mavlink.MAV_RESULT_UNSUPPORTED) or s.failures >= FAILED_LIMIT
        if result == mavlink.MAV_RESULT_ACCEPTED:
            s.attempts = 0
        elif refusal and name in REQUIRED:
            refused = s.message
            s.attempts = s.failures = 0
            floor = RATE_FLOOR_HZ.get(name, 0.0)
            if s.choice + 1 < len(s.candidates):
                self._use(name, s.choice + 1)
                self._event(f"{refused} {s.request}: {name} from {s.message} instead", mavlink.MAV_SEVERITY_WARNING)
                self._queue.appendleft(name)
            elif s.rate_hz > floor + 1e-9:
                s.rate_hz = max(floor, RATE_STEP * s.rate_hz)  # every message refused at this rate: a slower one
                self._use(name, 0)
                limit = self.profile.rate_parameter.get(name, "its rate on the vehicle")
                self._event(f"{refused} {s.request}: {name} asked at {s.rate_hz:.0f} Hz (raise {limit} for more)",
                            mavlink.MAV_SEVERITY_WARNING)
                self._queue.appendleft(name)
            else:
                self._use(name, 0)  # none left: start again from the best, later
                s.rate_hz = s.wanted_hz
                s.next_request_wall = s.rerequest_wall = now + 30.0
                self._event(f"stream {name} missing: {refused} {s.request} and no other message carries it "
                            f"down to {floor:.0f} Hz", mavlink.MAV_SEVERITY_ERROR)
        elif refusal:
            s.next_request_wall = math.inf  # an optional stream the vehicle does not have: not asked again
        else:  # temporarily rejected, failed: again, after a while
            self._back_off(s, now)
            self._queue.append(name)
        self._send_next()

    def abandon(self, name: str, why: str) -> None:
        """The vehicle streams ``name``'s message, but it cannot be read (``why``): the next candidate from now on
        (ESC telemetry: the outputs), said; with none left, said only."""
        s = self.streams[name]
        if s.choice + 1 >= len(s.candidates):
            self._event(f"{why}; no other message carries {name}", mavlink.MAV_SEVERITY_ERROR)
            return
        self._use(name, s.choice + 1)
        s.attempts = s.failures = 0
        self._event(f"{why}: {name} from {s.message} instead", mavlink.MAV_SEVERITY_WARNING)
        self._queue.appendleft(name)
        self._send_next()

    def _use(self, name: str, choice: int) -> None:
        """Read stream ``name`` from its candidate ``choice`` from now on, and tell the link."""
        s = self.streams[name]
        s.choice = choice
        self._by_message = {st.message: k for k, st in self.streams.items()}
        self._on_select(name, s.message)

    @staticmethod
    def _back_off(s: StreamState, now: float) -> None:
        """One more unanswered or refused attempt: the next waits twice as long, up to MAX_BACKOFF_S."""
        s.attempts += 1
        s.next_request_wall = now + min(0.5 * 2 ** s.attempts, MAX_BACKOFF_S)

    # ------------------------------------------------------------------ requests
    def request_streams(self, sysid: int) -> None:
        """Ask for every stream (the vehicle was found, or rebooted)."""
        self.sysid = sysid
        if sysid == 0:
            return
        if self._requested_wall is None:
            self._requested_wall = self._clock()
        self._queue = deque(n for n in self.streams if self.streams[n].next_request_wall != math.inf)
        self._in_flight = None
        for s in self.streams.values():
            s.next_request_wall = min(s.next_request_wall, 0.0)
        self._send_next()

    def _send_next(self) -> None:
        now = self._clock()
        if self._in_flight is not None or not self._queue or self.sysid == 0 or now < self._hold_until:
            return
        for _ in range(len(self._queue)):
            name = self._queue.popleft()
            s = self.streams[name]
            if s.next_request_wall <= now:
                break
            self._queue.append(name)  # still backing off
        else:
            return
        self._send(self._encoder.command_long_encode(
            self.sysid, self.cfg.vehicle_compid, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, min(s.attempts, 255),
            message_id(s.message), 1e6 / s.rate_hz, 0, 0, 0, 0, 0))
        self._in_flight = (name, s.message, now)

    def check(self, sysid: int) -> None:
        """Every half second: time out an unanswered request, measure the rates, say what changed, and
        ask again for a quiet stream."""
        self.sysid = sysid
        if sysid == 0:
            return
        now = self._clock()
        if self._in_flight is not None and now - self._in_flight[2] > ACK_TIMEOUT_S:
            name = self._in_flight[0]
            s = self.streams[name]
            self._in_flight = None
            self._hold_until = now + ACK_GRACE_S
            s.request = "no answer"
            self._back_off(s, now)
            if s.attempts < 4 or s.frames == 0:
                self._queue.append(name)
        for name, s in self.streams.items():
            self._measure(s, now)
            self._judge(name, s, now)
        self._send_next()

    def _measure(self, s: StreamState, now: float) -> None:
        s.counts.append((now, s.frames))
        while len(s.counts) > 1 and now - s.counts[0][0] > RATE_WINDOW_S:
            s.counts.popleft()
        t0, n0 = s.counts[0]
        s.achieved_hz = (s.frames - n0) / (now - t0) if now > t0 else 0.0

    def _judge(self, name: str, s: StreamState, now: float) -> None:
        timeout = self.cfg.stream_timeout_s
        if s.first_heard_wall is None:
            state = "missing"
        elif now - s.last_heard_wall > timeout:
            state = "lost"
        elif name in RATE_FLOOR_HZ and now - s.first_heard_wall >= RATE_SETTLE_S \
                and s.achieved_hz < RATE_FLOOR_HZ[name]:
            state = "low"
        else:
            state = "ok"
        s.state = state
        if name not in REQUIRED:
            return  # optional: measured and reported, never warned of
        if state in ("lost", "missing", "low") and now >= s.rerequest_wall and name not in self._queue and \
                (self._in_flight is None or self._in_flight[0] != name):
            # only this stream is asked for again, less and less often; a low one too (a ground station's
            # REQUEST_DATA_STREAM on ArduPilot overwrites our intervals)
            s.quiet_requests += 1
            s.rerequest_wall = now + min(timeout * 2 ** (s.quiet_requests - 1), MAX_BACKOFF_S * 4)
            self._queue.append(name)
        elif state == "ok":
            s.quiet_requests, s.rerequest_wall = 0, 0.0
        if state == s.said:
            return
        if state == "lost":
            self._event(f"stream {name} lost", mavlink.MAV_SEVERITY_WARNING)
        elif state == "missing" and self._requested_wall is not None and now - self._requested_wall > timeout:
            hint = ""
            if name == "motors" and s.message == "SERVO_OUTPUT_RAW" and self.cfg.motor_port == 1 and \
                    self.profile.name == "px4":  # ACCEPTED, but PX4 starts only its first bank's stream
                hint = f"; {PX4_AUX_STREAM_HINT}"
            self._event(f"stream {name} missing: no {s.message} heard (request {s.request}){hint}",
                        mavlink.MAV_SEVERITY_WARNING)
        elif state == "low":
            self._event(f"stream {name} at {s.achieved_hz:.0f} Hz, under {RATE_FLOOR_HZ[name]:.0f}: raise "
                        f"{self.profile.rate_parameter[name]}", mavlink.MAV_SEVERITY_WARNING)
        elif state == "ok" and s.said in ("lost", "low", "missing"):
            self._event(f"stream {name} back" if s.said == "lost" else f"stream {name} at {s.achieved_hz:.0f} Hz",
                        mavlink.MAV_SEVERITY_INFO)
        else:
            return
        s.said = state

    # ------------------------------------------------------------------ report
    def health(self) -> dict:
        """Per stream: the message, the request's answer, the achieved rate and the state (for /health)."""
        return {name: {"message": s.message, "request": s.request, "rate_hz": round(s.achieved_hz, 1),
                       "state": s.state} for name, s in self.streams.items()}
