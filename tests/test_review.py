"""companion review: the report of a SITL flight, its figures against the demo's, and a real browser."""

import json
import os
import re
import subprocess
import sys

import numpy as np
import pytest
from extras import INSTALL_COMMAND, have_chromium  # noqa: E402

from companion.analysis.svgplot import line_chart, nice_ticks, thin

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
ENV = {**os.environ, "PYTHONPATH": ROOT, "MAVLINK20": "1"}
CHROMIUM_FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                  "--disable-background-networking", "--disable-component-update", "--disable-sync"]


@pytest.fixture(scope="module")
def report(demo_flight, tmp_path_factory):
    flight = demo_flight
    out = tmp_path_factory.mktemp("review")
    done = subprocess.run([sys.executable, "-m", "companion", "review", *map(str, flight["logs"]), "--truth",
                           str(flight["truth"]), "--out", str(out)], env=ENV, capture_output=True, text=True,
                          timeout=120)
    assert done.returncode == 0, done.stderr[-2000:]
    return out


def test_review_rmse_table_matches_what_the_demo_printed(demo_flight, report):
    flight = demo_flight
    s = json.loads((report / "summary.json").read_text())
    streamed = s["truth"]["streamed_wind_cov"]["rmse"]
    # (the summary writes a figure there is none of, the vertical where it was never claimed, as null)
    assert ["nan" if x is None else f"{x:.3f}" for x in streamed] == [f"{x:.3f}" for x in flight["rmse"]]
    logged = s["truth"]["logged_wind"]["rmse"]  # the demo prints the every-step figure too
    assert [f"{x:.3f}" for x in logged] == [f"{x:.3f}" for x in flight["logged_rmse"]]
    html = (report / "report.html").read_text()
    row = re.search(r"RMSE, streamed WIND_COV, m/s</td>((?:<td>[^<]*</td>){3})", html)
    assert row is not None
    assert re.findall(r"<td>([^<]*)</td>", row.group(1)) == ["n/a" if x != x else f"{x:.3f}" for x in flight["rmse"]]
    # the figures a reader checks first are there, as numbers
    assert s["sensors"]["/imu"]["rate_hz"] == pytest.approx(200.0, rel=0.02)
    assert s["sensors"]["/gps"]["gaps"] == 0
    assert 0.0 <= s["truth"]["logged_wind"]["coverage_2sigma"][0] <= 1.0
    assert s["nis"]["accel"]["samples"] > 100 and s["gps_fixes"]["fused"] > 0
    assert np.isfinite(s["truth"]["logged_wind"]["nees_mean"])


@pytest.mark.skipif(not have_chromium(), reason=f"Debian's chromium is not installed ({INSTALL_COMMAND})")
def test_report_renders_in_headless_chromium_with_every_image_and_no_errors(report, tmp_path):
    done = subprocess.run(["chromium", *CHROMIUM_FLAGS, f"--user-data-dir={tmp_path / 'profile'}",
                           "--enable-logging=stderr", "--v=0", "--virtual-time-budget=10000", "--dump-dom",
                           (report / "report.html").as_uri()], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr[-2000:]
    body = re.search(r"<body([^>]*)>", done.stdout)
    assert body is not None, done.stdout[:500]
    attrs = dict(re.findall(r'data-([a-z-]+)="([^"]*)"', body.group(1)))
    assert int(attrs["images-total"]) >= 12
    assert attrs["images-loaded"] == attrs["images-total"]
    assert attrs["errors"] == "0"
    console = [ln for ln in done.stderr.splitlines() if "CONSOLE" in ln]
    assert console == []


def test_review_without_truth_and_of_a_file_that_is_not_a_log(demo_flight, tmp_path):
    flight = demo_flight
    done = subprocess.run([sys.executable, "-m", "companion", "review", str(flight["logs"][0]), "--out",
                           str(tmp_path / "r")], env=ENV, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr[-2000:]
    s = json.loads((tmp_path / "r" / "summary.json").read_text())
    assert "truth" not in s and s["wind"]["samples"] > 500
    bad = subprocess.run([sys.executable, "-m", "companion", "review", str(flight["truth"]), "--out",
                          str(tmp_path / "bad")], env=ENV, capture_output=True, text=True, timeout=120)
    assert bad.returncode == 2
    assert "no /wind messages" in bad.stderr and "Traceback" not in bad.stderr


def test_nice_ticks_and_thinning_keep_what_matters():
    assert nice_ticks(0.0, 10.0) == [0.0, 2.0, 4.0, 6.0, 8.0, 10.0]
    assert nice_ticks(-0.3, 0.3) == [-0.2, 0.0, 0.2]
    x = np.arange(100_000, dtype=float)
    y = np.zeros_like(x)
    y[54_321] = 9.0  # one spike, as a gap or an outlier
    tx, ty = thin(x, y, 1000)
    assert len(tx) <= 1000 and ty.max() == 9.0 and np.all(np.diff(tx) > 0)
    svg = line_chart([("a", x, y)], "t", "x", "y", hlines=[(3.0, "red", "bound")])
    assert svg.startswith("<svg") and svg.endswith("</svg>") and "bound" in svg


def test_log_info_reports_channels_counts_rates_and_gaps(demo_flight):
    from companion.logs.info import log_info
    from companion.logs.reader import read_messages, stamp_s

    log = str(demo_flight["logs"][0])
    info = log_info(log)
    imu = [(t_ns, stamp_s(p)) for _, t_ns, p in read_messages(log, ("/imu",))]
    assert info["channels"]["/imu"]["messages"] == len(imu)
    # 200 Hz of vehicle time, on the log's clock: at --speed 2 that is 400 Hz if the SITL kept its pace,
    # less on a loaded machine; the pace it kept is in the log (vehicle seconds per log second)
    (ns0, v0), (ns1, v1) = min(imu), max(imu)
    pace = (v1 - v0) / ((ns1 - ns0) * 1e-9)
    assert 0.5 < pace <= 2.2
    assert info["channels"]["/imu"]["rate_hz"] == pytest.approx(200.0 * pace, rel=0.05)
    assert info["duration_s"] > 2.5 and {"software", "config"} <= set(info["metadata"])
    done = subprocess.run([sys.executable, "-m", "companion", "log", "info", log], env=ENV, capture_output=True,
                          text=True, timeout=60)
    assert done.returncode == 0 and "/wind" in done.stdout and "gaps" in done.stdout


def test_the_logged_wind_is_matched_to_the_truth_instant_nearest_it():
    """Log and truth clocks give the same instant in seconds that differ in the last bits: every step
    must still meet its truth instant, whether its float falls just before or just after it."""
    from companion.analysis.review import FlightLog, truth_figures

    truth_t = np.arange(0, 2000) * 0.005
    truth = {"t": truth_t, "wind": np.tile([1.0, 2.0, 0.0], (len(truth_t), 1))}
    wind_t = truth_t + np.where(np.arange(len(truth_t)) % 2, 1e-12, -1e-12)
    log = FlightLog(paths=[], wind_t=wind_t, wind=np.tile([1.1, 2.0, 0.0], (len(wind_t), 1)),
                    wind_cov=np.tile(np.eye(3) * 0.01, (len(wind_t), 1, 1)))
    f = truth_figures(log, truth)
    assert f["samples"] == int(np.sum(wind_t - wind_t[0] >= 1.0))
    assert f["rmse"][0] == pytest.approx(0.1) and f["rmse"][1] == pytest.approx(0.0, abs=1e-12)
