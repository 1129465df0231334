"""The link's settings read from the autopilot's own parameters at start (issue 25, point 17): with no
config, a PX4 vehicle on DShot read as PWM flipped between take-off and touchdown for a whole flight.

When the config leaves some of ``PARAMETER_SETTINGS`` out (``[link] read_parameters = "auto"``, the
default of a config file and of no file), the service asks the vehicle for its parameter list once it
knows the vehicle (PARAM_REQUEST_LIST, then the missing indices, as ground stations do: a read of a name
PX4 does not hold is answered with a STATUSTEXT, so names are never guessed). While the list comes, the
vehicle's measurements wait (counted as ``awaiting_parameters``); the settings are then derived as
``companion setup`` derives them (service.setup) and those the config gives are kept. A vehicle that
stops answering is given up on (``ANSWER_TIMEOUT_S`` without a new value after ``ASKS`` asks, or
``READ_TIMEOUT_S`` in all): the profile's defaults are said and used.

Every decision is taken on frames, at the service's clock of their arrival, so that a replay of the log
(which holds the PARAM_VALUE frames) decides the same at the same frame. The outcome is logged on
``/vehicle/parameters``; a replay of a log without it does not read (its service did not).
"""

from __future__ import annotations

import os
from collections.abc import Callable

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import common as mavlink  # noqa: E402

from companion.link.parameters import ParameterSet  # noqa: E402

ASK_PERIOD_S = 1.0  # the list (or its missing indices) asked again after this long without a new value
ASKS = 3  # asks without an answer before the vehicle is given up on
ANSWER_TIMEOUT_S = ASK_PERIOD_S * ASKS
READ_TIMEOUT_S = 120.0  # a whole list on a 57600 baud link takes PX4 tens of seconds; never more than this
MISSING_PER_ASK = 20  # indices asked again at once (a ground station's batch)


class ParameterReader:
    """The read's control: when to ask, when it is complete, when to give up. ``send`` puts a MAVLink message
    on the vehicle's link; ``done`` takes the ParameterOutcome's parameters (or None, given up) once."""

    def __init__(self, send: Callable, mav, done: Callable[[dict | None, str], None]):
        self._send = send
        self._mav = mav
        self._done = done
        self.state = "idle"  # idle, reading, complete, failed
        self._params: ParameterSet | None = None
        self._sysid = self._compid = 0
        self._started_s = self._last_news_s = self._last_ask_s = 0.0
        self._asks_unanswered = 0

    @property
    def reading(self) -> bool:
        return self.state == "reading"

    def start(self, sysid: int, compid: int, bytewise: bool, now_s: float) -> None:
        """Ask ``sysid``/``compid`` for its list (``bytewise``: PX4's encoding of integer parameters)."""
        self.state = "reading"
        self._sysid, self._compid = sysid, compid
        self._params = ParameterSet(bytewise)
        self._started_s = self._last_news_s = now_s
        self._asks_unanswered = 0
        self._ask(now_s)

    def on_param_value(self, msg, now_s: float) -> None:
        if not self.reading or msg.get_srcSystem() != self._sysid or msg.get_srcComponent() != self._compid:
            return
        self._params.add(msg)
        self._last_news_s = now_s
        self._asks_unanswered = 0
        if self._params.complete:
            self.state = "complete"
            self._done(dict(self._params.values), "")

    def poll(self, now_s: float) -> None:
        """Asks again for what is missing, or gives up (called at every frame)."""
        if not self.reading:
            return
        if now_s - self._started_s > READ_TIMEOUT_S:
            self._fail(f"{len(self._params.values)} of {self._params.count} parameters in {READ_TIMEOUT_S:g} s")
        elif now_s - max(self._last_news_s, self._last_ask_s) >= ASK_PERIOD_S:
            if self._asks_unanswered >= ASKS:
                got = len(self._params.values)
                self._fail(f"no parameter answered in {ANSWER_TIMEOUT_S:g} s" if not got else
                           f"{got} of {self._params.count} parameters, then no answer for {ANSWER_TIMEOUT_S:g} s")
            else:
                self._ask(now_s)

    def _fail(self, why: str) -> None:
        self.state = "failed"
        self._done(None, why)

    def _ask(self, now_s: float) -> None:
        self._last_ask_s = now_s
        self._asks_unanswered += 1
        missing = self._params.missing()
        if self._params.count is None or not missing:
            self._send(self._mav.param_request_list_encode(self._sysid, self._compid))
            return
        for index in missing[:MISSING_PER_ASK]:
            self._send(self._mav.param_request_read_encode(self._sysid, self._compid, b"", index))


def settings_from_parameters(params: dict, autopilot: str, wanted: frozenset[str], rotor_count: int, link) \
        -> tuple[dict, list[str]]:
    """The ``wanted`` [link] settings the parameters give, as companion setup derives them, and what was left
    out: motor outputs that are not one per rotor of the configured airframe."""
    from companion.service.setup import setup_from_parameters

    settings, left_out = {}, []
    for key, value in setup_from_parameters(params, autopilot, link).link.items():
        if key not in wanted:
            continue
        if key == "motor_outputs" and len(value) != rotor_count:
            left_out.append(f"the parameters give {len(value)} motors, the airframe has {rotor_count}: "
                            "motor_outputs not taken (configure [airframe.motors]: companion setup)")
            continue
        settings[key] = tuple(value) if isinstance(value, list) else value
    return settings, left_out


def is_bytewise(autopilot: int | None) -> bool:
    """PX4 puts an integer parameter's bytes in PARAM_VALUE's float field (link.parameters)."""
    return autopilot == mavlink.MAV_AUTOPILOT_PX4
