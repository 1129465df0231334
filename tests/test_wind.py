"""Wind fields: the paper's fields, Dryden intensity and reproducibility, the 1-cosine gust."""

import math

import numpy as np
import pytest

from sitl_stub.wind import (
    DrydenTurbulence,
    OneCosineGust,
    SumWind,
    dryden_low_altitude_scales,
    expm_small,
    lyapunov_small,
    paper_sinusoidal_wind,
)


def sample_series(field, seed, dt, duration):
    field.reset(np.random.default_rng(seed), dt)
    t = np.arange(int(duration / dt)) * dt
    return np.array([field.sample(ti) for ti in t])


def test_paper_sinusoid():
    w = paper_sinusoidal_wind()
    t = 3.7
    np.testing.assert_allclose(w.sample(t), [5 * math.sin(2 * math.pi * t / 15),
                                             4 * math.sin(2 * math.pi * 2 * t / 15),
                                             4 * math.sin(2 * math.pi * 2 * t / 15)])


@pytest.mark.parametrize("sigma", [1.5, [2.0, 1.0, 0.5]])
def test_dryden_has_the_requested_intensity(sigma):
    """Long seeded run: the std of each component within 15% of the requested sigma."""
    mean = np.array([3.0, 4.0, 0.0])
    field = DrydenTurbulence(mean, sigma, altitude_m=10.0)
    x = sample_series(field, seed=7, dt=0.1, duration=8000.0)
    # back into the (u, v, w) frame of the mean wind
    uvw = (x - mean) @ field.uvw_to_ned
    std = uvw.std(axis=0)
    np.testing.assert_allclose(std, field.sigma_uvw, rtol=0.15)
    np.testing.assert_allclose(x.mean(axis=0), mean, atol=0.3 * max(field.sigma_uvw))
    if np.isscalar(sigma):
        assert field.sigma_uvw[0] == field.sigma_uvw[1] == sigma
        assert field.sigma_uvw[2] < sigma  # MIL-HDBK-1797 low altitude: sigma_w < sigma_u


def test_dryden_correlation_time_follows_length_scale():
    """The u component is first order: its autocorrelation at lag L_u/V is about e^-1."""
    field = DrydenTurbulence(np.array([5.0, 0.0, 0.0]), [1.0, 1.0, 1.0], altitude_m=10.0)
    dt = 0.1
    u = sample_series(field, seed=3, dt=dt, duration=20000.0)[:, 0] - 5.0
    lag = int(round(field.lengths_uvw[0] / field.V / dt))
    rho = np.corrcoef(u[:-lag], u[lag:])[0, 1]
    assert rho == pytest.approx(math.exp(-1.0), abs=0.08)


def test_dryden_is_reproducible_by_seed():
    f = DrydenTurbulence(np.zeros(3), 1.0)
    a = sample_series(f, 1, 0.005, 5.0)
    b = sample_series(f, 1, 0.005, 5.0)
    c = sample_series(f, 2, 0.005, 5.0)
    np.testing.assert_array_equal(a, b)
    assert np.abs(a - c).max() > 0.01


def test_low_altitude_scales():
    L, ratio = dryden_low_altitude_scales(30.48)  # 100 ft
    den = 0.177 + 0.000823 * 100
    assert L[0] == pytest.approx(100 / den**1.2 * 0.3048)
    assert L[1] == pytest.approx(L[0] / 2)
    assert L[2] == pytest.approx(50 * 0.3048)
    assert ratio[2] == pytest.approx(den**0.4)


def test_one_cosine_gust_shape():
    g = OneCosineGust(np.array([0.0, 6.0, 0.0]), start_s=2.0, rise_s=1.0, hold_s=0.5)
    assert g.sample(1.9)[1] == 0.0
    assert g.sample(2.5)[1] == pytest.approx(3.0)
    assert g.sample(3.2)[1] == pytest.approx(6.0)
    assert g.sample(4.0)[1] == pytest.approx(3.0)
    assert g.sample(4.6)[1] == 0.0
    ramp_hold = OneCosineGust(np.array([2.0, 0.0, 0.0]), 0.0, 1.0, math.inf)
    assert ramp_hold.sample(100.0)[0] == 2.0


def test_sum_of_fields():
    s = SumWind([OneCosineGust(np.array([1.0, 0, 0]), 0.0, 1.0, math.inf), paper_sinusoidal_wind()])
    s.reset(np.random.default_rng(0), 0.005)
    np.testing.assert_allclose(s.sample(5.0), np.array([1.0, 0, 0]) + paper_sinusoidal_wind().sample(5.0))


def test_the_turbulence_discretisation_equals_scipys():
    """expm_small and lyapunov_small (numpy only, so no SITL process imports scipy.linalg) against scipy's expm
    and solve_continuous_lyapunov: on the shaping filters at every altitude and step the SITL uses, to rounding,
    and on random stable matrices up to 3x3."""
    import scipy.linalg

    for altitude, speed in ((2.0, 1.0), (10.0, 5.0), (50.0, 12.0), (300.0, 20.0)):
        field = DrydenTurbulence(np.array([speed, 0.0, 0.0]), 1.0, altitude_m=altitude)
        for A, B, _ in field._filters():
            P = scipy.linalg.solve_continuous_lyapunov(A, -B @ B.T)
            np.testing.assert_allclose(lyapunov_small(A, B @ B.T), P, rtol=0, atol=1e-13 * np.abs(P).max())
            for dt in (0.0025, 0.005, 0.02, 1.0):
                np.testing.assert_allclose(expm_small(A * dt), scipy.linalg.expm(A * dt), rtol=0, atol=1e-15)
    rng = np.random.default_rng(3)
    for _ in range(300):
        n = int(rng.integers(1, 4))
        M = rng.standard_normal((n, n)) * 10.0 ** rng.uniform(-3, 0.5)
        E = scipy.linalg.expm(M)
        np.testing.assert_allclose(expm_small(M), E, rtol=0, atol=1e-12 * np.abs(E).max())
        A = M - (np.abs(np.linalg.eigvals(M).real).max() + 0.1) * np.eye(n)
        B = rng.standard_normal((n, 1))
        P = scipy.linalg.solve_continuous_lyapunov(A, -B @ B.T)
        np.testing.assert_allclose(lyapunov_small(A, B @ B.T), P, rtol=0, atol=1e-11 * np.abs(P).max())
