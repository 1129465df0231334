"""Scenarios: everything a simulated flight needs, loaded from TOML (shipped ones by name).

The IMU samples every simulation step, so its rate is ``1 / dt_s`` (the paper: 200 Hz). Shape of
a scenario file (all tables optional except [trajectory]; see sitl_stub/scenarios/*.toml)::

    name = "case3"
    description = "..."
    duration_s = 15.0
    dt_s = 0.005
    [trajectory]        kind = "lissajous" | "point_to_point" | "figure_eight" | "mission" (a whole
                        flight from the ground: takeoff_s, climb_s, altitude_m, blend_s, land_s,
                        yaw_swing_rad, and the pattern in [trajectory.pattern])
    [initial]           pos_ned_m: start there at rest and level (default: in the state that
                        flies the reference exactly at t = 0)
    [wind]              constant_ned_mps, and tables sinusoid, dryden, [[wind.gust]]; all summed
    [disturbance]       force_ned_n (Delta1, world), torque_body_nm (Delta2, body)
    [airframe]          as companion.model.airframe
    [sensors.imu]       accel_noise_mps2, gyro_noise_rps, accel_bias_mps2, gyro_bias_rps,
                        vibration_mps2, vibration_hz, vibration_bandwidth_hz, vibration_low_mps2,
                        vibration_low_hz (sensors.Vibration)
    [sensors.gps]       rate_hz, pos_noise_m, alt_noise_m, vel_noise_mps, latency_s,
                        bias_sigma_m, bias_tau_s
    [sensors.motors]    rate_hz, realisation = "ideal" | "pwm"
    [controller]        bandwidths, dampings and integral times of ControllerGains.from_bandwidth
    [home]              lat_deg, lon_deg, alt_m: the NED origin, for GPS_RAW_INT
    [ground]            arm_s, idle_thrust_fraction, disarm_after_landing_s: the vehicle boots on the
                        ground (a mission trajectory's ground point), arms, idles, flies, lands, disarms
    [battery]           thrust_loss_per_s: the thrust a given PWM gives falls by this fraction per
                        second of flight (battery sag), the motor model never told
    [vehicle]           nav_pos_error_m, nav_vel_error_mps, nav_att_error_rad, nav_error_tau_s: the
                        errors of the estimate the vehicle's own controller flies on (SITL)
    [[faults]]          kind, start_s, duration_s, message, rate (see Fault)
"""

from __future__ import annotations

import copy
import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from companion import config_tables as ct
from companion.control.geometric import ControllerGains
from companion.control.reference import FlatReference
from companion.model.airframe import Airframe, airframe_from_table
from companion.model.geo import GeoReference
from sitl_stub import trajectories as tr
from sitl_stub import wind as wf
from sitl_stub.sensors import GpsSpec, ImuSpec, MotorSpec

FAULT_KINDS = ("drop_stream", "gps_fix_loss", "reboot", "corrupt", "duplicate", "reorder")


@dataclass(frozen=True)
class Fault:
    """A fault the SITL injects: a time window [start_s, start_s + duration_s) of vehicle time.

    drop_stream: ``message`` (a MAVLink name, or "ALL") is not sent. gps_fix_loss: fix_type 1, no
    position. reboot: at start_s the boot clock restarts at 0. corrupt: each outgoing byte is
    flipped with probability ``rate``. duplicate / reorder: each outgoing datagram is sent twice / held
    back behind the next with probability ``rate``.
    """

    kind: str
    start_s: float = 0.0
    duration_s: float = math.inf
    message: str = "ALL"
    rate: float = 0.0

    def active(self, t_s: float) -> bool:
        return self.start_s <= t_s < self.start_s + self.duration_s


@dataclass(frozen=True)
class VehicleNavError:
    """How far the vehicle's own estimate (what its controller flies on) is from truth: first-order
    Gauss-Markov errors with these sigmas and time constant."""

    pos_m: float = 0.02
    vel_mps: float = 0.02
    att_rad: float = 0.002
    tau_s: float = 2.0


DEFAULT_HOME = GeoReference(47.397742, 8.545594, 488.0)  # PX4 SITL's default home


@dataclass(frozen=True)
class GroundSpec:
    """A flight that starts and ends on the ground (needs a mission trajectory): disarmed (motors off)
    until ``arm_s``, armed with the rotors at ``idle_thrust_fraction`` of their maximum until the
    mission's take-off, flown, and after touchdown idle again for ``disarm_after_landing_s`` (PX4's
    COM_DISARM_LAND, 2 s by default) before it disarms."""

    arm_s: float = 2.0
    idle_thrust_fraction: float = 0.05
    disarm_after_landing_s: float = 2.0


@dataclass
class Scenario:
    """A flight: trajectory, wind, fixed disturbances, airframe, sensors and controller."""

    name: str
    trajectory: Callable[[float], FlatReference]
    wind: wf.WindField
    airframe: Airframe = field(default_factory=Airframe)
    description: str = ""
    duration_s: float = 15.0
    dt_s: float = 0.005
    initial_pos_ned_m: np.ndarray | None = None
    force_dist_ned_n: np.ndarray = field(default_factory=lambda: np.zeros(3))
    torque_dist_body_nm: np.ndarray = field(default_factory=lambda: np.zeros(3))
    imu: ImuSpec = field(default_factory=ImuSpec)
    gps: GpsSpec = field(default_factory=GpsSpec)
    motors: MotorSpec = field(default_factory=MotorSpec)
    controller_gains: ControllerGains | None = None
    home: GeoReference = DEFAULT_HOME
    faults: tuple[Fault, ...] = ()
    nav_error: VehicleNavError = field(default_factory=VehicleNavError)
    ground: GroundSpec | None = None
    thrust_loss_per_s: float = 0.0  # battery sag ([battery])

    def copy(self, **changes: Any) -> Scenario:
        """A deep copy with fields replaced (the wind field holds run state, so never share it)."""
        new = copy.deepcopy(self)
        for key, value in changes.items():
            if not hasattr(new, key):
                raise AttributeError(f"Scenario has no field {key!r}")
            setattr(new, key, value)
        return new


_TOP_KEYS = ("name", "description", "duration_s", "dt_s", "trajectory", "initial", "wind",
             "disturbance", "airframe", "sensors", "controller", "home", "vehicle", "faults", "ground",
             "battery")


def scenario_from_table(data: Mapping[str, Any], origin: str = "scenario") -> Scenario:
    """Build a Scenario from a parsed TOML document; errors name the key (prefixed by origin)."""
    try:
        return _scenario_from_table(data)
    except ct.ConfigError as exc:
        raise ct.ConfigError(f"{origin}: {exc}") from exc


def _scenario_from_table(data: Mapping[str, Any]) -> Scenario:
    ct.reject_unknown(data, _TOP_KEYS, "")
    name = ct.string(data, "name", "", "custom")
    description = ct.string(data, "description", "", "")
    duration = ct.number(data, "duration_s", "", 15.0, minimum=0.0, exclusive_minimum=True)
    dt = ct.number(data, "dt_s", "", 0.005, minimum=1e-4, maximum=0.1)
    if "trajectory" not in data:
        raise ct.ConfigError("trajectory: required")
    airframe = airframe_from_table(ct.subtable(data, "airframe", ""), "airframe")

    initial = ct.subtable(data, "initial", "")
    ct.reject_unknown(initial, ("pos_ned_m",), "initial")
    init_pos = ct.vector(initial, "pos_ned_m", "initial") if "pos_ned_m" in initial else None

    dist = ct.subtable(data, "disturbance", "")
    ct.reject_unknown(dist, ("force_ned_n", "torque_body_nm"), "disturbance")

    sensors = ct.subtable(data, "sensors", "")
    ct.reject_unknown(sensors, ("imu", "gps", "motors"), "sensors")
    imu, gps, motors = _sensors(sensors)
    if gps.rate_hz > 1.0 / dt + 1e-9 or motors.rate_hz > 1.0 / dt + 1e-9:
        raise ct.ConfigError(f"sensors: GPS and motor rates cannot exceed the step rate {1 / dt:g} Hz")
    if imu.vibrates and not imu.vibration_hz < 0.5 / dt:
        raise ct.ConfigError(f"sensors.imu.vibration_hz: below the IMU's Nyquist frequency {0.5 / dt:g} Hz "
                             "(the rotor frequency as sampled, aliased)")

    return Scenario(
        name=name,
        description=description,
        duration_s=duration,
        dt_s=dt,
        trajectory=_trajectory(ct.subtable(data, "trajectory", "")),
        wind=_wind(ct.subtable(data, "wind", "")),
        airframe=airframe,
        initial_pos_ned_m=init_pos,
        force_dist_ned_n=ct.vector(dist, "force_ned_n", "disturbance", np.zeros(3)),
        torque_dist_body_nm=ct.vector(dist, "torque_body_nm", "disturbance", np.zeros(3)),
        imu=imu,
        gps=gps,
        motors=motors,
        controller_gains=_controller(ct.subtable(data, "controller", ""), airframe),
        home=_home(ct.subtable(data, "home", "")),
        faults=_faults(data.get("faults", [])),
        nav_error=_nav_error(ct.subtable(data, "vehicle", "")),
        ground=_ground(data),
        thrust_loss_per_s=_battery(ct.subtable(data, "battery", "")),
    )


def _ground(data: Mapping[str, Any]) -> GroundSpec | None:
    if "ground" not in data:
        return None
    g, s, d = ct.subtable(data, "ground", ""), "ground", GroundSpec()
    ct.reject_unknown(g, ("arm_s", "idle_thrust_fraction", "disarm_after_landing_s"), s)
    if ct.subtable(data, "trajectory", "").get("kind") != "mission":
        raise ct.ConfigError("ground: needs a mission trajectory (it says where the ground is and when to take off)")
    spec = GroundSpec(ct.number(g, "arm_s", s, d.arm_s, minimum=0.0),
                      ct.number(g, "idle_thrust_fraction", s, d.idle_thrust_fraction, minimum=0.0, maximum=0.5),
                      ct.number(g, "disarm_after_landing_s", s, d.disarm_after_landing_s, minimum=0.0))
    takeoff = ct.subtable(data, "trajectory", "").get("takeoff_s", 0.0)
    if spec.arm_s > takeoff:
        raise ct.ConfigError(f"ground.arm_s: the vehicle must arm before it takes off at {takeoff} s")
    return spec


def _battery(b: Mapping[str, Any]) -> float:
    ct.reject_unknown(b, ("thrust_loss_per_s",), "battery")
    return ct.number(b, "thrust_loss_per_s", "battery", 0.0, minimum=0.0, maximum=0.01)


def _home(h: Mapping[str, Any]) -> GeoReference:
    ct.reject_unknown(h, ("lat_deg", "lon_deg", "alt_m"), "home")
    d = DEFAULT_HOME
    return GeoReference(ct.number(h, "lat_deg", "home", d.lat_deg, minimum=-90.0, maximum=90.0),
                        ct.number(h, "lon_deg", "home", d.lon_deg, minimum=-180.0, maximum=180.0),
                        ct.number(h, "alt_m", "home", d.alt_m, minimum=-500.0, maximum=9000.0))


def _nav_error(v: Mapping[str, Any]) -> VehicleNavError:
    s, d = "vehicle", VehicleNavError()
    ct.reject_unknown(v, ("nav_pos_error_m", "nav_vel_error_mps", "nav_att_error_rad", "nav_error_tau_s"), s)
    return VehicleNavError(ct.number(v, "nav_pos_error_m", s, d.pos_m, minimum=0.0),
                           ct.number(v, "nav_vel_error_mps", s, d.vel_mps, minimum=0.0),
                           ct.number(v, "nav_att_error_rad", s, d.att_rad, minimum=0.0),
                           ct.number(v, "nav_error_tau_s", s, d.tau_s, minimum=0.0, exclusive_minimum=True))


def _faults(items) -> tuple[Fault, ...]:
    if not isinstance(items, list):
        raise ct.ConfigError("faults: must be an array of tables ([[faults]])")
    out = []
    for i, f in enumerate(items):
        s = f"faults[{i}]"
        if not isinstance(f, Mapping):
            raise ct.ConfigError(f"{s}: must be a table")
        out.append(fault_from_table(f, s))
    return tuple(out)


def fault_from_table(f: Mapping[str, Any], s: str = "fault") -> Fault:
    ct.reject_unknown(f, ("kind", "start_s", "duration_s", "message", "rate"), s)
    kind = ct.string(f, "kind", s, choices=FAULT_KINDS)
    rate = ct.number(f, "rate", s, 0.0, minimum=0.0, maximum=1.0)
    if kind in ("corrupt", "duplicate", "reorder") and rate <= 0.0:
        raise ct.ConfigError(f"{s}.rate: a {kind} fault needs a rate in (0, 1]")
    return Fault(kind, ct.number(f, "start_s", s, 0.0, minimum=0.0),
                 ct.number(f, "duration_s", s, math.inf, minimum=0.0, exclusive_minimum=True),
                 ct.string(f, "message", s, "ALL").upper(), rate)


def _trajectory(t: Mapping[str, Any]) -> Callable[[float], FlatReference]:
    s = "trajectory"
    kind = ct.string(t, "kind", s, choices=("lissajous", "point_to_point", "figure_eight", "mission"))
    if kind == "mission":
        return _mission(t)
    if kind == "lissajous":
        ct.reject_unknown(t, ("kind", "amplitude_m", "angular_rate_rps", "phase_rad", "offset_ned_m",
                              "yaw_rad"), s)
        return tr.Lissajous(
            ct.vector(t, "amplitude_m", s), ct.vector(t, "angular_rate_rps", s),
            ct.vector(t, "phase_rad", s, np.zeros(3)), ct.vector(t, "offset_ned_m", s, np.zeros(3)),
            ct.number(t, "yaw_rad", s, 0.0),
        )
    if kind == "point_to_point":
        ct.reject_unknown(t, ("kind", "start_ned_m", "end_ned_m", "duration_s", "start_time_s",
                              "yaw_rad"), s)
        return tr.PointToPoint(
            ct.vector(t, "start_ned_m", s), ct.vector(t, "end_ned_m", s),
            ct.number(t, "duration_s", s, minimum=0.0, exclusive_minimum=True),
            ct.number(t, "start_time_s", s, 0.0, minimum=0.0), ct.number(t, "yaw_rad", s, 0.0),
        )
    ct.reject_unknown(t, ("kind", "half_width_m", "mean_speed_mps", "altitude_m", "yaw_rad"), s)
    return tr.figure_eight(
        ct.number(t, "half_width_m", s, minimum=0.0, exclusive_minimum=True),
        ct.number(t, "mean_speed_mps", s, minimum=0.0, exclusive_minimum=True),
        ct.number(t, "altitude_m", s, 5.0), ct.number(t, "yaw_rad", s, 0.0),
    )


def _mission(t: Mapping[str, Any]) -> tr.Mission:
    s = "trajectory"
    ct.reject_unknown(t, ("kind", "ground_ned_m", "altitude_m", "takeoff_s", "climb_s", "blend_s", "land_s",
                          "sink_m", "yaw_swing_rad", "pattern"), s)
    pattern = _trajectory(ct.subtable(t, "pattern", s))
    if not isinstance(pattern, tr.Lissajous):
        raise ct.ConfigError("trajectory.pattern: a lissajous or figure_eight pattern")
    positive = {"minimum": 0.0, "exclusive_minimum": True}
    m = tr.Mission(pattern, ct.vector(t, "ground_ned_m", s, np.zeros(3)), ct.number(t, "altitude_m", s, **positive),
                   ct.number(t, "takeoff_s", s, minimum=0.0), ct.number(t, "climb_s", s, **positive),
                   ct.number(t, "blend_s", s, **positive), ct.number(t, "land_s", s, **positive),
                   ct.number(t, "sink_m", s, 0.3, minimum=0.0), ct.number(t, "yaw_swing_rad", s, 0.0))
    if m.land_s < m.takeoff_s + m.climb_s + 2.0 * m.blend_s:
        raise ct.ConfigError("trajectory.land_s: the descent starts after the climb and both blends "
                             f"(at least {m.takeoff_s + m.climb_s + 2.0 * m.blend_s:g} s)")
    return m


def _wind(w: Mapping[str, Any]) -> wf.WindField:
    s = "wind"
    ct.reject_unknown(w, ("constant_ned_mps", "sinusoid", "dryden", "gust"), s)
    parts: list[wf.WindField] = []
    if "constant_ned_mps" in w:
        parts.append(wf.ConstantWind(ct.vector(w, "constant_ned_mps", s)))
    if "sinusoid" in w:
        q, qs = ct.subtable(w, "sinusoid", s), "wind.sinusoid"
        ct.reject_unknown(q, ("amplitude_mps", "frequency_hz", "phase_rad", "mean_ned_mps"), qs)
        parts.append(wf.SinusoidalWind(
            ct.vector(q, "amplitude_mps", qs), ct.vector(q, "frequency_hz", qs, minimum=0.0),
            ct.vector(q, "phase_rad", qs, np.zeros(3)), ct.vector(q, "mean_ned_mps", qs, np.zeros(3)),
        ))
    if "dryden" in w:
        q, qs = ct.subtable(w, "dryden", s), "wind.dryden"
        ct.reject_unknown(q, ("mean_ned_mps", "sigma_mps", "altitude_m", "airspeed_mps"), qs)
        sigma_raw = q.get("sigma_mps")
        sigma = (ct.vector(q, "sigma_mps", qs, minimum=0.0) if isinstance(sigma_raw, list)
                 else ct.number(q, "sigma_mps", qs, minimum=0.0))
        airspeed = (ct.number(q, "airspeed_mps", qs, minimum=0.0, exclusive_minimum=True)
                    if "airspeed_mps" in q else None)
        parts.append(wf.DrydenTurbulence(
            ct.vector(q, "mean_ned_mps", qs, np.zeros(3)), sigma,
            ct.number(q, "altitude_m", qs, 10.0, minimum=0.0, exclusive_minimum=True), airspeed,
        ))
    gusts = w.get("gust", [])
    if not isinstance(gusts, list):
        raise ct.ConfigError("wind.gust: must be an array of tables ([[wind.gust]])")
    for i, g in enumerate(gusts):
        gs = f"wind.gust[{i}]"
        if not isinstance(g, Mapping):
            raise ct.ConfigError(f"{gs}: must be a table")
        ct.reject_unknown(g, ("amplitude_ned_mps", "start_s", "rise_s", "hold_s"), gs)
        parts.append(wf.OneCosineGust(
            ct.vector(g, "amplitude_ned_mps", gs), ct.number(g, "start_s", gs, minimum=0.0),
            ct.number(g, "rise_s", gs, minimum=0.0, exclusive_minimum=True),
            ct.number(g, "hold_s", gs, 0.0, minimum=0.0),
        ))
    if not parts:
        return wf.ConstantWind(np.zeros(3))
    return parts[0] if len(parts) == 1 else wf.SumWind(parts)


def _sensors(sensors: Mapping[str, Any]) -> tuple[ImuSpec, GpsSpec, MotorSpec]:
    i, s = ct.subtable(sensors, "imu", "sensors"), "sensors.imu"
    ct.reject_unknown(i, ("accel_noise_mps2", "gyro_noise_rps", "accel_bias_mps2", "gyro_bias_rps",
                          "vibration_mps2", "vibration_hz", "vibration_bandwidth_hz", "vibration_low_mps2",
                          "vibration_low_hz"), s)
    d = ImuSpec()
    positive = {"minimum": 0.0, "exclusive_minimum": True}
    imu = ImuSpec(
        ct.number(i, "accel_noise_mps2", s, d.accel_noise_mps2, minimum=0.0),
        ct.number(i, "gyro_noise_rps", s, d.gyro_noise_rps, minimum=0.0),
        ct.vector(i, "accel_bias_mps2", s, np.zeros(3)), ct.vector(i, "gyro_bias_rps", s, np.zeros(3)),
        ct.vector(i, "vibration_mps2", s, np.zeros(3), minimum=0.0),
        ct.number(i, "vibration_hz", s, d.vibration_hz, **positive),
        ct.number(i, "vibration_bandwidth_hz", s, d.vibration_bandwidth_hz, **positive),
        ct.vector(i, "vibration_low_mps2", s, np.zeros(3), minimum=0.0),
        ct.number(i, "vibration_low_hz", s, d.vibration_low_hz, **positive),
    )
    g, s = ct.subtable(sensors, "gps", "sensors"), "sensors.gps"
    dg = GpsSpec()
    ct.reject_unknown(g, tuple(GpsSpec.__dataclass_fields__), s)
    positive = {"minimum": 0.0, "exclusive_minimum": True}
    gps = GpsSpec(
        ct.number(g, "rate_hz", s, dg.rate_hz, **positive),
        ct.number(g, "pos_noise_m", s, dg.pos_noise_m, minimum=0.0),
        ct.number(g, "alt_noise_m", s, dg.alt_noise_m, minimum=0.0),
        ct.number(g, "vel_noise_mps", s, dg.vel_noise_mps, minimum=0.0),
        ct.number(g, "latency_s", s, dg.latency_s, minimum=0.0, maximum=2.0),
        ct.number(g, "bias_sigma_m", s, dg.bias_sigma_m, minimum=0.0),
        ct.number(g, "bias_tau_s", s, dg.bias_tau_s, **positive),
    )
    m, s = ct.subtable(sensors, "motors", "sensors"), "sensors.motors"
    ct.reject_unknown(m, ("rate_hz", "realisation"), s)
    motors = MotorSpec(
        ct.number(m, "rate_hz", s, MotorSpec.rate_hz, **positive),
        ct.string(m, "realisation", s, "ideal", choices=("ideal", "pwm")),
    )
    return imu, gps, motors


_CONTROLLER_KEYS = ("position_bandwidth_rps", "position_damping", "attitude_bandwidth_rps",
                    "attitude_damping", "position_integral_time_s", "attitude_integral_time_s")


def _controller(c: Mapping[str, Any], airframe: Airframe) -> ControllerGains:
    ct.reject_unknown(c, _CONTROLLER_KEYS, "controller")
    kwargs = {k: ct.number(c, k, "controller", minimum=0.0, exclusive_minimum=True)
              for k in _CONTROLLER_KEYS if k in c}
    return ControllerGains.from_bandwidth(airframe, **kwargs)


# ---------------------------------------------------------------------- shipped scenarios


def shipped_scenarios() -> list[str]:
    """Names of the scenario files shipped in the package."""
    folder = resources.files("sitl_stub") / "scenarios"
    return sorted(p.name[:-5] for p in folder.iterdir() if p.name.endswith(".toml"))


def load_scenario(name_or_path: str | Path) -> Scenario:
    """A shipped scenario by name (``case3``), or any scenario TOML file by path."""
    path = Path(name_or_path)
    if path.suffix == ".toml" or path.exists():
        return scenario_from_table(ct.read_toml(path), str(path))
    name = str(name_or_path)
    resource = resources.files("sitl_stub") / "scenarios" / f"{name}.toml"
    if not resource.is_file():
        raise ct.ConfigError(f"unknown scenario {name!r} (shipped: {', '.join(shipped_scenarios())})")
    return scenario_from_table(ct.parse_toml(resource.read_text(), name), name)
