"""Unscented transform machinery on a vector space, with every sigma point pushed through the models
as one array (rows are sigma points).

Scaled sigma points (Wan & van der Merwe 2000; paper Section II-C with paper-notes item 3):

    lambda = alpha^2 (n + kappa) - n
    X_0 = m,  X_i = m + sqrt(n + lambda) S_i,  X_{n+i} = m - sqrt(n + lambda) S_i,  S S^T = P
    W_0^mean = lambda / (n + lambda)
    W_0^cov  = lambda / (n + lambda) + (1 - alpha^2 + beta)
    W_i      = 1 / (2 (n + lambda))

and the update with the corrected sign (paper-notes item 4): ``P+ = P- - K Pyy K^T``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class UnscentedWeights:
    n: int
    scale: float  # sqrt(n + lambda)
    mean: np.ndarray  # (2n+1,)
    cov: np.ndarray  # (2n+1,)

    @classmethod
    def scaled(cls, n: int, alpha: float = 1.0, beta: float = 2.0, kappa: float = 0.0) -> UnscentedWeights:
        lam = alpha * alpha * (n + kappa) - n
        c = n + lam
        wm = np.full(2 * n + 1, 0.5 / c)
        wc = wm.copy()
        wm[0] = lam / c
        wc[0] = lam / c + (1.0 - alpha * alpha + beta)
        return cls(n, float(np.sqrt(c)), wm, wc)


def cholesky_lower(P: np.ndarray) -> np.ndarray | None:
    """The lower Cholesky factor L of a symmetric P, ``L L^T = P``, from P's lower triangle (LAPACK's potrf
    through numpy, without scipy.linalg's 0.3 s import in every service start: the same factor as scipy's
    dpotrf, to the bit with this machine's wheels, and in its Fortran layout); None where a pivot is not
    positive, as where dpotrf's info is not 0."""
    try:
        return np.asfortranarray(np.linalg.cholesky(P))  # dpotrf's layout: products with it round as before
    except np.linalg.LinAlgError:
        return None


def robust_cholesky(P: np.ndarray, jitter: float = 1e-12) -> np.ndarray:
    """Lower Cholesky factor of a symmetric P; if P is not numerically positive definite, the factor
    of its nearest PSD matrix (eigenvalues clipped at ``jitter`` times its scale)."""
    try:
        return np.linalg.cholesky(P)
    except np.linalg.LinAlgError:
        Ps = 0.5 * (P + P.T)
        w, V = np.linalg.eigh(Ps)
        floor = jitter * max(float(np.max(np.abs(w))), 1.0)
        return np.linalg.cholesky((V * np.maximum(w, floor)) @ V.T)


def cholesky_inverse3(M: np.ndarray, diag_add: float = 0.0, diag_add_y: float | None = None,
                      diag_add_z: float | None = None) -> np.ndarray | None:
    """``L^-1`` with ``L L^T = M + diag(d_x, d_y, d_z)`` (one ``diag_add`` for all three unless the other
    two are given), M symmetric 3x3 (read from its lower triangle), in scalar arithmetic; None when that
    matrix is not positive definite.

    With it ``nu^T S^-1 nu = |L^-1 nu|^2`` and ``K S K^T = (P_xy L^-T)(P_xy L^-T)^T``: a product of a
    matrix with its own transpose, which numpy computes exactly symmetric.
    """
    (a, _, _), (b, d, _), (c, e, f) = M.tolist()
    a += diag_add
    d += diag_add if diag_add_y is None else diag_add_y
    f += diag_add if diag_add_z is None else diag_add_z
    if not a > 0.0:
        return None
    l11 = math.sqrt(a)
    l21, l31 = b / l11, c / l11
    r22 = d - l21 * l21
    if not r22 > 0.0:
        return None
    l22 = math.sqrt(r22)
    l32 = (e - l31 * l21) / l22
    r33 = f - l31 * l31 - l32 * l32
    if not r33 > 0.0:
        return None
    i11, i22, i33 = 1.0 / l11, 1.0 / l22, 1.0 / math.sqrt(r33)
    i21 = -l21 * i11 * i22
    i32 = -l32 * i22 * i33
    i31 = -(l31 * i11 + l32 * i21) * i33
    return np.array([i11, 0.0, 0.0, i21, i22, 0.0, i31, i32, i33]).reshape(3, 3)


def sigma_points(mean: np.ndarray, cov: np.ndarray, weights: UnscentedWeights) -> np.ndarray:
    """(2n+1, n): the mean, then mean + scale * columns of chol(P), then mean - the same."""
    S = robust_cholesky(cov) * weights.scale
    n = mean.shape[0]
    X = np.empty((2 * n + 1, n))
    X[0] = mean
    X[1 : n + 1] = mean + S.T
    X[n + 1 :] = mean - S.T
    return X


def weighted_mean_cov(points: np.ndarray, weights: UnscentedWeights, mean: np.ndarray | None = None):
    """Weighted mean and covariance of points (rows); the mean may be supplied (e.g. projected)."""
    if mean is None:
        mean = weights.mean @ points
    d = points - mean
    return mean, (d.T * weights.cov) @ d


def cross_covariance(dx: np.ndarray, dy: np.ndarray, weights: UnscentedWeights) -> np.ndarray:
    """Sum_i W_i^cov dx_i dy_i^T for deviations stored as rows."""
    return (dx.T * weights.cov) @ dy


def kalman_gain_update(P: np.ndarray, Pxy: np.ndarray, Pyy: np.ndarray, innovation: np.ndarray):
    """Gain K = Pxy Pyy^-1, the state correction K nu, and ``P - K Pyy K^T`` (symmetrised).

    Returns (correction, P_new, nis) with the normalised innovation squared ``nu^T Pyy^-1 nu``.
    """
    L = np.linalg.cholesky(Pyy)
    # K = Pxy Pyy^-1 via two triangular solves on the transpose
    Kt = np.linalg.solve(L.T, np.linalg.solve(L, Pxy.T))
    K = Kt.T
    z = np.linalg.solve(L, innovation)
    P_new = P - K @ Pyy @ K.T
    return K @ innovation, 0.5 * (P_new + P_new.T), float(z @ z)


class VectorUKF:
    """A plain additive-noise UKF on R^n, the machinery behind paper-ukf.

    ``process(points, *inputs) -> points`` and ``measure(points) -> outputs`` act on all sigma
    points at once. ``project(mean)`` may map the predicted mean back onto a constraint (paper-ukf
    re-orthonormalises its rotation entries).

    The update draws fresh sigma points from the predicted mean and ``P- = P_points + Q``. Reusing
    the propagated points, as the paper's text reads, would leave Q out of Pyy and Pxy. The filter
    would then no longer be exact on a linear model, and it would be overconfident.
    """

    def __init__(self, mean: np.ndarray, cov: np.ndarray, weights: UnscentedWeights):
        self.mean = np.array(mean, dtype=float)
        self.cov = np.array(cov, dtype=float)
        self.weights = weights

    def predict(self, process, Q: np.ndarray, *inputs, project=None) -> None:
        X = sigma_points(self.mean, self.cov, self.weights)
        Xp = process(X, *inputs)
        mean = self.weights.mean @ Xp
        if project is not None:
            mean = project(mean)
        _, P = weighted_mean_cov(Xp, self.weights, mean)
        self.mean, self.cov = mean, P + Q

    def update(self, measure, z: np.ndarray, R: np.ndarray, project=None) -> float:
        """Fuse z; returns the NIS of the innovation."""
        X = sigma_points(self.mean, self.cov, self.weights)
        Y = measure(X)
        y_mean = self.weights.mean @ Y
        dy = Y - y_mean
        dx = X - self.mean
        Pyy = cross_covariance(dy, dy, self.weights) + R
        Pxy = cross_covariance(dx, dy, self.weights)
        correction, self.cov, nis = kalman_gain_update(self.cov, Pxy, Pyy, z - y_mean)
        self.mean = self.mean + correction
        if project is not None:
            self.mean = project(self.mean)
        return nis
