"""The wind process models: exact discretisation checked by Van Loan's method."""

import math

import numpy as np
import pytest
import scipy.linalg

from companion.estimation.wind_process import WindProcess


def van_loan(A, Gq, dt):
    n = A.shape[0]
    M = np.block([[-A, Gq @ Gq.T], [np.zeros((n, n)), A.T]]) * dt
    E = scipy.linalg.expm(M)
    F = E[n:, n:].T
    return F, F @ E[:n, n:]


@pytest.mark.parametrize("tau", [math.inf, 3.0, 0.2])
def test_constant_rate_matches_van_loan(tau):
    wp = WindProcess("constant_rate", q_wind=0.3, q_rate=1.7, rate_tau_s=tau)
    dt = 0.05
    I3, Z = np.eye(3), np.zeros((3, 3))
    A = np.block([[Z, I3], [Z, (0.0 if math.isinf(tau) else -1.0 / tau) * I3]])
    Gq = np.block([[0.3 * I3, Z], [Z, 1.7 * I3]])
    F_ref, Q_ref = van_loan(A, Gq, dt)
    F, Q = wp.transition(dt)
    np.testing.assert_allclose(F, F_ref, atol=1e-12)
    np.testing.assert_allclose(Q, Q_ref, rtol=1e-9, atol=1e-14)


def test_random_walk():
    F, Q = WindProcess("random_walk", q_wind=2.0).transition(0.01)
    np.testing.assert_array_equal(F, np.eye(3))
    np.testing.assert_allclose(Q, np.eye(3) * 0.04)


def test_rejects_bad_settings():
    with pytest.raises(ValueError):
        WindProcess("brownian")
    with pytest.raises(ValueError):
        WindProcess(q_rate=-1.0)
