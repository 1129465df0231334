"""identification_wind's joint fit of several flights on one clock: synthetic flights made with the fit's own model
(module docstring), so that what it must recover is known exactly."""

import numpy as np
import pytest

from companion.estimation.identification_wind import (
    WindFitData,
    fit_airframe_with_wind,
    fit_blocks,
    joined_blocks,
)
from companion.model import so3
from companion.model.airframe import Airframe

PRIOR = Airframe()
TRUE_CD = np.array([0.045, 0.05, 0.02])  # m^2
TRUE_KLIN = np.array([0.2, 0.25, 0.1])  # kg/s
TRUE_SCALE = 0.9
WINDS_NE = [(3.0, -1.0), (-2.0, 2.5), (0.5, 4.0)]  # m/s, one per flight, all three flown from t = 0 s


def synthetic_flight(wind_ne, seed: int, duration_s: float = 60.0, rate_hz: float = 200.0) -> WindFitData:
    """Legs at a few m/s with the heading turning, on the fit's model: m a = -f e3 - k |v_r| v_r - l v_r, f =
    s T_max sum u^2 (the thrust curve held at 1), v_r = R^T (v - w), plus accelerometer noise."""
    rng = np.random.default_rng(seed)
    t = np.arange(0.0, duration_s, 1.0 / rate_hz)
    ph = rng.uniform(0, 2 * np.pi, 3)
    vel = np.column_stack([5.0 * np.sin(0.21 * t + ph[0]), 4.0 * np.cos(0.17 * t + ph[1]),
                           0.6 * np.sin(0.5 * t + ph[2])])
    rot = so3.exp_batch(np.column_stack([0.08 * np.sin(0.7 * t), 0.08 * np.cos(0.45 * t), 0.15 * t + ph[0]]))
    u = 0.64 + 0.05 * np.sin(np.outer(t, [0.9, 1.3, 1.7, 2.3]) + rng.uniform(0, 2 * np.pi, 4))
    f = TRUE_SCALE * PRIOR.motors.thrust_max_n * (u * u).sum(axis=1)
    wind = np.array([wind_ne[0], wind_ne[1], 0.0])
    v_r = np.einsum("nji,nj->ni", rot, vel - wind)
    force = -(0.5 * PRIOR.air_density_kgm3 * TRUE_CD) * np.linalg.norm(v_r, axis=1, keepdims=True) * v_r \
        - TRUE_KLIN * v_r
    force[:, 2] -= f
    accel = force / PRIOR.mass_kg + 0.05 * rng.standard_normal((len(t), 3))
    return WindFitData(t, accel, u, vel, rot, np.ones(len(t), bool), thrust_curve_fixed=1.0)


def test_flights_on_one_clock_are_fitted_jointly_each_with_its_own_wind():
    flights = [fit_blocks(synthetic_flight(w, seed)) for seed, w in enumerate(WINDS_NE)]
    result = fit_airframe_with_wind(joined_blocks(flights), PRIOR, knot_s=30.0)
    v = result.values
    assert result.blocks == sum(len(b.t_s) for b in flights)
    # measured: the scale 0.8999, C_d [0.0449, 0.0499, 0.0203], k_lin [0.2005, 0.2503, 0.0994], winds within 0.03
    assert v["thrust_scale"] == pytest.approx(TRUE_SCALE, rel=0.005)
    np.testing.assert_allclose(v["drag_quadratic_m2"], TRUE_CD, rtol=0.05)
    np.testing.assert_allclose(v["drag_linear_kgps"], TRUE_KLIN, rtol=0.05)
    assert list(np.unique(result.knot_flight)) == [0, 1, 2]
    for i, wind in enumerate(WINDS_NE):
        mine = result.knot_flight == i
        assert result.knots_s[mine][0] < 1.0 and result.knots_s[mine][-1] > 59.0  # each on its own clock
        np.testing.assert_allclose(result.wind_knots_ne[mine], np.tile(wind, (mine.sum(), 1)), atol=0.05)
        np.testing.assert_allclose(result.wind_at(np.array([30.0]), flight=i)[0, :2], wind, atol=0.05)


def test_a_flight_on_another_thrust_coefficient_is_put_on_the_fleets():
    """A flight whose ESC thrust coefficient started at twice the truth has commands sqrt(2) too large; scaled by
    a half, its blocks are those of the flight on the true coefficient."""
    data = synthetic_flight(WINDS_NE[0], 0)
    true = fit_blocks(data)
    off = fit_blocks(WindFitData(data.t_s, data.accel_body_mps2, data.rotor_u * np.sqrt(2.0), data.vel_ned_mps,
                                 data.rot_body_to_ned, data.use, thrust_curve_fixed=1.0)).scale_rotor_thrust(0.5)
    np.testing.assert_allclose(off.sum_u2, true.sum_u2, rtol=1e-12)
    np.testing.assert_allclose(off.sum_u, true.sum_u, rtol=1e-12)


def test_one_flight_is_fitted_from_its_samples_or_its_blocks_alike():
    data = synthetic_flight(WINDS_NE[1], 4, duration_s=40.0)
    a, b = fit_airframe_with_wind(data, PRIOR), fit_airframe_with_wind(fit_blocks(data), PRIOR)
    assert a.knot_flight is None and b.knot_flight is None
    for name in a.values:
        np.testing.assert_array_equal(a.values[name], b.values[name])
    np.testing.assert_allclose(a.wind_at(np.array([20.0])), b.wind_at(np.array([20.0])))


def test_the_analytic_jacobian_is_the_finite_difference_one():
    """dF/dx of the force model (thrust scale, drift, curve, drag, offset, tilt, each flight's wind knots) against
    central differences, at parameters away from the prior (a tilt, an offset, a curve, a wind)."""
    from companion.estimation.identification_wind import _wind_knots, _WindModel

    blocks = joined_blocks([fit_blocks(synthetic_flight(w, seed, duration_s=40.0)) for seed, w in
                            enumerate(WINDS_NE[:2])])
    _, _, phi = _wind_knots(blocks, 15.0)
    model = _WindModel(blocks, PRIOR, phi)
    rng = np.random.default_rng(3)
    x = np.concatenate([[0.93, 2e-3, 0.4], TRUE_CD, TRUE_KLIN, [0.05, -0.08], [0.01, -0.02],
                        rng.normal(0.0, 3.0, 2 * phi.shape[1])])
    analytic = model.force_jacobian(x)
    numeric = np.empty_like(analytic)
    for j in range(len(x)):
        h = 1e-6 * max(1.0, abs(x[j]))
        up, down = x.copy(), x.copy()
        up[j] += h
        down[j] -= h
        numeric[:, :, j] = (model.forces(up) - model.forces(down)) / (2 * h)
    np.testing.assert_allclose(analytic, numeric, rtol=1e-6, atol=1e-6 * np.abs(numeric).max())
