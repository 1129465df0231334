"""Geometric controller: tracking accuracy on truth, flatness feed-forward, robustness."""

import numpy as np
import pytest

from companion.control.geometric import (
    ControllerGains,
    GeometricController,
    desired_attitude,
    flat_state,
    unit_vector_derivatives,
)
from companion.control.reference import FlatReference
from companion.model import so3
from companion.model.airframe import Airframe
from companion.model.dynamics import RigidBodyModel
from companion.model.state import RigidBodyState
from sitl_stub.scenario import load_scenario
from sitl_stub.simulation import fly
from sitl_stub.trajectories import paper_lissajous


def axis_rmse(rec, t_from=1.0):
    err = rec.pos_ned - rec.ref_pos_ned
    keep = rec.t_s >= t_from
    return np.sqrt(np.mean(err[keep] ** 2, axis=0))


def test_clean_lissajous_tracked_within_2cm():
    """No wind, no disturbance, no noise in the loop (controller on truth): RMSE < 2 cm after 1 s."""
    sc = load_scenario("case3").copy(wind=load_scenario("ident-hover").wind,
                                     force_dist_ned_n=np.zeros(3), torque_dist_body_nm=np.zeros(3))
    rec = fly(sc, seed=0)
    assert np.max(np.abs(rec.wind_ned)) == 0.0
    rmse_3d = float(np.sqrt(np.sum(axis_rmse(rec) ** 2)))
    assert rmse_3d < 0.02, rmse_3d  # measured: 0.0027 m


def test_paper_disturbances_and_sinusoidal_wind_still_followed():
    """Case 3 (Delta1, Delta2 unknown to the controller, sinusoidal wind) on truth.

    Measured with seed 0: per-axis RMSE after 1 s about [0.017, 0.019, 0.010] m. Bound: 5 cm per
    axis and never more than 15 cm off the path after the first second.
    """
    rec = fly(load_scenario("case3"), seed=0)
    rmse = axis_rmse(rec)
    assert np.all(rmse < 0.05), rmse
    err = np.linalg.norm(rec.pos_ned - rec.ref_pos_ned, axis=1)
    assert err[rec.t_s >= 1.0].max() < 0.15


def test_flat_state_is_consistent_with_the_dynamics():
    """Along the reference, the flat state's acceleration equals a_d with thrust f = m |a_d - g e3|."""
    af = Airframe(drag_quadratic_m2=np.zeros(3))
    model = RigidBodyModel(af)
    traj = paper_lissajous()
    for t in np.linspace(0.0, 6.0, 13):
        ref = traj(t)
        x = flat_state(ref, af)
        f = af.mass_kg * np.linalg.norm(ref.acc_ned - af.gravity_mps2 * np.array([0, 0, 1.0]))
        d = model.derivative_single(x.to_array(), f, np.zeros(3), np.zeros(3))
        np.testing.assert_allclose(d[3:6], ref.acc_ned, atol=1e-12)
        # the heading is the reference's (yaw 0): b2_c is perpendicular to b1_d = north
        assert abs(x.rot_body_to_ned[0, 1]) < 1e-12


def test_feed_forward_rate_matches_attitude_derivative():
    """Omega_c from jerk equals the numerical derivative of R_c along the path (checked here only)."""
    af = Airframe()
    traj = paper_lissajous()
    h = 1e-5
    for t in (0.3, 1.7, 4.2):
        R0, R1 = flat_state(traj(t - h), af).rot_body_to_ned, flat_state(traj(t + h), af).rot_body_to_ned
        W_num = so3.log(R0.T @ R1) / (2.0 * h)
        np.testing.assert_allclose(flat_state(traj(t), af).rate_body, W_num, atol=1e-6)


def test_feed_forward_angular_acceleration_matches_the_rates_derivative():
    """Omega_c' from snap (and the heading's second derivative) equals the numerical derivative of Omega_c
    along a mission that climbs, turns and swings its heading: the per-component forms of
    desired_attitude() against a central difference of themselves."""
    af = Airframe()
    traj = load_scenario("real-vehicle").trajectory
    m, g = af.mass_kg, af.gravity_mps2
    e3 = np.array([0.0, 0.0, 1.0])

    def attitude(t):
        ref = traj(t)
        return desired_attitude(m * (ref.acc_ned - g * e3), m * ref.jerk_ned, m * ref.snap_ned, ref)

    h = 1e-4
    for t in (17.0, 23.3, 37.1, 101.6):  # fading in, flying the pattern, fading out
        Rc, Wc, Wc_d = attitude(t)
        assert np.abs(Wc).max() > 0.01  # a turning point of the path, not a hover
        np.testing.assert_allclose(Rc.T @ Rc, np.eye(3), atol=1e-12)
        np.testing.assert_allclose((attitude(t + h)[1] - attitude(t - h)[1]) / (2 * h), Wc_d, atol=1e-6)


def test_unit_vector_derivatives_match_finite_differences():
    rng = np.random.default_rng(4)
    c = rng.normal(size=(3, 3))  # u(t) = c0 + c1 t + c2 t^2 / 2
    u = lambda t: c[0] + c[1] * t + 0.5 * c[2] * t * t  # noqa: E731
    h = 1e-4
    n, dn, ddn = unit_vector_derivatives(u(0.0), c[1], c[2])
    unit = lambda t: u(t) / np.linalg.norm(u(t))  # noqa: E731
    np.testing.assert_allclose(n, unit(0.0), atol=1e-15)
    np.testing.assert_allclose(dn, (unit(h) - unit(-h)) / (2 * h), atol=1e-7)
    np.testing.assert_allclose(ddn, (unit(h) - 2 * unit(0.0) + unit(-h)) / h**2, atol=1e-5)


def test_hover_command_on_target_is_weight_and_no_torque():
    af = Airframe()
    ctrl = GeometricController(af)
    out = ctrl.update(RigidBodyState.at_rest([1.0, 0.0, -1.0]), FlatReference.hold([1.0, 0.0, -1.0]), 0.005)
    assert out.thrust_n == pytest.approx(af.mass_kg * af.gravity_mps2)
    np.testing.assert_allclose(out.moment_body_nm, 0.0, atol=1e-15)


def test_known_disturbance_feed_forward_cancels_it():
    af = Airframe()
    d1, d2 = np.array([0.5, 0.8, -1.0]), np.array([0.2, 1.0, -0.1])
    ctrl = GeometricController(af, force_dist_ned_hat=d1, torque_dist_body_hat=d2)
    ref = FlatReference.hold(np.zeros(3))
    # in the attitude that balances Delta1, the torque is exactly -Delta2
    out = ctrl.update(flat_state(ref, af, d1), ref, 0.005)
    np.testing.assert_allclose(out.att_error, 0.0, atol=1e-15)
    np.testing.assert_allclose(out.moment_body_nm, -d2, atol=1e-12)
    # the thrust vector cancels gravity plus Delta1: -f b3_c = -m g e3 - Delta1
    weight = af.mass_kg * 9.81 * np.array([0.0, 0.0, 1.0])
    np.testing.assert_allclose(-out.thrust_n * out.rot_cmd[:, 2], -weight - d1, atol=1e-12)


def test_gains_from_bandwidth_are_stable_third_order_loops():
    af = Airframe()
    g = ControllerGains.from_bandwidth(af)
    J = np.diag(af.inertia_kgm2)
    # Routh-Hurwitz for I s^3 + k_d s^2 + k s + k_int
    assert np.all(g.k_i < g.k_v * g.k_x / af.mass_kg)
    assert np.all(g.k_I < g.k_W * g.k_R / J)
