"""A vehicle the service knows only what a new user tells it of (issue 37): its time base measured, not assumed,
and no wind vouched for where the model is a prior.

The GPS stamp: a vehicle that identifies as PX4, stamps GPS_RAW_INT at the fix's own time (the contract's
convention, vehicle-interface.md, not PX4's publication time) and answers no parameter request. The profile's
gps_delay_s (0.11 s, EKF2_GPS_DELAY's default) would make every fix 0.2 s old and stale (gps_stale 338 of 338
before); the service measures the stamp's lag behind the IMU at arrival, takes the stamp for the fix's time,
says so with the measured lag, and fuses the fixes."""

from dataclasses import replace

import numpy as np
import pytest

from companion.experiments.real_vehicle import fly_real_vehicle
from companion.link.ingest import STAMP_AT_FIX_MIN_LAG_S, STAMP_LAG_SAMPLES, StampLag
from companion.service.config import config_from_table
from sitl_stub.mavlink_vehicle import SITL_PROFILES
from sitl_stub.scenario import load_scenario


def test_the_arrival_lag_is_the_median_of_the_last_fixes():
    lag = StampLag()
    for _ in range(STAMP_LAG_SAMPLES - 1):
        lag.add(0.1)
    assert np.isnan(lag.lag_s)
    lag.add(5.0)  # one fix held up on the link does not move the median
    assert lag.lag_s == pytest.approx(0.1)
    for _ in range(STAMP_LAG_SAMPLES):
        lag.add(0.002)
    assert lag.lag_s == pytest.approx(0.002) and lag.lag_s < STAMP_AT_FIX_MIN_LAG_S


@pytest.fixture(scope="module")
def at_fix_time():
    sc = load_scenario("real-vehicle")  # boots on the ground, the receiver's latency 0.1 s
    af = sc.airframe
    # a config file of the vehicle's facts (the link's settings left to the parameters, which never answer),
    # its airframe as a perfect calibration gives it (the accelerometer's residual offset included)
    table = {"link": {"vehicle_sysid": 1}, "airframe": {"mass_kg": af.mass_kg}}
    cfg = config_from_table(table, "vehicle.toml")
    assert "gps_delay_s" in cfg.link.from_parameters
    known = af.with_changes(accel_offset_body_mps2=np.array(sc.imu.accel_bias_mps2)).exactly_known()
    cfg = replace(cfg, airframe=known)
    profile = replace(SITL_PROFILES[("px4", "1.14")], gps_stamp_arrival=False)  # stamped at the fix's time
    return sc, fly_real_vehicle(0, sc, cfg, duration_s=40.0, profile=profile)


def test_a_stamp_at_the_fixs_time_is_detected_and_the_wind_is_valid_within_10_s_of_take_off(at_fix_time):
    sc, run = at_fix_time
    said = [e for e in run.events if "GPS_RAW_INT's stamp" in e]
    assert len(said) == 1 and "the fix's own time" in said[0] and "0.11 s is not taken out" in said[0], said
    measured_ms = float(said[0].split("GPS_RAW_INT's stamp is ")[1].split(" ms")[0])
    assert 80.0 <= measured_ms <= 110.0  # the receiver's 0.1 s, less up to an IMU period
    first_valid_s = float(run.t_s[run.valid][0])
    assert first_valid_s - run.takeoff_s <= 10.0, (first_valid_s, run.takeoff_s)
    air = (run.t_s > run.takeoff_s + 15.0) & ~run.on_ground
    assert run.valid[air].mean() >= 0.8
    assert not any("vehicle parameters" in e and "read" in e and "from the vehicle's" in e for e in run.events)


def test_with_a_config_of_vehicle_facts_only_no_wind_is_vouched_for_and_the_reason_is_said():
    """Issue 37: the defaults on a vehicle whose drag is not the default's (the SITL's real vehicle: 0.22 kg/s of
    linear drag against a 2 kg quad's quadratic one). Before, its wind was "valid" 100% of the time at 5.5 m/s of
    error with 12-19% of it inside 2 sigma, and its vertical at 27 m/s; now the drag law's and the offset's
    priors are in the sigma, no sample is valid, the vertical is never claimed, and the service says why."""
    sc = load_scenario("real-vehicle")
    af = sc.airframe
    table = {"link": {"vehicle_sysid": 1},
             "airframe": {"mass_kg": af.mass_kg, "inertia_kgm2": np.diag(af.inertia_kgm2).tolist(),
                          "motors": {"arm_length_m": af.motors.arm_length_m, "thrust_max_n": af.motors.thrust_max_n}}}
    run = fly_real_vehicle(0, sc, config_from_table(table, "vehicle-facts.toml"), duration_s=45.0,
                           profile=SITL_PROFILES[("px4", "1.14")], two_way=True)
    air = ~run.on_ground & (run.t_s > run.takeoff_s)
    assert air.sum() > 5000 and not run.valid.any() and not run.valid_vertical.any()
    err = np.hypot(*(run.wind_est - run.wind_true)[air][:, :2].T)
    assert np.sqrt(np.mean(err**2)) > 2.0  # the wind is indeed wrong: refusing it is right
    said = [e for e in run.events if "not valid yet" in e]
    assert len(said) == 1 and "horizontal drag and the accelerometer offset not calibrated" in said[0], said
    assert any("the vertical wind will not be claimed" in e for e in run.events)
