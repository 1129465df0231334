"""The judge (estimation.validity): checks the filter's own adaptation cannot satisfy, and the
vertical only where the configuration makes it observable (issue 24)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from companion.estimation.nav_models import AccelNoiseAdapter, VibrationNoise
from companion.estimation.validity import ValidityConfig, WindJudge, chi2_quantile_large
from companion.service.config import config_from_table, vertical_observability


def test_the_large_dof_chi_square_quantile_is_close_to_scipys():
    from scipy.stats import chi2

    for dof in (30, 60, 300, 6000):
        assert chi2_quantile_large(0.999, dof) == pytest.approx(chi2.ppf(0.999, dof), rel=5e-3)


def _feed(judge, nis_of_t, seconds=30.0, rate_hz=50.0, yaw=lambda t: 0.0, wind=lambda t, y: (2.0, -1.0, 0.0)):
    out = []
    for k in range(int(seconds * rate_hz)):
        t = k / rate_hz
        out.append(judge.step(t, wind(t, yaw(t)), nis_of_t(t), yaw(t), True, True))
    return out


def test_a_consistent_accelerometer_keeps_the_wind_valid_and_a_model_error_takes_it_away_with_its_reason():
    rng = np.random.default_rng(1)
    judge = WindJudge(ValidityConfig())
    out = _feed(judge, lambda t: float(rng.chisquare(3)))
    assert all(v for v, _ in out[600:])
    judge = WindJudge(ValidityConfig())
    out = _feed(judge, lambda t: float(rng.chisquare(3)) * (1.0 if t < 10.0 else 4.0))
    assert out[550][0] and not out[-1][0]
    losses = [text for _, text, loss in judge.changes if loss]
    assert losses and "accelerometer disagrees" in losses[-1]


def test_with_the_noise_from_the_innovations_the_nis_test_is_not_made_and_health_says_so():
    judge = WindJudge(ValidityConfig(nis_test=False))
    out = _feed(judge, lambda t: 12.0)
    assert out[-1][0]
    assert judge.health()["nis_test"].startswith("not made")


def test_covariance_matching_absorbs_a_sustained_residual_and_the_vibration_band_does_not():
    """A model error of 5 m/s^2 held on one axis (the issue's case): the innovation-matched R grows until
    the NIS is back at its dof within seconds, so no NIS check can see it; R from the vibration band stays
    at the vibration, and the NIS shows the error."""
    rng = np.random.default_rng(2)
    rate, vib = 200.0, 0.5
    adapter = AccelNoiseAdapter(0.097, 6.0, 5.0)
    vibration = VibrationNoise(0.097, 6.0, 5.0, 0.5, 1.0 / 2.0)
    nis_adapted, nis_vibration = [], []
    for k in range(int(20 * rate)):
        t = k / rate
        sample = rng.normal(0.0, vib, 3) + np.array([0.0, 0.0, -9.81])
        nu = sample - np.array([0.0, 0.0, -9.81]) + np.array([5.0, 0.0, 0.0])  # the model misses 5 m/s^2 in x
        r_a = list(adapter.var)
        adapter.update(nu.tolist(), (0.01, 0.01, 0.01), 1.0 / rate)
        vibration.sample(t, sample + np.array([5.0, 0.0, 0.0]), 2.0 * 9.81)
        nis_adapted.append(sum(nu[i] ** 2 / (r_a[i] + 0.01) for i in range(3)))
        nis_vibration.append(sum(nu[i] ** 2 / (vibration.var[i] + 0.01) for i in range(3)))
    late = slice(int(15 * rate), None)
    assert np.mean(nis_adapted[late]) < 5.0  # absorbed: a NIS check would pass
    assert math.sqrt(vibration.var[0]) == pytest.approx(vib, rel=0.15)  # the vibration, not the error
    assert np.mean(nis_vibration[late]) > 50.0
    judge = WindJudge(ValidityConfig())
    for k, nis in enumerate(nis_vibration):
        judge.step(k / rate, (1.0, 0.0, 0.0), nis, 0.0, True, True)
    assert not judge.valid


def test_a_wind_that_turns_with_the_vehicle_is_flagged_and_a_true_wind_is_not():
    turn = lambda t: 0.05 * t  # noqa: E731  a slow yaw, 2.9 deg/s
    locked = np.array([0.8, 0.4])  # body-fixed part, m/s

    def with_locked(t, yaw):
        c, s = math.cos(yaw), math.sin(yaw)
        return (2.0 + c * locked[0] - s * locked[1], -1.0 + s * locked[0] + c * locked[1], 0.0)

    judge = WindJudge(ValidityConfig())
    out = _feed(judge, lambda t: 3.0, seconds=80.0, yaw=turn, wind=with_locked)
    assert judge.heading_tested and judge.heading_locked_mps == pytest.approx(float(np.hypot(*locked)), abs=0.05)
    assert not out[-1][0] and "turns with the vehicle" in judge.reason()
    judge = WindJudge(ValidityConfig())
    out = _feed(judge, lambda t: 3.0, seconds=80.0, yaw=turn)
    assert judge.heading_tested and judge.heading_locked_mps < 0.05 and out[-1][0]


def test_without_a_heading_change_the_test_is_not_made():
    judge = WindJudge(ValidityConfig())
    _feed(judge, lambda t: 3.0, seconds=80.0)
    assert not judge.heading_tested and judge.health()["heading_test"].startswith("not made")


CALIBRATED_RPM = {"link": {"thrust_source": "esc_rpm"},
                  "airframe": {"motors": {"thrust_coeff_n_s2": 1.5e-5},
                               "calibration": {"identified": ["thrust", "drag_z", "drag_xy", "accel_offset"]}}}


def _with(base, **sections):
    out = {k: dict(v) for k, v in base.items()}
    for name, table in sections.items():
        out.setdefault(name, {}).update(table)
    return out


@pytest.mark.parametrize("table, observable, why", [
    (CALIBRATED_RPM, True, ""),
    ({}, False, "thrust comes from the motor outputs"),  # the defaults: no vertical claimed
    (_with(CALIBRATED_RPM, estimator={"estimate_thrust_scale": True}), False, "thrust scale is estimated"),
    (_with(CALIBRATED_RPM, estimator={"vertical_wind_prior_std_mps": 0.5}), False, "held to its prior"),
    (_with(CALIBRATED_RPM, estimator={"estimate_accel_bias": True}), False, "offset is estimated"),
    (_with(CALIBRATED_RPM, estimator={"estimate_force_disturbance": True}), False, "force disturbance"),
    (_with(CALIBRATED_RPM, airframe={"motors": {}}), False, "no calibrated thrust coefficient"),
    (_with(CALIBRATED_RPM, airframe={"motors": {"thrust_coeff_n_s2": 1.5e-5}, "calibration": {}}), False,
     "thrust is not calibrated"),
    (_with(CALIBRATED_RPM, airframe={"motors": {"thrust_coeff_n_s2": 1.5e-5},
                                     "calibration": {"identified": ["thrust"]}}), False, "vertical drag is a prior"),
    (_with(CALIBRATED_RPM, airframe={**CALIBRATED_RPM["airframe"], "drag": {"quadratic_m2": [0.03, 0.03, 0.0],
                                                                              "linear_kgps": [0.3, 0.3, 0.0]}}),
     False, "no vertical drag"),
])
def test_the_vertical_is_observable_only_where_the_thrust_is_known_apart_from_it(table, observable, why):
    ok, reason = vertical_observability(config_from_table(table))
    assert ok == observable and why in reason
    judge = WindJudge(ValidityConfig(vertical_observable=ok, vertical_reason=reason, nis_min_span_s=0.0))
    _, vertical = judge.step(0.0, (1.0, 0.0, 0.5), 3.0, 0.0, True, True)
    assert vertical == observable


def test_a_streak_of_gated_accelerometer_samples_takes_the_validity_and_is_said():
    judge = WindJudge(ValidityConfig(accel_gate=25.9, nis_test=False))  # the streak alone
    out = _feed(judge, lambda t: 3.0 if t < 10.0 or t > 12.5 else 400.0, seconds=20.0)
    at = lambda s: out[int(s * 50)][0]  # noqa: E731
    assert at(9.9) and at(10.5) and not at(11.2) and not at(12.4)
    assert at(19.0)  # back once the samples are fused again, after the 2 s return delay
    assert any("gated" in text for _, text, loss in judge.changes if loss)


def test_the_autopilots_velocity_rejected_for_a_second_is_a_loss_said_with_its_reason():
    """The aided mode: the autopilot's velocity keeps arriving and every sample is gated for 1 s. Its
    return needs fused samples again; a stream that stops is not a rejection."""
    judge = WindJudge(ValidityConfig(nis_test=False, nis_min_span_s=0.0))  # (the aided check alone)
    t, fused, gated = 0.0, 0, 0
    for _ in range(200):  # 1 s at 200 Hz, a velocity fused every fourth step
        t += 0.005
        fused += 1 if round(t / 0.005) % 4 == 0 else 0
        judge.step(t, (1.0, 0.0, 0.0), 3.0, 0.0, True, False, (fused, gated))
    assert judge.valid
    for k in range(int(1.2 / 0.005)):  # every velocity gated
        t += 0.005
        gated += 1 if k % 4 == 0 else 0
        judge.step(t, (1.0, 0.0, 0.0), 3.0, 0.0, True, False, (fused, gated))
    assert not judge.valid and judge.aided_rejected
    assert "autopilot's velocity rejected" in judge.changes[-1][1] and judge.changes[-1][2]
    assert judge.health()["aided_velocity_rejected"] is True
    for _ in range(int(2.5 / 0.005)):  # the stream stops: no more rejections, the streak ends
        t += 0.005
        judge.step(t, (1.0, 0.0, 0.0), 3.0, 0.0, True, False, (fused, gated))
    assert judge.valid and not judge.aided_rejected


def test_no_wind_is_valid_before_the_nis_window_has_filled():
    """The window must span nis_min_span_s before the test counts, and until then the wind is not vouched for,
    the reason said; a filter reset empties it again. A window not yet full is held to the bound of the
    samples it has: wider than the full window's, and still a test (a model error that doubles the NIS is
    caught at the first moment the test is made)."""
    cfg = ValidityConfig()
    judge = WindJudge(cfg)
    out = _feed(judge, lambda t: 3.0, seconds=12.0)
    first = next(k for k, (v, _) in enumerate(out) if v) / 50.0
    assert first == pytest.approx(cfg.nis_min_span_s, abs=0.05)
    assert "does not yet span" in WindJudge(cfg).reason(True)
    early = WindJudge(cfg)
    out = _feed(early, lambda t: 2.0 * 3.0 * 1.4, seconds=cfg.nis_min_span_s + 0.1)
    assert not any(v for v, _ in out) and not early.accel_consistent
    assert early.nis_bound_now > judge.nis_bound_now == judge.nis_bound
    judge.filter_reset()
    assert not judge.step(12.1, (1.0, 0.0, 0.0), 3.0, 0.0, True, True)[0]
    assert judge.health()["nis_test"] == "window filling"


def test_the_first_gps_rejection_takes_the_validity_before_the_divergence_reset():
    judge = WindJudge(ValidityConfig(nis_min_span_s=0.0))
    assert judge.step(1.0, (1.0, 0.0, 0.0), 3.0, 0.0, True, True, None, 0)[0]
    assert not judge.step(1.1, (1.0, 0.0, 0.0), 3.0, 0.0, True, True, None, 1)[0]
    assert judge.gps_rejected and "beyond the filter's gate" in judge.changes[-1][1]
    for k in range(1, 60):  # fused again: back after the return delay (2 s)
        valid, _ = judge.step(1.1 + 0.05 * k, (1.0, 0.0, 0.0), 3.0, 0.0, True, True, None, 0)
    assert valid


def test_every_change_of_the_vertical_is_said_with_its_reason():
    judge = WindJudge(ValidityConfig(nis_min_span_s=0.0))
    judge.step(0.0, (1.0, 0.0, 0.5), 3.0, 0.0, True, True)
    judge.step(0.1, (1.0, 0.0, 0.5), 3.0, 0.0, True, False)  # the filter's vertical 1-sigma over its limit
    texts = [text for _, text, _ in judge.changes]
    assert texts[-2:] == ["the vertical wind is valid",
                          "the vertical wind is not valid: the filter's vertical 1-sigma is over its limit"]


def test_a_config_that_would_adapt_the_noise_from_the_innovations_is_refused_saying_why():
    from companion.config_tables import ConfigError

    with pytest.raises(ConfigError, match="would prove nothing"):
        config_from_table({"estimator": {"accel_noise_source": "innovations"}})
    assert config_from_table({}).estimator.accel_noise_source == "vibration"


def test_the_heading_tests_advice_follows_what_it_measured():
    """A body-fixed part along the airspeed at speed is the drag's; one across it, or at rest, an offset."""
    turn = lambda t: math.pi * min(max((t - 30.0) / 20.0, 0.0), 1.0)  # noqa: E731  a 180 deg turn

    def fly(b_body, speed_body):
        judge = WindJudge(ValidityConfig(nis_min_span_s=0.0))
        for k in range(int(100 * 50)):
            t = k / 50.0
            y = turn(t)
            c, s = math.cos(y), math.sin(y)
            w = (2.0 + c * b_body[0] - s * b_body[1], -1.0 + s * b_body[0] + c * b_body[1], 0.0)
            air = (c * speed_body[0] - s * speed_body[1], s * speed_body[0] + c * speed_body[1])
            judge.step(t, w, 3.0, y, True, True, vel_ne=(w[0] + air[0], w[1] + air[1]))
        return judge

    drag = fly((0.9, 0.0), (6.0, 0.0))
    assert not drag.heading_ok and drag.heading_locked_cause == "drag" and "drag law" in drag.reason()
    offset = fly((0.0, 0.9), (6.0, 0.0))
    assert not offset.heading_ok and offset.heading_locked_cause == "offset" and "offset" in offset.reason()
    hover = fly((0.9, 0.0), (0.5, 0.0))
    assert not hover.heading_ok and hover.heading_locked_cause == "offset"


def test_a_fix_beyond_the_99_9_percent_nis_takes_the_validity_before_any_is_gated():
    """A filter drifting off the vehicle shows in the fixes' NIS before the gate (99.99%) rejects one: beyond
    99.9% the wind is not vouched for, the reason said, and back 2 s after the fixes agree again."""
    judge = WindJudge(ValidityConfig(nis_min_span_s=0.0))
    assert judge.step(1.0, (1.0, 0.0, 0.0), 3.0, 0.0, True, True, None, 0, nis_gps=3.0)[0]
    assert judge.gps_nis_bound == pytest.approx(16.27, abs=0.01)
    assert not judge.step(1.1, (1.0, 0.0, 0.0), 3.0, 0.0, True, True, None, 0, nis_gps=18.0)[0]
    assert "drifting off the vehicle" in judge.changes[-1][1]
    for k in range(1, 60):
        valid, _ = judge.step(1.1 + 0.05 * k, (1.0, 0.0, 0.0), 3.0, 0.0, True, True, None, 0, nis_gps=2.0)
    assert valid
