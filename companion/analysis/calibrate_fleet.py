"""``companion calibrate --fleet``: one airframe from many flights of one vehicle, with each flight's own
figures, so that a bad flight (a payload, a damaged prop, a log with the wrong vehicle in it) is seen and
left out.

Each flight is first calibrated on its own (calibrate.calibrate, in wind). Its figures: the residual
specific force about the model (the 1-sigma of the fit's block means, the norm over the three axes), the
thrust scale it finds, and its horizontal drag force at 5 m/s. A flight is left out where its own fit
fails (no airborne part, nothing excited), or where its thrust scale, drag or residual sits more than
OUTLIER_Z robust standard deviations from the fleet's median (the median absolute deviation times
1.4826; with fewer than four flights nothing is left out on these grounds, there being no fleet to
stand out from). The airframe is then the joint fit of the flights kept.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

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
    return fit


def calibrate_fleet(paths: list[str], prior, noise=None, attitude: str = "autopilot", knot_s: float = 30.0,
                    link=None) -> FleetCalibration:
    from companion.analysis.calibrate import calibrate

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
    fleet.result, fleet.airframe, fleet.data = calibrate(kept, prior, noise, attitude, "wind", knot_s, link)
    return fleet


def fleet_report_lines(fleet: FleetCalibration) -> list[str]:
    from pathlib import Path

    lines = [f"{len(fleet.flights)} flights, {len(fleet.kept)} kept for the fleet's airframe:",
             f"  {'flight':40s} {'samples':>8s} {'residual m/s^2':>15s} {'thrust scale':>13s} {'drag@5 N':>9s}  kept"]
    for f in fleet.flights:
        lines.append(f"  {Path(f.path).name[:40]:40s} {f.samples:8d} {f.residual_mps2:15.3f} {f.thrust_scale:13.3f} "
                     f"{f.drag_n:9.3f}  {'yes' if not f.left_out else 'NO: ' + f.left_out}")
    return lines
