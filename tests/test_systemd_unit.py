"""The systemd unit: valid, and sandboxed (systemd-analyze), where systemd-analyze exists."""

import re
import subprocess
import sys
from pathlib import Path

import pytest
from extras import have_systemd_analyze  # noqa: E402

UNIT = Path(__file__).resolve().parents[1] / "systemd" / "companion-wind.service"
pytestmark = pytest.mark.skipif(not have_systemd_analyze(), reason="systemd-analyze not available (Debian's systemd)")


def local_unit(tmp_path) -> Path:
    """The unit with ExecStart pointed at this interpreter (the venv path does not exist here)."""
    text = UNIT.read_text()
    text = re.sub(r"^ExecStart=\S+", f"ExecStart={sys.executable} -m companion", text, flags=re.M)
    path = tmp_path / UNIT.name
    path.write_text(text)
    return path


def test_unit_verifies(tmp_path):
    out = subprocess.run(["systemd-analyze", "verify", str(local_unit(tmp_path))], capture_output=True, text=True)
    problems = [line for line in (out.stdout + out.stderr).splitlines() if UNIT.name in line]
    assert out.returncode == 0 and not problems, out.stdout + out.stderr


def test_unit_is_sandboxed(tmp_path):
    out = subprocess.run(["systemd-analyze", "security", "--offline=true", str(local_unit(tmp_path))],
                         capture_output=True, text=True)
    m = re.search(r"Overall exposure level for \S+: ([0-9.]+)", out.stdout + out.stderr)
    assert m, out.stdout[-2000:] + out.stderr[-2000:]
    assert float(m.group(1)) <= 2.5, m.group(0)  # measured: 1.5
    for key in ("Type=notify", "WatchdogSec=", "Restart=on-failure", "LogsDirectory=", "SupplementaryGroups=dialout",
                "/etc/companion-wind/companion.toml", "CacheDirectory=companion-wind",
                "NUMBA_CACHE_DIR=%C/companion-wind/"):
        assert key in UNIT.read_text()
    # the compiled filter kernel cannot load where W^X is enforced (tests/test_ukf_kernel.py)
    assert "MemoryDenyWriteExecute=yes" not in UNIT.read_text()
