"""`companion calibrate --fleet`: one airframe from several flights of one vehicle; a flight flown with a
payload the airframe does not know (its thrust looks 30% short) is seen by its own fit's thrust scale and
left out, and the fleet's airframe is the joint fit of the others. SITL flights of the real-vehicle quad
(calibration trajectory, in wind), each through the live service."""

import os
import subprocess
import sys

import pytest

from companion.experiments.real_vehicle import fly_real_vehicle, px4_config
from companion.model.airframe import load_airframe
from sitl_stub.scenario import load_scenario

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
ENV = {**os.environ, "PYTHONPATH": ROOT, "MAVLINK20": "1"}
DURATION_S = 60.0
PAYLOAD = 1.3  # the heavy flight's mass over the airframe's


@pytest.fixture(scope="module")
def fleet(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("calibrate-fleet")
    sc = load_scenario("real-vehicle-calibration")
    cfg = px4_config()
    logs = []
    for seed in (100, 101, 102):
        logs.append(tmp / f"flight-{seed}.mcap")
        fly_real_vehicle(seed, sc, cfg, duration_s=DURATION_S, log_path=str(logs[-1]))
    heavy = sc.copy(airframe=sc.airframe.with_changes(mass_kg=sc.airframe.mass_kg * PAYLOAD))
    logs.append(tmp / "flight-payload.mcap")
    fly_real_vehicle(103, heavy, cfg, duration_s=DURATION_S, log_path=str(logs[-1]))
    (tmp / "prior.toml").write_text(
        f"[airframe]\nmass_kg = {sc.airframe.mass_kg}\ninertia_kgm2 = {sc.airframe.inertia_kgm2.diagonal().tolist()}\n"
        f"[airframe.drag]\nquadratic_m2 = {sc.airframe.drag_quadratic_m2.tolist()}\n"
        f"linear_kgps = {sc.airframe.drag_linear_kgps.tolist()}\n[airframe.motors]\n"
        f"arm_length_m = {sc.airframe.motors.arm_length_m}\nthrust_max_n = {sc.airframe.motors.thrust_max_n}\n"
        f"thrust_curve_fac = {sc.airframe.motors.thrust_curve_fac}\n")
    out = tmp / "airframe.toml"
    done = subprocess.run([sys.executable, "-m", "companion", "calibrate", "--fleet", *map(str, logs), "--airframe",
                           str(tmp / "prior.toml"), "--out", str(out)], env=ENV, capture_output=True, text=True,
                          timeout=600)
    assert done.returncode == 0, done.stderr[-3000:]
    return {"sc": sc, "out": out, "stdout": done.stdout}


def test_the_flight_with_a_payload_is_left_out(fleet):
    print(fleet["stdout"])
    rows = {line.split()[0]: line for line in fleet["stdout"].splitlines() if line.strip().startswith("flight-")}
    assert len(rows) == 4
    assert "NO: its thrust scale" in rows["flight-payload.mcap"]
    assert all(rows[f"flight-{s}.mcap"].rstrip().endswith("yes") for s in (100, 101, 102))
    assert "3 kept" in fleet["stdout"]


def test_the_fleets_airframe_is_the_vehicles(fleet):
    """The joint fit of the three good flights: the thrust at full command within 5% of the true one
    (measured 2%; the payload's flight, kept, would pull the joint thrust scale about 7% low)."""
    af, true = load_airframe(fleet["out"]), fleet["sc"].airframe
    assert af.motors.thrust_max_n == pytest.approx(true.motors.thrust_max_n, rel=0.05)
    assert "flight-payload" not in fleet["out"].read_text()


def test_the_joint_fit_is_of_every_kept_flight_each_with_its_own_wind(fleet):
    """The flights share a clock (each starts at 0 s, as a vehicle powered up for each flight does): the joint fit
    once read them as the files of one flight and kept the first one's samples alone. Now every kept flight's
    airborne samples are in it, and each flight has its own wind knots on its own clock."""
    out = fleet["stdout"].splitlines()
    rows = [line.split() for line in out if line.strip().startswith("flight-")]
    kept = [int(row[1]) for row in rows if row[-1] == "yes"]
    joint = next(line for line in out if line.startswith("calibrate (in wind): "))
    assert f"3 flights, {sum(kept)} airborne IMU samples" in joint, joint
    winds = [line for line in out if "wind N E (m/s) of flight" in line]
    assert [w.split(" of flight ")[1].split()[0] for w in winds] == ["1", "2", "3"], winds
    assert "of flight 3: t=" in fleet["out"].read_text()


def test_a_warning_of_several_flights_is_printed_once_with_the_flights_it_came_from():
    """The fleet report said each flight's warnings in turn (the motor-rate one three times for three flights)."""
    from companion.analysis.calibrate_fleet import FlightFit, fleet_warnings

    def flight(name, *warnings):
        return FlightFit(f"/logs/{name}", warnings=list(warnings))

    rate = "motor outputs at 50 Hz against IMU at 200 Hz"
    three = [flight("a.mcap", rate), flight("b.mcap", rate, "no ESC telemetry"), flight("c.mcap", rate)]
    assert fleet_warnings(three) == [f"the 3 flights: {rate}", "b.mcap: no ESC telemetry"]
    assert fleet_warnings(three[:1] + [flight("d.mcap")]) == [f"a.mcap: {rate}"]
    assert fleet_warnings([flight("e.mcap", rate)]) == [f"e.mcap: {rate}"]
    assert fleet_warnings(three[1:2] + [flight("f.mcap", "no ESC telemetry")]) == [
        f"b.mcap: {rate}", "the 2 flights: no ESC telemetry"]
