"""Our MCAP logs as Foxglove reads them: @mcap/core, Foxglove's own TypeScript reader, run by Node.js.

.ci/run installs the reader (npm, tests/foxglove_reader/package.json); without it the test is skipped.
"""

import json
import os
import shutil
import subprocess
from collections import Counter

import pytest

from companion.logtools import read_messages

READER = os.path.join(os.path.dirname(os.path.abspath(__file__)), "foxglove_reader")
INSTALLED = shutil.which("node") is not None and os.path.isdir(os.path.join(READER, "node_modules", "@mcap", "core"))


@pytest.mark.skipif(not INSTALLED, reason="@mcap/core is not installed (npm install --prefix tests/foxglove_reader)")
def test_foxglove_reader_finds_the_channels_and_counts_the_python_reader_finds(demo_flight):
    log = str(demo_flight["logs"][0])
    done = subprocess.run(["node", os.path.join(READER, "read_mcap.mjs"), log], capture_output=True, text=True,
                          timeout=120)
    assert done.returncode == 0, done.stderr[-2000:]
    ts = json.loads(done.stdout)
    py_counts = Counter(topic for topic, _, _ in read_messages(log))
    assert ts["counts"] == dict(py_counts)
    # the summary's statistics agree (channels declared but never written count 0)
    assert {t: n for t, n in ts["declared"].items() if n} == dict(py_counts)
    assert {"/wind", "/imu", "/gps", "/motors", "/estimator", "/mavlink/in", "/mavlink/out"} <= set(ts["counts"])
    assert ts["jsonErrors"] == 0  # every JSON message parses with JSON.parse (no NaN)
    assert {"software", "config"} <= set(ts["metadata"])
    gps = next(c for c in ts["channels"] if c["topic"] == "/gps")
    assert gps["schemaName"] == "foxglove.LocationFix"  # Foxglove's map panel takes it as it is
