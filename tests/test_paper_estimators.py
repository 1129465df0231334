"""paper-ukf, paper-ekf, the oracle, the drag inversion and the post-filter (issue 3)."""

import json

import numpy as np
import pytest

from companion.cli import main
from companion.estimation.drag_inversion import air_velocity_from_drag, wind_from_accelerometer
from companion.estimation.paper_ekf import PaperEKF, paper_jacobians
from companion.estimation.paper_ukf import PaperUKF
from companion.estimation.postfilter import CausalButterworth, causal_lowpass, zero_phase_lowpass
from companion.experiments.closed_loop import fly_with_estimator, fly_with_oracle, window_mask
from companion.model import so3
from companion.model.airframe import Airframe
from companion.model.dynamics import RigidBodyModel, pack_state
from sitl_stub.scenario import load_scenario
from sitl_stub.sensors import GpsSpec, ImuSpec


def error_rates(model, state, f, M, wind, d):
    """Error-state rates [dx', dv', eta', dOmega', dv_w'] of the perturbation d = [dx, dv, eta, dOmega,
    dv_w] with R_p = R exp(eta), from the nonlinear model (for finite differences)."""
    x, v, R, w = state[0:3], state[3:6], state[6:15].reshape(3, 3), state[15:18]
    E = so3.exp(d[6:9])
    pert = pack_state(x + d[0:3], v + d[3:6], R @ E, w + d[9:12])
    nom = pack_state(x, v, R, w)
    dp = model.derivative(pert, f, M, wind + d[12:15])[0]
    dn = model.derivative(nom, f, M, wind)[0]
    E_dot = E @ so3.hat(w + d[9:12]) - so3.hat(w) @ E  # from R_p' = R_p hat(Omega_p)
    return np.concatenate([dp[0:3] - dn[0:3], dp[3:6] - dn[3:6], so3.vee(0.5 * (E_dot - E_dot.T)),
                           dp[15:18] - dn[15:18], np.zeros(3)])


def finite_difference_F(model, state, f, M, wind, eps=1e-6):
    F = np.zeros((15, 15))
    for i in range(15):
        d = np.zeros(15)
        d[i] = eps
        plus, minus = error_rates(model, state, f, M, wind, d), error_rates(model, state, f, M, wind, -d)
        F[:, i] = (plus - minus) / (2 * eps)
    return F


@pytest.fixture
def airframe():
    return Airframe(inertia_kgm2=np.array([[0.02, 0.002, 0.0], [0.002, 0.025, 0.0], [0.0, 0.0, 0.04]]))


def test_ekf_jacobian_matches_finite_differences_level_and_windless(airframe):
    """At R = I and zero wind, with drag, every block the paper keeps is exact, F1 included.

    The printed F drops the drag's dependence on the attitude and on the wind (paper-notes item 2):
    those entries of the velocity row are what differ, and nothing else does.
    """
    model = RigidBodyModel(airframe)
    v, w = np.array([2.0, -1.5, 0.7]), np.array([0.4, -0.3, 0.9])
    state = pack_state([1.0, 2.0, -3.0], v, np.eye(3), w)[0]
    Ft, _ = paper_jacobians(model, np.eye(3), v, w, 21.0)
    fd = finite_difference_F(model, state, 21.0, np.zeros(3), np.zeros(3))
    dropped = np.zeros((15, 15), dtype=bool)
    dropped[3:6, 6:9] = True  # drag through R^T in v_r
    dropped[3:6, 12:15] = True  # drag through v_w
    np.testing.assert_allclose(Ft[~dropped], fd[~dropped], atol=1e-7)
    np.testing.assert_allclose(Ft[3:6, 3:6], fd[3:6, 3:6], atol=1e-7)  # F1 itself
    assert np.abs(fd[3:6, 12:15]).max() > 1e-3  # the dropped terms are real, not zero


def test_ekf_jacobian_matches_finite_differences_at_any_attitude_without_drag(airframe):
    """Away from R = I the printed F1 drops the drag's dependence on R; with drag off, F_t is exact."""
    model = RigidBodyModel(airframe.with_changes(drag_quadratic_m2=np.zeros(3)))
    R = so3.exp(np.array([0.3, -0.5, 1.2]))
    v, w = np.array([2.0, -1.5, 0.7]), np.array([0.4, -0.3, 0.9])
    state = pack_state([1.0, 2.0, -3.0], v, R, w)[0]
    Ft, _ = paper_jacobians(model, R, v, w, 21.0)
    fd = finite_difference_F(model, state, 21.0, np.array([0.1, 0, 0]), np.zeros(3))
    np.testing.assert_allclose(Ft, fd, atol=1e-7)


def test_ekf_input_jacobian():
    model = RigidBodyModel(Airframe())
    _, G = paper_jacobians(model, np.eye(3), np.ones(3), np.zeros(3), 20.0)
    np.testing.assert_allclose(G[3:6, 0:3], np.eye(3) / 2.0)
    np.testing.assert_allclose(G[9:12, 3:6], np.linalg.inv(Airframe().inertia_kgm2))
    assert np.count_nonzero(G) == 6


@pytest.mark.parametrize("k_lin", [np.zeros(3), np.array([0.2, 0.15, 0.4])])
def test_drag_inversion_recovers_the_wind(k_lin):
    af = Airframe(drag_linear_kgps=k_lin)
    model = RigidBodyModel(af)
    rng = np.random.default_rng(0)
    d1 = np.array([0.5, 0.8, -1.0])
    for _ in range(30):
        R = so3.exp(rng.normal(size=3) * 0.4)
        v, wind, f = rng.normal(size=3) * 3, rng.normal(size=3) * 5, rng.uniform(10, 30)
        a = model.specific_force_body(pack_state(np.zeros(3), v, R, np.zeros(3)), f, wind, d1)[0]
        np.testing.assert_allclose(wind_from_accelerometer(model, a, f, R, v, d1), wind, atol=1e-8)
    np.testing.assert_array_equal(air_velocity_from_drag(np.zeros(3), model.half_rho_cd, k_lin), 0.0)


def noiseless(name):
    sc = load_scenario(name)
    return sc.copy(imu=ImuSpec(accel_noise_mps2=0.0, gyro_noise_rps=0.0),
                   gps=GpsSpec(rate_hz=200.0, pos_noise_m=0.0, alt_noise_m=0.0, vel_noise_mps=0.0))


@pytest.mark.parametrize("cls", [PaperUKF, PaperEKF])
def test_noise_off_estimators_converge_to_the_true_wind_in_case1(cls):
    sc = noiseless("case1")
    run = fly_with_estimator(sc, 0, lambda s, x0: cls(s.airframe, x0, force_dist_ned_n=s.force_dist_ned_n,
                                                      torque_dist_body_nm=s.torque_dist_body_nm))
    m = window_mask(run.t_s, (2.0, 15.0))
    err = np.abs(run.wind_est - run.wind_true)[m]
    # measured: max error under 0.03 m/s on every axis for both filters
    assert err.max() < 0.1, err.max(axis=0)
    rot = run.state_est[-1, 6:15].reshape(3, 3)
    np.testing.assert_allclose(rot.T @ rot, np.eye(3), atol=1e-12)


def test_noise_off_oracle_converges():
    run = fly_with_oracle(noiseless("case1"), 0)
    m = window_mask(run.t_s, (2.0, 15.0))
    assert np.abs(run.wind_est - run.wind_true)[m].max() < 0.05


@pytest.mark.parametrize("cls", [PaperUKF, PaperEKF])
def test_identification_recovers_the_disturbances_within_10_percent(cls):
    """Stage 1 on the three windless flights, seed 0, averaged (paper Table II).

    Measured: paper-ukf Delta1 [0.499, 0.774, -0.989], paper-ekf [0.480, 0.783, -1.001];
    Delta2 [0.200, 1.000, -0.100] for both.
    """
    d1s, d2s = [], []
    for flight in ("ident-hover", "ident-line", "ident-lissajous"):
        run = fly_with_estimator(load_scenario(flight), 0,
                                 lambda s, x0: cls(s.airframe, x0, identify_disturbances=True))
        d1s.append(run.force_dist_final)
        d2s.append(run.torque_dist_final)
    d1, d2 = np.mean(d1s, axis=0), np.mean(d2s, axis=0)
    true1, true2 = np.array([0.5, 0.8, -1.0]), np.array([0.2, 1.0, -0.1])
    assert np.all(np.abs(d1 - true1) <= 0.1 * np.abs(true1)), d1
    assert np.all(np.abs(d2 - true2) <= 0.1 * np.abs(true2)), d2


def test_post_filters():
    fs = 200.0
    t = np.arange(0, 30, 1 / fs)
    x = np.column_stack([np.sin(2 * np.pi * 0.1 * t), np.cos(2 * np.pi * 0.1 * t), np.ones_like(t)])
    noisy = x + np.random.default_rng(0).normal(size=x.shape)
    zp = zero_phase_lowpass(noisy, 1.0, fs)
    ca = causal_lowpass(noisy, 1.0, fs)
    mid = slice(1000, -1000)
    assert np.sqrt(np.mean((zp - x)[mid] ** 2)) < 0.12
    # the causal one lags: its error on the clean signal is larger than the zero-phase one's
    lag_ca = np.sqrt(np.mean((causal_lowpass(x, 0.3, fs) - x)[mid, :2] ** 2))
    lag_zp = np.sqrt(np.mean((zero_phase_lowpass(x, 0.3, fs) - x)[mid, :2] ** 2))
    assert lag_zp < 0.2 * lag_ca
    stream = CausalButterworth(1.0, fs)
    np.testing.assert_allclose(np.array([stream.step(s) for s in noisy]), ca, atol=1e-12)
    with pytest.raises(ValueError):
        zero_phase_lowpass(x, 150.0, fs)


def test_companion_paper_command_writes_the_json(tmp_path, capsys):
    """Every row of the default command, the real vehicle's too: its airframe calibrated from the calibration
    flight, then its flight with that airframe through the service (both cut to 45 s here)."""
    out = tmp_path / "paper.json"
    assert main(["paper", "--seeds", "1", "--duration", "3", "--real-vehicle-duration", "45", "--jobs", "1",
                 "--json", str(out)]) == 0
    text = capsys.readouterr().out
    for needle in ("Table II", "Table III", "Table IV", "paper UKF (filtered)", "ours oracle realtime",
                   "Real-vehicle block", "calibrate (in wind):",
                   "CUT SHORT: both flights cut to 45 s (--real-vehicle-duration; the scenarios fly"):
        assert needle in text
    res = json.loads(out.read_text())
    assert res["real_vehicle_duration_s"] == 45.0
    assert res["window_s"] == [1.0, 3.0] and res["seeds"] == 1
    for case in ("case1", "case2", "case3"):
        for est in ("paper-ukf", "paper-ekf", "oracle"):
            entry = res["cases"][case][est]
            for key in ("wind_rmse", "wind_err_std", "wind_rmse_filtered", "coverage_2sigma"):
                assert len(entry[key]) == 3 and all(np.isfinite(entry[key]))
            assert np.isfinite(entry["nees_wind"])
    assert len(res["identification"]["paper-ukf"]["Delta1"]) == 3
    assert set(res["state_rmse_case3"]["paper-ekf"]) == {"x", "v", "Omega", "R"}
    assert res["step_time_us"]["paper-ukf"]["median"] > 0
    real = res["real_vehicle"]  # scored where vouched for, after the settling in the air
    assert real["samples_horizontal"] > 1000 and all(np.isfinite(real["wind_rmse"]))
    assert all(0.0 <= c <= 1.0 for c in real["coverage_2sigma"]) and 0.0 < real["valid_share"] <= 1.0
    assert any(line.startswith("calibrate (in wind):") for line in res["real_vehicle_calibration"])


def test_paper_command_rejects_bad_arguments(capsys):
    assert main(["paper", "--seeds", "0"]) == 2
    assert "--seeds" in capsys.readouterr().err
    assert main(["paper", "--real-vehicle-duration", "10"]) == 2  # still on the ground when it would be scored
    assert "--real-vehicle-duration" in capsys.readouterr().err
