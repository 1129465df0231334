"""Dynamics of paper eqs. 1-6 (paper-notes): equilibrium, specific force, drag, batch, RK4 order."""

import numpy as np
import pytest

from companion.model import so3
from companion.model.airframe import Airframe
from companion.model.dynamics import RATE, ROT, VEL, RigidBodyModel, pack_state
from companion.model.integrators import rk4_step

E3 = np.array([0.0, 0.0, 1.0])


def reference_derivative(af: Airframe, x, v, R, w, f, M, wind, d1, d2):
    """Independent transcription of paper-notes "Model", one state at a time, plain matrices."""
    m, g, J = af.mass_kg, af.gravity_mps2, af.inertia_kgm2
    v_r = R.T @ (v - wind)
    D = -0.5 * af.air_density_kgm3 * np.diag(af.drag_quadratic_m2) @ (np.linalg.norm(v_r) * v_r) \
        - np.diag(af.drag_linear_kgps) @ v_r
    v_dot = g * E3 - (f / m) * R @ E3 + (R @ D) / m + d1 / m
    R_dot = R @ so3.hat(w)
    w_dot = np.linalg.solve(J, -np.cross(w, J @ w) + M + d2)
    accel = (-f * E3 + D + R.T @ d1) / m
    return v, v_dot, R_dot, w_dot, accel


@pytest.fixture
def airframe():
    return Airframe(inertia_kgm2=np.array([[0.02, 0.001, 0.0], [0.001, 0.025, 0.0], [0.0, 0.0, 0.04]]),
                    drag_linear_kgps=np.array([0.15, 0.12, 0.3]))


def random_batch(rng, n):
    R = so3.exp_batch(rng.normal(size=(n, 3)) * 0.6)
    return pack_state(rng.normal(size=(n, 3)), 3 * rng.normal(size=(n, 3)), R, rng.normal(size=(n, 3)))


def test_batch_derivative_matches_independent_model(airframe):
    rng = np.random.default_rng(0)
    n = 43
    s = random_batch(rng, n)
    f = rng.uniform(5, 30, n)
    M = rng.normal(size=(n, 3)) * 0.1
    wind = rng.normal(size=(n, 3)) * 4
    d1, d2 = np.array([0.5, 0.8, -1.0]), np.array([0.2, 1.0, -0.1])
    model = RigidBodyModel(airframe)
    out = model.derivative(s, f, M, wind, d1, d2)
    accel = model.specific_force_body(s, f, wind, d1)
    for i in range(n):
        R = s[i, ROT].reshape(3, 3)
        x_dot, v_dot, R_dot, w_dot, a = reference_derivative(
            airframe, s[i, :3], s[i, VEL], R, s[i, RATE], f[i], M[i], wind[i], d1, d2)
        np.testing.assert_allclose(out[i, :3], x_dot, atol=1e-12)
        np.testing.assert_allclose(out[i, VEL], v_dot, atol=1e-12)
        np.testing.assert_allclose(out[i, ROT].reshape(3, 3), R_dot, atol=1e-12)
        np.testing.assert_allclose(out[i, RATE], w_dot, atol=1e-10)
        np.testing.assert_allclose(accel[i], a, atol=1e-12)


def test_specific_force_is_acceleration_minus_gravity_in_body(airframe):
    """paper-notes item 1: a_imu = R^T (v' - g e3), with no v_b x Omega term."""
    rng = np.random.default_rng(1)
    s = random_batch(rng, 10)
    f, M, wind, d1 = 18.0, np.zeros(3), np.array([3.0, -2.0, 1.0]), np.array([0.5, 0.8, -1.0])
    model = RigidBodyModel(airframe)
    v_dot = model.derivative(s, f, M, wind, d1)[:, VEL]
    R = s[:, ROT].reshape(-1, 3, 3)
    expected = np.einsum("nji,nj->ni", R, v_dot - airframe.gravity_mps2 * E3)
    np.testing.assert_allclose(model.specific_force_body(s, f, wind, d1), expected, atol=1e-12)


def test_hover_is_an_equilibrium():
    af = Airframe()
    model = RigidBodyModel(af)
    s = pack_state([1.0, 0.0, -1.0], np.zeros(3), np.eye(3), np.zeros(3))
    f = af.mass_kg * af.gravity_mps2
    np.testing.assert_allclose(model.derivative(s, f, np.zeros(3), np.zeros(3)), 0.0, atol=1e-15)
    x = s
    for _ in range(2000):
        x = rk4_step(model.derivative, x, 0.005, f, np.zeros(3), np.zeros(3))
    np.testing.assert_allclose(x, s, atol=1e-12)


def test_level_vehicle_at_rest_reads_minus_g():
    af = Airframe()
    s = pack_state(np.zeros(3), np.zeros(3), np.eye(3), np.zeros(3))
    a = RigidBodyModel(af).specific_force_body(s, af.mass_kg * af.gravity_mps2, np.zeros(3))
    np.testing.assert_allclose(a[0], [0.0, 0.0, -9.81], atol=1e-12)


def test_drag_zero_in_still_air_relative_and_opposing_otherwise(airframe):
    model = RigidBodyModel(airframe)
    rng = np.random.default_rng(2)
    s = random_batch(rng, 200)
    # air-relative velocity zero: the vehicle moves with the wind
    wind = s[:, VEL].copy()
    np.testing.assert_array_equal(model.drag_body(model.air_relative_velocity_body(s, wind)), 0.0)
    v_r = model.air_relative_velocity_body(s, rng.normal(size=(200, 3)) * 5)
    D = model.drag_body(v_r)
    assert np.all(np.sum(D * v_r, axis=1) < 0.0)  # opposes the air-relative velocity
    assert np.all(D * v_r <= 0.0)  # per body axis, since C_d and k_lin are diagonal and >= 0
    # the quadratic term alone: |D_i| = 1/2 rho C_d,i |v_r| |v_r,i|
    quad = RigidBodyModel(Airframe())
    D2 = quad.drag_body(v_r)
    expected = 0.5 * 1.225 * Airframe().drag_quadratic_m2 * np.linalg.norm(v_r, axis=1)[:, None] * np.abs(v_r)
    np.testing.assert_allclose(np.abs(D2), expected, rtol=1e-12)


def test_rk4_is_fourth_order_on_the_quadrotor_dynamics(airframe):
    """Global error ratio near 2^4 = 16 when dt halves (inputs held, drag, wind and rotation)."""
    model = RigidBodyModel(airframe)
    s0 = pack_state([0.0, 0.0, -1.0], [2.0, -1.0, 0.5], so3.exp(np.array([0.2, -0.1, 0.4])),
                    [0.8, -1.2, 2.0])
    inputs = (21.0, np.array([0.02, -0.01, 0.005]), np.array([4.0, 5.0, 1.0]),
              np.array([0.5, 0.8, -1.0]), np.array([0.02, 0.01, -0.01]))
    T = 1.0

    def integrate(dt):
        x = s0
        for _ in range(int(round(T / dt))):
            x = rk4_step(model.derivative, x, dt, *inputs)
        return x

    exact = integrate(T / 2048)
    errors = [np.linalg.norm(integrate(dt) - exact) for dt in (T / 16, T / 32, T / 64)]
    ratios = [errors[0] / errors[1], errors[1] / errors[2]]
    assert all(14.0 < r < 18.0 for r in ratios), (errors, ratios)


def test_the_float_forms_are_the_batch_model(airframe):
    """The simulator's plant and accelerometer use the float forms (rigid_body_field, scalar_specific_force): the
    same vector field (paper eqs. 1-5) and specific force (paper-notes item 1) as the batch forms."""
    from companion.model.dynamics import rigid_body_field

    rng = np.random.default_rng(7)
    model = RigidBodyModel(airframe)
    c, specific_force = model.field_constants, model.scalar_specific_force()
    s = random_batch(rng, 20)
    for i in range(20):
        f, M, w = rng.uniform(5, 30), rng.normal(size=3) * 0.1, rng.normal(size=3) * 4
        d1, d2 = rng.normal(size=3), rng.normal(size=3) * 0.2
        x, args = s[i].tolist(), (w.tolist(), d1.tolist())
        np.testing.assert_allclose(rigid_body_field(x, f, M.tolist(), *args, d2.tolist(), c),
                                   model.derivative(s[i : i + 1], f, M, w, d1, d2)[0], rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(specific_force(x, f, *args), model.specific_force_body(s[i : i + 1], f, w, d1)[0],
                                   rtol=1e-12, atol=1e-12)


def test_scalar_rk4_matches_the_batch_rk4(airframe):
    """rk4_step_scalar on the float field, and the simulator's plant step (rigid_body_step: that RK4, then one
    Newton step of the polar decomposition), against the batch RK4 and the projection in numpy."""
    from companion.model.dynamics import rigid_body_field, rigid_body_step
    from companion.model.integrators import rk4_step_scalar

    model = RigidBodyModel(airframe)
    s = random_batch(np.random.default_rng(8), 1)
    args = (19.0, np.array([0.01, -0.02, 0.003]), np.array([4.0, 5.0, 0.0]), np.array([0.5, 0.8, -1.0]),
            np.array([0.2, 1.0, -0.1]))
    batch = rk4_step(model.derivative, s, 0.005, *args)[0]
    floats = [a.tolist() for a in args[1:]]
    scalar = rk4_step_scalar(rigid_body_field, s[0].tolist(), 0.005, args[0], *floats, model.field_constants)
    np.testing.assert_allclose(scalar, batch, rtol=1e-12, atol=1e-13)

    R = batch[ROT].reshape(3, 3) + 1e-3 * np.random.default_rng(9).normal(size=(3, 3))  # off SO(3)
    s[0, ROT] = R.ravel()
    stepped = rk4_step(model.derivative, s, 0.005, *args)[0]
    Rs = stepped[ROT].reshape(3, 3)
    stepped[ROT] = (1.5 * Rs - 0.5 * Rs @ Rs.T @ Rs).ravel()
    plant = rigid_body_step(s[0].tolist(), 0.005, args[0], *floats, model.field_constants)
    np.testing.assert_allclose(plant, stepped, rtol=1e-12, atol=1e-13)
    Rp = np.reshape(plant[6:15], (3, 3))
    assert np.abs(Rp.T @ Rp - np.eye(3)).max() < 1e-4 < np.abs(R.T @ R - np.eye(3)).max()
