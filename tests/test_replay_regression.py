"""`companion replay` of a recorded flight gives the same output, bit for bit, as when it was recorded.

The flight (``tests/data/replay-case3.mcap``: the raw frames of a 12 s `companion demo` of case 3, made
by ``tests/data/make_replay_fixture.py``) is replayed with the default config and the filter's numpy
steps (``[estimator] kernel = "numpy"``, the reference the compiled kernel is held to by
``tests/test_ukf_kernel.py``), and a SHA-256 of every
record of the new log (topic, log time, bytes, in file order; a JSON record's values re-encoded
canonically; the measured step time of ``/estimator`` records, a wall-clock figure, set aside) is
compared with the one recorded in ``tests/data/replay-case3.json``. A refactoring must leave it
unchanged; a change that is meant to move the estimates records it anew, and says why in its commit:

    python tests/test_replay_regression.py --record

The last bits of a float may differ on another CPU or numpy build (BLAS kernels). Where the
environment differs from the recorded one, the digest cannot be asked for; the wind is then compared
with the recorded series instead, to 1e-6 m/s, and the test says which check it made.
"""

from __future__ import annotations

import hashlib
import json
import platform
import sys
from collections import Counter
from pathlib import Path

import numpy as np

DATA = Path(__file__).with_name("data")
LOG = DATA / "replay-case3.mcap"
EXPECTED = DATA / "replay-case3.json"
WIND = DATA / "replay-case3-wind.npy"


def _environment() -> dict:
    import scipy

    return {"numpy": np.__version__, "scipy": scipy.__version__, "machine": platform.machine(),
            "cpu": _cpu_model(), "python": ".".join(platform.python_version_tuple()[:2]), "blas": _blas()}


def _cpu_model() -> str:
    """The CPU (OpenBLAS picks its kernels by it at run time)."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor()


def _blas() -> str:
    try:
        cfg = np.show_config(mode="dicts")
        blas = cfg["Build Dependencies"]["blas"]
        return f"{blas.get('name')} {blas.get('version')}"
    except Exception:  # older numpy: no dict form
        return "unknown"


def replayed(tmp_dir: Path, kernel: str = "numpy") -> tuple[str, dict, np.ndarray]:
    """Replay the recorded flight; the digest of the new log, its record counts by topic, and its wind."""
    from dataclasses import replace

    from mcap.reader import make_reader

    from companion.analysis.replay import replay
    from companion.service.config import ServiceConfig

    out = tmp_dir / "replayed.mcap"
    cfg = ServiceConfig()
    replay(str(LOG), str(out), replace(cfg, estimator=replace(cfg.estimator, kernel=kernel)), progress=False)
    digest = hashlib.sha256()
    counts: Counter[str] = Counter()
    wind = []
    with out.open("rb") as fh:
        for _, channel, msg in make_reader(fh).iter_messages(log_time_order=False):
            data = msg.data
            if channel.message_encoding == "json":
                # the values, not their spelling: re-encoded canonically (a float's repr is exact), so that
                # the JSON encoder the log is written with can change and the check still sees every bit
                record = json.loads(data)
                if channel.topic == "/estimator":
                    assert record.pop("step_us") > 0.0
                data = json.dumps(record, sort_keys=True, separators=(",", ":")).encode()
            digest.update(channel.topic.encode() + b"\0" + msg.log_time.to_bytes(8, "little")
                          + len(data).to_bytes(4, "little") + data)
            counts[channel.topic] += 1
            if channel.topic == "/wind":
                wind.append(json.loads(msg.data)["wind_ned_mps"])
    return digest.hexdigest(), dict(sorted(counts.items())), np.array(wind)


def test_replay_of_the_recorded_flight_is_bit_identical(tmp_path):
    expected = json.loads(EXPECTED.read_text())
    digest, counts, wind = replayed(tmp_path)
    assert counts == expected["counts"]
    assert counts["/wind"] > 2000
    if _environment() == expected["environment"]:
        assert digest == expected["sha256"], "the replay's output changed (see this module's docstring)"
    else:
        print(f"environment {_environment()} is not the recorded {expected['environment']}: "
              "the wind is compared to 1e-6 m/s instead of the digest")
        ref = np.load(WIND)
        assert wind.shape == ref.shape
        assert np.abs(wind - ref).max() < 1e-6, np.abs(wind - ref).max()


if __name__ == "__main__":
    if sys.argv[1:] != ["--record"]:
        sys.exit(__doc__)
    import tempfile

    with tempfile.TemporaryDirectory() as tmp:
        digest, counts, wind = replayed(Path(tmp))
    EXPECTED.write_text(json.dumps({"sha256": digest, "counts": counts, "environment": _environment()},
                                   indent=1) + "\n")
    np.save(WIND, wind)
    print(f"{EXPECTED}: {digest}, {counts}")
