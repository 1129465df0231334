"""Process and measurement models of the production wind filter, over whole sigma-point batches.

Process over one IMU interval dt, with the gyro and the motor thrust as inputs (no body-rate state,
so no torque model and no Delta2 are needed):

    E      = exp(hat(omega dt)),  omega the mean of the two gyro samples bounding the interval
    R+     = R E                                                  (paper eq. 3, integrated)
    a      = g e3 + (1/m) (-f R_mid e3 + R D(R^T (v - v_w)) + Delta1)   (paper eq. 5)
             R_mid = R exp(hat(omega dt / 2)): thrust direction at mid-interval
    v+     = v + a dt,   x+ = x + v dt + a dt^2 / 2               (paper eqs. 1, 5)
    [v_w, w_dot]+ = F_w [v_w, w_dot]                              (wind_process.WindProcess)
    Delta1+ = Delta1

The drag at the start of the interval is the accelerometer model's: with ``s`` the specific force
predicted there for a thrust f_s, ``a = R (s + (f_s e3 - f E_half e3) / m) + g e3``, since
``R R^T Delta1 = Delta1``. The filter passes the ``s`` it has already computed for the accelerometer
update, so the drag law is evaluated once per sigma point and interval.

The attitude deviation of a propagated point from the propagated mean is exactly ``E^T dtheta``:
every point shares the gyro input, ``(R E)^T R exp(dtheta) E = exp(E^T dtheta)``.

Accelerometer (paper-notes item 1; fused as a measurement of the drag, paper-notes item 6):

    a_imu = (-k f e3 + D(R^T (v - v_w)) + R^T Delta1) / m + b + b_0 + n_a,   D as in companion.model.dynamics

with, where the layout carries them, the accelerometer offset b (body; else 0) and the thrust scale k
(else 1), both random walks, and b_0 the airframe's calibrated offset (``accel_offset_body_mps2``,
companion calibrate); the propagation then uses ``a = R (s - b - b_0 + k (f_s e3 - f E_half e3) / m)
+ g e3`` and the thrust ``k f`` (project model for issue 14: the real logs' residual body-fixed specific
force and thrust error).

GPS position: ``x_gps = x + n_p`` (linear; fused by the exact Kalman update).
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np

from companion.estimation.nav_state import NavLayout
from companion.estimation.wind_process import DIAG_CROSS, DIAG_CROSS_T, DIAG_UPPER, WindProcess
from companion.model import so3
from companion.model.airframe import Airframe
from companion.model.dynamics import RigidBodyModel


@dataclass(frozen=True)
class NavNoise:
    """Process noise densities and measurement noise (paper-notes item 9: chosen, documented in
    docs/estimator.md). Densities are per sqrt(s); measurement sigmas per sample."""

    q_pos: float = 0.001  # m / sqrt(s)
    q_vel: float = 0.05  # m/s / sqrt(s): unmodelled specific force
    q_att: float = 0.0005  # rad / sqrt(s): gyro bias instability, beyond white gyro noise
    gyro_noise_rps: float = 0.009  # per sample (paper Table I)
    q_force_dist: float = 0.002  # N / sqrt(s), when Delta1 is estimated online
    q_accel_bias: float = 0.005  # m/s^2 / sqrt(s), when the accelerometer offset is estimated
    q_thrust_scale: float = 0.002  # 1 / sqrt(s): battery sag and prop wear, when the thrust scale is estimated
    accel_noise_mps2: float = 0.097  # per sample (paper Table I); the floor when adapted
    # The accelerometer noise adapted from the innovations (AccelNoiseAdapter), up to this 1-sigma per
    # axis; None: fixed at accel_noise_mps2 (the paper's setting)
    accel_noise_max_mps2: float | None = None
    accel_noise_tau_s: float = 5.0  # the adaptation's time constant
    # where the adapted noise comes from: "innovations" (covariance matching, AccelNoiseAdapter) or
    # "vibration" (the samples' own content above the band any wind can move, VibrationNoise): only the
    # latter leaves the accelerometer's NIS a test of the model (docs/estimator.md)
    accel_noise_source: str = "innovations"
    vibration_window_s: float = 0.5  # VibrationNoise: the samples' local mean is over this long
    gps_pos_noise_m: float = 0.1
    gps_alt_noise_m: float = 0.1
    autopilot_velocity_noise_mps: float = 0.0  # > 0: the autopilot's velocity is fused with this 1-sigma
    # the correlation time of the autopilot's velocity error (s): its own estimate of the same GPS is wrong
    # in the same way for seconds, so each of its samples carries only dt / (2 tau) of a sample's information
    autopilot_velocity_correlation_s: float = 0.0
    # > 0: the receiver's own horizontal velocity (GPS_RAW_INT vel and cog) fused with this 1-sigma
    gps_vel_noise_mps: float = 0.0
    # > 0: the autopilot's attitude (ATTITUDE_QUATERNION) is fused with this 1-sigma per axis (rad); for
    # IMU streams too slow for the gyro to carry the attitude (10 Hz: ArduPilot's default rates)
    autopilot_attitude_noise_rad: float = 0.0
    # the held thrust between motor reports (thrust_hold_var; measured by bench/thrust_hold.py)
    thrust_hold_q_n2ps: float = 1.2  # N^2/s: its random walk
    thrust_hold_rate_nps: float = 2.5  # N/s: its unknown rate of change
    thrust_hold_max_std_n: float = 2.5  # N: how far it wanders from the last report at most

    def thrust_hold_var(self, age_s: float, dt_s: float) -> float:
        """Variance (N^2) of the true thrust about a motor report ``age_s`` old, for one accelerometer
        sample of an interval ``dt_s`` (project model, docs/estimator.md "The thrust between motor
        reports"): ``min(q_T a + (r_T a)^2, sigma_max^2) max(1, min(a, a_max) / dt)``.

        The error is one and the same for every sample since the report, so its variance is counted
        once per a / dt samples instead of being averaged away by them; beyond ``a_max``, the age at
        which the model reaches sigma_max, the thrust has wandered as far as it goes and older errors
        are taken as independent. An infinite age (no report yet) is finite. Zero for a report of now
        (the paper's setting).
        """
        if not age_s > 0.0:
            return 0.0
        q, r, cap = self.thrust_hold_q_n2ps, self.thrust_hold_rate_nps, self.thrust_hold_max_std_n ** 2
        a = min(age_s, 1e6)  # an infinite age would make inf * 0 of a zero parameter
        var = q * a + (r * a) ** 2
        if var >= cap:
            var = cap
            if r > 0.0:  # the root of q a + (r a)^2 = sigma_max^2
                age_s = (math.sqrt(q * q + 4.0 * r * r * cap) - q) / (2.0 * r * r)
            elif q > 0.0:
                age_s = cap / q
        return var * max(1.0, age_s / dt_s) if dt_s > 0.0 else var


TRANSITION_CACHE_SIZE = 64  # intervals (us) whose transition is kept


class NavProcessModel:
    def __init__(self, airframe: Airframe, layout: NavLayout, wind: WindProcess, noise: NavNoise,
                 kinematic: bool = False, specific_force: AccelerometerModel | None = None):
        self.kinematic = kinematic
        self.specific_force = specific_force or AccelerometerModel(airframe, layout, noise)
        self.layout = layout
        self.wind = wind
        self.noise = noise
        self.inv_mass = 1.0 / airframe.mass_kg
        self.g = airframe.gravity_mps2
        if layout.wind_rate != (wind.kind == "constant_rate"):
            raise ValueError("the layout's wind-rate block must match the wind process model")
        self._cache: dict[int, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}  # (Phi^T, G^T, Q) per us of dt
        self._wind_dim = 6 if layout.wind_rate else 3
        walks = [(layout.tangent_slice(name), q) for carried, name, q in (
            (layout.force_disturbance, "force_dist", noise.q_force_dist), (layout.accel_bias, "accel_bias",
             noise.q_accel_bias), (layout.thrust_scale, "thrust_scale", noise.q_thrust_scale)) if carried]
        self._walks = [(sl.stop - sl.start, q) for sl, q in walks]  # random walks: (their dof, q)
        diagonal = np.array(list(range(9)) + [i for sl, _ in walks for i in range(sl.start, sl.stop)])
        self._q_diagonal = (diagonal, diagonal)
        self._pos, self._vel = layout.vector_slice("pos"), layout.vector_slice("vel")
        self._bias = layout.vector_slice("accel_bias") if layout.accel_bias else None
        self._scale = layout.vector_slice("thrust_scale") if layout.thrust_scale else None
        offset = np.asarray(airframe.accel_offset_body_mps2, float)
        self._offset = offset if np.any(offset != 0.0) else None  # the calibrated sensor offset

    def _transition(self, dt: float):
        """(Phi^T, G^T, Q) over ``dt``: the linear part of the model on the Euclidean vector as right-multiplied
        matrices, ``X+ = X Phi^T + a G^T`` (position by velocity, wind by its rate, the rate by F_w), and the
        process noise. Q: position and velocity random walks (the kinematic model's accelerometer noise as an
        input), the mid-point of two white gyro samples plus bias instability, the wind process's block, and
        the random walks of the carried disturbance, offset and thrust scale."""
        # kept per microsecond of the interval (the vehicle clock's resolution): a real log's intervals jitter over
        # a few dozen values, a simulated one's differ in the last bits
        key = round(dt * 1e6)
        hit = self._cache.get(key)
        if hit is not None:
            return hit
        Fw, Qw = self.wind.transition(dt)
        L, nz = self.layout, self.noise
        q_vel2 = nz.q_vel**2 * dt
        if self.kinematic:  # the accelerometer's white noise enters as an input
            q_vel2 += 0.5 * (nz.accel_noise_mps2 * dt) ** 2
        q_att2 = 0.5 * (nz.gyro_noise_rps * dt) ** 2 + nz.q_att**2 * dt
        diagonal = [nz.q_pos**2 * dt] * 3 + [q_vel2] * 3 + [q_att2] * 3
        for n, q in self._walks:
            diagonal += [q**2 * dt] * n
        # filled from index arrays made once: this runs at every new interval
        Q = np.zeros((L.dof, L.dof))
        Q[self._q_diagonal] = diagonal
        k = self._wind_dim
        Q[9 : 9 + k, 9 : 9 + k] = Qw
        m = L.dof - 3
        PhiT = np.eye(m)
        PhiT[DIAG_CROSS_T] = dt  # position by velocity
        PhiT[6 : 6 + k, 6 : 6 + k] = Fw.T
        GT = np.zeros((3, m))
        GT[DIAG_UPPER] = 0.5 * dt * dt
        GT[DIAG_CROSS] = dt
        if len(self._cache) >= TRANSITION_CACHE_SIZE:
            self._cache.clear()
        self._cache[key] = hit = (PhiT, GT, Q)
        return hit

    def noise_covariance(self, dt: float) -> np.ndarray:
        return self._transition(dt)[2]

    def propagate(self, X: np.ndarray, rot: np.ndarray, thrust_n: float, gyro_rps: np.ndarray, dt: float,
                  accel_input_body: np.ndarray | None = None):
        """Propagate every sigma point over dt.

        X: Euclidean parts (N, dof - 3) in NavState.vector() order; rot: (N, 3, 3).
        With ``accel_input_body`` the model is kinematic (an INS): ``a = R_mid a_imu + g e3``, with no
        drag, thrust or disturbance model; the identification uses it so that the parameters it
        estimates cannot bias the states it regresses on.
        Returns (X+, rot+, E) with E = exp(hat(omega dt)).
        """
        if accel_input_body is None:
            s = self.specific_force.predict(X, rot, thrust_n)
            Xn, E = self.propagate_from_specific_force(X, rot, s, thrust_n, thrust_n, gyro_rps, dt)
            return Xn, rot @ E, E
        PhiT, GT, _ = self._transition(dt)
        E_half = so3.exp(0.5 * gyro_rps * dt)
        if self._offset is not None:
            accel_input_body = accel_input_body - self._offset
        acc = rot @ (E_half @ accel_input_body)
        acc[:, 2] += self.g
        Xn = X @ PhiT
        Xn += acc @ GT
        return Xn, rot @ (E_half @ E_half), E_half @ E_half

    def propagate_from_specific_force(self, X: np.ndarray, rot: np.ndarray, specific_force_body: np.ndarray,
                                      specific_force_thrust_n: float, thrust_n: float, gyro_rps: np.ndarray,
                                      dt: float, out: np.ndarray | None = None):
        """The full model (module docstring) from each point's specific force ``s`` at the start of the
        interval, predicted for the thrust ``f_s``: ``a = R (s + (f_s e3 - f E_half e3) / m) + g e3``.

        Returns (X+, E) with E = exp(hat(omega dt)); every point's rotation becomes ``R E``. X+ is
        written to ``out`` when given.
        """
        PhiT, GT, _ = self._transition(dt)
        h = 0.5 * dt
        E_half = so3.exp([h * gyro_rps[0], h * gyro_rps[1], h * gyro_rps[2]])
        tx, ty, tz = E_half[:, 2].tolist()
        f = thrust_n * self.inv_mass
        offset = np.array([-f * tx, -f * ty, specific_force_thrust_n * self.inv_mass - f * tz])
        if self._scale is not None:
            body = specific_force_body + X[:, self._scale] * offset
        else:
            body = specific_force_body + offset
        if self._bias is not None:
            body -= X[:, self._bias]
        if self._offset is not None:
            body -= self._offset
        acc = np.einsum("nij,nj->ni", rot, body)
        acc[:, 2] += self.g
        Xn = np.matmul(X, PhiT, out=out)
        Xn += acc @ GT
        return Xn, E_half @ E_half

    def thrust_column(self, rot: np.ndarray, dt: float, scale: float, out: np.ndarray) -> None:
        """``scale`` times the derivative of the propagated Euclidean parts by the thrust (at the rotation
        ``rot``), into ``out``: ``a = ... - R e3 f / m`` moves ``x`` by ``dt^2/2 a`` and ``v`` by ``dt a``
        (paper eqs. 1, 5). The thrust-hold error's column (WindUKF._add_thrust_error)."""
        s = -self.inv_mass * scale
        r0, r1, r2 = rot[0, 2] * s, rot[1, 2] * s, rot[2, 2] * s
        h = 0.5 * dt * dt
        out[self._pos] = (h * r0, h * r1, h * r2)
        out[self._vel] = (dt * r0, dt * r1, dt * r2)

    def set_force_disturbance(self, force_dist_ned: np.ndarray) -> None:
        """Delta1 used when it is not a state (from calibration)."""
        self.specific_force.set_force_disturbance(force_dist_ned)


class AccelerometerModel:
    """``a_imu = (-k f e3 + D(R^T (v - v_w)) + R^T Delta1) / m + b + b_0`` for every sigma point (k = 1 and
    b = 0 where the layout does not carry them; b_0 the airframe's calibrated ``accel_offset_body_mps2``,
    a sensor offset: the propagation takes it out again, as it does b)."""

    def __init__(self, airframe: Airframe, layout: NavLayout, noise: NavNoise):
        self.body = RigidBodyModel(airframe)
        self.layout = layout
        self.inv_mass = 1.0 / airframe.mass_kg
        self.R = np.eye(3) * noise.accel_noise_mps2**2
        self._force_dist = np.zeros(3)
        self._vel, self._wind = layout.vector_slice("vel"), layout.vector_slice("wind")
        self._dist = layout.vector_slice("force_dist") if layout.force_disturbance else None
        self._bias = layout.vector_slice("accel_bias") if layout.accel_bias else None
        self._scale = layout.vector_slice("thrust_scale").start if layout.thrust_scale else None
        offset = np.asarray(airframe.accel_offset_body_mps2, float)
        self._offset = offset if np.any(offset != 0.0) else None
        self._world = np.zeros((0, 2, 3))  # per point: [v - v_w, Delta1], rotated to body in one product

    def set_force_disturbance(self, force_dist_ned: np.ndarray) -> None:
        self._force_dist = np.asarray(force_dist_ned, float)
        self._world[:, 1] = self._force_dist

    def thrust_column(self, scale: float, out: np.ndarray) -> None:
        """``scale`` times the derivative of the predicted specific force by the thrust, ``-e3 / m``."""
        out[0] = out[1] = 0.0
        out[2] = -self.inv_mass * scale

    def predict(self, X: np.ndarray, rot: np.ndarray, thrust_n: float, out: np.ndarray | None = None) -> np.ndarray:
        """Specific force of every point (N, 3), written to ``out`` when given."""
        world = self._world
        if world.shape[0] != X.shape[0]:
            world = self._world = np.empty((X.shape[0], 2, 3))
            world[:, 1] = self._force_dist
        np.subtract(X[:, self._vel], X[:, self._wind], out=world[:, 0])
        if self.layout.force_disturbance:
            world[:, 1] = X[:, self._dist]
        body = np.matmul(world, rot)  # rows R_i^T (v_i - v_w,i) and R_i^T Delta1
        a = self.body.drag_body(body[:, 0])
        a += body[:, 1]
        if self._scale is None:
            a[:, 2] -= thrust_n
        else:
            a[:, 2] -= thrust_n * X[:, self._scale]
        a = np.multiply(a, self.inv_mass, out=out)
        if self._bias is not None:
            a += X[:, self._bias]
        if self._offset is not None:
            a += self._offset
        return a


class AccelNoiseAdapter:
    """The accelerometer's measurement noise, measured from its innovations (project model for issue 14:
    a real multirotor's vibration is 1-3 m/s^2 1-sigma at the IMU rate, twenty times the paper's 0.097).

    Per body axis i, with the innovation ``nu_i`` and its predicted variance before noise ``Pyy_ii``
    (the sigma points' spread): ``r_i <- (1 - b) r_i + b (min(nu_i^2, 16 (r_i + Pyy_ii)) - Pyy_ii)``,
    ``b = dt / tau``, clipped to ``[floor^2, ceiling^2]``: the innovation's variance is ``Pyy + R``
    (a covariance-matching estimate, as in Sage-Husa adaptive filtering), so an exponential average of
    ``nu^2 - Pyy`` measures R. A sample beyond 4 sigma of the current innovation variance counts as
    4 sigma, so one outlier cannot blow R up, while a real rise in vibration is followed within tau.
    Every sample counts, gated or not, so a rise in vibration cannot lock the filter out. The R used for
    a sample is the one before it (the sample does not vouch for itself).
    """

    from_innovations = True

    def __init__(self, floor_mps2: float, ceiling_mps2: float, tau_s: float):
        self.floor2, self.ceiling2 = floor_mps2**2, max(ceiling_mps2, floor_mps2) ** 2
        self.tau_s = tau_s
        self.var = [self.floor2] * 3

    def start_from(self, var) -> None:
        """Start from a measured variance per axis (clipped to the floor and the ceiling)."""
        self.var = [min(max(float(v), self.floor2), self.ceiling2) for v in var]

    def update(self, nu, pyy_diag, dt_s: float) -> None:
        b = min(1.0, dt_s / self.tau_s)
        lo, hi = self.floor2, self.ceiling2
        var = self.var
        for i in range(3):
            p = pyy_diag[i]
            sample = min(nu[i] * nu[i], 16.0 * (var[i] + p)) - p
            v = (1.0 - b) * var[i] + b * sample
            var[i] = lo if v < lo else hi if v > hi else v


class VibrationNoise:
    """The accelerometer's noise from the samples themselves, in the band no wind can move (project model
    for issue 24; docs/estimator.md "The accelerometer's noise").

    The drag follows the wind through the airframe's slow dynamics: over ``W`` = ``vibration_window_s``
    (0.5 s) the wind's share of a sample's departure from the samples' local mean is hundredths of m/s^2,
    while the rotors' vibration puts 1-3 m/s^2 there. Per body axis, with ``s_k`` the sample less the
    held thrust's part (``a_z + f / m``: a commanded thrust change is the model's, not noise) and ``m_k``
    the mean of the last N samples of the window (N >= 3, the sample included),

        r_i <- (1 - b) r_i + b (N / (N - 1)) (s_k - m_k)^2,   b = dt / tau,  clipped to [floor^2, ceiling^2]

    ``(N / (N - 1))`` makes it unbiased for white noise. The innovations never enter, so a model error
    (a wrong thrust, a wrong drag, a wind the model cannot follow) shows in the NIS instead of being
    absorbed into R: covariance matching (AccelNoiseAdapter) drives the NIS to its dof whatever the model.
    The same interface as AccelNoiseAdapter (``var``, ``floor2``, ``ceiling2``, ``tau_s``, ``start_from``);
    ``update`` is a no-op and ``from_innovations`` is False, so the filter does not adapt R from them.
    """

    from_innovations = False

    def __init__(self, floor_mps2: float, ceiling_mps2: float, tau_s: float, window_s: float, inv_mass: float):
        self.floor2, self.ceiling2 = floor_mps2**2, max(ceiling_mps2, floor_mps2) ** 2
        self.tau_s = tau_s
        self.window_s = window_s
        self.inv_mass = inv_mass
        self.var = [self.floor2] * 3
        self._window: deque[tuple[float, float, float, float]] = deque()  # (t_s, s_x, s_y, s_z)
        self._sums = [0.0, 0.0, 0.0]
        self._last_t: float | None = None

    def start_from(self, var) -> None:
        self.var = [min(max(float(v), self.floor2), self.ceiling2) for v in var]

    def update(self, nu, pyy_diag, dt_s: float) -> None:
        """Not from the innovations (class docstring)."""

    def sample(self, t_s: float, accel, thrust_n: float) -> None:
        """One accelerometer sample (body FRD, m/s^2) and the thrust (N) held with it."""
        s = (float(accel[0]), float(accel[1]), float(accel[2]) + thrust_n * self.inv_mass)
        win, sums = self._window, self._sums
        win.append((t_s, *s))
        for i in range(3):
            sums[i] += s[i]
        while len(win) > 3 and win[0][0] <= t_s - self.window_s:
            old = win.popleft()
            for i in range(3):
                sums[i] -= old[i + 1]
        dt = t_s - self._last_t if self._last_t is not None else 0.0
        self._last_t = t_s
        n = len(win)
        if n < 3 or not dt > 0.0:
            return
        b = min(1.0, dt / self.tau_s)
        gain = n / (n - 1.0)
        lo, hi, var = self.floor2, self.ceiling2, self.var
        for i in range(3):
            d = s[i] - sums[i] / n
            v = (1.0 - b) * var[i] + b * gain * d * d
            var[i] = lo if v < lo else hi if v > hi else v
