"""The production filter's view of its state (NavStateSpace): the sigma points with their rotation
shortcut are the full retraction of every column, the retraction is NavState's, and the orders and block
indices agree with the tangent layout, for every layout the filter can carry."""

from __future__ import annotations

import numpy as np
import pytest

from companion.estimation.nav_state import NavLayout, NavState, NavStateSpace
from companion.estimation.unscented import UnscentedWeights
from companion.model import so3

LAYOUTS = [NavLayout(wind_rate=r, force_disturbance=d) for r in (True, False) for d in (False, True)]


def _state(layout: NavLayout, rng) -> NavState:
    return NavState(rng.normal(size=3), rng.normal(size=3), so3.exp(rng.normal(size=3)), rng.normal(size=3),
                    rng.normal(size=3), rng.normal(size=3), layout)


def _covariance(n: int, rng) -> np.ndarray:
    A = rng.normal(size=(n, n)) * 0.3
    return A @ A.T + 0.05 * np.eye(n)


@pytest.mark.parametrize("layout", LAYOUTS, ids=str)
def test_the_sigma_points_are_the_retraction_of_every_column(layout):
    rng = np.random.default_rng(7)
    space = NavStateSpace(layout)
    x = _state(layout, rng)
    n = space.dof
    S = np.linalg.cholesky(space.cov_to_filter(_covariance(n, rng))) * UnscentedWeights.scaled(n).scale
    vec, rot = space.flatten(x)
    dev, rots = space.sigma_points(vec, rot, S)
    assert dev.shape == (2 * n + 1, n) and rots.shape == (2 * n + 1, 3, 3)
    assert np.array_equal(dev[0, 3:], vec) and np.all(dev[0, :3] == 0) and np.array_equal(rots[0], rot)
    for i in range(n):
        for row, sign in ((1 + i, 1.0), (n + 1 + i, -1.0)):
            want_vec, want_rot = space.retract(vec, rot, sign * S[:, i])
            assert np.allclose(dev[row, 3:], want_vec, rtol=0, atol=1e-14)
            assert np.allclose(rots[row], want_rot, rtol=0, atol=1e-14)
            assert np.allclose(dev[row, :3], sign * S[:3, i], rtol=0, atol=0)
    # the shortcut: only the first three columns (and their twins) leave the mean's rotation
    off = [k for k in range(2 * n + 1) if not np.array_equal(rots[k], rot)]
    assert off == [1, 2, 3, n + 1, n + 2, n + 3]


@pytest.mark.parametrize("layout", LAYOUTS, ids=str)
def test_the_retraction_is_the_states_and_plus_minus_round_trips(layout):
    rng = np.random.default_rng(11)
    space = NavStateSpace(layout)
    x = _state(layout, rng)
    dx_filter = rng.normal(size=space.dof) * 0.4
    vec, rot = space.retract(*space.flatten(x), dx_filter)
    y = space.unflatten(vec, rot, x)
    z = x.plus(space.to_tangent(dx_filter))
    assert np.allclose(y.vector(), z.vector()) and np.allclose(y.rot_body_to_ned, z.rot_body_to_ned)
    assert np.allclose(y.minus(x), space.to_tangent(dx_filter), atol=1e-12)  # x.plus(dx).minus(x) == dx
    # the flat form of minus (the smoother's): the same deviation in filter order, and retract undoes it
    local = space.local(vec, rot, *space.flatten(x))
    assert np.allclose(local, dx_filter, rtol=0, atol=1e-12)
    assert np.allclose(space.to_tangent(local), y.minus(x), rtol=0, atol=1e-14)
    back_vec, back_rot = space.retract(*space.flatten(x), local)
    assert np.allclose(back_vec, vec, rtol=0, atol=1e-14) and np.allclose(back_rot, rot, rtol=0, atol=1e-14)


@pytest.mark.parametrize("layout", LAYOUTS, ids=str)
def test_orders_and_block_indices_agree_with_the_tangent_layout(layout):
    rng = np.random.default_rng(3)
    space = NavStateSpace(layout)
    n = space.dof
    P = _covariance(n, rng)
    Pf = space.cov_to_filter(P)
    assert np.array_equal(space.cov_to_tangent(Pf), P)
    tangent = {}
    start = 0
    for name, size in layout.blocks():
        tangent[name] = slice(start, start + size)
        start += size
    assert start == n
    assert np.array_equal(Pf[0:3, 0:3], P[tangent["att"], tangent["att"]])  # the attitude first
    x = _state(layout, rng)
    vec, _ = space.flatten(x)
    for name in tangent:
        if name == "att":
            continue
        i = space.index(name)
        assert np.array_equal(Pf[i, i], P[tangent[name], tangent[name]]), name
        assert np.array_equal(vec[space.vector_slice(name)], getattr(x, {
            "pos": "pos_ned", "vel": "vel_ned", "wind": "wind_ned", "wind_rate": "wind_rate_ned",
            "force_dist": "force_dist_ned"}[name])), name


def test_the_deviations_after_a_shared_rotation_are_exact():
    """Every point right-multiplied by the same E (the gyro input): its deviation from the propagated
    mean is E^T dtheta, exactly what so3.minus gives."""
    rng = np.random.default_rng(5)
    space = NavStateSpace(NavLayout())
    n = space.dof
    x = _state(NavLayout(), rng)
    S = np.linalg.cholesky(space.cov_to_filter(_covariance(n, rng))) * 0.5
    dev, rots = space.sigma_points(*space.flatten(x), S)
    E = so3.exp(rng.normal(size=3) * 0.1)
    out = np.empty((2 * n + 1, 3))
    space.rotated_deviations(dev, E, out)
    for k in range(2 * n + 1):
        assert np.allclose(out[k], so3.minus(rots[k] @ E, rots[0] @ E), atol=1e-12)


@pytest.mark.parametrize("layout", [NavLayout(accel_bias=True), NavLayout(thrust_scale=True),
                                    NavLayout(False, True, True, True)], ids=str)
def test_the_offset_and_scale_blocks_retract_and_flatten(layout):
    rng = np.random.default_rng(3)
    x = _state(layout, rng)
    x.accel_bias_body, x.thrust_scale = rng.normal(size=3), np.array([0.9])
    dx = rng.normal(size=layout.dof) * 0.3
    np.testing.assert_allclose(x.plus(dx).minus(x), dx, atol=1e-12)
    space = NavStateSpace(layout)
    vec, rot = space.flatten(x)
    y = space.unflatten(vec, rot, x)
    np.testing.assert_array_equal(y.minus(x), np.zeros(layout.dof))
    assert layout.dof == 12 + 3 * layout.wind_rate + 3 * layout.force_disturbance + 3 * layout.accel_bias \
        + layout.thrust_scale
