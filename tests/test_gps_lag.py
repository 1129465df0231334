"""companion calibrate fits the GPS receiver's lag at the fix's stamp (issue 25, point 1): on synthetic
kinematics, on a hover that cannot tell it, and on the SITL's PX4 with fixes stamped as PX4 stamps them."""

import os
import sys

import numpy as np
import pytest

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from test_sitl_profiles import fly  # noqa: E402

from companion.analysis import calibrate as cal  # noqa: E402
from companion.analysis.gps_lag import fit_gps_lag  # noqa: E402
from companion.service.config import LinkConfig  # noqa: E402

G = 9.81


def kinematics(pos_of_t, t_s):
    """Specific force in body FRD for a level vehicle (body = NED) on the trajectory ``pos_of_t``."""
    h = 1e-3
    acc = (pos_of_t(t_s + h) - 2.0 * pos_of_t(t_s) + pos_of_t(t_s - h)) / (h * h)
    accel_body = acc - np.array([0.0, 0.0, G])
    return accel_body, np.repeat(np.eye(3)[None], len(t_s), axis=0)


def figure_eight(t):
    t = np.atleast_1d(t)
    return np.column_stack([8.0 * np.sin(0.5 * t), 4.0 * np.sin(1.0 * t), 0.5 * np.sin(0.3 * t)])


@pytest.mark.parametrize("lag_s", [0.0, 0.15])
def test_a_known_lag_is_found_on_a_manoeuvre(lag_s):
    rng = np.random.default_rng(7)
    t = np.arange(0.0, 60.0, 0.005)
    accel, rot = kinematics(figure_eight, t)
    accel += rng.normal(0.0, 0.1, accel.shape) + np.array([0.05, -0.03, 0.08])  # noise and an offset
    fix_t = np.arange(1.0, 59.0, 0.1)
    fixes = figure_eight(fix_t - lag_s) + rng.normal(0.0, 0.1, (len(fix_t), 3)) + np.array([3.0, -2.0, 1.0])
    fit = fit_gps_lag(t, accel, rot, G, fix_t, fixes)
    assert fit.identifiable, fit.why_not
    assert abs(fit.lag_s - lag_s) <= max(3.0 * fit.std_s, 0.005), (fit.lag_s, fit.std_s)
    assert fit.std_s < 0.01


def test_a_flight_that_does_not_accelerate_cannot_tell_the_lag():
    rng = np.random.default_rng(8)
    t = np.arange(0.0, 60.0, 0.005)
    accel, rot = kinematics(lambda t: np.column_stack([2.0 * np.atleast_1d(t), 0 * t, 0 * t]), t)
    accel += rng.normal(0.0, 0.1, accel.shape)
    fix_t = np.arange(1.0, 59.0, 0.1)
    fixes = np.column_stack([2.0 * (fix_t - 0.1), 0 * fix_t, 0 * fix_t]) + rng.normal(0.0, 0.3, (len(fix_t), 3))
    fit = fit_gps_lag(t, accel, rot, G, fix_t, fixes)
    assert not fit.identifiable and fit.why_not
    assert "not identifiable" in cal.gps_lag_lines(fit, LinkConfig())[0]


def test_calibrate_fits_the_sitl_px4_receivers_lag(tmp_path):
    """PX4 stamps a fix with its publish time, the receiver's 0.11 s in it; a log flown lag-blind tells it."""
    log = tmp_path / "flight.mcap"
    svc, _, _, _, _ = fly(tmp_path, "px4", "1.14", log_file=str(log), gps_latency_s=0.11, gps_delay_s=0.0)
    _, _, data = cal.calibrate([str(log)], svc.cfg.airframe, link=LinkConfig())
    fit = data.gps_lag
    print(f"\nSITL PX4 1.14, receiver latency 0.11 s: fitted {fit.lag_s:.4f} +- {fit.std_s:.4f} s on {fit.fixes} fixes")
    assert fit.identifiable and abs(fit.lag_s - 0.11) <= 0.02 and fit.std_s < 0.01
    lines = cal.gps_lag_lines(fit, LinkConfig())
    assert f"set [link] gps_delay_s = {fit.lag_s:.3f}" in lines[-1]
    # a config that already takes it out is told nothing to change
    assert len(cal.gps_lag_lines(fit, LinkConfig(gps_delay_s=round(fit.lag_s, 3)))) == 1
