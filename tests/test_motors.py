"""Motor model and mixer (spec/vehicle-interface.md): geometry, clamping, round trip."""

import numpy as np
import pytest

from companion.model.motors import MotorModel, symmetric_frame


def test_geometry_px4_quad_x():
    m = MotorModel()
    r = m.rotor_positions_body_m
    # 1 front-right, 2 rear-left, 3 front-left, 4 rear-right (FRD: x forward, y right)
    assert (r[0, 0] > 0 and r[0, 1] > 0) and (r[1, 0] < 0 and r[1, 1] < 0)
    assert (r[2, 0] > 0 and r[2, 1] < 0) and (r[3, 0] < 0 and r[3, 1] > 0)
    np.testing.assert_allclose(np.linalg.norm(r, axis=1), 0.169)
    # thrust on the front-right rotor alone: lifts the right side (roll < 0) and the nose (pitch > 0),
    # and its CCW spin yaws the body clockwise from above (+z in FRD)
    f, M = m.rotor_thrust_to_wrench(np.array([1.0, 0.0, 0.0, 0.0]))
    assert f == 1.0 and M[0] < 0 and M[1] > 0 and M[2] == pytest.approx(0.0135)
    _, M3 = m.rotor_thrust_to_wrench(np.array([0.0, 0.0, 1.0, 0.0]))
    assert M3[2] == pytest.approx(-0.0135)
    # r x (-T e3) for every rotor
    T = np.array([1.0, 2.0, 3.0, 4.0])
    _, M = m.rotor_thrust_to_wrench(T)
    expected = sum(np.cross(r[i], [0, 0, -T[i]]) for i in range(4))
    np.testing.assert_allclose(M[:2], expected[:2], atol=1e-15)


def test_pwm_law_and_clamping():
    m = MotorModel()
    np.testing.assert_allclose(m.pwm_to_rotor_thrust(np.array([900, 1000, 1500, 2000, 2100])),
                               [0.0, 0.0, 3.0, 12.0, 12.0])
    np.testing.assert_allclose(m.thrust_to_pwm(np.array([-1.0, 0.0, 3.0, 12.0, 20.0])),
                               [1000, 1000, 1500, 2000, 2000])
    assert m.thrust_to_pwm(np.array([4.9]))[0] == np.rint(1000 + 1000 * np.sqrt(4.9 / 12))


def test_mixer_round_trip_within_quantisation():
    """(f, M) -> rotor thrust -> PWM (1 us) -> (f, M) differs by at most the quantisation error."""
    m = MotorModel()
    rng = np.random.default_rng(0)
    n = 2000
    f = rng.uniform(8.0, 35.0, n)
    M = rng.normal(size=(n, 3)) * np.array([0.3, 0.3, 0.05])
    T = m.wrench_to_rotor_thrust(f, M)
    ok = np.all((T > 0.0) & (T < m.thrust_max_n), axis=1)
    assert ok.sum() > 1000
    f, M, T = f[ok], M[ok], T[ok]
    pwm = m.thrust_to_pwm(T)
    assert np.all(pwm == np.rint(pwm))
    f2, M2 = m.pwm_to_wrench(pwm)
    # per-rotor bound of half a microsecond, carried through the allocation matrix
    dT = m.pwm_step_thrust_n(T)
    bound = dT @ np.abs(m.allocation.T)
    err = np.abs(np.column_stack([f2 - f, M2 - M]))
    assert np.all(err <= bound + 1e-12)
    # and it is not trivially small: quantisation is really there
    assert err.max() > 0.1 * bound.max()
    # without quantisation the round trip is exact
    f3, M3 = m.pwm_to_wrench(m.thrust_to_pwm(T, quantize=False))
    np.testing.assert_allclose(f3, f, atol=1e-12)
    np.testing.assert_allclose(M3, M, atol=1e-12)


def test_hover_pwm():
    m = MotorModel()
    pwm = m.thrust_to_pwm(m.wrench_to_rotor_thrust(2.0 * 9.81, np.zeros(3)))
    assert np.all(pwm == pwm[0]) and 1600 < pwm[0] < 1700


def test_the_mixer_gives_up_yaw_then_collective_thrust_before_roll_and_pitch():
    m = MotorModel()
    hover = 2.0 * 9.81
    # within range: the plain allocation
    M = np.array([0.1, -0.2, 0.01])
    np.testing.assert_allclose(m.mix(hover, M), m.wrench_to_rotor_thrust(hover, M))
    rng = np.random.default_rng(3)
    for _ in range(500):
        f = rng.uniform(0.0, 50.0)
        M = rng.normal(0.0, [1.5, 1.5, 0.3])
        T = m.mix(f, M)
        assert T.min() >= -1e-9 and T.max() <= m.thrust_max_n + 1e-9
        f_out, M_out = m.rotor_thrust_to_wrench(T)
        rp = m.wrench_to_rotor_thrust(f, [M[0], M[1], 0.0])
        if rp.max() - rp.min() <= m.thrust_max_n:  # roll and pitch fit in the range: they are kept exactly
            np.testing.assert_allclose(M_out[:2], M[:2], atol=1e-9)
            # yaw is kept in sign and never overshoots
            assert M_out[2] * M[2] >= -1e-12 and abs(M_out[2]) <= abs(M[2]) + 1e-12
        else:  # they do not: scaled down together, their direction kept
            ratio = M_out[:2] / M[:2]
            assert 0.0 < ratio[0] < 1.0 and ratio[0] == pytest.approx(ratio[1])
    # the case-3 situation: one rotor asked for negative thrust; collective rises to keep the torque
    M = np.array([0.5, 2.0, 0.0])
    plain = m.wrench_to_rotor_thrust(hover, M)
    assert plain.min() < 0.0
    T = m.mix(hover, M)
    np.testing.assert_allclose(m.rotor_thrust_to_wrench(T)[1], M, atol=1e-9)
    assert T.min() == pytest.approx(0.0, abs=1e-12) and m.rotor_thrust_to_wrench(T)[0] > hover


def test_the_thrust_curve_factor_and_its_inverse():
    """PX4's THR_MDL_FAC form T = T_max (a u^2 + (1 - a) u): a = 1 is the contract's quadratic, a = 0 linear;
    thrust_to_pwm inverts it for every a."""
    pwm = np.array([1000.0, 1250.0, 1500.0, 1750.0, 2000.0])
    u = (pwm - 1000.0) / 1000.0
    for a in (0.0, 0.3, 1.0):
        m = MotorModel(thrust_curve_fac=a)
        T = m.pwm_to_rotor_thrust(pwm)
        np.testing.assert_allclose(T, 12.0 * (a * u * u + (1 - a) * u), atol=1e-12)
        np.testing.assert_allclose(m.thrust_to_pwm(T, quantize=False), pwm, atol=1e-9)
        # half a microsecond of quantisation, against a finite difference of the curve
        np.testing.assert_allclose(m.pwm_step_thrust_n(T[1:4]),
                                   m.pwm_to_rotor_thrust(pwm[1:4] + 0.5) - T[1:4], rtol=1e-9, atol=1e-12)


def test_a_thrust_curve_factor_outside_0_1_is_refused():
    import pytest

    from companion.config_tables import ConfigError
    from companion.model.airframe import motor_model_from_table

    assert motor_model_from_table({"thrust_curve_fac": 0.0}).thrust_curve_fac == 0.0
    with pytest.raises(ConfigError, match="thrust_curve_fac"):
        motor_model_from_table({"thrust_curve_fac": 1.5})


@pytest.mark.parametrize("fac", [1.0, 0.6, 0.0])
@pytest.mark.parametrize("rotors", [4, 6, 8])
def test_one_vehicles_float_path_is_the_batch_form(fac, rotors):
    """One vehicle's values (1-D) go through float arithmetic, a batch (2-D) through numpy: the same equations,
    so the same numbers, the PWM to the microsecond and NaN kept; thrusts within and beyond the rotors' range."""
    layout = {} if rotors == 4 else symmetric_frame(rotors, 0.25, 0.0135, 180.0 / rotors)
    motors = MotorModel(thrust_curve_fac=fac, **layout)
    rng = np.random.default_rng(rotors)
    for _ in range(300):
        f = float(rng.uniform(-5.0, 1.2 * rotors * motors.thrust_max_n))
        m = rng.normal(0.0, 1.0, 3) * rng.choice([0.01, 0.3, 3.0])
        rotor = motors.wrench_to_rotor_thrust(f, m)
        np.testing.assert_allclose(rotor, motors.wrench_to_rotor_thrust(np.array([f]), m[None, :])[0], rtol=0,
                                   atol=1e-12)
        np.testing.assert_array_equal(motors.thrust_to_pwm(rotor), motors.thrust_to_pwm(rotor[None, :])[0])
        np.testing.assert_allclose(motors.thrust_to_pwm(rotor, quantize=False),
                                   motors.thrust_to_pwm(rotor[None, :], quantize=False)[0], rtol=1e-15, atol=0)
        pwm = rng.uniform(900.0, 2100.0, rotors)
        np.testing.assert_allclose(motors.pwm_to_rotor_thrust(pwm), motors.pwm_to_rotor_thrust(pwm[None, :])[0],
                                   rtol=1e-15, atol=0)
        thrust, moment = motors.rotor_thrust_to_wrench(rotor)
        thrust_b, moment_b = motors.rotor_thrust_to_wrench(rotor[None, :])
        np.testing.assert_allclose([thrust, *moment], [thrust_b[0], *moment_b[0]], rtol=0, atol=1e-12)
    with_nan = np.full(rotors, 1500.0)
    with_nan[1] = np.nan
    assert np.isnan(motors.pwm_to_rotor_thrust(with_nan)[1]) and np.isnan(motors.thrust_to_pwm(with_nan * 0.005)[1])
    assert np.isnan(motors.rotor_thrust_to_wrench(with_nan)[0])
