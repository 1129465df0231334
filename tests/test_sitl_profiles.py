"""The service against the SITL's autopilot profiles (issue 15), in-process on a two-way loopback so that
requests and their answers go both ways: PX4 main (GPS in UTC with SYSTEM_TIME, DShot outputs), a PX4
hexacopter on DroneCAN ESCs, ArduPilot 4.5 (HIGHRES_IMU refused, RAW_IMU instead) and an ArduPilot 4.6
octocopter, each against PX4 1.14 with PWM (the contract) on the same airframe, flight and seed. The
stream supervisor runs on the vehicle's clock, so the test does not depend on the load."""

import os
from dataclasses import replace

import numpy as np
import pytest

os.environ.setdefault("MAVLINK20", "1")

from companion.experiments.real_vehicle import Loopback, ServiceEnd  # noqa: E402
from companion.model.motors import symmetric_frame  # noqa: E402
from companion.service.app import WindService  # noqa: E402
from companion.service.config import ServiceConfig  # noqa: E402
from sitl_stub.mavlink_vehicle import ARDUPILOT_ACCEL_BIAS_MPS2, SITL_PROFILES, SitlVehicle  # noqa: E402
from sitl_stub.scenario import load_scenario  # noqa: E402

FLIGHT_S = 30.0


def scenario(rotors=4, thrust_loss_per_s=0.0, thrust_coeff_n_s2=0.0):
    sc = load_scenario("case3").copy(thrust_loss_per_s=thrust_loss_per_s)
    motors = replace(sc.airframe.motors, thrust_coeff_n_s2=thrust_coeff_n_s2)
    if rotors != 4:
        motors = replace(motors, **symmetric_frame(rotors, 0.25, motors.yaw_moment_coeff_m, 180.0 / rotors))
    return sc.copy(airframe=sc.airframe.with_changes(motors=motors))


def fly(tmp_path, autopilot, firmware, rotors=4, outputs=None, params=None, gps_rate_hz=None, auto_bias=False,
        thrust_loss_per_s=0.0, thrust_coeff_n_s2=0.0, estimator=None, log_file=None, calibrated=True, gps_latency_s=0.0,
        **link):
    """``thrust_loss_per_s``: the SITL's battery sag; ``thrust_coeff_n_s2``: the rotors' T = k w^2 (the SITL's and
    the service's airframe); ``estimator``: [estimator] settings changed; ``log_file``: the service's log,
    written whole; ``calibrated``: an ArduPilot vehicle's accelerometer offset (what its calibration left,
    the SITL's ARDUPILOT_ACCEL_BIAS_MPS2) given to the service, as companion calibrate would; ``gps_latency_s``:
    the GPS receiver's latency. A flight with the same settings as one flown before in this module (and no log
    file asked for) is that flight's result: the SITL and the service run on the vehicle's clock, so it would
    be the same to the bit."""
    key = None if log_file else repr((autopilot, firmware, rotors, outputs, params, gps_rate_hz, auto_bias,
                                      thrust_loss_per_s, thrust_coeff_n_s2, estimator, calibrated, gps_latency_s,
                                      sorted(link.items())))
    if key in FLOWN:
        return FLOWN[key]
    sc = scenario(rotors, thrust_loss_per_s, thrust_coeff_n_s2)
    if gps_rate_hz:
        sc = sc.copy(gps=replace(sc.gps, rate_hz=gps_rate_hz))
    if gps_latency_s:  # the receiver's; the SITL stamps its fixes as the profile's firmware does
        sc = sc.copy(gps=replace(sc.gps, latency_s=gps_latency_s))
    # the plant's own airframe, as a perfect calibration gives it; ArduPilot's residual offset only where calibrated
    known = sc.airframe.with_changes(disturbance_force_ned_n=sc.force_dist_ned_n).exactly_known(
        accel_offset_known=autopilot != "ardupilot" or calibrated)
    cfg = ServiceConfig(airframe=known)
    if autopilot == "ardupilot" and calibrated:
        offset = np.array(ARDUPILOT_ACCEL_BIAS_MPS2)
        cfg = replace(cfg, airframe=cfg.airframe.with_changes(accel_offset_body_mps2=offset))
    cfg = replace(cfg, link=replace(cfg.link, **link))
    if auto_bias:
        cfg = replace(cfg, estimator=replace(cfg.estimator, estimate_accel_bias="auto"))
    if estimator:
        cfg = replace(cfg, estimator=replace(cfg.estimator, **estimator))
    end = Loopback(1)
    profile = SITL_PROFILES[(autopilot, firmware)]
    if outputs:
        profile = replace(profile, motor_encoding=outputs)
    vehicle = SitlVehicle(sc, 3, end, profile=profile, parameter_overrides=params)
    # the log written synchronously (as replay writes it): the loop runs faster than real time, and the logbook's
    # queue would drop records a calibration reads
    svc = WindService(cfg, str(tmp_path / f"{autopilot}-{firmware}-{rotors}"), log_file=log_file,
                      clock_ns=(lambda: int(vehicle.sim.t_s * 1e9)) if log_file else None)
    svc.outputs.links = [ServiceEnd(end)]
    svc.supervisor._clock = lambda: vehicle.sim.t_s  # its wall clock is the vehicle's here
    first_fix_s = start_s = None
    errors = []
    steps = int(FLIGHT_S / vehicle.sim.dt)
    for k in range(steps):
        vehicle.step()
        vehicle._poll()
        for d in end.out:
            svc.on_bytes(d)
        end.out.clear()
        t = vehicle.sim.t_s
        if first_fix_s is None and svc.ingest.accepted["GPS_RAW_INT"]:
            first_fix_s = t
        if start_s is None and svc.estimator is not None:
            start_s = t
        if k % 100 == 0:
            svc.supervisor.check(svc.ingest.sysid)
        if t > 10.0 and svc.estimator is not None and svc.wind_trusted():
            errors.append(svc.estimator.mean.wind_ned - vehicle.sim.wind_ned)
    svc.log.close()
    # no trusted wind at all (a vehicle misread): NaN, and the caller says so by the count
    rmse = np.sqrt(np.mean(np.square(errors), axis=0)) if errors else np.full(3, np.nan)
    result = svc, first_fix_s, start_s, rmse, len(errors)
    if key is not None:
        FLOWN[key] = result
    return result


FLOWN: dict = {}  # fly's results by their settings


def ideal(tmp_path, rotors):
    """PX4 1.14 with PWM outputs (the contract) on the same airframe, flight and seed."""
    return fly(tmp_path, "px4", "1.14", rotors)


@pytest.mark.parametrize("autopilot, firmware, rotors, outputs, link", [
    ("px4", "main", 4, None, {"motor_encoding": "dshot"}),
    ("px4", "1.14", 6, "dronecan", {"motor_encoding": "dronecan"}),
    ("ardupilot", "4.5", 4, None, {"imu_filter_hz": 20.0}),  # as companion setup writes it (INS_ACCEL_FILTER)
    ("ardupilot", "4.6", 8, None, {"imu_filter_hz": 20.0}),
])
def test_the_service_against_an_autopilot_profile(tmp_path, autopilot, firmware, rotors, outputs, link):
    svc, first_fix_s, start_s, rmse, n = fly(tmp_path, autopilot, firmware, rotors, outputs, **link)
    _, _, _, ideal_rmse, ideal_n = ideal(tmp_path, rotors)
    print(f"\n{autopilot} {firmware} {rotors} rotors {outputs or ''}: first fix {first_fix_s:.2f} s, "
          f"estimator {start_s:.2f} s, RMSE "
          f"{np.round(rmse, 3)} against {np.round(ideal_rmse, 3)} (ideal profile), {n} valid steps; "
          f"streams {svc.supervisor.health()}")
    assert start_s is not None and start_s - first_fix_s <= 3.0
    assert n > 0.8 * ideal_n
    assert np.all(rmse <= 1.3 * ideal_rmse + 1e-3), (rmse, ideal_rmse)
    health = svc.supervisor.health()
    for stream in ("imu", "gps", "motors", "attitude"):
        assert health[stream]["state"] == "ok" and health[stream]["rate_hz"] > 0, health
    assert health["imu"]["rate_hz"] > 150 and health["motors"]["rate_hz"] > 40
    assert not svc.ingest.rejections.get("motor_out_of_range")
    if autopilot == "ardupilot":
        assert svc.supervisor.profile.name == "ardupilot"
    if (autopilot, firmware) == ("ardupilot", "4.5"):
        assert health["imu"]["message"] == "RAW_IMU" and svc.ingest.accepted["RAW_IMU"] > 1000
        assert any("HIGHRES_IMU denied" in e for e in svc.events)
    if (autopilot, firmware) == ("px4", "main"):
        assert svc.ingest.gps_time_base == "utc" and svc.ingest.utc_offset_source == "SYSTEM_TIME"


def test_px4_accepts_a_rate_its_imu_cannot_reach_and_the_service_names_the_parameter(tmp_path):
    """IMU_INTEG_RATE = 50: PX4 answers ACCEPTED to 200 Hz and sends the 20 ms box-car mean at 50 Hz."""
    svc, _, start_s, rmse, n = fly(tmp_path, "px4", "1.14", params={"IMU_INTEG_RATE": 50})
    health = svc.supervisor.health()["imu"]
    print(f"\nIMU_INTEG_RATE 50: {health}; RMSE {np.round(rmse, 3)}; events "
          f"{[e for e in svc.events if 'stream' in e]}")
    assert health["request"] == "accepted" and health["rate_hz"] == pytest.approx(50, abs=2)
    assert health["state"] == "low"
    assert any(e.startswith("stream imu at 50 Hz") and "IMU_INTEG_RATE" in e for e in svc.events)


def test_ardupilot_repeats_fixes_faster_than_its_receiver_and_sends_port_1(tmp_path):
    """A 5 Hz receiver, GPS_RAW_INT asked at 10 Hz: every fix twice, each counted as repeated, none refused;
    the servos of SERVO_OUTPUT_RAW port 1 are not taken for motors."""
    svc, first_fix_s, start_s, rmse, n = fly(tmp_path, "ardupilot", "4.6", gps_rate_hz=5.0)
    ingest = svc.ingest
    print(f"\nrepeated {dict(ingest.repeated)}, accepted {ingest.accepted['GPS_RAW_INT']} fixes, "
          f"rejections {dict(ingest.rejections)}")
    assert ingest.repeated["gps"] == pytest.approx(ingest.accepted["GPS_RAW_INT"], rel=0.1)
    assert not any(k.startswith("gps") for k in ingest.rejections)
    assert not ingest.rejections.get("motor_out_of_range")
    assert ingest.accepted["SERVO_OUTPUT_RAW"] == pytest.approx(50 * FLIGHT_S, rel=0.05)
    assert svc.estimator is not None and start_s - first_fix_s <= 3.0


def test_auto_estimates_the_accelerometer_offset_only_where_the_imu_is_not_bias_corrected(tmp_path):
    """``estimate_accel_bias = "auto"``: on for ArduPilot's RAW_IMU, off for PX4's HIGHRES_IMU. On ArduPilot's
    IMU with its offset not calibrated, it takes back part of what the offset costs, not all: on this flight
    the heading does not change, and a constant offset in x and y is then the same as a constant wind (and
    in z, as a thrust scale); only a calibration (companion calibrate, flights that turn) tells them apart."""
    rmse, valid_steps, events = {}, {}, {}
    for autopilot, firmware, auto in (("px4", "1.14", True), ("ardupilot", "4.5", True), ("ardupilot", "4.5", False)):
        svc, _, _, rmse[autopilot, auto], valid_steps[autopilot, auto] = fly(
            tmp_path / f"{autopilot}{auto}", autopilot, firmware, auto_bias=auto, calibrated=False,
            imu_filter_hz=20.0 if autopilot != "px4" else 0.0)
        events[autopilot, auto] = svc.events
        assert svc.estimator.mean.layout.accel_bias == (auto and autopilot == "ardupilot")
        assert any("accelerometer offset estimated" in e for e in svc.events) == (auto and autopilot == "ardupilot")
    # with the offset neither calibrated nor estimated, the wind's sigma carries the offset's prior
    # (estimation.model_error) and the wind is never vouched for, the reason said (issue 37)
    assert valid_steps["ardupilot", False] == 0
    assert any("not valid yet" in e and "accelerometer offset" in e for e in events["ardupilot", False])
    _, _, _, calibrated, _ = fly(tmp_path / "calibrated", "ardupilot", "4.5", imu_filter_hz=20.0)
    print(f"\nArduPilot 4.5, its offset {ARDUPILOT_ACCEL_BIAS_MPS2} m/s^2 not calibrated: RMSE "
          f"{np.round(rmse['ardupilot', False], 3)}, with estimate_accel_bias = auto "
          f"{np.round(rmse['ardupilot', True], 3)}; "
          f"calibrated {np.round(calibrated, 3)}; PX4 1.14 with auto {np.round(rmse['px4', True], 3)} (case 3, seed 3)")
    assert valid_steps["ardupilot", True] > 0 and np.all(calibrated < rmse["ardupilot", True])


def test_ardupilot_filters_its_imu_and_the_delay_can_be_taken_out(tmp_path):
    """The SITL's ArduPilot low-passes its IMU at 20 Hz (INS_ACCEL_FILTER); with [link] imu_filter_hz = 20
    the service takes the filter's delay out of the sample times. Both within the target here; printed
    (over UDP only the second is: tests/test_profiles_udp.py)."""
    _, _, _, ideal_rmse, _ = ideal(tmp_path, 4)
    rmse = {}
    for f in (0.0, 20.0):
        _, _, _, rmse[f], _ = fly(tmp_path / f"lp{f:g}", "ardupilot", "4.5", imu_filter_hz=f)
        assert np.all(rmse[f] <= 1.3 * ideal_rmse + 1e-3), (f, rmse[f], ideal_rmse)
    print(f"\nArduPilot 4.5, IMU low-passed at 20 Hz: RMSE {np.round(rmse[0.0], 3)} as stamped, "
          f"{np.round(rmse[20.0], 3)} with its delay taken out; PX4 1.14 {np.round(ideal_rmse, 3)}")


def test_px4_thins_its_streams_to_the_link_budget_and_the_service_names_it(tmp_path):
    """MAV_0_RATE = 8000 B/s, under the 21 kB/s the service asks for: PX4 keeps to it by leaving stream
    messages out; the service measures the rates and names MAV_n_RATE."""
    svc, _, _, _, _ = fly(tmp_path, "px4", "1.14", params={"MAV_0_RATE": 8000})
    h = svc.supervisor.health()
    print(f"\nMAV_0_RATE 8000: {h}")
    assert h["imu"]["state"] == "low" and h["imu"]["rate_hz"] < 100
    assert any(e.startswith("stream imu at") and "MAV_n_RATE" in e for e in svc.events)


SITL_ROTOR_K = 12.0 / (12000.0 * np.pi / 30.0) ** 2  # T_max at 12000 rpm (sitl_stub ROTOR_RPM_AT_THRUST_MAX)
SAG = {"motor_encoding": "dshot", "thrust_loss_per_s": 0.003, "thrust_coeff_n_s2": SITL_ROTOR_K}


def test_esc_telemetry_is_the_thrust_whatever_the_battery_does(tmp_path):
    """A battery that loses 0.3% of its thrust a second (9% over the flight), the motor model never told.
    From the outputs the wind is metres per second off, and the filter's thrust scale state takes back only
    part of it; from PX4's ESC_STATUS (rpm, T = k w^2) it is as good as from the outputs without sag."""
    runs = {"outputs": {}, "outputs, thrust scale estimated": {"estimator": {"estimate_thrust_scale": True}},
            "esc_rpm": {"thrust_source": "esc_rpm"}}
    rmse, svc = {}, {}
    for i, (name, kw) in enumerate(runs.items()):
        svc[name], _, _, rmse[name], _ = fly(tmp_path / str(i), "px4", "main", **SAG, **kw)
    _, _, _, no_sag, _ = fly(tmp_path / "nosag", "px4", "main", motor_encoding="dshot")
    print("\nbattery sag 0.3%/s, RMSE N E D: " + "; ".join(f"{n} {np.round(r, 3)}" for n, r in rmse.items())
          + f"; outputs without sag {np.round(no_sag, 3)}")
    esc = svc["esc_rpm"]
    assert esc.supervisor.health()["motors"]["message"] == "ESC_STATUS" and esc.ingest.accepted["ESC_STATUS"] > 1400
    assert np.all(rmse["esc_rpm"] <= 1.1 * no_sag + 1e-3)
    assert np.all(rmse["esc_rpm"] < rmse["outputs"])
    assert rmse["esc_rpm"][2] < rmse["outputs, thrust scale estimated"][2]


def test_esc_telemetry_from_an_ardupilot_octocopter_by_output_channel(tmp_path):
    """ArduPilot 4.6, eight rotors: ESC_TELEMETRY_1_TO_4 asked for, 1_TO_4 and 5_TO_8 sent together, each
    rotor's speed from its output channel's ESC."""
    svc, first_fix_s, start_s, rmse, n = fly(tmp_path, "ardupilot", "4.6", 8, thrust_source="esc_rpm",
                                             imu_filter_hz=20.0, **SAG)
    _, _, _, ideal_rmse, _ = ideal(tmp_path, 8)
    health = svc.supervisor.health()["motors"]
    print(f"\nArduPilot 4.6 octocopter from ESC telemetry, sag 0.3%/s: RMSE {np.round(rmse, 3)} against "
          f"{np.round(ideal_rmse, 3)} (PX4 1.14 outputs, no sag); motors {health}")
    assert health["message"] == "ESC_TELEMETRY_1_TO_4" and health["request"] == "accepted"
    assert svc.ingest.accepted["ESC_TELEMETRY_5_TO_8"] > 0.95 * 50 * FLIGHT_S
    assert start_s - first_fix_s <= 3.0
    assert np.all(rmse <= 1.3 * ideal_rmse + 1e-3)


def test_a_vehicle_without_esc_telemetry_falls_back_to_its_outputs(tmp_path):
    """PX4 1.14 on PWM ESCs: ESC_STATUS denied, the motors read from SERVO_OUTPUT_RAW, and said so (the outputs
    before the answer are not read: the wind within the profiles' target of PX4 1.14 asked for its outputs)."""
    svc, _, _, rmse, _ = fly(tmp_path, "px4", "1.14", thrust_source="esc_rpm", thrust_coeff_n_s2=SITL_ROTOR_K)
    _, _, _, ideal_rmse, _ = ideal(tmp_path, 4)
    health = svc.supervisor.health()["motors"]
    assert health["message"] == "SERVO_OUTPUT_RAW" and health["state"] == "ok"
    assert any("ESC_STATUS denied" in e for e in svc.events), svc.events
    print(f"\nPX4 1.14 PWM asked for ESC_STATUS: RMSE {np.round(rmse, 3)} against {np.round(ideal_rmse, 3)}")
    assert np.all(rmse <= 1.3 * ideal_rmse + 1e-3)


def test_a_configured_vehicle_sysid_still_takes_the_autopilots_profile(tmp_path):
    """Issue 25, point 4: with [link] vehicle_sysid set, the autopilot was learnt only while learning the system
    id, so ArduPilot 4.5 got the generic profile: no RAW_IMU fallback, no wind at all."""
    svc, _, start_s, rmse, n = fly(tmp_path, "ardupilot", "4.5", vehicle_sysid=1, imu_filter_hz=20.0)
    assert svc.supervisor.profile.name == "ardupilot"
    assert svc.supervisor.health()["imu"]["message"] == "RAW_IMU"
    assert start_s is not None and n > 0


def test_ardupilot_on_a_200_hz_loop_refuses_a_200_hz_imu_and_the_service_asks_slower(tmp_path):
    """Issue 25, point 7, on the SITL: ArduPilot with SCHED_LOOP_RATE = 200 DENIES 200 Hz (cap_message_interval);
    the service walked every IMU message to "missing" and had no wind. It asks at 140 Hz and estimates."""
    svc, _, start_s, rmse, n = fly(tmp_path, "ardupilot", "4.6", params={"SCHED_LOOP_RATE": 200},
                                   imu_filter_hz=20.0)
    health = svc.supervisor.health()["imu"]
    assert health["state"] == "ok" and health["request"] == "accepted", health
    assert 120 < health["rate_hz"] < 150
    assert any("asked at 140 Hz" in e for e in svc.events)
    assert start_s is not None and n > 0


@pytest.mark.parametrize("firmware, order, message", [("1.14", "actuator", "SERVO_OUTPUT_RAW"),
                                                      ("main", "motor", "ESC_STATUS")])
def test_px4_esc_status_of_a_hexacopter_by_firmware_version(tmp_path, firmware, order, message):
    """Issue 25, point 9: the service asks PX4 for AUTOPILOT_VERSION and reads ESC_STATUS in output order before
    v1.17, motor order since; PX4 1.14's ESCs 5-6 repeat 1-4 (before v1.16), so its hexacopter's thrust comes
    from the outputs, said; PX4 main's from the ESCs."""
    sitl = replace(SITL_PROFILES[("px4", firmware)], esc_telemetry=True, motor_encoding="dshot")
    SITL_PROFILES[("px4", f"{firmware}-esc")] = sitl
    try:
        svc, first_fix_s, start_s, rmse, n = fly(tmp_path, "px4", f"{firmware}-esc", 6, thrust_source="esc_rpm",
                                                 motor_encoding="dshot", thrust_coeff_n_s2=SITL_ROTOR_K)
    finally:
        del SITL_PROFILES[("px4", f"{firmware}-esc")]
    _, _, _, ideal_rmse, _ = ideal(tmp_path, 6)
    health = svc.supervisor.health()["motors"]
    print(f"\nPX4 {firmware} hexacopter with ESC telemetry: ESC_STATUS in {svc.ingest.esc_status_order} order, "
          f"motors from {health['message']}, RMSE {np.round(rmse, 3)} against {np.round(ideal_rmse, 3)}")
    assert svc.ingest.esc_status_order == order and health["message"] == message and health["state"] == "ok"
    assert any(e.startswith("PX4 ") and "ESC_STATUS read in" in e for e in svc.events), svc.events
    assert (svc.ingest.rejections["esc_batch_repeated"] > 0) == (firmware == "1.14")
    assert n > 0 and np.all(rmse <= 1.3 * ideal_rmse + 1e-3)
