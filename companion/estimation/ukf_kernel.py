"""The production filter's IMU interval as one compiled function (numba): the same equations as
``WindUKF``'s numpy steps, which stay the reference (``tests/test_ukf_kernel.py`` holds the two to
1e-9 on a recorded flight, state and covariance, every step).

Why: the numpy form costs 100-300 us an interval, nearly all of it the overhead of some sixty small
numpy calls on 31-45 sigma points (docs/performance.md "Pi-grade efficiency"); compiled, the
arithmetic itself (about 40k floating-point operations) is what is left.

What one call computes, for the mean (vec, rot), the covariance P in filter order and the inputs of
the interval t_k -> t_k+1 (WindUKF._imu_step, nav_models, nav_state):

- the scaled lower Cholesky factor ``S = sqrt(n + lambda) chol(P)`` (or the one the last update kept)
  and the sigma points ``x (+) +-S_i`` (paper-notes items 3, 5);
- per point the accelerometer's specific force ``y = (-k f e3 + D(R^T (v - v_w)) + R^T Delta1) / m + b
  + b_0`` (paper-notes item 1; D paper eq. 6 with the linear term) and the propagation
  ``a = R (y - b - b_0 + k (f_s e3 - f E_half e3) / m) + g e3``, ``X+ = X Phi^T + a G^T`` (paper eqs. 1,
  3, 5), every rotation right-multiplied by ``E = exp(hat(omega dt))``;
- the weighted mean and the joint covariance of (x_k+1, y_k), the held thrust's error ``+ var c c^T``
  and Q added (NavNoise.thrust_hold_var; WindUKF._add_thrust_error);
- the chi-square gate on ``nu = y_meas - y_mean`` with ``Pyy + R`` (R adapted from the innovations
  where the filter adapts it, AccelNoiseAdapter), then the update in the factor form (paper-notes
  item 4, WindUKF._condition): the Cholesky factor of ``[[Pyy + R, Pxy^T], [Pxy, P-]]`` gives the gain
  and ``P+ = L22 L22^T``, and the correction is retracted onto the mean.

``kinematic_interval`` is the same for the kinematic model (the accelerometer as the input: the INS whose
smoothed states the identification regresses on), with the smoother's gain of the interval
(docs/performance.md "The test suite").

The caller (WindUKF) keeps everything that is not arithmetic: counters, resets, the queues, the smoother's
records. The service runs this compiled ahead of time (``python -m companion.estimation.ukf_kernel --aot``,
which ukf_kernel_api runs once per machine), so that its process never imports numba.
"""

from __future__ import annotations

import math
import os
import sys

import numpy as np
from numba import njit

from companion.estimation.ukf_kernel_slots import (
    FUSED,
    GATED,
    KINEMATIC_SIGNATURE,
    L_BIAS,
    L_DIST,
    L_POS,
    L_SCALE,
    L_VEL,
    L_WIND,
    M_FORCE_DIST,
    M_G,
    M_INV_MASS,
    M_K_LIN,
    M_NEG_HALF_RHO_CD,
    M_OFFSET,
    MODEL_SIZE,
    NEEDS_REPAIR,
    NONFINITE,
    NOT_PD,
    PROPAGATED,
    SIGNATURE,
    SINGULAR,
    UNSOLVED,
)
from companion.model import so3

_rodrigues_entries = njit(cache=True, error_model="numpy", inline="always")(so3.exp_entries)


@njit(cache=True, error_model="numpy", inline="always")
def _rodrigues(wx, wy, wz, out):
    """``exp(hat(w))`` into out (3, 3): so3.exp_entries itself, compiled."""
    r = _rodrigues_entries(wx, wy, wz)
    out[0, 0], out[0, 1], out[0, 2] = r[0], r[1], r[2]
    out[1, 0], out[1, 1], out[1, 2] = r[3], r[4], r[5]
    out[2, 0], out[2, 1], out[2, 2] = r[6], r[7], r[8]


@njit(cache=True, error_model="numpy", inline="always")
def _matmul33(A, B, out):
    for i in range(3):
        for j in range(3):
            out[i, j] = A[i, 0] * B[0, j] + A[i, 1] * B[1, j] + A[i, 2] * B[2, j]


@njit(cache=True, error_model="numpy")
def cholesky_lower(A, out):
    """The lower Cholesky factor of the symmetric A (its lower triangle read) into out, the upper
    triangle zeroed; False, out unfinished, where a pivot is not positive (or not finite): LAPACK
    dpotrf's test."""
    n = A.shape[0]
    for j in range(n):
        s = A[j, j]
        for k in range(j):
            s -= out[j, k] * out[j, k]
        if not s > 0.0:
            return False
        d = math.sqrt(s)
        out[j, j] = d
        inv = 1.0 / d
        for i in range(j + 1, n):
            s = A[i, j]
            for k in range(j):
                s -= out[i, k] * out[j, k]
            out[i, j] = s * inv
        for i in range(j):
            out[i, j] = 0.0
    return True


@njit(cache=True, error_model="numpy", inline="always")
def _sigma_points(vec, rot, P, factor, have_factor, scale, S, X, R):
    """The scaled lower factor ``S = scale chol(P)`` (``scale factor`` where ``have_factor``) into S, and
    the sigma points ``X_0 = x``, ``X_i = x (+) S_i``, ``X_n+i = x (+) -S_i`` into X (rows [dtheta | the
    Euclidean parts]) and R (their rotations ``R exp(hat(dtheta))``): NavStateSpace.sigma_points
    (paper-notes items 3, 5). False, the arrays unfinished, where P is not positive definite."""
    n = S.shape[0]
    m = n - 3
    if have_factor:
        for i in range(n):
            for j in range(n):
                S[i, j] = factor[i, j]
    elif not cholesky_lower(P, S):
        return False
    for i in range(n):
        for j in range(i + 1):
            S[i, j] *= scale
    for j in range(3):
        X[0, j] = 0.0
    for j in range(m):
        X[0, 3 + j] = vec[j]
    for i in range(n):
        for j in range(n):
            X[1 + i, j] = X[0, j] + S[j, i]
            X[1 + n + i, j] = X[0, j] - S[j, i]
    # only the first three columns of S carry attitude: the other points keep the mean's rotation
    for p in range(X.shape[0]):
        for a in range(3):
            for b in range(3):
                R[p, a, b] = rot[a, b]
    E_p = np.empty((3, 3))
    for i in range(1, 4):
        _rodrigues(X[i, 0], X[i, 1], X[i, 2], E_p)
        _matmul33(rot, E_p, R[i])
        _matmul33(rot, E_p.T, R[n + i])  # exp(-hat(w)) = exp(hat(w))^T
    return True


@njit(cache=True, error_model="numpy", inline="always")
def _linear_step(x, rot, body, g, acc, phi_t, g_t, z):
    """One point's propagated Euclidean parts, ``z[3:] = x Phi^T + a G^T`` with ``a = R s + g e3`` (into acc)
    for the body specific force s (paper eqs. 1, 3, 5, with the right-multiplied matrices of
    NavProcessModel._transition), their zeros skipped."""
    for k in range(3):
        acc[k] = rot[k, 0] * body[0] + rot[k, 1] * body[1] + rot[k, 2] * body[2]
    acc[2] += g
    m = x.shape[0]
    for j in range(m):
        v = 0.0
        for k in range(m):
            c = phi_t[k, j]
            if c != 0.0:
                v += x[k] * c
        for k in range(3):
            c = g_t[k, j]
            if c != 0.0:
                v += acc[k] * c
        z[3 + j] = v


@njit(cache=True, error_model="numpy", inline="always")
def _deviations(Z, X, E, w_mean):
    """The weighted mean of Z's columns after the attitude's three (``sum W_i Z_i``), taken out of every
    row, and the attitude deviations of the points after every rotation is right-multiplied by E, exactly
    ``E^T dtheta`` (NavStateSpace.rotated_deviations), into the first three. Returns the means."""
    npts, width = Z.shape
    means = np.zeros(width - 3)
    for p in range(npts):
        w = w_mean[p]
        for j in range(width - 3):
            means[j] += w * Z[p, 3 + j]
    for p in range(npts):
        for j in range(width - 3):
            Z[p, 3 + j] -= means[j]
        for k in range(3):
            Z[p, k] = X[p, 0] * E[0, k] + X[p, 1] * E[1, k] + X[p, 2] * E[2, k]
    return means


@njit(cache=True, error_model="numpy", inline="always")
def _lower_gram(Z, w_cov):
    """The lower triangle of ``sum W_i Z_i Z_i^T``, the upper one zero (the caller mirrors it)."""
    npts, width = Z.shape
    C = np.zeros((width, width))
    for p in range(npts):
        w = w_cov[p]
        zp = Z[p]
        for a in range(width):
            wa = w * zp[a]
            for b in range(a + 1):
                C[a, b] += wa * zp[b]
    return C


@njit(cache=True, error_model="numpy", inline="always")
def _moments(Z, X, E_half, w_mean, w_cov):
    """``E = E_half^2`` (the interval's rotation), the weighted means with Z made deviations (_deviations),
    and the lower triangle of their weighted covariance (_lower_gram)."""
    E = np.empty((3, 3))
    _matmul33(E_half, E_half, E)
    means = _deviations(Z, X, E, w_mean)
    return E, means, _lower_gram(Z, w_cov)


@njit(cache=True, error_model="numpy")
def imu_interval(vec, rot, P, factor, have_factor, measured, scale, w_mean, w_cov, accel_k, gyro_mid,
                 thrust_k, thrust_next, thrust_sd, dt, phi_t, g_t, q_filter, model, layout, gate,
                 noise_var, adapt_b, noise_floor2, noise_ceiling2):
    """One IMU interval (the module docstring). ``factor``: the unscaled lower factor of P when
    ``have_factor``; ``thrust_sd``: the held thrust's 1-sigma (0: a report of now); ``noise_var``: the
    accelerometer's noise variance per axis, updated in place by the innovation where ``adapt_b`` (dt /
    tau) > 0 (AccelNoiseAdapter.update). Returns (status, NIS, vec+, rot+, P+, the factor of P+ (empty
    unless fused), nu)."""
    n = P.shape[0]
    m = n - 3
    npts = 2 * n + 1
    nz = n + 3
    empty2 = np.empty((0, 0))
    nu = np.zeros(3)

    # -- the scaled factor and the sigma points [dtheta | the Euclidean parts]
    S = np.empty((n, n))
    X = np.empty((npts, n))
    R = np.empty((npts, 3, 3))
    if not _sigma_points(vec, rot, P, factor, have_factor, scale, S, X, R):
        return NEEDS_REPAIR, math.nan, vec, rot, P, empty2, nu
    E_p = np.empty((3, 3))

    # -- every point's specific force (y) and propagation, into Z = [dtheta+ | X+ | y]
    inv_mass, g = model[M_INV_MASS], model[M_G]
    i_vel, i_wind, i_dist = layout[L_VEL], layout[L_WIND], layout[L_DIST]
    i_bias, i_scale, i_pos = layout[L_BIAS], layout[L_SCALE], layout[L_POS]
    E_half = np.empty((3, 3))
    h = 0.5 * dt
    _rodrigues(h * gyro_mid[0], h * gyro_mid[1], h * gyro_mid[2], E_half)
    f = thrust_next * inv_mass
    off = np.empty(3)  # (f_s e3 - f E_half e3) / m
    off[0] = -f * E_half[0, 2]
    off[1] = -f * E_half[1, 2]
    off[2] = thrust_k * inv_mass - f * E_half[2, 2]
    Z = np.empty((npts, nz))
    world = np.empty(3)
    dist = np.empty(3)
    body = np.empty(3)
    bdist = np.empty(3)
    acc = np.empty(3)
    for p in range(npts):
        x = X[p, 3:]
        Rp = R[p]
        for k in range(3):
            world[k] = x[i_vel + k] - x[i_wind + k]
            dist[k] = x[i_dist + k] if i_dist >= 0 else model[M_FORCE_DIST + k]
        for k in range(3):  # R^T (v - v_w), R^T Delta1
            body[k] = world[0] * Rp[0, k] + world[1] * Rp[1, k] + world[2] * Rp[2, k]
            bdist[k] = dist[0] * Rp[0, k] + dist[1] * Rp[1, k] + dist[2] * Rp[2, k]
        speed = math.sqrt(body[0] * body[0] + body[1] * body[1] + body[2] * body[2])
        k_thrust = x[i_scale] if i_scale >= 0 else 1.0
        for k in range(3):
            y = (model[M_NEG_HALF_RHO_CD + k] * speed - model[M_K_LIN + k]) * body[k] + bdist[k]
            if k == 2:
                y -= thrust_k * k_thrust
            y *= inv_mass
            if i_bias >= 0:
                y += x[i_bias + k]
            y += model[M_OFFSET + k]
            Z[p, n + k] = y
            s = y + k_thrust * off[k]  # the body specific force the propagation integrates
            if i_bias >= 0:
                s -= x[i_bias + k]
            s -= model[M_OFFSET + k]
            body[k] = s
        _linear_step(x, Rp, body, g, acc, phi_t, g_t, Z[p])

    # -- the weighted means and the deviations (the attitude's exactly E^T dtheta); the joint covariance of
    # (x_k+1, y_k), exactly symmetric
    E, means, C = _moments(Z, X, E_half, w_mean, w_cov)
    if thrust_sd > 0.0:
        col = np.zeros(nz)
        s = -inv_mass * thrust_sd
        hh = 0.5 * dt * dt
        for k in range(3):
            r = rot[k, 2] * s
            col[3 + i_pos + k] = hh * r
            col[3 + i_vel + k] = dt * r
        col[n + 2] = s
        for a in range(nz):
            for b in range(a + 1):
                C[a, b] += col[a] * col[b]
    for a in range(nz):
        for b in range(a):
            C[b, a] = C[a, b]
    P_pred = np.empty((n, n))
    for a in range(n):
        for b in range(n):
            P_pred[a, b] = C[a, b] + q_filter[a, b]
    vec_mean = means[:m].copy()
    rot_mean = np.empty((3, 3))
    _matmul33(rot, E, rot_mean)
    if not measured:
        return PROPAGATED, math.nan, vec_mean, rot_mean, P_pred, empty2, nu

    # -- the accelerometer's gate: NIS = |L^-1 nu|^2 with L L^T = Pyy + R (unscented.cholesky_inverse3)
    r0, r1, r2 = noise_var[0], noise_var[1], noise_var[2]
    pa, pb, pc = C[n, n] + r0, C[n + 1, n], C[n + 2, n]
    pd, pe, pf = C[n + 1, n + 1] + r1, C[n + 2, n + 1], C[n + 2, n + 2] + r2
    if not pa > 0.0:
        return SINGULAR, math.nan, vec_mean, rot_mean, P_pred, empty2, nu
    l11 = math.sqrt(pa)
    l21, l31 = pb / l11, pc / l11
    q22 = pd - l21 * l21
    if not q22 > 0.0:
        return SINGULAR, math.nan, vec_mean, rot_mean, P_pred, empty2, nu
    l22 = math.sqrt(q22)
    l32 = (pe - l31 * l21) / l22
    q33 = pf - l31 * l31 - l32 * l32
    if not q33 > 0.0:
        return SINGULAR, math.nan, vec_mean, rot_mean, P_pred, empty2, nu
    i11, i22, i33 = 1.0 / l11, 1.0 / l22, 1.0 / math.sqrt(q33)
    i21 = -l21 * i11 * i22
    i32 = -l32 * i22 * i33
    i31 = -(l31 * i11 + l32 * i21) * i33
    for k in range(3):
        nu[k] = accel_k[k] - means[m + k]
    if adapt_b > 0.0:  # AccelNoiseAdapter.update: covariance matching, an outlier counted at 4 sigma
        for k in range(3):
            pyy = C[n + k, n + k]
            sample = min(nu[k] * nu[k], 16.0 * (noise_var[k] + pyy)) - pyy
            v = (1.0 - adapt_b) * noise_var[k] + adapt_b * sample
            noise_var[k] = noise_floor2 if v < noise_floor2 else noise_ceiling2 if v > noise_ceiling2 else v
    z0 = i11 * nu[0]
    z1 = i21 * nu[0] + i22 * nu[1]
    z2 = i31 * nu[0] + i32 * nu[1] + i33 * nu[2]
    nis = z0 * z0 + z1 * z1 + z2 * z2
    if not nis <= gate:
        return GATED, nis, vec_mean, rot_mean, P_pred, empty2, nu

    # -- the update in the factor form: chol([[Pyy + R, Pxy^T], [Pxy, P-]]) = [[L11, 0], [Kh, L22]]
    J = np.empty((nz, nz))
    for a in range(3):
        for b in range(a + 1):
            J[a, b] = C[n + a, n + b]
    J[0, 0] += r0
    J[1, 1] += r1
    J[2, 2] += r2
    for a in range(n):
        for b in range(3):
            J[3 + a, b] = C[a, n + b]
        for b in range(a + 1):
            J[3 + a, 3 + b] = P_pred[a, b]
    L = np.empty((nz, nz))
    if not cholesky_lower(J, L):
        return NOT_PD, nis, vec_mean, rot_mean, P_pred, empty2, nu
    L22 = np.empty((n, n))
    for a in range(n):
        for b in range(n):
            L22[a, b] = L[3 + a, 3 + b]
    P_post = np.empty((n, n))
    for a in range(n):
        for b in range(a + 1):
            v = 0.0
            for k in range(b + 1):
                v += L22[a, k] * L22[b, k]
            P_post[a, b] = v
            P_post[b, a] = v
    corr = np.empty(n)
    cc = 0.0
    for a in range(n):
        corr[a] = L[3 + a, 0] * z0 + L[3 + a, 1] * z1 + L[3 + a, 2] * z2
        cc += corr[a] * corr[a]
    if not math.isfinite(cc + P_post[0, 0] + P_post[n - 1, n - 1]):
        return NONFINITE, nis, vec_mean, rot_mean, P_post, empty2, nu
    for j in range(m):
        vec_mean[j] += corr[3 + j]
    _rodrigues(corr[0], corr[1], corr[2], E_p)
    rot_new = np.empty((3, 3))
    _matmul33(rot_mean, E_p, rot_new)
    return FUSED, nis, vec_mean, rot_new, P_post, L22, nu


@njit(cache=True, error_model="numpy")
def kinematic_interval(vec, rot, P, factor, have_factor, scale, w_mean, w_cov, accel_in, gyro_mid, dt, phi_t, g_t,
                       q_filter, g, want_gain):
    """One IMU interval of the kinematic model (an INS: the accelerometer is the input; the identification's
    smoother), ``WindUKF._imu_step_numpy`` with ``UkfConfig(kinematic=True)``: the sigma points of x_k,
    ``a = R E_half a_in + g e3`` with ``a_in`` the interval's mean sample less the calibrated offset
    (NavProcessModel.propagate), ``X+ = X Phi^T + a G^T`` (paper eqs. 1, 3, 5), every rotation right-
    multiplied by ``E = exp(hat(omega dt))``, and ``P- = sum W_i Z_i Z_i^T + Q``.

    With ``want_gain``, the smoother's gain of the interval as WindUKF._record forms it: with dx_i the
    sigma deviations of x_k (the columns of S, plus and minus), ``Cov(x_k, x_k+1) = sum W_i dx_i Z_i^T``
    and ``G = Cov(x_k, x_k+1) P-^-1``, solved with the lower factor L of P-, which is returned for the
    next interval's sigma points. Returns (status, vec+, rot+, P-, L, G): PROPAGATED; NEEDS_REPAIR (P
    not positive definite: the caller repairs its factor and calls again); or UNSOLVED (P- not positive
    definite: no L, and Cov(x_k, x_k+1) in G's place, for the caller to solve)."""
    n = P.shape[0]
    npts = 2 * n + 1
    empty2 = np.empty((0, 0))
    S = np.empty((n, n))
    X = np.empty((npts, n))
    R = np.empty((npts, 3, 3))
    if not _sigma_points(vec, rot, P, factor, have_factor, scale, S, X, R):
        return NEEDS_REPAIR, vec, rot, P, empty2, empty2

    E_half = np.empty((3, 3))
    h = 0.5 * dt
    _rodrigues(h * gyro_mid[0], h * gyro_mid[1], h * gyro_mid[2], E_half)
    a_mid = np.empty(3)  # the sample turned to the interval's middle, in the body frame of its start
    for k in range(3):
        a_mid[k] = E_half[k, 0] * accel_in[0] + E_half[k, 1] * accel_in[1] + E_half[k, 2] * accel_in[2]
    Z = np.empty((npts, n))
    acc = np.empty(3)
    for p in range(npts):
        _linear_step(X[p, 3:], R[p], a_mid, g, acc, phi_t, g_t, Z[p])
    E, means, C = _moments(Z, X, E_half, w_mean, w_cov)
    P_pred = np.empty((n, n))
    for a in range(n):
        for b in range(a + 1):
            P_pred[a, b] = C[a, b] + q_filter[a, b]
            P_pred[b, a] = C[a, b] + q_filter[b, a]
    vec_mean = means.copy()
    rot_mean = np.empty((3, 3))
    _matmul33(rot, E, rot_mean)
    if not want_gain:
        return PROPAGATED, vec_mean, rot_mean, P_pred, empty2, empty2

    # Cov(x_k, x_k+1): dx_0 = 0, and the point pairs +-S_i share their weight
    cross = np.zeros((n, n))
    for i in range(n):
        w = w_cov[1 + i]
        wn = w_cov[1 + n + i]
        for b in range(n):
            zi, zn = w * Z[1 + i, b], wn * Z[1 + n + i, b]
            for a in range(i, n):  # S is lower triangular
                cross[a, b] += S[a, i] * (zi - zn)
    L = np.empty((n, n))
    if not cholesky_lower(P_pred, L):
        return UNSOLVED, vec_mean, rot_mean, P_pred, empty2, cross
    # G^T = P-^-1 Cov^T: L Y = Cov^T, then L^T G^T = Y
    Gt = np.empty((n, n))
    for col in range(n):
        for a in range(n):
            v = cross[col, a]
            for k in range(a):
                v -= L[a, k] * Gt[k, col]
            Gt[a, col] = v / L[a, a]
        for a in range(n - 1, -1, -1):
            v = Gt[a, col]
            for k in range(a + 1, n):
                v -= L[k, a] * Gt[k, col]
            Gt[a, col] = v / L[a, a]
    return PROPAGATED, vec_mean, rot_mean, P_pred, L, Gt.T.copy()


def warm_up(dof: int = 15) -> None:
    """Compile ``imu_interval`` just in time (or load it from numba's cache) by running it once (the service's;
    ``kinematic_interval`` compiles at its first call)."""
    n, m = dof, dof - 3
    npts = 2 * n + 1
    layout = np.array([0, 3, 6, -1, -1, -1], dtype=np.int64)
    model = np.zeros(MODEL_SIZE)
    model[M_INV_MASS], model[M_G] = 1.0, 9.81
    w = np.full(npts, 1.0 / npts)
    imu_interval(np.zeros(m), np.eye(3), np.eye(n), np.eye(n), False, True, 1.0, w, w, np.zeros(3),
                 np.zeros(3), 9.81, 9.81, 0.0, 0.005, np.eye(m), np.zeros((3, m)), np.zeros((n, n)), model,
                 layout, 10.0, np.ones(3), 0.0, 1.0, 1.0)


def build_ahead_of_time(directory: str, name: str) -> None:
    """The extension module ``name`` in ``directory`` (numba.pycc), built in a scratch directory and moved
    into place whole."""
    import tempfile
    import warnings

    from numba.pycc import CC

    with tempfile.TemporaryDirectory(dir=directory) as scratch:
        cc = CC(name)
        cc.output_dir = scratch
        cc.verbose = False
        cc.export("imu_interval", SIGNATURE)(imu_interval.py_func)
        cc.export("kinematic_interval", KINEMATIC_SIGNATURE)(kinematic_interval.py_func)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # numba's notice that pycc will be replaced
            cc.compile()
        (built,) = [f for f in os.listdir(scratch) if f.startswith(name + ".")]
        os.replace(os.path.join(scratch, built), os.path.join(directory, built))


if __name__ == "__main__":
    if len(sys.argv) != 4 or sys.argv[1] != "--aot":
        sys.exit("usage: python -m companion.estimation.ukf_kernel --aot DIRECTORY MODULE_NAME")
    build_ahead_of_time(sys.argv[2], sys.argv[3])
