"""The SITL that behaves like the real flights (issue 14, part 6): the ground phase, the vibration, the
battery sag, the mission trajectory, the vehicle's armed and landed reports, and the real-vehicle flight
through the live service."""

import os

import numpy as np
import pytest
from scipy.signal import welch

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import common as mavlink  # noqa: E402

from companion import config_tables as ct  # noqa: E402
from companion.experiments.real_vehicle import Loopback, error_sums, fly_real_vehicle  # noqa: E402
from companion.link.ingest import FrameParser  # noqa: E402
from sitl_stub.mavlink_vehicle import SitlVehicle  # noqa: E402
from sitl_stub.scenario import load_scenario, scenario_from_table  # noqa: E402
from sitl_stub.simulation import MAV_LANDED_STATE_IN_AIR, MAV_LANDED_STATE_ON_GROUND, Simulation, fly  # noqa: E402


@pytest.fixture(scope="module")
def flight():
    return load_scenario("real-vehicle"), fly(load_scenario("real-vehicle"), 0)


def test_the_vehicle_boots_on_the_ground_flies_and_lands(flight):
    """Disarmed and then idling on the ground, held level with the accelerometer reading the ground's
    reaction; airborne from the mission's take-off to its landing; disarmed after COM_DISARM_LAND."""
    sc, rec = flight
    t, g = rec.t_s, sc.airframe.gravity_mps2
    takeoff, landed = sc.trajectory.takeoff_s, sc.trajectory.landed_s
    air = ~rec.on_ground
    assert not air[t < takeoff].any() and air[(t > takeoff + 1.0) & (t < sc.trajectory.land_s)].all()
    assert not air[t > landed + 0.5].any()
    assert rec.pos_ned[:, 2].min() < -9.5 and np.all(rec.pos_ned[:, 2] <= 1e-9)  # 10 m up, never below ground
    still = t[1:] < takeoff
    np.testing.assert_allclose(rec.specific_force_true[still], np.tile([0.0, 0.0, -g], (still.sum(), 1)), atol=1e-9)
    assert np.all(rec.vel_ned[t < takeoff] == 0.0)
    armed_at = t[np.argmax(rec.armed)]
    disarmed_at = t[len(t) - 1 - np.argmax(rec.armed[::-1])]
    assert armed_at == pytest.approx(sc.ground.arm_s, abs=0.006)
    assert landed < disarmed_at < landed + 0.5 + sc.ground.disarm_after_landing_s + 1.0
    off = rec.motor_t_s < sc.ground.arm_s
    assert np.all(rec.motor_pwm_us[off] == sc.airframe.motors.pwm_min_us)
    idle = (rec.motor_t_s > sc.ground.arm_s + 0.1) & (rec.motor_t_s < takeoff)
    assert np.all(rec.motor_pwm_us[idle] > sc.airframe.motors.pwm_min_us)


def test_the_land_detector_reports_one_flight_not_the_hops_of_take_off():
    """The plant may touch the ground again in the first tenths of a second of a take-off; the land
    detector still says IN_AIR once, from the first lift-off to the landing."""
    sc = load_scenario("real-vehicle")
    sim = Simulation(sc, 0, record=False)
    controller = sim.make_controller()
    states = []
    for _ in range(int(round(sc.duration_s / sim.dt))):
        out = controller.update(sim.truth(), sim.reference(), sim.dt)
        sim.step(out.thrust_n, out.moment_body_nm)
        states.append(sim.landed_state)
    states = np.array(states)
    changes = np.flatnonzero(np.diff(states) != 0)
    assert len(changes) == 2
    assert states[changes[0] + 1] == MAV_LANDED_STATE_IN_AIR and states[-1] == MAV_LANDED_STATE_ON_GROUND


def test_the_vibration_is_shaped_like_the_real_logs(flight):
    """In steady flight: per axis about the configured 1-sigma (the peak band, the low band and the white
    noise together, at the hover thrust), its peak at the configured frequency; at rest, disarmed, only
    the white noise."""
    sc, rec = flight
    t = rec.t_s[1:]
    imu = sc.imu
    cruise = (t > 40.0) & (t < 90.0)
    resid = (rec.imu_accel - rec.specific_force_true - imu.accel_bias_mps2)[cruise]
    expected = np.sqrt(imu.vibration_mps2**2 + imu.vibration_low_mps2**2 + imu.accel_noise_mps2**2)
    effort = np.mean(rec.thrust_n[cruise]) / sc.airframe.hover_thrust_n
    np.testing.assert_allclose(resid.std(axis=0), effort * expected, rtol=0.15)
    f, P = welch(resid[:, 0], 1.0 / sc.dt_s, nperseg=1024)
    assert abs(f[np.argmax(P)] - imu.vibration_hz) < 3.0
    rest = t < sc.ground.arm_s
    noise = (rec.imu_accel - rec.specific_force_true - imu.accel_bias_mps2)[rest]
    np.testing.assert_allclose(noise.std(axis=0), imu.accel_noise_mps2, rtol=0.15)


def test_the_battery_sags():
    """The same PWM gives less thrust as the flight goes on: the realised thrust over the motor model's."""
    sc = load_scenario("real-vehicle")
    rec = fly(sc, 1)
    k = np.rint(rec.motor_t_s / rec.dt_s).astype(int) - 1
    flying = (rec.motor_t_s > 20.0) & (rec.motor_t_s < 100.0)
    model = np.array([sc.airframe.motors.pwm_to_wrench(p)[0] for p in rec.motor_pwm_us[flying]])
    ratio = rec.thrust_n[k[flying]] / model
    expected = 1.0 - sc.thrust_loss_per_s * (rec.motor_t_s[flying] - rec.dt_s - sc.ground.arm_s)  # at the step start
    np.testing.assert_allclose(ratio, expected, rtol=1e-9)


def test_the_mission_reference_has_analytic_derivatives_up_to_snap():
    sc = load_scenario("real-vehicle")
    traj, h = sc.trajectory, 1e-4
    pairs = (("pos_ned", "vel_ned"), ("vel_ned", "acc_ned"), ("acc_ned", "jerk_ned"), ("jerk_ned", "snap_ned"))
    for t in np.linspace(0.0123, sc.duration_s, 1499):  # off the knots, where the snap steps
        r, rp, rm = traj(t), traj(t + h), traj(t - h)
        for a, b in pairs:
            fd = (getattr(rp, a) - getattr(rm, a)) / (2 * h)
            np.testing.assert_allclose(fd, getattr(r, b), atol=1e-5 * (1 + np.abs(getattr(r, b)).max()))
        assert (rp.yaw_rad - rm.yaw_rad) / (2 * h) == pytest.approx(r.yaw_rate_rps, abs=1e-6)
        assert (rp.yaw_rate_rps - rm.yaw_rate_rps) / (2 * h) == pytest.approx(r.yaw_acc_rps2, abs=1e-5)


@pytest.mark.parametrize("change, key", [
    ({"ground": {"arm_s": 1.0}, "trajectory": {"kind": "lissajous", "amplitude_m": [1, 1, 0],
                                                "angular_rate_rps": [1, 1, 0]}}, "ground"),
    ({"ground": {"arm_s": 50.0}}, "ground.arm_s"),
    ({"sensors": {"imu": {"vibration_mps2": [1, 1, 1], "vibration_hz": 120.0}}}, "sensors.imu.vibration_hz"),
    ({"battery": {"thrust_loss_per_s": 0.5}}, "battery.thrust_loss_per_s"),
    ({"trajectory": {"land_s": 12.0}}, "trajectory.land_s"),
])
def test_bad_real_vehicle_scenarios_are_rejected_naming_the_key(change, key):
    from importlib import resources

    data = ct.parse_toml((resources.files("sitl_stub") / "scenarios" / "real-vehicle.toml").read_text(), "x")
    for section, values in change.items():
        if section == "trajectory" and values.get("kind") == "lissajous":
            data[section] = values
        else:
            merged = dict(data.get(section, {}))
            for k, v in values.items():
                merged[k] = {**merged.get(k, {}), **v} if isinstance(v, dict) else v
            data[section] = merged
    with pytest.raises(ct.ConfigError, match=key.replace(".", r"\.")):
        scenario_from_table(data)


def _frames(vehicle, link, seconds):
    parser = FrameParser()
    out = []
    for _ in range(int(round(seconds / vehicle.sim.dt))):
        vehicle.step()
        for data in link.out:
            out.extend((vehicle.sim.t_s, m) for m in parser.feed(data))
        link.out.clear()
    return out


def test_the_sitl_vehicle_says_when_it_is_armed_and_in_the_air():
    """HEARTBEAT's armed flag follows the arming; EXTENDED_SYS_STATE says ON_GROUND, then IN_AIR after the
    take-off (at once, not at the next 1 s period). A SITL that starts in the air has no land detector."""
    sc = load_scenario("real-vehicle")
    link = Loopback(1)
    frames = _frames(SitlVehicle(sc, 0, link), link, 12.0)
    beats = [(t, bool(m.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)) for t, m in frames
             if m.get_type() == "HEARTBEAT"]
    assert not any(a for t, a in beats if t < sc.ground.arm_s) and all(a for t, a in beats if t > sc.ground.arm_s)
    states = [(t, m.landed_state) for t, m in frames if m.get_type() == "EXTENDED_SYS_STATE"]
    first_air = next(t for t, s in states if s == MAV_LANDED_STATE_IN_AIR)
    assert all(s == MAV_LANDED_STATE_ON_GROUND for t, s in states if t < first_air)
    assert sc.trajectory.takeoff_s < first_air < sc.trajectory.takeoff_s + 0.5
    link = Loopback(1)
    assert not any(m.get_type() == "EXTENDED_SYS_STATE" for _, m in _frames(
        SitlVehicle(load_scenario("case3"), 0, link), link, 2.0))


@pytest.fixture(scope="module")
def service_run():
    return fly_real_vehicle(0)


def test_the_real_vehicle_flight_through_the_service(service_run):
    """The whole flight through the live service: no wind before take-off, the estimator started once,
    after the take-off, ended at the touchdown (no valid sample while the ground holds the vehicle); no
    reset; the accelerometer NIS honest. With the example config's own airframe (a prior: nothing of it
    calibrated on this vehicle) the wind's sigma carries the drag law's and the accelerometer offset's
    uncertainty (estimation.model_error; the SITL's uncalibrated offset is 0.3 m/s^2 in body y, 2 m/s of wind
    at its drag), and the judge does not vouch for the wind, saying why (issues 24 and 37; calibrated,
    companion paper's real-vehicle row: valid 92-94% of the time)."""
    run = service_run
    sc = load_scenario("real-vehicle")
    assert run.valid_on_ground_steps == 0
    assert run.estimators == 1 and run.resets == 0
    assert run.t_s[0] > sc.trajectory.takeoff_s and run.t_s[-1] < sc.trajectory.landed_s + 2.0
    assert 0.5 <= run.accel_nis_mean <= 2.0
    sums = error_sums(run)
    assert any("not valid yet" in e and "not calibrated on this vehicle" in e for e in run.events), run.events
    assert sums["settled_valid"] < 0.05 * sums["settled"]
    assert any("take-off" in e for e in run.events) and any("on ground" in e for e in run.events)
    assert not any("reset" in e for e in run.events)


def test_companion_paper_pools_and_prints_the_real_vehicle_row(service_run):
    """The row's units pool over seeds (samples add up) and the block is printed with its targets."""
    import io

    from companion.experiments import paper

    sums = error_sums(service_run)
    units = [{"seed": s, "estimator": "real-vehicle", "sums": sums, "step_us": []} for s in (0, 1)]
    settings = paper.PaperSettings(seeds=2, estimators=("real-vehicle",))
    res = paper.aggregate(units, settings, 1.0)
    rv = res["real_vehicle"]
    assert rv["samples_horizontal"] == 2 * sums["n_h"] and rv["resets"] == 0
    np.testing.assert_allclose(rv["wind_rmse"][0], np.sqrt(sums["sq"][0] / sums["n_h"]))
    out = io.StringIO()
    paper.print_tables({**res, "real_vehicle_calibration": ["calibrate (in wind): ..."]}, out)
    text = out.getvalue()
    assert "Real-vehicle block" in text and "target <= 0.5" in text and "calibrate (in wind)" in text
