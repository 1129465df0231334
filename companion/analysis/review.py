"""``companion review``: one self-contained HTML report and a summary.json from a service log.

The report shows the wind with its 2-sigma bands, the horizontal speed and the direction it comes from
(meteorological convention), the track, sensor rates and gaps, innovations and NIS against their
chi-square bounds, rejections by reason, the filter's step time and the events. With a SITL truth
file it adds the error per axis, RMSE and NEES, and the share of time the truth is inside 2 sigma.
summary.json holds the same figures as numbers. Charts are SVG (companion.svgplot) embedded as data
URIs: the file opens anywhere, with no network.
"""

from __future__ import annotations

import html
import json
import math
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from companion import __version__
from companion.analysis.scoring import score, truth_wind
from companion.analysis.svgplot import PALETTE, bar_chart, data_uri, line_chart, track_chart
from companion.estimation.chi2 import chi2_quantile
from companion.logs.info import GAP_FACTOR, interval_stats
from companion.logs.reader import read_messages, read_metadata, stamp_s
from companion.model.geo import wind_from_direction_deg

SENSORS = ("/imu", "/gps", "/motors")
NIS_PROBABILITY = 0.95


@dataclass
class FlightLog:
    """The channels of one or more service log files, as arrays on the vehicle clock (s)."""

    paths: list[str]
    wind_t: np.ndarray = field(default_factory=lambda: np.zeros(0))
    wind: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    wind_cov: np.ndarray = field(default_factory=lambda: np.zeros((0, 3, 3)))
    wind_valid: np.ndarray = field(default_factory=lambda: np.zeros(0, bool))
    wind_valid_vertical: np.ndarray = field(default_factory=lambda: np.zeros(0, bool))
    est_t: np.ndarray = field(default_factory=lambda: np.zeros(0))
    pos_ned: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    nis_accel: np.ndarray = field(default_factory=lambda: np.zeros(0))
    innov_accel: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    step_us: np.ndarray = field(default_factory=lambda: np.zeros(0))
    gps_innov_t: np.ndarray = field(default_factory=lambda: np.zeros(0))
    gps_innov: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    gps_nis: np.ndarray = field(default_factory=lambda: np.zeros(0))
    gps_fused: np.ndarray = field(default_factory=lambda: np.zeros(0, bool))
    sensor_t: dict[str, np.ndarray] = field(default_factory=dict)
    gps_geo: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    health: dict = field(default_factory=dict)
    events: list[tuple[float, int, str]] = field(default_factory=list)
    metadata: dict = field(default_factory=dict)
    autopilot_wind_t: np.ndarray = field(default_factory=lambda: np.zeros(0))
    autopilot_wind: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))  # the autopilot's own, NED
    autopilot_wind_source: str = ""
    start_log_ns: int | None = None  # the log time of the first /wind record (UTC ns for a live log)

    @classmethod
    def read(cls, paths: list[str]) -> FlightLog:
        cols: dict[str, list] = defaultdict(list)
        sensors: dict[str, list] = defaultdict(list)
        log = cls([str(p) for p in paths])
        for path in paths:
            for topic, log_ns, p in read_messages(str(path), ("/wind", "/estimator", "/innovation/gps", "/health",
                                                              "/events", "/autopilot/wind", *SENSORS)):
                if topic == "/wind":
                    if log.start_log_ns is None:
                        log.start_log_ns = int(log_ns)
                    cols["wind_t"].append(stamp_s(p))
                    cols["wind"].append(p["wind_ned_mps"])
                    cols["wind_cov"].append(p["covariance"])
                    cols["wind_valid"].append(p["valid"])
                    cols["wind_valid_vertical"].append(p.get("valid_vertical", p["valid"]))
                elif topic == "/estimator":
                    cols["est_t"].append(stamp_s(p))
                    cols["pos_ned"].append(p["pos_ned_m"])
                    cols["nis_accel"].append(p["nis_accel"])
                    cols["innov_accel"].append(p.get("innovation_accel_mps2", [math.nan] * 3))
                    cols["step_us"].append(p["step_us"])
                elif topic == "/innovation/gps":
                    cols["gps_innov_t"].append(stamp_s(p))
                    cols["gps_innov"].append(p["innovation_ned_m"])
                    cols["gps_nis"].append(p["nis"])
                    cols["gps_fused"].append(p["fused"])
                elif topic == "/health":
                    log.health = p
                elif topic == "/events":
                    log.events.append((stamp_s(p), p["severity"], p["text"]))
                elif topic == "/autopilot/wind":
                    cols["autopilot_wind_t"].append(stamp_s(p))
                    cols["autopilot_wind"].append([math.nan if v is None else v for v in p["wind_ned_mps"]])
                    log.autopilot_wind_source = p.get("source", "autopilot")
                else:
                    sensors[topic].append(stamp_s(p))
                    if topic == "/gps":
                        cols["gps_geo"].append([p["latitude"], p["longitude"], p["altitude"]])
        shapes = {"wind": (-1, 3), "wind_cov": (-1, 3, 3), "pos_ned": (-1, 3), "innov_accel": (-1, 3),
                  "autopilot_wind": (-1, 3),
                  "gps_innov": (-1, 3), "gps_geo": (-1, 3)}
        for name, values in cols.items():
            dtype = bool if name in ("wind_valid", "wind_valid_vertical", "gps_fused") else float
            arr = np.array(values, dtype=dtype)
            setattr(log, name, arr.reshape(shapes[name]) if name in shapes else arr)
        log.sensor_t = {k: np.array(v) for k, v in sensors.items()}
        log.metadata = read_metadata(paths[0])
        return log


def truth_series(truth_path: str) -> dict:
    """The SITL truth's wind as arrays on the vehicle clock: t (s) and wind (n, 3)."""
    by_boot_us = truth_wind(Path(truth_path))
    boot_us = sorted(by_boot_us)
    return {"t": np.array(boot_us) * 1e-6, "wind": np.array([by_boot_us[k] for k in boot_us]).reshape(-1, 3)}


def truth_figures(log: FlightLog, truth: dict, skip_s: float = 1.0) -> dict:
    """Error of the logged wind (every estimator step) against the truth at the same vehicle time."""
    if len(log.wind_t) == 0 or len(truth["t"]) == 0:
        return {}
    # the first truth instant no more than 2.5 ms before: the one within 2.5 ms, if any (the two clocks'
    # seconds differ in the last bits, so the first instant at or after would often be the next step)
    idx = np.clip(np.searchsorted(truth["t"], log.wind_t - 2.5e-3), 0, len(truth["t"]) - 1)
    near = np.abs(truth["t"][idx] - log.wind_t) <= 2.5e-3
    keep = near & (log.wind_t - log.wind_t[0] >= skip_s) & np.all(np.isfinite(log.wind), axis=1)
    err = log.wind[keep] - truth["wind"][idx[keep]]
    cov = log.wind_cov[keep]
    sd = np.sqrt(np.maximum(np.einsum("nii->ni", cov), 0.0))
    nees = np.einsum("ni,nij,nj->n", err, np.linalg.inv(cov), err)
    # beside the figures over every step, the same where the service vouched for the wind: the horizontal where
    # valid, the vertical where valid_vertical (issue 37, point 8: a score only where valid flatters)
    n = len(log.wind_t)
    h = log.wind_valid[keep] if len(log.wind_valid) == n else np.zeros(int(keep.sum()), bool)
    v = h & (log.wind_valid_vertical[keep] if len(log.wind_valid_vertical) == n else False)
    hit = np.abs(err) <= 2 * sd
    rmse_valid = [float(np.sqrt(np.mean(err[h, i] ** 2))) if h.any() else math.nan for i in (0, 1)]
    rmse_valid.append(float(np.sqrt(np.mean(err[v, 2] ** 2))) if v.any() else math.nan)
    cover_valid = [float(hit[h, i].mean()) if h.any() else math.nan for i in (0, 1)]
    cover_valid.append(float(hit[v, 2].mean()) if v.any() else math.nan)
    return {"samples": int(keep.sum()), "rmse": np.sqrt(np.mean(err**2, axis=0)).tolist(),
            "valid_share": float(h.mean()), "valid_vertical_share": float(v.mean()),
            "rmse_valid": rmse_valid, "coverage_2sigma_valid": cover_valid,
            "mean_error": err.mean(axis=0).tolist(), "nees_mean": float(nees.mean()),
            "nees_band_95": [chi2_quantile(0.025, 3), chi2_quantile(0.975, 3)],
            "coverage_2sigma": np.mean(hit, axis=0).tolist(),
            "_t": log.wind_t[keep], "_err": err, "_sd": sd, "_truth_wind": truth["wind"][idx[keep]]}


def summarise(log: FlightLog, truth_path: str | None = None) -> dict:
    t0 = float(log.wind_t[0]) if len(log.wind_t) else 0.0
    t1 = float(log.wind_t[-1]) if len(log.wind_t) else 0.0
    w = log.wind
    valid = log.wind_valid
    horiz = np.hypot(w[:, 0], w[:, 1]) if len(w) else np.zeros(0)
    s: dict = {"software": f"companion-wind {__version__}", "logs": log.paths, "duration_s": t1 - t0,
               "start_log_ns": log.start_log_ns,
               "wind": {}, "sensors": {k: interval_stats(log.sensor_t.get(k, np.zeros(0))) for k in SENSORS}}
    if len(w):
        wv = w[valid] if valid.any() else w
        mean = wv.mean(axis=0)
        # the vertical's mean over the samples that vouch for the vertical (it may be unobservable while the
        # horizontal is valid: there it is no figure at all)
        vv = log.wind_valid_vertical
        mean[2] = float(w[vv, 2].mean()) if vv.any() else math.nan
        s["wind"] = {"samples": int(len(w)), "valid_share": float(valid.mean()),
                     "valid_vertical_share": float(vv.mean()), "mean_ned_mps": mean.tolist(),
                     "mean_speed_horizontal_mps": float(np.hypot(mean[0], mean[1])),
                     "mean_direction_from_deg": wind_from_direction_deg(mean),
                     "max_speed_horizontal_mps": float(np.nanmax(horiz)),
                     # the gustiness: the spread of the valid horizontal speed over the flight
                     "gust_std_horizontal_mps": float(np.std(horiz[valid])) if valid.any() else math.nan,
                     "final_sigma_ned_mps": np.sqrt(np.diag(log.wind_cov[-1])).tolist()}
    nis_bound = chi2_quantile(NIS_PROBABILITY, 3)
    s["nis"] = {"bound_95": nis_bound}
    for name, v in (("accel", log.nis_accel), ("gps", log.gps_nis)):
        v = v[np.isfinite(v)]
        s["nis"][name] = {"samples": int(v.size), "mean": float(v.mean()) if v.size else math.nan,
                          "share_above_bound_95": float(np.mean(v > nis_bound)) if v.size else math.nan}
    s["gps_fixes"] = {"looked_at": int(len(log.gps_fused)), "fused": int(log.gps_fused.sum())}
    st = log.step_us
    s["step_us"] = {"median": float(np.median(st)), "p99": float(np.percentile(st, 99)),
                    "max": float(st.max())} if len(st) else {}
    s["rejections"] = dict(log.health.get("rejections", {}))
    s["estimator_counters"] = dict(log.health.get("estimator", {}))
    s["log_dropped"] = log.health.get("log_dropped", 0)
    s["events"] = [{"t_s": t, "severity": sev, "text": text} for t, sev, text in log.events]
    if truth_path:
        streamed = score([Path(p) for p in log.paths], Path(truth_path))
        logged = truth_figures(log, truth_series(truth_path))
        s["truth"] = {"file": truth_path, "streamed_wind_cov": streamed,
                      "logged_wind": {k: v for k, v in logged.items() if not k.startswith("_")}}
        s["_truth_series"] = logged
    return s


def _img(svg: str, alt: str) -> str:
    return f'<img alt="{html.escape(alt)}" src="{data_uri(svg)}">'


def _table(header: list[str], rows: list[list]) -> str:
    head = "".join(f"<th>{html.escape(str(h))}</th>" for h in header)
    body = "".join("<tr>" + "".join(f"<td>{html.escape(_cell(c))}</td>" for c in r) + "</tr>" for r in rows)
    return f"<table><tr>{head}</tr>{body}</table>"


def _cell(v) -> str:
    if isinstance(v, float):
        return "n/a" if not math.isfinite(v) else f"{v:.3f}" if abs(v) < 1000 else f"{v:.0f}"
    return str(v)


def charts(log: FlightLog, s: dict) -> list[tuple[str, str, str]]:
    """(section, alt text, svg) for every chart of the report."""
    out = []
    t0 = log.wind_t[0] if len(log.wind_t) else 0.0
    tw = log.wind_t - t0
    truth = s.get("_truth_series") or {}
    for i, axis in enumerate("NED"):
        sd = np.sqrt(np.maximum(log.wind_cov[:, i, i], 0.0))
        series = [(f"wind {axis}", tw, log.wind[:, i], PALETTE[0])]
        if truth:
            series.append(("truth", truth["_t"] - t0, truth["_truth_wind"][:, i], "#000000"))
        if len(log.autopilot_wind_t) and np.any(np.isfinite(log.autopilot_wind[:, i])):
            series.append((log.autopilot_wind_source or "autopilot", log.autopilot_wind_t - t0,
                           log.autopilot_wind[:, i], "#d62728"))
        out.append(("wind", f"wind {axis}", line_chart(
            series, f"Wind {axis} with its 2-sigma band", "vehicle time, s", "m/s",
            bands=[(tw, log.wind[:, i] - 2 * sd, log.wind[:, i] + 2 * sd, PALETTE[0])])))
    horiz = np.hypot(log.wind[:, 0], log.wind[:, 1])
    out.append(("wind", "horizontal wind speed", line_chart(
        [("speed", tw, horiz)], "Horizontal wind speed", "vehicle time, s", "m/s")))
    direction = (np.degrees(np.arctan2(-log.wind[:, 1], -log.wind[:, 0])) + 360.0) % 360.0
    direction[1:][np.abs(np.diff(direction)) > 180.0] = np.nan  # no line across the 0/360 wrap
    out.append(("wind", "wind direction", line_chart(
        [("from", tw, direction)], "Direction the wind comes from (meteorological, clockwise from north)",
        "vehicle time, s", "deg", ylim=(0.0, 360.0))))
    if len(log.pos_ned):
        out.append(("track", "flight track", track_chart(log.pos_ned[:, 1], log.pos_ned[:, 0],
                                                         "Flight track (estimator position)")))
    sensor_series = []
    for k, name in zip(SENSORS, ("IMU", "GPS", "motors"), strict=True):
        t = log.sensor_t.get(k, np.zeros(0))
        if len(t) > 1:
            sensor_series.append((name, t[1:] - t0, np.diff(t) * 1e3))
    if sensor_series:
        out.append(("sensors", "sample intervals", line_chart(sensor_series, "Sensor sample intervals",
                                                              "vehicle time, s", "ms")))
    bound = s["nis"]["bound_95"]
    te = log.est_t - t0
    if len(te):
        out.append(("innovations", "accelerometer innovations", line_chart(
            [(f"{a}", te, log.innov_accel[:, i]) for i, a in enumerate("xyz")],
            "Accelerometer innovation (measured - predicted specific force), body", "vehicle time, s", "m/s^2")))
        out.append(("innovations", "accelerometer NIS", line_chart(
            [("NIS accel", te, log.nis_accel)], "Accelerometer NIS (3 dof)", "vehicle time, s", "NIS",
            hlines=[(bound, PALETTE[1], "chi-square 95%"), (3.0, PALETTE[2], "expected 3")])))
    if len(log.gps_innov_t):
        tg = log.gps_innov_t - t0
        out.append(("innovations", "GPS innovations", line_chart(
            [(f"{a}", tg, log.gps_innov[:, i]) for i, a in enumerate("NED")],
            "GPS position innovation (fix - predicted)", "vehicle time, s", "m")))
        out.append(("innovations", "GPS NIS", line_chart(
            [("NIS GPS", tg, log.gps_nis)], "GPS NIS (3 dof)", "vehicle time, s", "NIS",
            hlines=[(bound, PALETTE[1], "chi-square 95%"), (3.0, PALETTE[2], "expected 3")])))
    counts = {**{f"ingest: {k}": v for k, v in s["rejections"].items()},
              **{f"filter: {k}": v for k, v in s["estimator_counters"].items()}}
    if counts:
        out.append(("rejections", "rejections by reason", bar_chart(list(counts), list(counts.values()),
                                                                    "Rejections and filter events by reason",
                                                                    "count")))
    if len(log.step_us):
        out.append(("timing", "filter step time", line_chart(
            [("step", te, log.step_us)], "Filter step time (predict + IMU update)", "vehicle time, s", "us")))
    if truth:
        tt = truth["_t"] - t0
        out.append(("truth", "wind error", line_chart(
            [(f"{a}", tt, truth["_err"][:, i]) for i, a in enumerate("NED")],
            "Wind error against the truth (estimate - truth)", "vehicle time, s", "m/s")))
    return out


_CSS = """body{font-family:sans-serif;max-width:980px;margin:1em auto;color:#222}
h1{font-size:1.4em}h2{font-size:1.15em;margin-top:1.6em;border-bottom:1px solid #ccc}
table{border-collapse:collapse;margin:.5em 0}td,th{border:1px solid #ccc;padding:3px 8px;text-align:right}
th{background:#f3f3f3}img{display:block;margin:.4em 0;max-width:100%}.note{color:#555;font-size:.9em}"""


# A self-check a browser test (or a curious reader) can read off <body>: how many images there are, how
# many decoded, and how many errors (script or resource) the page raised (the fleet page has it too).
_SELF_CHECK_HEAD = "window.reportErrors=0;window.addEventListener('error',function(){window.reportErrors++},true);"
_SELF_CHECK_END = ("window.addEventListener('load',function(){var im=Array.prototype.slice.call(document.images);"
                   "var b=document.body.dataset;b.imagesTotal=im.length;b.imagesLoaded=im.filter(function(i){"
                   "return i.complete&&i.naturalWidth>0}).length;b.errors=window.reportErrors;});")


def render_html(s: dict, chart_list) -> str:
    w = s["wind"]
    parts = [f"<!DOCTYPE html><html lang='en'><head><meta charset='utf-8'><title>Wind report</title>"
             f"<style>{_CSS}</style><script>{_SELF_CHECK_HEAD}</script></head><body>",
             f"<h1>Wind report: {html.escape(', '.join(Path(p).name for p in s['logs']))}</h1>",
             f"<p class='note'>{html.escape(s['software'])}; {s['duration_s']:.1f} s of estimates.</p>"]
    if w:
        parts.append("<h2>Wind</h2>" + _table(
            ["", "N", "E", "D"],
            [["mean, m/s", *w["mean_ned_mps"]], ["final 1-sigma, m/s", *w["final_sigma_ned_mps"]]]))
        parts.append(f"<p>Mean horizontal wind {w['mean_speed_horizontal_mps']:.2f} m/s from "
                     f"{w['mean_direction_from_deg']:.0f} deg (meteorological: the direction it comes from); "
                     f"strongest {w['max_speed_horizontal_mps']:.2f} m/s. The estimate was flagged valid "
                     f"{100 * w['valid_share']:.1f}% of the time.</p>")
    sections = {"wind": "Wind and its 2-sigma bands", "track": "Track", "sensors": "Sensor rates and gaps",
                "innovations": "Innovations and NIS", "rejections": "Rejections", "timing": "Filter step time",
                "truth": "Against the SITL truth"}
    for key, title in sections.items():
        items = [c for c in chart_list if c[0] == key]
        extra = ""
        if key == "sensors":
            extra = _table(["channel", "samples", "rate, Hz", "median interval, ms", "gaps", "longest interval, ms"],
                           [[k, v["samples"], v["rate_hz"], v["median_interval_ms"], v["gaps"],
                             v["max_interval_ms"]] for k, v in s["sensors"].items()])
            extra += (f"<p class='note'>A gap is an interval over {GAP_FACTOR:g} times the channel's median "
                      f"interval.</p>")
        elif key == "innovations":
            n = s["nis"]
            extra = _table(["sensor", "samples", "mean NIS (3 expected)", "share above the 95% bound"],
                           [[k, n[k]["samples"], n[k]["mean"], n[k]["share_above_bound_95"]]
                            for k in ("accel", "gps")])
            extra += f"<p>GPS fixes: {s['gps_fixes']['fused']} fused of {s['gps_fixes']['looked_at']}.</p>"
        elif key == "rejections":
            rows = [[f"ingest: {k}", v] for k, v in s["rejections"].items()] + \
                   [[f"filter: {k}", v] for k, v in s["estimator_counters"].items()]
            extra = _table(["reason", "count"], rows) if rows else "<p>No rejections.</p>"
            extra += f"<p>Log records dropped: {s['log_dropped']}.</p>"
        elif key == "timing" and s["step_us"]:
            st = s["step_us"]
            extra = _table(["median, us", "p99, us", "max, us"], [[st["median"], st["p99"], st["max"]]])
        elif key == "truth":
            if "truth" not in s:
                continue
            tr = s["truth"]
            sw, lw = tr["streamed_wind_cov"], tr["logged_wind"]
            extra = _table(["", "N", "E", "D"], [
                ["RMSE, streamed WIND_COV, m/s", *sw["rmse"]],
                ["RMSE, logged estimate, m/s", *lw.get("rmse", [math.nan] * 3)],
                ["inside 2 sigma", *lw.get("coverage_2sigma", [math.nan] * 3)]])
            lo, hi = lw.get("nees_band_95", [math.nan, math.nan])
            extra += (f"<p>Wind NEES (3 dof, 3 is consistent): {lw.get('nees_mean', math.nan):.2f}; a single "
                      f"sample's 95% band is [{lo:.2f}, {hi:.2f}]. {sw['scored']} WIND_COV messages scored "
                      f"after the first second, as <code>companion demo</code> scores them.</p>")
        if not items and not extra:
            continue
        parts.append(f"<h2>{title}</h2>" + extra + "".join(_img(svg, alt) for _, alt, svg in items))
    parts.append("<h2>Events</h2>" + (_table(["vehicle time, s", "severity", "text"],
                                             [[e["t_s"], e["severity"], e["text"]] for e in s["events"]])
                                      if s["events"] else "<p>None.</p>"))
    parts.append(f"<script>{_SELF_CHECK_END}</script></body></html>")
    return "\n".join(parts)


def review(log_paths: list[str], out_dir: str, truth_path: str | None = None) -> dict:
    return review_log(FlightLog.read(log_paths), out_dir, truth_path)


def review_log(log: FlightLog, out_dir: str, truth_path: str | None = None) -> dict:
    """``review`` of a log already read (the batch reads it for its own figures too)."""
    if len(log.wind_t) == 0:
        raise ValueError(f"{', '.join(log.paths)}: no /wind messages: is this a companion log?")
    s = summarise(log, truth_path)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    (out / "report.html").write_text(render_html(s, charts(log, s)))
    public = {k: v for k, v in s.items() if not k.startswith("_")}
    (out / "summary.json").write_text(json.dumps(_plain(public), indent=2, allow_nan=False))
    return public


def _plain(o):
    """JSON-safe: numpy scalars as numbers, NaN and infinities as null."""
    if isinstance(o, dict):
        return {str(k): _plain(v) for k, v in o.items()}
    if isinstance(o, list | tuple):
        return [_plain(v) for v in o]
    if isinstance(o, np.generic):
        o = o.item()
    if isinstance(o, float) and not math.isfinite(o):
        return None
    return o
