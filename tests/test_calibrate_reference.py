"""companion calibrate --reference-wind: the airframe fitted with the wind known (issue 24), on a
synthetic hover whose true drag, offsets and thrust coefficient the test knows, and what a hover cannot
separate reported rather than fitted."""

from __future__ import annotations

import numpy as np
import pytest

from companion.estimation.identification_reference import ReferenceFitData, fit_airframe_to_reference
from companion.model import so3
from companion.model.airframe import Airframe
from companion.model.motors import MotorModel

MASS, K_LIN, OFFSET, C_T = 1.4, 0.35, (0.06, -0.04), 1.1e-5


def hover(seconds=300.0, rate=10.0, seed=0, lag_s=0.0, speed_range=(1.0, 3.0)):
    """A hovering vehicle in a wind that wanders over ``speed_range`` (m/s) from the south-west; the
    reference is that wind read ``lag_s`` later (the mast downwind)."""
    rng = np.random.default_rng(seed)
    t = np.arange(0.0, seconds, 1.0 / rate)
    slow = np.cumsum(rng.normal(0.0, 0.05, (len(t), 2)), axis=0)
    lo, hi = speed_range
    speed = lo + (hi - lo) * 0.5 * (1.0 + np.sin(2 * np.pi * t / 90.0))
    wind = np.column_stack([speed * 0.9 + slow[:, 0] * 0.2, -0.4 * speed + slow[:, 1] * 0.2,
                            rng.normal(0.0, 0.05, len(t))])
    rot = np.array([so3.exp([0.01 * np.sin(0.1 * x), 0.02, 0.003 * x]) for x in t])
    v_r = np.einsum("nji,nj->ni", rot, -wind)  # hover: v = 0
    drag = -K_LIN * v_r
    drag[:, 2] = 0.0
    w2 = np.full(len(t), MASS * 9.81 / C_T) * (1.0 + 0.01 * np.sin(t / 20.0))
    accel = drag / MASS
    accel[:, 0] += OFFSET[0]
    accel[:, 1] += OFFSET[1]
    accel[:, 2] += -C_T * w2 / MASS
    accel += rng.normal(0.0, 0.15, accel.shape)
    ref_t = t
    ref_wind = np.column_stack([np.interp(t - lag_s, t, wind[:, i]) for i in range(3)])  # the mast lags
    data = ReferenceFitData(t, accel, rot, np.zeros((len(t), 3)), ref_wind, w2)
    return data, (ref_t, ref_wind)


def prior() -> Airframe:
    return Airframe(mass_kg=MASS, drag_quadratic_m2=np.array([0.03, 0.03, 0.016]),
                    motors=MotorModel(thrust_coeff_n_s2=1.0e-5))


def test_the_linear_drag_the_offsets_and_the_thrust_coefficient_are_recovered():
    data, _ = hover(speed_range=(0.5, 3.0))
    result = fit_airframe_to_reference(data, prior().with_changes(drag_quadratic_m2=np.zeros(3)),
                                       fit_quadratic=False)
    af = result.airframe
    assert af.drag_linear_kgps[0] == pytest.approx(K_LIN, rel=0.08) and af.drag_linear_kgps[1] == af.drag_linear_kgps[0]
    assert af.accel_offset_body_mps2[:2] == pytest.approx(OFFSET, abs=0.03)
    assert af.motors.thrust_coeff_n_s2 == pytest.approx(C_T, rel=0.01)
    assert not result.identified["vertical_k_lin_kgps"]  # no vertical airspeed to fit it from: said
    assert any("vertical drag is not identified" in n for n in result.notes)


def test_a_hover_at_one_airspeed_does_not_separate_the_quadratic_drag_and_says_so():
    data, _ = hover(speed_range=(1.9, 2.1))
    result = fit_airframe_to_reference(data, prior())
    assert not result.identified["c_q_xy_m2"]
    assert result.airframe.drag_quadratic_m2[0] == pytest.approx(0.03)  # the prior's
    assert any("do not separate it from the linear" in n for n in result.notes)


def test_the_references_time_offset_is_found_and_the_fit_made_there():
    data, ref = hover(lag_s=4.0, speed_range=(0.5, 3.0), seed=3)
    at_zero = fit_airframe_to_reference(data, prior(), max_lag_s=0.0)
    searched = fit_airframe_to_reference(data, prior(), reference=ref)
    assert searched.lag_s == pytest.approx(4.0, abs=1.0)
    assert searched.residual_std_mps2[0] < at_zero.residual_std_mps2[0]
    assert any("the reference read +4 s" in n or "+3 s" in n or "+5 s" in n for n in searched.notes)


def test_too_short_an_overlap_is_refused_with_a_reason():
    data, _ = hover(seconds=40.0)
    with pytest.raises(ValueError, match="too short to calibrate"):
        fit_airframe_to_reference(data, prior())


def test_a_reference_file_that_cannot_serve_is_refused_naming_what_is_wrong(tmp_path):
    from companion.analysis.reference_wind import ReferenceError_, load_reference_wind

    bad = tmp_path / "r.csv"
    bad.write_text("time,speed\n1,2\n2,3\n")
    with pytest.raises(ReferenceError_, match="needs a time column .* it has time, speed"):
        load_reference_wind(bad)
    bad.write_text("t_boot_s,wind_n,wind_e,wind_d\n2,1,0,0\n1,1,0,0\n")
    with pytest.raises(ReferenceError_, match="not increasing"):
        load_reference_wind(bad)
    good = tmp_path / "g.csv"
    good.write_text("t_boot_s,utc,wind_n,wind_e,wind_d,dji_wind_n,dji_wind_e,dji_wind_d\n"
                    "1,2021-04-20 09:29:26,1,2,0.1,0.5,0.5,0\n2,x,nan,2,0,0.5,0.5,0\n3,y,1.5,2,0,0.5,0.5,0\n")
    ref = load_reference_wind(good)
    assert list(ref.t_s) == [1.0, 3.0]  # the row with a NaN wind dropped
    assert ref.column_wind("dji_").shape == (2, 3) and ref.column_wind("_2130cm") is None
