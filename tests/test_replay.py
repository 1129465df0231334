"""companion replay: a live log replayed with the live config reproduces the live estimates exactly."""

import os
import signal
import subprocess
import sys
import time

from _peer import free_port, wait_udp_bound
from _truth import EXACT_CALIBRATION_TOML

from companion.logs.reader import read_messages

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
ENV = {**os.environ, "PYTHONPATH": ROOT, "MAVLINK20": "1"}


def test_replay_reproduces_the_live_wind_estimates_exactly(tmp_path):
    port = free_port()
    cfg = tmp_path / "svc.toml"
    cfg.write_text("[estimator]\nfusion_horizon_s = 0.12\n[airframe.disturbance]\nforce_ned_n = [0.5, 0.8, -1.0]\n"
                   + EXACT_CALIBRATION_TOML)
    svc = subprocess.Popen([sys.executable, "-m", "companion", "run", "--config", str(cfg), "--connect",
                            f"udpin:127.0.0.1:{port}", "--log-dir", str(tmp_path / "live")], env=ENV,
                           stderr=subprocess.PIPE, text=True)
    wait_udp_bound(port, svc)
    subprocess.run([sys.executable, "-m", "sitl_stub", "--connect", f"udpout:127.0.0.1:{port}", "--scenario",
                    "gusty-figure8", "--duration", "8", "--speed", "2"], env=ENV, check=True, capture_output=True)
    time.sleep(0.5)
    svc.send_signal(signal.SIGTERM)
    svc.wait(timeout=20)
    live = sorted((tmp_path / "live").glob("*.mcap"))[0]
    out = tmp_path / "replayed.mcap"
    done = subprocess.run([sys.executable, "-m", "companion", "replay", str(live), "--config", str(cfg), "--out",
                           str(out)], env=ENV, capture_output=True, text=True)
    assert done.returncode == 0, done.stderr[-2000:]

    def winds(path):
        return [(p["timestamp"]["sec"], p["timestamp"]["nsec"], tuple(p["wind_ned_mps"]), tuple(p["covariance"]))
                for _, _, p in read_messages(str(path), ("/wind",))]

    a, b = winds(live), winds(out)
    assert len(a) > 1000
    assert a == b  # the same floats, sample by sample
    topics_live = {t for t, _, _ in read_messages(str(live))}
    topics_replay = {t for t, _, _ in read_messages(str(out))}
    assert {"/mavlink/in", "/mavlink/out", "/imu", "/gps", "/motors", "/wind", "/estimator"} <= topics_replay
    assert topics_replay <= topics_live | {"/health"}


def test_the_topic_scanner_reads_what_the_mcap_library_reads(demo_flight, tmp_path):
    """mcap_scan against the library, on a service log (zstd chunks) and on an uncompressed one."""
    from mcap.reader import make_reader

    from companion.logs.scan import topic_messages
    from companion.logs.writer import JsonMcapWriter, vector_schema

    def library(path, topic):
        with open(path, "rb") as fh:
            return [(m.log_time, m.data) for _, _, m in make_reader(fh).iter_messages(topics=[topic],
                                                                                        log_time_order=False)]

    log = str(demo_flight["logs"][0])
    for topic in ("/mavlink/in", "/wind", "/imu", "/no/such/topic"):
        assert list(topic_messages(log, topic)) == library(log, topic), topic
    assert len(library(log, "/mavlink/in")) > 1000
    plain = str(tmp_path / "plain.mcap")
    w = JsonMcapWriter(plain, compression="none", chunk_size=512)
    w.add_channel("/a", "A", vector_schema("A", {"x": "number"}))
    w.add_channel("/b", "B", vector_schema("B", {"x": "number"}))
    for i in range(200):
        w.write("/a" if i % 3 else "/b", i * 1000, {"x": i})
    w.close()
    assert list(topic_messages(plain, "/b")) == library(plain, "/b") and len(library(plain, "/b")) == 67


def test_replay_of_a_log_cut_short_and_of_a_file_that_is_not_a_log(demo_flight, tmp_path):
    log = demo_flight["logs"][0]
    data = log.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) // 2])  # as a SIGKILL leaves it: no summary, a torn chunk
    out = tmp_path / "replayed.mcap"
    done = subprocess.run([sys.executable, "-m", "companion", "replay", str(cut), "--out", str(out)], env=ENV,
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr[-2000:]
    assert "never finished" in done.stderr and "Traceback" not in done.stderr
    frames = int(done.stdout.split("replayed ")[1].split()[0])
    whole = sum(1 for _ in read_messages(str(log), ("/mavlink/in",)))
    assert 0.2 * whole < frames < whole  # every complete chunk's frames, not the torn one's
    assert sum(1 for _ in read_messages(str(out), ("/mavlink/in",))) == frames  # and the new log is whole
    junk = tmp_path / "junk.mcap"
    junk.write_text("not a log\n")
    done = subprocess.run([sys.executable, "-m", "companion", "replay", str(junk), "--out", str(tmp_path / "j.mcap")],
                          env=ENV, capture_output=True, text=True, timeout=60)
    assert done.returncode == 2 and "not an MCAP file" in done.stderr and "Traceback" not in done.stderr


def test_windowed_smoothing_keeps_a_bounded_history_and_matches_the_whole_log_smoother(demo_flight, tmp_path):
    """--smooth on a long log must not keep every step (5.5 kB each): window by window, the history held
    is the window plus the lag, and the smoothed wind is the whole-log smoother's to within a few cm/s
    (what the steps beyond the lag would still have added)."""
    import numpy as np

    from companion.analysis.replay import replay
    from companion.service.config import ServiceConfig

    log = str(demo_flight["logs"][0])

    def smoothed(window_s, lag_s):
        out = tmp_path / f"smoothed-{window_s}.mcap"
        res = replay(log, str(out), ServiceConfig(), progress=False, smooth=True, smooth_window_s=window_s,
                     smooth_lag_s=lag_s)
        recs = [(t, p["wind_ned_mps"]) for _, t, p in read_messages(str(out), ("/wind/smoothed",))]
        return [t for t, _ in recs], np.array([w for _, w in recs]), res

    t_whole, whole, res_whole = smoothed(1e9, 0.0)
    t_win, win, res_win = smoothed(1.0, 3.0)
    assert len(t_whole) > 1000 and t_win == t_whole  # every step, at the same log times
    assert res_win["smoother_max_history"] <= (1.0 + 3.0) / 0.005 + 10 < res_whole["smoother_max_history"]
    assert np.abs(win - whole).max() < 0.05, np.abs(win - whole).max()  # 0.023 m/s measured
