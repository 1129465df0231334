"""Our MCAP logs as Foxglove reads them: @mcap/core, Foxglove's own TypeScript reader, run by Node.js.

.ci/run installs the reader (npm, tests/foxglove_reader/package.json); without it the test is skipped.
"""

import json
import os
import subprocess
from collections import Counter

import pytest
from extras import INSTALL_COMMAND, have_foxglove_reader  # noqa: E402

from companion.logs.reader import read_messages

READER = os.path.join(os.path.dirname(os.path.abspath(__file__)), "foxglove_reader")


@pytest.mark.skipif(not have_foxglove_reader(), reason=f"@mcap/core is not installed ({INSTALL_COMMAND})")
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


def test_the_foxglove_layout_plots_fields_the_service_logs(demo_flight):
    """Every message path of docs/foxglove-layout.json names a logged topic and a field its messages have."""
    import re

    layout = json.load(open(os.path.join(os.path.dirname(READER), "..", "docs", "foxglove-layout.json")))
    first: dict[str, dict] = {}
    for topic, _, payload in read_messages(str(demo_flight["logs"][0])):
        if isinstance(payload, dict):
            first.setdefault(topic, payload)
    paths = [p["value"] for cfg in layout["configById"].values() for p in cfg.get("paths", [])]
    paths += [cfg["topicPath"] for cfg in layout["configById"].values() if "topicPath" in cfg]
    assert len(paths) >= 12
    for path in paths:
        m = re.fullmatch(r"(/[a-z/]+?)(?:\.([a-z_0-9]+)(?:\[(\d)\])?)?", path)
        assert m, path
        topic, field, index = m.groups()
        assert topic in first, f"{path}: {topic} is not logged"
        if field:
            value = first[topic][field]
            if index is not None:
                assert isinstance(value, list) and len(value) > int(index), path
    layout_ids = set(re.findall(r'"([A-Za-z]+![a-z]+)"', json.dumps(layout["layout"])))
    assert layout_ids == set(layout["configById"])  # every panel is placed, and only those
