"""The service's configuration: one TOML file; unknown keys and bad values are rejected, key named.

Sections: [airframe] (companion.model.airframe, motors included), [link], [estimator], [output],
[logging]. Command-line flags override the file.
"""

from __future__ import annotations

import importlib.util
from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

from companion import config_tables as ct
from companion.estimation.nav_models import NavNoise
from companion.estimation.ukf import UkfConfig
from companion.estimation.wind_process import WindProcess
from companion.model.airframe import Airframe, airframe_from_table

DEFAULT_CONFIG_TOML = """\
# companion-wind service configuration. Every key is optional; these are the defaults.

[link]
connect = "udpin:0.0.0.0:14550"   # udpin:, udpout:, tcp:, tcpin:, or /dev/ttyX:BAUD
vehicle_sysid = 0                  # 0: learn it from the first vehicle HEARTBEAT
vehicle_compid = 1
imu_rate_hz = 200.0                # requested with MAV_CMD_SET_MESSAGE_INTERVAL
gps_rate_hz = 10.0
motor_rate_hz = 50.0
attitude_rate_hz = 50.0
stream_timeout_s = 2.0             # a stream quiet this long is requested again, and flagged
signing_key_file = ""              # MAVLink 2 signing: a 32-byte key, mode 0600; unsigned frames are then refused
# motor_port = 0                   # the SERVO_OUTPUT_RAW port of the motors (PX4: 1 for AUX on a board with IO)
# motor_outputs = [1, 2, 3, 4]     # the output channel of motor 1..n (PX4: PWM_MAIN_FUNCn / PWM_AUX_FUNCn = 101..)
# motor_encoding = "pwm"           # pwm (us), dshot (PX4: 0 stop, dshot_min x 1999..1999), dronecan (0..8191), range
motor_range = [1000.0, 2000.0]     # for motor_encoding = "range": the output at zero and at full throttle
# dshot_min = 0.055                # for motor_encoding = "dshot": PX4's DSHOT_MIN (zero throttle at 1999 x it)
autopilot = "auto"                 # auto (from the HEARTBEAT), px4, ardupilot, generic: what to ask for, and how
# imu_filter_hz = 0.0              # the autopilot's IMU low-pass (ArduPilot: INS_ACCEL_FILTER, 20); 0: none
# gyro_filter_hz = -1.0            # its gyro's, where it differs (ArduPilot: INS_GYRO_FILTER); -1: imu_filter_hz's
# gps_delay_s = 0.0                # how old a fix is at its GPS_RAW_INT time (boot-time stamps): PX4 EKF2_GPS_DELAY,
                                   # ArduPilot GPS_DELAY_MS; 0: the stamp is the fix's time
thrust_source = "outputs"          # outputs (the motor commands), esc_rpm (ESC telemetry: T = k w^2 with
                                   # [airframe.motors] thrust_coeff_n_s2; until that is known, the telemetry
                                   # is logged for companion calibrate and the thrust is the outputs')
read_parameters = "auto"           # auto: at start, the motor_*, dshot_min, *_filter_hz and gps_delay_s this
                                   # file leaves out (commented out above: their defaults) are read from the
                                   # autopilot's parameters, as companion setup reads them; off: these defaults

[estimator]
name = "ukf"
kernel = "compiled"                # the IMU interval compiled with numba (cached: NUMBA_CACHE_DIR), or "numpy"
fusion_horizon_s = 0.12            # at least the GPS latency of the receiver (PX4 EKF2_GPS_DELAY)
reorder_window_s = 0.02
q_wind = 0.1                       # m/s/sqrt(s)
q_wind_rate = 1.5                  # m/s^2/sqrt(s)
vertical_wind_prior_std_mps = 0.0  # > 0: the vertical wind held to the atmosphere's own (a Gauss-Markov process
vertical_wind_prior_tau_s = 10.0   # about 0 with this 1-sigma and time constant), where the thrust does not
                                   # separate it; 0: estimated as the horizontal is
accel_noise_mps2 = 0.097            # 1-sigma per sample: the floor of the noise measured from the innovations
accel_noise_max_mps2 = 6.0         # its ceiling (a real quad vibrates 1-3 m/s^2); = the floor: a fixed noise
accel_noise_tau_s = 5.0            # how fast the measured noise follows the vibration
accel_noise_source = "vibration"   # the samples' content above the band a wind can move, so that the NIS
                                   # tests the model (the only source: R from the innovations is refused)
vibration_window_s = 0.5
autopilot_velocity_noise_mps = 0.0 # > 0: the aided mode, the autopilot's own velocity (LOCAL_POSITION_NED) fused
autopilot_velocity_correlation_s = 0.0 # its error's correlation time: each sample weighed as dt / (2 tau) of one
gps_vel_noise_mps = 0.0            # > 0: the receiver's horizontal velocity (GPS_RAW_INT vel, cog) fused too
autopilot_attitude_noise_rad = 0.0 # > 0: the autopilot's attitude fused with this 1-sigma per axis; needed where
                                   # the IMU stream is too slow (under 50 Hz) for its gyro to carry the attitude
gyro_noise_rps = 0.009
gps_pos_noise_m = 0.3
gps_alt_noise_m = 0.5
estimate_force_disturbance = false
estimate_accel_bias = false        # the accelerometer's offset: true, false, "auto" (the IMU not bias-corrected)
estimate_thrust_scale = false      # the true thrust over the motor model's (battery sag, prop wear)
# how far the thrust wanders from a held motor report of age a: min(q a + (r a)^2, max_std^2)
thrust_hold_q_n2ps = 1.2           # N^2/s (bench/thrust_hold.py measures it on a flight)
thrust_hold_rate_nps = 2.5         # N/s
thrust_hold_max_std_n = 2.5        # N

[output]
wind_cov_rate_hz = 10.0
gustiness_window_s = 10.0
wind_message = "auto"              # ArduPilot's WIND (168) beside WIND_COV (Mission Planner): auto, on, off

[foxglove]
listen = ""                        # HOST:PORT: the log's channels live over the Foxglove WebSocket (Foxglove's
                                   # "Open connection", ws://HOST:PORT); "": off. 127.0.0.1 unless you open it
backlog_messages = 1024            # per client: a client that falls behind loses its oldest messages

[logging]
dir = "logs"
rotate_mb = 512.0
rotate_s = 3600.0
queue_size = 20000
writer = "mcap"                    # mcap (ours) or foxglove-sdk (Foxglove's; pip install companion-wind[foxglove-sdk])

[airframe]
mass_kg = 2.0
inertia_kgm2 = [0.02, 0.02, 0.04]
gravity_mps2 = 9.81
air_density_kgm3 = 1.225

[airframe.drag]
quadratic_m2 = [0.03265, 0.03265, 0.01633]
linear_kgps = [0.0, 0.0, 0.0]

[airframe.motors]
arm_length_m = 0.169
thrust_max_n = 12.0
yaw_moment_coeff_m = 0.0135
pwm_min_us = 1000.0
pwm_max_us = 2000.0

[airframe.disturbance]
force_ned_n = [0.0, 0.0, 0.0]
torque_body_nm = [0.0, 0.0, 0.0]

[airframe.calibration]             # written by companion calibrate: what it identified on this vehicle
identified = []                    # of "thrust", "drag_z", "drag_xy", "accel_offset"; the rest are priors, and the
                                   # wind's sigma carries their uncertainty (no valid wind until it is under 1.5)
"""


@dataclass(frozen=True)
class LinkConfig:
    connect: str = "udpin:0.0.0.0:14550"
    vehicle_sysid: int = 0
    vehicle_compid: int = 1
    imu_rate_hz: float = 200.0
    gps_rate_hz: float = 10.0
    motor_rate_hz: float = 50.0
    attitude_rate_hz: float = 50.0
    stream_timeout_s: float = 2.0
    signing_key_file: str = ""
    # which SERVO_OUTPUT_RAW carries the motors: its port, and the 1-based output channel of motor 1..4
    # (PX4: PWM_MAIN_FUNCn / PWM_AUX_FUNCn; `companion import` prints them for a logged vehicle)
    motor_port: int = 0
    motor_outputs: tuple[int, ...] = ()  # empty: outputs 1..n for the airframe's n rotors
    motor_encoding: str = "pwm"
    motor_range: tuple[float, float] = (1000.0, 2000.0)
    dshot_min: float = 0.055  # PX4's DSHOT_MIN: its DShot driver's output at zero throttle is 1999 x it
    autopilot: str = "auto"
    # the cut-off of the second-order low-pass the autopilot puts on its IMU messages (ArduPilot's
    # INS_ACCEL_FILTER); its delay is taken out of the IMU's time (link.ingest); 0: not filtered
    imu_filter_hz: float = 0.0
    # the gyro's low-pass where it is not the accelerometer's (ArduPilot: INS_GYRO_FILTER, with its notches
    # apart); -1: the same as imu_filter_hz
    gyro_filter_hz: float = -1.0
    # how old a fix is at its boot-time GPS_RAW_INT stamp: PX4 stamps the driver's publish time and ArduPilot the
    # fix's arrival, the receiver's latency in both (their EKFs subtract EKF2_GPS_DELAY, GPS_DELAY_MS); a fix in
    # UTC (PX4 main) carries the receiver's own time of the fix and is not shifted
    gps_delay_s: float = 0.0
    # where the rotor thrust comes from: "outputs" (the motor commands through the thrust curve) or "esc_rpm"
    # (the ESCs' reported speed, T = k w^2: what the rotors make, battery sag and ESC lag included)
    thrust_source: str = "outputs"
    # the settings of PARAMETER_SETTINGS to take from the autopilot's parameters at start (service.
    # vehicle_parameters): a config file's ``read_parameters = "auto"`` names those it leaves out; a config
    # built in code names none
    from_parameters: frozenset[str] = frozenset()


# what the autopilot's parameters say of the link (companion setup writes them; issue 25, point 17)
PARAMETER_SETTINGS = ("motor_port", "motor_outputs", "motor_encoding", "dshot_min", "imu_filter_hz",
                      "gyro_filter_hz", "gps_delay_s")


@dataclass(frozen=True)
class EstimatorConfig:
    name: str = "ukf"
    kernel: str = "compiled"  # "compiled": ukf_kernel (numba); "numpy": the reference steps
    fusion_horizon_s: float = 0.12
    reorder_window_s: float = 0.02
    q_wind: float = 0.1
    q_wind_rate: float = 1.5
    vertical_wind_prior_std_mps: float = 0.0
    vertical_wind_prior_tau_s: float = 10.0
    accel_noise_mps2: float = 0.097  # the floor of the adapted noise
    accel_noise_max_mps2: float = 6.0  # its ceiling; equal to the floor: fixed
    accel_noise_tau_s: float = 5.0
    accel_noise_source: str = "vibration"
    vibration_window_s: float = 0.5
    gyro_noise_rps: float = 0.009
    gps_pos_noise_m: float = 0.3
    gps_alt_noise_m: float = 0.5
    estimate_force_disturbance: bool = False
    # "auto": where the autopilot's IMU is not bias-corrected (ArduPilot). Not the default: on the SITL's
    # ArduPilot 4.5 flight it costs accuracy (docs/autopilots.md)
    estimate_accel_bias: bool | str = False
    estimate_thrust_scale: bool = False
    thrust_hold_q_n2ps: float = 1.2
    thrust_hold_rate_nps: float = 2.5
    thrust_hold_max_std_n: float = 2.5
    # > 0: the autopilot's own velocity (LOCAL_POSITION_NED) is fused with this 1-sigma (the aided mode)
    autopilot_velocity_noise_mps: float = 0.0
    autopilot_velocity_correlation_s: float = 0.0  # its error's correlation time (the aided mode; s)
    gps_vel_noise_mps: float = 0.0  # > 0: the receiver's horizontal velocity fused with this 1-sigma
    # > 0: the autopilot's attitude (ATTITUDE_QUATERNION) is fused with this 1-sigma per axis (rad)
    autopilot_attitude_noise_rad: float = 0.0

    def ukf_config(self, imu_bias_corrected: bool = True) -> UkfConfig:
        """The filter's configuration; ``imu_bias_corrected``: whether the IMU it will read has the
        autopilot's bias estimate taken out (decides ``estimate_accel_bias = "auto"``)."""
        accel_bias = self.estimate_accel_bias if isinstance(self.estimate_accel_bias, bool) else \
            not imu_bias_corrected
        return UkfConfig(wind=WindProcess("constant_rate", q_wind=self.q_wind, q_rate=self.q_wind_rate,
                                          vertical_std_mps=self.vertical_wind_prior_std_mps,
                                          vertical_tau_s=self.vertical_wind_prior_tau_s),
                         noise=NavNoise(accel_noise_mps2=self.accel_noise_mps2,
                                        accel_noise_max_mps2=self.accel_noise_max_mps2,
                                        accel_noise_tau_s=self.accel_noise_tau_s, gyro_noise_rps=self.gyro_noise_rps,
                                        accel_noise_source=self.accel_noise_source,
                                        vibration_window_s=self.vibration_window_s,
                                        gps_pos_noise_m=self.gps_pos_noise_m, gps_alt_noise_m=self.gps_alt_noise_m,
                                        thrust_hold_q_n2ps=self.thrust_hold_q_n2ps,
                                        thrust_hold_rate_nps=self.thrust_hold_rate_nps,
                                        thrust_hold_max_std_n=self.thrust_hold_max_std_n,
                                        autopilot_velocity_noise_mps=self.autopilot_velocity_noise_mps,
                                        autopilot_velocity_correlation_s=self.autopilot_velocity_correlation_s,
                                        autopilot_attitude_noise_rad=self.autopilot_attitude_noise_rad,
                                        gps_vel_noise_mps=self.gps_vel_noise_mps),
                         estimate_force_disturbance=self.estimate_force_disturbance,
                         estimate_accel_bias=accel_bias,
                         estimate_thrust_scale=self.estimate_thrust_scale,
                         fusion_horizon_s=self.fusion_horizon_s, compiled=self.kernel == "compiled")


@dataclass(frozen=True)
class OutputConfig:
    wind_cov_rate_hz: float = 10.0
    gustiness_window_s: float = 10.0
    wind_message: str = "auto"


@dataclass(frozen=True)
class FoxgloveConfig:
    listen: str = ""  # HOST:PORT of the live WebSocket (companion.logs.live); "": off
    backlog_messages: int = 1024


@dataclass(frozen=True)
class LoggingConfig:
    dir: str = "logs"
    rotate_mb: float = 512.0
    rotate_s: float = 3600.0
    queue_size: int = 20000
    writer: str = "mcap"  # "mcap" (companion.logs.writer) or "foxglove-sdk" (companion.logs.sdk_writer)


@dataclass(frozen=True)
class ServiceConfig:
    link: LinkConfig = field(default_factory=LinkConfig)
    estimator: EstimatorConfig = field(default_factory=EstimatorConfig)
    output: OutputConfig = field(default_factory=OutputConfig)
    logging: LoggingConfig = field(default_factory=LoggingConfig)
    airframe: Airframe = field(default_factory=Airframe)
    foxglove: FoxgloveConfig = field(default_factory=FoxgloveConfig)
    source: str = "<defaults>"


def _section(data: Mapping[str, Any], name: str, cls, fields: dict[str, tuple]) -> Any:
    table = ct.subtable(data, name, "")
    ct.reject_unknown(table, fields, name)
    d = cls()
    kwargs = {}
    for key, spec in fields.items():
        kind = spec[0]
        if kind == "custom":
            continue  # read by its own function
        default = getattr(d, key)
        if kind == "str":
            kwargs[key] = ct.string(table, key, name, default, choices=spec[1] if len(spec) > 1 else None)
        elif kind == "bool":
            kwargs[key] = ct.boolean(table, key, name, default)
        elif kind == "int":
            value = ct.number(table, key, name, default, minimum=spec[1], maximum=spec[2])
            if value != int(value):
                raise ct.ConfigError(f"{name}.{key}: must be a whole number, got {value}")
            kwargs[key] = int(value)
        else:
            kwargs[key] = ct.number(table, key, name, default, minimum=spec[1], exclusive_minimum=spec[2])
    return cls(**kwargs)


POS = ("num", 0.0, True)
NONNEG = ("num", 0.0, False)


def _motor_outputs(table: Mapping[str, Any], rotors: int) -> tuple[int, ...]:
    """link.motor_outputs: the output channel (1..16) of each of the airframe's ``rotors``, all different
    (default 1..rotors)."""
    default = tuple(range(1, rotors + 1))
    values = ct.vector(table, "motor_outputs", "link", default, length=rotors, minimum=1)
    if any(v != int(v) or v > 16 for v in values) or len(set(values)) != len(values):
        raise ct.ConfigError(f"link.motor_outputs: {rotors} different whole channel numbers 1..16 (one per rotor "
                             f"of the airframe), got {table.get('motor_outputs')!r}")
    return tuple(int(v) for v in values)


def config_from_table(data: Mapping[str, Any], source: str = "<table>") -> ServiceConfig:
    try:
        ct.reject_unknown(data, ("link", "estimator", "output", "logging", "airframe", "foxglove"), "")
        link = _section(data, "link", LinkConfig, {
            "connect": ("str",), "vehicle_sysid": ("int", 0, 255), "vehicle_compid": ("int", 0, 255),
            "imu_rate_hz": POS, "gps_rate_hz": POS, "motor_rate_hz": POS, "attitude_rate_hz": POS,
            "stream_timeout_s": POS, "signing_key_file": ("str",), "motor_port": ("int", 0, 255),
            "motor_outputs": ("custom",), "motor_encoding": ("str", ("pwm", "dshot", "dronecan", "range")),
            "motor_range": ("custom",), "autopilot": ("str", ("auto", "px4", "ardupilot", "generic")),
            "imu_filter_hz": NONNEG, "gyro_filter_hz": ("num", -1.0, False), "gps_delay_s": NONNEG,
            "dshot_min": ("num", 0.0, False),
            "thrust_source": ("str", ("outputs", "esc_rpm")), "read_parameters": ("custom",)})
        if link.dshot_min >= 1.0:
            raise ct.ConfigError(f"link.dshot_min: a share of the DShot range, under 1, got {link.dshot_min}")
        link_table = ct.subtable(data, "link", "")
        motor_range = ct.vector(link_table, "motor_range", "link", LinkConfig().motor_range, length=2)
        if not motor_range[1] > motor_range[0]:
            raise ct.ConfigError(f"link.motor_range: [zero throttle, full throttle], increasing, got {motor_range}")
        airframe = airframe_from_table(ct.subtable(data, "airframe", ""), "airframe")
        read = ct.string(link_table, "read_parameters", "link", "auto", choices=("auto", "off"))
        link = replace(link, motor_outputs=_motor_outputs(link_table, airframe.motors.rotor_count),
                       motor_range=tuple(float(v) for v in motor_range),
                       from_parameters=frozenset(k for k in PARAMETER_SETTINGS if k not in link_table)
                       if read == "auto" else frozenset())
        if link.signing_key_file:
            from companion.link.signing import load_key

            load_key(link.signing_key_file)  # refused now, with its reason, rather than at start
        est = _section(data, "estimator", EstimatorConfig, {
            "name": ("str", ("ukf",)), "kernel": ("str", ("compiled", "numpy")),
            "fusion_horizon_s": NONNEG, "reorder_window_s": NONNEG, "q_wind": NONNEG,
            "q_wind_rate": POS, "vertical_wind_prior_std_mps": NONNEG, "vertical_wind_prior_tau_s": POS,
            "accel_noise_mps2": POS, "accel_noise_max_mps2": POS, "accel_noise_tau_s": POS,
            "accel_noise_source": ("custom",), "vibration_window_s": POS,
            "gyro_noise_rps": POS, "gps_pos_noise_m": POS,
            "gps_alt_noise_m": POS, "estimate_force_disturbance": ("bool",),
            "estimate_accel_bias": ("custom",), "estimate_thrust_scale": ("bool",), "thrust_hold_q_n2ps": NONNEG,
            "thrust_hold_rate_nps": NONNEG, "thrust_hold_max_std_n": NONNEG, "autopilot_velocity_noise_mps": NONNEG,
            "autopilot_velocity_correlation_s": NONNEG,
            "autopilot_attitude_noise_rad": NONNEG, "gps_vel_noise_mps": NONNEG})
        noise_source = ct.subtable(data, "estimator", "").get("accel_noise_source", "vibration")
        if noise_source != "vibration":
            raise ct.ConfigError(
                f"estimator.accel_noise_source: only \"vibration\" (got {noise_source!r}): with the noise adapted from "
                "the innovations (covariance matching) the accelerometer's NIS is driven to its dof whatever the "
                "model's error, and the judge's test of the wind would prove nothing (estimation.validity)")
        bias = ct.subtable(data, "estimator", "").get("estimate_accel_bias", False)
        if not (isinstance(bias, bool) or bias == "auto"):
            raise ct.ConfigError(f"estimator.estimate_accel_bias: true, false or \"auto\", got {bias!r}")
        est = replace(est, estimate_accel_bias=bias)
        out = _section(data, "output", OutputConfig, {"wind_cov_rate_hz": POS, "gustiness_window_s": POS,
                                                       "wind_message": ("str", ("auto", "on", "off"))})
        if out.wind_cov_rate_hz > 200.0:
            raise ct.ConfigError(f"output.wind_cov_rate_hz: at most 200 Hz, got {out.wind_cov_rate_hz}")
        log = _section(data, "logging", LoggingConfig, {"dir": ("str",), "rotate_mb": POS, "rotate_s": POS,
                                                         "queue_size": ("int", 100, 10_000_000),
                                                         "writer": ("str", ("mcap", "foxglove-sdk"))})
        if log.writer == "foxglove-sdk" and importlib.util.find_spec("foxglove") is None:
            raise ct.ConfigError("logging.writer = \"foxglove-sdk\" needs Foxglove's SDK: "
                                 "pip install 'companion-wind[foxglove-sdk]'")
        fox = _section(data, "foxglove", FoxgloveConfig, {"listen": ("str",),
                                                           "backlog_messages": ("int", 1, 1_000_000)})
        if fox.listen:
            from companion.logs.live import parse_listen

            try:
                parse_listen(fox.listen)
            except ValueError as exc:
                raise ct.ConfigError(f"foxglove.listen: {exc}") from None
    except ct.ConfigError as exc:
        raise ct.ConfigError(f"{source}: {exc}") from exc
    return ServiceConfig(link, est, out, log, airframe, source=source, foxglove=fox)


def load_config(path: str | Path | None) -> ServiceConfig:
    """The config of the file at ``path``; without one, a file's defaults (the link's settings read from the
    autopilot's parameters at start)."""
    if path is None:
        return config_from_table({}, "<defaults>")
    return config_from_table(ct.read_toml(path), str(path))


def load_service_config(path: str | None, connect: str | None = None, airframe: str | None = None,
                        estimator: str | None = None, foxglove: str | None = None) -> tuple[ServiceConfig, str]:
    """The config of ``path`` (defaults without one) with the command line's overrides, and the file's
    text (logged with every flight): ``connect`` a link URL, ``airframe`` an airframe TOML file (from
    ``companion calibrate``), ``estimator`` the estimator's name (the service runs "ukf")."""
    from dataclasses import replace

    cfg = load_config(path)
    text = Path(path).read_text() if path else ""
    if connect:
        from companion.link.transport import parse_url

        parse_url(connect)
        cfg = replace(cfg, link=replace(cfg.link, connect=connect))
    if airframe:
        from companion.model.airframe import load_airframe

        cfg = replace(cfg, airframe=load_airframe(airframe))
    if estimator and estimator != "ukf":
        raise ct.ConfigError(f"--estimator: the service runs 'ukf', got {estimator!r}")
    if foxglove:
        from companion.logs.live import parse_listen

        try:
            parse_listen(foxglove)
        except ValueError as exc:
            raise ct.ConfigError(f"--foxglove: {exc}") from None
        cfg = replace(cfg, foxglove=replace(cfg.foxglove, listen=foxglove))
    return cfg, text


def vertical_observability(cfg: ServiceConfig, accel_bias_estimated: bool | None = None) -> tuple[bool, str]:
    """Whether the vertical wind can be told from the thrust with this configuration, and why not (the
    judge's ``vertical_observable``, companion.estimation.validity). In a hover the thrust's error, the z
    accelerometer offset, a vertical force disturbance and the vertical wind have one signature (the z row of
    the specific force, paper eq. 2 with paper-notes' drag form): the vertical is observable only where the
    thrust is known independently of the vertical wind (from the ESC speeds, T = k w^2: a thrust from the
    outputs drifts with the battery, issue 37: 3.2 m/s of vertical error over a 2-minute flight), the
    specific force depends on the vertical wind through
    a drag this vehicle was calibrated for, and no free state absorbs it. So a calibration must have identified
    both ([airframe.calibration] identified, written by companion calibrate): a default or another airframe's
    value is a prior, not evidence. ``accel_bias_estimated``: the filter estimates the accelerometer's offset
    (None: from the config alone, as if the IMU were bias-corrected)."""
    est, af = cfg.estimator, cfg.airframe
    if est.vertical_wind_prior_std_mps > 0.0:
        return False, ("the vertical wind is held to its prior (estimator.vertical_wind_prior_std_mps): "
                       "the thrust does not separate it")
    if est.estimate_thrust_scale:
        return False, ("the thrust scale is estimated in flight (estimator.estimate_thrust_scale), and it "
                       "absorbs a vertical wind: calibrate the thrust (companion calibrate) and fly without it")
    bias = est.estimate_accel_bias is True if accel_bias_estimated is None else accel_bias_estimated
    if bias:
        return False, ("the accelerometer's offset is estimated in flight (estimator.estimate_accel_bias): its z "
                       "part absorbs a vertical wind")
    if est.estimate_force_disturbance:
        return False, ("a force disturbance is estimated in flight (estimator.estimate_force_disturbance): its "
                       "vertical part absorbs a vertical wind")
    if cfg.link.thrust_source != "esc_rpm":
        return False, ("the thrust comes from the motor outputs through a model that the battery's sag and the "
                       "propellers' wear move in flight; the ESC speeds give it apart from them ([link] "
                       "thrust_source = \"esc_rpm\" with a calibrated thrust_coeff_n_s2)")
    if not af.motors.thrust_coeff_n_s2 > 0.0:
        return False, "no calibrated thrust coefficient for the ESC speeds ([airframe.motors] thrust_coeff_n_s2)"
    if "thrust" not in af.identified:
        return False, ("the motor model's thrust is not calibrated on this vehicle (companion calibrate, then its "
                       "[airframe] with [airframe.calibration] identified = [\"thrust\", ...])")
    if not (af.drag_linear_kgps[2] > 0.0 or af.drag_quadratic_m2[2] > 0.0):
        return False, "the airframe has no vertical drag ([airframe.drag] z): the specific force does not see it"
    if "drag_z" not in af.identified:
        return False, ("the vertical drag is a prior, not identified on this vehicle (companion calibrate on a "
                       "flight that climbs and descends)")
    return True, ""
