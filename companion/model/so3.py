"""SO(3) helpers: hat, vee, exp, log and the right retraction, single and batch forms.

Conventions (paper-notes, Conventions): a rotation R maps body FRD vectors to world NED.
Perturbations are on the right, in the body frame: ``R_perturbed = R exp(hat(xi))``
(paper-notes item 5; UKF on manifolds, Brossard et al. 2020).

The single forms take shape (3,) / (3, 3) and use scalar arithmetic (they sit in the
controller's loop). The batch forms take (N, 3) / (N, 3, 3) and never loop in Python; they are
computed independently of the single forms (exp_batch through scipy's quaternion conversion), so a
test comparing the two is a real check.
"""

from __future__ import annotations

import math

import numpy as np

# Below this angle the series forms are used; their truncation error is below 1e-16 there.
_SMALL_ANGLE_RAD = 1e-4
# Within this of pi, log() reads the axis off the symmetric part, where sin(theta) loses accuracy.
_NEAR_PI_RAD = 1e-3


def hat(w: np.ndarray) -> np.ndarray:
    """Skew matrix of a 3-vector: ``hat(w) @ u == cross(w, u)`` (the paper's hat map)."""
    return np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])


def vee(W: np.ndarray) -> np.ndarray:
    """Inverse of hat: the 3-vector of a skew matrix (the paper's vee map)."""
    return np.array([W[2, 1], W[0, 2], W[1, 0]])


def exp_entries(wx: float, wy: float, wz: float) -> tuple[float, ...]:
    """The nine entries, row by row, of ``exp(hat(w)) = I + (sin t / t) hat(w) + ((1 - cos t) / t^2)
    hat(w)^2``, t = |w|, with Taylor series of both coefficients below 1e-4 rad (scalar arithmetic). A
    tuple, so that the compiled filter kernel (estimation.ukf_kernel) runs this same code without
    allocating."""
    t2 = wx * wx + wy * wy + wz * wz
    if t2 < _SMALL_ANGLE_RAD**2:
        a = 1.0 - t2 / 6.0
        b = 0.5 - t2 / 24.0
    else:
        t = math.sqrt(t2)
        a = math.sin(t) / t
        b = (1.0 - math.cos(t)) / t2
    bxy, bxz, byz = b * wx * wy, b * wx * wz, b * wy * wz
    return (1.0 - b * (wy * wy + wz * wz), bxy - a * wz, bxz + a * wy,
            bxy + a * wz, 1.0 - b * (wx * wx + wz * wz), byz - a * wx,
            bxz - a * wy, byz + a * wx, 1.0 - b * (wx * wx + wy * wy))


def exp(w: np.ndarray) -> np.ndarray:
    """Rotation matrix exp(hat(w)) by Rodrigues' formula (``exp_entries``)."""
    wx, wy, wz = w.tolist() if isinstance(w, np.ndarray) else (float(w[0]), float(w[1]), float(w[2]))
    return np.array(exp_entries(wx, wy, wz)).reshape(3, 3)


_TRANSPOSE9 = (0, 3, 6, 1, 4, 7, 2, 5, 8)


def exp_few(w: np.ndarray, with_inverses: bool = False) -> np.ndarray:
    """exp(hat(w_i)) for a handful of rows w (k, 3) -> (k, 3, 3), by the same Rodrigues formula as
    ``exp`` in scalar arithmetic: for k below about 8 this is cheaper than the numpy batch form.
    ``with_inverses`` appends exp(-hat(w_i)) = exp(hat(w_i))^T: (2k, 3, 3)."""
    out: list[float] = []
    inverses: list[float] = []
    for wx, wy, wz in w.tolist():
        r = exp_entries(wx, wy, wz)
        out += r
        if with_inverses:
            inverses += [r[i] for i in _TRANSPOSE9]
    return np.array(out + inverses).reshape(-1, 3, 3)


def log(R: np.ndarray) -> np.ndarray:
    """Rotation vector w with exp(hat(w)) = R and |w| in [0, pi].

    Away from 0 and pi: ``w = t / (2 sin t) vee(R - R^T)`` with ``cos t = (tr R - 1) / 2``.
    Near 0 the series ``t / sin t ~ 1 + t^2/6`` is used; near pi the axis is read off
    ``(R + R^T)/2 = cos t I + (1 - cos t) a a^T`` (largest diagonal), its sign from vee(R - R^T).
    """
    cos_t = 0.5 * (R[0, 0] + R[1, 1] + R[2, 2] - 1.0)
    cos_t = min(1.0, max(-1.0, cos_t))
    skew = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    t = math.acos(cos_t)
    if t < _SMALL_ANGLE_RAD:
        return 0.5 * (1.0 + t * t / 6.0) * skew
    if t < math.pi - _NEAR_PI_RAD:
        return (t / (2.0 * math.sin(t))) * skew
    sym = 0.5 * (R + R.T)
    outer = (sym - cos_t * np.eye(3)) / (1.0 - cos_t)
    k = int(np.argmax(np.diag(outer)))
    axis = outer[:, k] / math.sqrt(outer[k, k])
    if axis @ skew < 0.0:
        axis = -axis
    return t * axis


def plus(R: np.ndarray, xi: np.ndarray) -> np.ndarray:
    """Right retraction ``R exp(hat(xi))``, xi a body-frame rotation vector (paper-notes item 5)."""
    return R @ exp(xi)


def minus(R2: np.ndarray, R1: np.ndarray) -> np.ndarray:
    """Inverse of plus: ``log(R1^T R2)``, so that ``plus(R1, minus(R2, R1)) == R2``."""
    return log(R1.T @ R2)


def attitude_error(R_est: np.ndarray, R_true: np.ndarray) -> np.ndarray:
    """The paper's attitude error vector ``1/2 vee(R^T R_t - (R^T R_t)^T)`` (Section III, Table IV)."""
    E = R_est.T @ R_true
    return 0.5 * np.array([E[2, 1] - E[1, 2], E[0, 2] - E[2, 0], E[1, 0] - E[0, 1]])


# --------------------------------------------------------------------------- batch forms


def hat_batch(w: np.ndarray) -> np.ndarray:
    """hat over an array of vectors: (N, 3) -> (N, 3, 3)."""
    W = np.zeros(w.shape[:-1] + (3, 3))
    W[..., 0, 1] = -w[..., 2]
    W[..., 0, 2] = w[..., 1]
    W[..., 1, 0] = w[..., 2]
    W[..., 1, 2] = -w[..., 0]
    W[..., 2, 0] = -w[..., 1]
    W[..., 2, 1] = w[..., 0]
    return W


def vee_batch(W: np.ndarray) -> np.ndarray:
    """vee over an array of skew matrices: (N, 3, 3) -> (N, 3)."""
    return np.stack([W[..., 2, 1], W[..., 0, 2], W[..., 1, 0]], axis=-1)


def exp_batch(w: np.ndarray) -> np.ndarray:
    """exp(hat(w)) for each row of w (..., 3) -> (..., 3, 3).

    Through scipy's compiled rotation-vector conversion (a unit quaternion
    ``[cos(t/2), sin(t/2) w/t]``, exact near 0), which costs half as much as Rodrigues in numpy
    on the filter's 31 sigma points.
    """
    from scipy.spatial.transform import Rotation  # here: its import costs a quarter second at every start

    w = np.asarray(w, dtype=float)
    flat = w.reshape(-1, 3)
    return Rotation.from_rotvec(flat).as_matrix().reshape(w.shape[:-1] + (3, 3))


def log_batch(R: np.ndarray) -> np.ndarray:
    """log of each rotation (N, 3, 3) -> (N, 3), |w| in [0, pi]; same branches as log()."""
    cos_t = np.clip(0.5 * (np.trace(R, axis1=-2, axis2=-1) - 1.0), -1.0, 1.0)
    t = np.arccos(cos_t)
    skew = vee_batch(R - np.swapaxes(R, -1, -2))
    small = t < _SMALL_ANGLE_RAD
    near_pi = t >= math.pi - _NEAR_PI_RAD
    sin_t = np.where(small | near_pi, 1.0, np.sin(t))
    scale = np.where(small, 0.5 * (1.0 + t * t / 6.0), t / (2.0 * sin_t))
    w = scale[..., None] * skew
    if np.any(near_pi):
        Rp = R[near_pi]
        cp = cos_t[near_pi]
        sym = 0.5 * (Rp + np.swapaxes(Rp, -1, -2))
        outer = (sym - cp[:, None, None] * np.eye(3)) / (1.0 - cp)[:, None, None]
        diag = np.diagonal(outer, axis1=-2, axis2=-1)
        k = np.argmax(diag, axis=-1)
        rows = np.arange(len(k))
        axis = outer[rows, :, k] / np.sqrt(diag[rows, k])[:, None]
        sign = np.where(np.einsum("ni,ni->n", axis, skew[near_pi]) < 0.0, -1.0, 1.0)
        w[near_pi] = (sign * t[near_pi])[:, None] * axis
    return w


def plus_batch(R: np.ndarray, xi: np.ndarray) -> np.ndarray:
    """``R exp(hat(xi))`` for each pair; R (N, 3, 3) or (3, 3), xi (N, 3)."""
    return R @ exp_batch(xi)


def minus_batch(R2: np.ndarray, R1: np.ndarray) -> np.ndarray:
    """``log(R1^T R2)`` for each pair; R1 may be a single (3, 3) rotation."""
    return log_batch(np.swapaxes(R1, -1, -2) @ R2)


def orthonormalize(R: np.ndarray) -> np.ndarray:
    """Nearest rotation in the Frobenius norm (polar decomposition by SVD), single or batch.

    ``R = U S V^T -> U diag(1, 1, det(U V^T)) V^T`` (paper-notes item 5: the weighted mean of
    rotation matrices is not a rotation and must be projected back).
    """
    U, _, Vt = np.linalg.svd(R)
    d = np.sign(np.linalg.det(U @ Vt))
    U = U.copy()
    U[..., :, 2] *= d[..., None] if np.ndim(d) else d
    return U @ Vt


def to_quaternion_wxyz(R: np.ndarray) -> list[float]:
    """Unit quaternion [w, x, y, z] (w >= 0) of a rotation matrix, by Shepperd's method."""
    (m00, m01, m02), (m10, m11, m12), (m20, m21, m22) = np.asarray(R, dtype=float).tolist()
    tr = m00 + m11 + m22
    if tr > 0.0:
        s = 2.0 * math.sqrt(tr + 1.0)
        q = [0.25 * s, (m21 - m12) / s, (m02 - m20) / s, (m10 - m01) / s]
    elif m00 > m11 and m00 > m22:
        s = 2.0 * math.sqrt(1.0 + m00 - m11 - m22)
        q = [(m21 - m12) / s, 0.25 * s, (m01 + m10) / s, (m02 + m20) / s]
    elif m11 > m22:
        s = 2.0 * math.sqrt(1.0 + m11 - m00 - m22)
        q = [(m02 - m20) / s, (m01 + m10) / s, 0.25 * s, (m12 + m21) / s]
    else:
        s = 2.0 * math.sqrt(1.0 + m22 - m00 - m11)
        q = [(m10 - m01) / s, (m02 + m20) / s, (m12 + m21) / s, 0.25 * s]
    return [-c for c in q] if q[0] < 0 else q


def from_quaternion_wxyz(q) -> np.ndarray:
    """Rotation matrix of a quaternion [w, x, y, z] (normalised first)."""
    w, x, y, z = np.asarray(q, dtype=float) / math.sqrt(float(np.dot(q, q)))
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])
