"""``companion run`` as a process: the service on an asyncio loop until SIGTERM or SIGINT, then a
one-line summary of the run on stderr."""

from __future__ import annotations

import asyncio
import sys
import time

import numpy as np

from companion.estimation.ukf_kernel_api import KERNEL
from companion.service.app import WindService
from companion.service.config import ServiceConfig
from companion.service.stopping import StopSignals


def run_service(config: ServiceConfig, log_dir: str | None, outputs: tuple[str, ...], config_text: str = "",
                signals: StopSignals | None = None) -> int:
    """Run until stopped; 0 on a clean stop. ``signals``: handlers installed earlier in the process (a
    stop asked for during start-up is then honoured); installed here otherwise."""
    signals = signals or StopSignals().install()
    if signals.requested is not None:
        print("companion: stopped during start-up, before the link was opened", file=sys.stderr)
        return 0
    service = WindService(config, log_dir, outputs, config_text)

    async def main() -> None:
        stop = asyncio.Event()
        signals.attach(asyncio.get_running_loop(), stop)
        try:
            await service.run(stop)
        finally:
            signals.detach()

    asyncio.run(main())
    print(summary_line(service), file=sys.stderr)
    return 0


def summary_line(service: WindService) -> str:
    flight, log = service.flight, service.log
    line = f"companion: stopped; {service.frames_in} frames in, {service.outputs.frames_out} out"
    if flight.step_us:
        s, lat = np.array(flight.step_us), np.array(flight.latency_us)
        line += (f"; estimator step median {np.median(s):.0f} us p99 {np.percentile(s, 99):.0f} us "
                 f"({KERNEL.how or 'numpy'} kernel); "
                 f"IMU arrival to estimate median "
                 f"{np.median(lat):.0f} us p99 {np.percentile(lat, 99):.0f} us")
    return (line + f"; process CPU {time.process_time():.2f} s; log records {log.written} written, "
            f"{log.dropped} dropped, queue peak {log.queue_peak}; kernel drops "
            f"{sum(link.stats.kernel_drops for link in service.links)}; rejections {dict(service.ingest.rejections)}; "
            f"log {[str(p) for p in log.files]}")
