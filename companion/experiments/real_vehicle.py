"""The SITL's real-vehicle flight (``sitl_stub/scenarios/real-vehicle.toml``) through the live service's
own code, scored against the SITL's truth: issue 14's acceptance 2 and ``companion paper``'s
real-vehicle row.

The vehicle is the SITL's MAVLink vehicle (``SitlVehicle``: its controller flies on its own estimate,
the plant flies the thrust of the PWM it reports), stepped in this process; every frame it sends goes,
as it is sent, to a ``WindService`` clocked by vehicle time, exactly as ``companion replay`` feeds one.
So what is scored is what the service would have streamed: its ingestion, reorder window, flight phase,
estimator start at take-off, and the filter. The service is configured as a PX4 user would configure it
(``companion/data/px4-quad.toml``): it is told neither the true thrust curve, nor the battery sag, nor
the true drag, nor the accelerometer's offset or vibration.

The wind is scored where the service vouches for it (``/wind`` valid; the vertical where
``valid_vertical``), against the truth at the estimate's own time, from take-off to touchdown.
"""

from __future__ import annotations

import contextlib
import io
import math
import os
import tempfile
from collections import deque
from dataclasses import dataclass, field, replace
from importlib import resources

import numpy as np

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import common as mavlink  # noqa: E402

from companion import config_tables as ct  # noqa: E402
from companion.service.app import WindService  # noqa: E402
from companion.service.config import ServiceConfig, config_from_table  # noqa: E402
from sitl_stub.mavlink_vehicle import AutopilotProfile, SitlVehicle  # noqa: E402
from sitl_stub.scenario import Scenario, load_scenario  # noqa: E402

SCENARIO = "real-vehicle"
SETTLE_IN_AIR_S = 15.0  # the valid share is counted from this long after take-off (issue 14)


class Loopback:
    """What SitlVehicle needs of a pymavlink connection: an encoder, ``write`` (the frames are collected
    here) and ``recv_match`` (what the service sent, where a ServiceEnd carries it here; else nothing comes
    back and the streams stay at the vehicle's defaults)."""

    def __init__(self, sysid: int):
        self.mav = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=1)
        self.out: list[bytes] = []
        self.inbox: deque = deque()

    def write(self, data: bytes) -> None:
        self.out.append(data)

    def recv_match(self, blocking: bool = False):
        return self.inbox.popleft() if self.inbox else None


class ServiceEnd:
    """The service's side of a two-way loopback: what it sends is parsed into the vehicle's inbox (its
    stream requests, parameter reads and COMMAND_LONGs are answered, as an autopilot answers them)."""

    url = "loopback"

    def __init__(self, vehicle_end: Loopback):
        self.parser = mavlink.MAVLink(None)
        self.vehicle_end = vehicle_end

    def send(self, data) -> None:
        self.vehicle_end.inbox.extend(self.parser.parse_buffer(bytes(data)) or [])


def px4_config() -> ServiceConfig:
    """The shipped PX4 example config (``companion/data/px4-quad.toml``), logging to the caller's file."""
    text = (resources.files("companion") / "data" / "px4-quad.toml").read_text()
    return config_from_table(ct.parse_toml(text, "px4-quad.toml"), "px4-quad.toml")


@dataclass
class RealVehicleRun:
    """One flight: per vehicle step, the truth; per estimator step the service logged, the estimate."""

    seed: int
    t_s: np.ndarray  # estimate times (vehicle s)
    wind_est: np.ndarray  # (N, 3) NED
    wind_var: np.ndarray  # (N, 3) diagonal of the wind covariance
    wind_true: np.ndarray  # (N, 3) at the estimate's time
    valid: np.ndarray  # (N,) the service vouched for the horizontal wind
    valid_vertical: np.ndarray  # (N,)
    on_ground: np.ndarray  # (N,) the truth: the ground held the vehicle at the estimate's time
    takeoff_s: float
    touchdown_s: float
    resets: int
    estimators: int
    accel_nis_mean: float  # over the estimator steps, per degree of freedom (3)
    events: list[str] = field(default_factory=list)
    truth_wind_ned: np.ndarray | None = None  # (K+1, 3) at every vehicle step, t = k dt
    truth_on_ground: np.ndarray | None = None  # (K+1,)
    dt_s: float = 0.005

    @property
    def valid_on_ground_steps(self) -> int:
        """Estimates vouched for while the truth was on the ground."""
        return int(np.sum(self.valid & self.on_ground))


def fly_real_vehicle(seed: int = 0, scenario: Scenario | None = None, config: ServiceConfig | None = None,
                     duration_s: float | None = None, quiet_events: bool = True,
                     log_path: str | None = None, profile: AutopilotProfile | None = None,
                     two_way: bool = False) -> RealVehicleRun:
    """One flight of ``scenario`` (default real-vehicle) with ``seed``, the service configured by
    ``config`` (default px4_config()); its log is kept at ``log_path`` when given. ``profile``: the SITL's
    autopilot profile (default PX4 1.14); without ``two_way`` its streams stay at their defaults (nothing the
    service sends reaches it), with it the vehicle answers the service (stream requests, parameters, the
    RAW_IMU fallback) and the stream supervisor runs on the vehicle's clock."""
    sc = scenario or load_scenario(SCENARIO)
    cfg = config or px4_config()
    sysid = cfg.link.vehicle_sysid or 1  # 0: the service learns it, and the vehicle is system 1
    link = Loopback(sysid)
    vehicle = SitlVehicle(sc, seed, link, sysid=sysid, profile=profile or AutopilotProfile())
    sim = vehicle.sim
    dt = sim.dt
    n_steps = int(round((duration_s or sc.duration_s) / dt))
    truth_wind = np.empty((n_steps + 1, 3))
    truth_ground = np.zeros(n_steps + 1, bool)
    truth_wind[0], truth_ground[0] = sim.wind_ned, sim.on_ground
    clock = [0]
    rows: list[tuple] = []
    nis: list[float] = []
    with tempfile.TemporaryDirectory() as tmp:
        service = WindService(cfg, log_file=log_path or os.path.join(tmp, "real-vehicle.mcap"),
                              clock_ns=lambda: clock[0])
        if two_way:
            service.outputs.links = [ServiceEnd(link)]
            service.supervisor._clock = lambda: sim.t_s  # its wall clock is the vehicle's here
        quiet = contextlib.redirect_stderr(io.StringIO()) if quiet_events else contextlib.nullcontext()
        with quiet:  # the service prints every event; a Monte Carlo run would print hundreds
            _fly(vehicle, service, link, clock, n_steps, truth_wind, truth_ground, rows, nis, two_way)
        service.log.close()
    estimators = list(service.finished_estimators) + ([service.estimator] if service.estimator else [])
    a = np.array(rows, float).reshape(-1, 9)
    idx = np.clip(np.rint(a[:, 0] / dt).astype(int), 0, n_steps)
    ground = truth_ground[idx]
    valid = a[:, 7] > 0.5
    t_grid = np.arange(n_steps + 1) * dt
    air = np.flatnonzero(~truth_ground)
    takeoff = float(t_grid[air[0]]) if len(air) else math.nan
    touchdown = float(t_grid[air[-1]]) if len(air) else math.nan
    finite_nis = np.array([x for x in nis if math.isfinite(x)])
    return RealVehicleRun(seed, a[:, 0], a[:, 1:4], a[:, 4:7], truth_wind[idx], valid, a[:, 8] > 0.5, ground,
                          takeoff, touchdown, sum(e.counters["reset"] for e in estimators), len(estimators),
                          float(np.mean(finite_nis) / 3.0) if len(finite_nis) else math.nan, service.events,
                          truth_wind, truth_ground, dt)


def _fly(vehicle, service, link, clock, n_steps, truth_wind, truth_ground, rows, nis, two_way=False) -> None:
    """Step the vehicle; after each step, its frames to the service, the truth and the new estimate kept."""
    sim = vehicle.sim
    last_t = -math.inf
    for k in range(1, n_steps + 1):
        vehicle.step()
        if two_way:
            vehicle._poll()
            if k % 100 == 0:
                service.supervisor.check(service.ingest.sysid)
        truth_wind[k], truth_ground[k] = sim.wind_ned, sim.on_ground
        clock[0] = int(round(sim.t_s * 1e9))
        for data in link.out:
            service.on_bytes(data)
        link.out.clear()
        est = service.estimator
        if est is None or est.t_s <= last_t:
            continue
        last_t = est.t_s
        P = est.wind_cov
        rows.append((est.t_s, *est.mean.wind_ned, P[0, 0], P[1, 1], P[2, 2], service.wind_trusted(),
                     service.flight.vertical_trusted()))
        nis.append(est.last_nis.get("accel", math.nan))


def error_sums(run: RealVehicleRun) -> dict:
    """Sums that pool over seeds: squared errors and 2-sigma hits where vouched for (the vertical where its
    own flag holds), the valid share in the air after SETTLE_IN_AIR_S, and the health counts."""
    err = run.wind_est - run.wind_true
    sd = np.sqrt(np.maximum(run.wind_var, 0.0))
    h = run.valid & ~run.on_ground
    v = h & run.valid_vertical
    settled = (run.t_s >= run.takeoff_s + SETTLE_IN_AIR_S) & (run.t_s <= run.touchdown_s) & ~run.on_ground
    hit = np.abs(err) <= 2.0 * sd
    return {"n_h": int(h.sum()), "n_v": int(v.sum()),
            "sq": [float(np.sum(err[h, 0] ** 2)), float(np.sum(err[h, 1] ** 2)), float(np.sum(err[v, 2] ** 2))],
            "hits": [int(hit[h, 0].sum()), int(hit[h, 1].sum()), int(hit[v, 2].sum())],
            "settled": int(settled.sum()), "settled_valid": int((settled & run.valid).sum()),
            "settled_valid_vertical": int((settled & run.valid & run.valid_vertical).sum()),
            "valid_on_ground": run.valid_on_ground_steps, "resets": run.resets,
            "nis_per_dof": run.accel_nis_mean}


def pool(sums: list[dict]) -> dict:
    """Pooled RMSE (N, E, D), 2-sigma coverage (N, E, D), valid shares and health over the runs."""
    n_h, n_v = sum(s["n_h"] for s in sums), sum(s["n_v"] for s in sums)
    n = [max(n_h, 1), max(n_h, 1), max(n_v, 1)]
    sq = np.sum([s["sq"] for s in sums], axis=0)
    hits = np.sum([s["hits"] for s in sums], axis=0)
    settled = max(sum(s["settled"] for s in sums), 1)
    return {"wind_rmse": np.sqrt(sq / n).tolist(), "coverage_2sigma": (hits / n).tolist(),
            "samples_horizontal": n_h, "samples_vertical": n_v,
            "valid_share": sum(s["settled_valid"] for s in sums) / settled,
            "valid_vertical_share": sum(s["settled_valid_vertical"] for s in sums) / settled,
            "valid_on_ground": sum(s["valid_on_ground"] for s in sums),
            "resets": sum(s["resets"] for s in sums),
            "nis_per_dof": [s["nis_per_dof"] for s in sums]}


CALIBRATION_SCENARIO = "real-vehicle-calibration"
CALIBRATION_SEED = 1000  # apart from the Monte Carlo's seeds


def calibrated_airframe(seed: int = CALIBRATION_SEED, duration_s: float | None = None):
    """What an operator does before trusting the wind: one calibration flight in wind
    (real-vehicle-calibration; ``duration_s`` cuts it short) with the PX4 example config, and ``companion
    calibrate`` (in wind) on its log. Returns (airframe, the calibration's report lines)."""
    from companion.analysis.calibrate import calibrate, wind_report_lines

    cfg = px4_config()
    with tempfile.TemporaryDirectory() as tmp:
        log = os.path.join(tmp, "calibration.mcap")
        fly_real_vehicle(seed, load_scenario(CALIBRATION_SCENARIO), cfg, duration_s=duration_s, log_path=log)
        result, airframe, data = calibrate([log], cfg.airframe, cfg.estimator.ukf_config().noise)
    return airframe, wind_report_lines(result, data)


def run_unit(seed: int, airframe=None, duration_s: float | None = None) -> dict:
    """``companion paper``'s unit for the real-vehicle row: one flight (``duration_s``: cut short), the
    service configured as the PX4 example with ``airframe`` (the calibrated one) in place of its own."""
    cfg = px4_config() if airframe is None else replace(px4_config(), airframe=airframe)
    run = fly_real_vehicle(seed, config=cfg, duration_s=duration_s)
    return {"seed": seed, "estimator": "real-vehicle", "sums": error_sums(run), "step_us": []}


def print_block(pooled: dict, seeds: int, p, duration_s: float | None = None) -> None:
    """The real-vehicle row, beside issue 14's targets (acceptance 2); ``duration_s``: the flights were cut to it
    (``--real-vehicle-duration``), which the block says, as its figures are then not the targets' measure."""
    r = pooled
    rmse, cov = r["wind_rmse"], r["coverage_2sigma"]
    h = math.hypot(rmse[0], rmse[1]) / math.sqrt(2.0)
    p(f"\nReal-vehicle block ({SCENARIO}, {seeds} seed(s)): the SITL's MAVLink vehicle through the live service, "
      "configured as companion/data/px4-quad.toml")
    if duration_s is not None:
        own = {name: load_scenario(name).duration_s for name in (CALIBRATION_SCENARIO, SCENARIO)}
        p(f"  CUT SHORT: both flights cut to {duration_s:g} s (--real-vehicle-duration; the scenarios fly "
          f"{own[CALIBRATION_SCENARIO]:g} s and {own[SCENARIO]:g} s): these figures are not the targets' measure")
    p(f"with the airframe `companion calibrate` fitted from one {CALIBRATION_SCENARIO} flight in wind; on the "
      "ground from boot, a vibrating IMU,")
    p("battery sag and turbulence; scored where vouched for, against the truth at the estimate's time")
    p(f"  RMSE N E D {rmse[0]:.3f} {rmse[1]:.3f} {rmse[2]:.3f} m/s (horizontal per axis {h:.3f}, target <= 0.5; "
      f"vertical target <= 0.7)")
    p(f"  inside 2 sigma N E D {cov[0]:.1%} {cov[1]:.1%} {cov[2]:.1%} (target 85% to 99% on each axis)")
    p(f"  valid {r['valid_share']:.1%} of airborne time after {SETTLE_IN_AIR_S:g} s "
      f"(vertical {r['valid_vertical_share']:.1%}); "
      f"valid on the ground {r['valid_on_ground']} steps; resets {r['resets']}; accelerometer NIS per dof "
      + " ".join(f"{x:.2f}" for x in r["nis_per_dof"]))
