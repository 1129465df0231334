"""Fault flights: `sitl-stub` with injected faults flies to `companion run` over UDP, and what the service
streamed is scored against the SITL's truth (shared by tests/faults/test_faults.py)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from _peer import wait_listening
from _truth import EXACT_CALIBRATION_TOML

from companion.analysis.frames import logged_frames
from companion.logs.reader import read_messages

ROOT = Path(__file__).resolve().parents[2]
ENV = {**os.environ, "PYTHONPATH": str(ROOT), "MAVLINK20": "1"}
SERVICE_CONFIG = "[estimator]\nfusion_horizon_s = 0.12\ngps_pos_noise_m = 0.3\ngps_alt_noise_m = 0.5\n" \
                 "[airframe.disturbance]\nforce_ned_n = [0.5, 0.8, -1.0]\n" + EXACT_CALIBRATION_TOML
# "Within its normal error": every axis inside three times the fault-free RMSE of this setting (about
# 0.3 / 0.3 / 0.5 m/s, docs/estimator.md, realistic block), held for 2 s of vehicle time.
NORMAL_ERROR_MPS = np.array([1.0, 1.0, 1.5])
HOLD_S = 2.0


@dataclass
class Flight:
    returncode: int
    stderr: str
    wind_t: np.ndarray  # sim time (s) at which the service sent each WIND_COV
    wind: np.ndarray  # (n, 3), NaN where the service said "not valid"
    error: np.ndarray  # (n, 3) against the truth at the time the estimate describes (its time_usec)
    heartbeat_t: np.ndarray  # sim time at which each HEARTBEAT was sent
    heartbeat_status: np.ndarray
    events: list[str] = field(default_factory=list)
    rejections: dict = field(default_factory=dict)
    logs: list[Path] = field(default_factory=list)
    sim_time_of: object = None  # wall-clock ns (the log's clock) -> sim time
    wind_ns: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))  # log (wall) time of each WIND_COV
    imu_ns: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))  # log time of each IMU sample

    def imu_gaps(self, min_s: float) -> list[tuple[int, int]]:
        """(last sample before, first after) in log ns, for every wall-clock gap longer than min_s."""
        d = np.diff(self.imu_ns)
        return [(int(self.imu_ns[i]), int(self.imu_ns[i + 1])) for i in np.flatnonzero(d > min_s * 1e9)]

    def invalid_share(self, start_s: float, end_s: float) -> float:
        m = (self.wind_t >= start_s) & (self.wind_t < end_s)
        return float(np.mean(np.isnan(self.wind[m, 0]))) if m.any() else float("nan")

    def recovery_s(self, fault_end_s: float) -> float:
        """Vehicle seconds after the fault's end until the wind is valid and within the normal error for
        HOLD_S; inf if it never is."""
        # the vertical where it is claimed (streamed): on these flights the thrust is from the outputs and the
        # vertical is never claimed (service.config.vertical_observability), so the horizontal decides
        within = (np.abs(self.error) <= NORMAL_ERROR_MPS) | (np.isnan(self.error) & (np.arange(3) == 2))
        ok = np.all(within, axis=1) & ~np.isnan(self.wind[:, 0])
        idx = np.flatnonzero(self.wind_t >= fault_end_s)
        for i in idx:
            window = (self.wind_t >= self.wind_t[i]) & (self.wind_t <= self.wind_t[i] + HOLD_S)
            if self.wind_t[window][-1] - self.wind_t[i] >= 0.9 * HOLD_S and ok[window].all():
                return float(self.wind_t[i] - fault_end_s)
        return float("inf")


def free_udp_port() -> int:
    import socket

    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def start_service(tmp: Path, connect: str) -> subprocess.Popen:
    """`companion run` with SERVICE_CONFIG on ``connect``, logging into tmp/logs; returned once it listens."""
    cfg = tmp / "service.toml"
    cfg.write_text(SERVICE_CONFIG)
    svc = subprocess.Popen([sys.executable, "-m", "companion", "run", "--config", str(cfg), "--connect", connect,
                            "--log-dir", str(tmp / "logs")], env=ENV, stderr=subprocess.PIPE, text=True)
    wait_listening(connect, svc)
    return svc


def fly(tmp: Path, faults: list[str], duration_s: float, speed: float, scenario: str = "case3",
        restart_sitl_at_s: float | None = None) -> Flight:
    """One flight with the given ``--fault`` specs; with ``restart_sitl_at_s`` the SITL is stopped at
    that vehicle time and a new one (a new boot, the same scenario) takes over."""
    port = free_udp_port()
    svc = start_service(tmp, f"udpin:127.0.0.1:{port}")
    truths = []
    legs = [(duration_s, 0)] if restart_sitl_at_s is None else [(restart_sitl_at_s, 0),
                                                                (duration_s - restart_sitl_at_s, 1)]
    for leg_duration, k in legs:
        truth = tmp / f"truth-{k}.mcap"
        cmd = [sys.executable, "-m", "sitl_stub", "--connect", f"udpout:127.0.0.1:{port}", "--scenario", scenario,
               "--duration", str(leg_duration), "--speed", str(speed), "--truth", str(truth), "--seed", str(k)]
        for f in faults if k == 0 else []:
            cmd += ["--fault", f]
        subprocess.run(cmd, env=ENV, check=True, capture_output=True, timeout=600)
        truths.append((truth, 0.0 if k == 0 else restart_sitl_at_s))
    time.sleep(0.5)
    svc.send_signal(signal.SIGTERM)
    _, stderr = svc.communicate(timeout=60)
    logs = sorted((tmp / "logs").glob("*.mcap"))
    return _score(svc.returncode, stderr, logs, truths, speed)


def _truth_epochs(truths):
    """[(boot_us array, sim time array, wind array)] per boot of the vehicle, in order."""
    epochs = []
    for path, t_offset in truths:
        boot, t, wind = [], [], []
        for _, _, r in read_messages(str(path), ("/truth/state",)):
            if boot and r["boot_us"] < boot[-1]:
                epochs.append((np.array(boot), np.array(t), np.array(wind)))
                boot, t, wind = [], [], []
            boot.append(r["boot_us"])
            t.append(r["t_s"] + t_offset)
            wind.append(r["wind_ned"])
        epochs.append((np.array(boot), np.array(t), np.array(wind)))
    return epochs


def _imu_arrivals(logs):
    """(log ns, boot s) of every HIGHRES_IMU frame as it arrived (``/mavlink/in``): the ``/imu`` records
    are logged when the reorder window releases a sample, which for the last one before an outage is
    after the outage."""
    for t_ns, m in logged_frames(logs):
        if m.get_type() == "HIGHRES_IMU":
            yield t_ns, m.time_usec * 1e-6


def _sim_clock(logs, epochs, speed):
    """(clock, the log times of the IMU samples). The clock maps log time (ns) -> sim time: between two IMU
    samples logged (the link gone between them, say), the line through them, at the pace the SITL really
    kept (on a loaded machine it falls short of ``speed``, and a gap measured at ``speed`` would put the
    service's outputs of the outage seconds later than they were); after the last, ``speed``."""
    log_ns, sim_t = [], []
    epoch, last = 0, -1.0
    for t_ns, boot_s in _imu_arrivals(logs):
        if boot_s + 1.0 < last and epoch + 1 < len(epochs):
            epoch += 1
        last = boot_s
        boot, t, _ = epochs[epoch]
        k = int(np.clip(np.searchsorted(boot, boot_s * 1e6 - 1.0), 0, len(boot) - 1))
        if abs(int(boot[k]) - boot_s * 1e6) > 1.0:
            continue  # not one of the SITL's samples (an injected frame)
        log_ns.append(t_ns)
        sim_t.append(float(t[k]))
    log_ns, sim_t = np.array(log_ns, dtype=np.int64), np.array(sim_t)

    def clock(t_ns: int) -> float:
        i = int(np.searchsorted(log_ns, t_ns, side="right")) - 1
        if i < 0:
            return float("nan")
        pace = speed
        if i + 1 < len(log_ns) and log_ns[i + 1] > log_ns[i] and sim_t[i + 1] > sim_t[i]:
            pace = (sim_t[i + 1] - sim_t[i]) / ((log_ns[i + 1] - log_ns[i]) * 1e-9)
        return float(sim_t[i] + pace * (t_ns - log_ns[i]) * 1e-9)

    return clock, log_ns


def _score(returncode, stderr, logs, truths, speed) -> Flight:
    epochs = _truth_epochs(truths)
    clock, imu_ns = _sim_clock(logs, epochs, speed)
    wind_t, wind_ns, wind, err, hb_t, hb_s = [], [], [], [], [], []
    epoch, last_us = 0, -1
    for t_ns, m in logged_frames(logs, "/mavlink/out"):
        if m.get_type() == "HEARTBEAT":
            hb_t.append(clock(t_ns))
            hb_s.append(m.system_status)
        if m.get_type() != "WIND_COV":
            continue
        if m.time_usec + 1_000_000 < last_us and epoch + 1 < len(epochs):
            epoch += 1  # the vehicle rebooted: its boot clock restarted
        last_us = m.time_usec
        boot, t, w = epochs[epoch]
        k = int(np.clip(np.searchsorted(boot, m.time_usec), 0, len(boot) - 1))
        if abs(int(boot[k]) - int(m.time_usec)) > 2500:
            continue
        wind_t.append(clock(t_ns))
        wind_ns.append(t_ns)
        wind.append([m.wind_x, m.wind_y, m.wind_z])
        err.append(np.array([m.wind_x, m.wind_y, m.wind_z]) - w[k])
    events, rejections = [], {}
    for path in logs:
        for topic, _, p in read_messages(str(path), ("/events", "/health")):
            if topic == "/events":
                events.append(p["text"])
            else:
                rejections = p["rejections"]
    return Flight(returncode, stderr, np.array(wind_t), np.array(wind).reshape(-1, 3), np.array(err).reshape(-1, 3),
                  np.array(hb_t), np.array(hb_s), events, rejections, logs, clock, np.array(wind_ns, dtype=np.int64),
                  imu_ns)
