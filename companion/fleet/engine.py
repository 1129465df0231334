"""``companion batch``: many flights at once on dask.distributed.

One task per flight (``flight.run_flight``), given the flight's path, never its bytes: the workers read
the logs from a path they share with the client, and write each flight's directory under the batch's
output (which they must share too). The cluster is a LocalCluster started here (``workers`` processes,
one thread each: the replay is pure Python and holds the GIL), or the one whose scheduler is at
``scheduler`` (``tcp://HOST:8786``), as a cluster's own ``dask scheduler`` and ``dask worker`` give.

Done flights are skipped before anything is submitted (flight.py: a flight's key is its content hash and
the settings'). A flight whose task raises is retried once and then reported with its error; a worker
that dies under a flight has the scheduler give the task to another (``distributed``'s own rescheduling,
which reports a flight under which a second worker dies: ``KilledWorker``); neither stops the others.
"""

from __future__ import annotations

import json
import logging
import os
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

from companion.fleet.flight import BatchSettings, done_summary, flight_key, run_flight

LOG_SUFFIXES = (".mcap", ".ulg", ".bin", ".tlog")
# a flight under which this many workers died is reported (KilledWorker), not tried again (LocalCluster;
# a cluster's own scheduler keeps its distributed.scheduler.allowed-failures)
ALLOWED_WORKER_DEATHS = 1
# the workers' statistical profiler samples the task's thread every 10 ms, for the dashboard: a replay is pure
# Python, so it costs the flight the GIL (measured: bench/bench_batch.py); the admin tick wakes every process
WORKER_SETTINGS = {"distributed.worker.profile.enabled": False, "distributed.admin.tick.interval": "500ms"}
# failures that say nothing of the flight (a worker killed, out of memory, a lost connection): tried again
# by the next run, where any other error is remembered (record_failure)
TRANSIENT = ("KilledWorker", "CommClosedError", "CancelledError", "TimeoutError")


@dataclass
class BatchResult:
    rows: list[dict] = field(default_factory=list)  # one per flight done (now or before), in input order
    skipped: int = 0  # done before: nothing run
    failed: list[tuple[str, str]] = field(default_factory=list)  # (file, error)
    dashboard: str = ""
    seconds: float = 0.0


def failure_of(flight_dir: Path) -> str | None:
    """The error of a flight that failed before (its ``failed.json``), or None."""
    try:
        return json.loads((flight_dir / "failed.json").read_text())["error"]
    except (OSError, ValueError, KeyError):
        return None


def record_failure(flight_dir: Path, error: str) -> None:
    """Remember a flight's failure, so that a re-run reports it without running it again (the same file and
    settings fail the same way; a changed file or config is a new key, and runs)."""
    flight_dir.mkdir(parents=True, exist_ok=True)
    tmp = flight_dir / "failed.json.tmp"
    tmp.write_text(json.dumps({"error": error}))
    os.replace(tmp, flight_dir / "failed.json")


def find_flights(inputs: list[str]) -> list[Path]:
    """The log files named, and those under the directories named (recursively, by suffix), each once,
    sorted; an input that does not exist is an error."""
    found: list[Path] = []
    for name in inputs:
        p = Path(name)
        if p.is_dir():
            found += sorted(q for q in p.rglob("*") if q.is_file() and q.suffix.lower() in LOG_SUFFIXES)
        elif p.is_file():
            found.append(p)
        else:
            raise FileNotFoundError(f"{name}: no such file or directory")
    seen, out = set(), []
    for p in found:
        r = p.resolve()
        if r not in seen:
            seen.add(r)
            out.append(r)
    return out


def run_batch(inputs: list[str], out_dir: str, settings: BatchSettings, *, workers: int = 2,
              scheduler: str | None = None, progress=None, task=run_flight, announce=None) -> BatchResult:
    """Every flight of ``inputs`` into ``out_dir/flights/KEY/``; the rows of the fleet table.
    ``progress(done, running, failed, total, eta_s)`` is called as flights finish (None: quiet).
    ``task(path, flight_dir, settings) -> row``: what a worker does with one flight (flight.run_flight).
    ``announce(dashboard_url, workers)`` is called once the cluster is up, before the first flight runs."""
    import dask
    from distributed import Client, LocalCluster, as_completed

    t0 = time.monotonic()
    out = Path(out_dir).resolve()
    (out / "flights").mkdir(parents=True, exist_ok=True)
    flights = find_flights(inputs)
    result = BatchResult()
    rows: dict[Path, dict] = {}
    # flight directory -> its settings and the files with that content (run once)
    todo: dict[Path, tuple[BatchSettings, list[Path]]] = {}
    for path in flights:
        own = settings.for_vehicle(path.parent.name)
        try:
            fdir = out / "flights" / flight_key(path, own)
        except OSError as exc:
            result.failed.append((str(path), f"cannot read: {exc}"))
            continue
        row, error = done_summary(fdir), failure_of(fdir)
        if row is not None:
            rows[path] = {**row, "file": str(path)}
            result.skipped += 1
        elif error is not None:  # failed before with this content and these settings: said again, not rerun
            result.failed.append((str(path), error))
            result.skipped += 1
        else:
            todo.setdefault(fdir, (own, []))[1].append(path)
    if todo:
        cluster = None
        if scheduler:
            client = Client(scheduler, timeout="30s")
        else:
            with dask.config.set({"distributed.scheduler.allowed-failures": ALLOWED_WORKER_DEATHS,
                                  **WORKER_SETTINGS}):
                cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=True,
                                       dashboard_address=":0", silence_logs=logging.CRITICAL)
            client = Client(cluster)
        try:
            result.dashboard = client.dashboard_link or ""
            if announce is not None:
                announce(result.dashboard, len(client.nthreads()))
            futures = {client.submit(task, str(paths[0]), str(fdir), own, key=f"flight-{fdir.name}", retries=1,
                                     pure=False): (fdir, paths) for fdir, (own, paths) in todo.items()}
            done = 0
            for fut in as_completed(futures):
                fdir, paths = futures[fut]
                try:
                    row = fut.result()
                except Exception as exc:  # noqa: BLE001 - the flight's own error, reported; the others go on
                    error = f"{type(exc).__name__}: {exc}"
                    if type(exc).__name__ not in TRANSIENT:
                        record_failure(fdir, error)
                    result.failed += [(str(p), error) for p in paths]
                else:
                    rows.update({p: {**row, "file": str(p)} for p in paths})
                done += 1
                if progress is not None:
                    elapsed = time.monotonic() - t0
                    left = len(todo) - done
                    running = sum(len(keys) for keys in client.processing().values()) if left else 0
                    progress(done, running, len(result.failed), len(todo), elapsed / done * left)
        finally:
            client.close()
            if cluster is not None:
                cluster.close()
    result.rows = [rows[p] for p in flights if p in rows]
    result.seconds = time.monotonic() - t0
    return result


def print_progress(done: int, running: int, failed: int, total: int, eta_s: float) -> None:
    eta = f"{eta_s:.0f} s to go" if eta_s == eta_s else "time to go unknown"
    print(f"companion batch: {done}/{total} done, {running} running, {failed} failed; {eta}", file=sys.stderr,
          flush=True)
