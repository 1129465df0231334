"""``companion paper``: the paper's experiments, Monte Carlo over seeds, printed beside its tables.

Per seed and estimator: stage 1 identifies Delta1 and Delta2 on the three windless flights, closed
loop, and averages the three final estimates (Table II). Stage 2 flies cases 1-3, closed loop,
with the estimator's model holding that seed's identified values. The oracle is given the true
disturbances and flies the cases with the controller on truth. Figures pool every sample of every
seed in the window.
"""

from __future__ import annotations

import json
import os
import sys
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass, field
from importlib import resources

import numpy as np

from companion.estimation.identification import FlightData, identify_airframe, states_for_identification
from companion.estimation.nav_models import NavNoise
from companion.estimation.oracle import OracleTuning
from companion.estimation.paper_ekf import PaperEKF
from companion.estimation.paper_ukf import PaperUKF
from companion.estimation.ukf import UkfConfig, WindUKF
from companion.experiments.closed_loop import (
    fly_with_estimator,
    fly_with_oracle,
    pool_state,
    pool_wind,
    state_error_sums,
    wind_error_sums,
    wind_nees,
    window_mask,
)
from companion.model.state import RigidBodyState
from sitl_stub.scenario import load_scenario
from sitl_stub.sensors import GpsSpec, MotorSpec
from sitl_stub.simulation import fly

CASES = ("case1", "case2", "case3")
IDENTIFICATION_FLIGHTS = ("ident-hover", "ident-line", "ident-lissajous")
FILTERS = {"paper-ukf": PaperUKF, "paper-ekf": PaperEKF}
ESTIMATORS = ("paper-ukf", "paper-ekf", "oracle", "ukf")
UNITS = ("paper-ukf", "paper-ekf", "oracle", "ukf", "ukf-realistic", "real-vehicle")
PAPER_ROW = {"paper-ukf": "UKF", "paper-ekf": "EKF"}
REALISTIC_HORIZON_S = 0.12  # fusion horizon for GPS with 100 ms latency


# Unmodelled specific force (m/s/sqrt(s)). In the paper setting the filter is given the plant's realised
# thrust, so only integration error and the calibration's Delta1 residual remain; the realistic block holds
# 50 Hz PWM thrust for 20 ms and keeps NavNoise's default, as the service does (docs/estimator.md).
PAPER_Q_VEL = 0.02


def ukf_config(realistic: bool = False) -> UkfConfig:
    """The production filter as the experiments run it (the oracle shares its wind model and noise)."""
    if realistic:
        return UkfConfig(fusion_horizon_s=REALISTIC_HORIZON_S)
    return UkfConfig(noise=NavNoise(q_vel=PAPER_Q_VEL))


def oracle_tuning() -> OracleTuning:
    c = ukf_config()
    return OracleTuning(wind=c.wind, accel_std_mps2=c.noise.accel_noise_mps2)


def realistic(sc):
    """GPS at 10 Hz with 100 ms latency and motor outputs as PWM at 50 Hz (physical realisation)."""
    return sc.copy(gps=GpsSpec(rate_hz=10.0, latency_s=0.1), motors=MotorSpec(rate_hz=50.0, realisation="pwm"))
SENSITIVITY_CUTOFFS_HZ = (0.5, 1.0, 2.0, 5.0, 10.0)
_CASE_KEYS = {"case1": "case1_lissajous_constant_wind", "case2": "case2_hover_sinusoidal_wind",
              "case3": "case3_lissajous_sinusoidal_wind"}


@dataclass(frozen=True)
class PaperSettings:
    seeds: int = 20
    cutoff_hz: float = 1.0
    duration_s: float = 15.0
    window_s: tuple[float, float] = (1.0, 15.0)
    estimators: tuple[str, ...] = UNITS
    first_seed: int = 0
    sensitivity_cutoffs_hz: tuple[float, ...] = field(default=SENSITIVITY_CUTOFFS_HZ)
    real_vehicle_airframe: object = None  # the calibrated airframe of the real-vehicle row (run_monte_carlo)
    real_vehicle_duration_s: float | None = None  # the real-vehicle row's two flights; None: the scenarios' own

    @property
    def full_window_s(self) -> tuple[float, float]:
        return (0.0, self.duration_s)


def paper_reference() -> dict:
    """The paper's Tables II-IV and timings: spec/paper_results.json, shipped in the package."""
    return json.loads((resources.files("companion") / "data" / "paper_results.json").read_text())


def _scenario(name: str, settings: PaperSettings):
    sc = load_scenario(name)
    return sc.copy(duration_s=settings.duration_s) if settings.duration_s != sc.duration_s else sc


def run_unit(seed: int, estimator: str, settings: PaperSettings) -> dict:
    """Everything one (seed, estimator) contributes: identification and the three cases."""
    out: dict = {"seed": seed, "estimator": estimator, "cases": {}, "step_us": []}
    win, full = settings.window_s, settings.full_window_s
    cut, sens = settings.cutoff_hz, settings.sensitivity_cutoffs_hz
    if estimator in ("ukf", "ukf-realistic"):
        return _run_ukf_unit(seed, estimator == "ukf-realistic", settings, out)
    if estimator == "real-vehicle":
        from companion.experiments import real_vehicle

        return real_vehicle.run_unit(seed, settings.real_vehicle_airframe, settings.real_vehicle_duration_s)
    if estimator == "oracle":
        for case in CASES:
            run = fly_with_oracle(_scenario(case, settings), seed, oracle_tuning())
            out["cases"][case] = {"window": wind_error_sums(run, win, cut, sens),
                                  "full": wind_error_sums(run, full, cut)}
            out["step_us"].append(run.step_us)
        return out

    cls = FILTERS[estimator]
    d1s, d2s = [], []
    for flight in IDENTIFICATION_FLIGHTS:
        run = fly_with_estimator(_scenario(flight, settings), seed,
                                 lambda sc, x0: cls(sc.airframe, x0, identify_disturbances=True))
        d1s.append(run.force_dist_final)
        d2s.append(run.torque_dist_final)
    d1, d2 = np.mean(d1s, axis=0), np.mean(d2s, axis=0)
    out["identification"] = {"Delta1": d1, "Delta2": d2, "per_flight_Delta1": d1s, "per_flight_Delta2": d2s}
    for case in CASES:
        run = fly_with_estimator(
            _scenario(case, settings), seed,
            lambda sc, x0: cls(sc.airframe, x0, force_dist_ned_n=d1, torque_dist_body_nm=d2))
        entry = {"window": wind_error_sums(run, win, cut, sens), "full": wind_error_sums(run, full, cut)}
        if case == "case3":
            entry["state"] = state_error_sums(run, win)
        out["cases"][case] = entry
        out["step_us"].append(run.step_us)
    return out


def calibrate_from_stage1(seed: int, settings: PaperSettings, is_realistic: bool) -> np.ndarray:
    """Delta1 for the production filter: the identification routine on each windless stage-1 flight
    (flown with the controller on truth, as an autopilot flies on its own estimator), averaged."""
    d1s = []
    for flight in IDENTIFICATION_FLIGHTS:
        sc = _scenario(flight, settings)
        sc = realistic(sc) if is_realistic else sc
        rec = fly(sc, seed)
        thrust, moment = _companion_thrust(rec, sc, is_realistic)
        data = FlightData(rec.t_s[1:], rec.imu_accel, rec.imu_gyro, thrust, moment, rec.gps_t_sample_s,
                          rec.gps_pos_ned)
        vel, rot = states_for_identification(data, sc.airframe, RigidBodyState.from_array(rec.state[0]))
        res = identify_airframe(data, vel, rot, sc.airframe, estimate=("force_dist_ned_n",))
        d1s.append(res.values["force_dist_ned_n"])
    return np.mean(d1s, axis=0)


def _companion_thrust(rec, sc, from_motors: bool):
    """Thrust and torque over each IMU interval as the companion knows them: the realised command in
    the paper setting, else the last reported PWM through the motor model, held."""
    if not from_motors:
        return rec.thrust_n, rec.moment_nm
    K = len(rec.imu_accel)
    thrust, moment = np.empty(K), np.empty((K, 3))
    k_report = np.rint(rec.motor_t_s / rec.dt_s).astype(int)
    j, cur = 0, (sc.airframe.hover_thrust_n, np.zeros(3))
    for k in range(K):
        while j < len(k_report) and k_report[j] <= k + 1:
            f, M = sc.airframe.motors.pwm_to_wrench(rec.motor_pwm_us[j])
            cur = (float(f), M)
            j += 1
        thrust[k], moment[k] = cur
    return thrust, moment


def _run_ukf_unit(seed: int, is_realistic: bool, settings: PaperSettings, out: dict) -> dict:
    win, full = settings.window_s, settings.full_window_s
    cut = settings.cutoff_hz
    d1 = calibrate_from_stage1(seed, settings, is_realistic)
    out["identification"] = {"Delta1": d1}
    config = ukf_config(is_realistic)
    thrust_from = "motors" if is_realistic else "command"
    for case in CASES:
        sc = _scenario(case, settings)
        sc = realistic(sc) if is_realistic else sc
        run = fly_with_estimator(sc, seed, lambda s_, x0: WindUKF(s_.airframe, x0, config, force_dist_ned_n=d1,
                                                                  record_history=not is_realistic),
                                 controller_on_truth=is_realistic, thrust_from=thrust_from,
                                 smooth=not is_realistic)
        entry = {"window": wind_error_sums(run, win, cut), "full": wind_error_sums(run, full, cut),
                 "nees_series": wind_nees(run.wind_est - run.wind_true, run.wind_cov)[window_mask(run.t_s, win)]}
        if run.smoothed is not None:
            entry["smoothed"] = wind_error_sums(run.smoothed, win, cut)
        if run.at_present is not None:
            entry["at_present"] = wind_error_sums(run.at_present, win, cut)
        if case == "case3" and not is_realistic:
            entry["state"] = state_error_sums(run, win)
        if is_realistic:
            orc = fly_with_oracle(sc, seed, oracle_tuning(), thrust_from="motors")
            entry["oracle"] = wind_error_sums(orc, win, cut)
        out["cases"][case] = entry
        out["step_us"].append(run.step_us)
    if is_realistic:  # model-error sensitivity, case 3, no target
        sc = realistic(_scenario("case3", settings))
        out["sensitivity"] = {}
        for label, af in (("thrust model +5%", sc.airframe.with_changes(
                              motors=_scaled_motors(sc.airframe.motors, 1.05))),
                          ("drag coefficients +20%", sc.airframe.with_changes(
                              drag_quadratic_m2=1.2 * sc.airframe.drag_quadratic_m2))):
            run = fly_with_estimator(sc, seed, lambda s_, x0, af=af: WindUKF(af, x0, config, force_dist_ned_n=d1),
                                     controller_on_truth=True, thrust_from="motors", motor_model=af.motors)
            out["sensitivity"][label] = wind_error_sums(run, win, cut)
    return out


def _scaled_motors(motors, factor: float):
    from dataclasses import replace

    return replace(motors, thrust_max_n=motors.thrust_max_n * factor)


def nees_band(seeds: int, dof: int = 3, probability: float = 0.95) -> tuple[float, float]:
    """Two-sided band of the NEES averaged over ``seeds`` runs: ``chi2(dof * seeds) / seeds``."""
    from scipy.stats import chi2

    lo = (1.0 - probability) / 2.0
    return (float(chi2.ppf(lo, dof * seeds) / seeds), float(chi2.ppf(1.0 - lo, dof * seeds) / seeds))


def run_monte_carlo(settings: PaperSettings, jobs: int = 1, progress="stderr", scheduler: str | None = None) -> dict:
    """Every (seed, estimator) unit: in this process (``jobs`` 1), on a pool of ``jobs`` processes, or on
    the Dask cluster whose scheduler is at ``scheduler`` (tcp://HOST:8786: its workers need this package
    installed; each unit is one task, retried once where it raises). The figures do not depend on where a
    unit ran (each seeds its own generators)."""
    if progress == "stderr":
        progress = sys.stderr
    calibration: list[str] = []
    if "real-vehicle" in settings.estimators and settings.real_vehicle_airframe is None:
        from dataclasses import replace

        from companion.experiments import real_vehicle

        if progress is not None:
            print("  real-vehicle row: calibrating the airframe from one calibration flight in wind", file=progress,
                  flush=True)
        airframe, calibration = real_vehicle.calibrated_airframe(duration_s=settings.real_vehicle_duration_s)
        settings = replace(settings, real_vehicle_airframe=airframe)
    units = [(s, e) for s in range(settings.first_seed, settings.first_seed + settings.seeds)
             for e in settings.estimators]
    results: list[dict] = []
    t0 = time.perf_counter()

    def report(res: dict) -> None:
        results.append(res)
        if progress is not None:
            done, total = len(results), len(units)
            elapsed = time.perf_counter() - t0
            eta = elapsed / done * (total - done)
            print(f"  [{done:3d}/{total}] seed {res['seed']:2d} {res['estimator']:10s} done, "
                  f"{elapsed:6.0f} s elapsed, about {eta:4.0f} s to go", file=progress, flush=True)

    if scheduler:
        from distributed import Client
        from distributed import as_completed as dask_completed

        with Client(scheduler, timeout="30s") as client:
            if progress is not None:
                print(f"  on the Dask cluster at {scheduler} ({len(client.nthreads())} worker(s)); dashboard "
                      f"{client.dashboard_link}", file=progress, flush=True)
            futures = [client.submit(run_unit, seed, est, settings, pure=False, retries=1) for seed, est in units]
            for fut in dask_completed(futures):
                report(fut.result())
    elif jobs <= 1:
        for seed, est in units:
            report(run_unit(seed, est, settings))
    else:
        with ProcessPoolExecutor(max_workers=jobs) as pool:
            futures = [pool.submit(run_unit, seed, est, settings) for seed, est in units]
            for fut in as_completed(futures):
                report(fut.result())
    out = aggregate(results, settings, time.perf_counter() - t0)
    if calibration:
        out["real_vehicle_calibration"] = calibration
    return out


def _band_share(mine: list[dict], case: str, out: dict) -> float:
    """Share of time steps at which the NEES averaged over the seeds is inside the 95% band."""
    n = min(len(r["cases"][case]["nees_series"]) for r in mine)
    avg = np.array([r["cases"][case]["nees_series"][:n] for r in mine]).mean(axis=0)
    lo, hi = out["nees_band_95"]
    return float(np.mean((avg >= lo) & (avg <= hi)))


def aggregate(results: list[dict], settings: PaperSettings, elapsed_s: float) -> dict:
    """Pool the per-unit sums into the JSON of the issue (more keys than asked are welcome)."""
    out = {
        "window_s": list(settings.window_s), "full_window_s": list(settings.full_window_s),
        "seeds": settings.seeds, "cutoff_hz": settings.cutoff_hz, "duration_s": settings.duration_s,
        "cases": {}, "cases_full_window": {}, "identification": {}, "state_rmse_case3": {},
        "step_time_us": {}, "cutoff_sensitivity": {}, "wall_time_s": elapsed_s,
        "real_vehicle_duration_s": settings.real_vehicle_duration_s,
    }
    out["realistic"], out["realistic_at_present"], out["sensitivity_realistic_case3"] = {}, {}, {}
    out["nees_band_95"] = list(nees_band(settings.seeds))
    for est in settings.estimators:
        mine = [r for r in results if r["estimator"] == est]
        if est == "real-vehicle":
            from companion.experiments import real_vehicle

            out["real_vehicle"] = real_vehicle.pool([r["sums"] for r in mine])
            continue
        if est == "ukf-realistic":
            for case in CASES:
                out["realistic"].setdefault(case, {})["ukf"] = pool_wind([r["cases"][case]["window"] for r in mine])
                out["realistic"][case]["oracle"] = pool_wind([r["cases"][case]["oracle"] for r in mine])
                out["realistic"][case]["ukf"]["nees_time_inside_band"] = _band_share(mine, case, out)
                out["realistic_at_present"][case] = {"ukf": pool_wind([r["cases"][case]["at_present"] for r in mine])}
            for label in mine[0]["sensitivity"]:
                out["sensitivity_realistic_case3"][label] = pool_wind([r["sensitivity"][label] for r in mine])
            out["sensitivity_realistic_case3"]["nominal"] = out["realistic"]["case3"]["ukf"]
            d1 = np.array([r["identification"]["Delta1"] for r in mine])
            out["identification"]["ukf-realistic"] = {"Delta1": d1.mean(axis=0).tolist()}
            steps = np.concatenate([s for r in mine for s in r["step_us"]])
            out["step_time_us"]["ukf-realistic"] = {"median": float(np.median(steps)),
                                                    "p99": float(np.percentile(steps, 99))}
            continue
        if est == "ukf":
            for case in CASES:
                out["cases"].setdefault(case, {})["ukf-smoothed"] = pool_wind(
                    [r["cases"][case]["smoothed"] for r in mine])
        for case in CASES:
            out["cases"].setdefault(case, {})[est] = pool_wind([r["cases"][case]["window"] for r in mine])
            out["cases_full_window"].setdefault(case, {})[est] = pool_wind(
                [r["cases"][case]["full"] for r in mine])
            sens = {}
            for fc in (settings.sensitivity_cutoffs_hz if mine[0]["cases"][case]["window"].get("sens") else ()):
                n = sum(r["cases"][case]["window"]["n"] for r in mine)
                s2 = sum(r["cases"][case]["window"]["sens"][fc] for r in mine)
                sens[str(fc)] = np.sqrt(s2 / n).tolist()
            out["cutoff_sensitivity"].setdefault(case, {})[est] = sens
            if est == "ukf":
                out["cases"][case]["ukf"]["nees_time_inside_band"] = _band_share(mine, case, out)
        if est == "ukf":
            d1 = np.array([r["identification"]["Delta1"] for r in mine])
            out["identification"]["ukf"] = {"Delta1": d1.mean(axis=0).tolist()}
            out["state_rmse_case3"]["ukf"] = pool_state([r["cases"]["case3"]["state"] for r in mine])
        elif est != "oracle":
            d1 = np.array([r["identification"]["Delta1"] for r in mine])
            d2 = np.array([r["identification"]["Delta2"] for r in mine])
            out["identification"][est] = {
                "Delta1": d1.mean(axis=0).tolist(), "Delta2": d2.mean(axis=0).tolist(),
                "Delta1_std": d1.std(axis=0).tolist(), "Delta2_std": d2.std(axis=0).tolist()}
            out["state_rmse_case3"][est] = pool_state([r["cases"]["case3"]["state"] for r in mine])
        steps = np.concatenate([s for r in mine for s in r["step_us"]])
        out["step_time_us"][est] = {"median": float(np.median(steps)), "p99": float(np.percentile(steps, 99))}
    return out


# ------------------------------------------------------------------------------------- printing


def _fmt(rmse, std=None) -> str:
    if std is None:
        return "   ".join(f"{r:6.3f}         " for r in rmse)
    return "   ".join(f"{r:6.3f} (±{s:5.3f})" for r, s in zip(rmse, std, strict=True))


def print_tables(res: dict, out=None) -> None:
    out = out or sys.stdout  # resolved now, not at import (stdout may have been redirected since)
    ref = paper_reference()
    p = lambda *a: print(*a, file=out)  # noqa: E731
    ests = [e for e in ESTIMATORS if e in res["step_time_us"]]
    rows = ests + (["ukf-smoothed"] if "ukf" in ests else [])
    w0, w1 = res["window_s"]
    p(f"\nSeeds: {res['seeds']}.  RMSE window: t in [{w0:g}, {w1:g}] s (also [0, {res['duration_s']:g}] s "
      f"below).  Post-filter: 2nd-order Butterworth, {res['cutoff_hz']:g} Hz cut-off.")
    p("Ours: pooled over every 200 Hz sample of every seed. 'realtime' is the estimate as streamed;\n"
      "'filtered' is zero-phase post-filtered (offline, as the paper's 'filtered estimate').")

    p("\nTable II  Fixed-disturbance identification (stage 1: hover, line, Lissajous; averaged)")
    p(f"  {'':22s} {'Delta1 (N)':^30s}   {'Delta2 (N m)':^30s}")
    t2 = ref["table2_fixed_disturbance_identification"]
    row = lambda name, a, b: p(f"  {name:22s} " + " ".join(f"{x:9.3f}" for x in a) + "   "  # noqa: E731
                               + " ".join(f"{x:9.3f}" for x in b))
    row("true", t2["true"]["Delta1"], t2["true"]["Delta2"])
    for est in ests:
        if est in res["identification"] and est in PAPER_ROW:
            paper_name = PAPER_ROW[est]
            row(f"paper {paper_name}", t2[paper_name]["Delta1"], t2[paper_name]["Delta2"])
            ident = res["identification"][est]
            row(f"ours {est}", ident["Delta1"], ident["Delta2"])
    for est in ("ukf", "ukf-realistic"):
        if est in res["identification"]:
            d1 = res["identification"][est]["Delta1"]
            p(f"  {'ours ' + est:22s} " + " ".join(f"{x:9.3f}" for x in d1)
              + "   (Delta1 only: the production filter needs no Delta2; identification routine)")

    p("\nTable III  Wind velocity error, m/s: RMSE (± std of the error), axes N, E, D")
    t3 = ref["table3_wind_rmse_filtered"]
    for case in CASES:
        desc = load_scenario(case).description
        p(f"\n  {case}: {desc}")
        p(f"  {'':28s} {'N':^17s}   {'E':^17s}   {'D':^17s}")
        for est in rows:
            r = res["cases"][case][est]
            if est in PAPER_ROW:
                paper = t3[_CASE_KEYS[case]][PAPER_ROW[est]]
                p(f"  {'paper ' + PAPER_ROW[est] + ' (filtered)':28s} "
                  + _fmt([a[0] for a in paper], [a[1] for a in paper]))
            if est == "ukf-smoothed":
                p(f"  {'ours ukf-smoothed (offline)':28s} " + _fmt(r["wind_rmse"], r["wind_err_std"]))
                continue
            p(f"  {'ours ' + est + ' realtime':28s} " + _fmt(r["wind_rmse"], r["wind_err_std"]))
            p(f"  {'ours ' + est + ' filtered':28s} "
              + _fmt(r["wind_rmse_filtered"], r["wind_err_std_filtered"]))
    p(f"\n  The same over the full flight, t in [0, {res['duration_s']:g}] s (RMSE realtime / filtered):")
    for case in CASES:
        for est in ests:
            if est not in res["cases_full_window"][case]:
                continue
            r = res["cases_full_window"][case][est]
            p(f"  {case} {est:10s} realtime " + " ".join(f"{x:6.3f}" for x in r["wind_rmse"])
              + "   filtered " + " ".join(f"{x:6.3f}" for x in r["wind_rmse_filtered"]))

    p("\n  Wind NEES (3 dof; 3 is consistent) and share of time the truth is inside 2 sigma (N, E, D):")
    lo, hi = res["nees_band_95"]
    p(f"  (95% band of the NEES averaged over {res['seeds']} seeds: [{lo:.2f}, {hi:.2f}])")
    for case in CASES:
        for est in rows:
            r = res["cases"][case][est]
            extra = f"   time inside band {r['nees_time_inside_band']:5.1%}" if "nees_time_inside_band" in r else ""
            p(f"  {case} {est:12s} NEES {r['nees_wind']:8.2f}   inside 2 sigma "
              + " ".join(f"{x:5.1%}" for x in r["coverage_2sigma"]) + extra)

    p("\n  Cut-off sensitivity (the paper gives none): zero-phase filtered RMSE, N E D, by cut-off")
    for case in CASES:
        for est in ests:
            sens = res["cutoff_sensitivity"][case].get(est)
            if not sens:
                continue
            p(f"  {case} {est:10s} " + "  ".join(
                f"{float(fc):g} Hz: " + " ".join(f"{x:.2f}" for x in v) for fc, v in sens.items()))

    if res["state_rmse_case3"]:
        p("\nTable IV  State error, case 3: RMSE (± std), axes 1, 2, 3")
        t4 = ref["table4_state_rmse_case3"]
        units = {"x": "m", "v": "m/s", "Omega": "rad/s", "R": "rad"}
        for key in ("x", "v", "Omega", "R"):
            for est in ests:
                if est not in res["state_rmse_case3"]:
                    continue
                if est not in PAPER_ROW:
                    ours = res["state_rmse_case3"][est][key]
                    p(f"  {'':13s} ours {est:9s} "
                      + "  ".join(f"{r:.4f} (±{s:.4f})" for r, s in zip(ours["rmse"], ours["std"], strict=True)))
                    continue
                paper = t4[PAPER_ROW[est]][key]
                ours = res["state_rmse_case3"][est][key]
                p(f"  {key:5s} ({units[key]:5s}) paper {PAPER_ROW[est]}   "
                  + "  ".join(f"{a[0]:.4f} (±{a[1]:.4f})" for a in paper))
                p(f"  {'':13s} ours {est:9s} "
                  + "  ".join(f"{r:.4f} (±{s:.4f})" for r, s in zip(ours["rmse"], ours["std"], strict=True)))

    if res.get("realistic"):
        _print_realistic(res, p)
    if res.get("real_vehicle"):
        from companion.experiments import real_vehicle

        real_vehicle.print_block(res["real_vehicle"], res["seeds"], p, res.get("real_vehicle_duration_s"))
        for line in res.get("real_vehicle_calibration", []):
            p(f"    {line}")
    if "ukf" in ests:
        _print_targets(res, p)

    p("\nTime per filter iteration (predict + updates of one 200 Hz step), this machine, one process:")
    times = ref["time_per_iteration_s"]
    for est in list(res["step_time_us"]):
        st = res["step_time_us"][est]
        paper = f"   (paper, MATLAB: {times[PAPER_ROW[est]] * 1e6:.0f} us)" if est in PAPER_ROW else ""
        p(f"  {est:10s} median {st['median']:7.1f} us   p99 {st['p99']:7.1f} us{paper}")
    p(f"\nMeasured in {res['wall_time_s']:.0f} s of wall time.")


def _paper_ukf(case: str) -> np.ndarray:
    ref = paper_reference()["table3_wind_rmse_filtered"][_CASE_KEYS[case]]["UKF"]
    return np.array([a[0] for a in ref])


def _print_realistic(res: dict, p) -> None:
    p("\nRealistic block: GPS 10 Hz with 100 ms latency, motor outputs as PWM at 50 Hz (physical), the controller")
    p(f"on truth, the filter {REALISTIC_HORIZON_S * 1e3:.0f} ms behind the newest IMU sample (its fusion horizon).")
    p(f"  {'':34s} {'N':^17s}   {'E':^17s}   {'D':^17s}")
    for case in CASES:
        r = res["realistic"][case]
        p(f"  {case} paper UKF (filtered)         " + _fmt(_paper_ukf(case)))
        p(f"  {case} ours ukf realtime            " + _fmt(r["ukf"]["wind_rmse"], r["ukf"]["wind_err_std"]))
        now = res["realistic_at_present"][case]["ukf"]
        p(f"  {case} ours ukf extrapolated to now " + _fmt(now["wind_rmse"], now["wind_err_std"]))
        p(f"  {case} ours oracle realtime         " + _fmt(r["oracle"]["wind_rmse"], r["oracle"]["wind_err_std"]))
        p(f"  {case} ukf NEES {r['ukf']['nees_wind']:.2f}, inside 2 sigma "
          + " ".join(f"{x:5.1%}" for x in r["ukf"]["coverage_2sigma"]))
    p("\n  Model-error sensitivity, realistic case 3 (no target): realtime ukf RMSE, N E D")
    for label, r in res["sensitivity_realistic_case3"].items():
        p(f"  {label:26s} " + " ".join(f"{x:6.3f}" for x in r["wind_rmse"]))


def _print_targets(res: dict, p) -> None:
    """Issue 4's targets beside what was measured (realtime = the streamed estimate)."""
    p("\nThe production filter against its targets (ratios to the paper's published UKF, Table III):")
    ratios = np.array([np.array(res["cases"][c]["ukf"]["wind_rmse"]) / _paper_ukf(c) for c in CASES])
    smooth = np.array([np.array(res["cases"][c]["ukf-smoothed"]["wind_rmse"]) / _paper_ukf(c) for c in CASES])
    vs_oracle = np.array([np.array(res["cases"][c]["ukf"]["wind_rmse"])
                          / np.array(res["cases"][c]["oracle"]["wind_rmse"]) for c in CASES])
    p(f"  realtime ukf: max {ratios.max():.2f} (target <= 0.80), mean {ratios.mean():.2f} (target <= 0.55); "
      f"per case {np.round(ratios, 2).tolist()}")
    p(f"  against the oracle: max {vs_oracle.max():.2f} (target <= 1.30)")
    p(f"  ukf-smoothed: max {smooth.max():.2f} (target <= 0.40)")
    if res.get("realistic"):
        rr = np.array([np.array(res["realistic"][c]["ukf"]["wind_rmse"]) / _paper_ukf(c) for c in CASES])
        p(f"  realistic ukf: max {rr.max():.2f} (target <= 0.90), mean {rr.mean():.2f} (target <= 0.65); "
          f"per case {np.round(rr, 2).tolist()}")
    lo, hi = res["nees_band_95"]
    nees = [res["cases"][c]["ukf"]["nees_wind"] for c in CASES]
    cov = np.array([res["cases"][c]["ukf"]["coverage_2sigma"] for c in CASES])
    p(f"  NEES per case {np.round(nees, 2).tolist()} (band [{lo:.2f}, {hi:.2f}]); inside 2 sigma "
      f"min {cov.min():.1%} max {cov.max():.1%} (target 90% to 99%)")


def to_jsonable(obj):
    if isinstance(obj, dict):
        return {str(k): to_jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [to_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, (np.floating, np.integer)):
        return obj.item()
    return obj


def default_jobs() -> int:
    return max(1, min(os.cpu_count() or 1, 8))
