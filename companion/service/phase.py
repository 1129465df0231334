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
  "not landed", motors barely turning) on the ground; the land detector's word stands for the
  persistence the thrust-alone rule below needs;
- a vehicle that never sends a landed state (a SITL, an autopilot that does not stream it) and is armed
  is in the air once its rotors have carried TAKEOFF_THRUST_FRACTION of its weight for TAKEOFF_THRUST_S,
  or it has climbed. Not at the first report of that thrust after a lower one: in a spool-up the
  command leads the rotors (a motor's time constant is tens of milliseconds, a throttle punched to
  take-off over-reads the static motor model for a moment), and an estimator started then, on the
  ground, reads the ground's reaction as an updraft (issue 24). Rotors that carry the weight from the
  first report the service hears (it joined a vehicle in the air) had no spool-up to see;
- in the air, a touchdown is the rotors carrying less than UNLOADED_FRACTION of the weight for
  UNLOADED_S within TOUCHDOWN_HEIGHT_M of where the vehicle took off: the ground is carrying the rest;
  or, as directly, the ground's reaction there: the body-z force the accelerometer measures beyond the
  rotors' thrust, ``N = m (-a_z) - k T`` (the rotors carry thrust only; in the air the rest is vertical
  drag, a fraction of a newton at a landing's speed), over GROUND_REACTION_FRACTION of the weight as a
  mean over UNLOADED_S, where the take-off height is a ground the service saw (``ground_seen``) and the
  thrust scale has been measured in this flight (two seconds in: before, the motor model's own error,
  65% of the weight on an uncalibrated model, would read as the ground's reaction). At a
  SITL touchdown the rotors still carried 65% of the weight for 0.2 s while the ground carried a third:
  the load test alone vouched for 40 ms of wind on the ground (issue 24).
  Both tests need a ground the service saw (``ground_seen``): a service that joined in flight takes its first
  height for the take-off point, and a descent there is not a landing on it (issue 37: a held-back climb's
  descent at 3 m/s, 8 m up, with the thrust at 58% of the weight for half a second, ended the estimate in the
  air). And the load test needs the fixes to say the vehicle is not sinking faster than TOUCHDOWN_MAX_SINK_MPS
  (the slope of the heights of the last SINK_WINDOW_S): a thrust dip in a fast descent is the descent's, and
  at a touchdown the ground stops the vehicle (a landing's final speed is under PX4's MPC_LAND_SPEED, 0.7 m/s
  by default).
  The thrust in both is the motor model's times the scale the accelerometer measured in the air before
  the last whole second (AirborneThrustScale), never the running filter's: at a touchdown the filter
  explains the ground's reaction by changing its scale, and a test that used it saw the touchdown late.
  For the load test the scale measured at the estimator's start stands in until two seconds of flight
  are measured. A land detector takes a second or more to
  say so (PX4's needs its criteria to hold for a while; the SITL's 0.5 s), and in that time the filter
  read the ground's reaction as an updraft: on the SITL's landings its wind went 3-4 m/s off
  horizontally and 30 m/s vertically while still valid.
"""

from __future__ import annotations

import math
from collections import deque

from companion.model.airframe import Airframe

TAKEOFF_CLIMB_M = 1.0
TAKEOFF_THRUST_FRACTION = 0.9
TAKEOFF_THRUST_S = 0.5
ALTITUDE_WINDOW_S = 0.5
UNLOADED_FRACTION = 0.6
UNLOADED_S = 0.1
TOUCHDOWN_HEIGHT_M = 2.0
GROUND_REACTION_FRACTION = 0.25
TOUCHDOWN_MAX_SINK_MPS = 1.5
SINK_WINDOW_S = 1.0
MAV_LANDED_STATE_ON_GROUND = 1  # MAVLink MAV_LANDED_STATE
MAV_LANDED_STATE_IN_AIR = 2


AIRBORNE_SCALE_BIN_S = 1.0
AIRBORNE_SCALE_BINS = 10


class AirborneThrustScale:
    """The motor model's thrust scale as the accelerometer measured it in the air, apart from the filter:

        k = m * sum(-a_z) / sum(T_model)

    over the IMU samples of the last AIRBORNE_SCALE_BINS whole bins of AIRBORNE_SCALE_BIN_S before the
    newest whole bin, ``a_z`` the body-z specific force and ``T_model`` the motor model's thrust held at
    that sample (project model: ``a_z = -(k T_model + D_z) / m``; the vertical drag averages out over
    seconds of flight and is left out). The newest second is left out: a touchdown's samples, the ground
    carrying part of the weight, must not lower the scale that is to find it."""

    def __init__(self, mass_kg: float):
        self.mass_kg = mass_kg
        self._bins: deque[tuple[float, float]] = deque(maxlen=AIRBORNE_SCALE_BINS + 1)  # (sum m(-a_z), sum T)
        self.clear()

    def clear(self) -> None:
        self._bins.clear()
        self._bin_end_s = math.nan
        self._force = self._thrust = 0.0
        self._scale = math.nan  # of the whole bins but the newest, computed as a bin closes

    def add(self, t_s: float, accel_z_mps2: float, thrust_n: float) -> None:
        if not t_s < self._bin_end_s:  # also the first sample (NaN)
            if math.isfinite(self._bin_end_s) and self._thrust > 0.0:
                self._bins.append((self._force, self._thrust))
            if math.isfinite(self._bin_end_s) and t_s > self._bin_end_s + AIRBORNE_SCALE_BIN_S:
                self._bins.clear()  # a gap: the bins before it are not of this stretch of flight
            self._bin_end_s = t_s + AIRBORNE_SCALE_BIN_S
            self._force = self._thrust = 0.0
            self._scale = self._older_bins_scale()
        self._force -= self.mass_kg * accel_z_mps2
        self._thrust += thrust_n

    def _older_bins_scale(self) -> float:
        if len(self._bins) < 2:
            return math.nan
        older = list(self._bins)[:-1]
        thrust = sum(t for _, t in older)
        return sum(f for f, _ in older) / thrust if thrust > 0.0 else math.nan

    def value(self, fallback: float) -> float:
        """The scale, or ``fallback`` until two whole bins are in (the newest is left out)."""
        return self._scale if math.isfinite(self._scale) else fallback


class FlightPhase:
    DISARMED, ON_GROUND, IN_AIR = "disarmed", "on ground", "in air"

    def __init__(self, weight_n: float, mass_kg: float | None = None):
        self.weight_n = weight_n
        self.airborne_scale = AirborneThrustScale(mass_kg if mass_kg is not None else weight_n / Airframe.gravity_mps2)
        self.armed: bool | None = None  # None: no HEARTBEAT yet
        self.landed_state: int | None = None  # None: the vehicle never said
        self.phase = self.ON_GROUND
        self._ground_alt_m = math.nan  # GPS altitude (up) where the vehicle armed
        self._alt_m = math.nan  # the mean altitude of the fixes of the last ALTITUDE_WINDOW_S
        self._alts: deque[tuple[float, float]] = deque()  # (t_s, altitude up)
        self._sink_alts: deque[tuple[float, float]] = deque()  # the same over SINK_WINDOW_S: the sink rate
        self._thrust_n = 0.0
        self._loaded_since: float | None = None  # since when the rotors carry TAKEOFF_THRUST_FRACTION
        self._loaded_s = -math.inf  # for how long, at the last motor report
        self._seen_unloaded = False  # a report under it since the service started or the vehicle armed
        self._unloaded_since: float | None = None
        self._reactions: deque[tuple[float, float]] = deque()  # (t_s, N) of the last UNLOADED_S near the ground
        self._reaction_sum_n = 0.0
        self._touched_down = False
        self.touchdown = False  # the last change to ON_GROUND was the rotors' load, not the land detector
        self.load_fraction = math.nan  # of the weight, the rotors' last (scaled) thrust
        self.reaction_fraction = math.nan  # of the weight, the ground's reaction that made the touchdown
        # the first HEARTBEAT was armed: the service joined a vehicle that may be flying, with no
        # arming point; cleared by a disarm or the land detector's ON_GROUND
        self.joined_armed = False

    @property
    def ground_seen(self) -> bool:
        """The height the vehicle took off from is a ground the service saw (a disarmed or landed report
        before the flight), not the first fix of a vehicle it joined in the air (a SITL flight that starts
        aloft, a restart in flight): only near a ground is a body-z force beyond the thrust its reaction
        (in the air it is the thrust model's error in a manoeuvre, or vertical drag)."""
        return self.armed is not None and not self.joined_armed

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
                self._seen_unloaded = self.armed is not None  # an arming seen: its spool-up is to come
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
        sink = self._sink_alts
        if sink and t_s < sink[-1][0]:
            sink.clear()
        sink.append((t_s, -down_m))
        while sink[0][0] <= t_s - SINK_WINDOW_S:
            sink.popleft()
        self._alt_m = sum(a for _, a in alts) / len(alts)
        if self.phase != self.IN_AIR and (not math.isfinite(self._ground_alt_m) or not self.armed):
            self._ground_alt_m = self._alt_m  # no arming point yet: the ground is where a fix found it
        return self._decide()

    def imu(self, t_s: float, accel_z_mps2: float, thrust_n: float) -> str | None:
        """An IMU sample's body-z specific force and the motor model's thrust held with it: in the air,
        they measure the thrust scale (AirborneThrustScale) and, near the take-off height, the ground's
        reaction. The new phase if it changed."""
        if self.phase != self.IN_AIR:
            return None
        airborne = self.airborne_scale
        reactions = self._reactions
        k_air = airborne.value(math.nan)  # measured in this flight: a motor model's error is no reaction
        if self.ground_seen and self.climb_m() < TOUCHDOWN_HEIGHT_M and math.isfinite(k_air):
            reaction_n = -airborne.mass_kg * accel_z_mps2 - k_air * thrust_n
            reactions.append((t_s, reaction_n))
            self._reaction_sum_n += reaction_n
            while reactions[0][0] <= t_s - UNLOADED_S:
                self._reaction_sum_n -= reactions.popleft()[1]
            if (t_s - reactions[0][0] >= UNLOADED_S * 0.8
                    and self._reaction_sum_n > GROUND_REACTION_FRACTION * self.weight_n * len(reactions)):
                self._touched_down = True
                self.reaction_fraction = self._reaction_sum_n / len(reactions) / self.weight_n
                return self._decide()
        elif reactions:
            reactions.clear()
            self._reaction_sum_n = 0.0
        airborne.add(t_s, accel_z_mps2, thrust_n)
        return None

    def thrust(self, thrust_n: float, t_s: float, scale: float = 1.0) -> str | None:
        """A motor report's thrust (N, from the motor model) at vehicle time ``t_s``; ``scale`` the thrust
        scale until the air has measured one (AirborneThrustScale): the estimator's at its start."""
        scale = self.airborne_scale.value(scale)
        self._thrust_n = thrust_n
        if thrust_n < TAKEOFF_THRUST_FRACTION * self.weight_n:
            self._loaded_since = None
            self._seen_unloaded = True
        elif self._loaded_since is None or t_s < self._loaded_since:
            self._loaded_since = t_s
        if self._loaded_since is None:
            self._loaded_s = -math.inf
        else:  # loaded from the first report heard: no spool-up to wait out
            self._loaded_s = t_s - self._loaded_since if self._seen_unloaded else math.inf
        self.load_fraction = thrust_n * scale / self.weight_n
        if (self.phase == self.IN_AIR and self.load_fraction < UNLOADED_FRACTION and self.ground_seen
                and self.climb_m() < TOUCHDOWN_HEIGHT_M and not self.sink_rate_mps() > TOUCHDOWN_MAX_SINK_MPS):
            if self._unloaded_since is None:
                self._unloaded_since = t_s
            elif t_s - self._unloaded_since >= UNLOADED_S:
                self._touched_down = True
        else:
            self._unloaded_since = None
        return self._decide()

    def sink_rate_mps(self) -> float:
        """How fast the fixes of the last SINK_WINDOW_S descend (m/s, down positive): their least-squares
        slope; NaN with fewer than three over half the window (a 2 Hz receiver, a gap: the test does not veto)."""
        pts = self._sink_alts
        if len(pts) < 3 or pts[-1][0] - pts[0][0] < 0.5 * SINK_WINDOW_S:
            return math.nan
        n = len(pts)
        mt = sum(t for t, _ in pts) / n
        ma = sum(a for _, a in pts) / n
        stt = sum((t - mt) ** 2 for t, _ in pts)
        return -sum((t - mt) * (a - ma) for t, a in pts) / stt if stt > 0.0 else math.nan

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
        elif self.landed_state is None and self._loaded_s >= TAKEOFF_THRUST_S:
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
        if not self.touchdown:
            self.reaction_fraction = math.nan
        self._touched_down, self._unloaded_since = False, None
        self.airborne_scale.clear()
        self._reactions.clear()
        self._reaction_sum_n = 0.0
        if new != self.IN_AIR:
            self._ground_alt_m = self._alt_m
        return new
