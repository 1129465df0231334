"""The real flights of ../shared/data/real-flights/ through the service: imported, replayed, scored.

For each PX4 flight (and the ArduPilot one): ``companion import``, then ``companion replay`` with the
vehicle's example config (companion/data/px4-quad.toml, the motor outputs the import found, the vehicle's
system id learned from its HEARTBEAT) and, for the PX4 quad, one airframe that ``companion calibrate``
(in wind) fitted from one of its flights (``--calibrate-from``, replayed first with the example config;
``--calibrate-from none``: the example's airframe), then a table of what issue 14's acceptance asks:
- valid wind samples on the ground (must be 0), and divergence resets (must be 0). On the ground is
  disarmed, the land detector saying ON_GROUND, and the window before it from the ground contact
  (``ground_windows``: the vehicle's own height and vertical velocity still, near the arming height, up to
  the land detector's word): a land detector takes a second or more to say so, and the service's own
  touchdown test must have stopped the wind in that time. Disarmed and ON_GROUND alone would be zero by
  construction (the service stops its estimator on them);
- the share of airborne time with a valid horizontal wind, after the first 15 s in the air (>= 90%);
- the accelerometer NIS mean over its 3 degrees of freedom (within 0.5..2);
- the heading-locked part |b| of the horizontal wind (fit wind_ne(t) = w + R_yaw(t) b; <= 0.5 m/s);
- the mean horizontal wind, beside the drag-fit reference of the folder's README;
- the vertical: mean w_z where valid, and its valid share (|mean| <= 1 m/s, >= 50%).
"Airborne" here is PX4's land detector saying in air while armed and the autopilot's own height more than
1 m above where it armed (the README: six logs never leave the ground although the detector says so).

    python bench/real_flights.py [--flights DIR] [--config FILE] [--calibrate-from SUBSTRING] [--only SUBSTRING]
                                 [--out DIR]
"""

from __future__ import annotations

import argparse
import math
import platform
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))  # this checkout's companion, not whichever one is installed

from companion.analysis.calibrate import calibrate, wind_airframe_toml, wind_report_lines  # noqa: E402
from companion.analysis.frames import logged_frames  # noqa: E402
from companion.analysis.replay import replay  # noqa: E402
from companion.fleet.flight import flight_config as batch_flight_config  # noqa: E402
from companion.importers import import_log  # noqa: E402
from companion.importers.sink import ImportError_  # noqa: E402
from companion.logs.reader import read_messages, stamp_s  # noqa: E402
from companion.model.airframe import load_airframe  # noqa: E402

FLIGHTS = ROOT.parent / "shared" / "data" / "real-flights"
# the drag-fit reference winds (N, E, m/s) of the folder's README, for the table
REFERENCE = {"1x_wo_Last_5m": (1.0, 4.5), "Luca_uebt_Fliegen": (0.8, 1.0), "log_27": (2.0, -0.2),
             "log_28": (2.1, -0.8), "log_29": (2.3, 2.6), "log_30": (3.6, 2.1), "log_38": (-1.2, 1.0),
             "log_39": (-0.7, 2.2), "log_40": (-1.2, 0.0)}


CONTACT_HEIGHT_M = 1.0  # the ground contact: within this of the arming height,
CONTACT_STILL_MPS = 0.2  # the vertical velocity under this (the autopilot's own), until the land detector
CONTACT_LOOKBACK_S = 10.0  # at most this long before the land detector


def ground_windows(t_lp, height, vz, t_landed) -> list[tuple[float, float]]:
    """(contact, detector) for each landing at ``t_landed``: back from the land detector's word over the
    autopilot's own height (above the arming point) and vertical velocity, the earliest time from which the
    vehicle was still (|v_z| < CONTACT_STILL_MPS) within CONTACT_HEIGHT_M of the arming height."""
    out = []
    for t_l in t_landed:
        k = int(np.searchsorted(t_lp, t_l))
        start = t_l
        while k > 0:
            k -= 1
            if (t_lp[k] < t_l - CONTACT_LOOKBACK_S or abs(vz[k]) >= CONTACT_STILL_MPS
                    or height[k] > CONTACT_HEIGHT_M):
                break
            start = t_lp[k]
        out.append((start, t_l))
    return out


def vehicle_series(mcap: Path):
    """From the imported frames, in one pass: (t_s, armed, landed_state, height_m) at every IMU sample
    (height from LOCAL_POSITION_NED, above where the vehicle armed), (t_s, yaw_rad) of the autopilot's
    attitude, unwrapped, and the ground windows before each landing (``ground_windows``)."""
    t_state, armed, air = [], [], []
    last_armed, last_air = False, 0
    z_t, z, vz = [], [], []
    yaw_t, yaw = [], []
    for _, m in logged_frames([mcap]):
        kind = m.get_type()
        if kind == "HIGHRES_IMU":
            t_state.append(m.time_usec * 1e-6)
            armed.append(last_armed)
            air.append(last_air)
        elif kind == "HEARTBEAT":
            last_armed = bool(m.base_mode & 128)
        elif kind == "EXTENDED_SYS_STATE":
            last_air = m.landed_state
        elif kind == "LOCAL_POSITION_NED":
            z_t.append(m.time_boot_ms * 1e-3)
            z.append(-m.z)
            vz.append(m.vz)
        elif kind == "ATTITUDE_QUATERNION":
            w, x, y, zq = m.q1, m.q2, m.q3, m.q4
            yaw_t.append(m.time_boot_ms * 1e-3)
            yaw.append(math.atan2(2 * (w * zq + x * y), 1 - 2 * (y * y + zq * zq)))
    t, armed, air = np.array(t_state), np.array(armed), np.array(air, dtype=int)
    height = np.interp(t, z_t, z) if z_t else np.zeros_like(t)
    k = np.flatnonzero(armed)
    ground = height[k[0]] if len(k) else (height[0] if len(height) else 0.0)
    flying = armed & (air == 2)
    t_landed = t[1:][flying[:-1] & ~flying[1:]] if len(t) > 1 else np.array([])
    windows = ground_windows(np.array(z_t), np.array(z) - ground, np.array(vz), t_landed) if z_t else []
    return (t, armed, air, height - ground), (np.array(yaw_t), np.unwrap(np.array(yaw))), windows


def heading_locked(t, wind_ne, t_yaw, yaw) -> float:
    """|b| of the least-squares fit wind_ne(t) = w + R(yaw(t)) b (w, b constant 2-vectors)."""
    if len(t) < 50:
        return math.nan
    psi = np.interp(t, t_yaw, yaw)
    c, s = np.cos(psi), np.sin(psi)
    n = len(t)
    A = np.zeros((2 * n, 4))
    A[0::2, 0] = 1.0
    A[1::2, 1] = 1.0
    A[0::2, 2], A[0::2, 3] = c, -s
    A[1::2, 2], A[1::2, 3] = s, c
    sol, *_ = np.linalg.lstsq(A, wind_ne.reshape(-1), rcond=None)
    return float(np.hypot(sol[2], sol[3]))


def score(imported: Path, replayed: Path) -> dict:
    (t_ph, armed, air, height), (t_yaw, yaw), windows = vehicle_series(imported)
    wt, wind, valid, valid_v, nis, events = [], [], [], [], [], []
    for topic, _, p in read_messages(str(replayed), ("/wind", "/estimator", "/events")):
        if topic == "/wind":
            wt.append(stamp_s(p))
            wind.append([np.nan if v is None else v for v in p["wind_ned_mps"]])
            valid.append(bool(p["valid"]))
            valid_v.append(bool(p.get("valid_vertical", p["valid"])))
        elif topic == "/estimator":
            if p.get("nis_accel") is not None:
                nis.append(p["nis_accel"])
        else:
            events.append(p["text"])
    wt, wind, valid = np.array(wt), np.array(wind, dtype=float).reshape(-1, 3), np.array(valid, dtype=bool)
    valid_v = np.array(valid_v, dtype=bool)
    resets = sum("reset (divergence)" in e for e in events)
    if not len(wt):  # the estimator never ran: no take-off
        return {"wind_samples": 0, "resets": resets, "events": events, "valid_on_ground": 0}
    k = np.clip(np.searchsorted(t_ph, wt), 0, len(t_ph) - 1) if len(t_ph) else np.zeros(len(wt), int)
    armed_w = armed[k] if len(t_ph) else np.zeros(len(wt), bool)
    air_w = air[k] if len(t_ph) else np.zeros(len(wt), int)
    airborne = armed_w & (air_w == 2) & (height[k] > 1.0 if len(t_ph) else False)
    on_ground = ~armed_w | (air_w == 1)  # disarmed, or the land detector: ON_GROUND
    for contact, detector in windows:  # and from the contact to the land detector's word
        on_ground |= (wt >= contact) & (wt < detector)
    first_air = wt[airborne][0] if airborne.any() else math.inf
    scored = airborne & (wt >= first_air + 15.0)
    horiz_valid = valid & np.isfinite(wind[:, 0])
    vert_valid = valid_v & np.isfinite(wind[:, 2])
    out = {
        "wind_samples": len(wt), "resets": resets,
        "airborne_s": float(np.sum(airborne)) / max(len(wt), 1) * (wt[-1] - wt[0]),
        "valid_on_ground": int(np.sum(horiz_valid & on_ground)),
        "ground_window_s": sum(d - c for c, d in windows),
        "valid_share_air": float(np.mean(horiz_valid[scored])) if scored.any() else math.nan,
        "nis_ratio": float(np.mean(nis)) / 3.0 if nis else math.nan,
        "heading_b": heading_locked(wt[airborne & horiz_valid], wind[airborne & horiz_valid, :2], t_yaw, yaw),
        "mean_ne": np.nanmean(wind[airborne & horiz_valid, :2], axis=0) if (airborne & horiz_valid).any()
        else np.array([np.nan, np.nan]),
        "mean_wz": float(np.nanmean(wind[airborne & vert_valid, 2])) if (airborne & vert_valid).any() else math.nan,
        "vert_share": float(np.mean(vert_valid[airborne])) if airborne.any() else math.nan,
    }
    return out


def flight_config(imported: Path, base_config: Path):
    text = base_config.read_text()
    return batch_flight_config(text, imported), text


def calibrate_from(flights: Path, name: str, base_config: Path, work: Path):
    """The PX4 quad's airframe from one of its flights: imported, replayed with the example config, and
    ``companion calibrate`` (in wind) on the replay's log; the report printed, the file kept in ``work``."""
    log = next((p for p in sorted(flights.glob("px4-quad/*.ulg")) if name in p.name), None)
    if log is None:
        raise SystemExit(f"--calibrate-from {name}: no such PX4 flight under {flights}")
    imported, replayed = work / (log.stem + ".cal.mcap"), work / (log.stem + ".cal.replay.mcap")
    import_log(log, imported)
    cfg, text = flight_config(imported, base_config)
    replay(str(imported), str(replayed), cfg, text, progress=False)
    result, airframe, data = calibrate([str(replayed)], cfg.airframe, cfg.estimator.ukf_config().noise)
    out = work / "airframe-calibrated.toml"
    out.write_text(wind_airframe_toml(airframe, result, log.name))
    print(f"\n## the airframe, calibrated from {log.stem} (`companion calibrate`, in wind): {out}\n")
    for line in wind_report_lines(result, data):
        print(f"    {line}")
    print()
    return load_airframe(out)


def fmt(x, spec=".2f") -> str:
    return "-" if x is None or (isinstance(x, float) and not math.isfinite(x)) else format(x, spec)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--flights", default=str(FLIGHTS))
    ap.add_argument("--config", default=str(ROOT / "companion" / "data" / "px4-quad.toml"))
    ap.add_argument("--calibrate-from", default="log_30",
                    help="the PX4 flight the airframe is calibrated from (default log_30, the longest; 'none': "
                         "the config's airframe)")
    ap.add_argument("--only", default="", help="only the logs whose name holds this")
    ap.add_argument("--out", help="keep the imported and replayed logs here")
    args = ap.parse_args(argv)
    flights = Path(args.flights)
    logs = [p for p in sorted(flights.glob("*/*.ulg")) + sorted(flights.glob("*/*.bin")) if args.only in p.name]
    if not logs:
        print(f"no flight logs under {flights}", file=sys.stderr)
        return 2
    work = Path(args.out) if args.out else Path(tempfile.mkdtemp(prefix="real-flights-"))
    work.mkdir(parents=True, exist_ok=True)
    print(f"# real flights through the service: {platform.machine()}, {platform.python_version()}; "
          f"config {args.config}")
    calibrated = None
    if args.calibrate_from != "none":
        calibrated = calibrate_from(flights, args.calibrate_from, Path(args.config), work)
    print("| flight | airborne s | resets | valid on ground (contact to detector s) | valid horiz. (air, after 15 s) "
          "| NIS/dof | "
          "heading-locked m/s | mean wind N, E | reference N, E | mean w_z | vert. valid |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |")
    t0 = time.monotonic()
    for log in logs:
        imported = work / (log.stem + ".mcap")
        replayed = work / (log.stem + ".replay.mcap")
        try:
            res = import_log(log, imported)
        except ImportError_ as exc:
            print(f"| {log.stem} | not imported: {exc} | | | | | | | | | |")
            continue
        cfg, text = flight_config(imported, Path(args.config))
        if calibrated is not None and log.parent.name == "px4-quad":
            cfg = replace(cfg, airframe=calibrated)
        replay(str(imported), str(replayed), cfg, text, progress=False)
        s = score(imported, replayed)
        ref = next((v for k, v in REFERENCE.items() if k in log.name), None)
        mean = s.get("mean_ne", np.array([np.nan, np.nan]))
        print(f"| {log.stem} | {fmt(s.get('airborne_s'), '.0f')} | {s['resets']} | "
              f"{s.get('valid_on_ground', '-')} ({fmt(s.get('ground_window_s'), '.1f')}) | "
              f"{fmt(s.get('valid_share_air', math.nan) * 100, '.0f')}% | {fmt(s.get('nis_ratio'))} | "
              f"{fmt(s.get('heading_b'))} | {fmt(mean[0], '+.1f')}, {fmt(mean[1], '+.1f')} | "
              f"{f'{ref[0]:+.1f}, {ref[1]:+.1f}' if ref else '-'} | {fmt(s.get('mean_wz'), '+.1f')} | "
              f"{fmt(s.get('vert_share', math.nan) * 100, '.0f')}% |"
              + (f" damage: {res.damage}" if res.damage else ""))
        sys.stdout.flush()
    print(f"\n{len(logs)} logs in {time.monotonic() - t0:.0f} s; logs kept in {work}")
    print("command: python bench/real_flights.py" + (f" --only {args.only}" if args.only else "")
          + (f" --calibrate-from {args.calibrate_from}" if args.calibrate_from != "log_30" else ""))
    return 0


if __name__ == "__main__":
    sys.exit(main())
