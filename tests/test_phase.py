"""The flight phase (service.phase): no wind on the ground, the estimate from take-off to landing."""

from __future__ import annotations

import numpy as np
from logwriters import BOOT0_US, TAKEOFF_AT_S, write_ulog

from companion.analysis.replay import replay
from companion.importers import import_log
from companion.logs.reader import read_messages, stamp_s
from companion.service.config import config_from_table
from companion.service.phase import ALTITUDE_WINDOW_S, TAKEOFF_CLIMB_M, TAKEOFF_THRUST_S, FlightPhase

ON_GROUND, IN_AIR = 1, 2  # MAV_LANDED_STATE


_clock = [0.0]


def _fixes(p, down_m, seconds=ALTITUDE_WINDOW_S + 0.1, rate_hz=10.0):
    """Fixes at one height for ``seconds`` at ``rate_hz``; the last transition they make."""
    out = None
    for _ in range(max(int(round(seconds * rate_hz)), 1)):
        _clock[0] += 1.0 / rate_hz
        out = p.gps(down_m=down_m, t_s=_clock[0]) or out
    return out


def test_the_land_detector_alone_does_not_make_a_take_off():
    p = FlightPhase(weight_n=20.0)
    p.report(armed=False, landed_state=ON_GROUND)
    _fixes(p, 0.0)
    assert p.phase == FlightPhase.DISARMED
    assert p.report(armed=True, landed_state=None) == FlightPhase.ON_GROUND
    p.report(armed=None, landed_state=IN_AIR)  # PX4's detector on six ground logs: "not landed"
    p.thrust(30.0, _clock[0])  # and a thrust model that reads more than the weight
    p.thrust(30.0, _clock[0] + 1.0)
    _fixes(p, -(TAKEOFF_CLIMB_M - 0.2))
    assert not p.in_air
    assert _fixes(p, -(TAKEOFF_CLIMB_M + 0.1)) == FlightPhase.IN_AIR
    assert _fixes(p, 0.0) is None and p.in_air  # back low: still flying until the detector says landed
    assert p.report(armed=None, landed_state=ON_GROUND) == FlightPhase.ON_GROUND
    assert p.report(armed=False, landed_state=None) == FlightPhase.DISARMED


def test_without_a_land_detector_the_thrust_carrying_the_weight_is_a_take_off():
    p = FlightPhase(weight_n=20.0)
    p.report(armed=True, landed_state=None)
    _fixes(p, -50.0)
    t = _clock[0]
    assert p.thrust(5.0, t) is None and not p.in_air
    assert p.thrust(19.0, t + 0.1) is None  # the first report of it after a lower one: a spool-up, maybe
    assert p.thrust(19.0, t + 0.1 + TAKEOFF_THRUST_S) == FlightPhase.IN_AIR
    q = FlightPhase(weight_n=20.0)  # loaded from the first report heard: joined in the air, nothing to wait out
    q.report(armed=True, landed_state=None)
    _fixes(q, -50.0)
    assert q.thrust(19.0, _clock[0]) == FlightPhase.IN_AIR


def test_a_spool_up_that_over_reads_the_motor_model_is_not_a_take_off():
    """A throttle punched on the ground: the static motor model reads the command's thrust before the
    rotors have it. Short of TAKEOFF_THRUST_S of it, the vehicle is still on the ground (issue 24: it was
    a take-off at the first report, and the estimator then started on the ground)."""
    p = FlightPhase(weight_n=20.0)
    p.report(armed=False, landed_state=None)
    _fixes(p, 0.0)
    p.report(armed=True, landed_state=None)
    t = _clock[0]
    assert p.thrust(1.0, t - 0.02) is None  # idle after the arming
    for k in range(int(TAKEOFF_THRUST_S / 0.02)):  # 50 Hz motor reports, short of TAKEOFF_THRUST_S
        assert p.thrust(24.0, t + 0.02 * k) is None
    assert p.thrust(8.0, t + TAKEOFF_THRUST_S) is None and not p.in_air
    assert p.thrust(24.0, t + TAKEOFF_THRUST_S + 0.02) is None  # the clock of the load starts again
    assert not p.in_air


def test_the_climb_counts_from_where_the_vehicle_armed():
    p = FlightPhase(weight_n=20.0)
    p.report(armed=False, landed_state=ON_GROUND)
    _fixes(p, -30.0)  # a high take-off site, or GPS altitude drift while disarmed
    p.report(armed=True, landed_state=IN_AIR)
    assert not p.in_air
    _fixes(p, -30.5)
    assert not p.in_air
    _fixes(p, -31.2)
    assert p.in_air


def test_one_fix_is_not_a_climb():
    """A 10 Hz receiver's altitude jumps by a metre and a half now and then: the mean of its last half
    second must climb. A 2 Hz receiver's single fix still counts at once (it is all there is)."""
    p = FlightPhase(weight_n=20.0)
    p.report(armed=True, landed_state=IN_AIR)
    _fixes(p, 0.0)
    for outlier in (-1.5, 0.0, 0.0, 0.0, 0.0, -2.0, 0.0, 0.0, 0.0, 0.0):
        _fixes(p, outlier, seconds=0.1)
        assert not p.in_air
    assert _fixes(p, -1.5) == FlightPhase.IN_AIR
    slow = FlightPhase(weight_n=20.0)
    slow.report(armed=True, landed_state=IN_AIR)
    _fixes(slow, 0.0, seconds=2.0, rate_hz=2.0)
    assert _fixes(slow, -1.5, seconds=0.5, rate_hz=2.0) == FlightPhase.IN_AIR


def test_replay_gives_no_wind_on_the_ground_and_starts_at_take_off(tmp_path):
    src = tmp_path / "flight.ulg"
    known = write_ulog(src)
    mcap = tmp_path / "flight.mcap"
    import_log(src, mcap)
    cfg = config_from_table({"link": {"vehicle_sysid": 0}})
    out = tmp_path / "replayed.mcap"
    replay(str(mcap), str(out), cfg, progress=False)
    # each event says the vehicle time it describes ("at t=12.34 s"); the record's stamp is when it was said
    events = [(float(p["text"].split("at t=")[1].split(" s")[0]) if "at t=" in p["text"] else None, p["text"])
              for _, _, p in read_messages(str(out), ("/events",))]
    texts = [e for _, e in events]
    take_off = next(t for t, e in events if e.startswith("take-off"))
    # the climb reaches TAKEOFF_CLIMB_M one second after the land detector's "in air", and the mean of the
    # fixes of the last half second (5 Hz in the test log: three) one fix later
    assert abs(take_off - (BOOT0_US * 1e-6 + TAKEOFF_AT_S + TAKEOFF_CLIMB_M + 0.2)) < 0.25, events
    started = next(t for t, e in events if e.startswith("estimator started"))
    assert started >= take_off
    assert any(e.startswith("on ground") and "wind estimate ends" in e for e in texts)
    assert any(e.startswith("disarmed") for e in texts)
    wind_t = np.array([stamp_s(p) for _, _, p in read_messages(str(out), ("/wind",))])
    land_s = known["land_us"] * 1e-6
    assert len(wind_t) and wind_t.min() >= take_off and wind_t.max() <= land_s + 0.01


def test_the_gustiness_starts_again_with_each_estimator():
    """var_horiz is the variability of the running estimator's wind over 10 s: after a restart or a reboot
    the old estimator's wind no longer counts (it did: after 600 s up, the first var_horiz after a
    reboot came 604 s later)."""
    from types import SimpleNamespace

    from companion.service.config import OutputConfig
    from companion.service.outputs import Outputs

    out = Outputs(OutputConfig(), 1, lambda *a: None, lambda: 0)

    def estimator(t0):
        return SimpleNamespace(t_s=t0, mean=SimpleNamespace(wind_ned=np.zeros(3), pos_ned=np.zeros(3)),
                               wind_cov=np.eye(3) * 0.1)

    def var_horiz(est, t):
        est.t_s = t
        est.mean.wind_ned = np.array([np.sin(t), np.cos(t), 0.0])
        return out.wind_cov_message(est, True, t, 500.0).var_horiz

    old = estimator(600.0)
    got = [var_horiz(old, 600.0 + 0.1 * k) for k in range(150)]
    assert np.isfinite(got[-1])
    new = estimator(0.0)  # the vehicle rebooted: its clock starts again
    assert np.isnan(var_horiz(new, 0.1))
    got = [var_horiz(new, 0.1 * k) for k in range(2, 120)]
    first = next(k for k, v in enumerate(got) if np.isfinite(v))
    assert 9.0 < 0.1 * (first + 2) < 10.5


def test_a_touchdown_is_the_rotors_no_longer_carrying_the_weight():
    """Near the take-off height, the rotors carrying under 60% of the weight (the thrust as the thrust scale
    corrects it) for 0.1 s is a touchdown, before any land detector says so; high up, or briefly, it is not
    (a steep descent)."""
    from companion.service.phase import UNLOADED_FRACTION, UNLOADED_S

    p = FlightPhase(weight_n=20.0)
    p.report(armed=False, landed_state=ON_GROUND)  # the service saw the ground
    p.report(armed=True, landed_state=IN_AIR)
    _fixes(p, 0.0)
    assert _fixes(p, -1.5) == FlightPhase.IN_AIR
    t = _clock[0]
    low = UNLOADED_FRACTION * 20.0 * 0.9
    assert p.thrust(low, t, scale=1.0) is None and p.thrust(low, t + UNLOADED_S / 2) is None  # brief
    assert p.thrust(25.0, t + UNLOADED_S) is None and p.in_air
    # the motor model reads high: a scale of 0.5 makes 22 N of model thrust 11 N, 55% of 20 N
    assert p.thrust(22.0, t + 0.2, scale=0.5) is None
    assert p.thrust(22.0, t + 0.21 + UNLOADED_S, scale=0.5) == FlightPhase.ON_GROUND
    # high up, a long low-thrust descent is not a touchdown
    q = FlightPhase(weight_n=20.0)
    q.report(armed=False, landed_state=ON_GROUND)
    q.report(armed=True, landed_state=IN_AIR)
    _fixes(q, 0.0)
    assert _fixes(q, -10.0) == FlightPhase.IN_AIR
    for k in range(10):
        assert q.thrust(low, _clock[0] + 0.05 * k) is None
    assert q.in_air


def test_the_touchdown_is_said_only_for_a_touchdown():
    """The phase says why it went to the ground: the rotors' load (touchdown), not an arming on the ground
    of a vehicle without a land detector, nor the land detector itself."""
    p = FlightPhase(weight_n=20.0)
    p.report(armed=False, landed_state=None)
    _fixes(p, 0.0)
    assert p.report(armed=True, landed_state=None) == FlightPhase.ON_GROUND and not p.touchdown
    assert _fixes(p, -1.5) == FlightPhase.IN_AIR
    t = _clock[0]
    p.thrust(5.0, t)
    assert p.thrust(5.0, t + 0.2) == FlightPhase.ON_GROUND and p.touchdown
    q = FlightPhase(weight_n=20.0)
    q.report(armed=True, landed_state=IN_AIR)
    _fixes(q, 0.0)
    assert _fixes(q, -1.5) == FlightPhase.IN_AIR
    assert q.report(armed=None, landed_state=ON_GROUND) == FlightPhase.ON_GROUND and not q.touchdown


def test_a_service_that_joins_a_vehicle_in_flight_takes_the_air_from_the_detector_and_the_rotors():
    """Started or restarted in flight (issue 24): the first HEARTBEAT is armed, the land detector says in
    air, there is no ground height to climb from; the rotors carrying the weight make it a flight."""
    p = FlightPhase(weight_n=20.0)
    _fixes(p, -18.0)  # the first fixes are already at height
    assert p.report(armed=True, landed_state=IN_AIR) is None and not p.in_air  # no thrust heard yet
    assert p.thrust(19.0, _clock[0]) == FlightPhase.IN_AIR  # the detector's word: no spool-up wait
    assert p.joined_armed and p.climb_m() == 0.0


def test_joining_armed_on_the_ground_with_idle_rotors_is_not_a_flight():
    """The six PX4 ground logs' case: armed, the detector "not landed", the motors barely turning."""
    p = FlightPhase(weight_n=20.0)
    _fixes(p, 0.0)
    p.report(armed=True, landed_state=IN_AIR)
    assert p.thrust(4.0, _clock[0]) is None and p.thrust(4.0, _clock[0] + 1.0) is None and not p.in_air
    _fixes(p, -0.3)
    assert not p.in_air


def test_after_a_disarm_the_joined_rule_no_longer_applies():
    p = FlightPhase(weight_n=20.0)
    p.report(armed=True, landed_state=IN_AIR)
    p.report(armed=False, landed_state=ON_GROUND)
    _fixes(p, 0.0)
    p.report(armed=True, landed_state=IN_AIR)
    assert p.thrust(25.0, _clock[0]) is None and p.thrust(25.0, _clock[0] + 1.0) is None
    assert not p.in_air  # a take-off needs its climb again
    assert _fixes(p, -(TAKEOFF_CLIMB_M + 0.1)) == FlightPhase.IN_AIR


def test_the_estimator_starts_with_the_climb_rate_of_the_last_fixes():
    """A take-off is detected a metre into the climb: the start's vertical velocity is the fixes' slope,
    not zero (issue 24)."""
    from companion.service.flight import climb_rate_down_mps

    fixes = [(10.0 + 0.1 * k, -1.5 * 0.1 * k) for k in range(20)]  # climbing at 1.5 m/s
    assert abs(climb_rate_down_mps(fixes, 11.9) + 1.5) < 1e-9
    assert climb_rate_down_mps(fixes[:2], 10.1) == 0.0  # too few to tell
    assert climb_rate_down_mps([(0.0, 0.0), (0.05, 0.0), (0.1, -1.0)], 0.1) == 0.0  # over too short a time


def _airborne(p, seconds, accel_z, thrust_n, rate_hz=200.0):
    """IMU samples at ``rate_hz`` for ``seconds``; the last phase change they make."""
    out = None
    for _ in range(int(round(seconds * rate_hz))):
        _clock[0] += 1.0 / rate_hz
        out = p.imu(_clock[0], accel_z, thrust_n) or out
    return out


def test_the_airborne_thrust_scale_is_the_accelerometer_against_the_motor_model_without_the_newest_second():
    from companion.service.phase import AirborneThrustScale

    s = AirborneThrustScale(mass_kg=2.0)
    assert s.value(fallback=0.9) == 0.9
    t = 0.0
    for _ in range(600):  # 3 s of hover on a motor model that reads 25% high: 25 N for 20 N
        t += 0.005
        s.add(t, -10.0, 25.0)
    assert abs(s.value(1.0) - 0.8) < 1e-9
    for _ in range(150):  # the newest 0.75 s: a touchdown, the ground carrying half
        t += 0.005
        s.add(t, -10.0, 12.5)
    assert abs(s.value(1.0) - 0.8) < 1e-9


def test_the_ground_reaction_is_a_touchdown_while_the_rotors_still_carry_most_of_the_weight():
    """At a SITL touchdown the rotors carried 65% of the weight for 0.2 s and the ground a third (issue 24:
    the load test alone vouched for 40 ms of wind on the ground). The accelerometer feels the ground's
    reaction; a descent at the same thrust, with nothing under it, does not."""
    from companion.service.phase import GROUND_REACTION_FRACTION, UNLOADED_S

    p = FlightPhase(weight_n=20.0, mass_kg=2.0)
    p.report(armed=False, landed_state=ON_GROUND)  # the ground is seen: where the vehicle armed
    _fixes(p, 0.0)
    p.report(armed=True, landed_state=IN_AIR)
    assert _fixes(p, -1.5) == FlightPhase.IN_AIR and p.ground_seen
    assert _airborne(p, 3.0, -10.0, 25.0) is None  # hover on a motor model 25% high
    # a descent at 70% of the weight: the specific force is the thrust's, 7 m/s^2
    assert _airborne(p, 0.5, -0.8 * 25.0 * 0.7 / 2.0, 25.0 * 0.7) is None and p.in_air
    # touchdown: the same thrust, the accelerometer reading 1 g (the ground carries 30%)
    assert _airborne(p, UNLOADED_S / 2, -10.0, 25.0 * 0.7 / 0.8 * 0.7) is None  # briefly: not yet
    assert _airborne(p, UNLOADED_S, -10.0, 25.0 * 0.7 / 0.8 * 0.7) == FlightPhase.ON_GROUND
    assert p.touchdown and p.reaction_fraction > GROUND_REACTION_FRACTION
    # high up, the same reading (a hard pull-up) is not a touchdown
    q = FlightPhase(weight_n=20.0, mass_kg=2.0)
    q.report(armed=False, landed_state=ON_GROUND)
    _fixes(q, 0.0)
    q.report(armed=True, landed_state=IN_AIR)
    assert _fixes(q, -10.0) == FlightPhase.IN_AIR
    assert _airborne(q, 3.0, -10.0, 25.0) is None
    assert _airborne(q, 0.5, -10.0, 12.0) is None and q.in_air
    # nor where the service joined the vehicle in the air: its first fix is no ground (a SITL flight that
    # starts aloft manoeuvres at that height; the thrust model's error in a manoeuvre is no reaction)
    j = FlightPhase(weight_n=20.0, mass_kg=2.0)
    _fixes(j, -10.0)
    j.report(armed=True, landed_state=IN_AIR)
    assert j.thrust(25.0, _clock[0]) == FlightPhase.IN_AIR and not j.ground_seen
    assert _airborne(j, 3.0, -10.0, 25.0) is None
    assert _airborne(j, 0.5, -10.0, 12.0) is None and j.in_air


def test_a_thrust_dip_in_the_air_is_not_a_touchdown_without_a_ground_seen_nor_in_a_fast_descent():
    """Issue 37: a service that joined in flight took its first height for the ground, and a descent at 3 m/s
    with the thrust at 58% of the weight for half a second, 8 m under that height, ended the estimate. Without
    a ground seen the rotors' load is no touchdown; near a ground seen, nor is it while the fixes sink fast."""
    low = 0.58 * 20.0
    joined = FlightPhase(weight_n=20.0)
    joined.report(armed=True, landed_state=None)  # its first HEARTBEAT armed: joined in flight
    _fixes(joined, -30.0)
    for k in range(20):
        joined.thrust(25.0, _clock[0] + 0.05 * k)  # airborne from the rotors' load
    assert joined.in_air and not joined.ground_seen
    for k in range(50):  # 5 s of descent at 3 m/s, from 30 m over the first fix to 15 m under it
        _clock[0] += 0.1
        joined.gps(down_m=-30.0 + 3.0 * 0.1 * k * 3, t_s=_clock[0])
        assert joined.thrust(low, _clock[0]) is None
    assert joined.in_air
    seen = FlightPhase(weight_n=20.0)
    seen.report(armed=False, landed_state=ON_GROUND)
    seen.report(armed=True, landed_state=IN_AIR)
    _fixes(seen, 0.0)
    assert _fixes(seen, -6.0) == FlightPhase.IN_AIR
    for k in range(18):  # sinking at 3 m/s from 6 m to 0.9 m over the ground, the thrust dipping under 2 m
        _clock[0] += 0.1
        height = 6.0 - 0.3 * k
        assert seen.gps(down_m=-height, t_s=_clock[0]) is None
        thrust = low if height < 2.0 else 21.0
        assert seen.thrust(thrust, _clock[0]) is None and seen.thrust(thrust, _clock[0] + 0.05) is None
    assert seen.sink_rate_mps() > 2.5 and seen.in_air
    for _ in range(3):  # the ground stops it: the same dip is now a touchdown
        _clock[0] += 0.1
        seen.gps(down_m=-0.6, t_s=_clock[0])
    _clock[0] += 0.5
    changes = [seen.gps(down_m=-0.6, t_s=_clock[0]), seen.thrust(low, _clock[0]),
               seen.thrust(low, _clock[0] + 0.15)]
    assert FlightPhase.ON_GROUND in changes and seen.touchdown
