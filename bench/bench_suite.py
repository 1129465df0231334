"""Benchmark: the README's test command on a fresh clone (issue 25: at most 10 minutes here), with where its CPU
goes, module by module.

A commit (default HEAD) is cloned and ``python -m pytest -q -n auto`` is run in the clone, as the README's test
command runs it, with this venv's packages. Each test's CPU time (its worker's and the processes it waited for)
and wall time are recorded by ``bench/suite_cpu_plugin.py``. Printed: the run's wall time, its CPU time (every
process of it), pytest's summary line, the modules that took the most CPU, and whether the clone's root is still
clean (ignored files included: a test's mav.tlog or .mcap there is not clean; the tools' caches are). With
``--beside`` the clone is made next to this checkout, so that the tests that read ``../shared/data/real-flights``
run (as on a developer's machine); without it, in a temporary directory, where they skip (as in CI). With
``--ref`` given twice the commits run one after the other, so that the VM's speed of the moment falls on both (it
has moved by 1.4x within an hour here).

    python bench/bench_suite.py [--ref REV [--ref REV]] [--beside] [--top 15]
"""

from __future__ import annotations

import argparse
import collections
import json
import os
import platform
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
LIMIT_S = 600.0  # issue 25: the test command in 10 minutes
CACHES = ("__pycache__", ".pytest_cache", ".ruff_cache")  # pytest's and ruff's own, not what a test wrote


def run_suite(ref: str, beside: bool, top: int) -> None:
    sha = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "--short", ref], capture_output=True, text=True,
                         check=True).stdout.strip()
    parent = None if beside else Path(tempfile.mkdtemp(prefix="suite-"))
    clone = ROOT.parent / f".suite-bench-{sha}" if parent is None else parent / "repo"
    records = Path(tempfile.mkdtemp(prefix="suite-cpu-"))
    try:
        shutil.rmtree(clone, ignore_errors=True)
        subprocess.run(["git", "clone", "-q", str(ROOT), str(clone)], check=True)
        subprocess.run(["git", "-C", str(clone), "checkout", "-q", sha], check=True)
        env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(clone), str(ROOT / "bench")]),
               "SUITE_CPU_DIR": str(records)}
        before = resource.getrusage(resource.RUSAGE_CHILDREN)
        start = time.monotonic()
        done = subprocess.run([sys.executable, "-m", "pytest", "-q", "-n", "auto", "-p", "suite_cpu_plugin"],
                              cwd=clone, env=env, capture_output=True, text=True)
        wall = time.monotonic() - start
        after = resource.getrusage(resource.RUSAGE_CHILDREN)
        cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
        lines = done.stdout.strip().splitlines()
        summary = next((ln for ln in reversed(lines) if " in " in ln and ("passed" in ln or "failed" in ln)),
                       lines[-1] if lines else "(no output)")
        # what a test left in the root, ignored files too (a mav.tlog, an .mcap), less the tools' own caches
        status = subprocess.run(["git", "-C", str(clone), "status", "--short", "--ignored"], capture_output=True,
                                text=True).stdout.splitlines()
        dirty = "\n".join(ln for ln in status if not ln[3:].rstrip("/").endswith(CACHES))
        modules: dict[str, list[float]] = collections.defaultdict(lambda: [0.0, 0.0, 0])
        for part in records.glob("*.json"):
            for nodeid, test_cpu, test_wall in json.loads(part.read_text()):
                m = modules[nodeid.split("::")[0]]
                m[0] += test_cpu
                m[1] += test_wall
                m[2] += 1
        where = "beside this checkout (the real-flight tests run)" if beside else "in a temporary directory (as CI)"
        print(f"{sha}: {wall:.1f} s wall ({'within' if wall <= LIMIT_S else 'OVER'} the {LIMIT_S:.0f} s of issue 25), "
              f"{cpu:.0f} CPU s; pytest exit {done.returncode}; clone {where}; root "
              f"{'clean' if not dirty else 'NOT clean: ' + dirty.replace(chr(10), ', ')}")
        print(f"  {summary}")
        print(f"  {'CPU s':>7s} {'wall s':>7s} {'tests':>5s}  module (the {top} that took the most CPU)")
        for name, (m_cpu, m_wall, n) in sorted(modules.items(), key=lambda kv: -kv[1][0])[:top]:
            print(f"  {m_cpu:7.1f} {m_wall:7.1f} {n:5d}  {name}")
        if done.returncode != 0:
            print("\n".join(lines[-30:]))
    finally:
        shutil.rmtree(parent or clone, ignore_errors=True)
        shutil.rmtree(records, ignore_errors=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--ref", action="append", help="a commit to run (default HEAD; twice: one after the other)")
    ap.add_argument("--beside", action="store_true", help="clone next to this checkout, where ../shared is")
    ap.add_argument("--top", type=int, default=15)
    args = ap.parse_args()
    print(f"bench_suite: {platform.node()}, {os.cpu_count()} CPUs, Python {platform.python_version()}")
    print(f"command: python bench/bench_suite.py {' '.join(sys.argv[1:])}".rstrip())
    for ref in args.ref or ["HEAD"]:
        run_suite(ref, args.beside, args.top)


if __name__ == "__main__":
    main()
