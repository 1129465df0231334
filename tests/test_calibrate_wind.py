"""companion calibrate without still air (issue 14, part 4): the real-vehicle quad's calibration flight in
wind, through the live service, from a prior 30% off; the fit of the airframe and a slow wind."""

import os
import subprocess
import sys
from dataclasses import replace

import numpy as np
import pytest

from companion.analysis.calibrate import calibrate
from companion.experiments.real_vehicle import fly_real_vehicle, px4_config
from companion.model.airframe import load_airframe
from sitl_stub.scenario import load_scenario

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
ENV = {**os.environ, "PYTHONPATH": ROOT, "MAVLINK20": "1"}
OFF = 1.3


def drag_force(af, axis, speed):
    return 0.5 * af.air_density_kgm3 * af.drag_quadratic_m2[axis] * speed**2 + af.drag_linear_kgps[axis] * speed


@pytest.fixture(scope="module")
def calibration(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("calibrate-wind")
    sc = load_scenario("real-vehicle-calibration")
    true = sc.airframe
    prior = true.with_changes(drag_quadratic_m2=true.drag_quadratic_m2 * OFF,
                              drag_linear_kgps=true.drag_linear_kgps * OFF,
                              motors=replace(true.motors, thrust_max_n=true.motors.thrust_max_n / OFF,
                                             thrust_curve_fac=true.motors.thrust_curve_fac / OFF))
    cfg = replace(px4_config(), airframe=prior)
    log = tmp / "calibration.mcap"
    flight = fly_real_vehicle(100, sc, cfg, log_path=str(log))
    (tmp / "prior.toml").write_text(
        "[airframe]\nmass_kg = 2.0\ninertia_kgm2 = [0.02, 0.02, 0.04]\n[airframe.drag]\n"
        f"quadratic_m2 = {prior.drag_quadratic_m2.tolist()}\nlinear_kgps = {prior.drag_linear_kgps.tolist()}\n"
        f"[airframe.motors]\narm_length_m = 0.226\nthrust_max_n = {prior.motors.thrust_max_n}\n"
        f"thrust_curve_fac = {prior.motors.thrust_curve_fac}\n")
    out = tmp / "airframe.toml"
    done = subprocess.run([sys.executable, "-m", "companion", "calibrate", str(log), "--airframe",
                           str(tmp / "prior.toml"), "--out", str(out)], env=ENV, capture_output=True, text=True,
                          timeout=300)
    assert done.returncode == 0, done.stderr[-3000:]
    return {"sc": sc, "true": true, "prior": prior, "flight": flight, "log": log, "out": out, "stdout": done.stdout,
            "cfg": cfg}


def test_the_thrust_the_offset_and_the_horizontal_drag_within_10_percent(calibration):
    """From the prior 30% off: the thrust (at full command), the thrust curve and the accelerometer's
    body-y offset each within 10%; the horizontal drag force at 3, 6 and 9 m/s within 10% (the split
    between its quadratic and linear parts is less determined: docs/estimator.md gives the figures)."""
    af, true, sc = load_airframe(calibration["out"]), calibration["true"], calibration["sc"]
    print(calibration["stdout"])
    assert af.motors.thrust_max_n == pytest.approx(true.motors.thrust_max_n, rel=0.10)
    assert af.motors.thrust_curve_fac == pytest.approx(true.motors.thrust_curve_fac, rel=0.10)
    assert af.accel_offset_body_mps2[1] == pytest.approx(sc.imu.accel_bias_mps2[1], rel=0.10)
    assert abs(af.accel_offset_body_mps2[0]) < 0.05
    speeds = np.array([3.0, 6.0, 9.0])
    for axis in (0, 1):
        np.testing.assert_allclose(drag_force(af, axis, speeds), drag_force(true, axis, speeds), rtol=0.10)
    # what the flight could not tell is said so, and keeps the prior
    text = calibration["out"].read_text()
    assert "NOT identified" in text or "identified per axis" in text
    assert "not identified" in calibration["stdout"]


def test_the_wind_is_fitted_within_0_3_mps_of_its_slow_part(calibration):
    """The fitted wind against the truth's slow part (the truth projected on the fit's knots, so that the
    turbulence about it, which a constant-plus-slow wind cannot follow, does not count)."""
    prior, cfg, flight = calibration["prior"], calibration["cfg"], calibration["flight"]
    result, _, data = calibrate([str(calibration["log"])], prior, cfg.estimator.ukf_config().noise)
    t = data.t_s[data.fit_mask]
    k = np.clip(np.rint(t / flight.dt_s).astype(int), 0, len(flight.truth_wind_ned) - 1)
    truth = flight.truth_wind_ned[k, :2]
    phi = np.stack([np.interp(t, result.knots_s, np.eye(len(result.knots_s))[j])
                    for j in range(len(result.knots_s))], axis=1)
    slow, *_ = np.linalg.lstsq(phi, truth, rcond=None)
    err = result.wind_at(t)[:, :2] - phi @ slow
    assert np.all(np.sqrt(np.mean(err**2, axis=0)) <= 0.3), np.sqrt(np.mean(err**2, axis=0))


def test_a_flight_on_the_ground_only_is_refused(tmp_path):
    """No airborne flight in the log: a clear message and exit 2, no airframe written."""
    sc = load_scenario("real-vehicle").copy(duration_s=6.0)  # arms at 3 s, never takes off
    log = tmp_path / "ground.mcap"
    fly_real_vehicle(0, sc, log_path=str(log))
    done = subprocess.run([sys.executable, "-m", "companion", "calibrate", str(log), "--out",
                           str(tmp_path / "a.toml")], env=ENV, capture_output=True, text=True, timeout=120)
    assert done.returncode == 2 and "Traceback" not in done.stderr, done.stderr
    assert not (tmp_path / "a.toml").exists()
