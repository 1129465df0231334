"""Airframe parameters: mass, inertia, drag, motors and known fixed disturbances.

Defaults are the paper's Table I (mass, inertia, drag coefficients, gravity), the ISA sea-level air
density (paper-notes, Conventions) and the motor model of spec/vehicle-interface.md. Loaded from a
TOML table; unknown keys and impossible values are rejected with the key named.

TOML shape (every key optional)::

    mass_kg = 2.0
    inertia_kgm2 = [0.02, 0.02, 0.04]      # diagonal, or three rows of a full matrix
    gravity_mps2 = 9.81
    air_density_kgm3 = 1.225
    [drag]
    quadratic_m2 = [0.03265, 0.03265, 0.01633]  # C_d per body axis (Table I; includes ref. area)
    linear_kgps = [0.0, 0.0, 0.0]               # k_lin per body axis, N per m/s
    [motors]
    arm_length_m = 0.169
    thrust_max_n = 12.0
    yaw_moment_coeff_m = 0.0135
    pwm_min_us = 1000
    pwm_max_us = 2000
    [disturbance]                               # Delta1, Delta2 as calibrated (default none)
    force_ned_n = [0.0, 0.0, 0.0]
    torque_body_nm = [0.0, 0.0, 0.0]
    [imu]                                       # as calibrated (companion calibrate; default none)
    accel_offset_body_mps2 = [0.0, 0.0, 0.0]    # what the accelerometer reads beyond the model, body FRD
    [calibration]                               # what a calibration identified (companion calibrate writes it)
    identified = ["thrust", "drag_z", "drag_xy", "accel_offset"]  # of CALIBRATED_PARTS; the rest are priors
    drag_rel_std = 0.2                          # the drag law's relative 1-sigma (default: estimation.model_error)
    accel_offset_std_mps2 = 0.05                # the offset's 1-sigma (default: estimation.model_error)
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from companion import config_tables as ct
from companion.model.motors import MotorModel

PAPER_INERTIA_KGM2 = np.diag([0.02, 0.02, 0.04])
PAPER_DRAG_QUADRATIC_M2 = np.array([3.265, 3.265, 1.633]) * 1e-2
# what a calibration can vouch for (``[airframe.calibration] identified``): "thrust", the motor model's thrust
# (its scale, or the ESC speeds' coefficient) fitted on this vehicle; "drag_z" and "drag_xy", its vertical and
# horizontal drag; "accel_offset", the accelerometer's offset (x, y). A value a calibration did not identify is a
# prior (a default, or another airframe's): the judge does not lean on it, and the wind's sigma carries its
# uncertainty (estimation.model_error)
CALIBRATED_PARTS = ("thrust", "drag_z", "drag_xy", "accel_offset")


@dataclass(frozen=True)
class Airframe:
    """Rigid-body and aerodynamic parameters of a multirotor, SI units, body FRD."""

    mass_kg: float = 2.0
    inertia_kgm2: np.ndarray = field(default_factory=lambda: PAPER_INERTIA_KGM2.copy())
    gravity_mps2: float = 9.81
    air_density_kgm3: float = 1.225
    drag_quadratic_m2: np.ndarray = field(default_factory=lambda: PAPER_DRAG_QUADRATIC_M2.copy())
    drag_linear_kgps: np.ndarray = field(default_factory=lambda: np.zeros(3))
    motors: MotorModel = field(default_factory=MotorModel)
    disturbance_force_ned_n: np.ndarray = field(default_factory=lambda: np.zeros(3))
    disturbance_torque_body_nm: np.ndarray = field(default_factory=lambda: np.zeros(3))
    # the accelerometer's offset beyond the model (its bias after the autopilot's correction, and the
    # thrust axis's tilt at hover), body FRD: the wind filter subtracts it (nav_models)
    accel_offset_body_mps2: np.ndarray = field(default_factory=lambda: np.zeros(3))
    # the parts of this airframe a calibration identified on the vehicle (CALIBRATED_PARTS); the rest are priors
    identified: frozenset[str] = frozenset()
    # the drag law's relative 1-sigma and the accelerometer offset's 1-sigma (m/s^2) on this vehicle, where a
    # calibration measured them; None: estimation.model_error's defaults for a prior or a calibrated part
    drag_rel_std: float | None = None
    accel_offset_std_mps2: float | None = None

    @property
    def inertia_inv(self) -> np.ndarray:
        return np.linalg.inv(self.inertia_kgm2)

    @property
    def hover_thrust_n(self) -> float:
        return self.mass_kg * self.gravity_mps2

    def exactly_known(self, accel_offset_known: bool = True) -> Airframe:
        """This airframe as a perfect calibration would give it: every part identified, with no uncertainty left
        in the drag law (nor in the accelerometer's offset, where ``accel_offset_known``). For a simulation that
        hands the service its own plant's airframe (the demo, the tests); never for a real vehicle."""
        return replace(self, identified=frozenset(CALIBRATED_PARTS) - (set() if accel_offset_known
                                                                      else {"accel_offset"}),
                       drag_rel_std=0.0, accel_offset_std_mps2=0.0 if accel_offset_known else None)

    def with_changes(self, **changes: Any) -> Airframe:
        """A copy with some fields replaced (for perturbation studies and calibration output)."""
        return replace(self, **changes)


_TOP_KEYS = ("mass_kg", "inertia_kgm2", "gravity_mps2", "air_density_kgm3", "drag", "motors",
             "disturbance", "imu", "calibration")


def airframe_from_table(table: Mapping[str, Any], section: str = "airframe") -> Airframe:
    """Build an Airframe from a parsed TOML table, validating every key."""
    if not isinstance(table, Mapping):
        raise ct.ConfigError(f"{section}: must be a table")
    ct.reject_unknown(table, _TOP_KEYS, section)
    defaults = Airframe()
    mass = ct.number(table, "mass_kg", section, defaults.mass_kg, minimum=0.0, exclusive_minimum=True)
    inertia = ct.matrix3(table, "inertia_kgm2", section, defaults.inertia_kgm2)
    if not np.allclose(inertia, inertia.T, rtol=0.0, atol=1e-12):
        raise ct.ConfigError(f"{section}.inertia_kgm2: must be symmetric")
    if np.min(np.linalg.eigvalsh(inertia)) <= 0.0:
        raise ct.ConfigError(f"{section}.inertia_kgm2: must be positive definite")
    gravity = ct.number(table, "gravity_mps2", section, defaults.gravity_mps2, minimum=0.0)
    rho = ct.number(table, "air_density_kgm3", section, defaults.air_density_kgm3, minimum=0.0,
                    exclusive_minimum=True)

    drag_section = f"{section}.drag"
    drag = ct.subtable(table, "drag", section)
    ct.reject_unknown(drag, ("quadratic_m2", "linear_kgps"), drag_section)
    cd = ct.vector(drag, "quadratic_m2", drag_section, defaults.drag_quadratic_m2, minimum=0.0)
    k_lin = ct.vector(drag, "linear_kgps", drag_section, defaults.drag_linear_kgps, minimum=0.0)

    motors = motor_model_from_table(ct.subtable(table, "motors", section), f"{section}.motors")

    dist_section = f"{section}.disturbance"
    dist = ct.subtable(table, "disturbance", section)
    ct.reject_unknown(dist, ("force_ned_n", "torque_body_nm"), dist_section)
    delta1 = ct.vector(dist, "force_ned_n", dist_section, np.zeros(3))
    delta2 = ct.vector(dist, "torque_body_nm", dist_section, np.zeros(3))
    imu_section = f"{section}.imu"
    imu = ct.subtable(table, "imu", section)
    ct.reject_unknown(imu, ("accel_offset_body_mps2",), imu_section)
    offset = ct.vector(imu, "accel_offset_body_mps2", imu_section, np.zeros(3))
    if np.any(np.abs(offset) > 3.0):
        raise ct.ConfigError(f"{imu_section}.accel_offset_body_mps2: at most 3 m/s^2 per axis, got {offset.tolist()}")

    cal_section = f"{section}.calibration"
    cal = ct.subtable(table, "calibration", section)
    ct.reject_unknown(cal, ("identified", "drag_rel_std", "accel_offset_std_mps2"), cal_section)
    identified = cal.get("identified", [])
    if not isinstance(identified, list) or any(x not in CALIBRATED_PARTS for x in identified):
        raise ct.ConfigError(f"{cal_section}.identified: a list of {', '.join(map(repr, CALIBRATED_PARTS))} "
                             f"(what companion calibrate identified), got {identified!r}")
    stds = {key: ct.number(cal, key, cal_section, None, minimum=0.0) if key in cal else None
            for key in ("drag_rel_std", "accel_offset_std_mps2")}

    if motors.thrust_max_n * motors.rotor_count <= mass * gravity:
        raise ct.ConfigError(
            f"{section}.motors.thrust_max_n: {motors.rotor_count} rotors at {motors.thrust_max_n} N cannot lift "
            f"{mass} kg"
        )
    return Airframe(mass, inertia, gravity, rho, cd, k_lin, motors, delta1, delta2, offset, frozenset(identified),
                    stds["drag_rel_std"], stds["accel_offset_std_mps2"])


def motor_model_from_table(table: Mapping[str, Any], section: str = "motors") -> MotorModel:
    """Build a MotorModel from a parsed TOML table, validating every key."""
    d = MotorModel()
    ct.reject_unknown(
        table, ("arm_length_m", "thrust_max_n", "yaw_moment_coeff_m", "pwm_min_us", "pwm_max_us",
                "thrust_curve_fac", "rotor_px_m", "rotor_py_m", "rotor_km_m", "thrust_coeff_n_s2"),
        section,
    )
    pos = {"minimum": 0.0, "exclusive_minimum": True}
    arm = ct.number(table, "arm_length_m", section, d.arm_length_m, **pos)
    t_max = ct.number(table, "thrust_max_n", section, d.thrust_max_n, **pos)
    c_tau = ct.number(table, "yaw_moment_coeff_m", section, d.yaw_moment_coeff_m, **pos)
    pwm_min = ct.number(table, "pwm_min_us", section, d.pwm_min_us, minimum=0.0)
    pwm_max = ct.number(table, "pwm_max_us", section, d.pwm_max_us, minimum=0.0)
    if pwm_max <= pwm_min:
        raise ct.ConfigError(f"{section}.pwm_max_us: must exceed pwm_min_us ({pwm_min}), got {pwm_max}")
    fac = ct.number(table, "thrust_curve_fac", section, d.thrust_curve_fac, minimum=0.0)
    if fac > 1.0:
        raise ct.ConfigError(f"{section}.thrust_curve_fac: in [0, 1] (PX4's THR_MDL_FAC), got {fac}")
    k_rpm = ct.number(table, "thrust_coeff_n_s2", section, d.thrust_coeff_n_s2, minimum=0.0)
    layout = [k for k in ("rotor_px_m", "rotor_py_m", "rotor_km_m") if k in table]
    if not layout:
        return MotorModel(arm, t_max, c_tau, pwm_min, pwm_max, fac, thrust_coeff_n_s2=k_rpm)
    if len(layout) != 3:
        raise ct.ConfigError(f"{section}: rotor_px_m, rotor_py_m and rotor_km_m go together (one rotor each), "
                             f"got only {', '.join(layout)}")
    n = len(table["rotor_px_m"]) if isinstance(table["rotor_px_m"], list) else 0
    if not 4 <= n <= 12:
        raise ct.ConfigError(f"{section}.rotor_px_m: 4 to 12 rotors, got {table['rotor_px_m']!r}")
    px, py, km = (tuple(ct.vector(table, k, section, length=n).tolist()) for k in layout)
    model = MotorModel(arm, t_max, c_tau, pwm_min, pwm_max, fac, px, py, km, k_rpm)
    if np.linalg.matrix_rank(model.allocation) < 4:
        raise ct.ConfigError(f"{section}: this rotor layout cannot make every thrust and torque (its "
                             "allocation matrix has rank under 4)")
    return model


def load_airframe(path: str | Path) -> Airframe:
    """Load an airframe TOML file (the keys at top level, or under an [airframe] table)."""
    data = ct.read_toml(path)
    if "airframe" in data and len(data) == 1:
        data = data["airframe"]
    try:
        return airframe_from_table(data)
    except ct.ConfigError as exc:
        raise ct.ConfigError(f"{path}: {exc}") from exc
