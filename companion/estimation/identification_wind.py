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
from dataclasses import dataclass, field, replace

import numpy as np
from scipy.optimize import least_squares

from companion.estimation.identification import _correlation_inflation, identified_parts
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
    knot_flight: np.ndarray | None = None  # (J,) each knot's flight, in a joint fit of several flights

    def wind_at(self, t_s: np.ndarray, flight: int = 0) -> np.ndarray:
        """The fitted wind (NED, vertical zero) at the times (of ``flight``, in a joint fit of several)."""
        mine = slice(None) if self.knot_flight is None else self.knot_flight == flight
        w = np.zeros((len(np.atleast_1d(t_s)), 3))
        for i in range(2):
            w[:, i] = np.interp(t_s, self.knots_s[mine], self.wind_knots_ne[mine, i])
        return w

    def airframe(self, prior: Airframe) -> Airframe:
        """The prior with every identified parameter replaced: the drag, the thrust curve, the thrust
        scale (into T_max, at the flight's start), and the accelerometer offset the thrust tilt makes at
        hover added to the offset (``accel_offset_body_mps2``: the filter subtracts it)."""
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
                                  accel_offset_body_mps2=offset, identified=identified_parts(prior, ok))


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


@dataclass
class WindFitBlocks:
    """A flight reduced to what the fit needs: its specific force and the rest averaged over blocks of ``block_s``
    (fit_blocks), so that many flights' blocks can be fitted jointly without holding their samples."""

    t_s: np.ndarray  # (N,) the blocks' mean times, on their flight's clock
    accel_body_mps2: np.ndarray  # (N, 3)
    vel_ned_mps: np.ndarray  # (N, 3)
    rot_body_to_ned: np.ndarray  # (N, 3, 3): the rotation nearest to the block's mean attitude
    sum_u: np.ndarray  # (N,) sum over the rotors of u, the block's mean
    sum_u2: np.ndarray  # (N,) sum over the rotors of u^2, the block's mean
    within_sq_mps2: np.ndarray  # (N, 3) sum over the block's samples of (a - the block's mean)^2
    block_samples: int
    thrust_curve_fixed: float | None = None
    flight: np.ndarray | None = None  # (N,) which flight each block is of (joined_blocks); None: one flight

    @property
    def flight_index(self) -> np.ndarray:
        """(N,) each block's flight: ``flight``, or all 0 for one flight's blocks."""
        return self.flight if self.flight is not None else np.zeros(len(self.t_s), int)

    def scale_rotor_thrust(self, factor: float) -> WindFitBlocks:
        """The same blocks with every rotor's thrust T_max u^2 times ``factor`` (u times its square root): a
        flight whose ESC thrust coefficient started elsewhere, put on another's."""
        return replace(self, sum_u=self.sum_u * math.sqrt(factor), sum_u2=self.sum_u2 * factor)


def joined_blocks(flights: list[WindFitBlocks]) -> WindFitBlocks:
    """Several flights' blocks as one set for a joint fit: each keeps its own clock, its own wind and the origin
    of its thrust drift (``flight``). They must share the block length and the thrust curve's handling."""
    if len({b.block_samples for b in flights}) > 1 or len({b.thrust_curve_fixed for b in flights}) > 1:
        raise ValueError("the flights' blocks differ in length or in how their thrust curve is held: "
                         "they cannot be fitted together")
    cat = {name: np.concatenate([getattr(b, name) for b in flights]) for name in
           ("t_s", "accel_body_mps2", "vel_ned_mps", "rot_body_to_ned", "sum_u", "sum_u2", "within_sq_mps2")}
    flight = np.concatenate([np.full(len(b.t_s), i) for i, b in enumerate(flights)])
    return WindFitBlocks(**cat, block_samples=flights[0].block_samples,
                         thrust_curve_fixed=flights[0].thrust_curve_fixed, flight=flight)


def fit_blocks(data: WindFitData, block_s: float = 0.1) -> WindFitBlocks | None:
    """Block means over runs of airborne samples ``block_s`` long (a block never spans unused samples); None
    where there is no whole block."""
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
    u = data.rotor_u[sel]
    a = mean(data.accel_body_mps2)
    within = ((data.accel_body_mps2[sel] - a[:, None, :]) ** 2).sum(axis=1)
    return WindFitBlocks(mean(data.t_s), a, mean(data.vel_ned_mps), U @ Vt, u.sum(axis=2).mean(axis=1),
                         (u * u).sum(axis=2).mean(axis=1), within, n, data.thrust_curve_fixed)


def _wind_knots(B: WindFitBlocks, knot_s: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(knot times, each knot's flight, phi (N, J)): each flight's knots ``knot_s`` apart or closer over its own
    blocks, the hat functions of a block those of its flight's knots only."""
    flight = B.flight_index
    knots, owner, columns = [], [], []
    for f in np.unique(flight):
        rows = flight == f
        t = B.t_s[rows]
        J = max(int(math.ceil((t[-1] - t[0]) / knot_s)) + 1, 2)
        k = np.linspace(t[0], t[-1], J)
        col = np.zeros((len(B.t_s), J))
        col[rows] = np.stack([np.interp(t, k, np.eye(J)[j]) for j in range(J)], axis=1)
        knots.append(k)
        owner.append(np.full(J, f))
        columns.append(col)
    return np.concatenate(knots), np.concatenate(owner), np.concatenate(columns, axis=1)


class _WindModel:
    """The module docstring's force model on a set of blocks, ``m a = F(x)``, and its Jacobian dF/dx, with x the
    layout's parameters then the wind knots (J, 2) row by row."""

    def __init__(self, B: WindFitBlocks, prior: Airframe, phi: np.ndarray):
        self.layout, self.half_rho = _layout(prior, B.thrust_curve_fixed)
        self.offsets = np.concatenate([[0], np.cumsum([size for _, size, _, _ in self.layout])])
        self.n_par = int(self.offsets[-1])
        self.at = {name: int(self.offsets[i]) for i, (name, *_r) in enumerate(self.layout)}
        self.B, self.phi, self.J = B, phi, phi.shape[1]
        self.m, self.t_max = prior.mass_kg, prior.motors.thrust_max_n
        flight = B.flight_index
        first = np.searchsorted(flight, flight, side="left")  # (blocks are in flight order)
        self.since_start_s = B.t_s - B.t_s[first]  # the thrust drift from each flight's first block
        self.RT = np.transpose(B.rot_body_to_ned, (0, 2, 1))

    def unpack(self, x):
        return {name: x[self.offsets[i]:self.offsets[i + 1]] for i, (name, *_rest) in enumerate(self.layout)}, \
            x[self.n_par:].reshape(self.J, 2)

    def _state(self, x):
        p, w = self.unpack(x)
        B = self.B
        drift = 1.0 + p["thrust_scale_rate_ps"][0] * self.since_start_s
        c = p["thrust_curve_fac"][0]
        g = self.t_max * (c * B.sum_u2 + (1.0 - c) * B.sum_u)  # the thrust at scale 1
        f = p["thrust_scale"][0] * drift * g
        wind = np.zeros((len(f), 3))
        wind[:, :2] = self.phi @ w
        v_r = np.einsum("nij,nj->ni", self.RT, B.vel_ned_mps - wind)
        speed = np.linalg.norm(v_r, axis=1, keepdims=True)
        return p, drift, g, f, v_r, speed

    def forces(self, x) -> np.ndarray:
        """F (N, 3): ``-k (.) |v_r| v_r - l (.) v_r - f (delta_x, delta_y, 1) + m (b_x, b_y, 0)``."""
        p, _, _, f, v_r, speed = self._state(x)
        F = -(self.half_rho * p["drag_quadratic_m2"]) * speed * v_r - p["drag_linear_kgps"] * v_r
        F[:, 2] -= f
        F[:, 0] += -f * p["thrust_tilt_rad"][0] + self.m * p["accel_offset_body_mps2"][0]
        F[:, 1] += -f * p["thrust_tilt_rad"][1] + self.m * p["accel_offset_body_mps2"][1]
        return F

    def force_jacobian(self, x) -> np.ndarray:
        """dF/dx (N, 3, len(x)), analytic (tests/test_identification_wind.py holds it to finite differences):
        ``dF/df = -(delta_x, delta_y, 1)`` with f = s (1 + s_1 tau) g and g = T_max (c sum u^2 + (1 - c) sum u);
        ``dF_i/dk_i = -|v_r| v_r,i``; ``dF_i/dl_i = -v_r,i``; and for the wind, v_r = R^T (v - w):
        ``dF/dw = -(dF/dv_r) R^T``, ``dF_i/dv_r,j = -k_i (|v_r| delta_ij + v_r,i v_r,j / |v_r|) - l_i delta_ij``."""
        p, drift, g, f, v_r, speed = self._state(x)
        at, B = self.at, self.B
        N = len(f)
        out = np.zeros((N, 3, len(x)))
        dF_df = np.empty((N, 3))
        dF_df[:, 0], dF_df[:, 1], dF_df[:, 2] = -p["thrust_tilt_rad"][0], -p["thrust_tilt_rad"][1], -1.0
        s0 = p["thrust_scale"][0]
        out[:, :, at["thrust_scale"]] = dF_df * (drift * g)[:, None]
        out[:, :, at["thrust_scale_rate_ps"]] = dF_df * (s0 * self.since_start_s * g)[:, None]
        out[:, :, at["thrust_curve_fac"]] = dF_df * (s0 * drift * self.t_max * (B.sum_u2 - B.sum_u))[:, None]
        for i in range(3):
            out[:, i, at["drag_quadratic_m2"] + i] = -self.half_rho * speed[:, 0] * v_r[:, i]
            out[:, i, at["drag_linear_kgps"] + i] = -v_r[:, i]
        for i in range(2):
            out[:, i, at["accel_offset_body_mps2"] + i] = self.m
            out[:, i, at["thrust_tilt_rad"] + i] = -f
        k = self.half_rho * p["drag_quadratic_m2"]
        unit = v_r / np.maximum(speed, 1e-9)
        dF_dvr = -k[None, :, None] * (speed[:, :, None] * np.eye(3)[None] + v_r[:, :, None] * unit[:, None, :]) \
            - np.diag(p["drag_linear_kgps"])[None]
        dF_dwind = -np.einsum("nij,njk->nik", dF_dvr, self.RT)[:, :, :2]  # (N, 3, 2): the N and E wind
        wind_cols = out[:, :, self.n_par:].reshape(N, 3, self.J, 2)
        wind_cols[:] = dF_dwind[:, :, None, :] * self.phi[:, None, :, None]
        return out


def fit_airframe_with_wind(data: WindFitData | WindFitBlocks, prior: Airframe, knot_s: float = 30.0,
                           block_s: float = 0.1, wind_step_sigma_mps: float = 2.0) -> WindFitResult:
    """The joint fit (module docstring) of one flight, or of several flights' joined_blocks (the drag, the thrust
    curve and scale, the offset and the tilt shared; the wind and the thrust drift's origin each flight's own);
    raises ValueError when the flight is too short."""
    B = data if isinstance(data, WindFitBlocks) else fit_blocks(data, block_s)
    if B is None or len(B.t_s) < 100:
        samples = int(np.sum(data.use)) if isinstance(data, WindFitData) else len(B.t_s) * B.block_samples
        raise ValueError(f"too little airborne flight to calibrate from ({samples} samples); fly at least 20 s")
    knots, knot_flight, phi = _wind_knots(B, knot_s)
    model = _WindModel(B, prior, phi)
    layout, offsets, n_par, J = model.layout, model.offsets, model.n_par, len(knots)
    m = prior.mass_kg
    target = m * B.accel_body_mps2
    unpack = model.unpack
    # the wind's smoothness prior, knot to knot within each flight: rows of (w_j+1 - w_j) / sigma per axis
    pairs = np.flatnonzero(knot_flight[1:] == knot_flight[:-1])
    smooth = np.zeros((2 * len(pairs), n_par + 2 * J))
    for row, j in enumerate(pairs):
        for a in range(2):
            smooth[2 * row + a, n_par + 2 * (j + 1) + a] = 1.0 / wind_step_sigma_mps
            smooth[2 * row + a, n_par + 2 * j + a] = -1.0 / wind_step_sigma_mps
    weights = np.ones(3)

    def residual(x_free, free, x_full):
        x = x_full.copy()
        x[free] = x_free
        r = (target - model.forces(x)) * weights
        return np.concatenate([r.reshape(-1), smooth @ x])

    def jacobian(x_free, free, x_full):
        x = x_full.copy()
        x[free] = x_free
        dF = model.force_jacobian(x)[:, :, free] * -weights[None, :, None]
        return np.vstack([dF.reshape(-1, int(free.sum())), smooth[:, free]])

    x = np.concatenate([np.concatenate([pv for *_rest, pv in layout]), np.zeros(2 * J)])
    prior_x = x.copy()
    scales = np.concatenate([np.concatenate([sc for _, _, sc, _ in layout]), np.full(2 * J, 1.0)])
    names = [(name, i) for name, size, _, _ in layout for i in range(size)]
    free = np.ones(len(x), bool)
    if B.thrust_curve_fixed is not None:
        free[offsets[[name for name, *_r in layout].index("thrust_curve_fac")]] = False
    messages: list[str] = []
    std = np.zeros(len(x))
    for attempt in range(n_par + 1):
        for _ in range(2):  # weights from the residual of the pass before
            sol = least_squares(residual, x[free], jac=jacobian, args=(free, x), x_scale=scales[free], method="trf")
            x[free] = sol.x
            r = target - model.forces(x)
            weights = 1.0 / np.maximum(r.std(axis=0), 1e-6)
        Jm = sol.jac
        r_w = (target - model.forces(x)) * weights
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
    resid_blocks = (target - model.forces(x)) / m
    within = B.within_sq_mps2.sum(axis=0) / (len(B.t_s) * B.block_samples)
    noise = np.sqrt(within + np.mean(resid_blocks**2, axis=0))
    return WindFitResult(values, stds, ok, knots, w.copy(), std[n_par:].reshape(J, 2), resid_blocks.std(axis=0),
                         noise, len(B.t_s), messages, knot_flight if B.flight is not None else None)
