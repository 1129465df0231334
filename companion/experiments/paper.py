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

from companion.estimation.paper_ekf import PaperEKF
from companion.estimation.paper_ukf import PaperUKF
from companion.experiments.closed_loop import (
    fly_with_estimator,
    fly_with_oracle,
    pool_state,
    pool_wind,
    state_error_sums,
    wind_error_sums,
)
from sitl_stub.scenario import load_scenario

CASES = ("case1", "case2", "case3")
IDENTIFICATION_FLIGHTS = ("ident-hover", "ident-line", "ident-lissajous")
FILTERS = {"paper-ukf": PaperUKF, "paper-ekf": PaperEKF}
ESTIMATORS = ("paper-ukf", "paper-ekf", "oracle")
PAPER_ROW = {"paper-ukf": "UKF", "paper-ekf": "EKF"}
SENSITIVITY_CUTOFFS_HZ = (0.5, 1.0, 2.0, 5.0, 10.0)
_CASE_KEYS = {"case1": "case1_lissajous_constant_wind", "case2": "case2_hover_sinusoidal_wind",
              "case3": "case3_lissajous_sinusoidal_wind"}


@dataclass(frozen=True)
class PaperSettings:
    seeds: int = 20
    cutoff_hz: float = 1.0
    duration_s: float = 15.0
    window_s: tuple[float, float] = (1.0, 15.0)
    estimators: tuple[str, ...] = ESTIMATORS
    first_seed: int = 0
    sensitivity_cutoffs_hz: tuple[float, ...] = field(default=SENSITIVITY_CUTOFFS_HZ)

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
    if estimator == "oracle":
        for case in CASES:
            run = fly_with_oracle(_scenario(case, settings), seed)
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


def run_monte_carlo(settings: PaperSettings, jobs: int = 1, progress=sys.stderr) -> dict:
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

    if jobs <= 1:
        for seed, est in units:
            report(run_unit(seed, est, settings))
    else:
        with ProcessPoolExecutor(max_workers=jobs) as pool:
            futures = [pool.submit(run_unit, seed, est, settings) for seed, est in units]
            for fut in as_completed(futures):
                report(fut.result())
    return aggregate(results, settings, time.perf_counter() - t0)


def aggregate(results: list[dict], settings: PaperSettings, elapsed_s: float) -> dict:
    """Pool the per-unit sums into the JSON of the issue (more keys than asked are welcome)."""
    out = {
        "window_s": list(settings.window_s), "full_window_s": list(settings.full_window_s),
        "seeds": settings.seeds, "cutoff_hz": settings.cutoff_hz, "duration_s": settings.duration_s,
        "cases": {}, "cases_full_window": {}, "identification": {}, "state_rmse_case3": {},
        "step_time_us": {}, "cutoff_sensitivity": {}, "wall_time_s": elapsed_s,
    }
    for est in settings.estimators:
        mine = [r for r in results if r["estimator"] == est]
        for case in CASES:
            out["cases"].setdefault(case, {})[est] = pool_wind([r["cases"][case]["window"] for r in mine])
            out["cases_full_window"].setdefault(case, {})[est] = pool_wind(
                [r["cases"][case]["full"] for r in mine])
            sens = {}
            for fc in settings.sensitivity_cutoffs_hz:
                n = sum(r["cases"][case]["window"]["n"] for r in mine)
                s2 = sum(r["cases"][case]["window"]["sens"][fc] for r in mine)
                sens[str(fc)] = np.sqrt(s2 / n).tolist()
            out["cutoff_sensitivity"].setdefault(case, {})[est] = sens
        if est != "oracle":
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


def print_tables(res: dict, out=sys.stdout) -> None:
    ref = paper_reference()
    p = lambda *a: print(*a, file=out)  # noqa: E731
    ests = [e for e in ESTIMATORS if e in res["step_time_us"]]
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
        if est in res["identification"]:
            paper_name = PAPER_ROW[est]
            row(f"paper {paper_name}", t2[paper_name]["Delta1"], t2[paper_name]["Delta2"])
            ident = res["identification"][est]
            row(f"ours {est}", ident["Delta1"], ident["Delta2"])

    p("\nTable III  Wind velocity error, m/s: RMSE (± std of the error), axes N, E, D")
    t3 = ref["table3_wind_rmse_filtered"]
    for case in CASES:
        desc = load_scenario(case).description
        p(f"\n  {case}: {desc}")
        p(f"  {'':28s} {'N':^17s}   {'E':^17s}   {'D':^17s}")
        for est in ests:
            r = res["cases"][case][est]
            if est in PAPER_ROW:
                paper = t3[_CASE_KEYS[case]][PAPER_ROW[est]]
                p(f"  {'paper ' + PAPER_ROW[est] + ' (filtered)':28s} "
                  + _fmt([a[0] for a in paper], [a[1] for a in paper]))
            p(f"  {'ours ' + est + ' realtime':28s} " + _fmt(r["wind_rmse"], r["wind_err_std"]))
            p(f"  {'ours ' + est + ' filtered':28s} "
              + _fmt(r["wind_rmse_filtered"], r["wind_err_std_filtered"]))
    p(f"\n  The same over the full flight, t in [0, {res['duration_s']:g}] s (RMSE realtime / filtered):")
    for case in CASES:
        for est in ests:
            r = res["cases_full_window"][case][est]
            p(f"  {case} {est:10s} realtime " + " ".join(f"{x:6.3f}" for x in r["wind_rmse"])
              + "   filtered " + " ".join(f"{x:6.3f}" for x in r["wind_rmse_filtered"]))

    p("\n  Wind NEES (3 dof; 3 is consistent) and share of time the truth is inside 2 sigma (N, E, D):")
    for case in CASES:
        for est in ests:
            r = res["cases"][case][est]
            p(f"  {case} {est:10s} NEES {r['nees_wind']:8.2f}   inside 2 sigma "
              + " ".join(f"{x:5.1%}" for x in r["coverage_2sigma"]))

    p("\n  Cut-off sensitivity (the paper gives none): zero-phase filtered RMSE, N E D, by cut-off")
    for case in CASES:
        for est in ests:
            sens = res["cutoff_sensitivity"][case][est]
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
                paper = t4[PAPER_ROW[est]][key]
                ours = res["state_rmse_case3"][est][key]
                p(f"  {key:5s} ({units[key]:5s}) paper {PAPER_ROW[est]}   "
                  + "  ".join(f"{a[0]:.4f} (±{a[1]:.4f})" for a in paper))
                p(f"  {'':13s} ours {est:9s} "
                  + "  ".join(f"{r:.4f} (±{s:.4f})" for r, s in zip(ours["rmse"], ours["std"], strict=True)))

    p("\nTime per filter iteration (predict + updates of one 200 Hz step), this machine, one process:")
    times = ref["time_per_iteration_s"]
    for est in ests:
        st = res["step_time_us"][est]
        paper = f"   (paper, MATLAB: {times[PAPER_ROW[est]] * 1e6:.0f} us)" if est in PAPER_ROW else ""
        p(f"  {est:10s} median {st['median']:7.1f} us   p99 {st['p99']:7.1f} us{paper}")
    p(f"\nMeasured in {res['wall_time_s']:.0f} s of wall time.")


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
