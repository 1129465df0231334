"""``companion replay``: a flight log's raw MAVLink frames through the live service's own code.

The frames of ``/mavlink/in`` (read by ``companion.logs.scan``) are fed, in the order they arrived, to the same
ingestion, reorder window and estimator that ``companion run`` uses. The estimator runs on the vehicle clock, so
replaying a log with the config it was flown with reproduces the live estimates exactly (the same
floats). The new log has the same channels as a live log, with the original log times. A live run
sends WIND_COV on a wall-clock timer; a replay sends it at the configured rate of vehicle time.

``smooth`` adds the fixed-interval smoothed wind (``ukf-smoothed``: RTS over the same filter) on
``/wind/smoothed``, each record at the log time of the realtime estimate of the same vehicle time. The
smoother keeps about 5.5 kB per IMU step, so it runs window by window (``WindowedSmoother``): 40 s of
history at most (about 45 MB), however long the log.

The autopilot's own wind of an imported log (``/autopilot/wind``) is carried over as it is, so that
``review`` can set it beside ours.
"""

from __future__ import annotations

import sys
import time
from dataclasses import replace

from companion.logs.reader import read_messages, summary_message_count
from companion.logs.scan import TruncatedLog, topic_messages
from companion.service.app import WindService
from companion.service.config import ServiceConfig
from companion.service.records import wind_payload

SMOOTH_WINDOW_S = 30.0  # vehicle seconds smoothed at a time
SMOOTH_LAG_S = 10.0  # of future data behind the last step of each window, at least (docs/review.md)


def replay(log_path: str, out_path: str, config: ServiceConfig, config_text: str = "", progress=True,
           smooth: bool = False, smooth_window_s: float = SMOOTH_WINDOW_S, smooth_lag_s: float = SMOOTH_LAG_S,
           foxglove: str = "", speed: float = 1.0) -> dict:
    """Replay ``log_path`` into ``out_path``. A log its writer never finished (SIGKILL, power loss) is
    replayed up to its last complete record, and ``truncated`` in the result says where it stopped.
    ``foxglove``: HOST:PORT to serve the replay's channels live on (companion.logs.live), from the first
    client's subscription, at ``speed`` x the log's pace (0: as fast as it goes); a config's own [foxglove]
    listen is not opened by a replay."""
    total = summary_message_count(log_path, "/mavlink/in") if progress else 0
    if config.link.from_parameters and not _read_vehicle_parameters(log_path):
        # its service did not read the vehicle's parameters: neither does the replay (the frames would wait
        # for answers that are not in the log)
        config = replace(config, link=replace(config.link, from_parameters=frozenset()))
    config = replace(config, foxglove=replace(config.foxglove, listen=foxglove))
    clock = [0]
    service = WindService(config, config_text=config_text, log_file=out_path, clock_ns=lambda: clock[0],
                          record_history=smooth)
    pacer = None
    if service.live is not None:
        from companion.logs.live import Pacer, wait_for_client

        wait_for_client(service.live, say=lambda text: print(f"companion replay: {text}", file=sys.stderr))
        pacer = Pacer(speed, service.live.flush)
    period = 1.0 / config.output.wind_cov_rate_hz
    next_out = None
    n = 0
    truncated = ""
    smoother = WindowedSmoother(service, smooth_window_s, smooth_lag_s) if smooth else None
    t0 = time.monotonic()
    last_print = t0
    try:
        for log_time, data in topic_messages(log_path, "/mavlink/in"):
            if pacer is not None:
                pacer.wait(log_time)
            clock[0] = log_time
            service.on_bytes(data)
            n += 1
            if smoother is not None:
                smoother.step()
            est = service.estimator
            if est is not None:
                if next_out is None:
                    next_out = est.t_s
                while est.t_s >= next_out:
                    service.send(service.wind_cov_message())
                    next_out += period
            if progress and time.monotonic() - last_print > 0.5:
                last_print = time.monotonic()
                frac = n / max(total, 1)
                bar = "#" * int(30 * min(frac, 1.0))
                print(f"\rreplay [{bar:30s}] {n} frames", end="", file=sys.stderr, flush=True)
    except TruncatedLog as exc:
        truncated = str(exc)
    except BaseException:
        service.log.close()  # what was replayed so far stays readable
        service.close_live()
        raise
    smoothed = smoother.finish() if smoother is not None else 0
    carried = 0
    if not truncated:  # the autopilot's own wind (an imported log's), for review to set beside ours
        for _, log_ns, payload in read_messages(log_path, ("/autopilot/wind",)):
            service.put("/autopilot/wind", int(log_ns), payload)
            carried += 1
    service.log.close()
    service.close_live()
    elapsed = time.monotonic() - t0
    if progress:
        print(f"\rreplay: {n} frames in {elapsed:.1f} s", file=sys.stderr)
    return {"frames": n, "elapsed_s": elapsed, "out": out_path, "rejections": dict(service.ingest.rejections),
            "smoothed": smoothed, "truncated": truncated, "autopilot_wind": carried,
            "smoother_max_history": smoother.max_history if smoother is not None else 0}


def _read_vehicle_parameters(path: str) -> bool:
    """Whether the service that wrote the log read the vehicle's parameters (its /vehicle/parameters record;
    a log its writer never finished has no summary to count it by, and is scanned)."""
    if summary_message_count(path, "/vehicle/parameters"):
        return True
    if summary_message_count(path, "/mavlink/in"):
        return False  # a finished log without the record
    try:
        return next(topic_messages(path, "/vehicle/parameters"), None) is not None
    except TruncatedLog:
        return False


class WindowedSmoother:
    """The fixed-interval smoother over a replay, window by window, so that a long log's history stays
    bounded: once the filter is ``lag_s`` past the end of a window, the steps of the window are smoothed
    by a backward pass from the filter's present (``WindUKF.smooth_until``), logged on ``/wind/smoothed``
    at the log time of the realtime estimate of the same vehicle time, and forgotten. An estimator that
    ends (a restart, a reboot) and the last one at the end of the log are smoothed whole."""

    def __init__(self, service: WindService, window_s: float = SMOOTH_WINDOW_S, lag_s: float = SMOOTH_LAG_S):
        self.service, self.window_s, self.lag_s = service, window_s, lag_s
        self.finished_done = 0
        self.cut_s: float | None = None
        self.written = 0
        self.max_history = 0  # the most steps held at once

    def step(self) -> None:
        svc = self.service
        while self.finished_done < len(svc.finished_estimators):
            est = svc.finished_estimators[self.finished_done]
            self.finished_done += 1
            self._whole(est)
            self.cut_s = None
        est = svc.estimator
        if est is None:
            return
        self.max_history = max(self.max_history, len(est.history))
        if self.cut_s is None:
            self.cut_s = est.t_s + self.window_s
        elif est.t_s >= self.cut_s + self.lag_s:
            self._write(est.smooth_until(self.cut_s))
            self.cut_s += self.window_s

    def finish(self) -> int:
        self.step()
        if self.service.estimator is not None:
            self._whole(self.service.estimator)
        return self.written

    def _whole(self, est) -> None:
        est.flush()
        self._write(est.smooth())
        est.history.clear()

    def _write(self, smoothed) -> None:
        times = self.service.recorder.wind_log_times  # in the order the estimates were logged, as ``smoothed`` is
        for t, state, P in smoothed:
            while times and times[0][0] < t - 1e-7:
                times.popleft()  # a logged step the smoother does not return (the first sample)
            if not times or abs(times[0][0] - t) > 1e-6:
                continue  # a step the realtime run did not log (the flushed tail)
            _, log_ns = times.popleft()
            self.service.put("/wind/smoothed", int(log_ns), wind_payload(t, state.wind_ned, P[9:12, 9:12], True))
            self.written += 1
