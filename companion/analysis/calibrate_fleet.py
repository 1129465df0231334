"""``companion calibrate --fleet``: one airframe from many flights of one vehicle, with each flight's own
figures, so that a bad flight (a payload, a damaged prop, a log with the wrong vehicle in it) is seen and
left out.

Each flight is first calibrated on its own (calibrate.calibrate, in wind). Its figures: the residual
specific force about the model (the 1-sigma of the fit's block means, the norm over the three axes), the
thrust scale it finds, and its horizontal drag force at 5 m/s. A flight is left out where its own fit
fails (no airborne part, nothing excited), or where its thrust scale, drag or residual sits more than
OUTLIER_Z robust standard deviations from the fleet's median (the median absolute deviation times
1.4826; with fewer than four flights nothing is left out on these grounds, there being no fleet to
stand out from). The airframe is then the joint fit of the flights kept (identification_wind on their joined
blocks: one drag, thrust curve and scale, offset and tilt; each flight its own wind and the origin of its
thrust drift, on its own clock), from the data each flight's own fit prepared: no log is read twice.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

OUTLIER_Z = 3.5  # robust z-score beyond which a flight's figure is an outlier (Iglewicz and Hoaglin)
MIN_FLIGHTS_FOR_OUTLIERS = 4
MAD_TO_SIGMA = 1.4826
DRAG_SPEED_MPS = 5.0


@dataclass
class FlightFit:
    path: str
    error: str = ""  # why its own fit failed ("" where it did not)
    residual_mps2: float = math.nan
    thrust_scale: float = math.nan
    drag_n: float = math.nan  # the horizontal drag force at DRAG_SPEED_MPS (x axis), N
    samples: int = 0
    left_out: str = ""  # why the fleet's fit leaves it out ("" where it is kept)
    blocks: object = None  # what the joint fit takes of it (identification_wind.WindFitBlocks)
    k0_n_s2: float = 0.0  # the ESC thrust coefficient its thrust was computed with (0: the motor outputs')
    imu_samples: int = 0
    span_s: float = 0.0
    gps_fixes: int = 0
    gps_lag: object = None
    attitude_source: str = ""
    warnings: list[str] = field(default_factory=list)


@dataclass
class FleetFitData:
    """What the report of the joint fit says of the flights behind it (calibrate.wind_report_lines)."""

    flights: int
    fit_samples: int
    imu_samples: int
    span_s: float
    gps_fixes: int
    attitude_source: str
    rpm_k0_n_s2: float
    warnings: list[str]
    gps_lag: object = None  # the best-determined of the flights' GPS lag fits (the receiver's, whichever flight)

    def extent_line(self) -> str:
        return (f"{self.flights} flights, {self.fit_samples} airborne IMU samples of {self.imu_samples} over "
                f"{self.span_s:.1f} s in all, {self.gps_fixes} GPS fixes")


@dataclass
class FleetCalibration:
    flights: list[FlightFit] = field(default_factory=list)
    result: object = None  # the joint fit (identification_wind.WindFitResult)
    airframe: object = None
    data: object = None

    @property
    def kept(self) -> list[FlightFit]:
        return [f for f in self.flights if not f.left_out]


def _drag_force(af, speed: float) -> float:
    """The drag's magnitude (N) along body x at ``speed`` through the air (paper eq. 6 with the linear term,
    RigidBodyModel.drag_body)."""
    from companion.model.dynamics import RigidBodyModel

    return float(-RigidBodyModel(af).drag_body(np.array([speed, 0.0, 0.0]))[0])


def robust_z(values: np.ndarray) -> np.ndarray:
    """(x - median) / (1.4826 MAD); zero where the spread is zero."""
    med = np.median(values)
    mad = MAD_TO_SIGMA * np.median(np.abs(values - med))
    return np.zeros_like(values) if mad <= 0 else (values - med) / mad


def fit_flight(path: str, prior, noise=None, attitude: str = "autopilot", knot_s: float = 30.0,
               link=None) -> FlightFit:
    """One flight calibrated on its own (calibrate.calibrate, in wind), reduced to its figures; a fit that
    fails gives its reason in ``error``."""
    from numpy.linalg import LinAlgError

    from companion.analysis.calibrate import calibrate
    from companion.logs.reader import LogError

    fit = FlightFit(path)
    try:
        result, airframe, data = calibrate([path], prior, noise, attitude, "wind", knot_s, link)
    except (ValueError, OSError, LogError, LinAlgError) as exc:
        fit.error = f"its own fit failed: {exc}"
        return fit
    fit.residual_mps2 = float(np.linalg.norm(result.residual_std_mps2))
    fit.thrust_scale = float(np.ravel(result.values["thrust_scale"])[0]) \
        if np.all(result.identified["thrust_scale"]) else 1.0
    fit.drag_n = _drag_force(airframe, DRAG_SPEED_MPS)
    fit.samples = int(data.fit_samples)
    fit.blocks, fit.k0_n_s2, fit.gps_lag = data.wind_blocks, data.rpm_k0_n_s2, data.gps_lag
    fit.imu_samples, fit.span_s, fit.gps_fixes = len(data.t_s), float(data.t_s[-1] - data.t_s[0]), len(data.gps_t_s)
    fit.attitude_source, fit.warnings = data.attitude_source, list(data.warnings)
    return fit


def joint_fit(flights: list[FlightFit], prior, knot_s: float = 30.0):
    """(result, airframe, FleetFitData) of the flights' joint fit in wind. Where their thrust came from ESC
    telemetry, each flight's thrust is put on one coefficient (their median) before the fit; flights of both
    kinds cannot be fitted together."""
    from companion.analysis.calibrate import airframe_of_fit, hover_cannot_separate
    from companion.estimation.identification_wind import fit_airframe_with_wind, joined_blocks

    esc = [f.k0_n_s2 > 0 for f in flights]
    if any(esc) and not all(esc):
        raise ValueError("the flights' thrust is from ESC telemetry in some and from the motor outputs in others: "
                         "calibrate each kind on its own")
    k0 = float(np.median([f.k0_n_s2 for f in flights])) if all(esc) else 0.0
    blocks = joined_blocks([f.blocks.scale_rotor_thrust(k0 / f.k0_n_s2) if k0 > 0 else f.blocks for f in flights])
    result = fit_airframe_with_wind(blocks, prior, knot_s=knot_s)
    hover_cannot_separate(result, np.linalg.norm(blocks.vel_ned_mps[:, :2], axis=1), prior)
    lags = [f.gps_lag for f in flights if f.gps_lag is not None and f.gps_lag.identifiable]
    sources = sorted({f.attitude_source for f in flights})
    data = FleetFitData(len(flights), sum(f.samples for f in flights), sum(f.imu_samples for f in flights),
                        sum(f.span_s for f in flights), sum(f.gps_fixes for f in flights),
                        " and ".join(sources), k0, fleet_warnings(flights),
                        min(lags, key=lambda fit: fit.std_s) if lags else None)
    return result, airframe_of_fit(result, prior, k0), data


def fleet_warnings(flights: list[FlightFit]) -> list[str]:
    """Each flight's calibration warnings, a text once with the flights it came from ("the 3 flights" where it
    is all of those fitted), in the order they first came."""
    by_text: dict[str, list[FlightFit]] = {}
    for f in flights:
        for w in dict.fromkeys(f.warnings):
            by_text.setdefault(w, []).append(f)
    everyone = f"the {len(flights)} flights"
    return [f"{everyone if len(them) == len(flights) > 1 else ', '.join(Path(f.path).name for f in them)}: {w}"
            for w, them in by_text.items()]


def calibrate_fleet(paths: list[str], prior, noise=None, attitude: str = "autopilot", knot_s: float = 30.0,
                    link=None) -> FleetCalibration:
    fleet = FleetCalibration()
    for path in paths:
        fit = fit_flight(path, prior, noise, attitude, knot_s, link)
        fit.left_out = fit.error
        fleet.flights.append(fit)
    ok = [f for f in fleet.flights if not f.error]
    if len(ok) >= MIN_FLIGHTS_FOR_OUTLIERS:
        for name, label in (("thrust_scale", "thrust scale"), ("drag_n", "drag at 5 m/s"),
                            ("residual_mps2", "residual")):
            z = robust_z(np.array([getattr(f, name) for f in ok]))
            for f, zi in zip(ok, z, strict=True):
                if abs(zi) > OUTLIER_Z and not f.left_out:
                    f.left_out = f"its {label} {getattr(f, name):.3g} is {zi:+.1f} robust sigma from the fleet's"
    kept = [f.path for f in fleet.kept]
    if not kept:
        raise ValueError("no flight of the fleet could be calibrated: " +
                         "; ".join(f"{f.path}: {f.error}" for f in fleet.flights))
    fleet.result, fleet.airframe, fleet.data = joint_fit(fleet.kept, prior, knot_s)
    return fleet


def fleet_report_lines(fleet: FleetCalibration) -> list[str]:
    lines = [f"{len(fleet.flights)} flights, {len(fleet.kept)} kept for the fleet's airframe:",
             f"  {'flight':40s} {'samples':>8s} {'residual m/s^2':>15s} {'thrust scale':>13s} {'drag@5 N':>9s}  kept"]
    for f in fleet.flights:
        lines.append(f"  {Path(f.path).name[:40]:40s} {f.samples:8d} {f.residual_mps2:15.3f} {f.thrust_scale:13.3f} "
                     f"{f.drag_n:9.3f}  {'yes' if not f.left_out else 'NO: ' + f.left_out}")
    return lines
