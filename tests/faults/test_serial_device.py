"""A serial device that disappears and returns: the service on a pty (through a symlink, as a udev name
would be), the pty closed mid-flight and a new one put behind the same name 2 s later."""

import os
import pty
import select
import signal
import subprocess
import sys
import threading
import time
import tty

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from flights import ENV, _score, start_service  # noqa: E402

from companion.logs.reader import read_messages, stamp_s  # noqa: E402

SPEED = 2.0


def test_serial_device_gone_for_2_s_and_back(tmp_path):
    m_sitl, s_sitl = pty.openpty()
    m_svc, s_svc = pty.openpty()
    for fd in (m_sitl, m_svc):
        tty.setraw(fd)
        os.set_blocking(fd, False)  # a full buffer drops bytes, as a UART does, instead of stalling the relay
    device = tmp_path / "ttyAUTOPILOT"
    device.symlink_to(os.ttyname(s_svc))
    state = {"svc": m_svc, "gone": False}
    stop = threading.Event()

    def relay():
        while not stop.is_set():
            fds = [m_sitl] + ([state["svc"]] if not state["gone"] else [])
            r, _, _ = select.select(fds, [], [], 0.05)
            for fd in r:
                try:
                    data = os.read(fd, 65536)
                except OSError:
                    continue
                try:
                    if fd == m_sitl:
                        if not state["gone"]:
                            os.write(state["svc"], data)
                    else:
                        os.write(m_sitl, data)
                except OSError:  # BlockingIOError: nobody reading the new device yet
                    pass

    th = threading.Thread(target=relay, daemon=True)
    th.start()
    svc = start_service(tmp_path, f"{device}:921600")
    truth = tmp_path / "truth.mcap"
    sitl = subprocess.Popen([sys.executable, "-m", "sitl_stub", "--connect", f"{os.ttyname(s_sitl)}:921600",
                             "--scenario", "case3", "--duration", "30", "--speed", str(SPEED), "--truth", str(truth)],
                            env=ENV, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    time.sleep(5.0)  # vehicle time about 10 s
    state["gone"] = True
    os.close(state["svc"])  # the device disappears: the service's end reads EIO
    os.close(s_svc)
    device.unlink()
    time.sleep(2.0)
    m_new, s_new = pty.openpty()  # it comes back, under the same name
    tty.setraw(m_new)
    os.set_blocking(m_new, False)
    device.symlink_to(os.ttyname(s_new))
    state["svc"] = m_new
    state["gone"] = False
    sitl.wait(timeout=60)
    time.sleep(0.5)
    svc.send_signal(signal.SIGTERM)
    _, err = svc.communicate(timeout=30)
    stop.set()
    th.join(timeout=2)
    assert svc.returncode == 0 and "Traceback" not in err, err[-3000:]
    assert "reconnected" in err, err[-3000:]
    logs = sorted((tmp_path / "logs").glob("*.mcap"))
    f = _score(svc.returncode, err, logs, [(truth, 0.0)], SPEED)
    # the outage in vehicle time: the gap in the IMU samples the service logged
    imu_t = np.array([stamp_s(p) for path in logs for _, _, p in read_messages(str(path), ("/imu",))])
    k = int(np.argmax(np.diff(imu_t)))
    gone_s, back_s = float(imu_t[k]), float(imu_t[k + 1])
    assert back_s - gone_s > 1.5 * SPEED  # the device really was gone (2 s of wall time)
    assert f.invalid_share(gone_s + 1.0, back_s) == 1.0  # flagged while it was
    rec = f.recovery_s(back_s)
    print(f"\nFAULT serial device gone for {back_s - gone_s:.1f} s of vehicle time and back: recovery {rec:.2f} s")
    assert rec <= 10.0
