"""The production filter's step in this tree and in an earlier commit, measured side by side in one run.

    python bench/compare_refs.py --ref 66e075e --blocks 60 --block-steps 200
    python bench/compare_refs.py --ref 66e075e --mode bench --rounds 5

The earlier commit is checked out in a temporary git worktree and run from there (its own code, the same
Python and libraries). This machine is a shared VM whose speed moves by tens of percent from second to
second, so whole runs one after the other compare badly. The default mode keeps one worker process per
tree (bench/_ukf_block_worker.py: the flight of `companion bench`, the same calls) and times blocks of
steps alternately, old new new old, so that a slow spell falls on both; the figure is the median of all
the steps timed, and of the per-pair ratios. ``--mode bench`` runs the whole `companion bench` in each tree
alternately instead (every estimator), the median over rounds of each run's median. Used for issue 13's
"step median within 10% of before" (docs/performance.md).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
WORKER = Path(__file__).with_name("_ukf_block_worker.py")
ESTIMATORS = ("ukf", "paper-ukf", "paper-ekf")


def _env(tree: Path) -> dict:
    return {**os.environ, "PYTHONPATH": str(tree)}


def bench_once(tree: Path, duration_s: float) -> dict:
    with tempfile.NamedTemporaryFile(suffix=".json") as out:
        subprocess.run([sys.executable, "-m", "companion", "bench", "--duration", f"{duration_s:g}", "--json",
                        out.name], cwd=tree, env=_env(tree), check=True, capture_output=True, text=True)
        return json.loads(Path(out.name).read_text())


def run_blocks(trees: dict[str, Path], blocks: int, block_steps: int, duration_s: float) -> dict[str, list]:
    workers = {name: subprocess.Popen([sys.executable, str(WORKER), f"{duration_s:g}"], cwd=tree, env=_env(tree),
                                      stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
               for name, tree in trees.items()}

    def block(name: str, n: int) -> list[float]:
        w = workers[name]
        w.stdin.write(f"{n}\n")
        w.stdin.flush()
        return json.loads(w.stdout.readline())

    try:
        for name in workers:  # warm-up: caches, lazy imports, the first steps of the flight
            block(name, 500)
        times: dict[str, list] = {name: [] for name in workers}
        for b in range(blocks):
            for name in (("old", "new") if b % 2 == 0 else ("new", "old")):
                times[name].append(block(name, block_steps))
        return times
    finally:
        for w in workers.values():
            w.stdin.close()
            w.wait(timeout=30)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--ref", required=True, help="the earlier commit (anything git rev-parse takes)")
    ap.add_argument("--mode", choices=("blocks", "bench"), default="blocks")
    ap.add_argument("--blocks", type=int, default=60, help="blocks mode: blocks per tree")
    ap.add_argument("--block-steps", type=int, default=200, help="blocks mode: steps per block")
    ap.add_argument("--rounds", type=int, default=5, help="bench mode: runs per tree")
    ap.add_argument("--duration", type=float, default=15.0, help="the recorded flight's length, s")
    args = ap.parse_args()
    sha = subprocess.run(["git", "rev-parse", "--short", args.ref], cwd=ROOT, check=True, capture_output=True,
                         text=True).stdout.strip()
    head = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True,
                          text=True).stdout.strip()
    dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=ROOT, capture_output=True,
                           text=True).stdout.strip()
    new_name = head + ("+" if dirty else "")
    with tempfile.TemporaryDirectory() as tmp:
        old = Path(tmp) / "old"
        subprocess.run(["git", "worktree", "add", "--detach", "-q", str(old), sha], cwd=ROOT, check=True)
        try:
            trees = {"old": old, "new": ROOT}
            if args.mode == "blocks":
                times = run_blocks(trees, args.blocks, args.block_steps, args.duration)
            else:
                runs: dict[str, list[dict]] = {"old": [], "new": []}
                for r in range(args.rounds):
                    for name in (("old", "new") if r % 2 == 0 else ("new", "old")):
                        runs[name].append(bench_once(trees[name], args.duration))
                        print(f"round {r + 1}/{args.rounds} {name}: ukf step median "
                              f"{runs[name][-1]['ukf']['step_us']['median']:.1f} us", file=sys.stderr)
        finally:
            subprocess.run(["git", "worktree", "remove", "--force", str(old)], cwd=ROOT, check=False)
    print(f"this machine: {os.uname().machine}, {os.cpu_count()} cores, Python {sys.version.split()[0]}, "
          f"numpy {np.__version__}; old {sha}, new {new_name}")
    if args.mode == "blocks":
        o, n = np.concatenate(times["old"]), np.concatenate(times["new"])
        pair = np.array([np.median(b) / np.median(a) for a, b in zip(times["old"], times["new"], strict=True)])
        print(f"ukf step, {args.blocks} blocks of {args.block_steps} steps per tree, alternating (case 3, "
              f"{args.duration:g} s flight of `companion bench`)")
        print(f"  {'':8s} {'median':>10s} {'p99':>10s}")
        print(f"  {'old':8s} {np.median(o):7.1f} us {np.percentile(o, 99):7.1f} us")
        print(f"  {'new':8s} {np.median(n):7.1f} us {np.percentile(n, 99):7.1f} us")
        print(f"  new/old: {np.median(n) / np.median(o):.3f} (all steps); per block pair median "
              f"{np.median(pair):.3f}, middle half {np.percentile(pair, 25):.3f} to {np.percentile(pair, 75):.3f}")
        print(f"command: python bench/compare_refs.py --ref {args.ref} --blocks {args.blocks} "
              f"--block-steps {args.block_steps} --duration {args.duration:g}")
    else:
        print(f"companion bench, {args.rounds} rounds alternating, median (and min) over rounds of each run's median")
        print(f"  {'estimator':10s} {'old':>22s} {'new':>22s} {'new/old':>8s}")
        for est in ESTIMATORS:
            o = [r[est]["step_us"]["median"] for r in runs["old"]]
            n = [r[est]["step_us"]["median"] for r in runs["new"]]
            print(f"  {est:10s} {np.median(o):8.1f} (min {min(o):6.1f}) us {np.median(n):8.1f} (min {min(n):6.1f}) us"
                  f" {np.median(n) / np.median(o):8.3f}")
        print(f"command: python bench/compare_refs.py --ref {args.ref} --mode bench --rounds {args.rounds} "
              f"--duration {args.duration:g}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
