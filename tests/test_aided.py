"""The autopilot-aided mode (issue 14, part 3): the autopilot's own velocity (LOCAL_POSITION_NED) read,
checked, requested and fused by the wind filter."""

import os
from dataclasses import replace

import numpy as np

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import common as mavlink  # noqa: E402

from companion.estimation.nav_models import NavNoise  # noqa: E402
from companion.estimation.ukf import UkfConfig, WindUKF  # noqa: E402
from companion.experiments.real_vehicle import Loopback  # noqa: E402
from companion.link.ingest import FrameParser, Ingest  # noqa: E402
from companion.model.measurements import GpsMeasurement, ImuMeasurement, VelocityMeasurement  # noqa: E402
from companion.model.motors import MotorModel  # noqa: E402
from companion.model.state import RigidBodyState  # noqa: E402
from companion.service.config import LinkConfig  # noqa: E402
from companion.service.supervision import StreamSupervisor  # noqa: E402
from sitl_stub.mavlink_vehicle import SitlVehicle  # noqa: E402
from sitl_stub.scenario import load_scenario  # noqa: E402
from sitl_stub.sensors import GpsSpec  # noqa: E402
from sitl_stub.simulation import fly  # noqa: E402


def _ingest(frames, src=(1, 1)):
    mav = mavlink.MAVLink(None, srcSystem=src[0], srcComponent=src[1])
    parser, ingest = FrameParser(), Ingest(MotorModel(), 1, 1)
    out = []
    for msg in frames:
        for m in parser.feed(bytes(msg.pack(mav))):
            out += ingest.handle(m)
    return out, ingest


def test_local_position_ned_gives_the_autopilots_velocity_and_bad_ones_are_refused():
    good = mavlink.MAVLink_local_position_ned_message(12_345, 10.0, 20.0, -5.0, 1.5, -2.0, 0.25)
    out, ingest = _ingest([good])
    vel = [x for x in out if isinstance(x, VelocityMeasurement)]
    assert len(vel) == 1 and vel[0].t_s == 12.345 and np.allclose(vel[0].vel_ned_mps, [1.5, -2.0, 0.25])
    bad = [mavlink.MAVLink_local_position_ned_message(12_400, 0, 0, 0, float("nan"), 0, 0),
           mavlink.MAVLink_local_position_ned_message(12_500, 0, 0, 0, 500.0, 0, 0)]
    out, ingest = _ingest([good, *bad])
    assert sum(isinstance(x, VelocityMeasurement) for x in out) == 1 and ingest.rejections["velocity_invalid"] == 2
    out, ingest = _ingest([good], src=(7, 1))  # another system's
    assert not out and ingest.rejections["wrong_source"] == 1


def test_the_velocity_is_requested_only_in_the_aided_mode():
    sent = []
    for rate in (0.0, 50.0):
        sent.clear()
        enc = mavlink.MAVLink(None, 250, 191)
        sup = StreamSupervisor(LinkConfig(), sent.append, enc, lambda *a: None, rate)
        sup.request_streams(1)
        for _ in range(20):  # one request at a time: each is sent once the one before is answered
            sup.on_ack(mavlink.MAVLink_command_ack_message(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL,
                                                           mavlink.MAV_RESULT_ACCEPTED, 0, 0, 250, 191))
        asked = {int(m.param1): m.param2 for m in sent if m.command == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL}
        lp = mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED
        assert (lp in asked) == (rate > 0) and (rate == 0 or asked[lp] == 1e6 / rate)


def test_the_sitl_vehicle_streams_its_own_velocity():
    link = Loopback(1)
    vehicle = SitlVehicle(load_scenario("case3"), 0, link)
    parser = FrameParser()
    got = []
    for _ in range(200):
        vehicle.step()
        for data in link.out:
            got += [(vehicle.sim.truth().vel_ned, m) for m in parser.feed(data) if m.get_type() == "LOCAL_POSITION_NED"]
        link.out.clear()
    assert 9 <= len(got) <= 11  # 10 Hz over 1 s
    for truth, m in got:  # the vehicle's estimate: truth plus its few cm/s of error
        assert np.allclose([m.vx, m.vy, m.vz], truth, atol=0.15)


_RECORDED: dict = {}


def _steps(**noise):
    """The filter over one recorded gusty figure eight (20 s, a 5 Hz receiver of 0.5 m), with the NavNoise
    settings ``noise``: (k, filter, record) after each IMU sample and the fixes due by it."""
    if not _RECORDED:
        sc = load_scenario("gusty-figure8").copy(duration_s=20.0, gps=GpsSpec(rate_hz=5.0, pos_noise_m=0.5,
                                                                               alt_noise_m=0.8, latency_s=0.0))
        _RECORDED["flight"] = (sc, fly(sc, 3))
    sc, rec = _RECORDED["flight"]
    est = WindUKF(sc.airframe, RigidBodyState.from_array(rec.state[0]),
                  UkfConfig(noise=replace(NavNoise(), gps_pos_noise_m=0.5, gps_alt_noise_m=0.8, **noise)))
    g = 0
    for k in range(len(rec.imu_accel)):
        est.set_inputs(rec.thrust_n[k], rec.moment_nm[k], rec.dt_s)
        est.update(ImuMeasurement(rec.t_s[k + 1], rec.imu_accel[k], rec.imu_gyro[k]))
        while g < len(rec.gps_t_sample_s) and rec.gps_t_sample_s[g] <= rec.t_s[k + 1] + 1e-9:
            est.update(GpsMeasurement(rec.gps_t_sample_s[g], rec.gps_pos_ned[g]))
            g += 1
        yield k, est, rec


def _flight(aided_sigma, outlier_at=None):
    rng = np.random.default_rng(0)
    err = []
    for k, est, rec in _steps(autopilot_velocity_noise_mps=aided_sigma):
        if aided_sigma > 0 and k % 20 == 19:  # 10 Hz, the autopilot's estimate good to 0.05 m/s
            v = rec.vel_ned[k + 1] + 0.05 * rng.standard_normal(3)
            if outlier_at is not None and k == outlier_at:
                v = v + np.array([20.0, 0.0, 0.0])
            est.update(VelocityMeasurement(rec.t_s[k + 1], v))
        if rec.t_s[k + 1] > 5.0:
            err.append(est.mean.vel_ned - rec.vel_ned[k + 1])
    return est, np.sqrt(np.mean(np.square(err), axis=0))


def test_the_autopilots_velocity_makes_the_filters_velocity_better_and_an_outlier_is_gated():
    """A 5 Hz, 0.5 m receiver alone against the same with the autopilot's 10 Hz velocity fused (0.2 m/s
    1-sigma, the example config's): the velocity error falls; a 20 m/s outlier is refused and counted."""
    _, alone = _flight(0.0)
    aided, with_velocity = _flight(0.2, outlier_at=1999)
    assert np.all(with_velocity < 0.7 * alone), (alone, with_velocity)
    assert aided.counters["velocity_gate"] == 1 and aided.counters["reset"] == 0


def _correlated_flight(correlation_s):
    """The autopilot's velocity at 50 Hz with a 3 s-correlated 0.2 m/s error (its own estimate of the same
    GPS: issue 24), fused with ``autopilot_velocity_correlation_s = correlation_s``; the filter's velocity
    NEES per axis (the mean of err^2 / P) after 5 s."""
    rng = np.random.default_rng(1)
    phi = np.exp(-0.02 / 3.0)  # 50 Hz samples, 3 s correlation
    e = 0.2 * rng.standard_normal(3)
    nees = []
    for k, est, rec in _steps(autopilot_velocity_noise_mps=0.2, autopilot_velocity_correlation_s=correlation_s):
        if k % 4 == 3:
            e = phi * e + 0.2 * np.sqrt(1.0 - phi * phi) * rng.standard_normal(3)
            est.update(VelocityMeasurement(rec.t_s[k + 1], rec.vel_ned[k + 1] + e))
        if rec.t_s[k + 1] > 5.0:
            err = est.mean.vel_ned - rec.vel_ned[k + 1]
            nees.append(err * err / np.diag(est.space.cov_to_filter(est.cov))[est.space.index("vel")])
    return est, np.mean(nees, axis=0)


def test_a_correlated_autopilot_velocity_fused_as_white_is_overconfident_and_its_correlation_cures_it():
    """Fused as white at 50 Hz, the autopilot's 3 s-correlated error makes the filter believe its velocity
    many times too much (NEES far above 1); with its correlation time the NEES is of order one."""
    _, white = _correlated_flight(0.0)
    modelled_est, modelled = _correlated_flight(3.0)
    assert white.mean() > 10.0 and white.max() > 30.0, white  # measured 4.3, 12.5, 50.5
    assert np.all(modelled < 2.0), modelled  # measured 0.44, 0.53, 0.18
    assert modelled_est.counters["velocity_fused"] > 0 and modelled_est.counters["reset"] == 0


def test_the_sitl_vehicles_navigation_state_is_the_truth_plus_its_gauss_markov_errors():
    """What the vehicle flies on (and streams as LOCAL_POSITION_NED): the truth plus first-order Gauss-Markov
    errors, ``e+ = phi e + sqrt(1 - phi^2) sigma n`` from the vehicle's own generator, the attitude's on the
    right; held to the numpy form, step by step, over more than one block of draws."""
    from companion.model import so3

    scenario = load_scenario("case3")
    vehicle = SitlVehicle(scenario, 4, Loopback(1))
    rng = np.random.default_rng([4, 0x5A7E])
    e = scenario.nav_error
    phi = np.exp(-vehicle.sim.dt / e.tau_s)
    gain = np.repeat([e.pos_m, e.vel_mps, e.att_rad], 3) * np.sqrt(1 - phi * phi)
    err = np.zeros(9)
    assert np.all(gain > 0)
    for _ in range(450):
        truth = vehicle.sim.truth()
        vehicle.step()
        err = phi * err + gain * rng.standard_normal(9)
        nav = vehicle._last_nav
        np.testing.assert_allclose(nav.pos_ned, truth.pos_ned + err[0:3], rtol=0, atol=1e-12)
        np.testing.assert_allclose(nav.vel_ned, truth.vel_ned + err[3:6], rtol=0, atol=1e-12)
        np.testing.assert_allclose(nav.rot_body_to_ned, truth.rot_body_to_ned @ so3.exp(err[6:9]), rtol=0, atol=1e-15)
        np.testing.assert_array_equal(nav.rate_body, truth.rate_body)
