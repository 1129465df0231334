"""Airframe identification from an ordinary flight in wind: the drag, the thrust curve and scale, the
accelerometer's offset and the thrust axis's tilt, fitted jointly with a slowly varying horizontal wind
(issue 14, part 4).

PX4's ``mc_wind_estimator_tuning.py`` fits its two drag coefficients to a flight with a constant wind;
this is the same idea in 3D and with the thrust. The accelerometer model (paper-notes item 1, the drag
of companion.model.dynamics), per body axis, on the specific force averaged over blocks of
``block_s`` (the averaging takes out the rotors' vibration, which is mostly near the IMU's Nyquist
frequency):

    m a = -f (delta_x, delta_y, 1) - k (.) |v_r| v_r - l (.) v_r + m (b_x, b_y, 0)
    f   = s (1 + s_1 (t - t_0)) T_max sum_i (c u_i^2 + (1 - c) u_i)      (PX4's THR_MDL_FAC form)
    v_r = R^T (v - w(t)),   w(t) = sum_j phi_j(t) (w_N,j, w_E,j, 0)       (hat functions, knots every T_w)

with u_i the rotors' normalised commands from the logged PWM, s the thrust scale and s_1 its drift
(battery sag), c the thrust curve factor, k = rho C_d / 2 and l the quadratic and momentum drag per
body axis, b the accelerometer's offset (x and y: its z is not separable from the thrust scale at a
steady thrust, and the autopilot corrects it), delta the tilt of the thrust axis from body z, and the
wind's knots. The vertical wind is taken as zero over the flight (it is not separable from the thrust
scale and the vertical drag). v and R are the INS's (or the autopilot's attitude).

Nonlinear least squares (scipy's trust region), each axis weighted by its block residual's 1-sigma
(two passes), with a weak smoothness prior on the wind (knot to knot, ``wind_step_sigma_mps``). The
parameter covariance is ``(J^T J)^-1`` with the residuals' scale and their time correlation
(``identification._correlation_inflation``). As in ``identification``, a parameter is not identified
when its 1-sigma exceeds a quarter of the larger of its value and its scale: the least determined one
is pinned at the prior and the fit solved again, until every free one is determined.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import least_squares

from companion.estimation.identification import _correlation_inflation
from companion.model.airframe import Airframe

_E3 = np.array([0.0, 0.0, 1.0])


@dataclass
class WindFitData:
    """A flight on the IMU grid, airborne samples only where ``use`` says."""

    t_s: np.ndarray  # (K,)
    accel_body_mps2: np.ndarray  # (K, 3)
    rotor_u: np.ndarray  # (K, rotors): normalised motor commands behind each sample
    vel_ned_mps: np.ndarray  # (K, 3)
    rot_body_to_ned: np.ndarray  # (K, 3, 3)
    use: np.ndarray  # (K,) bool
    # the thrust curve factor held at this value, not fitted (1 for rotor_u from ESC telemetry, T = T_max u^2)
    thrust_curve_fixed: float | None = None


@dataclass
class WindFitResult:
    values: dict[str, np.ndarray | float]
    std: dict[str, np.ndarray | float]
    identified: dict[str, np.ndarray | bool]
    knots_s: np.ndarray
    wind_knots_ne: np.ndarray  # (J, 2)
    wind_knots_std: np.ndarray  # (J, 2)
    residual_std_mps2: np.ndarray  # (3,) of the block means
    accel_noise_mps2: np.ndarray  # (3,) of the samples about the model, at the IMU rate
    blocks: int
    messages: list[str] = field(default_factory=list)

    def wind_at(self, t_s: np.ndarray) -> np.ndarray:
        """The fitted wind (NED, vertical zero) at the times."""
        w = np.zeros((len(np.atleast_1d(t_s)), 3))
        for i in range(2):
            w[:, i] = np.interp(t_s, self.knots_s, self.wind_knots_ne[:, i])
        return w

    def airframe(self, prior: Airframe) -> Airframe:
        """The prior with every identified parameter replaced: the drag, the thrust curve, the thrust
        scale (into T_max, at the flight's start), and the accelerometer offset the thrust tilt makes at
        hover added to the offset (``accel_offset_body_mps2``: the filter subtracts it)."""
        from dataclasses import replace

        v, ok = self.values, self.identified
        cd = np.where(ok["drag_quadratic_m2"], v["drag_quadratic_m2"], prior.drag_quadratic_m2)
        kl = np.where(ok["drag_linear_kgps"], v["drag_linear_kgps"], prior.drag_linear_kgps)
        motors = prior.motors
        if ok["thrust_scale"]:
            motors = replace(motors, thrust_max_n=motors.thrust_max_n * float(v["thrust_scale"]))
        if ok["thrust_curve_fac"]:
            motors = replace(motors, thrust_curve_fac=float(np.clip(v["thrust_curve_fac"], 0.0, 1.0)))
        offset = np.array(prior.accel_offset_body_mps2, float)
        b = np.where(ok["accel_offset_body_mps2"], v["accel_offset_body_mps2"], 0.0)
        tilt = np.where(ok["thrust_tilt_rad"], v["thrust_tilt_rad"], 0.0)
        offset[:2] = offset[:2] + b - prior.gravity_mps2 * tilt  # -f delta / m at hover, f = m g
        return prior.with_changes(drag_quadratic_m2=cd, drag_linear_kgps=np.maximum(kl, 0.0), motors=motors,
                                  accel_offset_body_mps2=offset)


# name, size, scale (for "identified"), prior value from the airframe
def _layout(prior: Airframe, curve: float | None = None):
    half_rho = 0.5 * prior.air_density_kgm3
    return [
        ("thrust_scale", 1, np.array([1.0]), np.array([1.0])),
        ("thrust_scale_rate_ps", 1, np.array([1e-3]), np.array([0.0])),
        ("thrust_curve_fac", 1, np.array([0.25]), np.array([prior.motors.thrust_curve_fac if curve is None
                                                            else curve])),
        ("drag_quadratic_m2", 3, np.maximum(prior.drag_quadratic_m2, 5e-3),
         np.array(prior.drag_quadratic_m2, float)),
        ("drag_linear_kgps", 3, np.maximum(prior.drag_linear_kgps, 0.05), np.array(prior.drag_linear_kgps, float)),
        ("accel_offset_body_mps2", 2, np.full(2, 0.1), np.zeros(2)),
        ("thrust_tilt_rad", 2, np.full(2, 0.01), np.zeros(2)),
    ], half_rho


def runs(mask: np.ndarray) -> list[np.ndarray]:
    """The indices of each run of consecutive true entries of ``mask``."""
    idx = np.flatnonzero(mask)
    return [run for run in np.split(idx, np.flatnonzero(np.diff(idx) != 1) + 1) if len(run)]


def _blocks(data: WindFitData, block_s: float):
    """Block means over runs of airborne samples ``block_s`` long (a block never spans unused samples)."""
    dt = float(np.median(np.diff(data.t_s)))
    n = max(int(round(block_s / dt)), 1)
    starts = np.array([run[j] for run in runs(data.use) for j in range(0, len(run) - n + 1, n)], int)
    if not len(starts):
        return None
    sel = starts[:, None] + np.arange(n)[None, :]

    def mean(x):
        return x[sel].mean(axis=1)

    R = mean(data.rot_body_to_ned)
    U, _, Vt = np.linalg.svd(R)  # the nearest rotation to the block's mean attitude
    R = U @ Vt
    u = data.rotor_u[sel]
    return {"t": mean(data.t_s), "a": mean(data.accel_body_mps2), "v": mean(data.vel_ned_mps), "R": R,
            "s1": u.sum(axis=2).mean(axis=1), "s2": (u * u).sum(axis=2).mean(axis=1), "sel": sel}


def fit_airframe_with_wind(data: WindFitData, prior: Airframe, knot_s: float = 30.0, block_s: float = 0.1,
                           wind_step_sigma_mps: float = 2.0) -> WindFitResult:
    """The joint fit (module docstring); raises ValueError when the flight is too short."""
    B = _blocks(data, block_s)
    if B is None or len(B["t"]) < 100:
        raise ValueError(f"too little airborne flight to calibrate from ({int(np.sum(data.use))} samples); "
                         "fly at least 20 s")
    layout, half_rho = _layout(prior, data.thrust_curve_fixed)
    sizes = [size for _, size, _, _ in layout]
    offsets = np.concatenate([[0], np.cumsum(sizes)])
    n_par = int(offsets[-1])
    t0, t1 = float(B["t"][0]), float(B["t"][-1])
    J = max(int(math.ceil((t1 - t0) / knot_s)) + 1, 2)
    knots = np.linspace(t0, t1, J)
    phi = np.stack([np.interp(B["t"], knots, np.eye(J)[j]) for j in range(J)], axis=1)  # (N, J)
    m = prior.mass_kg
    t_max = prior.motors.thrust_max_n
    target = m * B["a"]
    RT = np.transpose(B["R"], (0, 2, 1))

    def unpack(x):
        return {name: x[offsets[i]:offsets[i + 1]] for i, (name, *_rest) in enumerate(layout)}, \
            x[n_par:].reshape(J, 2)

    def model(x):
        p, w = unpack(x)
        s = p["thrust_scale"][0] * (1.0 + p["thrust_scale_rate_ps"][0] * (B["t"] - t0))
        c = p["thrust_curve_fac"][0]
        f = s * t_max * (c * B["s2"] + (1.0 - c) * B["s1"])
        wind = np.zeros((len(f), 3))
        wind[:, :2] = phi @ w
        v_r = np.einsum("nij,nj->ni", RT, B["v"] - wind)
        speed = np.linalg.norm(v_r, axis=1, keepdims=True)
        k = half_rho * p["drag_quadratic_m2"]
        F = -k * speed * v_r - p["drag_linear_kgps"] * v_r
        F[:, 2] -= f
        F[:, 0] += -f * p["thrust_tilt_rad"][0] + m * p["accel_offset_body_mps2"][0]
        F[:, 1] += -f * p["thrust_tilt_rad"][1] + m * p["accel_offset_body_mps2"][1]
        return F

    weights = np.ones(3)
    smooth_w = 1.0 / wind_step_sigma_mps

    def residual(x_free, free, x_full):
        x = x_full.copy()
        x[free] = x_free
        r = (target - model(x)) * weights
        w = x[n_par:].reshape(J, 2)
        return np.concatenate([r.reshape(-1), (np.diff(w, axis=0) * smooth_w).reshape(-1)])

    x = np.concatenate([np.concatenate([pv for *_rest, pv in layout]), np.zeros(2 * J)])
    prior_x = x.copy()
    scales = np.concatenate([np.concatenate([sc for _, _, sc, _ in layout]), np.full(2 * J, 1.0)])
    names = [(name, i) for name, size, _, _ in layout for i in range(size)]
    free = np.ones(len(x), bool)
    if data.thrust_curve_fixed is not None:
        free[offsets[[name for name, *_r in layout].index("thrust_curve_fac")]] = False
    messages: list[str] = []
    std = np.zeros(len(x))
    for attempt in range(n_par + 1):
        for _ in range(2):  # weights from the residual of the pass before
            sol = least_squares(residual, x[free], args=(free, x), x_scale=scales[free], method="trf")
            x[free] = sol.x
            r = target - model(x)
            weights = 1.0 / np.maximum(r.std(axis=0), 1e-6)
        Jm = sol.jac
        r_w = (target - model(x)) * weights
        sigma2 = float(np.sum(r_w**2)) / max(r_w.size - int(free.sum()), 1)
        cov = sigma2 * np.linalg.pinv(Jm.T @ Jm) * _correlation_inflation(r_w)
        std[:] = 0.0
        std[free] = np.sqrt(np.maximum(np.diag(cov), 0.0))
        ratio = [std[i] / (0.25 * max(abs(x[i]), scales[i])) if free[i] else 0.0 for i in range(n_par)]
        worst = int(np.argmax(ratio))
        if ratio[worst] <= 1.0 or attempt == n_par:
            break
        # pin the least determined one only: two collinear parameters (the offset and the tilt at a steady
        # thrust) are each weak together, and one of them is determined once the other is pinned
        free[worst] = False
        x[worst] = prior_x[worst]
        name, axis = names[worst]
        messages.append(f"{name}[{axis}]: not identified: the flight did not excite it; kept the prior")
    p, w = unpack(x)
    sd, _ = unpack(std)
    ok_flat = free[:n_par]
    ok = {name: ok_flat[offsets[i]:offsets[i + 1]].copy() for i, (name, *_r) in enumerate(layout)}
    values: dict = {name: p[name].copy() for name, *_r in layout}
    stds: dict = {name: sd[name].copy() for name, *_r in layout}
    for name in ("thrust_scale", "thrust_scale_rate_ps", "thrust_curve_fac"):
        values[name], stds[name], ok[name] = float(values[name][0]), float(stds[name][0]), bool(ok[name][0])
    # the accelerometer's own noise: the samples about the fitted model, at the IMU rate
    sel = B["sel"]
    per_sample = data.accel_body_mps2[sel] - B["a"][:, None, :]
    resid_blocks = (target - model(x)) / m
    noise = np.sqrt(np.mean(per_sample.reshape(-1, 3) ** 2, axis=0) + np.mean(resid_blocks**2, axis=0))
    return WindFitResult(values, stds, ok, knots, w.copy(), std[n_par:].reshape(J, 2), resid_blocks.std(axis=0),
                         noise, len(B["t"]), messages)
