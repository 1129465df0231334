"""`companion batch` on dask.distributed: every flight in the fleet report, a re-run that does no work, a
corrupt file and a worker killed under a flight reported while the rest completes, on a LocalCluster of
two workers and on a scheduler and workers started as separate processes (`dask scheduler`,
`dask worker`), as a cluster runs them; and the real flights of ../shared/data/real-flights/ where they
are (skipped, saying so, where they are not)."""

from __future__ import annotations

import csv
import os
import shutil
import socket
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

import pytest

pytest.importorskip("distributed", reason="the fleet extra is not installed (pip install '.[fleet]')")

from _truth import EXACT_CALIBRATION_TOML  # noqa: E402

from companion.fleet.engine import WORKER_SETTINGS, run_batch  # noqa: E402
from companion.fleet.flight import BatchSettings, run_flight  # noqa: E402
from companion.fleet.table import write_report  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
FIXTURE = ROOT / "tests" / "data" / "replay-case3.mcap"
REAL = ROOT.parent / "shared" / "data" / "real-flights"
# the recorded SITL demo's own airframe (the defaults' paper airframe and its Delta1), as a perfect calibration gives it
FAST = BatchSettings(review=False, calibrate=False,
                     config_text="[airframe.disturbance]\nforce_ned_n = [0.5, 0.8, -1.0]\n" + EXACT_CALIBRATION_TOML)


def _cut(src: Path, dst: Path, seconds: float) -> None:
    """A service log of the raw frames of ``src``'s first ``seconds`` of log time: a shorter flight of its own
    (the demo was flown at twice real time: 6 s of log time, 12 s of flight)."""
    from companion.logs.scan import topic_messages
    from companion.logs.writer import JsonMcapWriter

    frames = list(topic_messages(str(src), "/mavlink/in"))
    w = JsonMcapWriter(dst, profile="companion-wind")
    w.add_raw_channel("/mavlink/in", "mavlink2", "mavlink.v2")
    for log_ns, data in frames:
        if log_ns - frames[0][0] > seconds * 1e9:
            break
        w.write_bytes("/mavlink/in", log_ns, data)
    w.close()


@pytest.fixture(scope="module")
def fleet(tmp_path_factory):
    """Three different service logs of two vehicles (the recorded SITL demo, and its first 7 and 9 s of
    flight), and a corrupt file."""
    d = tmp_path_factory.mktemp("fleet")
    (d / "quad-a").mkdir()
    (d / "quad-b").mkdir()
    shutil.copy(FIXTURE, d / "quad-a" / "demo.mcap")
    _cut(FIXTURE, d / "quad-b" / "calm.mcap", 3.5)
    _cut(FIXTURE, d / "quad-b" / "gusty.mcap", 4.5)
    (d / "quad-b" / "broken.ulg").write_bytes(b"ULog\x01\x12\x35" + os.urandom(3000))  # a ULog's magic, then junk
    return d


def _rows(out: Path) -> list[dict]:
    with (out / "fleet.csv").open() as fh:
        return list(csv.DictReader(fh))


def test_a_local_cluster_does_every_flight_once(fleet, tmp_path):
    out = tmp_path / "out"
    res = run_batch([str(fleet)], str(out), FAST, workers=2)
    write_report(res.rows, res.failed, str(out))
    assert [Path(r["file"]).name for r in res.rows] == ["demo.mcap", "calm.mcap", "gusty.mcap"]
    assert [Path(f).name for f, _ in res.failed] == ["broken.ulg"], res.failed
    assert res.dashboard.startswith("http")
    rows = _rows(out)
    assert {r["vehicle"] for r in rows} == {"quad-a", "quad-b"}
    for r in rows:
        assert float(r["airborne_s"]) > 5 and 0.5 < float(r["wind_valid_share"]) <= 1.0
        assert float(r["latitude_deg"]) == pytest.approx(47.3977416) and r["start_utc"]
    assert float(rows[1]["airborne_s"]) < float(rows[2]["airborne_s"]) < float(rows[0]["airborne_s"])
    assert (out / "fleet.parquet").exists() and (out / "index.html").exists()
    import pyarrow.parquet as pq

    assert pq.read_table(out / "fleet.parquet").num_rows == 3
    # a re-run does no work: no cluster is started, every flight and the failure are reported as before
    again = run_batch([str(fleet)], str(out), FAST, workers=2)
    assert again.skipped == 4 and again.dashboard == ""
    assert again.rows == res.rows and again.failed == res.failed
    # a changed config (a new airframe) is a new key: the flights are done again
    other = replace(FAST, config_text="[output]\nwind_cov_rate_hz = 5.0\n")
    changed = run_batch([str(fleet / "quad-a")], str(out), other, workers=1)
    assert changed.skipped == 0 and len(changed.rows) == 1
    # so is a vehicle's own config: only its flights are done again
    own = replace(FAST, vehicle_configs=(("quad-b", other.config_text),))
    redo = run_batch([str(fleet)], str(out), own, workers=1)
    assert redo.skipped == 1 and len(redo.rows) == 3  # quad-a's flight as before; quad-b's three again
    assert [Path(f).name for f, _ in redo.failed] == ["broken.ulg"]


def test_the_fleet_page_in_headless_chromium(fleet, tmp_path):
    """index.html: every image decoded, no error, the table sorted by a column when asked (#sort=)."""
    import re

    from extras import INSTALL_COMMAND, have_chromium

    if not have_chromium():
        pytest.skip(f"Debian's chromium is not installed ({INSTALL_COMMAND})")
    res = run_batch([str(fleet)], str(tmp_path), FAST, workers=2)
    page = write_report(res.rows, res.failed, str(tmp_path))["html"]
    flags = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
             "--disable-background-networking", "--disable-component-update", "--disable-sync"]
    done = subprocess.run(["chromium", *flags, f"--user-data-dir={tmp_path / 'profile'}", "--enable-logging=stderr",
                           "--v=0", "--virtual-time-budget=10000", "--dump-dom", page.as_uri() + "#sort=airborne_s"],
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr[-2000:]
    attrs = dict(re.findall(r'data-([a-z-]+)="([^"]*)"', re.search(r"<body([^>]*)>", done.stdout).group(1)))
    # the map and the profile (no calibration chart: the SITL flights are too short to calibrate on)
    assert int(attrs["images-total"]) == 2 and attrs["images-loaded"] == "2" and attrs["errors"] == "0"
    assert "broken.ulg" in done.stdout  # the failure is on the page
    rows = [int(i) for i in re.findall(r'<tr><td data-v="(\d+)">', done.stdout)]  # row numbers as written
    airborne = [float(r["airborne_s"]) for r in res.rows]
    assert rows == [1 + airborne.index(a) for a in sorted(airborne)] != [1, 2, 3], (rows, airborne)


def killing_flight(path: str, flight_dir: str, settings: BatchSettings) -> dict:
    """A flight under which the worker dies, every time (a segfault, the OOM killer)."""
    if "gusty" in path:
        os._exit(13)
    return run_flight(path, flight_dir, settings)


def test_a_worker_killed_under_a_flight_is_reported_and_the_rest_completes(fleet, tmp_path):
    res = run_batch([str(fleet / "quad-b")], str(tmp_path), FAST, workers=2, task=killing_flight)
    failed = dict((Path(f).name, e) for f, e in res.failed)
    assert set(failed) == {"gusty.mcap", "broken.ulg"}
    assert "KilledWorker" in failed["gusty.mcap"]
    assert [Path(r["file"]).name for r in res.rows] == ["calm.mcap"]
    # a killed worker says nothing of the flight: the next run tries it again (and it is fine now)
    again = run_batch([str(fleet / "quad-b")], str(tmp_path), FAST, workers=2)
    assert [Path(r["file"]).name for r in again.rows] == ["calm.mcap", "gusty.mcap"]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def dask_cluster():
    """A scheduler and two workers started as separate processes (`dask scheduler`, `dask worker`), with the
    worker settings companion batch gives its own cluster (engine.WORKER_SETTINGS)."""
    port = _free_port()
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]),
           **{"DASK_" + key.upper().replace(".", "__").replace("-", "_"): str(value)  # dask's names for its settings
              for key, value in WORKER_SETTINGS.items()}}
    sched = subprocess.Popen([sys.executable, "-m", "distributed.cli.dask_scheduler", "--host", "127.0.0.1",
                              "--port", str(port), "--dashboard-address", ":0"],
                             env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    address = f"tcp://127.0.0.1:{port}"
    workers = [subprocess.Popen([sys.executable, "-m", "distributed.cli.dask_worker", address, "--nthreads", "1",
                                 "--nworkers", "1", "--no-dashboard"], env=env, stdout=subprocess.DEVNULL,
                                stderr=subprocess.DEVNULL) for _ in range(2)]
    try:
        from distributed import Client

        with Client(address, timeout="60s") as c:
            c.wait_for_workers(2, timeout=120)
        yield address
    finally:
        for p in workers + [sched]:
            p.terminate()
        for p in workers + [sched]:
            try:
                p.wait(20)
            except subprocess.TimeoutExpired:
                p.kill()


def test_a_scheduler_and_workers_started_as_processes(fleet, tmp_path, dask_cluster):
    res = run_batch([str(fleet / "quad-a"), str(fleet / "quad-b" / "calm.mcap")], str(tmp_path), FAST,
                    scheduler=dask_cluster)
    assert [Path(r["file"]).name for r in res.rows] == ["demo.mcap", "calm.mcap"] and not res.failed


def test_companion_paper_on_the_same_cluster_gives_the_same_figures(dask_cluster):
    """`companion paper --scheduler`: its units on the cluster, the figures those of the in-process run."""
    from companion.experiments import paper

    settings = paper.PaperSettings(seeds=2, duration_s=3.0, window_s=(1.0, 3.0), estimators=("ukf",))
    here = paper.run_monte_carlo(settings, jobs=1, progress=None)
    there = paper.run_monte_carlo(settings, progress=None, scheduler=dask_cluster)
    for case in ("case1", "case2", "case3"):
        for est in ("ukf", "ukf-smoothed"):
            mine, theirs = here["cases"][case][est], there["cases"][case][est]
            assert theirs["wind_rmse"] == pytest.approx(mine["wind_rmse"], rel=1e-12)
            assert theirs["nees_wind"] == pytest.approx(mine["nees_wind"], rel=1e-12)


def test_the_command_line(fleet, tmp_path):
    out = tmp_path / "cli"
    cmd = [sys.executable, "-m", "companion", "batch", str(fleet / "quad-a"), "--out", str(out), "--workers", "1"]
    t0 = time.monotonic()
    run = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    assert run.returncode == 0, run.stderr[-3000:]
    assert "1/1 done" in run.stderr
    said = run.stderr.splitlines()
    up = next(i for i, line in enumerate(said) if "the Dask dashboard is at http" in line)
    assert up < next(i for i, line in enumerate(said) if "1/1 done" in line)  # said before the work, not after
    assert (out / "flights").is_dir() and len(_rows(out)) == 1
    key = _rows(out)[0]["key"]
    assert (out / "flights" / key / "review" / "report.html").exists()
    assert "fly at least 20 s" in _rows(out)[0]["calib_note"]  # a 12 s flight: too short to calibrate on
    assert f"flights/{key}/review/report.html" in (out / "index.html").read_text()
    print(f"companion batch of one flight with its review: {time.monotonic() - t0:.1f} s")


@pytest.mark.skipif(not REAL.is_dir(), reason=f"the real flights are not here ({REAL}); they are never copied "
                                              "into the project")
def test_the_real_flights(tmp_path, dask_cluster):
    """Every real log in the table, with the PX4 quad's example config (and the motor outputs each import
    found), as bench/real_flights.py replays them; of the PX4 quad's and the ArduPilot flights: the six PX4
    logs that never leave the ground (the folder's README) without wind, and on the others no wind vouched
    for: the example's airframe is a prior (a 2 kg quad's drag, no accelerometer offset), nothing of it
    calibrated on these vehicles, and the wind's sigma carries that (estimation.model_error; issue 37: with it
    taken as known, 5 of the 9 were "valid" at 80% or more of their time)."""
    px4 = (ROOT / "companion" / "data" / "px4-quad.toml").read_text()
    settings = BatchSettings(config_text=px4, review=False)  # each flight calibrated on its own too
    # the folders this config is for (px4-recent's and the mast's vehicles have configs of their own: the mast
    # flight is tests/test_mast_flight.py's, px4-recent's imports tests/test_importers.py's)
    folders = [REAL / "px4-quad", REAL / "ardupilot-copter"]
    # on the module's cluster (two workers, as separate processes): its workers have imported what a flight needs
    res = run_batch([str(f) for f in folders], str(tmp_path), settings, scheduler=dask_cluster)
    print(f"{len(res.rows)} real flights in {res.seconds:.0f} s; failed: {res.failed}")
    logs = [p for f in folders for ext in ("*.ulg", "*.bin", "*.tlog") for p in f.rglob(ext)]
    assert not res.failed and len(res.rows) == len(logs)
    own = res.rows
    grounded = [r for r in own if not r["airborne_s"]]
    flown = [r for r in own if r["airborne_s"] and r["airborne_s"] > 10.0]
    assert len(grounded) == 6 and all(r["wind_valid_share"] is None for r in grounded)
    shares = sorted(r["wind_valid_share"] for r in flown)
    assert len(flown) >= 9 and all(x == 0.0 for x in shares), shares
    assert {r["autopilot"].split()[0] for r in res.rows} >= {"PX4", "ArduPilot"}
    calibrated = [r for r in flown if r["calib_thrust_scale"] is not None]
    assert len(calibrated) >= 6 and all(0.4 < r["calib_thrust_scale"] < 1.2 for r in calibrated), calibrated
    page = write_report(res.rows, res.failed, str(tmp_path))["html"].read_text()
    # the site of the PX4 flights, the ArduPilot one's, the calibration; no wind profile: no wind was vouched for
    assert page.count("<img") == 3 and "id='profile'" not in page and "id='calibration'" in page
