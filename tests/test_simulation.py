"""Simulator: reproducibility, sensor statistics and schedules, scenario files."""

import numpy as np
import pytest

from companion.config_tables import ConfigError, parse_toml
from companion.model.dynamics import RigidBodyModel
from sitl_stub.scenario import load_scenario, scenario_from_table, shipped_scenarios
from sitl_stub.sensors import GpsSpec, MotorSpec, NormalDraws
from sitl_stub.simulation import Simulation, fly


def short(name, **changes):
    sc = load_scenario(name)
    return sc.copy(duration_s=3.0, **changes)


def test_shipped_scenarios_load():
    names = shipped_scenarios()
    for n in ("case1", "case2", "case3", "ident-hover", "ident-line", "ident-lissajous"):
        assert n in names
    for n in names:
        sc = load_scenario(n)
        assert sc.name == n and sc.dt_s == 0.005


def test_paper_case_settings():
    c1, c2, c3 = (load_scenario(n) for n in ("case1", "case2", "case3"))
    np.testing.assert_array_equal(c1.wind.sample(7.0), [4.0, 5.0, 0.0])
    np.testing.assert_allclose(c3.wind.sample(3.75), [5.0, 4 * np.sin(np.pi), 4 * np.sin(np.pi)], atol=1e-12)
    np.testing.assert_allclose(c1.trajectory(1.0).pos_ned, [np.sin(1), np.sin(2), -1 + 0.2 * np.cos(2)])
    np.testing.assert_allclose(c2.trajectory(14.0).pos_ned, [1.0, 0.0, -1.0])
    np.testing.assert_allclose(c2.trajectory(0.0).pos_ned, [0.0, 0.0, 0.0])
    for c in (c1, c2, c3):
        np.testing.assert_array_equal(c.force_dist_ned_n, [0.5, 0.8, -1.0])
        np.testing.assert_array_equal(c.torque_dist_body_nm, [0.2, 1.0, -0.1])
        assert c.duration_s == 15.0


def test_same_seed_same_run_other_seed_other_noise():
    sc = short("case3")
    a, b, c = fly(sc, 5), fly(sc, 5), fly(sc, 6)
    np.testing.assert_array_equal(a.state, b.state)
    np.testing.assert_array_equal(a.imu_accel, b.imu_accel)
    np.testing.assert_array_equal(a.gps_pos_ned, b.gps_pos_ned)
    assert np.abs(a.imu_accel - c.imu_accel).max() > 0.1
    # the controller flies on truth, so noise does not change the trajectory
    np.testing.assert_array_equal(a.state, c.state)


def test_imu_noise_and_specific_force():
    rec = fly(short("case1"), 1)
    np.testing.assert_allclose((rec.imu_accel - rec.specific_force_true).std(axis=0), 0.097, rtol=0.05)
    np.testing.assert_allclose((rec.imu_gyro - rec.rate_body[1:]).std(axis=0), 0.009, rtol=0.05)
    # the IMU truth is the model's specific force at the sample, with the thrust that acted over
    # the step before it (the left limit)
    model = RigidBodyModel(load_scenario("case1").airframe)
    expected = model.specific_force_body(rec.state[1:], rec.thrust_n, rec.wind_ned[1:], rec.force_dist_ned)
    np.testing.assert_allclose(rec.specific_force_true, expected, atol=1e-12)


def test_gps_rate_latency_and_noise():
    sc = short("case1", gps=GpsSpec(rate_hz=10.0, latency_s=0.1, pos_noise_m=0.5, alt_noise_m=0.8))
    rec = fly(sc, 2)
    assert len(rec.gps_t_sample_s) == 29  # fixes at 0.1 .. 3.0 s; the last arrives after the run
    np.testing.assert_allclose(np.diff(rec.gps_t_sample_s), 0.1, atol=1e-9)
    np.testing.assert_allclose(rec.gps_t_arrival_s - rec.gps_t_sample_s, 0.1, atol=1e-9)
    k = np.rint(rec.gps_t_sample_s / rec.dt_s).astype(int)
    err = rec.gps_pos_ned - rec.pos_ned[k]
    assert 0.3 < err[:, 0].std() < 0.7 and 0.5 < err[:, 2].std() < 1.1


def test_gps_gauss_markov_bias():
    sc = short("case2", gps=GpsSpec(rate_hz=200.0, pos_noise_m=0.0, alt_noise_m=0.0, bias_sigma_m=1.0,
                                    bias_tau_s=1000.0))
    rec = fly(sc, 3)
    k = np.rint(rec.gps_t_sample_s / rec.dt_s).astype(int)
    err = rec.gps_pos_ned - rec.pos_ned[k]
    # a slowly varying offset, not white noise
    assert np.abs(err).max() > 0.05
    assert np.abs(np.diff(err, axis=0)).max() < 0.1


def test_motor_outputs_are_quantised_pwm_at_their_rate():
    sc = short("case3", motors=MotorSpec(rate_hz=50.0, realisation="pwm"))
    rec = fly(sc, 0)
    assert len(rec.motor_t_s) == 150
    np.testing.assert_allclose(np.diff(rec.motor_t_s), 0.02, atol=1e-9)
    assert np.all(rec.motor_pwm_us == np.rint(rec.motor_pwm_us))
    assert np.all((rec.motor_pwm_us >= 1000) & (rec.motor_pwm_us <= 2000))
    # with PWM realisation the plant flies exactly what the reported PWM gives
    motors = sc.airframe.motors
    k = np.rint(rec.motor_t_s / rec.dt_s).astype(int) - 1
    f, M = motors.pwm_to_wrench(rec.motor_pwm_us)
    np.testing.assert_allclose(f, rec.thrust_n[k], atol=1e-12)
    np.testing.assert_allclose(M, rec.moment_nm[k], atol=1e-12)


def test_stepping_interface_lets_a_caller_fly_on_its_own_state():
    """What an estimator-in-the-loop run does: the controller gets a state the caller chooses."""
    sc = load_scenario("case3").copy(duration_s=8.0)
    sim = Simulation(sc, 0)
    ctrl = sim.make_controller()
    offset = np.array([0.0, 0.0, 0.05])
    while not sim.done:
        x = sim.truth()
        biased = type(x)(x.pos_ned + offset, x.vel_ned, x.rot_body_to_ned, x.rate_body)
        out = ctrl.update(biased, sim.reference(), sim.dt)
        samples = sim.step(out.thrust_n, out.moment_body_nm)
        assert samples.accel_body_mps2.shape == (3,)
    rec = sim.record()
    # flying on a state 5 cm too low, the vehicle flies 5 cm higher than it does on truth
    on_truth = fly(sc, 0)
    late = rec.t_s > 5.0  # after the step response to the 5 cm jump at t = 0 has settled
    shift = (rec.pos_ned - on_truth.pos_ned)[late]
    np.testing.assert_allclose(shift.mean(axis=0), [0.0, 0.0, -0.05], atol=0.003)


@pytest.mark.parametrize(
    "text, key",
    [
        ("duration_s = 5\n", "trajectory"),
        ("[trajectory]\nkind = 'spiral'\n", "trajectory.kind"),
        ("[trajectory]\nkind = 'lissajous'\namplitude_m = [1, 1]\nangular_rate_rps = [1, 2, 2]\n",
         "trajectory.amplitude_m"),
        ("[trajectory]\nkind = 'figure_eight'\nhalf_width_m = 3\nmean_speed_mps = -1\n",
         "trajectory.mean_speed_mps"),
        ("speed = 3\n[trajectory]\nkind = 'figure_eight'\nhalf_width_m = 3\nmean_speed_mps = 1\n", "speed"),
        ("[trajectory]\nkind = 'figure_eight'\nhalf_width_m = 3\nmean_speed_mps = 1\n"
         "[wind.dryden]\nsigma_mps = -1\n", "wind.dryden.sigma_mps"),
        ("[trajectory]\nkind = 'figure_eight'\nhalf_width_m = 3\nmean_speed_mps = 1\n"
         "[sensors.gps]\nrate_hz = 400\n", "sensors"),
        ("[trajectory]\nkind = 'figure_eight'\nhalf_width_m = 3\nmean_speed_mps = 1\n"
         "[sensors.motors]\nrealisation = 'magic'\n", "sensors.motors.realisation"),
        ("[trajectory]\nkind = 'figure_eight'\nhalf_width_m = 3\nmean_speed_mps = 1\n"
         "[airframe]\nmass_kg = -2\n", "airframe.mass_kg"),
    ],
)
def test_bad_scenarios_are_rejected_naming_the_key(text, key):
    with pytest.raises(ConfigError) as info:
        scenario_from_table(parse_toml(text), "test.toml")
    assert str(info.value).startswith(f"test.toml: {key}"), str(info.value)


def test_unknown_scenario_name_lists_the_shipped_ones():
    with pytest.raises(ConfigError, match="case1"):
        load_scenario("no-such-scenario")


def test_figure_eight_mean_speed():
    sc = scenario_from_table(parse_toml(
        "duration_s = 20\n[trajectory]\nkind = 'figure_eight'\nhalf_width_m = 4\nmean_speed_mps = 3\n"
        "altitude_m = 10\n"))
    t = np.linspace(0, 20, 20001)
    speed = np.array([np.linalg.norm(sc.trajectory(ti).vel_ned) for ti in t])
    assert speed.mean() == pytest.approx(3.0, rel=0.02)
    assert sc.trajectory(1.0).pos_ned[2] == -10.0


def test_normal_draws_a_block_at_a_time_are_the_generators_draws_one_at_a_time():
    """The SITL's per-step noise (IMU, vibration, navigation errors) is drawn in blocks: the same numbers, in the
    same order, as a draw per step, across blocks and whatever the block's size."""
    for width, block in ((6, 200), (9, 7), (3, 1)):
        one_at_a_time = np.random.default_rng([5, width])
        draws = NormalDraws(np.random.default_rng([5, width]), width, block)
        for _ in range(450):
            assert draws.next() == one_at_a_time.standard_normal(width).tolist()
