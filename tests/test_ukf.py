"""The production filter: retraction, gates, reset, health, delayed fusion, accuracy, smoother."""

import json

import numpy as np
import pytest

from companion.estimation.nav_models import NavNoise
from companion.estimation.nav_state import NavLayout, NavState
from companion.estimation.ukf import UkfConfig, WindUKF
from companion.experiments.closed_loop import fly_with_estimator, pool_wind, wind_error_sums
from companion.experiments.paper import nees_band, realistic, ukf_config
from companion.model import so3
from companion.model.airframe import Airframe
from companion.model.measurements import GpsMeasurement, ImuMeasurement
from companion.model.state import RigidBodyState
from sitl_stub.scenario import load_scenario
from sitl_stub.simulation import fly

PAPER_UKF_CASE3 = np.array([0.6694, 0.4964, 1.2463])


@pytest.mark.parametrize("layout", [NavLayout(True, False), NavLayout(False, False), NavLayout(True, True),
                                    NavLayout(False, True)])
def test_retraction_contract(layout):
    rng = np.random.default_rng(0)
    for _ in range(20):
        x = NavState(rng.normal(size=3), rng.normal(size=3), so3.exp(rng.normal(size=3)), rng.normal(size=3),
                     rng.normal(size=3), rng.normal(size=3), layout)
        dx = rng.normal(size=layout.dof)
        dx[6:9] *= 0.5
        np.testing.assert_allclose(x.plus(dx).minus(x), dx, atol=1e-10)
        # batch forms agree with the single ones
        dxs = rng.normal(size=(5, layout.dof)) * 0.3
        vec, rot = x.plus_batch(dxs)
        np.testing.assert_allclose(x.minus_batch(vec, rot), dxs, atol=1e-10)
        for i in range(5):
            y = x.plus(dxs[i])
            np.testing.assert_allclose(rot[i], y.rot_body_to_ned, atol=1e-12)
            np.testing.assert_allclose(vec[i], y.vector(), atol=1e-12)


def recorded(name="case3", seed=0, duration=6.0, **changes):
    sc = load_scenario(name).copy(duration_s=duration, **changes)
    return sc, fly(sc, seed)


def replay(est, rec, k_from=0, k_to=None, gps_hook=None):
    """Feed a recorded flight to the estimator, step by step (GPS at its arrival step)."""
    k_to = len(rec.imu_accel) if k_to is None else k_to
    arrivals = np.rint(rec.gps_t_arrival_s / rec.dt_s).astype(int)
    for k in range(k_from, k_to):
        est.set_inputs(rec.thrust_n[k], rec.moment_nm[k], rec.dt_s)
        est.update(ImuMeasurement(rec.t_s[k + 1], rec.imu_accel[k], rec.imu_gyro[k]))
        for i in np.flatnonzero(arrivals == k + 1):
            fix = GpsMeasurement(rec.gps_t_sample_s[i], rec.gps_pos_ned[i].copy())
            if gps_hook is not None:
                fix = gps_hook(fix)
            est.update(fix)


def make(sc, rec, config=None, **kw):
    return WindUKF(sc.airframe, RigidBodyState.from_array(rec.state[0]), config or UkfConfig(),
                   force_dist_ned_n=sc.force_dist_ned_n, **kw)


def test_a_20_sigma_gps_outlier_is_rejected_and_counted():
    sc, rec = recorded()
    est = make(sc, rec)
    replay(est, rec, 0, 600)
    before = est.mean.pos_ned.copy()
    sigma = np.sqrt(est.cov[0, 0] + 0.1**2)
    t = rec.t_s[600]
    est.update(GpsMeasurement(t, before + np.array([20 * sigma, 0.0, 0.0])))
    assert est.counters["gps_gate"] == 1
    np.testing.assert_array_equal(est.mean.pos_ned, before)  # the outlier moved nothing
    # a fix near the truth at the same instant is still accepted
    est.update(GpsMeasurement(t, rec.pos_ned[600].copy()))
    assert est.counters["gps_gate"] == 1 and est.last_nis["gps"] < 16


def test_forced_divergence_resets_cleanly_and_recovers():
    sc, rec = recorded(duration=12.0)
    est = make(sc, rec)
    replay(est, rec, 0, 400)
    est.mean.pos_ned += np.array([30.0, -20.0, 5.0])  # force the state far off
    est.cov *= 1e-4  # and make the filter sure of it
    replay(est, rec, 400, 800)
    assert est.counters["reset_divergence"] >= 1
    assert np.linalg.norm(est.mean.pos_ned - rec.pos_ned[800]) < 0.5
    assert not est.wind_valid or est.t_s - est.t_reset_s >= est.config.settle_time_s
    replay(est, rec, 800, len(rec.imu_accel))
    assert est.wind_valid
    assert np.all(np.abs(est.mean.wind_ned - rec.wind_ned[-1]) < 1.0)


def test_bad_inputs_are_counted_not_fused():
    sc, rec = recorded(duration=2.0)
    est = make(sc, rec)
    replay(est, rec, 0, 100)
    mean = est.mean.copy()
    est.update(ImuMeasurement(rec.t_s[101], np.array([np.nan, 0, -9.8]), np.zeros(3)))
    est.update(ImuMeasurement(rec.t_s[50], rec.imu_accel[100], rec.imu_gyro[100]))  # time going back
    est.update(GpsMeasurement(rec.t_s[100], np.array([np.inf, 0, 0])))
    est.update(GpsMeasurement(rec.t_s[10], rec.pos_ned[10]))  # older than the filter: stale
    assert est.counters["imu_nonfinite"] == 1 and est.counters["imu_not_newer"] == 1
    assert est.counters["gps_nonfinite"] == 1 and est.counters["gps_stale"] == 1
    np.testing.assert_array_equal(est.mean.pos_ned, mean.pos_ned)


def test_wind_valid_only_after_settling_and_with_fresh_gps():
    sc, rec = recorded(duration=8.0)
    est = make(sc, rec)
    replay(est, rec, 0, 200)
    assert not est.wind_valid  # 1 s in: still settling
    replay(est, rec, 200, 1000)
    assert est.wind_valid
    for k in range(1000, 1500):  # 2.5 s of IMU with no GPS
        est.set_inputs(rec.thrust_n[k], rec.moment_nm[k], rec.dt_s)
        est.update(ImuMeasurement(rec.t_s[k + 1], rec.imu_accel[k], rec.imu_gyro[k]))
    assert not est.wind_valid


def test_delayed_gps_is_fused_at_its_own_time():
    """100 ms latency, 120 ms horizon: no fix is stale and the filter runs 120 ms behind."""
    from sitl_stub.sensors import GpsSpec

    sc, rec = recorded(duration=4.0, gps=GpsSpec(rate_hz=10.0, latency_s=0.1))
    est = make(sc, rec, UkfConfig(fusion_horizon_s=0.12))
    replay(est, rec)
    assert est.counters["gps_stale"] == 0
    assert est.t_s == pytest.approx(rec.t_s[-1] - 0.12, abs=0.006)
    # without the horizon, every fix arrives too late to be fused at its own time
    late = make(sc, rec, UkfConfig(fusion_horizon_s=0.0))
    replay(late, rec)
    assert late.counters["gps_stale"] == len(rec.gps_t_sample_s)


def test_case3_realistic_accuracy_one_seed():
    """Case 3, realistic block (GPS 10 Hz + 100 ms latency, PWM 50 Hz, controller on truth), seed 0.

    Bound: 0.9 x the paper's UKF figure on every axis, the issue's target for the 20-seed figure.
    Measured on this seed: about [0.28, 0.34, 0.52] m/s against [0.60, 0.45, 1.12].
    """
    sc = realistic(load_scenario("case3"))
    run = fly_with_estimator(sc, 0, lambda s, x0: WindUKF(s.airframe, x0, ukf_config(True),
                                                          force_dist_ned_n=s.force_dist_ned_n),
                             controller_on_truth=True, thrust_from="motors")
    rmse = np.array(pool_wind([wind_error_sums(run, (1.0, 15.0))])["wind_rmse"])
    assert np.all(rmse <= 0.9 * PAPER_UKF_CASE3), rmse


def test_smoother_beats_the_filter():
    sc = load_scenario("case3").copy(duration_s=8.0)
    run = fly_with_estimator(sc, 1, lambda s, x0: WindUKF(s.airframe, x0, ukf_config(),
                                                          force_dist_ned_n=s.force_dist_ned_n, record_history=True),
                             smooth=True)
    f = np.array(pool_wind([wind_error_sums(run, (1.0, 7.0))])["wind_rmse"])
    s = np.array(pool_wind([wind_error_sums(run.smoothed, (1.0, 7.0))])["wind_rmse"])
    assert np.all(s < 0.8 * f), (s, f)


def test_nees_band():
    lo, hi = nees_band(20)
    assert lo == pytest.approx(2.02, abs=0.01) and hi == pytest.approx(4.17, abs=0.01)


def test_companion_bench_json(tmp_path):
    from companion.cli import main

    out = tmp_path / "bench.json"
    assert main(["bench", "--duration", "1.5", "--json", str(out)]) == 0
    res = json.loads(out.read_text())
    for name in ("ukf", "paper-ukf", "paper-ekf"):
        assert res[name]["step_us"]["median"] > 0 and res[name]["gps_update_us"]["p99"] > 0
    if "filterpy-ukf" in res:
        assert res["speedup_vs_filterpy"] > 1.0


def test_identification_recovers_the_airframe():
    """Figure-eight at 4 m/s, windless, with linear drag and a 5% weaker motor than the prior says."""
    from companion.config_tables import parse_toml
    from companion.estimation.identification import FlightData, identify_airframe, states_for_identification
    from companion.experiments.paper import _companion_thrust
    from sitl_stub.scenario import scenario_from_table

    sc = scenario_from_table(parse_toml("""
duration_s = 30.0
[trajectory]
kind = "figure_eight"
half_width_m = 6.0
mean_speed_mps = 4.0
[disturbance]
force_ned_n = [0.5, 0.8, -1.0]
torque_body_nm = [0.2, 1.0, -0.1]
[airframe.drag]
linear_kgps = [0.10, 0.12, 0.2]
[airframe.motors]
thrust_max_n = 11.4
[sensors.gps]
rate_hz = 10.0
[sensors.motors]
rate_hz = 50.0
realisation = "pwm"
"""))
    rec = fly(sc, 0)
    prior = Airframe()  # T_max 12 N, no linear drag
    thrust, moment = _companion_thrust(rec, sc.copy(airframe=prior), True)
    data = FlightData(rec.t_s[1:], rec.imu_accel, rec.imu_gyro, thrust, moment, rec.gps_t_sample_s, rec.gps_pos_ned)
    vel, rot = states_for_identification(data, prior, RigidBodyState.from_array(rec.state[0]))
    res = identify_airframe(data, vel, rot, prior)
    v, ok = res.values, res.identified
    assert ok["thrust_scale"] and v["thrust_scale"] == pytest.approx(0.95, rel=0.02)
    np.testing.assert_allclose(v["force_dist_ned_n"], [0.5, 0.8, -1.0], rtol=0.05)
    np.testing.assert_allclose(v["torque_dist_body_nm"], [0.2, 1.0, -0.1], rtol=0.05)
    np.testing.assert_allclose(v["drag_quadratic_m2"][:2], 0.03265, rtol=0.10)
    np.testing.assert_allclose(v["drag_linear_kgps"][:2], [0.10, 0.12], rtol=0.10)
    # a level flight does not excite the vertical quadratic drag: said, and the prior kept
    assert not ok["drag_quadratic_m2"][2] and v["drag_quadratic_m2"][2] == prior.drag_quadratic_m2[2]
    assert any("drag_quadratic_m2[z]" in m for m in res.messages)
    calibrated = res.airframe(prior)
    assert calibrated.motors.thrust_max_n == pytest.approx(11.4, rel=0.02)


def test_thrust_hold_variance_model():
    from companion.estimation.nav_models import NavNoise

    nz = NavNoise()
    assert nz.thrust_hold_var(0.0, 0.005) == 0.0  # a report of now: the paper's setting
    v10, v20 = nz.thrust_hold_var(0.010, 0.010), nz.thrust_hold_var(0.020, 0.020)
    assert v10 == pytest.approx(nz.thrust_hold_q_n2ps * 0.01 + (nz.thrust_hold_rate_nps * 0.01) ** 2)
    assert 0.0 < v10 < v20
    cap = nz.thrust_hold_max_std_n ** 2
    assert nz.thrust_hold_var(60.0, 60.0) == pytest.approx(cap)  # at most sigma_max
    # a held error is one error for every sample since the report: counted once per age / dt samples
    assert nz.thrust_hold_var(0.5, 0.005) == pytest.approx(100 * nz.thrust_hold_var(0.5, 0.5))
    # up to the age at which the model reaches sigma_max; no report at all is finite, the same
    q, r = nz.thrust_hold_q_n2ps, nz.thrust_hold_rate_nps
    a_max = next(a for a in np.arange(0.0, 10.0, 1e-4) if q * a + (r * a) ** 2 >= cap)
    assert nz.thrust_hold_var(5.0, 0.005) == pytest.approx(cap * a_max / 0.005, rel=1e-3)
    assert nz.thrust_hold_var(float("inf"), 0.005) == pytest.approx(nz.thrust_hold_var(5.0, 0.005))


def _hold_thrust(tell_age: bool):
    """Case 3 at 200 Hz; the motor reports stop at 8 s for 3 s and the filter holds the last thrust."""
    sc, rec = recorded(duration=16.0)
    est = make(sc, rec)
    k_hold, k_back = 1600, 2200
    arrivals = np.rint(rec.gps_t_arrival_s / rec.dt_s).astype(int)
    z_err, z_sigma = [], []
    for k in range(len(rec.imu_accel)):
        held = k_hold - 1 if k_hold <= k < k_back else k
        age = (k - held) * rec.dt_s if tell_age else 0.0
        est.set_inputs(rec.thrust_n[held], rec.moment_nm[held], rec.dt_s, thrust_age_s=age)
        est.update(ImuMeasurement(rec.t_s[k + 1], rec.imu_accel[k], rec.imu_gyro[k]))
        for i in np.flatnonzero(arrivals == k + 1):
            est.update(GpsMeasurement(rec.gps_t_sample_s[i], rec.gps_pos_ned[i].copy()))
        kt = int(round(est.t_s / rec.dt_s))
        z_err.append(est.mean.wind_ned[2] - rec.wind_ned[kt, 2])
        z_sigma.append(np.sqrt(est.wind_cov[2, 2]))
    return np.abs(np.array(z_err)) / np.array(z_sigma), est, k_hold, k_back


def test_a_held_thrust_of_known_age_keeps_the_vertical_wind_honest():
    """While the thrust is held (the motor stream gone), the vertical wind is unobservable: told the
    report's age, the filter's vertical sigma covers its error; not told, it is confidently wrong."""
    told, est, k_hold, k_back = _hold_thrust(True)
    assert np.max(told[k_hold:k_back]) < 3.0, np.max(told[k_hold:k_back])
    assert np.max(told[k_back + 400 :]) < 3.0  # and after the reports are back
    assert est.wind_valid
    blind, _, _, _ = _hold_thrust(False)
    assert np.max(blind[k_hold:k_back]) > 5.0  # the same flight without the age: the test can fail


def test_accelerometer_offset_and_thrust_scale_are_estimated():
    """A body-fixed specific-force offset (what PX4's bias correction leaves on the real logs, about -0.4
    m/s^2 in body y) and a motor model reading 15% too much thrust: without the two states the filter's
    wind is off by metres per second (the vertical most, a valid updraft that is not there); with them
    both are recovered and the wind is back to its usual error. Case 3 (paper setting), seed 0, 40 s."""
    from dataclasses import replace

    sc, rec = recorded("case3", seed=0, duration=40.0)
    bias, scale = np.array([0.05, -0.4, 0.15]), 1.15
    rec.imu_accel = rec.imu_accel + bias
    rec.thrust_n = rec.thrust_n * scale
    arrivals = np.rint(rec.gps_t_arrival_s / rec.dt_s).astype(int)
    rmse = {}
    for states in (False, True):
        est = make(sc, rec, replace(ukf_config(True), estimate_accel_bias=states, estimate_thrust_scale=states))
        err = []
        for k in range(len(rec.imu_accel)):
            est.set_inputs(rec.thrust_n[k], rec.moment_nm[k], rec.dt_s)
            est.update(ImuMeasurement(rec.t_s[k + 1], rec.imu_accel[k], rec.imu_gyro[k]))
            for i in np.flatnonzero(arrivals == k + 1):
                est.update(GpsMeasurement(rec.gps_t_sample_s[i], rec.gps_pos_ned[i].copy()))
            if rec.t_s[k + 1] > 20.0 and k % 20 == 0:
                err.append(est.mean.wind_ned - rec.wind_ned[int(round(est.t_s / rec.dt_s))])
        rmse[states] = np.sqrt(np.mean(np.square(err), axis=0))
        if states:
            assert np.all(np.abs(est.mean.accel_bias_body - bias) < 0.05), est.mean.accel_bias_body
            assert abs(est.mean.thrust_scale[0] - 1.0 / scale) < 0.01, est.mean.thrust_scale
            assert est.counters["reset"] == 0
    # measured: [2.5, 6.1, 17.3] without, [0.37, 0.41, 0.67] with
    assert np.all(rmse[False] > 2.0) and np.all(rmse[True] < [0.6, 0.6, 1.0]), rmse


def test_a_reset_restarts_from_the_gps_velocity_not_the_diverged_one():
    """The ArduPilot flight of the real logs reset 80 times in a row: each reset kept the diverged
    velocity. A reset now takes the receiver's horizontal velocity, the vertical rate of the fixes of the
    last second (a straight line through them), and the attitude and thrust scale its owner hints."""
    from sitl_stub.sensors import GpsSpec

    sc, rec = recorded(duration=6.0, gps=GpsSpec(rate_hz=10.0, pos_noise_m=0.0, alt_noise_m=0.0, vel_noise_mps=0.0))
    est = make(sc, rec)
    replay(est, rec, 0, 440)
    t_fix, z_fix = rec.gps_t_sample_s, rec.gps_pos_ned[:, 2]
    last = np.flatnonzero(t_fix <= est.t_s + 1e-9)[-1]
    window = (t_fix >= t_fix[last] - 1.0) & (t_fix <= t_fix[last])
    slope = np.polyfit(t_fix[window], z_fix[window], 1)[0]
    est.update(GpsMeasurement(t_fix[last] + 0.0001, rec.gps_pos_ned[last], np.r_[rec.gps_vel_ned[last][:2], np.nan]))
    est.mean.vel_ned += np.array([25.0, -30.0, 12.0])  # diverged
    R_hint = so3.exp(np.array([0.01, -0.02, 0.3]))
    est.reset_hint = lambda: {"rot_body_to_ned": R_hint}
    est.reset("divergence")
    assert np.allclose(est.mean.vel_ned[:2], rec.gps_vel_ned[last][:2], atol=1e-9)
    assert abs(est.mean.vel_ned[2] - slope) < 0.02  # the same line (one more fix, 0.1 ms on)
    assert abs(est.mean.vel_ned[2] - rec.vel_ned[int(round(t_fix[last] / rec.dt_s))][2]) < 0.3
    assert np.allclose(est.mean.rot_body_to_ned, R_hint)
    assert np.allclose(np.sqrt(np.diag(est.cov)[3:6]), 2.0)


def test_the_accelerometer_noise_is_measured_from_the_innovations():
    """AccelNoiseAdapter: innovations of 2 m/s^2 1-sigma (a real quad's vibration) on top of a predicted
    spread of 0.01 (m/s^2)^2 are measured as R = 4 within 10% after a few time constants, whatever it
    starts from; one 50-sigma outlier moves R by a few percent at most; the floor and ceiling hold."""
    from companion.estimation.nav_models import AccelNoiseAdapter

    rng = np.random.default_rng(4)
    for start in (None, [30.0, 30.0, 30.0]):
        ad = AccelNoiseAdapter(0.097, 6.0, 5.0)
        if start:
            ad.start_from(start)
        for _ in range(8000):  # 40 s at 200 Hz
            ad.update((rng.normal(size=3) * 2.0).tolist(), (0.01, 0.01, 0.01), 0.005)
        assert np.allclose(ad.var, 4.0, rtol=0.1), ad.var
    before = list(ad.var)
    ad.update([100.0, 100.0, 100.0], (0.01, 0.01, 0.01), 0.005)
    assert np.all(np.array(ad.var) < 1.04 * np.array(before))
    quiet = AccelNoiseAdapter(0.097, 6.0, 5.0)
    for _ in range(2000):
        quiet.update([0.0, 0.0, 0.0], (0.01, 0.01, 0.01), 0.005)
    assert quiet.var == [0.097**2] * 3
    loud = AccelNoiseAdapter(0.097, 6.0, 5.0)
    for _ in range(20000):
        loud.update((rng.normal(size=3) * 20.0).tolist(), (0.01, 0.01, 0.01), 0.005)
    assert np.all(np.array(loud.var) <= 36.0) and np.all(np.array(loud.var) > 0.95 * 36.0), loud.var


def test_an_older_sample_while_the_first_is_still_queued_is_refused():
    """Behind a fusion horizon the first sample waits in the queue; a sample older than it came through
    the not-newer check (which looked only at samples already run) and made a negative interval."""
    from dataclasses import replace

    sc, rec = recorded(duration=1.0)
    est = make(sc, rec, replace(UkfConfig(), fusion_horizon_s=0.12))
    est.update(ImuMeasurement(1.0, rec.imu_accel[0], rec.imu_gyro[0]))
    est.update(ImuMeasurement(0.99, rec.imu_accel[1], rec.imu_gyro[1]))
    assert est.counters["imu_not_newer"] == 1
    for k in range(1, 60):
        est.update(ImuMeasurement(1.0 + 0.005 * k, rec.imu_accel[k], rec.imu_gyro[k]))
    assert est._dt == pytest.approx(0.005) and est.t_s > 1.0 and est.counters["reset"] == 0


def test_a_fix_is_weighed_by_the_receivers_own_accuracy_when_it_is_worse():
    """GPS_RAW_INT h_acc and v_acc: a fix 4 m off that the receiver says is good to 5 m is fused with that
    noise (a small step), not gated out against the configured 0.1 m; one it says is good to 1 cm is
    weighed with the configured noise still (the floor)."""
    from dataclasses import replace

    sc, rec = recorded(duration=3.0)
    for std, fused in (((5.0, 8.0), True), ((0.01, 0.01), False)):
        est = make(sc, rec, replace(UkfConfig(), gate_gps_probability=0.9999))
        replay(est, rec, 0, 400)
        before = est.mean.pos_ned.copy()
        off = before + np.array([4.0, 0.0, 0.0])
        est.update(GpsMeasurement(est.t_s + 0.001, off, None, std))
        est.update(ImuMeasurement(rec.t_s[401], rec.imu_accel[400], rec.imu_gyro[400]))
        moved = est.mean.pos_ned[0] - before[0]
        if fused:  # NIS about 4^2 / 5^2: fused, and it barely moves the position
            assert est.counters["gps_gate"] == 0 and est.last_nis["gps"] < 1.0 and abs(moved) < 0.5, moved
        else:
            assert est.counters["gps_gate"] == 1, dict(est.counters)


def _replay_with_gaps(est, rec, lost, fix_std=None):
    """replay(), with the IMU samples whose index is in ``lost`` never arriving (lost datagrams)."""
    arrivals = np.rint(rec.gps_t_arrival_s / rec.dt_s).astype(int)
    for k in range(len(rec.imu_accel)):
        est.set_inputs(rec.thrust_n[k], rec.moment_nm[k], rec.dt_s)
        if k not in lost:
            est.update(ImuMeasurement(rec.t_s[k + 1], rec.imu_accel[k], rec.imu_gyro[k]))
        for i in np.flatnonzero(arrivals == k + 1):
            est.update(GpsMeasurement(rec.gps_t_sample_s[i], rec.gps_pos_ned[i].copy(), None, fix_std))


def test_a_fix_inside_an_interval_lengthened_by_lost_samples_is_fused_at_its_time():
    """Every fix is stamped inside a 60 ms gap of the IMU stream (12 samples lost around it): the interval
    is split at the fix, which is fused, not dropped as stale; the wind stays as good as without gaps."""
    from sitl_stub.sensors import GpsSpec

    sc, rec = recorded(duration=8.0, gps=GpsSpec(rate_hz=10.0, latency_s=0.1))
    k_fix = np.rint(rec.gps_t_sample_s / rec.dt_s).astype(int)
    lost = {int(k) + d for k in k_fix[2:] for d in range(-7, 5)}  # t_s[k + 1] is the sample after k
    est = make(sc, rec, UkfConfig(fusion_horizon_s=0.12))
    _replay_with_gaps(est, rec, lost)
    est.flush()
    fused = [f for (_, _, _, f) in est.gps_innovations]
    assert est.counters["gps_stale"] == 0 and est.counters["reset"] == 0
    assert est.counters["imu_interval_split"] == len(k_fix) - 2 and len(fused) == len(k_fix) and all(fused)
    whole = make(sc, rec, UkfConfig(fusion_horizon_s=0.12))
    replay(whole, rec)
    whole.flush()
    truth = rec.wind_ned[-1]
    err_gaps = np.linalg.norm(est.mean.wind_ned - truth)
    err_whole = np.linalg.norm(whole.mean.wind_ned - truth)
    assert err_gaps < max(2.0 * err_whole, 0.3), (err_gaps, err_whole)


def test_splitting_an_interval_adds_no_information():
    """A fix that says nothing (1 km 1-sigma) inside a gap splits the interval; the covariance after it is
    that of the unsplit interval (the interpolated point only propagates, it is not fused)."""
    from sitl_stub.sensors import GpsSpec

    sc, rec = recorded(duration=3.0, gps=GpsSpec(rate_hz=10.0, latency_s=0.0))
    k_fix = int(np.rint(rec.gps_t_sample_s[15] / rec.dt_s))
    lost = set(range(k_fix - 7, k_fix + 5))
    keep = [i for i in range(len(rec.gps_t_sample_s)) if i != 15]
    split, plain = make(sc, rec), make(sc, rec)
    for est, fixes in ((split, range(len(rec.gps_t_sample_s))), (plain, keep)):
        arrivals = np.rint(rec.gps_t_arrival_s / rec.dt_s).astype(int)
        for k in range(k_fix + 6):
            est.set_inputs(rec.thrust_n[k], rec.moment_nm[k], rec.dt_s)
            if k not in lost:
                est.update(ImuMeasurement(rec.t_s[k + 1], rec.imu_accel[k], rec.imu_gyro[k]))
            for i in np.flatnonzero(arrivals == k + 1):
                if i in fixes:
                    std = (1000.0, 1000.0) if i == 15 else None
                    est.update(GpsMeasurement(rec.gps_t_sample_s[i], rec.gps_pos_ned[i].copy(), None, std))
    assert split.counters["imu_interval_split"] == 1 and plain.counters["imu_interval_split"] == 0
    assert split.t_s == plain.t_s
    np.testing.assert_allclose(np.diag(split.cov), np.diag(plain.cov), rtol=0.01)
    np.testing.assert_allclose(split.mean.wind_ned, plain.mean.wind_ned, atol=0.02)


def test_the_accelerometer_update_keeps_a_positive_definite_factor_where_the_subtraction_loses_it():
    """Ill-conditioned priors (eigenvalues 1e-6..1e6) measured almost exactly: ``P- - Kh Kh^T`` comes out
    indefinite in many of them. The joint-factor update either refuses the sample or leaves a lower
    triangular factor with a positive diagonal, which the next interval's sigma points use as it is."""
    from scipy.linalg.lapack import dpotrf

    from companion.estimation.unscented import cholesky_inverse3

    sc, rec = recorded(duration=0.1)
    est = make(sc, rec)
    n = est.layout.dof
    rng = np.random.default_rng(1)
    indefinite_before = refused = kept = 0
    for _ in range(200):
        U, _ = np.linalg.qr(rng.normal(size=(n, n)))
        P = (U * 10.0 ** rng.uniform(-6, 6, n)) @ U.T
        P = 0.5 * (P + P.T)
        H = rng.normal(size=(3, n))
        Pxy, Pyy = P @ H.T, H @ P @ H.T
        Pyy = 0.5 * (Pyy + Pyy.T)
        r = (1e-10,) * 3
        L_inv = cholesky_inverse3(Pyy, *r)
        if L_inv is None:
            continue
        Kh_old = Pxy @ L_inv.T
        indefinite_before += dpotrf(P - Kh_old @ Kh_old.T, lower=1)[1] != 0
        Kh, P_post = est._condition(Pxy, Pyy, r, P.copy())
        if Kh is None:
            refused += 1
            continue
        kept += 1
        L = est._sqrt_cov(P_post) / est.weights.scale
        assert np.all(np.diag(L) > 0) and np.array_equal(L, np.tril(L)) and np.array_equal(P_post, P_post.T)
        np.testing.assert_allclose(L @ L.T, P_post, rtol=0, atol=1e-12 * np.abs(P_post).max())
        np.testing.assert_allclose(Kh, Kh_old, rtol=1e-6, atol=1e-9 * np.abs(Kh_old).max())
    assert indefinite_before >= 20 and kept >= 20 and refused >= 1, (indefinite_before, kept, refused)


def _ten_hz_flight(attitude_noise_rad: float, gyro_bias_rps=(0.0, 0.03, 0.0)):
    """The SITL's case 2 hover streamed at 10 Hz (every 20th sample) with a gyro bias, as a DJI or an
    ArduPilot at its default rates streams it: the attitude error over the flight (deg, max after 5 s)."""
    from companion.model.measurements import AttitudeMeasurement
    from companion.model.so3 import to_quaternion_wxyz

    sc, rec = recorded("case2", seed=1, duration=30.0)
    nz = NavNoise(gyro_noise_rps=0.05, autopilot_attitude_noise_rad=attitude_noise_rad)
    est = make(sc, rec, UkfConfig(noise=nz, compiled=False))
    arrivals = np.rint(rec.gps_t_arrival_s / rec.dt_s).astype(int)
    errs = []
    for k in range(0, len(rec.imu_accel), 20):
        est.set_inputs(rec.thrust_n[k], rec.moment_nm[k], rec.dt_s)
        est.update(ImuMeasurement(rec.t_s[k + 1], rec.imu_accel[k], rec.imu_gyro[k] + np.array(gyro_bias_rps)))
        truth = RigidBodyState.from_array(rec.state[k + 1]).rot_body_to_ned
        if attitude_noise_rad > 0:
            est.update(AttitudeMeasurement(rec.t_s[k + 1], np.asarray(to_quaternion_wxyz(truth))))
        for i in np.flatnonzero((arrivals > k - 19) & (arrivals <= k + 1)):
            est.update(GpsMeasurement(rec.gps_t_sample_s[i], rec.gps_pos_ned[i].copy()))
        if rec.t_s[k + 1] > 5.0:
            truth_now = RigidBodyState.from_array(rec.state[int(round(est.t_s / rec.dt_s))]).rot_body_to_ned
            errs.append(np.degrees(np.linalg.norm(so3.log(truth_now.T @ est.mean.rot_body_to_ned))))
    return max(errs), est


def test_at_ten_hertz_the_autopilots_attitude_keeps_the_filters():
    """A 10 Hz gyro with an offset cannot carry the attitude (on the mast flight's stream, integrated, it
    drifted 14 deg in 10 s); the autopilot's attitude, fused (autopilot_attitude_noise_rad), holds it."""
    fused, est = _ten_hz_flight(0.01)
    alone, _ = _ten_hz_flight(0.0)
    assert fused < 1.5, fused
    assert alone > 2.0 * fused, (alone, fused)
    assert est.counters["attitude_gate"] == 0
