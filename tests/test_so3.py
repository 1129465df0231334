"""SO(3) helpers: exp/log round trips (including near 0 and near pi), batch == single, retraction."""

import math

import numpy as np
import pytest

from companion.model import so3
from companion.model.state import RigidBodyState


def random_vectors(rng, n, max_angle=math.pi - 1e-6):
    axes = rng.normal(size=(n, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    return axes * rng.uniform(0.0, max_angle, size=(n, 1))


def special_vectors():
    """Angles where naive formulas break: exactly 0, tiny, the series switch, and near/at pi."""
    axis = np.array([1.0, -2.0, 0.5]) / np.linalg.norm([1.0, -2.0, 0.5])
    angles = [0.0, 1e-12, 1e-8, 9.9e-5, 1.01e-4, 1e-3, 1.0, math.pi - 1e-2, math.pi - 1.1e-3,
              math.pi - 9e-4, math.pi - 1e-6, math.pi - 1e-9]
    return [a * axis for a in angles] + [math.pi * np.array([0.0, 0.0, 1.0]),
                                         math.pi * np.array([0.0, 1.0, 0.0])]


def test_hat_vee_and_cross_product():
    rng = np.random.default_rng(0)
    w, u = rng.normal(size=3), rng.normal(size=3)
    np.testing.assert_allclose(so3.hat(w) @ u, np.cross(w, u), atol=1e-15)
    np.testing.assert_array_equal(so3.vee(so3.hat(w)), w)
    np.testing.assert_allclose(so3.hat(w), -so3.hat(w).T)


@pytest.mark.parametrize("w", special_vectors())
def test_exp_is_rotation_and_log_inverts_it(w):
    R = so3.exp(w)
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-14)
    assert np.linalg.det(R) == pytest.approx(1.0, abs=1e-14)
    w_back = so3.log(R)
    if np.linalg.norm(w) > math.pi - 1e-9:
        # at pi, w and -w are the same rotation
        assert np.linalg.norm(so3.exp(w_back) - R) < 1e-8
    else:
        np.testing.assert_allclose(w_back, w, atol=1e-7 if np.linalg.norm(w) > 3.0 else 1e-12)


def test_exp_matches_scipy_rotation():
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(1)
    for w in random_vectors(rng, 50):
        np.testing.assert_allclose(so3.exp(w), Rotation.from_rotvec(w).as_matrix(), atol=1e-13)


def test_log_round_trip_random():
    rng = np.random.default_rng(2)
    for w in random_vectors(rng, 200):
        np.testing.assert_allclose(so3.log(so3.exp(w)), w, atol=1e-9)


def test_batch_forms_agree_with_single_forms():
    rng = np.random.default_rng(3)
    w = np.vstack([random_vectors(rng, 100), np.array(special_vectors())])
    W = so3.hat_batch(w)
    R = so3.exp_batch(w)
    logs = so3.log_batch(R)
    for i in range(len(w)):
        np.testing.assert_array_equal(W[i], so3.hat(w[i]))
        np.testing.assert_allclose(R[i], so3.exp(w[i]), atol=1e-15)
        np.testing.assert_allclose(logs[i], so3.log(R[i]), atol=1e-12)
    np.testing.assert_array_equal(so3.vee_batch(W), w)


def test_rotation_retraction_contract():
    """x.plus(dx).minus(x) == dx for SO(3), batch and single."""
    rng = np.random.default_rng(4)
    bases = so3.exp_batch(random_vectors(rng, 30))
    dxs = random_vectors(rng, 30, max_angle=math.pi - 1e-3)
    for R, dx in zip(bases, dxs, strict=True):
        np.testing.assert_allclose(so3.minus(so3.plus(R, dx), R), dx, atol=1e-9)
    np.testing.assert_allclose(so3.minus_batch(so3.plus_batch(bases, dxs), bases), dxs, atol=1e-9)


def test_rigid_body_state_retraction_contract():
    rng = np.random.default_rng(5)
    for _ in range(50):
        x = RigidBodyState(rng.normal(size=3), rng.normal(size=3), so3.exp(random_vectors(rng, 1)[0]),
                           rng.normal(size=3))
        dx = np.concatenate([rng.normal(size=6), random_vectors(rng, 1, 3.0)[0], rng.normal(size=3)])
        assert dx.shape == (RigidBodyState.dof,)
        np.testing.assert_allclose(x.plus(dx).minus(x), dx, atol=1e-9)
        np.testing.assert_allclose(x.plus(np.zeros(12)).minus(x), np.zeros(12), atol=1e-15)
        y = RigidBodyState.from_array(x.to_array())
        np.testing.assert_array_equal(y.rot_body_to_ned, x.rot_body_to_ned)


def test_orthonormalize_projects_to_nearest_rotation():
    rng = np.random.default_rng(6)
    R = so3.exp(np.array([0.3, -0.2, 1.0]))
    noisy = R + 1e-3 * rng.normal(size=(3, 3))
    P = so3.orthonormalize(noisy)
    np.testing.assert_allclose(P.T @ P, np.eye(3), atol=1e-14)
    assert np.linalg.det(P) == pytest.approx(1.0)
    # nearest rotation: no closer to the input than P, not even the rotation it was made from
    assert np.linalg.norm(P - noisy) <= np.linalg.norm(R - noisy)
    for xi in 1e-3 * rng.normal(size=(20, 3)):
        assert np.linalg.norm(P - noisy) <= np.linalg.norm(so3.plus(P, xi) - noisy)
    batch = so3.orthonormalize(np.stack([noisy, noisy]))
    np.testing.assert_allclose(batch[1], P, atol=1e-15)


def test_paper_attitude_error_small_angle():
    xi = np.array([1e-3, -2e-3, 5e-4])
    R = so3.exp(np.array([0.4, 0.1, -0.7]))
    np.testing.assert_allclose(so3.attitude_error(R, R @ so3.exp(xi)), xi, atol=1e-8)


def test_quaternion_of_rotation_matches_scipy():
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(9)
    for w in list(random_vectors(rng, 100)) + [np.array([np.pi, 0, 0]), np.array([0, np.pi - 1e-9, 0])]:
        R = so3.exp(w)
        x, y, z, qw = Rotation.from_matrix(R).as_quat()
        ref = np.array([qw, x, y, z]) * (1 if qw >= 0 else -1)
        q = np.array(so3.to_quaternion_wxyz(R))
        np.testing.assert_allclose(so3.from_quaternion_wxyz(q), R, atol=1e-12)
        assert np.allclose(q, ref, atol=1e-9) or np.allclose(q, -ref, atol=1e-9)
        assert q[0] >= 0


def test_exp_few_matches_exp_and_appends_inverses():
    rng = np.random.default_rng(11)
    w = np.vstack([rng.normal(size=(3, 3)), [[1e-6, 0.0, 0.0]]])
    E = so3.exp_few(w, with_inverses=True)
    assert E.shape == (8, 3, 3)
    for i, wi in enumerate(w):
        np.testing.assert_allclose(E[i], so3.exp(wi), atol=1e-15)
        np.testing.assert_allclose(E[4 + i], so3.exp(-wi), atol=1e-15)
