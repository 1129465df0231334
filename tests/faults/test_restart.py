"""A service killed mid-flight and restarted as its systemd unit restarts it (issue 25, point 13).

This machine has no systemd as PID 1, so the test plays the supervisor from the shipped unit itself:
its ``Restart=`` must restart a process killed by a signal (``on-failure`` or ``always``), and the new
process starts ``RestartSec=`` after the old one died, with the unit's command line (``companion run`` on
the same link and log directory). The SITL flies case 3 in real time over UDP from take-off to the end;
the service is SIGKILLed in the air, restarted, joins the flying vehicle (service.phase: armed from its
first HEARTBEAT, the rotors carrying the weight) and must stream valid wind again within 5 s of its
restart (the time from the kill, RestartSec more, is printed).
"""

from __future__ import annotations

import configparser
import math
import signal
import subprocess
import sys
import time
from pathlib import Path

from flights import ENV, ROOT, free_udp_port, start_service

from companion.analysis.frames import logged_frames
from companion.logs.recovery import recover

UNIT = ROOT / "systemd" / "companion-wind.service"
BACK_WITHIN_S = 5.0


def unit_restart() -> tuple[str, float]:
    """(Restart=, RestartSec= in s) of the shipped unit."""
    unit = configparser.ConfigParser(strict=False, interpolation=None)
    unit.optionxform = str
    unit.read_string(UNIT.read_text())
    service = unit["Service"]
    return service.get("Restart", "no"), float(service.get("RestartSec", "0.1").rstrip("s"))


def test_a_service_killed_in_flight_is_back_with_valid_wind_within_5_s(tmp_path):
    restart, restart_s = unit_restart()
    assert restart in ("on-failure", "always", "on-abnormal"), restart  # a SIGKILL is restarted
    port = free_udp_port()
    first = start_service(tmp_path, f"udpin:127.0.0.1:{port}")
    sitl = subprocess.Popen([sys.executable, "-m", "sitl_stub", "--connect", f"udpout:127.0.0.1:{port}",
                             "--scenario", "case3", "--duration", "24", "--speed", "1"], env=ENV,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    second = None
    try:
        time.sleep(10.0)  # in the air, the wind valid
        first.send_signal(signal.SIGKILL)
        first.wait(timeout=10)
        killed_ns = time.time_ns()
        time.sleep(restart_s)  # what systemd waits before it starts the unit again
        second = start_service(tmp_path, f"udpin:127.0.0.1:{port}")
        started_ns = time.time_ns()
        sitl.wait(timeout=120)
    finally:
        sitl.kill()
        if second is not None:
            second.send_signal(signal.SIGTERM)
            _, err = second.communicate(timeout=60)
            assert second.returncode == 0 and "Traceback" not in err, err[-3000:]
    logs = sorted((tmp_path / "logs").glob("*.mcap"), key=lambda p: p.stat().st_mtime)
    killed_log = Path(recover(str(logs[0]))["path"])  # cut short by the SIGKILL: recovered as a user would
    valid_ns = [t for t, m in logged_frames(logs[1:], "/mavlink/out")
                if m.get_type() == "WIND_COV" and t > started_ns and math.isfinite(m.wind_x)]
    before = [t for t, m in logged_frames([killed_log], "/mavlink/out")
              if m.get_type() == "WIND_COV" and t < killed_ns and math.isfinite(m.wind_x)]
    assert before, "the first service never had a valid wind"
    assert valid_ns, "the restarted service never had a valid wind"
    after_kill_s, after_restart_s = (valid_ns[0] - killed_ns) * 1e-9, (valid_ns[0] - started_ns) * 1e-9
    print(f"\nkilled at +10 s; restarted {restart_s:g} s later (RestartSec); valid wind {after_kill_s:.2f} s after "
          f"the kill, {after_restart_s:.2f} s after the restart")
    assert after_restart_s <= BACK_WITHIN_S, after_restart_s
