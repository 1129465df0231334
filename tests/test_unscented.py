"""The unscented machinery: weights (paper-notes item 3) and exactness on a linear model."""

import numpy as np
import pytest

from companion.estimation.unscented import UnscentedWeights, VectorUKF, cholesky_lower, robust_cholesky


def test_standard_weights_for_the_papers_parameters():
    w = UnscentedWeights.scaled(21, alpha=1.0, beta=2.0, kappa=0.0)
    assert w.mean.sum() == pytest.approx(1.0)
    assert w.mean[0] == 0.0  # lambda = 0
    assert w.cov[0] == pytest.approx(2.0)  # lambda/(n+lambda) + (1 - alpha^2 + beta), not 0
    assert w.scale == pytest.approx(np.sqrt(21.0))
    assert len(w.mean) == 43


def test_ukf_is_exact_for_a_linear_model():
    """Same mean and covariance as a Kalman filter, to 1e-9, over many steps."""
    rng = np.random.default_rng(0)
    n, m = 6, 3
    F = np.eye(n) + 0.05 * rng.normal(size=(n, n))
    B = rng.normal(size=(n, 2))
    H = rng.normal(size=(m, n))
    A = rng.normal(size=(n, n))
    Q = 0.01 * A @ A.T + 1e-3 * np.eye(n)
    R = np.diag([0.1, 0.2, 0.05])
    x0, P0 = rng.normal(size=n), np.eye(n)
    ukf = VectorUKF(x0, P0, UnscentedWeights.scaled(n, alpha=1.0, beta=2.0, kappa=0.0))
    x, P = x0.copy(), P0.copy()
    for _ in range(100):
        u = rng.normal(size=2)
        ukf.predict(lambda X, u: X @ F.T + B @ u, Q, u)
        x, P = F @ x + B @ u, F @ P @ F.T + Q
        z = rng.normal(size=m)
        ukf.update(lambda X: X @ H.T, z, R)
        S = H @ P @ H.T + R
        K = P @ H.T @ np.linalg.inv(S)
        x, P = x + K @ (z - H @ x), P - K @ S @ K.T
    np.testing.assert_allclose(ukf.mean, x, atol=1e-9)
    np.testing.assert_allclose(ukf.cov, P, atol=1e-9)


def test_robust_cholesky_on_a_singular_covariance():
    v = np.array([[1.0, 2.0, 3.0]])
    P = v.T @ v  # rank 1
    L = robust_cholesky(P)
    np.testing.assert_allclose(L @ L.T, P, atol=1e-9)


def test_cholesky_inverse3_matches_numpy_and_refuses_indefinite():
    from companion.estimation.unscented import cholesky_inverse3

    rng = np.random.default_rng(3)
    for _ in range(20):
        A = rng.normal(size=(3, 3))
        M = A @ A.T + 0.1 * np.eye(3)
        Li = cholesky_inverse3(M, 0.25)
        np.testing.assert_allclose(Li, np.linalg.inv(np.linalg.cholesky(M + 0.25 * np.eye(3))), rtol=1e-9,
                                   atol=1e-12)
    assert cholesky_inverse3(np.zeros((3, 3))) is None
    assert cholesky_inverse3(np.diag([1.0, -1.0, 1.0])) is None
    assert cholesky_inverse3(np.full((3, 3), np.nan)) is None


def test_cholesky_lower_is_lapacks_dpotrf_to_the_bit():
    """The filter's factor (numpy's potrf) against scipy's dpotrf, which it replaced, from the lower triangle alone
    (the joint matrix's upper triangle is stale), in dpotrf's layout, None where dpotrf's info says a pivot
    failed. The two libraries bring their own OpenBLAS builds: the same bits here, 1e-13 wherever they differ."""
    from scipy.linalg.lapack import dpotrf

    rng = np.random.default_rng(7)
    for n in (3, 21, 24, 27):
        for _ in range(50):
            A = rng.standard_normal((n, n)) * rng.uniform(1e-3, 1e3, n)
            P = A @ A.T + 1e-9 * np.eye(n)
            stale = P.copy()
            stale[np.triu_indices(n, 1)] = rng.standard_normal(n * (n - 1) // 2)
            expected, info = dpotrf(P, lower=1, clean=1)
            assert info == 0
            factor = cholesky_lower(stale)
            np.testing.assert_allclose(factor, expected, rtol=1e-13, atol=1e-13 * np.abs(expected).max())
            assert factor.flags.f_contiguous  # dpotrf's layout: the products with it round as they did
        indefinite = P.copy()
        indefinite[n // 2, n // 2] = -1.0
        assert dpotrf(indefinite, lower=1, clean=1)[1] != 0
        assert cholesky_lower(indefinite) is None
