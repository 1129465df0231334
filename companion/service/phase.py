"""The flight phase: disarmed, on the ground, in the air. Only in the air is there a wind to estimate.

On the ground the airframe's weight is carried by the ground, not the rotors: the dynamics model reads
the missing thrust as an updraft (a valid 45 m/s one on the real PX4 logs). So the wind estimator runs
from take-off to landing only, and its wind starts from its prior at take-off.

The evidence (vehicle-interface.md: HEARTBEAT armed flag, EXTENDED_SYS_STATE landed_state):
- disarmed, or the land detector saying ON_GROUND: on the ground (a landing ends the flight);
- armed and the land detector not ON_GROUND: in the air only once the vehicle has climbed
  TAKEOFF_CLIMB_M above where it armed (GPS altitude). The land detector alone is not enough: six real
  PX4 logs (../shared/data/real-flights/README.md) say "not landed" for minutes on the ground, with
  motors that barely turn; their GPS height moves at most 0.4 m above the arming point, the lowest
  real flight climbs 1.9 m. Both heights are the mean of the fixes of the last ALTITUDE_WINDOW_S: a
  single fix is not a climb where the receiver gives several in that time (a receiver's altitude is
  good to 0.5 m; on the SITL's 10 Hz fixes, single fixes 1.2 m off made take-offs on the ground, and
  the estimator then started from the ground's thrust), and a 2 Hz receiver (the real PX4 logs') is
  not made later (a median of five of its fixes started the estimator a second late, mid-climb, and
  its accelerometer NIS doubled);
- a service that joins a vehicle already flying (started or restarted in flight: its first HEARTBEAT
  is armed, so it never saw the ground or an arming) takes the air from the land detector saying
  IN_AIR (or saying nothing) together with the rotors carrying TAKEOFF_THRUST_FRACTION of the weight:
  there is no ground height to climb from. The rotors' load keeps the six real PX4 ground logs (armed,
  "not landed", motors barely turning) on the ground;
- a vehicle that never sends a landed state (a SITL, an autopilot that does not stream it) and is armed
  is in the air as soon as its rotors carry TAKEOFF_THRUST_FRACTION of its weight, or it has climbed;
- in the air, a touchdown is the rotors carrying less than UNLOADED_FRACTION of the weight for
  UNLOADED_S within TOUCHDOWN_HEIGHT_M of where the vehicle took off (the thrust as the estimator's
  thrust scale corrects it): the ground is carrying the rest. A land detector takes a second or more to
  say so (PX4's needs its criteria to hold for a while; the SITL's 0.5 s), and in that time the filter
  read the ground's reaction as an updraft: on the SITL's landings its wind went 3-4 m/s off
  horizontally and 30 m/s vertically while still valid.
"""

from __future__ import annotations

import math
from collections import deque

TAKEOFF_CLIMB_M = 1.0
TAKEOFF_THRUST_FRACTION = 0.9
ALTITUDE_WINDOW_S = 0.5
UNLOADED_FRACTION = 0.6
UNLOADED_S = 0.1
TOUCHDOWN_HEIGHT_M = 2.0
MAV_LANDED_STATE_ON_GROUND = 1  # MAVLink MAV_LANDED_STATE
MAV_LANDED_STATE_IN_AIR = 2


class FlightPhase:
    DISARMED, ON_GROUND, IN_AIR = "disarmed", "on ground", "in air"

    def __init__(self, weight_n: float):
        self.weight_n = weight_n
        self.armed: bool | None = None  # None: no HEARTBEAT yet
        self.landed_state: int | None = None  # None: the vehicle never said
        self.phase = self.ON_GROUND
        self._ground_alt_m = math.nan  # GPS altitude (up) where the vehicle armed
        self._alt_m = math.nan  # the mean altitude of the fixes of the last ALTITUDE_WINDOW_S
        self._alts: deque[tuple[float, float]] = deque()  # (t_s, altitude up)
        self._thrust_n = 0.0
        self._unloaded_since: float | None = None
        self._touched_down = False
        self.touchdown = False  # the last change to ON_GROUND was the rotors' load, not the land detector
        self.load_fraction = math.nan  # of the weight, the rotors' last (scaled) thrust
        # the first HEARTBEAT was armed: the service joined a vehicle that may be flying, with no
        # arming point; cleared by a disarm or the land detector's ON_GROUND
        self.joined_armed = False

    @property
    def in_air(self) -> bool:
        return self.phase == self.IN_AIR

    def report(self, armed: bool | None, landed_state: int | None) -> str | None:
        if armed is not None:
            if self.armed is None and armed:
                self.joined_armed = True
            if armed is False:
                self.joined_armed = False
            if armed and not self.armed:
                self._ground_alt_m = self._alt_m  # the arming point; NaN until a fix
            self.armed = armed
        if landed_state is not None:
            self.landed_state = landed_state
            if landed_state == MAV_LANDED_STATE_ON_GROUND:
                self.joined_armed = False
        return self._decide()

    def gps(self, down_m: float, t_s: float) -> str | None:
        alts = self._alts
        if alts and t_s < alts[-1][0]:
            alts.clear()  # the clock went back (a reboot): the old fixes are of another time
        alts.append((t_s, -down_m))
        while alts[0][0] <= t_s - ALTITUDE_WINDOW_S:
            alts.popleft()
        self._alt_m = sum(a for _, a in alts) / len(alts)
        if self.phase != self.IN_AIR and (not math.isfinite(self._ground_alt_m) or not self.armed):
            self._ground_alt_m = self._alt_m  # no arming point yet: the ground is where a fix found it
        return self._decide()

    def thrust(self, thrust_n: float, t_s: float | None = None, scale: float = 1.0) -> str | None:
        """A motor report's thrust (N, from the motor model), and the estimator's thrust scale for it."""
        self._thrust_n = thrust_n
        self.load_fraction = thrust_n * scale / self.weight_n
        if (t_s is not None and self.phase == self.IN_AIR and self.load_fraction < UNLOADED_FRACTION
                and self.climb_m() < TOUCHDOWN_HEIGHT_M):
            if self._unloaded_since is None:
                self._unloaded_since = t_s
            elif t_s - self._unloaded_since >= UNLOADED_S:
                self._touched_down = True
        else:
            self._unloaded_since = None
        return self._decide()

    def climb_m(self) -> float:
        return self._alt_m - self._ground_alt_m if math.isfinite(self._alt_m - self._ground_alt_m) else 0.0

    def _decide(self) -> str | None:
        """The new phase if it changed, else None."""
        if self.armed is False:
            new = self.DISARMED
        elif self.landed_state == MAV_LANDED_STATE_ON_GROUND or self._touched_down:
            new = self.ON_GROUND
        elif self.phase == self.IN_AIR:
            new = self.IN_AIR  # until a disarm or the land detector says otherwise
        elif self.climb_m() >= TAKEOFF_CLIMB_M:
            new = self.IN_AIR
        elif self.landed_state is None and self._thrust_n >= TAKEOFF_THRUST_FRACTION * self.weight_n:
            new = self.IN_AIR
        elif (self.joined_armed and self.landed_state == MAV_LANDED_STATE_IN_AIR
              and self._thrust_n >= TAKEOFF_THRUST_FRACTION * self.weight_n):
            new = self.IN_AIR  # joined in flight: no ground to climb from
        else:
            new = self.ON_GROUND
        if new == self.phase:
            return None
        self.phase = new
        self.touchdown = new == self.ON_GROUND and self._touched_down and \
            self.landed_state != MAV_LANDED_STATE_ON_GROUND
        self._touched_down, self._unloaded_since = False, None
        if new != self.IN_AIR:
            self._ground_alt_m = self._alt_m
        return new
